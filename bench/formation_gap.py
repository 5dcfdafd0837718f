"""How far a formation must part for every vehicle to stay within its speed limit: a lower bound on
the path-variable spread, whatever the progress law, along one run of a scenario.

At each instant vehicle i's virtual point moves through the water at ``a_i + b_i gamma_dot_i``
(``mpf_outer.coordination.feasible_rate_interval``: the target's motion at the point less the
current, and the path's gradient), so the rates that keep it within ``speed_max`` form an interval
``[lo_i, hi_i]``. While the intervals have no rate in common, some two vehicles' path variables
part at least at ``gap = max_i lo_i - min_j hi_j``; its integral over a window is the spread no
progress law avoids there without a vehicle asking more than it can give. The intervals are taken
at the run's own positions on the paths, from the TRUE target and current (``--true-target``), so
the figure is a bound along that run, not over every possible one.

    python3 bench/formation_gap.py [SCENARIO] [--seed K] [--rotation-correction vehicle|formation|feasible]

It prints the time with no common rate after the transient, the spread that forces, and the
longest windows.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.scenario import load_scenario  # noqa: E402
from fleet.sim import simulate  # noqa: E402
from mpf_outer.coordination import planar_feasible_rates  # noqa: E402


def gaps(sc, trace) -> np.ndarray:
    """``gap(t)`` (m/s, 0 where the vehicles' intervals meet) on the trace's grid."""
    paths = [v.path for v in sc.vehicles]
    limits = [v.controller.limits.speed_max_ms for v in sc.vehicles]
    t, yaw, vt = trace.t, trace.target_yaw_rad, trace.target_vel_true_ned_ms
    w = np.gradient(np.unwrap(yaw), t)
    out = np.zeros(len(t))
    for k in range(len(t)):
        ct, st = math.cos(yaw[k]), math.sin(yaw[k])
        lo_max, hi_min = -math.inf, math.inf
        for i, path in enumerate(paths):
            px, py, gx, gy = path.evaluate_planar(float(trace.gamma_m[k, i]))
            c = sc.current.velocity_ned(float(t[k]), trace.pos_ned_m[k, i])
            lo, hi = planar_feasible_rates(vt[k, 0], vt[k, 1], w[k], ct, st, px, py, gx, gy, c[0], c[1], limits[i])
            lo_max, hi_min = max(lo_max, lo), min(hi_min, hi)
        out[k] = max(0.0, lo_max - hi_min)
    return out


def windows(t, gap, dt) -> list[tuple[float, float, float]]:
    """(start, end, integral of the gap) of each stretch with no common rate."""
    out, start, acc = [], None, 0.0
    for k in range(len(t)):
        if gap[k] > 0.0:
            start = t[k] if start is None else start
            acc += gap[k] * dt[k]
        elif start is not None:
            out.append((start, t[k], acc))
            start, acc = None, 0.0
    if start is not None:
        out.append((start, t[-1], acc))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default="ring5-strong-current")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rotation-correction", choices=("vehicle", "formation", "feasible"), default=None,
                    help="the run's (default: the scenario's)")
    args = ap.parse_args(argv)
    patch = {"controller": {"rotation_correction": args.rotation_correction}} if args.rotation_correction else {}
    sc = load_scenario(args.scenario).with_overrides(seed=args.seed, patch=patch)
    if sc.dim != 2 or len(sc.vehicles) < 2:
        ap.error("a planar scenario of two or more vehicles")
    print(f"{sc.name}, seed {sc.seed}, rotation_correction {sc.vehicles[0].controller.rotation_correction!r}, "
          f"the true target: running...", flush=True)
    tr = simulate(sc, true_target=True).trace
    gap = gaps(sc, tr)
    dt = np.diff(tr.t, prepend=tr.t[0])
    after = tr.t >= sc.transient_s
    span = tr.t[after][-1] - tr.t[after][0]
    wins = [w for w in windows(tr.t[after], gap[after], dt[after]) if w[2] > 0.01]
    print(f"no rate common to every vehicle for {np.sum(dt[after & (gap > 0)]):.0f} s of the {span:.0f} s after "
          f"the transient; the spread that forces: {np.sum(gap[after] * dt[after]):.1f} m in all")
    for start, end, acc in sorted(wins, key=lambda w: -w[2])[:5]:
        print(f"  {start:7.0f}-{end:.0f} s: at least {acc:.1f} m apart by its end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
