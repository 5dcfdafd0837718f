"""Autopilot profiles: which mode the node commands in, how it engages, what goes
on the wire, and what the autopilot does when the setpoints stop.

The node never changes an autopilot's loss parameters; each profile states the
behaviour the autopilot's defaults give so the operator knows what to expect.

=================  ===============  =====================================================
profile            commands in      when setpoints stop
=================  ===============  =====================================================
ardupilot_rover    GUIDED (15)      Rover stops 3 s after the last setpoint
                                    (``mode_guided.cpp``: the guided timeout)
ardusub            GUIDED (4)       Sub holds position 3 s after the last setpoint
px4_rover          OFFBOARD         PX4 runs ``COM_OBL_RC_ACT`` after ``COM_OF_LOSS_T``
=================  ===============  =====================================================

PX4 only accepts OFFBOARD while setpoints are already streaming, so that
profile streams hold setpoints (zero speed, present heading) before and while it
asks for the mode; ArduPilot needs none before GUIDED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import mavlink_adapter as ma
from .errors import ConfigError

PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LOITER = 4, 6, 3


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: the main mode in byte 2, the sub mode in byte 3."""
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Profile:
    name: str
    guided_mode: int            # custom_mode the node streams in
    hold_mode: int              # custom_mode for the "loiter" failsafe
    guided_name: str
    loss_behaviour: str
    stream_before_mode: bool = False

    def is_guided(self, custom_mode) -> bool:
        if custom_mode is None:
            return False
        if self.name == "px4_rover":      # PX4 sends the sub mode too; OFFBOARD has none
            return (custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        return custom_mode == self.guided_mode

    def setpoint(self, speed_ms: float, yaw_rate_rads: float, heading_cmd_rad: float, time_boot_ms: int,
                 target_system: int, limits=None):
        """The setpoint message for forward speed and yaw rate (PX4: along the integrated heading)."""
        if self.name == "px4_rover":
            return ma.px4_rover_setpoint(speed_ms, heading_cmd_rad, time_boot_ms, target_system, limits=limits)
        return ma.rover_setpoint(speed_ms, yaw_rate_rads, time_boot_ms, target_system, limits=limits)


PROFILES = {
    "ardupilot_rover": Profile(
        "ardupilot_rover", guided_mode=15, hold_mode=5, guided_name="GUIDED",
        loss_behaviour="ArduPilot Rover stops 3 s after the last guided setpoint"),
    "ardusub": Profile(
        "ardusub", guided_mode=4, hold_mode=16, guided_name="GUIDED",
        loss_behaviour="ArduSub holds position 3 s after the last guided setpoint"),
    "px4_rover": Profile(
        "px4_rover", guided_mode=px4_custom_mode(PX4_MAIN_OFFBOARD),
        hold_mode=px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), guided_name="OFFBOARD",
        loss_behaviour="PX4 runs COM_OBL_RC_ACT after COM_OF_LOSS_T without setpoints",
        stream_before_mode=True),
}


def profile_named(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"profile: one of auto, {', '.join(PROFILES)}; got {name!r}") from None


def profile_from_heartbeat(autopilot: int, mav_type: int) -> Profile | None:
    name = ma.profile_for(autopilot, mav_type)
    return None if name is None else PROFILES[name]


def clamp_heading(heading_cmd: float, yaw: float, max_lead_rad: float = math.radians(60.0)) -> float:
    """Keep an integrated heading command within ``max_lead_rad`` of the vehicle's heading (no wind-up)."""
    lead = math.remainder(heading_cmd - yaw, 2.0 * math.pi)
    return yaw + max(-max_lead_rad, min(max_lead_rad, lead))


__all__ = ["Profile", "PROFILES", "profile_named", "profile_from_heartbeat", "px4_custom_mode", "clamp_heading"]
