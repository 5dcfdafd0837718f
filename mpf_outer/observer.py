"""Disturbance observers (15) and (16) of section 3.2.

    p_hat_dot   = R v + d_v_hat + K1 (p - p_hat)        d_v_hat_dot = K2 (p - p_hat)        (15)
    psi_hat_dot = r + d_w_hat + k_w1 (psi - psi_hat)     d_w_hat_dot = k_w2 (psi - psi_hat)  (16)

Both are linear in their own state, so between two control instants they are
integrated *exactly*: the state x = [p_hat, d_v_hat] obeys x_dot = A x + b with
A = [[-K1, I], [-K2, 0]] and an input b held over the step (zero-order hold),
x+ = Phi x + Gamma b with [[Phi, Gamma], [0, I]] = expm([[A, I], [0, 0]] dt)
(Van Loan). The held input uses the midpoint of the two pose measurements that
bound the step and the command that was applied over it, which makes the scheme
second-order accurate in dt and unconditionally stable for any K1, K2 > 0.

The observer starts at the first measured pose with zero disturbance, not at
the origin, so it does not begin with a huge innovation.

In 3D the translational observer (15) holds as written (n = 3). The paper gives
(16) for the planar angle only; for n = 3 we use its direct analogue on SO(3)
(ours): R_hat_dot = R_hat S(w + d_w_hat + k_w1 s), d_w_hat_dot = k_w2 s, with
s = vee(skew part of R_hat^T R), which reduces to (16) for rotations about one
axis.

Gains are the authors' own code's (K1 = diag(2, 2), K2 = diag(1, 1),
k_w1 = 2, k_w2 = 1): each observer is a critically damped-ish second-order
filter (poles at -1 +- 0 for k1 = 2, k2 = 1), settling in about 5 s, much faster
than the 157 s lap around the target and slower than the 0.1 s control period.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .geometry import so3_exp, wrap_pi


def _vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


class _ExactLinear:
    """Exact ZOH discretisation of x_dot = A x + b, cached per dt."""

    def __init__(self, A: np.ndarray):
        self.A = A
        self._dt = None
        self._phi = self._gamma = None

    def matrices(self, dt: float):
        if dt != self._dt:
            n = self.A.shape[0]
            M = np.zeros((2 * n, 2 * n))
            M[:n, :n] = self.A
            M[:n, n:] = np.eye(n)
            E = expm(M * dt)
            self._phi, self._gamma, self._dt = E[:n, :n], E[:n, n:], dt
        return self._phi, self._gamma


class DisturbanceObserver:
    """Observers (15)-(16) for one vehicle; ``d_v_ned_ms`` and ``d_w_rads`` are the estimates used in (18)."""

    def __init__(self, dim: int, K1, K2, k_w1: float, k_w2: float):
        self.dim = dim
        K1 = np.asarray(K1, dtype=float)
        K2 = np.asarray(K2, dtype=float)
        I = np.eye(dim)
        A = np.block([[-K1, I], [-K2, np.zeros((dim, dim))]])
        self._K1, self._K2 = K1, K2
        self._trans = _ExactLinear(A)
        self._rot = _ExactLinear(np.array([[-k_w1, 1.0], [-k_w2, 0.0]]))
        self.k_w1, self.k_w2 = float(k_w1), float(k_w2)
        self.reset()

    # -- state ---------------------------------------------------------------
    def reset(self) -> None:
        self.initialised = False
        self.pos_hat_ned_m = np.zeros(self.dim)
        self.d_v_ned_ms = np.zeros(self.dim)
        self.yaw_hat_rad = 0.0
        self.R_hat = np.eye(self.dim)
        self.d_w_rads = np.zeros(1 if self.dim == 2 else 3)
        self._last_pos = None
        self._last_R = None

    def initialise(self, pos_ned_m, R) -> None:
        """Start at the first measured pose with zero disturbance estimates."""
        self.pos_hat_ned_m = np.array(pos_ned_m, dtype=float)
        self.R_hat = np.array(R, dtype=float)
        self.yaw_hat_rad = math.atan2(R[1, 0], R[0, 0])
        self.d_v_ned_ms = np.zeros(self.dim)
        self.d_w_rads = np.zeros(1 if self.dim == 2 else 3)
        self._last_pos = self.pos_hat_ned_m.copy()
        self._last_R = self.R_hat.copy()
        self.initialised = True

    # -- integration ---------------------------------------------------------
    def update(self, pos_ned_m, R, applied_speed_ms: float, applied_rates_rads, dt: float) -> None:
        """Propagate over the step of length ``dt`` that ends at the pose (pos, R).

        ``applied_speed_ms`` and ``applied_rates_rads`` are the commands that
        were actually applied over that step (after the turning manoeuvre and
        saturation), the ``v`` and ``w`` of (15)-(16).
        """
        if not self.initialised:
            self.initialise(pos_ned_m, R)
            return
        if dt <= 0.0:
            return
        pos = np.asarray(pos_ned_m, dtype=float)
        # Midpoint of the measurements bounding the step (held input).
        pos_mid = 0.5 * (pos + self._last_pos)
        if self.dim == 2:
            yaw_prev = math.atan2(self._last_R[1, 0], self._last_R[0, 0])
            yaw_now = math.atan2(R[1, 0], R[0, 0])
            yaw_mid = yaw_prev + 0.5 * wrap_pi(yaw_now - yaw_prev)
            c, s = math.cos(yaw_mid), math.sin(yaw_mid)
            Rv = np.array([c * applied_speed_ms, s * applied_speed_ms])
        else:
            Rv = 0.5 * (R[:, 0] + self._last_R[:, 0]) * applied_speed_ms
        # (15): x = [p_hat, d_v_hat], b = [R v + K1 p, K2 p]
        phi, gam = self._trans.matrices(dt)
        x = np.concatenate((self.pos_hat_ned_m, self.d_v_ned_ms))
        b = np.concatenate((Rv + self._K1 @ pos_mid, self._K2 @ pos_mid))
        x = phi @ x + gam @ b
        self.pos_hat_ned_m, self.d_v_ned_ms = x[: self.dim], x[self.dim :]
        rates = np.atleast_1d(np.asarray(applied_rates_rads, dtype=float))
        if self.dim == 2:
            self._update_yaw(yaw_mid, float(rates[0]), dt)
        else:
            self._update_attitude(np.asarray(R, dtype=float), rates, dt)
        self._last_pos = pos.copy()
        self._last_R = np.array(R, dtype=float)

    def _update_yaw(self, yaw_meas_rad: float, yaw_rate_rads: float, dt: float) -> None:
        # (16) with the innovation wrapped: re-base the measurement next to psi_hat.
        psi = self.yaw_hat_rad + wrap_pi(yaw_meas_rad - self.yaw_hat_rad)
        phi, gam = self._rot.matrices(dt)
        x = np.array([self.yaw_hat_rad, self.d_w_rads[0]])
        b = np.array([yaw_rate_rads + self.k_w1 * psi, self.k_w2 * psi])
        x = phi @ x + gam @ b
        self.yaw_hat_rad = wrap_pi(x[0])
        self.d_w_rads = np.array([x[1]])

    def _update_attitude(self, R: np.ndarray, rates: np.ndarray, dt: float) -> None:
        # SO(3) analogue of (16) (ours), explicit in s over the step.
        E = self.R_hat.T @ R
        s = _vee(0.5 * (E - E.T))
        self.R_hat = self.R_hat @ so3_exp((rates + self.d_w_rads + self.k_w1 * s) * dt)
        self.d_w_rads = self.d_w_rads + self.k_w2 * s * dt
