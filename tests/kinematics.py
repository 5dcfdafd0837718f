"""Ideal kinematics (1) for tests: no inner-loop lag, no saturation, exact over a step."""

from __future__ import annotations

import math

import numpy as np

from mpf_outer.geometry import so3_exp


def step2(pos, yaw, v_f, r, dt, d_v=(0.0, 0.0), d_w=0.0):
    """Exact integration of (1) in the plane for constant v_f, r, d_v, d_w over dt."""
    w = r + d_w
    if abs(w) < 1e-9:
        dn, de = v_f * dt * math.cos(yaw), v_f * dt * math.sin(yaw)
    else:
        dn = v_f / w * (math.sin(yaw + w * dt) - math.sin(yaw))
        de = -v_f / w * (math.cos(yaw + w * dt) - math.cos(yaw))
    return np.array([pos[0] + dn + d_v[0] * dt, pos[1] + de + d_v[1] * dt]), yaw + w * dt


def step3(pos, R, v_f, rates, dt, d_v=(0.0, 0.0, 0.0), n_sub=10):
    """(1) in 3D with sub-steps: midpoint position, exponential-map attitude."""
    h = dt / n_sub
    pos = np.array(pos, dtype=float)
    for _ in range(n_sub):
        R_next = R @ so3_exp(np.asarray(rates) * h)
        pos = pos + 0.5 * (R[:, 0] + R_next[:, 0]) * v_f * h + np.asarray(d_v) * h
        R = R_next
    return pos, R
