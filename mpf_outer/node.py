"""The outer-loop node's logic, pure: fed decoded MAVLink messages and the time,
asked for the messages to send (the shape of aioquic's connection object).

One node drives one vehicle. It

1. waits for the autopilot's HEARTBEAT (system ``vehicle_sysid``, component 1),
   picks the autopilot profile from it (or uses the configured one), requests
   the telemetry it needs with MAV_CMD_SET_MESSAGE_INTERVAL (checking each
   ACK, falling back to REQUEST_DATA_STREAM), and waits for a valid global
   position and the EKF origin (GPS_GLOBAL_ORIGIN: ArduPilot drops guided
   setpoints without one);
2. waits for an operator to select the profile's guided mode (the default), or
   with ``auto_engage`` sets it and arms itself, checking every COMMAND_ACK
   (once: after an operator takes the vehicle to another mode the node waits
   for the operator to hand it back, and engages by itself again only after
   the autopilot restarts);
3. while the vehicle reports that mode (and armed) runs the controller on each
   new pose, at most at the control rate and at least at it while poses come
   more slowly, and streams the setpoints; when the mode changes it stops
   within one control period, says so, and resets the controller's integrators
   before it resumes;
4. sends its own HEARTBEAT at 1 Hz (``MAV_TYPE_ONBOARD_CONTROLLER``,
   ``MAV_AUTOPILOT_INVALID``, component 191), its path variable to its
   neighbours at ``neighbour_period_s`` stamped in the fleet's time base, and a
   few NAMED_VALUE_FLOAT values for the ground station.

Failsafes: an invalid target estimate (silent, or implausibly fast) -> hold
(zero-speed setpoints) or loiter (the profile's hold mode, by command); own
telemetry stale -> no setpoints (the autopilot's own guided timeout stops the
vehicle); another fleet vehicle closer than ``slow_separation_m`` ahead ->
slower, closer than ``min_separation_m`` -> stopped, until the separation is
back; a setpoint that would be non-finite or out of limits is never sent; a
vehicle that does not do what it is told is reported.

Time. ``t`` is the node's one clock (simulation time in SITL, monotonic on
hardware); the node never reads a clock. Stamps that cross vehicles are in the
fleet's time base, the Unix time of the vehicles' SYSTEM_TIME (GPS time on real
vehicles, simulation time in the SITL): a neighbour's stamp is mapped onto this
node's clock through this node's own vehicle's SYSTEM_TIME offset. The target's
stamps (its boot time) are mapped by the least-delay offset of its fixes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma
from .controller import CmpfController, TargetInput
from .errors import ConfigError
from .estimator import TargetEstimator
from .latency import PosePredictor, TimeSync
from .nodeparts import (CommandQueue, EffectCheck, Pose, SeparationGuard, StampMapper, TargetWatch,
                        VehicleClock)
from .profiles import PROFILES, Profile, clamp_heading, profile_from_heartbeat, profile_named

STATE_CODES = {"wait_heartbeat": 0, "wait_position": 1, "wait_guided": 2, "engaged": 3, "unsupported": 4}
NODE_COMPID = M.MAV_COMP_ID_ONBOARD_COMPUTER
# the telemetry the node needs, with intervals (s), and the REQUEST_DATA_STREAM group that carries each
STREAMS = ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1, M.MAV_DATA_STREAM_POSITION),
           (M.MAVLINK_MSG_ID_ATTITUDE, 0.1, M.MAV_DATA_STREAM_EXTRA1),
           (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0, M.MAV_DATA_STREAM_EXTRA3))
FOLLOW_TARGET_HOLD_S = 5.0      # FOLLOW_TARGET heard within this: the target's GLOBAL_POSITION_INT is ignored
ORIGIN_RETRY_S = 5.0            # no EKF origin yet: ask again this often
NEIGHBOUR_GRACE_PERIODS = 3.0   # waiting for a position: listen this many neighbour periods for the fleet
CLOCK_GATE_S = 2.0              # a pose whose time_boot_ms is this far off the autopilot's clock is dropped...
CLOCK_CONFIRM = 5               # ...unless this many in a row agree on a new clock: a reboot (or a clock change)
LATE_STEP_PERIODS = 0.75        # a control step this many periods after its grid instant is late (the loop
#                                 woke late; a pose a slow or lossy link made old is not the loop's lateness)


@dataclass(frozen=True)
class NodeConfig:
    """What one node does; every period and timeout is in seconds of the node's clock."""

    vehicle_sysid: int
    target_sysid: int
    origin: tuple                          # the fleet's geodetic origin (lat, lon, alt)
    neighbours: tuple = ()                 # system ids of the neighbour vehicles (their nodes are component 191)
    fleet_sysids: tuple = ()               # every vehicle of the fleet (for separation), ours and neighbours implied
    profile: str = "auto"                  # "auto": from the HEARTBEAT; or one of profiles.PROFILES
    control_rate_hz: float = 10.0
    neighbour_period_s: float = 1.0
    telemetry_timeout_s: float = 1.0       # own pose older than this: stop streaming
    auto_engage: bool = False
    command_retry_s: float = 1.0
    command_attempts: int = 3
    target_lost_action: str = "hold"       # "hold": zero-speed setpoints; "loiter": switch to the hold mode
    target_max_speed_ms: float = 5.0       # an estimate faster than this is implausible: failsafe
    cog_min_speed_ms: float = 0.5          # unknown target heading: use the course over ground above this
    operator_period_s: float = 1.0         # NAMED_VALUE_FLOAT values for the ground station
    min_separation_m: float = 0.0          # another vehicle ahead closer than this: stop (0: off)
    slow_separation_m: float = 0.0         # ...closer than this: slow down in proportion (0: 2 x min)
    setpoint_check_s: float = 5.0          # window of the achieved-vs-commanded check
    pre_stream_s: float = 1.0              # PX4: setpoints streamed before asking for OFFBOARD
    latency_compensation: bool = True      # TIMESYNC the autopilot link and predict the pose over it

    def __post_init__(self):
        for name in ("vehicle_sysid", "target_sysid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ConfigError(f"node.{name}: a MAVLink system id 1..255, got {v!r}")
        for name in ("neighbours", "fleet_sysids"):
            ids = getattr(self, name)
            if not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 255 for v in ids):
                raise ConfigError(f"node.{name}: MAVLink system ids 1..255, got {ids!r}")
        if self.vehicle_sysid in self.neighbours or self.target_sysid in (self.vehicle_sysid, *self.neighbours):
            raise ConfigError("node: vehicle, target and neighbour system ids must all differ")
        if self.profile != "auto":
            profile_named(self.profile)
        if self.target_lost_action not in ("hold", "loiter"):
            raise ConfigError(f"node.target_lost_action: 'hold' or 'loiter', got {self.target_lost_action!r}")
        positive = ("control_rate_hz", "neighbour_period_s", "telemetry_timeout_s", "command_retry_s",
                    "operator_period_s", "target_max_speed_ms", "setpoint_check_s")
        non_negative = ("cog_min_speed_ms", "min_separation_m", "slow_separation_m", "pre_stream_s")
        for name in positive + non_negative:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (v <= 0 if name in positive else v < 0):
                raise ConfigError(f"node.{name}: must be {'> 0' if name in positive else '>= 0'}, got {v!r}")
        if self.control_rate_hz < 2.0:
            raise ConfigError(f"node.control_rate_hz: must be >= 2 Hz, got {self.control_rate_hz}")
        if isinstance(self.command_attempts, bool) or not isinstance(self.command_attempts, int) \
                or self.command_attempts < 1:
            raise ConfigError(f"node.command_attempts: an integer >= 1, got {self.command_attempts!r}")
        if 0 < self.slow_separation_m < self.min_separation_m:
            raise ConfigError("node.slow_separation_m: must be >= min_separation_m")

    @property
    def slow_distance_m(self) -> float:
        return self.slow_separation_m or 2.0 * self.min_separation_m


NODE_KEYS = tuple(f.name for f in fields(NodeConfig))


@dataclass
class NodeStats:
    setpoints_sent: int = 0
    setpoints_refused: int = 0             # NaN / out of limits: never sent
    poses: int = 0
    invalid_telemetry: int = 0             # NaN attitude, lat = lon = 0, ...
    target_fixes: int = 0
    target_rejected: int = 0               # invalid, stale or outside the estimator's gate
    target_implausible: int = 0            # control steps with an implausibly fast target estimate
    neighbour_messages: int = 0
    neighbour_rejected: int = 0            # not finite, from the future, older than the last
    ignored: int = 0                       # other systems, components or kinds
    engagements: int = 0
    separation_steps: int = 0              # control steps slowed or stopped for separation
    ignored_setpoint_reports: int = 0
    autopilot_restarts: int = 0            # its time_boot_ms went back
    control_steps: int = 0
    late_steps: int = 0                    # taken > 3/4 period after their grid instant (a starved loop)
    engaged_s: float = 0.0                 # node time spent engaged


@dataclass
class NodeCore:
    config: NodeConfig
    controller: CmpfController
    estimator: TargetEstimator = field(default_factory=TargetEstimator)

    def __post_init__(self):
        c = self.config
        self.state = "wait_heartbeat"
        self.stats = NodeStats()
        self.profile: Profile | None = None if c.profile == "auto" else PROFILES[c.profile]
        self.vehicle_mode = None
        self.vehicle_armed = False
        self.has_origin = False
        self.pose: Pose | None = None       # the latest own pose
        self.heading_unwrapped_rad = None   # ATTITUDE yaw, unwrapped (for logs)
        self._yaw = None
        self._pose_new = False
        self._achieved = (0.0, 0.0)         # ground speed, yaw rate of the vehicle
        self._out: list = []
        self._next_hb = 0.0
        self._next_ctrl = 0.0
        self._last_ctrl = -math.inf
        self._next_nb = 0.0
        self._next_op = 0.0
        self._streams_requested = False
        self.commands = CommandQueue(c.vehicle_sysid, c.command_retry_s, c.command_attempts,
                                     emit=lambda m: self._out.append(m),
                                     say=lambda s: self._say(s.text, s.severity))
        self.log: list = []                 # STATUSTEXT history, for tests and the operator log
        self.errors = deque(maxlen=2000)    # (t, ||e||) of the last setpoints, by the estimate
        self._target_clock = StampMapper()
        self._vehicle_clock = VehicleClock(CLOCK_GATE_S, CLOCK_CONFIRM)   # own time_boot_ms -> our clock
        self._t_law = -math.inf
        self._fleet_clock = StampMapper()   # own vehicle's SYSTEM_TIME (Unix, fleet time) -> our clock
        self._follow_target_t = -math.inf
        self._waiting_since = None
        self._origin_asked = 0.0
        self._missing_said = None
        self.target = TargetWatch(c.target_max_speed_ms, c.target_lost_action)
        self.separation = SeparationGuard(c.vehicle_sysid, c.min_separation_m, c.slow_distance_m,
                                          self.controller.config.limits.turn_rate_rads)
        self._live_neighbours: set = set()
        self._pre_stream_t = None
        self._heading_cmd = None
        self.effect = EffectCheck(c.setpoint_check_s)
        self.last_setpoint = None
        self.applied = (0.0, 0.0)           # the speed and yaw rate last sent
        self.timesync = TimeSync()          # the autopilot link's round trip and clock offset
        self.predictor = PosePredictor(max_horizon_s=c.telemetry_timeout_s)
        self.predicted = None               # (t_law, pos, yaw) the last step ran on
        self._may_engage = c.auto_engage    # auto_engage engages once: an operator who takes the vehicle keeps it
        self._wait_pos_t = None             # when the position wait began

    @property
    def next_due(self) -> float:
        """The next instant :meth:`poll` has something to do (the shell may sleep until then)."""
        streaming = self.state == "engaged" or (self.state == "wait_guided" and self.profile.stream_before_mode)
        half = 0.5 / self.config.control_rate_hz
        ctrl = self._next_ctrl + (-half if self._pose_new else half) if self.state == "engaged" else self._next_ctrl
        due = min(self._next_hb, ctrl) if streaming else self._next_hb
        return min(due, self.commands.next_due)

    @property
    def fleet_offset_s(self) -> float | None:
        """The node's clock minus the fleet's time base, once the vehicle's SYSTEM_TIME has been heard."""
        return self._fleet_clock.offset

    # -- output ---------------------------------------------------------------
    def pop_outgoing(self) -> list:
        out, self._out = self._out, []
        return out

    def _say(self, text: str, severity=M.MAV_SEVERITY_INFO) -> None:
        self.log.append(text)
        self._out.append(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _set_state(self, state: str, why: str, severity=M.MAV_SEVERITY_INFO) -> None:
        if state != self.state:
            self.state = state
            self._say(f"mpf: {state}: {why}", severity)

    def _tell(self, said) -> None:
        for say in said:
            self._say(say.text, say.severity)

    def _enqueue(self, command: int, *params, on_fail=None) -> None:
        self.commands.enqueue(command, *params, on_fail=on_fail)

    def _pump_commands(self, t: float) -> None:
        self.commands.pump(t)

    def _busy(self) -> bool:
        return self.commands.busy

    # -- input ----------------------------------------------------------------
    def handle(self, msg, t: float) -> None:
        src, comp, kind = msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()
        c = self.config
        if src == c.vehicle_sysid and comp == 1:
            self._from_vehicle(kind, msg, t)
        elif src == c.target_sysid and kind in ("GLOBAL_POSITION_INT", "FOLLOW_TARGET"):
            self._from_target(kind, msg, t)
        elif src in c.neighbours and kind == "DEBUG_VECT":
            self._from_neighbour(src, msg, t)
        elif kind == "GLOBAL_POSITION_INT" and comp == 1 and src != c.vehicle_sysid \
                and (src in c.fleet_sysids or src in c.neighbours):
            fix = ma.pose_from_global_position_int(msg, c.origin)
            if fix is not None:
                self.separation.heard(src, t, fix.pos_ned_m[:2])
        else:
            self.stats.ignored += 1

    def _from_vehicle(self, kind, msg, t) -> None:
        if kind == "HEARTBEAT":
            if msg.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER):
                self.stats.ignored += 1
                return
            if self.profile is None:
                self.profile = profile_from_heartbeat(msg.autopilot, msg.type)
                if self.profile is None:
                    self._set_state("unsupported", f"autopilot {msg.autopilot} type {msg.type}: no profile",
                                    M.MAV_SEVERITY_ERROR)
                    return
            self.vehicle_mode = msg.custom_mode
            self.vehicle_armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.state == "wait_heartbeat":
                self._set_state("wait_position", f"autopilot heard ({self.profile.name})")
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.has_origin = True
        elif kind == "TIMESYNC":
            if msg.tc1 != 0 and not self.timesync.reply(msg.tc1, msg.ts1, t):
                self.stats.ignored += 1                      # an answer to someone else's request
        elif kind == "SYSTEM_TIME":
            if msg.time_unix_usec > 0:
                self._fleet_clock(msg.time_unix_usec * 1e-6, t)
        elif kind == "ATTITUDE":
            yaw, rate = float(msg.yaw), float(msg.yawspeed)
            if not (math.isfinite(yaw) and math.isfinite(rate) and abs(yaw) <= 4.0):
                self.stats.invalid_telemetry += 1
                return
            if self.heading_unwrapped_rad is None:
                self.heading_unwrapped_rad = yaw
            else:
                self.heading_unwrapped_rad += math.remainder(yaw - self._yaw, 2.0 * math.pi)
            self._yaw = yaw
            self._achieved = (self._achieved[0], rate)
        elif kind == "GLOBAL_POSITION_INT":
            fix = ma.pose_from_global_position_int(msg, self.config.origin)
            if fix is None:
                self.stats.invalid_telemetry += 1
                return
            if not self._on_vehicle_clock(fix.t_s, t):
                self.stats.invalid_telemetry += 1
                return
            if self._yaw is not None:
                # the pose's own sample time on our clock: through the TIMESYNC offset when the
                # autopilot answers it, else by the least-delay mapping of time_boot_ms (which takes
                # the link's fastest delay for part of the offset)
                t_mapped = self._vehicle_clock.map(fix.t_s, t)
                offset = self.timesync.offset_s if self.config.latency_compensation else None
                t_pose = min(t_mapped if offset is None else fix.t_s + offset, t)
                self.pose = Pose(t_pose, fix.pos_ned_m[:2], self._yaw, fix.vel_ned_ms[:2], self._achieved[1])
                self._pose_new = True
                self._achieved = (math.hypot(fix.vel_ned_ms[0], fix.vel_ned_ms[1]), self._achieved[1])
                self.stats.poses += 1
        elif kind == "COMMAND_ACK":
            self.commands.ack(msg)

    def _from_target(self, kind, msg, t) -> None:
        c = self.config
        if kind == "FOLLOW_TARGET":
            fix = ma.pose_from_follow_target(msg, c.origin)
            if fix is not None:
                self._follow_target_t = t
        elif t - self._follow_target_t < FOLLOW_TARGET_HOLD_S:
            self.stats.ignored += 1             # FOLLOW_TARGET is preferred while it comes
            return
        else:
            fix = ma.pose_from_global_position_int(msg, c.origin)
        if fix is None:
            self.stats.target_rejected += 1
            return
        heading = fix.heading_rad
        if heading is None:                     # position only: course over ground when it means something
            vn, ve = float(fix.vel_ned_ms[0]), float(fix.vel_ned_ms[1])
            if math.isfinite(vn + ve) and math.hypot(vn, ve) >= c.cog_min_speed_ms:
                heading = math.atan2(ve, vn)
        t_fix = self._target_clock(fix.t_s, t)      # the target's boot time -> our clock
        if self.estimator.update(t_fix, fix.pos_ned_m[:2], heading):
            self.stats.target_fixes += 1
        else:
            self.stats.target_rejected += 1

    def handle_n2k_fix(self, fix, t: float) -> None:
        """A target fix decoded from NMEA 2000 (:class:`mpf_outer.nmea2000.TargetFix`), stamped on arrival.

        The heading (127250) is used when it came with the position, else the course over ground
        (129026) above ``cog_min_speed_ms``, else none (the estimator then works from positions).
        """
        from .nmea2000 import ned_from_geodetic
        c = self.config
        try:
            n, e = ned_from_geodetic(*c.origin, fix.lat_deg, fix.lon_deg)
        except ValueError:
            self.stats.target_rejected += 1
            return
        heading = fix.heading_rad
        if heading is None and fix.cog_rad is not None and (fix.sog_ms or 0.0) >= c.cog_min_speed_ms:
            heading = fix.cog_rad
        if heading is not None:
            heading = math.remainder(heading, 2.0 * math.pi)
        if self.estimator.update(t, (n, e), heading):
            self.stats.target_fixes += 1
        else:
            self.stats.target_rejected += 1

    def _from_neighbour(self, src, msg, t) -> None:
        val = ma.neighbour_from_message(msg)
        if val is None:
            self.stats.neighbour_rejected += 1
            return
        gamma, rate, t_fleet = val
        offset = self.fleet_offset_s
        if offset is None:                      # no fleet time yet: the stamp cannot be placed
            self.stats.ignored += 1
            return
        t_stamp = t_fleet + offset
        if t_stamp > t + 1.0 or not self.controller.receive_neighbour(src, gamma, rate, t_stamp):
            self.stats.neighbour_rejected += 1
        else:
            self.stats.neighbour_messages += 1

    def _on_vehicle_clock(self, t_s: float, t: float) -> bool:
        """Is a pose stamped ``t_s`` (time_boot_ms) on the autopilot's clock (``VehicleClock``)? A reboot
        starts the node over; a forward jump is re-learnt; a stamp off the clock is dropped."""
        verdict = self._vehicle_clock.check(t_s, t)
        if verdict == VehicleClock.REBOOTED:
            self._autopilot_restarted()
        elif verdict == VehicleClock.JUMPED:
            self._say("mpf: the autopilot's clock jumped; re-learnt", M.MAV_SEVERITY_WARNING)
        return verdict != VehicleClock.DROP

    def _autopilot_restarted(self) -> None:
        """Its clock went back: it booted again, with its default streams, no EKF origin yet, and
        (ArduPilot, PX4) disarmed in its start-up mode. Start over from the position wait; with
        ``auto_engage`` the node engages again by itself, otherwise the operator does."""
        self.stats.autopilot_restarts += 1
        self._may_engage = self.config.auto_engage
        if self.state == "engaged":
            self.controller.reset()
        self.state = "wait_position"
        self._say("mpf: wait_position: autopilot restarted; asking for its streams again", M.MAV_SEVERITY_WARNING)
        self._streams_requested = False
        self.has_origin = False
        self._vehicle_clock = VehicleClock(CLOCK_GATE_S, CLOCK_CONFIRM)
        self.timesync = TimeSync()
        self.predictor.clear()
        self.pose = None
        self._pose_new = False
        self._waiting_since = self._missing_said = None
        self._wait_pos_t = None

    # -- time -------------------------------------------------------------------
    def poll(self, t: float) -> None:
        """Everything due at time ``t``: heartbeat, engage steps, setpoints, neighbour message."""
        c = self.config
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            self._out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, M.MAV_STATE_ACTIVE, 3))
        if self.state in ("wait_heartbeat", "unsupported"):
            return
        if not self._streams_requested:
            self._request_streams()
        self._pump_commands(t)
        if c.latency_compensation:
            ts = self.timesync.request(t)
            if ts is not None:
                self._out.append(ts)
        fresh = self.pose is not None and t - self.pose.t_s <= c.telemetry_timeout_s
        if self.state == "wait_position":
            self._wait_position(t, fresh)
        elif self._guided_and_fresh(t, fresh):
            if self.state != "engaged":
                self._engage(t)
            self._control_grid(t)
            self._operator_values(t)
            self._neighbour_value(t)

    def _wait_position(self, t: float, fresh: bool) -> None:
        """Until position, EKF origin, fleet time and target are valid (and the neighbours heard)."""
        c = self.config
        if self._wait_pos_t is None:
            self._wait_pos_t = t
        # a node that (re)starts into a running fleet listens for its neighbours' path variable
        # a few periods first, so that it joins the formation where it is (a whole fleet starting
        # together hears nobody, since nodes speak once engaged, and goes ahead after the grace)
        heard = bool(self.controller.neighbours.estimates(t)) or \
            t - self._wait_pos_t >= NEIGHBOUR_GRACE_PERIODS * c.neighbour_period_s
        missing = [what for what, ok in (
            ("neighbours", not c.neighbours or heard),
            ("position", fresh), ("EKF origin", self.has_origin),
            ("SYSTEM_TIME", not c.neighbours or self.fleet_offset_s is not None),
            ("target", self._target_valid(t)[0] is not None)) if not ok]
        if not self.has_origin and not self._busy() and t - self._origin_asked > ORIGIN_RETRY_S:
            # the origin is sent once, on request: a lost reply (or a lost request) is asked again
            self._origin_asked = t
            self._enqueue(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        if not missing:
            self._set_state("wait_guided", "position, EKF origin, time and target valid")
        elif self._waiting_since is None:
            self._waiting_since = t
        elif t - self._waiting_since > 10.0 and missing != self._missing_said:
            self._missing_said = missing
            self._say("mpf: waiting for " + ", ".join(missing), M.MAV_SEVERITY_NOTICE)

    def _guided_and_fresh(self, t: float, fresh: bool) -> bool:
        """In the guided mode, armed, with fresh telemetry? If not: stop streaming (once), say why,
        and take the engage steps the profile and ``auto_engage`` call for."""
        prof = self.profile
        if not (prof.is_guided(self.vehicle_mode) and self.vehicle_armed):
            if self.state == "engaged":
                self._set_state("wait_guided", f"vehicle left {prof.guided_name} (mode {self.vehicle_mode}); "
                                f"setpoints stopped")
                self.controller.reset()
                if self._may_engage:
                    self._may_engage = False
                    self._say(f"mpf: the operator has the vehicle; select {prof.guided_name} to hand it back")
            self._engage_step(t, fresh)
            return False
        if not fresh:
            if self.state == "engaged":
                self._set_state("wait_guided", "own telemetry stale; setpoints stopped", M.MAV_SEVERITY_WARNING)
                self.controller.reset()
            return False
        return True

    def _engage(self, t: float) -> None:
        self._set_state("engaged", f"{self.profile.guided_name} and armed: streaming setpoints")
        if self.controller.join_formation(t):
            self._say(f"mpf: joined the formation at gamma {self.controller.gamma:.1f} m")
        self.stats.engagements += 1
        self._heading_cmd = self.pose.yaw_rad
        self.effect.engaged(t)
        self._last_ctrl = -math.inf
        self._next_ctrl = t

    def _control_grid(self, t: float) -> None:
        """One step per control period, on the grid ``_next_ctrl``.

        A new pose arriving within half a period of the grid instant takes it at once, and without
        one the step is taken half a period late with the latest pose. The grid is phase-locked to
        the poses (each pose-driven step moves it by half the pose's offset, at most a tenth of a
        period), so poses come to arrive on it and the pose-to-setpoint latency is one computation;
        a pose stream faster than the control rate is decimated. The grid keeps the rate when the
        loop wakes late; a stall of more than a period restarts it.
        """
        period = 1.0 / self.config.control_rate_hz
        g = self._next_ctrl
        if not ((self._pose_new and t + 1e-9 >= g - 0.5 * period) or t + 1e-9 >= g + 0.5 * period):
            return
        new_pose = self._pose_new
        self.stats.control_steps += 1
        if t - g > LATE_STEP_PERIODS * period:
            self.stats.late_steps += 1       # a starved loop (wall clock): the run is not the controller's
        if self._last_ctrl > -math.inf:
            self.stats.engaged_s += min(t - self._last_ctrl, 2.0 * period)
        lock = max(-0.1 * period, min(0.1 * period, 0.5 * (t - g))) if new_pose else 0.0
        self._pose_new = False
        self._last_ctrl = t
        self._next_ctrl = g + period + lock if t < g + 1.5 * period else t + period
        self._control(t, new_pose)

    def _request_streams(self) -> None:
        self._streams_requested = True
        for mid, interval_s, stream in STREAMS:
            def fallback(stream=stream, interval_s=interval_s, mid=mid):
                self._say(f"mpf: no SET_MESSAGE_INTERVAL for {mid}; REQUEST_DATA_STREAM", M.MAV_SEVERITY_NOTICE)
                self._out.append(M.MAVLink_request_data_stream_message(
                    self.config.vehicle_sysid, 1, stream, max(1, round(1.0 / interval_s)), 1))
            self._enqueue(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, interval_s * 1e6, on_fail=fallback)
        self._enqueue(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def _engage_step(self, t: float, fresh: bool) -> None:
        """Not in the guided mode: stream hold setpoints where the profile needs them, engage if told to."""
        c, prof = self.config, self.profile
        if prof.stream_before_mode and fresh:
            if self._pre_stream_t is None:
                self._pre_stream_t = t
            if t + 1e-9 >= self._next_ctrl:
                self._next_ctrl = t + 1.0 / c.control_rate_hz
                self._send(t, 0.0, 0.0, heading=self.pose.yaw_rad)
        else:
            self._pre_stream_t = None
        if not self._may_engage or self._busy() or not fresh:
            return
        if not prof.is_guided(self.vehicle_mode):
            if prof.stream_before_mode and (self._pre_stream_t is None or t - self._pre_stream_t < c.pre_stream_s):
                return
            self._enqueue(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *_mode_params(prof))
        elif not self.vehicle_armed:
            self._enqueue(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self._pump_commands(t)

    @property
    def target_lost(self) -> bool:
        return self.target.lost

    def _target_valid(self, t: float):
        """(estimate, None), or (None, why not): silent, or implausibly fast."""
        est, _, words = self.target.valid(self.estimator.estimate(t))
        return est, words

    def _target_input(self, t: float):
        est, kind, said, just_lost = self.target.judge(self.estimator.estimate(t))
        if kind == TargetWatch.IMPLAUSIBLE:
            self.stats.target_implausible += 1
        if said is not None:
            self._tell([said])
        if just_lost and self.config.target_lost_action == "loiter":
            self._enqueue(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                          *_mode_params(self.profile, hold=True))
            self._pump_commands(t)
        if est is None:
            return None
        return TargetInput(est.pos_ned_m, est.yaw_rad, est.vel_ned_ms, est.yaw_rate_rads)

    @property
    def link_delay_s(self) -> float:
        """The one-way delay a setpoint sent now takes to act (half the median round trip; 0 unmeasured)."""
        rtt = self.timesync.rtt_s if self.config.latency_compensation else None
        return 0.0 if rtt is None else 0.5 * rtt

    def _control(self, t: float, new_pose: bool = True) -> None:
        t_pose, pos_meas, yaw_meas, vel, rate_meas = self.pose
        # The law runs at the instant this step's setpoint will act on the vehicle (now plus the
        # link's one-way delay), on the pose dead-reckoned from its sample time to that instant
        # with the yaw rates already in flight (see mpf_outer.latency).
        d_down = self.link_delay_s
        t_act, pos, yaw = self.predictor.predict(t_pose, pos_meas, yaw_meas, vel, rate_meas, t + d_down, d_down)
        t_law = max(t_act, self._t_law + 1e-6)
        self._t_law = t_law
        pos = np.array(pos)
        self.predicted = (t_law, pos, yaw)
        target = self._target_input(t_law)
        cy, sy = math.cos(yaw), math.sin(yaw)
        sp = self.controller.step(t_law, pos, np.array([[cy, -sy], [sy, cy]]), target)
        self.last_setpoint = sp
        if sp.e_body_m:
            self.errors.append((t, math.hypot(*sp.e_body_m)))
        speed, rate = sp.speed_ms, sp.yaw_rate_rads
        factor, rate, said = self.separation.step(t, pos_meas, yaw_meas, rate)
        self._tell(said)
        if factor < 1.0:
            self.stats.separation_steps += 1
            speed = speed * factor
            self.controller.applied(speed, (rate,))      # the observer must see what was really sent
        self._heading_cmd = clamp_heading(self._heading_cmd + rate / self.config.control_rate_hz, yaw)
        if self._send(t, speed, rate, heading=self._heading_cmd):
            said = self.effect.add(t, speed, rate, self._achieved)
            if said is not None:
                self.stats.ignored_setpoint_reports += 1
                self._tell([said])
        self._report_neighbours(t)

    def _send(self, t: float, speed: float, rate: float, heading: float) -> bool:
        try:
            msg = self.profile.setpoint(speed, rate, heading, int(t * 1000), self.config.vehicle_sysid,
                                        limits=self.controller.config.limits)
        except ma.SetpointError:
            self.stats.setpoints_refused += 1
            return False
        self._out.append(msg)
        self.stats.setpoints_sent += 1
        self.applied = (speed, rate)
        self.predictor.sent(t, rate)
        return True

    # -- failsafes and reports ---------------------------------------------------
    def _report_neighbours(self, t: float) -> None:
        live = set(self.controller.neighbours.estimates(t))
        for j in sorted(self._live_neighbours - live):
            self._say(f"mpf: neighbour {j} silent: dropped", M.MAV_SEVERITY_NOTICE)
        for j in sorted(live - self._live_neighbours):
            self._say(f"mpf: neighbour {j} heard: joined")
        self._live_neighbours = live

    def _operator_values(self, t: float) -> None:
        if t + 1e-9 < self._next_op:
            return
        self._next_op = t + self.config.operator_period_s
        t_ms = int(t * 1000) & 0xFFFFFFFF
        err = self.errors[-1][1] if self.errors else float("nan")
        for name, value in ((b"mpf_err", err), (b"mpf_gamma", self.controller.gamma),
                            (b"mpf_state", float(STATE_CODES[self.state]))):
            if math.isfinite(value):
                self._out.append(M.MAVLink_named_value_float_message(t_ms, name, float(value)))

    def _neighbour_value(self, t: float) -> None:
        c = self.config
        if not c.neighbours or t + 1e-9 < self._next_nb:
            return
        self._next_nb = t + c.neighbour_period_s
        offset = self.fleet_offset_s
        t_fleet = t - offset if offset is not None else t
        try:
            self._out.append(ma.neighbour_message(self.controller.gamma, self.controller.gamma_dot, t_fleet))
        except ma.SetpointError:
            self.stats.setpoints_refused += 1


def _mode_params(profile: Profile, hold: bool = False) -> tuple:
    """DO_SET_MODE param2 (and for PX4 param3, the sub mode) for the guided or the hold mode."""
    mode = profile.hold_mode if hold else profile.guided_mode
    if profile.name == "px4_rover":
        return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
    return (mode,)
