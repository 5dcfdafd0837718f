"""Run a fleet file over MAVLink on 127.0.0.1: the hub, the SITL of the fleet
file (vehicles and target), and one ``mpf-outer`` node process per vehicle,
then the metrics and plots from their logs.

Everything the run leaves is in one directory:

* ``fleet.toml``: the fleet file as run (ports filled in), so ``mpf-fleet
  report DIR`` can recompute everything later;
* ``truth.csv`` (the SITL's ground truth), ``node<id>.csv``, ``node<id>.tlog``
  (MAVProxy / MAVExplorer / ``mavlogdump.py``), ``node<id>.log`` (what each node
  printed), ``sitl.log``;
* ``run.json`` (wall time, speed-up, exit codes, health), ``metrics.json`` (the
  schema of ``mpf-fleet sim``) and the PNGs of :mod:`fleet.plots`.

Every process started is stopped on success, on failure and on Ctrl-C.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


from mpf_outer.errors import MpfError
from mpf_outer.lifeline import child_env

from .scenario import Scenario

EPOCH_S = 1_700_000_000.0          # the SITL's SYSTEM_TIME at simulation time 0 (sitl.rover)




class StartError(MpfError):
    """A child process of a run that did not start; ``port_taken``: one of its UDP ports was bound by another
    process between :func:`free_udp_block`'s check and the child's bind (a race no check can close)."""

    def __init__(self, message: str, port_taken: bool = False):
        super().__init__(message)
        self.port_taken = port_taken


PORT_ATTEMPTS = 3                   # runs started again on a new block of ports when one was taken


def free_udp_block(n: int, attempts: int = 200) -> int:
    """The first of ``n`` consecutive UDP ports free on 127.0.0.1 (checked by binding them)."""
    for _ in range(attempts):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n >= 65536:
            continue
        held = []
        try:
            for p in range(base, base + n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(t)
                t.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for t in held:
                t.close()
    raise MpfError(f"no block of {n} free UDP ports on 127.0.0.1")


def fleet_with_links(scn: Scenario, duration_s: float, vehicle_url, mesh_url: str, target_url: str) -> dict:
    """The fleet file of ``scn`` for ``duration_s``, vehicle ``k`` at ``vehicle_url(k)``, the nodes' mesh
    and the target at theirs (unless they take it from NMEA 2000), the nodes engaging by themselves."""
    d = copy.deepcopy(scn.source)
    d["duration_s"] = duration_s
    if d.get("transient_s", 0.0) >= duration_s:
        d.pop("transient_s")
    for k, v in enumerate(d["vehicles"]):
        v["connection"] = vehicle_url(k)
    d.setdefault("communication", {})["connection"] = mesh_url
    if scn.target_link.source != "nmea2000":     # else the nodes hear it on its bus only (not twice)
        d.setdefault("target", {})["connection"] = target_url
    d.setdefault("node", {}).setdefault("auto_engage", True)
    return d


def resolved_fleet(scn: Scenario, base: int, hub: int, duration_s: float) -> dict:
    """The fleet file with every link on 127.0.0.1: vehicle k on ``base + k``, the target after them."""
    return fleet_with_links(scn, duration_s, lambda k: f"udpout:127.0.0.1:{base + k}", f"udpout:127.0.0.1:{hub}",
                            f"udpout:127.0.0.1:{base + len(scn.vehicles)}")


@dataclass
class Fleet:
    """The child processes of one run; :meth:`stop` is safe to call at any point, more than once."""

    out: Path
    procs: dict = field(default_factory=dict)
    logs: dict = field(default_factory=dict)

    def start(self, name: str, args: list, prefix: list = ()) -> subprocess.Popen:
        """``python args`` (after ``prefix``, e.g. ``ip netns exec NS``, which execs it: the pid is python's)."""
        old = self.logs.get(name)
        if old is not None:
            old.close()
        fh = open(self.out / f"{name}.log", "a" if name in self.procs else "w")     # a restart appends
        self.logs[name] = fh
        # own process group: a Ctrl-C in the terminal reaches us, and we stop the children in order;
        # and each dies with us should we be killed outright (mpf_outer.lifeline)
        p = subprocess.Popen([*prefix, sys.executable, *args], stdout=fh, stderr=subprocess.STDOUT,
                             start_new_session=True, env=child_env(dict(os.environ, PYTHONUNBUFFERED="1")))
        self.procs[name] = p
        return p

    def wait_for_line(self, name: str, text: str, count: int = 1, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (self.out / f"{name}.log").read_text().count(text) >= count:
                return
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.05)
        log = self.out / f"{name}.log"
        tail = log.read_text().strip().splitlines()[-3:]
        why = (f"exited with {self.procs[name].returncode}" if self.procs[name].poll() is not None
               else f"no {text!r} in {timeout_s:g} s")
        raise StartError(f"{name} did not start: {why} (see {log})" + "".join(f"\n  {ln}" for ln in tail),
                         port_taken=any("Address already in use" in ln for ln in tail))

    def stop(self, names=None, timeout_s: float = 10.0) -> None:
        names = list(self.procs) if names is None else names
        for n in names:
            if self.procs[n].poll() is None:
                self.procs[n].send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for n in names:
            p = self.procs[n]
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for n in names:
            fh = self.logs.get(n)
            if fh is not None and not fh.closed:
                fh.close()


LINK_FLAGS = {"vehicle": "--connect", "target": "--target-connect", "mesh": "--mesh"}


def _scaled(f, speedup: float):
    """Faults given in simulated seconds, as the relay (which runs on the wall clock) needs them."""
    from dataclasses import replace
    return replace(f, delay_s=f.delay_s / speedup, jitter_s=f.jitter_s / speedup, reorder_s=f.reorder_s / speedup,
                   blackouts=tuple((a / speedup, b / speedup) for a, b in f.blackouts))


def _fault_relays(scn, faults: dict, base: int, hub: int, speedup: float) -> tuple[dict, list]:
    """Relays for the faulty links: ``{"target": Faults, "mesh:2": Faults, ...}`` (a kind alone: every node's).

    Returns the extra command-line flags per vehicle id and the relays (started)."""
    from .relay import FaultRelay

    if not faults:
        return {}, []
    ports = {v.id: {"vehicle": base + k, "target": base + len(scn.vehicles), "mesh": hub}
             for k, v in enumerate(scn.vehicles)}
    flags, relays = {}, []
    for key, f in faults.items():
        kind, _, which = key.partition(":")
        if kind not in LINK_FLAGS:
            raise MpfError(f"faults: unknown link {key!r}; use vehicle, target or mesh, optionally ':ID'")
        ids = [int(which)] if which else [v.id for v in scn.vehicles]
        for vid in ids:
            if vid not in ports:
                raise MpfError(f"faults: {key!r}: no vehicle {vid}")
            wall = _scaled(f, speedup)
            down = _scaled(replace_seed(f, f.seed + 1000 + vid), speedup)
            relay = FaultRelay(("127.0.0.1", ports[vid][kind]), up=wall, down=down).start()
            relays.append((key, vid, relay))
            flags.setdefault(vid, []).extend([LINK_FLAGS[kind], f"udpout:127.0.0.1:{relay.port}"])
    return flags, relays


def replace_seed(f, seed: int):
    from dataclasses import replace
    return replace(f, seed=seed)


# How far past the mission's end (simulation seconds) the launcher lets a run go before stopping it. A
# lockstep SITL publishes tick k only once every node has acked tick k-1, so when the clock reads
# duration + END_MARGIN_S every node has stepped and logged each tick the metrics read (up to the duration
# plus half of fleet.report's grid). Stopped at the duration itself, a node that had not yet stepped the
# mission's last tick when the stop came had a shorter log than in another run of the same seed, and the
# metrics' window (and setpoint count) differed with it: the one way a lockstep run depended on the machine.
END_MARGIN_S = 0.5


class _Clock:
    """The run's simulation time as the launcher sees it: a lockstep SITL's clock file, or the wall clock."""

    def __init__(self, out: Path, lockstep: bool, speedup):
        self.path, self.lockstep, self.speedup = str(out / "clock"), lockstep, speedup
        self.t0 = None

    def start(self) -> None:
        self.t0 = time.monotonic()

    _last = (0.0, 0)

    def now(self) -> tuple[float, int]:
        """(simulation time, what a lockstep SITL holds for: 0 nothing, 1 a node to start, 2 one to be
        stopped); 0 before the first tick."""
        if not self.lockstep:
            return (time.monotonic() - self.t0) * self.speedup, 0
        from sitl.lockstep import read_clock
        c = read_clock(self.path)
        if c is not None:                    # (None: not ticking yet, or a read torn by a write)
            self._last = (c[1], c[2])
        return self._last


def _start_processes(fl: Fleet, scn: Scenario, fleet_file: Path, base: int, hub: int, *, lockstep: bool, speedup,
                     duration_s: float, faults, events, node_restarts) -> tuple[dict, list]:
    """The SITL (and in a wall-clock run the hub and the fault relays) and the nodes; returns the nodes'
    command lines (to restart one) and the relays."""
    out, n = fl.out, len(scn.vehicles)
    common = ["--log-dir", str(out)]
    if lockstep:
        sitl_args = ["--lockstep", "--hub-port", str(hub), "--speedup", "max" if speedup is None else str(speedup),
                     "--duration", str(duration_s + 5.0),
                     *[f"--stop-node={vid}@{t_kill:g}" for vid, t_kill, _ in node_restarts],
                     *[f"--expect-node={vid}@{t_start:g}" for vid, _, t_start in node_restarts]]
        if faults:
            (out / "faults.json").write_text(json.dumps({k: _faults_json(f) for k, f in faults.items()}, indent=1))
            sitl_args += ["--faults", str(out / "faults.json")]
        flags, relays = {}, []
        node_clock = ["--lockstep", "--duration", str(duration_s + 10.0)]
    else:
        fl.start("hub", ["-m", "fleet.cli", "hub", "--port", str(hub)])
        fl.wait_for_line("hub", "hub on udp")
        sitl_args = ["--speedup", str(speedup), "--duration", str(duration_s + 30.0 * speedup),
                     "--out", f"127.0.0.1:{hub}"]
        flags, relays = _fault_relays(scn, faults, base, hub, speedup)
        node_clock = ["--speedup", str(speedup), "--duration", str(duration_s + 60.0 * speedup)]
    node_args = {v.id: ["-m", "mpf_outer.run", "run", "--fleet", str(fleet_file), "--vehicle", str(v.id),
                        *node_clock, *common, *flags.get(v.id, [])] for v in scn.vehicles}
    sitl_cmd = ["-m", "fleet.cli", "sitl", str(fleet_file), "--port", str(base), *sitl_args, *common,
                *[f"--event={e}" for e in events]]
    try:
        if lockstep:
            # the SITL first: it holds simulation time at 0 until every node has said hello
            fl.start("sitl", sitl_cmd)
            fl.wait_for_line("sitl", "sysid", count=n + 1)
        for v in scn.vehicles:
            fl.start(f"node{v.id}", node_args[v.id])
        for v in scn.vehicles:
            fl.wait_for_line(f"node{v.id}", "mpf-outer: vehicle")
        if not lockstep:
            # the nodes first (they wait for their autopilots), then the SITL: simulation time 0 is the
            # mission's start for target and vehicles alike, as in the in-process simulation
            fl.start("sitl", sitl_cmd)
            fl.wait_for_line("sitl", "sysid", count=n + 1)
            for _, _, relay in relays:           # fault windows count from the mission's start
                relay.restart_clock()
    except BaseException:
        for _, _, relay in relays:               # the caller never sees them
            relay.close()
        raise
    return node_args, relays


def _start_on_free_ports(scn: Scenario, out: Path, duration_s: float, events, progress: bool,
                         **start) -> tuple[Fleet, dict, list]:
    """``out/fleet.toml`` on a block of free ports, checked once as the processes will build it, and the
    processes started on it (:func:`_start_processes` with ``start``); started again on a new block when
    a port was taken between the check and the bind. Returns the fleet, the nodes' command lines and the
    relays; a fleet that did not start is stopped before its error goes on."""
    import tomli_w                      # the 'sim' extra

    n, fleet_file = len(scn.vehicles), out / "fleet.toml"
    for attempt in range(1, PORT_ATTEMPTS + 1):
        base = free_udp_block(n + 2)     # the vehicles, the target, the hub: one block, no two alike
        hub = base + n + 1
        fleet_file.write_text(tomli_w.dumps(resolved_fleet(scn, base, hub, duration_s)))
        if attempt == 1:
            build_as_the_processes_will(fleet_file, events)
        fl = Fleet(out)
        try:
            node_args, relays = _start_processes(fl, scn, fleet_file, base, hub, duration_s=duration_s,
                                                 events=events, **start)
            return fl, node_args, relays
        except BaseException as exc:
            fl.stop()
            if not (isinstance(exc, StartError) and exc.port_taken) or attempt == PORT_ATTEMPTS:
                raise
            if progress:
                print(f"a UDP port was taken before the SITL bound it; again on new ports ({exc})", flush=True)
    raise AssertionError("unreachable")


def build_as_the_processes_will(fleet_file: Path, events=()) -> None:
    """What the SITL and every node will build from ``fleet_file`` (and the SITL from ``events``), built
    here first: a file a MAVLink run cannot take (no ``[origin]``, an ``external`` target, ``dim = 3``) or
    a bad event fails before any process is started, not inside one; so does a target on the in-process
    ``virtual`` NMEA 2000 bus, which no other process can hear."""
    from sitl.events import EventSchedule, parse_event

    from .loopback import sitl_endpoints
    from .nodes import node_for
    from .scenario import load_scenario

    scn = load_scenario(str(fleet_file))
    tl = scn.target_link
    if tl.source == "nmea2000" and tl.n2k_interface == "virtual":
        raise MpfError('target.n2k_interface: "virtual" is one process\'s bus, and the SITL and every node are '
                       'processes of their own; use "udp_multicast" (n2k_channel a group such as "239.74.163.2")')
    eps = sitl_endpoints(scn)
    EventSchedule([parse_event(e) for e in events], {ep.sysid: ep.entity for ep in eps})
    for v in scn.vehicles:
        node_for(scn, v.id)


def _faults_json(f) -> dict:
    d = dict(vars(f))
    d["blackouts"] = [list(w) for w in f.blackouts]
    return d


def _watch(fl: Fleet, scn: Scenario, clock: _Clock, node_args: dict, duration_s: float, node_restarts,
           progress: bool, record: dict, label: str) -> None:
    """Until the mission's end: the progress bar, the scheduled node kills and restarts, and a process
    that exits early (a problem in ``record``)."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    bar = tqdm(total=int(duration_s), unit="sim s", disable=not (progress and tty), mininterval=0.5, desc=label,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} sim s [{elapsed}<{remaining}]")
    next_line = 0.0                          # without a terminal: a line every tenth of the run
    kills = sorted((t_k, vid) for vid, t_k, _ in node_restarts)
    starts = sorted((t_s, vid) for vid, _, t_s in node_restarts)
    down: set = set()                        # nodes killed on purpose, not yet started again
    names = [f"node{v.id}" for v in scn.vehicles] + ["sitl"] + (["hub"] if "hub" in fl.procs else [])
    clock.start()
    while True:
        t, holding = clock.now()
        if t >= duration_s + END_MARGIN_S:
            break
        # under lockstep the SITL holds at the kill's instant (2) until told the node is dead (SIGUSR1)
        while kills and kills[0][0] <= t and (not clock.lockstep or holding == 2):
            vid = kills.pop(0)[1]
            fl.procs[f"node{vid}"].kill()
            fl.procs[f"node{vid}"].wait()
            down.add(f"node{vid}")
            if clock.lockstep:
                fl.procs["sitl"].send_signal(signal.SIGUSR1)
        while starts and starts[0][0] <= t and not (kills and kills[0][0] <= t):
            vid = starts.pop(0)[1]
            fl.start(f"node{vid}", node_args[vid])
            down.discard(f"node{vid}")
        bar.n = min(int(t), int(duration_s))
        bar.refresh()
        if progress and not tty and bar.n >= next_line:
            print(f"  {bar.n:5d} / {int(duration_s)} sim s", file=sys.stderr, flush=True)
            next_line += duration_s / 10.0
        gone = [nm for nm in names if nm not in down and fl.procs[nm].poll() is not None]
        if gone:
            record["problems"].append(f"stopped early: {', '.join(gone)} exited")
            break
        time.sleep(0.25 if not (kills or starts) else 0.02)
    bar.n = bar.total if not record["problems"] else bar.n
    bar.close()


def run_loopback(scn: Scenario, out_dir, *, speedup, duration_s: float, progress: bool = True,
                 faults: dict | None = None, events=(), node_restarts=(), lockstep: bool = True) -> dict:
    """Run ``scn`` over MAVLink on 127.0.0.1 into ``out_dir``; returns the run record (``run.json``).

    ``lockstep`` (the default): the SITL owns simulation time and steps in lockstep with the nodes
    (``sitl/lockstep.py``), ``speedup`` is a ceiling (None: as fast as the machine allows), and the nodes'
    mesh and the links' faults (over the scenario's own message loss and delays,
    ``fleet.loopback.scenario_links``) are simulated inside the SITL on its clock. Otherwise everything runs on the
    wall clock at ``speedup``, with a hub process and UDP fault relays, and a run that falls behind is
    reported unhealthy (``fleet.health``).

    ``faults`` makes links lossy, in simulated seconds from the mission's start: ``{"target": Faults(loss=0.3),
    "mesh:2": Faults(blackouts=((300, 360),))}``; ``events`` are the SITL's (``sitl.events``: ``"reboot:2@200"``,
    ...) and ``node_restarts`` ``(vehicle id, t_kill, t_start)``: that node is killed (SIGKILL, not a word)
    and started again (under lockstep the simulation holds at ``t_start`` until it answers)."""
    from .health import clock_health

    if not lockstep and speedup is None:
        raise MpfError("--speedup max needs lockstep: a wall-clock run must be given its speed-up")
    if not lockstep and progress:
        from .loopback import scenario_links
        if scenario_links(scn):
            print("wall clock: the scenario's own message loss and delays ([communication], [target_fixes] "
                  "delay_s and jitter_s) are not simulated in this run, only the faults given; a lockstep run "
                  "(the default) simulates both", flush=True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("clock", "sitl.json", *[f"node{v.id}.json" for v in scn.vehicles]):
        (out / stale).unlink(missing_ok=True)
    fl, relays = Fleet(out), []
    t_wall0 = time.monotonic()
    record = {"scenario": scn.name, "clock": "lockstep" if lockstep else "wall",
              "speedup": "max" if speedup is None else speedup, "duration_s": duration_s, "epoch_s": EPOCH_S,
              "vehicles": [v.id for v in scn.vehicles], "node_restarts": [list(r) for r in node_restarts],
              "exit_codes": {}, "healthy": False, "problems": []}
    label = f"{scn.name} {'lockstep' if lockstep else 'wall clock'} x{'max' if speedup is None else f'{speedup:g}'}"
    try:
        fl, node_args, relays = _start_on_free_ports(scn, out, duration_s, events, progress, lockstep=lockstep,
                                                     speedup=speedup, faults=faults, node_restarts=node_restarts)
        _watch(fl, scn, _Clock(out, lockstep, speedup), node_args, duration_s, node_restarts, progress, record,
               label)
    finally:
        fl.stop([nm for nm in fl.procs if nm.startswith("node")])   # first: their zero setpoints reach the SITL
        fl.stop()
        for key, vid, relay in relays:
            relay.close()
            record.setdefault("relays", []).append({"link": key, "vehicle": vid, "up": vars(relay.up.stats),
                                                    "down": vars(relay.down.stats)})
    record["wall_s"] = round(time.monotonic() - t_wall0, 1)
    record["exit_codes"] = {nm: p.returncode for nm, p in fl.procs.items()}
    for v in scn.vehicles:
        log = (out / f"node{v.id}.log").read_text()
        rc = fl.procs[f"node{v.id}"].returncode if f"node{v.id}" in fl.procs else None
        if rc != 0:
            record["problems"].append(f"node {v.id} exited with {rc} (see node{v.id}.log)")
        if "engaged: " not in log:
            record["problems"].append(f"vehicle {v.id} never engaged (see node{v.id}.log)")
    record["clock_health"], clock_problems = clock_health(out, record)
    record["speedup_reached"] = record["clock_health"].get("speedup_reached",
                                                           record["clock_health"].get("speedup_sustained"))
    record["problems"] += clock_problems
    if lockstep:                             # the faulty links, simulated inside the SITL
        for key, st in record["clock_health"].get("sitl", {}).get("links", {}).items():
            kind, _, vid = key.partition(":")
            record.setdefault("relays", []).append({"link": kind, "vehicle": int(vid), "up": st["up"],
                                                    "down": st["down"]})
    record["healthy"] = not record["problems"]
    (out / "run.json").write_text(json.dumps(record, indent=2))
    return record


__all__ = ["run_loopback", "resolved_fleet", "free_udp_block", "Fleet", "StartError", "build_as_the_processes_will"]
