"""The fleet as separate hosts on one radio network, in Linux network namespaces.

Each vehicle is a host of its own (a namespace with its SITL autopilot and its
node, talking over that host's loopback as a companion computer talks to the
autopilot beside it); the target vessel is another host, and a shore host runs
the MAVLink router (``fleet.loopback.Hub``, the part mavlink-router plays).
Every host has one veth leg on a bridge: the radio network, ``10.X.Y.0/24``.

    shore  .1    mpf-fleet hub                        (the nodes' mesh, every vehicle's position)
    target .100  mpf-fleet sitl --only 100            (streams to the nodes that ask it)
    vehicle k  .10+k  mpf-fleet sitl --only k  +  mpf-outer run --vehicle k

The SITL processes share one simulated clock (``--clock-start``: simulation time
0 at one wall-clock instant; namespaces share the host's clock), so every
vehicle's SYSTEM_TIME, the fleet's time base, agrees as GPS time would. Each
SITL writes its own truth log; :func:`run_netns` merges them for
``fleet.report``.

Needs root and iproute2 (``ip netns``, veth, bridge); :func:`unavailable` says
why not otherwise. Everything created is removed on the way out, whatever
happens.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import time
from pathlib import Path


from mpf_outer.errors import MpfError

from .launch import Fleet, build_as_the_processes_will, fleet_with_links
from .scenario import Scenario

VEHICLE_PORT, HUB_PORT = 5760, 14600


def _ip(*args, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise MpfError(f"{' '.join(cmd)}: {p.stderr.strip() or p.returncode}")
    return p


def unavailable() -> str | None:
    """None when namespaces can be made here; else the reason."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (install iproute2)"
    probe = f"mpfprobe{os.getpid() % 100000}"
    p = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if p.returncode != 0:
        return f"`ip netns add` fails here: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


class Topology:
    """The namespaces, veths and bridge of one run; :meth:`down` removes whatever :meth:`up` made."""

    def __init__(self, vehicle_ids, tag: str | None = None):
        tag = tag or f"{os.getpid() % 10000}"
        rng = random.Random(os.getpid())
        self.subnet = f"10.{rng.randint(100, 250)}.{rng.randint(1, 250)}"
        self.bridge = f"mpfbr{tag}"
        self.hosts = {"shore": 1, "target": 100, **{f"v{vid}": 10 + vid for vid in vehicle_ids}}
        self.ns = {h: f"mpf{tag}{h}" for h in self.hosts}
        self._made: list = []

    def addr(self, host: str) -> str:
        return f"{self.subnet}.{self.hosts[host]}"

    def up(self) -> "Topology":
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            self._made.append(("link", self.bridge))
            _ip("link", "set", self.bridge, "up")
            for k, (host, ns) in enumerate(self.ns.items()):
                _ip("netns", "add", ns)
                self._made.append(("netns", ns))
                leg, peer = f"{self.bridge}h{k}", f"{self.bridge}p{k}"
                _ip("link", "add", leg, "type", "veth", "peer", "name", peer)
                self._made.append(("link", leg))
                _ip("link", "set", peer, "netns", ns)
                _ip("link", "set", leg, "master", self.bridge)
                _ip("link", "set", leg, "up")
                _ip("addr", "add", f"{self.addr(host)}/24", "dev", peer, ns=ns)
                _ip("link", "set", peer, "up", ns=ns)
                _ip("link", "set", "lo", "up", ns=ns)
        except BaseException:
            self.down()
            raise
        return self

    def down(self) -> None:
        for kind, name in reversed(self._made):
            subprocess.run(["ip", kind, "del", name], capture_output=True)
        self._made.clear()

    def prefix(self, host: str) -> list:
        return ["ip", "netns", "exec", self.ns[host]]


def netns_fleet(scn: Scenario, topo: Topology, duration_s: float) -> dict:
    """The fleet file as the hosts see it: own autopilot on loopback, target and router across the radio."""
    return fleet_with_links(scn, duration_s, lambda k: f"udpout:127.0.0.1:{VEHICLE_PORT + k}",
                            f"udpout:{topo.addr('shore')}:{HUB_PORT}",
                            f"udpout:{topo.addr('target')}:{VEHICLE_PORT + len(scn.vehicles)}")


def _merge_truth(out: Path, parts: list) -> None:
    rows, header = [], None
    for p in parts:
        lines = p.read_text().splitlines()
        header = header or lines[0]
        rows += lines[1:]
    rows.sort(key=lambda r: float(r.split(",", 1)[0]))
    (out / "truth.csv").write_text("\n".join([header, *rows]) + "\n")


def run_netns(scn: Scenario, out_dir, *, speedup: float = 8.0, duration_s: float = 360.0,
              progress=None) -> dict:
    """Run ``scn`` across namespaces into ``out_dir`` (node logs, merged truth); returns the run record."""
    why = unavailable()
    if why:
        raise MpfError(why)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ids = [v.id for v in scn.vehicles]
    topo = Topology(ids)
    fleet_file = out / "fleet.toml"
    import tomli_w                      # the 'sim' extra
    fleet_file.write_text(tomli_w.dumps(netns_fleet(scn, topo, duration_s)))
    build_as_the_processes_will(fleet_file)       # a bad value fails here, before a namespace or process
    record = {"scenario": scn.name, "speedup": speedup, "duration_s": duration_s, "subnet": f"{topo.subnet}.0/24",
              "vehicles": ids, "problems": [], "healthy": False}
    fl = Fleet(out)
    topo.up()
    try:
        hub = topo.addr("shore")
        fl.start("hub", ["-m", "fleet.cli", "hub", "--port", str(HUB_PORT), "--bind", hub], prefix=topo.prefix("shore"))
        fl.wait_for_line("hub", "hub on udp")
        for vid in ids:
            fl.start(f"node{vid}", ["-m", "mpf_outer.run", "run", "--fleet", str(fleet_file), "--vehicle", str(vid),
                                    "--speedup", str(speedup), "--duration", str(duration_s + 60.0 * speedup),
                                    "--log-dir", str(out)], prefix=topo.prefix(f"v{vid}"))
        for vid in ids:
            fl.wait_for_line(f"node{vid}", "mpf-outer: vehicle")
        t0 = time.time() + 2.0               # simulation time 0 on every SITL at once
        common = ["--port", str(VEHICLE_PORT), "--speedup", str(speedup), "--clock-start", f"{t0:.3f}",
                  "--duration", str(duration_s + 30.0 * speedup)]
        parts = []
        for host, only, bind, outs in [("target", scn.target_link.sysid, topo.addr("target"), [])] + \
                [(f"v{vid}", vid, "127.0.0.1", ["--out", f"{hub}:{HUB_PORT}"]) for vid in ids]:
            (out / host).mkdir(exist_ok=True)
            parts.append(out / host / "truth.csv")
            fl.start(f"sitl-{host}", ["-m", "fleet.cli", "sitl", str(fleet_file), "--only", str(only), "--bind", bind,
                                      *common, *outs, "--log-dir", str(out / host)], prefix=topo.prefix(host))
        for host in ["target", *[f"v{vid}" for vid in ids]]:
            fl.wait_for_line(f"sitl-{host}", "sysid")
        end = t0 + duration_s / speedup
        while time.time() < end:
            gone = [nm for nm, p in fl.procs.items() if p.poll() is not None]
            if gone:
                record["problems"].append(f"stopped early: {', '.join(gone)} exited")
                break
            if progress is not None:
                progress(max(0.0, (time.time() - t0) * speedup), duration_s)
            time.sleep(0.5)
    finally:
        fl.stop([nm for nm in fl.procs if nm.startswith("node")])
        fl.stop()
        topo.down()
    record["exit_codes"] = {nm: p.returncode for nm, p in fl.procs.items()}
    for vid in ids:
        if fl.procs[f"node{vid}"].returncode != 0:
            record["problems"].append(f"node {vid} exited with {fl.procs[f'node{vid}'].returncode}")
        if "engaged: " not in (out / f"node{vid}.log").read_text():
            record["problems"].append(f"vehicle {vid} never engaged (see node{vid}.log)")
    if all(p.exists() for p in parts):
        _merge_truth(out, parts)
    else:
        record["problems"].append("a SITL wrote no truth log")
    from .health import clock_health     # hosts on one wall clock: did every process keep up?
    record["clock_health"], clock_problems = clock_health(out, record)
    record["speedup_reached"] = record["clock_health"].get("speedup_sustained")
    record["problems"] += clock_problems
    record["healthy"] = not record["problems"]
    (out / "run.json").write_text(json.dumps(record, indent=2))
    return record


__all__ = ["run_netns", "unavailable", "Topology", "netns_fleet"]
