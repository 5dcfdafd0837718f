"""Step responses of the SITL vehicle through its MAVLink surface, in simulation time.

The protocol of the team's ``step_response.py`` tool (kept beside this repository; it runs it over UDP
in wall time against any Rover/Boat, ArduPilot's included): arm in GUIDED,
ask for ATTITUDE and GLOBAL_POSITION_INT at 20 Hz, stream
SET_POSITION_TARGET_LOCAL_NED (BODY_NED, mask 0x05C7) at 10 Hz: 3 s still,
then a speed step 0 -> ``speed_ms`` for ``hold_s``, then, keeping the speed,
a yaw-rate step 0 -> ``rate_rads``. From the telemetry (ground speed from
GLOBAL_POSITION_INT's cm/s, yaw rate from ATTITUDE) it reads the times the
response first reaches 10 % and 90 % of its final value (the mean of the last
3 s), from the step, and the peak.

Here the vehicle is a :class:`~sitl.rover.RoverVehicle` fed the encoded and
decoded messages directly, so the numbers are deterministic and a 33 s test
takes well under a second; ``bench/boat_step.py`` prints them beside
ArduPilot's, and the tool measures the same over UDP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from .params import Params
from .rover import GUIDED, RoverVehicle

SETPOINT_PERIOD_S = 0.1
TELEMETRY_HZ = 20.0


@dataclass(frozen=True)
class Rise:
    """One step's response: 10 % and 90 % times from the step (None if never), peak, final."""

    t10_s: Optional[float]
    t90_s: Optional[float]
    peak: float
    final: float


def _rise(series: list, hold_s: float) -> Rise:
    tail = [v for t, v in series if t > hold_s - 3.0]
    final = sum(tail) / len(tail)
    t10 = next((t for t, v in series if v >= 0.1 * final), None)
    t90 = next((t for t, v in series if v >= 0.9 * final), None)
    return Rise(t10, t90, max(v for _, v in series), final)


class _Gcs:
    """Packs and decodes as a GCS with sysid 250 (the tool's), so fields have their wire types."""

    def __init__(self):
        self.mav = M.MAVLink(None, srcSystem=250, srcComponent=190)

    def __call__(self, msg):
        return self.mav.decode(bytearray(msg.pack(self.mav)))


def step_table(vehicle_model, speed_ms: float = 1.5, rate_rads: float = math.radians(20.0),
               hold_s: float = 15.0, params: Optional[dict] = None) -> tuple[Rise, Rise]:
    """``(speed step, yaw-rate step)`` of a SITL vehicle running ``vehicle_model``."""
    gcs = _Gcs()
    v = RoverVehicle(sysid=1, home=(41.185, -8.705, 0.0), vehicle=vehicle_model, params=Params(params or {}))
    for mid in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        v.handle(gcs(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                                    1e6 / TELEMETRY_HZ, 0, 0, 0, 0, 0)), 0.0)
    v.handle(gcs(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)), 0.0)
    v.handle(gcs(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)),
             0.0)
    if not (v.armed and v.mode == GUIDED):
        raise RuntimeError("step_table: the vehicle did not arm in GUIDED")
    v.pop_outgoing()
    phases = []
    for speed, rate, duration in ((0.0, 0.0, 3.0), (speed_ms, 0.0, hold_s), (speed_ms, rate_rads, hold_s)):
        t0, samples = v.t, []
        for _ in range(int(round(duration / SETPOINT_PERIOD_S))):
            v.handle(gcs(M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0, speed, 0, 0, 0, 0, 0, 0, rate)), v.t)
            v.advance(v.t + SETPOINT_PERIOD_S)
            samples += _samples(gcs, v.pop_outgoing(), t0)
        phases.append(samples)
    speed_series = [(t, value) for t, kind, value in phases[1] if kind == "gs"]
    rate_series = [(t, abs(value)) for t, kind, value in phases[2] if kind == "rate"]
    return _rise(speed_series, hold_s), _rise(rate_series, hold_s)


def _samples(gcs: _Gcs, out: list, t0: float) -> list:
    """``(t from the step, 'gs' | 'rate', value)`` from the vehicle's telemetry, timed by time_boot_ms."""
    rows = []
    for m in out:
        m = gcs.mav.decode(bytearray(m.pack(M.MAVLink(None, srcSystem=1, srcComponent=1))))
        if m.get_type() == "GLOBAL_POSITION_INT":
            rows.append((m.time_boot_ms / 1000.0 - t0, "gs", math.hypot(m.vx, m.vy) / 100.0))
        elif m.get_type() == "ATTITUDE":
            rows.append((m.time_boot_ms / 1000.0 - t0, "rate", m.yawspeed))
    return rows
