"""Feasibility of a scenario before it runs: what each vehicle's path will ask of it, against its
limits (mpf_outer.design.path_demand over the target's own motion and the current).

The target is stepped through the whole mission at 1 s (its model is cheap and deterministic),
so a speed schedule, a turn or a recorded track's fastest stretch is in the worst case; the
current is taken at its strongest over the mission, at the target's position, flowing against
the vehicle (the worst direction)."""

from __future__ import annotations

import math

import numpy as np

from mpf_outer.design import FeasibilityReport, path_demand


def _target_motion(sc, dt_s: float = 1.0):
    """``(t, v_body (K, 2), yaw rate (K,), strongest current m/s)`` over the mission."""
    tgt = sc.target
    s = tgt.initial(0.0) if _takes_t0(tgt) else tgt.initial()
    t, vb, w, cur = [], [], [], 0.0
    for _ in range(int(math.ceil(sc.duration_s / dt_s)) + 1):
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        vn, ve = float(s.vel_ned_ms[0]), float(s.vel_ned_ms[1])
        t.append(s.t)
        vb.append((c * vn + sn * ve, -sn * vn + c * ve))          # R_t^T v_t
        w.append(float(s.yaw_rate_rads))
        pos = np.asarray(s.pos_ned_m, dtype=float)[:2]
        cur = max(cur, float(np.linalg.norm(sc.current.velocity_ned(s.t, pos)[:2])))
        s = tgt.step(s, dt_s)
    return np.array(t), np.array(vb), np.array(w), cur


def _takes_t0(tgt) -> bool:
    import inspect
    try:
        return len(inspect.signature(tgt.initial).parameters) > 0
    except (TypeError, ValueError):
        return False


def feasibility(sc) -> list[FeasibilityReport]:
    """One :class:`FeasibilityReport` per vehicle of a planar scenario with a target model (none
    for a 3D one, or for an ``external`` target, whose motion is not known before the run)."""
    if sc.dim != 2 or sc.target is None:
        return []
    t, vb, w, cur = _target_motion(sc)
    out = []
    for v in sc.vehicles:
        lim = v.controller.limits
        rc = v.controller.rotation_correction
        formation = [u.path for u in sc.vehicles] if rc in ("formation", "feasible") else None
        out.append(path_demand(v.path, v.controller.vd_ms, t, vb, w, cur, lim.speed_max_ms, lim.rate_max_rads,
                               vehicle_id=v.id, formation_paths=formation, feasible=rc == "feasible"))
    return out


def feasibility_lines(sc) -> list[str]:
    """What to print before a run: each vehicle that will saturate, with the numbers; else one line."""
    reports = feasibility(sc)
    if not reports:
        return []
    bad = [r for r in reports if not (r.speed_ok and r.rate_ok)]
    if bad:
        slows = all(v.controller.adaptive_speed for v in sc.vehicles)
        then = ("the formation slows for it there (adaptive_speed)" if slows else
                "it falls behind there; [controller] adaptive_speed = true slows the formation for it")
        return [f"{r.describe()} (saturated at moments: {then})" for r in bad]
    worst = max(reports, key=lambda r: r.speed_needed_ms / r.speed_max_ms)
    held = ("; its progress is held back there to keep it so (rotation_correction = feasible)"
            if worst.speed_needed_ms >= worst.speed_max_ms * (1.0 - 1e-6)
            and sc.vehicles[reports.index(worst)].controller.rotation_correction == "feasible" else "")
    return [f"every vehicle within its limits (worst: {worst.describe()}{held})"]
