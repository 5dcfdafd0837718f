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
* control at ``control_rate_hz``: each vehicle's controller runs on the true
  vehicle pose (the vehicles' own navigation is good) and on its *own*
  estimate of the target, predicted to the control instant;
* target fixes every ``target_fixes.period_s``, sampled from the true target
  with noise, each delivered to each vehicle after ``delay_s + U(0, jitter_s)``
  unless lost; the estimator gets the fix's own timestamp;
* each vehicle sends ``(gamma, gamma_dot, t)`` to its neighbours every
  ``communication.period_s`` (senders staggered over the period), with the
  link's loss and delay.

Messages are delivered at the first control instant at or after their arrival.
"""

from __future__ import annotations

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
from sitl import model as vm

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


def simulate(sc: Scenario, progress=None) -> SimResult:
    """Run ``sc`` to its end; ``progress(t_s, duration_s)`` is called now and then."""
    wall0 = time.perf_counter()
    N = len(sc.vehicles)
    dim = sc.dim
    ids = [v.id for v in sc.vehicles]
    dt_c = 1.0 / sc.control_rate_hz
    sub = max(1, int(round(sc.physics_rate_hz / sc.control_rate_hz)))
    dt_p = dt_c / sub
    steps = int(round(sc.duration_s * sc.control_rate_hz))

    seq = np.random.SeedSequence(sc.seed)
    s_fix, s_links = seq.spawn(2)
    rng_fix = np.random.default_rng(s_fix)
    link_seeds = iter(s_links.spawn(N + 2 * len(sc.communication.edges)))
    fix_links = [_Link(sc.fixes, np.random.default_rng(next(link_seeds))) for _ in range(N)]
    neighbours = {i: [] for i in range(N)}
    nb_links = {}
    for i, j in sc.communication.edges:
        neighbours[i].append(j)
        neighbours[j].append(i)
        nb_links[(i, j)] = _Link(sc.communication.link, np.random.default_rng(next(link_seeds)))
        nb_links[(j, i)] = _Link(sc.communication.link, np.random.default_rng(next(link_seeds)))

    states = [vm.VehicleState.start(dim, np.array(v.start_pos_ned_m), v.start_yaw_rad) for v in sc.vehicles]
    ctrls = [CmpfController(v.controller, v.path, gamma0=v.gamma0_m, vehicle_id=v.id) for v in sc.vehicles]
    ests = [TargetEstimator(sc.estimator) for _ in range(N)]
    eps = [np.array(v.controller.epsilon_m) for v in sc.vehicles]
    if sc.target is None:
        raise ConfigError("target.type: 'external' has no model; the simulation needs circle, straight or stationary")
    tgt = sc.target.initial()
    rate_dist = None
    if sc.rate_disturbance_rads != 0.0:
        rate_dist = sc.rate_disturbance_rads if dim == 2 else np.array([0.0, 0.0, sc.rate_disturbance_rads])

    tr = Trace(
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
    res = SimResult(sc, tr, ids)
    queue: list = []  # (arrival_t, seq, kind, recipient, payload)
    qseq = 0
    fix_period = sc.fixes.period_s
    next_fix = 0.0
    nb_period = sc.communication.link.period_s
    next_nb = [i * nb_period / N for i in range(N)]
    heading_sigma = math.radians(sc.fixes.heading_noise_deg)
    progress_every = max(1, steps // 50)

    for k in range(steps):
        t = k * dt_c
        # -- target fixes leave the target ------------------------------------
        while next_fix <= t + 1e-9:
            noise = rng_fix.normal(size=3)
            pos = tgt.pos_ned_m + sc.fixes.pos_noise_m * noise[:2]
            yaw = tgt.yaw_rad + heading_sigma * noise[2]
            for i in range(N):
                arr = fix_links[i].arrival(t)
                if arr is not None:
                    heapq.heappush(queue, (arr, qseq, "fix", i, (t, pos, yaw)))
                    qseq += 1
            next_fix += fix_period
        # -- deliver what has arrived --------------------------------------------
        while queue and queue[0][0] <= t + 1e-9:
            _, _, kind, i, payload = heapq.heappop(queue)
            if kind == "fix":
                ests[i].update(payload[0], payload[1], payload[2])
            else:
                j, gamma_j, rate_j, t_j = payload
                ctrls[i].receive_neighbour(ids[j], gamma_j, rate_j, t_j)
        # -- control ------------------------------------------------------------
        R_t_true = rotation(tgt.yaw_rad, dim)
        p_t_true = tgt.pos_ned_m if dim == 2 else np.array([tgt.pos_ned_m[0], tgt.pos_ned_m[1], 0.0])
        tr.target_pos_ned_m[k] = tgt.pos_ned_m
        tr.target_yaw_rad[k] = tgt.yaw_rad
        tr.target_vel_true_ned_ms[k] = tgt.vel_ned_ms
        sps = []
        for i in range(N):
            st = states[i]
            est = ests[i].estimate(t)
            target_in = None
            if est is not None:
                target_in = TargetInput(est.pos_ned_m, est.yaw_rad, est.vel_ned_ms, est.yaw_rate_rads)
                tr.target_vel_est_ned_ms[k, i] = est.vel_ned_ms
                tr.target_vel_err_ms[k, i] = math.hypot(*(est.vel_ned_ms - tgt.vel_ned_ms))
            sp = ctrls[i].step(t, st.pos_ned_m, st.R, target_in)
            sps.append(sp)
            res.setpoints += 1
            finite = math.isfinite(sp.speed_ms) and all(math.isfinite(r) for r in sp.rates_rads)
            if not finite:
                res.setpoints_nan += 1
            elif not _within_limits(sp, sc.vehicles[i].controller.limits):
                res.setpoints_out_of_limits += 1
            p_path = sc.vehicles[i].path.position(ctrls[i].gamma)
            e_true = law.mpf_error(st.pos_ned_m, st.R, eps[i], law.desired_position(p_t_true, R_t_true, p_path))
            tr.mpf_error_m[k, i] = math.sqrt(float(e_true @ e_true))
            tr.pos_ned_m[k, i] = st.pos_ned_m
            tr.yaw_rad[k, i] = st.yaw_rad
            tr.gamma_m[k, i] = ctrls[i].gamma
            tr.speed_cmd_ms[k, i] = sp.speed_ms
            tr.yaw_rate_cmd_rads[k, i] = sp.yaw_rate_rads
            tr.saturated[k, i] = sp.saturated
            tr.turning[k, i] = sp.mode == "turning"
            tr.v_r[k, i], tr.g_e[k, i], tr.g_w[k, i] = sp.v_r, sp.g_e, sp.g_w
            if sp.d_v_hat_ned_ms:
                tr.d_v_hat_ned_ms[k, i] = sp.d_v_hat_ned_ms
                tr.d_w_hat_rads[k, i] = sp.d_w_hat_rads[-1]
        # -- neighbour messages leave ----------------------------------------------
        for i in range(N):
            if next_nb[i] <= t + 1e-9:
                next_nb[i] += nb_period
                for j in neighbours[i]:
                    arr = nb_links[(i, j)].arrival(t)
                    if arr is not None:
                        heapq.heappush(queue, (arr, qseq, "gamma", j, (i, ctrls[i].gamma, sps[i].gamma_dot, t)))
                        qseq += 1
        # -- physics until the next control instant ------------------------------
        for s in range(sub):
            tp = t + s * dt_p
            for i in range(N):
                st = states[i]
                cur = sc.current.velocity_ned(tp, st.pos_ned_m)
                states[i] = vm.step(st, sc.vehicles[i].model, sps[i].speed_ms, sps[i].rates_rads, dt_p,
                                    current_ned_ms=cur, rate_disturbance_rads=rate_dist)
            tgt = sc.target.step(tgt, dt_p)
        if progress is not None and k % progress_every == 0:
            progress(t, sc.duration_s)

    res.counters = {
        "target_fixes_lost": sum(l.lost for l in fix_links),
        "neighbour_messages_lost": sum(l.lost for l in nb_links.values()),
        "estimator": [dict(vars(e.stats)) if hasattr(e, "stats") else {} for e in ests],
        "controller_invalid_inputs": [c.invalid_inputs for c in ctrls],
    }
    res.wall_s = time.perf_counter() - wall0
    return res
