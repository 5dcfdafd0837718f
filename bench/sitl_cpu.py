"""CPU cost of the MAVLink SITL: per simulated vehicle at real time, and the
highest speed-up one vehicle sustains.

    python3 bench/sitl_cpu.py [--counts 1,10,50,100] [--seconds 5] [--idle-clients] [--json FILE]

Each measurement runs ``mpf-sitl`` as a child process with a client that
registers with every vehicle (so telemetry is really packed and sent) and
drains what arrives; CPU is the child's user + system time from ``getrusage``.
By default the client does to each vehicle what a node does: asks for its
GLOBAL_POSITION_INT and ATTITUDE at 10 Hz and SYSTEM_TIME at 1 Hz
(SET_MESSAGE_INTERVAL) and sends a guided setpoint at 10 Hz and a HEARTBEAT at
1 Hz, so the SITL carries a fleet's load (``--idle-clients``: a heartbeat only,
the default streams). The SITL's own count of late ticks (turns more than
0.1 s of simulated time apart: its 10 Hz telemetry could not keep up) is read
from its exit line.

A speed-up is sustained when the child needs less than 80 % of one core for
it (beyond 100 % simulation time would run ahead of what the physics
computes; the 20 % is headroom for the clients a test also runs).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import resource
import selectors
import socket
import subprocess
import time

from pymavlink.dialects.v20 import ardupilotmega as M


def _free_port_block(n: int) -> int:
    for _ in range(50):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
        s.close()
        if base + n < 65000:
            ok = True
            for k in range(n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    t.bind(("127.0.0.1", base + k))
                except OSError:
                    ok = False
                finally:
                    t.close()
            if ok:
                return base
    raise RuntimeError("no free block of UDP ports")


_LATE = re.compile(r"late ticks (\d+) of (\d+)")


def _node_like(mav, sysid: int) -> list:
    """What a node sends a vehicle at start: its streams asked for (GLOBAL_POSITION_INT, ATTITUDE 10 Hz,
    SYSTEM_TIME 1 Hz)."""
    return [M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
            .pack(mav) for mid, us in ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000),
                                       (M.MAVLINK_MSG_ID_ATTITUDE, 100_000), (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6))]


def run(count: int, speedup: float, wall_s: float, nodes: bool = True) -> dict:
    """CPU seconds per wall second of an ``mpf-sitl`` with ``count`` vehicles at ``speedup``; ``nodes``:
    the client asks and sends what a node would (see the module's docstring)."""
    port = _free_port_block(count)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--count", str(count), "--port", str(port),
                             "--speedup", str(speedup), "--duration", str(wall_s * speedup)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for _ in range(count):
        proc.stdout.readline()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.setblocking(False)
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav)
    for k in range(count):
        sock.sendto(hb, ("127.0.0.1", port + k))
        if nodes:
            for buf in _node_like(mav, 1 + k):
                sock.sendto(buf, ("127.0.0.1", port + k))
    setpoints = [M.MAVLink_set_position_target_local_ned_message(0, 1 + k, 1, M.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0,
                                                                 1.0, 0, 0, 0, 0, 0, 0, 0.1).pack(mav)
                 for k in range(count)]
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ)
    received = 0
    t0 = time.monotonic()
    next_sp, next_hb, k_sp = t0, t0 + 1.0, 0
    try:
        while proc.poll() is None and time.monotonic() - t0 < wall_s * 3 + 10:
            now = time.monotonic()
            if nodes:
                # one setpoint per vehicle per 0.1 s, spread over the period (nodes are not in step)
                while next_sp <= now:
                    sock.sendto(setpoints[k_sp], ("127.0.0.1", port + k_sp))
                    k_sp = (k_sp + 1) % count
                    next_sp += 0.1 / count
                if now >= next_hb:
                    next_hb += 1.0
                    for k in range(count):
                        sock.sendto(hb, ("127.0.0.1", port + k))
            for _ in sel.select(timeout=min(0.05, max(0.0, next_sp - time.monotonic())) if nodes else 0.05):
                try:
                    while True:
                        sock.recvfrom(65535)
                        received += 1
                except BlockingIOError:
                    pass
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        tail = proc.stdout.read()
        proc.stdout.close()
        sock.close()
        sel.close()
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    late = _LATE.search(tail or "")
    return {"count": count, "speedup": speedup, "wall_s": wall, "cpu_s": cpu, "cpu_fraction": cpu / wall,
            "datagrams": received, "late_ticks": int(late[1]) if late else None,
            "ticks": int(late[2]) if late else None}


def cpu_per_sim_second(count: int = 1, sim_s: float = 120.0) -> float:
    """CPU seconds one simulated second costs, in process: physics, telemetry, packing, sending."""
    from sitl.rover import RoverVehicle
    from sitl.server import Endpoint

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    eps = []
    for k in range(count):
        ep = Endpoint(RoverVehicle(sysid=1 + k, home=(41.185, -8.705, 0.0)), 1 + k, 0)
        ep.open()
        ep.peers[sink.getsockname()] = None  # as if the client had registered
        eps.append(ep)
    c0 = time.process_time()
    t = 0.0
    while t < sim_s:
        t += 0.05
        for ep in eps:
            ep.entity.advance(t)
            ep.flush(time.time())
        try:
            while True:
                sink.recv(65535, socket.MSG_DONTWAIT)
        except BlockingIOError:
            pass
    cpu = time.process_time() - c0
    for ep in eps:
        ep.close()
    sink.close()
    return cpu / sim_s / count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="1,10,50,100")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--idle-clients", action="store_true",
                    help="the client only registers (the SITL's default streams, no setpoints)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    args = ap.parse_args()
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    nodes = not args.idle_clients

    startup = run(1, 1.0, 0.001, nodes=False)["cpu_s"]   # interpreter start and imports, paid once
    print(f"CPU of mpf-sitl at real time, {args.seconds:.0f} s wall each (start-up {startup:.2f} s CPU subtracted); "
          f"clients {'as nodes (10 Hz streams and setpoints)' if nodes else 'idle (default streams)'}; "
          f"load average {os.getloadavg()[0]:.2f}")
    results = []
    for n in (int(c) for c in args.counts.split(",")):
        r = run(n, 1.0, args.seconds, nodes=nodes)
        frac = max(r["cpu_s"] - startup, 0.0) / r["wall_s"]
        r.update(core_share=frac, core_share_per_vehicle=frac / n, load_avg_1min=os.getloadavg()[0])
        results.append(r)
        late = "?" if r["late_ticks"] is None else f"{r['late_ticks']} of {r['ticks']}"
        print(f"  {n:4d} vehicles: {100 * frac:6.1f} % of a core, {100 * frac / n:5.2f} % per vehicle, "
              f"{r['datagrams'] / r['wall_s']:7.0f} datagrams/s received, late ticks {late}")

    cost = cpu_per_sim_second()
    print(f"\none vehicle, in process: {1e3 * cost:.2f} ms CPU per simulated second "
          f"(physics at 20 Hz, default telemetry packed and sent)")
    best = 0.8 / cost
    print(f"highest speed-up one vehicle sustains at < 80 % of a core: ~{best:.0f}x")
    x = float(int(best // 10 * 10) or 1)
    r = run(1, x, 3.0, nodes=False)
    print(f"  check as a process at {x:.0f}x: {100 * max(r['cpu_s'] - startup, 0) / r['wall_s']:.0f} % of a core")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"results": results, "seconds": args.seconds, "clients": "nodes" if nodes else "idle",
                       "cpu_ms_per_sim_s_one_vehicle": 1e3 * cost}, fh, indent=2)


if __name__ == "__main__":
    main()
