"""A small motorboat: 3-DOF surge/sway/yaw manoeuvring model behind ArduPilot Rover's guided controllers.

Where :mod:`sitl.model`'s default vehicle is a first-order lag per axis (a
LAUV-like AUV, the paper's), this one is a boat as ArduPilot Rover drives it
in GUIDED: the speed and turn-rate setpoints are shaped and tracked by
controllers with the structure of ``AR_AttitudeControl`` (learned from its
documentation and source, not copied), and their outputs, throttle and
steering in [-1, 1], drive a hull.

Inner loop, per sub-step ``h`` (ArduPilot runs it at 50 Hz: ``h <= SUBSTEP_S``)::

    u_d <- u_d + clip(u_cmd - u_d, -a h, a h)          a = ATC_ACCEL_MAX, or ATC_DECEL_MAX when |u_cmd| < |u_d|
    e_u  = u_d - u
    I_u <- clip(I_u + K_I,u e_u h, -IMAX_u, IMAX_u)     (frozen while the throttle is saturated that way)
    thr  = clip(u_d thr_c / u_c + K_P,u e_u + I_u + K_D,u de_u/dt, -1, 1)   (CRUISE_THROTTLE/CRUISE_SPEED;
                                                                            no feed-forward if u_c = 0)
           thr = 0 and I_u = 0 when u_d = 0 and |u| < ATC_STOP_SPEED (stopped)
    r_d <- clip(r_d + clip(r_cmd - r_d, -b h, b h), -r_max, r_max)      b = ATC_STR_ACC_MAX, r_max = ATC_STR_RAT_MAX
    e_r  = r_d - r
    I_r <- clip(I_r + K_I,r e_r h, -IMAX_r, IMAX_r)
    str  = clip(K_FF r_d + K_P,r e_r + I_r + K_D,r de_r/dt, -1, 1)

(steering without ArduPilot's ``1/speed`` scaler: a vectored outboard turns
as well at any speed; a limit of 0 disables it, as in ArduPilot).

Hull, Fossen's 3-DOF manoeuvring model with a diagonal mass matrix
(rigid body plus added mass), linear plus quadratic damping and the
rigid-body Coriolis terms::

    m11 u_dot = T_max thr + m22 v r - (X_u + X_uu |u|) u
    m22 v_dot =           - m11 u r - (Y_v + Y_vv |v|) v
    m33 r_dot = N_max str           - (N_r + N_rr |r|) r

Each row is advanced exactly as a linear first-order system over ``h`` with
its damping and forcing frozen at the start of the sub-step (stable for any
``h``, exact for settled commands), the pose by the exact arc of the mean
surge speed and yaw rate (:func:`sitl.model.arc2`) plus the sway
displacement at the mid-step heading, plus the current. Everything is Python
floats; a 0.1 s step is two sub-steps.

State: ``speed_ms`` is ``u`` and ``rates_rads`` ``[r]``; ``inner`` holds
``(v, u_d, I_u, e_u, r_d, I_r, e_r, thr, str)``. A state without ``inner``
(a fresh :meth:`VehicleState.start`) starts the controllers as ArduPilot does
after a gap: setpoints at the measured speed and rate, integrators empty.
2D only.

Pure: no I/O, no clock, no globals; deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from mpf_outer.errors import ConfigError

from . import model as vm

SUBSTEP_S = 0.05
"""Longest sub-step of the controllers and the hull (ArduPilot runs them at 50 Hz; at 20 Hz the
step table moves by under 3 %)."""

TYPE = "ardupilot_boat"


@dataclass(frozen=True)
class BoatConfig:
    """The ``ardupilot_boat`` preset: ArduPilot Rover 4.5.4's motorboat SITL, as measured.

    The vehicle it stands for: ArduPilot's own SITL motorboat (``sim_vehicle.py -v Rover -f
    motorboat``), driven in GUIDED with BODY_NED velocity + yaw-rate setpoints (mask 0x05C7,
    10 Hz), whose step responses are the target: speed 0 -> 1.5 m/s t10 0.36 s, t90 1.26 s,
    peak 1.85 m/s; yaw rate 0 -> 20 deg/s at 1.5 m/s t10 0.06 s, t90 0.25 s, peak 19.9 deg/s
    (issue 12). ``bench/boat_step.py`` measures this preset against that table.

    ==========================  =========  ===================================================
    field                       default    source
    ==========================  =========  ===================================================
    ``speed_min_ms``            -1.0       ours: a boat backs slowly (command saturation)
    ``speed_max_ms``            3.0        ours: command saturation, below the hull's top speed
    ``rate_max_rads``           2.094      ATC_STR_RAT_MAX default, 120 deg/s
    ``accel_max_mss``           1.0        ATC_ACCEL_MAX default
    ``decel_max_mss``           0.0        ATC_DECEL_MAX default (0 = accel_max_mss)
    ``ang_accel_max_radss``     2.094      ATC_STR_ACC_MAX default, 120 deg/s/s
    ``cruise_speed_ms``         2.0        CRUISE_SPEED default
    ``cruise_throttle``         0.5        CRUISE_THROTTLE default, 50 %
    ``stop_speed_ms``           0.1        ATC_STOP_SPEED default
    ``speed_p/i/d``             0.2/0.2/0  ATC_SPEED_P/I/D defaults
    ``speed_imax``              1.0        ATC_SPEED_IMAX default
    ``steer_ff/p/i/d``          0.2/0.2/   ATC_STR_RAT_FF/P/I/D defaults
                                0.2/0
    ``steer_imax``              1.0        ATC_STR_RAT_IMAX default
    ``m11_kg``                  33.0       ours: 30 kg hull + 10 % surge added mass
    ``m22_kg``                  45.0       ours: + 50 % sway added mass
    ``thrust_max_n``            220        fitted (Nelder-Mead, with x_u, x_uu) to the speed
                                           step's t10, t90, peak and final; the overshoot is
                                           the cruise feed-forward (50 % at 2 m/s) over-driving
                                           the hull (steady 1.5 m/s needs 0.30, it gives 0.375)
                                           until P and I take it back, as ArduPilot's does
    ``x_u``, ``x_uu``           26, 5.8    fitted, as thrust_max_n (top speed 4.3 m/s)
    ``y_v``, ``y_vv``           40, 40     ours: sway much stiffer than surge (a keel)
    ``moment_max_nm``, ``n_r``  80, 16     fitted: their ratio 5 rad/s makes the steering
                                           feed-forward 0.2 per rad/s exact, so the rate step
                                           does not overshoot (19.9 deg/s measured)
    ``m33_kgm2``                1.6        fitted to the yaw-rate t90 (yaw lag 0.1 s behind the
                                           120 deg/s/s ramp), allowing 0.05 s for the SITL's
                                           setpoint-to-telemetry delay
    ``n_rr``                    0          ours: yaw damping kept linear
    ==========================  =========  ===================================================

    Run in the SITL, the ATC_* / CRUISE_* parameters replace the controller fields
    (:func:`with_params`), so a ground station tunes this vehicle as it would ArduPilot.
    """

    dim: int = 2
    speed_min_ms: float = -1.0
    speed_max_ms: float = 3.0
    rate_max_rads: float = math.radians(120.0)
    accel_max_mss: float = 1.0
    decel_max_mss: float = 0.0
    ang_accel_max_radss: float = math.radians(120.0)
    cruise_speed_ms: float = 2.0
    cruise_throttle: float = 0.5
    stop_speed_ms: float = 0.1
    speed_p: float = 0.2
    speed_i: float = 0.2
    speed_d: float = 0.0
    speed_imax: float = 1.0
    steer_ff: float = 0.2
    steer_p: float = 0.2
    steer_i: float = 0.2
    steer_d: float = 0.0
    steer_imax: float = 1.0
    m11_kg: float = 33.0
    m22_kg: float = 45.0
    m33_kgm2: float = 1.6
    thrust_max_n: float = 220.0
    x_u: float = 26.0
    x_uu: float = 5.8
    y_v: float = 40.0
    y_vv: float = 40.0
    moment_max_nm: float = 80.0
    n_r: float = 16.0
    n_rr: float = 0.0

    def __post_init__(self) -> None:
        where = "vehicle_model"
        if isinstance(self.dim, bool) or self.dim != 2:
            raise ConfigError(f"{where}.dim: the {TYPE} model is planar (2), got {self.dim!r}")
        for f in fields(self):
            if f.name == "dim":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}.{f.name}: must be a finite number, got {v!r}")
            if f.name != "speed_min_ms" and v < 0.0:
                raise ConfigError(f"{where}.{f.name}: must be >= 0, got {v!r}")
        for name in ("m11_kg", "m22_kg", "m33_kgm2", "thrust_max_n", "moment_max_nm", "rate_max_rads"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"{where}.{name}: must be > 0, got {getattr(self, name)!r}")
        if self.x_u + self.x_uu <= 0.0 or self.y_v + self.y_vv <= 0.0 or self.n_r + self.n_rr <= 0.0:
            raise ConfigError(f"{where}: each of surge, sway and yaw needs some damping (x_u/x_uu, y_v/y_vv, n_r/n_rr)")
        if self.speed_min_ms > self.speed_max_ms:
            raise ConfigError(f"{where}.speed_min_ms: must be <= speed_max_ms ({self.speed_max_ms}), "
                              f"got {self.speed_min_ms}")
        if self.cruise_throttle > 1.0:
            raise ConfigError(f"{where}.cruise_throttle: a fraction in [0, 1], got {self.cruise_throttle}")

    @classmethod
    def from_mapping(cls, spec: Mapping[str, Any], *, where: str = "vehicle_model") -> "BoatConfig":
        """Build from a TOML-style table: ``type = "ardupilot_boat"`` and any of this class's fields."""
        if not isinstance(spec, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(spec) - set(names) - {"type"})
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} for type {TYPE!r} "
                              f"(allowed: type, {', '.join(names)})")
        kwargs = {k: v for k, v in spec.items() if k != "type"}
        for k, v in kwargs.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{where}.{k}: must be a number, got {v!r}")
        try:
            return cls(**kwargs)
        except ConfigError as e:
            raise ConfigError(f"{where}{str(e)[len('vehicle_model'):]}") from None

    def advance(self, state: vm.VehicleState, cmd_speed_ms, cmd_rates_rads, dt: float,
                current_ned_ms=None, rate_disturbance_rads=None) -> vm.VehicleState:
        """:func:`sitl.model.step` for this model (same contract: saturated commands, non-finite
        inputs as zero, ``dt <= 0`` a no-op, ``dt`` clamped to ``DT_MAX_S``)."""
        return step(state, self, cmd_speed_ms, cmd_rates_rads, dt, current_ned_ms, rate_disturbance_rads)


def with_params(cfg: BoatConfig, params) -> BoatConfig:
    """``cfg`` with its controller fields from the SITL's ArduPilot parameters (``params[name]``)."""
    rate = params["ATC_STR_RAT_MAX"]
    return replace(
        cfg,
        rate_max_rads=math.radians(rate) if rate > 0.0 else cfg.rate_max_rads,
        accel_max_mss=params["ATC_ACCEL_MAX"], decel_max_mss=params["ATC_DECEL_MAX"],
        ang_accel_max_radss=math.radians(params["ATC_STR_ACC_MAX"]),
        cruise_speed_ms=params["CRUISE_SPEED"], cruise_throttle=params["CRUISE_THROTTLE"] / 100.0,
        stop_speed_ms=params["ATC_STOP_SPEED"],
        speed_p=params["ATC_SPEED_P"], speed_i=params["ATC_SPEED_I"], speed_d=params["ATC_SPEED_D"],
        speed_imax=params["ATC_SPEED_IMAX"],
        steer_ff=params["ATC_STR_RAT_FF"], steer_p=params["ATC_STR_RAT_P"], steer_i=params["ATC_STR_RAT_I"],
        steer_d=params["ATC_STR_RAT_D"], steer_imax=params["ATC_STR_RAT_IMAX"],
    )


def vehicle_config_from_mapping(spec: Mapping[str, Any], *, where: str = "vehicle_model"):
    """A vehicle model from its table: ``type = "ardupilot_boat"`` -> :class:`BoatConfig`,
    ``type = "lag"`` or no ``type`` -> :class:`sitl.model.VehicleConfig` (the default)."""
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
    kind = spec.get("type", "lag")
    if kind == TYPE:
        return BoatConfig.from_mapping(spec, where=where)
    if kind != "lag":
        raise ConfigError(f"{where}.type: 'lag' (default) or {TYPE!r}, got {kind!r}")
    from mpf_outer.config import from_mapping  # the fleet file's messages for the default model

    return from_mapping(vm.VehicleConfig, {k: v for k, v in spec.items() if k != "type"}, where=where)


def preset(name: str, dim: int = 2):
    """The model ``mpf-sitl --vehicle-model NAME`` names: ``lag`` (default) or ``ardupilot_boat``."""
    return vehicle_config_from_mapping({"type": name, "dim": dim}, where="--vehicle-model")


# --------------------------------------------------------------------------- step


def _clip(x: float, lim: float) -> float:
    return -lim if x < -lim else lim if x > lim else x


def _relax(x: float, forcing: float, damping: float, mass: float, h: float) -> float:
    """``mass x_dot = forcing - damping x`` over ``h``, exactly for frozen forcing and damping."""
    x_ss = forcing / damping
    return x_ss + (x - x_ss) * math.exp(-h * damping / mass)


def _speed_loop(c: BoatConfig, u: float, u_cmd: float, ud: float, iu: float, eu0: float, thr0: float,
                h: float) -> tuple[float, float, float, float]:
    """One sub-step of the speed controller: ``(u_d, I_u, e_u, thr)``."""
    a = c.decel_max_mss if abs(u_cmd) < abs(ud) and c.decel_max_mss > 0.0 else c.accel_max_mss
    ud = ud + (_clip(u_cmd - ud, a * h) if a > 0.0 else u_cmd - ud)
    eu = ud - u
    if ud == 0.0 and abs(u) < c.stop_speed_ms:
        return ud, 0.0, eu, 0.0
    if not ((eu > 0.0 and thr0 >= 1.0) or (eu < 0.0 and thr0 <= -1.0)):
        iu = _clip(iu + c.speed_i * eu * h, c.speed_imax)
    ff = ud * c.cruise_throttle / c.cruise_speed_ms if c.cruise_speed_ms > 0.0 else 0.0  # none at 0, as Rover
    thr = ff + c.speed_p * eu + iu + c.speed_d * (eu - eu0) / h
    return ud, iu, eu, _clip(thr, 1.0)


def _steer_loop(c: BoatConfig, r: float, r_cmd: float, rd: float, ir: float, er0: float, str0: float,
                h: float) -> tuple[float, float, float, float]:
    """One sub-step of the turn-rate controller: ``(r_d, I_r, e_r, str)``."""
    b = c.ang_accel_max_radss
    rd = _clip(rd + (_clip(r_cmd - rd, b * h) if b > 0.0 else r_cmd - rd), c.rate_max_rads)
    er = rd - r
    if not ((er > 0.0 and str0 >= 1.0) or (er < 0.0 and str0 <= -1.0)):
        ir = _clip(ir + c.steer_i * er * h, c.steer_imax)
    st = c.steer_ff * rd + c.steer_p * er + ir + c.steer_d * (er - er0) / h
    return rd, ir, er, _clip(st, 1.0)


def step(state: vm.VehicleState, c: BoatConfig, cmd_speed_ms, cmd_rates_rads, dt: float,
         current_ned_ms=None, rate_disturbance_rads=None) -> vm.VehicleState:
    """Advance ``state`` by ``dt`` under constant commands (module docstring)."""
    dt = float(dt)
    if not dt > 0.0:
        return state
    dt = min(dt, vm.DT_MAX_S)
    if state.dim != 2:
        raise ValueError(f"step: the {TYPE} model is planar, the state has dim {state.dim}")
    n = 1 if dt <= SUBSTEP_S else math.ceil(dt / SUBSTEP_S - 1e-9)
    h = dt / n
    u_cmd = vm._speed_command(cmd_speed_ms, c)
    r_cmd = vm._yaw_rate_command(cmd_rates_rads, c.rate_max_rads)
    cn, ce = vm._current2(current_ned_ms)
    dw = 0.0 if rate_disturbance_rads is None else vm._floats(rate_disturbance_rads, 1,
                                                               "step: rate_disturbance_rads")[0]
    pos, R = state.pos_ned_m, state.R
    x, y, yaw = pos.item(0), pos.item(1), math.atan2(R.item(2), R.item(0))
    u, r = state.speed_ms, state.rates_rads.item(0)
    if len(state.inner) == 9:
        v, ud, iu, eu, rd, ir, er, thr, st = state.inner
    else:  # a fresh start: controllers at the measured motion, as ArduPilot after a gap
        v, ud, iu, eu, rd, ir, er, thr, st = state.sway_ms, u, 0.0, 0.0, r, 0.0, 0.0, 0.0, 0.0
    m11, m22, m33 = c.m11_kg, c.m22_kg, c.m33_kgm2
    for _ in range(n):
        ud, iu, eu, thr = _speed_loop(c, u, u_cmd, ud, iu, eu, thr, h)
        rd, ir, er, st = _steer_loop(c, r, r_cmd, rd, ir, er, st, h)
        u1 = _relax(u, c.thrust_max_n * thr + m22 * v * r, c.x_u + c.x_uu * abs(u), m11, h)
        v1 = _relax(v, -m11 * u * r, c.y_v + c.y_vv * abs(v), m22, h)
        r1 = _relax(r, c.moment_max_nm * st, c.n_r + c.n_rr * abs(r), m33, h)
        wm = 0.5 * (r + r1) + dw
        yaw0 = yaw
        x, y, yaw = vm.arc2(x, y, yaw, 0.5 * (u + u1), wm, h)
        ym = yaw0 + 0.5 * wm * h
        vm_h = 0.5 * (v + v1) * h
        x += cn * h - math.sin(ym) * vm_h
        y += ce * h + math.cos(ym) * vm_h
        u, v, r = u1, v1, r1
    cy, sy = math.cos(yaw), math.sin(yaw)
    buf = np.array((x, y, cy, -sy, sy, cy, r))
    buf.setflags(write=False)
    return vm.VehicleState(buf[:2], buf[2:6].reshape(2, 2), u, buf[6:], (v, ud, iu, eu, rd, ir, er, thr, st))
