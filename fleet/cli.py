"""``mpf-fleet``: run fleets of CMPF vehicles.

    mpf-fleet sim SCENARIO [--seed N] [--duration S] [--json FILE] [--noise-free]
    mpf-fleet paper [--seeds N] [--duration S] [--workers N] [--json FILE]
    mpf-fleet scenarios

SCENARIO is a built-in name (``mpf-fleet scenarios`` lists them) or a fleet
file path. Exit status: 0 on success, 2 on a bad argument or fleet file, 1 when
the run failed its own health checks (a NaN or out-of-limit setpoint).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from mpf_outer.errors import MpfError


def _gain_report(sc, metrics: dict, result) -> list[str]:
    """What the design helper says of this scenario's gains (bounds (12)/(19), consensus)."""
    import numpy as np

    from mpf_outer.coordination import laplacian
    from mpf_outer.design import consensus_report, rho_bound

    lines = []
    v0 = sc.vehicles[0]
    c = v0.controller
    cur = np.array([sc.current.velocity_ned(0.0, np.array(v.start_pos_ned_m)) for v in sc.vehicles])
    d_v = float(np.linalg.norm(cur, axis=1).max())
    tr = result.trace
    win = tr.t >= sc.transient_s
    ve = tr.target_vel_err_ms[win]
    v_err = float(np.nanpercentile(ve, 95)) if np.isfinite(ve).any() else float("nan")
    radius = max(v.path.max_radius() for v in sc.vehicles)
    if c.rho_ms > 0.0 or c.observer:
        eq = "(19)" if c.observer else "(12)"
        rb = rho_bound(c.rho_ms, c.epsilon_m, 0.0 if c.observer else d_v, abs(sc.rate_disturbance_rads),
                       v_err, 0.0, radius)
        note = " (observer errors taken as 0: a lower bound)" if c.observer else ""
        lines.append(rb.describe(eq) + note)
    L = laplacian(len(sc.vehicles), sc.communication.edges)
    lines.append(consensus_report(L, c.k_c, sc.communication.link.period_s).describe())
    return lines


def cmd_sim(args) -> int:
    from .metrics import compute_metrics, summary_table
    from .scenario import load_scenario
    from .sim import simulate

    sc = load_scenario(args.scenario)
    if args.seed is not None or args.duration is not None or args.noise_free:
        sc = sc.with_overrides(seed=args.seed, duration_s=args.duration, noise_free=args.noise_free)
    result = simulate(sc)
    metrics = compute_metrics(result)
    print(summary_table(metrics))
    for line in _gain_report(sc, metrics, result):
        print("gains: " + line)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(metrics, fh, indent=2)
        print(f"metrics written to {args.json}")
    healthy = metrics["setpoints_nan"] == 0 and metrics["setpoints_out_of_limits"] == 0
    return 0 if healthy else 1


def cmd_paper(args) -> int:
    from . import paper

    def progress(done, total):
        print(f"\r  {done}/{total} runs", end="", file=sys.stderr, flush=True)

    runs = paper.run_matrix(seeds=range(1, args.seeds + 1), duration_s=args.duration, workers=args.workers,
                            progress=progress)
    print(file=sys.stderr)
    summary = {name: paper.summarise(r) for name, r in runs.items()}
    print(paper.table(summary))
    print()
    results = paper.claims(summary)
    for c in results:
        print(f"  [{'pass' if c.ok else 'FAIL'}] {c.text}: {c.value}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"summary": summary, "claims": [vars(c) for c in results], "runs": runs}, fh, indent=2)
        print(f"written to {args.json}")
    return 0 if all(c.ok for c in results) else 1


def cmd_scenarios(args) -> int:
    from .scenario import BUILTIN, load_scenario

    for name in BUILTIN:
        print(f"{name:12s} {load_scenario(name).description}")
    return 0


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpf-fleet", description="Run fleets of CMPF vehicles (Reis et al. 2019).")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sim", help="in-process simulation of a scenario, much faster than real time")
    s.add_argument("scenario", help="built-in name (see `mpf-fleet scenarios`) or a fleet file path")
    s.add_argument("--seed", type=_seed, help="random seed (default: the scenario's)")
    s.add_argument("--duration", type=_positive_float, metavar="S", help="simulated seconds (default: 900)")
    s.add_argument("--json", metavar="FILE", help="write the metrics as JSON to FILE")
    s.add_argument("--noise-free", action="store_true",
                   help="no noise on target fixes and no message loss (currents and lags stay)")
    s.set_defaults(func=cmd_sim)
    pp = sub.add_parser("paper", help="reproduce the paper's experiments over many seeds and check its claims")
    pp.add_argument("--seeds", type=_seed, default=10, help="seeds 1..N (default 10)")
    pp.add_argument("--duration", type=_positive_float, default=900.0, metavar="S")
    pp.add_argument("--workers", type=_seed, default=2, help="processes (default 2)")
    pp.add_argument("--json", metavar="FILE")
    pp.set_defaults(func=cmd_paper)
    sub.add_parser("scenarios", help="list the built-in scenarios").set_defaults(func=cmd_scenarios)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MpfError as exc:
        print(f"mpf-fleet: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
