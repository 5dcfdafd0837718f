"""Metrics of a run, in the one JSON schema shared by ``mpf-fleet sim`` and
the MAVLink fleet (statistics over ``t >= transient_s``):

* ``mpf_error_*``: the norm of the MPF error (5) against the *true* target
  pose (not the vehicle's estimate), RMS / 95th percentile / max;
* ``yaw_rate_total_variation_rads``: sum |r_k - r_{k-1}| of the commanded yaw
  rate divided by the window length: rad/s of change per second, the
  chattering measure;
* ``speed_cmd_total_variation_ms2``: the same of the commanded forward speed: m/s of change
  per second;
* ``limit_switches_per_min``: how often the speed or the yaw-rate command goes from one limit to
  the other (bang-bang), per minute: a switch is counted when a command comes within 10 % of its
  range of one limit (``speed_min_ms``/``speed_max_ms``, -/+``rate_max_rads``) having last been
  within 10 % of the other, however fast it went;
* ``saturated_fraction``: share of control steps where the law's output was
  clamped or overridden by the turning manoeuvre;
* ``min_target_distance_m``: the vehicle's closest approach to the target over the
  whole run (the transient too: a vehicle that cuts across the target's bow on
  its way in counts);
* ``gamma_disagreement_p95_m``: 95th percentile over time of
  max_i gamma_i - min_i gamma_i (wrapped for closed paths of one period);
* ``target_velocity_error_rms_ms``: the estimators' velocity against the truth
  at the control rate, over all vehicles.
"""

from __future__ import annotations

import math

import numpy as np

from mpf_outer.errors import MpfError

from .sim import SimResult


def gamma_spread(gamma: np.ndarray, period: float | None) -> np.ndarray:
    """max_i gamma_i - min_i gamma_i per row, differences wrapped into one period."""
    if gamma.shape[1] < 2:
        return np.zeros(gamma.shape[0])
    rel = gamma - gamma[:, :1]
    if period is not None:
        rel = (rel + 0.5 * period) % period - 0.5 * period
    return rel.max(axis=1) - rel.min(axis=1)


def common_period(result: SimResult) -> float | None:
    periods = {v.path.period if v.path.closed else None for v in result.scenario.vehicles}
    if len(periods) == 1:
        return periods.pop()
    return None


def limit_switches(x: np.ndarray, lo: float, hi: float, band: float = 0.1) -> int:
    """Arrivals within ``band`` of the range ``[lo, hi]`` at one end, having last been near the other."""
    tol = band * (hi - lo)
    near = np.where(x <= lo + tol, -1, np.where(x >= hi - tol, 1, 0))
    ends = near[near != 0]
    return int(np.count_nonzero(ends[1:] != ends[:-1]))


def _f(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else float("nan")


def compute_metrics(result: SimResult) -> dict:
    sc = result.scenario
    tr = result.trace
    win = tr.t >= sc.transient_s
    if not win.any():
        raise MpfError(f"no data after the transient (t >= {sc.transient_s:.0f} s): the run ended at "
                       f"t = {tr.t[-1] if len(tr.t) else 0.0:.0f} s")
    window_s = max(float(tr.t[win][-1] - tr.t[win][0]) if win.any() else 0.0, 1e-9)
    vehicles = {}
    for i, vid in enumerate(result.vehicle_ids):
        e = tr.mpf_error_m[win, i]
        r = tr.yaw_rate_cmd_rads[win, i]
        v = tr.speed_cmd_ms[win, i]
        lim = sc.vehicles[i].controller.limits
        switches = (limit_switches(v, lim.speed_min_ms, lim.speed_max_ms)
                    + limit_switches(r, -lim.rate_max_rads, lim.rate_max_rads))
        vehicles[str(vid)] = {
            "mpf_error_rms_m": _f(np.sqrt(np.mean(e ** 2))),
            "mpf_error_p95_m": _f(np.percentile(e, 95)),
            "mpf_error_max_m": _f(e.max()),
            "yaw_rate_total_variation_rads": _f(np.abs(np.diff(r)).sum() / window_s),
            "speed_cmd_total_variation_ms2": _f(np.abs(np.diff(v)).sum() / window_s),
            "limit_switches_per_min": _f(60.0 * switches / window_s),
            "saturated_fraction": _f(tr.saturated[win, i].mean()),
            "min_target_distance_m": _f(np.hypot(*(tr.pos_ned_m[:, i, :2] - tr.target_pos_ned_m).T).min()),
        }
    spread = gamma_spread(tr.gamma_m[win], common_period(result))
    vel_err = tr.target_vel_err_ms[win]
    vel_err = vel_err[np.isfinite(vel_err)]
    return {
        "scenario": sc.name,
        "seed": sc.seed,
        "duration_s": sc.duration_s,
        "transient_s": sc.transient_s,
        "vehicles": vehicles,
        "gamma_disagreement_p95_m": _f(np.percentile(spread, 95)),
        "target_velocity_error_rms_ms": _f(np.sqrt(np.mean(vel_err ** 2))) if vel_err.size else float("nan"),
        "setpoints": int(result.setpoints),
        "setpoints_out_of_limits": int(result.setpoints_out_of_limits),
        "setpoints_nan": int(result.setpoints_nan),
        "wall_s": round(float(result.wall_s), 3),
    }


def summary_table(metrics: dict) -> str:
    """A readable summary of one run's metrics."""
    lines = [
        f"scenario {metrics['scenario']}  seed {metrics['seed']}  {metrics['duration_s']:.0f} s simulated "
        f"in {metrics['wall_s']:.2f} s wall ({metrics['duration_s'] / max(metrics['wall_s'], 1e-9):.0f}x real time); "
        f"statistics after t = {metrics['transient_s']:.0f} s",
        "",
        f"{'vehicle':>7}  {'MPF err rms':>11}  {'p95':>6}  {'max':>6}  {'yaw-rate TV':>11}  {'speed TV':>8}  "
        f"{'limit-to-limit':>14}  {'saturated':>9}",
        f"{'':>7}  {'[m]':>11}  {'[m]':>6}  {'[m]':>6}  {'[rad/s/s]':>11}  {'[m/s/s]':>8}  {'[1/min]':>14}  {'[%]':>9}",
    ]
    for vid, m in metrics["vehicles"].items():
        lines.append(
            f"{vid:>7}  {m['mpf_error_rms_m']:11.3f}  {m['mpf_error_p95_m']:6.3f}  {m['mpf_error_max_m']:6.2f}  "
            f"{m['yaw_rate_total_variation_rads']:11.4f}  {m['speed_cmd_total_variation_ms2']:8.4f}  "
            f"{m['limit_switches_per_min']:14.2f}  {100 * m['saturated_fraction']:9.1f}"
        )
    lines += [
        "",
        f"path-variable disagreement p95: {metrics['gamma_disagreement_p95_m']:.3f} m   "
        f"target velocity error rms: {metrics['target_velocity_error_rms_ms']:.4f} m/s",
        f"setpoints: {metrics['setpoints']}  out of limits: {metrics['setpoints_out_of_limits']}  "
        f"NaN: {metrics['setpoints_nan']}",
    ]
    return "\n".join(lines)
