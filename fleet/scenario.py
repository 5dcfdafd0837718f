"""Fleet files: one TOML schema for the in-process simulation, the loopback
MAVLink fleet and a field deployment. The part every node reads (its vehicle,
path, gains, neighbours, links, failsafes) is ``mpf_outer.fleetfile``'s; this
module adds the simulation's tables on top of it (the target's model and fixes,
the estimator's defaults from them, currents, vehicle models, start poses).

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
    [target]        type = "circle" | "straight" | "stationary" | "track", ... (sitl.target, sitl.track:
                    a recorded track, its file relative to this file), or "external"
                    (a real target: no model, MAVLink / NMEA 2000 only); and how nodes hear it:
                    sysid = 100, connection = "udpin:0.0.0.0:14600" (optional, else the vehicle's
                    link), source = "mavlink" | "nmea2000", n2k_interface, n2k_channel
    [target_fixes]  period_s, pos_noise_m, heading_noise_deg, loss, delay_s, jitter_s; what the target
                    reports besides its pose: reports = ["velocity", "yaw_rate"] (default [], a pose
                    only), velocity_noise_ms = 0.1 (per NED axis), yaw_rate_noise_dps = 0.1 (1-sigma)
    [estimator]     mpf_outer.estimator.EstimatorConfig fields
    [controller]    mpf_outer.config.ControllerConfig fields, [controller.limits]
    [vehicle_model] sitl.model.VehicleConfig fields, or type = "ardupilot_boat" and
                    sitl.boat.BoatConfig fields (a 3-DOF motorboat behind Rover's controllers)
    [communication] graph = "all_to_all" | "ring" | "line" | [[1, 2], [2, 3]] (ids),
                    period_s, loss, delay_s, jitter_s, connection (the nodes' shared link to each
                    other, e.g. a mavlink-router endpoint; else the vehicle's link)
    [node]          mpf_outer.node.NodeConfig fields (auto_engage, target_lost_action,
                    min_separation_m, telemetry_timeout_s, ...), for every node
    [environment]   current = {type = "constant", speed_ms = 0.25, direction_deg = 45}
                    rate_disturbance_rads = 0.0
                    waves = {hs_m = 0.5, tp_s = 4.0, direction_deg = 0, gamma = 3.3, draft_m, yaw_per_slope}
                    turbulence = {sigma_ms = 0.05, tau_s = 30.0} (sitl.sea: JONSWAP waves, a
                    Gauss-Markov fluctuation of the current; seeded from the scenario's seed)
    [navigation]    the vehicles' own navigation errors (sitl.navigation.NavConfig): pos_sigma_m,
                    drift_sigma_m, drift_tau_s, heading_sigma_deg, heading_drift_sigma_deg,
                    heading_drift_tau_s, delay_s, rate_hz; none by default (the truth)
    [[vehicles]]    id (= its MAVLink system id), start = {north_m, east_m, down_m, yaw_deg},
                    path = {type = ...}, gamma0_m, controller = {...overrides},
                    vehicle_model = {...overrides}, navigation = {...overrides}, connection = "sitl" | a pymavlink string,
                    profile = "auto" | "ardupilot_rover" | "ardusub" | "px4_rover",
                    frame = "boat" | "rover" (the SITL vehicle's FRAME_CLASS)

This is the one schema: ``mpf-fleet sim`` runs it in process, ``mpf-fleet sitl`` runs
its vehicles and target as a MAVLink SITL (``fleet.loopback.sitl_endpoints``; ports
from ``--port``), ``mpf-fleet run`` both with a node per vehicle, ``mpf-outer run
--fleet`` one node. Every component is built when the file is loaded (each vehicle's
controller, NodeConfig, model and start; the estimator, the target link and model, the
links, the current, the timing), so a bad value fails here, before anything is run or
started, and the error names the field (``vehicles[2].path.radius_m: must be > 0``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields
from typing import Any

from mpf_outer.config import ControllerConfig, Limits, check_keys, from_mapping
from mpf_outer.errors import ConfigError
from mpf_outer.estimator import EstimatorConfig
from mpf_outer.fleetfile import (
    BUILTIN,
    TARGET_LINK_KEYS,
    FleetNodes,
    NodeVehicle,
    TargetLink,
    deep_merge,
    fleet_nodes_from_dict,
    number,
    read_fleet_file,
    same_dim,
    table,
)
from sitl.environment import current_from_config
from sitl.sea import sea_from_config
from sitl.boat import vehicle_config_from_mapping
from sitl.model import VehicleConfig
from sitl.navigation import NavConfig, nav_config_from_mapping
from sitl.target import target_from_config
from sitl.target_link import REPORTS, VELOCITY_NOISE_MS, YAW_RATE_NOISE_DPS, ReportSpec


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
    """Target fixes as the vehicles receive them (section 4.1: at most 1 Hz): a link plus noise, and
    what the target reports besides its pose (``reports``, from ``sitl.target_link.REPORTS``; none by
    default: position and heading only) with the white noise of each (``velocity_noise_ms`` per NED
    axis, ``yaw_rate_noise_dps``; defaults ``sitl.target_link.VELOCITY_NOISE_MS`` / ``YAW_RATE_NOISE_DPS``:
    a small vessel's GNSS velocity and a MEMS gyro)."""

    pos_noise_m: float = 0.0
    heading_noise_deg: float = 0.0
    reports: tuple = ()
    velocity_noise_ms: float = VELOCITY_NOISE_MS
    yaw_rate_noise_dps: float = YAW_RATE_NOISE_DPS

    def __post_init__(self):
        super().__post_init__()
        for name in ("pos_noise_m", "heading_noise_deg", "velocity_noise_ms", "yaw_rate_noise_dps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"target_fixes.{name}: must be a number >= 0, got {v!r}")
        reports = self.reports
        if isinstance(reports, str) or not isinstance(reports, (tuple, list)):
            raise ConfigError(f"target_fixes.reports: a list of {_REPORTS_WORDS} (or []), got {reports!r}")
        for k, r in enumerate(reports):
            if r not in REPORTS:
                raise ConfigError(f"target_fixes.reports[{k}]: {r!r} is not something a target reports here; "
                                  f"known: {_REPORTS_WORDS} (position and heading are always reported)")
            if r in reports[:k]:
                raise ConfigError(f"target_fixes.reports[{k}]: {r!r} is listed twice")
        object.__setattr__(self, "reports", tuple(reports))

    @property
    def report_spec(self) -> ReportSpec:
        """The reports in ``sitl.target_link``'s form (radians)."""
        return ReportSpec(self.reports, self.velocity_noise_ms, math.radians(self.yaw_rate_noise_dps))


_REPORTS_WORDS = ", ".join(f'"{r}"' for r in REPORTS)


def _check_link(link, where: str) -> None:
    for f in fields(LinkConfig):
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
class VehicleSpec(NodeVehicle):
    """A vehicle of the simulation: its node's part (``mpf_outer.fleetfile.NodeVehicle``), and where it
    starts and what boat it is."""

    start_pos_ned_m: tuple = (0.0, 0.0)
    start_yaw_rad: float = 0.0
    model: VehicleConfig = None
    frame: str = "boat"           # the SITL vehicle's: "boat" (FRAME_CLASS 2) or "rover" (1)
    navigation: NavConfig | None = None   # its own navigation's errors (None: it knows the truth)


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
    nodes: FleetNodes = None    # the nodes' part (mpf_outer.fleetfile), which the fields above repeat
    sea: Any = None             # sitl.sea.Sea (waves, turbulence) on top of the current, or None

    def nav_delay_mismatches(self) -> list[str]:
        """The vehicles whose navigation (``[navigation] delay_s``, none without ``[navigation]``)
        is not as old as the nodes are told (``[node] nav_delay_s``), each as a sentence to print
        before a run: a node dead-reckons its pose over the age it is told, so a wrong one moves
        it ahead of (or behind) its vehicle by that much of its motion. Telling a node wrong is a
        fair experiment (the README's "untold" figures are one), so this warns, not refuses."""
        told = float(self.node.get("nav_delay_s", 0.0))
        by_age: dict = {}                   # the navigation's age -> the vehicles with it
        for v in self.vehicles:
            actual = v.navigation.delay_s if v.navigation is not None else 0.0
            if abs(actual - told) > 1e-9:
                by_age.setdefault(actual, []).append(str(v.id))
        out = []
        for actual, ids in by_age.items():
            who = f"vehicle {ids[0]}'s" if len(ids) == 1 else f"vehicles {', '.join(ids)}'"
            how = "too far ahead" if told > actual else "too little"
            out.append(f"{who} navigation reports its solution {actual:g} s old, but the nodes are told "
                       f"[node] nav_delay_s = {told:g} s: they dead-reckon {abs(told - actual):g} s {how} "
                       f"(give [navigation] delay_s and [node] nav_delay_s the same age)")
        return out

    def with_overrides(self, *, seed: int | None = None, duration_s: float | None = None,
                       noise_free: bool = False, patch: dict | None = None) -> "Scenario":
        """The same scenario with another seed / duration, without measurement noise and loss, or with
        ``patch`` (fleet-file tables) laid over it as ``extends`` would."""
        d = copy.deepcopy(self.source) if not patch else deep_merge(self.source, patch)
        if seed is not None:
            d["seed"] = seed
        if duration_s is not None:
            d["duration_s"] = duration_s
            if "transient_s" in d and d["transient_s"] >= duration_s:
                d.pop("transient_s")
        if noise_free:
            d.setdefault("target_fixes", {}).update(pos_noise_m=0.0, heading_noise_deg=0.0, loss=0.0,
                                                    velocity_noise_ms=0.0, yaw_rate_noise_dps=0.0)
            d.setdefault("communication", {}).update(loss=0.0)
            quiet = dict(pos_sigma_m=0.0, drift_sigma_m=0.0, heading_sigma_deg=0.0,   # its delay stays
                         heading_drift_sigma_deg=0.0)
            for nav in [d.get("navigation")] + [v.get("navigation") for v in d.get("vehicles", [])]:
                if isinstance(nav, dict) and nav:
                    nav.update(quiet)
            d["name"] = d.get("name", self.name) + "+noise-free"
        return scenario_from_dict(d)


# -- loading -----------------------------------------------------------------

def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a fleet file by path."""
    return scenario_from_dict(read_fleet_file(str(name_or_path)))


def _start(v: dict, where: str, dim: int) -> tuple[tuple, float]:
    start = v.get("start", {})
    if not isinstance(start, dict):
        raise ConfigError(f"{where}.start: expected a table {{north_m, east_m, yaw_deg}}")
    bad = set(start) - {"north_m", "east_m", "down_m", "yaw_deg"}
    if bad:
        raise ConfigError(f"{where}.start.{sorted(bad)[0]}: unknown key; known: north_m, east_m, down_m, yaw_deg")
    pos = [number(start, "north_m", 0.0, f"{where}.start."), number(start, "east_m", 0.0, f"{where}.start.")]
    if dim == 3:
        pos.append(number(start, "down_m", 0.0, f"{where}.start."))
    return tuple(pos), math.radians(number(start, "yaw_deg", 0.0, f"{where}.start."))


FRAMES = ("boat", "rover")           # a SITL vehicle's FRAME_CLASS 2 / 1 (its HEARTBEAT's MAV_TYPE)


def _vehicle_model(v: dict, base: dict, where: str, dim: int) -> VehicleConfig:
    """A vehicle's model: the ``[vehicle_model]`` table with its own overrides (named as the table
    when it has none)."""
    over = table(v, "vehicle_model", f"{where}.")
    same_dim(over, dim, f"{where}.vehicle_model")
    spec = deep_merge(base, over)
    spec.setdefault("dim", dim)
    return vehicle_config_from_mapping(spec, where=f"{where}.vehicle_model" if over else "vehicle_model")


def _navigation(v: dict, base: dict, where: str, dim: int) -> NavConfig | None:
    """A vehicle's navigation errors: ``[navigation]`` with its own ``navigation = {...}`` over it
    (named as the vehicle's table when it has one); None for perfect navigation."""
    over = table(v, "navigation", f"{where}.")
    spec = deep_merge(base, over)
    cfg = nav_config_from_mapping(spec, where=f"{where}.navigation" if over else "navigation")
    if cfg is not None and dim != 2:
        raise ConfigError(f"{where + '.' if over else ''}navigation: the navigation error model is planar "
                          "(dim = 2); a 3D vehicle's navigation is the truth here")
    return cfg


def _vehicles(d: dict, nodes: FleetNodes) -> tuple:
    """Each vehicle: its node's part, and where it starts and what boat it is in the simulation."""
    base_model = table(d, "vehicle_model")
    base_nav = table(d, "navigation")
    nav_config_from_mapping(base_nav)                # a bad [navigation] named as itself, once
    same_dim(base_model, nodes.dim, "vehicle_model")
    if base_model.get("type", "lag") == "lag":
        check_keys(VehicleConfig, {k: v for k, v in base_model.items() if k != "type"}, where="vehicle_model")
    out = []
    for k, (v, nv) in enumerate(zip(d["vehicles"], nodes.vehicles)):
        where = f"vehicles[{k}]"
        pos, yaw = _start(v, where, nodes.dim)
        frame = v.get("frame", "boat")
        if frame not in FRAMES:
            raise ConfigError(f"{where}.frame: 'boat' or 'rover' (the SITL vehicle's FRAME_CLASS), got {frame!r}")
        if "name" in v and (not isinstance(v["name"], str) or not v["name"]):
            raise ConfigError(f"{where}.name: expected a non-empty string, got {v['name']!r}")
        out.append(VehicleSpec(**vars(nv), start_pos_ned_m=pos, start_yaw_rad=yaw,
                               model=_vehicle_model(v, base_model, where, nodes.dim), frame=frame,
                               navigation=_navigation(v, base_nav, where, nodes.dim)))
    return tuple(out)


def _environment(d: dict, seed: int) -> tuple:
    """The current (its table and field), the constant rate disturbance, and the sea (waves and
    turbulence, drawn from ``seed``; None without them)."""
    env = table(d, "environment")
    bad = set(env) - {"current", "rate_disturbance_rads", "waves", "turbulence"}
    if bad:
        raise ConfigError(f"environment.{sorted(bad)[0]}: unknown key; known: current, rate_disturbance_rads, "
                          "waves, turbulence")
    current_spec = dict(table(env, "current", "environment.") if "current" in env else {"type": "none"})
    return (current_spec, current_from_config(current_spec, where="environment.current"),
            number(env, "rate_disturbance_rads", 0.0, "environment."), sea_from_config(env, seed))


def _timing(d: dict, control_rate_hz: float) -> dict:
    """The run's length, its physics rate, the transient the metrics skip, the seed and a SITL's speed-up."""
    duration = number(d, "duration_s", 900.0, "", positive=True)
    physics_rate = number(d, "physics_rate_hz", 2.0 * control_rate_hz, "", positive=True)
    sub = physics_rate / control_rate_hz            # the simulation steps the physics this many times per control step
    if sub < 1.0 - 1e-9 or abs(sub - round(sub)) > 1e-9 * sub:
        raise ConfigError(f"physics_rate_hz: a whole multiple of control_rate_hz ({control_rate_hz:g} Hz), "
                          f"got {physics_rate:g}")
    transient = number(d, "transient_s", duration / 3.0, "")
    if not 0.0 <= transient < duration:
        raise ConfigError(f"transient_s: must be in [0, duration_s={duration}), got {transient}")
    seed = number(d, "seed", 1, "", integer=True)
    if seed < 0:
        raise ConfigError(f"seed: an integer >= 0, got {seed}")
    speedup = number(d, "speedup", 8.0, "", positive=True) if "speedup" in d else None
    return dict(duration_s=duration, physics_rate_hz=physics_rate, transient_s=transient, seed=seed, speedup=speedup)


def _target_model(d: dict, origin_lla: tuple | None) -> tuple:
    """The target's model table (its ``[target]`` less how the nodes hear it) and the model; None for
    ``type = "external"``, a real target. A recorded track's lat/lon map into NED at ``[origin]``."""
    spec = {k: v for k, v in d.get("target", {"type": "circle"}).items() if k not in TARGET_LINK_KEYS}
    return spec, None if spec.get("type") == "external" else target_from_config(spec, where="target",
                                                                                 origin=origin_lla)


def _links(d: dict, nodes: FleetNodes) -> tuple:
    """How the target's fixes reach the vehicles, and the vehicles' messages each other."""
    fixes = from_mapping(FixConfig, table(d, "target_fixes"), where="target_fixes")
    comm = {k: v for k, v in table(d, "communication").items() if k not in ("graph", "connection")}
    link = from_mapping(LinkConfig, comm, where="communication")
    return fixes, Communication(nodes.edges, nodes.graph, link)


def scenario_from_dict(d: dict) -> Scenario:
    """Validate a merged fleet-file dictionary into a :class:`Scenario`: the nodes' part
    (``mpf_outer.fleetfile``: every vehicle's controller and NodeConfig, the estimator, the target link),
    then the simulation's (the run's timing, the target's model, the links, the current, each vehicle's
    start and model), every component built now."""
    nodes = fleet_nodes_from_dict(d)
    description = d.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"description: expected a string, got {description!r}")
    target_spec, target = _target_model(d, nodes.origin_lla)
    fixes, communication = _links(d, nodes)
    timing = _timing(d, nodes.control_rate_hz)
    current_spec, current, rate_dist, sea = _environment(d, timing["seed"])
    return Scenario(
        name=nodes.name, description=description, **timing, sea=sea,
        control_rate_hz=nodes.control_rate_hz, dim=nodes.dim, origin=nodes.origin, target=target,
        target_spec=target_spec, fixes=fixes, estimator=nodes.estimator, communication=communication,
        target_link=nodes.target_link, mesh_connection=nodes.mesh_connection, node=nodes.node,
        current=current, current_spec=current_spec, rate_disturbance_rads=rate_dist,
        vehicles=_vehicles(d, nodes), source=copy.deepcopy(d), nodes=nodes,
    )


__all__ = ["BUILTIN", "Scenario", "VehicleSpec", "LinkConfig", "FixConfig", "Communication", "TargetLink",
           "load_scenario", "scenario_from_dict", "Limits", "ControllerConfig", "EstimatorConfig"]
