"""Latency of the node: from a pose's arrival to the setpoint computed from it leaving.

    python3 bench/latency.py [--nodes 1,10,50,100] [--seconds 20] [--warmup 8] [--json FILE] [--verbose]
                             [--quiet-streams] [--logs]

For each node count N, ``mpf-fleet sitl`` runs N simulated vehicles and the
target at real time as a separate process (its CPU stays out of this one's
loop), and this process runs N nodes in the very loop ``mpf-outer run
--vehicle all`` runs (``mpf_outer.run.WallLoop``): it sleeps in ``select`` on
every node's sockets, and on each wake-up services the nodes with a datagram
waiting, then those with something due (reads their links, runs a control step
on a new own pose, sends). The fleet is written as a temporary fleet file extending
``paper-dob3`` (observer law): vehicles on a 10 m grid, 25 m circles at phases
360 k / N degrees, a ring graph, ``auto_engage``. There is no mesh, so the
nodes' neighbour messages are not delivered (1 Hz each, small next to the
~30 telemetry datagrams a second each vehicle sends).

Measured, over ``--seconds`` after every node is engaged and ``--warmup`` more:

* wake-up -> send, new-pose steps: ``perf_counter`` from the loop's wake-up
  to the setpoint's send, for each setpoint sent in the wake-up that brought
  its node a new own pose (what ``NodeShell(latency=...)`` collects), with
  their share of all setpoints: p50 / p99 / max;
* pose in -> send, every step: from the wake-up that brought the pose a
  setpoint was computed from to the end of the ``service()`` call that sent
  it, for every setpoint. A setpoint from the node's control timer was
  computed from a pose received in an earlier wake-up, so this includes the
  time the pose waited in the node;
* setpoints per second per node, the loop's wake-ups per second, this
  process's CPU (``process_time``) per setpoint sent (all in: parsing every
  datagram, control, packing, sending) and as a share of one core, and the
  SITL process's share of a core (``/proc``, Linux);
* with 5 nodes or more, the new-pose latency of the first and the last fifth
  of the nodes in the fleet's order.

The SITL child runs in its own session (a stray signal to our process group
cannot stop it mid-measurement); it is always terminated on the way out, and
its ``--duration`` bounds its life should this process be killed outright.

Not included: the time a datagram waits in the kernel before the loop wakes up
(or while the loop services other nodes before reading it). Included: the time
spent servicing the nodes before it in the same wake-up. Figures depend on the
machine and on what else runs on it (here: the SITL process).
"""

from __future__ import annotations

import os

# one BLAS thread: the matrices are tiny and spinning BLAS threads distort timings
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ["MAVLINK20"] = "1"            # before pymavlink is imported

import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)  # run from a checkout

import argparse
import contextlib
import io
import json
import math
import platform
import re
import select
import signal
import socket
import subprocess
import tempfile
import time

import numpy as np

from fleet.scenario import load_scenario
from mpf_outer import heap
from mpf_outer.errors import MpfError
from mpf_outer.run import WallLoop, open_shells

ENGAGE_TIMEOUT_S = 60.0                  # wall seconds for every node to engage
SITL_START_TIMEOUT_S = 30.0              # for the SITL to print its endpoints
_ENDPOINT = re.compile(r"^(vehicle|target)\s+sysid\s+(\d+) on udp ([\d.]+):(\d+)")


# -- set-up -------------------------------------------------------------------

def free_port_block(n: int) -> int:
    """The first of ``n`` consecutive UDP ports free on 127.0.0.1 (free when probed)."""
    for _ in range(100):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
        s.close()
        if base + n >= 65536:
            continue
        socks = []
        try:
            for k in range(n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError(f"no block of {n} free UDP ports on 127.0.0.1")


def fleet_toml(n: int, base_port: int, quiet_streams: bool = False) -> str:
    """N vehicles on a 10 m grid around (-100, -100), 25 m circles spread in phase, a ring graph."""
    cols = math.ceil(math.sqrt(n))
    lines = ['extends = "paper-dob3"', f'name = "latency-{n}"', "",
             "[target]", "sysid = 250                  # above the vehicles' ids (1..N, N <= 200)", "",
             "[node]", "auto_engage = true", f"quiet_streams = {'true' if quiet_streams else 'false'}", "",
             "[communication]", 'graph = "ring"              # a line below 3 vehicles', ""]
    for k in range(n):
        north = -100.0 + 10.0 * (k // cols - (cols - 1) / 2)
        east = -100.0 + 10.0 * (k % cols - (cols - 1) / 2)
        lines += ["[[vehicles]]", f"id = {k + 1}",
                  f"start = {{ north_m = {north:.1f}, east_m = {east:.1f}, yaw_deg = 45.0 }}",
                  f'path = {{ type = "circle", radius_m = 25.0, phase_deg = {360.0 * k / n:.3f} }}',
                  f'connection = "udpout:127.0.0.1:{base_port + k}"', ""]
    return "\n".join(lines)


def start_sitl(toml: str, base_port: int, n: int, duration_s: float, stderr) -> tuple:
    """``mpf-fleet sitl`` as a child process; returns it and the target's UDP port."""
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "sitl", toml, "--port", str(base_port),
                             "--speedup", "1", "--duration", f"{duration_s:.0f}"],
                            cwd=_ROOT, stdout=subprocess.PIPE, stderr=stderr,
                            start_new_session=True)   # signals to our process group are ours to handle
    try:
        endpoints = read_endpoints(proc, n + 1, SITL_START_TIMEOUT_S)
    except BaseException:
        stop_process(proc)
        raise
    vehicles = [port for kind, _, port in endpoints if kind == "vehicle"]
    targets = [port for kind, _, port in endpoints if kind == "target"]
    if vehicles != [base_port + k for k in range(n)] or len(targets) != 1:
        stop_process(proc)
        raise RuntimeError(f"the SITL opened unexpected ports: {endpoints}")
    return proc, targets[0]


def read_endpoints(proc, count: int, timeout_s: float) -> list:
    """``count`` endpoint lines of ``mpf-fleet sitl`` as (kind, sysid, port), within ``timeout_s``."""
    fd = proc.stdout.fileno()
    buf, found = b"", []
    deadline = time.monotonic() + timeout_s
    while len(found) < count:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            raise RuntimeError(f"the SITL printed {len(found)} of {count} endpoints "
                               f"({'exited ' + str(proc.returncode) if proc.poll() is not None else 'timed out'})")
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if not ready:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            continue                     # EOF: poll() reports the exit on the next round
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            m = _ENDPOINT.match(line.decode(errors="replace"))
            if m:
                found.append((m[1], int(m[2]), int(m[4])))
    return found


def stop_process(proc) -> None:
    """Terminate, wait a bounded time, kill."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    if proc.stdout is not None:
        proc.stdout.close()


def shell_args(target_port: int, log_dir: str | None = None) -> argparse.Namespace:
    """What ``open_shells`` and ``Link`` read of ``mpf-outer run``'s arguments."""
    return argparse.Namespace(connect=None, target_connect=f"udpout:127.0.0.1:{target_port}", mesh=None,
                              baud=57600, key=None, profile=None, auto_engage=True, log_dir=log_dir,
                              dry_run=False)


# -- the loop -----------------------------------------------------------------

class Window:
    """What the loop records while measuring, besides the shells' own ``latency`` list."""

    def __init__(self, shells: list, samples: list):
        self.samples = samples           # the list the shells append to (wake-up -> send, new-pose steps)
        samples.clear()
        self.by_position = [[] for _ in shells]    # the same, per shell in the fleet's order
        self.every = []                  # pose wake-up -> setpoint out, every setpoint, s
        self._pose_wake: dict = {}       # shell index -> perf_counter of the wake-up with its latest pose
        self.wakeups = 0

    def service(self, k: int, sh, t: float, t_wake: float) -> None:
        st = sh.node.stats
        poses, sent, n_samples = st.poses, st.setpoints_sent, len(self.samples)
        sh.serve(t, t_wake)
        if st.poses > poses:
            self._pose_wake[k] = t_wake
        if st.setpoints_sent > sent and sh.node.state == "engaged" and k in self._pose_wake:
            self.every.append(time.perf_counter() - self._pose_wake[k])
        self.by_position[k].extend(self.samples[n_samples:])


class Loop:
    """``mpf-outer run``'s own loop (:class:`mpf_outer.run.WallLoop`, speed-up 1), each service recorded."""

    def __init__(self, shells: list, sitl):
        self.shells, self.sitl = shells, sitl
        self.wall = WallLoop(shells, 1.0)
        heap.settle()                   # as mpf-outer run does once its nodes are built (mpf_outer.heap)
        self.index = {id(sh): k for k, sh in enumerate(shells)}
        self.window: Window | None = None
        self._next_check = 0.0
        self._last_wake = None

    @property
    def t(self) -> float:
        return self.wall.t

    def run_for(self, wall_s: float, until=None) -> bool:
        """Service the nodes for ``wall_s`` or until ``until()``; True if ``until()`` ended it."""
        end = time.monotonic() + wall_s
        loop, ended = self, []

        class Stop:
            def __bool__(self):
                now = time.monotonic()
                loop._check_sitl(now)
                if until is not None and until():
                    ended.append(True)
                    return True
                return now >= end
        self.wall.run(None, Stop(), service=self._service)
        return bool(ended)

    def _service(self, sh, t: float, t_wake: float) -> None:
        win = self.window
        if win is None:
            sh.serve(t, t_wake)
            return
        if t_wake != self._last_wake:
            self._last_wake = t_wake
            win.wakeups += 1
        win.service(self.index[id(sh)], sh, t, t_wake)

    def _check_sitl(self, now: float) -> None:
        if now >= self._next_check:
            self._next_check = now + 1.0
            if self.sitl.poll() is not None:
                raise RuntimeError(f"the SITL exited early (status {self.sitl.returncode})")

    def close(self) -> None:
        self.wall.close()
        for sh in self.shells:
            try:
                sh.close(self.t)
            except Exception as exc:     # close the others regardless
                print(f"closing node {sh.vid}: {exc}", file=sys.stderr)


def all_engaged(shells: list) -> bool:
    return all(sh.node.state == "engaged" for sh in shells)


def child_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running child (Linux /proc; NaN elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


def percentiles(seconds: list) -> dict:
    """p50 / p99 / max in milliseconds (NaN without samples)."""
    a = np.array(seconds) * 1e3
    if not a.size:
        return {"p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def measure(loop: Loop, samples: list, seconds: float) -> dict:
    """Both latencies, the setpoint rate and the CPU of both processes over ``seconds`` of the loop."""
    shells = loop.shells
    loop.window = win = Window(shells, samples)
    sent0 = sum(sh.node.stats.setpoints_sent for sh in shells)
    steps0 = sum(sh.node.stats.control_steps for sh in shells)
    late0 = sum(sh.node.stats.late_steps for sh in shells)
    engagements0 = sum(sh.node.stats.engagements for sh in shells)
    sitl0, cpu0, wall0 = child_cpu_s(loop.sitl.pid), time.process_time(), time.monotonic()
    loop.run_for(seconds)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    sitl_cpu = child_cpu_s(loop.sitl.pid) - sitl0
    loop.window = None
    sent = sum(sh.node.stats.setpoints_sent for sh in shells) - sent0
    steps = sum(sh.node.stats.control_steps for sh in shells) - steps0
    late = sum(sh.node.stats.late_steps for sh in shells) - late0
    fifth = max(1, len(shells) // 5)
    first = [x for lst in win.by_position[:fifth] for x in lst]
    last = [x for lst in win.by_position[-fifth:] for x in lst]
    return {"nodes": len(shells), "wall_s": wall, "setpoints": sent,
            # every_setpoint's percentiles at top level, for a script checking the figures (issue 13);
            # late_fraction: control steps taken > 3/4 of a period after their grid instant
            **{k: v for k, v in percentiles(win.every).items() if k != "max_ms"},
            "late_fraction": late / steps if steps else math.nan,
            "setpoint_hz_per_node": sent / wall / len(shells), "wakeups_per_s": win.wakeups / wall,
            "new_pose": {"samples": len(samples), "share": len(samples) / sent if sent else math.nan,
                         **percentiles(samples),
                         "first_fifth_of_shells": percentiles(first), "last_fifth_of_shells": percentiles(last)},
            "every_setpoint": {"samples": len(win.every), **percentiles(win.every)},
            "cpu_s": cpu, "cpu_us_per_step": cpu / sent * 1e6 if sent else math.nan, "cpu_share": cpu / wall,
            "sitl_cpu_share": sitl_cpu / wall,
            "disengaged": sum(sh.node.stats.engagements for sh in shells) > engagements0
                          or not all_engaged(shells)}


@contextlib.contextmanager
def sitl_process(toml: str, base_port: int, n: int, duration_s: float, stderr):
    """The SITL child for the block, stopped on the way out whatever happens."""
    proc, target_port = start_sitl(toml, base_port, n, duration_s, stderr)
    try:
        yield proc, target_port
    finally:
        stop_process(proc)


def engage_and_measure(loop: Loop, samples: list, seconds: float, warmup: float) -> dict:
    """Wait (bounded) for every node to engage, let the fleet settle for ``warmup``, measure ``seconds``."""
    t0 = time.monotonic()
    if not loop.run_for(ENGAGE_TIMEOUT_S, until=lambda: all_engaged(loop.shells)):
        states = {sh.vid: sh.node.state for sh in loop.shells if sh.node.state != "engaged"}
        raise RuntimeError(f"not engaged after {ENGAGE_TIMEOUT_S:.0f} s: {states}")
    engage_s = time.monotonic() - t0
    loop.run_for(warmup)
    load = os.getloadavg()[0]
    return {**measure(loop, samples, seconds), "engage_s": engage_s, "load_avg_1min_before": load}


def run_config(n: int, seconds: float, warmup: float, verbose: bool, quiet_streams: bool = False,
               logs: bool = False) -> dict:
    """One node count: SITL up, nodes engaged, warm-up, measurement; everything torn down after."""
    node_out = io.StringIO()            # the nodes' own prints (start-up lines, STATUSTEXT log)
    with tempfile.TemporaryDirectory(prefix="mpf-latency-") as tmp:
        base = free_port_block(n + 1)
        toml = os.path.join(tmp, f"latency-{n}.toml")
        with open(toml, "w") as fh:
            fh.write(fleet_toml(n, base, quiet_streams))
        scn = load_scenario(toml)
        duration = ENGAGE_TIMEOUT_S + warmup + seconds + 60.0      # outlives us unless something is wrong
        with open(os.path.join(tmp, "sitl.err"), "w+") as err, \
                sitl_process(toml, base, n, duration, err) as (sitl, target_port):
            loop = None
            try:
                samples: list = []
                with contextlib.redirect_stdout(node_out):
                    args = shell_args(target_port, os.path.join(tmp, "logs") if logs else None)
                    loop = Loop(open_shells(args, scn.nodes, [v.id for v in scn.vehicles], latency=samples), sitl)
                    return engage_and_measure(loop, samples, seconds, warmup)
            except Exception:
                err.seek(0)
                print(err.read()[-2000:] + node_out.getvalue()[-2000:], file=sys.stderr)
                raise
            finally:
                if loop is not None:
                    with contextlib.redirect_stdout(node_out):
                        loop.close()
                if verbose:
                    print(node_out.getvalue(), end="")


# -- report -------------------------------------------------------------------

def table(results: list) -> str:
    """One row per node count (latencies in ms), then the new-pose latency by position in the fleet."""
    rows = [f"{'':5s} {'wake-up -> send, new-pose steps':>31s}   {'pose in -> send, every step':>23s}",
            (f"{'nodes':>5s} {'share':>7s} {'p50':>7s} {'p99':>7s} {'max':>7s}   {'p50':>7s} {'p99':>7s} "
             f"{'max':>7s}   {'Hz/node':>7s} {'wakes/s':>7s} {'CPU us/step':>11s} {'CPU %core':>9s} "
             f"{'SITL %core':>10s}")]
    for r in results:
        a, e = r["new_pose"], r["every_setpoint"]
        rows.append(f"{r['nodes']:5d} {100 * a['share']:6.0f}% {a['p50_ms']:7.2f} {a['p99_ms']:7.2f} "
                    f"{a['max_ms']:7.2f}   {e['p50_ms']:7.2f} {e['p99_ms']:7.2f} {e['max_ms']:7.2f}   "
                    f"{r['setpoint_hz_per_node']:7.2f} {r['wakeups_per_s']:7.0f} {r['cpu_us_per_step']:11.0f} "
                    f"{100 * r['cpu_share']:8.1f}% {100 * r['sitl_cpu_share']:9.1f}%"
                    + ("  (a node disengaged while measured)" if r["disengaged"] else ""))
    for r in results:
        first, last = r["new_pose"]["first_fifth_of_shells"], r["new_pose"]["last_fifth_of_shells"]
        if r["nodes"] >= 5 and math.isfinite(first["p50_ms"]) and math.isfinite(last["p50_ms"]):
            rows.append(f"{r['nodes']} nodes, wake-up -> send p50 by position in the fleet: first fifth of the nodes "
                        f"{first['p50_ms']:.2f} ms, last fifth {last['p50_ms']:.2f} ms")
    loads = ", ".join(f"{r['load_avg_1min_before']:.2f}" for r in results)
    rows.append(f"load average (1 min) when each measurement began: {loads} (this benchmark's processes included)")
    return "\n".join(rows)


def node_counts(text: str) -> list:
    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated node counts, got {text!r}") from None
    if not counts or not all(1 <= c <= 200 for c in counts):
        raise argparse.ArgumentTypeError(f"node counts must be 1..200, got {text!r}")
    return counts


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive(text: str) -> float:
    v = _number(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def non_negative(text: str) -> float:
    v = _number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def json_safe(x):
    """NaN as null: the JSON file stays standard JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [json_safe(v) for v in x]
    return x


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=node_counts, default=[1, 10, 50, 100],
                    help="node counts (default 1,10,50,100)")
    ap.add_argument("--seconds", type=positive, default=20.0, help="wall seconds measured per count")
    ap.add_argument("--warmup", type=non_negative, default=8.0, help="wall seconds after engagement, not measured")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    ap.add_argument("--verbose", action="store_true", help="print the nodes' own output")
    ap.add_argument("--quiet-streams", action="store_true",
                    help="[node] quiet_streams: the nodes stop the autopilot streams they never read")
    ap.add_argument("--logs", action="store_true", help="the nodes write their tlog and CSV (mpf-outer run --log-dir)")
    args = ap.parse_args()
    # SIGTERM unwinds like Ctrl-C: the SITL child is stopped and the temporary files removed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    cores = os.cpu_count()
    print(f"node latency, pose in -> setpoint out, {args.seconds:.0f} s measured per count after engagement "
          f"and {args.warmup:.0f} s warm-up; SITL at real time in its own process; {cores} cores")
    wall0 = time.monotonic()
    results = []
    for n in args.nodes:
        print(f"  {n} node(s)...", flush=True)
        try:
            results.append(run_config(n, args.seconds, args.warmup, args.verbose, args.quiet_streams, args.logs))
        except (RuntimeError, MpfError) as exc:
            print(f"latency: error with {n} node(s): {exc}", file=sys.stderr)
            return 1
    total = time.monotonic() - wall0
    print()
    print(table(results))
    print(f"\nwake-up -> send: from the loop's wake-up on readable sockets to the setpoint's send, for the\n"
          f"setpoints sent in the wake-up that brought their node a new own pose ('share' of all setpoints; the\n"
          f"others come from the control timer). pose in -> send: from the wake-up that brought the pose a\n"
          f"setpoint was computed from to the end of the service() call that sent it, every setpoint. Time a\n"
          f"datagram waits in the kernel before the wake-up is not included in either. CPU: this process, all\n"
          f"in, per setpoint sent and as a share of one core. This machine has {cores} cores, shared by the\n"
          f"nodes' process and the SITL's.\n"
          f"Total {total:.0f} s wall.")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(json_safe({"results": results, "seconds": args.seconds, "warmup_s": args.warmup,
                                 "quiet_streams": args.quiet_streams, "logs": args.logs,
                                 "cores": cores, "python": platform.python_version(),
                                 "machine": platform.machine(), "total_wall_s": total}), fh, indent=2)
        print(f"written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
