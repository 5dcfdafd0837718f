"""The SITL in lockstep with the nodes that drive it: simulation time advances
in ticks, and a tick ends only when every node has answered it.

The handshake is in :mod:`mpf_outer.lockstep` (a clock to each node on its
vehicle link, an ack back). Each tick ``k`` at ``T = k dt``:

1. scheduled things (``before_tick``: SITL events) happen at ``T``;
2. the vehicles and the target advance to ``T``;
3. the simulated network delivers what is due by ``T``: datagrams a fault
   delayed, and what the hub received during the last tick;
4. each endpoint sends what its entity queued, through its link's faults,
   and a vehicle's position also to the hub (the SITL's ``--out`` of a
   wall-clock run); then a clock to every node;
5. the barrier: the SITL receives (setpoints, commands, neighbour values),
   each message handled at ``T`` (or later, through a delay), until every
   node it waits for has acked ``k``, or ``wait_s`` of wall time has passed:
   then each late node is counted and not waited for again until it answers.

The network of a loopback run is simulated here, in simulation time, so that
a fault means the same at any speed-up: every link can carry
:class:`sitl.network.Faults` (the keys of the fault matrix, ``"vehicle:2"``,
``"target"``, ``"mesh"`` ...), drawn as ``fleet.memfleet`` draws them; and the
nodes' mesh is a :class:`LockstepHub` on this loop (each datagram to every
other peer, as mavlink-router does), whose forwarding waits for the next
tick, so neighbour values always take exactly one tick to cross it. The clock
and the acks never pass through a fault: time is not a message the sea can
lose.

The one thing assumed of the machine: a datagram sent on loopback is in the
receiving socket when ``sendto`` returns (Linux delivers loopback traffic in
the sender's call), so what a node sent before its ack, on any link, is there
when the ack is read, and what the SITL sent before a clock is there when the
node reads it. A kernel that deferred loopback delivery under load could move
a message by a tick; the determinism test would see it, and
``bench/loopback_order.py`` measures the assumption on a machine (here: no
datagram out of order in 10^6 rounds beside a CPU hog and a loopback flood).

``speedup`` is a ceiling (ticks are not started before their wall-clock
instant at that speed-up); None runs as fast as the nodes answer. Time holds
at the start until every vehicle has a node, at an expected restart until the
node is back, and once every node has said BYE (the mission is over) until one
says hello again: a lockstep SITL never runs on alone.
"""

from __future__ import annotations

import heapq
import itertools
import math
import selectors
import socket
import struct
import time
from dataclasses import dataclass, field

from mpf_outer import lockstep as ls
from mpf_outer.errors import ConfigError

from .network import Faults, link_directions
from .server import Endpoint, signing_timestamp, waiting_datagrams

NODE_COMPID = 191           # MAV_COMP_ID_ONBOARD_COMPUTER: the nodes' acks come from it
DEFAULT_DT_S = 0.025
DEFAULT_WAIT_S = 2.0        # wall seconds a tick waits for a node before going on without it
JOIN_TIMEOUT_S = 60.0       # wall seconds the start (or an expected restart) waits for a node to say hello


@dataclass
class Participant:
    """A node driving one vehicle, as the vehicle's endpoint knows it (by its address)."""

    addr: tuple
    sysid: int
    waiting: bool = True       # the barrier waits for its ack
    acked: int = -1            # the last tick it acked
    timeouts: int = 0          # ticks that went on without it


@dataclass
class LockstepStats:
    ticks: int = 0
    wall_s: float = 0.0
    wall_ticking_s: float = 0.0      # wall time of the ticks, without the waits for nodes to start
    barrier_wall_s: float = 0.0      # of which spent waiting for the nodes' acks
    paced_s: float = 0.0             # of which slept to keep under the speed-up ceiling
    timeouts: dict = field(default_factory=dict)     # vehicle sysid -> ticks that went on without its node
    joins: dict = field(default_factory=dict)        # vehicle sysid -> nodes that said hello
    byes: dict = field(default_factory=dict)
    join_timeouts: int = 0
    stray_acks: int = 0              # acks from addresses that never said HELLO (ignored)
    stops: dict = field(default_factory=dict)        # vehicle sysid -> nodes stopped by the launcher at a hold


def _header_sysid(data: bytes) -> int | None:
    """The sender's system id from a MAVLink 1 or 2 frame's header, without parsing the frame."""
    if len(data) >= 6 and data[0] == 0xFD:
        return data[5]
    if len(data) >= 4 and data[0] == 0xFE:
        return data[3]
    return None


class LockstepHub:
    """The nodes' mesh on the lockstep loop: each datagram to every other peer, whole (mavlink-router's part)."""

    def __init__(self, port: int = 0, bind: str = "127.0.0.1"):
        self.port, self.bind_host = port, bind
        self.peers: dict = {}            # address -> system id (from the first datagram's header)
        self.datagrams = 0
        self.send_errors = 0

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((self.bind_host, self.port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    def datagrams_in(self):
        for data, addr in waiting_datagrams(self.sock, self):
            self.datagrams += 1
            sysid = _header_sysid(data)
            if addr not in self.peers and sysid is not None:
                for old in [a for a, s in self.peers.items() if s == sysid]:
                    del self.peers[old]          # one mesh link per node: a restarted node's replaces the old
                self.peers[addr] = sysid
            yield data, addr

    def sendto(self, data: bytes, addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            self.send_errors += 1


class LockstepServer:
    """Endpoints (vehicles, target) and optionally the hub, stepped in lockstep with their nodes.

    ``faults``: ``{"vehicle": Faults, "target:2": Faults, "mesh": Faults, ...}`` in simulation seconds;
    ``base_faults``: the scenario's own link model beneath them (``fleet.loopback.scenario_links``);
    ``expect``: ``[(vehicle sysid, t_s)]``: at ``t_s`` the run holds until a node of that vehicle is
    there again (a node restarted by the launcher: its start-up costs wall time, not simulation time).
    """

    def __init__(self, endpoints: list[Endpoint], *, dt_s: float = DEFAULT_DT_S, speedup: float | None = None,
                 wait_s: float = DEFAULT_WAIT_S, hub: LockstepHub | None = None, faults: dict | None = None,
                 base_faults: dict | None = None, expect=(), stops=(), join_timeout_s: float = JOIN_TIMEOUT_S,
                 clock_path: str | None = None, say=print):
        if not (math.isfinite(dt_s) and 0.001 <= dt_s <= 0.1):
            raise ConfigError(f"lockstep tick: 1 ms to 100 ms, got {dt_s!r} s")
        if speedup is not None and not speedup > 0:
            raise ConfigError("speedup must be > 0 (or None: as fast as the nodes answer)")
        self.endpoints, self.dt, self.speedup, self.wait_s = endpoints, float(dt_s), speedup, float(wait_s)
        self.hub, self.join_timeout_s, self.say = hub, float(join_timeout_s), say
        self.vehicles = {ep.sysid: ep for ep in endpoints if hasattr(ep.entity, "state")}
        self.participants: dict = {sysid: {} for sysid in self.vehicles}   # sysid -> {addr: Participant}
        self.expect = sorted((float(t), int(sysid)) for sysid, t in expect)
        self.stops = sorted((float(t), int(sysid)) for sysid, t in stops)
        self._resume = False
        for t, sysid in self.expect + self.stops:
            if sysid not in self.vehicles:
                raise ConfigError(f"lockstep: expected node of vehicle {sysid}, which this SITL does not run")
        self._links = self._fault_links(dict(faults or {}), base_faults)
        self._queue: list = []
        self._seq = itertools.count()
        self._hub_held: list = []        # (data, from sysid): forwarded at the next tick
        self._stop = False
        self.tick, self.t_sim = 0, 0.0
        self.stats = LockstepStats(timeouts={s: 0 for s in self.vehicles}, joins={s: 0 for s in self.vehicles},
                                   byes={s: 0 for s in self.vehicles}, stops={s: 0 for s in self.vehicles})
        self._clock_path = clock_path
        self._clock_fd = None

    # -- set-up -------------------------------------------------------------------
    def _fault_links(self, faults: dict, base: dict | None) -> dict:
        """(kind, sysid) -> (up, down) directions (:func:`sitl.network.link_directions`), seeded as the
        relays and ``fleet.memfleet`` seed them; a fault on one vehicle's link (``"mesh:2"``) outranks
        one on every vehicle's (``"mesh"``), and ``base`` (the scenario's own links) lies under both."""
        for key, f in faults.items():
            kind, _, which = key.partition(":")
            if kind not in ("vehicle", "target", "mesh") or not isinstance(f, Faults) \
                    or (which and (not which.isdigit() or int(which) not in self.vehicles)):
                raise ConfigError(f"faults: {key!r}: a link (vehicle, target or mesh, optionally ':ID' of a "
                                  f"vehicle of this SITL) and its Faults")
            if kind == "mesh" and self.hub is None:
                raise ConfigError(f"faults: {key!r}: no hub in this SITL to carry the mesh")
        return link_directions(faults, self.vehicles, base)

    def open(self) -> None:
        for ep in self.endpoints:
            ep.open()
            ep.clock_encoder = type(ep.encoder)(None, srcSystem=ep.sysid, srcComponent=ls.LOCKSTEP_COMPID)
            if ep.key is not None:
                ep.clock_encoder.signing.secret_key = ep.key
                ep.clock_encoder.signing.sign_outgoing = True
                ep.clock_encoder.signing.link_id = 0
        if self.hub is not None:
            self.hub.open()
        if self._clock_path:
            import os
            self._clock_fd = os.open(self._clock_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
            self._publish_clock()

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
        if self.hub is not None:
            self.hub.close()
        if self._clock_fd is not None:
            import os
            os.close(self._clock_fd)
            self._clock_fd = None

    def stop(self, *_args) -> None:
        self._stop = True

    def resume(self, *_args) -> None:
        """The launcher has stopped the node a stop-hold waits for (SIGUSR1 in ``mpf-fleet sitl``)."""
        self._resume = True

    def _publish_clock(self) -> None:
        """The simulation's time for the launcher (progress, scheduled node restarts): (tick, t_s, holding)."""
        if self._clock_fd is not None:
            import os
            os.pwrite(self._clock_fd, struct.pack("<qdqq", self.tick, self.t_sim, self._holding, self.tick), 0)

    _holding = 0     # 1 while a tick waits for a node to (re)start
    _clocks_sent = False    # this tick's clocks have gone out (a node joining now owes the next one)

    # -- the network ----------------------------------------------------------------
    def _schedule(self, kind: str, sysid: int | None, up: bool, action, now: float) -> None:
        """``action(t)`` now or at the times the link's faults give (none: the datagram is lost)."""
        link = self._links.get((kind, sysid)) if sysid is not None else None
        if link is None:
            action(now)
            return
        for t_rel in link[0 if up else 1].schedule(now, now):
            if t_rel <= now + 1e-12:
                action(now)
            else:
                heapq.heappush(self._queue, (t_rel, next(self._seq), action))

    def _release_due(self, t: float) -> None:
        while self._queue and self._queue[0][0] <= t + 1e-9:
            _, _, action = heapq.heappop(self._queue)
            action(t)

    def _forward_hub(self, data: bytes, from_sysid: int | None, t: float) -> None:
        """One datagram to every hub peer but its sender, each through its mesh link down."""
        hub = self.hub
        for addr, sysid in list(hub.peers.items()):
            if sysid != from_sysid:
                self._schedule("mesh", sysid, False, lambda _t, a=addr: hub.sendto(data, a), t)

    def _kind_sysid(self, ep: Endpoint, addr) -> tuple[str, int | None]:
        if ep.sysid in self.vehicles:
            return "vehicle", ep.sysid
        return "target", ep.peer_sysids.get(addr)

    def _flush(self, t: float, unix: float) -> None:
        for ep in self.endpoints:
            msgs = ep.entity.pop_outgoing()
            if not msgs:
                continue
            dests = ep.destinations()
            for msg, buf in ep.pack(msgs, unix):
                for addr in dests:
                    kind, sysid = self._kind_sysid(ep, addr)
                    self._schedule(kind, sysid, False, lambda _t, e=ep, b=buf, a=addr: e.sendto(b, a), t)
                if self.hub is not None and ep.sysid in self.vehicles and msg.get_type() == "GLOBAL_POSITION_INT":
                    self._forward_hub(buf, ep.sysid, t)     # what a wall-clock SITL's --out gives the hub

    def _send_clocks(self, t: float, unix: float) -> None:
        for sysid, parts in self.participants.items():
            if not parts:
                continue
            ep = self.vehicles[sysid]
            if ep.key is not None:
                ep.clock_encoder.signing.timestamp = max(ep.clock_encoder.signing.timestamp,
                                                         signing_timestamp(unix))
            buf = ls.clock_message(self.tick, t).pack(ep.clock_encoder)
            for addr in parts:
                ep.sendto(buf, addr)

    # -- receiving --------------------------------------------------------------------
    def _on_ack(self, ep: Endpoint, addr, msg) -> None:
        parts = self.participants[ep.sysid]
        code = int(msg.time_boot_ms)
        p = parts.get(addr)
        if code == ls.BYE:
            if parts.pop(addr, None) is not None:
                self.stats.byes[ep.sysid] += 1
                self.say(f"t={self.t_sim:8.1f} s  lockstep: the node of vehicle {ep.sysid} left")
            return
        if p is None:
            if code != ls.HELLO:             # only a HELLO joins: a stray ack is not a node to wait for
                self.stats.stray_acks += 1
                return
            for old in [a for a, q in parts.items() if not q.waiting]:
                del parts[old]                   # one node per vehicle: a new one replaces one that went silent
                ep.peers.pop(old, None)          # (and its dead address gets no more telemetry)
            # a node joining now has not been sent this tick's clock: it owes the next one
            parts[addr] = Participant(addr, msg.get_srcSystem(), acked=self.tick if self._clocks_sent else -1)
            self.stats.joins[ep.sysid] += 1
            self.say(f"t={self.t_sim:8.1f} s  lockstep: the node of vehicle {ep.sysid} joined ({addr[0]}:{addr[1]})")
            return
        if not p.waiting:               # late before, alive now: waited for again (it has this tick's clock)
            p.waiting = True
            self.say(f"t={self.t_sim:8.1f} s  lockstep: the node of vehicle {ep.sysid} answers again")
        if code == self.tick % ls.TICK_MOD:
            p.acked = self.tick

    def _receive(self, ep: Endpoint, t: float, unix: float) -> None:
        for data, addr in ep.datagrams():
            msgs = ep.decode(data, addr, unix)
            if ep.sysid in self.vehicles:
                acks = [m for m in msgs if m.get_type() == "SYSTEM_TIME" and m.get_srcComponent() == NODE_COMPID]
                for m in acks:
                    self._on_ack(ep, addr, m)
                msgs = [m for m in msgs if not (m.get_type() == "SYSTEM_TIME" and m.get_srcComponent() == NODE_COMPID)]
            if not msgs:
                continue
            kind, sysid = self._kind_sysid(ep, addr)
            self._schedule(kind, sysid, True, lambda tt, e=ep, ms=msgs: [e.deliver(m, tt) for m in ms], t)

    def _receive_hub(self, t: float) -> None:
        for data, addr in self.hub.datagrams_in():
            sysid = self.hub.peers.get(addr)
            # forwarded at the next tick: a neighbour value takes one tick to cross, whatever the
            # order in which the nodes answered this one
            self._schedule("mesh", sysid, True,
                           lambda tt, d=data, s=sysid: self._hub_held.append((d, s)), t)

    def _drain(self, sel, timeout: float | None, t: float, unix: float) -> None:
        for key, _ in sel.select(timeout=timeout):
            if key.data is self.hub:
                self._receive_hub(t)
            else:
                self._receive(key.data, t, unix)

    def _hold_for_stop(self, sel, sysid: int) -> None:
        """A node the launcher kills at this instant: hold until it says it has (``resume``), then forget
        that node, so that it dies at the same simulated instant at any speed and costs no wait."""
        self.say(f"t={self.t_sim:8.1f} s  lockstep: holding while the node of vehicle {sysid} is stopped")
        self._holding, self._resume = 2, False
        self._publish_clock()
        w0 = time.monotonic()
        while not self._stop and not self._resume and time.monotonic() < w0 + self.join_timeout_s:
            self._drain(sel, 0.05, self.t_sim, time.time())
        ep = self.vehicles[sysid]
        for addr in list(self.participants[sysid]):
            del self.participants[sysid][addr]
            ep.peers.pop(addr, None)
        self.stats.stops[sysid] += 1
        self._holding = 0
        self._publish_clock()
        self._wall_origin += time.monotonic() - w0

    def _all_left(self) -> bool:
        return sum(self.stats.byes.values()) > 0 and not any(self.participants.values())

    def _hold_while_empty(self, sel) -> bool:
        """Every node said BYE: nothing to step for (a mission's end, all nodes stopped). Time resumes
        when a node says hello; after ``join_timeout_s`` without one the run is over (False): a SITL
        never runs on alone past its nodes."""
        self.say(f"t={self.t_sim:8.1f} s  lockstep: every node has left; holding until one says hello")
        self._holding = 1
        self._publish_clock()
        w0 = time.monotonic()
        while not self._stop and not any(self.participants.values()) and time.monotonic() < w0 + self.join_timeout_s:
            self._drain(sel, 0.2, self.t_sim, time.time())
        self._holding = 0
        self._publish_clock()
        self._wall_origin += time.monotonic() - w0
        return any(self.participants.values())

    def _waiting_for(self) -> list:
        return [p for parts in self.participants.values() for p in parts.values()
                if p.waiting and p.acked < self.tick]

    def _barrier(self, sel, t: float, unix: float) -> None:
        w0 = time.monotonic()
        deadline = w0 + self.wait_s
        while not self._stop:
            late = self._waiting_for()
            if not late:
                break
            left = deadline - time.monotonic()
            if left <= 0.0:
                for p in late:
                    p.waiting = False
                    p.timeouts += 1
                    vid = next(s for s, parts in self.participants.items() if p.addr in parts)
                    self.stats.timeouts[vid] += 1
                    self.say(f"t={t:8.1f} s  lockstep: no answer from the node of vehicle {vid} within "
                             f"{self.wait_s:g} s wall; going on without it until it answers")
                break
            self._drain(sel, min(left, 0.1), t, unix)         # (a stop is noticed within 0.1 s)
        self._drain(sel, 0.0, t, unix)      # what the nodes sent before their acks, on their other links
        self.stats.barrier_wall_s += time.monotonic() - w0

    def _hold_for_nodes(self, sel, sysids, why: str) -> None:
        """Tick no further until each of ``sysids`` has a node answering (bounded by ``join_timeout_s``)."""
        def missing():
            return [s for s in sysids if not any(p.waiting for p in self.participants[s].values())]
        if not missing():
            return
        self.say(f"t={self.t_sim:8.1f} s  lockstep: waiting for the node{'s' if len(missing()) > 1 else ''} of "
                 f"vehicle{'s' if len(missing()) > 1 else ''} {', '.join(map(str, missing()))} ({why})")
        self._holding = 1
        self._publish_clock()
        w0 = time.monotonic()
        deadline = w0 + self.join_timeout_s
        while not self._stop and missing() and time.monotonic() < deadline:
            self._drain(sel, min(0.2, max(0.0, deadline - time.monotonic())), self.t_sim, time.time())
        if missing() and not self._stop:
            self.stats.join_timeouts += 1
            self.say(f"t={self.t_sim:8.1f} s  lockstep: no node for vehicle(s) {missing()} within "
                     f"{self.join_timeout_s:g} s; going on without")
        self._holding = 0
        self._publish_clock()
        self._wall_origin += time.monotonic() - w0       # the ceiling does not make up for the wait

    # -- the run ------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, before_tick=None, on_tick=None, wait_for_nodes: bool = True,
            on_advance=None) -> None:
        """Tick until stopped or past ``duration_s``; ``before_tick(t)`` / ``on_tick(t)`` around each tick;
        ``on_advance(t)`` once the entities are at ``t``, before the clocks: what it sends besides MAVLink
        (the target on NMEA 2000) is in the nodes' sockets when they read the clock, as MAVLink is."""
        sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            sel.register(ep.sock, selectors.EVENT_READ, ep)
        if self.hub is not None:
            sel.register(self.hub.sock, selectors.EVENT_READ, self.hub)
        wall0 = time.monotonic()
        self._wall_origin = wall0
        try:
            if wait_for_nodes:
                self._hold_for_nodes(sel, list(self.vehicles), "start")
            t_start = time.monotonic()
            self._wall_origin = t_start
            while not self._stop:
                t = self.t_sim = self.tick * self.dt
                if duration_s is not None and t > duration_s + 1e-9:
                    break
                if self.speedup is not None:
                    ahead = self._wall_origin + t / self.speedup - time.monotonic()
                    if ahead > 0.0:
                        time.sleep(ahead)
                        self.stats.paced_s += ahead
                if before_tick is not None:
                    before_tick(t)
                while self.stops and self.stops[0][0] <= t + 1e-9:
                    self._hold_for_stop(sel, self.stops.pop(0)[1])
                while self.expect and self.expect[0][0] <= t + 1e-9:
                    self._hold_for_nodes(sel, [self.expect.pop(0)[1]], "restarted")
                if self._all_left() and not self._hold_while_empty(sel):
                    break
                unix = time.time()
                for ep in self.endpoints:
                    ep.entity.advance(t)
                if on_advance is not None:
                    on_advance(t)
                self._release_due(t)
                # in the order of their senders (each sender's own in its order): the destinations' fault
                # draws must not depend on which node happened to answer first
                held, self._hub_held = sorted(self._hub_held, key=lambda h: -1 if h[1] is None else h[1]), []
                for data, sysid in held:
                    self._forward_hub(data, sysid, t)
                self._flush(t, unix)
                self._send_clocks(t, unix)
                self._clocks_sent = True
                self._publish_clock()
                self._barrier(sel, t, unix)
                self._clocks_sent = False
                if on_tick is not None:
                    on_tick(t)
                self.stats.ticks += 1
                self.tick += 1
            self.stats.wall_ticking_s = time.monotonic() - t_start
        finally:
            self.stats.wall_s = time.monotonic() - wall0
            sel.close()

    def status(self) -> dict:
        """What the run did, for ``sitl.json``: ticks, the speed-up reached, the nodes it went on without."""
        st = self.stats
        sim = st.ticks * self.dt
        busy = st.wall_ticking_s - st.paced_s
        return {"clock": "lockstep", "dt_s": self.dt, "speedup": self.speedup if self.speedup else "max",
                "t_sim_s": round(self.t_sim, 3), "ticks": st.ticks, "wall_s": round(st.wall_s, 2),
                "speedup_reached": round(sim / st.wall_ticking_s, 2) if st.wall_ticking_s > 0 else None,
                "speedup_possible": round(sim / busy, 2) if busy > 0 else None,
                "barrier_fraction": round(st.barrier_wall_s / st.wall_ticking_s, 3) if st.wall_ticking_s > 0 else None,
                "timeouts": {str(k): v for k, v in st.timeouts.items()},
                "joins": {str(k): v for k, v in st.joins.items()}, "byes": {str(k): v for k, v in st.byes.items()},
                "stops": {str(k): v for k, v in st.stops.items()}, "join_timeouts": st.join_timeouts,
                "stray_acks": st.stray_acks,
                "links": {f"{kind}:{vid}": {"up": vars(a.stats), "down": vars(b.stats)}
                          for (kind, vid), (a, b) in self._links.items()}}


def read_clock(path: str) -> tuple[int, float, int] | None:
    """(tick, simulation time, holding: 0 no, 1 for a node to start, 2 for one to be stopped) from a
    lockstep SITL's clock file, or None before it ticks (or on a read torn by a write: read again)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(32)
    except OSError:
        return None
    if len(data) < 32:
        return None
    tick, t, holding, check = struct.unpack("<qdqq", data)
    if check != tick or not math.isfinite(t):
        return None
    return tick, t, holding


__all__ = ["LockstepServer", "LockstepHub", "Participant", "read_clock", "DEFAULT_DT_S"]
