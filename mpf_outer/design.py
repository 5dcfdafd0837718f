"""Gain design: what the theorems ask of rho, and what the consensus can deliver.

* :func:`rho_bound` is the right-hand side of (12) (Theorem 1, sliding term
  alone) or of (19) (Theorem 2, with the observer: the same formula, fed the
  bounds of the observer's *estimation errors* instead of the disturbances).
  The sea trials of section 4.2.2 knowingly run below (12), which is the
  paper's argument for the observer; this helper reports the shortfall, it does
  not hide or "fix" it.
* :func:`ultimate_bound` is the radius mu of the ball the error reaches
  (proof of Theorem 1), given the actual ||D|| and rho; :func:`steady_state_error`
  the closed-form equilibrium in a constant disturbance, bound met or not.
* :func:`path_demand` is the feasibility check (ours): the worst speed through the water and
  turn rate a path round a moving, turning target asks of a vehicle in a current, against its
  limits (``mpf-fleet sim`` and ``run`` print it before they start).
* :func:`consensus_report` gives the convergence rate ``k_c lambda_2(L)`` of
  (25) and the largest ``k_c`` the sampled consensus stands (:func:`consensus_gain_limit`,
  ours; the paper's analysis is continuous-time), and warns above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import coordination as coord


@dataclass(frozen=True)
class RhoBound:
    """Terms of (12)/(19) and the verdict for a chosen rho."""

    d_v_term: float  # ||d_v|| (or ||d_v - d_v_hat||)
    d_w_term: float  # |d_w| ||eps||
    v_t_term: float  # ||v_t - v_t_hat||
    w_t_term: float  # ||(w_t - w_t_hat) x p^t||, with max ||p^t||
    rho_ms: float

    @property
    def required_ms(self) -> float:
        return self.d_v_term + self.d_w_term + self.v_t_term + self.w_t_term

    @property
    def satisfied(self) -> bool:
        return self.rho_ms >= self.required_ms

    def describe(self, equation: str = "(12)") -> str:
        verdict = "meets" if self.satisfied else "VIOLATES"
        return (
            f"rho = {self.rho_ms:.3f} m/s {verdict} bound {equation}: needs >= {self.required_ms:.3f} m/s "
            f"(current {self.d_v_term:.3f} + yaw disturbance {self.d_w_term:.3f} "
            f"+ target velocity error {self.v_t_term:.3f} + target rate error {self.w_t_term:.3f})"
        )


def rho_bound(
    rho_ms: float,
    epsilon_m,
    d_v_max_ms: float,
    d_w_max_rads: float,
    v_t_err_max_ms: float,
    w_t_err_max_rads: float,
    path_radius_max_m: float,
) -> RhoBound:
    """Lower bound on rho from (12) (or (19) with estimation-error bounds).

    ``rho >= ||d_v|| + |d_w| ||eps|| + ||v_t_err|| + ||w_t_err x p^t||``; in the
    plane ``||w x p|| = |w| ||p||``, and in 3D ``||w x p|| <= ||w|| ||p||``, so
    the last term uses ``max ||p^t(gamma)||`` over the path.
    """
    eps_norm = float(np.linalg.norm(np.asarray(epsilon_m, dtype=float)))
    return RhoBound(
        d_v_term=float(d_v_max_ms),
        d_w_term=float(d_w_max_rads) * eps_norm,
        v_t_term=float(v_t_err_max_ms),
        w_t_term=float(w_t_err_max_rads) * float(path_radius_max_m),
        rho_ms=float(rho_ms),
    )


def ultimate_bound(D_norm_ms: float, rho_ms: float, eps_w_m: float, kp_min: float, theta: float = 0.5) -> float:
    """Radius mu of the ball of Theorem 1: ``mu = ||D|| eps_w / (lambda_min(Kp) theta eps_w + rho)``.

    Valid when rho satisfies (12), i.e. ``rho >= ||D||`` (then ``mu <= eps_w``).
    """
    if not 0.0 < theta < 1.0:
        raise ValueError("theta must be in (0, 1)")
    if rho_ms < D_norm_ms:
        raise ValueError(f"rho = {rho_ms} < ||D|| = {D_norm_ms}: (12) does not hold, Theorem 1 gives no ball")
    return D_norm_ms * eps_w_m / (kp_min * theta * eps_w_m + rho_ms)


def steady_state_error(D_norm_ms: float, rho_ms: float, eps_w_m: float, kp: float) -> float:
    """Closed-form equilibrium ``||e||`` of (14) for a constant D and ``Kp = kp I``.

    ``e_dot = -kp e - w(e) + D = 0`` with w from (11): inside the ball the
    sliding term is the extra gain ``rho/eps_w``, outside it is the constant
    ``rho``. So ``||e|| = ||D|| / (kp + rho/eps_w)`` when that is below eps_w,
    else ``(||D|| - rho) / kp``. This is what the nominal law (rho = 0) and the
    sliding-mode law settle to in a constant current; with a converged observer
    ``D`` is the estimation error and ``||e|| -> 0``.
    """
    inside = D_norm_ms / (kp + rho_ms / eps_w_m)
    if inside <= eps_w_m:
        return inside
    return max(D_norm_ms - rho_ms, 0.0) / kp


@dataclass(frozen=True)
class ConsensusReport:
    lambda_2: float
    lambda_max: float
    k_c: float
    message_period_s: float
    k_c_max: float = math.inf

    @property
    def rate_per_s(self) -> float:
        """Convergence rate of the disagreement in (25), ``k_c lambda_2(L)``."""
        return self.k_c * self.lambda_2

    @property
    def sampled_gain(self) -> float:
        return self.k_c * self.lambda_max * self.message_period_s

    @property
    def connected(self) -> bool:
        return self.lambda_2 > 1e-9

    @property
    def warnings(self) -> list[str]:
        out = []
        if not self.connected:
            out.append("communication graph is not connected (lambda_2 = 0): the formation cannot agree")
        if self.k_c >= self.k_c_max:
            out.append(
                f"k_c = {self.k_c:g} >= {self.k_c_max:.3g}, the most the consensus stands with messages every "
                f"{self.message_period_s:g} s: the path variables will oscillate apart; lower k_c or send more often"
            )
        elif self.k_c >= 0.5 * self.k_c_max:
            out.append(
                f"k_c = {self.k_c:g} is more than half of {self.k_c_max:.3g}, the most the consensus stands with "
                f"messages every {self.message_period_s:g} s: little margin for lost or late messages"
            )
        return out

    def describe(self) -> str:
        s = (
            f"consensus rate k_c*lambda_2 = {self.rate_per_s:.3f} 1/s (time constant "
            f"{(1.0 / self.rate_per_s if self.rate_per_s > 0 else float('inf')):.1f} s), "
            f"k_c*lambda_max*T_msg = {self.sampled_gain:.2f}, stable up to k_c = {self.k_c_max:.3g}"
        )
        return "; ".join([s, *self.warnings])


def consensus_report(L, k_c: float, message_period_s: float) -> ConsensusReport:
    """Eigenvalues of the Laplacian ``L`` and what they mean for (24)-(25)."""
    eig = np.sort(np.linalg.eigvalsh(np.asarray(L, dtype=float)))
    lam2 = float(eig[1]) if eig.size > 1 else 0.0
    k_max = consensus_gain_limit(L, message_period_s) if lam2 > 1e-9 else math.inf
    return ConsensusReport(lambda_2=lam2, lambda_max=float(eig[-1]), k_c=float(k_c),
                           message_period_s=float(message_period_s), k_c_max=k_max)


def sampled_consensus_map(L, k_c: float, period_s: float) -> np.ndarray:
    """The consensus (24) over one message period, as the nodes run it (ours): ``(gamma, r)`` at one
    send to the next, ``r`` the rate each vehicle sends with its path variable.

    Between messages each vehicle integrates ``gamma_dot_i = -k_c (d_i gamma_i - sum_j gamma_hat_j)``
    (the drive v_d and the corrections are common or external, left out) on its own gamma, while
    :class:`~mpf_outer.coordination.NeighbourTable` carries each neighbour's last value forward at
    the rate it sent, ``gamma_hat_j = gamma_j(t_k) + r_j(t_k) tau``. All send together, lose
    nothing and are heard at once: the worst timing (staggered sends stood more than twice the
    gain in simulation; a lost message doubles one horizon). With ``D``, ``A`` the degree and
    adjacency of ``L``, the augmented flow ``y = (gamma, gamma_k, tau r_k, r_k)``::

        y_dot = [[-k D, k A, k A, 0], [0, 0, 0, 0], [0, 0, 0, I], [0, 0, 0, 0]] y

    is exact, so ``gamma_{k+1} = Phi[0] y(0)`` with ``Phi = expm(G T)``, and the rate sent next is
    ``r_{k+1} = -k D gamma_{k+1} + k A (gamma_k + T r_k)``. Returns the 2N x 2N matrix."""
    from scipy.linalg import expm

    L = np.asarray(L, dtype=float)
    n = L.shape[0]
    D = np.diag(np.diag(L))
    A = D - L
    k, T = float(k_c), float(period_s)
    Z, I = np.zeros((n, n)), np.eye(n)
    G = np.block([[-k * D, k * A, k * A, Z], [Z, Z, Z, Z], [Z, Z, Z, I], [Z, Z, Z, Z]])
    Phi = expm(G * T)[:n]
    g_next = np.hstack([Phi[:, :n] + Phi[:, n:2 * n], Phi[:, 3 * n:]])        # of (gamma_k, r_k)
    r_next = -k * D @ g_next + k * np.hstack([A, T * A])
    return np.vstack([g_next, r_next])


def consensus_gain_limit(L, period_s: float) -> float:
    """The largest ``k_c`` for which :func:`sampled_consensus_map` is stable: every eigenvalue but the
    agreement's (1: all path variables equal, at rest) inside the unit circle. Found on a
    logarithmic grid and refined by bisection; inf when nothing up to 100 / lambda_max fails."""
    L = np.asarray(L, dtype=float)
    lam_max = float(np.linalg.eigvalsh(L)[-1])
    if lam_max <= 0.0:
        return math.inf

    def stable(k: float) -> bool:
        ev = np.linalg.eigvals(sampled_consensus_map(L, k, period_s))
        ev = np.delete(ev, int(np.argmin(np.abs(ev - 1.0))))          # the agreement
        return bool(np.all(np.abs(ev) < 1.0 - 1e-12))

    grid = np.geomspace(1e-3, 100.0, 60) / (lam_max * period_s)
    prev = None
    for k in grid:
        if not stable(float(k)):
            lo, hi = (prev if prev is not None else 0.0), float(k)
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if stable(mid) else (lo, mid)
            return lo
        prev = float(k)
    return math.inf


# -- feasibility: what the law will ask of each vehicle (ours: issue 11) -----------------------

@dataclass(frozen=True)
class FeasibilityReport:
    """The worst speed through the water and turn rate a vehicle's path asks, against its limits.

    From :func:`path_demand`; ``at_*`` say where and when the worst speed is asked."""

    vehicle_id: object
    speed_needed_ms: float
    speed_max_ms: float
    rate_needed_rads: float
    rate_max_rads: float
    at_gamma_m: float
    at_t_s: float
    at_radius_m: float
    target_speed_ms: float
    target_rate_rads: float
    current_ms: float
    path_kind: str = "path"

    @property
    def speed_ok(self) -> bool:          # (a projected gamma_dot lands on the limit, to rounding)
        return self.speed_needed_ms <= self.speed_max_ms * (1.0 + 1e-9)

    @property
    def rate_ok(self) -> bool:
        return self.rate_needed_rads <= self.rate_max_rads

    def describe(self) -> str:
        where = (f"at gamma = {self.at_gamma_m:.0f} m of its {self.path_kind}, {self.at_radius_m:.0f} m from the "
                 f"target, at t = {self.at_t_s:.0f} s with the target at {self.target_speed_ms:.2f} m/s turning "
                 f"{math.degrees(self.target_rate_rads):.1f} deg/s and a {self.current_ms:.2f} m/s current against it")
        parts = []
        if not self.speed_ok:
            parts.append(f"vehicle {self.vehicle_id} needs {self.speed_needed_ms:.2f} m/s {where}, against "
                         f"{self.speed_max_ms:.2f} m/s")
        if not self.rate_ok:
            parts.append(f"vehicle {self.vehicle_id} needs {math.degrees(self.rate_needed_rads):.0f} deg/s of turn "
                         f"rate against {math.degrees(self.rate_max_rads):.0f} deg/s")
        if not parts:
            parts.append(f"vehicle {self.vehicle_id} within its limits: at most {self.speed_needed_ms:.2f} of "
                         f"{self.speed_max_ms:.2f} m/s and {math.degrees(self.rate_needed_rads):.0f} of "
                         f"{math.degrees(self.rate_max_rads):.0f} deg/s")
        return "; ".join(parts)


STEERAGE_SPEED_MS = 0.3
"""Below this ground speed of the virtual point a turn rate is not asked of the vehicle (ours)."""


def path_demand(path, vd_ms: float, t_s, target_vel_body_ms, target_rate_rads, current_ms: float,
                speed_max_ms: float, rate_max_rads: float, vehicle_id=None, samples: int = 360,
                formation_paths=None, feasible: bool = False) -> FeasibilityReport:
    """What following ``path`` (planar, in the target's frame) asks of a vehicle at steady state.

    For each of ``samples`` points of the path and each instant of the target's motion (its
    velocity in its own frame ``target_vel_body_ms`` (K, 2) and yaw rate ``target_rate_rads``
    (K,) at times ``t_s``), the virtual point moves over ground, in the target's frame, at::

        v_g = v_t^b + S(w_t) p + grad p gamma_dot,   gamma_dot = v_d + g_w   ((6), (23); v_r, g_e = 0)

    and the vehicle must make ``|v_g| + |d_v|`` through the water when the current is against
    it (the worst case of any direction), and turn at ``w_t + d(angle of v_g)/dgamma gamma_dot``
    where the point moves at ``STEERAGE_SPEED_MS`` or more (slower, it can turn round instead).
    With ``formation_paths`` (``rotation_correction = "formation"``) ``g_w`` is the formation's
    one value (:func:`mpf_outer.coordination.formation_rotation_correction`) at each ``gamma``
    instead of (23) on this path; with ``feasible`` (``rotation_correction = "feasible"``) that
    ``gamma_dot`` is then projected, as the controller projects it, onto the rates that keep
    ``|v_g| + |d_v|`` within ``speed_max_ms`` (:func:`mpf_outer.coordination.feasible_rate_interval`),
    so what is left above the limit is what no progress along the path avoids. Returns the worst of
    each over the path and the motion, against the limits."""
    g = np.linspace(*path.gamma_span_m, samples, endpoint=not path.closed)
    P = np.empty((samples, 2))
    Gr = np.empty((samples, 2))
    for i, gi in enumerate(g):
        p, d = path.evaluate(float(gi))
        P[i], Gr[i] = p[:2], d[:2]
    vb = np.asarray(target_vel_body_ms, dtype=float).reshape(-1, 2)
    w = np.asarray(target_rate_rads, dtype=float).reshape(-1)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    Sp = np.stack([-P[:, 1], P[:, 0]], axis=1)                      # S p (per unit rate)
    gg = np.einsum("ij,ij->i", Gr, Gr)
    if formation_paths is None:
        m = np.einsum("ij,ij->i", Gr, Sp) / gg                                     # (23) per unit rate
    else:
        m = -np.array([coord.planar_formation_rotation_correction(formation_paths, float(gi), 1.0) for gi in g])
    g_w = -w[:, None] * m[None, :]                                                 # (K, G)
    gdot = vd_ms + g_w
    if feasible:
        a = vb[:, None, :] + w[:, None, None] * Sp[None]                             # v_g at gamma_dot = 0
        ab = np.einsum("kgi,gi->kg", a, Gr)
        u = max(float(speed_max_ms) - float(current_ms), 0.0)
        s0 = -ab / gg[None, :]
        half = np.sqrt(np.maximum(ab * ab - gg[None, :] * (np.einsum("kgi,kgi->kg", a, a) - u * u), 0.0)) / gg[None, :]
        gdot = np.clip(gdot, s0 - half, s0 + half)
    vg = vb[:, None, :] + w[:, None, None] * Sp[None] + Gr[None] * gdot[:, :, None]  # (K, G, 2)
    speed = np.linalg.norm(vg, axis=2) + float(current_ms)
    theta = np.unwrap(np.arctan2(vg[..., 1], vg[..., 0]), axis=1)
    dg = np.gradient(g)
    dtheta = np.gradient(theta, axis=1) / dg[None, :]
    rate = np.abs(w[:, None] + dtheta * gdot)
    # where the point nearly stops over ground its direction can flip at any rate: the vehicle
    # slows there (or turns round, Remark 4.1) rather than turning at that rate
    rate = np.where(np.linalg.norm(vg, axis=2) >= STEERAGE_SPEED_MS, rate, 0.0)
    k, i = np.unravel_index(int(np.argmax(speed)), speed.shape)
    return FeasibilityReport(
        vehicle_id=vehicle_id, speed_needed_ms=float(speed[k, i]), speed_max_ms=float(speed_max_ms),
        rate_needed_rads=float(rate.max()), rate_max_rads=float(rate_max_rads), at_gamma_m=float(g[i]),
        at_t_s=float(t[k]), at_radius_m=float(np.linalg.norm(P[i])), target_speed_ms=float(np.linalg.norm(vb[k])),
        target_rate_rads=float(w[k]), current_ms=float(current_ms),
        path_kind=type(path).__name__.lower(),
    )
