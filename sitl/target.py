"""The simulated target vessel of section 4.1 and simpler targets for tests.

The paper's target is "steered along a circumference with radius equal to 60 m
in the clockwise direction at 0.5 m/s" by the vector-field method of Nelson et
al. (2007). In local NED (yaw and the position angle both clockwise from north)
Nelson's orbit field holds as written::

    phi   = atan2(e - c_e, n - c_n)                        position angle
    chi_d = phi + lambda (pi/2 + atan(k_orbit (d - r) / r))    lambda = +1 clockwise

On the circle ``chi_d`` is the tangent (north of the centre, clockwise means
heading east), far outside it points at the centre, at the centre away from it.
The target is a unicycle at constant speed through the water::

    p_dot = V [cos psi, sin psi] + current,    psi_dot = u

with the course-hold law (ours: the paper gives no gains)::

    u = sat( chi_d_dot + k_chi wrap(chi_d - chi) )

``chi`` is the course (direction of the ground velocity; equal to the heading
psi without current) and ``chi_d_dot`` the field's rate of change along the
motion, a feedforward that makes the circle an exact equilibrium (u = V / r
on it), so a target started on the circle with the tangent heading turns at
V / r from the first step with no transient.

All targets: ``initial(t_s=0) -> TargetTruth`` and
``step(truth, dt, current_ned_ms=None) -> TargetTruth``; pure, no clock.
A target drifts with a current only when one is passed.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from mpf_outer.errors import ConfigError
from mpf_outer.geometry import wrap_pi
from sitl.environment import (
    _as_vec,
    _check_num,
    cfg_bool,
    cfg_keys,
    cfg_number,
    cfg_table,
    cfg_type,
    cfg_vector,
)
from sitl.model import SUBSTEP_MAX_S, arc2


@dataclass(frozen=True, eq=False, slots=True)
class TargetTruth:
    """True target state at time ``t``: NED position, yaw (= heading), ground
    velocity (NED, includes the current if one was passed) and yaw rate."""

    t: float
    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_ms: np.ndarray
    yaw_rate_rads: float

    @property
    def course_rad(self) -> float:
        """Direction of the ground velocity (the yaw when it is ~0)."""
        vn, ve = float(self.vel_ned_ms[0]), float(self.vel_ned_ms[1])
        return math.atan2(ve, vn) if math.hypot(vn, ve) > 1e-9 else self.yaw_rad


def _truth(t, x, y, yaw, speed, cn, ce, rate) -> TargetTruth:
    buf = np.array((x, y, speed * math.cos(yaw) + cn, speed * math.sin(yaw) + ce))
    buf.setflags(write=False)  # one read-only buffer, two views
    return TargetTruth(t, buf[:2], yaw, buf[2:], rate)


def _current2(current_ned_ms) -> tuple[float, float]:
    if current_ned_ms is None:
        return 0.0, 0.0
    if len(current_ned_ms) not in (2, 3):
        raise ValueError(f"target step: current_ned_ms must have 2 or 3 components, got {len(current_ned_ms)}")
    cn, ce = float(current_ned_ms[0]), float(current_ned_ms[1])
    return (cn if math.isfinite(cn) else 0.0), (ce if math.isfinite(ce) else 0.0)


def _substeps(dt: float) -> tuple[int, float]:
    n = 1 if dt <= SUBSTEP_MAX_S else math.ceil(dt / SUBSTEP_MAX_S - 1e-9)
    return n, dt / n


# --------------------------------------------------------------------------- circle


@dataclass(frozen=True)
class CircleTarget:
    """The section 4.1 target: a vector-field orbit of a fixed circle.

    ==================== ========== ===================================================
    field                default    source
    ==================== ========== ===================================================
    center_ned_m         (0, 0)     ours
    radius_m             60.0       paper, section 4.1
    speed_ms             0.5        paper, section 4.1
    clockwise            True       paper, section 4.1 (NED: yaw increasing)
    start_angle_rad      0.0        ours: start north of the centre (heading east)
    k_orbit              4.0        ours: field transition width r / k = 15 m
    k_chi                0.5 1/s    ours: course loop ~10x faster than the field's
                                    approach time constant r / (k_orbit V) = 30 s
    yaw_rate_max_rads    0.2        ours: a slow surface vessel; >> V / r = 0.0083
    start_ned_m          None       ours: start elsewhere (heading = field direction)
    ==================== ========== ===================================================
    """

    center_ned_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 60.0
    speed_ms: float = 0.5
    clockwise: bool = True
    start_angle_rad: float = 0.0
    k_orbit: float = 4.0
    k_chi: float = 0.5
    yaw_rate_max_rads: float = 0.2
    start_ned_m: Optional[tuple[float, float]] = None

    def __post_init__(self) -> None:
        w = "CircleTarget"
        object.__setattr__(self, "center_ned_m", _as_vec(self.center_ned_m, f"{w}.center_ned_m", (2,)))
        _check_num(self.radius_m, f"{w}.radius_m", positive=True)
        _check_num(self.speed_ms, f"{w}.speed_ms", nonneg=True)
        if not isinstance(self.clockwise, bool):
            raise ConfigError(f"{w}.clockwise: must be true or false, got {self.clockwise!r}")
        _check_num(self.start_angle_rad, f"{w}.start_angle_rad")
        _check_num(self.k_orbit, f"{w}.k_orbit", positive=True)
        _check_num(self.k_chi, f"{w}.k_chi", positive=True)
        _check_num(self.yaw_rate_max_rads, f"{w}.yaw_rate_max_rads", positive=True)
        if self.start_ned_m is not None:
            object.__setattr__(self, "start_ned_m", _as_vec(self.start_ned_m, f"{w}.start_ned_m", (2,)))

    @property
    def lam(self) -> float:
        """Nelson's lambda: +1 clockwise (yaw increasing in NED), -1 counter-clockwise."""
        return 1.0 if self.clockwise else -1.0

    def desired_course_rad(self, pos_ned_m) -> float:
        """``chi_d`` of the orbit field at ``pos_ned_m``."""
        dn = float(pos_ned_m[0]) - self.center_ned_m[0]
        de = float(pos_ned_m[1]) - self.center_ned_m[1]
        z = self.k_orbit * (math.hypot(dn, de) - self.radius_m) / self.radius_m
        return wrap_pi(math.atan2(de, dn) + self.lam * (0.5 * math.pi + math.atan(z)))

    def yaw_rate_command(self, x: float, y: float, yaw: float, cn: float = 0.0, ce: float = 0.0) -> float:
        """The saturated course-hold law ``u`` at position (x, y), yaw, current (cn, ce)."""
        V = self.speed_ms
        r = self.radius_m
        k = self.k_orbit
        dn = x - self.center_ned_m[0]
        de = y - self.center_ned_m[1]
        d = math.hypot(dn, de)
        z = k * (d - r) / r
        lam = self.lam
        chi_d = math.atan2(de, dn) + lam * (0.5 * math.pi + math.atan(z))
        vn = V * math.cos(yaw) + cn
        ve = V * math.sin(yaw) + ce
        chi = math.atan2(ve, vn) if math.hypot(vn, ve) > 1e-9 else yaw
        u = self.k_chi * wrap_pi(chi_d - chi)
        if d > 1e-3 * r:  # feedforward: chi_d_dot along the ground track
            phi_dot = (dn * ve - de * vn) / (d * d)
            d_dot = (dn * vn + de * ve) / d
            u += phi_dot + lam * (k / r) / (1.0 + z * z) * d_dot
        m = self.yaw_rate_max_rads
        return -m if u < -m else m if u > m else u

    def initial(self, t_s: float = 0.0) -> TargetTruth:
        """On the circle at ``start_angle_rad`` with the tangent heading (or at
        ``start_ned_m`` with the field's heading), so the steady state is immediate."""
        if self.start_ned_m is None:
            a = self.start_angle_rad
            x = self.center_ned_m[0] + self.radius_m * math.cos(a)
            y = self.center_ned_m[1] + self.radius_m * math.sin(a)
        else:
            x, y = self.start_ned_m
        yaw = self.desired_course_rad((x, y))
        return _truth(float(t_s), x, y, yaw, self.speed_ms, 0.0, 0.0, self.yaw_rate_command(x, y, yaw))

    def step(self, s: TargetTruth, dt: float, current_ned_ms=None) -> TargetTruth:
        """Advance by ``dt`` (sub-steps <= 0.1 s, zero-order hold on ``u``, exact arcs).
        ``dt <= 0`` returns ``s``. ``yaw_rate_rads`` of the result is the law at the new state."""
        dt = float(dt)
        if not dt > 0.0:
            return s
        cn, ce = _current2(current_ned_ms)
        n, h = _substeps(dt)
        x, y, yaw = float(s.pos_ned_m[0]), float(s.pos_ned_m[1]), float(s.yaw_rad)
        V = self.speed_ms
        for _ in range(n):
            u = self.yaw_rate_command(x, y, yaw, cn, ce)
            x, y, yaw = arc2(x, y, yaw, V, u, h)
            x += cn * h
            y += ce * h
        return _truth(s.t + dt, x, y, yaw, V, cn, ce, self.yaw_rate_command(x, y, yaw, cn, ce))


# --------------------------------------------------------------------------- straight / stationary


class _Profile:
    """A piecewise-linear function of absolute time, right-continuous, possibly with jumps:
    ``value(t) = v_j + slope_j (t - b_j)`` on ``[b_j, b_{j+1})``, ``before`` for ``t < b_0``;
    the last piece's slope is 0 (the profile ends constant)."""

    __slots__ = ("breaks", "pieces", "before")

    def __init__(self, before: float, knots: list) -> None:
        """``knots``: ``(b, v, slope)`` in time order; of several at one ``b`` the last counts."""
        kept: dict = {}
        for b, v, slope in knots:
            kept[b] = (v, slope)
        self.breaks = tuple(sorted(kept))
        self.pieces = tuple(kept[b] for b in self.breaks)
        self.before = float(before)

    def at(self, t: float) -> tuple[float, float]:
        """``(value, slope)`` at ``t`` (the piece starting at or before ``t``)."""
        j = bisect.bisect_right(self.breaks, t) - 1
        if j < 0:
            return self.before, 0.0
        v, slope = self.pieces[j]
        return (v + slope * (t - self.breaks[j]) if slope else v), slope


def turn_peak_rate(angle_rad: float, duration_s: float, yaw_accel_rads2: float) -> float:
    """Peak yaw rate (signed as the angle) of a turn through ``angle_rad`` in ``duration_s`` with the yaw
    rate ramped at ``yaw_accel_rads2`` (a trapezoid; ``inf``: the rectangle ``angle / duration``)::

        |A| = w (D - w / a)   =>   w = (a D - sqrt(a^2 D^2 - 4 a |A|)) / 2,   needs a D^2 >= 4 |A|

    (``a D^2 = 4 |A|`` is the triangle, the fastest turn through ``A`` at that acceleration)."""
    if math.isinf(yaw_accel_rads2):
        return angle_rad / duration_s
    a, D, A = yaw_accel_rads2, duration_s, abs(angle_rad)
    disc = (a * D) ** 2 - 4.0 * a * A
    if disc < -1e-9 * (a * D) ** 2:
        raise ConfigError(f"a turn of {math.degrees(A):g} deg in {D:g} s needs a yaw acceleration >= "
                          f"{math.degrees(4.0 * A / D ** 2):.4g} deg/s^2, got {math.degrees(a):.4g}")
    w = 0.5 * (a * D - math.sqrt(max(disc, 0.0)))
    return math.copysign(w, angle_rad)


def turn_duration_s(angle_rad: float, peak_rate_rads: float, yaw_accel_rads2: float) -> float:
    """How long a turn through ``angle_rad`` at ``peak_rate_rads`` takes with the rate ramped at
    ``yaw_accel_rads2``: ``|A| / w + w / a``, or the triangle ``2 sqrt(|A| / a)`` when the rate
    never reaches ``w`` (``|A| < w^2 / a``); ``|A| / w`` for ``inf``."""
    A, w, a = abs(angle_rad), peak_rate_rads, yaw_accel_rads2
    if math.isinf(a):
        return A / w
    return A / w + w / a if A >= w * w / a else 2.0 * math.sqrt(A / a)


def _rate_profile(turns, yaw_accel_rads2: float) -> _Profile:
    knots = []
    for t0, du, turn in turns:
        if turn == 0.0:
            continue
        w = turn_peak_rate(turn, du, yaw_accel_rads2)
        if math.isinf(yaw_accel_rads2):
            knots.append((t0, w, 0.0))
        else:
            a = math.copysign(yaw_accel_rads2, turn)
            ramp = w / a if turn else 0.0
            knots.append((t0, 0.0, a))
            if du - 2.0 * ramp > 1e-12 * du:
                knots.append((t0 + ramp, w, 0.0))
            knots.append((t0 + du - ramp, w, -a))
        knots.append((t0 + du, 0.0, 0.0))
    return _Profile(0.0, knots)


def _speed_profile(speed_ms: float, speeds, accel_ms2: float) -> _Profile:
    """From ``speed_ms``, each ``(start_s, speed_ms)`` of the schedule ramps the speed there at
    ``accel_ms2`` until it is reached or the next change begins (from wherever the speed then is)."""
    knots = []
    v = speed_ms
    for k, (t0, goal) in enumerate(speeds):
        t_next = speeds[k + 1][0] if k + 1 < len(speeds) else math.inf
        if goal == v:
            knots.append((t0, v, 0.0))
            continue
        slope = math.copysign(accel_ms2, goal - v)
        t_reach = t0 + abs(goal - v) / accel_ms2
        knots.append((t0, v, slope))
        if t_reach < t_next:
            knots.append((t_reach, goal, 0.0))
            v = goal
        else:
            v = v + slope * (t_next - t0)
    return _Profile(speed_ms, knots)


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_CHUNK_S = 1.0                   # Gauss-Legendre pieces of at most 1 s (and 0.1 rad of yaw)


def _glide(x: float, y: float, yaw: float, v0: float, av: float, w0: float, aw: float, h: float):
    """The planar unicycle over ``h`` with speed ``v0 + av s`` and yaw rate ``w0 + aw s``
    (``s`` in [0, h]): the yaw in closed form, the position by 8-point Gauss-Legendre quadrature of
    ``int v(s) [cos psi(s), sin psi(s)] ds`` on pieces of <= 1 s and <= 0.1 rad, exact to rounding
    (the integrand is a polynomial times the cosine of a quadratic: the rule's error is ~(0.1)^16 / 16!)."""
    turn = abs(w0) * h + 0.5 * abs(aw) * h * h
    m = max(1, math.ceil(h / _GL_CHUNK_S - 1e-9), math.ceil(turn / 0.1 - 1e-9))
    edges = np.linspace(0.0, h, m + 1)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    s = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
    wts = (half[:, None] * _GL_W[None, :]).ravel()
    psi = yaw + w0 * s + 0.5 * aw * s * s
    speed = v0 + av * s
    x += float(np.dot(wts, speed * np.cos(psi)))
    y += float(np.dot(wts, speed * np.sin(psi)))
    return x, y, wrap_pi(yaw + w0 * h + 0.5 * aw * h * h)


@dataclass(frozen=True)
class StraightTarget:
    """A vessel on straight legs: from ``start_ned_m`` along ``heading_rad`` at ``speed_ms``, with
    scripted turns ``(start_s, duration_s, turn_rad)`` and speed changes ``(start_s, speed_ms)``
    (times absolute; positive turns clockwise).

    Turns: with ``yaw_accel_rads2 = inf`` (the default) the yaw rate is ``turn_rad / duration_s``
    throughout the turn, stepping on and off; with a finite yaw acceleration ``a`` it ramps up at
    ``a``, holds the peak of :func:`turn_peak_rate` and ramps down at ``a``, ending at the same time
    with the same change of heading (a trapezoid; ``a D^2 >= 4 |turn|`` is required). Turns must not
    overlap.

    Speed: ``speed_ms`` until the first change; at each change's ``start_s`` the speed ramps at
    ``accel_ms2`` (a finite acceleration, ours: 0.1 m/s^2, a small boat's) towards its value, until
    reached or the next change begins.

    The speed and the yaw rate are piecewise linear in time; :meth:`step` cuts at their corners and
    integrates each piece exactly: arcs where both are constant (the state of today's turns to the
    bit), otherwise the yaw in closed form and the position by Gauss-Legendre quadrature to rounding
    (:func:`_glide`), so one step of 10 s lands where ten of 1 s do.

    ==================== ========== ===================================================
    field                default    source
    ==================== ========== ===================================================
    start_ned_m          (0, 0)     ours
    heading_rad          0.0        ours
    speed_ms             0.5        the paper's target speed
    turns                ()         ``(start_s, duration_s, turn_rad)``
    speeds               ()         ``(start_s, speed_ms)``, speeds >= 0, distinct times
    accel_ms2            0.1        ours: a small boat's acceleration at a few knots
    yaw_accel_rads2      inf        ours: the yaw rate steps (the model until issue 10)
    ==================== ========== ===================================================
    """

    start_ned_m: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_ms: float = 0.5
    turns: tuple[tuple[float, float, float], ...] = ()
    speeds: tuple[tuple[float, float], ...] = ()
    accel_ms2: float = 0.1
    yaw_accel_rads2: float = math.inf
    _rate: _Profile = field(init=False, repr=False, compare=False)
    _speed: _Profile = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        w = "StraightTarget"
        object.__setattr__(self, "start_ned_m", _as_vec(self.start_ned_m, f"{w}.start_ned_m", (2,)))
        _check_num(self.heading_rad, f"{w}.heading_rad")
        _check_num(self.speed_ms, f"{w}.speed_ms", nonneg=True)
        _check_num(self.accel_ms2, f"{w}.accel_ms2", positive=True)
        if not (isinstance(self.yaw_accel_rads2, (int, float)) and not isinstance(self.yaw_accel_rads2, bool)
                and self.yaw_accel_rads2 > 0.0):
            raise ConfigError(f"{w}.yaw_accel_rads2: must be > 0 (inf: the yaw rate steps), got {self.yaw_accel_rads2!r}")
        object.__setattr__(self, "turns", self._checked_turns(w))
        object.__setattr__(self, "speeds", self._checked_speeds(w))
        object.__setattr__(self, "_rate", _rate_profile(self.turns, float(self.yaw_accel_rads2)))
        object.__setattr__(self, "_speed", _speed_profile(float(self.speed_ms), self.speeds, float(self.accel_ms2)))

    def _checked_turns(self, w: str) -> tuple:
        turns = []
        for i, tr in enumerate(self.turns):
            if len(tr) != 3:
                raise ConfigError(f"{w}.turns[{i}]: must be (start_s, duration_s, turn_rad)")
            t0 = _check_num(tr[0], f"{w}.turns[{i}].start_s")
            du = _check_num(tr[1], f"{w}.turns[{i}].duration_s", positive=True)
            turn = _check_num(tr[2], f"{w}.turns[{i}].turn_rad")
            try:
                turn_peak_rate(turn, du, float(self.yaw_accel_rads2))
            except ConfigError as e:
                raise ConfigError(f"{w}.turns[{i}]: {e}") from None
            turns.append((t0, du, turn))
        turns.sort()
        for i in range(1, len(turns)):
            if turns[i][0] < turns[i - 1][0] + turns[i - 1][1]:
                raise ConfigError(f"{w}.turns: turn starting at {turns[i][0]} s overlaps the previous one")
        return tuple(turns)

    def _checked_speeds(self, w: str) -> tuple:
        speeds = []
        for i, sp in enumerate(self.speeds):
            if len(sp) != 2:
                raise ConfigError(f"{w}.speeds[{i}]: must be (start_s, speed_ms)")
            speeds.append((_check_num(sp[0], f"{w}.speeds[{i}].start_s"),
                           _check_num(sp[1], f"{w}.speeds[{i}].speed_ms", nonneg=True)))
        speeds.sort()
        for i in range(1, len(speeds)):
            if speeds[i][0] == speeds[i - 1][0]:
                raise ConfigError(f"{w}.speeds: two changes at {speeds[i][0]} s")
        return tuple(speeds)

    def yaw_rate_at(self, t: float) -> float:
        """The scripted yaw rate at absolute time ``t`` (rad/s, clockwise positive)."""
        return self._rate.at(t)[0]

    def speed_at(self, t: float) -> float:
        """The scripted speed through the water at absolute time ``t`` (m/s)."""
        return self._speed.at(t)[0]

    def initial(self, t_s: float = 0.0) -> TargetTruth:
        x, y = self.start_ned_m
        t = float(t_s)
        return _truth(t, x, y, wrap_pi(self.heading_rad), self.speed_at(t), 0.0, 0.0, self.yaw_rate_at(t))

    def step(self, s: TargetTruth, dt: float, current_ned_ms=None) -> TargetTruth:
        """Exact: the step is cut at the corners of the yaw-rate and speed profiles; each piece is an arc
        (both constant) or :func:`_glide` (either ramping)."""
        dt = float(dt)
        if not dt > 0.0:
            return s
        cn, ce = _current2(current_ned_ms)
        t, t_end = s.t, s.t + dt
        cuts = sorted({b for b in (*self._rate.breaks, *self._speed.breaks) if t < b < t_end} | {t_end})
        x, y, yaw = float(s.pos_ned_m[0]), float(s.pos_ned_m[1]), float(s.yaw_rad)
        for b in cuts:
            h = b - t
            w0, aw = self._rate.at(t)
            v0, av = self._speed.at(t)
            if aw == 0.0 and av == 0.0:
                x, y, yaw = arc2(x, y, yaw, v0, w0, h)
            else:
                x, y, yaw = _glide(x, y, yaw, v0, av, w0, aw, h)
            x += cn * h
            y += ce * h
            t = b
        return _truth(t_end, x, y, yaw, self.speed_at(t_end), cn, ce, self.yaw_rate_at(t_end))


@dataclass(frozen=True)
class StationaryTarget:
    """A target with zero speed through the water (a buoy); it moves only with a passed current."""

    position_ned_m: tuple[float, float] = (0.0, 0.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_ned_m",
                           _as_vec(self.position_ned_m, "StationaryTarget.position_ned_m", (2,)))
        _check_num(self.yaw_rad, "StationaryTarget.yaw_rad")

    def initial(self, t_s: float = 0.0) -> TargetTruth:
        x, y = self.position_ned_m
        return _truth(float(t_s), x, y, wrap_pi(self.yaw_rad), 0.0, 0.0, 0.0, 0.0)

    def step(self, s: TargetTruth, dt: float, current_ned_ms=None) -> TargetTruth:
        dt = float(dt)
        if not dt > 0.0:
            return s
        cn, ce = _current2(current_ned_ms)
        return _truth(s.t + dt, float(s.pos_ned_m[0]) + cn * dt, float(s.pos_ned_m[1]) + ce * dt,
                      float(s.yaw_rad), 0.0, cn, ce, 0.0)


# --------------------------------------------------------------------------- config

_KINDS = ("circle", "straight", "stationary", "track")
STRAIGHT_KEYS = {"type", "speed_ms", "heading_deg", "start_m", "turns", "speeds", "accel_ms2",
                 "yaw_accel_dps2", "turn_rate_dps"}


def target_from_config(spec: Mapping[str, Any], *, where: str = "target", origin=None, base_dir=None):
    """Build a target from a TOML-style table (angles in degrees, clockwise from north).

    - ``{"type": "circle", "radius_m": 60, "speed_ms": 0.5, "clockwise": true,
      "center_m": [0, 0], "start_angle_deg": 0, "start_m": [n, e], "k_orbit": 4,
      "k_chi": 0.5, "yaw_rate_max_rads": 0.2}`` (all but ``type`` optional;
      defaults as in :class:`CircleTarget`)
    - ``{"type": "straight", "speed_ms": 0.5, "heading_deg": 45, "start_m": [0, 0],
      "turns": [{"start_s": 100, "duration_s": 60, "turn_deg": 90}]}``, and for a vessel that
      manoeuvres as real ones do (:class:`StraightTarget`): ``"yaw_accel_dps2": 1.0`` (every turn's
      yaw rate ramps at this rate; absent: it steps), ``"turn_rate_dps": 3.0`` (the peak rate of a turn
      that gives no ``duration_s``), a turn's own ``"rate_dps"`` instead of its ``duration_s``, and a
      speed schedule ``"speeds": [{"start_s": 300, "speed_ms": 0.0}, ...]`` ramped at ``"accel_ms2"``
      (default 0.1 m/s^2)
    - ``{"type": "stationary", "position_m": [0, 0], "heading_deg": 0}``
    - ``{"type": "track", "file": "boat.csv", "time_scale": 1.0, "start_s": 0.0, "smooth_s": 0.0,
      "format": "csv" | "gpx" | "tlog", "system_id": 1}``: a recorded track replayed
      (:mod:`sitl.track`); ``file`` relative to ``base_dir`` (the fleet file's directory; else the
      working directory), lat/lon mapped into NED at ``origin`` ``(lat_deg, lon_deg, alt_m)``
    """
    spec = cfg_table(spec, where)
    kind = cfg_type(spec, where, _KINDS)
    if kind == "circle":
        return _circle_from_config(spec, where)
    if kind == "straight":
        return _straight_from_config(spec, where)
    if kind == "track":
        from .track import track_from_config  # (here: sitl.track builds on this module's TargetTruth)

        return track_from_config(spec, where=where, origin=origin, base_dir=base_dir)
    cfg_keys(spec, {"type", "position_m", "heading_deg"}, where)
    return StationaryTarget(
        position_ned_m=cfg_vector(spec, "position_m", where, (0.0, 0.0)),
        yaw_rad=math.radians(cfg_number(spec, "heading_deg", where, 0.0)),
    )


def _circle_from_config(spec: Mapping[str, Any], where: str) -> CircleTarget:
    cfg_keys(spec, {"type", "radius_m", "speed_ms", "clockwise", "center_m", "start_angle_deg",
                    "start_m", "k_orbit", "k_chi", "yaw_rate_max_rads"}, where)
    d = CircleTarget()
    return CircleTarget(
        center_ned_m=cfg_vector(spec, "center_m", where, d.center_ned_m),
        radius_m=cfg_number(spec, "radius_m", where, d.radius_m, positive=True),
        speed_ms=cfg_number(spec, "speed_ms", where, d.speed_ms, nonneg=True),
        clockwise=cfg_bool(spec, "clockwise", where, d.clockwise),
        start_angle_rad=math.radians(cfg_number(spec, "start_angle_deg", where,
                                                math.degrees(d.start_angle_rad))),
        k_orbit=cfg_number(spec, "k_orbit", where, d.k_orbit, positive=True),
        k_chi=cfg_number(spec, "k_chi", where, d.k_chi, positive=True),
        yaw_rate_max_rads=cfg_number(spec, "yaw_rate_max_rads", where, d.yaw_rate_max_rads, positive=True),
        start_ned_m=cfg_vector(spec, "start_m", where) if "start_m" in spec else None,
    )


def _tables(spec: Mapping[str, Any], key: str, where: str) -> list:
    raw = spec.get(key, [])
    if isinstance(raw, (str, bytes, Mapping)) or not isinstance(raw, Sequence):
        raise ConfigError(f"{where}.{key}: must be a list of tables")
    return [cfg_table(tr, f"{where}.{key}[{i}]") for i, tr in enumerate(raw)]


def _turn_from_config(tr: Mapping[str, Any], w: str, yaw_accel_rads2: float, rate_default) -> tuple:
    """``(start_s, duration_s, turn_rad)`` of one turn table: its ``duration_s``, or the duration that
    its ``rate_dps`` (else the target's ``turn_rate_dps``) takes at the yaw acceleration."""
    cfg_keys(tr, {"start_s", "duration_s", "rate_dps", "turn_deg"}, w)
    turn = math.radians(cfg_number(tr, "turn_deg", w))
    if "duration_s" in tr and "rate_dps" in tr:
        raise ConfigError(f"{w}: give duration_s or rate_dps, not both")
    if "duration_s" in tr or ("rate_dps" not in tr and rate_default is None):
        du = cfg_number(tr, "duration_s", w, positive=True)
    else:
        rate = math.radians(cfg_number(tr, "rate_dps", w, rate_default, positive=True))
        du = turn_duration_s(turn, rate, yaw_accel_rads2) if turn else 1.0
    return cfg_number(tr, "start_s", w), du, turn


def _straight_from_config(spec: Mapping[str, Any], where: str) -> StraightTarget:
    cfg_keys(spec, STRAIGHT_KEYS, where)
    yaw_accel = (math.radians(cfg_number(spec, "yaw_accel_dps2", where, positive=True))
                 if "yaw_accel_dps2" in spec else math.inf)
    rate_default = cfg_number(spec, "turn_rate_dps", where, positive=True) if "turn_rate_dps" in spec else None
    turns = [_turn_from_config(tr, f"{where}.turns[{i}]", yaw_accel, rate_default)
             for i, tr in enumerate(_tables(spec, "turns", where))]
    speeds = []
    for i, sp in enumerate(_tables(spec, "speeds", where)):
        w = f"{where}.speeds[{i}]"
        cfg_keys(sp, {"start_s", "speed_ms"}, w)
        speeds.append((cfg_number(sp, "start_s", w), cfg_number(sp, "speed_ms", w, nonneg=True)))
    try:
        return StraightTarget(
            start_ned_m=cfg_vector(spec, "start_m", where, (0.0, 0.0)),
            heading_rad=math.radians(cfg_number(spec, "heading_deg", where, 0.0)),
            speed_ms=cfg_number(spec, "speed_ms", where, 0.5, nonneg=True),
            turns=tuple(turns), speeds=tuple(speeds),
            accel_ms2=cfg_number(spec, "accel_ms2", where, 0.1, positive=True),
            yaw_accel_rads2=yaw_accel,
        )
    except ConfigError as e:
        raise ConfigError(str(e).replace("StraightTarget.", f"{where}.", 1)) from None
