"""The robust Moving Path Following law of Reis et al. (2019), section 3.1-3.2.

Pure functions, generic in the dimension n = 2 (planar, u = [v_f, r]) or
n = 3 (u = [v_f, p, q, r], body FRD rates). In these n-D forms every vector
is a numpy array in the frame its name says: ``_ned`` inertial, ``_body`` the
vehicle's frame, ``_t`` the target's frame.

    p_d   = p_t + R_t p_d^t                                          (3)
    e     = R^T (p + R eps - p_d)                                    (5)
    u     = Delta^+ ( -Kp e + R^T (v_t + R_t S(w_t) p_d^t)
                      + R^T R_t grad p_d^t gamma_dot - w - d_hat )    (10)/(17)
    w     = rho e / max(||e||, eps_w)                                (11)
    d_hat = R^T d_v_hat + S(d_w_hat) eps                             (9)/(18)

With ``rho = 0`` and ``d_hat = 0`` this is the nominal velocity-compensation
law (experiment 1 of the paper).

Each equation has one home here. Beside its n-D form sits ``planar_*``, the
same equation for n = 2 written out on floats: that is what every planar
vehicle runs (about 5x faster than numpy on 2-vectors), and tests check the
two agree on random cases. The planar forms take and return plain floats, a
vector as its two components (NED ``n, e``, body or target frame ``x, y``)
and a rotation ``R = [[c, -s], [s, c]]`` as ``c, s``, the cosine and sine of
its yaw (pairs instead made the whole step about 10 % slower).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import RankDeficientError
from .geometry import skew

# Delta is rank-deficient exactly when eps_1 = 0 (both n); refuse a condition
# number worse than this, which already asks for yaw rates 1e6 times the error.
_MAX_CONDITION = 1e6


def delta_matrix(epsilon_m) -> np.ndarray:
    """Delta of the error dynamics (8), so that R^T d/dt(p + R eps) = Delta u.

    n = 2: ``[[1, -e2], [0, e1]]``; n = 3: ``[[1, 0, e3, -e2], [0, -e3, 0, e1],
    [0, e2, -e1, 0]]``.
    """
    eps = np.asarray(epsilon_m, dtype=float)
    if eps.shape == (2,):
        e1, e2 = eps
        return np.array([[1.0, -e2], [0.0, e1]])
    if eps.shape == (3,):
        e1, e2, e3 = eps
        return np.array([[1.0, 0.0, e3, -e2], [0.0, -e3, 0.0, e1], [0.0, e2, -e1, 0.0]])
    raise RankDeficientError(f"epsilon_m: expected 2 or 3 components, got shape {eps.shape}")


def delta_pinv(epsilon_m) -> np.ndarray:
    """Moore-Penrose pseudo-inverse Delta^+ = Delta^T (Delta Delta^T)^-1 used in (10).

    Raises :class:`RankDeficientError` when ``epsilon`` makes Delta
    rank-deficient (``eps_1 = 0``: the controlled point sits on the body's
    lateral axis, so no forward speed or turn moves it forwards).
    """
    delta = delta_matrix(epsilon_m)
    sv = np.linalg.svd(delta, compute_uv=False)
    if sv[-1] <= 0.0 or sv[0] / sv[-1] > _MAX_CONDITION:
        raise RankDeficientError(
            f"epsilon_m={np.asarray(epsilon_m, dtype=float).tolist()}: Delta is rank-deficient "
            f"(singular values {sv.round(9).tolist()}); the first component (the point's "
            "distance ahead of the vehicle) must be non-zero"
        )
    return delta.T @ np.linalg.inv(delta @ delta.T)


def desired_position(target_pos_ned_m, R_t, path_pos_t) -> np.ndarray:
    """Virtual point in NED (3): ``p_d = p_t + R_t p_d^t``."""
    return target_pos_ned_m + R_t @ path_pos_t


def mpf_error(pos_ned_m, R, epsilon_m, pos_desired_ned_m) -> np.ndarray:
    """MPF error (5): ``e = R^T (p + R eps - p_d)``, in the body frame."""
    return R.T @ (pos_ned_m - pos_desired_ned_m) + epsilon_m


def planar_mpf_error(x, y, c, s, eps1, eps2, x_t, y_t, c_t, s_t, px, py) -> tuple[float, float]:
    """MPF error (5) with the virtual point (3), n = 2: ``e = R^T (p - p_t - R_t p^t) + eps``.

    The vehicle at ``(x, y)`` NED with yaw ``(c, s)``, the target at
    ``(x_t, y_t)`` with yaw ``(c_t, s_t)``, the path point ``p^t = (px, py)``
    in the target's frame; returns ``(e_x, e_y)`` in the body frame.
    """
    dx = x - x_t - (c_t * px - s_t * py)
    dy = y - y_t - (s_t * px + c_t * py)
    return c * dx + s * dy + eps1, -s * dx + c * dy + eps2


def sliding_term(e, rho: float, eps_w_m: float) -> np.ndarray:
    """Sliding-mode term (11): ``rho e/||e||`` outside the ball of radius eps_w, ``rho e/eps_w`` inside."""
    if rho == 0.0:
        return np.zeros_like(e)
    norm = math.sqrt(float(e @ e))
    return (rho / max(norm, eps_w_m)) * e


def planar_sliding_term(e_x, e_y, rho: float, eps_w_m: float) -> tuple[float, float]:
    """Sliding-mode term (11), n = 2: ``rho e / max(||e||, eps_w)``."""
    if rho > 0.0:
        k = rho / max(math.hypot(e_x, e_y), eps_w_m)
        return k * e_x, k * e_y
    return 0.0, 0.0


def total_disturbance(R, epsilon_m, d_v_ned_ms, d_w_rads) -> np.ndarray:
    """Total disturbance in the error dynamics, (9) and (18).

    ``d = R^T d_v + S(d_w) eps``; in the plane ``S(d_w) eps = s_eps d_w`` with
    ``s_eps = [-eps_2, eps_1]`` as printed in (9).
    """
    return R.T @ d_v_ned_ms + skew(d_w_rads) @ epsilon_m


def planar_total_disturbance(c, s, eps1, eps2, d_vn, d_ve, d_w) -> tuple[float, float]:
    """Total disturbance (9)/(18), n = 2: ``d = R^T d_v + s_eps d_w``, ``s_eps = [-eps_2, eps_1]``.

    ``d_v = (d_vn, d_ve)`` NED (m/s), ``d_w`` (rad/s); returns ``d`` in the body frame.
    """
    return c * d_vn + s * d_ve - eps2 * d_w, -s * d_vn + c * d_ve + eps1 * d_w


def feedforward(R, R_t, target_vel_ned_ms, target_rate_rads, path_pos_t, path_grad_t, gamma_dot) -> np.ndarray:
    """Target and path feed-forward of (10): ``R^T (v_t + R_t S(w_t) p^t) + R^T R_t grad p^t gamma_dot``."""
    path_vel_t = skew(target_rate_rads) @ path_pos_t + path_grad_t * gamma_dot
    return R.T @ (target_vel_ned_ms + R_t @ path_vel_t)


def planar_feedforward(c, s, c_t, s_t, v_tn, v_te, w_t, px, py, gx, gy, gamma_dot) -> tuple[float, float]:
    """Feed-forward of (10), n = 2: ``R^T (v_t + R_t (S(w_t) p^t + grad p^t gamma_dot))``.

    The target's velocity ``(v_tn, v_te)`` NED and yaw rate ``w_t``; the path
    point ``(px, py)`` and gradient ``(gx, gy)`` in the target's frame.
    """
    pvx, pvy = -w_t * py + gx * gamma_dot, w_t * px + gy * gamma_dot
    fn = v_tn + c_t * pvx - s_t * pvy
    fe = v_te + s_t * pvx + c_t * pvy
    return c * fn + s * fe, -s * fn + c * fe


def control_law(Dpinv, Kp, e, ff, w, d_hat=None) -> np.ndarray:
    """Control law (10), or (17) when ``d_hat`` is given: ``u = Delta^+ (-Kp e + ff - w - d_hat)``."""
    v = -(Kp @ e) + ff - w
    if d_hat is not None:
        v = v - d_hat
    return Dpinv @ v


def planar_control_law(kp_x, kp_y, e_x, e_y, ff_x, ff_y, w_x, w_y, d_x, d_y, eps1, eps2) -> tuple[float, float]:
    """Control law (10), or (17) with ``d_hat``, n = 2: ``(v_f, r) = Delta^-1 (-Kp e + ff - w - d_hat)``.

    ``Kp = diag(kp_x, kp_y)``, ``d_hat = (d_x, d_y)`` (zeros for (10));
    ``Delta = [[1, -eps_2], [0, eps_1]]`` is inverted in closed form
    (``eps_1 != 0``, which :func:`delta_pinv` checks on the config).
    """
    vx = -kp_x * e_x + ff_x - w_x - d_x
    vy = -kp_y * e_y + ff_y - w_y - d_y
    r = vy / eps1
    return vx + eps2 * r, r


def lyapunov(e) -> float:
    """``V(e) = e^T e / 2``, the Lyapunov function of Theorems 1 and 2."""
    return 0.5 * float(e @ e)
