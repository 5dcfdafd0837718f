"""The SITL target on an NMEA 2000 bus: :func:`target_pgns` encodes one target fix
as the PGNs of what it reports (pure), and :class:`Nmea2000Publisher` owns a python-can bus and
sends them. The wire's constants and the node's decoder are :mod:`mpf_outer.nmea2000`'s."""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Optional

import can
import pymap3d
from nmea2000 import NMEA2000Field, NMEA2000Message, create_encoder
from nmea2000.input_formats import N2KFormat

from mpf_outer.nmea2000 import (
    ANGLE_RAW_TURN,
    ANGLE_RES_RAD,
    BROADCAST,
    CODEC_UNITS,
    PGN_COG_SOG_RAPID,
    PGN_POSITION_RAPID,
    PGN_RATE_OF_TURN,
    PGN_VESSEL_HEADING,
    RATE_MAX_RADS,
    SID_MAX,
    SOG_MAX_MS,
    SOURCE_ADDRESS_MAX,
    Nmea2000Error,
    check_int,
    check_origin,
)



def geodetic_from_ned(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, north_m: float, east_m: float
) -> tuple[float, float]:
    """WGS84 ``(lat_deg, lon_deg)`` of the point ``(north_m, east_m, down = 0)`` of the
    local NED frame at the origin (pymap3d ``ned2geodetic``); the altitude is dropped."""
    check_origin(origin_lat_deg, origin_lon_deg, origin_alt_m)
    lat, lon, _alt = pymap3d.ned2geodetic(
        float(north_m), float(east_m), 0.0, origin_lat_deg, origin_lon_deg, origin_alt_m
    )
    return float(lat), float(lon)


def _angle_on_wire(angle_rad: float) -> float:
    """``angle_rad`` in [0, 2 pi) at the wire's 1e-4 rad, so rounding never sends 2 pi."""
    return (round((angle_rad % math.tau) / ANGLE_RES_RAD) % ANGLE_RAW_TURN) * ANGLE_RES_RAD


def _pair(v) -> tuple[float, float]:
    a, b = (float(x) for x in v)
    return a, b


def _finite_truth(truth) -> tuple[float, float, float, Optional[tuple[float, float]], Optional[float]]:
    """``(n, e, yaw, (vn, ve) or None, rate or None)``: a field the fix does not report is None."""
    try:
        n, e = (float(v) for v in truth.pos_ned_m)
        yaw = float(truth.yaw_rad)
        vel = None if truth.vel_ned_ms is None else _pair(truth.vel_ned_ms)
        rate = None if truth.yaw_rate_rads is None else float(truth.yaw_rate_rads)
    except (TypeError, ValueError, AttributeError) as err:
        raise Nmea2000Error(f"target truth is not 2D numeric NED: {err}") from err
    values = (n, e, yaw, *(vel or ()), *(() if rate is None else (rate,)))
    if not all(math.isfinite(v) for v in values) or not math.isfinite(float(truth.t)):
        raise Nmea2000Error(f"target truth at t = {truth.t} is not finite: {values}")
    return n, e, yaw, vel, rate


# Stateless for single-frame PGNs (its only state is the fast-packet sequence counter).
_ENCODER = create_encoder(N2KFormat.PYTHON_CAN, units=CODEC_UNITS)


def _frame(pgn: int, priority: int, source: int, t: float, **values: Any) -> can.Message:
    msg = NMEA2000Message(
        PGN=pgn,
        priority=priority,
        source=source,
        destination=BROADCAST,
        fields=[NMEA2000Field(id=k, value=v) for k, v in values.items()],
    )
    try:
        (frame,) = _ENCODER.encode(msg)  # single-frame PGNs: exactly one CAN frame
    except ValueError as err:
        raise Nmea2000Error(f"PGN {pgn}: {err}") from err
    frame.timestamp = float(t)  # the sample's time, not a clock read (buses restamp on rx)
    return frame


def target_pgns(
    truth,
    origin: Sequence[float],
    *,
    source_address: int = 35,
    sid: int,
    priority: int = 2,
) -> list[can.Message]:
    """The CAN frames that carry one target fix, in :data:`TARGET_PGNS` order: what it reports.

    ``truth`` is a :class:`~sitl.target.TargetTruth` (which knows everything: all four
    PGNs) or a :class:`~sitl.target_link.ReportedFix`, whose ``vel_ned_ms`` /
    ``yaw_rate_rads`` are None when the target does not report them: then PGN 129026
    (COG/SOG) / 127251 (rate of turn) is not sent, as by a device that has no such
    sensor (sending it with "not available" fields would only be dropped and counted by
    the node's decoder). Heading (127250) and position (129025) are always sent.

    ``origin`` is the NED frame's geodetic origin ``(lat_deg, lon_deg, alt_m)``.
    Heading is ``yaw_rad`` in [0, 2 pi) (reference True), COG the direction of
    ``vel_ned_ms`` (``truth.course_rad``: the yaw when the target is still) and SOG
    its norm (both COG reference True), rate of turn ``yaw_rate_rads``. The PGNs
    with a sequence id carry ``sid`` (0..252), which ties them to one sample.

    Raises :class:`Nmea2000Error` (a ``ValueError``) on a non-finite truth, an
    origin out of range, a SOG or rate of turn outside the PGN's range, or
    ``source_address`` / ``sid`` / ``priority`` out of range; nothing is half-sent.
    """
    check_int("source_address", source_address, 0, SOURCE_ADDRESS_MAX)
    check_int("sid", sid, 0, SID_MAX)
    check_int("priority", priority, 0, 7)
    if len(origin) != 3:
        raise Nmea2000Error(f"origin must be (lat_deg, lon_deg, alt_m), got {origin!r}")
    n, e, yaw, vel, rate = _finite_truth(truth)
    lat, lon = geodetic_from_ned(*(float(v) for v in origin), n, e)
    sog = None if vel is None else math.hypot(*vel)
    if sog is not None and sog > SOG_MAX_MS:
        raise Nmea2000Error(f"SOG {sog} m/s exceeds PGN 129026's {SOG_MAX_MS} m/s")
    if rate is not None and abs(rate) > RATE_MAX_RADS:
        raise Nmea2000Error(f"rate of turn {rate} rad/s exceeds PGN 127251's {RATE_MAX_RADS}")
    t = truth.t
    frames = [_frame(PGN_VESSEL_HEADING, priority, source_address, t,
                     sid=sid, heading=_angle_on_wire(yaw), reference="True")]
    if rate is not None:
        frames.append(_frame(PGN_RATE_OF_TURN, priority, source_address, t, sid=sid, rate=rate))
    if sog is not None:
        frames.append(_frame(PGN_COG_SOG_RAPID, priority, source_address, t, sid=sid, cogReference="True",
                             cog=_angle_on_wire(truth.course_rad), sog=sog))
    frames.append(_frame(PGN_POSITION_RAPID, priority, source_address, t, latitude=lat, longitude=lon))
    return frames


class Nmea2000Publisher:
    """Sends target poses on a CAN bus it owns; the only I/O in this module.

    ``interface`` and ``channel`` (and any ``bus_kwargs``) go to ``can.Bus``,
    e.g. ``("virtual", "target")``, ``("udp_multicast", "239.74.163.2")``,
    ``("socketcan", "can0")``. Each :meth:`publish` sends the four PGNs of
    :func:`target_pgns` with the next SID (0..252, wrapping). Close it with
    :meth:`close` or use it as a context manager.
    """

    def __init__(
        self,
        interface: str,
        channel: Any,
        *,
        source_address: int = 35,
        priority: int = 2,
        send_timeout_s: Optional[float] = 0.1,
        **bus_kwargs: Any,
    ) -> None:
        self.source_address = check_int("source_address", source_address, 0, SOURCE_ADDRESS_MAX)
        self.priority = check_int("priority", priority, 0, 7)
        self.send_timeout_s = send_timeout_s
        self._sid = 0
        self._bus: Optional[can.BusABC] = can.Bus(interface=interface, channel=channel, **bus_kwargs)

    @property
    def next_sid(self) -> int:
        return self._sid

    def publish(self, truth, origin: Sequence[float]) -> list[can.Message]:
        """Send one fix (a :class:`~sitl.target.TargetTruth` or a :class:`~sitl.target_link.ReportedFix`);
        returns the frames sent. Raises :class:`Nmea2000Error` on a
        pose that cannot be encoded (nothing is sent) and ``can.CanError`` when the
        bus refuses a frame; a closed publisher raises ``RuntimeError``."""
        if self._bus is None:
            raise RuntimeError("Nmea2000Publisher is closed")
        frames = target_pgns(truth, origin, source_address=self.source_address,
                             sid=self._sid, priority=self.priority)
        self._sid = (self._sid + 1) % (SID_MAX + 1)
        for frame in frames:
            self._bus.send(frame, timeout=self.send_timeout_s)
        return frames

    def close(self) -> None:
        """Shut the bus down; idempotent."""
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def __enter__(self) -> Nmea2000Publisher:
        return self

    def __exit__(
        self,
        exc_type: Optional[type[BaseException]],
        exc: Optional[BaseException],
        tb: Optional[TracebackType],
    ) -> None:
        self.close()


class TargetOnN2k:
    """A SITL target's fixes, as it broadcasts them on MAVLink, also on an NMEA 2000 bus: the loop
    both ``mpf-sitl --n2k-interface`` and ``mpf-fleet sitl`` (a fleet file's ``[target] source =
    "nmea2000"``) run. Call it once a tick, after the target has advanced (each fix then leaves
    with the MAVLink one); ``target`` is a :class:`~sitl.target_link.TargetBroadcaster`.

    Opening the bus raises what python-can raises (the caller says it in one line); a fix that
    cannot be sent afterwards is counted in :attr:`errors`, never raised, so that a full or failing
    bus does not stop the MAVLink side."""

    def __init__(self, target, interface: str, channel: Any) -> None:
        self.target, self.url = target, f"{interface}:{channel}"
        self.publisher = Nmea2000Publisher(interface, channel)
        self.sent = self.errors = 0
        self.last_error: Optional[str] = None

    def __call__(self, _t: float = 0.0) -> None:
        for fix in self.target.pop_fixes():
            try:
                self.publisher.publish(fix, self.target.origin)
                self.sent += 1
            except Exception as exc:  # python-can raises its own error types per interface
                self.errors += 1
                self.last_error = str(exc)

    def status(self) -> dict:
        """For ``sitl.json``: where the fixes went, how many, how many the bus refused."""
        return {"bus": self.url, "fixes_sent": self.sent, "errors": self.errors, "last_error": self.last_error}

    def close(self) -> None:
        self.publisher.close()
