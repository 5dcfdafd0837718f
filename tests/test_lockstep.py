"""Lockstep simulation time (sitl/lockstep.py, mpf_outer/lockstep.py): the handshake on the wire with
hand-driven nodes, and the promise it exists for: the same seed gives the same run at any speed-up and
machine load.

The hand-driven node is a UDP socket on 127.0.0.1 speaking MAVLink 2 as a node does (system 1,
component 191), so each test decides exactly when the node answers."""

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from fleet.report import GRID_S
from mpf_outer import lockstep as ls
from sitl.lockstep import DEFAULT_DT_S, LockstepHub, LockstepServer, read_clock
from sitl.network import Faults
from sitl.params import Params
from sitl.rover import RoverVehicle
from sitl.server import Endpoint

HOME = (41.185, -8.705, 0.0)


class HandNode:
    """A node whose every word is the test's: hello, acks, BYE; it records what it hears."""

    def __init__(self, port: int, sysid: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest, self.sysid = ("127.0.0.1", port), sysid
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.dec = M.MAVLink(None)
        self.dec.robust_parsing = True

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.enc), self.dest)

    def read(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, socket.timeout):
                continue
            out += [m for m in (self.dec.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        return out

    def clocks(self, msgs) -> list:
        return [ls.clock_of(m) for m in msgs if ls.is_clock(m, self.sysid)]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def lockstep_sitl():
    started = []

    def start(n_vehicles=1, hub=False, **kw):
        eps = [Endpoint(RoverVehicle(sysid=k + 1, home=HOME, params=Params()), k + 1, 0, "127.0.0.1")
               for k in range(n_vehicles)]
        srv = LockstepServer(eps, hub=LockstepHub() if hub else None, say=lambda s: None, **kw)
        srv.open()
        th = threading.Thread(target=srv.run, kwargs={"duration_s": 1e6}, daemon=True)
        th.start()
        started.append((srv, th))
        return srv, eps

    yield start
    for srv, th in started:
        srv.stop()
        th.join(timeout=10)
        srv.close()
        assert not th.is_alive()


def test_time_waits_for_the_node_and_goes_on_when_it_answers(lockstep_sitl):
    srv, (ep,) = lockstep_sitl(wait_s=30.0)
    node = HandNode(ep.port)
    try:
        assert srv.tick == 0
        node.send(ls.hello_message())
        first = node.clocks(node.read(0.5))
        assert first == [(0, 0.0)]                   # tick 0, and no further: nobody has answered it
        time.sleep(0.3)
        assert srv.tick == 0 and node.clocks(node.read(0.1)) == []
        for k in range(5):                           # each ack lets exactly one more tick through
            node.send(ls.ack_message(k, k * 0.025))
            got = node.clocks(node.read(0.3))
            assert got == [(k + 1, pytest.approx((k + 1) * 0.025))], got
        # the tick's telemetry comes before its clock (the node handles it at the clock's time)
        node.send(ls.ack_message(5, 0.125))
        msgs = node.read(0.3)
        kinds = [m.get_type() + (":clock" if ls.is_clock(m, 1) else "") for m in msgs]
        assert kinds[-1] == "SYSTEM_TIME:clock"
    finally:
        node.close()


def test_a_silent_node_costs_one_bounded_wait_then_rejoins_and_a_bye_is_not_waited_for(lockstep_sitl):
    srv, (ep,) = lockstep_sitl(wait_s=1.0, speedup=20.0)
    node = HandNode(ep.port)
    try:
        t0 = time.monotonic()
        node.send(ls.hello_message())
        while srv.stats.timeouts[1] == 0 and time.monotonic() - t0 < 5:
            time.sleep(0.02)
        assert srv.stats.timeouts[1] == 1 and 0.9 < time.monotonic() - t0 < 3.0
        time.sleep(0.3)                              # not waited for any more: time runs on by itself (20x)
        assert srv.tick > 20
        node.read(0.1)
        node.send(ls.ack_message(3, 0.075))          # it answers (an old tick): waited for again...
        time.sleep(0.2)
        held = srv.tick
        time.sleep(0.3)
        assert srv.tick == held                      # ...so time waits for its ack of this tick
        node.send(ls.bye_message())                  # it leaves: the tick ends at once, no wait expires...
        time.sleep(0.3)
        assert srv.tick == held + 1 and srv.stats.byes[1] == 1 and srv.stats.timeouts[1] == 1
        assert srv._holding                          # ...and with every node gone, time holds for the next
    finally:
        node.close()


def test_the_clock_passes_a_link_that_is_down_and_the_hub_takes_one_tick(lockstep_sitl):
    down = Faults(blackouts=((0.0, 100.0),))
    srv, (ep1, ep2) = lockstep_sitl(n_vehicles=2, hub=True, wait_s=30.0, faults={"vehicle:1": down})
    a, b = HandNode(ep1.port, 1), HandNode(ep2.port, 2)
    mesh_a, mesh_b = HandNode(srv.hub.port, 1), HandNode(srv.hub.port, 2)
    try:
        for n in (a, b):
            n.send(ls.hello_message())
        for k in range(8):
            if k == 2:                               # the nodes' mesh links speak (the hub learns them)
                mesh_a.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
                mesh_b.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            for n in (a, b):
                got = n.read(0.15)
                assert n.clocks(got)[-1][0] == k, (k, n.clocks(got))
                if n is a:                           # its link is down: the clock, and nothing else
                    assert all(ls.is_clock(m, 1) for m in got), [m.get_type() for m in got]
                if n is a and k == 4:                # a neighbour value from node 1 in tick 4...
                    mesh_a.send(M.MAVLink_debug_vect_message(b"mpf_gamma", 123, 1.0, 0.0, 0.0))
                    assert not [m for m in mesh_b.read(0.2) if m.get_type() == "DEBUG_VECT"]    # ...not within it
                n.send(ls.ack_message(k, k * 0.025))
            if k == 4:                               # ...but as the next begins, before its clock
                got = mesh_b.read(0.2)
                assert [m.get_type() for m in got].count("DEBUG_VECT") == 1
        assert srv.stats.timeouts == {1: 0, 2: 0}
        assert srv.status()["links"]["vehicle:1"]["down"]["blacked_out"] > 0
    finally:
        for n in (a, b, mesh_a, mesh_b):
            n.close()


def test_a_node_expected_back_holds_time_until_it_says_hello(lockstep_sitl, tmp_path):
    clock = str(tmp_path / "clock")
    srv, (ep,) = lockstep_sitl(wait_s=0.2, expect=[(1, 1.0)], join_timeout_s=30.0, clock_path=clock)
    node = HandNode(ep.port)
    try:
        node.send(ls.hello_message())
        node.read(0.1)                               # the node goes silent (killed); after one bounded
        #                                              wait time runs on without it...
        t0 = time.monotonic()
        while not (read_clock(clock) or (0, 0.0, False))[2] and time.monotonic() - t0 < 10:
            time.sleep(0.02)
        tick, t, holding = read_clock(clock)
        assert holding and t == pytest.approx(1.0)   # ...to 1.0 s, where it waits for the node to come back
        time.sleep(0.3)
        assert srv.t_sim == pytest.approx(1.0)
        again = HandNode(ep.port)                    # the restarted node: time goes on from where it held
        again.send(ls.hello_message())
        assert again.clocks(again.read(0.3))[0][1] == pytest.approx(1.0)
        assert list(srv.participants[1]) == [again.sock.getsockname()]    # the silent one is forgotten
        again.close()
    finally:
        node.close()


def _sitl_dir_metrics(out):
    m = json.loads((out / "metrics.json").read_text())
    for k in ("wall_s", "run"):
        m.pop(k)
    return m


def test_the_same_seed_gives_the_same_run_at_any_speed_and_load(tmp_path):
    """The demo's fleet for 60 s: as fast as the machine allows, then at most 3x with a CPU-bound process
    beside it; node logs and metrics must agree exactly (lockstep: the machine sets the pace, never the run)."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    outs = {}
    try:
        for name, speed, load in (("max", "max", False), ("x3-loaded", "3", True)):
            if not load:
                os.kill(hog.pid, 19)                 # SIGSTOP: the first run on a quiet machine
            else:
                os.kill(hog.pid, 18)                 # SIGCONT
            out = tmp_path / name
            r = subprocess.run([sys.executable, "-m", "fleet.cli", "demo", "--duration", "60", "--speedup", speed,
                                "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=300)
            assert r.returncode == 0, r.stdout + r.stderr
            outs[name] = out
    finally:
        hog.kill()
        hog.wait()
    a, b = outs["max"], outs["x3-loaded"]
    ra, rb = (json.loads((d / "run.json").read_text()) for d in (a, b))
    assert ra["speedup_reached"] > rb["speedup_reached"] and rb["speedup_reached"] <= 3.05
    assert _sitl_dir_metrics(a) == _sitl_dir_metrics(b)
    for vid in (1, 2, 3):                        # row by row, over the mission (the stop is the wall clock's)
        logs = [(d / f"node{vid}.csv").read_text().splitlines() for d in (a, b)]
        # each node stepped past the window the metrics read (duration + half their grid) before the stop
        assert all(float(log[-1].split(",")[0]) >= 60.0 + 0.5 * GRID_S for log in logs)
        rows = [[ln for ln in log if ln[0].isalpha() or float(ln.split(",")[0]) <= 60.0] for log in logs]
        assert rows[0] == rows[1] and len(rows[0]) > 500


def test_the_launcher_stops_a_run_only_once_every_node_has_stepped_past_the_window_the_metrics_read(monkeypatch):
    """The one place a lockstep run met the machine's timing was its end: stopped when the clock read the
    duration, a node still on the mission's last tick logged one row fewer than in another run of the same
    seed, and the metrics' window (and setpoint count) moved with it. The SITL publishes tick k only once every
    node has acked k-1, so the clock must read past the window by a tick before the launcher stops."""
    from types import SimpleNamespace

    from fleet import launch

    readings = iter([(59.9, 0), (60.0, 0), (60.0 + 0.5 * GRID_S, 0), (60.3, 0), (61.0, 0), (70.0, 0)])
    seen = []

    class Clock:
        lockstep = True

        def start(self):
            pass

        def now(self):
            seen.append(next(readings))
            return seen[-1]

    alive = SimpleNamespace(poll=lambda: None)
    fl = SimpleNamespace(procs={"node1": alive, "sitl": alive})
    scn = SimpleNamespace(vehicles=[SimpleNamespace(id=1)])
    record = {"problems": []}
    monkeypatch.setattr(launch.time, "sleep", lambda s: None)
    launch._watch(fl, scn, Clock(), {}, 60.0, (), False, record, "test")
    t_stop = seen[-1][0]
    assert t_stop >= 60.0 + 0.5 * GRID_S + 2 * DEFAULT_DT_S and t_stop < 70.0 and record["problems"] == []


def test_a_stray_ack_is_no_node_and_a_planned_stop_holds_time_at_its_instant(lockstep_sitl, tmp_path):
    clock = str(tmp_path / "clock")
    srv, (ep,) = lockstep_sitl(wait_s=30.0, stops=[(1, 0.5)], clock_path=clock)
    node, stray = HandNode(ep.port), HandNode(ep.port)
    try:
        stray.send(ls.ack_message(0, 0.0))           # never said HELLO: not a node to wait for
        node.send(ls.hello_message())
        for _ in range(40):                          # the node answers every tick...
            got = node.clocks(node.read(0.1))
            if not got:
                break
            node.send(ls.ack_message(*got[-1]))
        tick, t, holding = read_clock(clock)
        assert holding == 2 and t == pytest.approx(0.5)   # ...up to the stop's instant, where time holds
        assert srv.stats.stray_acks == 1 and list(srv.participants[1]) == [node.sock.getsockname()]
        srv.resume()                                 # the launcher: "it is dead"
        time.sleep(0.3)
        assert srv.participants[1] == {} and srv.stats.stops[1] == 1 and srv.stats.timeouts[1] == 0
        assert srv.t_sim > 0.5                       # and time goes on without waiting for it
    finally:
        node.close()
        stray.close()


def test_what_a_node_read_before_the_clock_is_handled_link_by_link_whenever_it_was_read():
    """A node woken early reads a tick's neighbour values (the SITL sends them first) before the
    telemetry and the clock; handled in the order read, a neighbour value or a target fix would go in
    before or after the tick's SYSTEM_TIME (the fleet time it is stamped with) as the machine's
    timing fell. The node handles a tick's messages link by link, each link's in its order."""
    from types import SimpleNamespace

    from mpf_outer.run import NodeShell

    from .nodeloop import Loop, Wire

    class _Link:
        def __init__(self, role):
            self.role, self.queue, self.tap, self.errors = role, [], None, 0
            self.conn = SimpleNamespace(mav=SimpleNamespace(send=lambda m: None))

        def read(self):
            q, self.queue = self.queue, []
            return iter(q)

    links = {role: _Link(role) for role in ("vehicle", "target", "mesh")}
    shell = NodeShell(Loop().node, links)
    handled = []
    shell._handle = lambda items, t: handled.extend((link.role, m.get_type()) for link, m in items)
    shell._step = lambda *a: None
    vehicle, target, neighbour, sitl_clock = Wire(1, 1), Wire(100, 1), Wire(2, 191), Wire(1, ls.LOCKSTEP_COMPID)
    links["mesh"].queue += neighbour([M.MAVLink_debug_vect_message(b"gamma", 0, 1.0, 0.5, 0.0)])
    assert shell.service_lockstep() is False                    # an early wake: no clock yet
    links["target"].queue += target([M.MAVLink_global_position_int_message(0, 411850000, -87050000, 0, 0, 0, 0, 0,
                                                                              9000)])
    links["vehicle"].queue += vehicle([M.MAVLink_system_time_message(1_700_000_000_000_000, 25)])
    links["vehicle"].queue += sitl_clock([ls.clock_message(1, 0.025)])
    assert shell.service_lockstep() is True
    assert handled == [("vehicle", "SYSTEM_TIME"), ("target", "GLOBAL_POSITION_INT"), ("mesh", "DEBUG_VECT")]
