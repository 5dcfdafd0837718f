"""The fault matrix over MAVLink loopback: `paper-dob3` with one fault (or a
few) per row, each judged against bounds tied to the paper's field figures.

Every row runs the loopback fleet (``fleet.launch.run_loopback``), by default
in lockstep with the faulty links simulated inside the SITL on its clock
(``sitl.lockstep``; with ``lockstep=False`` on the wall clock through
:class:`fleet.relay.FaultRelay` s), then reads its logs
(``fleet.report.load_run``). Times are simulated seconds from the mission's
start; the first ``TRANSIENT_S`` are the approach and are not judged.

Judged per row:

* outside the fault window (and its recovery): the worst vehicle's MPF error
  (true, against the SITL's target) p95 < ``ERR_BOUND_M`` = 3 m, the paper's
  field figure, and the path-variable disagreement p95 < ``GAMMA_BOUND_M`` =
  4 m, the paper's field figure;
* for a fault with an end (a silence, a blackout): the recovery time, from
  the fault's end until every vehicle's MPF error is back under
  ``RECOVERED_M`` = 1 m and stays there for ``SETTLE_S`` = 20 s, must be at
  most ``RECOVERY_BOUND_S`` = 60 s (one revolution of a vehicle around its
  25 m circle takes about 160 s; a minute is a third of one).

The healthy loopback run reaches 0.3 m and 0.4 m, so the bounds leave the
field's margin for what a fault may cost while it lasts.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpf_outer.errors import MpfError

from .metrics import common_period, gamma_spread
from .relay import Faults

ERR_BOUND_M, GAMMA_BOUND_M = 3.0, 4.0
RECOVERED_M, SETTLE_S, RECOVERY_BOUND_S = 1.0, 20.0, 60.0
TRANSIENT_S, DURATION_S, FAULT_AT_S = 150.0, 360.0, 200.0


@dataclass(frozen=True)
class Row:
    name: str
    faults: dict = field(default_factory=dict)
    window: tuple | None = None         # (t0, t1) of a fault with an end; None: the fault lasts the whole run
    events: tuple = ()                  # SITL events (sitl.events syntax): reboot, operator mode, outlier
    node_restarts: tuple = ()           # (vehicle id, t_kill, t_start): the node dies and a fresh one starts
    patch: dict = field(default_factory=dict)     # fleet-file tables laid over the scenario (e.g. the current)


def _current(speed_ms: float) -> dict:
    return {"environment": {"current": {"type": "constant", "speed_ms": speed_ms, "direction_deg": 45.0}}}


def matrix() -> list[Row]:
    a = FAULT_AT_S
    all_links = lambda f: {"vehicle": f, "target": f, "mesh": f}      # noqa: E731
    loss = [Row(f"{name} loss {int(p * 100)} %", {kind: Faults(loss=p, seed=11 + 10 * i + j)})
            for i, (name, kind) in enumerate((("target", "target"), ("neighbour", "mesh"),
                                              ("autopilot link", "vehicle")))
            for j, p in enumerate((0.1, 0.3, 0.5))]
    return [
        Row("baseline"),
        *loss,
        Row("200 ms delay + 50 ms jitter on all links", all_links(Faults(delay_s=0.2, jitter_s=0.05, seed=16))),
        Row("duplication 20 % + reordering 20 % on all links",
            all_links(Faults(duplicate=0.2, reorder=0.2, reorder_s=0.1, seed=17))),
        Row("target silent 30 s", {"target": Faults(blackouts=((a, a + 30.0),))}, (a, a + 30.0)),
        Row("neighbour 2 silent 60 s", {"mesh:2": Faults(blackouts=((a, a + 60.0),))}, (a, a + 60.0)),
        Row("autopilot link of vehicle 2 down 10 s", {"vehicle:2": Faults(blackouts=((a, a + 10.0),))},
            (a, a + 10.0)),
        Row("target fix 50 m off once (outlier)", events=(f"outlier:100:35.4,35.4@{a:g}",)),
        Row("node 2 killed and restarted 10 s later", window=(a, a + 10.0), node_restarts=((2, a, a + 10.0),)),
        Row("autopilot of vehicle 2 reboots", window=(a, a + 3.0), events=(f"reboot:2@{a:g}",)),
        Row("operator: vehicle 2 in HOLD for 30 s then GUIDED", window=(a, a + 30.0),
            events=(f"mode:2:HOLD@{a:g}", f"mode:2:GUIDED@{a + 30.0:g}")),
        Row("current 0.6 m/s (3 x rho)", patch=_current(0.6)),
        Row("current 1.0 m/s (5 x rho)", patch=_current(1.0)),
    ]


CI_ROWS = ("baseline", "target loss 30 %", "target silent 30 s")


def judge(result, row: Row) -> dict:
    tr = result.trace
    t = tr.t
    err = np.where(np.isnan(tr.mpf_error_m), -np.inf, tr.mpf_error_m)      # a vehicle without a node: unjudged
    worst = np.where(np.isfinite(err.max(axis=1)), err.max(axis=1), np.nan)
    spread = gamma_spread(tr.gamma_m, common_period(result))
    recovery = None
    excluded = np.zeros_like(t, dtype=bool)
    if row.window is not None:
        t0, t1 = row.window
        after = t >= t1
        bad = after & ~(worst < RECOVERED_M)
        last_bad = t[bad].max() if bad.any() else t1
        ok_until = t[after].max() if after.any() else t1
        recovery = float(last_bad - t1) if ok_until - last_bad >= SETTLE_S else math.inf
        excluded = (t >= t0) & (t < t1 + (recovery if math.isfinite(recovery) else math.inf))
    judged = (t >= TRANSIENT_S) & ~excluded & np.isfinite(worst) & np.isfinite(spread)
    err_p95 = float(np.percentile(worst[judged], 95)) if judged.any() else math.nan
    gam_p95 = float(np.percentile(spread[judged], 95)) if judged.any() else math.nan
    during = (t >= row.window[0]) & (t < row.window[1]) if row.window else np.zeros_like(judged)
    ok = err_p95 < ERR_BOUND_M and gam_p95 < GAMMA_BOUND_M and (recovery is None or recovery <= RECOVERY_BOUND_S)
    return {"row": row.name, "mpf_error_p95_m": err_p95, "gamma_disagreement_p95_m": gam_p95,
            "mpf_error_max_during_fault_m": float(np.nanmax(worst[during])) if np.isfinite(worst[during]).any()
            else None,
            "recovery_s": recovery, "pass": bool(ok)}


def row_scenario(row: Row, scenario: str = "paper-dob3"):
    from .scenario import load_scenario
    return load_scenario(scenario).with_overrides(duration_s=DURATION_S, patch=row.patch or None)


def run_row_in_process(row: Row, scenario: str = "paper-dob3") -> dict:
    """The row in one process (``fleet.memfleet``): the same nodes, SITL and faults on a simulated network."""
    from .memfleet import MemFleet

    run = MemFleet(row_scenario(row, scenario), faults=row.faults, events=row.events,
                   node_restarts=row.node_restarts).run(DURATION_S)
    verdict = judge(run, row)
    verdict["links"] = run.links
    verdict["node_log"] = [f"t={t:.1f} s [{vid}] {text}" for t, vid, text in run.log if t >= FAULT_AT_S - 1.0][:200]
    return verdict


def run_row(row: Row, out_dir, speedup: float | None = None, scenario: str = "paper-dob3",
            lockstep: bool = True) -> dict:
    from .launch import run_loopback
    from .report import load_run

    scn = row_scenario(row, scenario)
    record = run_loopback(scn, out_dir, speedup=speedup, duration_s=DURATION_S, progress=False, faults=row.faults,
                          events=row.events, node_restarts=row.node_restarts, lockstep=lockstep)
    try:
        verdict = judge(load_run(out_dir), row)
    except MpfError as exc:                  # a row whose run left no usable logs fails; the matrix goes on
        verdict = {"row": row.name, "mpf_error_p95_m": math.nan, "gamma_disagreement_p95_m": math.nan,
                   "mpf_error_max_during_fault_m": None, "recovery_s": None, "pass": False, "error": str(exc)}
    verdict["healthy_run"] = record["healthy"]
    verdict["pass"] = verdict["pass"] and record["healthy"]
    verdict["relays"] = record.get("relays", [])
    verdict["clock"] = record["clock"]
    verdict["speedup_reached"] = record.get("speedup_reached")
    verdict["problems"] = record["problems"]
    return verdict


def _in_process(args) -> dict:
    row, scenario = args
    return run_row_in_process(row, scenario)


def run_matrix_in_process(names=None, workers: int = 2, json_path=None, scenario: str = "paper-dob3",
                          progress=print) -> list[dict]:
    """Every row (or those named) in-process, ``workers`` at a time (each a process: rows are CPU-bound)."""
    import multiprocessing

    rows = [r for r in matrix() if names is None or r.name in names]
    results = [None] * len(rows)
    ctx = multiprocessing.get_context("spawn")          # no inherited state between rows
    with ctx.Pool(max(1, min(workers, len(rows)))) as pool:
        for k, res in enumerate(pool.imap(_in_process, [(r, scenario) for r in rows])):
            results[k] = res
            progress(f"[{k + 1}/{len(rows)}] {rows[k].name}: {'pass' if res['pass'] else 'FAIL'}")
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return results


def table(rows: list[dict]) -> str:
    lines = [f"{'fault':46s} {'err p95':>8s} {'gamma p95':>9s} {'max during':>10s} {'recovery':>9s}  verdict",
             f"{'':46s} {'[m]':>8s} {'[m]':>9s} {'[m]':>10s} {'[s]':>9s}"]
    for r in rows:
        during = "" if r["mpf_error_max_during_fault_m"] is None else f"{r['mpf_error_max_during_fault_m']:10.2f}"
        rec = "" if r["recovery_s"] is None else f"{r['recovery_s']:9.1f}"
        lines.append(f"{r['row'][:46]:46s} {r['mpf_error_p95_m']:8.2f} {r['gamma_disagreement_p95_m']:9.2f} "
                     f"{during:>10s} {rec:>9s}  {'pass' if r['pass'] else 'FAIL'}")
    lines.append(f"bounds: err p95 < {ERR_BOUND_M} m, gamma p95 < {GAMMA_BOUND_M} m (the paper's field figures), "
                 f"recovery to < {RECOVERED_M} m within {RECOVERY_BOUND_S:.0f} s")
    return "\n".join(lines)


def run_matrix(names=None, speedup: float | None = None, json_path=None, keep_dir=None, progress=print,
               lockstep: bool = True) -> list[dict]:
    rows = [r for r in matrix() if names is None or r.name in names]
    results = []
    with tempfile.TemporaryDirectory(prefix="mpf-faults-") as tmp:
        base = Path(keep_dir or tmp)
        for k, row in enumerate(rows):
            progress(f"[{k + 1}/{len(rows)}] {row.name} ...")
            results.append(run_row(row, base / f"row{k:02d}", speedup, lockstep=lockstep))
            r = results[-1]
            progress(f"      {'pass' if r['pass'] else 'FAIL'} (err p95 {r['mpf_error_p95_m']:.2f} m, gamma p95 "
                     f"{r['gamma_disagreement_p95_m']:.2f} m; {r['clock']} at {r['speedup_reached']}x)"
                     + "".join(f"\n      PROBLEM: {p}" for p in r["problems"]))
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return results


__all__ = ["matrix", "run_row", "run_row_in_process", "run_matrix", "run_matrix_in_process", "judge", "table",
           "Row", "CI_ROWS"]
