"""The sea a small surface vehicle feels beyond the current: waves and a fluctuating current.

Both are pure functions of ``(t, pos)`` drawn once from a seed, like every field of
:mod:`sitl.environment`, so a run is deterministic and plays the same at any speed-up. They enter
eq. (1) through the two disturbance arguments ``sitl.model.step`` already has: the velocity as
part of ``current_ned_ms`` (``d_v``) and the waves' yaw rate as ``rate_disturbance_rads``
(``d_omega``). First-order (wave-frequency) motion only: no drift force, no roll or heave.

**Waves** (:class:`WaveField`): a long-crested sea of significant height ``hs_m`` and peak period
``tp_s`` with the JONSWAP spectrum (DNV-RP-C205's form; ``gamma = 1`` is Pierson-Moskowitz),

    S_PM(w) = 5/16 Hs^2 wp^4 w^-5 exp(-5/4 (wp/w)^4),   wp = 2 pi / Tp
    S_J(w)  = (1 - 0.287 ln gamma) S_PM(w) gamma^exp(-(w - wp)^2 / (2 s^2 wp^2)),  s = 0.07 (w <= wp), 0.09

sampled into ``components`` frequencies, one drawn uniformly in each of equal bins over
[0.5 wp, 3 wp], each with amplitude ``a_i = sqrt(2 S(w_i) dw)`` and a random phase; the amplitudes are
then scaled so that ``4 sqrt(sum a_i^2 / 2) = Hs`` exactly (the band holds ~97 % of the spectrum;
the file's Hs is the sea's). Deep water, ``k_i = w_i^2 / g``. With ``d`` the unit vector the
waves travel towards (``direction_deg``, clockwise from north, as currents here) and
``theta_i = w_i t - k_i d.p + phi_i``:

    eta(t, p)   = sum a_i cos theta_i                               (elevation)
    u(t, p)     = d sum a_i w_i exp(-k_i z) cos theta_i              (orbital velocity at depth z = draft_m)
    r_w(t, p)   = yaw_per_slope * d/dt (d.grad eta) = yaw_per_slope sum a_i k_i w_i cos theta_i

The hull drifts with the water's orbital velocity (the waves here are 25 m long for Tp = 4 s, the
vehicles 1-2 m: they ride the orbit) and yaws with the wave slope scaled by ``yaw_per_slope``
(ours, default 0.5: no hydrodynamic model of the hull; a small catamaran yaws by a fraction of the
slope, most in quartering seas, which this heading-blind form averages).

**Turbulence** (:class:`TurbulentCurrent`): each horizontal component a first-order Gauss-Markov
process of standard deviation ``sigma_ms`` and correlation time ``tau_s`` (Fossen's model of a
slowly varying current), as its one-sided spectrum

    S(w) = (2 sigma^2 tau / pi) / (1 + (w tau)^2)

sampled by ``components`` log-spaced bins over [0.01, 100] / tau (a random frequency in each, random
phases), scaled to ``sigma_ms`` exactly; uniform in space (a gust of current covers the fleet).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpf_outer.errors import ConfigError

from .environment import cfg_keys, cfg_number, cfg_table

G_MS2 = 9.81


def jonswap(w: np.ndarray, hs_m: float, tp_s: float, gamma: float) -> np.ndarray:
    """The JONSWAP spectral density S(w), m^2 s / rad (module docstring), for ``w > 0``."""
    w = np.asarray(w, float)
    wp = 2.0 * math.pi / tp_s
    pm = 5.0 / 16.0 * hs_m ** 2 * wp ** 4 * w ** -5.0 * np.exp(-1.25 * (wp / w) ** 4)
    s = np.where(w <= wp, 0.07, 0.09)
    return (1.0 - 0.287 * math.log(gamma)) * pm * gamma ** np.exp(-((w - wp) ** 2) / (2.0 * s ** 2 * wp ** 2))


def _pos2(pos_ned_m) -> tuple[float, float]:
    return float(pos_ned_m[0]), float(pos_ned_m[1])


def _out(vn: float, ve: float, pos_ned_m) -> np.ndarray:
    return np.array((vn, ve)) if len(pos_ned_m) == 2 else np.array((vn, ve, 0.0))


class WaveField:
    """A sampled sea (module docstring): ``velocity_ned(t, pos)``, ``yaw_rate(t, pos)``, ``elevation(t, pos)``."""

    def __init__(self, hs_m: float, tp_s: float, direction_rad: float, rng: np.random.Generator, *,
                 gamma: float = 3.3, components: int = 32, draft_m: float = 0.0, yaw_per_slope: float = 0.5):
        self.hs_m, self.tp_s, self.gamma = hs_m, tp_s, gamma
        wp = 2.0 * math.pi / tp_s
        edges = np.linspace(0.5 * wp, 3.0 * wp, components + 1)
        dw = edges[1] - edges[0]
        self.w = edges[:-1] + dw * rng.random(components)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, components)
        a = np.sqrt(2.0 * jonswap(self.w, hs_m, tp_s, gamma) * dw)
        m0 = float(np.sum(a * a) / 2.0)
        self.a = a * (hs_m / (4.0 * math.sqrt(m0))) if m0 > 0.0 else a
        self.k = self.w ** 2 / G_MS2
        self.d = (math.cos(direction_rad), math.sin(direction_rad))
        self._u = self.a * self.w * np.exp(-self.k * draft_m)     # orbital speed amplitudes at the draft
        self._r = yaw_per_slope * self.a * self.k * self.w        # yaw-rate amplitudes
        self._memo = (None, None)        # the phases of the last (t, n, e): velocity and yaw rate ask in turn

    def _cos(self, t: float, pos_ned_m) -> np.ndarray:
        n, e = _pos2(pos_ned_m)
        key = (t, n, e)
        if self._memo[0] != key:
            self._memo = (key, np.cos(self.w * t - self.k * (self.d[0] * n + self.d[1] * e) + self.phase))
        return self._memo[1]

    def elevation(self, t: float, pos_ned_m) -> float:
        return float(self.a @ self._cos(t, pos_ned_m))

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        u = float(self._u @ self._cos(t, pos_ned_m))
        return _out(u * self.d[0], u * self.d[1], pos_ned_m)

    def yaw_rate(self, t: float, pos_ned_m) -> float:
        return float(self._r @ self._cos(t, pos_ned_m))


class TurbulentCurrent:
    """A current fluctuating as a first-order Gauss-Markov process per horizontal axis (module docstring)."""

    def __init__(self, sigma_ms: float, tau_s: float, rng: np.random.Generator, *, components: int = 64):
        self.sigma_ms, self.tau_s = sigma_ms, tau_s
        edges = np.geomspace(0.01 / tau_s, 100.0 / tau_s, components + 1)
        dw = np.diff(edges)
        self.w = np.empty((2, components))
        self.phase = rng.uniform(0.0, 2.0 * math.pi, (2, components))
        self.amp = np.empty((2, components))
        for ax in range(2):
            self.w[ax] = edges[:-1] + dw * rng.random(components)
            s = (2.0 * sigma_ms ** 2 * tau_s / math.pi) / (1.0 + (self.w[ax] * tau_s) ** 2)
            a = np.sqrt(2.0 * s * dw)
            var = float(np.sum(a * a) / 2.0)
            self.amp[ax] = a * (sigma_ms / math.sqrt(var)) if var > 0.0 else a

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        c = np.cos(self.w * t + self.phase)
        return _out(float(self.amp[0] @ c[0]), float(self.amp[1] @ c[1]), pos_ned_m)

    def yaw_rate(self, t: float, pos_ned_m) -> float:
        return 0.0


@dataclass(frozen=True)
class Sea:
    """Waves and turbulence together, as the model's two disturbances: ``velocity_ned`` (added to the
    current) and ``yaw_rate`` (added to the rate disturbance). Either part may be None."""

    waves: WaveField | None = None
    turbulence: TurbulentCurrent | None = None

    def velocity_ned(self, t: float, pos_ned_m) -> np.ndarray:
        v = np.zeros(len(pos_ned_m))
        for part in (self.waves, self.turbulence):
            if part is not None:
                v = v + part.velocity_ned(t, pos_ned_m)
        return v

    def yaw_rate(self, t: float, pos_ned_m) -> float:
        return 0.0 if self.waves is None else self.waves.yaw_rate(t, pos_ned_m)

    def velocity_3sigma_ms(self) -> float:
        """Three standard deviations of ``|velocity_ned|``'s parts, added: what the gain bounds (12)/(19)
        are given for the sea. The sup of a sum of sinusoids (the sum of the amplitudes, where all the
        phases line up) is some ten times the rms for 32 components and is never met; a Gaussian sea
        passes 3 sigma a few times in a thousand."""
        v = 0.0 if self.waves is None else 3.0 * math.sqrt(float(np.sum(self.waves._u ** 2)) / 2.0)
        if self.turbulence is not None:
            v += 3.0 * math.sqrt(2.0) * self.turbulence.sigma_ms      # both axes
        return v

    def yaw_rate_3sigma_rads(self) -> float:
        """Three standard deviations of the waves' yaw rate, as :meth:`velocity_3sigma_ms`."""
        return 0.0 if self.waves is None else 3.0 * math.sqrt(float(np.sum(self.waves._r ** 2)) / 2.0)


def _components(spec: Mapping[str, Any], where: str, default: int) -> int:
    n = spec.get("components", default)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 1024:
        raise ConfigError(f"{where}.components: an integer in 1..1024, got {n!r}")
    return n


def waves_from_config(spec: Mapping[str, Any], rng: np.random.Generator, where: str = "environment.waves") -> WaveField:
    """``{hs_m, tp_s, direction_deg = 0, gamma = 3.3, components = 32, draft_m = 0, yaw_per_slope = 0.5}``."""
    spec = cfg_table(spec, where)
    cfg_keys(spec, {"hs_m", "tp_s", "direction_deg", "gamma", "components", "draft_m", "yaw_per_slope"}, where)
    gamma = cfg_number(spec, "gamma", where, 3.3)
    if not 1.0 <= gamma <= 7.0:
        raise ConfigError(f"{where}.gamma: the JONSWAP peak enhancement, 1 (Pierson-Moskowitz) to 7, got {gamma!r}")
    return WaveField(cfg_number(spec, "hs_m", where, nonneg=True), cfg_number(spec, "tp_s", where, positive=True),
                     math.radians(cfg_number(spec, "direction_deg", where, 0.0)), rng, gamma=gamma,
                     components=_components(spec, where, 32), draft_m=cfg_number(spec, "draft_m", where, 0.0, nonneg=True),
                     yaw_per_slope=cfg_number(spec, "yaw_per_slope", where, 0.5, nonneg=True))


def turbulence_from_config(spec: Mapping[str, Any], rng: np.random.Generator,
                           where: str = "environment.turbulence") -> TurbulentCurrent:
    """``{sigma_ms, tau_s, components = 64}``."""
    spec = cfg_table(spec, where)
    cfg_keys(spec, {"sigma_ms", "tau_s", "components"}, where)
    return TurbulentCurrent(cfg_number(spec, "sigma_ms", where, nonneg=True),
                            cfg_number(spec, "tau_s", where, positive=True), rng,
                            components=_components(spec, where, 64))


def sea_from_config(env: Mapping[str, Any], seed: int, where: str = "environment") -> Sea | None:
    """The ``waves`` and ``turbulence`` of an ``[environment]`` table, their random frequencies and
    phases from children 4 and 5 of ``SeedSequence(seed)`` (children 0-3 are the simulation's noise and
    loss streams and the navigation's); None when there are neither."""
    if "waves" not in env and "turbulence" not in env:
        return None
    waves = turb = None
    if "waves" in env:
        waves = waves_from_config(env["waves"], np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(4,))),
                                  f"{where}.waves")
    if "turbulence" in env:
        turb = turbulence_from_config(env["turbulence"],
                                      np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(5,))),
                                      f"{where}.turbulence")
    return Sea(waves, turb)


__all__ = ["G_MS2", "Sea", "TurbulentCurrent", "WaveField", "jonswap", "sea_from_config",
           "turbulence_from_config", "waves_from_config"]
