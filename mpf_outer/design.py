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
* :func:`consensus_report` gives the convergence rate ``k_c lambda_2(L)`` of
  (25) and warns when ``k_c lambda_max(L) T_msg >= 1``: a discrete consensus
  step with 1 Hz messages then overshoots (our rule of thumb for sampled
  consensus; the paper's analysis is continuous-time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
        if self.sampled_gain >= 1.0:
            out.append(
                f"k_c * lambda_max(L) * T_msg = {self.sampled_gain:.2f} >= 1: consensus will overshoot "
                "or oscillate at this message period; lower k_c or send more often"
            )
        return out

    def describe(self) -> str:
        s = (
            f"consensus rate k_c*lambda_2 = {self.rate_per_s:.3f} 1/s (time constant "
            f"{(1.0 / self.rate_per_s if self.rate_per_s > 0 else float('inf')):.1f} s), "
            f"k_c*lambda_max*T_msg = {self.sampled_gain:.2f}"
        )
        return "; ".join([s, *self.warnings])


def consensus_report(L, k_c: float, message_period_s: float) -> ConsensusReport:
    """Eigenvalues of the Laplacian ``L`` and what they mean for (24)-(25)."""
    eig = np.sort(np.linalg.eigvalsh(np.asarray(L, dtype=float)))
    lam2 = float(eig[1]) if eig.size > 1 else 0.0
    return ConsensusReport(lambda_2=lam2, lambda_max=float(eig[-1]), k_c=float(k_c),
                           message_period_s=float(message_period_s))
