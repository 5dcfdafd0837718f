"""The target vessel's pose as NMEA 2000 PGNs on a python-can bus, and back.

Four single-frame (8-byte) PGNs carry one target pose; values are encoded by
the ``nmea2000`` codec (the CANboat PGN database) in its ``"si"`` unit system,
in which every angle is in radians and every speed in m/s (lat/lon stay in
degrees, as canboat defines them). Wire resolution and range, from canboat:

===========  ===========================  ==================  ======================
PGN          field (our name)             resolution          range
===========  ===========================  ==================  ======================
129025       latitude, longitude (deg)    1e-7 deg (~1 cm)    +-90 / +-180 deg
129026       cog (rad, True), sog (m/s)   1e-4 rad, 0.01 m/s  [0, 2 pi), [0, 655.32]
127250       heading (rad, True)          1e-4 rad            [0, 2 pi)
127251       rate of turn (rad/s)         3.125e-8 rad/s      +-67.108864 rad/s
===========  ===========================  ==================  ======================

CAN identifier (29 bits, ISO 11783 / J1939; all four PGNs are PDU2, i.e.
broadcast, so the PGN sits whole in the id)::

    id = priority << 26 | PGN << 8 | source      e.g. 129025 from 35, prio 2: 0x09F80123

Angles go from the project's NED convention (yaw clockwise from north, as
MAVLink) to NMEA 2000's (heading and COG clockwise from true north) without a
sign change; only the range differs: NMEA 2000 sends [0, 2 pi).

Here: the wire's constants, :func:`can_id`, :func:`ned_from_geodetic` and the
node's :class:`TargetFixDecoder` (frames and the receive time in, fixes out; no
clock, no bus), all pure. The encoder (``sitl.nmea2000.target_pgns``) and the
SITL's publisher, which owns a bus and sends, are the simulator's.

A publisher sends heading, rate of turn and COG/SOG before the position, so a
decoder that emits a fix on each position (129025) combines it with the same
sample's other PGNs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Optional

import can
import pymap3d
from nmea2000 import NMEA2000Decoder
from nmea2000.input_formats import N2KFormat

from .errors import MpfError

# The unit system given to the codec on both sides: radians and m/s.
CODEC_UNITS = "si"

PGN_POSITION_RAPID = 129025
PGN_COG_SOG_RAPID = 129026
PGN_VESSEL_HEADING = 127250
PGN_RATE_OF_TURN = 127251
TARGET_PGNS = (PGN_VESSEL_HEADING, PGN_RATE_OF_TURN, PGN_COG_SOG_RAPID, PGN_POSITION_RAPID)
"""The order ``sitl.nmea2000.target_pgns`` emits them in: the position last."""

# Wire resolutions and ranges (canboat; tests check them against the codec's database).
LATLON_RES_DEG = 1e-7
ANGLE_RES_RAD = 1e-4
SOG_RES_MS = 0.01
SOG_MAX_MS = 655.32
RATE_RES_RADS = 3.125e-8
RATE_MAX_RADS = 67.108863875
ANGLE_RAW_TURN = 62832  # round(2 pi / 1e-4): the raw value that means a full turn

SOURCE_ADDRESS_MAX = 251  # 252..253 reserved, 254 null, 255 global (ISO 11783-5)
SID_MAX = 252  # 253, 254 reserved; 255 "not available"
BROADCAST = 255
FRAME_BYTES = 8  # every one of the four is a single 8-byte frame


class Nmea2000Error(MpfError, ValueError):
    """A target pose or parameter that cannot be put on the bus as it is."""


# --------------------------------------------------------------------------- geodesy


def check_origin(origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float) -> None:
    if not all(math.isfinite(float(v)) for v in (origin_lat_deg, origin_lon_deg, origin_alt_m)):
        raise Nmea2000Error(
            f"origin must be finite, got ({origin_lat_deg}, {origin_lon_deg}, {origin_alt_m})"
        )
    if not -90.0 <= origin_lat_deg <= 90.0 or not -180.0 <= origin_lon_deg <= 180.0:
        raise Nmea2000Error(
            f"origin lat/lon out of range: ({origin_lat_deg}, {origin_lon_deg}) deg"
        )


def ned_from_geodetic(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, lat_deg: float, lon_deg: float
) -> tuple[float, float]:
    """``(north_m, east_m)`` in the local NED frame at the origin of the WGS84 point
    ``(lat_deg, lon_deg)``: where the point's own vertical meets the frame's
    horizontal plane (``down = 0``), so this is the inverse of
    ``sitl.nmea2000.geodetic_from_ned`` (pymap3d ``geodetic2ned``).

    The plane rises ``d ~ r^2 / 2R`` above the origin's altitude at a distance
    ``r`` (8 cm at 1 km); the point is first taken at the origin's altitude, which
    gives that ``d``, then once more ``d`` higher, which leaves an error of about
    ``d (r / R)^2``: 2e-9 m at 5 km, 2e-6 m at 30 km. Projecting the point at the
    origin's altitude straight up instead would be off by ``~ r^3 / 2R^2`` (1 mm at 4 km).
    """
    check_origin(origin_lat_deg, origin_lon_deg, origin_alt_m)
    lat, lon = float(lat_deg), float(lon_deg)
    _n, _e, down_m = pymap3d.geodetic2ned(
        lat, lon, origin_alt_m, origin_lat_deg, origin_lon_deg, origin_alt_m
    )
    n, e, _d = pymap3d.geodetic2ned(
        lat, lon, origin_alt_m + float(down_m), origin_lat_deg, origin_lon_deg, origin_alt_m
    )
    return float(n), float(e)


# --------------------------------------------------------------------------- encoding


def check_int(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise Nmea2000Error(f"{name} must be an int in {lo}..{hi}, got {value!r}")
    return value


def can_id(pgn: int, source_address: int, priority: int = 2, destination: int = BROADCAST) -> int:
    """The 29-bit CAN id of ``pgn`` (ISO 11783): ``priority << 26 | PGN << 8 | source``
    for a PDU2 (broadcast) PGN; a PDU1 PGN's low byte is replaced by ``destination``."""
    check_int("priority", priority, 0, 7)
    check_int("pgn", pgn, 0, 0x3FFFF)
    check_int("source_address", source_address, 0, 255)
    check_int("destination", destination, 0, 255)
    if (pgn >> 8) & 0xFF < 240:  # PDU1: addressed, the PS byte is the destination
        pgn = (pgn & 0x3FF00) | destination
    return priority << 26 | pgn << 8 | source_address


# --------------------------------------------------------------------------- decoding


@dataclass(frozen=True, slots=True)
class TargetFix:
    """One target position from the bus with the latest fresh heading, COG/SOG and
    rate of turn of the same source; ``None`` where none arrived within the
    freshness window. ``t`` is the receive time of the position (the caller's
    clock); angles are true, clockwise from north, in [0, 2 pi)."""

    t: float
    lat_deg: float
    lon_deg: float
    heading_rad: Optional[float]
    cog_rad: Optional[float]
    sog_ms: Optional[float]
    yaw_rate_rads: Optional[float]
    source: int


_DROP_REASONS = ("not_n2k", "other_pgn", "other_source", "malformed",
                 "not_available", "out_of_range", "wrong_reference")


@dataclass(frozen=True, slots=True)
class DecoderStats:
    """What a :class:`TargetFixDecoder` did with the frames fed to it.

    Every frame counts once in ``frames`` and exactly once in one of the
    outcome counters, so ``frames == accepted + sum(dropped)``. ``partial``
    counts accepted COG/SOG frames of which one field was unusable.
    """

    frames: int = 0
    accepted: int = 0
    fixes: int = 0
    not_n2k: int = 0  # error, remote, 11-bit, CAN FD or non-Message frames
    other_pgn: int = 0
    other_source: int = 0
    malformed: int = 0  # wrong length, or the codec could not decode it
    not_available: int = 0  # the needed field(s) sent as "not available"
    out_of_range: int = 0
    wrong_reference: int = 0  # heading / COG not referenced to true north
    partial: int = 0

    @property
    def dropped(self) -> int:
        """Frames dropped for any reason (``frames - accepted``)."""
        return sum(getattr(self, reason) for reason in _DROP_REASONS)


class _Drop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(slots=True)
class _Latest:
    """The latest usable value(s) of one PGN from one source and their receive time."""

    t_rx: float
    values: tuple[Optional[float], ...]


class TargetFixDecoder:
    """Turns CAN frames into :class:`TargetFix` es; pure (the receive time is passed in).

    ``feed(msg, t_rx)`` returns a fix each time a usable 129025 position
    arrives, combining the latest heading (127250), COG/SOG (129026) and rate of
    turn (127251) of the same source received at most ``freshness_s`` before it
    (and not after it: a sample from a later ``t_rx`` than the position's, i.e.
    a clock that went back, is not used). ``source_address`` keeps one source
    only; ``None`` takes every source, each combined with its own PGNs.

    Bus input never raises: error/remote/11-bit frames, other PGNs, other
    sources, frames not 8 bytes long or that the codec cannot decode, fields
    sent as "not available", values out of range (|lat| > 90, |lon| > 180,
    angles outside [0, 2 pi] (2 pi reads as 0), negative SOG) and headings/COGs not
    referenced to true north are dropped and counted in :attr:`stats`.
    A non-finite ``t_rx`` is the caller's error and raises ``ValueError``.
    """

    def __init__(self, *, source_address: Optional[int] = None, freshness_s: float = 2.0) -> None:
        if source_address is not None:
            check_int("source_address", source_address, 0, SOURCE_ADDRESS_MAX)
        if not (isinstance(freshness_s, (int, float)) and math.isfinite(freshness_s)
                and freshness_s >= 0.0):
            raise Nmea2000Error(f"freshness_s must be finite and >= 0, got {freshness_s!r}")
        self.source_address = source_address
        self.freshness_s = float(freshness_s)
        # one codec per input format (python-can), in radians like the encoder
        self._codec = NMEA2000Decoder(N2KFormat.PYTHON_CAN, units=CODEC_UNITS)
        self._latest: dict[tuple[int, int], _Latest] = {}  # (source, pgn) -> latest
        self._counts = dict.fromkeys((f.name for f in fields(DecoderStats)), 0)

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        return DecoderStats(**self._counts)

    def feed(self, msg: can.Message, t_rx: float) -> Optional[TargetFix]:
        """Take one received frame at receive time ``t_rx`` (s, the caller's clock)."""
        t_rx = float(t_rx)
        if not math.isfinite(t_rx):
            raise ValueError(f"t_rx must be finite, got {t_rx}")
        self._counts["frames"] += 1
        try:
            fix = self._feed(msg, t_rx)
        except _Drop as drop:
            self._counts[drop.reason] += 1
            return None
        self._counts["accepted"] += 1
        if fix is not None:
            self._counts["fixes"] += 1
        return fix

    # -- steps

    def _feed(self, msg: can.Message, t_rx: float) -> Optional[TargetFix]:
        if (not isinstance(msg, can.Message) or msg.is_error_frame or msg.is_remote_frame
                or not msg.is_extended_id or msg.is_fd):
            raise _Drop("not_n2k")
        pgn, source, _dest, _prio = NMEA2000Decoder.extract_header(msg.arbitration_id)
        if pgn not in TARGET_PGNS:
            raise _Drop("other_pgn")
        if self.source_address is not None and source != self.source_address:
            raise _Drop("other_source")
        if len(msg.data) != FRAME_BYTES:
            raise _Drop("malformed")
        try:
            decoded = self._codec.decode(msg)
        except Exception:  # whatever the codec does with garbage, never raise
            decoded = None
        if decoded is None or decoded.PGN != pgn:
            raise _Drop("malformed")
        value = {f.id: f.value for f in decoded.fields}

        if pgn == PGN_POSITION_RAPID:
            lat = _number(value.get("latitude"), -90.0, 90.0)
            lon = _number(value.get("longitude"), -180.0, 180.0)
            return self._fix(t_rx, source, lat, lon)
        if pgn == PGN_VESSEL_HEADING:
            heading = _true_angle(value.get("heading"), value.get("reference"))
            self._latest[(source, pgn)] = _Latest(t_rx, (heading,))
        elif pgn == PGN_RATE_OF_TURN:
            rate = _number(value.get("rate"), -RATE_MAX_RADS - RATE_RES_RADS, RATE_MAX_RADS)
            self._latest[(source, pgn)] = _Latest(t_rx, (rate,))
        else:  # PGN_COG_SOG_RAPID: usable when either field is; the other is then None
            cog, cog_drop = _usable(_true_angle, value.get("cog"), value.get("cogReference"))
            sog, sog_drop = _usable(_number, value.get("sog"), 0.0, SOG_MAX_MS)
            if cog_drop and sog_drop:  # name the more telling reason
                raise _Drop(sog_drop if cog_drop == "not_available" else cog_drop)
            if cog_drop or sog_drop:
                self._counts["partial"] += 1
            self._latest[(source, pgn)] = _Latest(t_rx, (cog, sog))
        return None

    def _fresh(self, source: int, pgn: int, t_rx: float, n: int) -> tuple[Optional[float], ...]:
        latest = self._latest.get((source, pgn))
        if latest is None or not 0.0 <= t_rx - latest.t_rx <= self.freshness_s:
            return (None,) * n
        return latest.values

    def _fix(self, t_rx: float, source: int, lat: float, lon: float) -> TargetFix:
        (heading,) = self._fresh(source, PGN_VESSEL_HEADING, t_rx, 1)
        (rate,) = self._fresh(source, PGN_RATE_OF_TURN, t_rx, 1)
        cog, sog = self._fresh(source, PGN_COG_SOG_RAPID, t_rx, 2)
        return TargetFix(t_rx, lat, lon, heading, cog, sog, rate, source)


def _number(v: Any, lo: float, hi: float) -> float:
    if v is None:
        raise _Drop("not_available")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Drop("malformed")
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise _Drop("out_of_range")
    return v


def _true_angle(v: Any, reference: Any) -> float:
    """A true angle in [0, 2 pi); the wire's 2 pi (62832 x 1e-4, sent by some
    devices for north) reads as 0; anything above it is out of range."""
    angle = _number(v, 0.0, ANGLE_RAW_TURN * ANGLE_RES_RAD + ANGLE_RES_RAD / 2)
    if reference != "True":
        raise _Drop("wrong_reference")
    return angle % math.tau if angle < math.tau else 0.0


def _usable(check, *args) -> tuple[Optional[float], Optional[str]]:
    """``(value, None)`` when ``check(*args)`` passes, else ``(None, reason)``."""
    try:
        return check(*args), None
    except _Drop as drop:
        return None, drop.reason
