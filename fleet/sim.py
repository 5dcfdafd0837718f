"""In-process fleet simulation: N vehicle models, their controllers and target
estimators, a target, and the messages between them, on one simulated clock.

Deterministic for a given scenario and seed: randomness comes from one
``numpy.random.SeedSequence(seed)`` split into independent streams (target-fix
noise, and one stream per link for loss and delay), so adding a vehicle does
not change what the others see. No wall clock is read except to report
``wall_s``.

Timing (all derived from the scenario, none hard-coded):

* physics at ``physics_rate_hz`` (vehicle model and target, sub-steps of the
  control period; commands held in between, as a real inner loop sees them);
* control at ``control_rate_hz``: each vehicle's controller runs on its own
  navigation's pose (the truth without ``[navigation]``; with it, the noisy,
  drifting, late solution of ``sitl.navigation``, made every ``1/rate_hz``
  s, the controller and its observer holding the newest one; the metrics
  always use the truth; a node told the solution's age, ``[node]
  nav_delay_s``, dead-reckons it to the control instant as the node does,
  ``mpf_outer.latency.PosePredictor`` with its own yaw rates) and on its *own*
  estimate of the target, predicted to the control instant;
* target fixes every ``target_fixes.period_s``, sampled from the true target
  with noise, each delivered to each vehicle after ``delay_s + U(0, jitter_s)``
  unless lost; the estimator gets the fix's own timestamp, and the fields the
  target reports (``target_fixes.reports``: velocity, yaw rate) with their
  noise, made by the function that makes the SITL target's
  (``sitl.target_link.reported_fix``);
* each vehicle sends ``(gamma, gamma_dot, t)`` to its neighbours every
  ``communication.period_s`` (senders staggered over the period), with the
  link's loss and delay.

Messages are delivered at the first control instant at or after their arrival.

Speed (issue 13): vehicles fed the same fixes (no loss, no jitter) share one target estimator
object, whose work is then done once (``_Fleet``; the estimator is deterministic, so this is
what separate ones would compute, bit for bit), and the trace is gathered row by row
(``_Recorder``). :func:`simulate_seeds` runs one scenario over many seeds on a process pool.

``simulate(sc, true_target=True)`` feeds every controller the true target state
(pose, velocity, yaw rate) instead of its estimate, the estimators running and
recorded as ever: what is left of the MPF error is the control's own, the rest
of a normal run's is the estimate's. ``on_step`` sees every control instant
(``fleet.simout`` writes a run directory from it).
"""

from __future__ import annotations

import copy
import heapq
import math
import time
from dataclasses import dataclass, field

import numpy as np

from mpf_outer import law
from mpf_outer.controller import CmpfController, TargetInput
from mpf_outer.errors import ConfigError
from mpf_outer.estimator import TargetEstimator
from mpf_outer.geometry import rotation
from mpf_outer.latency import PosePredictor
from sitl import model as vm
from sitl.navigation import Navigation
from sitl.target_link import ESTIMATOR_KEYWORDS, reported_fix

from .scenario import Scenario


@dataclass
class Trace:
    """Time series at the control rate, shape (steps,) or (steps, N)."""

    t: np.ndarray
    target_pos_ned_m: np.ndarray          # (steps, 2) truth
    target_yaw_rad: np.ndarray
    pos_ned_m: np.ndarray                 # (steps, N, dim) truth
    yaw_rad: np.ndarray                   # (steps, N)
    mpf_error_m: np.ndarray               # (steps, N) ||e|| against the true target
    gamma_m: np.ndarray                   # (steps, N)
    speed_cmd_ms: np.ndarray              # (steps, N)
    yaw_rate_cmd_rads: np.ndarray         # (steps, N)
    saturated: np.ndarray                 # (steps, N) bool
    turning: np.ndarray                   # (steps, N) bool
    v_r: np.ndarray
    g_e: np.ndarray
    g_w: np.ndarray
    d_v_hat_ned_ms: np.ndarray            # (steps, N, dim), zeros without observer
    d_w_hat_rads: np.ndarray              # (steps, N)
    target_vel_err_ms: np.ndarray         # (steps, N), nan while the estimate is invalid
    target_vel_est_ned_ms: np.ndarray     # (steps, N, 2)
    target_vel_true_ned_ms: np.ndarray    # (steps, 2)


@dataclass
class SimResult:
    scenario: Scenario
    trace: Trace
    vehicle_ids: list
    counters: dict = field(default_factory=dict)
    setpoints: int = 0
    setpoints_out_of_limits: int = 0
    setpoints_nan: int = 0
    wall_s: float = 0.0


def _within_limits(sp, limits) -> bool:
    tol = 1e-9
    if not (limits.speed_min_ms - tol <= sp.speed_ms <= limits.speed_max_ms + tol):
        return False
    return all(abs(r) <= limits.rate_max_rads + tol for r in sp.rates_rads)


class _Link:
    """Loss and delay of one directed message stream, from its own random stream."""

    def __init__(self, cfg, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self.sent = 0
        self.lost = 0

    def arrival(self, t_send: float) -> float | None:
        self.sent += 1
        c = self.cfg
        lost = self.rng.random() < c.loss if c.loss > 0.0 else False
        jitter = self.rng.uniform(0.0, c.jitter_s) if c.jitter_s > 0.0 else 0.0
        if lost:
            self.lost += 1
            return None
        return t_send + c.delay_s + jitter


class _Messages:
    """Messages in flight, handed out in order of arrival (ties in the order they were sent)."""

    def __init__(self):
        self._heap: list = []  # (arrival_t, seq, kind, recipient, payload)
        self._seq = 0

    def send(self, arrival_t: float, kind: str, recipient: int, payload) -> None:
        heapq.heappush(self._heap, (arrival_t, self._seq, kind, recipient, payload))
        self._seq += 1

    def arrived(self, t: float):
        """Yield ``(kind, recipient, payload)`` of each message that has arrived by ``t``."""
        heap = self._heap
        while heap and heap[0][0] <= t + 1e-9:
            _, _, kind, i, payload = heapq.heappop(heap)
            yield kind, i, payload


class _Network:
    """Every message stream of a run: target fixes to each vehicle and path variables to each
    neighbour, with their schedules, their links' loss and delay, and the messages in flight.

    The random streams are split from ``SeedSequence(sc.seed)`` in a fixed order: the fixes'
    noise, then one per fix link, then two per edge (one each way); the reported fields' noise
    is a third child of the seed, so a run that reports them has the pose-only run's poses. The
    vehicles' navigation errors are a fourth child (``_Fleet.start``), split one per vehicle."""

    def __init__(self, sc: Scenario):
        N = len(sc.vehicles)
        seq = np.random.SeedSequence(sc.seed)
        s_fix, s_links, s_reports = seq.spawn(3)       # (children 0 and 1 are spawn(2)'s)
        self.rng_fix = np.random.default_rng(s_fix)
        self.rng_reports = np.random.default_rng(s_reports)
        self.reports = sc.fixes.report_spec
        self.fused = _fused_keywords(sc)
        link_seeds = iter(s_links.spawn(N + 2 * len(sc.communication.edges)))
        self.fix_links = [_Link(sc.fixes, np.random.default_rng(next(link_seeds))) for _ in range(N)]
        self.neighbours = {i: [] for i in range(N)}
        self.nb_links = {}
        for i, j in sc.communication.edges:
            self.neighbours[i].append(j)
            self.neighbours[j].append(i)
            self.nb_links[(i, j)] = _Link(sc.communication.link, np.random.default_rng(next(link_seeds)))
            self.nb_links[(j, i)] = _Link(sc.communication.link, np.random.default_rng(next(link_seeds)))
        self.fixes = sc.fixes
        self.heading_sigma_rad = math.radians(sc.fixes.heading_noise_deg)
        self.next_fix = 0.0
        self.nb_period = sc.communication.link.period_s
        self.next_nb = [i * self.nb_period / N for i in range(N)]  # senders staggered over the period
        self.queue = _Messages()

    def send_fixes(self, t: float, tgt) -> None:
        """The target fixes due by ``t``: one noisy sample of the true target, sent to every vehicle."""
        while self.next_fix <= t + 1e-9:
            noise = self.rng_fix.normal(size=3)
            pos = tgt.pos_ned_m + self.fixes.pos_noise_m * noise[:2]
            yaw = tgt.yaw_rad + self.heading_sigma_rad * noise[2]
            fix = reported_fix(t, tgt, pos, yaw, self.reports, self.rng_reports)
            payload = (t, pos, yaw, fix.estimator_kwargs())
            for i, link in enumerate(self.fix_links):
                arr = link.arrival(t)
                if arr is not None:
                    self.queue.send(arr, "fix", i, payload)
            self.next_fix += self.fixes.period_s

    def deliver(self, t: float, fleet: "_Fleet", ids: list) -> None:
        """Hand what has arrived by ``t`` to its recipient's estimator or controller.

        Vehicles whose estimators have seen the same fixes share one estimator object (see
        ``_Fleet``): what arrived is looked at first, a vehicle that is about to see other fixes
        than its sharers gets its own copy (before any of them is applied), and a fix that
        several sharers receive is applied once."""
        arrived = list(self.queue.arrived(t))
        fixes = [(i, payload) for kind, i, payload in arrived if kind == "fix"]
        if fixes:
            fleet.unshare_estimators([tuple(id(p) for j, p in fixes if j == i) for i in range(len(fleet.ests))])
        applied = set()
        for i, payload in fixes:
            est = fleet.ests[i]
            if (id(est), id(payload)) in applied:
                continue  # a sharer has applied this fix to this very estimator
            applied.add((id(est), id(payload)))
            t_fix, pos, yaw, extra = payload
            # extra: only the fields reported, and of those what the nodes fuse
            est.update(t_fix, pos, yaw, **{k: v for k, v in extra.items() if k in self.fused})
        for kind, i, payload in arrived:
            if kind != "fix":
                j, gamma_j, rate_j, t_j, ref = payload
                fleet.ctrls[i].receive_neighbour(ids[j], gamma_j, rate_j, t_j)
                if ref is not None:                    # adaptive_speed: the capability it forwards
                    fleet.ctrls[i].receive_reference(*ref)

    def send_gammas(self, t: float, fleet: "_Fleet", sps: list) -> None:
        """Each vehicle whose turn it is sends ``(gamma, gamma_dot, t)`` to its neighbours, and with
        ``adaptive_speed`` the capability entry it forwards, in the same message (one loss draw)."""
        for i in range(len(self.next_nb)):
            if self.next_nb[i] <= t + 1e-9:
                self.next_nb[i] += self.nb_period
                ref = fleet.ctrls[i].reference_message(t)
                for j in self.neighbours[i]:
                    arr = self.nb_links[(i, j)].arrival(t)
                    if arr is not None:
                        self.queue.send(arr, "gamma", j, (i, fleet.ctrls[i].gamma, sps[i].gamma_dot, t, ref))

    def lost(self) -> dict:
        return {
            "target_fixes_lost": sum(l.lost for l in self.fix_links),
            "neighbour_messages_lost": sum(l.lost for l in self.nb_links.values()),
        }


@dataclass
class _Fleet:
    """Per-vehicle parts of a run, indexed like ``sc.vehicles``.

    Each vehicle has its own target estimator, fed the fixes that reach it. Estimators with
    the same config fed the same fixes are in the same state, bit for bit (the estimator is
    deterministic), so while vehicles' fixes coincide (no loss, no jitter: the paper's
    scenarios) they share one estimator object, which does the work once for all of them;
    :meth:`unshare_estimators` gives a vehicle its own copy the moment its fixes differ."""

    states: list   # truth, vm.VehicleState
    ctrls: list    # CmpfController
    ests: list     # TargetEstimator per vehicle; vehicles whose fixes have coincided share one
    eps: list      # epsilon_m as arrays, for the true MPF error
    navs: list = None    # sitl.navigation.Navigation, or None (the truth)
    poses: list = None   # the newest navigation solution each controller holds
    nav_delay_s: float = 0.0    # [node] nav_delay_s: the solution's age each node dead-reckons over
    predictors: list = None     # mpf_outer.latency.PosePredictor per vehicle, with nav_delay_s > 0

    @classmethod
    def start(cls, sc: Scenario) -> "_Fleet":
        # the fourth child of the scenario's SeedSequence (the first three are _Network's), one per vehicle
        nav_seeds = np.random.SeedSequence(sc.seed, spawn_key=(3,)).spawn(len(sc.vehicles))
        nav_delay_s = float((sc.nodes.node if sc.nodes is not None else {}).get("nav_delay_s", 0.0))
        return cls(
            nav_delay_s=nav_delay_s,
            # (uncapped: a node stops on a pose older than its telemetry timeout; the simulation has none)
            predictors=[PosePredictor(max_horizon_s=math.inf) for _ in sc.vehicles] if nav_delay_s > 0.0 else None,
            navs=[None if v.navigation is None else Navigation(v.navigation, np.random.default_rng(s))
                  for v, s in zip(sc.vehicles, nav_seeds)],
            poses=[None] * len(sc.vehicles),
            states=[vm.VehicleState.start(sc.dim, np.array(v.start_pos_ned_m), v.start_yaw_rad)
                    for v in sc.vehicles],
            ctrls=[CmpfController(v.controller, v.path, gamma0=v.gamma0_m, vehicle_id=v.id,
                                 formation_paths=[u.path for u in sc.vehicles]) for v in sc.vehicles],
            ests=[TargetEstimator(sc.estimator)] * len(sc.vehicles),  # shared until their fixes differ
            eps=[np.array(v.controller.epsilon_m) for v in sc.vehicles],
        )

    def unshare_estimators(self, inputs: list) -> None:
        """Before vehicle ``i`` is fed ``inputs[i]`` (any comparable summary of what it is about to
        receive), give every vehicle that shares an estimator with another one but is about to be
        fed something else a copy of its own, so that sharers always see the same inputs."""
        first: dict = {}  # id(estimator) -> the inputs of the first vehicle that keeps it
        for i, est in enumerate(self.ests):
            kept = first.setdefault(id(est), inputs[i])
            if inputs[i] != kept:
                key = (id(est), inputs[i])  # vehicles that leave together share the copy
                if key not in first:
                    first[key] = copy.deepcopy(est)
                self.ests[i] = first[key]


def _empty_trace(steps: int, N: int, dim: int, dt_c: float) -> Trace:
    return Trace(
        t=np.arange(steps) * dt_c,
        target_pos_ned_m=np.zeros((steps, 2)), target_yaw_rad=np.zeros(steps),
        pos_ned_m=np.zeros((steps, N, dim)), yaw_rad=np.zeros((steps, N)),
        mpf_error_m=np.zeros((steps, N)), gamma_m=np.zeros((steps, N)),
        speed_cmd_ms=np.zeros((steps, N)), yaw_rate_cmd_rads=np.zeros((steps, N)),
        saturated=np.zeros((steps, N), bool), turning=np.zeros((steps, N), bool),
        v_r=np.zeros((steps, N)), g_e=np.zeros((steps, N)), g_w=np.zeros((steps, N)),
        d_v_hat_ned_ms=np.zeros((steps, N, dim)), d_w_hat_rads=np.zeros((steps, N)),
        target_vel_err_ms=np.full((steps, N), np.nan), target_vel_est_ned_ms=np.full((steps, N, 2), np.nan),
        target_vel_true_ned_ms=np.zeros((steps, 2)),
    )


def _count_setpoint(res: SimResult, sp, limits) -> None:
    res.setpoints += 1
    finite = math.isfinite(sp.speed_ms) and all(map(math.isfinite, sp.rates_rads))
    if not finite:
        res.setpoints_nan += 1
    elif not _within_limits(sp, limits):
        res.setpoints_out_of_limits += 1


class _Recorder:
    """The trace's per-vehicle columns, gathered as one row of floats per vehicle and written
    into an array once per control instant, then spread into the :class:`Trace` at the end
    (fifteen numpy item writes per vehicle and step cost more than the rest of the recording).

    A row: ||e||, position (dim), yaw, gamma, speed and yaw-rate commands, saturated, turning,
    v_r, g_e, g_w, d_v_hat (dim; zeros without observer), d_w_hat (yaw), target velocity error
    and estimate (2; NaN while the estimate is invalid)."""

    def __init__(self, steps: int, N: int, dim: int):
        self.dim = dim
        self.data = np.zeros((steps, N, 2 * dim + 14))
        self._rows: list = []
        self._zeros = (0.0,) * (dim + 1)
        self._nan3 = (math.nan,) * 3

    def add(self, st, gamma_m: float, sp, mpf_error_m: float, vel_est: tuple | None) -> None:
        """Vehicle after vehicle, in order; ``vel_est`` is ``(error, v_n, v_e)`` of the estimate or None."""
        obs = (*sp.d_v_hat_ned_ms, sp.d_w_hat_rads[-1]) if sp.d_v_hat_ned_ms else self._zeros
        self._rows.append((mpf_error_m, *st.pos_ned_m.tolist(), st.yaw_rad, gamma_m, sp.speed_ms,
                           sp.yaw_rate_rads, sp.saturated, sp.mode == "turning", sp.v_r, sp.g_e, sp.g_w,
                           *obs, *(vel_est or self._nan3)))

    def end_step(self, k: int) -> None:
        self.data[k] = self._rows
        self._rows = []

    def fill(self, tr: Trace) -> None:
        d, n = self.data, self.dim
        tr.mpf_error_m[:] = d[:, :, 0]
        tr.pos_ned_m[:] = d[:, :, 1:1 + n]
        (tr.yaw_rad[:], tr.gamma_m[:], tr.speed_cmd_ms[:], tr.yaw_rate_cmd_rads[:], sat, turn, tr.v_r[:],
         tr.g_e[:], tr.g_w[:]) = np.moveaxis(d[:, :, 1 + n:10 + n], 2, 0)
        tr.saturated[:], tr.turning[:] = sat != 0.0, turn != 0.0
        tr.d_v_hat_ned_ms[:] = d[:, :, 10 + n:10 + 2 * n]
        tr.d_w_hat_rads[:] = d[:, :, 10 + 2 * n]
        tr.target_vel_err_ms[:] = d[:, :, 11 + 2 * n]
        tr.target_vel_est_ned_ms[:] = d[:, :, 12 + 2 * n:14 + 2 * n]


def _control(sc: Scenario, fleet: _Fleet, tgt, k: int, t: float, res: SimResult, rec: _Recorder,
             true_target: bool = False):
    """Every controller at control instant ``k`` (time ``t``) on its own target estimate (or, with
    ``true_target``, on the true target); the setpoints, counted and recorded with the MPF error
    against the true target, and the estimates (None while invalid)."""
    dim = sc.dim
    tr = res.trace
    planar = dim == 2
    if planar:  # the true target on floats, for the planar form of the MPF error (5)
        x_t, y_t = tgt.pos_ned_m.tolist()
        c_t, s_t = math.cos(tgt.yaw_rad), math.sin(tgt.yaw_rad)
    else:
        R_t_true = rotation(tgt.yaw_rad, dim)
        p_t_true = np.array([tgt.pos_ned_m[0], tgt.pos_ned_m[1], 0.0])
    v_tn, v_te = tgt.vel_ned_ms.tolist()
    tr.target_pos_ned_m[k] = tgt.pos_ned_m
    tr.target_yaw_rad[k] = tgt.yaw_rad
    tr.target_vel_true_ned_ms[k] = tgt.vel_ned_ms
    truth_in = TargetInput(tgt.pos_ned_m, tgt.yaw_rad, tgt.vel_ned_ms, tgt.yaw_rate_rads) if true_target else None
    sps, ests = [], []
    estimates = {}  # id(estimator) -> its estimate at t: vehicles sharing one (see _Fleet) ask once
    for i, (vehicle, st, ctrl) in enumerate(zip(sc.vehicles, fleet.states, fleet.ctrls)):
        shared = fleet.ests[i]
        est = estimates[id(shared)] if id(shared) in estimates else estimates.setdefault(id(shared), shared.estimate(t))
        ests.append(est)
        vel_est = None
        if est is not None:
            e_vn, e_ve = est.vel_ned_ms.tolist()
            vel_est = (math.hypot(e_vn - v_tn, e_ve - v_te), e_vn, e_ve)
        pos_nav, R_nav = _navigation(sc, fleet, i, t, st, dim)
        # (a TargetEstimate carries the four fields of a TargetInput, so it is handed over as it is)
        sp = ctrl.step(t, pos_nav, R_nav, truth_in if true_target else est)
        sps.append(sp)
        if fleet.predictors is not None:
            fleet.predictors[i].sent(t, sp.yaw_rate_rads)
        _count_setpoint(res, sp, vehicle.controller.limits)
        if planar:
            x, y = st.pos_ned_m.tolist()
            c, s = st.R.item(0), st.R.item(2)       # R = [[c, -s], [s, c]]
            px, py, _, _ = vehicle.path.evaluate_planar(ctrl.gamma)
            e1, e2 = vehicle.controller.epsilon_m
            ex, ey = law.planar_mpf_error(x, y, c, s, e1, e2, x_t, y_t, c_t, s_t, px, py)
            e_norm = math.sqrt(ex * ex + ey * ey)
        else:
            p_path = vehicle.path.position(ctrl.gamma)
            e_true = law.mpf_error(st.pos_ned_m, st.R, fleet.eps[i], law.desired_position(p_t_true, R_t_true, p_path))
            e_norm = math.sqrt(float(e_true @ e_true))
        rec.add(st, ctrl.gamma, sp, e_norm, vel_est)
    rec.end_step(k)
    return sps, ests


def _navigation(sc: Scenario, fleet: _Fleet, i: int, t: float, st, dim: int):
    """Vehicle ``i``'s pose as its controller sees it at ``t``: the truth, or (with ``[navigation]``)
    the newest solution of its navigation, which records the truth at every control instant and makes
    a solution every ``1 / rate_hz`` s; with ``[node] nav_delay_s``, that solution dead-reckoned from
    ``nav_delay_s`` before its stamp to ``t`` with its own ground velocity and the yaw rates sent, as
    :meth:`mpf_outer.ownnav.OwnNavigation.predict` does on a node."""
    nav = fleet.navs[i]
    if nav is None:
        if fleet.predictors is None:
            return st.pos_ned_m, st.R
        # told of a delay the truth does not have: the node dead-reckons the pose it is given as if
        # it were nav_delay_s old, as a node would against the SITL (Scenario.nav_delay_mismatches)
        vn, ve = _ground_velocity_ne(sc, st, t)
        _, (north, east), yaw = fleet.predictors[i].predict(t - fleet.nav_delay_s, st.pos_ned_m, st.yaw_rad,
                                                            (vn, ve), float(st.rates_rads[-1]), t, 0.0)
        pos = np.array([north, east]) if dim == 2 else np.array([north, east, st.pos_ned_m[2]])
        return pos, rotation(yaw, dim)
    if fleet.predictors is None:
        nav.record(t, st.pos_ned_m, st.yaw_rad)
    else:
        nav.record(t, st.pos_ned_m, st.yaw_rad, (*_ground_velocity_ne(sc, st, t), float(st.rates_rads[-1])))
    held = fleet.poses[i]
    if held is None or t >= held.t + 1.0 / nav.cfg.rate_hz - 1e-9:
        held = fleet.poses[i] = nav.solution(t)
    if fleet.predictors is None:
        return held.pos_ned_m, rotation(held.yaw_rad, dim)
    vn, ve, rate = held.extra
    _, (north, east), yaw = fleet.predictors[i].predict(held.t - fleet.nav_delay_s, held.pos_ned_m, held.yaw_rad,
                                                        (vn, ve), rate, t, 0.0)
    pos = np.array([north, east]) if dim == 2 else np.array([north, east, held.pos_ned_m[2]])
    return pos, rotation(yaw, dim)


def _ground_velocity_ne(sc: Scenario, st, t: float) -> tuple:
    """The vehicle's true horizontal velocity over ground at ``t`` (through the water, current and sea),
    which its navigation reports with its position (as the SITL's GLOBAL_POSITION_INT vx, vy)."""
    cur = sc.current.velocity_ned(t, st.pos_ned_m)
    if sc.sea is not None:
        cur = cur + sc.sea.velocity_ned(t, st.pos_ned_m)
    v = st.R[:, 0] * st.speed_ms + cur[: st.dim]
    if st.sway_ms != 0.0:
        v = v + st.R[:, 1] * st.sway_ms
    return float(v[0]), float(v[1])


def _physics(sc: Scenario, fleet: _Fleet, tgt, sps: list, t: float, sub: int, dt_p: float, rate_dist):
    """Vehicles and target over one control period, ``sub`` steps of ``dt_p``, commands held;
    returns the target's new state (the vehicles' are replaced in ``fleet.states``)."""
    states = fleet.states
    for s in range(sub):
        tp = t + s * dt_p
        for i in range(len(states)):
            st = states[i]
            cur = sc.current.velocity_ned(tp, st.pos_ned_m)
            rd = rate_dist
            if sc.sea is not None:     # waves and turbulence: through the same two disturbances of eq. (1)
                cur = cur + sc.sea.velocity_ned(tp, st.pos_ned_m)
                rd = _with_yaw_rate(rd, sc.sea.yaw_rate(tp, st.pos_ned_m), sc.dim)
            states[i] = vm.step(st, sc.vehicles[i].model, sps[i].speed_ms, sps[i].rates_rads, dt_p,
                                current_ned_ms=cur, rate_disturbance_rads=rd)
        tgt = sc.target.step(tgt, dt_p)
    return tgt


def _rate_disturbance(sc: Scenario):
    """The scenario's yaw-rate disturbance in the model's form: None, a float (2D) or (p, q, r) (3D)."""
    if sc.rate_disturbance_rads == 0.0:
        return None
    return sc.rate_disturbance_rads if sc.dim == 2 else np.array([0.0, 0.0, sc.rate_disturbance_rads])


def _with_yaw_rate(rate_dist, yaw_rate_rads: float, dim: int):
    """The scenario's rate disturbance (None, a float, or (p, q, r)) plus a yaw rate (the waves')."""
    if dim == 2:
        return (rate_dist or 0.0) + yaw_rate_rads
    base = np.zeros(3) if rate_dist is None else np.asarray(rate_dist, float)
    return base + np.array([0.0, 0.0, yaw_rate_rads])


def _fused_keywords(sc: Scenario) -> frozenset:
    """The estimator keywords of what the target reports that the nodes fuse (``[node] target_fields``,
    as each node would read it)."""
    from mpf_outer.node import NodeConfig
    node = sc.nodes.node if sc.nodes is not None else {}
    fields = node.get("target_fields", NodeConfig.__dataclass_fields__["target_fields"].default)
    return frozenset(ESTIMATOR_KEYWORDS[f] for f in fields if f in ESTIMATOR_KEYWORDS)


def simulate(sc: Scenario, progress=None, *, true_target: bool = False, on_step=None) -> SimResult:
    """Run ``sc`` to its end; ``progress(t_s, duration_s)`` is called now and then.

    Each control instant: target fixes leave the target, what has arrived is delivered, the
    controllers run (on their estimates, or with ``true_target`` on the true target), neighbour
    messages leave, ``on_step(k, t, tgt, fleet, setpoints, estimates)`` sees the instant, and the
    physics runs to the next instant."""
    wall0 = time.perf_counter()
    dt_c = 1.0 / sc.control_rate_hz
    sub = max(1, int(round(sc.physics_rate_hz / sc.control_rate_hz)))
    dt_p = dt_c / sub
    steps = int(round(sc.duration_s * sc.control_rate_hz))

    if sc.target is None:
        raise ConfigError("target.type: 'external' has no model; the simulation needs circle, straight, stationary or track")
    net = _Network(sc)
    fleet = _Fleet.start(sc)
    tgt = sc.target.initial()
    rate_dist = _rate_disturbance(sc)
    ids = [v.id for v in sc.vehicles]
    res = SimResult(sc, _empty_trace(steps, len(sc.vehicles), sc.dim, dt_c), ids)
    rec = _Recorder(steps, len(sc.vehicles), sc.dim)
    progress_every = max(1, steps // 50)

    for k in range(steps):
        t = k * dt_c
        net.send_fixes(t, tgt)
        net.deliver(t, fleet, ids)
        sps, ests = _control(sc, fleet, tgt, k, t, res, rec, true_target)
        net.send_gammas(t, fleet, sps)
        if on_step is not None:
            on_step(k, t, tgt, fleet, sps, ests)
        tgt = _physics(sc, fleet, tgt, sps, t, sub, dt_p, rate_dist)
        if progress is not None and k % progress_every == 0:
            progress(t, sc.duration_s)

    rec.fill(res.trace)
    res.counters = {
        **net.lost(),
        "estimator": [dict(vars(e.stats)) if hasattr(e, "stats") else {} for e in fleet.ests],
        "controller_invalid_inputs": [c.invalid_inputs for c in fleet.ctrls],
        "target_input": "truth" if true_target else "estimate",
    }
    res.wall_s = time.perf_counter() - wall0
    return res


def _simulate_seed(args) -> SimResult:
    sc, seed, true_target = args
    return simulate(sc.with_overrides(seed=seed), true_target=true_target)


def simulate_seeds(sc: Scenario, seeds, *, workers: int | None = None, true_target: bool = False) -> list:
    """``simulate`` of ``sc`` once per seed, on a pool of ``workers`` processes (default: one per
    core, at most one per seed), the results in the order of ``seeds``.

    Each run is the ordinary one, in its own process, so the results are those of ``simulate``
    with that seed, bit for bit. The batch is only as fast as the cores it gets: it steps the
    runs side by side, one per core, not on shared arrays. ``workers=1`` runs them here, one
    after the other."""
    import concurrent.futures
    import multiprocessing
    import os

    seeds = list(seeds)
    n = min(len(seeds), workers or os.cpu_count() or 1)
    jobs = [(sc, seed, true_target) for seed in seeds]
    if n <= 1:
        return [_simulate_seed(j) for j in jobs]
    # fork where there is one (Linux): no re-import per worker; spawn elsewhere
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
        return list(pool.map(_simulate_seed, jobs))

