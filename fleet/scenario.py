"""Fleet files: one TOML schema for the in-process simulation, the loopback
MAVLink fleet and a field deployment.

A scenario is a TOML file (or a built-in name, see :data:`BUILTIN`). Every
table is optional except ``[[vehicles]]``; defaults are the paper's values.
``extends = "paper-exp1"`` starts from another scenario and deep-merges this
file over it (tables merge key by key, arrays such as ``vehicles`` replace).

::

    name = "my-mission"          extends = "paper-exp1"  (optional)
    duration_s = 900.0           seed = 1             speedup = 8.0 (a SITL run's default)
    control_rate_hz = 10.0       physics_rate_hz = 20.0     transient_s = 300.0
    dim = 2
    [origin]        lat_deg, lon_deg, alt_m           shared geodetic origin of the NED frame
    [target]        type = "circle" | "straight" | "stationary", ... (sitl.target), or "external"
                    (a real target: no model, MAVLink / NMEA 2000 only); and how nodes hear it:
                    sysid = 100, connection = "udpin:0.0.0.0:14600" (optional, else the vehicle's
                    link), source = "mavlink" | "nmea2000", n2k_interface, n2k_channel
    [target_fixes]  period_s, pos_noise_m, heading_noise_deg, loss, delay_s, jitter_s
    [estimator]     mpf_outer.estimator.EstimatorConfig fields
    [controller]    mpf_outer.config.ControllerConfig fields, [controller.limits]
    [vehicle_model] sitl.model.VehicleConfig fields
    [communication] graph = "all_to_all" | "ring" | "line" | [[1, 2], [2, 3]] (ids),
                    period_s, loss, delay_s, jitter_s, connection (the nodes' shared link to each
                    other, e.g. a mavlink-router endpoint; else the vehicle's link)
    [node]          mpf_outer.node.NodeConfig fields (auto_engage, target_lost_action,
                    min_separation_m, telemetry_timeout_s, ...), for every node
    [environment]   current = {type = "constant", speed_ms = 0.25, direction_deg = 45}
                    rate_disturbance_rads = 0.0
    [[vehicles]]    id (= its MAVLink system id), start = {north_m, east_m, down_m, yaw_deg},
                    path = {type = ...}, gamma0_m, controller = {...overrides},
                    vehicle_model = {...overrides}, connection = "sitl" | a pymavlink string,
                    profile = "auto" | "ardupilot_rover" | "ardusub" | "px4_rover"

Validation names the bad field (``vehicles[2].path.radius_m: must be > 0``).
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path as FsPath
from typing import Any

from mpf_outer.config import ControllerConfig, Limits, controller_from_mapping, from_mapping
from mpf_outer.errors import ConfigError
from mpf_outer.estimator import EstimatorConfig
from mpf_outer.node import NODE_KEYS
from mpf_outer.paths import Path, path_from_config
from mpf_outer.profiles import PROFILES
from sitl.environment import current_from_config
from sitl.model import VehicleConfig
from sitl.target import target_from_config

BUILTIN = ("paper-exp1", "paper-exp2", "paper-exp3", "paper-dob3")

_TOP_KEYS = {
    "name", "description", "extends", "duration_s", "seed", "control_rate_hz", "physics_rate_hz",
    "transient_s", "dim", "origin", "target", "target_fixes", "estimator", "controller",
    "vehicle_model", "communication", "environment", "vehicles", "node", "speedup",
}
_TARGET_LINK_KEYS = {"sysid", "connection", "source", "n2k_interface", "n2k_channel"}
_NODE_FLEET_KEYS = {"vehicle_sysid", "target_sysid", "origin", "neighbours", "fleet_sysids", "profile",
                    "control_rate_hz", "neighbour_period_s"}   # set from the rest of the fleet file


@dataclass(frozen=True)
class LinkConfig:
    """A periodic message stream: period, independent loss probability, delay and uniform jitter."""

    period_s: float = 1.0
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self):
        _check_link(self, "link")


@dataclass(frozen=True)
class FixConfig(LinkConfig):
    """Target pose fixes as the vehicles receive them (section 4.1: at most 1 Hz): a link plus noise."""

    pos_noise_m: float = 0.0
    heading_noise_deg: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        for name in ("pos_noise_m", "heading_noise_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"target_fixes.{name}: must be a number >= 0, got {v!r}")


def _check_link(link, where: str) -> None:
    for f in fields(link):
        v = getattr(link, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where}.{f.name}: expected a finite number, got {v!r}")
    if link.period_s <= 0:
        raise ConfigError(f"{where}.period_s: must be > 0, got {link.period_s}")
    if not 0.0 <= link.loss < 1.0:
        raise ConfigError(f"{where}.loss: must be a probability in [0, 1), got {link.loss}")
    if link.delay_s < 0 or link.jitter_s < 0:
        raise ConfigError(f"{where}.delay_s / jitter_s: must be >= 0")


@dataclass(frozen=True)
class Communication:
    edges: tuple  # pairs of vehicle indices (0-based), undirected
    graph: str
    link: LinkConfig


@dataclass(frozen=True)
class TargetLink:
    """How the nodes hear the target: its MAVLink system id and link, or its NMEA 2000 bus."""

    sysid: int = 100
    connection: str | None = None
    source: str = "mavlink"
    n2k_interface: str = "virtual"
    n2k_channel: str = "mpf-target"


@dataclass(frozen=True)
class VehicleSpec:
    id: int
    start_pos_ned_m: tuple
    start_yaw_rad: float
    path: Path
    gamma0_m: float
    controller: ControllerConfig
    model: VehicleConfig
    path_spec: dict
    connection: str = "sitl"
    profile: str = "auto"


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    seed: int
    control_rate_hz: float
    physics_rate_hz: float
    transient_s: float
    dim: int
    origin: dict
    target: Any
    target_spec: dict
    fixes: FixConfig
    estimator: EstimatorConfig
    communication: Communication
    target_link: TargetLink
    mesh_connection: str | None
    node: dict          # NodeConfig fields common to every node
    speedup: float | None
    current: Any
    current_spec: dict
    rate_disturbance_rads: float
    vehicles: tuple
    source: dict  # the merged TOML, for the record

    def with_overrides(self, *, seed: int | None = None, duration_s: float | None = None,
                       noise_free: bool = False, patch: dict | None = None) -> "Scenario":
        """The same scenario with another seed / duration, without measurement noise and loss, or with
        ``patch`` (fleet-file tables) laid over it as ``extends`` would."""
        d = copy.deepcopy(self.source) if not patch else _deep_merge(self.source, patch)
        if seed is not None:
            d["seed"] = seed
        if duration_s is not None:
            d["duration_s"] = duration_s
            if "transient_s" in d and d["transient_s"] >= duration_s:
                d.pop("transient_s")
        if noise_free:
            d.setdefault("target_fixes", {}).update(pos_noise_m=0.0, heading_noise_deg=0.0, loss=0.0)
            d.setdefault("communication", {}).update(loss=0.0)
            d["name"] = d.get("name", self.name) + "+noise-free"
        return scenario_from_dict(d)


# -- loading -----------------------------------------------------------------

def _deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, table by table; a table whose ``type`` changes is replaced whole
    (a straight target does not inherit a circle's radius)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and v.get("type", out[k].get("type")) \
                == out[k].get("type"):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_toml(text: str, where: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def _raw(name_or_path: str, _seen: tuple = ()) -> dict:
    if name_or_path in _seen:
        raise ConfigError(f"extends: cycle {' -> '.join((*_seen, name_or_path))}")
    if name_or_path in BUILTIN:
        text = resources.files("fleet").joinpath("scenarios", f"{name_or_path}.toml").read_text()
        base_dir = None
    else:
        p = FsPath(name_or_path)
        if not p.is_file():
            raise ConfigError(
                f"scenario {name_or_path!r}: no such file, and not a built-in ({', '.join(BUILTIN)})"
            )
        text = p.read_text()
        base_dir = p.parent
    d = _read_toml(text, name_or_path)
    parent = d.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(f"{name_or_path}: extends must be a scenario name or path")
        if base_dir is not None and parent not in BUILTIN and not FsPath(parent).is_absolute():
            parent = str(base_dir / parent)
        d = _deep_merge(_raw(parent, (*_seen, name_or_path)), d)
    return d


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a fleet file by path."""
    d = _raw(str(name_or_path))
    d.setdefault("name", FsPath(str(name_or_path)).stem)
    return scenario_from_dict(d)


def _number(d: dict, key: str, default, where: str, *, positive=False, integer=False):
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}{key}: expected a finite number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"{where}{key}: expected an integer, got {v!r}")
    if positive and v <= 0:
        raise ConfigError(f"{where}{key}: must be > 0, got {v}")
    return int(v) if integer else float(v)


def _edges(graph, ids: list, where: str) -> tuple:
    n = len(ids)
    if isinstance(graph, str):
        if graph == "all_to_all":
            return tuple((i, j) for i in range(n) for j in range(i + 1, n))
        if graph == "ring":
            if n < 3:
                return _edges("line", ids, where)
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


def _target_link(spec: dict) -> TargetLink:
    sysid = _number(spec, "sysid", 100, "target.", integer=True)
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


def scenario_from_dict(d: dict) -> Scenario:
    """Validate a merged fleet-file dictionary into a :class:`Scenario`."""
    unknown = set(d) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown top-level key(s): {', '.join(sorted(unknown))}")
    duration = _number(d, "duration_s", 900.0, "", positive=True)
    control_rate = _number(d, "control_rate_hz", 10.0, "", positive=True)
    if control_rate < 2.0:
        raise ConfigError(f"control_rate_hz: must be >= 2 Hz (setpoint streams time out), got {control_rate}")
    physics_rate = _number(d, "physics_rate_hz", 2.0 * control_rate, "", positive=True)
    transient = _number(d, "transient_s", duration / 3.0, "")
    if not 0.0 <= transient < duration:
        raise ConfigError(f"transient_s: must be in [0, duration_s={duration}), got {transient}")
    dim = _number(d, "dim", 2, "", integer=True)
    if dim not in (2, 3):
        raise ConfigError(f"dim: must be 2 or 3, got {dim}")
    seed = _number(d, "seed", 1, "", integer=True)
    speedup = _number(d, "speedup", 8.0, "", positive=True) if "speedup" in d else None

    target_spec = dict(d.get("target", {"type": "circle"}))
    if not isinstance(d.get("target", {}), dict):
        raise ConfigError("target: expected a table")
    target_link = _target_link({k: target_spec.pop(k) for k in list(target_spec) if k in _TARGET_LINK_KEYS})
    target = None if target_spec.get("type") == "external" else target_from_config(target_spec, where="target")
    fixes = from_mapping(FixConfig, d.get("target_fixes", {}), where="target_fixes")
    est_spec = dict(d.get("estimator", {}))
    est_spec.setdefault("pos_noise_m", max(fixes.pos_noise_m, 0.05))
    est_spec.setdefault("heading_noise_rad", math.radians(max(fixes.heading_noise_deg, 0.05)))
    estimator = from_mapping(EstimatorConfig, est_spec, where="estimator")

    env = d.get("environment", {})
    if not isinstance(env, dict):
        raise ConfigError("environment: expected a table")
    bad = set(env) - {"current", "rate_disturbance_rads"}
    if bad:
        raise ConfigError(f"environment.{sorted(bad)[0]}: unknown key; known: current, rate_disturbance_rads")
    current_spec = dict(env.get("current", {"type": "none"}))
    current = current_from_config(current_spec, where="environment.current")
    rate_dist = _number(env, "rate_disturbance_rads", 0.0, "environment.")

    base_ctrl = d.get("controller", {})
    base_model = d.get("vehicle_model", {})
    raw_vehicles = d.get("vehicles")
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise ConfigError("vehicles: at least one [[vehicles]] entry is required")
    vehicles = []
    ids = []
    for k, v in enumerate(raw_vehicles):
        where = f"vehicles[{k}]"
        if not isinstance(v, dict):
            raise ConfigError(f"{where}: expected a table")
        bad = set(v) - {"id", "start", "path", "gamma0_m", "controller", "vehicle_model", "name", "connection",
                        "profile"}
        if bad:
            raise ConfigError(f"{where}.{sorted(bad)[0]}: unknown key")
        vid = _number(v, "id", k + 1, f"{where}.", integer=True)
        if vid in ids:
            raise ConfigError(f"{where}.id: duplicate vehicle id {vid}")
        ids.append(vid)
        start = v.get("start", {})
        if not isinstance(start, dict):
            raise ConfigError(f"{where}.start: expected a table {{north_m, east_m, yaw_deg}}")
        bad = set(start) - {"north_m", "east_m", "down_m", "yaw_deg"}
        if bad:
            raise ConfigError(f"{where}.start.{sorted(bad)[0]}: unknown key; known: north_m, east_m, down_m, yaw_deg")
        pos = [_number(start, "north_m", 0.0, f"{where}.start."), _number(start, "east_m", 0.0, f"{where}.start.")]
        if dim == 3:
            pos.append(_number(start, "down_m", 0.0, f"{where}.start."))
        yaw = math.radians(_number(start, "yaw_deg", 0.0, f"{where}.start."))
        if "path" not in v:
            raise ConfigError(f"{where}.path: required (e.g. {{type = \"circle\", radius_m = 25}})")
        path_spec = dict(v["path"])
        path = path_from_config(path_spec, where=f"{where}.path")
        ctrl_spec = _deep_merge(base_ctrl, v.get("controller", {}))
        ctrl_spec.setdefault("dim", dim)
        ctrl = controller_from_mapping(ctrl_spec, where=f"{where}.controller")
        if path.dim != dim:
            raise ConfigError(f"{where}.path: a {path.dim}D path in a dim = {dim} scenario")
        model_spec = _deep_merge(base_model, v.get("vehicle_model", {}))
        model_spec.setdefault("dim", dim)
        model = from_mapping(VehicleConfig, model_spec, where=f"{where}.vehicle_model")
        gamma0 = _number(v, "gamma0_m", 0.0, f"{where}.")
        connection = v.get("connection", "sitl")
        if not isinstance(connection, str) or not connection:
            raise ConfigError(f"{where}.connection: \"sitl\" or a pymavlink connection string, got {connection!r}")
        profile = v.get("profile", "auto")
        if profile != "auto" and profile not in PROFILES:
            raise ConfigError(f"{where}.profile: one of auto, {', '.join(PROFILES)}; got {profile!r}")
        vehicles.append(VehicleSpec(vid, tuple(pos), yaw, path, gamma0, ctrl, model, path_spec, connection, profile))

    comm = dict(d.get("communication", {}))
    graph = comm.pop("graph", "all_to_all")
    mesh = comm.pop("connection", None)
    if mesh is not None and (not isinstance(mesh, str) or not mesh):
        raise ConfigError(f"communication.connection: a pymavlink connection string, got {mesh!r}")
    node = d.get("node", {})
    if not isinstance(node, dict):
        raise ConfigError("node: expected a table")
    for key in node:
        if key in _NODE_FLEET_KEYS:
            raise ConfigError(f"node.{key}: set elsewhere in the fleet file (vehicles, target, origin, communication)")
        if key not in NODE_KEYS:
            raise ConfigError(f"node.{key}: unknown key; known: {', '.join(sorted(set(NODE_KEYS) - _NODE_FLEET_KEYS))}")
    link = from_mapping(LinkConfig, comm, where="communication")
    edges = _edges(graph, ids, "communication.graph")
    return Scenario(
        name=str(d.get("name", "scenario")), description=str(d.get("description", "")),
        duration_s=duration, seed=seed, control_rate_hz=control_rate, physics_rate_hz=physics_rate,
        transient_s=transient, dim=dim, origin=dict(d.get("origin", {})), target=target,
        target_spec=target_spec, fixes=fixes, estimator=estimator,
        communication=Communication(edges, graph if isinstance(graph, str) else "edges", link),
        target_link=target_link, mesh_connection=mesh, node=dict(node), speedup=speedup,
        current=current, current_spec=current_spec, rate_disturbance_rads=rate_dist,
        vehicles=tuple(vehicles), source=copy.deepcopy(d),
    )


__all__ = ["BUILTIN", "Scenario", "VehicleSpec", "LinkConfig", "FixConfig", "Communication", "TargetLink",
           "load_scenario", "scenario_from_dict", "Limits"]
