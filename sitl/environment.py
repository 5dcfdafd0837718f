"""Disturbances of eq. (1): current fields ``d_v`` and a body-rate disturbance ``d_omega``.

Every current field has one method::

    velocity_ned(t: float, pos_ned_m: np.ndarray) -> np.ndarray

returning the water velocity (NED, m/s) at time ``t`` and position
``pos_ned_m``, with the shape of ``pos_ned_m`` (2 or 3). Fields are
horizontal: the down component is 0 unless a 3-component velocity is
configured. Every field is a pure function of ``(t, pos)`` so a simulation
stays deterministic and can be replayed at any speed-up.

Directions in configs are where the water flows TO, in degrees clockwise from
north (a current with ``direction_deg = 90`` sets a vehicle drifting east).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional, Protocol

import numpy as np

from mpf_outer.errors import ConfigError

GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0


class CurrentField(Protocol):
    def velocity_ned(self, t: float, pos_ned_m: np.ndarray) -> np.ndarray: ...


def _out(vn: float, ve: float, vd: float, pos_ned_m) -> np.ndarray:
    if len(pos_ned_m) == 2:
        return np.array((vn, ve))
    return np.array((vn, ve, vd))


def _as_vec(value, name: str, lengths=(2, 3)) -> tuple[float, ...]:
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: must be a list of numbers, got {value!r}") from None
    if a.size not in lengths or not np.all(np.isfinite(a)):
        raise ConfigError(
            f"{name}: must be {' or '.join(map(str, lengths))} finite numbers, got {value!r}"
        )
    return tuple(float(v) for v in a)


def _check_num(value, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name}: must be a finite number, got {value!r}")
    if positive and value <= 0.0:
        raise ConfigError(f"{name}: must be > 0, got {value!r}")
    if nonneg and value < 0.0:
        raise ConfigError(f"{name}: must be >= 0, got {value!r}")
    return float(value)


# --------------------------------------------------------------------------- fields


@dataclass(frozen=True)
class NoCurrent:
    """Still water."""

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        return np.zeros(len(pos_ned_m))


@dataclass(frozen=True)
class ConstantCurrent:
    """Uniform, steady current ``vel_ned_ms`` (2 or 3 components)."""

    vel_ned_ms: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "vel_ned_ms", _as_vec(self.vel_ned_ms, "ConstantCurrent.vel_ned_ms"))

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        v = self.vel_ned_ms
        return _out(v[0], v[1], v[2] if len(v) == 3 else 0.0, pos_ned_m)


@dataclass(frozen=True)
class RotatingCurrent:
    """A uniform current of constant strength whose direction turns at a constant rate, a tidal
    stream's rotation (in the open sea over a tidal cycle; here as fast as a scenario needs):

        v(t) = speed_ms [cos psi(t), sin psi(t)],   psi(t) = direction_rad + 2 pi t / period_s

    clockwise seen from above for ``period_s > 0`` (north, then east), anticlockwise for < 0."""

    speed_ms: float
    direction_rad: float
    period_s: float

    def __post_init__(self) -> None:
        _check_num(self.speed_ms, "RotatingCurrent.speed_ms", nonneg=True)
        _check_num(self.direction_rad, "RotatingCurrent.direction_rad")
        _check_num(self.period_s, "RotatingCurrent.period_s")
        if self.period_s == 0.0:
            raise ConfigError("RotatingCurrent.period_s: must be non-zero (negative turns anticlockwise)")

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        psi = self.direction_rad + 2.0 * math.pi * t / self.period_s
        return _out(self.speed_ms * math.cos(psi), self.speed_ms * math.sin(psi), 0.0, pos_ned_m)


@dataclass(frozen=True)
class SlowlyVaryingCurrent:
    """A uniform current whose direction and magnitude drift slowly in time.

    ``v(t) = mean + amplitude * m(t) * [cos psi(t), sin psi(t)]`` with::

        psi(t) = phase + 2 pi t / T                  (perturbation turns once per T)
        m(t)   = (1 + sin(2 pi t / (G T) + phase)) / 2,    G = golden ratio

    so ``|v(t) - mean| <= amplitude_ms``, nothing varies faster than period
    ``T = period_s``, the two incommensurate periods never repeat exactly and
    the long-run average is ``mean_ned_ms``. Horizontal only: a 3rd mean
    component is passed through unchanged.
    """

    mean_ned_ms: tuple[float, ...]
    amplitude_ms: float
    period_s: float
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_ned_ms", _as_vec(self.mean_ned_ms, "SlowlyVaryingCurrent.mean_ned_ms"))
        _check_num(self.amplitude_ms, "SlowlyVaryingCurrent.amplitude_ms", nonneg=True)
        _check_num(self.period_s, "SlowlyVaryingCurrent.period_s", positive=True)
        _check_num(self.phase_rad, "SlowlyVaryingCurrent.phase_rad")

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        w = 2.0 * math.pi / self.period_s
        psi = self.phase_rad + w * t
        m = 0.5 * (1.0 + math.sin(w * t / GOLDEN + self.phase_rad))
        a = self.amplitude_ms * m
        mean = self.mean_ned_ms
        return _out(mean[0] + a * math.cos(psi), mean[1] + a * math.sin(psi),
                    mean[2] if len(mean) == 3 else 0.0, pos_ned_m)


class SpatialCurrent(ABC):
    """Base of the steady, space-varying fields (:class:`ShearCurrent`, :class:`VortexCurrent`)."""

    @abstractmethod
    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        """The current at ``pos_ned_m`` (steady: independent of ``t``)."""


@dataclass(frozen=True)
class ShearCurrent(SpatialCurrent):
    """A linear (steady) field: ``v(p) = base + G (p_h - origin)``.

    ``p_h`` is the horizontal part of the position, ``G`` (``gradient_per_s``,
    2x2, row = velocity component, column = position component) the constant
    velocity gradient. The usual channel shear "flow towards f whose speed
    grows by s per metre along a" is ``G = s f a^T`` (see
    :func:`current_from_config`).
    """

    base_ned_ms: tuple[float, ...]
    gradient_per_s: tuple[tuple[float, float], tuple[float, float]]
    origin_ned_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_ned_ms", _as_vec(self.base_ned_ms, "ShearCurrent.base_ned_ms"))
        try:
            G = np.asarray(self.gradient_per_s, dtype=float)
        except (TypeError, ValueError):
            G = np.full(1, np.nan)
        if G.shape != (2, 2) or not np.all(np.isfinite(G)):
            raise ConfigError(f"ShearCurrent.gradient_per_s: must be a finite 2x2 matrix, got {self.gradient_per_s!r}")
        object.__setattr__(self, "gradient_per_s", ((float(G[0, 0]), float(G[0, 1])), (float(G[1, 0]), float(G[1, 1]))))
        object.__setattr__(self, "origin_ned_m", _as_vec(self.origin_ned_m, "ShearCurrent.origin_ned_m", (2,)))

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        dn = float(pos_ned_m[0]) - self.origin_ned_m[0]
        de = float(pos_ned_m[1]) - self.origin_ned_m[1]
        (g00, g01), (g10, g11) = self.gradient_per_s
        b = self.base_ned_ms
        return _out(b[0] + g00 * dn + g01 * de, b[1] + g10 * dn + g11 * de,
                    b[2] if len(b) == 3 else 0.0, pos_ned_m)


@dataclass(frozen=True)
class VortexCurrent(SpatialCurrent):
    """A steady Rankine vortex: solid-body rotation inside the core, potential outside.

    Tangential speed at distance ``r`` from ``center_ned_m``::

        u(r) = peak_speed_ms * r / r_c     for r <= r_c    (r_c = core_radius_m)
        u(r) = peak_speed_ms * r_c / r     for r >  r_c

    directed clockwise seen from above (north -> east) when ``clockwise``.
    """

    center_ned_m: tuple[float, float]
    core_radius_m: float
    peak_speed_ms: float
    clockwise: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_ned_m", _as_vec(self.center_ned_m, "VortexCurrent.center_ned_m", (2,)))
        _check_num(self.core_radius_m, "VortexCurrent.core_radius_m", positive=True)
        _check_num(self.peak_speed_ms, "VortexCurrent.peak_speed_ms", nonneg=True)
        if not isinstance(self.clockwise, bool):
            raise ConfigError(f"VortexCurrent.clockwise: must be true or false, got {self.clockwise!r}")

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        dn = float(pos_ned_m[0]) - self.center_ned_m[0]
        de = float(pos_ned_m[1]) - self.center_ned_m[1]
        r = math.hypot(dn, de)
        rc = self.core_radius_m
        # u(r) / r, so the tangent (-de, dn) needs no normalisation
        k = self.peak_speed_ms / rc if r <= rc else self.peak_speed_ms * rc / (r * r)
        if not self.clockwise:
            k = -k
        return _out(-de * k, dn * k, 0.0, pos_ned_m)


@dataclass(frozen=True)
class SumCurrent:
    """The superposition of several fields (e.g. a vortex drifting in a tide)."""

    fields: tuple[Any, ...]

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        total = np.zeros(len(pos_ned_m))
        for f in self.fields:
            total = total + f.velocity_ned(t, pos_ned_m)
        return total


# --------------------------------------------------------------------------- rate disturbance


@dataclass(frozen=True)
class RateDisturbance:
    """A constant body-rate disturbance ``d_omega`` of eq. (1).

    ``rate_disturbance_rads`` is one number (the yaw rate ``r``; in 3D applied
    to the z body axis) or three (p, q, r) for a 3D vehicle.
    """

    rate_disturbance_rads: tuple[float, ...] = (0.0,)

    def __post_init__(self) -> None:
        v = self.rate_disturbance_rads
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = (v,)
        object.__setattr__(self, "rate_disturbance_rads",
                           _as_vec(v, "RateDisturbance.rate_disturbance_rads", (1, 3)))

    def value(self, t: float, dim: int) -> np.ndarray:
        """``d_omega`` at time ``t`` (constant) for a vehicle of dimension ``dim``: shape (1,) or (3,)."""
        d = self.rate_disturbance_rads
        if dim == 2:
            if len(d) != 1:
                raise ValueError("RateDisturbance: three body rates given for a planar vehicle")
            return np.array(d)
        return np.array(d) if len(d) == 3 else np.array((0.0, 0.0, d[0]))


@dataclass(frozen=True)
class Environment:
    """The disturbances one simulation applies: a current field and a rate disturbance."""

    current: Any = field(default_factory=NoCurrent)
    rate_disturbance: RateDisturbance = field(default_factory=RateDisturbance)


# --------------------------------------------------------------------------- config

def cfg_table(spec, where: str) -> Mapping[str, Any]:
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
    return spec


def cfg_keys(spec: Mapping[str, Any], allowed, where: str) -> None:
    """Reject keys of ``spec`` not in ``allowed``, naming them."""
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))} "
            f"(allowed: {', '.join(sorted(allowed))})"
        )


def cfg_number(spec: Mapping[str, Any], key: str, where: str, default: Optional[float] = None,
               *, positive: bool = False, nonneg: bool = False) -> float:
    """``spec[key]`` as a finite float (``default`` when absent; required when no default)."""
    if key not in spec:
        if default is None:
            raise ConfigError(f"{where}.{key}: required")
        return float(default)
    return _check_num(spec[key], f"{where}.{key}", positive=positive, nonneg=nonneg)


def cfg_vector(spec: Mapping[str, Any], key: str, where: str, default=None, lengths=(2,)) -> tuple[float, ...]:
    if key not in spec:
        if default is None:
            raise ConfigError(f"{where}.{key}: required")
        return tuple(float(v) for v in default)
    value = spec[key]
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(f"{where}.{key}: must be a list of numbers, got {value!r}")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise ConfigError(f"{where}.{key}: must be a list of numbers, got {value!r}")
    return _as_vec(value, f"{where}.{key}", lengths)


def cfg_bool(spec: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
    if key not in spec:
        return default
    v = spec[key]
    if not isinstance(v, bool):
        raise ConfigError(f"{where}.{key}: must be true or false, got {v!r}")
    return v


def cfg_type(spec: Mapping[str, Any], where: str, kinds) -> str:
    if "type" not in spec:
        raise ConfigError(f"{where}.type: required (one of {', '.join(map(repr, kinds))})")
    kind = spec["type"]
    if kind not in kinds:
        raise ConfigError(f"{where}.type: unknown type {kind!r} (expected one of {', '.join(map(repr, kinds))})")
    return kind


def _velocity(spec: Mapping[str, Any], where: str, *, required: bool = True) -> tuple[float, ...]:
    """A velocity given either as ``vel_ned_ms`` or as ``speed_ms`` + ``direction_deg``."""
    polar = "speed_ms" in spec or "direction_deg" in spec
    if "vel_ned_ms" in spec:
        if polar:
            raise ConfigError(f"{where}: give either vel_ned_ms or speed_ms/direction_deg, not both")
        return cfg_vector(spec, "vel_ned_ms", where, lengths=(2, 3))
    if not polar and not required:
        return (0.0, 0.0)
    if not polar:
        raise ConfigError(f"{where}: required: vel_ned_ms, or speed_ms and direction_deg")
    speed = cfg_number(spec, "speed_ms", where, nonneg=True)
    direction = math.radians(cfg_number(spec, "direction_deg", where))
    return (speed * math.cos(direction), speed * math.sin(direction))


def _no_current(spec: Mapping[str, Any], where: str) -> NoCurrent:
    cfg_keys(spec, {"type"}, where)
    return NoCurrent()


def _constant_current(spec: Mapping[str, Any], where: str) -> ConstantCurrent:
    cfg_keys(spec, {"type", "vel_ned_ms", "speed_ms", "direction_deg"}, where)
    return ConstantCurrent(_velocity(spec, where))


def _slowly_varying_current(spec: Mapping[str, Any], where: str) -> SlowlyVaryingCurrent:
    """The mean as either velocity form; the phase from ``phase_deg`` or drawn from ``seed``."""
    cfg_keys(spec, {"type", "vel_ned_ms", "speed_ms", "direction_deg", "amplitude_ms",
                    "period_s", "phase_deg", "seed"}, where)
    if "phase_deg" in spec and "seed" in spec:
        raise ConfigError(f"{where}: give either phase_deg or seed, not both")
    if "seed" in spec:
        seed = spec["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{where}.seed: must be an integer >= 0, got {seed!r}")
        phase = float(np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi))
    else:
        phase = math.radians(cfg_number(spec, "phase_deg", where, 0.0))
    return SlowlyVaryingCurrent(
        _velocity(spec, where),
        cfg_number(spec, "amplitude_ms", where, nonneg=True),
        cfg_number(spec, "period_s", where, positive=True),
        phase,
    )


def _rotating_current(spec: Mapping[str, Any], where: str) -> RotatingCurrent:
    cfg_keys(spec, {"type", "speed_ms", "direction_deg", "period_s"}, where)
    period = cfg_number(spec, "period_s", where)
    if period == 0.0:
        raise ConfigError(f"{where}.period_s: must be non-zero (seconds per turn; negative turns anticlockwise)")
    return RotatingCurrent(cfg_number(spec, "speed_ms", where, nonneg=True),
                           math.radians(cfg_number(spec, "direction_deg", where, 0.0)), period)


def _shear_current(spec: Mapping[str, Any], where: str) -> ShearCurrent:
    """Either the general form (``vel_ned_ms`` + ``gradient_per_s``) or the channel shear
    (``speed_ms``, ``direction_deg``, ``shear_per_s``, ``axis_deg``)."""
    cfg_keys(spec, {"type", "vel_ned_ms", "speed_ms", "direction_deg", "shear_per_s",
                    "axis_deg", "gradient_per_s", "origin_m"}, where)
    origin = cfg_vector(spec, "origin_m", where, (0.0, 0.0))
    if "gradient_per_s" in spec:
        return _shear_from_gradient(spec, where, origin)
    if "vel_ned_ms" in spec:
        raise ConfigError(f"{where}: vel_ned_ms goes with gradient_per_s; use speed_ms/direction_deg with shear_per_s")
    speed = cfg_number(spec, "speed_ms", where, nonneg=True)
    direction_deg = cfg_number(spec, "direction_deg", where)
    shear = cfg_number(spec, "shear_per_s", where)
    axis = math.radians(cfg_number(spec, "axis_deg", where, direction_deg + 90.0))
    f = np.array((math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))))
    a = np.array((math.cos(axis), math.sin(axis)))
    G = shear * np.outer(f, a)
    return ShearCurrent(tuple(speed * f), tuple(map(tuple, G.tolist())), origin)


def _shear_from_gradient(spec: Mapping[str, Any], where: str, origin) -> ShearCurrent:
    """The general shear: ``vel_ned_ms`` at ``origin`` and the 2x2 ``gradient_per_s``."""
    if "shear_per_s" in spec or "axis_deg" in spec or "vel_ned_ms" not in spec:
        raise ConfigError(
            f"{where}: gradient_per_s goes with vel_ned_ms (not speed_ms/direction_deg/"
            "shear_per_s/axis_deg)"
        )
    base = cfg_vector(spec, "vel_ned_ms", where, lengths=(2, 3))
    G = spec["gradient_per_s"]
    try:
        Ga = np.asarray(G, dtype=float)
        ok = Ga.shape == (2, 2) and bool(np.all(np.isfinite(Ga)))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"{where}.gradient_per_s: must be a finite 2x2 matrix, got {G!r}")
    return ShearCurrent(base, tuple(map(tuple, Ga.tolist())), origin)


def _vortex_current(spec: Mapping[str, Any], where: str) -> VortexCurrent:
    cfg_keys(spec, {"type", "center_m", "core_radius_m", "peak_speed_ms", "clockwise"}, where)
    return VortexCurrent(
        cfg_vector(spec, "center_m", where, (0.0, 0.0)),
        cfg_number(spec, "core_radius_m", where, positive=True),
        cfg_number(spec, "peak_speed_ms", where, nonneg=True),
        cfg_bool(spec, "clockwise", where, True),
    )


def _sum_current(spec: Mapping[str, Any], where: str) -> SumCurrent:
    """Each of ``fields`` built by :func:`current_from_config`, named by its index."""
    cfg_keys(spec, {"type", "fields"}, where)
    items = spec.get("fields")
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Sequence) or not items:
        raise ConfigError(f"{where}.fields: must be a non-empty list of current tables")
    return SumCurrent(tuple(current_from_config(s, where=f"{where}.fields[{i}]") for i, s in enumerate(items)))


_CURRENTS = {
    "none": _no_current,
    "constant": _constant_current,
    "slowly_varying": _slowly_varying_current,
    "rotating": _rotating_current,
    "shear": _shear_current,
    "vortex": _vortex_current,
    "sum": _sum_current,
}
"""Each current ``type`` and the function that builds it from its table ``(spec, where)``."""

_KINDS = tuple(_CURRENTS)


def current_from_config(spec: Mapping[str, Any], *, where: str = "environment.current"):
    """Build a current field from a TOML-style table.

    Directions (``direction_deg``, ``axis_deg``) are where the water flows TO /
    the direction along which speed grows, degrees clockwise from north.

    - ``{"type": "none"}``
    - ``{"type": "constant", "speed_ms": 0.25, "direction_deg": 45}`` or
      ``{"type": "constant", "vel_ned_ms": [0.1, 0.2]}`` (2 or 3 numbers)
    - ``{"type": "slowly_varying", "speed_ms": 0.25, "direction_deg": 45,
      "amplitude_ms": 0.05, "period_s": 600}`` (mean as either velocity form;
      optional ``phase_deg`` or an integer ``seed`` that draws the phase)
    - ``{"type": "rotating", "speed_ms": 0.5, "direction_deg": 0, "period_s": 600}``: constant
      strength, the direction turning once per ``period_s`` (clockwise; negative: anticlockwise)
    - ``{"type": "shear", "speed_ms": 0.2, "direction_deg": 90, "shear_per_s": 0.002,
      "axis_deg": 0, "origin_m": [0, 0]}``: flow towards ``direction_deg`` whose
      speed is ``speed_ms + shear_per_s * (distance from origin along axis_deg)``;
      ``axis_deg`` defaults to ``direction_deg + 90`` (cross-stream shear). Or the
      general form ``{"type": "shear", "vel_ned_ms": [..], "gradient_per_s":
      [[..], [..]], "origin_m": [..]}``.
    - ``{"type": "vortex", "center_m": [0, 0], "core_radius_m": 30,
      "peak_speed_ms": 0.3, "clockwise": true}`` (Rankine, see :class:`VortexCurrent`)
    - ``{"type": "sum", "fields": [{...}, {...}]}``
    """
    spec = cfg_table(spec, where)
    kind = cfg_type(spec, where, _KINDS)
    return _CURRENTS[kind](spec, where)


def rate_disturbance_from_config(value, *, where: str = "environment.rate_disturbance_rads") -> RateDisturbance:
    """``0.02`` (yaw rate) or ``[p, q, r]`` in rad/s."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return RateDisturbance((_check_num(value, where),))
    if (isinstance(value, (str, bytes)) or not isinstance(value, Sequence)
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
        raise ConfigError(f"{where}: must be a number or a list of 3 numbers, got {value!r}")
    return RateDisturbance(_as_vec(value, where, (1, 3)))


def environment_from_config(spec: Mapping[str, Any], *, where: str = "environment") -> Environment:
    """``{"current": {...}, "rate_disturbance_rads": 0.0}``; both keys optional."""
    spec = cfg_table(spec, where)
    cfg_keys(spec, {"current", "rate_disturbance_rads"}, where)
    current = current_from_config(spec["current"], where=f"{where}.current") if "current" in spec else NoCurrent()
    rd = (rate_disturbance_from_config(spec["rate_disturbance_rads"], where=f"{where}.rate_disturbance_rads")
          if "rate_disturbance_rads" in spec else RateDisturbance())
    return Environment(current, rd)
