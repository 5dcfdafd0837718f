"""The simulated target vessel on MAVLink: its own system id, broadcasting its pose.

Pure like :class:`sitl.rover.RoverVehicle`: :meth:`TargetBroadcaster.advance`
moves the target (:mod:`sitl.target`) and queues, every ``period_s``, a
GLOBAL_POSITION_INT and a FOLLOW_TARGET with optional position / heading noise
and dropouts (a dropped fix sends neither message), and a HEARTBEAT at 1 Hz
(``MAV_TYPE_SURFACE_BOAT``, ``MAV_AUTOPILOT_INVALID``: the target is not an
autopilot we command). Timestamps are simulation time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from .geodesy import LocalGeodetic
from .target import CircleTarget, TargetTruth


@dataclass
class TargetBroadcaster:
    sysid: int
    origin: tuple                      # (lat_deg, lon_deg, alt_m) of the target model's NED frame
    model: object = field(default_factory=CircleTarget)
    period_s: float = 1.0
    pos_noise_m: float = 0.0
    heading_noise_rad: float = 0.0
    dropout: float = 0.0               # probability that one fix is not sent
    rng: np.random.Generator = None
    current: object = None

    def __post_init__(self):
        if self.rng is None:
            self.rng = np.random.default_rng(self.sysid)
        self.truth: TargetTruth = self.model.initial()
        self.t = 0.0
        self._next_fix = 0.0
        self._next_hb = 0.0
        self._out = []
        self._fixes = []
        self.fixes_sent = 0
        self.fixes_dropped = 0
        self._geo = LocalGeodetic(self.origin)
        self._displace = None

    def displace_next_fix(self, north_m: float, east_m: float) -> None:
        """The next fix sent is off by this much (an outlier); the truth is not."""
        self._displace = (float(north_m), float(east_m))

    def pop_outgoing(self) -> list:
        out, self._out = self._out, []
        return out

    def pop_fixes(self) -> list:
        """The poses broadcast since the last call (noise included), for other buses (NMEA 2000)."""
        out, self._fixes = self._fixes, []
        return out

    def handle(self, msg, t: float) -> None:
        """The target answers nothing (it only broadcasts)."""

    def advance(self, t: float) -> None:
        while self.t < t - 1e-12:
            h = min(0.1, t - self.t, max(min(self._next_fix, self._next_hb) - self.t, 1e-3))
            cur = None if self.current is None else self.current.velocity_ned(self.t, self.truth.pos_ned_m)
            self.truth = self.model.step(self.truth, h, current_ned_ms=cur)
            self.t += h
            self._emit()
        if self.t == 0.0:
            self._emit()

    def _emit(self) -> None:
        if self.t + 1e-9 >= self._next_hb:
            self._next_hb += 1.0
            self._out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, M.MAV_STATE_ACTIVE, 3))
        if self.t + 1e-9 < self._next_fix:
            return
        self._next_fix += self.period_s
        if self.dropout > 0.0 and self.rng.random() < self.dropout:
            self.fixes_dropped += 1
            return
        self.fixes_sent += 1
        tr = self.truth
        n, e = tr.pos_ned_m
        if self._displace is not None:                 # a GNSS glitch (fault injection): this fix only
            n, e = n + self._displace[0], e + self._displace[1]
            self._displace = None
        if self.pos_noise_m > 0.0:
            dn, de = self.rng.normal(0.0, self.pos_noise_m, 2)
            n, e = n + dn, e + de
        yaw = tr.yaw_rad + (self.rng.normal(0.0, self.heading_noise_rad) if self.heading_noise_rad > 0 else 0.0)
        lat, lon, alt = self._geo.geodetic(float(n), float(e))
        self._fixes.append(TargetTruth(self.t, np.array([n, e]), yaw, tr.vel_ned_ms, tr.yaw_rate_rads))
        vn, ve = float(tr.vel_ned_ms[0]), float(tr.vel_ned_ms[1])
        t_ms = int(self.t * 1000) & 0xFFFFFFFF
        hdg_cdeg = int(round(math.degrees(yaw) * 100)) % 36000
        self._out.append(M.MAVLink_global_position_int_message(
            t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0,
            int(round(vn * 100)), int(round(ve * 100)), 0, hdg_cdeg))
        half = 0.5 * yaw
        attitude_q = [math.cos(half), 0.0, 0.0, math.sin(half)]
        # est_capabilities: position, velocity, attitude and rates valid (bits 0..3)
        self._out.append(M.MAVLink_follow_target_message(
            int(self.t * 1000), 0b1111, int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt),
            [vn, ve, 0.0], [0.0, 0.0, 0.0], attitude_q, [0.0, 0.0, float(tr.yaw_rate_rads)],
            [0.0, 0.0, 0.0], 0))
