"""``mpf-fleet``: run fleets of CMPF vehicles.

    mpf-fleet sim SCENARIO [--seed N] [--duration S] [--json FILE] [--noise-free] [--true-target] [--out DIR]
                  [--target-reports pose|velocity,yaw_rate]
    mpf-fleet paper [--seeds N] [--duration S] [--workers N] [--json FILE]
    mpf-fleet sweep FLEET.toml --param PATH=a,b,c|a:b:n ... [--seeds N] --out DIR [--duration S]
                    [--workers N | --scheduler tcp://HOST:8786] [--no-plots]   (fleet/sweep.py)
    mpf-fleet scenarios
    mpf-fleet demo [--out DIR] [--speedup X|max] [--wall-clock] [--duration S]
    mpf-fleet run FLEET.toml [--out DIR] [--speedup X|max] [--wall-clock] [--duration S] [--print-commands]
    mpf-fleet report DIR [--json]      mpf-fleet plot DIR      mpf-fleet compare DIR [DIR ...]
    mpf-fleet faults [--in-process] [--rows NAME,...] [--speedup X|max] [--wall-clock] [--json FILE]
    mpf-fleet sitl SCENARIO [--port P] [--speedup X|max] [--duration S] [--out HOST:PORT] [--key K]
                   [--lockstep [--hub-port P] [--faults FILE] [--expect-node ID@T] [--stop-node ID@T]]
    mpf-fleet hub [--port P]

SCENARIO is a built-in name (``mpf-fleet scenarios`` lists them) or a fleet
file path. MAVLink runs are in lockstep (``sitl/lockstep.py``: ``--speedup`` a
ceiling) unless ``--wall-clock``. Exit status: 0 on success, 2 on a bad argument
or fleet file, 1 when the run failed its own health checks (a NaN or
out-of-limit setpoint, a node that never engaged, a wall-clock run that fell
behind, a lockstep tick that went on without a node).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from mpf_outer.cliargs import expect_node as _expect_node
from mpf_outer.cliargs import hostport as _hostport
from mpf_outer.cliargs import positive as _positive_float
from mpf_outer.cliargs import speedup as _speedup
from mpf_outer.cliargs import udp_port as _port
from mpf_outer import lifeline
from mpf_outer.errors import MpfError

from . import missing_sim_extra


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
    d_w = abs(sc.rate_disturbance_rads)
    if sc.sea is not None:      # waves and turbulence at 3 sigma (their sup is never met: sitl.sea)
        d_v += sc.sea.velocity_3sigma_ms()
        d_w += sc.sea.yaw_rate_3sigma_rads()
    tr = result.trace
    win = tr.t >= sc.transient_s
    ve = tr.target_vel_err_ms[win]
    v_err = float(np.nanpercentile(ve, 95)) if np.isfinite(ve).any() else float("nan")
    radius = max(v.path.max_radius() for v in sc.vehicles)
    if c.rho_ms > 0.0 or c.observer:
        eq = "(19)" if c.observer else "(12)"
        rb = rho_bound(c.rho_ms, c.epsilon_m, 0.0 if c.observer else d_v, d_w, v_err, 0.0, radius)
        note = " (observer errors taken as 0: a lower bound)" if c.observer else ""
        lines.append(rb.describe(eq) + note)
    L = laplacian(len(sc.vehicles), sc.communication.edges)
    lines.append(consensus_report(L, c.k_c, sc.communication.link.period_s).describe())
    return lines


def _print_feasibility(sc) -> None:
    """Before a run: which vehicles the mission will saturate, and where (fleet.feasibility)."""
    from .feasibility import feasibility_lines

    for line in feasibility_lines(sc):
        print("feasibility: " + line, flush=True)
    for line in sc.nav_delay_mismatches():
        print("navigation: " + line, flush=True)


def _sim_progress(sc, show: bool):
    """A progress bar on stderr (tqdm, the 'sim' extra) for ``simulate``'s ``progress``, and its closer."""
    if not show:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=round(sc.duration_s), unit="s", desc=f"{sc.name} (simulated)", leave=False, file=sys.stderr)

    def progress(t_s, _duration_s):
        bar.update(round(t_s) - bar.n)
    return progress, bar.close


def cmd_sim(args) -> int:
    from .metrics import compute_metrics, summary_table
    from .scenario import load_scenario
    from .sim import simulate

    sc = load_scenario(args.scenario)
    if args.target_reports is not None:  # before --noise-free, which zeroes the reports' noise too
        sc = sc.with_overrides(patch={"target_fixes": {"reports": list(args.target_reports)},
                                      "name": f"{sc.name}+reports={','.join(args.target_reports) or 'pose'}"})
    if args.seed is not None or args.duration is not None or args.noise_free:
        sc = sc.with_overrides(seed=args.seed, duration_s=args.duration, noise_free=args.noise_free)
    _print_feasibility(sc)
    writer = None
    if args.out:
        from .simout import RunDirWriter
        writer = RunDirWriter(args.out, sc, true_target=args.true_target)
    progress, done = _sim_progress(sc, not args.no_progress and sys.stderr.isatty())
    try:
        result = simulate(sc, progress, true_target=args.true_target, on_step=writer)
    finally:
        done()
        if writer is not None:
            writer.close()
    metrics = compute_metrics(result)
    if args.true_target:
        metrics["target_input"] = "truth"    # absent: the estimate, as ever
    print(summary_table(metrics))
    if args.true_target:
        print("target input: the TRUE target state (--true-target), not the estimate: the MPF error above is the "
              "control's alone; without --true-target the difference is the estimate's")
    for line in _gain_report(sc, metrics, result):
        print("gains: " + line)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(metrics, fh, indent=2)
        print(f"metrics written to {args.json}")
    if writer is not None:
        pngs = writer.finish(result, metrics)
        print(f"run directory {args.out}/: fleet.toml, truth.csv, node<id>.csv, metrics.json, run.json"
              + (f", {', '.join(p.name for p in pngs)}" if pngs else "")
              + f" (mpf-fleet report {args.out} / plot {args.out} read it)")
    healthy = metrics["setpoints_nan"] == 0 and metrics["setpoints_out_of_limits"] == 0
    return 0 if healthy else 1


def cmd_paper(args) -> int:
    from . import paper

    def progress(done, total):
        print(f"\r  {done}/{total} runs", end="", file=sys.stderr, flush=True)

    runs = paper.run_matrix(paper.SEA if args.sea else paper.ALL, seeds=range(1, args.seeds + 1),
                            duration_s=args.duration, workers=args.workers, progress=progress)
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

    width = max(map(len, BUILTIN))
    for name in BUILTIN:
        print(f"{name:{width}s}  {load_scenario(name).description}")
    return 0


def _finish(out, record, args) -> int:
    """Metrics, plots and the summary of a MAVLink run; the exit status of its health checks."""
    from .metrics import compute_metrics, summary_table
    from .report import load_run

    problems = list(record.get("problems", []))
    try:
        result = load_run(out)
        metrics = compute_metrics(result)
    except MpfError as exc:
        problems.append(f"no metrics: {exc}")
        result = None
    if result is not None and "clock_health" not in record and (Path(out) / "sitl.json").is_file():
        from .health import clock_health            # a run of our SITL without the launcher's record
        record = dict(record, vehicles=list(result.vehicle_ids))
        record["clock_health"], clock_problems = clock_health(out, record)
        problems += clock_problems
    if result is not None:
        metrics["run"] = {k: record.get(k) for k in ("clock", "speedup", "speedup_reached", "wall_s", "healthy",
                                                     "problems", "exit_codes")}
        metrics["truth"] = result.counters.get("truth", "sitl")
        if "target_input" in record:                # mpf-fleet sim --out's record: estimate or truth
            metrics["target_input"] = record["target_input"]
        if metrics["setpoints_nan"] or metrics["setpoints_out_of_limits"]:
            problems.append("NaN or out-of-limit setpoints in the logs")
        (Path(out) / "metrics.json").write_text(json.dumps(metrics, indent=2))
        print(summary_table(metrics))
        try:
            from .plots import plot_run
            pngs = plot_run(result, out)
            print(f"plots: {', '.join(p.name for p in pngs)}")
        except MpfError as exc:
            print(f"no plots: {exc}")
        if getattr(args, "json", False):
            print(json.dumps(metrics))
    for p in problems:
        print(f"PROBLEM: {p}")
    print(f"everything is in {out}/ (metrics.json, node<id>.csv, node<id>.tlog, truth.csv, *.png)")
    return 0 if not problems else 1


def _out_dir(args, name: str) -> str:
    if args.out:
        return args.out
    return f"./mpf-{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def _run_speedup(asked, wall_clock: bool):
    """The speed-up of a MAVLink run: a ceiling under lockstep (None: max); a wall-clock run needs a number."""
    if wall_clock and asked is None:
        return 8.0
    return asked


def _clock_words(speedup, wall_clock: bool) -> str:
    if wall_clock:
        return f"on the wall clock at {speedup:g}x (no lockstep: a machine that cannot keep up is reported)"
    return "in lockstep " + ("as fast as the machine allows" if speedup is None else f"at {speedup:g}x at most")


def _say_ran(record: dict) -> None:
    reached = record.get("speedup_reached")
    print(f"ran in {record['wall_s']:.0f} s wall" + (f" ({reached}x real time)" if reached else ""))


def cmd_demo(args) -> int:
    from .launch import run_loopback
    from .scenario import load_scenario

    scn = load_scenario("paper-dob3")
    out = _out_dir(args, "demo")
    speedup = _run_speedup(args.speedup, args.wall_clock)
    print(f"paper-dob3 (section 4.1, observer law (17)): the target and three vehicles in the SITL, one node per "
          f"vehicle, MAVLink on 127.0.0.1; {args.duration:.0f} s simulated, {_clock_words(speedup, args.wall_clock)}")
    record = run_loopback(scn, out, speedup=speedup, duration_s=args.duration, progress=not args.no_progress,
                          lockstep=not args.wall_clock)
    _say_ran(record)
    return _finish(out, record, args)


def cmd_run(args) -> int:
    from .launch import Fleet, run_loopback
    from .scenario import load_scenario

    scn = load_scenario(args.fleet)
    duration = args.duration or scn.duration_s
    external = [v.id for v in scn.vehicles if v.connection != "sitl"]
    if args.print_commands or external:
        from .nodes import node_for
        for v in scn.vehicles:               # what each node will build, built before one is started
            node_for(scn, v.id)
        cmds = [f"mpf-outer run --fleet {args.fleet} --vehicle {v.id}" for v in scn.vehicles]
        if args.print_commands:
            print("\n".join(cmds))
            return 0
        if len(external) != len(scn.vehicles):
            raise MpfError("vehicles: all 'sitl' (a loopback fleet) or all with a connection (real or external "
                           "vehicles), not a mix")
        out = Path(_out_dir(args, scn.name))
        out.mkdir(parents=True, exist_ok=True)
        (out / "fleet.toml").write_text(Path(args.fleet).read_text())
        fl = Fleet(out)
        print(f"starting {len(cmds)} nodes; logs in {out}/ (Ctrl-C stops them)")
        try:
            for v in scn.vehicles:
                fl.start(f"node{v.id}", ["-m", "mpf_outer.run", "run", "--fleet", args.fleet, "--vehicle", str(v.id),
                                         "--duration", str(duration), "--log-dir", str(out)])
            for nm, p in fl.procs.items():
                p.wait()
        finally:
            fl.stop()
        codes = {nm: p.returncode for nm, p in fl.procs.items()}
        return 0 if all(c == 0 for c in codes.values()) else 1
    out = _out_dir(args, scn.name)
    speedup = _run_speedup(args.speedup if args.speedup is not None else scn.speedup, args.wall_clock)
    print(f"{scn.name}: {len(scn.vehicles)} vehicles and the target in the SITL, one node per vehicle, MAVLink on "
          f"127.0.0.1; {duration:.0f} s simulated, {_clock_words(speedup, args.wall_clock)}")
    _print_feasibility(scn)
    tl = scn.target_link
    if tl.source == "nmea2000":
        print(f"the nodes take the target from NMEA 2000 on {tl.n2k_interface}:{tl.n2k_channel}, where the SITL "
              f"publishes it (and on MAVLink, which they do not listen to)")
    record = run_loopback(scn, out, speedup=speedup, duration_s=duration, progress=not args.no_progress,
                          lockstep=not args.wall_clock)
    _say_ran(record)
    return _finish(out, record, args)


def cmd_report(args) -> int:
    rec_path = Path(args.dir) / "run.json"
    record = json.loads(rec_path.read_text()) if rec_path.is_file() else {}
    return _finish(args.dir, record, args)


def cmd_plot(args) -> int:
    from .plots import plot_run
    from .report import load_run

    pngs = plot_run(load_run(args.dir), args.dir)
    print("\n".join(str(p) for p in pngs))
    return 0


def cmd_compare(args) -> int:
    from .metrics import compute_metrics
    from .plots import plot_compare
    from .report import load_run

    results, rows = {}, []
    for d in args.dirs:
        res = load_run(d)
        name = f"{Path(d).name}"
        results[name] = res
        m = compute_metrics(res)
        errs = [v["mpf_error_p95_m"] for v in m["vehicles"].values()]
        tvs = [v["yaw_rate_total_variation_rads"] for v in m["vehicles"].values()]
        rows.append((name, m["scenario"], max(errs), float(np.median(tvs)), m["gamma_disagreement_p95_m"],
                     m["target_velocity_error_rms_ms"]))
    print(f"{'run':30s} {'scenario':14s} {'worst p95 err':>13s} {'yaw-rate TV':>11s} {'gamma p95':>9s} "
          f"{'v_t err':>8s}")
    print(f"{'':30s} {'':14s} {'[m]':>13s} {'[rad/s/s]':>11s} {'[m]':>9s} {'[m/s]':>8s}")
    for r in rows:
        print(f"{r[0][:30]:30s} {r[1][:14]:14s} {r[2]:13.3f} {r[3]:11.4f} {r[4]:9.3f} {r[5]:8.4f}")
    out = plot_compare(results, args.out or "compare.png")
    print(f"overlay: {out}")
    return 0


def cmd_faults(args) -> int:
    from . import faults

    names = None if not args.rows else [n.strip() for n in args.rows.split(",")]
    known = {r.name for r in faults.matrix()}
    if names and not set(names) <= known:
        raise MpfError(f"--rows: unknown {sorted(set(names) - known)}; known: {sorted(known)}")
    say = lambda s: print(s, file=sys.stderr, flush=True)     # noqa: E731
    if args.in_process:
        results = faults.run_matrix_in_process(names, workers=args.workers, json_path=args.json, progress=say)
    else:
        results = faults.run_matrix(names, speedup=_run_speedup(args.speedup, args.wall_clock), json_path=args.json,
                                    keep_dir=args.keep, progress=say, lockstep=not args.wall_clock)
    print(faults.table(results))
    return 0 if all(r["pass"] for r in results) else 1


def cmd_sitl(args) -> int:
    """The SITL vehicles and target of a fleet file, on UDP ports from --port: the way to run a SITL from a
    file (`mpf-sitl` takes flags only; the fleet file is the one schema).

    ``--lockstep``: simulation time advances in ticks answered by every node (``sitl/lockstep.py``),
    with the nodes' mesh (``--hub-port``) and the links' faults (``--faults``) simulated here."""
    import signal

    from sitl.events import EventSchedule, parse_event
    from sitl.server import signing_key

    from .loopback import sitl_endpoints
    from .scenario import load_scenario

    scn = load_scenario(args.scenario)
    if not hasattr(args, "speedup"):                    # not given: the fleet file's
        args.speedup = scn.speedup if scn.speedup is not None else 1.0
    if not args.lockstep and (args.speedup is None or args.hub_port is not None or args.faults or args.expect_node
                              or args.stop_node):
        raise MpfError("--speedup max, --hub-port, --faults, --expect-node and --stop-node need --lockstep")
    eps = sitl_endpoints(scn, args.port, args.bind, tuple(args.out), signing_key(args.key) if args.key else None)
    if args.only:
        try:
            only = {int(x) for x in args.only.split(",")}
        except ValueError:
            raise MpfError(f"--only: comma-separated system ids, got {args.only!r}") from None
        if not only <= {ep.sysid for ep in eps}:
            raise MpfError(f"--only: no such vehicle or target in the fleet file: {sorted(only - {e.sysid for e in eps})}")
        eps = [ep for ep in eps if ep.sysid in only]
    events = EventSchedule([parse_event(e) for e in args.event], {ep.sysid: ep.entity for ep in eps})
    server = _sitl_server(args, eps, scn)
    try:
        if args.log_dir:
            os.makedirs(args.log_dir, exist_ok=True)
        server.open()
    except OSError as exc:
        raise MpfError(f"cannot open the SITL's UDP ports: {exc}") from None
    for ep in eps:
        kind = "vehicle" if hasattr(ep.entity, "state") else "target "
        print(f"{kind} sysid {ep.sysid:3d} on udp {ep.bind_host}:{ep.port}", flush=True)
    if args.lockstep and server.hub is not None:
        print(f"hub on udp {args.bind}:{server.hub.port}", flush=True)
    n2k = _target_on_n2k(scn, eps, server)
    signal.signal(signal.SIGINT, server.stop)
    signal.signal(signal.SIGTERM, server.stop)
    if args.lockstep:
        signal.signal(signal.SIGUSR1, server.resume)      # the node a --stop-node hold waits for is gone
    truth = TruthLog(os.path.join(args.log_dir, "truth.csv"), eps) if args.log_dir else None
    for e in events.pending:
        print(f"event {e} scheduled", flush=True)

    def apply_events(t_sim):
        n = len(events.applied)
        events(t_sim)
        for _, e in events.applied[n:]:
            print(f"t={t_sim:8.1f} s  event {e}", flush=True)

    def on_tick(t_sim):
        if not args.lockstep:
            apply_events(t_sim)
        if not args.lockstep and n2k is not None:
            n2k(t_sim)
        if truth is not None:
            truth(t_sim)
    from mpf_outer import heap
    heap.settle()                        # the vehicles are built: out of the collector's sight (mpf_outer.heap)
    try:
        if args.lockstep:
            server.run(duration_s=args.duration, before_tick=apply_events, on_tick=on_tick, on_advance=n2k)
        else:
            server.run(duration_s=args.duration, on_tick=on_tick, clock_start_unix=args.clock_start)
    finally:
        _sitl_closed(args, server, truth, n2k)
    return 0


def _sitl_closed(args, server, truth, n2k) -> None:
    """The SITL's ports, truth log and NMEA 2000 bus closed; what it did in ``sitl.json`` and one line."""
    server.close()
    if truth is not None:
        truth.close()
    status = server.status()
    if n2k is not None:
        n2k.close()
        status["nmea2000"] = n2k.status()
    if args.log_dir:
        with open(os.path.join(args.log_dir, "sitl.json"), "w") as fh:
            json.dump(status, fh, indent=1)
    print(f"sitl: {_status_line(status)}", flush=True)


def _target_on_n2k(scn, eps, server):
    """The target's fixes also on the fleet file's NMEA 2000 bus when its nodes take them from there
    (``[target] source = "nmea2000"``: the one schema for both sides), or None. The target is still
    served on MAVLink too; a bus that cannot be opened is the SITL's one-line error."""
    from sitl.target_link import TargetBroadcaster

    tl = scn.target_link
    target = next((ep.entity for ep in eps if isinstance(ep.entity, TargetBroadcaster)), None)
    if tl.source != "nmea2000" or target is None:
        return None
    from sitl.nmea2000 import TargetOnN2k

    try:
        n2k = TargetOnN2k(target, tl.n2k_interface, tl.n2k_channel)
    except Exception as exc:                 # python-can raises its own error types per interface
        server.close()
        raise MpfError(f"target.n2k_interface/n2k_channel: cannot open the NMEA 2000 bus "
                       f"{tl.n2k_interface}:{tl.n2k_channel}: {exc}") from None
    print(f"target  NMEA 2000 on {n2k.url}", flush=True)
    return n2k


def _sitl_server(args, eps, scn):
    """The SITL's loop: in lockstep with the nodes (with the hub, the scenario's links and the run's
    faults, holds), or on the wall clock."""
    if not args.lockstep:
        from sitl.server import SitlServer
        return SitlServer(eps, speedup=args.speedup)
    from sitl.lockstep import LockstepHub, LockstepServer

    from .loopback import scenario_links
    hub = LockstepHub(args.hub_port, args.bind) if args.hub_port is not None else None
    return LockstepServer(eps, dt_s=args.tick, speedup=args.speedup, wait_s=args.wait, hub=hub,
                          faults=_read_faults(args.faults) if args.faults else None,
                          base_faults=scenario_links(scn), expect=args.expect_node,
                          stops=args.stop_node, clock_path=os.path.join(args.log_dir, "clock") if args.log_dir else None,
                          say=lambda s: print(s, flush=True))


def _status_line(st: dict) -> str:
    n2k = st.get("nmea2000")
    bus = f"; NMEA 2000 {n2k['bus']}: {n2k['fixes_sent']} fixes sent, {n2k['errors']} refused" if n2k else ""
    if st["clock"] == "lockstep":
        missed = {k: v for k, v in st["timeouts"].items() if v}
        return (f"lockstep, {st['t_sim_s']:.1f} s simulated in {st['ticks']} ticks, {st['wall_s']:.1f} s wall "
                f"({st['speedup_reached']}x, {st['speedup_possible']}x without the ceiling); ticks that went on "
                f"without a node: {missed or 'none'}{bus}")
    return (f"wall clock at {st['speedup']:g}x, {st['t_sim_s']:.1f} s simulated; late loop turns {st['late_ticks']} "
            f"of {st['ticks']} (longest gap {st['max_gap_s']:.2f} s simulated){bus}")


def _read_faults(path: str) -> dict:
    """``{"vehicle:2": {"loss": 0.3, ...}, ...}`` (JSON, simulated seconds) as Faults."""
    from sitl.network import faults_from_dict

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise MpfError(f"--faults {path}: {exc}") from None
    if not isinstance(d, dict):
        raise MpfError(f"--faults {path}: a JSON object of link -> faults")
    return {k: faults_from_dict(v, f"{path}: {k}") for k, v in d.items()}


class TruthLog:
    """The SITL's ground truth every 0.1 s of simulation time, long format for pandas:
    ``t_s, t_fleet_s, sysid, north_m, east_m, yaw_rad, vn_ms, ve_ms, yaw_rate_rads, speed_ms`` (the
    vehicles' and the target's; ``t_fleet_s`` is the SYSTEM_TIME the vehicles send)."""

    FIELDS = ("t_s", "t_fleet_s", "sysid", "north_m", "east_m", "yaw_rad", "vn_ms", "ve_ms", "yaw_rate_rads",
              "speed_ms")

    def __init__(self, path: str, endpoints, period_s: float = 0.1):
        import csv

        from sitl.rover import UNIX_EPOCH_AT_BOOT_S

        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self._fh = open(path, "w", newline="")
        self._w = csv.writer(self._fh)
        self._w.writerow(self.FIELDS)
        self._eps, self._period, self._next = endpoints, period_s, 0.0
        self._epoch = UNIX_EPOCH_AT_BOOT_S

    def __call__(self, t_sim: float) -> None:
        if t_sim < self._next:
            return
        self._next += self._period * (1 + int((t_sim - self._next) // self._period))
        for ep in self._eps:
            ent = ep.entity
            if hasattr(ent, "state"):            # a vehicle
                st = ent.state
                yaw = math.atan2(st.R[1, 0], st.R[0, 0])
                v = st.speed_ms * st.R[:, 0]
                row = (*st.pos_ned_m[:2], yaw, v[0], v[1], float(st.rates_rads[-1]), st.speed_ms)
            else:                                 # the target
                tr = ent.truth
                row = (*tr.pos_ned_m[:2], tr.yaw_rad, *tr.vel_ned_ms[:2], tr.yaw_rate_rads,
                       math.hypot(*tr.vel_ned_ms[:2]))
            self._w.writerow([f"{ent.t:.3f}", f"{self._epoch + ent.t:.3f}", ep.sysid,
                              *(f"{float(x):.4f}" for x in row)])

    def close(self) -> None:
        self._fh.close()


def cmd_hub(args) -> int:
    """A MAVLink UDP hub for the nodes (the part mavlink-router plays in the field)."""
    import signal

    from .loopback import Hub

    try:
        hub = Hub(args.port, args.bind)
    except OSError as exc:
        raise MpfError(f"cannot open the hub's UDP port {args.bind}:{args.port}: {exc}") from None
    print(f"hub on udp {args.bind}:{hub.port}", flush=True)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        while not stop:
            hub.poll(0.1)
    finally:
        hub.close()
    print(f"hub: {hub.datagrams} datagrams from {len(hub.peers)} peers", flush=True)
    return 0


def _target_reports(text: str) -> tuple[str, ...]:
    """``pose`` (the pose only) or a comma-separated list of what the target reports besides its pose."""
    from sitl.target_link import REPORTS
    names = tuple(r.strip() for r in text.split(",") if r.strip())
    if names == ("pose",):
        return ()
    if not names or any(n not in REPORTS for n in names) or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"expected 'pose' or a comma-separated list of {', '.join(REPORTS)}, "
                                         f"got {text!r}")
    return names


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
    for add in (_simulation_commands, _sweep_commands, _mavlink_run_commands, _log_commands, _fault_commands,
                _sitl_commands):
        add(sub)
    return p


def _simulation_commands(sub) -> None:
    s = sub.add_parser("sim", help="in-process simulation of a scenario, much faster than real time")
    s.add_argument("scenario", help="built-in name (see `mpf-fleet scenarios`) or a fleet file path")
    s.add_argument("--seed", type=_seed, help="random seed (default: the scenario's)")
    s.add_argument("--duration", type=_positive_float, metavar="S", help="simulated seconds (default: 900)")
    s.add_argument("--json", metavar="FILE", help="write the metrics as JSON to FILE")
    s.add_argument("--noise-free", action="store_true",
                   help="no noise on target fixes or in the vehicles' navigation, no message loss (currents, waves "
                        "and lags, the navigation's delay among them, stay)")
    s.add_argument("--true-target", action="store_true",
                   help="feed every controller the TRUE target state (pose, velocity, yaw rate) instead of its "
                        "estimate: the error left is the control's, the rest of a normal run's the estimate's "
                        "(the metrics say \"target_input\": \"truth\")")
    s.add_argument("--out", metavar="DIR", help="also write a run directory as `mpf-fleet run` does: plots, "
                                                "truth.csv, node<id>.csv, metrics.json, run.json, fleet.toml "
                                                "(`mpf-fleet report DIR` and `plot DIR` read it)")
    s.add_argument("--target-reports", type=_target_reports, metavar="pose|velocity,yaw_rate",
                   help="what the target reports besides its pose, overriding [target_fixes] reports: 'pose' "
                        "for its pose only, else a list (the noise is [target_fixes]'s, the nodes fuse what "
                        "[node] target_fields names); pose-only vs reported on the same scenario")
    s.add_argument("--no-progress", action="store_true", help="no progress bar (shown on a terminal only)")
    s.set_defaults(func=cmd_sim)
    pp = sub.add_parser("paper", help="reproduce the paper's experiments over many seeds and check its claims")
    pp.add_argument("--seeds", type=_seed, default=10, help="seeds 1..N (default 10)")
    pp.add_argument("--duration", type=_positive_float, default=900.0, metavar="S")
    pp.add_argument("--workers", type=_seed, default=2, help="processes (default 2)")
    pp.add_argument("--json", metavar="FILE")
    pp.add_argument("--sea", action="store_true",
                    help="the sliding-mode and observer laws under waves, current turbulence and GNSS-class "
                         "navigation instead (paper-exp2-sea, paper-dob3-sea)")
    pp.set_defaults(func=cmd_paper)
    sub.add_parser("scenarios", help="list the built-in scenarios").set_defaults(func=cmd_scenarios)


def cmd_sweep(args) -> int:
    from .sweep import cmd_sweep
    return cmd_sweep(args)


def _sweep_commands(sub) -> None:
    sw = sub.add_parser("sweep", help="a campaign: the simulation over a grid of fleet-file parameters x seeds, "
                                      "resumable, one row per run, summary plots (fleet/sweep.py)")
    sw.add_argument("fleet", metavar="FLEET.toml", help="a fleet file or a built-in scenario name")
    sw.add_argument("--param", action="append", default=[], metavar="PATH=VALUES",
                    help="a swept key (repeatable; the grid is their product): a dotted fleet-file path "
                         "(controller.k_c, vehicles[0].gamma0_m) = a list a,b,c or a range a:b:n (n points, "
                         "a and b included); values are TOML scalars")
    sw.add_argument("--seeds", type=_seed, default=10, help="seeds 1..N per cell (default 10)")
    sw.add_argument("--duration", type=_positive_float, metavar="S", help="simulated s per run (default: the file's)")
    sw.add_argument("--out", metavar="DIR", required=True,
                    help="sweep.json, fleet.toml, rows.csv, failed.jsonl, sweep-*.png; a rerun resumes it")
    sw.add_argument("--workers", type=_seed, default=None, help="local processes (default: os.cpu_count())")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="run on this Dask distributed scheduler "
                                                          "(tcp://HOST:8786; the 'sweep' extra) instead")
    sw.add_argument("--retries", type=_seed, default=2, help="Dask: re-runs of a task that raised (default 2)")
    sw.add_argument("--no-plots", action="store_true")
    sw.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    sw.set_defaults(func=cmd_sweep)


def _mavlink_run_commands(sub) -> None:
    d = sub.add_parser("demo", help="the paper's section 4.1 mission over MAVLink: SITL, nodes, metrics, plots")
    d.add_argument("--out", metavar="DIR", help="where everything goes (default ./mpf-demo-<timestamp>)")
    d.add_argument("--speedup", type=_speedup, default=None,
                   help="the most simulated s per wall s (default max: as fast as the machine allows, in lockstep)")
    d.add_argument("--wall-clock", action="store_true",
                   help="no lockstep: every process on the wall clock at --speedup (a starved run is reported)")
    d.add_argument("--duration", type=_positive_float, default=900.0, metavar="S", help="simulated s (900)")
    d.add_argument("--no-progress", action="store_true")
    d.add_argument("--json", action="store_true", help="also print the metrics as one JSON line")
    d.set_defaults(func=cmd_demo)
    r = sub.add_parser("run", help="run a fleet file: SITL vehicles over loopback, or nodes for real ones")
    r.add_argument("fleet", metavar="FLEET.toml")
    r.add_argument("--out", metavar="DIR")
    r.add_argument("--speedup", type=_speedup,
                   help="the most simulated s per wall s, or max (default: the file's, else max)")
    r.add_argument("--wall-clock", action="store_true",
                   help="no lockstep: every process on the wall clock at --speedup (a starved run is reported)")
    r.add_argument("--duration", type=_positive_float, metavar="S")
    r.add_argument("--print-commands", action="store_true",
                   help="print the per-vehicle mpf-outer commands for a distributed deployment")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_run)


def _log_commands(sub) -> None:
    rp = sub.add_parser("report", help="recompute metrics.json and the plots from a run directory's logs")
    rp.add_argument("dir")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=cmd_report)
    pl = sub.add_parser("plot", help="redraw the plots of a run directory")
    pl.add_argument("dir")
    pl.set_defaults(func=cmd_plot)
    cp = sub.add_parser("compare", help="a table and an overlay plot of several runs")
    cp.add_argument("dirs", nargs="+", metavar="DIR")
    cp.add_argument("--out", metavar="PNG", help="overlay plot (default compare.png)")
    cp.set_defaults(func=cmd_compare)


def _fault_commands(sub) -> None:
    fa = sub.add_parser("faults", help="the fault matrix over MAVLink loopback (or in-process), judged against "
                                       "stated bounds")
    fa.add_argument("--in-process", action="store_true",
                    help="run the rows in-process on a simulated network (fleet/memfleet.py): minutes, not tens")
    fa.add_argument("--workers", type=int, default=2, help="in-process rows at a time (default 2)")
    fa.add_argument("--rows", help="comma-separated row names (default: all)")
    fa.add_argument("--speedup", type=_speedup, default=None, help="ceiling (default max, in lockstep)")
    fa.add_argument("--wall-clock", action="store_true", help="no lockstep: relays and processes on the wall clock")
    fa.add_argument("--json", metavar="FILE")
    fa.add_argument("--keep", metavar="DIR", help="keep each row's run directory under DIR")
    fa.set_defaults(func=cmd_faults)


def _sitl_commands(sub) -> None:
    st = sub.add_parser("sitl", help="the SITL vehicles and target of a fleet file, over MAVLink/UDP")
    st.add_argument("scenario")
    st.add_argument("--port", type=_port, default=5760, help="first vehicle's UDP port; the target after the last")
    st.add_argument("--bind", default="127.0.0.1")
    st.add_argument("--speedup", type=_speedup, default=argparse.SUPPRESS,
                    help="simulated s per wall s (default: the fleet file's speedup, else 1); with --lockstep a "
                         "ceiling, or 'max'")
    st.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S simulated seconds")
    st.add_argument("--out", type=_hostport, action="append", default=[], metavar="HOST:PORT",
                    help="also stream every vehicle's and the target's messages to HOST:PORT (e.g. a hub)")
    st.add_argument("--key", metavar="PASSPHRASE", help="MAVLink 2 signing passphrase")
    st.add_argument("--log-dir", metavar="DIR", help="write DIR/truth.csv (true states), DIR/sitl.json (the clock's "
                                                     "record) and, with --lockstep, DIR/clock (its time, live)")
    st.add_argument("--only", metavar="ID,ID", help="run only these vehicles / the target (system ids)")
    st.add_argument("--clock-start", type=float, metavar="UNIX_S",
                    help="simulation time 0 at this wall-clock time (SITL processes on one host share a clock)")
    st.add_argument("--event", action="append", default=[], metavar="KIND:ID[:ARG]@T",
                    help="a scheduled fault (repeatable): reboot:ID@T, mode:ID:HOLD@T, outlier:ID:DN,DE@T")
    ls = st.add_argument_group("lockstep (sitl/lockstep.py): the nodes run mpf-outer --lockstep")
    ls.add_argument("--lockstep", action="store_true", help="advance in ticks that every node answers")
    ls.add_argument("--tick", type=_positive_float, default=0.025, metavar="S", help="tick (default 0.025 s)")
    ls.add_argument("--wait", type=_positive_float, default=2.0, metavar="S",
                    help="wall seconds a tick waits for a node before going on without it (default 2)")
    ls.add_argument("--hub-port", type=_port, default=None, metavar="P",
                    help="the nodes' mesh: a hub on this UDP port, on the lockstep clock")
    ls.add_argument("--faults", metavar="FILE.json", help="link faults in simulated seconds, "
                                                         '{"vehicle:2": {"loss": 0.3}, "mesh": {...}}')
    ls.add_argument("--expect-node", type=_expect_node, action="append", default=[], metavar="ID@T",
                    help="at T, hold until a node of vehicle ID answers again (a restart; repeatable)")
    ls.add_argument("--stop-node", type=_expect_node, action="append", default=[], metavar="ID@T",
                    help="at T, hold until SIGUSR1 says the node of vehicle ID has been stopped, then forget it "
                         "(a launcher's planned kill; repeatable)")
    st.set_defaults(func=cmd_sitl)
    hb = sub.add_parser("hub", help="a MAVLink UDP hub: every datagram to every other peer")
    hb.add_argument("--port", type=_port, default=14600)
    hb.add_argument("--bind", default="127.0.0.1")
    hb.set_defaults(func=cmd_hub)


def _interrupt(*_):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    lifeline.hold()                          # a launcher's child dies with it
    # Ctrl-C (and SIGTERM, a service manager's stop) stop every process it started, whatever this
    # process inherited: a parent that ignored or blocked SIGINT (a non-interactive shell's
    # background job, a test harness) would otherwise leave the launcher deaf to it
    import signal
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    args = build_parser().parse_args(argv)
    missing = missing_sim_extra()
    if missing:
        print(f"mpf-fleet: error: the simulator's 'sim' extra is not installed (no {', '.join(missing)}): "
              f"python3 -m pip install -e \".[sim]\"", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except MpfError as exc:
        print(f"mpf-fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mpf-fleet: interrupted; every process it started has been stopped", file=sys.stderr)
        return 130
    except BrokenPipeError:                  # `mpf-fleet scenarios | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
