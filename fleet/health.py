"""Was a run the controller's, or the machine's? The clock's side of a run's health.

A loopback run is only a measurement of the controller if every process kept
up with simulation time. From what the run leaves (``sitl.json``, written by
``mpf-fleet sitl``, and ``node<id>.json``, written by each ``mpf-outer`` on
exit) :func:`clock_health` says how fast the run really went and what, if
anything, makes its numbers untrustworthy:

* **lockstep** (``sitl/lockstep.py``): the speed-up reached (and the one the
  machine would allow without the ceiling); a problem for every tick that went
  on without a node that was not stopped on purpose (it answered later than
  ``--wait``; a node the launcher kills is held for at its instant, so it costs none), and for a
  restarted node that never came back;
* **wall clock**: nothing waits, so a starved process falls behind and the
  run goes on regardless. A node's control step is *late* when it is taken
  more than 3/4 of a period after its grid instant (``mpf_outer.node``: a loop
  that wakes late, not a pose that a slow or lossy link made old); a SITL loop turn is late when it comes more
  than one 10 Hz telemetry period after the last. The **sustained speed-up**
  is the one asked times the share of the worst node's control steps that
  were on time (the share of the control grid the run really served at that
  speed). More than :data:`LATE_LIMIT` of a node's steps, or of the SITL's
  simulated time, late is a problem that says what to do; so is a sped-up run in
  which no node took a step at all (sustained 0x: too starved to engage).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

LATE_LIMIT = 0.02          # above this share of late control steps (or SITL time), the run fell behind


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def node_clock_records(out: Path, vehicle_ids) -> dict:
    """vehicle id -> the summed counters of its node's runs (a restarted node has several)."""
    recs = {}
    for vid in vehicle_ids:
        d = _read(out / f"node{vid}.json")
        if not d or not d.get("runs"):
            continue
        runs = d["runs"]
        recs[vid] = {"clock": runs[-1]["clock"], "runs": len(runs),
                     "control_steps": sum(r["control_steps"] for r in runs),
                     "late_steps": sum(r["late_steps"] for r in runs),
                     "wall_s": sum(r.get("wall_s") or 0.0 for r in runs)}
    return recs


def clock_health(out_dir, record: dict) -> tuple[dict, list[str]]:
    """(figures for run.json's ``clock``, problems) of the run in ``out_dir``; ``record`` is its run.json so far
    (``speedup`` asked, ``vehicles``, ``node_restarts``)."""
    out = Path(out_dir)
    # one SITL process, or several (one per host: fleet.netns keeps each one's record in its host's folder)
    sitls = [s for s in [_read(out / "sitl.json"), *(_read(p) for p in sorted(out.glob("*/sitl.json")))] if s]
    nodes = node_clock_records(out, record.get("vehicles", []))
    figures: dict = {"nodes": {str(k): v for k, v in nodes.items()}}
    problems: list[str] = []
    if not sitls:
        return figures, problems          # someone else's SITL, or a field run: only the nodes can say
    sitl = max(sitls, key=lambda s: s.get("late_s", 0.0) / s["t_sim_s"] if s.get("t_sim_s") else 0.0)
    figures["sitl"] = sitl
    if sitl.get("clock") == "lockstep":
        figures["kind"] = "lockstep"
        figures["speedup_reached"] = sitl.get("speedup_reached")
        # (a node the launcher kills is held for and forgotten at its instant: no tick goes on without it)
        for vid, n in sorted(sitl.get("timeouts", {}).items()):
            if n > 0:
                problems.append(f"lockstep: {n} tick{'s' if n > 1 else ''} went on without the node of "
                                f"vehicle {vid} (no answer within the SITL's --wait of wall time): the run is not "
                                f"exactly lockstep; the machine is far too loaded")
        if sitl.get("join_timeouts"):
            problems.append(f"lockstep: {sitl['join_timeouts']} node(s) the SITL held for never answered")
        return figures, problems
    figures["kind"] = "wall"
    asked = float(sitl.get("speedup") or record.get("speedup") or 1.0)
    worst_vid, worst = None, 0.0
    for vid, r in nodes.items():
        frac = r["late_steps"] / r["control_steps"] if r["control_steps"] else 0.0
        if frac >= worst:
            worst_vid, worst = vid, frac
    sitl_late = sitl.get("late_s", 0.0) / sitl["t_sim_s"] if sitl.get("t_sim_s") else 0.0
    # the control grid the nodes really served at the speed asked (the SITL's late share says where
    # the machine fell short, not how fast it could go): the SITL's own only when no node reported
    stepped = any(r["control_steps"] for r in nodes.values())      # (a run too starved to engage has none)
    # a sped-up run whose nodes never took a step served none of the control grid: starting and
    # engaging costs a node seconds of wall time, which at 200x is more than a whole short mission
    none_stepped = bool(record.get("vehicles")) and not stepped and asked > 1.0
    sustained = 0.0 if none_stepped else asked * (1.0 - (worst if stepped else sitl_late))
    figures.update(speedup_asked=asked, speedup_sustained=round(sustained, 2),
                   worst_node=worst_vid, worst_late_fraction=round(worst, 4), sitl_late_fraction=round(sitl_late, 4))
    if none_stepped:
        wall = record.get("wall_s")
        lasted = f" in the {wall:.1f} s of wall time the mission lasted" if wall else ""
        problems.append(f"fell behind: sustained 0.0x of the {asked:g}x asked; no node took a control step{lasted} "
                        f"(a node takes seconds of wall time to start and engage): rerun with a much lower "
                        f"--speedup or use lockstep (without --wall-clock)")
    elif worst > LATE_LIMIT or sitl_late > LATE_LIMIT:
        suggest = math.floor(0.8 * sustained)
        advice = f"rerun with --speedup {suggest}" if suggest >= 1 else "rerun with a much lower --speedup"
        parts = []
        if worst > LATE_LIMIT:
            parts.append(f"{100.0 * worst:.0f} % of node {worst_vid}'s control steps late")
        if sitl_late > LATE_LIMIT:
            parts.append(f"the SITL late for {100.0 * sitl_late:.0f} % of the simulated time")
        problems.append(f"fell behind: sustained {sustained:.1f}x of the {asked:g}x asked; {'; '.join(parts)}: "
                        f"{advice} or use lockstep (without --wall-clock)")
    return figures, problems


__all__ = ["clock_health", "node_clock_records", "LATE_LIMIT"]
