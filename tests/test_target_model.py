"""The simulated target of section 4.1 (a vector-field orbit, Nelson et al. 2007) and simpler targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from sitl.target import (
    CircleTarget,
    StationaryTarget,
    StraightTarget,
    TargetTruth,
    target_from_config,
)


def simulate(target, truth, dt, steps, current=None):
    out = [truth]
    for _ in range(steps):
        truth = target.step(truth, dt, current)
        out.append(truth)
    return out


def radius_error(target, truths):
    c = np.array(target.center_ned_m)
    return np.array([abs(np.linalg.norm(s.pos_ned_m - c) - target.radius_m) for s in truths])


# --------------------------------------------------------------------------- circle


def test_defaults_are_the_papers_target():
    t = CircleTarget()
    assert (t.radius_m, t.speed_ms, t.clockwise) == (60.0, 0.5, True)


def test_orbit_field_directions_in_ned():
    t = CircleTarget()  # clockwise, centre (0, 0), r = 60
    # on the circle the field is the clockwise tangent: north of the centre -> east, east -> south
    assert t.desired_course_rad((60.0, 0.0)) == pytest.approx(math.pi / 2)
    assert abs(t.desired_course_rad((0.0, 60.0))) == pytest.approx(math.pi)
    assert t.desired_course_rad((-60.0, 0.0)) == pytest.approx(-math.pi / 2)
    assert t.desired_course_rad((0.0, -60.0)) == pytest.approx(0.0, abs=1e-12)
    # far outside it points (almost) at the centre, near the centre (almost) away from it
    assert t.desired_course_rad((6000.0, 0.0)) == pytest.approx(math.pi, abs=0.01) or \
        t.desired_course_rad((6000.0, 0.0)) == pytest.approx(-math.pi, abs=0.01)
    assert t.desired_course_rad((1e-6, 0.0)) == pytest.approx(math.pi / 2 - math.atan(4.0))
    ccw = CircleTarget(clockwise=False)
    assert ccw.desired_course_rad((60.0, 0.0)) == pytest.approx(-math.pi / 2)


def test_initial_state_is_on_the_circle_with_the_tangent_heading():
    t = CircleTarget(center_ned_m=(10.0, -20.0), start_angle_rad=math.pi / 2)
    s = t.initial()
    assert s.t == 0.0
    assert s.pos_ned_m == pytest.approx([10.0, 40.0])  # east of the centre
    assert abs(s.yaw_rad) == pytest.approx(math.pi)  # heading south = clockwise
    assert s.vel_ned_ms == pytest.approx([-0.5, 0.0], abs=1e-12)
    assert s.yaw_rate_rads == pytest.approx(0.5 / 60.0, rel=1e-12)


def test_circle_target_stays_on_the_circle_clockwise_for_2000_s():
    t = CircleTarget()
    truths = simulate(t, t.initial(), 0.1, 20000)
    assert truths[-1].t == pytest.approx(2000.0)
    assert radius_error(t, truths).max() < 0.5
    assert radius_error(t, truths).max() < 1e-6  # in fact exact: the circle is an equilibrium
    pos = np.array([s.pos_ned_m for s in truths])
    angle = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    yaw = np.unwrap([s.yaw_rad for s in truths])
    assert np.all(np.diff(angle) > 0) and np.all(np.diff(yaw) > 0)  # clockwise seen from above
    assert angle[-1] - angle[0] == pytest.approx(2000.0 * 0.5 / 60.0, rel=1e-6)
    chord_speeds = np.linalg.norm(np.diff(pos, axis=0), axis=1) / 0.1
    assert np.abs(chord_speeds - 0.5).max() < 1e-6  # chord of a 0.05 m arc on r = 60 m
    assert np.abs(np.linalg.norm([s.vel_ned_ms for s in truths], axis=1) - 0.5).max() < 1e-12
    rates = np.array([s.yaw_rate_rads for s in truths])
    assert np.abs(rates - 0.5 / 60.0).max() < 1e-9  # no transient at all
    # no current: heading = course
    for s in truths[::500]:
        assert s.course_rad == pytest.approx(s.yaw_rad, abs=1e-12)


def test_counter_clockwise_target_turns_the_other_way():
    t = CircleTarget(clockwise=False, radius_m=30.0, speed_ms=1.0)
    truths = simulate(t, t.initial(), 0.2, 2000)
    pos = np.array([s.pos_ned_m for s in truths])
    angle = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    assert np.all(np.diff(angle) < 0)
    assert radius_error(t, truths).max() < 1e-6
    assert truths[-1].yaw_rate_rads == pytest.approx(-1.0 / 30.0)


@pytest.mark.parametrize(
    "start, yaw",
    [((0.0, 0.0), 0.0), ((0.0, 10.0), 2.0), ((150.0, -40.0), -1.0), ((-200.0, 300.0), 1.0),
     ((60.0, 0.0), -math.pi / 2)],  # the last: on the circle facing the wrong way
)
def test_target_started_off_the_circle_converges(start, yaw):
    t = CircleTarget()
    s0 = TargetTruth(0.0, np.array(start), yaw, np.zeros(2), 0.0)
    truths = simulate(t, s0, 0.5, 3000)  # 1500 s
    assert radius_error(t, truths[-400:]).max() < 0.5
    assert radius_error(t, truths[-1:])[0] < 1e-3
    assert truths[-1].yaw_rate_rads == pytest.approx(0.5 / 60.0, rel=1e-3)
    # the yaw rate is saturated at yaw_rate_max_rads throughout
    assert max(abs(s.yaw_rate_rads) for s in truths) <= t.yaw_rate_max_rads


def test_large_dt_is_sub_stepped():
    t = CircleTarget()
    s0 = TargetTruth(0.0, np.array([100.0, 0.0]), 0.0, np.zeros(2), 0.0)
    coarse = simulate(t, s0, 1.0, 100)[-1]
    fine = simulate(t, s0, 0.1, 1000)[-1]
    assert coarse.pos_ned_m == pytest.approx(fine.pos_ned_m, abs=1e-9)
    assert coarse.t == pytest.approx(100.0)
    assert t.step(s0, 0.0) is s0 and t.step(s0, -1.0) is s0 and t.step(s0, float("nan")) is s0


def test_current_moves_the_target_only_when_passed():
    t = CircleTarget()
    cur = np.array([0.1, 0.0])
    truths = simulate(t, t.initial(), 0.1, 20000, current=cur)
    # the course-hold law rejects the current: the track stays near the circle
    assert radius_error(t, truths[5000:]).max() < 0.2
    s = truths[-1]
    assert s.vel_ned_ms == pytest.approx(0.5 * np.array([math.cos(s.yaw_rad), math.sin(s.yaw_rad)]) + cur)
    assert s.course_rad != pytest.approx(s.yaw_rad)  # crabbing


def test_circle_target_validation():
    with pytest.raises(ConfigError, match="CircleTarget.radius_m"):
        CircleTarget(radius_m=0.0)
    with pytest.raises(ConfigError, match="CircleTarget.clockwise"):
        CircleTarget(clockwise="yes")
    with pytest.raises(ConfigError, match="CircleTarget.center_ned_m"):
        CircleTarget(center_ned_m=(0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- straight / stationary


def test_straight_target_moves_at_constant_velocity():
    t = StraightTarget(start_ned_m=(5.0, 5.0), heading_rad=math.radians(45.0), speed_ms=0.5)
    s = simulate(t, t.initial(), 0.1, 1000)[-1]
    assert s.pos_ned_m == pytest.approx([5.0 + 50.0 / math.sqrt(2), 5.0 + 50.0 / math.sqrt(2)], abs=1e-9)
    assert s.yaw_rate_rads == 0.0 and s.vel_ned_ms == pytest.approx([0.5 / math.sqrt(2)] * 2)


def test_straight_target_scripted_turn_is_exact_at_any_dt():
    V, t0, D = 1.0, 10.0, 30.0
    t = StraightTarget(heading_rad=0.0, speed_ms=V, turns=((t0, D, math.pi / 2),))
    w = (math.pi / 2) / D
    r = V / w
    expect = np.array([V * t0 + r, r + V * 20.0])  # north 10 m, quarter circle right, then 20 m east
    for dt in (0.1, 0.75, 4.0):  # 0.75 and 4 s steps straddle the turn boundaries
        n = round(60.0 / dt)
        s = simulate(t, t.initial(), dt, n)[-1]
        assert s.t == pytest.approx(60.0)
        assert s.pos_ned_m == pytest.approx(expect, abs=1e-9)
        assert s.yaw_rad == pytest.approx(math.pi / 2, abs=1e-12)
    mid = simulate(t, t.initial(), 0.5, 40)[-1]  # t = 20 s: inside the turn
    assert mid.yaw_rate_rads == pytest.approx(w)
    with pytest.raises(ConfigError, match="overlaps"):
        StraightTarget(turns=((0.0, 10.0, 1.0), (5.0, 10.0, 1.0)))


def test_stationary_target_only_drifts_with_a_passed_current():
    t = StationaryTarget(position_ned_m=(3.0, 4.0), yaw_rad=1.0)
    s = simulate(t, t.initial(), 0.5, 100)[-1]
    assert s.pos_ned_m == pytest.approx([3.0, 4.0]) and s.t == pytest.approx(50.0) and s.yaw_rad == 1.0
    d = simulate(t, t.initial(), 0.5, 100, current=np.array([0.1, -0.1]))[-1]
    assert d.pos_ned_m == pytest.approx([8.0, -1.0]) and d.vel_ned_ms == pytest.approx([0.1, -0.1])


# --------------------------------------------------------------------------- config


def test_target_from_config():
    c = target_from_config({"type": "circle", "radius_m": 60, "speed_ms": 0.5, "clockwise": True,
                            "center_m": [10, 20]})
    assert isinstance(c, CircleTarget) and c.center_ned_m == (10.0, 20.0) and c.radius_m == 60.0
    assert target_from_config({"type": "circle"}) == CircleTarget()
    c = target_from_config({"type": "circle", "start_angle_deg": 90, "start_m": [1, 2]})
    assert c.start_angle_rad == pytest.approx(math.pi / 2) and c.start_ned_m == (1.0, 2.0)
    s = target_from_config({"type": "straight", "speed_ms": 0.5, "heading_deg": 45,
                            "turns": [{"start_s": 100, "duration_s": 60, "turn_deg": 90}]})
    assert isinstance(s, StraightTarget) and s.heading_rad == pytest.approx(math.pi / 4)
    assert s.turns == ((100.0, 60.0, pytest.approx(math.pi / 2)),)
    z = target_from_config({"type": "stationary", "position_m": [1, 2], "heading_deg": 180})
    assert isinstance(z, StationaryTarget) and z.initial().pos_ned_m == pytest.approx([1, 2])


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"type": "boat"}, r"target\.type: unknown type 'boat'"),
        ({"radius_m": 60}, r"target\.type: required"),
        ({"type": "circle", "radius": 60}, r"target: unknown key\(s\) 'radius'"),
        ({"type": "circle", "radius_m": -1}, r"target\.radius_m: must be > 0"),
        ({"type": "circle", "clockwise": "true"}, r"target\.clockwise: must be true or false"),
        ({"type": "circle", "center_m": [0, 0, 0]}, r"target\.center_m: must be 2 finite"),
        ({"type": "circle", "speed_ms": True}, r"target\.speed_ms: must be a finite number"),
        ({"type": "straight", "heading": 45}, r"target: unknown key\(s\) 'heading'"),
        ({"type": "straight", "turns": [{"start_s": 0, "duration_s": 0, "turn_deg": 9}]},
         r"target\.turns\[0\]\.duration_s: must be > 0"),
        ({"type": "straight", "turns": [{"start_s": 0, "duration_s": 10, "turn_deg": 9, "rate": 1}]},
         r"target\.turns\[0\]: unknown key\(s\) 'rate'"),
        ({"type": "straight", "turns": [{"start_s": 0, "duration_s": 10, "turn_deg": 9},
                                        {"start_s": 5, "duration_s": 10, "turn_deg": 9}]},
         r"target\.turns: turn starting at 5.0 s overlaps"),
        ({"type": "stationary", "position_m": "here"}, r"target\.position_m: must be a list"),
        ([1, 2], r"target: expected a table"),
    ],
)
def test_target_from_config_rejects_naming_the_field(spec, message):
    with pytest.raises(ConfigError, match=message):
        target_from_config(spec)
