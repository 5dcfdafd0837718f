"""Cost of one control step, and the in-process simulation's speed.

    python3 bench/step.py [--repeat N] [--duration S] [--json FILE]

Prints microseconds per controller step (2D and 3D, each law variant), the
cost of the pieces around it (target estimate, vehicle model), and simulated
seconds per wall second for the 3-vehicle paper scenarios. Figures depend on
the machine; the ratios between them do not much.

The batch figure (``sim_batch_x``) is ``--batch-seeds`` runs of paper-dob3 (seeds
1..N) through ``fleet.sim.simulate_seeds``: ordinary runs on a process pool, one
worker per core (``--workers``), N x simulated seconds / wall seconds of the whole
batch. It is not a vectorised batch: it scales with the cores the machine gives
it (2 on the reference machine, shared), and the JSON says how many workers ran.
"""

from __future__ import annotations

import os

# one BLAS thread: the matrices are tiny and spinning BLAS threads distort timings
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import numpy as np

from fleet.scenario import load_scenario
from fleet.sim import simulate, simulate_seeds
from mpf_outer.config import ControllerConfig, Limits
from mpf_outer.controller import CmpfController, TargetInput
from mpf_outer.estimator import TargetEstimator
from mpf_outer.geometry import rot2, rot3
from mpf_outer.paths import Circle, Helix
from sitl import model as vm


def per_call_us(fn, n: int, repeat: int) -> float:
    """Best-of-``repeat`` mean cost of ``fn(k)`` over ``n`` calls, in microseconds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for k in range(n):
            fn(k)
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def controller_step_us(dim: int, variant: str, repeat: int) -> float:
    rho, obs = {"nominal": (0.0, False), "sliding": (0.2, False), "observer": (0.2, True)}[variant]
    if dim == 2:
        cfg = ControllerConfig(rho_ms=rho, observer=obs)
        ctrl = CmpfController(cfg, Circle(radius_m=25.0))
        pos, R = np.array([20.0, 5.0]), rot2(0.3)
        tgt = TargetInput(np.array([1.0, 2.0]), 0.2, np.array([0.5, 0.01]), 0.0083)
    else:
        cfg = ControllerConfig(dim=3, epsilon_m=(1.0, 0.0, 0.0), rho_ms=rho, observer=obs,
                               limits=Limits(speed_max_ms=2.0))
        ctrl = CmpfController(cfg, Helix(radius_m=20.0, climb_per_turn_m=5.0))
        pos, R = np.array([20.0, 5.0, 2.0]), rot3(0.05, 0.1, 0.3)
        tgt = TargetInput(np.array([1.0, 2.0]), 0.2, np.array([0.5, 0.01]), 0.0083)
    for j in range(3):
        ctrl.receive_neighbour(j, 0.0, 1.0, 0.0)
    return per_call_us(lambda k: ctrl.step(0.1 * k, pos, R, tgt), 5000, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--duration", type=float, default=900.0)
    ap.add_argument("--batch-seeds", type=int, default=20, help="runs in the batch figure (0: skip it)")
    ap.add_argument("--workers", type=int, default=None, help="processes of the batch (default: one per core)")
    ap.add_argument("--json", metavar="FILE", help="also write step_2d_us, step_3d_us (the observer law), "
                                                   "sim_single_x (paper-dob3) and sim_batch_x to FILE")
    args = ap.parse_args()

    print("control step per vehicle (best of %d, microseconds)" % args.repeat)
    print(f"  {'law':10s} {'2D':>8s} {'3D':>8s}")
    steps_us = {}
    for variant in ("nominal", "sliding", "observer"):
        steps_us[variant] = (controller_step_us(2, variant, args.repeat), controller_step_us(3, variant, args.repeat))
        print(f"  {variant:10s} {steps_us[variant][0]:8.1f} {steps_us[variant][1]:8.1f}")

    est = TargetEstimator()
    rng = np.random.default_rng(0)
    for k in range(30):
        est.update(float(k), np.array([0.5 * k, 0.0]) + rng.normal(0, 1, 2), 0.0)
    t_est = per_call_us(lambda k: est.estimate(30.0 + 1e-4 * k), 5000, args.repeat)
    cfg = vm.VehicleConfig()
    st = vm.VehicleState.start(2, np.zeros(2), 0.0)
    cur = np.array([0.1, 0.2])
    t_model = per_call_us(lambda k: vm.step(st, cfg, 1.0, 0.1, 0.1, current_ned_ms=cur), 5000, args.repeat)
    print(f"  target estimate (prediction to the control instant): {t_est:.1f} us")
    print(f"  vehicle model, one 0.1 s step:                       {t_model:.1f} us")

    print(f"\nin-process simulation, {args.duration:.0f} s simulated (best of 3)")
    speed_x, cpu_x = {}, {}
    for name in ("paper-exp1", "paper-dob3"):
        sc = load_scenario(name).with_overrides(duration_s=args.duration)
        walls, cpus = [], []
        for _ in range(3):
            c0 = time.process_time()
            walls.append(simulate(sc).wall_s)
            cpus.append(time.process_time() - c0)
        w = min(walls)
        steps = len(sc.vehicles) * sc.duration_s * sc.control_rate_hz
        speed_x[name] = sc.duration_s / w
        cpu_x[name] = sc.duration_s / min(cpus)
        print(f"  {name:11s} {len(sc.vehicles)} vehicles: {w:6.2f} s wall, {sc.duration_s / w:6.0f}x real time, "
              f"{w / steps * 1e6:5.1f} us per vehicle-step all in (spread {statistics.pstdev(walls):.2f} s; "
              f"on CPU time {cpu_x[name]:.0f}x)")

    batch_x, workers = None, None
    if args.batch_seeds > 0:
        sc = load_scenario("paper-dob3").with_overrides(duration_s=args.duration)
        seeds = range(1, args.batch_seeds + 1)
        workers = min(args.batch_seeds, args.workers or os.cpu_count() or 1)
        t0 = time.perf_counter()
        simulate_seeds(sc, seeds, workers=workers)
        w = time.perf_counter() - t0
        batch_x = args.batch_seeds * sc.duration_s / w
        print(f"  batch: {args.batch_seeds} seeds of paper-dob3 on a pool of {workers} processes "
              f"({os.cpu_count()} cores): {w:6.2f} s wall, {batch_x:6.0f}x real time per run "
              f"(ordinary runs side by side, not vectorised: the figure scales with the cores)")
    if args.json:
        import json
        import platform

        with open(args.json, "w") as fh:
            json.dump({"step_2d_us": steps_us["observer"][0], "step_3d_us": steps_us["observer"][1],
                       "steps_us": {k: {"2d": a, "3d": b} for k, (a, b) in steps_us.items()},
                       "sim_single_x": speed_x["paper-dob3"], "sim_x": speed_x, "sim_cpu_x": cpu_x,
                       "sim_batch_x": batch_x,
                       "sim_batch": None if batch_x is None else {
                           "method": "process pool (fleet.sim.simulate_seeds), not vectorised",
                           "scenario": "paper-dob3", "seeds": args.batch_seeds, "workers": workers,
                           "duration_s": args.duration},
                       "python": platform.python_version(), "machine": platform.machine(),
                       "cores": os.cpu_count()}, fh, indent=2)
        print(f"written to {args.json}")


if __name__ == "__main__":
    main()
