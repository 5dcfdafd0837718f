"""Target estimator: the paper's circle target, wrap, gating, validity, discretisation, config;
the reported kinematic fields in closed form, bad fields, the pose-only reference, a zig-zag."""

from __future__ import annotations

import copy
import json
import math
import pathlib

import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from mpf_outer.estimator import (
    EstimatorConfig,
    TargetEstimator,
    cogsog_velocity,
    continuous_jacobian,
    discrete_process_noise,
    predict_mean,
    process_noise,
    transition_jacobian,
)
from mpf_outer.estimator import _ModeChain
from mpf_outer.geometry import wrap_pi
from sitl.target import StraightTarget

POS_NOISE_M = 1.0
YAW_NOISE_RAD = math.radians(1.0)
R_CIRCLE_M = 60.0
SPEED_MS = 0.5
RATE_RADS = SPEED_MS / R_CIRCLE_M  # clockwise in NED: yaw increasing


class Unicycle:
    """Truth: constant speed and yaw rate, course = yaw + crab (closed form)."""

    def __init__(self, speed_ms=SPEED_MS, rate_rads=RATE_RADS, yaw0_rad=0.3, crab_rad=0.0, p0=(10.0, -20.0)):
        self.v, self.r, self.yaw0, self.crab = speed_ms, rate_rads, yaw0_rad, crab_rad
        self.p0 = np.asarray(p0, dtype=float)

    def yaw(self, t):
        return self.yaw0 + self.r * t

    def pos(self, t):
        c0, c = self.yaw0 + self.crab, self.yaw(t) + self.crab
        if abs(self.r) < 1e-12:
            return self.p0 + self.v * t * np.array([math.cos(c0), math.sin(c0)])
        k = self.v / self.r  # p_dot = v [cos c, sin c]
        return self.p0 + k * np.array([math.sin(c) - math.sin(c0), math.cos(c0) - math.cos(c)])

    def vel(self, t):
        c = self.yaw(t) + self.crab
        return self.v * np.array([math.cos(c), math.sin(c)])

    def fix(self, t, rng):
        return (
            t,
            self.pos(t) + rng.normal(0.0, POS_NOISE_M, 2),
            wrap_pi(self.yaw(t) + rng.normal(0.0, YAW_NOISE_RAD)),
        )


def feed(est, truth, rng, t0, t1):
    """Fixes at 1 Hz over [t0, t1); returns the fixes."""
    fixes = [truth.fix(float(t), rng) for t in np.arange(t0, t1, 1.0)]
    for f in fixes:
        est.update(*f)
    return fixes


def errors_at_10hz(est, truth, fixes, t_from):
    """Velocity, position, yaw errors of estimate() at 10 Hz between the fixes, from t_from on."""
    ev, ep, ey = [], [], []
    for k, f in enumerate(fixes):
        est.update(*f)
        if f[0] < t_from:
            continue
        for j in range(10):
            t = f[0] + 0.1 * j
            e = est.estimate(t)
            assert e is not None
            ev.append(np.linalg.norm(e.vel_ned_ms - truth.vel(t)))
            ep.append(np.linalg.norm(e.pos_ned_m - truth.pos(t)))
            ey.append(wrap_pi(e.yaw_rad - truth.yaw(t)))
    def rms(a):
        return math.sqrt(float(np.mean(np.square(a))))

    return rms(ev), rms(ep), rms(ey), max(np.abs(ey))


def state_of(est):
    return (
        [(f.x.copy(), f.P.copy()) for f in est._filters],
        None if est._imm is None else est._imm.mu.copy(),
        est._t_filter,
        copy.copy(est.stats),
    )


def assert_same_state(a, b):
    (fa, mua, ta, sa), (fb, mub, tb, sb) = a, b
    assert ta == tb and sa == sb
    for (xa, Pa), (xb, Pb) in zip(fa, fb):
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(Pa, Pb)
    if mua is not None:
        np.testing.assert_array_equal(mua, mub)


def converged(seed=1, t_end=200.0, config=EstimatorConfig(), truth=None):
    rng = np.random.default_rng(seed)
    truth = truth or Unicycle()
    est = TargetEstimator(config)
    feed(est, truth, rng, 0.0, t_end)
    return est, truth, rng


# -- the paper's target -----------------------------------------------------


def test_paper_circle_target_meets_figures():
    """0.5 m/s on a 60 m circle, clockwise: after 300 s, 900 s at 10 Hz between 1 Hz fixes."""
    rng = np.random.default_rng(7)
    truth = Unicycle()
    fixes = [truth.fix(float(t), rng) for t in range(0, 1200)]
    vel, pos, yaw, _ = errors_at_10hz(TargetEstimator(), truth, fixes, t_from=300.0)
    assert vel <= 0.05  # the acceptance figure
    assert pos < 0.3
    assert yaw < 0.005
    # and the naive finite difference of the same fixes is far off (~1.4 m/s per axis)
    fd = [np.linalg.norm((b[1] - a[1]) - truth.vel(b[0])) for a, b in zip(fixes[300:], fixes[301:])]
    assert math.sqrt(np.mean(np.square(fd))) > 1.0


def test_crab_angle_course_differs_from_heading():
    truth = Unicycle(crab_rad=math.radians(10.0))
    est, truth, rng = converged(seed=3, t_end=400.0, truth=truth)
    e = est.estimate(399.5)
    course = math.atan2(e.vel_ned_ms[1], e.vel_ned_ms[0])
    assert abs(wrap_pi(course - e.yaw_rad - math.radians(10.0))) < math.radians(2.0)
    assert abs(wrap_pi(e.yaw_rad - truth.yaw(399.5))) < 0.01
    assert np.linalg.norm(e.vel_ned_ms - truth.vel(399.5)) < 0.05
    assert e.yaw_rate_rads == pytest.approx(RATE_RADS, abs=1e-3)


@pytest.mark.parametrize("model", ["ct", "cv", "imm"])
def test_each_model_tracks_a_straight_leg(model):
    truth = Unicycle(speed_ms=1.0, rate_rads=0.0, yaw0_rad=-2.0)
    cfg = EstimatorConfig(model=model, accel_psd=1e-5, yaw_accel_psd=1e-8)
    est, truth, rng = converged(seed=4, t_end=100.0, config=cfg, truth=truth)
    fixes = [truth.fix(float(t), rng) for t in range(100, 200)]
    vel, pos, yaw, _ = errors_at_10hz(est, truth, fixes, t_from=100.0)
    assert vel < 0.05 and pos < 0.6 and yaw < 0.01
    assert est.stats.fixes_rejected == 0


# -- heading wrap ---------------------------------------------------------------


@pytest.mark.parametrize("rate_rads", [0.05, -0.05])
def test_heading_wrap_at_pi(rate_rads):
    """A target turning through yaw = +-pi: no 2 pi jump in the innovation, the state or the output."""
    truth = Unicycle(speed_ms=1.0, rate_rads=rate_rads, yaw0_rad=math.copysign(2.0, rate_rads))
    rng = np.random.default_rng(11)
    est = TargetEstimator()
    feed(est, truth, rng, 0.0, 60.0)  # first crossing of pi at t = 23 s
    fixes = [truth.fix(float(t), rng) for t in range(60, 200)]  # crosses again at t = 149 s
    _, pos, _, yaw_max = errors_at_10hz(est, truth, fixes, t_from=60.0)
    assert est.stats.fixes_rejected == 0 and est.stats.resets == 0
    assert yaw_max < 0.03
    assert pos < 1.0
    for t in range(200, 220):  # output and filter state stay in [-pi, pi) through the crossing
        est.update(*truth.fix(float(t), rng))
        assert all(-math.pi <= fl.x[2] < math.pi for fl in est._filters)
        for j in range(10):
            assert -math.pi <= est.estimate(t + 0.1 * j).yaw_rad < math.pi


# -- bad fixes -------------------------------------------------------------------


def test_stale_and_out_of_order_fixes_are_dropped_and_counted():
    est, truth, rng = converged(t_end=60.0)
    before = state_of(est)
    e0 = est.estimate(59.5)
    assert est.update(59.0, truth.pos(59.0), truth.yaw(59.0)) is False  # equal to the filter time
    assert est.update(30.0, truth.pos(30.0) + 5.0, truth.yaw(30.0)) is False  # older
    assert est.stats.fixes_stale == 2
    assert_same_state(state_of(est), _with_stats(before, est))
    e1 = est.estimate(59.5)
    np.testing.assert_array_equal(e0.pos_ned_m, e1.pos_ned_m)
    assert est.update(60.0, *truth.fix(60.0, rng)[1:]) is True
    assert est.update(59.5, truth.pos(59.5)) is False  # arrived late, behind the newest
    assert est.stats.fixes_stale == 3


def _with_stats(before, est):
    f, mu, t, _ = before
    return f, mu, t, copy.copy(est.stats)


@pytest.mark.parametrize(
    "fix",
    [
        (61.0, [math.nan, 0.0], 0.1),
        (61.0, [0.0, math.inf], 0.1),
        (61.0, None, 0.1),
        (61.0, [1.0, 2.0, 3.0], 0.1),
        (61.0, "north", 0.1),
        (61.0, [0.0, 0.0], math.nan),
        (61.0, [0.0, 0.0], "up"),
        (math.nan, [0.0, 0.0], 0.1),
        (None, [0.0, 0.0], 0.1),
        (61.0, [1e300, 0.0], 0.1),
    ],
)
def test_invalid_fixes_are_dropped_counted_and_never_raise(fix):
    est, truth, _ = converged(t_end=61.0)
    before = state_of(est)
    assert est.update(*fix) is False
    assert est.stats.fixes_invalid == 1
    assert_same_state(state_of(est), _with_stats(before, est))
    assert est.estimate(61.5) is not None
    fresh = TargetEstimator()
    assert fresh.update(*fix) is False and fresh.estimate(61.0) is None  # nor does one initialise


def test_counters_account_for_every_call():
    est, truth, rng = converged(t_end=30.0)
    est.update(29.0, truth.pos(29.0))  # stale
    est.update(30.0, [math.nan, 0.0])  # invalid
    est.update(30.0, truth.pos(30.0) + 50.0, truth.yaw(30.0))  # rejected
    s = est.stats
    assert s.fixes_applied + s.fixes_stale + s.fixes_rejected + s.fixes_invalid == 33
    assert (s.fixes_applied, s.fixes_stale, s.fixes_rejected, s.fixes_invalid) == (30, 1, 1, 1)


# -- validity ------------------------------------------------------------------------


def test_validity_needs_two_fixes_and_times_out():
    truth, rng = Unicycle(), np.random.default_rng(2)
    est = TargetEstimator()
    assert est.estimate(0.0) is None
    est.update(*truth.fix(0.0, rng))
    assert est.estimate(0.5) is None  # velocity unobservable from one fix
    est.update(*truth.fix(1.0, rng))
    e = est.estimate(1.5)
    assert e is not None and e.age_s == pytest.approx(0.5)
    timeout = est.config.timeout_s
    assert est.estimate(1.0 + timeout - 1e-6) is not None
    assert est.estimate(1.0 + timeout + 1e-6) is None  # stale data is never handed out
    assert est.estimate(1.0 - timeout - 1e-6) is None
    assert est.estimate(math.nan) is None


def test_estimate_slightly_before_the_last_fix_is_the_backward_prediction():
    est, truth, _ = converged(t_end=300.0)
    e = est.estimate(298.8)
    assert e.age_s == pytest.approx(-0.2)
    assert np.linalg.norm(e.pos_ned_m - truth.pos(298.8)) < 0.5


def test_gap_goes_invalid_then_continues():
    """30 s of silence: invalid after timeout_s; when fixes resume the filter continues (no re-init)."""
    est, truth, rng = converged(t_end=400.0)
    assert est.estimate(399.0 + 4.0) is not None
    assert all(est.estimate(t) is None for t in np.arange(404.5, 430.0, 0.5))
    fixes = [truth.fix(float(t), rng) for t in range(430, 440)]
    assert est.update(*fixes[0]) is True
    e = est.estimate(430.5)
    assert e is not None
    assert np.linalg.norm(e.vel_ned_ms - truth.vel(430.5)) < 0.05  # kept across the gap
    assert np.linalg.norm(e.pos_ned_m - truth.pos(430.5)) < 1.0
    assert est.stats.resets == 0 and est.stats.fixes_rejected == 0


def test_long_gap_restarts_the_track():
    est, truth, rng = converged(t_end=100.0)
    t = 99.0 + est.config.reinit_gap_s + 10.0
    assert est.update(*truth.fix(t, rng)) is True
    assert est.stats.resets == 1
    assert est.estimate(t) is None  # a fresh track needs its second fix
    assert est.update(*truth.fix(t + 1.0, rng)) is True
    assert est.estimate(t + 1.0) is not None


# -- gating ------------------------------------------------------------------------------


def test_single_outlier_is_rejected_and_leaves_the_estimate_alone():
    est, truth, rng = converged(t_end=300.0)
    twin = copy.deepcopy(est)
    t, p, y = truth.fix(300.0, rng)
    assert est.update(t, p + np.array([50.0, 0.0]), y) is False
    assert est.stats.fixes_rejected == 1
    for k in range(301, 320):
        f = truth.fix(float(k), rng)
        assert est.update(*f) is True
        twin.update(*f)
    a, b = est.estimate(319.5), twin.estimate(319.5)  # twin: the same fixes without the outlier
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)  # the rejection left no trace
    np.testing.assert_array_equal(a.vel_ned_ms, b.vel_ned_ms)
    assert np.linalg.norm(a.pos_ned_m - truth.pos(319.5)) < 0.5
    assert est.stats.resets == 0


def test_permanent_jump_reinitialises_after_max_consecutive_rejects():
    est, truth, rng = converged(t_end=300.0)
    n = est.config.max_consecutive_rejects
    jump = np.array([-120.0, 80.0])
    results = []
    for k in range(300, 300 + n + 5):
        t, p, y = truth.fix(float(k), rng)
        results.append(est.update(t, p + jump, y))
    assert results[: n - 1] == [False] * (n - 1)
    assert all(results[n - 1 :])
    assert est.stats.fixes_rejected == n - 1 and est.stats.resets == 1
    t_last = 300.0 + n + 4
    e = est.estimate(t_last)
    assert e is not None
    assert np.linalg.norm(e.pos_ned_m - (truth.pos(t_last) + jump)) < 2.0
    assert abs(wrap_pi(e.yaw_rad - truth.yaw(t_last))) < 0.05


# -- estimate() is a pure prediction ----------------------------------------------------------


def test_estimate_does_not_mutate_state():
    est, truth, rng = converged(t_end=120.0)
    twin = copy.deepcopy(est)
    before = state_of(est)
    first = est.estimate(119.7)
    for t in (119.7, 119.2, 125.0, 200.0, 119.7, 118.9):
        est.estimate(t)
    assert_same_state(state_of(est), before)
    again = est.estimate(119.7)
    np.testing.assert_array_equal(first.pos_ned_m, again.pos_ned_m)
    np.testing.assert_array_equal(first.vel_ned_ms, again.vel_ned_ms)
    assert (first.yaw_rad, first.yaw_rate_rads) == (again.yaw_rad, again.yaw_rate_rads)
    for k in range(120, 130):  # and the future is the same as without the calls
        f = truth.fix(float(k), rng)
        est.update(*f)
        twin.update(*f)
    a, b = est.estimate(129.4), twin.estimate(129.4)
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)
    np.testing.assert_array_equal(a.vel_ned_ms, b.vel_ned_ms)


def test_position_only_fixes_leave_heading_to_the_prediction():
    est, truth, rng = converged(t_end=300.0)
    yaw_before = est.estimate(299.0).yaw_rad
    for k in range(300, 310):
        t, p, _ = truth.fix(float(k), rng)
        assert est.update(t, p) is True
    e = est.estimate(309.0)
    assert e.yaw_rad == pytest.approx(wrap_pi(yaw_before + e.yaw_rate_rads * 10.0), abs=2e-3)
    # 10 s on the estimated rate: in this seed a heading fix 2.5 sigma off at t = 287 s made
    # the quiet model take a share of the onset model's rate (0.001 rad/s off at 300 s), so
    # 0.015 rad here; seeds 2-8 stay within 0.007 rad, as the two-model IMM did
    assert abs(wrap_pi(e.yaw_rad - truth.yaw(309.0))) < 0.02


def test_reset_forgets_the_track():
    est, truth, rng = converged(t_end=20.0)
    est.reset()
    assert est.estimate(19.5) is None and est.stats.resets == 1
    assert est.update(*truth.fix(19.0, rng)) is True  # the newest-fix time is forgotten too


# -- the model, in closed form ----------------------------------------------------------------


@pytest.mark.parametrize("form", ["van_loan", "simpson"])
@pytest.mark.parametrize("dt", [0.4, 3.0])
def test_process_noise_matches_the_cv_closed_form(dt, form):
    qa, qr = 2e-3, 3e-5
    Qc = np.diag([0.0, 0.0, 0.0, qa, qa, qr])
    x = np.array([1.0, 2.0, 0.3, 0.8, -0.5, 0.07])  # "cv": Q does not depend on x
    if form == "van_loan":
        Q = discrete_process_noise(continuous_jacobian(x, "cv"), Qc, dt)
    else:
        Q = process_noise(x, np.diag(Qc), dt, "cv")
    block = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])  # white-noise acceleration
    expected = np.zeros((6, 6))
    for i, j, q in ((0, 3, qa), (1, 4, qa), (2, 5, qr)):  # (p_n, v_n), (p_e, v_e), (psi, r)
        expected[np.ix_([i, j], [i, j])] = q * block
    np.testing.assert_allclose(Q, expected, rtol=1e-10, atol=1e-16)


def test_ct_mean_is_the_exact_circle():
    truth = Unicycle(crab_rad=0.2)
    t0, dt = 37.0, 12.5
    x0 = [*truth.pos(t0), truth.yaw(t0), *truth.vel(t0), RATE_RADS]
    x1 = predict_mean(x0, dt, "ct")
    np.testing.assert_allclose(x1[:2], truth.pos(t0 + dt), atol=1e-9)
    np.testing.assert_allclose(x1[3:5], truth.vel(t0 + dt), atol=1e-12)
    assert x1[2] == pytest.approx(truth.yaw(t0 + dt))
    # and it degrades continuously to the straight line at r = 0
    xs = predict_mean([0, 0, 0, 1.0, 0.5, 1e-9], 10.0, "ct")
    np.testing.assert_allclose(xs[:2], [10.0, 5.0], atol=1e-6)


@pytest.mark.parametrize("model", ["ct", "cv"])
@pytest.mark.parametrize("r", [0.3, 1e-5, 0.0])
def test_transition_jacobian_matches_finite_differences(model, r):
    x = np.array([3.0, -2.0, 0.7, 0.4, -0.8, r])
    dt = 1.7
    F = transition_jacobian(x, dt, model)
    num = np.zeros((6, 6))
    h = 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        num[:, j] = (np.array(predict_mean(x + e, dt, model)) - np.array(predict_mean(x - e, dt, model))) / (2 * h)
    np.testing.assert_allclose(F, num, atol=1e-7)


# -- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("pos_noise_m", 0.0),
        ("pos_noise_m", -1.0),
        ("heading_noise_rad", math.nan),
        ("accel_psd", -1e-3),
        ("accel_psd", "big"),
        ("yaw_accel_psd", math.inf),
        ("timeout_s", 0.0),
        ("gate_sigma", 0.5),
        ("max_consecutive_rejects", 0),
        ("max_consecutive_rejects", 2.5),
        ("max_consecutive_rejects", True),
        ("model", "kalman"),
        ("reinit_gap_s", 1.0),  # shorter than timeout_s
        ("init_speed_sigma_ms", None),
        ("imm_quiet_s", -5.0),
        ("vel_noise_ms", 0.0),
        ("yaw_rate_noise_rads", math.nan),
        ("sog_noise_ms", -0.1),
        ("cog_noise_rad", "wide"),
        ("imm_onset_s", 0.0),
        ("imm_onset_yaw_accel_psd", -1e-2),
        ("imm_onset_share", 0.0),
        ("imm_onset_share", 1.5),
        ("imm_mix_threshold", -0.1),
        ("imm_mix_threshold", 2.0),
        ("imm_mix_threshold", True),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        EstimatorConfig(**{field: value})


def test_config_defaults_are_valid_and_frozen():
    cfg = EstimatorConfig()
    assert cfg.model == "imm" and cfg.max_consecutive_rejects == 3
    with pytest.raises(AttributeError):
        cfg.timeout_s = 1.0  # frozen: must raise
    with pytest.raises(ConfigError, match="EstimatorConfig"):
        TargetEstimator({"timeout_s": 5.0})  # not a config: must raise


# -- reported kinematic fields, in closed form ---------------------------------------------


def _fresh_with_one_fix(**fields):
    """A fresh estimator whose first fix (position + heading) also carries ``fields``."""
    est = TargetEstimator()
    assert est.update(0.0, [3.0, -4.0], 0.5, **fields) is True
    return est


def test_velocity_on_the_vague_prior_is_the_scalar_kalman_update():
    """P0 = diag(.., s0^2, s0^2, ..): v+ = s0^2 / (s0^2 + sv^2) z and P+ = s0^2 sv^2 / (s0^2 + sv^2)."""
    cfg = EstimatorConfig()
    z = np.array([1.2, -0.7])
    est = _fresh_with_one_fix(vel_ned_ms=z)
    p0, r = cfg.init_speed_sigma_ms**2, cfg.vel_noise_ms**2
    for f in est._filters:  # both IMM models start alike
        np.testing.assert_allclose(f.x[3:5], p0 / (p0 + r) * z, rtol=1e-12)
        np.testing.assert_allclose(np.diag(f.P)[3:5], p0 * r / (p0 + r), rtol=1e-12)
        np.testing.assert_array_equal(f.x[:3], [3.0, -4.0, 0.5])  # the pose is untouched
        assert f.P[0, 0] == cfg.pos_noise_m**2 and f.P[0, 3] == 0.0


def _converged_ct(t_end=120.0):
    """A single CT filter after straight-leg fixes: a full, correlated covariance."""
    cfg = EstimatorConfig(model="ct", accel_psd=1e-4, yaw_accel_psd=1e-6)
    truth = Unicycle(speed_ms=1.0, rate_rads=0.0, yaw0_rad=0.4)
    return converged(seed=5, t_end=t_end, config=cfg, truth=truth)


def _textbook(x, P, H, R, z):
    """x+ = x + K (z - H x), P+ = (I - K H) P, K = P H' (H P H' + R)^-1."""
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return x + K @ (z - H @ x), (np.eye(len(x)) - K @ H) @ P


def test_velocity_update_on_a_converged_filter_is_the_textbook_posterior():
    est, truth, _ = _converged_ct()
    f = est._filters[0]
    x0, P0 = f.x.copy(), f.P.copy()
    z = truth.vel(119.0) + np.array([0.05, -0.08])
    assert est.update_kinematics(119.0, vel_ned_ms=z) is True  # at the filter's time: no prediction
    H = np.eye(6)[[3, 4]]
    x1, P1 = _textbook(x0, P0, H, est.config.vel_noise_ms**2 * np.eye(2), z)
    np.testing.assert_allclose(f.x, x1, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(f.P, P1, rtol=1e-8, atol=1e-15)
    assert est.stats.fixes_applied == 121


def test_yaw_rate_pulls_r_with_the_scalar_gain():
    """r+ = r + P_rr / (P_rr + s_r^2) (z - r), and every state i by P_ir / (P_rr + s_r^2) (z - r)."""
    est, _, _ = _converged_ct()
    f = est._filters[0]
    x0, P0 = f.x.copy(), f.P.copy()
    z = 0.03
    assert est.update_kinematics(119.0, yaw_rate_rads=z) is True
    s2 = est.config.yaw_rate_noise_rads**2
    gain = P0[:, 5] / (P0[5, 5] + s2)
    np.testing.assert_allclose(f.x, x0 + gain * (z - x0[5]), rtol=1e-10, atol=1e-14)
    assert 0.0 < gain[5] < 1.0 and f.x[5] > x0[5]
    # and on the vague prior: r+ = s0^2 / (s0^2 + s_r^2) z
    fresh = _fresh_with_one_fix(yaw_rate_rads=z)
    p0 = est.config.init_yaw_rate_sigma_rads**2
    assert fresh._filters[0].x[5] == pytest.approx(p0 / (p0 + s2) * z, rel=1e-12)


def test_cogsog_covariance_is_rotated_along_the_course():
    sa, sc = 0.1, math.radians(2.0)
    for sog, cog in ((2.0, math.radians(30.0)), (0.7, -2.5), (0.0, 1.0)):
        z, R = cogsog_velocity(sog, cog, sa, sc)
        u, w = np.array([math.cos(cog), math.sin(cog)]), np.array([-math.sin(cog), math.cos(cog)])
        np.testing.assert_allclose(z, sog * u, atol=1e-15)
        assert u @ R @ u == pytest.approx(sa**2)  # along the course: the speed's noise
        assert w @ R @ w == pytest.approx(sa**2 + (sog * sc) ** 2)  # across: the course's, floored
        assert u @ R @ w == pytest.approx(0.0, abs=1e-15)
    _, R0 = cogsog_velocity(0.0, 1.0, sa, sc)
    np.testing.assert_allclose(R0, sa**2 * np.eye(2), atol=1e-18)  # at rest the course says nothing


def test_cogsog_at_speed_pins_the_course():
    cog, sog = math.radians(30.0), 2.0
    est = _fresh_with_one_fix(sog_ms=sog, cog_rad=cog)
    f = est._filters[0]
    v = f.x[3:5]
    assert math.atan2(v[1], v[0]) == pytest.approx(cog, abs=1e-12)  # isotropic prior: z's direction
    z, R = cogsog_velocity(sog, cog, est.config.sog_noise_ms, est.config.cog_noise_rad)
    P0 = est.config.init_speed_sigma_ms**2 * np.eye(2)
    K = P0 @ np.linalg.inv(P0 + R)
    np.testing.assert_allclose(v, K @ z, rtol=1e-12)
    np.testing.assert_allclose(f.P[3:5, 3:5], (np.eye(2) - K) @ P0, rtol=1e-10)
    w = np.array([-math.sin(cog), math.cos(cog)])
    assert math.sqrt(w @ f.P[3:5, 3:5] @ w) < 0.13  # ~ sqrt(0.1^2 + (2 * 2 deg)^2) = 0.11 m/s


def test_cogsog_at_rest_only_says_the_speed_is_small():
    est = _fresh_with_one_fix(sog_ms=0.0, cog_rad=2.0)  # a course reported at rest: noise
    Pv = est._filters[0].P[3:5, 3:5]
    s0, sa = est.config.init_speed_sigma_ms**2, est.config.sog_noise_ms**2
    np.testing.assert_allclose(Pv, s0 * sa / (s0 + sa) * np.eye(2), rtol=1e-10)  # no direction favoured
    np.testing.assert_allclose(est._filters[0].x[3:5], 0.0, atol=1e-15)


def test_the_gate_sees_the_whole_measurement():
    """A good position with a velocity 3 m/s off (in range, so not invalid) is one outlier."""
    est, truth, rng = converged(t_end=200.0)
    before = state_of(est)
    t, p, y = truth.fix(200.0, rng)
    assert est.update(t, p, y, vel_ned_ms=truth.vel(t) + [3.0, 0.0]) is False
    assert est.stats.fixes_rejected == 1 and est.stats.fields_invalid == 0
    assert_same_state(state_of(est), _with_stats(before, est))
    assert est.update(201.0, *truth.fix(201.0, rng)[1:], vel_ned_ms=truth.vel(201.0)) is True


# -- bad fields -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fields, n_bad",
    [
        ({"vel_ned_ms": [math.nan, 0.0]}, 1),
        ({"vel_ned_ms": [0.0, math.inf]}, 1),
        ({"vel_ned_ms": [25.0, 20.0]}, 1),  # 32 m/s
        ({"vel_ned_ms": [1.0, 2.0, 3.0, 4.0]}, 1),
        ({"vel_ned_ms": "fast"}, 1),
        ({"yaw_rate_rads": math.nan}, 1),
        ({"yaw_rate_rads": -2.5}, 1),
        ({"yaw_rate_rads": "left"}, 1),
        ({"sog_ms": -0.2, "cog_rad": 1.0}, 2),  # the pair goes together
        ({"sog_ms": 1.0, "cog_rad": math.nan}, 2),
        ({"sog_ms": 1.0, "cog_rad": 20.0}, 2),
        ({"sog_ms": 1.0}, 1),  # SOG alone
        ({"cog_rad": 1.0}, 1),  # COG alone
        ({"vel_ned_ms": [math.nan, 0.0], "yaw_rate_rads": 9.0, "sog_ms": math.inf, "cog_rad": 0.0}, 4),
    ],
)
def test_bad_fields_are_dropped_and_counted_and_the_pose_is_used(fields, n_bad):
    est, truth, rng = converged(t_end=100.0)
    twin = copy.deepcopy(est)
    f = truth.fix(100.0, rng)
    assert est.update(*f, **fields) is True
    assert twin.update(*f) is True
    assert est.stats.fields_invalid == n_bad and est.stats.fixes_applied == 101 and est.stats.fixes_invalid == 0
    for a, b in zip(est._filters, twin._filters):  # exactly the pose-only fix
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.P, b.P)


def test_a_bad_field_leaves_the_good_ones_in_use():
    est, truth, rng = converged(t_end=100.0)
    twin = copy.deepcopy(est)
    f = truth.fix(100.0, rng)
    v = truth.vel(100.0)
    assert est.update(*f, vel_ned_ms=v, yaw_rate_rads=math.nan) is True
    assert twin.update(*f, vel_ned_ms=v) is True
    assert est.stats.fields_invalid == 1
    for a, b in zip(est._filters, twin._filters):
        np.testing.assert_array_equal(a.x, b.x)


def test_a_three_component_velocity_uses_north_and_east():
    est, truth, rng = converged(t_end=100.0)
    twin = copy.deepcopy(est)
    f = truth.fix(100.0, rng)
    v = truth.vel(100.0)
    est.update(*f, vel_ned_ms=[v[0], v[1], 0.4])
    twin.update(*f, vel_ned_ms=v)
    np.testing.assert_array_equal(est._filters[0].x, twin._filters[0].x)


# -- messages without a position -------------------------------------------------------------


def test_kinematics_without_a_track_are_untracked_and_never_start_one():
    est = TargetEstimator()
    assert est.update_kinematics(0.0, vel_ned_ms=[1.0, 0.0], yaw_rate_rads=0.01) is False
    assert est.stats.fixes_untracked == 1 and not est._filters
    assert est.update_kinematics(1.0) is False  # nothing in it
    assert est.update_kinematics(1.0, vel_ned_ms=[math.nan, 0.0]) is False  # nothing usable
    assert est.update_kinematics(math.nan, yaw_rate_rads=0.01) is False
    assert est.stats.fixes_invalid == 3 and est.stats.fields_invalid == 1


def test_kinematics_update_the_track_but_not_its_validity():
    est, truth, rng = converged(t_end=100.0, truth=Unicycle(speed_ms=1.0, rate_rads=0.0))
    for k in range(1, 8):  # the position fixes stop at t = 99 s; velocities keep coming
        t = 99.0 + k
        assert est.update_kinematics(t, yaw_rad=truth.yaw(t), vel_ned_ms=truth.vel(t), yaw_rate_rads=0.0) is True
    assert est.stats.fixes_applied == 107
    e = est.estimate(99.0 + est.config.timeout_s - 0.1)
    assert e is not None and e.age_s == pytest.approx(est.config.timeout_s - 0.1)
    assert est.estimate(99.0 + est.config.timeout_s + 0.1) is None  # only a position refreshes it
    # an older message (behind the filter), a repeat and a position fix behind the filter are stale
    assert est.update_kinematics(105.5, vel_ned_ms=truth.vel(105.5)) is False
    assert est.update_kinematics(106.0, vel_ned_ms=truth.vel(106.0)) is False
    assert est.update(*truth.fix(105.5, rng)) is False
    assert est.stats.fixes_stale == 3
    assert est.update(*truth.fix(106.0, rng)) is True  # at the last message's time: fine
    e = est.estimate(106.5)
    assert e.age_s == pytest.approx(0.5)
    assert np.linalg.norm(e.vel_ned_ms - truth.vel(106.5)) < 0.05
    assert np.linalg.norm(e.pos_ned_m - truth.pos(106.5)) < 1.0


def test_a_kinematics_outlier_is_rejected_and_does_not_reinitialise():
    est, truth, _ = converged(t_end=100.0)
    before = state_of(est)
    for k in range(5):
        assert est.update_kinematics(99.5 + k, vel_ned_ms=[5.0, 5.0]) is False
    assert est.stats.fixes_rejected == 5 and est.stats.resets == 0
    assert_same_state(state_of(est), _with_stats(before, est))


def test_counters_account_for_every_call_with_fields():
    est, truth, rng = converged(t_end=30.0)
    est.update(*truth.fix(30.0, rng), vel_ned_ms=truth.vel(30.0))  # applied
    est.update(*truth.fix(31.0, rng), yaw_rate_rads=math.nan)  # applied, one bad field
    est.update_kinematics(31.5, yaw_rate_rads=RATE_RADS)  # applied
    est.update_kinematics(31.2, yaw_rate_rads=RATE_RADS)  # stale
    est.update_kinematics(32.0, yaw_rate_rads=1.0)  # rejected (0.3 rad/s off)
    s = est.stats
    assert (s.fixes_applied, s.fixes_stale, s.fixes_rejected, s.fixes_invalid, s.fixes_untracked) == (33, 1, 1, 0, 0)
    assert s.fields_invalid == 1


# -- pose-only fixes take exactly the path they took before the fields -----------------------

_REFERENCE = pathlib.Path(__file__).parent / "data" / "estimator_pose_only_reference.json"


# the defaults the reference was recorded with (three-model IMM before the speed-change retune)
REFERENCE_CONFIG = EstimatorConfig(imm_accel_psd=1e-3, imm_onset_share=0.98)


def pose_only_reference_run():
    """A zig-zag with position-only fixes, an outlier and a gap, default config.

    tests/data/estimator_pose_only_reference.json is this run recorded with the three-model
    IMM (issue 10). Its first version, recorded from a7c9c9d before the reported fields
    existed, was matched exactly by 870c202, which added them: a pose-only fix takes the
    path it took; the IMM's redesign after it changed pose-only results on purpose.
    The run pins the defaults it was recorded with (:data:`REFERENCE_CONFIG`: the manoeuvre
    model's PSD and share were retuned for speed changes afterwards), so it checks the code
    path, not the defaults. Re-record (only for a deliberate change) with
    ``python3 -c "import json, tests.test_estimator as t; print(json.dumps(t.pose_only_reference_run()))"``."""
    zz = StraightTarget(heading_rad=0.4, speed_ms=1.2,
                        turns=((100.0, 30.0, math.pi / 2), (250.0, 30.0, -math.pi / 2), (420.0, 30.0, math.pi / 2)))
    rng = np.random.default_rng(2024)
    s = zz.initial(0.0)
    est = TargetEstimator(REFERENCE_CONFIG)
    out = []
    for k in range(600):
        t = float(k)
        if k:
            s = zz.step(s, 1.0)
        if 330 < k < 350:
            continue  # a 19 s gap
        p = np.asarray(s.pos_ned_m) + rng.normal(0.0, 1.0, 2)
        y = wrap_pi(s.yaw_rad + rng.normal(0.0, math.radians(1.0)))
        if k == 200:
            p = p + 40.0  # an outlier
        est.update(t, p) if k % 7 == 3 else est.update(t, p, y)
        if k % 5 == 0:
            e = est.estimate(t + 0.5)
            out.append(None if e is None else [e.t, *map(float, e.pos_ned_m), e.yaw_rad, *map(float, e.vel_ned_ms),
                                               e.yaw_rate_rads])
    return {"estimates": out, "stats": dict(vars(est.stats))}


def test_pose_only_fixes_match_the_recorded_reference():
    ref = json.loads(_REFERENCE.read_text())
    run = pose_only_reference_run()
    assert len(ref["estimates"]) == 117 and ref["stats"]["fixes_applied"] == 580
    assert {k: run["stats"][k] for k in ref["stats"]} == ref["stats"]
    assert run["stats"]["fields_invalid"] == run["stats"]["fixes_untracked"] == 0
    assert [e is None for e in run["estimates"]] == [e is None for e in ref["estimates"]]
    got = np.array([e for e in run["estimates"] if e is not None])
    want = np.array([e for e in ref["estimates"] if e is not None])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)  # bit-identical on the recording machine



# -- manoeuvre detection: the three-model IMM -------------------------------------------------


def test_process_noise_follows_the_turn_within_the_quadrature():
    """Simpson's rule against a fine midpoint sum of the same integral, CT, 1 s and a long gap."""
    qd = (0.0, 0.0, 0.0, 1e-3, 1e-3, 1e-2)
    sq = np.sqrt(np.array(qd[3:]))
    x = np.array([0.0, 0.0, 0.3, 1.2, -0.4, 0.05])
    for dt, tol in ((1.0, 4e-3), (7.0, 2e-3)):
        n = 2000
        fine = np.zeros((6, 6))
        for k in range(n):
            s = (k + 0.5) * dt / n
            B = transition_jacobian(predict_mean(x, s), dt - s)[:, 3:] * sq
            fine += B @ B.T * (dt / n)
        Q = process_noise(x, qd, dt)
        assert np.max(np.abs(Q - fine)) <= tol * np.max(np.abs(fine))
        np.testing.assert_allclose(Q, Q.T, atol=0.0)
        assert np.all(np.linalg.eigvalsh(Q) > -1e-15)


@pytest.mark.parametrize("dt", [0.0, 0.3, 1.0, 60.0])
def test_mode_chain_is_the_matrix_exponential_of_its_generator(dt):
    from scipy.linalg import expm

    chain = _ModeChain(EstimatorConfig())
    L = chain.generator
    np.testing.assert_allclose(L.sum(axis=1), 0.0, atol=1e-15)
    M = chain.transition(dt)
    np.testing.assert_allclose(M, expm(L * dt), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(M.sum(axis=1), 1.0, rtol=1e-15)
    c = EstimatorConfig()
    assert L[0, 1] == pytest.approx(c.imm_onset_share / c.imm_quiet_s)  # quiet -> onset
    assert L[1, 0] == pytest.approx(1.0 / c.imm_onset_s) and L[1, 2] == 0.0  # onset -> quiet only


def test_the_quiet_model_keeps_its_own_prior_below_the_mixing_threshold():
    """On the steady circle the quiet model's prediction is its own EKF prediction, bit for bit."""
    est, truth, rng = converged(t_end=200.0)
    q = est._filters[0]
    lone = copy.deepcopy(q)
    est._predict(1.0)
    assert 1.0 - est._imm.omega[0, 0] == 0.0  # held
    lone.dt = 1.0
    lone.predict()
    np.testing.assert_array_equal(q.x, lone.x)
    np.testing.assert_array_equal(q.P, lone.P)
    # with the IMM's own mixing (threshold 0) the others leak into it: on the yaw rate a
    # thousand times the quiet model's own process noise in one step
    cfg = EstimatorConfig(imm_mix_threshold=0.0)
    est2, _, _ = converged(t_end=200.0, config=cfg)
    lone2 = copy.deepcopy(est2._filters[0])
    est2._predict(1.0)
    lone2.dt = 1.0
    lone2.predict()
    leak = est2._filters[0].P[5, 5] - lone2.P[5, 5]
    assert leak > 1e3 * cfg.yaw_accel_psd * 1.0


def _zigzag(seed, fields=(), turns_at=(150.0, 300.0, 450.0), t_end=560, query_hz=1):
    """A 1.2 m/s zig-zag, 90 degrees at 3 deg/s (rate steps), 1 Hz fixes 1 m / 1 deg (+ fields);
    rows (t, truth, estimate) at ``query_hz`` from each fix to the next."""
    turns = tuple((t0, 30.0, math.pi / 2 * (-1) ** k) for k, t0 in enumerate(turns_at))
    zz = StraightTarget(heading_rad=0.3, speed_ms=1.2, turns=turns)
    rng = np.random.default_rng(seed)
    s, est, rows = zz.initial(0.0), TargetEstimator(), []
    for k in range(t_end):
        if k:
            s = zz.step(s, 1.0)
        p = np.asarray(s.pos_ned_m) + rng.normal(0.0, 1.0, 2)
        y = wrap_pi(s.yaw_rad + rng.normal(0.0, math.radians(1.0)))
        kw = {}
        if "vel" in fields:
            kw["vel_ned_ms"] = np.asarray(s.vel_ned_ms) + rng.normal(0.0, 0.1, 2)
        if "rate" in fields:
            kw["yaw_rate_rads"] = s.yaw_rate_rads + rng.normal(0.0, math.radians(0.5))
        est.update(float(k), p, y, **kw)
        for j in range(query_hz):
            dt = j / query_hz
            rows.append((k + dt, zz.step(s, dt) if j else s, est.estimate(k + dt)))
    return rows, turns, est.stats


def _half_rate_lags(rows, turns):
    """Seconds from each onset / end of a turn until the rate estimate is past half the turn rate."""
    lags = []
    for t0, du, turn in turns:
        sgn, half = math.copysign(1.0, turn), 0.5 * abs(turn) / du
        for start, entering in ((t0, True), (t0 + du, False)):
            for t, _, e in rows:
                if t > start and (sgn * e.yaw_rate_rads >= half) == entering:
                    lags.append(t - start)
                    break
    return lags


def test_pose_fixes_alone_catch_a_turn_within_two_fixes():
    """A 3 deg/s rate step: the two-model IMM took 4 s (bench), the onset model two fixes at most."""
    for seed in (1, 2):
        rows, turns, stats = _zigzag(seed)
        lags = _half_rate_lags(rows, turns)
        assert len(lags) == 6 and max(lags) <= 2.0
        assert stats.fixes_rejected == 0 and stats.resets == 0
        # and the heading is back within 3 degrees 5 s after each step
        for t0, du, _ in turns:
            for start in (t0, t0 + du):
                for t, s, e in rows:
                    if start + 5.0 <= t <= start + 10.0:
                        assert abs(wrap_pi(e.yaw_rad - s.yaw_rad)) < math.radians(3.0)


def test_a_measured_rate_step_is_taken_at_once_not_gated_out():
    """With the yaw rate reported (0.5 deg/s), the step is a 6-sigma innovation: the onset model
    takes it at the first fix (the two-model IMM rejected 5 fixes a run and re-initialised)."""
    rows, turns, stats = _zigzag(4, fields=("vel", "rate"))
    assert stats.fixes_rejected == 0 and stats.resets == 0
    assert max(_half_rate_lags(rows, turns)) <= 1.0


def test_a_heading_glitch_is_still_rejected():
    est, truth, rng = converged(t_end=200.0)
    t, p, y = truth.fix(200.0, rng)
    assert est.update(t, p, y + 0.5) is False  # 29 degrees: outside every model's gate
    assert est.stats.fixes_rejected == 1


def _zigzag_velocity_errors(fields, seed=3):
    """Velocity error norms at 10 Hz in the 5 s after each onset and each end of three turns."""
    rows, turns, stats = _zigzag(seed, fields=fields, query_hz=10)
    steps = [b for t0, du, _ in turns for b in (t0, t0 + du)]
    errs = [np.linalg.norm(e.vel_ned_ms - s.vel_ned_ms) for t, s, e in rows if any(b <= t < b + 5.0 for b in steps)]
    return np.array(errs), stats


def test_zigzag_reported_rate_of_turn_cuts_the_velocity_error_at_a_turn():
    """In the 5 s after a turn's onset or end the velocity lags the rate estimate; a reported rate
    of turn (0.5 deg/s) halves that error (0.042 -> 0.019 m/s RMS in this seed). A reported
    velocity alone (0.1 m/s) does not (0.053 m/s): one fix of it says less about a new turn
    than the heading does, and 30 s of 1 m fixes as much as 30 of it."""
    pose, _ = _zigzag_velocity_errors(())
    rated, st = _zigzag_velocity_errors(("vel", "rate"))
    assert st.resets == 0 and st.fields_invalid == 0 and st.fixes_rejected == 0
    rms_pose, rms_rated = (math.sqrt(float(np.mean(e * e))) for e in (pose, rated))
    assert rms_rated < 0.6 * rms_pose
