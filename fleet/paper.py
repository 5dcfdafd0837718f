"""Reproduce the paper's experiments: every built-in scenario over many seeds,
the medians, and the claims they must support.

    mpf-fleet paper [--seeds 10] [--duration 900] [--workers 2] [--json FILE] [--sea]

The claims (section 4.2 of the paper, and our bounds, tighter than its field
figures of MPF error < 3 m and path-variable error < 4 m):

* on the identical set-up of paper-exp1 / paper-exp2 / paper-dob3 the MPF error
  ranks nominal (10) > sliding mode (10)-(11) > with observer (17), and the
  chattering sliding mode > with observer;
* the observer variants reach mpf_error_p95 <= 0.6 m (paper-dob3, paper-exp3),
  path-variable disagreement p95 <= 2.0 m (paper-dob3), <= 3.0 m (paper-exp3);
* the target estimator's velocity error RMS <= 0.05 m/s;
* no setpoint is ever NaN or out of limits.

With ``--sea``, the two laws of the chattering claim under a real sea and a real vehicle's own
navigation instead (issue 12), each with a standard GNSS receiver (paper-exp2-sea, paper-dob3-sea)
and with RTK-class position (the ``-rtk`` variants): the chattering of the two laws compared as in
calm water, whichever way it comes out, and the goal mpf_error_p95 <= 0.8 m (worst vehicle) and
gamma_disagreement_p95 <= 1.0 m for paper-dob3-sea-rtk. The goal is not claimed with the standard
receiver: the MPF error is measured against the truth, and a vehicle that knows its position to
1.2 m of drift is that far from its path wherever the controller puts it (about 2.9 m at p95 from
the drift alone); its figures are in the table.

Statistics are medians over seeds; per-vehicle figures are the worst vehicle's
median.
"""

from __future__ import annotations

import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from .metrics import compute_metrics
from .scenario import load_scenario
from .sim import simulate

RANKED = ("paper-exp1", "paper-exp2", "paper-dob3")
ALL = ("paper-exp1", "paper-exp2", "paper-dob3", "paper-exp3")
SEA = ("paper-exp2-sea", "paper-dob3-sea", "paper-exp2-sea-rtk", "paper-dob3-sea-rtk")
SEA_GOAL = "paper-dob3-sea-rtk"     # the sea scenario the position goal is claimed on (docstring)


def _run_one(job) -> dict:
    name, seed, duration = job
    sc = load_scenario(name).with_overrides(seed=seed, duration_s=duration)
    return compute_metrics(simulate(sc))


def run_matrix(names=ALL, seeds=range(1, 11), duration_s: float = 900.0, workers: int = 2,
               progress=None) -> dict:
    """``{scenario: [metrics per seed]}``, runs spread over ``workers`` processes."""
    jobs = [(n, s, duration_s) for n in names for s in seeds]
    out = {n: [] for n in names}
    if workers <= 1:
        results = map(_run_one, jobs)
    else:
        pool = ProcessPoolExecutor(max_workers=workers)
        results = pool.map(_run_one, jobs)
    try:
        for k, ((name, _, _), m) in enumerate(zip(jobs, results)):
            out[name].append(m)
            if progress is not None:
                progress(k + 1, len(jobs))
    finally:
        if workers > 1:
            pool.shutdown()
    return out


def _fleet_mean(m: dict, key: str) -> float:
    return statistics.fmean(v[key] for v in m["vehicles"].values())


def summarise(runs: list[dict]) -> dict:
    """Medians over seeds of one scenario's metrics."""
    med = statistics.median
    vids = list(runs[0]["vehicles"])
    return {
        "seeds": len(runs),
        "mpf_error_rms_m": med(_fleet_mean(m, "mpf_error_rms_m") for m in runs),
        "mpf_error_p95_m": med(_fleet_mean(m, "mpf_error_p95_m") for m in runs),
        "mpf_error_p95_worst_vehicle_m": max(med(m["vehicles"][v]["mpf_error_p95_m"] for m in runs) for v in vids),
        "yaw_rate_total_variation_rads": med(_fleet_mean(m, "yaw_rate_total_variation_rads") for m in runs),
        "saturated_fraction": med(_fleet_mean(m, "saturated_fraction") for m in runs),
        "gamma_disagreement_p95_m": med(m["gamma_disagreement_p95_m"] for m in runs),
        "target_velocity_error_rms_ms": med(m["target_velocity_error_rms_ms"] for m in runs),
        "bad_setpoints": sum(m["setpoints_nan"] + m["setpoints_out_of_limits"] for m in runs),
        "wall_s_median": med(m["wall_s"] for m in runs),
    }


@dataclass(frozen=True)
class Claim:
    text: str
    value: str
    ok: bool


def claims(summary: dict) -> list[Claim]:
    s = summary
    out = []
    if all(n in s for n in RANKED):
        e = [s[n]["mpf_error_rms_m"] for n in RANKED]
        out.append(Claim("MPF error rms: nominal > sliding mode > observer",
                         " > ".join(f"{x:.3f}" for x in e) + " m", e[0] > e[1] > e[2]))
        tv = [s[n]["yaw_rate_total_variation_rads"] for n in RANKED[1:]]
        out.append(Claim("chattering (yaw-rate TV): sliding mode > observer",
                         " > ".join(f"{x:.4f}" for x in tv) + " rad/s/s", tv[0] > tv[1]))
    for pair, where in ((SEA[:2], ""), (SEA[2:], ", RTK-class position")):
        if all(n in s for n in pair):
            tv = [s[n]["yaw_rate_total_variation_rads"] for n in pair]
            out.append(Claim(f"in the sea{where}, chattering (yaw-rate TV): sliding mode > observer",
                             " > ".join(f"{x:.4f}" for x in tv) + " rad/s/s", tv[0] > tv[1]))
    if SEA_GOAL in s:
        p95, g = s[SEA_GOAL]["mpf_error_p95_worst_vehicle_m"], s[SEA_GOAL]["gamma_disagreement_p95_m"]
        out.append(Claim(f"{SEA_GOAL}: mpf_error_p95 <= 0.8 m (worst vehicle)", f"{p95:.3f} m", p95 <= 0.8))
        out.append(Claim(f"{SEA_GOAL}: gamma_disagreement_p95 <= 1.0 m", f"{g:.3f} m", g <= 1.0))
    for name, gd in (("paper-dob3", 2.0), ("paper-exp3", 3.0)):
        if name in s:
            p95 = s[name]["mpf_error_p95_worst_vehicle_m"]
            out.append(Claim(f"{name}: mpf_error_p95 <= 0.6 m (worst vehicle)", f"{p95:.3f} m", p95 <= 0.6))
            g = s[name]["gamma_disagreement_p95_m"]
            out.append(Claim(f"{name}: gamma_disagreement_p95 <= {gd} m", f"{g:.3f} m", g <= gd))
    for name, v in s.items():
        out.append(Claim(f"{name}: target_velocity_error_rms <= 0.05 m/s",
                         f"{v['target_velocity_error_rms_ms']:.4f} m/s", v["target_velocity_error_rms_ms"] <= 0.05))
        out.append(Claim(f"{name}: no NaN or out-of-limit setpoint", str(v["bad_setpoints"]), v["bad_setpoints"] == 0))
    return out


def table(summary: dict) -> str:
    head = (f"{'scenario':14s} {'seeds':>5s} {'err rms':>8s} {'err p95':>8s} {'worst p95':>9s} "
            f"{'yaw TV':>8s} {'sat %':>6s} {'gamma p95':>9s} {'v_t err':>8s}")
    units = f"{'':14s} {'':>5s} {'[m]':>8s} {'[m]':>8s} {'[m]':>9s} {'[1/s2]':>8s} {'':>6s} {'[m]':>9s} {'[m/s]':>8s}"
    rows = [head, units]
    for name, v in summary.items():
        rows.append(
            f"{name:14s} {v['seeds']:5d} {v['mpf_error_rms_m']:8.3f} {v['mpf_error_p95_m']:8.3f} "
            f"{v['mpf_error_p95_worst_vehicle_m']:9.3f} {v['yaw_rate_total_variation_rads']:8.4f} "
            f"{100 * v['saturated_fraction']:6.1f} {v['gamma_disagreement_p95_m']:9.3f} "
            f"{v['target_velocity_error_rms_ms']:8.4f}"
        )
    return "\n".join(rows)
