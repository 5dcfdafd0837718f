"""The loopback fleet in one process, on one simulated clock: fault-injection runs in seconds.

The same pieces as ``fleet.launch.run_loopback`` (one :class:`NodeCore` per
vehicle built by ``fleet.nodes.node_for``, the SITL vehicles and target built
by ``fleet.loopback.sitl_endpoints``) exchange packed MAVLink 2 over an
in-memory network shaped like the loopback one:

* vehicle link ``k``: node ``k`` <-> vehicle ``k`` (commands, setpoints, telemetry);
* target link ``k``: the target -> node ``k``;
* mesh link ``k``: node ``k`` <-> the hub, which forwards every node's
  neighbour value and every vehicle's position to the other nodes.

Each direction of each link carries a :class:`fleet.relay.Faults` drawn by the
relay's own code (``sitl.network.FaultDirection``), with the same keys as the
MAVLink matrix (``"vehicle"``, ``"target:2"``, ``"mesh"`` ...), so a row means
the same fault in both. On top: SITL events (``sitl.events``: reboot, operator
mode, target outlier) and node restarts ``(vehicle id, t_kill, t_start)`` (the
node process dies without a word and a fresh one starts).

Deterministic for a scenario, its seed and the faults. The truth (each
vehicle's true MPF error at its node's path variable) is sampled at the
control rate into the arrays ``fleet.faults.judge`` reads.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer import law
from mpf_outer.errors import MpfError
from mpf_outer.geometry import rotation
from sitl.events import EventSchedule, parse_event
from sitl.network import link_directions

from .loopback import scenario_links, sitl_endpoints
from .nodes import node_for
from .scenario import Scenario

KINDS = ("vehicle", "target", "mesh")


@dataclass
class MemTrace:
    t: np.ndarray
    mpf_error_m: np.ndarray              # (steps, N), true; NaN while a vehicle has no node
    gamma_m: np.ndarray                  # (steps, N)
    engaged: np.ndarray                  # (steps, N) bool


@dataclass
class MemRun:
    scenario: Scenario
    trace: MemTrace
    vehicle_ids: list
    nodes_stats: list = field(default_factory=list)
    links: dict = field(default_factory=dict)
    log: list = field(default_factory=list)          # (t, vehicle id, text) of every node STATUSTEXT


class _Codec:
    """Packs a sender's messages once and decodes them as any receiver would."""

    def __init__(self, sysid: int, compid: int):
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = M.MAVLink(None)

    def __call__(self, msgs: list) -> list:
        return [self.dec.decode(bytearray(m.pack(self.enc))) for m in msgs]


class MemFleet:
    def __init__(self, scn: Scenario, faults: dict | None = None, events=(), node_restarts=(), dt_s: float = 0.025):
        faults = dict(faults or {})
        ids = [v.id for v in scn.vehicles]
        for key in faults:
            kind, _, which = key.partition(":")
            if kind not in KINDS or (which and int(which) not in ids):
                raise MpfError(f"faults: unknown link {key!r}; use vehicle, target or mesh, optionally ':ID'")
        self.scn, self.ids, self.dt = scn, ids, dt_s
        eps = sitl_endpoints(scn)
        self.vehicles = [ep.entity for ep in eps[:-1]]
        self.target = eps[-1].entity
        self.events = EventSchedule([e if not isinstance(e, str) else parse_event(e) for e in events],
                                    {ep.sysid: ep.entity for ep in eps})
        for vid, t_kill, t_start in node_restarts:
            if vid not in ids or not 0.0 <= t_kill < t_start:
                raise MpfError(f"node restart {(vid, t_kill, t_start)}: a fleet vehicle id and 0 <= t_kill < t_start")
        self.kills = sorted((t_kill, vid) for vid, t_kill, _ in node_restarts)
        self.starts = sorted((t_start, vid) for vid, _, t_start in node_restarts)
        self.nodes = [self._new_node(vid) for vid in ids]
        self.codec_vehicle = [_Codec(vid, 1) for vid in ids]
        self.codec_node = [_Codec(vid, 191) for vid in ids]
        self.codec_target = _Codec(self.target.sysid, 1)
        # up: node -> autopilot / hub; down: autopilot / target / hub -> node (seeds as the relays'),
        # over the scenario's own link model as the lockstep SITL lays it
        self.links = link_directions(faults, ids, scenario_links(scn))
        self._queue: list = []
        self._seq = itertools.count()
        self.t = 0.0
        self.log: list = []
        self._said = [0] * len(ids)
        # the receiving ends, made once: to node k, to vehicle k, and node k's values to the hub
        self._to_node = [self._node_inbox(k) for k in range(len(ids))]
        self._to_vehicle = [self.vehicles[k].handle for k in range(len(ids))]
        self._to_hub = [(lambda msg, _t, k=k: self._via_hub(k, msg)) for k in range(len(ids))]

    def _new_node(self, vid: int):
        return node_for(self.scn, vid, auto_engage=True)

    # -- the network -------------------------------------------------------------
    def _send(self, kind: str, vid: int, up: bool, deliver, msg) -> None:
        link = self.links.get((kind, vid))
        if link is None:
            deliver(msg, self.t)
            return
        for t_rel in link[0 if up else 1].schedule(self.t, self.t):
            heapq.heappush(self._queue, (t_rel, next(self._seq), deliver, msg))

    def _node_inbox(self, k: int):
        def deliver(msg, t):
            node = self.nodes[k]
            if node is not None:
                node.handle(msg, t)
        return deliver

    def _via_hub(self, k_from: int, msg) -> None:
        """Node/vehicle ``k_from`` -> hub -> every other node (each on its own mesh link down)."""
        for j, vid in enumerate(self.ids):
            if j != k_from:
                self._send("mesh", vid, False, self._to_node[j], msg)

    def _restart_nodes(self, t: float) -> None:
        while self.kills and self.kills[0][0] <= t + 1e-9:
            self.nodes[self.ids.index(self.kills.pop(0)[1])] = None       # killed: not a word more
        while self.starts and self.starts[0][0] <= t + 1e-9:
            k = self.ids.index(self.starts.pop(0)[1])
            self.nodes[k] = self._new_node(self.ids[k])
            self._said[k] = 0

    # -- the run -------------------------------------------------------------------
    def run(self, duration_s: float, progress=None, on_tick=None) -> MemRun:
        """Run to ``duration_s``; ``progress(t, duration)`` now and then, ``on_tick(t)`` after every tick."""
        scn, N = self.scn, len(self.ids)
        period = 1.0 / scn.control_rate_hz
        steps = int(round(duration_s * scn.control_rate_hz))
        tr = MemTrace(np.arange(steps) * period, np.full((steps, N), np.nan), np.full((steps, N), np.nan),
                      np.zeros((steps, N), bool))
        eps = [np.array(v.controller.epsilon_m) for v in scn.vehicles]
        paths = [v.path for v in scn.vehicles]
        to_node, to_vehicle = self._to_node, self._to_vehicle
        k_sample, ticks = 0, int(round(duration_s / self.dt))
        for tick in range(1, ticks + 1):
            self.t = t = tick * self.dt
            self.events(t)
            self._restart_nodes(t)
            self.target.advance(t)
            for m in self.codec_target(self.target.pop_outgoing()):
                for k, vid in enumerate(self.ids):
                    self._send("target", vid, False, to_node[k], m)
            for k, (veh, vid) in enumerate(zip(self.vehicles, self.ids)):
                veh.advance(t)
                for m in self.codec_vehicle[k](veh.pop_outgoing()):
                    self._send("vehicle", vid, False, to_node[k], m)
                    if m.get_type() == "GLOBAL_POSITION_INT":        # the SITL's --out to the hub
                        self._via_hub(k, m)
            while self._queue and self._queue[0][0] <= t + 1e-9:
                _, _, deliver, m = heapq.heappop(self._queue)
                deliver(m, t)
            for k, (node, vid) in enumerate(zip(self.nodes, self.ids)):
                if node is None:
                    continue
                node.poll(t)
                for m in self.codec_node[k](node.pop_outgoing()):
                    kind = m.get_type()
                    if kind == "DEBUG_VECT":
                        self._send("mesh", vid, True, self._to_hub[k], m)
                    else:
                        self._send("vehicle", vid, True, to_vehicle[k], m)
                while self._said[k] < len(node.log):
                    self.log.append((t, vid, node.log[self._said[k]]))
                    self._said[k] += 1
            while k_sample < steps and tr.t[k_sample] <= t + 1e-9:
                self._sample(tr, k_sample, eps, paths)
                k_sample += 1
            if on_tick is not None:
                on_tick(t)
            if progress is not None and tick % max(1, ticks // 20) == 0:
                progress(t, duration_s)
        links = {f"{kind}:{vid}": {"up": vars(a.stats), "down": vars(b.stats)}
                 for (kind, vid), (a, b) in self.links.items()}
        return MemRun(scn, tr, list(self.ids), [vars(n.stats) if n else None for n in self.nodes], links, self.log)

    def _sample(self, tr: MemTrace, k: int, eps, paths) -> None:
        tg = self.target.truth
        p_t, R_t = np.asarray(tg.pos_ned_m, dtype=float), rotation(tg.yaw_rad, 2)
        for i, (veh, node) in enumerate(zip(self.vehicles, self.nodes)):
            if node is None:
                continue
            gamma = node.controller.gamma
            p_d = law.desired_position(p_t, R_t, paths[i].position(gamma))
            e = law.mpf_error(veh.state.pos_ned_m, veh.state.R, eps[i], p_d)
            tr.mpf_error_m[k, i] = math.hypot(*e)
            tr.gamma_m[k, i] = gamma
            tr.engaged[k, i] = node.state == "engaged"


def run_memfleet(scn: Scenario, duration_s: float, **kw) -> MemRun:
    return MemFleet(scn, **kw).run(duration_s)


__all__ = ["MemFleet", "MemRun", "run_memfleet"]
