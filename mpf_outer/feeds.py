"""What the others say, into the node: the target's fixes into the target estimator
(:class:`TargetFeed`), the neighbours' path variables into the consensus (:class:`NeighbourFeed`).

:class:`TargetFeed` takes the target's MAVLink (GLOBAL_POSITION_INT, or FOLLOW_TARGET, which is
preferred while it comes; its ATTITUDE and SYSTEM_TIME) and its NMEA 2000 fixes
(:class:`mpf_outer.nmea2000.TargetFix`), and hands each fix to the
:class:`~mpf_outer.estimator.TargetEstimator`:

* placed in the fleet's NED frame;
* stamped at its sample time: when the target sends SYSTEM_TIME (GPS time, as a vessel's
  autopilot or AIS transponder gives), its boot-time stamp goes through the target's own
  Unix-minus-boot offset into the fleet's time base and through our vehicle's SYSTEM_TIME onto
  the node's clock, so the target link's delay does not enter the estimate; without it, the
  least-delay mapping of its stamps onto our clock (which takes the link's fastest delay as
  part of the offset, and so keeps that much delay in the estimate);
* with the heading it carries (its own, else the course over ground when the target moves
  fast enough for it to mean something, else none: the estimator then works from positions);
* with every kinematic field it reports that the node is told to use (``fields``):
  ``"velocity"`` (GLOBAL_POSITION_INT vx/vy, FOLLOW_TARGET vel when its bit 1 says it is
  valid, NMEA 2000 COG/SOG) and ``"yaw_rate"`` (FOLLOW_TARGET rates[2] with bit 3, else the
  target's latest ATTITUDE yawspeed, NMEA 2000 rate of turn). A field that came but is not
  finite, out of range or flagged invalid is left out and counted
  (``target_fields_ignored``); the fix's position is still used. NMEA 2000 fixes are stamped
  on arrival (the bus carries no clock the node can place).
"""

from __future__ import annotations

import math

from . import mavlink_adapter as ma
from .nodeparts import StampMapper

FOLLOW_TARGET_HOLD_S = 5.0      # FOLLOW_TARGET heard within this: the target's GLOBAL_POSITION_INT is ignored
ATTITUDE_FRESH_S = 1.0          # a target's ATTITUDE yaw rate goes with a fix this recent
MAX_SPEED_MS = 30.0             # a reported speed above this (58 kn) is not a marine target's
MAX_YAW_RATE_RADS = 2.0         # nor a rate of turn above this (115 deg/s)
TARGET_FIELDS = ("velocity", "yaw_rate")


class TargetFeed:
    """The target's fixes, placed, stamped and with the fields it reports, into ``estimator``.

    ``count(name)`` counts a reported field left out (``"target_fields_ignored"``)."""

    # what came of a message: the names of the node's counters (:class:`~.node.NodeStats`)
    FIX, REJECTED, IGNORED = "target_fixes", "target_rejected", "ignored"
    FIELD_IGNORED = "target_fields_ignored"

    def __init__(self, estimator, origin: tuple, cog_min_speed_ms: float = 0.5, fields=TARGET_FIELDS,
                 count=lambda name: None):
        self.estimator, self.origin, self.cog_min_speed_ms = estimator, origin, cog_min_speed_ms
        self.fields, self.count = tuple(fields), count
        self.clock = StampMapper()          # the target's boot time -> our clock (least delay)
        self.unix_minus_boot_s = None       # the target's own clock: its SYSTEM_TIME's Unix time - boot time
        self._follow_target_t = -math.inf
        self._rate = None                   # (t heard, yaw rate) of the target's last ATTITUDE

    def handle(self, kind: str, msg, t: float, fleet_offset_s: float | None = None) -> str | None:
        """A message from the target heard at ``t``; ``fleet_offset_s``: our clock minus fleet time."""
        if kind == "SYSTEM_TIME":
            unix = ma.system_time_s(msg)
            if unix is not None:
                self.unix_minus_boot_s = unix - ma.boot_time_s(msg)
            return None
        if kind == "ATTITUDE":
            rate = ma.target_yaw_rate(msg)
            if rate is None or abs(rate) > MAX_YAW_RATE_RADS:
                self.count(self.FIELD_IGNORED)
            else:
                self._rate = (t, rate)
            return None
        if kind == "FOLLOW_TARGET":
            fix = ma.pose_from_follow_target(msg, self.origin)
            if fix is not None:
                self._follow_target_t = t
        elif t - self._follow_target_t < FOLLOW_TARGET_HOLD_S:
            return self.IGNORED                 # FOLLOW_TARGET is preferred while it comes
        else:
            fix = ma.pose_from_global_position_int(msg, self.origin)
        if fix is None:
            return self.REJECTED
        heading = fix.heading_rad
        vn, ve = float(fix.vel_ned_ms[0]), float(fix.vel_ned_ms[1])
        if heading is None:                     # position only: course over ground when it means something
            if math.isfinite(vn + ve) and math.hypot(vn, ve) >= self.cog_min_speed_ms:
                heading = math.atan2(ve, vn)
        rate = fix.yaw_rate_rads
        if kind != "FOLLOW_TARGET" or rate is None:
            rate = self._rate[1] if self._rate is not None and t - self._rate[0] <= ATTITUDE_FRESH_S else None
        extra = self._extra(velocity=(vn, ve), yaw_rate=rate)
        return self._update(self._stamp(fix.t_s, t, fleet_offset_s), fix.pos_ned_m[:2], heading, extra)

    def _stamp(self, t_boot: float, t: float, fleet_offset_s: float | None) -> float:
        """A fix's sample time on our clock: by the target's own clock when it has said it."""
        t_arrival = self.clock(t_boot, t)
        if self.unix_minus_boot_s is None or fleet_offset_s is None:
            return t_arrival
        return min(t_boot + self.unix_minus_boot_s + fleet_offset_s, t)

    def _extra(self, velocity=None, yaw_rate=None, sog_cog=None) -> dict:
        """The reported fields the node uses, each checked (left out and counted when bad)."""
        extra = {}
        if "velocity" in self.fields and velocity is not None:
            if all(math.isfinite(v) for v in velocity) and math.hypot(*velocity) <= MAX_SPEED_MS:
                extra["vel_ned_ms"] = velocity
            else:
                self.count(self.FIELD_IGNORED)      # NaN: not valid by its flags, or garbage
        if "velocity" in self.fields and sog_cog is not None:
            sog, cog = sog_cog
            if math.isfinite(sog) and math.isfinite(cog) and 0.0 <= sog <= MAX_SPEED_MS:
                extra["sog_ms"], extra["cog_rad"] = sog, cog
            else:
                self.count(self.FIELD_IGNORED)
        if "yaw_rate" in self.fields and yaw_rate is not None:
            if math.isfinite(yaw_rate) and abs(yaw_rate) <= MAX_YAW_RATE_RADS:
                extra["yaw_rate_rads"] = yaw_rate
            else:
                self.count(self.FIELD_IGNORED)
        return extra

    def n2k(self, fix, t: float) -> str:
        """A target fix decoded from NMEA 2000, stamped on arrival.

        The heading (127250) is used when it came with the position, else the course over ground
        (129026) above ``cog_min_speed_ms``, else none; COG/SOG and the rate of turn (127251) as
        the target's reported velocity and yaw rate.
        """
        from .nmea2000 import ned_from_geodetic
        try:
            n, e = ned_from_geodetic(*self.origin, fix.lat_deg, fix.lon_deg)
        except ValueError:
            return self.REJECTED
        heading = fix.heading_rad
        if heading is None and fix.cog_rad is not None and (fix.sog_ms or 0.0) >= self.cog_min_speed_ms:
            heading = fix.cog_rad
        if heading is not None:
            heading = math.remainder(heading, 2.0 * math.pi)
        sog_cog = None if fix.sog_ms is None or fix.cog_rad is None else (fix.sog_ms, fix.cog_rad)
        return self._update(t, (n, e), heading, self._extra(sog_cog=sog_cog, yaw_rate=fix.yaw_rate_rads))

    def _update(self, t_fix: float, pos_ned_m, heading, extra: dict) -> str:
        return self.FIX if self.estimator.update(t_fix, pos_ned_m, heading, **extra) else self.REJECTED


class NeighbourFeed:
    """The neighbours' path variables (DEBUG_VECT, :func:`~.mavlink_adapter.neighbour_from_message`),
    their fleet-time stamps placed on the node's clock, into the controller's neighbour table."""

    # what came of a message: the names of the node's counters (:class:`~.node.NodeStats`)
    TAKEN, REJECTED, IGNORED = "neighbour_messages", "neighbour_rejected", "ignored"

    def __init__(self, controller):
        self.controller = controller

    def handle(self, src: int, msg, t: float, fleet_offset_s: float | None) -> str:
        """Neighbour ``src``'s message heard at ``t``; ``fleet_offset_s``: our clock minus fleet time."""
        if ma.debug_vect_name(msg) == ma.REFERENCE_NAME:
            return self._reference(msg, t, fleet_offset_s)
        val = ma.neighbour_from_message(msg)
        if val is None:
            return self.REJECTED
        if fleet_offset_s is None:              # no fleet time yet: the stamp cannot be placed
            return self.IGNORED
        gamma, rate, t_fleet = val
        t_stamp = t_fleet + fleet_offset_s
        if t_stamp > t + 1.0 or not self.controller.receive_neighbour(src, gamma, rate, t_stamp):
            return self.REJECTED                # from the future, not finite, or older than the last
        return self.TAKEN

    def _reference(self, msg, t: float, fleet_offset_s: float | None) -> str:
        """An ``mpf_vref`` entry (adaptive_speed): into the controller's reference table."""
        val = ma.reference_from_message(msg)
        if val is None:
            return self.REJECTED
        if fleet_offset_s is None or self.controller.reference is None:
            return self.IGNORED                 # no fleet time yet, or the option is off here
        origin, c, t_fleet = val
        t_stamp = t_fleet + fleet_offset_s
        if t_stamp > t + 1.0:
            return self.REJECTED
        self.controller.receive_reference(origin, c, t_stamp)   # an older entry than held is no news
        return self.TAKEN


__all__ = ["TargetFeed", "NeighbourFeed", "FOLLOW_TARGET_HOLD_S", "TARGET_FIELDS"]
