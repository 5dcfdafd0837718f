"""One vehicle's node from the fleet file: the same schema drives the
simulation, the loopback fleet and a field deployment.

A vehicle's ``id`` is its MAVLink system id; its neighbours are the vehicles
the communication graph joins it to; the node's failsafe settings come from
the fleet file's ``[node]`` table.
"""

from __future__ import annotations

from dataclasses import dataclass

from mpf_outer.controller import CmpfController
from mpf_outer.errors import ConfigError
from mpf_outer.estimator import TargetEstimator
from mpf_outer.node import NodeConfig, NodeCore

from .scenario import Scenario, VehicleSpec


@dataclass(frozen=True)
class NodeLinks:
    """The connection strings of one node (None: not configured)."""

    vehicle: str
    target: str | None
    mesh: str | None


def vehicle_spec(scn: Scenario, vehicle_id: int) -> VehicleSpec:
    for v in scn.vehicles:
        if v.id == vehicle_id:
            return v
    raise ConfigError(f"--vehicle {vehicle_id}: not in the fleet (ids {', '.join(str(v.id) for v in scn.vehicles)})")


def neighbour_ids(scn: Scenario, vehicle_id: int) -> tuple:
    ids = [v.id for v in scn.vehicles]
    k = ids.index(vehicle_id)
    return tuple(sorted({ids[j] for i, j in scn.communication.edges if i == k}
                        | {ids[i] for i, j in scn.communication.edges if j == k}))


def geodetic_origin(scn: Scenario) -> tuple:
    o = scn.origin
    try:
        lat, lon, alt = float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0.0))
    except (KeyError, TypeError, ValueError):
        raise ConfigError("origin: lat_deg and lon_deg are required to run over MAVLink (alt_m optional)") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ConfigError(f"origin: latitude/longitude out of range ({lat}, {lon})")
    return lat, lon, alt


def node_config(scn: Scenario, vehicle_id: int, **overrides) -> NodeConfig:
    spec = vehicle_spec(scn, vehicle_id)
    ids = [v.id for v in scn.vehicles]
    for vid in ids:
        if not 1 <= vid <= 255:
            raise ConfigError(f"vehicles: id {vid} is not a MAVLink system id (1..255)")
    kwargs = dict(vehicle_sysid=vehicle_id, target_sysid=scn.target_link.sysid, origin=geodetic_origin(scn),
                  neighbours=neighbour_ids(scn, vehicle_id), fleet_sysids=tuple(ids), profile=spec.profile,
                  control_rate_hz=scn.control_rate_hz, neighbour_period_s=scn.communication.link.period_s)
    kwargs.update(scn.node)
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return NodeConfig(**kwargs)
    except TypeError as exc:          # a wrongly typed value in [node]
        raise ConfigError(f"node: {exc}") from None


def node_for(scn: Scenario, vehicle_id: int, **overrides) -> NodeCore:
    """The node of vehicle ``vehicle_id``: its controller, a target estimator and the node logic."""
    spec = vehicle_spec(scn, vehicle_id)
    if spec.controller.dim != 2:
        raise ConfigError("dim = 3: the node carries the planar law only (no autopilot profile takes the 3D law)")
    ctrl = CmpfController(spec.controller, spec.path, gamma0=spec.gamma0_m, vehicle_id=vehicle_id)
    return NodeCore(node_config(scn, vehicle_id, **overrides), ctrl, TargetEstimator(scn.estimator))


def node_links(scn: Scenario, vehicle_id: int) -> NodeLinks:
    spec = vehicle_spec(scn, vehicle_id)
    return NodeLinks(spec.connection, scn.target_link.connection, scn.mesh_connection)


__all__ = ["NodeLinks", "node_for", "node_config", "node_links", "neighbour_ids", "geodetic_origin", "vehicle_spec"]
