"""What the others say, into the node: the target's fixes into the target estimator
(:class:`TargetFeed`), the neighbours' path variables into the consensus (:class:`NeighbourFeed`).

:class:`TargetFeed` takes the target's MAVLink (GLOBAL_POSITION_INT, or FOLLOW_TARGET, which is
preferred while it comes) and its NMEA 2000 fixes (:class:`mpf_outer.nmea2000.TargetFix`), puts
each in the fleet's NED frame, stamps it on the node's clock, picks the heading it carries (its
own, else the course over ground when the target moves fast enough for it to mean something,
else none: the estimator then works from positions) and hands it to the
:class:`~mpf_outer.estimator.TargetEstimator`.
"""

from __future__ import annotations

import math

from . import mavlink_adapter as ma
from .nodeparts import StampMapper

FOLLOW_TARGET_HOLD_S = 5.0      # FOLLOW_TARGET heard within this: the target's GLOBAL_POSITION_INT is ignored


class TargetFeed:
    """The target's fixes, placed and stamped, into ``estimator``."""

    # what came of a message: the names of the node's counters (:class:`~.node.NodeStats`)
    FIX, REJECTED, IGNORED = "target_fixes", "target_rejected", "ignored"

    def __init__(self, estimator, origin: tuple, cog_min_speed_ms: float = 0.5):
        self.estimator, self.origin, self.cog_min_speed_ms = estimator, origin, cog_min_speed_ms
        self.clock = StampMapper()          # the target's boot time -> our clock (least delay)
        self._follow_target_t = -math.inf

    def handle(self, kind: str, msg, t: float) -> str:
        """A GLOBAL_POSITION_INT or FOLLOW_TARGET from the target, heard at ``t``."""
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
        if heading is None:                     # position only: course over ground when it means something
            vn, ve = float(fix.vel_ned_ms[0]), float(fix.vel_ned_ms[1])
            if math.isfinite(vn + ve) and math.hypot(vn, ve) >= self.cog_min_speed_ms:
                heading = math.atan2(ve, vn)
        return self._update(self.clock(fix.t_s, t), fix.pos_ned_m[:2], heading)

    def n2k(self, fix, t: float) -> str:
        """A target fix decoded from NMEA 2000, stamped on arrival.

        The heading (127250) is used when it came with the position, else the course over ground
        (129026) above ``cog_min_speed_ms``, else none.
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
        return self._update(t, (n, e), heading)

    def _update(self, t_fix: float, pos_ned_m, heading) -> str:
        return self.FIX if self.estimator.update(t_fix, pos_ned_m, heading) else self.REJECTED


class NeighbourFeed:
    """The neighbours' path variables (DEBUG_VECT, :func:`~.mavlink_adapter.neighbour_from_message`),
    their fleet-time stamps placed on the node's clock, into the controller's neighbour table."""

    # what came of a message: the names of the node's counters (:class:`~.node.NodeStats`)
    TAKEN, REJECTED, IGNORED = "neighbour_messages", "neighbour_rejected", "ignored"

    def __init__(self, controller):
        self.controller = controller

    def handle(self, src: int, msg, t: float, fleet_offset_s: float | None) -> str:
        """Neighbour ``src``'s message heard at ``t``; ``fleet_offset_s``: our clock minus fleet time."""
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


__all__ = ["TargetFeed", "NeighbourFeed", "FOLLOW_TARGET_HOLD_S"]
