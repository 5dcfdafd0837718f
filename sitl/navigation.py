"""A vehicle's own navigation as a real one has it: position error, heading noise and the filter's delay.

The pose a real small surface vehicle reports is not the truth. Its GNSS(/INS) solution wanders:

    e_pos(t_k) = w_k + b_k,                        w_k ~ N(0, pos_sigma_m^2 I), white per solution
    b_k = phi b_{k-1} + sqrt(1 - phi^2) drift_sigma_m n_k,   phi = exp(-(t_k - t_{k-1}) / drift_tau_s)

``b`` a first-order Gauss-Markov drift per horizontal axis (stationary standard deviation
``drift_sigma_m``, correlation time ``drift_tau_s``; exact discretisation for any solution
interval, so the SITL's uneven message instants and the simulation's control instants see the same
process), ``w`` the white noise left in the solution. The heading error is the same in one
dimension: white ``heading_sigma_deg`` plus a Gauss-Markov bias ``heading_drift_sigma_deg`` over
``heading_drift_tau_s`` (an AHRS's magnetometer and gyro-bias error wanders; it does not jump).
And the solution is late: the pose reported at ``t`` is the truth at ``t - delay_s`` (a navigation
filter's latency plus the autopilot's telemetry pipeline), with the errors of the solution made at
``t``.

Values to start from, by class of source (datasheets and the small-AUV/USV literature, not one
product): a standard single-frequency GNSS receiver (u-blox M8/F9 class, SBAS) gives a CEP of ~2 m,
i.e. ~1-1.5 m 1-sigma per axis, most of it slow multipath/ionosphere drift correlated over tens of
seconds to minutes, plus a few decimetres of white noise per fix; the heading of a small USV or a
LAUV-class vehicle's AHRS/INS is good to 0.5-1 deg; an ArduPilot EKF3 and its telemetry add on the
order of 0.1-0.3 s. A navigation filter fusing GNSS with an IMU passes the receiver's slow drift
through whole but smooths its per-fix white noise to centimetres at its output rate; raw white
noise of decimetres at 10 Hz on the controller's input would be a vehicle with no filter. The default of every value is 0 (perfect navigation): a fleet file without
``[navigation]`` runs as before.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from mpf_outer.errors import ConfigError


@dataclass(frozen=True)
class NavConfig:
    """The navigation error model (module docstring); every field >= 0, 0 = none of that error.

    ``rate_hz`` is how often the navigation solution is made in the in-process simulation (the SITL
    makes one per telemetry message, at the rates the node asked for)."""

    pos_sigma_m: float = 0.0        # white, per horizontal axis
    drift_sigma_m: float = 0.0      # Gauss-Markov, stationary 1-sigma per horizontal axis
    drift_tau_s: float = 60.0       # its correlation time
    heading_sigma_deg: float = 0.0  # white
    heading_drift_sigma_deg: float = 0.0   # Gauss-Markov bias, stationary 1-sigma
    heading_drift_tau_s: float = 120.0     # its correlation time
    delay_s: float = 0.0            # the solution's age when it is reported
    rate_hz: float = 10.0           # solutions per second (simulation)

    def __post_init__(self) -> None:
        _check(self, "navigation")

    @property
    def is_perfect(self) -> bool:
        return not (self.pos_sigma_m or self.drift_sigma_m or self.heading_sigma_deg
                    or self.heading_drift_sigma_deg or self.delay_s)


def _check(c: NavConfig, where: str) -> None:
    for f in fields(c):
        v = getattr(c, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
            raise ConfigError(f"{where}.{f.name}: must be a finite number >= 0, got {v!r}")
    for name in ("drift_tau_s", "heading_drift_tau_s"):
        if getattr(c, name) <= 0.0:
            raise ConfigError(f"{where}.{name}: must be > 0 (the drift's correlation time), got {getattr(c, name)!r}")
    if c.rate_hz <= 0.0:
        raise ConfigError(f"{where}.rate_hz: must be > 0 (navigation solutions per second), got {c.rate_hz!r}")
    if c.delay_s > 10.0:
        raise ConfigError(f"{where}.delay_s: at most 10 s (a navigation solution that old is a failure, "
                          f"not a delay), got {c.delay_s!r}")


def nav_config_from_mapping(spec: Mapping[str, Any] | None, where: str = "navigation") -> NavConfig | None:
    """A ``[navigation]`` table as a :class:`NavConfig`; None for no table or an empty one (perfect
    navigation). Unknown keys are refused, naming them."""
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
    if not spec:
        return None
    known = [f.name for f in fields(NavConfig)]
    bad = sorted(set(spec) - set(known))
    if bad:
        raise ConfigError(f"{where}.{bad[0]}: unknown key; known: {', '.join(known)}")
    try:
        return NavConfig(**spec)
    except ConfigError as e:      # named as the table it came from (vehicles[1].navigation.delay_s)
        raise ConfigError(str(e).replace("navigation.", f"{where}.", 1)) from None


@dataclass(frozen=True, slots=True)
class NavSolution:
    """What the navigation reports at ``t``: position (NED, m), yaw (rad, wrapped), and the other
    truth fields recorded with the pose (e.g. ground velocity and yaw rate), all as of ``t - delay``."""

    t: float
    pos_ned_m: np.ndarray
    yaw_rad: float
    extra: np.ndarray


def _gauss_markov(b, dt: float, tau_s: float, sigma: float, n):
    """One exact step of ``db/dt = -b / tau + w`` of stationary spread ``sigma``: ``phi b + sqrt(1 - phi^2) sigma n``."""
    phi = math.exp(-dt / tau_s)
    return phi * b + math.sqrt(max(0.0, 1.0 - phi * phi)) * sigma * n


class Navigation:
    """One vehicle's navigation: fed the truth as it happens (:meth:`record`), asked for the solution
    at an instant (:meth:`solution`); its errors from its own generator, so a run is deterministic for
    a seed. A solution asked twice at one instant is the same solution (the SITL's position and
    attitude messages of one instant agree)."""

    def __init__(self, cfg: NavConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self._hist: deque = deque()        # (t, flat truth: pos..., yaw unwrapped, extra...)
        self._drift = None                 # b, drawn from its stationary law at the first solution
        self._yaw_drift = 0.0
        self._last: NavSolution | None = None
        self._dim = 2

    def record(self, t: float, pos_ned_m, yaw_rad: float, extra=()) -> None:
        """The truth at ``t`` (times increasing). History older than the delay needs is dropped."""
        h = self._hist
        if h:
            prev_yaw = h[-1][1][self._dim]
            yaw_rad = prev_yaw + math.remainder(yaw_rad - prev_yaw, 2.0 * math.pi)
        self._dim = len(pos_ned_m)
        h.append((float(t), np.concatenate((np.asarray(pos_ned_m, float), [yaw_rad], np.asarray(extra, float)))))
        keep_from = t - self.cfg.delay_s - 1.0
        while len(h) > 2 and h[1][0] <= keep_from:
            h.popleft()

    def _truth_at(self, t: float) -> np.ndarray:
        """The recorded truth at ``t``, linear between records; the oldest / newest record outside them."""
        h = self._hist
        if not h:
            raise ValueError("Navigation: a solution asked before any truth was recorded")
        if t <= h[0][0]:
            return h[0][1]
        for k in range(len(h) - 1, -1, -1):
            if h[k][0] <= t:
                if k == len(h) - 1:
                    return h[k][1]
                (t0, x0), (t1, x1) = h[k], h[k + 1]
                a = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
                return x0 + a * (x1 - x0)
        return h[0][1]  # pragma: no cover

    def _errors(self, t: float) -> tuple[np.ndarray, float]:
        """The position and heading error of the solution made at ``t`` (the drifts advanced to ``t``)."""
        c, rng = self.cfg, self.rng
        hd_sigma = math.radians(c.heading_drift_sigma_deg)
        if self._drift is None:
            self._drift = c.drift_sigma_m * rng.normal(size=2)
            if hd_sigma:
                self._yaw_drift = hd_sigma * rng.normal()
        elif self._last is not None:
            dt = t - self._last.t
            self._drift = _gauss_markov(self._drift, dt, c.drift_tau_s, c.drift_sigma_m, rng.normal(size=2))
            if hd_sigma:
                self._yaw_drift = float(_gauss_markov(self._yaw_drift, dt, c.heading_drift_tau_s, hd_sigma, rng.normal()))
        white = c.pos_sigma_m * rng.normal(size=2)
        e = np.zeros(self._dim)
        e[:2] = self._drift + white
        return e, self._yaw_drift + math.radians(c.heading_sigma_deg) * rng.normal()

    def solution(self, t: float) -> NavSolution:
        """The solution at ``t``: the truth at ``t - delay_s`` plus the errors made at ``t``."""
        if self._last is not None and abs(t - self._last.t) < 1e-9:
            return self._last
        x = self._truth_at(t - self.cfg.delay_s)
        d = self._dim
        e_pos, e_yaw = self._errors(t)
        sol = NavSolution(t, x[:d] + e_pos, math.remainder(float(x[d]) + e_yaw, 2.0 * math.pi), x[d + 1:].copy())
        self._last = sol
        return sol


__all__ = ["NavConfig", "NavSolution", "Navigation", "nav_config_from_mapping"]
