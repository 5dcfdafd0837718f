"""The simulated vehicle: kinematics (1) behind an inner-loop autopilot.

Kinematics, eq. (1) of Reis et al. (2019)::

    p_dot = R v + d_v,            v = [v_f, 0] (n = 2) or [v_f, 0, 0] (n = 3)
    R_dot = R S(omega + d_omega)

The vehicle is underactuated: only the forward speed ``v_f`` and the body
rate(s) ``omega`` (yaw rate in 2D; roll, pitch, yaw rates (p, q, r) about the
FRD axes in 3D) are commanded. ``d_v`` is the current (NED, held constant over
a step) and ``d_omega`` a body-rate disturbance.

The inner-loop autopilot the paper assumes (section 2.1) is modelled per axis
as a first-order lag towards the saturated command, followed by an
acceleration limit::

    x_cmd  = clip(u, lo, hi)                             (actuator saturation)
    x_lag  = x_cmd + (x - x_cmd) exp(-h / tau)           (exact lag over h)
    x_next = x + clip(x_lag - x, -a_max h, a_max h)      (rate limit)

Integration over a sub-step ``h`` holds the mean of the achieved speed and
rate at the start and end of the sub-step: in 2D the position follows the
exact circular arc for that constant pair, in 3D ``R`` is advanced by
``exp(S(omega h))`` (Rodrigues, as :func:`mpf_outer.geometry.so3_exp`, inlined
on floats for speed), the position by the midpoint rule, and ``R`` is
re-orthonormalised once per call. Calls with ``dt > SUBSTEP_MAX_S`` (0.1 s) are
split into equal sub-steps; ``dt > DT_MAX_S`` (10 s) is clamped; ``dt <= 0``
is a no-op. The scheme is exact for settled commands in 2D and second order
in ``h`` through inner-loop transients.

A 2D step costs a few microseconds (Python floats throughout, three small
arrays built at the end).

This is the default vehicle of every scenario (the paper's LAUV). Another
model, a 3-DOF motorboat behind ArduPilot Rover's controllers, is
:mod:`sitl.boat` (``vehicle_model = { type = "ardupilot_boat" }``);
:func:`step` hands a state to it when given its config.

Frames: local NED, body FRD, ``R`` maps body to NED, yaw positive clockwise
seen from above. Everything here is pure: no I/O, no clock, no globals;
randomness only through a passed :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Optional

import numpy as np

from mpf_outer.errors import ConfigError
from mpf_outer.geometry import euler_from_rot3, rot2, rot3, so3_exp

SUBSTEP_MAX_S = 0.1
"""Longest single integration sub-step; longer ``dt`` are split equally."""

DT_MAX_S = 10.0
"""Longest ``dt`` one :func:`step` call integrates; longer gaps are clamped to it
(a stalled process must not make the vehicle run hundreds of sub-steps)."""


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class VehicleConfig:
    """Limits and inner-loop dynamics of one vehicle.

    ============================  =======  ==========================================
    field                         default  source
    ============================  =======  ==========================================
    ``dim``                       2        n in eq. (1): 2 (planar) or 3
    ``speed_min_ms``              0.0      LAUV: no reliable reverse (Remark 4.1)
    ``speed_max_ms``              1.7      LAUV upper limit, section 4.1 (v_C)
    ``rate_max_rads``             1.0      LAUV upper limit, section 4.1 (omega_C),
                                           applied to each body rate
    ``speed_tau_s``               1.0      ours: surge lag of a ~1.6 m torpedo AUV
    ``rate_tau_s``                0.3      ours: heading/attitude loop lag
    ``accel_max_mss``             0.5      ours: surge acceleration limit
    ``decel_max_mss``             0.0      ours: surge deceleration limit (while
                                           ``|v|`` falls); 0 = ``accel_max_mss``,
                                           as ArduPilot's ATC_DECEL_MAX
    ``ang_accel_max_radss``       2.0      ours: angular acceleration limit
    ============================  =======  ==========================================

    The paper gives only the saturation limits; the lags and rate limits are
    ours, chosen so the inner loop is several times faster than the outer
    loop's gains (K_p = 0.2 1/s) yet visibly imperfect, which is the
    "imperfect tracking" the paper lumps into ``d_v`` and ``d_omega``.
    A time constant of 0 means "tracks instantly"; a rate limit of ``inf``
    disables it.
    """

    dim: int = 2
    speed_min_ms: float = 0.0
    speed_max_ms: float = 1.7
    rate_max_rads: float = 1.0
    speed_tau_s: float = 1.0
    rate_tau_s: float = 0.3
    accel_max_mss: float = 0.5
    ang_accel_max_radss: float = 2.0
    decel_max_mss: float = 0.0

    def __post_init__(self) -> None:
        _validate_vehicle_config(self, "vehicle")

    @classmethod
    def from_mapping(cls, spec: Mapping[str, Any], *, where: str = "vehicle") -> "VehicleConfig":
        """Build from a TOML-style table whose keys are this class's field names."""
        if not isinstance(spec, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(spec) - set(names))
        if unknown:
            raise ConfigError(
                f"{where}: unknown key(s) {', '.join(map(repr, unknown))} "
                f"(allowed: {', '.join(names)})"
            )
        kwargs: dict[str, Any] = {}
        for name in names:
            if name not in spec:
                continue
            value = spec[name]
            if name == "dim":
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"{where}.dim: must be the integer 2 or 3, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}.{name}: must be a number, got {value!r}")
            kwargs[name] = value
        try:
            return cls(**kwargs)
        except ConfigError as e:  # re-anchor "vehicle.<field>" at the caller's table
            raise ConfigError(f"{where}{str(e)[len('vehicle'):]}") from None


def _validate_vehicle_config(c: VehicleConfig, where: str) -> None:
    if isinstance(c.dim, bool) or c.dim not in (2, 3):
        raise ConfigError(f"{where}.dim: must be 2 or 3, got {c.dim!r}")
    for name in ("speed_min_ms", "speed_max_ms", "rate_max_rads", "speed_tau_s", "rate_tau_s"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where}.{name}: must be a finite number, got {v!r}")
    for name in ("accel_max_mss", "ang_accel_max_radss"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0.0:
            raise ConfigError(f"{where}.{name}: must be > 0 (inf disables the limit), got {v!r}")
    d = c.decel_max_mss
    if isinstance(d, bool) or not isinstance(d, (int, float)) or math.isnan(d) or d < 0.0:
        raise ConfigError(f"{where}.decel_max_mss: must be >= 0 (0 = accel_max_mss, inf disables), got {d!r}")
    if c.speed_min_ms > c.speed_max_ms:
        raise ConfigError(
            f"{where}.speed_min_ms: must be <= speed_max_ms ({c.speed_max_ms}), got {c.speed_min_ms}"
        )
    if c.rate_max_rads <= 0.0:
        raise ConfigError(f"{where}.rate_max_rads: must be > 0, got {c.rate_max_rads}")
    for name in ("speed_tau_s", "rate_tau_s"):
        if getattr(c, name) < 0.0:
            raise ConfigError(f"{where}.{name}: must be >= 0 (0 = instant), got {getattr(c, name)}")


# --------------------------------------------------------------------------- state


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False, slots=True)
class VehicleState:
    """Truth state of one vehicle.

    ``pos_ned_m`` has shape (dim,), ``R`` (dim, dim) maps body to NED,
    ``speed_ms`` is the achieved forward speed and ``rates_rads`` the achieved
    body rates, shape (1,) (yaw rate) in 2D or (3,) (p, q, r) in 3D; the last
    two are the inner loop's state. Arrays are read-only. ``inner`` is the
    rest of a model's state, empty for this module's lag model; the
    ``ardupilot_boat`` model (:mod:`sitl.boat`) keeps its sway speed first
    (:attr:`sway_ms`), then its controllers' state.
    """

    pos_ned_m: np.ndarray
    R: np.ndarray
    speed_ms: float
    rates_rads: np.ndarray
    inner: tuple = ()

    @property
    def sway_ms(self) -> float:
        """Speed through the water along body y (starboard); 0 for a model without sway."""
        return self.inner[0] if self.inner else 0.0

    @property
    def dim(self) -> int:
        return int(self.pos_ned_m.shape[0])

    @property
    def yaw_rad(self) -> float:
        """Heading of the body x axis, clockwise from north, in [-pi, pi]."""
        return math.atan2(float(self.R[1, 0]), float(self.R[0, 0]))

    @property
    def pitch_rad(self) -> float:
        """ZYX pitch (nose up positive); 0 in 2D."""
        return euler_from_rot3(self.R)[1] if self.R.shape[0] == 3 else 0.0

    @property
    def roll_rad(self) -> float:
        """ZYX roll (right side down positive); 0 in 2D."""
        return euler_from_rot3(self.R)[0] if self.R.shape[0] == 3 else 0.0

    @classmethod
    def start(
        cls,
        dim: int,
        pos_ned_m,
        yaw_rad: float,
        pitch_rad: float = 0.0,
        roll_rad: float = 0.0,
        speed_ms: float = 0.0,
    ) -> "VehicleState":
        """A vehicle at ``pos_ned_m`` with the given attitude, moving at
        ``speed_ms`` with zero body rates. In 2D pitch and roll must be 0."""
        if isinstance(dim, bool) or dim not in (2, 3):
            raise ConfigError(f"start.dim: must be 2 or 3, got {dim!r}")
        p = np.array(pos_ned_m, dtype=float).reshape(-1)
        if p.shape != (dim,) or not np.all(np.isfinite(p)):
            raise ConfigError(f"start.pos_ned_m: must be {dim} finite numbers, got {pos_ned_m!r}")
        for name, v in (("yaw_rad", yaw_rad), ("pitch_rad", pitch_rad),
                        ("roll_rad", roll_rad), ("speed_ms", speed_ms)):
            if not math.isfinite(float(v)):
                raise ConfigError(f"start.{name}: must be finite, got {v!r}")
        if dim == 2:
            if pitch_rad != 0.0 or roll_rad != 0.0:
                raise ConfigError("start.pitch_rad/roll_rad: must be 0 for a planar (dim=2) vehicle")
            R = rot2(float(yaw_rad))
        else:
            R = rot3(float(roll_rad), float(pitch_rad), float(yaw_rad))
        return _state(p, R, float(speed_ms), np.zeros(1 if dim == 2 else 3))


def _state(pos, R, speed_ms: float, rates) -> VehicleState:
    """A VehicleState whose arrays are read-only views of one buffer (so they
    cannot be made writeable again)."""
    dim = len(pos)
    buf = np.concatenate((np.ravel(pos), np.ravel(R), np.ravel(rates))).astype(float)
    buf.setflags(write=False)
    return VehicleState(buf[:dim], buf[dim:dim + dim * dim].reshape(dim, dim), speed_ms, buf[dim + dim * dim:])


# --------------------------------------------------------------------------- step


def _lag(x: float, target: float, alpha: float, max_delta: float, lo: float, hi: float) -> float:
    """One inner-loop axis: exact first-order lag, then rate limit, then saturation."""
    dx = (target - x) * alpha
    if dx > max_delta:
        dx = max_delta
    elif dx < -max_delta:
        dx = -max_delta
    x += dx
    return lo if x < lo else hi if x > hi else x


def _lag_speed(v: float, target: float, alpha: float, dv_up: float, dv_down: float, lo: float, hi: float) -> float:
    """The surge axis of :func:`_lag`: the change is limited by ``dv_down`` while ``|v|`` falls
    (deceleration), by ``dv_up`` otherwise."""
    dv = (target - v) * alpha
    lim = dv_down if dv * v < 0.0 else dv_up
    if dv > lim:
        dv = lim
    elif dv < -lim:
        dv = -lim
    v += dv
    return lo if v < lo else hi if v > hi else v


def _floats(value, dim: int, name: str) -> tuple[float, ...]:
    """``value`` as ``dim`` floats with non-finite entries zeroed (None -> zeros)."""
    if value is None:
        return (0.0,) * dim
    if isinstance(value, (float, int)):
        if dim != 1:
            raise ValueError(f"{name}: expected {dim} components, got a scalar")
        items = (float(value),)
    else:
        items = np.asarray(value, dtype=float).reshape(-1).tolist()
        if len(items) != dim:
            raise ValueError(f"{name}: expected {dim} components, got {len(items)}")
    return tuple(v if math.isfinite(v) else 0.0 for v in items)


def step(
    state: VehicleState,
    cfg: VehicleConfig,
    cmd_speed_ms: float,
    cmd_rates_rads,
    dt: float,
    current_ned_ms=None,
    rate_disturbance_rads=None,
) -> VehicleState:
    """Advance ``state`` by ``dt`` seconds under constant commands, eq. (1).

    ``cmd_rates_rads`` is the yaw rate (a float or a length-1 array) in 2D and
    the body rates (p, q, r) (length 3) in 3D. Non-finite commands are taken
    as zero speed / zero rate; commands outside the limits are saturated.
    ``current_ned_ms`` (``d_v``, shape (dim,)) and ``rate_disturbance_rads``
    (``d_omega``, a float or shape (1,) in 2D, shape (3,) in 3D) are held
    constant over the step; non-finite entries in them are taken as zero, so
    no NaN ever enters the state. ``dt <= 0`` (or NaN) returns ``state``
    unchanged; ``dt`` above :data:`DT_MAX_S` is clamped to it; it is split
    into equal sub-steps of at most :data:`SUBSTEP_MAX_S`.

    Per sub-step ``h``: the inner loop advances speed and rates (module
    docstring), then the kinematics integrate the mean of the old and new
    values plus the disturbances, exactly (2D arc) or by ``so3_exp`` and the
    midpoint rule (3D).
    """
    if type(cfg) is not VehicleConfig:  # another model (sitl.boat.BoatConfig) steps itself
        return cfg.advance(state, cmd_speed_ms, cmd_rates_rads, dt, current_ned_ms, rate_disturbance_rads)
    dt = float(dt)
    if not dt > 0.0:  # also catches NaN
        return state
    if dt > DT_MAX_S:
        dt = DT_MAX_S
    n = 1 if dt <= SUBSTEP_MAX_S else math.ceil(dt / SUBSTEP_MAX_S - 1e-9)
    h = dt / n
    dim = cfg.dim
    if len(state.pos_ned_m) != dim:
        raise ValueError(f"step: state has dim {len(state.pos_ned_m)}, config has dim {dim}")
    v_cmd = _speed_command(cmd_speed_ms, cfg)
    if dim == 2:
        return _step2(state, cfg, v_cmd, cmd_rates_rads, current_ned_ms, rate_disturbance_rads, n, h)
    return _step3(state, cfg, v_cmd, cmd_rates_rads, current_ned_ms, rate_disturbance_rads, n, h)


def _speed_command(cmd_speed_ms, cfg: VehicleConfig) -> float:
    """The forward-speed command as the inner loop takes it: non-finite -> 0, then saturated."""
    v_cmd = float(cmd_speed_ms)
    if not math.isfinite(v_cmd):
        v_cmd = 0.0
    v_lo = cfg.speed_min_ms
    v_hi = cfg.speed_max_ms
    return v_lo if v_cmd < v_lo else v_hi if v_cmd > v_hi else v_cmd


def _inner_loop_gains(cfg: VehicleConfig, h: float) -> tuple[float, float, float, float, float]:
    """``(a_v, a_w, dv_max, dw_max, dv_down)`` over a sub-step ``h``: the exact lag factors
    ``1 - exp(-h / tau)`` of speed and rates (1 for ``tau = 0``), the largest change of each
    (its acceleration limit times ``h``) and the largest fall of ``|v|`` (deceleration)."""
    tau = cfg.speed_tau_s
    a_v = 1.0 - math.exp(-h / tau) if tau > 0.0 else 1.0
    tau = cfg.rate_tau_s
    a_w = 1.0 - math.exp(-h / tau) if tau > 0.0 else 1.0
    decel = cfg.decel_max_mss if cfg.decel_max_mss > 0.0 else cfg.accel_max_mss
    return a_v, a_w, cfg.accel_max_mss * h, cfg.ang_accel_max_radss * h, decel * h


def _yaw_rate_command(cmd_rates_rads, w_max: float) -> float:
    """The 2D yaw-rate command (a float or a length-1 array): non-finite -> 0, then saturated."""
    if isinstance(cmd_rates_rads, float):  # fast path (also numpy float64)
        w_cmd = cmd_rates_rads
    elif type(cmd_rates_rads) is tuple and len(cmd_rates_rads) == 1 and type(cmd_rates_rads[0]) is float:
        w_cmd = cmd_rates_rads[0]  # fast path: a Setpoint's rates_rads in 2D
    else:
        w_cmd = _floats(cmd_rates_rads, 1, "step: cmd_rates_rads")[0]
    if not math.isfinite(w_cmd):
        w_cmd = 0.0
    return -w_max if w_cmd < -w_max else w_max if w_cmd > w_max else w_cmd


def _current2(current_ned_ms) -> tuple[float, float]:
    """The 2D current (north, east) as floats, non-finite entries zeroed (None -> zeros)."""
    if current_ned_ms is None:
        return 0.0, 0.0
    if type(current_ned_ms) is np.ndarray and current_ned_ms.shape == (2,):  # fast path
        cn = current_ned_ms.item(0)
        ce = current_ned_ms.item(1)
        if math.isfinite(cn) and math.isfinite(ce):
            return cn, ce
    return _floats(current_ned_ms, 2, "step: current_ned_ms")


def _step2(state: VehicleState, cfg: VehicleConfig, v_cmd: float, cmd_rates_rads, current_ned_ms,
           rate_disturbance_rads, n: int, h: float) -> VehicleState:
    """The planar step: ``n`` sub-steps of ``h``, each the inner loop on speed and yaw rate, then
    the exact arc (:func:`arc2`) at their means plus the yaw-rate disturbance, then the current."""
    w_max = cfg.rate_max_rads
    w_cmd = _yaw_rate_command(cmd_rates_rads, w_max)
    cn, ce = _current2(current_ned_ms)
    dw = 0.0 if rate_disturbance_rads is None else _floats(rate_disturbance_rads, 1, "step: rate_disturbance_rads")[0]
    a_v, a_w, dv_max, dw_max, dv_down = _inner_loop_gains(cfg, h)
    v_lo = cfg.speed_min_ms
    v_hi = cfg.speed_max_ms

    pos = state.pos_ned_m
    R = state.R
    x = pos.item(0)
    y = pos.item(1)
    yaw = math.atan2(R.item(2), R.item(0))
    v = state.speed_ms
    w = state.rates_rads.item(0)
    for _ in range(n):
        v1 = _lag_speed(v, v_cmd, a_v, dv_max, dv_down, v_lo, v_hi)
        w1 = _lag(w, w_cmd, a_w, dw_max, -w_max, w_max)
        x, y, yaw = arc2(x, y, yaw, 0.5 * (v + v1), 0.5 * (w + w1) + dw, h)
        x += cn * h
        y += ce * h
        v = v1
        w = w1
    c = math.cos(yaw)
    s = math.sin(yaw)
    # one read-only buffer, three views: half the cost of three arrays
    buf = np.array((x, y, c, -s, s, c, w))
    buf.setflags(write=False)
    return VehicleState(buf[:2], buf[2:6].reshape(2, 2), v, buf[6:])


def _step3(state: VehicleState, cfg: VehicleConfig, v_cmd: float, cmd_rates_rads, current_ned_ms,
           rate_disturbance_rads, n: int, h: float) -> VehicleState:
    """The 3D step: ``n`` sub-steps of ``h``, each the inner loop on speed and body rates, then
    ``R`` advanced by ``exp(S(omega h))`` in two halves at the mean rates plus the disturbance and
    the position by the midpoint rule; ``R`` re-orthonormalised at the end. Everything in Python
    floats, ``R`` as a row-major 9-tuple."""
    w_max = cfg.rate_max_rads
    wc = _floats(cmd_rates_rads, 3, "step: cmd_rates_rads")
    wc = tuple(-w_max if u < -w_max else w_max if u > w_max else u for u in wc)
    cn, ce, cd = _floats(current_ned_ms, 3, "step: current_ned_ms")
    dp, dq, dr = _floats(rate_disturbance_rads, 3, "step: rate_disturbance_rads")
    a_v, a_w, dv_max, dw_max, dv_down = _inner_loop_gains(cfg, h)
    v_lo = cfg.speed_min_ms
    v_hi = cfg.speed_max_ms

    x, y, z = state.pos_ned_m.tolist()
    R9 = tuple(state.R.reshape(-1).tolist())
    v = state.speed_ms
    wp, wq, wr = state.rates_rads.tolist()
    for _ in range(n):
        v1 = _lag_speed(v, v_cmd, a_v, dv_max, dv_down, v_lo, v_hi)
        p1 = _lag(wp, wc[0], a_w, dw_max, -w_max, w_max)
        q1 = _lag(wq, wc[1], a_w, dw_max, -w_max, w_max)
        r1 = _lag(wr, wc[2], a_w, dw_max, -w_max, w_max)
        vm = 0.5 * (v + v1)
        hh = 0.5 * h
        E = _rodrigues((0.5 * (wp + p1) + dp) * hh, (0.5 * (wq + q1) + dq) * hh, (0.5 * (wr + r1) + dr) * hh)
        Rm = _mul3(R9, E)  # R at mid-step
        x += (vm * Rm[0] + cn) * h
        y += (vm * Rm[3] + ce) * h
        z += (vm * Rm[6] + cd) * h
        R9 = _mul3(Rm, E)
        v, wp, wq, wr = v1, p1, q1, r1
    buf = np.array((x, y, z) + _orthonormalise(R9) + (wp, wq, wr))
    buf.setflags(write=False)
    return VehicleState(buf[:3], buf[3:12].reshape(3, 3), v, buf[12:])


def arc2(x: float, y: float, yaw: float, v: float, w: float, h: float) -> tuple[float, float, float]:
    """Exact planar unicycle over ``h`` at constant speed ``v`` and yaw rate ``w``.

    In body coordinates the displacement is ``v [sin(wh)/w, (1 - cos(wh))/w]``
    (to the right for ``w > 0``, i.e. clockwise seen from above); returns the
    new (north, east, yaw) with yaw wrapped to [-pi, pi).
    """
    th = w * h
    if -1e-4 < th < 1e-4:
        th2 = th * th
        fwd = v * h * (1.0 - th2 / 6.0)
        right = v * h * th * (0.5 - th2 / 24.0)
    else:
        fwd = v * math.sin(th) / w
        sh = math.sin(0.5 * th)
        right = 2.0 * v * sh * sh / w  # v (1 - cos th) / w without cancellation
    c = math.cos(yaw)
    s = math.sin(yaw)
    x += c * fwd - s * right
    y += s * fwd + c * right
    yaw = (yaw + th + math.pi) % (2.0 * math.pi) - math.pi
    return x, y, yaw


def _rodrigues(px: float, py: float, pz: float) -> tuple[float, ...]:
    """exp(S(phi)) as a row-major 9-tuple: I + a S + b S^2 (same as ``so3_exp``)."""
    th2 = px * px + py * py + pz * pz
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        sh = math.sin(0.5 * th)
        b = 2.0 * sh * sh / th2  # (1 - cos th) / th^2 without cancellation
    # S^2 = phi phi^T - |phi|^2 I
    return (
        1.0 + b * (px * px - th2), -a * pz + b * px * py, a * py + b * px * pz,
        a * pz + b * px * py, 1.0 + b * (py * py - th2), -a * px + b * py * pz,
        -a * py + b * px * pz, a * px + b * py * pz, 1.0 + b * (pz * pz - th2),
    )


def _mul3(A, B) -> tuple[float, ...]:
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )


def _orthonormalise(R) -> tuple[float, ...]:
    """One Newton step of the polar decomposition, ``R (3 I - R^T R) / 2``.

    The drift per step is O(1e-16), so one step per call keeps R on SO(3)."""
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
    # M = R^T R (symmetric)
    m00 = r0 * r0 + r3 * r3 + r6 * r6
    m01 = r0 * r1 + r3 * r4 + r6 * r7
    m02 = r0 * r2 + r3 * r5 + r6 * r8
    m11 = r1 * r1 + r4 * r4 + r7 * r7
    m12 = r1 * r2 + r4 * r5 + r7 * r8
    m22 = r2 * r2 + r5 * r5 + r8 * r8
    C = (1.5 - 0.5 * m00, -0.5 * m01, -0.5 * m02,
         -0.5 * m01, 1.5 - 0.5 * m11, -0.5 * m12,
         -0.5 * m02, -0.5 * m12, 1.5 - 0.5 * m22)
    return _mul3(R, C)



# --------------------------------------------------------------------------- navigation


@dataclass(frozen=True)
class NavNoise:
    """Standard deviations of the navigation system's white Gaussian errors.

    ``pos_sigma_m`` per NED axis; ``yaw_sigma_rad`` about down; ``tilt_sigma_rad``
    about north and east (3D only); ``vel_sigma_ms`` per NED axis of the ground
    velocity; ``rate_sigma_rads`` per body rate. All default to 0 (perfect
    navigation).
    """

    pos_sigma_m: float = 0.0
    yaw_sigma_rad: float = 0.0
    tilt_sigma_rad: float = 0.0
    vel_sigma_ms: float = 0.0
    rate_sigma_rads: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
                raise ConfigError(f"nav_noise.{f.name}: must be a finite number >= 0, got {v!r}")

    @property
    def is_zero(self) -> bool:
        return not any(getattr(self, f.name) for f in fields(self))


@dataclass(frozen=True, eq=False, slots=True)
class MeasuredPose:
    """What a navigation system reports: position, attitude, ground velocity
    (through the water plus current) and body rates."""

    pos_ned_m: np.ndarray
    R: np.ndarray
    yaw_rad: float
    vel_ned_ms: np.ndarray
    rates_rads: np.ndarray

    @property
    def pitch_rad(self) -> float:
        return euler_from_rot3(self.R)[1] if self.R.shape[0] == 3 else 0.0

    @property
    def roll_rad(self) -> float:
        return euler_from_rot3(self.R)[0] if self.R.shape[0] == 3 else 0.0


def measure_pose(
    state: VehicleState,
    *,
    current_ned_ms=None,
    noise: Optional[NavNoise] = None,
    rng: Optional[np.random.Generator] = None,
) -> MeasuredPose:
    """The navigation report for ``state``; noise-free unless ``noise`` is given.

    Ground velocity is ``R [v_f, 0(, 0)] + current``. With noise: position and
    velocity get independent per-axis errors, the attitude is rotated by a
    small NED rotation vector ``(n_tilt, n_tilt, n_yaw)`` (so in 2D, and in 3D
    for a level body, the yaw error is exactly ``n_yaw``), rates get per-axis
    errors. A non-zero ``noise`` requires ``rng`` (a seeded Generator).
    """
    dim = state.dim
    R = np.array(state.R, dtype=float)
    vel = state.speed_ms * R[:, 0]
    if state.inner and state.sway_ms != 0.0:
        vel = vel + state.sway_ms * R[:, 1]
    if current_ned_ms is not None:
        vel = vel + np.array(_floats(current_ned_ms, dim, "measure_pose: current_ned_ms"))
    pos = np.array(state.pos_ned_m, dtype=float)
    rates = np.array(state.rates_rads, dtype=float)
    if noise is not None and not noise.is_zero:
        if rng is None:
            raise ValueError("measure_pose: noise given without an rng (pass a seeded numpy Generator)")
        pos = pos + rng.normal(0.0, noise.pos_sigma_m, dim)
        vel = vel + rng.normal(0.0, noise.vel_sigma_ms, dim)
        rates = rates + rng.normal(0.0, noise.rate_sigma_rads, rates.shape)
        if dim == 2:
            R = rot2(math.atan2(R[1, 0], R[0, 0]) + rng.normal(0.0, noise.yaw_sigma_rad))
        else:
            tilt = rng.normal(0.0, noise.tilt_sigma_rad, 2)
            yaw_err = rng.normal(0.0, noise.yaw_sigma_rad)
            R = so3_exp(np.array((tilt[0], tilt[1], yaw_err))) @ R
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return MeasuredPose(_frozen(pos), _frozen(R), yaw, _frozen(vel), _frozen(rates))
