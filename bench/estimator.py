"""Bench of the target estimator: model x reported fields x scenario -> errors and turn lags.

    python3 bench/estimator.py [--seeds N] [--scenarios a,b] [--configs a,b] [--fields a,b]

Truth integrated at 100 Hz (the zig-zag by ``sitl.target.StraightTarget``, exact arcs).
Fixes at 1 Hz (timestamps exact, delivered ``LATENCY_S`` late) with 1 m position and
1 degree heading noise; the estimate is queried at 10 Hz and compared with the truth
after a 300 s transient over 900 s. Scenarios:

- ``circle``: the paper's target, a 60 m circle clockwise in NED (yaw increasing) at 0.5 m/s;
- ``manoeuvre``: straight at 0.5 m/s, a 0.05 rad/s turn (t = 400..460 s, 3 rad), straight,
  speed 0.5 -> 1.0 m/s over t = 700..720 s, straight;
- ``crab``: the paper's circle with the course 10 degrees off the heading;
- ``gap``: the circle with 30 s silences at t = 500 s and 900 s (RMS over valid estimates only);
- ``zigzag``: a survey line's zig-zag at 1.2 m/s, 90 degree turns at 3 deg/s (30 s each,
  the yaw rate a step) alternately right and left, starting 130-190 s apart (:data:`ZIGZAG_TURNS`);
- ``zigzag-smooth``: the same turns with a finite yaw acceleration (the rate ramps over 6 s
  at 0.5 deg/s^2, the turn still 90 degrees).

Reported fields (``--fields``): ``pose`` (position + heading, the paper's target), ``vel``
(+ NED velocity, ``VEL_NOISE_MS`` per axis), ``vel+rate`` (+ yaw rate, ``RATE_NOISE_RADS``),
``cogsog`` (+ COG/SOG from the true ground velocity, ``VEL_NOISE_MS`` / ``COG_NOISE_RAD``).

Columns: ``pos``/``vel``/``yaw`` RMS and p95 of the error norms (m, m/s, rad, wrapped);
``on s``/``off s``: the lag of the yaw-rate estimate behind the truth at a turn's onset /
end (from the truth's crossing half the turn rate to the estimate's, mean over the turns
after the transient; zig-zags only); ``fp95``/``fv95``: p95 of the worst position /
velocity error of three formation points 25 m from the target, 120 degrees apart in its
frame (p + R(psi) d and v + r S R(psi) d: where the vehicles are told to be and how fast
it moves, what the MPF error sees); ``rej``/``reset`` the gate rejections and
re-initialisations per run; ``upd us``/``est us`` the mean wall time of one update() /
estimate() call.

``told (floor)`` is the detection floor (:class:`ToldTheManoeuvres`): a CT filter told by the truth
when each manoeuvre happens; the gap between it and the default is the cost of detecting them.

The baseline ``fd`` is the naive one: last fix position and heading, velocity from the
finite difference of the last two fixes (1.41 m/s per axis, so 2.0 m/s as a vector norm).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

# small matrices: BLAS threads only add overhead (and noise to the timings)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mpf_outer.estimator import EstimatorConfig, TargetEstimator
from mpf_outer.geometry import wrap_pi
from sitl.target import StraightTarget

T_END_S = 1200.0
T_TRANSIENT_S = 300.0
SIM_DT_S = 0.01
LATENCY_S = 0.3
POS_NOISE_M = 1.0
HEADING_NOISE_RAD = math.radians(1.0)
VEL_NOISE_MS = 0.1
RATE_NOISE_RADS = math.radians(0.5)
COG_NOISE_RAD = math.radians(2.0)
ZIGZAG_SPEED_MS = 1.2
ZIGZAG_RATE_RADS = math.radians(3.0)
ZIGZAG_RAMP_S = 6.0
# (start_s, duration_s, turn_rad): 90 degrees at 3 deg/s, alternately right and left
ZIGZAG_TURNS = tuple(
    (t0, 30.0, (math.pi / 2) * (1 if k % 2 == 0 else -1))
    for k, t0 in enumerate((150.0, 320.0, 470.0, 650.0, 800.0, 990.0, 1130.0))
)
FIELDS = ("pose", "vel", "vel+rate", "cogsog")
# formation points: a vehicle's place 25 m from the target, 120 degrees apart, in the target's frame
FORMATION_RADIUS_M = 25.0
_FP = FORMATION_RADIUS_M * np.array([[math.cos(a), math.sin(a)] for a in (0.0, 2.0 * math.pi / 3, -2.0 * math.pi / 3)])


def formation_errors(e, p, yaw, v, r):
    """Worst position and velocity error of the formation points: p + R(yaw) d, v + r S R(yaw) d."""
    def points(pos, psi, vel, rate):
        c, s = math.cos(psi), math.sin(psi)
        d = _FP @ np.array([[c, s], [-s, c]])  # rows R(psi) d
        return pos + d, vel + rate * np.stack([-d[:, 1], d[:, 0]], axis=1)
    pe, ve = points(e.pos_ned_m, e.yaw_rad, e.vel_ned_ms, e.yaw_rate_rads)
    pt, vt = points(p, yaw, v, r)
    return float(np.max(np.linalg.norm(pe - pt, axis=1))), float(np.max(np.linalg.norm(ve - vt, axis=1)))


def _profile(name: str):
    """(speed_ms(t), yaw_rate_rads(t), crab_rad) of a scenario, vectorised in t."""
    r_circle = 0.5 / 60.0
    if name in ("circle", "gap"):
        return (lambda t: np.full_like(t, 0.5)), (lambda t: np.full_like(t, r_circle)), 0.0
    if name == "crab":
        return (lambda t: np.full_like(t, 0.5)), (lambda t: np.full_like(t, r_circle)), math.radians(10.0)
    if name == "manoeuvre":
        def speed(t):
            return 0.5 + 0.5 * np.clip((t - 700.0) / 20.0, 0.0, 1.0)

        def rate(t):
            return np.where((t >= 400.0) & (t < 460.0), 0.05, 0.0)

        return speed, rate, 0.0
    if name == "zigzag-smooth":
        def rate(t):
            r = np.zeros_like(t)
            for t0, du, turn in ZIGZAG_TURNS:
                w = abs(turn) / du  # the peak rate; the ramps keep the turn's angle
                shape = np.clip((t - t0) / ZIGZAG_RAMP_S, 0.0, 1.0) - np.clip((t - t0 - du) / ZIGZAG_RAMP_S, 0.0, 1.0)
                r += math.copysign(w, turn) * shape
            return r

        return (lambda t: np.full_like(t, ZIGZAG_SPEED_MS)), rate, 0.0
    raise ValueError(name)


def _zigzag_truth(t):
    """The zig-zag by sitl.target.StraightTarget, stepped at SIM_DT_S (exact arcs)."""
    tgt = StraightTarget(heading_rad=0.3, speed_ms=ZIGZAG_SPEED_MS, turns=ZIGZAG_TURNS)
    s = tgt.initial(0.0)
    pos, yaw, vel, rate = (np.empty((len(t), 2)), np.empty(len(t)), np.empty((len(t), 2)), np.empty(len(t)))
    for i in range(len(t)):
        if i:
            s = tgt.step(s, float(t[i] - t[i - 1]))
        pos[i], yaw[i], vel[i], rate[i] = s.pos_ned_m, s.yaw_rad, s.vel_ned_ms, s.yaw_rate_rads
    return t, pos, yaw, vel, rate


def truth(name: str):
    """Truth sampled every SIM_DT_S: t, pos (n, 2), yaw, vel (n, 2), yaw rate."""
    t = np.arange(0.0, T_END_S + 2.0, SIM_DT_S)
    if name == "zigzag":
        return _zigzag_truth(t)
    speed_f, rate_f, crab = _profile(name)
    speed, rate = speed_f(t), rate_f(t)
    yaw = 0.3 + np.concatenate(([0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * SIM_DT_S)))
    course = yaw + crab
    vel = np.stack([speed * np.cos(course), speed * np.sin(course)], axis=1)
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * SIM_DT_S, axis=0)])
    return t, pos, yaw, vel, rate


def make_fixes(name: str, fields: str, seed: int, tr):
    """1 Hz fixes (t, pos, yaw, keywords) with the scenario's gaps; the noise is drawn per seed."""
    rng = np.random.default_rng(seed)
    t, pos, yaw, vel, rate = tr
    per_s = int(round(1.0 / SIM_DT_S))
    fixes = []
    for i in np.arange(0, int(T_END_S) + 1) * per_s:
        p = pos[i] + rng.normal(0.0, POS_NOISE_M, 2)
        y = float(wrap_pi(yaw[i] + rng.normal(0.0, HEADING_NOISE_RAD)))
        kw = {}
        if fields in ("vel", "vel+rate"):
            kw["vel_ned_ms"] = vel[i] + rng.normal(0.0, VEL_NOISE_MS, 2)
        if fields == "vel+rate":
            kw["yaw_rate_rads"] = float(rate[i] + rng.normal(0.0, RATE_NOISE_RADS))
        if fields == "cogsog":
            v = vel[i] + rng.normal(0.0, VEL_NOISE_MS, 2)
            kw["sog_ms"], kw["cog_rad"] = float(np.hypot(*v)), float(math.atan2(v[1], v[0]))
        fixes.append((float(t[i]), p, y, kw))
    if name == "gap":
        fixes = [f for f in fixes if not (500.0 < f[0] < 530.0 or 900.0 < f[0] < 930.0)]
    return fixes


def turn_lags(t_eval, r_est, r_true):
    """Mean lag (s) of the yaw-rate estimate behind the truth at a turn's onset and at its end.

    Onset: from the truth's rate reaching half the turn's peak rate to the estimate's doing so;
    end: from the truth's falling below half to the estimate's (sign-aware, 60 s at most).
    """
    on, off = [], []
    for t0, du, turn in ZIGZAG_TURNS:
        if t0 < T_TRANSIENT_S or t0 + du + 60.0 > T_END_S:
            continue
        sgn, half = math.copysign(1.0, turn), 0.5 * abs(turn) / du
        for start, out, above in ((t0 - 5.0, on, True), (t0 + 0.5 * du, off, False)):
            sel = (t_eval >= start) & (t_eval < start + 60.0)
            ts, est, tru = t_eval[sel], sgn * r_est[sel], sgn * r_true[sel]
            hit_t = (tru >= half) if above else (tru < half)
            hit_e = (est >= half) if above else (est < half)
            t_true = ts[np.argmax(hit_t)]
            t_est = ts[np.argmax(hit_e & (ts >= t_true - 5.0))] if (hit_e & (ts >= t_true - 5.0)).any() else ts[-1]
            out.append(float(t_est - t_true))
    return (float(np.mean(on)), float(np.mean(off))) if on else (math.nan, math.nan)


def _stats(errs):
    a = np.abs(np.asarray(errs, dtype=float))
    return (math.sqrt(float(np.mean(a * a))), float(np.percentile(a, 95))) if a.size else (math.nan, math.nan)


def run(name: str, estimator_factory, seed: int, fields: str = "pose", tr=None):
    """Errors (rms, p95 of pos, vel, yaw), turn lags, fd baseline RMS, stats and timings."""
    tr = tr or truth(name)
    t, pos, yaw, vel, rate = tr
    fixes = make_fixes(name, fields, seed, tr)
    per_s = int(round(1.0 / SIM_DT_S))
    est = estimator_factory()
    k = 0
    last, prev = None, None
    err, fd = ([], [], [], [], []), ([], [], [])
    t_ev, r_ev, r_tr = [], [], []
    t_upd = t_est = 0.0
    n_upd = n_est = 0
    for i in np.arange(0, int(T_END_S * 10) + 1) * (per_s // 10):
        tk = float(t[i])
        while k < len(fixes) and fixes[k][0] + LATENCY_S <= tk + 1e-9:
            tf, p, y, kw = fixes[k]
            c0 = time.perf_counter()
            est.update(tf, p, y, **kw)
            t_upd += time.perf_counter() - c0
            n_upd += 1
            prev, last = last, fixes[k]
            k += 1
        c0 = time.perf_counter()
        e = est.estimate(tk)
        t_est += time.perf_counter() - c0
        n_est += 1
        if tk < T_TRANSIENT_S:
            continue
        if e is not None:
            err[0].append(np.linalg.norm(e.pos_ned_m - pos[i]))
            err[1].append(np.linalg.norm(e.vel_ned_ms - vel[i]))
            err[2].append(wrap_pi(e.yaw_rad - yaw[i]))
            fp, fv = formation_errors(e, pos[i], yaw[i], vel[i], rate[i])
            err[3].append(fp)
            err[4].append(fv)
            t_ev.append(tk)
            r_ev.append(e.yaw_rate_rads)
            r_tr.append(rate[i])
        if prev is not None and tk - last[0] <= 5.0:
            fd[0].append(np.linalg.norm(last[1] - pos[i]))
            fd[1].append(np.linalg.norm((last[1] - prev[1]) / (last[0] - prev[0]) - vel[i]))
            fd[2].append(wrap_pi(last[2] - yaw[i]))
    lags = turn_lags(np.array(t_ev), np.array(r_ev), np.array(r_tr)) if name.startswith("zigzag") else (math.nan,) * 2
    row = (*[v for e in err[:3] for v in _stats(e)], *lags, _stats(err[3])[1], _stats(err[4])[1])
    fd_rms = tuple(_stats(e)[0] for e in fd)
    return row, fd_rms, est.stats, 1e6 * t_upd / max(n_upd, 1), 1e6 * t_est / max(n_est, 1)


class ToldTheManoeuvres(TargetEstimator):
    """The detection floor: one CT filter with the quiet PSDs, told by the truth when the target's
    yaw rate or speed changes between two fixes, and then given a yaw-acceleration PSD of
    :attr:`TURN_YAW_PSD` and the manoeuvre model's acceleration PSD (``imm_accel_psd``) for that
    step. No estimator can detect a manoeuvre sooner than this one is told of it, so what it leaves
    is what 1 Hz fixes of this noise allow with these models."""

    # the best of 1e-4, 3e-4, 1e-3, 1e-2 on zigzag-smooth, pose-only and vel+rate alike (fp95
    # 0.91 / 0.86 / 0.92 / 1.15 m from pose fixes); the IMM's onset model needs 1e-2 for a rate step
    TURN_YAW_PSD = 3e-4

    def __init__(self, config: EstimatorConfig, tr):
        super().__init__(dataclasses.replace(config, model="ct"))
        self._told, self._tr, self._t_last = config, tr, None

    def update(self, t_fix, *args, **kwargs):
        t, _, _, vel, rate = self._tr
        if self._t_last is not None and self._filters:
            sel = (t > self._t_last - 1e-9) & (t <= t_fix + 1e-9)
            turn = sel.any() and np.ptp(rate[sel]) > 1e-9
            speed = sel.any() and np.ptp(np.hypot(vel[sel, 0], vel[sel, 1])) > 1e-9
            c = self._told
            q_a = c.imm_accel_psd if speed else c.accel_psd
            self._filters[0].qc_diag = (0.0, 0.0, 0.0, q_a, q_a, self.TURN_YAW_PSD if turn else c.yaw_accel_psd)
        self._t_last = t_fix
        return super().update(t_fix, *args, **kwargs)


def _factory(label: str, cfg: EstimatorConfig, tr):
    if label == "told (floor)":
        return lambda: ToldTheManoeuvres(cfg, tr)
    return lambda: TargetEstimator(cfg)


CONFIGS = {
    "imm (default)": EstimatorConfig(),
    # ablations of the default's manoeuvre detection (see the estimator's docstring)
    "imm no hold": EstimatorConfig(imm_mix_threshold=0.0),  # the IMM's own mixing into the quiet model
    "imm quiet 1e4 s": EstimatorConfig(imm_quiet_s=10000.0),  # the old a-priori manoeuvre rate
    "ct quiet": EstimatorConfig(model="ct"),  # the IMM's quiet model alone (default PSDs)
    "ct 1e-5/1e-8": EstimatorConfig(model="ct", accel_psd=1e-5, yaw_accel_psd=1e-8),
    "ct 1e-3/1e-5": EstimatorConfig(model="ct", accel_psd=1e-3, yaw_accel_psd=1e-5),  # the manoeuvre model alone
    "cv 1e-4/1e-8": EstimatorConfig(model="cv", accel_psd=1e-4, yaw_accel_psd=1e-8),
    "told (floor)": EstimatorConfig(),  # ToldTheManoeuvres: the default's PSDs, the truth's timing
}


def main(argv=None) -> int:
    global VEL_NOISE_MS, RATE_NOISE_RADS  # --reported-noise sets them for make_fixes
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="Monte Carlo runs per cell (seeds 0..N-1)")
    ap.add_argument("--scenarios", default="circle,manoeuvre,crab,gap,zigzag,zigzag-smooth")
    ap.add_argument("--configs", default=",".join(CONFIGS), help="labels of CONFIGS")
    ap.add_argument("--fields", default="pose", help=f"reported fields, of {FIELDS}")
    ap.add_argument("--reported-noise", metavar="VEL_MS,RATE_DPS",
                    help=f"the reported velocity's and rate's 1-sigma, in the fixes and every config's estimator "
                         f"(default {VEL_NOISE_MS},{math.degrees(RATE_NOISE_RADS):g}; the target scenarios' 0.05,0.2)")
    args = ap.parse_args(argv)
    configs = dict(CONFIGS)
    if args.reported_noise:
        vel, rate = (float(x) for x in args.reported_noise.split(","))
        VEL_NOISE_MS, RATE_NOISE_RADS = vel, math.radians(rate)
        configs = {k: dataclasses.replace(c, vel_noise_ms=vel, yaw_rate_noise_rads=math.radians(rate))
                   for k, c in configs.items()}
    scenarios, fields = args.scenarios.split(","), args.fields.split(",")
    truths = {sc: truth(sc) for sc in scenarios}
    print(f"after {T_TRANSIENT_S:.0f} s over {T_END_S - T_TRANSIENT_S:.0f} s at 10 Hz, mean of {args.seeds} "
          f"seeds; fixes 1 Hz, {POS_NOISE_M} m / 1 deg, {LATENCY_S} s latency")
    print(f"{'model':<18}{'fields':<9}{'scenario':<14}{'pos rms':>8}{'p95':>7}{'vel rms':>8}{'p95':>7}"
          f"{'yaw rms':>8}{'p95':>7}{'on s':>6}{'off s':>6}{'fp95':>6}{'fv95':>6}{'rej':>5}{'reset':>6}{'upd us':>7}{'est us':>7}")
    fd_rows = {}
    for label in args.configs.split(","):
        cfg = configs[label]
        for fl in fields:
            for sc in scenarios:
                acc = []
                for seed in range(args.seeds):
                    row, fd_rms, st, us_upd, us_est = run(sc, _factory(label, cfg, truths[sc]), seed, fl, truths[sc])
                    acc.append((*row, st.fixes_rejected, st.resets, us_upd, us_est))
                    fd_rows.setdefault(sc, []).append(fd_rms)
                m = np.mean(np.array(acc), axis=0)
                print(f"{label:<18}{fl:<9}{sc:<14}{m[0]:>8.3f}{m[1]:>7.3f}{m[2]:>8.4f}{m[3]:>7.4f}{m[4]:>8.4f}"
                      f"{m[5]:>7.4f}{m[6]:>6.1f}{m[7]:>6.1f}{m[8]:>6.2f}{m[9]:>6.3f}{m[10]:>5.1f}{m[11]:>6.1f}{m[12]:>7.0f}{m[13]:>7.1f}",
                      flush=True)
    for sc in scenarios:
        m = np.mean(np.array(fd_rows[sc]), axis=0)
        print(f"{'fd baseline':<18}{'pose':<9}{sc:<14}{m[0]:>8.3f}{'':>7}{m[1]:>8.4f}{'':>7}{m[2]:>8.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
