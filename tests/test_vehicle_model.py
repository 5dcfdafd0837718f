"""The SITL vehicle model (eq. 1 behind an inner loop) and the current fields."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from sitl.environment import (
    ConstantCurrent,
    Environment,
    NoCurrent,
    RateDisturbance,
    ShearCurrent,
    SlowlyVaryingCurrent,
    SpatialCurrent,
    SumCurrent,
    VortexCurrent,
    current_from_config,
    environment_from_config,
    rate_disturbance_from_config,
)
from sitl.model import (
    DT_MAX_S,
    MeasuredPose,
    NavNoise,
    VehicleConfig,
    VehicleState,
    measure_pose,
    step,
)

INSTANT = dict(speed_tau_s=0.0, rate_tau_s=0.0, accel_max_mss=math.inf, ang_accel_max_radss=math.inf)


def run(state, cfg, v, w, dt, steps, **kw):
    for _ in range(steps):
        state = step(state, cfg, v, w, dt, **kw)
    return state


# --------------------------------------------------------------------------- config


def test_config_defaults_are_the_lauv_limits():
    c = VehicleConfig()
    assert (c.dim, c.speed_min_ms, c.speed_max_ms, c.rate_max_rads) == (2, 0.0, 1.7, 1.0)
    assert (c.speed_tau_s, c.rate_tau_s, c.accel_max_mss, c.ang_accel_max_radss) == (1.0, 0.3, 0.5, 2.0)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"dim": 4}, "vehicle.dim"),
        ({"speed_min_ms": 2.0}, "vehicle.speed_min_ms"),
        ({"rate_max_rads": 0.0}, "vehicle.rate_max_rads"),
        ({"speed_tau_s": -1.0}, "vehicle.speed_tau_s"),
        ({"accel_max_mss": 0.0}, "vehicle.accel_max_mss"),
        ({"ang_accel_max_radss": float("nan")}, "vehicle.ang_accel_max_radss"),
        ({"speed_max_ms": float("inf")}, "vehicle.speed_max_ms"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, fragment):
    with pytest.raises(ConfigError, match=fragment):
        VehicleConfig(**kwargs)


def test_config_from_mapping():
    c = VehicleConfig.from_mapping({"dim": 3, "speed_max_ms": 2.0}, where="vehicles.auv1")
    assert c.dim == 3 and c.speed_max_ms == 2.0
    with pytest.raises(ConfigError, match=r"vehicles\.auv1: unknown key\(s\) 'top_speed'"):
        VehicleConfig.from_mapping({"top_speed": 2.0}, where="vehicles.auv1")
    with pytest.raises(ConfigError, match=r"vehicles\.auv1\.speed_tau_s: must be a number"):
        VehicleConfig.from_mapping({"speed_tau_s": "fast"}, where="vehicles.auv1")
    with pytest.raises(ConfigError, match=r"vehicles\.auv1\.rate_tau_s: must be >= 0"):
        VehicleConfig.from_mapping({"rate_tau_s": -0.1}, where="vehicles.auv1")


def test_start_state():
    s = VehicleState.start(2, [1.0, 2.0], 0.5, speed_ms=1.0)
    assert s.yaw_rad == pytest.approx(0.5) and s.speed_ms == 1.0 and s.rates_rads.shape == (1,)
    assert s.pitch_rad == 0.0 and s.roll_rad == 0.0
    s3 = VehicleState.start(3, [0, 0, 5], 1.0, pitch_rad=0.2, roll_rad=-0.1)
    assert (s3.roll_rad, s3.pitch_rad, s3.yaw_rad) == pytest.approx((-0.1, 0.2, 1.0))
    assert s3.rates_rads.shape == (3,)
    with pytest.raises(ConfigError, match="pitch_rad"):
        VehicleState.start(2, [0, 0], 0.0, pitch_rad=0.1)
    with pytest.raises(ConfigError, match="pos_ned_m"):
        VehicleState.start(2, [0, 0, 0], 0.0)


def test_state_arrays_are_read_only():
    for dim, w in ((2, 0.1), (3, [0.0, 0.0, 0.1])):
        s0 = VehicleState.start(dim, [0.0] * dim, 0.0)
        s1 = step(s0, VehicleConfig(dim=dim), 1.0, w, 0.1)
        for s in (s0, s1):
            for a in (s.pos_ned_m, s.R, s.rates_rads):
                with pytest.raises(ValueError):
                    a[0] = 1.0
                with pytest.raises(ValueError):
                    a.flags.writeable = True


# --------------------------------------------------------------------------- 2D


def test_constant_commands_give_a_circle_of_radius_v_over_omega():
    cfg = VehicleConfig()
    v, w = 1.2, 0.3
    s = run(VehicleState.start(2, [10.0, -5.0], 0.7), cfg, v, w, 0.1, 300)  # 30 s: settled
    assert s.speed_ms == pytest.approx(v, abs=1e-9) and s.rates_rads[0] == pytest.approx(w, abs=1e-12)
    # clockwise turn: the centre is on the right, R e_2 (body y = right)
    centre = s.pos_ned_m + (v / w) * s.R[:, 1]
    period = 2 * math.pi / w
    dt = period / 157
    for k in range(157):
        s = step(s, cfg, v, w, dt)
        assert np.linalg.norm(s.pos_ned_m - centre) == pytest.approx(v / w, abs=1e-9)
    assert np.allclose(s.pos_ned_m, centre - (v / w) * s.R[:, 1], atol=1e-9)


def test_circle_closed_form_position_after_time_t():
    cfg = VehicleConfig(**INSTANT)
    v, w, T = 1.0, -0.25, 7.3  # counter-clockwise
    s = VehicleState.start(2, [0.0, 0.0], 0.0, speed_ms=v)
    s = step(s, cfg, v, w, 1e-12)  # snap the rate state to the command
    s = run(s, cfg, v, w, T / 73, 73)
    # unicycle from the origin heading north: n = v sin(wt)/w, e = v (1 - cos(wt))/w
    assert s.pos_ned_m == pytest.approx([v * math.sin(w * T) / w, v * (1 - math.cos(w * T)) / w], abs=1e-9)
    assert s.yaw_rad == pytest.approx(w * T, abs=1e-12)


def test_first_order_lag_reaches_63_percent_at_tau():
    cfg = VehicleConfig()  # speed_tau 1 s, rate_tau 0.3 s
    v_cmd = 0.4  # initial slope v_cmd / tau = 0.4 m/s^2 < accel_max 0.5: pure lag
    w_cmd = 0.5  # slope 1.67 rad/s^2 < 2
    s = VehicleState.start(2, [0, 0], 0.0)
    s_tau = run(s, cfg, v_cmd, w_cmd, 0.3 / 30, 30)
    assert s_tau.rates_rads[0] == pytest.approx((1 - math.exp(-1)) * w_cmd, rel=1e-12)
    s_tau = run(s, cfg, v_cmd, w_cmd, 0.05, 20)
    assert s_tau.speed_ms == pytest.approx((1 - math.exp(-1)) * v_cmd, rel=1e-12)


def test_rate_limits_make_a_ramp():
    cfg = VehicleConfig()
    s = run(VehicleState.start(2, [0, 0], 0.0), cfg, 1.7, 1.0, 0.02, 50)  # 1 s
    assert s.speed_ms == pytest.approx(0.5, abs=1e-12)  # accel_max 0.5 m/s^2 for 1 s
    s = run(VehicleState.start(2, [0, 0], 0.0), cfg, 1.7, 1.0, 0.02, 10)  # 0.2 s
    assert s.rates_rads[0] == pytest.approx(0.4, abs=1e-12)  # 2 rad/s^2 for 0.2 s


def test_saturation_holds():
    cfg = VehicleConfig()
    rng = np.random.default_rng(1)
    s = VehicleState.start(2, [0, 0], 0.0)
    prev_v, prev_w = s.speed_ms, s.rates_rads[0]
    for _ in range(2000):
        dt = 0.05
        s = step(s, cfg, rng.uniform(-5, 5), rng.uniform(-5, 5), dt)
        assert 0.0 <= s.speed_ms <= 1.7
        assert abs(s.rates_rads[0]) <= 1.0
        assert abs(s.speed_ms - prev_v) <= 0.5 * dt + 1e-12
        assert abs(s.rates_rads[0] - prev_w) <= 2.0 * dt + 1e-12
        prev_v, prev_w = s.speed_ms, s.rates_rads[0]
    s = run(s, cfg, 10.0, -10.0, 0.1, 200)
    assert s.speed_ms == pytest.approx(1.7, abs=1e-6) and s.rates_rads[0] == pytest.approx(-1.0, abs=1e-6)
    assert s.speed_ms <= 1.7 and s.rates_rads[0] >= -1.0


def test_constant_current_drifts_exactly_current_times_t_at_zero_speed():
    cfg = VehicleConfig()
    c = np.array([0.13, -0.21])
    s0 = VehicleState.start(2, [3.0, 4.0], 1.0)
    s = run(s0, cfg, 0.0, 0.0, 0.1, 1000)
    assert np.array_equal(s.pos_ned_m, s0.pos_ned_m)  # no current, no motion
    s = run(s0, cfg, 0.0, 0.0, 0.1, 1000, current_ned_ms=c)
    assert s.pos_ned_m == pytest.approx(s0.pos_ned_m + c * 100.0, abs=1e-10)
    assert s.yaw_rad == pytest.approx(1.0)


def test_rate_disturbance_turns_the_vehicle():
    cfg = VehicleConfig()
    s = run(VehicleState.start(2, [0, 0], 0.0), cfg, 0.0, 0.0, 0.1, 100, rate_disturbance_rads=0.02)
    assert s.yaw_rad == pytest.approx(0.2, abs=1e-12)
    s = run(VehicleState.start(2, [0, 0], 0.0), cfg, 0.0, 0.0, 0.1, 100,
            rate_disturbance_rads=RateDisturbance(0.02).value(0.0, 2))
    assert s.yaw_rad == pytest.approx(0.2, abs=1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_commands_and_disturbances_never_produce_nan(bad):
    cfg = VehicleConfig()
    s = VehicleState.start(2, [0, 0], 0.0, speed_ms=1.0)
    for _ in range(100):
        s = step(s, cfg, bad, bad, 0.1, current_ned_ms=np.array([bad, 0.1]), rate_disturbance_rads=bad)
        assert np.all(np.isfinite(s.pos_ned_m)) and np.all(np.isfinite(s.R))
        assert math.isfinite(s.speed_ms) and np.all(np.isfinite(s.rates_rads))
    assert s.speed_ms < 1e-3  # treated as a zero-speed command: it stopped
    s = step(s, cfg, 1.0, np.array([bad]), 0.1)
    assert s.rates_rads[0] == 0.0
    s3 = VehicleState.start(3, [0, 0, 0], 0.0)
    for _ in range(20):
        s3 = step(s3, VehicleConfig(dim=3), bad, [bad, 0.1, bad], 0.1, current_ned_ms=[0, bad, 0])
    assert np.all(np.isfinite(s3.pos_ned_m)) and np.all(np.isfinite(s3.R))


def test_bad_dt_returns_state_unchanged_and_large_dt_is_clamped():
    cfg = VehicleConfig()
    s = VehicleState.start(2, [1.0, 1.0], 0.3, speed_ms=1.0)
    for dt in (0.0, -1.0, float("nan")):
        assert step(s, cfg, 1.0, 0.1, dt) is s
    far = step(s, cfg, 1.0, 0.0, 1e6)
    near = step(s, cfg, 1.0, 0.0, DT_MAX_S)
    assert far.pos_ned_m == pytest.approx(near.pos_ned_m)


def test_split_dt_matches_the_finer_integration():
    cfg = VehicleConfig()
    s = VehicleState.start(2, [0, 0], 0.2, speed_ms=0.3)
    one = step(s, cfg, 1.5, 0.6, 1.0, current_ned_ms=np.array([0.1, 0.0]))
    ten = run(s, cfg, 1.5, 0.6, 0.1, 10, current_ned_ms=np.array([0.1, 0.0]))
    assert np.array_equal(one.pos_ned_m, ten.pos_ned_m) and np.array_equal(one.R, ten.R)
    assert one.speed_ms == ten.speed_ms
    odd = step(s, cfg, 1.5, 0.6, 0.35)  # split into 4 x 0.0875
    assert odd.pos_ned_m == pytest.approx(run(s, cfg, 1.5, 0.6, 0.0875, 4).pos_ned_m, abs=1e-15)
    # and it converges to a 1 ms integration at second order (the kinematics
    # hold the mean of the inner loop's end values over each sub-step)
    c = np.array([0.1, 0.0])
    fine = run(s, cfg, 1.5, 0.6, 0.001, 1000, current_ned_ms=c)
    err_1 = np.linalg.norm(one.pos_ned_m - fine.pos_ned_m)
    err_2 = np.linalg.norm(run(s, cfg, 1.5, 0.6, 0.05, 20, current_ned_ms=c).pos_ned_m - fine.pos_ned_m)
    assert err_1 < 1e-3 and err_2 < err_1 / 3.0
    assert one.speed_ms == pytest.approx(fine.speed_ms, abs=1e-12)


def test_wrong_shapes_raise():
    with pytest.raises(ValueError):
        step(VehicleState.start(2, [0, 0], 0.0), VehicleConfig(), 1.0, [0.1, 0.2], 0.1)
    with pytest.raises(ValueError):
        step(VehicleState.start(2, [0, 0], 0.0), VehicleConfig(dim=3), 1.0, [0, 0, 0.1], 0.1)
    with pytest.raises(ValueError):
        step(VehicleState.start(3, [0, 0, 0], 0.0), VehicleConfig(dim=3), 1.0, 0.1, 0.1)


# --------------------------------------------------------------------------- 3D


def test_pure_pitch_rate_rotates_the_body_in_the_x_z_plane():
    cfg = VehicleConfig(dim=3, **INSTANT)
    q = 0.2
    s = VehicleState.start(3, [0, 0, 10.0], 0.0, speed_ms=1.0)
    s = step(s, cfg, 1.0, [0.0, q, 0.0], 1e-12)
    T = 5.0
    s = run(s, cfg, 1.0, [0.0, q, 0.0], 0.05, 100)
    assert s.pitch_rad == pytest.approx(q * T, abs=1e-9)  # nose up
    assert s.roll_rad == pytest.approx(0.0, abs=1e-12) and s.yaw_rad == pytest.approx(0.0, abs=1e-12)
    assert s.R[:, 1] == pytest.approx([0, 1, 0], abs=1e-12)  # the pitch axis stays east
    assert s.pos_ned_m[1] == pytest.approx(0.0, abs=1e-12)
    # an arc in the north-down plane: n = sin(qT)/q, climbing d = -(1 - cos qT)/q
    assert s.pos_ned_m[0] == pytest.approx(math.sin(q * T) / q, abs=1e-4)
    assert s.pos_ned_m[2] == pytest.approx(10.0 - (1 - math.cos(q * T)) / q, abs=1e-4)


def test_R_stays_orthonormal_over_many_steps():
    cfg = VehicleConfig(dim=3)
    rng = np.random.default_rng(7)
    s = VehicleState.start(3, [0, 0, 0], 0.3, pitch_rad=0.1, roll_rad=0.2)
    for k in range(5000):
        if k % 50 == 0:
            w = rng.uniform(-1, 1, 3)
        s = step(s, cfg, 1.0, w, 0.1)
    assert np.abs(s.R.T @ s.R - np.eye(3)).max() < 1e-13
    assert np.linalg.det(s.R) == pytest.approx(1.0, abs=1e-13)


def test_yaw_rate_only_with_zero_pitch_stays_planar():
    cfg = VehicleConfig(dim=3)
    s = VehicleState.start(3, [0, 0, 5.0], 0.4)
    s2 = VehicleState.start(2, [0, 0], 0.4)
    for _ in range(2000):
        s = step(s, cfg, 1.0, [0.0, 0.0, 0.3], 0.1)
        s2 = step(s2, VehicleConfig(), 1.0, 0.3, 0.1)
    assert s.pos_ned_m[2] == pytest.approx(5.0, abs=1e-12)
    assert s.R[2] == pytest.approx([0, 0, 1], abs=1e-12)
    # and it is the planar model's trajectory (midpoint rule vs exact arc)
    assert s.pos_ned_m[:2] == pytest.approx(s2.pos_ned_m, abs=0.02)
    assert s.yaw_rad == pytest.approx(s2.yaw_rad, abs=1e-9)


def test_3d_split_dt_matches_and_current_drifts():
    cfg = VehicleConfig(dim=3)
    s = VehicleState.start(3, [0, 0, 0], 0.0, speed_ms=0.5)
    w = [0.1, -0.2, 0.3]
    c = [0.1, 0.0, -0.05]
    one = step(s, cfg, 1.0, w, 1.0, current_ned_ms=c)
    ten = run(s, cfg, 1.0, w, 0.1, 10, current_ned_ms=c)
    assert np.allclose(one.pos_ned_m, ten.pos_ned_m, atol=1e-15) and np.allclose(one.R, ten.R, atol=1e-15)
    fine = run(s, cfg, 1.0, w, 0.001, 1000, current_ned_ms=c)
    err_1 = np.linalg.norm(one.pos_ned_m - fine.pos_ned_m)
    err_2 = np.linalg.norm(run(s, cfg, 1.0, w, 0.05, 20, current_ned_ms=c).pos_ned_m - fine.pos_ned_m)
    assert err_1 < 1e-3 and err_2 < err_1 / 3.0
    still = run(VehicleState.start(3, [0, 0, 0], 1.0), cfg, 0.0, [0, 0, 0], 0.1, 100, current_ned_ms=c)
    assert still.pos_ned_m == pytest.approx(np.array(c) * 10.0, abs=1e-12)


# --------------------------------------------------------------------------- navigation


def test_measure_pose_noise_free_and_seeded_noise():
    s = VehicleState.start(2, [1.0, 2.0], 0.5, speed_ms=1.0)
    m = measure_pose(s, current_ned_ms=np.array([0.1, 0.0]))
    assert isinstance(m, MeasuredPose)
    assert m.pos_ned_m == pytest.approx([1.0, 2.0]) and m.yaw_rad == pytest.approx(0.5)
    assert m.vel_ned_ms == pytest.approx([math.cos(0.5) + 0.1, math.sin(0.5)])
    noise = NavNoise(pos_sigma_m=0.5, yaw_sigma_rad=0.05)
    with pytest.raises(ValueError, match="rng"):
        measure_pose(s, noise=noise)
    rng = np.random.default_rng(42)
    ms = [measure_pose(s, noise=noise, rng=rng) for _ in range(4000)]
    pos = np.array([x.pos_ned_m for x in ms])
    yaw = np.array([x.yaw_rad for x in ms])
    assert pos.mean(axis=0) == pytest.approx([1.0, 2.0], abs=0.05)
    assert pos.std(axis=0) == pytest.approx([0.5, 0.5], rel=0.05)
    assert yaw.std() == pytest.approx(0.05, rel=0.05)
    again = measure_pose(s, noise=noise, rng=np.random.default_rng(42))
    assert np.array_equal(again.pos_ned_m, ms[0].pos_ned_m)
    with pytest.raises(ConfigError, match="nav_noise.pos_sigma_m"):
        NavNoise(pos_sigma_m=-1.0)


def test_measure_pose_3d_yaw_noise_is_exact_for_a_level_body():
    s = VehicleState.start(3, [0, 0, 0], 0.3)
    m = measure_pose(s, noise=NavNoise(yaw_sigma_rad=0.1), rng=np.random.default_rng(3))
    assert m.roll_rad == pytest.approx(0.0, abs=1e-12) and m.pitch_rad == pytest.approx(0.0, abs=1e-12)
    assert np.abs(m.R.T @ m.R - np.eye(3)).max() < 1e-12
    assert m.yaw_rad != 0.3


# --------------------------------------------------------------------------- environment


P2 = np.array([30.0, -40.0])
P3 = np.array([30.0, -40.0, 7.0])


def test_constant_and_no_current():
    c = ConstantCurrent((0.1, 0.2))
    assert c.velocity_ned(5.0, P2) == pytest.approx([0.1, 0.2])
    assert c.velocity_ned(5.0, P3) == pytest.approx([0.1, 0.2, 0.0])
    assert ConstantCurrent([0.1, 0.2, 0.03]).velocity_ned(0.0, P3)[2] == pytest.approx(0.03)
    assert NoCurrent().velocity_ned(1.0, P3) == pytest.approx([0, 0, 0])
    with pytest.raises(ConfigError, match="ConstantCurrent.vel_ned_ms"):
        ConstantCurrent((0.1, float("nan")))


def test_slowly_varying_current_formula_bounds_and_mean():
    T, a = 600.0, 0.05
    c = SlowlyVaryingCurrent((0.2, 0.1), a, T, phase_rad=0.3)
    g = (1 + math.sqrt(5)) / 2
    for t in (0.0, 123.0, 450.0, 5000.0):
        m = 0.5 * (1 + math.sin(2 * math.pi * t / (g * T) + 0.3))
        psi = 0.3 + 2 * math.pi * t / T
        assert c.velocity_ned(t, P2) == pytest.approx([0.2 + a * m * math.cos(psi), 0.1 + a * m * math.sin(psi)])
    ts = np.arange(0.0, 200 * T, 7.0)
    vs = np.array([c.velocity_ned(t, P2) for t in ts])
    assert np.linalg.norm(vs - [0.2, 0.1], axis=1).max() <= a + 1e-15
    assert vs.mean(axis=0) == pytest.approx([0.2, 0.1], abs=2e-3)
    # deterministic (a pure function of t, not of call history)
    assert np.array_equal(c.velocity_ned(77.0, P2), c.velocity_ned(77.0, P3 * 0 + 1)[:2])
    # slow: the change over one second is tiny
    assert np.abs(np.diff(vs[:100], axis=0)).max() < a * 2 * math.pi * 7.0 / T * 2


def test_shear_current():
    c = ShearCurrent((0.1, 0.0), ((0.0, 0.0), (0.001, 0.0)), origin_ned_m=(10.0, 0.0))
    assert isinstance(c, SpatialCurrent)
    assert c.velocity_ned(0.0, P2) == pytest.approx([0.1, 0.001 * 20.0])
    # config form: flow east, speed grows 0.002 /s per metre north of the origin
    f = current_from_config({"type": "shear", "speed_ms": 0.2, "direction_deg": 90, "shear_per_s": 0.002,
                             "axis_deg": 0, "origin_m": [0, 0]})
    assert f.velocity_ned(0.0, np.array([50.0, 123.0])) == pytest.approx([0.0, 0.2 + 0.1], abs=1e-12)
    assert f.velocity_ned(0.0, np.array([-50.0, 0.0])) == pytest.approx([0.0, 0.1], abs=1e-12)
    # default axis is cross-stream: flow north, speed grows to the east
    g = current_from_config({"type": "shear", "speed_ms": 0.0, "direction_deg": 0, "shear_per_s": 0.01})
    assert g.velocity_ned(0.0, np.array([0.0, 10.0])) == pytest.approx([0.1, 0.0], abs=1e-12)
    h = current_from_config({"type": "shear", "vel_ned_ms": [0.1, 0.0], "gradient_per_s": [[0, 0.01], [0, 0]]})
    assert h.velocity_ned(0.0, P3) == pytest.approx([0.1 - 0.4, 0.0, 0.0])


def test_rankine_vortex():
    v = VortexCurrent((0.0, 0.0), core_radius_m=20.0, peak_speed_ms=0.4)
    assert v.velocity_ned(0.0, np.array([10.0, 0.0])) == pytest.approx([0.0, 0.2])  # inside: solid body, north->east
    assert v.velocity_ned(0.0, np.array([20.0, 0.0])) == pytest.approx([0.0, 0.4])  # peak at the core radius
    assert v.velocity_ned(0.0, np.array([0.0, 40.0])) == pytest.approx([-0.2, 0.0])  # outside: 1/r, east->south
    assert v.velocity_ned(0.0, np.array([0.0, 0.0])) == pytest.approx([0.0, 0.0])
    ccw = VortexCurrent((5.0, 5.0), 20.0, 0.4, clockwise=False)
    assert ccw.velocity_ned(0.0, np.array([45.0, 5.0, 3.0])) == pytest.approx([0.0, -0.2, 0.0])


def test_current_from_config_builds_each_type():
    c = current_from_config({"type": "constant", "speed_ms": 0.25, "direction_deg": 45})
    assert c.velocity_ned(0.0, P2) == pytest.approx([0.25 / math.sqrt(2)] * 2)
    c = current_from_config({"type": "constant", "direction_deg": 90, "speed_ms": 0.3})
    assert c.velocity_ned(0.0, P2) == pytest.approx([0.0, 0.3], abs=1e-15)  # flows TO the east
    assert isinstance(current_from_config({"type": "constant", "vel_ned_ms": [0.1, 0.2]}), ConstantCurrent)
    s = current_from_config({"type": "slowly_varying", "speed_ms": 0.25, "direction_deg": 45,
                             "amplitude_ms": 0.05, "period_s": 600})
    assert isinstance(s, SlowlyVaryingCurrent) and s.mean_ned_ms == pytest.approx((0.25 / math.sqrt(2),) * 2)
    s1 = current_from_config({"type": "slowly_varying", "vel_ned_ms": [0.1, 0], "amplitude_ms": 0.05,
                              "period_s": 600, "seed": 3})
    s2 = current_from_config({"type": "slowly_varying", "vel_ned_ms": [0.1, 0], "amplitude_ms": 0.05,
                              "period_s": 600, "seed": 3})
    assert s1 == s2 and 0.0 <= s1.phase_rad < 2 * math.pi
    assert isinstance(current_from_config({"type": "vortex", "core_radius_m": 30, "peak_speed_ms": 0.3}),
                      VortexCurrent)
    assert isinstance(current_from_config({"type": "none"}), NoCurrent)
    total = current_from_config({"type": "sum", "fields": [{"type": "constant", "vel_ned_ms": [0.1, 0]},
                                                           {"type": "constant", "vel_ned_ms": [0, 0.2]}]})
    assert isinstance(total, SumCurrent) and total.velocity_ned(0.0, P2) == pytest.approx([0.1, 0.2])


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"type": "tidal"}, r"environment\.current\.type: unknown type 'tidal'"),
        ({}, r"environment\.current\.type: required"),
        ({"type": "constant", "speed_ms": 0.2, "direction_deg": 0, "gust": 1},
         r"environment\.current: unknown key\(s\) 'gust'"),
        ({"type": "constant", "speed_ms": 0.2}, r"environment\.current\.direction_deg: required"),
        ({"type": "constant", "speed_ms": -0.2, "direction_deg": 0}, r"environment\.current\.speed_ms: must be >= 0"),
        ({"type": "constant", "speed_ms": "fast", "direction_deg": 0}, r"environment\.current\.speed_ms: must be a finite"),
        ({"type": "constant", "vel_ned_ms": [0.1], "speed_ms": 0.1}, r"either vel_ned_ms or speed_ms"),
        ({"type": "constant", "vel_ned_ms": [0.1]}, r"environment\.current\.vel_ned_ms: must be 2 or 3"),
        ({"type": "slowly_varying", "speed_ms": 0.2, "direction_deg": 0, "amplitude_ms": 0.1, "period_s": 0},
         r"environment\.current\.period_s: must be > 0"),
        ({"type": "slowly_varying", "speed_ms": 0.2, "direction_deg": 0, "amplitude_ms": 0.1, "period_s": 60,
          "seed": 1, "phase_deg": 3}, r"either phase_deg or seed"),
        ({"type": "vortex", "core_radius_m": 0, "peak_speed_ms": 0.3}, r"environment\.current\.core_radius_m: must be > 0"),
        ({"type": "vortex", "core_radius_m": 10, "peak_speed_ms": 0.3, "clockwise": 1},
         r"environment\.current\.clockwise: must be true or false"),
        ({"type": "shear", "vel_ned_ms": [0, 0], "gradient_per_s": [[0, 1]]}, r"gradient_per_s: must be a finite 2x2"),
        ({"type": "sum", "fields": [{"type": "bogus"}]}, r"environment\.current\.fields\[0\]\.type: unknown type"),
        ("constant", r"environment\.current: expected a table"),
    ],
)
def test_current_from_config_rejects_naming_the_field(spec, message):
    with pytest.raises(ConfigError, match=message):
        current_from_config(spec)


def test_rate_disturbance_and_environment_config():
    assert RateDisturbance(0.02).value(0.0, 2) == pytest.approx([0.02])
    assert RateDisturbance(0.02).value(0.0, 3) == pytest.approx([0, 0, 0.02])
    assert RateDisturbance((0.01, 0.02, 0.03)).value(0.0, 3) == pytest.approx([0.01, 0.02, 0.03])
    with pytest.raises(ValueError):
        RateDisturbance((0.01, 0.02, 0.03)).value(0.0, 2)
    assert rate_disturbance_from_config([0, 0, 0.1]).rate_disturbance_rads == (0.0, 0.0, 0.1)
    with pytest.raises(ConfigError, match=r"environment\.rate_disturbance_rads"):
        rate_disturbance_from_config("0.1")
    env = environment_from_config({"current": {"type": "constant", "vel_ned_ms": [0.1, 0]},
                                   "rate_disturbance_rads": 0.01})
    assert isinstance(env, Environment) and env.rate_disturbance.value(0.0, 2) == pytest.approx([0.01])
    assert isinstance(environment_from_config({}).current, NoCurrent)
    with pytest.raises(ConfigError, match=r"environment: unknown key\(s\) 'wind'"):
        environment_from_config({"wind": 3})


def test_vehicle_in_a_vortex_is_carried_around():
    """The field feeds the model: a stopped vehicle in a vortex drifts along a circle."""
    cfg = VehicleConfig()
    field = VortexCurrent((0.0, 0.0), 100.0, 0.5)  # solid-body inside: omega = 0.005 rad/s
    s = VehicleState.start(2, [50.0, 0.0], 0.0)
    t = 0.0
    for _ in range(1000):
        s = step(s, cfg, 0.0, 0.0, 0.1, current_ned_ms=field.velocity_ned(t, s.pos_ned_m))
        t += 0.1
    assert np.linalg.norm(s.pos_ned_m) == pytest.approx(50.0, abs=0.01)
    assert math.atan2(s.pos_ned_m[1], s.pos_ned_m[0]) == pytest.approx(0.005 * t, abs=1e-3)
