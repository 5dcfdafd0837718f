"""Path-variable dynamics and the cooperative layer, section 3.3 of the paper.

    gamma_dot  = v_d + theta                                        (6)
    theta      = v_r + g_e + g_w                                     (7)
    eta_e      = -e^T R^T R_t grad p^t,   g_e = -k_e sat(eta_e)      (21)
    g_w        = -grad p^T S(w_t) p / ||grad p||^2                   (23)
    v_r        = -k_c sum_j (gamma - gamma_hat_j)                    (24)

Neighbour path variables arrive as messages at about 1 Hz; between messages
:class:`NeighbourTable` propagates each with the rate the neighbour reported
(not only held) and forgets it after a timeout, so a silent neighbour stops
pulling on the consensus instead of pulling towards a stale value.

With ``rotation_correction = "formation"`` (ours, :func:`formation_rotation_correction`) every
vehicle takes one g_w, (22) solved over the whole formation's paths, in place of its own (23).

With ``rotation_correction = "feasible"`` (ours) every vehicle takes the formation's g_w, and
then projects its ``gamma_dot`` onto the rates at which its virtual point moves through the water
no faster than the vehicle can (:func:`feasible_rate_interval`). Where the formation's one rate is
feasible for everyone nothing changes, and the vehicles keep one rate through the target's turns
(no consensus fought by per-vehicle g_w); where it is not, each vehicle departs from it only as
far as it must, and the difference is carried in its g_w so that (6)-(7) still add up. What is
kept of the paper: Theorems 1-2 hold for any bounded, continuous ``gamma_dot`` fed forward into
(10)/(17) (the path-following error dynamics do not depend on how ``gamma`` moves), and the
projection is bounded and continuous in its arguments (the interval shrinks continuously to one
point when the target's motion and the current alone ask too much). Theorem 3's consensus holds
while no vehicle's projection is active; while one is, the consensus error dynamics have a
bounded input (the projection's correction), so the disagreement stays bounded by that input over
the consensus rate and returns exponentially once the projection lets go. That a formation must
part where the sea makes one common rate infeasible is the price of keeping every vehicle on its
path, rather than leaving one behind (the paper's law then saturates and its error grows).

With ``adaptive_speed`` (ours, :class:`ReferenceSpeed`) the formation's ``v_d`` in (6) becomes
a fleet-wide reference speed ``v_ref(t) <= v_d``, the progress of the vehicle held back most,
so that a vehicle the sea saturates is not left behind.

Each term has one home here; (21) and (23) have a ``planar_*`` form beside
the n-D one, on floats for n = 2 (see :mod:`.law`), tested to agree with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import skew


def error_correction(e, R, R_t, path_grad_t, k_e: float, eta_sat_m: float) -> tuple[float, float]:
    """Error-correction term (21): returns ``(eta_e, g_e)``.

    ``eta_e = d/dgamma (e^T e / 2) = -e^T R^T R_t grad p^t`` and
    ``g_e = -k_e sat(eta_e)`` with a symmetric saturation at ``eta_sat_m``
    (our choice; the paper leaves the level open).
    """
    eta = -float(e @ (R.T @ (R_t @ path_grad_t)))
    return eta, -k_e * min(max(eta, -eta_sat_m), eta_sat_m)


def planar_error_correction(e_x, e_y, c, s, c_t, s_t, gx, gy, k_e: float, eta_sat_m: float) -> tuple[float, float]:
    """Error-correction term (21), n = 2, on floats: returns ``(eta_e, g_e)``.

    The error ``(e_x, e_y)`` in the body frame, the vehicle's and the target's
    yaw as ``(c, s)`` and ``(c_t, s_t)``, the path gradient ``(gx, gy)`` in the
    target's frame (the conventions of the planar forms in :mod:`.law`).
    """
    Gx, Gy = c_t * gx - s_t * gy, s_t * gx + c_t * gy
    eta = -(e_x * (c * Gx + s * Gy) + e_y * (-s * Gx + c * Gy))
    sat = -eta_sat_m if eta < -eta_sat_m else eta_sat_m if eta > eta_sat_m else eta
    return eta, -k_e * sat


def rotation_correction(path_pos_t, path_grad_t, target_rate_rads) -> float:
    """Rotation-correction term (23), the least-squares solution of (22).

    For the circle (28) of radius R this is exactly ``-w_t R``.
    """
    g2 = float(path_grad_t @ path_grad_t)
    return -float(path_grad_t @ (skew(target_rate_rads) @ path_pos_t)) / g2


def planar_rotation_correction(px, py, gx, gy, w_t) -> float:
    """Rotation-correction term (23), n = 2: ``-w_t (g_y p_x - g_x p_y) / ||g||^2``.

    The path point ``(px, py)`` and gradient ``g = (gx, gy)`` in the target's
    frame, the target's yaw rate ``w_t``.
    """
    return -w_t * (gy * px - gx * py) / (gx * gx + gy * gy)


def formation_rotation_correction(paths, gamma: float, target_rate_rads) -> float:
    """One rotation correction for the whole formation (ours): (22) solved over every path at once.

    The paper's (23) is the least-squares solution of (22), ``grad p g_w = -S(w_t) p``, for one
    vehicle: the path variable slides so that the target's rotation moves the vehicle's point
    as little as possible. On circles round the target every vehicle gets the same ``-w_t R``;
    on any other path (a figure-eight, a circle off the target) each gets its own, and the
    differences enter the consensus error dynamics as an input that does not vanish at
    agreement, of order ``|g_w_i - g_w_j| / (k_c lambda_2)`` of disagreement for as long as the
    target turns (ring5-strong-current: 1.3 m/s against 0.14 1/s, a formation 10-15 m apart).

    Here the one ``g`` that makes (22) hold best over all the formation's paths ``p_j``, each at
    the formation's agreed path variable ``gamma`` (this vehicle's own)::

        g_F = argmin_g  sum_j || grad p_j g + S(w_t) p_j ||^2
            = -sum_j grad p_j^T S(w_t) p_j / sum_j ||grad p_j||^2

    With one path it is (23). Every vehicle computes it from the fleet file's paths (no
    message), so in agreement all take the same value and the consensus error dynamics are
    the paper's. Off agreement the values differ by at most ``|w_t| L_F |gamma_i - gamma_j|``,
    ``L_F`` the Lipschitz constant of ``g_F / w_t`` in ``gamma``: a perturbation that vanishes
    at agreement, so Theorem 3's consensus holds while ``k_c lambda_2 > max |w_t| L_F`` (the
    small-gain condition, ours; ring5-strong-current: L_F = 0.29, 0.0075 1/s against 0.138).
    The price falls on the path following: each vehicle's feed-forward (10) carries the part of
    the rotation ``(g_w_i - g_F) grad p_i`` that its own (23) would have slid away, so a vehicle
    far from the target moves with the rotating formation and asks more speed
    (:func:`mpf_outer.design.path_demand` with ``formation_paths``), and errors in the target's
    estimated yaw rate reach it times its distance from the target instead of sliding its
    path variable."""
    num = den = 0.0
    w = np.asarray(target_rate_rads, dtype=float)
    S = skew(w)
    for path in paths:
        p, grad = path.evaluate(gamma)
        num += float(grad @ (S @ p))
        den += float(grad @ grad)
    return -num / den


def planar_formation_rotation_correction(paths, gamma: float, w_t: float) -> float:
    """:func:`formation_rotation_correction` for n = 2, on floats: ``-w_t sum_j (g_y p_x - g_x p_y)_j
    / sum_j ||g_j||^2`` over the paths' :meth:`evaluate_planar` at ``gamma``."""
    num = den = 0.0
    for path in paths:
        px, py, gx, gy = path.evaluate_planar(gamma)
        num += gy * px - gx * py
        den += gx * gx + gy * gy
    return -w_t * num / den


def feasible_rate_interval(a, b, speed_max_ms: float) -> tuple[float, float]:
    """The path-variable rates the vehicle can follow within its speed (ours, ``rotation_correction =
    "feasible"``).

    The virtual point moves through the water at ``a + b gamma_dot``, with ``a = v_t + R_t S(w_t) p -
    d_v`` (the target's motion at the point, less the current the observer estimates: zero without
    one) and ``b = R_t grad p``. Returns ``(lo, hi)``, the rates at which ``|a + b gamma_dot| <=
    speed_max_ms``: the roots of ``|b|^2 s^2 + 2 (a . b) s + |a|^2 - u^2 = 0``. When no rate keeps the
    point that slow (the target's motion and the current alone ask more) it is ``(s0, s0)``, the rate
    that asks least, ``s0 = -(a . b) / |b|^2``: the interval shrinks to it continuously as the
    discriminant goes to zero, so the projection onto it never jumps.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return planar_feasible_rate_interval(float(a @ b), float(b @ b), float(a @ a), speed_max_ms)


def planar_feasible_rates(v_tn, v_te, w_t, c_t, s_t, px, py, gx, gy, d_n, d_e,
                          speed_max_ms: float) -> tuple[float, float]:
    """:func:`feasible_rate_interval` for n = 2, on floats: the target's velocity ``(v_tn, v_te)`` NED,
    its yaw rate ``w_t`` and yaw as ``(c_t, s_t)``, the path point ``(px, py)`` and gradient ``(gx, gy)``
    in the target's frame (the conventions of the planar forms in :mod:`.law`), the current ``(d_n,
    d_e)``."""
    an = v_tn - w_t * (s_t * px + c_t * py) - d_n          # a = v_t + R_t S(w_t) p - d_v
    ae = v_te + w_t * (c_t * px - s_t * py) - d_e
    bn, be = c_t * gx - s_t * gy, s_t * gx + c_t * gy      # b = R_t grad p
    return planar_feasible_rate_interval(an * bn + ae * be, bn * bn + be * be, an * an + ae * ae, speed_max_ms)


def planar_feasible_rate_interval(ab: float, bb: float, aa: float, speed_max_ms: float) -> tuple[float, float]:
    """:func:`feasible_rate_interval` from the products ``a . b``, ``|b|^2`` and ``|a|^2`` (on floats)."""
    s0 = -ab / bb
    disc = ab * ab - bb * (aa - speed_max_ms * speed_max_ms)
    if disc <= 0.0:
        return s0, s0
    half = math.sqrt(disc) / bb
    return s0 - half, s0 + half


def consensus(gamma: float, neighbour_gammas, k_c: float, period: float | None = None) -> float:
    """Consensus term (24): ``v_r = -k_c sum_j (gamma - gamma_hat_j)``.

    For closed paths each difference is wrapped into ``[-period/2, period/2)``
    so two vehicles one lap apart are in agreement.
    """
    total = 0.0
    for g_j in neighbour_gammas:
        d = gamma - g_j
        if period is not None:
            d = (d + 0.5 * period) % period - 0.5 * period
        total += d
    return -k_c * total


def path_variable_rate(v_d: float, v_r: float, g_e: float, g_w: float) -> float:
    """Path-variable dynamics (6)-(7): ``gamma_dot = v_d + theta``, ``theta = v_r + g_e + g_w``."""
    return v_d + v_r + g_e + g_w


def formation_value(gamma: float, neighbour_gammas, period: float | None = None) -> float:
    """The neighbours' mean path variable, as seen from ``gamma``: ``gamma + mean_j wrap(gamma_hat_j - gamma)``.

    The value (24) drives ``gamma`` to; a vehicle that joins (or rejoins) the
    formation starts from it instead of pulling the others towards a stale
    value. With no neighbours it is ``gamma``.
    """
    diffs = []
    for g_j in neighbour_gammas:
        d = g_j - gamma
        if period is not None:
            d = (d + 0.5 * period) % period - 0.5 * period
        diffs.append(d)
    return gamma + (sum(diffs) / len(diffs) if diffs else 0.0)


@dataclass
class _Neighbour:
    gamma: float
    gamma_rate: float
    t_stamp: float


@dataclass
class NeighbourTable:
    """Estimates ``gamma_hat_j`` of the neighbours' path variables, as used by (24).

    ``receive`` stores a message; ``estimates(t)`` returns the propagated
    value ``gamma_j + gamma_dot_j (t - t_j)`` of every neighbour heard from
    within ``timeout_s``. Messages older than the newest one already held for
    that neighbour are dropped and counted.
    """

    timeout_s: float = 5.0
    _table: dict = field(default_factory=dict)
    stale_dropped: int = 0
    invalid_dropped: int = 0

    def receive(self, neighbour_id, gamma: float, gamma_rate: float, t_stamp: float) -> bool:
        if not (math.isfinite(gamma) and math.isfinite(gamma_rate) and math.isfinite(t_stamp)):
            self.invalid_dropped += 1
            return False
        held = self._table.get(neighbour_id)
        if held is not None and t_stamp <= held.t_stamp:
            self.stale_dropped += 1
            return False
        self._table[neighbour_id] = _Neighbour(gamma, gamma_rate, t_stamp)
        return True

    def estimates(self, t: float) -> dict:
        """``{neighbour_id: gamma_hat_j(t)}`` for every neighbour that is not timed out."""
        out = {}
        for j, n in self._table.items():
            age = t - n.t_stamp
            if age <= self.timeout_s:
                out[j] = n.gamma + n.gamma_rate * max(age, 0.0)
        return out

    def gammas(self, t: float) -> list:
        """The values of :meth:`estimates` in the same order, as a list (what (24) sums, every step)."""
        timeout = self.timeout_s
        return [n.gamma + n.gamma_rate * max(t - n.t_stamp, 0.0)
                for n in self._table.values() if t - n.t_stamp <= timeout]

    def clear(self) -> None:
        self._table.clear()


def laplacian(n_vehicles: int, edges) -> np.ndarray:
    """Graph Laplacian ``L = D - A`` of an undirected graph, as in (25)."""
    A = np.zeros((n_vehicles, n_vehicles))
    for i, j in edges:
        if i == j:
            continue
        A[i, j] = A[j, i] = 1.0
    return np.diag(A.sum(axis=1)) - A


# -- the formation's reference speed (ours: issue 11) ------------------------------------------

@dataclass
class ReferenceSpeed:
    """The fleet's reference speed ``v_ref(t)`` in (6): the slowest other vehicle's progress (ours).

    A vehicle's progress is ``c_i = v_d + min(0, g_e_i)``: the speed its own virtual point moves
    along the path when (21) holds the point back for a vehicle that cannot keep up (saturated,
    or behind for any reason), low-pass filtered over ``tau_s``. Entries flood the graph: a
    vehicle sends the smallest fresh entry of its table as ``(origin, c, t_origin)`` (the
    origin's id and the time it was measured), keeps for each origin the newest entry it hears,
    and forgets entries older than ``expire_s``, so a vehicle that recovers stops holding the
    fleet back once its old entry has aged out everywhere. Then::

        v_ref_i = rate-limited min(v_d, min over the OTHER vehicles' fresh entries c_j)

    falling at up to ``down_ms2`` and rising at up to ``up_ms2``, back to ``v_d`` when nobody is
    held back. Its own entry is left out: its own point already waits through its ``g_e``. A
    vehicle whose neighbours send no entries (nodes without the option) has ``v_d``: it behaves
    as today.

    What is kept of Theorem 3 and what is ours. Once the flood is complete every vehicle but
    the slowest has the same ``v_ref``, and the slowest's own point runs at ``v_d + g_e`` =
    ``v_ref``: so all points progress alike and the disagreement does not grow while one vehicle
    is held back, where with the paper's constant ``v_d`` it grows until the consensus (24)
    term ``k_c sum (gamma_i - gamma_j)`` balances the held-back vehicle's ``g_e`` (a
    disagreement of order ``|g_e| / k_c``). The consensus error dynamics are the paper's with
    the differences of ``v_ref`` as an input; these are bounded by ``|g_e| <= k_e eta_sat`` and
    last only while a change floods the graph (its diameter times the message period, plus
    losses) and the rate limits act, so by input-to-state stability of the Laplacian dynamics the
    disagreement stays bounded and returns to the paper's behaviour once the flood is complete.
    The path-following error dynamics (Theorems 1-2) do not see ``v_ref``: the law's
    feed-forward uses ``gamma_dot`` itself. Nothing here makes a demanding stretch feasible: it
    only keeps the formation from leaving behind the vehicle that meets it."""

    v_d: float
    own_id: object = None
    down_ms2: float = 0.2
    up_ms2: float = 0.05
    expire_s: float = 5.0
    tau_s: float = 0.5
    value: float = None
    capability: float = None
    invalid_dropped: int = 0
    _table: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.value is None:
            self.value = self.v_d

    def measure(self, t: float, c: float, dt: float) -> None:
        """This vehicle's progress ``c`` at ``t`` (filtered with ``tau_s``)."""
        if not math.isfinite(c):
            return
        c = min(max(c, 0.0), self.v_d)
        if self.capability is None or dt <= 0.0:
            self.capability = c if self.capability is None else self.capability
        else:
            self.capability += (c - self.capability) * min(1.0, dt / self.tau_s)
        self._table[self.own_id] = (self.capability, t)

    def receive(self, origin, c: float, t_origin: float) -> bool:
        """A neighbour's entry; kept when newer than what is held for ``origin`` (never our own)."""
        if not (math.isfinite(c) and math.isfinite(t_origin)) or c < 0.0:
            self.invalid_dropped += 1
            return False
        if origin == self.own_id:
            return False
        held = self._table.get(origin)
        if held is not None and t_origin <= held[1]:
            return False
        self._table[origin] = (c, t_origin)
        return True

    def _fresh(self, t: float):
        return [(c, o, to) for o, (c, to) in self._table.items() if t - to <= self.expire_s]

    def update(self, t: float, dt: float) -> float:
        """``v_ref`` at ``t``, rate-limited from its last value over ``dt``."""
        fresh = self._fresh(t)
        goal = min([self.v_d] + [c for c, o, _ in fresh if o != self.own_id])  # the others' (own: g_e already)
        if dt > 0.0:
            lo, hi = self.value - self.down_ms2 * dt, self.value + self.up_ms2 * dt
            self.value = min(max(goal, lo), hi)
        return self.value

    def message(self, t: float):
        """``(origin, c, t_origin)``: the smallest fresh entry, what to send (the arguments of
        :meth:`receive`); None before any."""
        fresh = self._fresh(t)
        if not fresh:
            return None
        c, o, to = min(fresh, key=lambda e: e[0])
        return o, c, to

