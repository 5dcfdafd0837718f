"""The SITL vehicle's parameters: names, types, defaults and units as ArduPilot Rover 4.5 has them.

Values travel as floats over the MAVLink parameter protocol (MAV_PARAM_TYPE_REAL32
for floats, INT8/INT16/INT32 for the integer ones, ``PARAM_FLOAT`` capability, as
ArduPilot). A ground station's parameter editor, a MAVProxy ``param set`` or a
test can set every name below; none is decorative: each either changes the
vehicle ("acts") or is accepted for compatibility, and then the table says what
it would do on a real Rover and why it cannot here.

Defaults are ArduPilot's (``Rover/Parameters.cpp``, ``libraries/APM_Control/
AR_AttitudeControl.cpp``, ``libraries/AR_WPNav/AR_WPNav.cpp``,
``Rover/GCS_Mavlink.cpp``, ``libraries/AP_Arming``) except where marked "ours".

How the ATC_* limits act depends on the vehicle model (:mod:`sitl.model`): the
default first-order-lag model has no setpoint shaper of its own, so there the
ATC_* limits cap the model's own limits (``min``) and, at ArduPilot's defaults
(120 deg/s, 120 deg/s/s, 1 m/s/s, all above the LAUV-like model's 57 deg/s,
115 deg/s/s, 0.5 m/s/s), change nothing; the ``ardupilot_boat`` model
(:mod:`sitl.boat`) runs Rover's speed and turn-rate controllers and takes the
ATC_* values and CRUISE_* as its gains and limits.

=================  ==========  ===========  ==================================================================
name               default     range        effect
=================  ==========  ===========  ==================================================================
SYSID_THISMAV      (--sysid)   1..250       acts: system id the vehicle speaks as (takes effect at once)
SYSID_MYGCS        255         1..255       acts: system id whose heartbeats count for the GCS failsafe
FRAME_CLASS        2 (ours)    1..2         acts: 1 rover (GROUND_ROVER, stops), 2 boat (SURFACE_BOAT, holds
                                            position); ArduPilot's default is 1, ours 2 as in its motorboat
                                            SITL's defaults file
CRUISE_SPEED       2.0 m/s     0..100       acts: the speed WP_SPEED = 0 stands for; boat model: feed-forward
CRUISE_THROTTLE    50 %        0..100       acts in the boat model (throttle feed-forward at CRUISE_SPEED);
                                            lag model: accepted, it has no throttle
WP_SPEED           0 m/s       0..100       acts: guided speed limit, 0 = CRUISE_SPEED (ours: Rover does not
                                            clamp velocity setpoints to it; we do, as this SITL always has)
WP_RADIUS          2.0 m       0.1..100     acts: arrival radius of a guided position target
LOIT_RADIUS        2.0 m       0.5..100     acts: hold-position radius of a boat (GUIDED stop, LOITER)
GUID_TIMEOUT       3.0 s       0.1..5       acts (ours): guided setpoint timeout before stopping / holding
GUID_OPTIONS       0           0..127       accepted: bit 0 arms from the transmitter (no RC here), bit 6
                                            S-curves in guided waypoints (ours drive straight at them)
ATC_STR_ANG_P      2.0         1..10        acts: heading error (rad) to turn rate (rad/s), heading setpoints
ATC_STR_RAT_MAX    120 deg/s   0..1000      acts: turn-rate limit, 0 = none (lag model: caps its own limit)
ATC_STR_ACC_MAX    120 deg/s/s 0..1000      acts: turn-rate change limit, 0 = none (lag: caps its own)
ATC_STR_RAT_FF     0.20        0..3         acts in the boat model (steering feed-forward); lag: accepted
ATC_STR_RAT_P      0.20        0..2         acts in the boat model; lag: accepted (no steering loop)
ATC_STR_RAT_I      0.20        0..2         acts in the boat model; lag: accepted
ATC_STR_RAT_IMAX   1.00        0..1         acts in the boat model; lag: accepted
ATC_STR_RAT_D      0.00        0..0.4       acts in the boat model; lag: accepted
ATC_ACCEL_MAX      1.0 m/s/s   0..10        acts: speed setpoint acceleration limit, 0 = none (lag: caps)
ATC_DECEL_MAX      0 m/s/s     0..10        acts: its deceleration limit, 0 = ATC_ACCEL_MAX (lag: caps)
ATC_SPEED_P        0.20        0.01..2      acts in the boat model (speed to throttle); lag: accepted
ATC_SPEED_I        0.20        0..2         acts in the boat model; lag: accepted
ATC_SPEED_IMAX     1.00        0..1         acts in the boat model; lag: accepted
ATC_SPEED_D        0.00        0..0.4       acts in the boat model; lag: accepted
ATC_STOP_SPEED     0.10 m/s    0..0.5       acts in the boat model (throttle off below it when stopping);
                                            lag: accepted
ARMING_CHECK       1           0..65535     acts: 0 skips the pre-arm checks ("Need Position Estimate")
FS_ACTION          2           0..4         acts: GCS failsafe action, 0 none, 1 RTL, 2 HOLD,
                                            3 SmartRTL or RTL, 4 SmartRTL or HOLD (ours drive home as RTL)
FS_TIMEOUT         1.5 s       1..100       accepted: persistence of the throttle (RC) failsafe; no RC here
FS_THR_ENABLE      1           0..2         accepted: RC throttle failsafe; no RC here, it never triggers
FS_THR_VALUE       910         910..1100    accepted: its PWM threshold
FS_GCS_ENABLE      0           0..2         acts: GCS failsafe (FS_ACTION) when GCS heartbeats stop
FS_GCS_TIMEOUT     5 s         2..120       acts: heartbeat silence that triggers it
FS_CRASH_CHECK     0           0..2         accepted: nothing here can crash
FS_EKF_ACTION      1           0..2         accepted: the simulated EKF never reports a bad variance
FS_EKF_THRESH      0.8         0.6..1       accepted: its variance threshold
SR0_EXT_STAT       1 Hz        0..50        acts: SYS_STATUS, GPS_RAW_INT rate, set at once (ArduPilot: at
                                            next boot); REQUEST_DATA_STREAM writes it back, as ArduPilot
SR0_POSITION       1 Hz        0..50        acts: GLOBAL_POSITION_INT, LOCAL_POSITION_NED (as SR0_EXT_STAT)
SR0_EXTRA1         1 Hz        0..50        acts: ATTITUDE (as SR0_EXT_STAT)
SR0_EXTRA2         1 Hz        0..50        acts: VFR_HUD (as SR0_EXT_STAT)
SR0_EXTRA3         1 Hz        0..50        acts: SYSTEM_TIME (as SR0_EXT_STAT)
SR0_RAW_SENS       1 Hz        0..50        accepted: raw IMU/pressure messages, which this SITL does not send
SR0_RC_CHAN        1 Hz        0..50        accepted: RC_CHANNELS, not sent (no RC)
SR0_RAW_CTRL       1 Hz        0..50        accepted: no messages in Rover's group
SR0_PARAMS         10 Hz       0..50        accepted: parameters are sent at once, not paced
SR0_ADSB           5 Hz        0..50        accepted: no ADSB
SIM_CURR_SPD       0 m/s       0..5         acts (ours): current speed (flowing towards SIM_CURR_DIR)
SIM_CURR_DIR       0 deg       -360..360    acts (ours): current direction, clockwise from north (towards)
SIM_GPS_NOISE      0 m         0..50        acts (ours): 1-sigma noise on reported positions
SIM_GPS_DELAY      0 s         0..600       acts (ours): time from boot to GPS fix and EKF origin
=================  ==========  ===========  ==================================================================

The SR0_* defaults are ArduPilot's, but the streams at boot are what MAVProxy asks of
ArduPilot SITL (4 Hz position and attitude, 1 Hz status; :data:`sitl.rover.DEFAULT_INTERVALS`):
a vehicle nobody has asked yet behaves as one MAVProxy has already set up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REAL32, INT8, INT16, INT32 = 9, 2, 4, 6  # MAV_PARAM_TYPE


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    lo: float
    hi: float
    ptype: int = REAL32
    doc: str = ""


SPECS = (
    ParamSpec("SYSID_THISMAV", 1, 1, 250, INT32, "MAVLink system id"),
    ParamSpec("FRAME_CLASS", 2, 1, 2, INT8, "1 rover, 2 boat"),
    ParamSpec("CRUISE_SPEED", 2.0, 0.0, 100.0, REAL32, "cruise speed, m/s"),
    ParamSpec("CRUISE_THROTTLE", 50, 0, 100, INT8, "throttle at cruise speed, %"),
    ParamSpec("WP_SPEED", 0.0, 0.0, 100.0, REAL32, "waypoint / guided speed limit, m/s; 0 = CRUISE_SPEED"),
    ParamSpec("WP_RADIUS", 2.0, 0.1, 100.0, REAL32, "waypoint arrival radius, m"),
    ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0, REAL32, "guided setpoint timeout, s"),
    ParamSpec("GUID_OPTIONS", 0, 0, 127, INT32, "guided options bitmask"),
    ParamSpec("LOIT_RADIUS", 2.0, 0.5, 100.0, REAL32, "boat hold radius, m"),
    ParamSpec("ATC_STR_ANG_P", 2.0, 1.0, 10.0, REAL32, "heading error to turn rate, 1/s"),
    ParamSpec("ATC_STR_RAT_MAX", 120.0, 0.0, 1000.0, REAL32, "turn-rate limit, deg/s; 0 = none"),
    ParamSpec("ATC_STR_ACC_MAX", 120.0, 0.0, 1000.0, REAL32, "turn-rate change limit, deg/s/s; 0 = none"),
    ParamSpec("ATC_STR_RAT_FF", 0.2, 0.0, 3.0, REAL32, "steering feed-forward, per rad/s"),
    ParamSpec("ATC_STR_RAT_P", 0.2, 0.0, 2.0, REAL32, "steering P, per rad/s"),
    ParamSpec("ATC_STR_RAT_I", 0.2, 0.0, 2.0, REAL32, "steering I, per rad"),
    ParamSpec("ATC_STR_RAT_IMAX", 1.0, 0.0, 1.0, REAL32, "steering I-term limit"),
    ParamSpec("ATC_STR_RAT_D", 0.0, 0.0, 0.4, REAL32, "steering D, per rad/s/s"),
    ParamSpec("ATC_ACCEL_MAX", 1.0, 0.0, 10.0, REAL32, "speed acceleration limit, m/s/s; 0 = none"),
    ParamSpec("ATC_DECEL_MAX", 0.0, 0.0, 10.0, REAL32, "speed deceleration limit, m/s/s; 0 = ATC_ACCEL_MAX"),
    ParamSpec("ATC_SPEED_P", 0.2, 0.01, 2.0, REAL32, "speed to throttle P, per m/s"),
    ParamSpec("ATC_SPEED_I", 0.2, 0.0, 2.0, REAL32, "speed to throttle I, per m"),
    ParamSpec("ATC_SPEED_IMAX", 1.0, 0.0, 1.0, REAL32, "speed I-term limit"),
    ParamSpec("ATC_SPEED_D", 0.0, 0.0, 0.4, REAL32, "speed to throttle D, per m/s/s"),
    ParamSpec("ATC_STOP_SPEED", 0.1, 0.0, 0.5, REAL32, "stopped below this speed, m/s"),
    ParamSpec("ARMING_CHECK", 1, 0, 65535, INT32, "pre-arm checks bitmask; 0 = none"),
    ParamSpec("FS_ACTION", 2, 0, 4, INT8, "failsafe action: 0 none, 1 RTL, 2 Hold, 3 SmartRTL/RTL, 4 SmartRTL/Hold"),
    ParamSpec("FS_TIMEOUT", 1.5, 1.0, 100.0, REAL32, "RC failsafe persistence, s"),
    ParamSpec("FS_THR_ENABLE", 1, 0, 2, INT8, "RC throttle failsafe"),
    ParamSpec("FS_THR_VALUE", 910, 910, 1100, INT16, "RC throttle failsafe PWM"),
    ParamSpec("FS_GCS_ENABLE", 0, 0, 2, INT8, "GCS failsafe on heartbeat loss"),
    ParamSpec("FS_GCS_TIMEOUT", 5.0, 2.0, 120.0, REAL32, "GCS heartbeat timeout, s"),
    ParamSpec("FS_CRASH_CHECK", 0, 0, 2, INT8, "crash check action"),
    ParamSpec("FS_EKF_ACTION", 1, 0, 2, INT8, "EKF failsafe action"),
    ParamSpec("FS_EKF_THRESH", 0.8, 0.6, 1.0, REAL32, "EKF failsafe variance threshold"),
    ParamSpec("SYSID_MYGCS", 255, 1, 255, INT32, "GCS system id"),
    ParamSpec("SR0_RAW_SENS", 1, 0, 50, INT16, "raw sensors stream, Hz"),
    ParamSpec("SR0_EXT_STAT", 1, 0, 50, INT16, "extended status stream, Hz"),
    ParamSpec("SR0_RC_CHAN", 1, 0, 50, INT16, "RC channels stream, Hz"),
    ParamSpec("SR0_RAW_CTRL", 1, 0, 50, INT16, "raw controller stream, Hz"),
    ParamSpec("SR0_POSITION", 1, 0, 50, INT16, "position stream, Hz"),
    ParamSpec("SR0_EXTRA1", 1, 0, 50, INT16, "extra 1 (attitude) stream, Hz"),
    ParamSpec("SR0_EXTRA2", 1, 0, 50, INT16, "extra 2 (VFR_HUD) stream, Hz"),
    ParamSpec("SR0_EXTRA3", 1, 0, 50, INT16, "extra 3 (SYSTEM_TIME) stream, Hz"),
    ParamSpec("SR0_PARAMS", 10, 0, 50, INT16, "parameter stream, Hz"),
    ParamSpec("SR0_ADSB", 5, 0, 50, INT16, "ADSB stream, Hz"),
    ParamSpec("SIM_CURR_SPD", 0.0, 0.0, 5.0, REAL32, "current speed, m/s"),
    ParamSpec("SIM_CURR_DIR", 0.0, -360.0, 360.0, REAL32, "current direction (towards), deg"),
    ParamSpec("SIM_GPS_NOISE", 0.0, 0.0, 50.0, REAL32, "position noise 1-sigma, m"),
    ParamSpec("SIM_GPS_DELAY", 0.0, 0.0, 600.0, REAL32, "boot to GPS fix and EKF origin, s"),
)

SR0_GROUPS = {"SR0_EXT_STAT": 2, "SR0_POSITION": 6, "SR0_EXTRA1": 10, "SR0_EXTRA2": 11, "SR0_EXTRA3": 12}
"""The SR0_* parameters that act, and the MAV_DATA_STREAM each sets."""


class Params:
    """The parameter table of one vehicle: ordered, typed, clamped to its ranges."""

    def __init__(self, overrides: dict | None = None):
        self._specs = {s.name: s for s in SPECS}
        self._names = [s.name for s in SPECS]
        self._values = {s.name: float(s.default) for s in SPECS}
        for k, v in (overrides or {}).items():
            if not self.set(k, v):
                raise KeyError(f"unknown or invalid parameter {k}={v!r}")

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def names(self) -> list[str]:
        return list(self._names)

    def index(self, name: str) -> int:
        return self._names.index(name)

    def spec(self, name: str) -> ParamSpec:
        return self._specs[name]

    def set(self, name: str, value) -> bool:
        """Set ``name`` (clamped to its range, rounded for integer types); False if unknown or not finite."""
        spec = self._specs.get(name)
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        if spec is None or not math.isfinite(v):
            return False
        v = min(max(v, spec.lo), spec.hi)
        if spec.ptype != REAL32:
            v = float(round(v))
        self._values[name] = v
        return True
