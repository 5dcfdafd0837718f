"""The SITL target on an NMEA 2000 bus: :class:`Nmea2000Publisher` owns a
python-can bus and sends the target's PGNs (encoded by
:mod:`mpf_outer.nmea2000`, which also holds the decoder the node uses)."""

from __future__ import annotations

from collections.abc import Sequence
from types import TracebackType
from typing import Any, Optional

import can

from mpf_outer.nmea2000 import SID_MAX, SOURCE_ADDRESS_MAX, _check_int, target_pgns

from .target import TargetTruth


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
        self.source_address = _check_int("source_address", source_address, 0, SOURCE_ADDRESS_MAX)
        self.priority = _check_int("priority", priority, 0, 7)
        self.send_timeout_s = send_timeout_s
        self._sid = 0
        self._bus: Optional[can.BusABC] = can.Bus(interface=interface, channel=channel, **bus_kwargs)

    @property
    def next_sid(self) -> int:
        return self._sid

    def publish(self, truth: TargetTruth, origin: Sequence[float]) -> list[can.Message]:
        """Send one pose; returns the frames sent. Raises :class:`Nmea2000Error` on a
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
