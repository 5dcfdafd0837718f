"""One vehicle's CMPF controller: the law of :mod:`.law`, the observers of
:mod:`.observer` and the path-variable dynamics of :mod:`.coordination`,
composed into a single object fed measurements and asked for setpoints.

The controller never reads a clock: every call carries ``t`` (seconds on the
node's one clock). It runs unchanged in the in-process simulation, against a
SITL vehicle over MAVLink, and on a companion computer.

A step at time ``t``:

1. integrate the path variable over the last step, ``gamma += gamma_dot dt`` (6);
2. propagate the disturbance observer (15)-(16) with the command that was
   applied over the last step;
3. evaluate the path, the MPF error (5), the corrections (21), (23) and the
   consensus (24), giving ``gamma_dot`` (6)-(7);
4. evaluate the law (10) or (17) with the sliding term (11) and the
   disturbance estimate (18);
5. apply the turning manoeuvre of Remark 4.1 while the law asks for a negative
   forward speed, and saturate to the limits.

Steps 3-4 only compose: every equation is a function of :mod:`.law` or
:mod:`.coordination`, whose ``planar_*`` float forms the 2D step runs.

Outputs are always finite and within :class:`~mpf_outer.config.Limits`; a
non-finite input yields a stop setpoint (zero speed, zero rate) and is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import coordination as coord
from . import law
from .config import ControllerConfig
from .errors import ConfigError
from .geometry import rotation, skew
from .observer import DisturbanceObserver
from .paths import Path

# A step longer than this is a gap (lost telemetry, a paused node): the
# observer is re-initialised and gamma is advanced by at most this much time,
# so nothing integrates over data we never saw (ours).
MAX_STEP_S = 1.0


class Setpoint(NamedTuple):
    """What the controller asks of the inner loop, and why.

    ``speed_ms`` and ``rates_rads`` are the applied (saturated) commands:
    ``rates_rads`` is ``(r,)`` in 2D and ``(p, q, r)`` body FRD in 3D.
    ``mode`` is ``"law"``, ``"turning"`` (Remark 4.1), ``"no_target"`` or
    ``"invalid_input"`` (the last two command a stop).

    Immutable like the frozen dataclass it was, read by attribute only; a NamedTuple because
    one is built every step and a 15-field frozen dataclass cost ~3 us of the 2D step's ~20
    (issue 13), a NamedTuple under 1 us.
    """

    t: float
    speed_ms: float
    rates_rads: tuple
    mode: str
    saturated: bool
    law_speed_ms: float = 0.0
    law_rates_rads: tuple = ()
    e_body_m: tuple = ()
    gamma: float = 0.0
    gamma_dot: float = 0.0
    v_r: float = 0.0
    g_e: float = 0.0
    g_w: float = 0.0
    d_v_hat_ned_ms: tuple = ()
    d_w_hat_rads: tuple = ()

    @property
    def yaw_rate_rads(self) -> float:
        return self.rates_rads[-1]


@dataclass(frozen=True, slots=True)
class TargetInput:
    """The target as the law sees it: pose and (estimated) velocities, NED, planar."""

    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_ms: np.ndarray
    yaw_rate_rads: float


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _planar_pose(t: float, pos_ned_m, R):
    """``(x, y, c, s)`` of a planar pose, ``pos`` of shape (2,) and ``R = [[c, -s], [s, c]]`` of
    shape (2, 2), or None when a shape is wrong or any number (``t`` too) is not finite.

    One finite check on the sum (cheaper than one per number): a NaN or an infinity anywhere
    makes the sum non-finite, and so does an overflow, which is refused as well."""
    pos = np.asarray(pos_ned_m, dtype=float)
    R = np.asarray(R, dtype=float)
    if pos.shape != (2,) or R.shape != (2, 2):
        return None
    x, y = pos.tolist()
    (c, r01), (s, r11) = R.tolist()
    if not math.isfinite(t + x + y + c + r01 + s + r11):
        return None
    return x, y, c, s


class CmpfController:
    """The CMPF outer loop of one vehicle (Theorems 1-3 of the paper)."""

    def __init__(self, config: ControllerConfig, path: Path, gamma0: float = 0.0, vehicle_id=None,
                 *, generic: bool = False, formation_paths=None):
        """``formation_paths``: every path of the formation, this vehicle's among them, which
        ``rotation_correction = "formation"`` and ``"feasible"`` need (the fleet file's; ignored otherwise)."""
        if path.dim != config.dim:
            raise ValueError(f"path is {path.dim}D but controller.dim = {config.dim}")
        self._formation_paths = None
        self._feasible = config.rotation_correction == "feasible"
        if config.rotation_correction in ("formation", "feasible"):
            paths = tuple(formation_paths or ())
            if not paths:
                raise ConfigError(f"controller.rotation_correction = {config.rotation_correction!r} needs the "
                                  f"formation's paths (every vehicle's, from the fleet file)")
            if any(p.dim != path.dim for p in paths):
                raise ConfigError(f"controller.rotation_correction = {config.rotation_correction!r}: the "
                                  f"formation's paths are not all of this vehicle's dimension")
            self._formation_paths = paths
        self.config = config
        self.path = path
        self.vehicle_id = vehicle_id
        n = config.dim
        self._eps = np.array(config.epsilon_m)
        self._Kp = np.diag(config.kp)
        self._Dpinv = law.delta_pinv(self._eps)
        self._period = path.period if path.closed else None
        self.neighbours = coord.NeighbourTable(timeout_s=config.neighbour_timeout_s)
        self.reference = coord.ReferenceSpeed(
            config.vd_ms, vehicle_id, down_ms2=config.adaptive_down_ms2, up_ms2=config.adaptive_up_ms2,
            expire_s=config.adaptive_expire_s, tau_s=config.adaptive_tau_s,
        ) if config.adaptive_speed else None
        self.observer = (
            DisturbanceObserver(n, config.k1, config.k2, config.k_w1, config.k_w2)
            if config.observer
            else None
        )
        self.gamma = float(gamma0)
        # The planar step runs the float forms (``planar_*``) of :mod:`.law`
        # and :mod:`.coordination`, about 5x faster than small numpy arrays;
        # ``generic=True`` runs their numpy forms instead, the reference the
        # planar ones are tested against.
        self._planar = config.dim == 2 and not generic
        if self._planar:  # the planar step's constants, read once here rather than every step
            (e1, e2), (kpx, kpy) = config.epsilon_m, config.kp
            self._planar_gains = (e1, e2, kpx, kpy, config.k_e, config.eta_sat_m, config.k_c,
                                  config.rho_ms, config.eps_w_m)
        self.invalid_inputs = 0
        self.steps = 0
        self._reset_dynamics()

    # -- inputs --------------------------------------------------------------
    def receive_neighbour(self, neighbour_id, gamma: float, gamma_rate: float, t_stamp: float) -> bool:
        """A neighbour's path variable (and its rate) stamped at ``t_stamp``."""
        return self.neighbours.receive(neighbour_id, gamma, gamma_rate, t_stamp)

    def receive_reference(self, origin, capability_ms: float, t_origin: float) -> bool:
        """A capability entry ``(origin, c, t_origin)`` a neighbour forwarded (``adaptive_speed``)."""
        return self.reference is not None and self.reference.receive(origin, capability_ms, t_origin)

    def reference_message(self, t: float):
        """``(origin, c, t_origin)`` to send to the neighbours, or None (``adaptive_speed`` off)."""
        return None if self.reference is None else self.reference.message(t)

    def _v_ref(self, t: float, dt: float, g_e: float) -> float:
        """The formation's speed in (6): v_d, or with ``adaptive_speed`` the slowest other vehicle's
        progress ``v_d + min(0, g_e_j)`` (coordination.ReferenceSpeed), after this one's ``g_e``."""
        ref = self.reference
        if ref is None:
            return self.config.vd_ms
        ref.measure(t, self.config.vd_ms + min(0.0, g_e), dt)
        return ref.update(t, dt)

    @property
    def gamma_dot(self) -> float:
        """The path variable's rate (6) of the last step."""
        return self._gamma_dot

    def applied(self, speed_ms: float, rates_rads) -> None:
        """What was really sent when the caller overrode the last setpoint (a safety stop, a slow-down):
        the observer (15)-(16) integrates the inputs applied, not the ones the law asked for."""
        self._applied_speed = float(speed_ms)
        self._applied_rates = tuple(float(r) for r in rates_rads)

    def join_formation(self, t: float) -> bool:
        """Set gamma to the live neighbours' mean (wrapped on closed paths); False when none is heard."""
        est = self.neighbours.estimates(t)
        if not est:
            return False
        self.gamma = coord.formation_value(self.gamma, est.values(), self._period)
        return True

    def reset(self) -> None:
        """Forget integrator state (after a mode change or a restart); keep gamma and neighbours."""
        self._reset_dynamics()

    def _reset_dynamics(self) -> None:
        self._t_prev = None
        self._gamma_dot = 0.0
        self._applied_speed = 0.0
        self._applied_rates = (0.0,) * (1 if self.config.dim == 2 else 3)
        self._turning = False
        self._turn_dir = 1.0
        if self.observer is not None:
            self.observer.reset()

    # -- the step ------------------------------------------------------------
    def step(self, t: float, pos_ned_m, R, target: TargetInput | None) -> Setpoint:
        """One control step at time ``t`` for the vehicle pose ``(pos_ned_m, R)``."""
        if self._planar:
            return self._step_planar(t, pos_ned_m, R, target)
        cfg = self.config
        n = cfg.dim
        pos = np.asarray(pos_ned_m, dtype=float)
        R = np.asarray(R, dtype=float)
        if not (math.isfinite(t) and pos.shape == (n,) and R.shape == (n, n)
                and math.isfinite(float(pos.sum()) + float(R.sum()))):
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")
        if target is None:
            self._t_prev = None  # the next valid step starts afresh
            return self._stop(t, "no_target")
        p_t, R_t, v_t, w_t = self._lift_target(target)
        if p_t is None:
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")

        # 1-2. integrate gamma (6) and the observers (15)-(16) over the last step.
        dt = self._advance(t)
        if self.observer is not None:
            self.observer.update(pos, R, self._applied_speed, self._applied_rates, dt)

        # 3. path, MPF error (3), (5); corrections (21), (23), consensus (24); gamma_dot (6)-(7).
        p_path, grad = self.path.evaluate(self.gamma)
        e = law.mpf_error(pos, R, self._eps, law.desired_position(p_t, R_t, p_path))
        _, g_e = coord.error_correction(e, R, R_t, grad, cfg.k_e, cfg.eta_sat_m)
        g_w = (coord.rotation_correction(p_path, grad, w_t) if self._formation_paths is None
               else coord.formation_rotation_correction(self._formation_paths, self.gamma, w_t))
        v_r = coord.consensus(self.gamma, self.neighbours.estimates(t).values(), cfg.k_c, self._period)
        gamma_dot = coord.path_variable_rate(self._v_ref(t, dt, g_e), v_r, g_e, g_w)
        if self._feasible:
            d_v = self.observer.d_v_ned_ms if self.observer is not None else np.zeros(n)
            lo, hi = coord.feasible_rate_interval(v_t + R_t @ (skew(w_t) @ p_path) - d_v, R_t @ grad,
                                                  cfg.limits.speed_max_ms)
            projected = min(max(gamma_dot, lo), hi)
            g_w, gamma_dot = g_w + projected - gamma_dot, projected

        # 4. the law (10) / (17): feed-forward, sliding term (11), disturbance estimate (18).
        ff = law.feedforward(R, R_t, v_t, w_t, p_path, grad, gamma_dot)
        w = law.sliding_term(e, cfg.rho_ms, cfg.eps_w_m)
        d_hat = None
        if self.observer is not None:
            d_hat = law.total_disturbance(R, self._eps, self.observer.d_v_ned_ms, self.observer.d_w_rads)
        u = law.control_law(self._Dpinv, self._Kp, e, ff, w, d_hat)
        if not np.isfinite(u).all():
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")

        # 5. turning manoeuvre (Remark 4.1) and saturation.
        speed, rates, mode, saturated = self._limit(float(u[0]), u[1:], float(e[1]), dt)
        self._gamma_dot = gamma_dot
        self._applied_speed = speed
        self._applied_rates = rates
        self.steps += 1
        obs = self.observer
        return Setpoint(
            t=t, speed_ms=speed, rates_rads=rates, mode=mode, saturated=saturated,
            law_speed_ms=float(u[0]), law_rates_rads=tuple(u[1:].tolist()), e_body_m=tuple(e.tolist()),
            gamma=self.gamma, gamma_dot=gamma_dot, v_r=v_r, g_e=g_e, g_w=g_w,
            d_v_hat_ned_ms=tuple(obs.d_v_ned_ms.tolist()) if obs else (),
            d_w_hat_rads=tuple(obs.d_w_rads.tolist()) if obs else (),
        )

    def _advance(self, t: float) -> float:
        """Steps 1-2's bookkeeping: the time since the last step (0 on the first, never negative), the
        observer reset after a gap, and gamma integrated over at most MAX_STEP_S (6)."""
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        if dt < 0.0:
            dt = 0.0
        if self.observer is not None and (dt > MAX_STEP_S or self._t_prev is None):
            self.observer.reset()
        self.gamma += self._gamma_dot * min(dt, MAX_STEP_S)
        self._t_prev = t
        return dt

    def _step_planar(self, t: float, pos_ned_m, R, target: TargetInput | None) -> Setpoint:
        """The step for n = 2: the planar forms of the same equations, on floats."""
        pose = _planar_pose(t, pos_ned_m, R)
        if pose is None:
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")
        if target is None:
            self._t_prev = None  # the next valid step starts afresh
            return self._stop(t, "no_target")
        target_f = self._planar_target(target)
        if target_f is None:
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")
        x, y, c, s = pose                                  # R = [[c, -s], [s, c]]
        e1, e2, kpx, kpy, k_e, eta_sat_m, k_c, rho_ms, eps_w_m = self._planar_gains
        # 1-2. integrate gamma (6) and the observers (15)-(16) over the last step.
        dt = self._advance(t)
        obs = self.observer
        if obs is not None:
            obs.update_planar(x, y, math.atan2(s, c), self._applied_speed, self._applied_rates[0], dt)
        x_t, y_t, v_tn, v_te, yaw_t, w_t = target_f
        ct, st = math.cos(yaw_t), math.sin(yaw_t)
        ppx, ppy, gx, gy = self.path.evaluate_planar(self.gamma)
        # 3. MPF error (3), (5); corrections (21), (23), consensus (24); gamma_dot (6)-(7).
        ex, ey = law.planar_mpf_error(x, y, c, s, e1, e2, x_t, y_t, ct, st, ppx, ppy)
        _, g_e = coord.planar_error_correction(ex, ey, c, s, ct, st, gx, gy, k_e, eta_sat_m)
        g_w = (coord.planar_rotation_correction(ppx, ppy, gx, gy, w_t) if self._formation_paths is None
               else coord.planar_formation_rotation_correction(self._formation_paths, self.gamma, w_t))
        v_r = coord.consensus(self.gamma, self.neighbours.gammas(t), k_c, self._period)
        gamma_dot = coord.path_variable_rate(self._v_ref(t, dt, g_e), v_r, g_e, g_w)
        if self._feasible:
            dvn, dve = obs.d_v if obs is not None else (0.0, 0.0)
            lo, hi = coord.planar_feasible_rates(v_tn, v_te, w_t, ct, st, ppx, ppy, gx, gy, dvn, dve,
                                                 self.config.limits.speed_max_ms)
            projected = min(max(gamma_dot, lo), hi)
            g_w, gamma_dot = g_w + projected - gamma_dot, projected
        # 4. the law (10) / (17): feed-forward, sliding term (11), disturbance estimate (18).
        ffx, ffy = law.planar_feedforward(c, s, ct, st, v_tn, v_te, w_t, ppx, ppy, gx, gy, gamma_dot)
        wx, wy = law.planar_sliding_term(ex, ey, rho_ms, eps_w_m)
        if obs is not None:
            dvn, dve = obs.d_v
            dw = obs.d_w[0]
            dhx, dhy = law.planar_total_disturbance(c, s, e1, e2, dvn, dve, dw)
        else:
            dhx = dhy = 0.0
        v_law, r_law = law.planar_control_law(kpx, kpy, ex, ey, ffx, ffy, wx, wy, dhx, dhy, e1, e2)
        if not (math.isfinite(v_law) and math.isfinite(r_law)):
            self.invalid_inputs += 1
            return self._stop(t, "invalid_input")
        # 5. turning manoeuvre (Remark 4.1) and saturation.
        speed, rate, mode, saturated = self._limit_planar(v_law, r_law, ey, dt)
        rates = (rate,)
        self._gamma_dot = gamma_dot
        self._applied_speed = speed
        self._applied_rates = rates
        self.steps += 1
        return Setpoint(t, speed, rates, mode, saturated, v_law, (r_law,), (ex, ey), self.gamma, gamma_dot,
                        v_r, g_e, g_w, (dvn, dve) if obs else (), (dw,) if obs else ())

    def _turn_mode(self, v_law: float, e_y: float) -> None:
        """Remark 4.1 with hysteresis: enter the turning manoeuvre when the law asks less than
        ``-turn_enter_ms``, leave it when it asks more than ``turn_exit_ms``; the turn's direction
        is ``-sgn(e_y - eps_2)``, flipped only beyond ``turn_flip_m``."""
        lim = self.config.limits
        lateral = e_y - self.config.epsilon_m[1]  # < 0: the virtual point is to starboard
        rule_dir = -1.0 if lateral >= 0.0 else 1.0  # -sgn(lateral), sgn(0) = +1
        if self._turning:
            if v_law > lim.turn_exit_ms:
                self._turning = False
            elif rule_dir != self._turn_dir and abs(lateral) > lim.turn_flip_m:
                self._turn_dir = rule_dir
        elif v_law < -lim.turn_enter_ms:
            self._turning = True
            self._turn_dir = rule_dir

    def _limit_planar(self, v_law: float, r_law: float, e_y: float, dt: float):
        """:meth:`_limit` for one rate, on floats: ``(speed, rate, mode, saturated)``."""
        self._turn_mode(v_law, e_y)
        lim = self.config.limits
        rmax = lim.rate_max_rads
        if self._turning:
            rate = self._turn_dir * lim.turn_rate_rads
            speed, mode, saturated = lim.turn_speed_ms, "turning", True
        else:
            rate = _clamp(r_law, -rmax, rmax)
            speed = _clamp(v_law, lim.speed_min_ms, lim.speed_max_ms)
            saturated = speed != v_law or abs(r_law) > rmax
            mode = "law"
        dv, dr = lim.speed_slew_ms2 * dt, lim.rate_slew_rads2 * dt
        slewed = _clamp(speed, self._applied_speed - dv, self._applied_speed + dv)
        a = self._applied_rates[0]
        rate_out = _clamp(rate, a - dr, a + dr)
        return slewed, rate_out, mode, saturated or slewed != speed or rate_out != rate

    def _limit(self, v_law: float, rates_law, e_y: float, dt: float):
        """Remark 4.1 with hysteresis, saturation to the limits, then the commands' slew limits.

        The manoeuvre is entered when the law asks less than ``-turn_enter_ms`` and left when it
        asks more than ``turn_exit_ms``; in between the law's speed is clamped to
        ``speed_min_ms``. The applied commands move from the last ones by at most
        ``speed_slew_ms2 * dt`` and ``rate_slew_rads2 * dt`` (after a reset, from rest)."""
        self._turn_mode(v_law, e_y)
        lim = self.config.limits
        rmax = lim.rate_max_rads
        rates = [_clamp(float(r), -rmax, rmax) for r in rates_law]
        if self._turning:
            rates[-1] = self._turn_dir * lim.turn_rate_rads
            speed, mode, saturated = lim.turn_speed_ms, "turning", True
        else:
            speed = _clamp(v_law, lim.speed_min_ms, lim.speed_max_ms)
            saturated = speed != v_law or any(abs(float(r)) > rmax for r in rates_law)
            mode = "law"
        dv, dr = lim.speed_slew_ms2 * dt, lim.rate_slew_rads2 * dt
        slewed = _clamp(speed, self._applied_speed - dv, self._applied_speed + dv)
        rates_out = tuple(_clamp(r, a - dr, a + dr) for r, a in zip(rates, self._applied_rates))
        saturated = saturated or slewed != speed or rates_out != tuple(rates)
        return slewed, rates_out, mode, saturated

    def _stop(self, t: float, mode: str) -> Setpoint:
        n_rates = 1 if self.config.dim == 2 else 3
        speed = _clamp(0.0, self.config.limits.speed_min_ms, self.config.limits.speed_max_ms)
        self._applied_speed = speed
        self._applied_rates = (0.0,) * n_rates
        return Setpoint(t=t, speed_ms=speed, rates_rads=(0.0,) * n_rates, mode=mode, saturated=False,
                        gamma=self.gamma)

    @staticmethod
    def _planar_target(target: TargetInput):
        """The target as floats ``(x_t, y_t, v_tn, v_te, yaw_t, w_t)``, or None when it is not finite and planar."""
        tp, tv = target.pos_ned_m, target.vel_ned_ms
        if len(tp) != 2 or len(tv) != 2:
            return None
        x_t, y_t, v_tn, v_te = float(tp[0]), float(tp[1]), float(tv[0]), float(tv[1])
        yaw_t, w_t = float(target.yaw_rad), float(target.yaw_rate_rads)
        return (x_t, y_t, v_tn, v_te, yaw_t, w_t) if math.isfinite(x_t + y_t + v_tn + v_te + yaw_t + w_t) else None

    def _lift_target(self, target: TargetInput):
        """Target pose and velocities in the controller's dimension (a surface target only yaws)."""
        p = np.asarray(target.pos_ned_m, dtype=float)
        v = np.asarray(target.vel_ned_ms, dtype=float)
        yaw, r = float(target.yaw_rad), float(target.yaw_rate_rads)
        if not (np.isfinite(p).all() and np.isfinite(v).all() and math.isfinite(yaw) and math.isfinite(r)):
            return None, None, None, None
        n = self.config.dim
        if n == 3:
            if p.shape == (2,):
                p = np.array([p[0], p[1], 0.0])
            if v.shape == (2,):
                v = np.array([v[0], v[1], 0.0])
            w = np.array([0.0, 0.0, r])
        else:
            w = r
        if p.shape != (n,) or v.shape != (n,):
            return None, None, None, None
        return p, rotation(yaw, n), v, w
