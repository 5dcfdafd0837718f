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
as ``vehicles`` replace). Paths in a file (``extends``, a recorded track's ``[target]
file``) are relative to that file; the track's is made absolute as it is read. Every value is validated when the file is read: each
vehicle's path, controller and NodeConfig (its system id, neighbours, profile and
the ``[node]`` table), the estimator and the target link are built then, so a bad
value fails here, not inside a node started later, and an error names the field:
``vehicles[1].path.radius_m: must be > 0, got 0``, ``node.auto_engage: expected
true or false, got 'yes'``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path as FsPath

from .config import ControllerConfig, Limits, check_keys, controller_from_mapping, from_mapping
from .controller import CmpfController
from .errors import ConfigError
from .estimator import EstimatorConfig, TargetEstimator
from .node import NODE_KEYS, NodeConfig, NodeCore
from .paths import Path, path_from_config
from .profiles import PROFILES

BUILTIN = ("paper-exp1", "paper-exp2", "paper-exp3", "paper-dob3",
           "survey-zigzag", "survey-zigzag-reported", "stop-and-go", "track-example", "ring5-strong-current",
           "paper-exp2-sea", "paper-dob3-sea", "paper-exp2-sea-rtk", "paper-dob3-sea-rtk")

TOP_KEYS = {                     # every top-level key of a fleet file (the simulation's are fleet.scenario's)
    "name", "description", "extends", "duration_s", "seed", "control_rate_hz", "physics_rate_hz",
    "transient_s", "dim", "origin", "target", "target_fixes", "estimator", "controller",
    "vehicle_model", "communication", "environment", "vehicles", "node", "speedup", "navigation",
}
TARGET_LINK_KEYS = {"sysid", "connection", "source", "n2k_interface", "n2k_channel"}
VEHICLE_KEYS = {"id", "path", "gamma0_m", "controller", "connection", "profile"}
SIM_VEHICLE_KEYS = {"start", "vehicle_model", "name", "frame", "navigation"}  # read by fleet.scenario
ORIGIN_KEYS = ("lat_deg", "lon_deg", "alt_m")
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
        files_dir = FsPath(str(resources.files("mpf_outer").joinpath("scenarios")))
    else:
        p = FsPath(name_or_path)
        if not p.is_file():
            raise ConfigError(f"scenario {name_or_path!r}: no such file, and not a built-in ({', '.join(BUILTIN)})")
        text = p.read_text()
        base_dir = files_dir = p.parent
    d = _read_toml(text, name_or_path)
    _absolute_target_file(d, files_dir)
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


def _absolute_target_file(d: dict, files_dir: FsPath) -> None:
    """A ``[target] file`` (a recorded track) is relative to the fleet file that names it (a built-in's
    to ``mpf_outer/scenarios/``): made absolute here, before ``extends`` merges, so that the fleet file
    a run writes elsewhere (its run directory's) still finds it."""
    tgt = d.get("target")
    if isinstance(tgt, dict) and isinstance(tgt.get("file"), str) and tgt["file"]:
        f = FsPath(tgt["file"]).expanduser()
        tgt["file"] = str(f if f.is_absolute() else (files_dir / f).resolve())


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
    origin_lla: tuple | None = None  # (lat_deg, lon_deg, alt_m); None: no [origin] (in-process simulation only)
    node_configs: tuple = ()         # each vehicle's NodeConfig, in the file's order; () without an origin


def same_dim(spec: dict, dim: int, where: str) -> None:
    """A component's table may repeat the fleet file's ``dim``, never contradict it."""
    if "dim" in spec and spec["dim"] != dim:
        raise ConfigError(f"{where}.dim: {spec['dim']!r} in a dim = {dim} fleet file (set dim once, at the top)")


def _top(d: dict) -> tuple[str, float, int]:
    """The fleet's name, control rate and dimension."""
    unknown = set(d) - TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown top-level key(s): {', '.join(sorted(unknown))}")
    name = d.get("name", "scenario")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"name: expected a non-empty string, got {name!r}")
    control_rate = number(d, "control_rate_hz", 10.0, "", positive=True)
    if control_rate < 2.0:
        raise ConfigError(f"control_rate_hz: must be >= 2 Hz (setpoint streams time out), got {control_rate}")
    dim = number(d, "dim", 2, "", integer=True)
    if dim not in (2, 3):
        raise ConfigError(f"dim: must be 2 or 3, got {dim}")
    return name, control_rate, dim


def _origin(d: dict) -> tuple | None:
    """The fleet's geodetic origin ``(lat_deg, lon_deg, alt_m)``; None for a file without ``[origin]``
    (enough for the in-process simulation; a run over MAVLink needs one)."""
    if "origin" not in d:
        return None
    o = table(d, "origin")
    bad = set(o) - set(ORIGIN_KEYS)
    if bad:
        raise ConfigError(f"origin.{sorted(bad)[0]}: unknown key; known: {', '.join(ORIGIN_KEYS)}")
    for key in ("lat_deg", "lon_deg"):
        if key not in o:
            raise ConfigError(f"origin.{key}: required (the fleet's geodetic origin: lat_deg, lon_deg; alt_m optional)")
    lat, lon, alt = (number(o, key, 0.0, "origin.") for key in ORIGIN_KEYS)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ConfigError(f"origin: latitude/longitude out of range ({lat}, {lon})")
    return lat, lon, alt


def _vehicle(v, k: int, dim: int, base_ctrl: dict, ids: list) -> NodeVehicle:
    where = f"vehicles[{k}]"
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a table")
    bad = set(v) - VEHICLE_KEYS - SIM_VEHICLE_KEYS
    if bad:
        raise ConfigError(f"{where}.{sorted(bad)[0]}: unknown key")
    vid = number(v, "id", k + 1, f"{where}.", integer=True)
    if not 1 <= vid <= 255:
        raise ConfigError(f"{where}.id: {vid} is not a MAVLink system id (1..255)")
    if vid in ids:
        raise ConfigError(f"{where}.id: duplicate vehicle id {vid}")
    if "path" not in v:
        raise ConfigError(f"{where}.path: required (e.g. {{type = \"circle\", radius_m = 25}})")
    path_spec = dict(table(v, "path", f"{where}."))
    path = path_from_config(path_spec, where=f"{where}.path")
    if path.dim != dim:
        raise ConfigError(f"{where}.path: a {path.dim}D path in a dim = {dim} scenario")
    ctrl_over = table(v, "controller", f"{where}.")
    same_dim(ctrl_over, dim, f"{where}.controller")
    ctrl_spec = deep_merge(base_ctrl, ctrl_over)
    ctrl_spec.setdefault("dim", dim)
    # without its own overrides a vehicle's controller is the [controller] table's, and named so
    ctrl = controller_from_mapping(ctrl_spec, where=f"{where}.controller" if ctrl_over else "controller")
    gamma0 = number(v, "gamma0_m", 0.0, f"{where}.")
    connection = v.get("connection", "sitl")
    if not isinstance(connection, str) or not connection:
        raise ConfigError(f"{where}.connection: \"sitl\" or a pymavlink connection string, got {connection!r}")
    profile = v.get("profile", "auto")
    if profile != "auto" and profile not in PROFILES:
        raise ConfigError(f"{where}.profile: one of auto, {', '.join(PROFILES)}; got {profile!r}")
    return NodeVehicle(vid, path, path_spec, gamma0, ctrl, connection, profile)


def _vehicles(d: dict, dim: int, target_link: TargetLink) -> tuple:
    """Every ``[[vehicles]]`` entry's node part, each with its own MAVLink system id."""
    raw = d.get("vehicles")
    if not isinstance(raw, list) or not raw:
        raise ConfigError("vehicles: at least one [[vehicles]] entry is required")
    base_ctrl = table(d, "controller")
    same_dim(base_ctrl, dim, "controller")
    check_keys(ControllerConfig, base_ctrl, where="controller")      # named here, not in each vehicle
    if "limits" in base_ctrl:
        check_keys(Limits, base_ctrl["limits"], where="controller.limits")
    vehicles, ids = [], []
    for k, v in enumerate(raw):
        vehicles.append(_vehicle(v, k, dim, base_ctrl, ids))
        ids.append(vehicles[-1].id)
    if target_link.sysid in ids:
        raise ConfigError(f"target.sysid: {target_link.sysid} is vehicles[{ids.index(target_link.sysid)}].id too; "
                          f"the target and every vehicle need their own MAVLink system id")
    return tuple(vehicles)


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


def _communication(d: dict, ids: list) -> tuple:
    """The nodes' graph (pairs of vehicle indices and its name), their message period and shared link."""
    comm = table(d, "communication")
    graph = comm.get("graph", "all_to_all")
    mesh = comm.get("connection")
    if mesh is not None and (not isinstance(mesh, str) or not mesh):
        raise ConfigError(f"communication.connection: a pymavlink connection string, got {mesh!r}")
    return (graph_edges(graph, ids, "communication.graph"), graph if isinstance(graph, str) else "edges",
            number(comm, "period_s", 1.0, "communication.", positive=True), mesh)


NODE_BOOLS = {f.name for f in dataclasses.fields(NodeConfig) if isinstance(f.default, bool)}


def _node_table(d: dict) -> dict:
    """The ``[node]`` table: NodeConfig fields the rest of the fleet file does not set. Its values are
    checked by every vehicle's NodeConfig (:func:`_node_configs`), and true/false ones here (NodeConfig
    would take any value as one)."""
    node = table(d, "node")
    for key, value in node.items():
        if key in NODE_FLEET_KEYS:
            raise ConfigError(f"node.{key}: set elsewhere in the fleet file (vehicles, target, origin, communication)")
        if key not in NODE_KEYS:
            raise ConfigError(f"node.{key}: unknown key; known: {', '.join(sorted(set(NODE_KEYS) - NODE_FLEET_KEYS))}")
        if key in NODE_BOOLS and not isinstance(value, bool):
            raise ConfigError(f"node.{key}: expected true or false, got {value!r}")
    return dict(node)


def _node_configs(fleet: FleetNodes) -> tuple:
    """Every vehicle's NodeConfig (its system id, neighbours, profile, the ``[node]`` table), built when the
    file is read: a bad value fails here, not in a node started later. Without an origin they are built
    against a stand-in one, to check them, and not kept (:func:`node_config` then asks for the origin)."""
    ids = tuple(v.id for v in fleet.vehicles)
    out = []
    for v in fleet.vehicles:
        kwargs = dict(vehicle_sysid=v.id, target_sysid=fleet.target_link.sysid,
                      origin=fleet.origin_lla or (0.0, 0.0, 0.0), neighbours=neighbour_ids(fleet, v.id),
                      fleet_sysids=ids, profile=v.profile, control_rate_hz=fleet.control_rate_hz,
                      neighbour_period_s=fleet.neighbour_period_s)
        kwargs.update(fleet.node)
        try:
            out.append(NodeConfig(**kwargs))
        except TypeError as exc:          # a wrongly typed value in [node]
            raise ConfigError(f"node: {exc}") from None
    return tuple(out) if fleet.origin_lla is not None else ()


def fleet_nodes_from_dict(d: dict) -> FleetNodes:
    """Validate the node's part of a merged fleet-file dictionary, every vehicle's NodeConfig built."""
    name, control_rate, dim = _top(d)
    target_link = target_link_from_config(table(d, "target"))
    vehicles = _vehicles(d, dim, target_link)
    edges, graph, period, mesh = _communication(d, [v.id for v in vehicles])
    fleet = FleetNodes(
        name=name, control_rate_hz=control_rate, dim=dim, origin=dict(table(d, "origin")), target_link=target_link,
        estimator=_estimator(d), edges=edges, graph=graph, neighbour_period_s=period, mesh_connection=mesh,
        node=_node_table(d), vehicles=vehicles, origin_lla=_origin(d))
    return dataclasses.replace(fleet, node_configs=_node_configs(fleet))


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
    if fleet.origin_lla is None:
        raise ConfigError("origin: lat_deg and lon_deg are required to run over MAVLink (alt_m optional)")
    return fleet.origin_lla


def node_config(fleet: FleetNodes, vehicle_id: int, **overrides) -> NodeConfig:
    """Vehicle ``vehicle_id``'s NodeConfig as the file built it, with ``overrides`` (None: not given)."""
    vehicle_spec(fleet, vehicle_id)
    geodetic_origin(fleet)
    cfg = fleet.node_configs[[v.id for v in fleet.vehicles].index(vehicle_id)]
    over = {k: v for k, v in overrides.items() if v is not None}
    try:
        return dataclasses.replace(cfg, **over) if over else cfg
    except TypeError as exc:          # not a NodeConfig field
        raise ConfigError(f"node: {exc}") from None


def node_for(fleet: FleetNodes, vehicle_id: int, **overrides) -> NodeCore:
    """The node of vehicle ``vehicle_id``: its controller, a target estimator and the node logic."""
    spec = vehicle_spec(fleet, vehicle_id)
    if spec.controller.dim != 2:
        raise ConfigError("dim = 3: the node carries the planar law only (no autopilot profile takes the 3D law)")
    ctrl = CmpfController(spec.controller, spec.path, gamma0=spec.gamma0_m, vehicle_id=vehicle_id,
                          formation_paths=[v.path for v in fleet.vehicles])
    return NodeCore(node_config(fleet, vehicle_id, **overrides), ctrl, TargetEstimator(fleet.estimator))


def node_links(fleet: FleetNodes, vehicle_id: int) -> NodeLinks:
    return NodeLinks(vehicle_spec(fleet, vehicle_id).connection, fleet.target_link.connection, fleet.mesh_connection)


__all__ = ["BUILTIN", "FleetNodes", "NodeVehicle", "TargetLink", "NodeLinks", "read_fleet_file", "deep_merge",
           "fleet_nodes_from_dict", "load_fleet_nodes", "node_for", "node_config", "node_links", "neighbour_ids",
           "geodetic_origin", "vehicle_spec", "number", "table", "graph_edges", "same_dim"]
