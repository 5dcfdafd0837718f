"""Bench of the target estimator: model x scenario -> velocity, position and heading RMS.

    python3 bench/estimator.py [--seeds N] [--quick]

Truth: a unicycle with a crab angle (course = yaw + crab), integrated at 100 Hz.
Fixes at 1 Hz (timestamps exact, delivered ``LATENCY_S`` late) with 1 m position and
1 degree heading noise; the estimate is queried at 10 Hz and compared with the truth
after a 300 s transient over 900 s. Scenarios:

- ``circle``: the paper's target, a 60 m circle clockwise in NED (yaw increasing) at 0.5 m/s;
- ``manoeuvre``: straight at 0.5 m/s, a 0.05 rad/s turn (t = 400..460 s, 3 rad), straight,
  speed 0.5 -> 1.0 m/s over t = 700..720 s, straight;
- ``crab``: the paper's circle with the course 10 degrees off the heading;
- ``gap``: the circle with 30 s silences at t = 500 s and 900 s (RMS over valid estimates only).

The baseline ``fd`` is the naive one: last fix position and heading, velocity from the
finite difference of the last two fixes (1.41 m/s per axis, so 2.0 m/s as a vector norm).
All errors are vector norms (position, velocity) or wrapped angles (yaw). ``rej``/``reset``
are the estimator's gate rejections and re-initialisations per run; ``upd us``/``est us`` the
mean wall time of one update() / estimate() call.
"""

from __future__ import annotations

import argparse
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

T_END_S = 1200.0
T_TRANSIENT_S = 300.0
SIM_DT_S = 0.01
LATENCY_S = 0.3
POS_NOISE_M = 1.0
HEADING_NOISE_RAD = math.radians(1.0)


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
    raise ValueError(name)


def truth(name: str):
    """Truth sampled every SIM_DT_S: t, pos (n, 2), yaw, vel (n, 2), yaw rate."""
    speed_f, rate_f, crab = _profile(name)
    t = np.arange(0.0, T_END_S + 2.0, SIM_DT_S)
    speed, rate = speed_f(t), rate_f(t)
    yaw = 0.3 + np.concatenate(([0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * SIM_DT_S)))
    course = yaw + crab
    vel = np.stack([speed * np.cos(course), speed * np.sin(course)], axis=1)
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * SIM_DT_S, axis=0)])
    return t, pos, yaw, vel, rate


def run(name: str, estimator_factory, seed: int):
    """RMS (vel, pos, heading) of an estimator and of the fd baseline, and estimator stats."""
    rng = np.random.default_rng(seed)
    t, pos, yaw, vel, _ = truth(name)
    per_s = int(round(1.0 / SIM_DT_S))
    fix_idx = np.arange(0, int(T_END_S) + 1) * per_s
    fixes = [
        (
            float(t[i]),
            pos[i] + rng.normal(0.0, POS_NOISE_M, 2),
            float(wrap_pi(yaw[i] + rng.normal(0.0, HEADING_NOISE_RAD))),
        )
        for i in fix_idx
    ]
    if name == "gap":
        fixes = [f for f in fixes if not (500.0 < f[0] < 530.0 or 900.0 < f[0] < 930.0)]
    est = estimator_factory()
    eval_idx = np.arange(0, int(T_END_S * 10) + 1) * (per_s // 10)
    k = 0
    last, prev = None, None
    err = {"est": ([], [], []), "fd": ([], [], [])}
    t_upd = t_est = 0.0
    n_upd = n_est = 0
    for i in eval_idx:
        tk = float(t[i])
        while k < len(fixes) and fixes[k][0] + LATENCY_S <= tk + 1e-9:
            c0 = time.perf_counter()
            est.update(*fixes[k])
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
            err["est"][0].append(np.linalg.norm(e.vel_ned_ms - vel[i]))
            err["est"][1].append(np.linalg.norm(e.pos_ned_m - pos[i]))
            err["est"][2].append(wrap_pi(e.yaw_rad - yaw[i]))
        if prev is not None and tk - last[0] <= 5.0:
            v_fd = (last[1] - prev[1]) / (last[0] - prev[0])
            err["fd"][0].append(np.linalg.norm(v_fd - vel[i]))
            err["fd"][1].append(np.linalg.norm(last[1] - pos[i]))
            err["fd"][2].append(wrap_pi(last[2] - yaw[i]))
    rms = {key: tuple(math.sqrt(np.mean(np.square(v))) if v else math.nan for v in vals) for key, vals in err.items()}
    return rms, est.stats, 1e6 * t_upd / max(n_upd, 1), 1e6 * t_est / max(n_est, 1)


CONFIGS = {
    "imm (default)": EstimatorConfig(),
    "ct quiet": EstimatorConfig(model="ct"),  # the IMM's quiet model alone (default PSDs)
    "ct 1e-5/1e-8": EstimatorConfig(model="ct", accel_psd=1e-5, yaw_accel_psd=1e-8),
    "ct 1e-3/1e-5": EstimatorConfig(model="ct", accel_psd=1e-3, yaw_accel_psd=1e-5),  # the manoeuvre model alone
    "cv 1e-4/1e-8": EstimatorConfig(model="cv", accel_psd=1e-4, yaw_accel_psd=1e-8),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="Monte Carlo runs per cell (seeds 0..N-1)")
    ap.add_argument("--scenarios", default="circle,manoeuvre,crab,gap")
    args = ap.parse_args(argv)
    scenarios = args.scenarios.split(",")
    print(f"RMS after {T_TRANSIENT_S:.0f} s over {T_END_S - T_TRANSIENT_S:.0f} s at 10 Hz, "
          f"mean of {args.seeds} seeds; fixes 1 Hz, {POS_NOISE_M} m / 1 deg, {LATENCY_S} s latency")
    print(f"{'model':<14}{'scenario':<11}{'vel m/s':>9}{'pos m':>8}{'yaw rad':>9}"
          f"{'rej':>6}{'reset':>6}{'upd us':>8}{'est us':>8}")
    fd_rows = {}
    for label, cfg in CONFIGS.items():
        for sc in scenarios:
            acc = []
            for seed in range(args.seeds):
                rms, stats, us_upd, us_est = run(sc, lambda: TargetEstimator(cfg), seed)
                acc.append((*rms["est"], stats.fixes_rejected, stats.resets, us_upd, us_est))
                fd_rows.setdefault(sc, []).append(rms["fd"])
            m = np.mean(np.array(acc), axis=0)
            print(f"{label:<14}{sc:<11}{m[0]:>9.4f}{m[1]:>8.3f}{m[2]:>9.5f}{m[3]:>6.1f}{m[4]:>6.1f}"
                  f"{m[5]:>8.0f}{m[6]:>8.1f}")
    for sc in scenarios:
        m = np.mean(np.array(fd_rows[sc]), axis=0)
        print(f"{'fd baseline':<14}{sc:<11}{m[0]:>9.4f}{m[1]:>8.3f}{m[2]:>9.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
