"""The node's own vehicle as its autopilot reports it: the pose, and the clocks that place it.

:class:`OwnNavigation` takes the autopilot's ATTITUDE, GLOBAL_POSITION_INT, SYSTEM_TIME and
TIMESYNC answers and keeps

* the latest :class:`~mpf_outer.nodeparts.Pose`, stamped at its sample time on the node's clock:
  through the TIMESYNC offset when the autopilot answers it (and latency compensation is on),
  else by the least-delay mapping of its ``time_boot_ms`` (which takes the link's fastest delay
  for part of the offset), less the navigation solution's own age (``nav_delay_s``: a navigation
  filter reports the vehicle as it was that long before the stamp);
* the autopilot's boot clock (:class:`~mpf_outer.nodeparts.VehicleClock`: a reboot, a jump, a
  forged stamp), the fleet's time base (its SYSTEM_TIME), and the link's round trip;
* the pose dead-reckoned to the instant a setpoint sent now acts (:mod:`mpf_outer.latency`).

Pure, like the node: messages and ``t`` in, values out.
"""

from __future__ import annotations

import math

from . import mavlink_adapter as ma
from .latency import PosePredictor, TimeSync
from .nodeparts import Pose, StampMapper, VehicleClock

CLOCK_GATE_S = 2.0              # a pose whose time_boot_ms is this far off the autopilot's clock is dropped...
CLOCK_CONFIRM = 5               # ...unless this many in a row agree on a new clock: a reboot (or a clock change)


class OwnNavigation:
    """The own vehicle's pose and clocks, from its autopilot's messages."""

    # what :meth:`handle` makes of a message, besides a new :attr:`pose` (or nothing to say); the
    # first two are the names of the node's counters (:class:`~.node.NodeStats`)
    INVALID, IGNORED, REBOOTED, JUMPED = "invalid_telemetry", "ignored", "rebooted", "jumped"

    def __init__(self, origin: tuple, telemetry_timeout_s: float = 1.0, latency_compensation: bool = True,
                 nav_delay_s: float = 0.0):
        self.origin = origin
        self.nav_delay_s = nav_delay_s
        self.telemetry_timeout_s = telemetry_timeout_s
        self.latency_compensation = latency_compensation
        self.fleet_clock = StampMapper()    # the vehicle's SYSTEM_TIME (Unix, fleet time) -> our clock
        self.heading_unwrapped_rad = None   # ATTITUDE yaw, unwrapped (for logs)
        self.achieved = (0.0, 0.0)          # ground speed, yaw rate of the vehicle
        self.predictor = PosePredictor(max_horizon_s=telemetry_timeout_s)
        self._yaw = None
        self.restart()

    def restart(self) -> None:
        """The autopilot booted again: forget its clock, the link's measure and the pose."""
        self.clock = VehicleClock(CLOCK_GATE_S, CLOCK_CONFIRM)
        self.timesync = TimeSync()          # the autopilot link's round trip and clock offset
        self.predictor.clear()
        self.pose: Pose | None = None
        self.pose_new = False               # a pose has come since the last control step

    @property
    def fleet_offset_s(self) -> float | None:
        """The node's clock minus the fleet's time base, once the vehicle's SYSTEM_TIME has been heard."""
        return self.fleet_clock.offset

    @property
    def link_delay_s(self) -> float:
        """The one-way delay a setpoint sent now takes to act (half the median round trip; 0 unmeasured)."""
        rtt = self.timesync.rtt_s if self.latency_compensation else None
        return 0.0 if rtt is None else 0.5 * rtt

    def timesync_request(self, t: float) -> list:
        """The TIMESYNC request due at ``t`` (with latency compensation on), as a list of 0 or 1."""
        ts = self.timesync.request(t) if self.latency_compensation else None
        return [] if ts is None else [ts]

    def fresh(self, t: float) -> bool:
        return self.pose is not None and t - self.pose.t_s <= self.telemetry_timeout_s

    def handle(self, kind: str, msg, t: float) -> str | None:
        """One of the autopilot's navigation messages at ``t``: None when taken (a GLOBAL_POSITION_INT
        after the first ATTITUDE makes a new :attr:`pose`), else what was wrong or what happened."""
        if kind == "ATTITUDE":
            return self._attitude(msg)
        if kind == "GLOBAL_POSITION_INT":
            return self._position(msg, t)
        if kind == "SYSTEM_TIME":
            t_fleet = ma.system_time_s(msg)
            if t_fleet is not None:             # 0: the autopilot has no time yet
                self.fleet_clock(t_fleet, t)
            return None
        if kind == "TIMESYNC":
            if msg.tc1 != 0 and not self.timesync.reply(msg, t):
                return self.IGNORED                 # an answer to someone else's request
            return None
        return self.IGNORED

    def _attitude(self, msg) -> str | None:
        yaw_rate = ma.attitude_yaw(msg)
        if yaw_rate is None:
            return self.INVALID
        yaw, rate = yaw_rate
        if self.heading_unwrapped_rad is None:
            self.heading_unwrapped_rad = yaw
        else:
            self.heading_unwrapped_rad += math.remainder(yaw - self._yaw, 2.0 * math.pi)
        self._yaw = yaw
        self.achieved = (self.achieved[0], rate)
        return None

    def _position(self, msg, t: float) -> str | None:
        fix = ma.pose_from_global_position_int(msg, self.origin)
        if fix is None:
            return self.INVALID
        verdict = self.clock.check(fix.t_s, t)
        if verdict == VehicleClock.DROP:
            return self.INVALID
        if verdict == VehicleClock.REBOOTED:
            self.restart()
        if self._yaw is not None:
            t_mapped = self.clock.map(fix.t_s, t)
            offset = self.timesync.offset_s if self.latency_compensation else None
            t_pose = min(t_mapped if offset is None else fix.t_s + offset, t) - self.nav_delay_s
            vel = fix.vel_ned_ms[:2]
            self.pose = Pose(t_pose, fix.pos_ned_m[:2], self._yaw, vel, self.achieved[1])
            self.pose_new = True
            self.achieved = (math.hypot(fix.vel_ned_ms[0], fix.vel_ned_ms[1]), self.achieved[1])
        return {VehicleClock.REBOOTED: self.REBOOTED, VehicleClock.JUMPED: self.JUMPED}.get(verdict)

    def predict(self, t: float) -> tuple[float, tuple, float]:
        """(t_act, position, yaw): the pose dead-reckoned from its sample time to the instant a
        setpoint sent at ``t`` acts on the vehicle (``t`` plus the link's one-way delay), with the
        yaw rates already in flight."""
        p = self.pose
        d_down = self.link_delay_s
        return self.predictor.predict(p.t_s, p.pos_ned_m, p.yaw_rad, p.vel_ned_ms, p.yaw_rate_rads,
                                      t + d_down, d_down)


__all__ = ["OwnNavigation", "CLOCK_GATE_S", "CLOCK_CONFIRM"]
