"""A simulated vehicle that behaves like an ArduPilot Rover/Boat over MAVLink.

Pure, in the shape of aioquic's connection object: :class:`RoverVehicle` is
fed decoded MAVLink messages with the simulation time (:meth:`handle`), told
to advance its physics to a time (:meth:`advance`), and asked for the messages
it wants to send (:meth:`pop_outgoing`). It never reads a clock or touches a
socket; :mod:`sitl.server` is the UDP shell around it.

What it copies from ArduPilot Rover (``Rover/GCS_Mavlink.cpp``,
``Rover/mode_guided.cpp``, ``GCS_Common.cpp``):

* identity: component 1, HEARTBEAT at 1 Hz with ``MAV_TYPE_SURFACE_BOAT``
  (FRAME_CLASS 2) or ``GROUND_ROVER``, ``MAV_AUTOPILOT_ARDUPILOTMEGA``, Rover's
  custom-mode numbers and base-mode flags; starts in HOLD, disarmed;
* guided setpoints: ``SET_POSITION_TARGET_LOCAL_NED`` in LOCAL_NED,
  LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED with Rover's type-mask dispatch
  (a set x or y bit ignores the whole group; velocity + yaw rate -> speed
  sign(vx) min(|v|, WP_SPEED or CRUISE_SPEED) and turn rate; yaw rate alone turns in place;
  velocity alone -> heading follows the velocity; position -> drive there),
  ``SET_ATTITUDE_TARGET`` (body yaw rate, thrust as a fraction of that speed);
  silently dropped outside GUIDED or before the EKF origin exists; after
  ``GUID_TIMEOUT`` s without a setpoint "target not received last 3.0 secs,
  stopping" and the boat holds position (a rover stops);
* commands with COMMAND_ACK: ARM_DISARM (force 2989 / 21196), DO_SET_MODE,
  SET_MESSAGE_INTERVAL (per message; 0 default, -1 off), GET_MESSAGE_INTERVAL,
  REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION, and
  UNSUPPORTED for the rest; the SET_MODE message; REQUEST_DATA_STREAM;
  parameters; an empty mission; TIMESYNC.

Departures, ours: STATUSTEXT also on a successful mode change ("Mode GUIDED"),
which ArduPilot only shows in the heartbeat; setpoints while disarmed are
counted and not applied (ArduPilot accepts them and its motors output nothing,
the same on the water); default stream rates are those MAVProxy asks of
ArduPilot SITL (4 Hz position and attitude, 1 Hz status), not SRx_ = 1.

Parameters (:mod:`sitl.params`) act on the vehicle as their table says: the
ATC_* limits shape the model the physics runs (:func:`autopilot_model`,
recomputed on every PARAM_SET), WP_SPEED / CRUISE_SPEED limit guided speed,
WP_RADIUS ends a guided position target, ATC_STR_ANG_P steers to a heading,
FS_ACTION picks the GCS failsafe's mode, ARMING_CHECK = 0 drops the pre-arm
checks, SR0_* set the stream groups' rates.

All times are simulation seconds; ``time_boot_ms`` and TIMESYNC use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mpf_outer.geometry import wrap_pi

from . import boat
from . import model as vm
from .environment import ConstantCurrent, NoCurrent
from .geodesy import LocalGeodetic
from .navigation import NavConfig, Navigation
from .params import SR0_GROUPS, Params

# Rover's Mode::Number
MANUAL, ACRO, STEERING, HOLD, LOITER, FOLLOW, SIMPLE, AUTO, RTL, SMART_RTL, GUIDED = 0, 1, 3, 4, 5, 6, 7, 10, 11, 12, 15
MODE_NAMES = {MANUAL: "MANUAL", ACRO: "ACRO", STEERING: "STEERING", HOLD: "HOLD", LOITER: "LOITER",
              AUTO: "AUTO", RTL: "RTL", SMART_RTL: "SMART_RTL", GUIDED: "GUIDED"}
_MANUAL_INPUT = (MANUAL, ACRO, STEERING)
_AUTOPILOT_MODES = (AUTO, GUIDED, LOITER, RTL, SMART_RTL)

# SET_POSITION_TARGET type mask groups as Rover/defines.h tests them
POS_IGNORE, VEL_IGNORE, ACC_IGNORE = 0b11, 0b11 << 3, 0b11 << 6
YAW_IGNORE, YAW_RATE_IGNORE = 1 << 10, 1 << 11
_ACCEPTED_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                    mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)

# Honest capabilities: what this SITL really implements.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

# Default stream intervals (s) and REQUEST_DATA_STREAM groups
M = mavlink
DEFAULT_INTERVALS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.25, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.25,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.25, M.MAVLINK_MSG_ID_VFR_HUD: 0.25, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME,),
}
_REQUESTABLE = set(DEFAULT_INTERVALS) | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, M.MAVLINK_MSG_ID_HOME_POSITION,
                                         M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN}

SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS)
PHYSICS_STEP_S = 0.05
UNIX_EPOCH_AT_BOOT_S = 1_700_000_000.0  # SYSTEM_TIME's wall date, in simulation time (ours)


FS_ACTION_MODES = {1: RTL, 2: HOLD, 3: SMART_RTL, 4: SMART_RTL}
"""The mode each FS_ACTION enters (0: none). SmartRTL always has a path home here (ours drives
straight there, as RTL), so 3 and 4 never fall back to RTL / HOLD."""


def _atc_limit(own: float, atc: float) -> float:
    """``own`` capped by an ATC_* limit; an ATC_* value <= 0 disables the limit, as in ArduPilot."""
    return min(own, atc) if atc > 0.0 else own


def autopilot_model(cfg, params: Params):
    """The model ``cfg`` under the autopilot's parameters.

    The ``ardupilot_boat`` model (:class:`sitl.boat.BoatConfig`) runs Rover's controllers, so the
    ATC_* and CRUISE_* parameters become its gains and limits (:func:`sitl.boat.with_params`).

    The lag model has no setpoint shaper of its own, so ATC_STR_RAT_MAX, ATC_STR_ACC_MAX,
    ATC_ACCEL_MAX and ATC_DECEL_MAX (0: ATC_ACCEL_MAX) cap its turn-rate, angular-acceleration,
    acceleration and deceleration limits. ArduPilot's defaults lie above the default model's own
    limits, so at defaults this returns the same vehicle."""
    if isinstance(cfg, boat.BoatConfig):
        return boat.with_params(cfg, params)
    accel = params["ATC_ACCEL_MAX"]
    decel = params["ATC_DECEL_MAX"] if params["ATC_DECEL_MAX"] > 0.0 else accel
    own_decel = cfg.decel_max_mss if cfg.decel_max_mss > 0.0 else cfg.accel_max_mss
    return replace(
        cfg,
        rate_max_rads=_atc_limit(cfg.rate_max_rads, math.radians(params["ATC_STR_RAT_MAX"])),
        ang_accel_max_radss=_atc_limit(cfg.ang_accel_max_radss, math.radians(params["ATC_STR_ACC_MAX"])),
        accel_max_mss=_atc_limit(cfg.accel_max_mss, accel),
        decel_max_mss=_atc_limit(own_decel, decel),
    )


@dataclass
class Counters:
    setpoints_applied: int = 0
    setpoints_not_guided: int = 0
    setpoints_no_origin: int = 0
    setpoints_disarmed: int = 0
    setpoints_bad_frame: int = 0
    setpoints_unsupported_mask: int = 0
    setpoints_non_finite: int = 0
    wrong_target: int = 0
    unhandled: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    guided_timeouts: int = 0


@dataclass
class _Guided:
    submode: str = "stop"          # stop | loiter | heading_speed | turn_rate_speed | wp
    speed_ms: float = 0.0
    heading_rad: float = 0.0
    turn_rate_rads: float = 0.0
    target_ned_m: tuple = (0.0, 0.0)
    last_setpoint_t: float | None = None


@dataclass
class StartPose:
    north_m: float = 0.0
    east_m: float = 0.0
    yaw_rad: float = 0.0


@dataclass
class RoverVehicle:
    """One simulated Rover/Boat: physics, modes, guided control, parameters and telemetry."""

    sysid: int
    home: tuple                      # (lat_deg, lon_deg, alt_m); the EKF origin once the GPS has a fix
    start: StartPose = field(default_factory=StartPose)
    vehicle: vm.VehicleConfig = field(default_factory=vm.VehicleConfig)
    current: object = field(default_factory=NoCurrent)
    params: Params = None
    rng: np.random.Generator = None
    log: list = None                 # when a list, (t, speed, yaw_rate, cmd_speed, cmd_rate) rows are appended
    navigation: NavConfig | None = None   # its navigation's errors (sitl.navigation); None: the truth
    nav_rng: np.random.Generator = None   # their generator (default: seeded from the sysid)
    yaw_disturbance: object = None        # ``yaw_rate(t, pos)`` added to the yaw rate (waves), or None
    stream_phase: float = 0.0             # each stream runs this fraction of its period late (0 <= x < 1):
    #                                       independent autopilots' telemetry is not in step (sitl.server)

    def __post_init__(self):
        if self.params is None:
            self.params = Params()
        self.params.set("SYSID_THISMAV", self.sysid)
        self.model = autopilot_model(self.vehicle, self.params)  # what the physics runs
        if self.rng is None:
            self.rng = np.random.default_rng(self.sysid)
        self.t = 0.0
        self.mode = HOLD
        self.armed = False
        self.state = vm.VehicleState.start(2, np.array([self.start.north_m, self.start.east_m]), self.start.yaw_rad)
        self.guided = _Guided()
        self.hold_ned_m = (self.start.north_m, self.start.east_m)
        self.counters = Counters()
        self.intervals = dict(DEFAULT_INTERVALS)
        self._next_due = {mid: self._phased(0.0, iv) for mid, iv in self.intervals.items()}
        self._due = -math.inf               # next_due, as worked out at the end of the last advance
        self._out: list = []
        self._origin_announced = False
        self._cmd = (0.0, 0.0)
        self._geo = LocalGeodetic(self.home)
        self.failsafe = False
        self._gcs_seen_t = None
        self._boot_t = 0.0                  # simulation time the autopilot (last) booted
        self.reboots = 0
        self._nav = None
        if self.navigation is not None:
            rng = self.nav_rng if self.nav_rng is not None else np.random.default_rng((self.sysid, 3))
            self._nav = Navigation(self.navigation, rng)
            self._record_truth()

    @property
    def boot_s(self) -> float:
        """Time since boot: ``time_boot_ms`` and TIMESYNC run on it (and restart with a reboot)."""
        return self.t - self._boot_t

    @property
    def rebooting(self) -> bool:
        return self.t < self._boot_t

    def reboot(self, down_s: float = 3.0) -> None:
        """The autopilot restarts now, ``down_s`` silent (outputs off, the hull coasts), then boots as at
        power-on: HOLD, disarmed, default streams, the EKF origin again after ``SIM_GPS_DELAY``, its boot
        clock from zero. The boat stays where the sea has put it."""
        self.reboots += 1
        self._due = -math.inf
        self._boot_t = self.t + down_s
        self.mode, self.armed, self.failsafe = HOLD, False, False
        self.guided = _Guided()
        self.hold_ned_m = tuple(self.state.pos_ned_m.tolist())
        self.intervals = dict(DEFAULT_INTERVALS)
        self._next_due = {mid: self._phased(self._boot_t, iv) for mid, iv in self.intervals.items()}
        self._due = -math.inf
        self._origin_announced = False
        self._gcs_seen_t = None
        self._out.clear()

    # -- identity ------------------------------------------------------------
    @property
    def is_boat(self) -> bool:
        return self.params["FRAME_CLASS"] == 2

    @property
    def has_origin(self) -> bool:
        return self.boot_s >= self.params["SIM_GPS_DELAY"]

    def base_mode(self) -> int:
        b = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in _MANUAL_INPUT:
            b |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in _AUTOPILOT_MODES:
            b |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            b |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def system_status(self) -> int:
        if self.failsafe:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_STANDBY if self.mode == HOLD else M.MAV_STATE_ACTIVE

    # -- output --------------------------------------------------------------
    def pop_outgoing(self) -> list:
        out, self._out = self._out, []
        return out

    def _send(self, msg) -> None:
        self._out.append(msg)

    def statustext(self, severity: int, text: str) -> None:
        self._send(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    # -- time ----------------------------------------------------------------
    def _phased(self, t: float, interval_s: float) -> float:
        """When a stream of ``interval_s`` started at ``t`` sends first: at once, or with a
        :attr:`stream_phase`, at the next instant of its phase (``stream_phase x interval`` past a
        multiple of the interval), so that vehicles of different phases never send together."""
        if not self.stream_phase:
            return t
        return t + (self.stream_phase * interval_s - t) % interval_s

    def set_stream_phase(self, phase: float) -> None:
        """Run every stream ``phase`` (0 <= phase < 1) of its period out of step with phase 0."""
        self.stream_phase = float(phase) % 1.0
        self._next_due = {mid: self._phased(self.t, iv) for mid, iv in self.intervals.items()}
        self._due = -math.inf

    @property
    def next_due(self) -> float:
        """The simulation time by which :meth:`advance` has something to do (a telemetry message, a
        physics step); a shell may leave the vehicle alone until then. Anything handled makes it now."""
        return self._due

    def _work_out_due(self) -> None:
        due = self.t + PHYSICS_STEP_S
        for mid in self.intervals:
            d = self._next_due.get(mid, self.t)
            if d < due:
                due = d
        self._due = due

    def advance(self, t: float) -> None:
        """Run physics, timeouts and telemetry up to simulation time ``t``."""
        while self.t < t - 1e-12:
            # step to the next due message at the latest, so telemetry carries its own instant
            next_due = min((d for mid, d in self._next_due.items() if mid in self.intervals), default=t)
            h = min(PHYSICS_STEP_S, t - self.t, max(next_due - self.t, 1e-3))
            self._check_guided_timeout()
            self._check_gcs_failsafe()
            speed, rate = (0.0, 0.0) if self.rebooting else self._actuator_command()
            self._cmd = (speed, rate)
            cur = self.current.velocity_ned(self.t, self.state.pos_ned_m)
            yd = None if self.yaw_disturbance is None else self.yaw_disturbance.yaw_rate(self.t, self.state.pos_ned_m)
            self.state = vm.step(self.state, self.model, speed, rate, h, current_ned_ms=cur, rate_disturbance_rads=yd)
            self.t += h
            if self._nav is not None:
                self._record_truth()
            if self.log is not None:
                self.log.append((self.t, self.state.speed_ms, float(self.state.rates_rads[0]), speed, rate))
            if self.rebooting:
                continue
            if self.has_origin and not self._origin_announced:
                self._origin_announced = True
                self._send(self._gps_global_origin())
                self._send(self._home_position())
            self._telemetry()
        self._work_out_due()

    def _check_guided_timeout(self) -> None:
        g = self.guided
        if self.mode != GUIDED or g.submode not in ("heading_speed", "turn_rate_speed") or g.last_setpoint_t is None:
            return
        timeout = max(self.params["GUID_TIMEOUT"], 0.1)
        if self.t - g.last_setpoint_t > timeout:
            self.counters.guided_timeouts += 1
            self.statustext(M.MAV_SEVERITY_WARNING, f"target not received last {timeout:.1f} secs, stopping")
            self._enter_stop()

    def _check_gcs_failsafe(self) -> None:
        """ArduPilot's GCS failsafe (FS_GCS_ENABLE): heartbeats from SYSID_MYGCS stop -> HOLD."""
        if not self.params["FS_GCS_ENABLE"] or self._gcs_seen_t is None or self.failsafe:
            return
        if self.t - self._gcs_seen_t > self.params["FS_GCS_TIMEOUT"] and self.mode not in (HOLD,):
            self.failsafe = True
            self.statustext(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
            action = FS_ACTION_MODES.get(int(self.params["FS_ACTION"]))
            if action is not None:
                self.set_mode(action)

    def _enter_stop(self) -> None:
        """What GUIDED does with no target: a boat holds position, a rover stops."""
        g = self.guided
        g.last_setpoint_t = None
        if self.is_boat:
            g.submode = "loiter"
            self.hold_ned_m = tuple(self.state.pos_ned_m.tolist())
        else:
            g.submode = "stop"

    def _actuator_command(self) -> tuple[float, float]:
        """Speed and turn-rate demands of the current mode, for the inner loop of the model."""
        if not self.armed:
            return 0.0, 0.0
        if self.mode == GUIDED:
            g = self.guided
            if g.submode == "turn_rate_speed":
                return g.speed_ms, g.turn_rate_rads
            if g.submode == "heading_speed":
                return g.speed_ms, self._steer_to_heading(g.heading_rad)
            if g.submode == "wp":
                return self._drive_to(g.target_ned_m, self.wp_speed_ms, arrive=True)
            if g.submode == "loiter":
                return self._drive_to(self.hold_ned_m, self.wp_speed_ms)
            return 0.0, 0.0
        if self.mode == LOITER:
            return self._drive_to(self.hold_ned_m, self.wp_speed_ms)
        if self.mode in (RTL, SMART_RTL):
            return self._drive_to((0.0, 0.0), self.wp_speed_ms)
        return 0.0, 0.0  # HOLD, and the manual modes with no RC input

    @property
    def wp_speed_ms(self) -> float:
        """The guided speed limit: WP_SPEED, or CRUISE_SPEED when WP_SPEED is 0 (as AR_WPNav)."""
        wp = self.params["WP_SPEED"]
        return wp if wp > 0.0 else self.params["CRUISE_SPEED"]

    def _steer_to_heading(self, heading_rad: float) -> float:
        """Rover's heading controller: turn rate ATC_STR_ANG_P times the heading error, limited."""
        rmax = self.model.rate_max_rads
        gain = self.params["ATC_STR_ANG_P"]
        return min(max(gain * wrap_pi(heading_rad - self.state.yaw_rad), -rmax), rmax)

    def _drive_to(self, ned, speed_max: float, arrive: bool = False) -> tuple[float, float]:
        dn, de = ned[0] - self.state.pos_ned_m[0], ned[1] - self.state.pos_ned_m[1]
        dist = math.hypot(dn, de)
        if dist < self.params["WP_RADIUS" if arrive else "LOIT_RADIUS"]:
            if arrive:
                self._send(M.MAVLink_mission_item_reached_message(0))
                self._enter_stop()
            return 0.0, 0.0
        bearing = math.atan2(de, dn)
        err = wrap_pi(bearing - self.state.yaw_rad)
        speed = min(speed_max, 0.5 * dist) * max(0.0, math.cos(err))
        return speed, self._steer_to_heading(bearing)

    # -- input ---------------------------------------------------------------
    def handle(self, msg, t: float) -> None:
        """One decoded message from a peer, at simulation time ``t``."""
        self._due = -math.inf               # (it may change the streams: worked out again at the next advance)
        if self.rebooting:
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.sysid):
            self.counters.wrong_target += 1
            return
        handler = getattr(self, "_on_" + msg.get_type().lower(), None)
        if handler is None:
            self.counters.unhandled += 1
            return
        handler(msg, t)

    def _on_heartbeat(self, msg, t):
        if msg.get_srcSystem() == int(self.params["SYSID_MYGCS"]):
            self._gcs_seen_t = t
            if self.failsafe:
                self.failsafe = False
                self.statustext(M.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")

    def _on_set_mode(self, msg, t):
        if msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.set_mode(int(msg.custom_mode))

    def set_mode(self, mode: int) -> bool:
        self._due = -math.inf
        if mode not in MODE_NAMES:
            self.statustext(M.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return False
        if mode == AUTO:
            self.statustext(M.MAV_SEVERITY_WARNING, "Flight mode change failed")  # no mission to run
            return False
        if mode == self.mode:
            return True
        self.mode = mode
        if mode == GUIDED:
            self._enter_stop()
        elif mode == LOITER:
            self.hold_ned_m = tuple(self.state.pos_ned_m.tolist())
        self.statustext(M.MAV_SEVERITY_INFO, f"Mode {MODE_NAMES[mode]}")
        self._send(self._heartbeat())
        return True

    def _on_command_long(self, msg, t):
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7])

    def _on_command_int(self, msg, t):
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])

    def _command(self, msg, p) -> None:
        self.counters.commands += 1
        cmd = msg.command
        result = M.MAV_RESULT_UNSUPPORTED
        follow_up = []
        if any(not math.isfinite(float(x)) for x in p[:4]):
            result = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(p[0], p[1])
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = M.MAV_RESULT_ACCEPTED if self.set_mode(int(p[1])) else M.MAV_RESULT_FAILED
            else:
                result = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1]) if p[2] == 0 else M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = self.intervals.get(mid)
            follow_up.append(M.MAVLink_message_interval_message(mid, -1 if iv is None else int(iv * 1e6)))
            result = M.MAV_RESULT_ACCEPTED
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            if mid in _REQUESTABLE:
                m = self._message(mid)
                follow_up += [m] if m is not None else []
                result = M.MAV_RESULT_ACCEPTED
            else:
                result = M.MAV_RESULT_FAILED
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if int(p[0]) == 1:
                follow_up.append(self._autopilot_version())
                result = M.MAV_RESULT_ACCEPTED
            else:
                result = M.MAV_RESULT_FAILED
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            if self.has_origin:
                follow_up += [self._home_position(), self._gps_global_origin()]
                result = M.MAV_RESULT_ACCEPTED
            else:
                result = M.MAV_RESULT_FAILED
        if result == M.MAV_RESULT_UNSUPPORTED:
            self.counters.commands_unsupported += 1
        self._send(M.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for m in follow_up:
            self._send(m)

    def _arm_disarm(self, p1: float, p2: float) -> int:
        force = int(p2) in (2989, 21196)
        if p1 == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not force:
                if self.mode in (RTL, SMART_RTL):
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                    return M.MAV_RESULT_FAILED
                if not self.has_origin and self.params["ARMING_CHECK"] != 0:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                    return M.MAV_RESULT_FAILED
            self.armed = True
            self.statustext(M.MAV_SEVERITY_INFO, "Throttle armed")
            return M.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if self.armed:
                self.armed = False
                self.statustext(M.MAV_SEVERITY_INFO, "Throttle disarmed")
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _set_interval(self, mid: int, interval_us: float) -> int:
        if mid not in DEFAULT_INTERVALS and mid not in _REQUESTABLE:
            self.statustext(M.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({mid})")
            return M.MAV_RESULT_DENIED
        if interval_us == 0:
            iv = DEFAULT_INTERVALS.get(mid)
        elif interval_us < 0:
            iv = None
        else:
            iv = min(max(interval_us * 1e-6, 0.001), 60.0)
        if iv is None:
            self.intervals.pop(mid, None)
        else:
            self.intervals[mid] = iv
            self._next_due[mid] = self._phased(self.t, iv)
        return M.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg, t):
        ids = STREAM_GROUPS.get(msg.req_stream_id)
        if msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
            ids = tuple(i for g in STREAM_GROUPS.values() for i in g)
        if ids is None or msg.start_stop not in (0, 1):
            return
        rate_hz = 0 if msg.start_stop == 0 else msg.req_message_rate
        for name, stream in SR0_GROUPS.items():  # ArduPilot stores the rate in SRn_ as well
            if stream == msg.req_stream_id or msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
                self.params.set(name, rate_hz)
        for mid in ids:
            if msg.start_stop == 0 or msg.req_message_rate == 0:
                self.intervals.pop(mid, None)
            else:
                self.intervals[mid] = 1.0 / msg.req_message_rate
                self._next_due[mid] = self._phased(self.t, self.intervals[mid])

    # -- guided setpoints ----------------------------------------------------
    def _setpoint_allowed(self, values) -> bool:
        c = self.counters
        if self.mode != GUIDED:
            c.setpoints_not_guided += 1
            return False
        if not self.has_origin:
            c.setpoints_no_origin += 1
            return False
        if not all(math.isfinite(float(v)) for v in values):
            c.setpoints_non_finite += 1
            return False
        if not self.armed:
            c.setpoints_disarmed += 1
            return False
        return True

    def _on_set_position_target_local_ned(self, msg, t):
        m = msg.type_mask
        if not self._setpoint_allowed((msg.x, msg.y, msg.vx, msg.vy, msg.yaw, msg.yaw_rate)):
            return
        if msg.coordinate_frame not in _ACCEPTED_FRAMES:
            self.counters.setpoints_bad_frame += 1
            return
        pos_ign, vel_ign, acc_ign = bool(m & POS_IGNORE), bool(m & VEL_IGNORE), bool(m & ACC_IGNORE)
        yaw_ign, rate_ign = bool(m & YAW_IGNORE), bool(m & YAW_RATE_IGNORE)
        body = msg.coordinate_frame in _BODY_FRAMES
        yaw_now = self.state.yaw_rad
        g = self.guided
        speed = min(math.hypot(msg.vx, msg.vy), self.wp_speed_ms)
        vel_heading = math.atan2(msg.vy, msg.vx) + (yaw_now if body else 0.0)
        heading = msg.yaw + (yaw_now if body else 0.0)
        direction = -1.0 if (not vel_ign and (not yaw_ign or not rate_ign) and msg.vx < 0) else 1.0
        if not pos_ign:
            if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED:
                target = (msg.x, msg.y)
            elif body:
                c, s = math.cos(yaw_now), math.sin(yaw_now)
                p = self.state.pos_ned_m
                target = (p[0] + c * msg.x - s * msg.y, p[1] + s * msg.x + c * msg.y)
            else:
                p = self.state.pos_ned_m
                target = (p[0] + msg.x, p[1] + msg.y)
            g.submode, g.target_ned_m = "wp", target
        elif not vel_ign and acc_ign and yaw_ign and rate_ign:
            g.submode, g.heading_rad, g.speed_ms = "heading_speed", vel_heading, speed
        elif not vel_ign and acc_ign and yaw_ign and not rate_ign:
            g.submode, g.turn_rate_rads, g.speed_ms = "turn_rate_speed", msg.yaw_rate, direction * speed
        elif not vel_ign and acc_ign and not yaw_ign and rate_ign:
            g.submode, g.heading_rad, g.speed_ms = "heading_speed", heading, direction * speed
        elif vel_ign and acc_ign and not yaw_ign and rate_ign:
            g.submode, g.heading_rad, g.speed_ms = "heading_speed", heading, 0.0
        elif vel_ign and acc_ign and yaw_ign and not rate_ign:
            g.submode, g.turn_rate_rads, g.speed_ms = "turn_rate_speed", msg.yaw_rate, 0.0
        else:
            self.counters.setpoints_unsupported_mask += 1
            return
        g.last_setpoint_t = t
        self.counters.setpoints_applied += 1

    def _on_set_attitude_target(self, msg, t):
        if msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            self.counters.setpoints_unsupported_mask += 1
            return
        if not self._setpoint_allowed((msg.thrust, msg.body_yaw_rate, *msg.q)):
            return
        g = self.guided
        speed = self.wp_speed_ms * min(max(msg.thrust, -1.0), 1.0)
        if msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            w, x, y, z = msg.q
            g.submode, g.heading_rad = "heading_speed", math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        else:
            g.submode, g.turn_rate_rads = "turn_rate_speed", msg.body_yaw_rate
        g.speed_ms = speed
        g.last_setpoint_t = t
        self.counters.setpoints_applied += 1

    # -- parameters, mission, timesync -------------------------------------------
    def _param_value(self, name: str, index: int):
        spec = self.params.spec(name)
        return M.MAVLink_param_value_message(name.encode(), self.params[name], spec.ptype, len(self.params), index)

    def _on_param_request_list(self, msg, t):
        for k, name in enumerate(self.params.names()):
            self._send(self._param_value(name, k))

    def _on_param_request_read(self, msg, t):
        names = self.params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send(self._param_value(names[msg.param_index], msg.param_index))
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name in names:
            self._send(self._param_value(name, 65535))

    def _on_param_set(self, msg, t):
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if not self.params.set(name, msg.param_value):
            return
        if name == "SYSID_THISMAV":
            self.sysid = int(self.params[name])
        if name in ("SIM_CURR_SPD", "SIM_CURR_DIR"):
            spd, d = self.params["SIM_CURR_SPD"], math.radians(self.params["SIM_CURR_DIR"])
            self.current = ConstantCurrent((spd * math.cos(d), spd * math.sin(d)))
        if name in SR0_GROUPS:
            self._set_stream_rate(SR0_GROUPS[name], self.params[name])
        self.model = autopilot_model(self.vehicle, self.params)
        self._send(self._param_value(name, 65535))

    def _set_stream_rate(self, stream: int, rate_hz: float) -> None:
        """One stream group at ``rate_hz`` (0: off), as REQUEST_DATA_STREAM sets it."""
        for mid in STREAM_GROUPS[stream]:
            if rate_hz <= 0.0:
                self.intervals.pop(mid, None)
            else:
                self.intervals[mid] = 1.0 / rate_hz
                self._next_due[mid] = self._phased(self.t, self.intervals[mid])

    def _on_mission_request_list(self, msg, t):
        self._send(M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                   getattr(msg, "mission_type", 0)))

    def _on_mission_count(self, msg, t):
        result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_NO_SPACE
        self._send(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                 getattr(msg, "mission_type", 0)))

    def _on_mission_clear_all(self, msg, t):
        self._send(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                 M.MAV_MISSION_ACCEPTED, getattr(msg, "mission_type", 0)))

    def _on_timesync(self, msg, t):
        if msg.tc1 == 0:
            self._send(M.MAVLink_timesync_message(int(round(self.boot_s * 1e9)), msg.ts1))

    # -- telemetry ---------------------------------------------------------------
    def _telemetry(self) -> None:
        for mid, iv in self.intervals.items():
            due = self._next_due.get(mid, self.t)
            if self.t + 1e-9 >= due:
                m = self._message(mid)
                if m is not None:
                    self._send(m)
                # keep the phase; after a long stall, skip rather than burst
                self._next_due[mid] = due + iv if due + iv > self.t else self.t + iv

    def _geodetic(self, north: float, east: float):
        return self._geo.geodetic(north, east)

    def _reported_ned(self):
        p = self.state.pos_ned_m if self._nav is None else self._nav.solution(self.t).pos_ned_m
        sigma = self.params["SIM_GPS_NOISE"]
        if sigma > 0.0:
            n = self.rng.normal(0.0, sigma, 2)
            return float(p[0] + n[0]), float(p[1] + n[1])
        return float(p[0]), float(p[1])

    def _record_truth(self) -> None:
        """The truth the navigation reports late: position, yaw, and ground velocity and yaw rate with it."""
        vn, ve = self._ground_velocity()
        self._nav.record(self.t, self.state.pos_ned_m, self.state.yaw_rad, (vn, ve, float(self.state.rates_rads[0])))

    def _pose(self):
        """``(yaw, yaw_rate, (vn, ve))`` as the telemetry reports them now: the truth, or the navigation's
        solution of this instant (every message of one instant the same solution)."""
        if self._nav is None:
            return wrap_pi(self.state.yaw_rad), float(self.state.rates_rads[0]), self._ground_velocity()
        sol = self._nav.solution(self.t)
        return sol.yaw_rad, float(sol.extra[2]), (float(sol.extra[0]), float(sol.extra[1]))

    def _ground_velocity(self):
        s = self.state
        v = s.R[:, 0] * s.speed_ms + self.current.velocity_ned(self.t, s.pos_ned_m)[:2]
        if s.sway_ms != 0.0:  # a model with sway (sitl.boat) slips sideways in turns
            v = v + s.R[:, 1] * s.sway_ms
        return float(v[0]), float(v[1])

    def _message(self, mid: int):
        t_ms = int(self.boot_s * 1000) & 0xFFFFFFFF
        s = self.state
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS if self.has_origin else SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS
            prearm = M.MAV_SYS_STATUS_PREARM_CHECK if self.has_origin else 0
            return M.MAVLink_sys_status_message(SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK,
                                                SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK, health | prearm,
                                                200, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_position() if self.has_origin else None
        if mid == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return self._gps_global_origin() if self.has_origin else None
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return M.MAVLink_system_time_message(int((UNIX_EPOCH_AT_BOOT_S + self.t) * 1e6), t_ms)
        yaw, yaw_rate, (vn, ve) = self._pose()     # (the navigation's solution only for what reports it)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            return M.MAVLink_attitude_message(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)
        gs = math.hypot(vn, ve)
        if mid == M.MAVLINK_MSG_ID_VFR_HUD:
            return M.MAVLink_vfr_hud_message(s.speed_ms, gs, int(math.degrees(yaw) % 360),
                                             self._throttle_pct(),
                                             float(self.home[2]), 0.0)
        if not self.has_origin:
            if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
                return M.MAVLink_gps_raw_int_message(int(self.t * 1e6), M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                     65535, 65535, 65535, 65535, 0)
            return None
        n, e = self._reported_ned()
        lat, lon, alt = self._geodetic(n, e)
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return M.MAVLink_global_position_int_message(
                t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0,
                int(round(vn * 100)), int(round(ve * 100)), 0, int(round(math.degrees(yaw) * 100)) % 36000)
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return M.MAVLink_local_position_ned_message(t_ms, n, e, 0.0, vn, ve, 0.0)
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if gs > 0.05 else 65535
            return M.MAVLink_gps_raw_int_message(int(self.t * 1e6), M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                                 int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120,
                                                 int(round(gs * 100)), cog, 12)
        return None

    def _throttle_pct(self) -> int:
        """VFR_HUD's throttle: the boat model's own output; for the lag model, which has none, the
        speed demand as a share of its top speed."""
        inner = self.state.inner
        if len(inner) == 9:
            return int(round(100 * inner[7]))
        return int(round(100 * self._cmd[0] / self.model.speed_max_ms))

    def _heartbeat(self):
        mav_type = M.MAV_TYPE_SURFACE_BOAT if self.is_boat else M.MAV_TYPE_GROUND_ROVER
        return M.MAVLink_heartbeat_message(mav_type, M.MAV_AUTOPILOT_ARDUPILOTMEGA, self.base_mode(), self.mode,
                                           self.system_status(), 3)

    def _autopilot_version(self):
        version = (4 << 24) | (6 << 16) | (0 << 8) | 255  # reports like Rover 4.6.0 official
        return M.MAVLink_autopilot_version_message(CAPABILITIES, version, 0, 0, 0, b"\0" * 8, b"\0" * 8,
                                                   b"\0" * 8, 0, 0, 0x10000 + self.sysid)

    def _home_position(self):
        lat, lon, alt = self.home
        return M.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                               0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _gps_global_origin(self):
        lat, lon, alt = self.home
        return M.MAVLink_gps_global_origin_message(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                   int(round(alt * 1000)))
