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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class StraightTarget:
    """Constant speed along ``heading_rad`` from ``start_ned_m``, with optional
    scripted turns ``(start_s, duration_s, turn_rad)``: between ``start_s`` and
    ``start_s + duration_s`` the yaw rate is ``turn_rad / duration_s``
    (positive = clockwise). Turns must not overlap; times are absolute."""

    start_ned_m: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_ms: float = 0.5
    turns: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        w = "StraightTarget"
        object.__setattr__(self, "start_ned_m", _as_vec(self.start_ned_m, f"{w}.start_ned_m", (2,)))
        _check_num(self.heading_rad, f"{w}.heading_rad")
        _check_num(self.speed_ms, f"{w}.speed_ms", nonneg=True)
        turns = []
        for i, tr in enumerate(self.turns):
            if len(tr) != 3:
                raise ConfigError(f"{w}.turns[{i}]: must be (start_s, duration_s, turn_rad)")
            t0 = _check_num(tr[0], f"{w}.turns[{i}].start_s")
            du = _check_num(tr[1], f"{w}.turns[{i}].duration_s", positive=True)
            turns.append((t0, du, _check_num(tr[2], f"{w}.turns[{i}].turn_rad")))
        turns.sort()
        for i in range(1, len(turns)):
            if turns[i][0] < turns[i - 1][0] + turns[i - 1][1]:
                raise ConfigError(f"{w}.turns: turn starting at {turns[i][0]} s overlaps the previous one")
        object.__setattr__(self, "turns", tuple(turns))

    def yaw_rate_at(self, t: float) -> float:
        for t0, du, turn in self.turns:
            if t0 <= t < t0 + du:
                return turn / du
        return 0.0

    def initial(self, t_s: float = 0.0) -> TargetTruth:
        x, y = self.start_ned_m
        return _truth(float(t_s), x, y, wrap_pi(self.heading_rad), self.speed_ms, 0.0, 0.0,
                      self.yaw_rate_at(float(t_s)))

    def step(self, s: TargetTruth, dt: float, current_ned_ms=None) -> TargetTruth:
        """Exact: the step is cut at turn boundaries, each piece is an arc."""
        dt = float(dt)
        if not dt > 0.0:
            return s
        cn, ce = _current2(current_ned_ms)
        t, t_end = s.t, s.t + dt
        cuts = sorted({b for t0, du, _ in self.turns for b in (t0, t0 + du) if t < b < t_end} | {t_end})
        x, y, yaw = float(s.pos_ned_m[0]), float(s.pos_ned_m[1]), float(s.yaw_rad)
        for b in cuts:
            h = b - t
            x, y, yaw = arc2(x, y, yaw, self.speed_ms, self.yaw_rate_at(t), h)
            x += cn * h
            y += ce * h
            t = b
        return _truth(t_end, x, y, yaw, self.speed_ms, cn, ce, self.yaw_rate_at(t_end))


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

_KINDS = ("circle", "straight", "stationary")


def target_from_config(spec: Mapping[str, Any], *, where: str = "target"):
    """Build a target from a TOML-style table (angles in degrees, clockwise from north).

    - ``{"type": "circle", "radius_m": 60, "speed_ms": 0.5, "clockwise": true,
      "center_m": [0, 0], "start_angle_deg": 0, "start_m": [n, e], "k_orbit": 4,
      "k_chi": 0.5, "yaw_rate_max_rads": 0.2}`` (all but ``type`` optional;
      defaults as in :class:`CircleTarget`)
    - ``{"type": "straight", "speed_ms": 0.5, "heading_deg": 45, "start_m": [0, 0],
      "turns": [{"start_s": 100, "duration_s": 60, "turn_deg": 90}]}``
    - ``{"type": "stationary", "position_m": [0, 0], "heading_deg": 0}``
    """
    spec = cfg_table(spec, where)
    kind = cfg_type(spec, where, _KINDS)
    if kind == "circle":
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
    if kind == "straight":
        cfg_keys(spec, {"type", "speed_ms", "heading_deg", "start_m", "turns"}, where)
        turns = []
        raw = spec.get("turns", [])
        if isinstance(raw, (str, bytes, Mapping)) or not isinstance(raw, Sequence):
            raise ConfigError(f"{where}.turns: must be a list of tables")
        for i, tr in enumerate(raw):
            w = f"{where}.turns[{i}]"
            tr = cfg_table(tr, w)
            cfg_keys(tr, {"start_s", "duration_s", "turn_deg"}, w)
            turns.append((cfg_number(tr, "start_s", w), cfg_number(tr, "duration_s", w, positive=True),
                          math.radians(cfg_number(tr, "turn_deg", w))))
        try:
            return StraightTarget(
                start_ned_m=cfg_vector(spec, "start_m", where, (0.0, 0.0)),
                heading_rad=math.radians(cfg_number(spec, "heading_deg", where, 0.0)),
                speed_ms=cfg_number(spec, "speed_ms", where, 0.5, nonneg=True),
                turns=tuple(turns),
            )
        except ConfigError as e:
            raise ConfigError(str(e).replace("StraightTarget.", f"{where}.", 1)) from None
    cfg_keys(spec, {"type", "position_m", "heading_deg"}, where)
    return StationaryTarget(
        position_ned_m=cfg_vector(spec, "position_m", where, (0.0, 0.0)),
        yaw_rad=math.radians(cfg_number(spec, "heading_deg", where, 0.0)),
    )
