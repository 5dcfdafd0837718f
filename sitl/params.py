"""The SITL vehicle's parameters: names, units and ranges as ArduPilot Rover uses them.

Every parameter here changes behaviour (none is decorative). Values travel as
floats over the MAVLink parameter protocol (MAV_PARAM_TYPE_REAL32 for floats,
INT32/INT8 for the integer ones, ``PARAM_FLOAT`` capability, as ArduPilot).

=================  =========  ===========  ==============================================
name               default    range        effect
=================  =========  ===========  ==============================================
SYSID_THISMAV      (--sysid)  1..250       system id the vehicle speaks as (takes effect at once)
FRAME_CLASS        2          1..2         1 rover (MAV_TYPE_GROUND_ROVER), 2 boat (SURFACE_BOAT)
WP_SPEED           2.0 m/s    0..20        guided speed limit: |v| is clamped to it (Rover)
GUID_TIMEOUT       3.0 s      0.1..5       guided setpoint timeout before stopping / holding
LOIT_RADIUS        2.0 m      0.5..100     hold-position radius of a boat
SIM_CURR_SPD       0 m/s      0..5         current speed (flowing towards SIM_CURR_DIR)
SIM_CURR_DIR       0 deg      -360..360    current direction, clockwise from north (towards)
SIM_GPS_NOISE      0 m        0..50        1-sigma noise on reported positions
SIM_GPS_DELAY      0 s        0..600       time from boot to GPS fix and EKF origin
FS_GCS_ENABLE      0          0..1         1: GCS failsafe (HOLD) when GCS heartbeats stop
FS_GCS_TIMEOUT     5 s        2..120       heartbeat silence that triggers it
SYSID_MYGCS        255        1..255       system id whose heartbeats count as the GCS
=================  =========  ===========  ==============================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REAL32, INT8, INT32 = 9, 2, 6  # MAV_PARAM_TYPE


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
    ParamSpec("WP_SPEED", 2.0, 0.0, 20.0, REAL32, "guided speed limit, m/s"),
    ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0, REAL32, "guided setpoint timeout, s"),
    ParamSpec("LOIT_RADIUS", 2.0, 0.5, 100.0, REAL32, "boat hold radius, m"),
    ParamSpec("SIM_CURR_SPD", 0.0, 0.0, 5.0, REAL32, "current speed, m/s"),
    ParamSpec("SIM_CURR_DIR", 0.0, -360.0, 360.0, REAL32, "current direction (towards), deg"),
    ParamSpec("SIM_GPS_NOISE", 0.0, 0.0, 50.0, REAL32, "position noise 1-sigma, m"),
    ParamSpec("SIM_GPS_DELAY", 0.0, 0.0, 600.0, REAL32, "boot to GPS fix and EKF origin, s"),
    ParamSpec("FS_GCS_ENABLE", 0, 0, 1, INT8, "GCS failsafe on heartbeat loss"),
    ParamSpec("FS_GCS_TIMEOUT", 5.0, 2.0, 120.0, REAL32, "GCS heartbeat timeout, s"),
    ParamSpec("SYSID_MYGCS", 255, 1, 255, INT32, "GCS system id"),
)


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
