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
from .autopilot import AutopilotSession
from .controller import CmpfController, TargetInput
from .errors import ConfigError
from .estimator import TargetEstimator
from .feeds import TARGET_FIELDS, NeighbourFeed, TargetFeed
from .helm import Helm
from .nodeparts import (
    ControlGrid,
    EffectCheck,
    Every,
    Reports,
    SeparationGuard,
    TargetWatch,
    Waiting,
)
from .ownnav import OwnNavigation
from .profiles import profile_named

STATE_CODES = {"wait_heartbeat": 0, "wait_position": 1, "wait_guided": 2, "engaged": 3, "unsupported": 4}
NODE_COMPID = M.MAV_COMP_ID_ONBOARD_COMPUTER
# what :meth:`NodeCore.handle` acts on, by message id, from its autopilot and from the target
_FROM_VEHICLE = frozenset(getattr(M, f"MAVLINK_MSG_ID_{k}") for k in (
    "HEARTBEAT", "GPS_GLOBAL_ORIGIN", "COMMAND_ACK", "PARAM_VALUE", "ATTITUDE", "GLOBAL_POSITION_INT",
    "SYSTEM_TIME", "TIMESYNC"))
_FROM_TARGET = frozenset(getattr(M, f"MAVLINK_MSG_ID_{k}") for k in (
    "GLOBAL_POSITION_INT", "FOLLOW_TARGET", "ATTITUDE", "SYSTEM_TIME"))
NEIGHBOUR_GRACE_PERIODS = 3.0   # waiting for a position: listen this many neighbour periods for the fleet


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
    nav_delay_s: float = 0.0               # the navigation solution's age when the autopilot reports it
    #                                        (its filter's latency): the pose is dead-reckoned over it
    target_fields: tuple = TARGET_FIELDS   # what the target reports that the estimator fuses: "velocity",
    #                                        "yaw_rate" ([] for none); its pose is always used
    quiet_streams: bool = False            # ask the autopilot to stop the default streams the node never reads
    #                                        (SYS_STATUS, GPS_RAW_INT, LOCAL_POSITION_NED, VFR_HUD): only on a link
    #                                        of its own (ArduPilot sets intervals per link; a ground station on a
    #                                        link shared through mavlink-router would lose them too)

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
        for name in ("auto_engage", "latency_compensation", "quiet_streams"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"node.{name}: true or false, got {getattr(self, name)!r}")
        fields_ok = isinstance(self.target_fields, (list, tuple)) and set(self.target_fields) <= set(TARGET_FIELDS)
        if not fields_ok:
            raise ConfigError(f"node.target_fields: a list of {', '.join(TARGET_FIELDS)}, got {self.target_fields!r}")
        object.__setattr__(self, "target_fields", tuple(self.target_fields))
        if self.target_lost_action not in ("hold", "loiter"):
            raise ConfigError(f"node.target_lost_action: 'hold' or 'loiter', got {self.target_lost_action!r}")
        positive = ("control_rate_hz", "neighbour_period_s", "telemetry_timeout_s", "command_retry_s",
                    "operator_period_s", "target_max_speed_ms", "setpoint_check_s")
        non_negative = ("cog_min_speed_ms", "min_separation_m", "slow_separation_m", "pre_stream_s", "nav_delay_s")
        for name in positive + non_negative:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (v <= 0 if name in positive else v < 0):
                raise ConfigError(f"node.{name}: must be {'> 0' if name in positive else '>= 0'}, got {v!r}")
        if self.nav_delay_s >= self.telemetry_timeout_s:
            raise ConfigError(f"node.nav_delay_s: must be less than telemetry_timeout_s ({self.telemetry_timeout_s} s), "
                              f"else every pose is stale on arrival; got {self.nav_delay_s}")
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


def wanted(c: NodeConfig, sysid: int, compid: int, msgid: int) -> bool:
    """Would :meth:`NodeCore.handle` of a node configured ``c`` act on a message of id ``msgid`` from
    ``(sysid, compid)``? The shell's pre-filter (:mod:`mpf_outer.datagrams`) decodes only these; the
    others the node would ignore."""
    if sysid == c.vehicle_sysid and compid == 1:
        return msgid in _FROM_VEHICLE
    if sysid == c.target_sysid and msgid in _FROM_TARGET:
        return True
    if msgid == M.MAVLINK_MSG_ID_DEBUG_VECT and sysid in c.neighbours:
        return True
    return msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and compid == 1 and sysid != c.vehicle_sysid \
        and (sysid in c.fleet_sysids or sysid in c.neighbours)


@dataclass
class NodeStats:
    setpoints_sent: int = 0
    setpoints_refused: int = 0             # NaN / out of limits: never sent
    poses: int = 0
    invalid_telemetry: int = 0             # NaN attitude, lat = lon = 0, ...
    target_fixes: int = 0
    target_rejected: int = 0               # invalid, stale or outside the estimator's gate
    target_fields_ignored: int = 0         # reported velocity / yaw rate not finite, out of range or not valid
    target_implausible: int = 0            # control steps with an implausibly fast target estimate
    neighbour_messages: int = 0
    neighbour_rejected: int = 0            # not finite, from the future, older than the last
    ignored: int = 0                       # other systems, components or kinds
    engagements: int = 0
    separation_steps: int = 0              # control steps slowed or stopped for separation
    ignored_setpoint_reports: int = 0
    saturation_reports: int = 0            # "saturated for 5 s" / "no longer saturated" said
    autopilot_restarts: int = 0            # its time_boot_ms went back
    control_steps: int = 0
    late_steps: int = 0                    # taken > 3/4 period after their grid instant (a starved loop)
    engaged_s: float = 0.0                 # node time spent engaged

    def count(self, name: str | None) -> None:
        """One more of the counter ``name`` (None: nothing to count)."""
        if name is not None:
            setattr(self, name, getattr(self, name) + 1)

    def stepped(self, late: int, engaged_s: float) -> None:
        """One more control step (late or not: :meth:`~.nodeparts.ControlGrid.take`), ``engaged_s`` more engaged."""
        self.control_steps += 1
        self.late_steps += late
        self.engaged_s += engaged_s


@dataclass
class NodeCore:
    """One vehicle's node: the state machine above, over the named parts that do each job
    (:class:`~.autopilot.AutopilotSession`, :class:`~.ownnav.OwnNavigation`, the
    :mod:`.feeds` of the target and the neighbours, and the failsafes and clocks of :mod:`.nodeparts`)."""

    config: NodeConfig
    controller: CmpfController
    estimator: TargetEstimator = field(default_factory=TargetEstimator)

    def __post_init__(self):
        c = self.config
        self.state = "wait_heartbeat"
        self.stats = NodeStats()
        self.log: list = []                 # STATUSTEXT history, for tests and the operator log
        self._out: list = []
        self.autopilot = AutopilotSession(c.vehicle_sysid, c.profile, c.command_retry_s, c.command_attempts, c.auto_engage,
                                          c.pre_stream_s, c.quiet_streams, emit=self._out.append, say=self._tell)
        self.nav = OwnNavigation(c.origin, c.telemetry_timeout_s, c.latency_compensation, c.nav_delay_s)
        self.target_feed = TargetFeed(self.estimator, c.origin, c.cog_min_speed_ms, c.target_fields,
                                      count=self.stats.count)
        self.neighbour_feed = NeighbourFeed(self.controller)
        self.target = TargetWatch(c.target_max_speed_ms, c.target_lost_action)
        self.separation = SeparationGuard(c.vehicle_sysid, c.min_separation_m, c.slow_distance_m,
                                          self.controller.config.limits.turn_rate_rads)
        self.helm = Helm(self.controller, self.separation, EffectCheck(c.setpoint_check_s), self.nav.predictor,
                         self.stats, c.vehicle_sysid, c.control_rate_hz, emit=self._out.append, tell=self._tell)
        self.grid = ControlGrid(c.control_rate_hz)
        self.reports = Reports(c.operator_period_s, c.neighbour_period_s, bool(c.neighbours))
        self._heartbeat = Every(1.0, slack=0.0)
        self.errors = deque(maxlen=2000)    # (t, ||e||) of the last setpoints, by the estimate
        self.last_setpoint = None
        self.predicted = None               # (t_law, pos, yaw) the last step ran on
        self._t_law = -math.inf
        self.waiting = Waiting()

    # the parts' state that the shell, the logs and the tests read
    profile = property(lambda self: self.autopilot.profile)
    vehicle_mode = property(lambda self: self.autopilot.mode)
    pose = property(lambda self: self.nav.pose)
    timesync = property(lambda self: self.nav.timesync)
    heading_unwrapped_rad = property(lambda self: self.nav.heading_unwrapped_rad)
    link_delay_s = property(lambda self: self.nav.link_delay_s)
    target_lost = property(lambda self: self.target.lost)
    applied = property(lambda self: self.helm.applied)          # the speed and yaw rate last sent
    fleet_offset_s = property(lambda self: self.nav.fleet_offset_s)   # our clock - fleet time, or None

    @property
    def next_due(self) -> float:
        """The next instant :meth:`poll` has something to do (the shell may sleep until then)."""
        streaming = self.state == "engaged" or (self.state == "wait_guided" and self.profile.stream_before_mode)
        ctrl = self.grid.next_due(self.nav.pose_new) if self.state == "engaged" else self.grid.next
        due = min(self._heartbeat.next, ctrl) if streaming else self._heartbeat.next
        return min(due, self.autopilot.next_due)

    # -- output ---------------------------------------------------------------
    def pop_outgoing(self) -> list:
        out = self._out[:]
        self._out.clear()               # in place: the parts hold its append
        return out

    def _say(self, text: str, severity=M.MAV_SEVERITY_INFO) -> None:
        self.log.append(text)
        self._out.append(ma.statustext(text, severity))

    def _tell(self, *said) -> None:
        for say in said:
            if say is not None:
                self._say(say.text, say.severity)

    def _set_state(self, state: str, why: str, severity=M.MAV_SEVERITY_INFO) -> None:
        if state != self.state:
            self.state = state
            self._say(f"mpf: {state}: {why}", severity)

    # -- input ----------------------------------------------------------------
    def handle(self, msg, t: float) -> None:
        src, comp, kind = msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()
        c = self.config
        if src == c.vehicle_sysid and comp == 1:
            self._from_vehicle(kind, msg, t)
        elif src == c.target_sysid and kind in ("GLOBAL_POSITION_INT", "FOLLOW_TARGET", "ATTITUDE", "SYSTEM_TIME"):
            self.stats.count(self.target_feed.handle(kind, msg, t, self.fleet_offset_s))
        elif src in c.neighbours and kind == "DEBUG_VECT":
            self.stats.count(self.neighbour_feed.handle(src, msg, t, self.fleet_offset_s))
        elif kind == "GLOBAL_POSITION_INT" and comp == 1 and src != c.vehicle_sysid \
                and (src in c.fleet_sysids or src in c.neighbours):
            fix = ma.pose_from_global_position_int(msg, c.origin)
            if fix is not None:
                self.separation.heard(src, t, fix.pos_ned_m[:2])
        else:
            self.stats.ignored += 1

    def handle_n2k_fix(self, fix, t: float) -> None:
        """A target fix decoded from NMEA 2000 (:class:`mpf_outer.nmea2000.TargetFix`), stamped on arrival."""
        self.stats.count(self.target_feed.n2k(fix, t))

    def _from_vehicle(self, kind, msg, t) -> None:
        ap = self.autopilot
        if kind == "HEARTBEAT":
            heard = ap.heartbeat(msg)
            if heard == ap.IGNORED:
                self.stats.ignored += 1
            elif heard == ap.UNSUPPORTED:
                self._set_state("unsupported", f"autopilot {msg.autopilot} type {msg.type}: no profile",
                                M.MAV_SEVERITY_ERROR)
            elif self.state == "wait_heartbeat":
                self._set_state("wait_position", f"autopilot heard ({ap.profile.name})")
        elif kind == "GPS_GLOBAL_ORIGIN":
            ap.origin_heard()
        elif kind == "COMMAND_ACK":
            ap.ack(msg)
        elif kind == "PARAM_VALUE":
            self._tell(ap.param_value(msg, self.controller.config.limits))
        elif kind in ("ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME", "TIMESYNC"):
            pose = self.nav.pose
            event = self.nav.handle(kind, msg, t)
            if event == OwnNavigation.REBOOTED:
                self._autopilot_restarted()
            elif event == OwnNavigation.JUMPED:
                self._say("mpf: the autopilot's clock jumped; re-learnt", M.MAV_SEVERITY_WARNING)
            else:
                self.stats.count(event)
            self.stats.poses += self.nav.pose is not pose and self.nav.pose is not None

    def _autopilot_restarted(self) -> None:
        """Its clock went back: it booted again, with its default streams, no EKF origin yet, and
        (ArduPilot, PX4) disarmed in its start-up mode (the navigation has started over). Start
        over from the position wait; with ``auto_engage`` the node engages again by itself,
        otherwise the operator does."""
        self.stats.autopilot_restarts += 1
        if self.state == "engaged":
            self.controller.reset()
        self.state = "wait_position"
        self._say("mpf: wait_position: autopilot restarted; asking for its streams again", M.MAV_SEVERITY_WARNING)
        self.autopilot.restarted()
        self.waiting.start()

    # -- time -------------------------------------------------------------------
    def poll(self, t: float) -> None:
        """Everything due at time ``t``: heartbeat, engage steps, setpoints, neighbour message."""
        if self._heartbeat.due(t):
            self._out.append(ma.onboard_heartbeat())
        if self.state in ("wait_heartbeat", "unsupported"):
            return
        self.autopilot.pump(t)
        self._out += self.nav.timesync_request(t)
        fresh = self.nav.fresh(t)
        if self.state == "wait_position":
            self._wait_position(t, fresh)
        elif self._guided_and_fresh(t, fresh):
            if self.state != "engaged":
                self._engage(t)
            self._control_grid(t)
            self._report(t)

    def _wait_position(self, t: float, fresh: bool) -> None:
        """Until position, EKF origin, fleet time and target are valid (and the neighbours heard)."""
        c = self.config
        # a node that (re)starts into a running fleet listens for its neighbours' path variable
        # a few periods first, so that it joins the formation where it is (a whole fleet starting
        # together hears nobody, since nodes speak once engaged, and goes ahead after the grace)
        began = self.waiting.began_at(t)
        heard = bool(self.controller.neighbours.estimates(t)) or \
            t - began >= NEIGHBOUR_GRACE_PERIODS * c.neighbour_period_s
        missing = [what for what, ok in (
            ("neighbours", not c.neighbours or heard),
            ("position", fresh), ("EKF origin", self.autopilot.has_origin),
            ("SYSTEM_TIME", not c.neighbours or self.fleet_offset_s is not None),
            ("target", self.target.valid(self.estimator.estimate(t))[0] is not None)) if not ok]
        self.autopilot.ask_origin(t)
        if not missing:
            self._set_state("wait_guided", "position, EKF origin, time and target valid")
        self._tell(self.waiting.missing(t, missing))

    def _guided_and_fresh(self, t: float, fresh: bool) -> bool:
        """In the guided mode, armed, with fresh telemetry? If not: stop streaming (once), say why,
        and take the engage steps the profile and ``auto_engage`` call for."""
        prof = self.profile
        if not self.autopilot.guided:
            if self.state == "engaged":
                self._set_state("wait_guided", f"vehicle left {prof.guided_name} (mode {self.vehicle_mode}); "
                                f"setpoints stopped")
                self.controller.reset()
                self._tell(self.autopilot.operator_took())
            if prof.stream_before_mode and fresh and self.grid.hold_tick(t):
                self.helm.send(t, prof, 0.0, 0.0, self.pose.yaw_rad)      # hold setpoints before the mode
            self.autopilot.engage_step(t, fresh)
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
        self.helm.engaged(t, self.pose.yaw_rad)
        self.grid.restart(t)

    def _control_grid(self, t: float) -> None:
        """The control step, when the :class:`~.nodeparts.ControlGrid` says one is due."""
        step = self.grid.take(t, self.nav.pose_new)
        if step is not None:
            self.stats.stepped(*step)
            self.nav.pose_new = False
            self._control(t)

    # -- the step -----------------------------------------------------------------
    def _target_input(self, t: float):
        est, kind, said, just_lost = self.target.judge(self.estimator.estimate(t))
        self.stats.target_implausible += kind == TargetWatch.IMPLAUSIBLE
        self._tell(said)
        if just_lost and self.config.target_lost_action == "loiter":
            self.autopilot.set_mode(t, hold=True)
        return None if est is None else TargetInput(est.pos_ned_m, est.yaw_rad, est.vel_ned_ms, est.yaw_rate_rads)

    def _control(self, t: float) -> None:
        # The law runs at the instant this step's setpoint will act on the vehicle (now plus the
        # link's one-way delay), on the pose dead-reckoned from its sample time to that instant
        # with the yaw rates already in flight (see mpf_outer.latency).
        t_act, pos, yaw = self.nav.predict(t)
        t_law = self._t_law = max(t_act, self._t_law + 1e-6)
        pos = np.array(pos)
        self.predicted = (t_law, pos, yaw)
        target = self._target_input(t_law)
        cy, sy = math.cos(yaw), math.sin(yaw)
        sp = self.last_setpoint = self.controller.step(t_law, pos, np.array([[cy, -sy], [sy, cy]]), target)
        if sp.e_body_m:
            self.errors.append((t, math.hypot(*sp.e_body_m)))
        self.helm.steer(t, self.profile, sp, self.pose, yaw, self.nav.achieved)
        self._tell(*self.reports.heard(set(self.controller.neighbours.estimates(t))))

    # -- reports ------------------------------------------------------------------
    def _report(self, t: float) -> None:
        """The ground station's values and the neighbours' path variable, when due."""
        err = self.errors[-1][1] if self.errors else float("nan")
        self._out += self.reports.operator(t, lambda: ((b"mpf_err", err), (b"mpf_gamma", self.controller.gamma),
                                                       (b"mpf_state", float(STATE_CODES[self.state]))))
        try:
            self._out += self.reports.neighbour(t, self.controller.gamma, self.controller.gamma_dot,
                                                self.fleet_offset_s, self.controller.reference_message(t))
        except ma.SetpointError:
            self.stats.setpoints_refused += 1
