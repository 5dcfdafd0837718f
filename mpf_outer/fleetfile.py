"""The fleet file as a node reads it: its vehicle, path, gains, neighbours, links and failsafes.

One TOML fleet file drives the in-process simulation, the loopback fleet and a
field deployment. This module reads the part every node needs, and builds a
vehicle's node from it; ``fleet.scenario`` reads the rest (the target's model,
the currents, the noise of the simulated sensors, the vehicles' start poses
and models) on top of it, so that the node on a companion computer imports
nothing of the simulator.

The node's part of a fleet file (every table optional except ``[[vehicles]]``)::

    name = "my-mission"          extends = "paper-dob3" | "../base.toml"   (optional)
    control_rate_hz = 10.0       dim = 2
    [origin]        lat_deg, lon_deg, alt_m            the fleet's geodetic origin (MAVLink runs)
    [target]        sysid = 100, connection = "udpin:0.0.0.0:14600" (else the vehicle's link),
                    source = "mavlink" | "nmea2000", n2k_interface, n2k_channel
    [target_fixes]  pos_noise_m, heading_noise_deg     (the estimator's defaults, below)
    [estimator]     mpf_outer.estimator.EstimatorConfig fields
    [controller]    mpf_outer.config.ControllerConfig fields, [controller.limits]
    [communication] graph = "all_to_all" | "ring" | "line" | [[1, 2], [2, 3]] (ids), period_s,
                    connection (the nodes' shared link to each other, e.g. a mavlink-router endpoint)
    [node]          mpf_outer.node.NodeConfig fields, for every node
    [[vehicles]]    id (= its MAVLink system id), path = {type = ...}, gamma0_m,
                    controller = {...overrides}, connection = "sitl" | a pymavlink string,
                    profile = "auto" | "ardupilot_rover" | "ardusub" | "px4_rover"

``extends`` starts from a built-in scenario or another file and deep-merges this
one over it (tables key by key, a table whose ``type`` changes whole, arrays such
as ``vehicles`` replace). Every value is validated when the file is read (a bad
``[node]`` value fails here, not inside a node started later), and an error names
the field: ``vehicles[1].path.radius_m: must be > 0, got 0``.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path as FsPath

from .config import ControllerConfig, controller_from_mapping, from_mapping
from .controller import CmpfController
from .errors import ConfigError
from .estimator import EstimatorConfig, TargetEstimator
from .node import NODE_KEYS, NodeConfig, NodeCore
from .paths import Path, path_from_config
from .profiles import PROFILES

BUILTIN = ("paper-exp1", "paper-exp2", "paper-exp3", "paper-dob3")

TOP_KEYS = {                     # every top-level key of a fleet file (the simulation's are fleet.scenario's)
    "name", "description", "extends", "duration_s", "seed", "control_rate_hz", "physics_rate_hz",
    "transient_s", "dim", "origin", "target", "target_fixes", "estimator", "controller",
    "vehicle_model", "communication", "environment", "vehicles", "node", "speedup",
}
TARGET_LINK_KEYS = {"sysid", "connection", "source", "n2k_interface", "n2k_channel"}
VEHICLE_KEYS = {"id", "path", "gamma0_m", "controller", "connection", "profile"}
SIM_VEHICLE_KEYS = {"start", "vehicle_model", "name"}          # read by fleet.scenario
NODE_FLEET_KEYS = {"vehicle_sysid", "target_sysid", "origin", "neighbours", "fleet_sysids", "profile",
                   "control_rate_hz", "neighbour_period_s"}    # set from the rest of the fleet file


# -- reading -------------------------------------------------------------------

def deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, table by table; a table whose ``type`` changes is replaced whole
    (a straight target does not inherit a circle's radius)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and v.get("type", out[k].get("type")) \
                == out[k].get("type"):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_toml(text: str, where: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def read_fleet_file(name_or_path: str, _seen: tuple = ()) -> dict:
    """The merged dictionary of a built-in scenario (by name) or a fleet file (by path), ``extends`` resolved."""
    name_or_path = str(name_or_path)
    if name_or_path in _seen:
        raise ConfigError(f"extends: cycle {' -> '.join((*_seen, name_or_path))}")
    if name_or_path in BUILTIN:
        text = resources.files("mpf_outer").joinpath("scenarios", f"{name_or_path}.toml").read_text()
        base_dir = None
    else:
        p = FsPath(name_or_path)
        if not p.is_file():
            raise ConfigError(f"scenario {name_or_path!r}: no such file, and not a built-in ({', '.join(BUILTIN)})")
        text = p.read_text()
        base_dir = p.parent
    d = _read_toml(text, name_or_path)
    parent = d.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(f"{name_or_path}: extends must be a scenario name or path")
        if base_dir is not None and parent not in BUILTIN and not FsPath(parent).is_absolute():
            parent = str(base_dir / parent)
        d = deep_merge(read_fleet_file(parent, (*_seen, name_or_path)), d)
    if not _seen:
        d.setdefault("name", FsPath(name_or_path).stem)
    return d


def number(d: dict, key: str, default, where: str, *, positive=False, integer=False):
    """``d[key]`` (or ``default``) as a finite float (or int), with an error naming ``where + key``."""
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}{key}: expected a finite number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"{where}{key}: expected an integer, got {v!r}")
    if positive and v <= 0:
        raise ConfigError(f"{where}{key}: must be > 0, got {v}")
    return int(v) if integer else float(v)


def table(d: dict, key: str, where: str = "") -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{where}{key}: expected a table")
    return v


def graph_edges(graph, ids: list, where: str) -> tuple:
    """The communication graph as undirected pairs of vehicle indices (0-based)."""
    n = len(ids)
    if isinstance(graph, str):
        if graph == "all_to_all":
            return tuple((i, j) for i in range(n) for j in range(i + 1, n))
        if graph == "ring":
            if n < 3:
                return graph_edges("line", ids, where)
            return tuple((i, (i + 1) % n) for i in range(n))
        if graph == "line":
            return tuple((i, i + 1) for i in range(n - 1))
        raise ConfigError(f"{where}: unknown graph {graph!r}; use all_to_all, ring, line or a list of id pairs")
    index = {vid: k for k, vid in enumerate(ids)}
    out = []
    try:
        pairs = [tuple(e) for e in graph]
    except TypeError:
        raise ConfigError(f"{where}: expected a name or a list of [id, id] pairs") from None
    for e in pairs:
        if len(e) != 2 or e[0] not in index or e[1] not in index or e[0] == e[1]:
            raise ConfigError(f"{where}: bad edge {list(e)}; vehicle ids are {ids}")
        out.append((index[e[0]], index[e[1]]))
    return tuple(out)


# -- the node's part -------------------------------------------------------------

@dataclass(frozen=True)
class TargetLink:
    """How the nodes hear the target: its MAVLink system id and link, or its NMEA 2000 bus."""

    sysid: int = 100
    connection: str | None = None
    source: str = "mavlink"
    n2k_interface: str = "virtual"
    n2k_channel: str = "mpf-target"


def target_link_from_config(target: dict) -> TargetLink:
    spec = {k: v for k, v in target.items() if k in TARGET_LINK_KEYS}
    sysid = number(spec, "sysid", 100, "target.", integer=True)
    if not 1 <= sysid <= 255:
        raise ConfigError(f"target.sysid: a MAVLink system id 1..255, got {sysid}")
    source = spec.get("source", "mavlink")
    if source not in ("mavlink", "nmea2000"):
        raise ConfigError(f"target.source: 'mavlink' or 'nmea2000', got {source!r}")
    for key in ("connection", "n2k_interface", "n2k_channel"):
        if key in spec and (not isinstance(spec[key], str) or not spec[key]):
            raise ConfigError(f"target.{key}: expected a non-empty string, got {spec[key]!r}")
    return TargetLink(sysid=sysid, source=source, **{k: spec[k] for k in ("connection", "n2k_interface",
                                                                               "n2k_channel") if k in spec})


@dataclass(frozen=True)
class NodeVehicle:
    """One ``[[vehicles]]`` entry as its node needs it."""

    id: int
    path: Path
    path_spec: dict
    gamma0_m: float
    controller: ControllerConfig
    connection: str = "sitl"
    profile: str = "auto"


@dataclass(frozen=True)
class FleetNodes:
    """What every node of a fleet reads from the fleet file."""

    name: str
    control_rate_hz: float
    dim: int
    origin: dict
    target_link: TargetLink
    estimator: EstimatorConfig
    edges: tuple                     # pairs of vehicle indices (0-based), undirected
    graph: str                       # its name, or "edges"
    neighbour_period_s: float
    mesh_connection: str | None
    node: dict                       # NodeConfig fields common to every node
    vehicles: tuple                  # NodeVehicle, in the file's order


def _vehicle(v, k: int, dim: int, base_ctrl: dict, ids: list) -> NodeVehicle:
    where = f"vehicles[{k}]"
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a table")
    bad = set(v) - VEHICLE_KEYS - SIM_VEHICLE_KEYS
    if bad:
        raise ConfigError(f"{where}.{sorted(bad)[0]}: unknown key")
    vid = number(v, "id", k + 1, f"{where}.", integer=True)
    if vid in ids:
        raise ConfigError(f"{where}.id: duplicate vehicle id {vid}")
    if "path" not in v:
        raise ConfigError(f"{where}.path: required (e.g. {{type = \"circle\", radius_m = 25}})")
    path_spec = dict(v["path"])
    path = path_from_config(path_spec, where=f"{where}.path")
    if path.dim != dim:
        raise ConfigError(f"{where}.path: a {path.dim}D path in a dim = {dim} scenario")
    ctrl_spec = deep_merge(base_ctrl, v.get("controller", {}))
    ctrl_spec.setdefault("dim", dim)
    ctrl = controller_from_mapping(ctrl_spec, where=f"{where}.controller")
    gamma0 = number(v, "gamma0_m", 0.0, f"{where}.")
    connection = v.get("connection", "sitl")
    if not isinstance(connection, str) or not connection:
        raise ConfigError(f"{where}.connection: \"sitl\" or a pymavlink connection string, got {connection!r}")
    profile = v.get("profile", "auto")
    if profile != "auto" and profile not in PROFILES:
        raise ConfigError(f"{where}.profile: one of auto, {', '.join(PROFILES)}; got {profile!r}")
    return NodeVehicle(vid, path, path_spec, gamma0, ctrl, connection, profile)


def _estimator(d: dict) -> EstimatorConfig:
    """The target estimator; its measurement noise defaults to the target fixes' stated noise."""
    fixes = table(d, "target_fixes")
    pos = number(fixes, "pos_noise_m", 0.0, "target_fixes.")
    hdg = number(fixes, "heading_noise_deg", 0.0, "target_fixes.")
    if pos < 0.0 or hdg < 0.0:
        raise ConfigError(f"target_fixes.{'pos_noise_m' if pos < 0.0 else 'heading_noise_deg'}: must be a number >= 0")
    spec = dict(table(d, "estimator"))
    spec.setdefault("pos_noise_m", max(pos, 0.05))
    spec.setdefault("heading_noise_rad", math.radians(max(hdg, 0.05)))
    return from_mapping(EstimatorConfig, spec, where="estimator")


def _node_table(d: dict, ids: list, control_rate: float) -> dict:
    node = table(d, "node")
    for key in node:
        if key in NODE_FLEET_KEYS:
            raise ConfigError(f"node.{key}: set elsewhere in the fleet file (vehicles, target, origin, communication)")
        if key not in NODE_KEYS:
            raise ConfigError(f"node.{key}: unknown key; known: {', '.join(sorted(set(NODE_KEYS) - NODE_FLEET_KEYS))}")
    try:                                 # every value checked now, not in a node started later
        NodeConfig(vehicle_sysid=ids[0] if 1 <= ids[0] <= 255 else 1, target_sysid=255 if ids[0] != 255 else 254,
                   origin=(0.0, 0.0, 0.0), control_rate_hz=control_rate, **node)
    except TypeError as exc:
        raise ConfigError(f"node: {exc}") from None
    return dict(node)


def fleet_nodes_from_dict(d: dict) -> FleetNodes:
    """Validate the node's part of a merged fleet-file dictionary."""
    unknown = set(d) - TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown top-level key(s): {', '.join(sorted(unknown))}")
    control_rate = number(d, "control_rate_hz", 10.0, "", positive=True)
    if control_rate < 2.0:
        raise ConfigError(f"control_rate_hz: must be >= 2 Hz (setpoint streams time out), got {control_rate}")
    dim = number(d, "dim", 2, "", integer=True)
    if dim not in (2, 3):
        raise ConfigError(f"dim: must be 2 or 3, got {dim}")
    target_link = target_link_from_config(table(d, "target"))
    raw = d.get("vehicles")
    if not isinstance(raw, list) or not raw:
        raise ConfigError("vehicles: at least one [[vehicles]] entry is required")
    base_ctrl = table(d, "controller")
    vehicles, ids = [], []
    for k, v in enumerate(raw):
        vehicles.append(_vehicle(v, k, dim, base_ctrl, ids))
        ids.append(vehicles[-1].id)
    comm = dict(table(d, "communication"))
    graph = comm.get("graph", "all_to_all")
    mesh = comm.get("connection")
    if mesh is not None and (not isinstance(mesh, str) or not mesh):
        raise ConfigError(f"communication.connection: a pymavlink connection string, got {mesh!r}")
    return FleetNodes(
        name=str(d.get("name", "scenario")), control_rate_hz=control_rate, dim=dim, origin=dict(table(d, "origin")),
        target_link=target_link, estimator=_estimator(d), edges=graph_edges(graph, ids, "communication.graph"),
        graph=graph if isinstance(graph, str) else "edges",
        neighbour_period_s=number(comm, "period_s", 1.0, "communication.", positive=True), mesh_connection=mesh,
        node=_node_table(d, ids, control_rate), vehicles=tuple(vehicles))


def load_fleet_nodes(name_or_path: str) -> FleetNodes:
    return fleet_nodes_from_dict(read_fleet_file(name_or_path))


# -- a vehicle's node ----------------------------------------------------------------

@dataclass(frozen=True)
class NodeLinks:
    """The connection strings of one node (None: not configured)."""

    vehicle: str
    target: str | None
    mesh: str | None


def vehicle_spec(fleet: FleetNodes, vehicle_id: int) -> NodeVehicle:
    for v in fleet.vehicles:
        if v.id == vehicle_id:
            return v
    raise ConfigError(f"--vehicle {vehicle_id}: not in the fleet (ids {', '.join(str(v.id) for v in fleet.vehicles)})")


def neighbour_ids(fleet: FleetNodes, vehicle_id: int) -> tuple:
    ids = [v.id for v in fleet.vehicles]
    k = ids.index(vehicle_id)
    return tuple(sorted({ids[j] for i, j in fleet.edges if i == k} | {ids[i] for i, j in fleet.edges if j == k}))


def geodetic_origin(fleet: FleetNodes) -> tuple:
    o = fleet.origin
    try:
        lat, lon, alt = float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0.0))
    except (KeyError, TypeError, ValueError):
        raise ConfigError("origin: lat_deg and lon_deg are required to run over MAVLink (alt_m optional)") from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ConfigError(f"origin: latitude/longitude out of range ({lat}, {lon})")
    return lat, lon, alt


def node_config(fleet: FleetNodes, vehicle_id: int, **overrides) -> NodeConfig:
    spec = vehicle_spec(fleet, vehicle_id)
    ids = [v.id for v in fleet.vehicles]
    for vid in ids:
        if not 1 <= vid <= 255:
            raise ConfigError(f"vehicles: id {vid} is not a MAVLink system id (1..255)")
    kwargs = dict(vehicle_sysid=vehicle_id, target_sysid=fleet.target_link.sysid, origin=geodetic_origin(fleet),
                  neighbours=neighbour_ids(fleet, vehicle_id), fleet_sysids=tuple(ids), profile=spec.profile,
                  control_rate_hz=fleet.control_rate_hz, neighbour_period_s=fleet.neighbour_period_s)
    kwargs.update(fleet.node)
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return NodeConfig(**kwargs)
    except TypeError as exc:          # a wrongly typed value in [node]
        raise ConfigError(f"node: {exc}") from None


def node_for(fleet: FleetNodes, vehicle_id: int, **overrides) -> NodeCore:
    """The node of vehicle ``vehicle_id``: its controller, a target estimator and the node logic."""
    spec = vehicle_spec(fleet, vehicle_id)
    if spec.controller.dim != 2:
        raise ConfigError("dim = 3: the node carries the planar law only (no autopilot profile takes the 3D law)")
    ctrl = CmpfController(spec.controller, spec.path, gamma0=spec.gamma0_m, vehicle_id=vehicle_id)
    return NodeCore(node_config(fleet, vehicle_id, **overrides), ctrl, TargetEstimator(fleet.estimator))


def node_links(fleet: FleetNodes, vehicle_id: int) -> NodeLinks:
    return NodeLinks(vehicle_spec(fleet, vehicle_id).connection, fleet.target_link.connection, fleet.mesh_connection)


__all__ = ["BUILTIN", "FleetNodes", "NodeVehicle", "TargetLink", "NodeLinks", "read_fleet_file", "deep_merge",
           "fleet_nodes_from_dict", "load_fleet_nodes", "node_for", "node_config", "node_links", "neighbour_ids",
           "geodetic_origin", "vehicle_spec", "number", "table", "graph_edges"]
