"""Metrics from the logs of a MAVLink run: the SITL's ``truth.csv`` and each
node's ``node<id>.csv``, on one grid of fleet time, into the same
:class:`fleet.sim.Trace` the in-process simulation fills, so the same
:func:`fleet.metrics.compute_metrics` and the same plots serve both.

A run directory holds ``fleet.toml`` (the fleet file as run, connections
included), ``truth.csv`` (when the vehicles were simulated), ``node<id>.csv``
per vehicle, ``node<id>.tlog`` and, from ``mpf-fleet demo`` / ``run``,
``run.json`` (wall time, exit codes). Without ``truth.csv`` (a field run) the
vehicles' positions come from the nodes' CSVs and the target's from their
estimates, and the metrics say so (``"truth": "node estimates"``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from mpf_outer.errors import ConfigError

from .scenario import load_scenario
from .sim import SimResult, Trace

GRID_S = 0.1


def _columns(path: Path) -> dict:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ConfigError(f"{path}: no rows")
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows]
        try:
            out[key] = np.array([float(v) if v != "" else np.nan for v in vals])
        except ValueError:
            out[key] = np.array(vals)
    return out


def _interp(grid, t, y):
    ok = np.isfinite(t) & np.isfinite(y)
    if ok.sum() < 2:
        return np.full(grid.shape, np.nan)
    return np.interp(grid, t[ok], y[ok], left=np.nan, right=np.nan)


def _interp_angle(grid, t, a):
    ok = np.isfinite(t) & np.isfinite(a)
    return np.interp(grid, t[ok], np.unwrap(a[ok]), left=np.nan, right=np.nan)


def _previous(grid, t, y):
    """The value held at each grid time (for flags and labels)."""
    idx = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
    return y[idx]


def _lockstep(run_dir: Path, meta: dict) -> bool:
    if "clock" in meta:
        return meta["clock"] == "lockstep"
    try:
        return json.loads((run_dir / "sitl.json").read_text()).get("clock") == "lockstep"
    except (OSError, ValueError):
        return False


def _node_logs(run_dir: Path, scn) -> dict:
    nodes = {}
    for v in scn.vehicles:
        p = run_dir / f"node{v.id}.csv"
        if not p.is_file():
            raise ConfigError(f"{run_dir}: no node{v.id}.csv (vehicle {v.id} logged nothing)")
        nodes[v.id] = _columns(p)
    return nodes


def _time_grid(run_dir: Path, scn, nodes: dict, truth, meta: dict) -> tuple:
    """(epoch, grid in fleet time, its end): every node logging, within the mission."""
    epoch = meta.get("epoch_s")
    if epoch is None:
        epoch = float(np.nanmin(truth["t_fleet_s"] - truth["t_s"])) if truth is not None else \
            min(float(np.nanmin(n["t_fleet_s"])) for n in nodes.values())
    if _lockstep(run_dir, meta):
        # under lockstep a node's clock is the SITL's: its rows are placed on the truth exactly, not
        # through its estimate of the fleet time (which a link's one-way delay biases, as at sea)
        for n in nodes.values():
            n["t_fleet_s"] = n["t_s"] + epoch
    t0 = max(float(np.nanmin(n["t_fleet_s"])) for n in nodes.values())
    t1 = min(float(np.nanmax(n["t_fleet_s"])) for n in nodes.values())
    t1 = min(t1, epoch + scn.duration_s + 0.5 * GRID_S)     # the mission, not the seconds it took to stop
    if not t1 > t0 + 10 * GRID_S:
        raise ConfigError(f"{run_dir}: the nodes' logs do not overlap in fleet time")
    return epoch, np.arange(math.ceil(t0 / GRID_S) * GRID_S, t1, GRID_S), t1


def _target_track(grid_f, scn, nodes: dict, truth) -> tuple:
    """The target's position, yaw and velocity on the grid: the SITL's truth, or in a field run the
    first node's estimate standing in for it."""
    if truth is not None:
        tgt = truth["sysid"] == scn.target_link.sysid
        tt, src = truth["t_fleet_s"][tgt], {k: truth[k][tgt] for k in ("north_m", "east_m", "yaw_rad", "vn_ms",
                                                                        "ve_ms")}
    else:
        n0 = nodes[scn.vehicles[0].id]
        tt = n0["t_fleet_s"]
        src = dict(zip(("north_m", "east_m", "yaw_rad", "vn_ms", "ve_ms"),
                       (n0[k] for k in ("target_n_m", "target_e_m", "target_yaw_rad", "target_vn_ms",
                                        "target_ve_ms"))))
    pos = np.stack([_interp(grid_f, tt, src["north_m"]), _interp(grid_f, tt, src["east_m"])], axis=1)
    vel = np.stack([_interp(grid_f, tt, src["vn_ms"]), _interp(grid_f, tt, src["ve_ms"])], axis=1)
    return pos, _interp_angle(grid_f, tt, src["yaw_rad"]), vel


def _true_error(spec, pos, yaw, gamma, target_pos, target_yaw) -> np.ndarray:
    """The true MPF error (5) on the grid: the vehicle's pose against the target and the node's gamma."""
    err = np.full(len(gamma), np.nan)
    eps = np.array(spec.controller.epsilon_m)
    for k in range(len(gamma)):
        if not (np.isfinite(gamma[k]) and np.isfinite(yaw[k]) and np.isfinite(target_yaw[k])):
            continue
        c, s = math.cos(yaw[k]), math.sin(yaw[k])
        ct, st = math.cos(target_yaw[k]), math.sin(target_yaw[k])
        pp = spec.path.position(gamma[k])
        p_d = target_pos[k] + np.array([ct * pp[0] - st * pp[1], st * pp[0] + ct * pp[1]])
        nose = pos[k] + np.array([c * eps[0] - s * eps[1], s * eps[0] + c * eps[1]])
        err[k] = float(np.hypot(*(nose - p_d)))
    return err


def _setpoint_counts(spec, n: dict, t1: float) -> tuple[int, int, int]:
    """(setpoints, out of limits, NaN) a node logged over the mission."""
    lim = spec.controller.limits
    mission = n["t_fleet_s"] <= t1
    cmd_v, cmd_r = n["speed_cmd_ms"][mission], n["yaw_rate_cmd_rads"][mission]
    finite = np.isfinite(cmd_v) & np.isfinite(cmd_r)
    bad = ((cmd_v[finite] < lim.speed_min_ms - 1e-6) | (cmd_v[finite] > lim.speed_max_ms + 1e-6)
           | (np.abs(cmd_r[finite]) > lim.rate_max_rads + 1e-6))
    return len(cmd_v), int(bad.sum()), int((~finite).sum())


def load_run(run_dir) -> SimResult:
    """A run directory's logs (node CSVs, the SITL's truth if any) as the in-process simulation's result."""
    run_dir = Path(run_dir)
    if not (run_dir / "fleet.toml").is_file():
        raise ConfigError(f"{run_dir}: no fleet.toml (not a run directory)")
    scn = load_scenario(str(run_dir / "fleet.toml"))
    ids = [v.id for v in scn.vehicles]
    nodes = _node_logs(run_dir, scn)
    truth = _columns(run_dir / "truth.csv") if (run_dir / "truth.csv").is_file() else None
    meta = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").is_file() else {}
    epoch, grid_f, t1 = _time_grid(run_dir, scn, nodes, truth, meta)
    target_pos, target_yaw, target_vel = _target_track(grid_f, scn, nodes, truth)
    steps, N = len(grid_f), len(ids)
    f = lambda: np.full((steps, N), np.nan)      # noqa: E731
    pos, yaw, err, gamma, spd, rate = np.full((steps, N, 2), np.nan), f(), f(), f(), f(), f()
    v_r, g_e, g_w, d_w = f(), f(), f(), f()
    d_v, vel_est = np.full((steps, N, 2), np.nan), np.full((steps, N, 2), np.nan)
    saturated, turning = np.zeros((steps, N), bool), np.zeros((steps, N), bool)
    counts = np.zeros(3, int)
    for i, vid in enumerate(ids):
        n, spec = nodes[vid], scn.vehicles[i]
        tn = n["t_fleet_s"]
        if truth is not None:
            mine = truth["sysid"] == vid
            tv = truth["t_fleet_s"][mine]
            pos[:, i, 0] = _interp(grid_f, tv, truth["north_m"][mine])
            pos[:, i, 1] = _interp(grid_f, tv, truth["east_m"][mine])
            yaw[:, i] = _interp_angle(grid_f, tv, truth["yaw_rad"][mine])
        else:
            pos[:, i, 0] = _interp(grid_f, tn, n["pos_n_m"])
            pos[:, i, 1] = _interp(grid_f, tn, n["pos_e_m"])
            yaw[:, i] = _interp(grid_f, tn, n["heading_unwrapped_rad"])
        g = n["gamma_m"]
        if spec.path.closed and np.isfinite(g).all() and len(g):
            # a node that joins (or rejoins after a restart) may take gamma modulo the period: unwrapped,
            # the log does not swing round the circle between two of its rows
            g = np.unwrap(g, period=spec.path.period)
        gamma[:, i] = _interp(grid_f, tn, g)
        spd[:, i] = _previous(grid_f, tn, n["speed_cmd_ms"])
        rate[:, i] = _previous(grid_f, tn, n["yaw_rate_cmd_rads"])
        for arr, key in ((v_r, "v_r_ms"), (g_e, "g_e_ms"), (g_w, "g_w_ms"), (d_w, "d_w_hat_rads")):
            arr[:, i] = _interp(grid_f, tn, n[key])
        d_v[:, i, 0], d_v[:, i, 1] = _interp(grid_f, tn, n["d_v_hat_n_ms"]), _interp(grid_f, tn, n["d_v_hat_e_ms"])
        vel_est[:, i, 0] = _interp(grid_f, tn, n["target_vn_ms"])
        vel_est[:, i, 1] = _interp(grid_f, tn, n["target_ve_ms"])
        saturated[:, i] = _previous(grid_f, tn, n["saturated"]) > 0.5
        turning[:, i] = _previous(grid_f, tn, n["mode"]) == "turning"
        err[:, i] = _true_error(spec, pos[:, i], yaw[:, i], gamma[:, i], target_pos, target_yaw)
        counts += _setpoint_counts(spec, n, t1)
    vel_err = np.linalg.norm(vel_est - target_vel[:, None, :], axis=2)
    trace = Trace(t=grid_f - epoch, target_pos_ned_m=target_pos, target_yaw_rad=target_yaw, pos_ned_m=pos,
                  yaw_rad=yaw, mpf_error_m=err, gamma_m=gamma, speed_cmd_ms=spd, yaw_rate_cmd_rads=rate,
                  saturated=saturated, turning=turning, v_r=v_r, g_e=g_e, g_w=g_w, d_v_hat_ned_ms=d_v,
                  d_w_hat_rads=d_w, target_vel_err_ms=vel_err, target_vel_est_ned_ms=vel_est,
                  target_vel_true_ned_ms=target_vel)
    trace = _select(trace, np.isfinite(err).all(axis=1))     # the instants every vehicle is logged
    return SimResult(scenario=scn, trace=trace, vehicle_ids=ids, setpoints=int(counts[0]),
                     setpoints_out_of_limits=int(counts[1]), setpoints_nan=int(counts[2]),
                     wall_s=float(meta.get("wall_s", float("nan"))),
                     counters={"truth": _truth_source(meta, truth)})


def _truth_source(meta: dict, truth) -> str:
    """Where the run directory's truth came from: the SITL's log, the in-process simulation's
    (``mpf-fleet sim --out``), or none (the nodes' own estimates)."""
    if truth is None:
        return "node estimates"
    return "in-process simulation" if meta.get("clock") == "in-process" else "sitl"


def _select(trace: Trace, rows) -> Trace:
    return Trace(**{k: v[rows] for k, v in vars(trace).items()})


__all__ = ["load_run"]
