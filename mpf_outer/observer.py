"""Disturbance observers (15) and (16) of section 3.2.

    p_hat_dot   = R v + d_v_hat + K1 (p - p_hat)        d_v_hat_dot = K2 (p - p_hat)        (15)
    psi_hat_dot = r + d_w_hat + k_w1 (psi - psi_hat)     d_w_hat_dot = k_w2 (psi - psi_hat)  (16)

With diagonal gains (the paper's and the authors' choice) each axis of (15),
and (16), is the same second-order linear system in x = [y_hat, d_hat]:

    x_dot = A x + b,   A = [[-k1, 1], [-k2, 0]],   b = [f + k1 y, k2 y]

with y the measured coordinate and f the known rate (R v, or r). Between two
control instants it is integrated *exactly* for a measurement that moves linearly between the two
pose samples bounding the step (first-order hold) and the command applied over
it held (see :class:`SecondOrderAxis`). The scheme has no bias for a vehicle at
constant velocity and is stable for any dt and any k1, k2 > 0
(|eig Phi| = |exp(eig(A) dt)| < 1). The rate R v uses the heading midway
through the step (the chord of the arc the vehicle drove).

The observer starts at the first measured pose with zero disturbance, not at
the origin, so it does not begin with a huge innovation.

In 3D the translational observer (15) holds as written (n = 3). The paper gives
(16) for the planar angle only; for n = 3 we use its direct analogue on SO(3)
(ours): R_hat_dot = R_hat S(w + d_w_hat + k_w1 s), d_w_hat_dot = k_w2 s, with
s = vee(skew part of R_hat^T R), which reduces to (16) for rotation about one
axis.

Gains are the authors' own code's (K1 = diag(2, 2), K2 = diag(1, 1),
k_w1 = 2, k_w2 = 1): each axis has the double pole s = -1 (critically damped),
settling in about 5 s: much faster than the 157 s lap around the target, much
slower than the 0.1 s control period.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .geometry import rot2, so3_exp, wrap_pi


CLOSED_FORM_MIN = 1e-3    # slowest pole x dt below this: the 6 x 6 matrix exponential (SecondOrderAxis._matrices)


class SecondOrderAxis:
    """Exact discretisation of one axis, x = [y_hat, d_hat].

    The measurement y is taken as moving linearly between the two samples
    that bound the step (first-order hold) and the known rate f as held, so a
    vehicle moving at constant velocity is followed with no discretisation
    bias at all: with u(tau) = u0 + (u1 - u0) tau/dt,
    x(dt) = Phi x0 + Gamma u0 + Lambda (u1 - u0)/dt, where Phi, Gamma, Lambda
    are blocks of expm([[A, I, 0], [0, 0, I], [0, 0, 0]] dt).

    Those blocks in closed form (:meth:`_matrices`, tested against ``scipy.linalg.expm``): a
    node's step lengths are all different (its law runs at each pose's predicted act time), and
    a 6 x 6 matrix exponential per axis per step was a third of a hundred nodes' CPU.
    """

    def __init__(self, k1: float, k2: float):
        if not (k1 > 0.0 and k2 > 0.0):
            raise ValueError(f"observer gains must be > 0, got k1={k1}, k2={k2}")
        self.k1, self.k2 = float(k1), float(k2)
        self._dt = None
        self._m = None

    def _matrices(self, dt: float):
        """(Phi, Gamma, Lambda) over ``dt``, row by row, for A = [[-k1, 1], [-k2, 0]]:

        Phi = e^(s dt) (C I + S (A - s I)) with s = -k1 / 2, q^2 = k1^2 / 4 - k2, C = cosh(q dt) and
        S = sinh(q dt) / q (cos and sin for q^2 < 0, their series where q dt is small, so the
        repeated root of the default gains is no special case); then, A being invertible (det k2),
        Gamma = int_0^dt e^(A t) dt = A^-1 (Phi - I) and dt Lambda = int_0^dt e^(A t) (dt - t) dt
        = A^-1 (Gamma - dt I) (integrate A e^(A t) (dt - t) by parts). Each block agrees with the
        matrix exponential's to 1e-9 of its size; a step much shorter than the slowest pole's time
        constant (the two divisions by k2 would lose more) takes the matrix exponential."""
        k1, k2 = self.k1, self.k2
        if k2 / max(k1, math.sqrt(k2)) * dt < CLOSED_FORM_MIN:     # (about the slowest pole's rate x dt)
            return self._matrices_expm(dt)
        s, q2 = -0.5 * k1, 0.25 * k1 * k1 - k2
        x = q2 * dt * dt
        if abs(x) < 1e-4:
            c = 1.0 + x * (0.5 + x * (1.0 / 24.0 + x / 720.0))
            sq = dt * (1.0 + x * (1.0 / 6.0 + x * (1.0 / 120.0 + x / 5040.0)))
        elif x > 0.0:
            q = math.sqrt(q2)
            c, sq = math.cosh(q * dt), math.sinh(q * dt) / q
        else:
            w = math.sqrt(-q2)
            c, sq = math.cos(w * dt), math.sin(w * dt) / w
        e = math.exp(s * dt)
        p00, p01, p10, p11 = e * (c + sq * s), e * sq, -e * k2 * sq, e * (c - sq * s)   # A - s I = [[s, 1], [-k2, -s]]
        # A^-1 = [[0, -1], [k2, -k1]] / k2
        g00, g01 = -p10 / k2, -(p11 - 1.0) / k2
        g10, g11 = (k2 * (p00 - 1.0) - k1 * p10) / k2, (k2 * p01 - k1 * (p11 - 1.0)) / k2
        h00, h01, h10, h11 = g00 - dt, g01, g10, g11 - dt
        l00, l01 = -h10 / k2 / dt, -h11 / k2 / dt
        l10, l11 = (k2 * h00 - k1 * h10) / k2 / dt, (k2 * h01 - k1 * h11) / k2 / dt
        m = (p00, p01, p10, p11, g00, g01, g10, g11, l00, l01, l10, l11)
        self._m, self._dt = m, dt
        return m

    def _matrices_expm(self, dt: float):
        """The same blocks from the 6 x 6 matrix exponential: for a step so short against the observer's
        slowest pole that the closed form's two divisions by k2 would lose digits (Gamma - dt I is O(dt^2))."""
        M = np.zeros((6, 6))
        M[:2, :2] = [[-self.k1, 1.0], [-self.k2, 0.0]]
        M[:2, 2:4] = np.eye(2)
        M[2:4, 4:6] = np.eye(2)
        E = expm(M * dt)
        m = tuple(float(v) for v in (*E[:2, :2].ravel(), *E[:2, 2:4].ravel(), *(E[:2, 4:6] / dt).ravel()))
        self._m, self._dt = m, dt
        return m

    def step(self, y_hat: float, d_hat: float, y0: float, y1: float, rate: float, dt: float) -> tuple[float, float]:
        """Advance over dt with the measurement going from y0 to y1 and the known rate held."""
        # (the same dt as the last step, to the bit, is the common case: no tolerance test then)
        m = self._m if dt == self._dt else self._matrices(dt)
        p00, p01, p10, p11, g00, g01, g10, g11, l00, l01, l10, l11 = m
        u0, u1 = rate + self.k1 * y0, self.k2 * y0           # b at the start of the step
        du0, du1 = self.k1 * (y1 - y0), self.k2 * (y1 - y0)  # and its change over the step
        return (p00 * y_hat + p01 * d_hat + g00 * u0 + g01 * u1 + l00 * du0 + l01 * du1,
                p10 * y_hat + p11 * d_hat + g10 * u0 + g11 * u1 + l10 * du0 + l11 * du1)


def _vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


class DisturbanceObserver:
    """Observers (15)-(16) for one vehicle.

    ``d_v`` (NED, m/s) and ``d_w`` (rad/s; 1 value in 2D, 3 body rates in 3D)
    are the estimates used in (18); ``pos_hat`` and ``yaw_hat`` the observer's
    own pose.
    """

    def __init__(self, dim: int, k1, k2, k_w1: float, k_w2: float):
        if dim not in (2, 3):
            raise ValueError("dim must be 2 or 3")
        k1 = np.broadcast_to(np.asarray(k1, dtype=float), (dim,))
        k2 = np.broadcast_to(np.asarray(k2, dtype=float), (dim,))
        self.dim = dim
        self._axes = [SecondOrderAxis(a, b) for a, b in zip(k1, k2)]
        self._yaw_axis = SecondOrderAxis(k_w1, k_w2)
        self.k_w1, self.k_w2 = float(k_w1), float(k_w2)
        self.reset()

    # -- state ---------------------------------------------------------------
    def reset(self) -> None:
        self.initialised = False
        self.pos_hat = [0.0] * self.dim
        self.d_v = [0.0] * self.dim
        self.yaw_hat = 0.0
        self.R_hat = np.eye(self.dim)
        self.d_w = [0.0] * (1 if self.dim == 2 else 3)
        self._last_pos = None
        self._last_R = None   # 3D: the last pose's rotation
        self._last_yaw = 0.0  # 2D: the last pose's heading (the planar step keeps no rotation)

    @property
    def d_v_ned_ms(self) -> np.ndarray:
        return np.array(self.d_v)

    @property
    def d_w_rads(self) -> np.ndarray:
        return np.array(self.d_w)

    def initialise(self, pos_ned_m, R) -> None:
        """Start at the first measured pose with zero disturbance estimates."""
        self.reset()
        self.pos_hat = [float(x) for x in pos_ned_m]
        self.R_hat = np.array(R, dtype=float)
        self.yaw_hat = math.atan2(R[1][0], R[0][0])
        self._last_pos = list(self.pos_hat)
        self._last_R = self.R_hat.copy()
        self._last_yaw = self.yaw_hat
        self.initialised = True

    # -- integration ---------------------------------------------------------
    def update(self, pos_ned_m, R, applied_speed_ms: float, applied_rates_rads, dt: float) -> None:
        """Propagate over the step of length ``dt`` that ends at the pose (pos, R).

        ``applied_speed_ms`` and ``applied_rates_rads`` are the commands that
        were actually applied over that step (after the turning manoeuvre and
        saturation), the ``v`` and ``w`` of (15)-(16).
        """
        if self.dim == 2:
            rate = applied_rates_rads[0] if hasattr(applied_rates_rads, "__len__") else applied_rates_rads
            x, y = (float(v) for v in pos_ned_m)
            self.update_planar(x, y, math.atan2(float(R[1][0]), float(R[0][0])), applied_speed_ms, float(rate), dt)
            return
        if not self.initialised:
            self.initialise(pos_ned_m, R)
            return
        if dt <= 0.0:
            return
        pos = [float(x) for x in pos_ned_m]
        last = self._last_pos
        Rv = tuple((0.5 * (np.asarray(R)[:, 0] + self._last_R[:, 0]) * applied_speed_ms).tolist())
        # (15), axis by axis, the measurement moving linearly over the step.
        for i, axis in enumerate(self._axes):
            self.pos_hat[i], self.d_v[i] = axis.step(self.pos_hat[i], self.d_v[i], last[i], pos[i], Rv[i], dt)
        self._update_attitude(np.asarray(R, dtype=float), np.asarray(applied_rates_rads, dtype=float), dt)
        self._last_pos = pos
        self._last_R = np.array(R, dtype=float)

    def update_planar(self, x: float, y: float, yaw_rad: float, applied_speed_ms: float, applied_rate_rads: float,
                      dt: float) -> None:
        """:meth:`update` for n = 2 on floats (what the planar control step calls): the pose
        ``(x, y)`` NED with heading ``yaw_rad``, the applied speed and yaw rate."""
        if not self.initialised:
            self.initialise((x, y), rot2(yaw_rad))
            self.yaw_hat = self._last_yaw = yaw_rad  # the heading as given, not atan2 of rot2's
            return
        if dt <= 0.0:
            return
        yaw_prev = self._last_yaw  # = atan2 of the last pose's R, computed when it came
        yaw_now = yaw_rad
        yaw_mid = yaw_prev + 0.5 * wrap_pi(yaw_now - yaw_prev)
        v = applied_speed_ms
        ax, ay = self._axes
        last_x, last_y = self._last_pos
        # (15), axis by axis, the measurement moving linearly over the step; R v at the mid-step heading.
        self.pos_hat[0], self.d_v[0] = ax.step(self.pos_hat[0], self.d_v[0], last_x, x, math.cos(yaw_mid) * v, dt)
        self.pos_hat[1], self.d_v[1] = ay.step(self.pos_hat[1], self.d_v[1], last_y, y, math.sin(yaw_mid) * v, dt)
        # (16) with the innovation wrapped: re-base the measurements next to psi_hat.
        psi0 = self.yaw_hat + wrap_pi(yaw_prev - self.yaw_hat)
        psi1 = psi0 + wrap_pi(yaw_now - yaw_prev)
        yaw_hat, d_w = self._yaw_axis.step(self.yaw_hat, self.d_w[0], psi0, psi1, applied_rate_rads, dt)
        self.yaw_hat, self.d_w = wrap_pi(yaw_hat), [d_w]
        self._last_pos = [x, y]
        self._last_yaw = yaw_now  # (in 2D the yaw stands for _last_R, which stays the first pose's)

    def _update_attitude(self, R: np.ndarray, rates: np.ndarray, dt: float) -> None:
        # SO(3) analogue of (16) (ours), explicit in s over the step.
        E = self.R_hat.T @ R
        s = _vee(0.5 * (E - E.T))
        d_w = np.array(self.d_w)
        self.R_hat = self.R_hat @ so3_exp((rates + d_w + self.k_w1 * s) * dt)
        self.d_w = (d_w + self.k_w2 * s * dt).tolist()
