"""In-memory loops of nodes, SITL vehicles and the SITL target, for tests (no sockets).

Messages cross as packed bytes, so source ids and field types are the real
ones. Each node may run on its own clock (``clock_offsets``): what a node sees
as time ``t`` is the world's time plus its offset, as nodes started at
different moments on different computers would.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import random
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.config import ControllerConfig
from mpf_outer.controller import CmpfController
from mpf_outer.estimator import EstimatorConfig, TargetEstimator
from mpf_outer.node import NodeConfig, NodeCore
from mpf_outer.paths import Circle
from sitl.params import Params
from sitl.rover import GUIDED, RoverVehicle, StartPose
from sitl.target import CircleTarget
from sitl.target_link import TargetBroadcaster

ORIGIN = (41.185, -8.705, 0.0)


class Wire:
    """Packs with one sender's ids and decodes: a message as the receiver would see it."""

    def __init__(self, sysid, compid):
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = M.MAVLink(None)

    def __call__(self, msgs):
        return [self.dec.decode(bytearray(m.pack(self.enc))) for m in msgs]


def sender(sysid: int, compid: int, key: str | None = None):
    """A MAVLink packer for one sender, signing with ``key`` as ``mpf-outer --key`` does (sha256 of
    the text; None: unsigned), its timestamp now (MAVLink 2 signing's 10 us since 2015)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = hashlib.sha256(key.encode()).digest()
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return mav


def quiet_estimator() -> TargetEstimator:
    return TargetEstimator(EstimatorConfig(pos_noise_m=0.1, heading_noise_rad=math.radians(0.1)))


class Loop:
    """One node driving one SITL vehicle around the SITL target."""

    def __init__(self, auto_engage=False, config: NodeConfig | None = None, start=StartPose(-30.0, -20.0, 0.5)):
        self.vehicle = RoverVehicle(sysid=1, home=ORIGIN, start=start, params=Params())
        self.target = TargetBroadcaster(sysid=100, origin=ORIGIN, model=CircleTarget(center_ned_m=(0.0, 60.0)))
        ctrl = CmpfController(ControllerConfig(rho_ms=0.2, observer=True), Circle(radius_m=25.0))
        cfg = config or NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, auto_engage=auto_engage)
        self.node = NodeCore(cfg, ctrl, quiet_estimator())
        self.w_vehicle, self.w_target, self.w_node = Wire(1, 1), Wire(100, 1), Wire(1, 191)
        self.t = 0.0
        self.to_vehicle = []   # what the node sent, with times
        self.drop_to_vehicle = lambda m: False
        self.inject = None     # t -> extra messages (already decoded) for the node

    def engage_by_operator(self):
        self.vehicle.set_mode(GUIDED)
        self.vehicle.armed = True

    def run(self, seconds, dt=0.02):
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            self.vehicle.advance(self.t)
            self.target.advance(self.t)
            for m in self.w_vehicle(self.vehicle.pop_outgoing()) + self.w_target(self.target.pop_outgoing()):
                self.node.handle(m, self.t)
            if self.inject is not None:
                for m in self.inject(self.t):
                    self.node.handle(m, self.t)
            self.node.poll(self.t)
            for m in self.w_node(self.node.pop_outgoing()):
                self.to_vehicle.append((self.t, m))
                if not self.drop_to_vehicle(m):
                    self.vehicle.handle(m, self.t)

    def sent(self, kind, since=0.0):
        return [(t, m) for t, m in self.to_vehicle if t > since and m.get_type() == kind]

    def setpoints_since(self, t0):
        return self.sent("SET_POSITION_TARGET_LOCAL_NED", t0)


class DelayedLoop(Loop):
    """A :class:`Loop` whose autopilot link delays every message both ways by ``delay_s + U(0, jitter_s)``
    (a radio link to a node on a ground computer); the target's fixes arrive at once."""

    def __init__(self, delay_s, jitter_s=0.0, seed=1, **kw):
        super().__init__(**kw)
        self.delay_s, self.jitter_s, self._rng = delay_s, jitter_s, random.Random(seed)
        self._queue, self._n = [], 0

    def _later(self, dest, m):
        self._n += 1
        heapq.heappush(self._queue, (self.t + self.delay_s + self._rng.uniform(0.0, self.jitter_s), self._n, dest, m))

    def run(self, seconds, dt=0.02):
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            self.vehicle.advance(self.t)
            self.target.advance(self.t)
            for m in self.w_vehicle(self.vehicle.pop_outgoing()):
                self._later(self.node, m)
            for m in self.w_target(self.target.pop_outgoing()):
                self.node.handle(m, self.t)
            while self._queue and self._queue[0][0] <= self.t:
                _, _, dest, m = heapq.heappop(self._queue)
                dest.handle(m, self.t)
            self.node.poll(self.t)
            for m in self.w_node(self.node.pop_outgoing()):
                self.to_vehicle.append((self.t, m))
                self._later(self.vehicle, m)

    def true_mpf_error_m(self) -> float:
        """||e|| of the vehicle's true pose against the true target, at the node's path variable."""
        from mpf_outer import law
        from mpf_outer.geometry import rotation
        st, tg, ctrl = self.vehicle.state, self.target.truth, self.node.controller
        p_d = law.desired_position(np.asarray(tg.pos_ned_m), rotation(tg.yaw_rad, 2), ctrl.path.position(ctrl.gamma))
        e = law.mpf_error(st.pos_ned_m, st.R, np.array(ctrl.config.epsilon_m), p_d)
        return float(np.hypot(*e))


class FleetLoop:
    """Several nodes and vehicles on one shared medium (the hub): neighbour values and every
    vehicle's position reach every node; ``mute(sysid, t0, t1)`` silences one node's neighbour
    messages in [t0, t1)."""

    def __init__(self, phases_deg=(0.0, 120.0, -120.0), clock_offsets=(0.0, 0.0, 0.0), node_kwargs=None,
                 start_times=(0.0, 0.0, 0.0), starts=None):
        n = len(phases_deg)
        ids = tuple(range(1, n + 1))
        self.target = TargetBroadcaster(sysid=100, origin=ORIGIN, model=CircleTarget(center_ned_m=(0.0, 60.0)))
        self.vehicles, self.nodes, self.wires = [], [], []
        for k, vid in enumerate(ids):
            start = starts[k] if starts else StartPose(-30.0 - 5 * k, -20.0, 0.5)
            self.vehicles.append(RoverVehicle(sysid=vid, home=ORIGIN, start=start, params=Params()))
            ctrl = CmpfController(ControllerConfig(rho_ms=0.2, observer=True),
                                  Circle(radius_m=25.0, phase_rad=math.radians(phases_deg[k])))
            cfg = NodeConfig(vehicle_sysid=vid, target_sysid=100, origin=ORIGIN,
                             neighbours=tuple(j for j in ids if j != vid), fleet_sysids=ids, auto_engage=True,
                             **(node_kwargs or {}))
            self.nodes.append(NodeCore(cfg, ctrl, quiet_estimator()))
            self.wires.append((Wire(vid, 1), Wire(vid, 191)))
        self.offsets = clock_offsets
        self.start_times = start_times          # a node hears and says nothing before its start
        self.w_target = Wire(100, 1)
        self.t = 0.0
        self._mute = []

    def mute(self, sysid, t0, t1):
        self._mute.append((sysid, t0, t1))

    def _muted(self, sysid):
        return any(s == sysid and t0 <= self.t < t1 for s, t0, t1 in self._mute)

    def run(self, seconds, dt=0.05):
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            self.target.advance(self.t)
            heard = self.w_target(self.target.pop_outgoing())
            own = []
            for v, (wv, _) in zip(self.vehicles, self.wires):
                v.advance(self.t)
                own.append(wv(v.pop_outgoing()))
            shared = [m for msgs in own for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
            for k, node in enumerate(self.nodes):
                if self.t < self.start_times[k]:
                    continue
                tk = self.t + self.offsets[k]
                for m in own[k] + heard + [m for m in shared if m.get_srcSystem() != node.config.vehicle_sysid]:
                    node.handle(m, tk)
            outs = []
            for k, node in enumerate(self.nodes):
                if self.t >= self.start_times[k]:
                    node.poll(self.t + self.offsets[k])
                outs.append(self.wires[k][1](node.pop_outgoing()))
            for k, msgs in enumerate(outs):
                for m in msgs:
                    if m.get_type() == "DEBUG_VECT":
                        if self._muted(self.nodes[k].config.vehicle_sysid):
                            continue
                        for j, other in enumerate(self.nodes):
                            if j != k and self.t >= self.start_times[j]:
                                other.handle(m, self.t + self.offsets[j])
                    else:
                        self.vehicles[k].handle(m, self.t)

    def gamma_spread(self):
        g = [n.controller.gamma for n in self.nodes]
        return max(g) - min(g)
