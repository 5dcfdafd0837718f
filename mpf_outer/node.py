"""The outer-loop node's logic, pure: fed decoded MAVLink messages and the time,
asked for the messages to send (the shape of aioquic's connection object).

One node drives one vehicle. It

1. waits for the autopilot's HEARTBEAT (system ``vehicle_sysid``, component 1),
   a valid global position and the EKF origin (GPS_GLOBAL_ORIGIN: ArduPilot
   drops guided setpoints without one), requesting the telemetry it needs
   with MAV_CMD_SET_MESSAGE_INTERVAL;
2. waits for an operator to select GUIDED (the default), or with
   ``auto_engage`` sets GUIDED and arms itself, checking every COMMAND_ACK;
3. while the vehicle reports GUIDED (and armed) streams the controller's
   setpoints at the control rate; when the mode changes it stops within one
   control period, says so, and resets the controller's integrators before it
   resumes;
4. sends its own HEARTBEAT at 1 Hz (``MAV_TYPE_ONBOARD_CONTROLLER``,
   ``MAV_AUTOPILOT_INVALID``, component 191) and its path variable to its
   neighbours at 1 Hz, and feeds the neighbours' into the controller.

Target fixes (GLOBAL_POSITION_INT from ``target_sysid``) go to the target
estimator with the sender's stamp. Every time is the node's one clock ``t``
(simulation time in SITL, monotonic on hardware); it never reads a clock.
This is a first part of the node (issue 4): connection tasks, failsafes beyond
these and the CLI are still to come.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma
from .controller import CmpfController, TargetInput
from .errors import ConfigError
from .estimator import TargetEstimator

GUIDED_ROVER, LOITER_ROVER = 15, 5
STATE_CODES = {"wait_heartbeat": 0, "wait_position": 1, "wait_guided": 2, "engaged": 3}
NODE_COMPID = M.MAV_COMP_ID_ONBOARD_COMPUTER
STREAMS = ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1), (M.MAVLINK_MSG_ID_ATTITUDE, 0.1))


class StampMapper:
    """Maps a sender's timestamps onto the node's clock, de-jittered.

    The offset is the smallest ``t_rx - t_sent`` seen over the last ``window``
    messages: the least-delayed message is the best estimate of the clock
    offset, and network jitter only ever adds delay. A sender that restarts
    (its clock jumps back) is re-learnt within one window.
    """

    def __init__(self, window: int = 30):
        self._offsets = deque(maxlen=window)

    def __call__(self, t_sent: float, t_rx: float) -> float:
        self._offsets.append(t_rx - t_sent)
        return t_sent + min(self._offsets)


@dataclass(frozen=True)
class NodeConfig:
    vehicle_sysid: int
    target_sysid: int
    origin: tuple                          # the fleet's geodetic origin (lat, lon, alt)
    neighbours: tuple = ()                 # system ids of the neighbour vehicles' nodes
    control_rate_hz: float = 10.0
    neighbour_period_s: float = 1.0
    telemetry_timeout_s: float = 1.0       # own pose older than this: stop streaming
    auto_engage: bool = False
    command_retry_s: float = 1.0
    target_lost_action: str = "hold"       # "hold": zero-speed setpoints; "loiter": switch the vehicle to LOITER
    operator_period_s: float = 1.0         # NAMED_VALUE_FLOAT values for the ground station

    def __post_init__(self):
        if self.target_lost_action not in ("hold", "loiter"):
            raise ConfigError(f"node.target_lost_action: 'hold' or 'loiter', got {self.target_lost_action!r}")
        for name in ("control_rate_hz", "neighbour_period_s", "telemetry_timeout_s", "command_retry_s",
                     "operator_period_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"node.{name}: must be > 0, got {v!r}")
        if self.control_rate_hz < 2.0:
            raise ConfigError(f"node.control_rate_hz: must be >= 2 Hz, got {self.control_rate_hz}")


@dataclass
class NodeStats:
    setpoints_sent: int = 0
    setpoints_refused: int = 0             # NaN / out of limits: never sent
    poses: int = 0
    target_fixes: int = 0
    neighbour_messages: int = 0
    ignored: int = 0
    engagements: int = 0


@dataclass
class NodeCore:
    config: NodeConfig
    controller: CmpfController
    estimator: TargetEstimator = field(default_factory=TargetEstimator)

    def __post_init__(self):
        self.state = "wait_heartbeat"
        self.stats = NodeStats()
        self.vehicle_mode = None
        self.vehicle_armed = False
        self.has_origin = False
        self.pose = None                    # (t_rx, pos_ned, yaw)
        self._yaw = None
        self._out: list = []
        self._next_hb = 0.0
        self._next_ctrl = 0.0
        self._next_nb = 0.0
        self._streams_requested = False
        self._pending_cmd = None            # (command, params, t_sent)
        self.log: list = []                 # STATUSTEXT history, for tests and the operator log
        self.errors = deque(maxlen=2000)    # (t, ||e||) of the last setpoints, by the estimate
        self._target_clock = StampMapper()
        self.target_lost = False
        self._next_op = 0.0
        self.last_setpoint = None

    @property
    def next_due(self) -> float:
        """The next instant :meth:`poll` has something to do (the shell may sleep until then)."""
        return min(self._next_hb, self._next_ctrl if self.state == "engaged" else self._next_hb)

    # -- output ---------------------------------------------------------------
    def pop_outgoing(self) -> list:
        out, self._out = self._out, []
        return out

    def _say(self, text: str, severity=M.MAV_SEVERITY_INFO) -> None:
        self.log.append(text)
        self._out.append(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _set_state(self, state: str, why: str) -> None:
        if state != self.state:
            self.state = state
            self._say(f"mpf: {state}: {why}")

    def _command(self, command: int, *params, t: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._pending_cmd = (command, p, t)
        self._out.append(M.MAVLink_command_long_message(self.config.vehicle_sysid, 1, command, 0, *p))

    # -- input ----------------------------------------------------------------
    def handle(self, msg, t: float) -> None:
        src = msg.get_srcSystem()
        kind = msg.get_type()
        c = self.config
        if src == c.vehicle_sysid and msg.get_srcComponent() == 1:
            self._from_vehicle(kind, msg, t)
        elif src == c.target_sysid and kind == "GLOBAL_POSITION_INT":
            fix = ma.pose_from_global_position_int(msg, c.origin)
            if fix is not None:
                t_fix = self._target_clock(fix.t_s, t)      # the target's boot time -> our clock
                if self.estimator.update(t_fix, fix.pos_ned_m[:2], fix.heading_rad):
                    self.stats.target_fixes += 1
        elif src in c.neighbours and kind == "DEBUG_VECT":
            val = ma.neighbour_from_message(msg)
            if val is not None and self.controller.receive_neighbour(src, *val):
                self.stats.neighbour_messages += 1
        else:
            self.stats.ignored += 1

    def _from_vehicle(self, kind, msg, t) -> None:
        if kind == "HEARTBEAT":
            self.vehicle_mode = msg.custom_mode
            self.vehicle_armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.state == "wait_heartbeat":
                self._set_state("wait_position", "autopilot heard")
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.has_origin = True
        elif kind == "ATTITUDE":
            self._yaw = float(msg.yaw)
        elif kind == "GLOBAL_POSITION_INT":
            fix = ma.pose_from_global_position_int(msg, self.config.origin)
            if fix is not None and self._yaw is not None:
                self.pose = (t, fix.pos_ned_m[:2], self._yaw)
                self.stats.poses += 1
        elif kind == "COMMAND_ACK":
            if self._pending_cmd is not None and msg.command == self._pending_cmd[0]:
                if msg.result == M.MAV_RESULT_ACCEPTED:
                    self._pending_cmd = None
                else:
                    self._say(f"mpf: command {msg.command} refused ({msg.result})", M.MAV_SEVERITY_WARNING)
                    self._pending_cmd = None

    # -- time -------------------------------------------------------------------
    def poll(self, t: float) -> None:
        """Everything due at time ``t``: heartbeat, engage steps, setpoints, neighbour message."""
        c = self.config
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            self._out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, M.MAV_STATE_ACTIVE, 3))
        if self.state == "wait_heartbeat":
            return
        if not self._streams_requested:
            self._streams_requested = True
            for mid, iv in STREAMS:
                self._out.append(M.MAVLink_command_long_message(c.vehicle_sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                                0, mid, iv * 1e6, 0, 0, 0, 0, 0))
            self._out.append(M.MAVLink_command_long_message(c.vehicle_sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                            M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
        fresh = self.pose is not None and t - self.pose[0] <= c.telemetry_timeout_s
        if self.state == "wait_position":
            if fresh and self.has_origin:
                self._set_state("wait_guided", "position and EKF origin valid")
            return
        guided = self.vehicle_mode == GUIDED_ROVER and self.vehicle_armed
        if self.state in ("wait_guided", "engaged") and c.auto_engage and not guided and self._pending_cmd is None:
            if self.vehicle_mode != GUIDED_ROVER:
                self._command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED_ROVER, t=t)
            elif not self.vehicle_armed:
                self._command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, t=t)
        if self._pending_cmd is not None and t - self._pending_cmd[2] > c.command_retry_s:
            command, p, _ = self._pending_cmd
            self._command(command, *p, t=t)
        if not guided:
            if self.state == "engaged":
                self._set_state("wait_guided", f"vehicle left GUIDED (mode {self.vehicle_mode}); setpoints stopped")
                self.controller.reset()
            return
        if not fresh:
            if self.state == "engaged":
                self._set_state("wait_guided", "own telemetry stale; setpoints stopped")
            return
        if self.state != "engaged":
            self._set_state("engaged", "GUIDED and armed: streaming setpoints")
            self.stats.engagements += 1
            self._next_ctrl = t
        if t + 1e-9 >= self._next_ctrl:
            self._next_ctrl = max(self._next_ctrl + 1.0 / c.control_rate_hz, t)
            self._control(t)
        if t + 1e-9 >= self._next_op:
            self._next_op = t + c.operator_period_s
            t_ms = int(t * 1000) & 0xFFFFFFFF
            err = self.errors[-1][1] if self.errors else float("nan")
            for name, value in ((b"mpf_err", err), (b"mpf_gamma", self.controller.gamma),
                                (b"mpf_state", float(STATE_CODES[self.state]))):
                if math.isfinite(value):
                    self._out.append(M.MAVLink_named_value_float_message(t_ms, name, float(value)))
        if c.neighbours and t + 1e-9 >= self._next_nb:
            self._next_nb = t + c.neighbour_period_s
            self._out.append(ma.neighbour_message(self.controller.gamma, self.controller._gamma_dot, t))

    def _control(self, t: float) -> None:
        est = self.estimator.estimate(t)
        if (est is None) != self.target_lost:
            self.target_lost = est is None
            if self.target_lost:
                self._say(f"mpf: target lost: {self.config.target_lost_action}", M.MAV_SEVERITY_WARNING)
                if self.config.target_lost_action == "loiter":
                    self._command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER_ROVER, t=t)
                    return
            else:
                self._say("mpf: target back: following")
        target = None if est is None else TargetInput(est.pos_ned_m, est.yaw_rad, est.vel_ned_ms, est.yaw_rate_rads)
        _, pos, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        sp = self.controller.step(t, pos, np.array([[c, -s], [s, c]]), target)
        self.last_setpoint = sp
        if sp.e_body_m:
            self.errors.append((t, math.hypot(*sp.e_body_m)))
        try:
            msg = ma.rover_setpoint(sp.speed_ms, sp.yaw_rate_rads, int(t * 1000), self.config.vehicle_sysid,
                                    limits=self.controller.config.limits)
        except ma.SetpointError:
            self.stats.setpoints_refused += 1
            return
        self._out.append(msg)
        self.stats.setpoints_sent += 1
