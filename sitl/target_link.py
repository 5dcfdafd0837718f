"""The simulated target vessel on MAVLink: its own system id, broadcasting what it knows of itself.

Pure like :class:`sitl.rover.RoverVehicle`: :meth:`TargetBroadcaster.advance`
moves the target (:mod:`sitl.target`) and queues its messages; timestamps are
simulation time. Every second, a HEARTBEAT (``MAV_TYPE_SURFACE_BOAT``,
``MAV_AUTOPILOT_INVALID``: the target is not an autopilot we command) and a
SYSTEM_TIME in the fleet's time base (the SITL vehicles', :data:`sitl.rover.UNIX_EPOCH_AT_BOOT_S`
at simulation time 0; the target boots at 0 and never reboots, so ``time_unix_usec``
is exactly that epoch plus its ``time_boot_ms``: a node maps the fixes' boot-time
stamps onto fleet time with no error of its own). Every ``period_s`` a fix, with
optional position / heading noise and dropouts (a dropped fix sends nothing),
saying only what the target reports (``reports``, :class:`ReportSpec`):

================  ==================================================================
always            FOLLOW_TARGET, ``est_capabilities`` bit 0 (position) and bit 3
                  (attitude: ``attitude_q`` carries the heading, roll = pitch = 0);
                  ``vel`` NaN and bit 1 clear, ``acc`` NaN (bit 2 never set),
                  ``rates`` NaN, ``position_cov`` NaN (not stated)
"velocity"        FOLLOW_TARGET bit 1 with the noisy NED velocity; and a
                  GLOBAL_POSITION_INT with the same position, ``vx, vy`` and heading
"yaw_rate"        FOLLOW_TARGET ``rates = (0, 0, r)`` (level, as ``attitude_q``), and an
                  ATTITUDE with ``yawspeed = r`` (roll = pitch = 0, yaw the fix's heading)
================  ==================================================================

GLOBAL_POSITION_INT has no validity flags: any ``vx, vy`` it carries is a claim
(zero is "stopped"), and a node that hears no FOLLOW_TARGET uses them. So a
target that does not report its velocity does not send it at all; its pose is
in FOLLOW_TARGET, which every fix carries. Within a fix FOLLOW_TARGET goes
first, so a node that prefers it never takes the same fix twice.

Noise: position and heading from ``rng`` exactly as before reports existed (a
pose-only target draws nothing new, so its fixes do not change); the reported
fields from ``report_rng`` (default: a child of ``rng``'s seed), through
:func:`reported_fix`, which the in-process simulation (:mod:`fleet.sim`) uses too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.errors import ConfigError
from mpf_outer.geometry import wrap_pi

from .geodesy import LocalGeodetic
from .rover import UNIX_EPOCH_AT_BOOT_S
from .target import CircleTarget, TargetTruth

REPORTS = ("velocity", "yaw_rate")
"""What a target may report besides its pose (position and heading, always reported)."""

ESTIMATOR_KEYWORDS = {"velocity": "vel_ned_ms", "yaw_rate": "yaw_rate_rads"}
"""Each report's keyword of ``mpf_outer.estimator.TargetEstimator.update`` (:meth:`ReportedFix.estimator_kwargs`)."""

VELOCITY_NOISE_MS = 0.1
"""1-sigma per NED axis of a reported velocity (ours): a u-blox M8/F9-class GNSS gives 0.05 m/s
(50 %, open sky); on a small hull the antenna's motion in roll and pitch adds as much again."""

YAW_RATE_NOISE_DPS = 0.1
"""1-sigma of a reported yaw rate, deg/s (ours): a MEMS gyro's white noise (0.003-0.014 deg/s/sqrt(Hz),
e.g. ICM-42688 to BMI088) over a ~50 Hz band, its bias calibrated out; independent per fix."""

FT_POSITION, FT_VELOCITY, FT_ATTITUDE_RATES = 1, 2, 8      # FOLLOW_TARGET est_capabilities bits 0, 1, 3
_NAN3 = [math.nan] * 3
_UNIX_USEC_AT_BOOT = int(round(UNIX_EPOCH_AT_BOOT_S * 1e6))


@dataclass(frozen=True)
class ReportSpec:
    """What the target reports beyond its pose (``names``, from :data:`REPORTS`) and the white
    Gaussian noise it reports each with."""

    names: tuple = ()
    velocity_noise_ms: float = VELOCITY_NOISE_MS            # per NED axis
    yaw_rate_noise_rads: float = math.radians(YAW_RATE_NOISE_DPS)

    def __post_init__(self):
        names = tuple(self.names)
        bad = [n for n in names if n not in REPORTS]
        if bad or len(set(names)) != len(names):
            raise ConfigError(f"ReportSpec.names: each of {', '.join(REPORTS)} at most once, got {names!r}")
        object.__setattr__(self, "names", names)
        for name in ("velocity_noise_ms", "yaw_rate_noise_rads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"ReportSpec.{name}: must be a number >= 0, got {v!r}")

    @property
    def velocity(self) -> bool:
        return "velocity" in self.names

    @property
    def yaw_rate(self) -> bool:
        return "yaw_rate" in self.names


@dataclass(frozen=True, slots=True, eq=False)
class ReportedFix:
    """One fix as the target reports it: its (noisy) pose, and the (noisy) velocity and yaw rate
    when it reports them, else None."""

    t: float
    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_ms: Optional[np.ndarray] = None
    yaw_rate_rads: Optional[float] = None

    @property
    def course_rad(self) -> Optional[float]:
        """Direction of the reported velocity (the heading when it is ~0); None without one."""
        if self.vel_ned_ms is None:
            return None
        vn, ve = float(self.vel_ned_ms[0]), float(self.vel_ned_ms[1])
        return math.atan2(ve, vn) if math.hypot(vn, ve) > 1e-9 else float(self.yaw_rad)

    def estimator_kwargs(self) -> dict:
        """The reported fields as :meth:`TargetEstimator.update` keywords: only those reported."""
        values = {"velocity": self.vel_ned_ms, "yaw_rate": self.yaw_rate_rads}
        return {ESTIMATOR_KEYWORDS[r]: v for r, v in values.items() if v is not None}


def reported_fix(t: float, truth: TargetTruth, pos_ned_m, yaw_rad: float, spec: ReportSpec,
                 rng: np.random.Generator) -> ReportedFix:
    """The fix sent at ``t``: the pose given (noise drawn by the caller, in its own stream and order)
    and each field of ``spec`` from ``truth`` plus white noise from ``rng``: the velocity
    ``v + sigma_v N(0, I_2)`` (two draws), then the yaw rate ``r + sigma_r N(0, 1)`` (one draw). A field
    reported is drawn for even at zero noise, so one sigma never shifts another field's draws."""
    vel = rate = None
    if spec.velocity:
        vel = np.asarray(truth.vel_ned_ms, dtype=float)[:2] + spec.velocity_noise_ms * rng.standard_normal(2)
    if spec.yaw_rate:
        rate = float(truth.yaw_rate_rads) + spec.yaw_rate_noise_rads * float(rng.standard_normal())
    return ReportedFix(t, pos_ned_m, yaw_rad, vel, rate)


def _child_rng(rng: np.random.Generator) -> np.random.Generator:
    """An independent stream from ``rng``'s seed, without drawing from ``rng``."""
    try:
        return rng.spawn(1)[0]
    except (AttributeError, TypeError):     # a generator not seeded through a SeedSequence
        return np.random.default_rng(np.random.SeedSequence(0x7A4))


@dataclass
class TargetBroadcaster:
    sysid: int
    origin: tuple                      # (lat_deg, lon_deg, alt_m) of the target model's NED frame
    model: object = field(default_factory=CircleTarget)
    period_s: float = 1.0
    pos_noise_m: float = 0.0
    heading_noise_rad: float = 0.0
    dropout: float = 0.0               # probability that one fix is not sent
    rng: np.random.Generator = None
    current: object = None
    reports: ReportSpec = field(default_factory=ReportSpec)
    report_rng: np.random.Generator = None

    def __post_init__(self):
        if self.rng is None:
            self.rng = np.random.default_rng(self.sysid)
        if self.report_rng is None:
            self.report_rng = _child_rng(self.rng)
        self.truth: TargetTruth = self.model.initial()
        self.t = 0.0
        self._next_fix = 0.0
        self._next_hb = 0.0
        self._out = []
        self._fixes = []
        self.fixes_sent = 0
        self.fixes_dropped = 0
        self._geo = LocalGeodetic(self.origin)
        self._displace = None

    def displace_next_fix(self, north_m: float, east_m: float) -> None:
        """The next fix sent is off by this much (an outlier); the truth is not."""
        self._displace = (float(north_m), float(east_m))

    def pop_outgoing(self) -> list:
        out, self._out = self._out, []
        return out

    def pop_fixes(self) -> list:
        """The fixes broadcast since the last call (:class:`ReportedFix`, noise included), for other
        buses (NMEA 2000: :func:`sitl.nmea2000.target_pgns` sends what they report)."""
        out, self._fixes = self._fixes, []
        return out

    def handle(self, msg, t: float) -> None:
        """The target answers nothing (it only broadcasts)."""

    def advance(self, t: float) -> None:
        while self.t < t - 1e-12:
            h = min(0.1, t - self.t, max(min(self._next_fix, self._next_hb) - self.t, 1e-3))
            cur = None if self.current is None else self.current.velocity_ned(self.t, self.truth.pos_ned_m)
            self.truth = self.model.step(self.truth, h, current_ned_ms=cur)
            self.t += h
            self._emit()
        if self.t == 0.0:
            self._emit()

    def _emit(self) -> None:
        t_ms = int(self.t * 1000)
        if self.t + 1e-9 >= self._next_hb:
            self._next_hb += 1.0
            self._out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, M.MAV_STATE_ACTIVE, 3))
            self._out.append(M.MAVLink_system_time_message(_UNIX_USEC_AT_BOOT + 1000 * t_ms, t_ms & 0xFFFFFFFF))
        if self.t + 1e-9 < self._next_fix:
            return
        self._next_fix += self.period_s
        if self.dropout > 0.0 and self.rng.random() < self.dropout:
            self.fixes_dropped += 1
            return
        self.fixes_sent += 1
        fix = self._sample()
        self._fixes.append(fix)
        self._out.extend(self._messages(fix, t_ms))

    def _sample(self) -> ReportedFix:
        """This instant's fix: the pose's noise as it always was drawn, then the reported fields'."""
        tr = self.truth
        n, e = tr.pos_ned_m
        if self._displace is not None:                 # a GNSS glitch (fault injection): this fix only
            n, e = n + self._displace[0], e + self._displace[1]
            self._displace = None
        if self.pos_noise_m > 0.0:
            dn, de = self.rng.normal(0.0, self.pos_noise_m, 2)
            n, e = n + dn, e + de
        yaw = tr.yaw_rad + (self.rng.normal(0.0, self.heading_noise_rad) if self.heading_noise_rad > 0 else 0.0)
        return reported_fix(self.t, tr, np.array([n, e]), yaw, self.reports, self.report_rng)

    def _messages(self, fix: ReportedFix, t_ms: int) -> list:
        """FOLLOW_TARGET, and GLOBAL_POSITION_INT / ATTITUDE when the fix reports what they carry."""
        lat, lon, alt = self._geo.geodetic(float(fix.pos_ned_m[0]), float(fix.pos_ned_m[1]))
        lat_e7, lon_e7 = int(round(lat * 1e7)), int(round(lon * 1e7))
        yaw = float(fix.yaw_rad)
        caps, vel, rates = FT_POSITION | FT_ATTITUDE_RATES, _NAN3, _NAN3
        if fix.vel_ned_ms is not None:
            caps |= FT_VELOCITY
            vel = [float(fix.vel_ned_ms[0]), float(fix.vel_ned_ms[1]), 0.0]
        if fix.yaw_rate_rads is not None:
            rates = [0.0, 0.0, float(fix.yaw_rate_rads)]
        half = 0.5 * yaw
        out = [M.MAVLink_follow_target_message(t_ms, caps, lat_e7, lon_e7, float(alt), vel, _NAN3,
                                               [math.cos(half), 0.0, 0.0, math.sin(half)], rates, _NAN3, 0)]
        if fix.vel_ned_ms is not None:
            hdg_cdeg = int(round(math.degrees(yaw) * 100)) % 36000
            out.append(M.MAVLink_global_position_int_message(
                t_ms & 0xFFFFFFFF, lat_e7, lon_e7, int(round(alt * 1000)), 0,
                int(round(vel[0] * 100)), int(round(vel[1] * 100)), 0, hdg_cdeg))
        if fix.yaw_rate_rads is not None:
            out.append(M.MAVLink_attitude_message(t_ms & 0xFFFFFFFF, 0.0, 0.0, wrap_pi(yaw), 0.0, 0.0,
                                                  float(fix.yaw_rate_rads)))
        return out
