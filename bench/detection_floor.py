"""Where the MPF error of a target scenario comes from: the estimate, the detection, or the control.

    python3 bench/detection_floor.py [--seeds N] [--scenarios a,b]

Each scenario is run by ``fleet.sim`` (the in-process simulation ``mpf-fleet sim`` runs) three
times per seed, with the controllers fed:

- ``estimate``: the node's target estimator (the default IMM) on the scenario's fixes;
- ``told``: the same fixes into :class:`bench.estimator.ToldTheManoeuvres`, a CT filter that the
  truth tells when the target turns or changes speed (the detection floor: no estimator
  detects a manoeuvre sooner than this one is told of it, so what it leaves is what fixes of
  this noise allow with these models, and the gap to ``estimate`` is the cost of detecting);
- ``true``: the true target state (``--true-target``: the control floor).

The told floor is one for targets whose manoeuvres are scripted (legs, turns, stops: the
built-in target scenarios). A replayed track (``track-example``) changes its rate and speed a
little at every sample, so the told filter is told of a manoeuvre at every fix and runs on the
manoeuvre PSDs throughout: worse than the IMM (MPF p95 1.8 m against 1.2), not a floor; it can
still be given with ``--scenarios``.

Printed per scenario and mode: medians over the seeds of the worst vehicle's MPF error p95 and
max, of the path-variable disagreement p95 (m), and of the largest speed-command total variation
(m/s^2) and limit-to-limit switches a minute of any vehicle, as ``fleet.metrics`` computes them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from estimator import ToldTheManoeuvres  # noqa: E402  (bench/estimator.py)

from fleet import sim  # noqa: E402
from fleet.metrics import compute_metrics  # noqa: E402
from fleet.scenario import load_scenario  # noqa: E402

SCENARIOS = ("paper-dob3", "survey-zigzag", "survey-zigzag-reported", "stop-and-go")
MODES = ("estimate", "told", "true")
TRUTH_DT_S = 0.01


def truth(sc):
    """The scenario's target sampled every TRUTH_DT_S: t, pos (n, 2), yaw, vel (n, 2), yaw rate."""
    model, n = sc.target, int(sc.duration_s / TRUTH_DT_S) + 200
    s = model.initial()
    pos, yaw, vel, rate = np.empty((n, 2)), np.empty(n), np.empty((n, 2)), np.empty(n)
    for i in range(n):
        if i:
            s = model.step(s, TRUTH_DT_S)
        pos[i], yaw[i], vel[i], rate[i] = s.pos_ned_m[:2], s.yaw_rad, s.vel_ned_ms[:2], s.yaw_rate_rads
    return np.arange(n) * TRUTH_DT_S, pos, yaw, vel, rate


def run(sc, mode: str) -> tuple[float, ...]:
    """(worst vehicle's MPF error p95, its max, the path-variable disagreement p95, the largest speed
    command total variation and limit-to-limit switches per minute) of one run."""
    default = sim.TargetEstimator
    if mode == "told":
        tr = truth(sc)
        sim.TargetEstimator = lambda cfg: ToldTheManoeuvres(cfg, tr)
    try:
        m = compute_metrics(sim.simulate(sc, true_target=mode == "true"))
    finally:
        sim.TargetEstimator = default
    vs = m["vehicles"].values()
    return (max(v["mpf_error_p95_m"] for v in vs), max(v["mpf_error_max_m"] for v in vs),
            m["gamma_disagreement_p95_m"], max(v["speed_cmd_total_variation_ms2"] for v in vs),
            max(v["limit_switches_per_min"] for v in vs))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 1..N (default 5)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = ap.parse_args(argv)
    print(f"medians over seeds 1-{args.seeds}; worst vehicle's MPF error p95 / max, path-variable disagreement "
          f"p95; largest speed-command total variation and limit-to-limit switches a minute")
    print(f"{'scenario':<24}{'mode':<10}{'p95 m':>7}{'max m':>7}{'disagr m':>9}{'TV m/s2':>9}{'sw/min':>7}"
          f"   per seed p95")
    for name in args.scenarios.split(","):
        t0 = time.monotonic()
        for mode in MODES:
            rows = [run(load_scenario(name).with_overrides(seed=s), mode) for s in range(1, args.seeds + 1)]
            med = [statistics.median(r[i] for r in rows) for i in range(5)]
            print(f"{name:<24}{mode:<10}{med[0]:>7.2f}{med[1]:>7.2f}{med[2]:>9.2f}{med[3]:>9.3f}{med[4]:>7.2f}   "
                  f"{' '.join(f'{r[0]:.2f}' for r in rows)}", flush=True)
        print(f"  ({time.monotonic() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
