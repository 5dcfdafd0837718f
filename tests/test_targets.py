"""Targets that manoeuvre as real ones do (issue 10): a straight target's speed schedule with a finite
acceleration and its turns with a finite yaw acceleration, exact under any step; recorded tracks
(CSV, GPX, MAVLink tlog) replayed as the target; and the built-in target scenarios."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from sitl.target import StraightTarget, target_from_config, turn_duration_s, turn_peak_rate


def run(target, dt: float, until_s: float, truth=None):
    """Truths every ``dt`` from ``target.initial()`` (or ``truth``) up to ``until_s``."""
    s = target.initial() if truth is None else truth
    out = [s]
    for _ in range(round((until_s - s.t) / dt)):
        s = target.step(s, dt)
        out.append(s)
    return out


# --------------------------------------------------------------------------- straight: speeds


def test_speed_schedule_ramps_at_the_acceleration_and_holds():
    """1 m/s, stop at 100 s, go again at 200 s to 1.5 m/s, at 0.1 m/s^2: 10 s down, 15 s up."""
    t = StraightTarget(speed_ms=1.0, speeds=((100.0, 0.0), (200.0, 1.5)), accel_ms2=0.1)
    assert [t.speed_at(x) for x in (99.9, 100.0, 105.0, 110.0, 150.0, 200.0, 207.5, 215.0, 900.0)] == \
        pytest.approx([1.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.75, 1.5, 1.5], abs=1e-12)
    truths = run(t, 0.1, 300.0)
    speed = np.array([np.linalg.norm(s.vel_ned_ms) for s in truths])
    assert np.abs(np.diff(speed)).max() <= 0.1 * 0.1 + 1e-12        # never faster than accel_ms2
    # distance: 100 m, the 5 m of the stop ramp, nothing while stopped, 11.25 m of the start ramp, 85 s at 1.5
    end = truths[-1]
    assert end.pos_ned_m == pytest.approx([100.0 + 5.0 + 11.25 + 85.0 * 1.5, 0.0], abs=1e-9)
    stopped = [s for s in truths if 110.0 <= s.t <= 200.0]
    assert all(np.all(s.vel_ned_ms == 0.0) for s in stopped)
    assert stopped[0].pos_ned_m == pytest.approx(stopped[-1].pos_ned_m, abs=1e-12)


def test_a_speed_change_begun_before_the_last_one_ended_ramps_from_where_it_is():
    t = StraightTarget(speed_ms=0.0, speeds=((0.0, 2.0), (5.0, 0.0)), accel_ms2=0.2)
    assert t.speed_at(5.0) == pytest.approx(1.0)         # half-way up when the stop begins
    assert t.speed_at(7.5) == pytest.approx(0.5) and t.speed_at(10.0) == 0.0 and t.speed_at(50.0) == 0.0


# --------------------------------------------------------------------------- straight: turns


def test_trapezoidal_turn_reaches_its_angle_and_peak_rate():
    """90 deg at 3 deg/s peak with 1 deg/s^2: 3 s ramps, 27 s at the peak, 33 s in all."""
    a, w = math.radians(1.0), math.radians(3.0)
    D = turn_duration_s(math.pi / 2, w, a)
    assert D == pytest.approx(33.0)
    assert turn_peak_rate(math.pi / 2, D, a) == pytest.approx(w, rel=1e-12)
    t = StraightTarget(speed_ms=1.0, turns=((10.0, D, math.pi / 2),), yaw_accel_rads2=a)
    truths = run(t, 0.05, 60.0)
    rates = np.array([s.yaw_rate_rads for s in truths])
    assert rates.max() == pytest.approx(w, rel=1e-12) and rates.min() == 0.0
    assert np.abs(np.diff(rates)).max() <= a * 0.05 + 1e-12             # the rate ramps, never steps
    assert truths[-1].yaw_rad == pytest.approx(math.pi / 2, abs=1e-12)
    assert t.yaw_rate_at(11.5) == pytest.approx(math.radians(1.5))   # 1.5 s up the ramp
    yaw = np.unwrap([s.yaw_rad for s in truths])
    assert np.gradient(yaw, 0.05)[200:400] == pytest.approx(rates[200:400], abs=1e-3)  # yaw rate = d yaw / dt


def test_a_short_turn_is_a_triangle_and_a_too_short_one_is_refused():
    a = math.radians(2.0)
    # 10 deg at up to 5 deg/s with 2 deg/s^2: never reaches 5 deg/s; 2 sqrt(10 / 2) s
    D = turn_duration_s(math.radians(10.0), math.radians(5.0), a)
    assert D == pytest.approx(2.0 * math.sqrt(5.0))
    assert turn_peak_rate(math.radians(-10.0), D, a) == pytest.approx(-math.radians(2.0 * math.sqrt(5.0)))
    with pytest.raises(ConfigError, match=r"turns\[0\]: a turn of 90 deg in 10 s needs a yaw acceleration >= 3\.6"):
        StraightTarget(turns=((0.0, 10.0, math.pi / 2),), yaw_accel_rads2=a)


def test_a_turn_with_finite_yaw_acceleration_ends_where_todays_does_in_heading_and_time():
    step = StraightTarget(speed_ms=1.0, turns=((10.0, 40.0, -math.pi / 2),))
    ramp = StraightTarget(speed_ms=1.0, turns=((10.0, 40.0, -math.pi / 2),), yaw_accel_rads2=math.radians(1.0))
    a, b = run(step, 1.0, 60.0)[-1], run(ramp, 1.0, 60.0)[-1]
    assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=1e-12) == pytest.approx(-math.pi / 2)
    assert np.linalg.norm(a.pos_ned_m - b.pos_ned_m) < 1.0   # the same turn, the corners eased


@pytest.mark.parametrize("yaw_accel_dps2", [None, 0.5])
def test_step_composition_is_exact(yaw_accel_dps2):
    """One step of 10 s lands where ten of 1 s and a hundred of 0.1 s do, through ramps and turns."""
    spec = {"type": "straight", "speed_ms": 1.2, "heading_deg": 30.0, "turn_rate_dps": 3.0, "accel_ms2": 0.15,
            "turns": [{"start_s": 13.3, "turn_deg": 90.0}, {"start_s": 71.0, "turn_deg": -135.0}],
            "speeds": [{"start_s": 41.7, "speed_ms": 0.0}, {"start_s": 55.0, "speed_ms": 1.6}]}
    if yaw_accel_dps2 is not None:
        spec["yaw_accel_dps2"] = yaw_accel_dps2
    t = target_from_config(spec)
    ends = [run(t, dt, 150.0)[-1] for dt in (10.0, 1.0, 0.1, 0.7 * 150.0 / 105.0)]
    for e in ends[1:]:
        assert e.t == pytest.approx(150.0)
        assert e.pos_ned_m == pytest.approx(ends[0].pos_ned_m, abs=1e-9)
        assert e.yaw_rad == pytest.approx(ends[0].yaw_rad, abs=1e-12)
        assert e.vel_ned_ms == pytest.approx(ends[0].vel_ned_ms, abs=1e-12)
        assert e.yaw_rate_rads == ends[0].yaw_rate_rads


def test_truth_is_consistent_velocity_is_the_derivative_of_position():
    t = target_from_config({"type": "straight", "speed_ms": 1.0, "yaw_accel_dps2": 1.0, "turn_rate_dps": 4.0,
                            "turns": [{"start_s": 5.0, "turn_deg": 120.0}],
                            "speeds": [{"start_s": 20.0, "speed_ms": 0.3}]})
    truths = run(t, 0.01, 60.0)
    pos = np.array([s.pos_ned_m for s in truths])
    vel = np.array([s.vel_ned_ms for s in truths])
    yaw = np.array([s.yaw_rad for s in truths])
    assert np.gradient(pos, 0.01, axis=0)[1:-1] == pytest.approx(vel[1:-1], abs=1e-3)  # (at the corners of v(t))
    assert np.arctan2(vel[:, 1], vel[:, 0]) == pytest.approx(yaw, abs=1e-12)


def test_current_is_added_to_the_scripted_motion():
    t = StraightTarget(speed_ms=1.0, speeds=((0.0, 0.0),), accel_ms2=0.5)
    s = run(t, 1.0, 10.0)[-1]
    d = t.step(s, 10.0, np.array([0.1, 0.2]))
    assert d.pos_ned_m - s.pos_ned_m == pytest.approx([1.0, 2.0]) and d.vel_ned_ms == pytest.approx([0.1, 0.2])


def test_straight_config_keys():
    t = target_from_config({"type": "straight", "speed_ms": 1.0, "yaw_accel_dps2": 1.0, "turn_rate_dps": 3.0,
                            "accel_ms2": 0.05,
                            "turns": [{"start_s": 10, "turn_deg": 90}, {"start_s": 100, "rate_dps": 5, "turn_deg": -90},
                                      {"start_s": 200, "duration_s": 60, "turn_deg": 45}],
                            "speeds": [{"start_s": 300, "speed_ms": 0}]})
    assert np.array(t.turns) == pytest.approx(np.array([(10.0, 33.0, math.pi / 2), (100.0, 23.0, -math.pi / 2),
                                                        (200.0, 60.0, math.pi / 4)]))
    assert t.speeds == ((300.0, 0.0),) and t.accel_ms2 == 0.05 and t.yaw_accel_rads2 == pytest.approx(math.radians(1))
    old = target_from_config({"type": "straight", "turns": [{"start_s": 10, "duration_s": 30, "turn_deg": 90}]})
    assert old == StraightTarget(turns=((10.0, 30.0, math.radians(90.0)),)) and math.isinf(old.yaw_accel_rads2)


@pytest.mark.parametrize("spec, message", [
    ({"turns": [{"start_s": 0, "turn_deg": 90}]}, r"target\.turns\[0\]\.duration_s: required"),
    ({"turns": [{"start_s": 0, "turn_deg": 90, "duration_s": 9, "rate_dps": 3}]},
     r"target\.turns\[0\]: give duration_s or rate_dps, not both"),
    ({"turns": [{"start_s": 0, "turn_deg": 90, "rate_dps": 0}]}, r"target\.turns\[0\]\.rate_dps: must be > 0"),
    ({"yaw_accel_dps2": 0}, r"target\.yaw_accel_dps2: must be > 0"),
    ({"yaw_accel_dps2": 1, "turns": [{"start_s": 0, "turn_deg": 90, "duration_s": 10}]},
     r"target\.turns\[0\]: a turn of 90 deg in 10 s needs a yaw acceleration >= 3\.6 deg/s\^2, got 1"),
    ({"speeds": [{"start_s": 0, "speed_ms": -1}]}, r"target\.speeds\[0\]\.speed_ms: must be >= 0"),
    ({"speeds": [{"start_s": 0, "speed": 1}]}, r"target\.speeds\[0\]: unknown key\(s\) 'speed'"),
    ({"speeds": [[0, 1]]}, r"target\.speeds\[0\]: expected a table"),
    ({"speeds": [{"start_s": 5, "speed_ms": 1}, {"start_s": 5, "speed_ms": 0}]}, r"target\.speeds: two changes at 5\.0 s"),
    ({"accel_ms2": 0}, r"target\.accel_ms2: must be > 0"),
])
def test_straight_config_errors_name_the_field(spec, message):
    with pytest.raises(ConfigError, match=message):
        target_from_config({"type": "straight", **spec})
