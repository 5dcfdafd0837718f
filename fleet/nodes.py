"""One vehicle's node from a :class:`~fleet.scenario.Scenario`: ``mpf_outer.fleetfile``'s functions on
the scenario's nodes' part (the node itself reads the fleet file with that module alone, and
imports nothing of the simulator)."""

from __future__ import annotations

from mpf_outer import fleetfile
from mpf_outer.fleetfile import NodeLinks
from mpf_outer.node import NodeConfig, NodeCore

from .scenario import Scenario, VehicleSpec


def vehicle_spec(scn: Scenario, vehicle_id: int) -> VehicleSpec:
    fleetfile.vehicle_spec(scn.nodes, vehicle_id)          # the same error for an unknown id
    return next(v for v in scn.vehicles if v.id == vehicle_id)


def neighbour_ids(scn: Scenario, vehicle_id: int) -> tuple:
    return fleetfile.neighbour_ids(scn.nodes, vehicle_id)


def geodetic_origin(scn: Scenario) -> tuple:
    return fleetfile.geodetic_origin(scn.nodes)


def node_config(scn: Scenario, vehicle_id: int, **overrides) -> NodeConfig:
    return fleetfile.node_config(scn.nodes, vehicle_id, **overrides)


def node_for(scn: Scenario, vehicle_id: int, **overrides) -> NodeCore:
    return fleetfile.node_for(scn.nodes, vehicle_id, **overrides)


def node_links(scn: Scenario, vehicle_id: int) -> NodeLinks:
    return fleetfile.node_links(scn.nodes, vehicle_id)


__all__ = ["NodeLinks", "node_for", "node_config", "node_links", "neighbour_ids", "geodetic_origin", "vehicle_spec"]
