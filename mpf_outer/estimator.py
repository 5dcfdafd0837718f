"""Planar target estimator: the target's pose and velocities from ~1 Hz fixes.

The laws (10) and (17) use the target pose {p_t, R_t} and estimates of its
velocities v_hat_t, w_hat_t (Remark 3.3: the estimation errors act as extra
disturbances). The paper's target sends its pose at up to 1 Hz (section 4.1)
and gives no estimator; this one is ours.

State (local NED, yaw clockwise seen from above, SI units)::

    x = [p_n, p_e, psi, v_n, v_e, r]      position, yaw, NED velocity, yaw rate

The velocity is a free NED vector, so the course may differ from the heading
(a crab angle under current or sideslip); the heading is observed only by the
heading fixes and propagated by the yaw rate.

Motion models, continuous time, driven by white noise w_a (NED acceleration,
PSD ``accel_psd`` per axis) and w_r (yaw acceleration, PSD ``yaw_accel_psd``):

    "ct"  coordinated turn: the velocity rotates at the yaw rate (constant crab)
          p_dot = v,  psi_dot = r,  v_dot = r S v + w_a,  r_dot = w_r,  S = [[0, -1], [1, 0]]
    "cv"  constant velocity, constant yaw rate
          p_dot = v,  psi_dot = r,  v_dot = w_a,          r_dot = w_r

Both mean flows have closed forms (with th = r dt, a = sin(th)/r, b = (1 - cos th)/r)::

    ct:  v(dt) = Rot(th) v,   p(dt) = p + [[a, -b], [b, a]] v,   psi(dt) = psi + th
    cv:  v(dt) = v,           p(dt) = p + v dt,                  psi(dt) = psi + th

so the EKF's prediction ``predict_x`` is exact for the mean and ``F`` is the exact
Jacobian of that flow. The process noise is discretised for the actual step along
the mean trajectory, Q = int_0^dt Phi(dt, s) G Qc G^T Phi(dt, s)^T ds with Phi the
exact Jacobian of the flow from s to dt, by Simpson's rule (:func:`process_noise`:
exact for "cv", where it is the textbook q [[dt^3/3, dt^2/2], [dt^2/2, dt]] blocks;
within 0.3 % for "ct" at dt = 1 s). :func:`discrete_process_noise` is the Van Loan
form linearised at the start of the step, kept for reference: it is five times
slower (a 12 x 12 matrix exponential) and no closer.

``"imm"`` (the default) runs an IMM over three CT filters, the manoeuvre detector:

- quiet (``accel_psd``/``yaw_accel_psd``): a straight leg or a steady turn, which CT
  predicts exactly; the fixes are averaged over minutes (the paper's circle);
- onset (``imm_onset_*``): the start or the end of a turn, a yaw-rate step; within
  its one-second stay the heading and the rate are re-learnt from the next fix;
- manoeuvre (``imm_*``): a sustained change, a speed change or a slow turn.

Modes switch as a continuous-time Markov chain, quiet -> onset (share
``imm_onset_share``) or manoeuvre, each back to quiet, with mean sojourns
``imm_quiet_s``/``imm_onset_s``/``imm_manoeuvre_s``; M(dt) = expm(Lambda dt) for the
actual step (:class:`_ModeChain`). The mixing is the IMM's, x0_j = sum_i omega_ij x_i
and P0_j = sum_i omega_ij (P_i + (x_i - x0_j)(x_i - x0_j)'), but for one rule (ours):
while the other models' share 1 - omega_00 of the quiet model's prior is below
``imm_mix_threshold``, the quiet model's prior is its own posterior. Without it the
IMM feeds the quiet model a little of the onset model's covariance at every step, a
process noise far above its own (bench, circle: yaw RMS 0.0028 -> 0.0114 rad); with
it a real onset, where that share is ~1, still hands the quiet model the new rate.
Mode likelihoods and probabilities are filterpy's IMMEstimator.update (each mode kept
above 1e-6). filterpy's weighted sums know nothing of angles, so the models' yaws are
unwrapped around the first model's before every mixing and wrapped after. Between
fixes the output is sum_j mu_j f_j(x_j, t - t_fix) with the posterior mode
probabilities. How these were chosen is at the end of this docstring.

Measurements. A fix is the pose (position, optional heading) plus every other kinematic
field the target reports, each with its own 1-sigma (``*_noise_*``), stacked into one
linear measurement z = H x + v, R block-diagonal, rows in this order when present::

    position     [p_n, p_e]        pos_noise_m per axis       every fix
    heading      psi               heading_noise_rad          wrapped residual
    velocity     [v_n, v_e]        vel_noise_ms per axis      GLOBAL_POSITION_INT vx/vy, FOLLOW_TARGET vel
    yaw rate     r                 yaw_rate_noise_rads        FOLLOW_TARGET rates, ATTITUDE yawspeed,
                                                              NMEA 2000 127251 rate of turn
    COG/SOG      sog [cos cog, sin cog]  R rotated along the course: NMEA 2000 129026, GPS_RAW_INT
                 along-course sigma sog_noise_ms,
                 cross-course sigma sqrt(sog_noise_ms^2 + (sog cog_noise_rad)^2)

COG is meaningless at low speed: as a velocity with the cross-course sigma growing with
SOG, at speed the course pins the direction while at SOG -> 0 R tends to sog_noise^2 I
and the pair only says "speed about 0" (the sog_noise term keeps the cross-course sigma
from going to zero with the speed, which would claim a perfect velocity in a random
direction). COG and SOG are one measurement: either one alone is dropped. The velocity
is ground velocity (the state's v), the heading the bow's: a crab angle stays a crab
angle. A caller that has the same GNSS velocity as both vx/vy and COG/SOG passes one.

A reported field that is not a finite number of the right shape or is out of range
(|v| > 30 m/s, |r| > 2 rad/s, SOG outside [0, 30] m/s, COG outside [-2 pi, 2 pi]) is
dropped and counted in ``stats.fields_invalid`` (one per field), and the rest of the fix
is used. A fix with only a pose takes the code path of a fix before the fields existed
(bit for bit the same results when they were added, commit 870c202).
:meth:`TargetEstimator.update_kinematics` takes a message without a position (ATTITUDE's
heading and yawspeed, a rate-of-turn or COG/SOG PGN): it is gated and applied like a fix,
but never starts a track or keeps the estimate valid (that needs position fixes).

Fix handling (:meth:`TargetEstimator.update`):

- non-finite or malformed input (NaN/inf/None, wrong shape, a position more
  than 10 000 km from the origin, a NaN heading): dropped,
  ``stats.fixes_invalid``; never raises, never touches the filter;
- not newer than the newest fix already handled (out of order, duplicate), or
  older than the filter (an ``update_kinematics`` came after it):
  dropped, ``stats.fixes_stale``;
- innovation outside the chi-square gate (Mahalanobis distance at the
  probability of a +-``gate_sigma`` 1-D interval, for the fix's dof, 2 to 8:
  the whole measurement, fields included; with the IMM a fix is accepted if
  any one model's prediction passes, so a turn's first fix reaches the onset
  model: the price is that a heading up to ~0.3 rad off passes the gate too,
  through the onset model's wide heading prior):
  dropped, ``stats.fixes_rejected``; the filter is left exactly as it was.
  After ``max_consecutive_rejects`` rejections in a row the target is taken to
  really be elsewhere: the filter re-initialises from the last two rejected
  fixes (``stats.resets``), so the estimate is valid again at once;
- otherwise predict to ``t_fix`` and update (Joseph form), ``stats.fixes_applied``.

Every call lands in exactly one ``fixes_*`` counter (a re-initialising fix counts as
applied; ``update_kinematics`` without a track counts as ``fixes_untracked``).

Initialisation: position and heading from the first fix, velocity 0 with
sigma ``init_speed_sigma_ms`` and yaw rate 0 with sigma ``init_yaw_rate_sigma_rads``;
the second fix then sets the velocity (with that vague prior the Kalman update
is the two-point finite difference). :meth:`TargetEstimator.estimate` returns None
until two fixes have been applied (velocity unobservable from one). A fix
without heading leaves the heading to the yaw-rate prediction (sigma pi if no
heading has been seen yet).

Gaps: the estimate is None once no position fix has been accepted for ``timeout_s``.
When fixes resume within ``reinit_gap_s`` the filter continues: it predicts
across the gap (the covariance grows by Q of the whole gap, widening the gate)
and updates, so the velocity learnt before the gap is kept; if the target did
something the model did not expect, the gate and the consecutive-rejection
re-initialisation recover. After a gap longer than ``reinit_gap_s`` the old
track says too little and the filter restarts from the new fix.

:meth:`TargetEstimator.estimate` is the closed-form mean prediction above from
the last update to ``t`` (also slightly backwards), in plain floats: a few
microseconds, no covariance, no mutation.

Defaults (ours, the paper gives none), tuned on the paper's target (60 m
circle clockwise at 0.5 m/s, 1 Hz fixes, 1 m / 1 degree noise) and on a zig-zag
(the end of this docstring) with ``bench/estimator.py``; the reasons for the noise
values are at the fields:

=========================  ===============  ==============================================
field                      default          why
=========================  ===============  ==============================================
pos_noise_m                1.0 m            the scenarios' fix noise (1-sigma per axis)
heading_noise_rad          1 deg            the scenarios' fix noise (1-sigma)
vel_noise_ms               0.1 m/s          a small vessel's single-frequency GNSS
                                            receiver (u-blox M8/M9 class: 0.05 m/s
                                            speed accuracy in open sky), doubled for
                                            multipath and the antenna's motion on a
                                            rolling hull
yaw_rate_noise_rads        0.5 deg/s        a MEMS rate gyro (the target's autopilot or
                                            a heading sensor's rate of turn): 0.1-0.5
                                            deg/s of bias and vibration; the top of the
                                            range, as a bias is not white
sog_noise_ms               0.1 m/s          the same GNSS velocity as vel_noise_ms
cog_noise_rad              2 deg            the same receiver's course at a survey
                                            speed (0.05 m/s / 1.5 m/s); with the
                                            cross-course sog_noise_ms floor above
accel_psd                  1e-8 m^2/s^3     quiet model: a steady turn, predicted exactly
yaw_accel_psd              1e-11 rad^2/s^3  quiet model, idem
model                      "imm"            meets the paper figures like "ct" with the
                                            quiet PSDs, and keeps tracking a manoeuvre
                                            (bench: turns, a speed ramp, no re-inits)
imm_accel_psd              1e-3 m^2/s^3     manoeuvre model: 0.14 m/s walk in 20 s
imm_yaw_accel_psd          1e-5 rad^2/s^3   manoeuvre model: 0.014 rad/s walk in 20 s
imm_onset_accel_psd        1e-3 m^2/s^3     onset model: as the manoeuvre model
imm_onset_yaw_accel_psd    1e-2 rad^2/s^3   onset model: 0.1 rad/s (6 deg/s) of yaw-rate
                                            step in its 1 s stay; 1e-1 detects no
                                            faster and lets 50-degree heading glitches
                                            through the gate
imm_quiet_s                300 s            a turn every few minutes (10000 s: turns
                                            detected a fix later)
imm_onset_s                1.0 s            one fix: a step, not a state
imm_manoeuvre_s            300 s            left on the evidence
imm_onset_share            0.98             leaving quiet is mostly a turn's onset
imm_mix_threshold          0.2              a false onset on the circle reaches a share
                                            above 0.1 about once an hour (0.16 in
                                            paper-dob3 seed 2: p95 0.46 m at 0.1), a real
                                            one ~1 at its first fix
timeout_s                  5.0 s            five missed 1 Hz fixes
gate_sigma                 5.0              chi-square gate at the 5-sigma probability
                                            (1 - 5.7e-7): a Gaussian fix is never
                                            rejected in practice, a 50 m jump always is
max_consecutive_rejects    3                three consistent "outliers" are a real jump
reinit_gap_s               60.0 s           a minute of silence at 1 Hz
init_speed_sigma_ms        3.0 m/s          a small vessel's speed range (prior of fix two)
init_yaw_rate_sigma_rads   0.1 rad/s        6 deg/s, a hard turn of a small vessel
=========================  ===============  ==============================================

Manoeuvre detection: what was tried (issue 10). The two-model IMM (quiet + manoeuvre,
imm_quiet_s 10000 s) is excellent on the circle but lags a zig-zag's turns by ~4 s at
their start and end. Measured with ``bench/estimator.py`` (3 seeds; zig-zag: 1.2 m/s,
90 degrees at 3 deg/s, the rate a step; fp95/fv95: p95 of the position / velocity error
of points 25 m off the target in its frame) and in the full simulation of a 0.6 m/s
zig-zag (the same turns, every 150-180 s; the three vehicles of paper-dob3 on 25 m
circles; worst vehicle's MPF p95, mean of seeds 1-3; 0.018 m with the true target
state, 0.26 m / 0.70 m with the truth 1 s / 2 s late)::

                                     circle RMS            zig-zag (bench)                sim zig-zag
                                     pos    vel    yaw     pos95  yaw95  fp95 fv95 lag    steps  ramps
    two-model IMM (before)           .188  .0021  .0029    .857  .047   1.71  .72  4.0 s  2.34   2.13 (seeds 1-2)
    manoeuvre yaw PSD 1e-3, 10 s     .199  .0037  .0062    .698  .029   1.14  .43  2.2 s  1.24   -    (seeds 1-2)
    + onset-like: 1e-2 for 1 s       .192  .0042  .0075    .596  .026   1.03  .35  2.3 s   -     -
    + hold (threshold 0.01)          .163  .0016  .0026    .596  .025   1.03  .33  2.2 s  1.07   -    (seeds 1-2)
    two models, quiet 100 s, 1e-1    .243  .0056  .0073    .573  .029   1.06  .50  2.0 s  0.78   0.83 (seeds 1-2)
    three models (kept)              .176  .0024  .0028    .617  .026   1.04  .38  2.1 s  1.03   1.01

The last two-model line came nearest the simulation goal (<= 0.8 m) but fails the
circle (yaw RMS 0.0073 > 0.005, the paper figure) and loses a speed change: the bench's
0.5 -> 1.0 m/s ramp is gated out and re-initialised once a run, as a one-step onset
model cannot follow a sustained acceleration; hence the third model, the old
manoeuvre one, which takes 2 % of the departures from quiet. Also tried, all worse: the yaw-rate step as
a discrete jump of P_rr at the start of the step instead of white noise (sim 0.86 /
1.05); models never re-mixed from the quiet one (bench fp95 1.27); the manoeuvre
model's yaw PSD 1e-4 (better with a reported rate on ramps, sim 0.71 m, worse from
pose fixes, 0.95 / 1.21 m); imm_quiet_s 100 s (circle yaw 0.0037) and 1000 s
(sim 1.02 m); thresholds 0.05 / 0.1 / 0.3 (the simulated zig-zag 0.87 / 0.84 / 1.06 m,
but 0.1 left paper-dob3 seed 2 at p95 0.46 m, gamma spread 0.52 m, after one false
onset); a hysteresis on the threshold (no better). With the kept model the paper
scenarios all improved (paper-dob3 seeds 1-6 worst p95 0.28-0.40 -> 0.25-0.31 m).

Speed changes (stop-and-go: 1 m/s to rest at 0.1 m/s^2 and back, twice): with the manoeuvre
model at 1e-3 and 2 % of the departures, a stop went unseen for ~7 s (the velocity error
reached 0.9 m/s, the position 4 m; sim worst p95 3.08 m from pose fixes, seeds 1-5). Its PSD
1e-2 (1.98 m), 3e-2 (1.84 m), 1e-2 with a fifth of the departures (kept: 1.84 m; the zig-zag
0.99 -> 0.96 m, paper-dob3 0.26 m, the circle's velocity RMS 0.0024 -> 0.0040 m/s) and 3e-2
with half (1.83 m, but the circle's velocity RMS 0.0084 m/s: false manoeuvres). A stop is seen
only once the fixes have drifted from the prediction, 0.05 t^2 m after t s; a reported velocity
sees it at once (0.53 m).

The detection delay is the limit: a 3 deg/s step moves the heading by 3 sigma of a
1-degree fix in a second, so a turn is seen at the first fix after it in most cases
and at the second in the rest; the truth itself 2 s late gives 0.70 m. From pose fixes
alone the simulation's 0.8 m is not reached (1.03 m on steps, 1.01 m on ramps, from
2.3 m). A reported rate of
turn is seen at once (0.61 m on the steps, from 1.34 m; 0.79 m on the ramps, where the
quiet and manoeuvre models lag a changing rate; a reported velocity alone: 0.83 m on
the steps); the 0.3 m goal is below what 1 Hz fixes allow: their own delay costs
0.26 m (the truth 1 s late), and a 1 m fix's position averaged over a 150 s leg is
0.3-0.5 m off at p95. ``bench/estimator.py``'s detection floor (a CT filter told by the truth
when each manoeuvre happens) measures it: formation-point p95 on the smooth zig-zag 0.86 m from
pose fixes (the IMM 1.12 m) and 0.49 m with the reported velocity and rate at 0.05 m/s and
0.2 deg/s (the IMM 0.62 m).
"""

from __future__ import annotations

import functools
import math
import numbers
import sys
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, IMMEstimator
from scipy.linalg import expm
from scipy.stats import chi2

from .errors import ConfigError
from .geometry import wrap_pi

__all__ = [
    "EstimatorConfig",
    "EstimatorStats",
    "TargetEstimate",
    "TargetEstimator",
    "cogsog_velocity",
    "continuous_jacobian",
    "discrete_process_noise",
    "predict_mean",
    "process_noise",
    "transition_jacobian",
]

DIM_X = 6
IX_N, IX_E, IX_YAW, IX_VN, IX_VE, IX_R = range(DIM_X)
MODELS = ("ct", "cv", "imm")

# measurement matrices: position + heading, position only (z = H x); rows of the identity
_H3 = np.eye(3, DIM_X)
_H2 = np.eye(2, DIM_X)
_EYE = np.eye(DIM_X)
# a fix farther than this from the NED origin is corrupt, not a target (10 000 km)
_POS_LIMIT_M = 1e7
# reported fields beyond these are corrupt: 30 m/s (58 kn) and 2 rad/s (115 deg/s)
_VEL_LIMIT_MS = 30.0
_RATE_LIMIT_RADS = 2.0


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise, gating and validity of :class:`TargetEstimator` (defaults ours, see the module table)."""

    pos_noise_m: float = 1.0  # fix position 1-sigma per axis (R)
    heading_noise_rad: float = math.radians(1.0)  # fix heading 1-sigma (R)
    # Reported kinematic fields, 1-sigma each (R); the sources are in the module table.
    vel_noise_ms: float = 0.1  # NED velocity, per axis
    yaw_rate_noise_rads: float = math.radians(0.5)  # yaw rate / rate of turn
    sog_noise_ms: float = 0.1  # speed over ground
    cog_noise_rad: float = math.radians(2.0)  # course over ground, at speed
    # Continuous-time PSDs of the white NED acceleration (m^2/s^3, per axis) and
    # yaw acceleration (rad^2/s^3) of the single model, or of the IMM's quiet
    # model: a steady turn at constant speed, which CT predicts exactly, so the
    # noise only keeps the filter alive (speed walk sqrt(q t) = 0.006 m/s per
    # hour, yaw-rate walk 2e-4 rad/s per hour) and the fixes are averaged over
    # minutes. This is what meets the paper-target figures; alone ("ct") it is
    # too stiff for a manoeuvre, which the IMM's manoeuvre model then covers.
    accel_psd: float = 1e-8
    yaw_accel_psd: float = 1e-11
    timeout_s: float = 5.0
    gate_sigma: float = 5.0
    max_consecutive_rejects: int = 3
    model: str = "imm"
    reinit_gap_s: float = 60.0
    init_speed_sigma_ms: float = 3.0
    init_yaw_rate_sigma_rads: float = 0.1
    # IMM only (the bench figures behind these are in the module docstring).
    # Manoeuvre model, for sustained changes (a speed change, a slow turn):
    # velocity walk sqrt(q * 10 s) = 0.32 m/s and yaw-rate walk 0.01 rad/s
    # over a 10 s manoeuvre, so a boat stopping at 0.1 m/s^2 is followed
    # (1e-3, the zig-zag's choice, lags it by 10 s; 3e-2 spikes the circle's
    # velocity; a yaw PSD of 1e-4 or 1e-6 measured worse).
    imm_accel_psd: float = 1e-2
    imm_yaw_accel_psd: float = 1e-5
    # Onset model, for the start and the end of a turn (a yaw-rate step): over
    # its one-second stay the yaw rate may change by sqrt(q * 1 s) = 0.1 rad/s,
    # so one fix after the step re-learns the heading and the rate.
    imm_onset_accel_psd: float = 1e-3
    imm_onset_yaw_accel_psd: float = 1e-2
    # Mean sojourn times. Leaving the quiet model is a priori rare (one
    # manoeuvre in 300 s), and goes to the onset model (imm_onset_share) or the
    # manoeuvre model; the onset model lasts a step and returns to quiet, the
    # manoeuvre model leaves on the evidence.
    imm_quiet_s: float = 300.0
    imm_onset_s: float = 1.0
    imm_manoeuvre_s: float = 300.0
    imm_onset_share: float = 0.8  # 0.98 (turns only) leaves a speed change undetected for 7 s
    # The quiet model is mixed with the others only when their share of its
    # prior reaches this: below it the IMM would still feed it a little of their
    # covariance at every step, a process noise far above its own.
    imm_mix_threshold: float = 0.2

    def __post_init__(self):
        for f in fields(self):
            name, value = f.name, getattr(self, f.name)
            if name == "model":
                if value not in MODELS:
                    raise ConfigError(f"estimator.model: must be one of {MODELS}, got {value!r}")
            elif name in ("imm_onset_share", "imm_mix_threshold"):  # fractions: (0, 1] and [0, 1]
                try:
                    v = float(value)
                except (TypeError, ValueError):
                    raise ConfigError(f"estimator.{name}: expected a number, got {value!r}") from None
                lo_open = name == "imm_onset_share"
                if isinstance(value, bool) or not ((v > 0.0 if lo_open else v >= 0.0) and v <= 1.0):
                    raise ConfigError(f"estimator.{name}: must be a number in {'(0' if lo_open else '[0'}, 1], got {value!r}")
                object.__setattr__(self, name, v)
            elif name == "max_consecutive_rejects":
                if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                    raise ConfigError(f"estimator.max_consecutive_rejects: must be an integer >= 1, got {value!r}")
            else:
                try:
                    v = float(value)
                except (TypeError, ValueError):
                    raise ConfigError(f"estimator.{name}: expected a number, got {value!r}") from None
                if isinstance(value, bool) or not math.isfinite(v) or v <= 0.0:
                    raise ConfigError(f"estimator.{name}: must be a finite number > 0, got {value!r}")
                object.__setattr__(self, name, v)
        object.__setattr__(self, "max_consecutive_rejects", int(self.max_consecutive_rejects))
        if self.gate_sigma < 1.0:
            raise ConfigError(f"estimator.gate_sigma: must be >= 1 (a tighter gate rejects good fixes), got {self.gate_sigma}")
        if self.reinit_gap_s < self.timeout_s:
            raise ConfigError(
                f"estimator.reinit_gap_s: must be >= timeout_s ({self.timeout_s}), got {self.reinit_gap_s}"
            )


class TargetEstimate(NamedTuple):
    """The target at time ``t`` (NED, yaw wrapped to [-pi, pi)); ``age_s`` = t - last accepted fix.

    Immutable, read by attribute; a NamedTuple rather than a frozen dataclass because one is
    made per vehicle and control step (a third of the cost)."""

    t: float
    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_ms: np.ndarray
    yaw_rate_rads: float
    age_s: float


@dataclass
class EstimatorStats:
    """What happened to the fixes; each ``update`` call increments exactly one ``fixes_*``."""

    fixes_applied: int = 0
    fixes_stale: int = 0
    fixes_rejected: int = 0
    fixes_invalid: int = 0
    resets: int = 0  # re-initialisations after consecutive rejections or long gaps, and reset() calls
    # reported kinematic fields dropped (NaN/inf, out of range, wrong shape, COG without SOG
    # or SOG without COG), one per field; the rest of the call is still used
    fields_invalid: int = 0
    # update_kinematics with no track to update (no position fix yet, or none for reinit_gap_s)
    fixes_untracked: int = 0


# ---------------------------------------------------------------------------
# pure model functions


def _ct_coefficients(r: float, dt: float) -> tuple[float, float, float, float]:
    """a = sin(r dt)/r, b = (1 - cos(r dt))/r and their derivatives da/dr, db/dr (series near r dt = 0)."""
    th = r * dt
    if abs(th) < 1e-3:
        th2 = th * th
        A = 1.0 - th2 / 6.0 + th2 * th2 / 120.0  # sin(th)/th
        B = th * (0.5 - th2 / 24.0 + th2 * th2 / 720.0)  # (1 - cos th)/th
        dA = th * (-1.0 / 3.0 + th2 / 30.0)  # d/dth sin(th)/th
        dB = 0.5 - th2 / 8.0 + th2 * th2 / 144.0  # d/dth (1 - cos th)/th
    else:
        s, c = math.sin(th), math.cos(th)
        A = s / th
        B = (1.0 - c) / th
        dA = (th * c - s) / (th * th)
        dB = (th * s - (1.0 - c)) / (th * th)
    return dt * A, dt * B, dt * dt * dA, dt * dt * dB


def predict_mean(x, dt: float, model: str = "ct") -> tuple[float, ...]:
    """The closed-form mean flow x(dt) of ``model`` ("ct" or "cv") from x (6 floats); yaw not wrapped."""
    if type(x) is tuple:  # the estimator's own cached means: floats already
        pn, pe, psi, vn, ve, r = x
    else:
        pn, pe, psi, vn, ve, r = x.tolist() if isinstance(x, np.ndarray) else map(float, x)
    if model == "cv":
        return (pn + vn * dt, pe + ve * dt, psi + r * dt, vn, ve, r)
    th = r * dt
    c, s = math.cos(th), math.sin(th)
    if abs(th) < 1e-3:  # a = sin(th)/r, b = (1 - cos th)/r by their series (as _ct_coefficients)
        th2 = th * th
        a = dt * (1.0 - th2 / 6.0 + th2 * th2 / 120.0)
        b = dt * th * (0.5 - th2 / 24.0 + th2 * th2 / 720.0)
    else:
        a, b = s / r, (1.0 - c) / r
    return (
        pn + a * vn - b * ve,  # p(dt) = p + [[a, -b], [b, a]] v
        pe + b * vn + a * ve,
        psi + th,  # psi(dt) = psi + r dt
        c * vn - s * ve,  # v(dt) = Rot(r dt) v
        s * vn + c * ve,
        r,
    )


def _jacobian_tail(x, dt: float, model: str) -> tuple:
    """The columns v_n, v_e, r of :func:`transition_jacobian` (the rest is the identity) as six
    rows of three floats: the part the process noise (:func:`process_noise`) is made of."""
    if model == "cv":
        return ((dt, 0.0, 0.0), (0.0, dt, 0.0), (0.0, 0.0, dt), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    vn, ve, r = float(x[IX_VN]), float(x[IX_VE]), float(x[IX_R])
    a, b, da, db = _ct_coefficients(r, dt)
    th = r * dt
    c, s = math.cos(th), math.sin(th)
    return (
        (a, -b, da * vn - db * ve),  # p(dt) = p + [[a, -b], [b, a]] v
        (b, a, db * vn + da * ve),
        (0.0, 0.0, dt),  # psi(dt) = psi + r dt
        (c, -s, dt * (-s * vn - c * ve)),  # v(dt) = Rot(r dt) v
        (s, c, dt * (c * vn - s * ve)),
        (0.0, 0.0, 1.0),
    )


def transition_jacobian(x, dt: float, model: str = "ct") -> np.ndarray:
    """F = d x(dt) / d x(0), the exact Jacobian of :func:`predict_mean`."""
    t0, t1, t2, t3, t4, t5 = _jacobian_tail(x, dt, model)
    # rows n, e, psi, v_n, v_e, r; one array from one nested tuple (half the cost of 15 item writes)
    return np.array(((1.0, 0.0, 0.0) + t0, (0.0, 1.0, 0.0) + t1, (0.0, 0.0, 1.0) + t2,
                     (0.0, 0.0, 0.0) + t3, (0.0, 0.0, 0.0) + t4, (0.0, 0.0, 0.0) + t5))


def continuous_jacobian(x, model: str = "ct") -> np.ndarray:
    """A = df/dx of the continuous dynamics at x (constant for "cv")."""
    A = np.zeros((DIM_X, DIM_X))
    A[IX_N, IX_VN] = A[IX_E, IX_VE] = A[IX_YAW, IX_R] = 1.0
    if model == "ct":
        vn, ve, r = float(x[IX_VN]), float(x[IX_VE]), float(x[IX_R])
        A[IX_VN, IX_VE], A[IX_VN, IX_R] = -r, -ve  # v_n_dot = -r v_e
        A[IX_VE, IX_VN], A[IX_VE, IX_R] = r, vn  # v_e_dot = r v_n
    return A


def discrete_process_noise(A: np.ndarray, Qc: np.ndarray, dt: float) -> np.ndarray:
    """Q = int_0^dt e^{A s} Qc e^{A^T s} ds for x_dot = A x + w, E[w w^T] = Qc delta (Van Loan 1978).

    expm([[-A, Qc], [0, A^T]] dt) = [[., Phi^-1 Q], [0, Phi^T]], so Q = Phi (Phi^-1 Q).
    """
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    E = expm(M * dt)
    Phi = E[n:, n:].T  # Phi = e^{A dt}
    Q = Phi @ E[:n, n:]  # Q = Phi (Phi^-1 Q)
    return 0.5 * (Q + Q.T)


@functools.lru_cache(maxsize=64)
def _sqrt_psd(qc_diag: tuple) -> tuple:
    """``(sq, diag(sq^2))``: the square roots of the PSDs on v_n, v_e, r as floats, and Qc's
    block on them as a read-only array (a filter's constants, so computed once per config)."""
    sq = np.sqrt(np.asarray(qc_diag, dtype=float)[IX_VN:])
    D = np.diag(sq * sq)
    D.setflags(write=False)
    return tuple(sq.tolist()), D


def process_noise(x, qc_diag, dt: float, model: str = "ct") -> np.ndarray:
    """Q = int_0^dt Phi(dt, s) Qc Phi(dt, s)^T ds along the mean trajectory, by Simpson's rule.

    Phi(dt, s) = F(x(s), dt - s) is the exact Jacobian (:func:`transition_jacobian`) of the
    flow from s to dt at the mean x(s) = f(x, s); Qc = diag(qc_diag) with noise on v_n, v_e, r
    only. Composite Simpson, exact for "cv" in one interval (the integrand is quadratic in s:
    Q is the textbook q [[dt^3/3, dt^2/2], [dt^2/2, dt]] blocks); for "ct" (quartic in s
    through dp/dr, and trigonometric in r s) over n = max(1, ceil(dt / 1.25 s),
    ceil(|r| dt / 0.5)) intervals, within 0.8 % of the integral (0.3 % at dt = 1 s).
    Unlike the Van Loan form of :func:`discrete_process_noise` it is linearised along the
    turn rather than at its start, and it is five times cheaper than the 12 x 12 matrix
    exponential. (Q depends on the state through the turn, so it is not cached per dt.)
    """
    if dt <= 0.0:
        return np.zeros((DIM_X, DIM_X))
    (sq0, sq1, sq2), D = _sqrt_psd(tuple(qc_diag))  # Qc = (G sq)(G sq)'
    n = 1 if model == "cv" else max(1, math.ceil(dt / 1.25), math.ceil(abs(float(x[IX_R])) * dt / 0.5))
    h = dt / (2 * n)
    # Q = h/3 sum_k w_k B_k B_k' = (h/3) C C' with C = [sqrt(w_k) B_k], B_k = Phi(dt, s_k) G sq:
    # C's rows built on floats (B_k is Phi's columns v_n, v_e, r times sq), one array at the end
    rows = ([], [], [], [], [], [])
    for k in range(2 * n):
        w = 1.0 if k == 0 else (4.0 if k % 2 else 2.0)  # Simpson weights 1 4 2 4 ... 4 (1 at the end)
        rw = math.sqrt(w)
        c0, c1, c2 = rw * sq0, rw * sq1, rw * sq2
        tail = _jacobian_tail(x, dt, model) if k == 0 else _jacobian_tail(predict_mean(x, k * h, model), dt - k * h, model)
        for row, (p0, p1, p2) in zip(rows, tail):
            row += (p0 * c0, p1 * c1, p2 * c2)
    C = np.array(rows)
    Q = C @ C.T
    Q[IX_VN:, IX_VN:] += D  # k = 2n: Phi(dt, dt) = I, weight 1
    Q *= h / 3.0
    return 0.5 * (Q + Q.T)


# ---------------------------------------------------------------------------
# measurements


class _Measurement:
    """One call's measurement z = H x + v, v ~ N(0, R), linear in the state.

    Rows in this order, each present only if reported: position (2), heading (1),
    NED velocity (2), yaw rate (1), the velocity of a COG/SOG pair (2).
    ``yaw_row`` is the heading's row, whose residual is wrapped; ``n_pose`` the
    number of position and heading rows ahead of the kinematic ones.
    """

    __slots__ = ("z", "H", "R", "yaw_row", "n_pose", "leading")

    def __init__(self, z, H, R, yaw_row, n_pose, leading: int = 0):
        self.z, self.H, self.R, self.yaw_row, self.n_pose = z, H, R, yaw_row, n_pose
        # > 0 when H is the first ``leading`` rows of the identity (H x = x[:leading]), else 0
        self.leading = leading

    def residual(self, z: np.ndarray, hx: np.ndarray) -> np.ndarray:
        """y = z - h(x) with the heading component wrapped to [-pi, pi)."""
        y = z - hx
        if self.yaw_row is not None:
            y[self.yaw_row] = wrap_pi(float(y[self.yaw_row]))
        return y


class _Fields:
    """The valid reported kinematic fields of one call (None where absent or dropped)."""

    __slots__ = ("vel", "rate", "cogsog")

    def __init__(self, vel, rate, cogsog):
        self.vel, self.rate, self.cogsog = vel, rate, cogsog

    def __bool__(self) -> bool:
        return self.vel is not None or self.rate is not None or self.cogsog is not None


def _number(value, lo: float, hi: float) -> float | None:
    """float(value) if it is a finite number in [lo, hi], else None."""
    if isinstance(value, (bool, str, bytes)):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if lo <= v <= hi else None  # (NaN fails the comparison)


def _velocity(value) -> np.ndarray | None:
    """The (north, east) of a 2- or 3-component NED velocity (down ignored), if finite and < 30 m/s."""
    if isinstance(value, (str, bytes)):
        return None
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if v.shape not in ((2,), (3,)) or not np.all(np.isfinite(v)) or math.hypot(v[0], v[1]) > _VEL_LIMIT_MS:
        return None
    return v[:2].copy()


def _parse_fields(vel_ned_ms=None, yaw_rate_rads=None, sog_ms=None, cog_rad=None) -> tuple[_Fields | None, int]:
    """The usable reported fields and the number dropped (see ``EstimatorStats.fields_invalid``).

    Dropped: a velocity that is not 2 or 3 finite components or faster than 30 m/s; a yaw rate
    that is not finite or beyond 2 rad/s; a SOG not in [0, 30] m/s; a COG not in [-2 pi, 2 pi];
    and either of COG/SOG when the other is absent or dropped (the pair is one measurement).
    """
    if vel_ned_ms is None and yaw_rate_rads is None and sog_ms is None and cog_rad is None:
        return None, 0
    bad = 0
    vel = rate = cogsog = None
    if vel_ned_ms is not None:
        vel = _velocity(vel_ned_ms)
        bad += vel is None
    if yaw_rate_rads is not None:
        rate = _number(yaw_rate_rads, -_RATE_LIMIT_RADS, _RATE_LIMIT_RADS)
        bad += rate is None
    if sog_ms is not None or cog_rad is not None:
        sog = None if sog_ms is None else _number(sog_ms, 0.0, _VEL_LIMIT_MS)
        cog = None if cog_rad is None else _number(cog_rad, -2.0 * math.pi, 2.0 * math.pi)
        if sog is not None and cog is not None:
            cogsog = (sog, cog)
        else:
            bad += (sog_ms is not None) + (cog_rad is not None)
    fields = _Fields(vel, rate, cogsog)
    return (fields if fields else None), bad


def cogsog_velocity(sog_ms: float, cog_rad: float, sog_noise_ms: float, cog_noise_rad: float):
    """COG/SOG as a NED velocity measurement (z, R), the covariance along and across the course.

    z = sog [cos cog, sin cog];  R = s_a^2 u u' + s_c^2 w w',  u = [cos cog, sin cog],
    w = [-sin cog, cos cog], with s_a = sog_noise and s_c^2 = sog_noise^2 + (sog cog_noise)^2:
    at speed the course pins the cross-course velocity to sog * cog_noise; as SOG -> 0 the
    course says nothing and R -> sog_noise^2 I, "the speed is about 0", all the pair says.
    """
    c, s = math.cos(cog_rad), math.sin(cog_rad)
    var_a = sog_noise_ms * sog_noise_ms
    var_c = var_a + (sog_ms * cog_noise_rad) ** 2
    z = np.array((sog_ms * c, sog_ms * s))
    R = np.array(((var_a * c * c + var_c * s * s, (var_a - var_c) * c * s),
                  ((var_a - var_c) * c * s, var_a * s * s + var_c * c * c)))
    return z, R


# ---------------------------------------------------------------------------
# filters


class _MotionEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the closed-form mean flow; set ``dt`` before :meth:`predict`, ``meas`` before update."""

    def __init__(self, model: str, accel_psd: float, yaw_accel_psd: float):
        super().__init__(dim_x=DIM_X, dim_z=3)
        self.model = model
        self.x = np.zeros(DIM_X)
        self.qc_diag = (0.0, 0.0, 0.0, accel_psd, accel_psd, yaw_accel_psd)  # Qc = diag(qc_diag)
        self.dt = 0.0
        self.meas: _Measurement | None = None

    def predict_x(self, u=0):
        self.x = np.array(predict_mean(self.x, self.dt, self.model))  # x = f(x, dt), exact

    def predict(self, u=0):
        """filterpy's EKF.predict, line for line, without its copies into x_prior / P_prior (unread)."""
        F = self.F = transition_jacobian(self.x, self.dt, self.model)  # F = df/dx at x_{k-1}
        self.Q = process_noise(self.x, self.qc_diag, self.dt, self.model)  # Q = int Phi G Qc G' Phi' ds
        self.predict_x(u)  # x = f(x)
        self.P = np.dot(F, self.P).dot(F.T) + self.Q  # P = F P F' + Q
        self.x[IX_YAW] = wrap_pi(float(self.x[IX_YAW]))

    @property
    def log_likelihood(self) -> float:
        """log N(y; 0, S) of the last update from filterpy's S^-1 (its own goes through scipy.stats)."""
        if self._log_likelihood is None:
            sign, log_det = np.linalg.slogdet(self.S)
            if sign <= 0.0:  # S not positive definite: this model explains nothing
                self._log_likelihood = math.log(sys.float_info.min)
            else:
                d2 = float(self.y @ self.SI @ self.y)  # y' S^-1 y
                self._log_likelihood = -0.5 * (d2 + float(log_det) + len(self.y) * math.log(2.0 * math.pi))
        return self._log_likelihood

    def update(self, z=None, **_):
        """The Kalman update with ``self.meas`` (z, H, R); ``z`` is ignored (IMMEstimator passes it).

        filterpy's EKF.update, line for line, without its copies of z, x and P (a third of
        its cost) and with numpy's inverse."""
        m = self.meas
        H, R = m.H, m.R
        if m.leading:  # H = the first rows of I (a pose fix): its products are exact selections
            PHT = np.ascontiguousarray(self.P[:, : m.leading])  # (contiguous, as P @ H' is)
            self.S = PHT[: m.leading] + R  # S = H P H' + R
            hx = self.x[: m.leading]
        else:
            PHT = self.P @ H.T
            self.S = H @ PHT + R  # S = H P H' + R
            hx = H @ self.x
        self.SI = np.linalg.inv(self.S)
        self.K = PHT @ self.SI  # K = P H' S^-1
        self.y = m.residual(m.z, hx)  # y = z - H x (heading wrapped)
        self.x = self.x + self.K @ self.y  # x = x + K y
        I_KH = _EYE - self.K @ H
        self.P = I_KH @ self.P @ I_KH.T + self.K @ R @ self.K.T  # P = (I - K H) P (I - K H)' + K R K'  (Joseph)
        self._log_likelihood = self._likelihood = self._mahalanobis = None
        self.x[IX_YAW] = wrap_pi(float(self.x[IX_YAW]))


class _ModeChain:
    """The IMM's mode chain, quiet (0) <-> onset (1), quiet <-> manoeuvre (2), in continuous time (ours).

    Generator (rows sum to zero; a = 1/imm_quiet_s, s = imm_onset_share)::

        Lambda = [[-a,            a s,          a (1 - s)],
                  [1/imm_onset_s, -1/imm_onset_s, 0       ],
                  [1/imm_manoeuvre_s, 0,        -1/imm_manoeuvre_s]]

    and the transition matrix over a step M(dt) = expm(Lambda dt). The chain is a tree,
    hence reversible, so Lambda = V diag(lambda) V^-1 with real lambda, computed once:
    M(dt) = V diag(exp(lambda dt)) V^-1 costs a few microseconds per step.
    """

    def __init__(self, c: "EstimatorConfig") -> None:
        a, s = 1.0 / c.imm_quiet_s, c.imm_onset_share
        self.generator = np.array([
            [-a, a * s, a * (1.0 - s)],
            [1.0 / c.imm_onset_s, -1.0 / c.imm_onset_s, 0.0],
            [1.0 / c.imm_manoeuvre_s, 0.0, -1.0 / c.imm_manoeuvre_s],
        ])
        lam, V = np.linalg.eig(self.generator)
        self._lam, self._V = lam.real, V.real
        # (a chain that is not irreducible, imm_onset_share = 1, may have a repeated eigenvalue
        # and no eigenbasis: then the matrix exponential at every step)
        ok = np.all(np.abs(lam.imag) < 1e-12) and np.linalg.cond(self._V) < 1e8
        self._V_inv = np.linalg.inv(self._V) if ok else None
        self._cache: dict = {}  # dt -> M(dt)

    def transition(self, dt: float) -> np.ndarray:
        """M(dt) = V diag(exp(lambda dt)) V^-1, rows clipped at 0 and renormalised (rounding).

        Cached on the exact float ``dt`` (the fix intervals repeat, to the bit, a few values
        over and over), so a cached matrix is the one computed for that ``dt``; read-only."""
        M = self._cache.get(dt)
        if M is None:
            if self._V_inv is None:
                M = expm(self.generator * dt)
            else:
                M = (self._V * np.exp(self._lam * dt)) @ self._V_inv
            M = np.maximum(M, 0.0)
            M = M / M.sum(axis=1, keepdims=True)
            M.setflags(write=False)
            if len(self._cache) >= 64:  # bounded: irregular fix times would never repeat
                self._cache.clear()
            self._cache[dt] = M
        return M


class TargetEstimator:
    """The target's pose and velocities from timestamped pose fixes (see the module docstring)."""

    def __init__(self, config: EstimatorConfig = EstimatorConfig()) -> None:
        if not isinstance(config, EstimatorConfig):
            raise ConfigError(f"estimator: expected an EstimatorConfig, got {type(config).__name__}")
        self.config = config
        self.stats = EstimatorStats()
        self._R3 = np.diag([config.pos_noise_m**2, config.pos_noise_m**2, config.heading_noise_rad**2])
        self._R2 = self._R3[:2, :2]
        self._p_gate = math.erf(config.gate_sigma / math.sqrt(2.0))  # P(|N(0,1)| < gate_sigma)
        self._gate = {m: float(chi2.ppf(self._p_gate, m)) for m in (2, 3)}  # d^2 thresholds per dof
        self._chain = _ModeChain(config) if config.model == "imm" else None
        self._clear()

    # -- state ---------------------------------------------------------------
    def _clear(self) -> None:
        self._filters: list[_MotionEKF] = []
        self._imm: IMMEstimator | None = None
        self._means: list[tuple[float, ...]] = []  # posterior means as floats, for estimate()
        self._mu: tuple[float, ...] = ()
        self._t_filter = -math.inf  # time of the posterior (the last accepted measurement)
        self._t_pos = -math.inf  # time of the last accepted position fix
        self._t_newest = -math.inf  # newest position fix handled (accepted or rejected)
        self._t_newest_kin = -math.inf  # newest update_kinematics handled
        self._n_since_init = 0
        self._rejected: list[tuple[float, np.ndarray, float | None, _Fields | None]] = []

    def reset(self) -> None:
        """Forget the track (counters are kept; ``stats.resets`` counts this)."""
        self._clear()
        self.stats.resets += 1

    @property
    def initialised(self) -> bool:
        """True once two fixes have been applied since the last (re-)initialisation."""
        return self._n_since_init >= 2

    # -- fixes ---------------------------------------------------------------
    def update(
        self,
        t_fix: float,
        pos_ned_m,
        yaw_rad: float | None = None,
        *,
        vel_ned_ms=None,
        yaw_rate_rads: float | None = None,
        sog_ms: float | None = None,
        cog_rad: float | None = None,
    ) -> bool:
        """Offer a fix taken at ``t_fix``; True if it was applied (see the module docstring).

        ``pos_ned_m`` (north, east) and the optional heading ``yaw_rad`` are the pose; the
        keywords are the other kinematic fields the target reports, each a measurement with
        its own noise (``EstimatorConfig.*_noise_*``); a bad one is dropped and counted in
        ``stats.fields_invalid`` while the rest of the fix is used.
        """
        fix = self._parse(t_fix, pos_ned_m, yaw_rad)
        if fix is None:
            self.stats.fixes_invalid += 1
            return False
        t, z, yaw = fix
        if t <= self._t_newest or t < self._t_filter:
            self.stats.fixes_stale += 1
            return False
        self._t_newest = t
        fields, n_bad = _parse_fields(vel_ned_ms, yaw_rate_rads, sog_ms, cog_rad)
        self.stats.fields_invalid += n_bad
        if not self._filters or t - self._t_pos > self.config.reinit_gap_s:
            if self._filters:
                self.stats.resets += 1
            self._initialise(t, z, yaw, fields)
            self.stats.fixes_applied += 1
            return True
        saved = self._snapshot()
        self._predict(t - self._t_filter)
        meas = self._measurement(z, yaw is not None, fields)
        if self._gated(meas):
            self._correct(meas)
            self._t_filter = self._t_pos = t
            self._n_since_init += 1
            self._rejected.clear()
            self._cache()
            self.stats.fixes_applied += 1
            return True
        self._restore(saved)
        self._rejected.append((t, z, yaw, fields))
        if len(self._rejected) < self.config.max_consecutive_rejects:
            self.stats.fixes_rejected += 1
            return False
        self._reinitialise_from_rejected()
        self.stats.fixes_applied += 1
        return True

    def update_kinematics(
        self,
        t: float,
        *,
        yaw_rad: float | None = None,
        vel_ned_ms=None,
        yaw_rate_rads: float | None = None,
        sog_ms: float | None = None,
        cog_rad: float | None = None,
    ) -> bool:
        """Offer a message without a position (heading, velocity, rate of turn, COG/SOG) taken at ``t``.

        It updates the track (gated like a fix) but never starts one and never makes the
        estimate valid for longer: validity and the re-initialisation gap count from the last
        position fix. Counters: ``fixes_untracked`` when there is no track to update (before
        the first position fix, or ``reinit_gap_s`` after the last), ``fixes_stale`` when
        ``t`` is older than the filter or not newer than the last such message, ``fixes_invalid``
        when nothing usable is left, else ``fixes_applied`` / ``fixes_rejected``.
        """
        t = _number(t, -math.inf, math.inf)
        yaw = None if yaw_rad is None else _number(yaw_rad, -math.inf, math.inf)
        fields, n_bad = _parse_fields(vel_ned_ms, yaw_rate_rads, sog_ms, cog_rad)
        n_bad += yaw_rad is not None and yaw is None
        if t is None or (yaw is None and fields is None):
            self.stats.fixes_invalid += 1
            self.stats.fields_invalid += n_bad
            return False
        if t < self._t_filter or t <= self._t_newest_kin:
            self.stats.fixes_stale += 1
            return False
        if not self._filters or t - self._t_pos > self.config.reinit_gap_s:
            self.stats.fixes_untracked += 1
            return False
        self.stats.fields_invalid += n_bad
        self._t_newest_kin = t
        z = np.array([]) if yaw is None else np.array([wrap_pi(yaw)])
        meas = self._measurement(z, yaw is not None, fields)
        saved = self._snapshot()
        self._predict(t - self._t_filter)
        if not self._gated(meas):
            self._restore(saved)
            self.stats.fixes_rejected += 1
            return False
        self._correct(meas)
        self._t_filter = t
        self._cache()
        self.stats.fixes_applied += 1
        return True

    def _reinitialise_from_rejected(self) -> None:
        """The target really is elsewhere: restart from the last two rejected fixes."""
        recent = self._rejected[-2:]
        self._rejected.clear()
        self.stats.resets += 1
        self._initialise(*recent[0])
        if len(recent) == 2:
            t2, z2, yaw2, fields2 = recent[1]
            self._predict(t2 - self._t_filter)
            self._correct(self._measurement(z2, yaw2 is not None, fields2))
            self._t_filter = self._t_pos = t2
            self._n_since_init += 1
            self._cache()

    @staticmethod
    def _parse(t_fix, pos_ned_m, yaw_rad):
        try:
            t = float(t_fix)
            p = np.asarray(pos_ned_m, dtype=float).reshape(-1)
            yaw = None if yaw_rad is None else float(yaw_rad)
        except (TypeError, ValueError):
            return None
        if p.shape != (2,) or not (math.isfinite(t) and np.all(np.abs(p) < _POS_LIMIT_M)):
            return None  # (NaN fails the comparison too)
        if yaw is None:
            return t, p.copy(), None
        if not math.isfinite(yaw):
            return None
        return t, np.array([p[0], p[1], wrap_pi(yaw)]), yaw

    def _measurement(self, z_pose: np.ndarray, has_yaw: bool, fields: _Fields | None) -> _Measurement:
        """Stack the rows of one call: ``z_pose`` = position (2) and/or heading (1), then ``fields``."""
        n = len(z_pose)
        if fields is None and n >= 2:  # a pose fix: the fixed matrices (the path of the paper's target)
            return (_Measurement(z_pose, _H3, self._R3, IX_YAW, 3, leading=3) if has_yaw
                    else _Measurement(z_pose, _H2, self._R2, None, 2, leading=2))
        c = self.config
        rows = [IX_N, IX_E][: n - has_yaw] + ([IX_YAW] if has_yaw else [])
        var = [c.pos_noise_m**2] * (n - has_yaw) + ([c.heading_noise_rad**2] if has_yaw else [])
        zs = [float(v) for v in z_pose]
        if fields is not None and fields.vel is not None:
            zs += [float(fields.vel[0]), float(fields.vel[1])]
            rows += [IX_VN, IX_VE]
            var += [c.vel_noise_ms**2] * 2
        if fields is not None and fields.rate is not None:
            zs.append(fields.rate)
            rows.append(IX_R)
            var.append(c.yaw_rate_noise_rads**2)
        R = np.diag(var + ([0.0, 0.0] if fields is not None and fields.cogsog is not None else []))
        if fields is not None and fields.cogsog is not None:
            z2, R2 = cogsog_velocity(*fields.cogsog, c.sog_noise_ms, c.cog_noise_rad)
            zs += [float(z2[0]), float(z2[1])]
            rows += [IX_VN, IX_VE]
            R[-2:, -2:] = R2
        return _Measurement(np.array(zs), _EYE[rows], R, (n - 1) if has_yaw else None, n)

    def _threshold(self, m: int) -> float:
        """The chi-square gate's d^2 threshold for ``m`` dof (cached)."""
        g = self._gate.get(m)
        if g is None:
            g = self._gate[m] = float(chi2.ppf(self._p_gate, m))
        return g

    def _new_filters(self) -> list[_MotionEKF]:
        c = self.config
        if c.model == "imm":
            return [_MotionEKF("ct", a, y) for a, y in self._imm_psds()]
        return [_MotionEKF(c.model, c.accel_psd, c.yaw_accel_psd)]

    def _imm_psds(self) -> list[tuple[float, float]]:
        """(accel_psd, yaw_accel_psd) of the IMM's models: quiet, onset, manoeuvre."""
        c = self.config
        return [
            (c.accel_psd, c.yaw_accel_psd),
            (c.imm_onset_accel_psd, c.imm_onset_yaw_accel_psd),
            (c.imm_accel_psd, c.imm_yaw_accel_psd),
        ]

    def _transition(self, dt: float) -> np.ndarray:
        """The IMM's mode transition matrix over ``dt``."""
        return self._chain.transition(dt)

    def _initialise(self, t: float, z: np.ndarray, yaw: float | None, fields: _Fields | None = None) -> None:
        """Position and heading from the fix, velocity and yaw rate vague, then updated by ``fields``."""
        c = self.config
        x0 = np.zeros(DIM_X)
        x0[:2] = z[:2]  # position from the fix
        sig_yaw = c.heading_noise_rad if yaw is not None else math.pi
        x0[IX_YAW] = z[IX_YAW] if yaw is not None else 0.0  # heading from the fix, if any
        P0 = np.diag(
            [c.pos_noise_m**2, c.pos_noise_m**2, sig_yaw**2]
            + [c.init_speed_sigma_ms**2] * 2
            + [c.init_yaw_rate_sigma_rads**2]
        )
        self._filters = self._new_filters()
        for f in self._filters:
            f.x, f.P = x0.copy(), P0.copy()
        if len(self._filters) > 1:
            n = len(self._filters)
            self._imm = IMMEstimator(self._filters, mu=[1.0 / n] * n, M=self._transition(1.0))
        if fields is not None:  # the reported velocity / rate on the vague prior, no gate
            meas = self._measurement(np.array([]), False, fields)
            for f in self._filters:
                f.meas = meas
                f.update()
            if self._imm is not None:
                self._wrap_yaws()
        self._t_filter = self._t_pos = t
        self._n_since_init = 1
        self._rejected.clear()
        self._cache()

    def _snapshot(self):
        s = [(f.x.copy(), f.P.copy()) for f in self._filters]
        return s, (None if self._imm is None else self._imm.mu.copy())

    def _restore(self, saved) -> None:
        s, mu = saved
        for f, (x, P) in zip(self._filters, s):
            f.x, f.P = x, P
        if self._imm is not None:
            self._imm.mu = mu
            self._mixing_probabilities()

    def _unwrap_yaws(self) -> None:
        """Put every filter's yaw within pi of the first one's, so the IMM's weighted sums are right."""
        ref = float(self._filters[0].x[IX_YAW])
        for f in self._filters[1:]:
            f.x[IX_YAW] = ref + wrap_pi(float(f.x[IX_YAW]) - ref)

    def _predict(self, dt: float) -> None:
        for f in self._filters:
            f.dt = dt
        if self._imm is None:
            self._filters[0].predict()
            return
        self._imm.M = self._transition(dt)
        self._mixing_probabilities()  # cbar = mu M, omega for this dt
        self._hold_quiet_model()
        self._unwrap_yaws()
        self._mix()
        for f in self._filters:
            f.predict()  # (re-wraps its yaw)
        self._wrap_yaws()

    def _mixing_probabilities(self) -> None:
        """filterpy's IMMEstimator._compute_mixing_probabilities without its element loop, the same
        numbers: cbar = mu M, omega_ij = M_ij mu_i / cbar_j."""
        imm = self._imm
        imm.cbar = np.dot(imm.mu, imm.M)
        imm.omega = (imm.M * imm.mu[:, None]) / imm.cbar

    def _hold_quiet_model(self) -> None:
        """While the other models' share of the quiet model's prior is below ``imm_mix_threshold``,
        that prior is the quiet model's own posterior: omega[:, 0] = e_0 (module docstring)."""
        om = self._imm.omega
        if 1.0 - om[0, 0] < self.config.imm_mix_threshold:
            om[:, 0] = 0.0
            om[0, 0] = 1.0

    def _mix(self) -> None:
        """The IMM's mixing step (filterpy's IMMEstimator.predict without the per-element loops):
        x0_j = sum_i omega_ij x_i,  P0_j = sum_i omega_ij (P_i + (x_i - x0_j)(x_i - x0_j)')."""
        W = self._imm.omega  # W[i, j] = P(model i at k-1 | model j at k)
        X = np.array([f.x for f in self._filters])
        Ps = np.array([f.P for f in self._filters])
        X0 = W.T @ X
        for j, f in enumerate(self._filters):
            if W[j, j] == 1.0:
                continue  # its own posterior (the held quiet model, or a model alone)
            d = X - X0[j]
            f.x = X0[j]
            f.P = np.einsum("i,ikl->kl", W[:, j], Ps + d[:, :, None] * d[:, None, :])

    def _gated(self, meas: _Measurement) -> bool:
        """Chi-square gate on the predicted innovation; with the IMM, passing for any one model is enough."""
        H, R = meas.H, meas.R
        g = self._threshold(len(meas.z))
        m = meas.leading
        for f in self._filters:
            if m:  # H = the first m rows of I: the products are exact selections
                y = meas.residual(meas.z, f.x[:m])  # y = z - H x
                S = f.P[:m, :m] + R  # S = H P H' + R
            else:
                y = meas.residual(meas.z, H @ f.x)
                S = H @ f.P @ H.T + R
            d2 = float(y @ np.linalg.solve(S, y))  # d^2 = y' S^-1 y  ~ chi2(m)
            if d2 <= g:
                return True
        return False

    def _correct(self, meas: _Measurement) -> None:
        for f in self._filters:
            f.meas = meas
        if self._imm is None:
            self._filters[0].update()
            return
        self._unwrap_yaws()
        # filterpy's IMMEstimator.update: each filter's Joseph update, the mode likelihoods, mu;
        # without its combined x, P (nothing reads them, see _wrap_yaws) and its mixing
        # probabilities of the unclamped mu (recomputed below from the clamped one)
        imm = self._imm
        for i, f in enumerate(self._filters):
            f.update()
            imm.likelihood[i] = f.likelihood
        imm.mu = imm.cbar * imm.likelihood  # mu_j = cbar_j L_j / sum
        imm.mu /= np.sum(imm.mu)
        imm.mu = np.maximum(imm.mu, 1e-6)  # keep every mode alive
        imm.mu /= imm.mu.sum()
        self._mixing_probabilities()
        self._wrap_yaws()

    def _wrap_yaws(self) -> None:
        """Every model's yaw back in [-pi, pi).

        filterpy's combined ``x``, ``P`` are not kept (they are those of the IMM's construction:
        :meth:`_correct` does filterpy's update without them); nothing reads them:
        :meth:`estimate` mixes the models' own means."""
        for f in self._filters:
            f.x[IX_YAW] = wrap_pi(float(f.x[IX_YAW]))

    def _cache(self) -> None:
        self._means = [tuple(float(v) for v in f.x) for f in self._filters]
        self._mu = (1.0,) if self._imm is None else tuple(float(m) for m in self._imm.mu)

    # -- output --------------------------------------------------------------
    def estimate(self, t: float) -> TargetEstimate | None:
        """The target predicted to ``t`` (closed-form mean only, no mutation), or None.

        None before two fixes have been applied, when ``t - t_last_fix > timeout_s`` (stale
        data is never handed out: a position fix, not a kinematics message, refreshes it) or
        ``t`` is more than ``timeout_s`` before the last update (no far backwards prediction).
        """
        if self._n_since_init < 2:
            return None
        try:
            t = float(t)
        except (TypeError, ValueError):
            return None
        dt = t - self._t_filter
        age = t - self._t_pos  # = dt unless update_kinematics came after the last fix
        if not (abs(dt) <= self.config.timeout_s and age <= self.config.timeout_s):  # also False for NaN
            return None
        model = "ct" if self.config.model == "imm" else self.config.model
        if len(self._means) == 1:
            pn, pe, psi, vn, ve, r = predict_mean(self._means[0], dt, model)
        else:
            # IMM output: mode-probability weighted sum of the models' predictions, the
            # yaws unwrapped around the first model's (sum mu = 1)
            ref = self._means[0][IX_YAW]
            pn = pe = dpsi = vn = ve = r = 0.0
            for mu, mean in zip(self._mu, self._means):
                m0, m1, m2, m3, m4, m5 = predict_mean(mean, dt, model)
                pn += mu * m0
                pe += mu * m1
                dpsi += mu * wrap_pi(m2 - ref)
                vn += mu * m3
                ve += mu * m4
                r += mu * m5
            psi = ref + dpsi
        return TargetEstimate(t, np.array((pn, pe)), wrap_pi(psi), np.array((vn, ve)), r, age)
