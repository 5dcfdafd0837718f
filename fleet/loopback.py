"""The pieces of a loopback fleet on 127.0.0.1: the SITL of a fleet file, and a
MAVLink hub the nodes share (the part mavlink-router plays in the field).

:func:`sitl_endpoints` builds, from the fleet file's one schema, a SITL vehicle
per ``[[vehicles]]`` entry (its start pose, frame, vehicle model, navigation errors and the
scenario's current, waves and turbulence, with the fleet origin as home) and the target (its model,
fix period, noise, loss and ``reports``), each on its own UDP port. It is the one way to run
a SITL from a file (``mpf-fleet sitl FLEET.toml``): ``sitl/`` parses no file of
its own, and the fleet file's tables are read by ``fleet.scenario`` with the
parsers ``sitl/`` has for its parts (targets, currents, the vehicle model).

:class:`Hub` is a UDP hub: every datagram a peer sends goes to every other peer
it has heard from, whole and unparsed, as mavlink-router's UDP server
endpoints forward broadcast traffic. Nodes reach each other through it, and
with the SITL's ``--out`` pointed at it they hear every vehicle's position.
"""

from __future__ import annotations

import math
import select
import socket

import numpy as np

from mpf_outer.errors import ConfigError
from sitl.environment import SumCurrent
from sitl.network import Faults
from sitl.params import Params
from sitl.rover import RoverVehicle, StartPose
from sitl.server import Endpoint
from sitl.target_link import TargetBroadcaster

from .nodes import geodetic_origin
from .pump import Pumped
from .scenario import Scenario


FRAME_CLASS = {"boat": 2, "rover": 1}      # a vehicle's ``frame`` as the SITL's FRAME_CLASS parameter


def sitl_endpoints(scn: Scenario, base_port: int = 0, bind: str = "127.0.0.1", outs: tuple = (),
                   key: bytes | None = None) -> list[Endpoint]:
    """SITL vehicles (ports ``base_port + k``, also streaming to ``outs``) and the target (``base_port + N``,
    answering only those who send to it); 0 = any free port."""
    if scn.target is None:
        raise ConfigError("target.type: 'external' has no model to run in the SITL")
    if scn.dim != 2:
        raise ConfigError("dim = 3: the SITL vehicle is a planar Rover/Boat")
    home = geodetic_origin(scn)
    eps = []
    # the navigation errors' seeds are the simulation's (fleet.sim._Fleet.start): child 3 of the seed, one per vehicle
    nav_seeds = np.random.SeedSequence(scn.seed, spawn_key=(3,)).spawn(len(scn.vehicles))
    # the waves and turbulence (sitl.sea) as the simulation applies them: on the current and the yaw rate
    current = scn.current if scn.sea is None else SumCurrent((scn.current, scn.sea))
    for k, v in enumerate(scn.vehicles):           # (ids 1..255: the fleet file's load checked them)
        veh = RoverVehicle(sysid=v.id, home=home, start=StartPose(v.start_pos_ned_m[0], v.start_pos_ned_m[1],
                                                                  v.start_yaw_rad),
                           vehicle=v.model, current=current, yaw_disturbance=scn.sea,
                           params=Params({"FRAME_CLASS": FRAME_CLASS[v.frame]}),
                           rng=np.random.default_rng(scn.seed * 1000 + v.id),
                           navigation=v.navigation, nav_rng=np.random.default_rng(nav_seeds[k]))
        eps.append(Endpoint(veh, v.id, 0 if base_port == 0 else base_port + k, bind, outs, key))
    f = scn.fixes
    tgt = TargetBroadcaster(scn.target_link.sysid, home, scn.target, period_s=f.period_s, pos_noise_m=f.pos_noise_m,
                            heading_noise_rad=math.radians(f.heading_noise_deg), dropout=f.loss,
                            rng=np.random.default_rng(scn.seed * 1000), reports=f.report_spec)
    # the target streams only to those who ask it (each node's target link), not to --out: in the
    # loopback fleet the target link is the target's one path, so silencing it silences the target
    eps.append(Endpoint(tgt, tgt.sysid, 0 if base_port == 0 else base_port + len(scn.vehicles), bind, (), key))
    return eps


def scenario_links(scn: Scenario) -> dict:
    """The scenario's own link model on the loopback fleet's links, as ``fleet.sim`` applies it to
    its messages: ``{kind: (up Faults or None, down Faults or None)}`` for
    :func:`sitl.network.link_directions` (the lockstep SITL and ``fleet.memfleet``).

    * ``[communication]`` loss, delay_s, jitter_s on the mesh toward each node: the hub forwards a
      node's path variable to each neighbour, and each receiving node's link draws its own, as each
      directed edge of the simulation does (the vehicles' positions forwarded for the separation
      guard go the same way);
    * ``[target_fixes]`` delay_s, jitter_s on the target link toward each node. Its ``loss`` is the
      target's own (:class:`~sitl.target_link.TargetBroadcaster`'s dropout, one fix lost to all),
      not the link's, which would also lose the target's clock and heartbeats.

    Every built-in has section 4.1's 0.1 s on both (from paper-exp1); a fleet file without delays
    or loss gets nothing here, and its run is exactly as before. A wall-clock loopback run
    (``--wall-clock``) does not simulate these; the launcher says so."""
    out = {}
    c = scn.communication.link
    if c.loss or c.delay_s or c.jitter_s:
        out["mesh"] = (None, Faults(loss=c.loss, delay_s=c.delay_s, jitter_s=c.jitter_s, seed=scn.seed * 1000 + 7))
    f = scn.fixes
    if f.delay_s or f.jitter_s:
        out["target"] = (None, Faults(delay_s=f.delay_s, jitter_s=f.jitter_s, seed=scn.seed * 1000 + 8))
    return out


class Hub(Pumped):
    """A UDP hub on ``bind:port`` (0 = a free port): each datagram to every other known peer."""

    def __init__(self, port: int = 0, bind: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((bind, port))
        self.port = self.sock.getsockname()[1]
        self.peers: list = []
        self.datagrams = 0
        self.send_errors = 0
        self._init_pump()

    def poll(self, timeout_s: float = 0.05) -> None:
        """Forward whatever has arrived, waiting at most ``timeout_s`` for the first datagram."""
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        while ready:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):
                break
            self.datagrams += 1
            if addr not in self.peers:
                self.peers.append(addr)
            for peer in self.peers:
                if peer != addr:
                    try:
                        self.sock.sendto(data, peer)
                    except OSError:      # a peer gone away (ICMP unreachable), a full buffer
                        self.send_errors += 1
            ready, _, _ = select.select([self.sock], [], [], 0.0)

    _kind = "hub"

    def _sockets(self) -> list:
        return [self.sock]


__all__ = ["sitl_endpoints", "Hub"]
