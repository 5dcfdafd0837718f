"""Plots of a run (in-process simulation or MAVLink fleet), after the paper's
figures: maps with East on x and North on y (so clockwise looks clockwise), in
the world frame around the moving target (Fig. 3) and in the target's frame;
MPF errors and path-variable errors (Fig. 4A-B); setpoints with their limits
(Fig. 4C-D); the correction terms (Fig. 4E); the estimated disturbances
(Fig. 9); the target's velocity estimate against the truth.

matplotlib is the ``plot`` extra; :func:`plot_run` raises a clear error
without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpf_outer.errors import MpfError

from .metrics import common_period
from .sim import SimResult

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:cyan")


def _plt():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MpfError("plots need matplotlib: python3 -m pip install -e \".[plot]\"") from None
    return plt


def _colour(i):
    return COLOURS[i % len(COLOURS)]


def _transient(ax, result: SimResult):
    ax.axvspan(result.trace.t[0], result.scenario.transient_s, color="0.92", zorder=0,
               label="transient (not in the metrics)")


def _world_map(ax, result: SimResult, title: str) -> None:
    """Trajectories around the moving target, East on x and North on y (Fig. 3)."""
    tr = result.trace
    ax.plot(tr.target_pos_ned_m[:, 1], tr.target_pos_ned_m[:, 0], "k-", lw=1.5, label="target")
    ax.plot(tr.target_pos_ned_m[0, 1], tr.target_pos_ned_m[0, 0], "ko", ms=7)
    ax.plot(tr.target_pos_ned_m[-1, 1], tr.target_pos_ned_m[-1, 0], "ks", ms=7)
    for i, vid in enumerate(result.vehicle_ids):
        p = tr.pos_ned_m[:, i, :2]
        ax.plot(p[:, 1], p[:, 0], "-", color=_colour(i), lw=0.9, label=f"vehicle {vid}")
        ax.plot(p[0, 1], p[0, 0], "o", color=_colour(i), ms=6)
        ax.plot(p[-1, 1], p[-1, 0], "s", color=_colour(i), ms=6)
    ax.plot([], [], "o", color="0.4", label="start")
    ax.plot([], [], "s", color="0.4", label="end")
    ax.set(xlabel="East [m]", ylabel="North [m]", title=f"{title}: trajectories around the moving target")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def _target_frame_map(bx, result: SimResult) -> None:
    """The vehicles in the target's frame (starboard on x, forward on y), faint during the
    transient, with the closed desired paths."""
    tr, sc = result.trace, result.scenario
    late = tr.t >= sc.transient_s
    for i, vid in enumerate(result.vehicle_ids):
        rel = tr.pos_ned_m[:, i, :2] - tr.target_pos_ned_m
        c, s = np.cos(tr.target_yaw_rad), np.sin(tr.target_yaw_rad)
        body = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
        bx.plot(body[~late, 1], body[~late, 0], "-", color=_colour(i), lw=0.5, alpha=0.35)
        bx.plot(body[late, 1], body[late, 0], "-", color=_colour(i), lw=1.0, label=f"vehicle {vid}")
        path = sc.vehicles[i].path
        if path.closed:
            g = np.linspace(0.0, path.period, 400)
            pp = np.array([path.position(x)[:2] for x in g])
            bx.plot(pp[:, 1], pp[:, 0], "k--", lw=0.8)
    bx.plot(0.0, 0.0, "k^", ms=9, label="target")
    bx.plot([], [], "k--", label="desired path")
    bx.set(xlabel="target's starboard [m]", ylabel="target's forward [m]",
           title="in the target's frame (faint: the transient)")
    bx.set_aspect("equal", adjustable="datalim")
    bx.grid(alpha=0.3)
    bx.legend(loc="best", fontsize=8)


def _trajectories(plt, result: SimResult, title: str):
    """Maps: the world frame and the target's frame (Fig. 3)."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 6))
    _world_map(ax, result, title)
    _target_frame_map(bx, result)
    return fig


def _errors(plt, result: SimResult, title: str):
    """MPF errors and path-variable disagreement (Fig. 4A-B)."""
    tr, t = result.trace, result.trace.t
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    _transient(ax, result)
    for i, vid in enumerate(result.vehicle_ids):
        ax.plot(t, tr.mpf_error_m[:, i], color=_colour(i), lw=0.8, label=f"vehicle {vid}")
    ax.set(ylabel="||e|| [m]", title=f"{title}: MPF error (5) against the true target")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    period = common_period(result)
    mean = tr.gamma_m.mean(axis=1, keepdims=True)
    rel = tr.gamma_m - mean
    if period is not None:
        rel = (rel + 0.5 * period) % period - 0.5 * period
    _transient(bx, result)
    for i, vid in enumerate(result.vehicle_ids):
        bx.plot(t, rel[:, i], color=_colour(i), lw=0.8, label=f"vehicle {vid}")
    bx.set(xlabel="time [s]", ylabel="gamma_i - mean [m]", title="path-variable disagreement (consensus (24))")
    bx.grid(alpha=0.3)
    return fig


def _setpoints(plt, result: SimResult, title: str):
    """Setpoints sent, with the first vehicle's limits (Fig. 4C-D)."""
    tr, t = result.trace, result.trace.t
    lim = result.scenario.vehicles[0].controller.limits
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for i, vid in enumerate(result.vehicle_ids):
        ax.plot(t, tr.speed_cmd_ms[:, i], color=_colour(i), lw=0.7, label=f"vehicle {vid}")
        bx.plot(t, tr.yaw_rate_cmd_rads[:, i], color=_colour(i), lw=0.7, label=f"vehicle {vid}")
    for y in (lim.speed_min_ms, lim.speed_max_ms):
        ax.axhline(y, color="k", ls="--", lw=0.8)
    for y in (-lim.rate_max_rads, lim.rate_max_rads):
        bx.axhline(y, color="k", ls="--", lw=0.8)
    ax.plot([], [], "k--", label="limits")
    ax.set(ylabel="forward speed [m/s]", title=f"{title}: setpoints sent")
    bx.set(xlabel="time [s]", ylabel="yaw rate [rad/s]")
    for a in (ax, bx):
        a.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=4)
    return fig


def _corrections(plt, result: SimResult, title: str):
    """The path-variable correction terms v_r, g_e, g_w (Fig. 4E)."""
    tr, t = result.trace, result.trace.t
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for a, arr, name in zip(axes, (tr.v_r, tr.g_e, tr.g_w), ("v_r (24) consensus", "g_e (21) error",
                                                             "g_w (23) rotation")):
        for i, vid in enumerate(result.vehicle_ids):
            a.plot(t, arr[:, i], color=_colour(i), lw=0.7, label=f"vehicle {vid}")
        a.set(ylabel=f"{name.split()[0]} [m/s]", title=name)
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    axes[-1].set_xlabel("time [s]")
    return fig


def _disturbances(plt, result: SimResult, title: str):
    """The observer's disturbance estimates (Fig. 9) against the true current at the first
    vehicle's start and the true rate disturbance."""
    tr, sc, t = result.trace, result.scenario, result.trace.t
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    cur = np.array([sc.current.velocity_ned(0.0, np.array(v.start_pos_ned_m[:2])) for v in sc.vehicles])
    for i, vid in enumerate(result.vehicle_ids):
        ax.plot(t, tr.d_v_hat_ned_ms[:, i, 0], color=_colour(i), lw=0.8, label=f"vehicle {vid} north")
        ax.plot(t, tr.d_v_hat_ned_ms[:, i, 1], color=_colour(i), lw=0.8, ls=":", label=f"vehicle {vid} east")
        bx.plot(t, tr.d_w_hat_rads[:, i], color=_colour(i), lw=0.8, label=f"vehicle {vid}")
    ax.axhline(cur[0, 0], color="k", ls="--", lw=0.8, label="current north (truth, at start)")
    ax.axhline(cur[0, 1], color="k", ls="-.", lw=0.8, label="current east (truth, at start)")
    bx.axhline(sc.rate_disturbance_rads, color="k", ls="--", lw=0.8, label="truth")
    ax.set(ylabel="d_v estimate [m/s]", title=f"{title}: disturbance observer (15)-(16)")
    bx.set(xlabel="time [s]", ylabel="d_w estimate [rad/s]")
    for a in (ax, bx):
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=3)
    return fig


def _target_velocity(plt, result: SimResult, title: str):
    """Each vehicle's estimate of the target's velocity against the truth."""
    tr, t = result.trace, result.trace.t
    fig, ax = plt.subplots(figsize=(11, 4.5))
    ax.plot(t, tr.target_vel_true_ned_ms[:, 0], "k-", lw=1.2, label="truth north")
    ax.plot(t, tr.target_vel_true_ned_ms[:, 1], "k--", lw=1.2, label="truth east")
    for i, vid in enumerate(result.vehicle_ids):
        ax.plot(t, tr.target_vel_est_ned_ms[:, i, 0], color=_colour(i), lw=0.7, label=f"vehicle {vid} north")
        ax.plot(t, tr.target_vel_est_ned_ms[:, i, 1], color=_colour(i), lw=0.7, ls=":")
    ax.set(xlabel="time [s]", ylabel="velocity [m/s]", title=f"{title}: target velocity, estimate vs truth")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=3)
    return fig


_PANELS = (
    ("trajectories.png", _trajectories),
    ("errors.png", _errors),
    ("setpoints.png", _setpoints),
    ("corrections.png", _corrections),
    ("disturbances.png", _disturbances),
    ("target_velocity.png", _target_velocity),
)
"""Each PNG of :func:`plot_run` and the function that draws its figure ``(plt, result, title)``."""


def plot_run(result: SimResult, out_dir, title: str | None = None) -> list[Path]:
    """Write the PNGs into ``out_dir``; returns their paths."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = title or result.scenario.name
    paths = []
    for name, draw in _PANELS:
        fig = draw(plt, result, title)
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_compare(results: dict, out_path) -> Path:
    """One overlay of several runs: MPF error (median over vehicles) and path-variable disagreement."""
    plt = _plt()
    from .metrics import gamma_spread
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for k, (name, res) in enumerate(results.items()):
        tr = res.trace
        ax.plot(tr.t, np.median(tr.mpf_error_m, axis=1), color=_colour(k), lw=0.8, label=name)
        bx.plot(tr.t, gamma_spread(tr.gamma_m, common_period(res)), color=_colour(k), lw=0.8, label=name)
    ax.set(ylabel="median ||e|| [m]", title="MPF error (median over vehicles)")
    ax.set_yscale("log")
    bx.set(xlabel="time [s]", ylabel="max - min gamma [m]", title="path-variable disagreement")
    for a in (ax, bx):
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out_path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


__all__ = ["plot_run", "plot_compare"]
