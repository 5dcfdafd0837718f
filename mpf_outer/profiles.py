"""Autopilot profiles, one class per autopilot: which HEARTBEAT it answers to, which
mode the node commands in and how it asks for it, how a setpoint is encoded, how
it engages, and what the autopilot does when the setpoints stop.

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
asks for the mode; ArduPilot needs none before GUIDED. The bytes of each
setpoint are built by :mod:`.mavlink_adapter`.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma
from .errors import ConfigError

PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LOITER = 4, 6, 3
_SURFACE = (M.MAV_TYPE_GROUND_ROVER, M.MAV_TYPE_SURFACE_BOAT)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: the main mode in byte 2, the sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class Profile:
    """An ArduPilot vehicle driven in GUIDED by forward speed and yaw rate (BODY_NED, mask 0x05C7)."""

    name = ""
    autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    mav_types: tuple = ()
    guided_mode = 0             # custom_mode the node streams in
    hold_mode = 0               # custom_mode for the "loiter" failsafe
    guided_name = "GUIDED"
    loss_behaviour = ""
    stream_before_mode = False  # hold setpoints must stream before the guided mode is accepted
    turn_rate_param = None      # the autopilot's own turn-rate limit (deg/s), read at start: checked against ours

    def matches(self, autopilot: int, mav_type: int) -> bool:
        """Is a HEARTBEAT's autopilot and vehicle type this profile's?"""
        return autopilot == self.autopilot and mav_type in self.mav_types

    def is_guided(self, custom_mode) -> bool:
        return custom_mode is not None and custom_mode == self.guided_mode

    def set_mode_params(self, hold: bool = False) -> tuple:
        """MAV_CMD_DO_SET_MODE's parameters for the guided (or the hold) mode."""
        return M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.hold_mode if hold else self.guided_mode

    def setpoint(self, speed_ms: float, yaw_rate_rads: float, heading_cmd_rad: float, t_s: float,
                 target_system: int, limits=None):
        """The setpoint message for a forward speed and yaw rate at the node's time ``t_s``."""
        return ma.rover_setpoint(speed_ms, yaw_rate_rads, ma.boot_ms(t_s), target_system, limits=limits)

    def __repr__(self) -> str:
        return f"<profile {self.name}>"


class ArduPilotRover(Profile):
    name = "ardupilot_rover"
    mav_types = _SURFACE
    guided_mode, hold_mode = 15, 5
    turn_rate_param = "ATC_STR_RAT_MAX"   # AR_AttitudeControl: steering rate limit, deg/s (0: none)
    loss_behaviour = "ArduPilot Rover stops 3 s after the last guided setpoint"


class ArduSub(Profile):
    name = "ardusub"
    mav_types = (M.MAV_TYPE_SUBMARINE,)
    guided_mode, hold_mode = 4, 16
    loss_behaviour = "ArduSub holds position 3 s after the last guided setpoint"


class PX4Rover(Profile):
    """PX4's rover in OFFBOARD: the velocity vector along the heading integrated from the yaw rate."""

    name = "px4_rover"
    autopilot = M.MAV_AUTOPILOT_PX4
    mav_types = _SURFACE
    guided_mode = px4_custom_mode(PX4_MAIN_OFFBOARD)
    hold_mode = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    guided_name = "OFFBOARD"
    loss_behaviour = "PX4 runs COM_OBL_RC_ACT after COM_OF_LOSS_T without setpoints"
    stream_before_mode = True

    def is_guided(self, custom_mode) -> bool:
        # PX4 sends the sub mode too; OFFBOARD has none
        return custom_mode is not None and (custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD

    def set_mode_params(self, hold: bool = False) -> tuple:
        """PX4 takes the main mode in param2 and the sub mode in param3."""
        mode = self.hold_mode if hold else self.guided_mode
        return M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (mode >> 16) & 0xFF, (mode >> 24) & 0xFF

    def setpoint(self, speed_ms, yaw_rate_rads, heading_cmd_rad, t_s, target_system, limits=None):
        return ma.px4_rover_setpoint(speed_ms, heading_cmd_rad, ma.boot_ms(t_s), target_system, limits=limits)


PROFILES = {p.name: p for p in (ArduPilotRover(), ArduSub(), PX4Rover())}


def profile_named(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"profile: one of auto, {', '.join(PROFILES)}; got {name!r}") from None


def profile_from_heartbeat(autopilot: int, mav_type: int) -> Profile | None:
    """The profile a HEARTBEAT's autopilot and type call for, or None when we have none."""
    return next((p for p in PROFILES.values() if p.matches(autopilot, mav_type)), None)


def clamp_heading(heading_cmd: float, yaw: float, max_lead_rad: float = math.radians(60.0)) -> float:
    """Keep an integrated heading command within ``max_lead_rad`` of the vehicle's heading (no wind-up)."""
    lead = math.remainder(heading_cmd - yaw, 2.0 * math.pi)
    return yaw + max(-max_lead_rad, min(max_lead_rad, lead))


__all__ = ["Profile", "ArduPilotRover", "ArduSub", "PX4Rover", "PROFILES", "profile_named",
           "profile_from_heartbeat", "px4_custom_mode", "clamp_heading"]
