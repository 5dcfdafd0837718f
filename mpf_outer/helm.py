"""The law's setpoint onto the wire.

:class:`Helm` takes each control step's :class:`~.controller.Setpoint` and

1. lets the :class:`~.nodeparts.SeparationGuard` slow or stop it for a fleet vehicle ahead
   (and tells the controller's observer what was really sent);
2. integrates the heading command from the yaw rate (PX4's rover steers to a heading), kept
   within reach of the vehicle's heading;
3. encodes it with the autopilot's profile, which refuses a non-finite or out-of-limits
   setpoint (counted, never sent);
4. hands what was sent to the pose predictor (the yaw rates in flight) and to the
   :class:`~.nodeparts.EffectCheck` (does the vehicle do what it is told?);
5. tells the operator when the law stays saturated, and when it no longer is
   (:class:`~.nodeparts.SaturationWatch`).

It counts into the node's :class:`~.node.NodeStats` and speaks through ``tell(*Say)``.
"""

from __future__ import annotations

from . import mavlink_adapter as ma
from .nodeparts import SaturationWatch
from .profiles import clamp_heading


class Helm:
    """One vehicle's setpoints, from the law to the wire (``emit``)."""

    def __init__(self, controller, separation, effect, predictor, stats, sysid: int, control_rate_hz: float,
                 *, emit, tell):
        self.controller, self.separation, self.effect, self.predictor = controller, separation, effect, predictor
        self.stats, self.sysid, self.control_rate_hz = stats, sysid, control_rate_hz
        self.emit, self.tell = emit, tell
        self.heading_cmd = None
        self.applied = (0.0, 0.0)           # the speed and yaw rate last sent
        self.saturation = SaturationWatch()

    def engaged(self, t: float, yaw: float) -> None:
        """Streaming starts at ``t`` with the vehicle heading ``yaw``."""
        self.heading_cmd = yaw
        self.effect.engaged(t)

    def steer(self, t: float, profile, sp, pose, yaw: float, achieved: tuple) -> None:
        """The setpoint ``sp`` of the step at ``t``; ``pose`` as measured, ``yaw`` as the law saw it."""
        speed, rate = sp.speed_ms, sp.yaw_rate_rads
        said = self.saturation.add(t, sp, self.controller.config.limits)
        if said is not None:
            self.stats.saturation_reports += 1
            self.tell(said)
        factor, rate, said = self.separation.step(t, pose.pos_ned_m, pose.yaw_rad, rate)
        self.tell(*said)
        if factor < 1.0:
            self.stats.separation_steps += 1
            speed = speed * factor
            self.controller.applied(speed, (rate,))      # the observer must see what was really sent
        self.heading_cmd = clamp_heading(self.heading_cmd + rate / self.control_rate_hz, yaw)
        if self.send(t, profile, speed, rate, self.heading_cmd):
            said = self.effect.add(t, speed, rate, achieved)
            if said is not None:
                self.stats.ignored_setpoint_reports += 1
                self.tell(said)

    def send(self, t: float, profile, speed: float, rate: float, heading: float) -> bool:
        """One setpoint in ``profile``'s encoding; False (and counted) when it must not go out."""
        try:
            msg = profile.setpoint(speed, rate, heading, t, self.sysid, limits=self.controller.config.limits)
        except ma.SetpointError:
            self.stats.setpoints_refused += 1
            return False
        self.emit(msg)
        self.stats.setpoints_sent += 1
        self.applied = (speed, rate)
        self.predictor.sent(t, rate)
        return True


__all__ = ["Helm"]
