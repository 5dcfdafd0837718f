"""The composed controller in closed loop with the ideal kinematics (1):
closed-form steady states, the turning manoeuvre of Remark 4.1, limits, bad
input, and the 3D law on a helix."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mpf_outer import coordination as coord
from mpf_outer.config import ControllerConfig, Limits
from mpf_outer.errors import ConfigError
from mpf_outer.controller import CmpfController, TargetInput
from mpf_outer.design import steady_state_error
from mpf_outer.geometry import rot2, rot3
from mpf_outer.paths import Circle, Ellipse, Helix, Line

from .kinematics import step2, step3

STILL = TargetInput(np.zeros(2), 0.0, np.zeros(2), 0.0)
WIDE = Limits(speed_max_ms=5.0, rate_max_rads=3.0, turn_speed_ms=1.0, turn_rate_rads=1.0)


def run_2d(cfg, path, pos, yaw, T, dt=0.1, d_v=(0.0, 0.0), d_w=0.0, target=STILL, target_motion=None):
    ctrl = CmpfController(cfg, path)
    out = []
    for k in range(int(T / dt)):
        t = k * dt
        tgt = target if target_motion is None else target_motion(t)
        sp = ctrl.step(t, pos, rot2(yaw), tgt)
        out.append((t, sp, pos.copy(), yaw))
        pos, yaw = step2(pos, yaw, sp.speed_ms, sp.yaw_rate_rads, dt, d_v, d_w)
    return ctrl, out


@pytest.mark.parametrize("rho, observer", [(0.0, False), (0.2, False), (0.05, False), (0.2, True)])
def test_steady_state_in_a_constant_current_matches_the_closed_form(rho, observer):
    """Straight path, still target, current across the path: ||e|| settles where -Kp e - w + D = 0.

    Nominal: ||d||/kp; sliding: ||d||/(kp + rho/eps_w) inside the ball; observer: 0.
    """
    d_v = np.array([0.0, 0.15])  # across a path that runs north
    cfg = ControllerConfig(rho_ms=rho, observer=observer, limits=WIDE)
    path = Line(start_m=(0.0, 0.0), heading_rad=0.0)
    _, out = run_2d(cfg, path, np.array([0.0, -3.0]), 0.0, T=150.0, d_v=d_v)
    e_final = np.array([np.linalg.norm(sp.e_body_m) for _, sp, _, _ in out[-100:]])
    expected = 0.0 if observer else steady_state_error(0.15, rho, 0.5, 0.2)
    assert e_final.mean() == pytest.approx(expected, abs=2e-3)
    assert e_final.std() < 1e-3


def test_observer_converges_to_the_constant_current():
    d_v, d_w = np.array([0.2, -0.1]), 0.03
    cfg = ControllerConfig(rho_ms=0.2, observer=True, limits=WIDE)
    ctrl, out = run_2d(cfg, Circle(radius_m=25.0), np.array([30.0, 0.0]), math.pi / 2, T=120.0, d_v=d_v, d_w=d_w)
    sp = out[-1][1]
    assert np.allclose(sp.d_v_hat_ned_ms, d_v, atol=5e-3)
    assert sp.d_w_hat_rads[0] == pytest.approx(d_w, abs=2e-3)


def test_circle_around_a_moving_rotating_target_converges():
    """Exact target velocities, no disturbance: the MPF error goes to zero (Theorem 1, D = 0)."""
    w_t, v = 0.5 / 60, 0.5

    def target(t):
        yaw = w_t * t
        # the paper's target: a 60 m circle at 0.5 m/s, clockwise (yaw increasing)
        pos = 60 * np.array([math.sin(yaw), 1 - math.cos(yaw)])
        return TargetInput(pos, yaw, v * np.array([math.cos(yaw), math.sin(yaw)]), w_t)

    _, out = run_2d(ControllerConfig(), Circle(radius_m=25.0), np.array([-20.0, -20.0]), 0.0, T=300.0,
                    target_motion=target)
    errs = [np.linalg.norm(sp.e_body_m) for _, sp, _, _ in out]
    assert errs[0] > 10 and max(errs[-500:]) < 0.02
    # gamma runs at v_d + g_w + g_e = 1 - w_t R + g_e (no neighbours), with g_e -> 0
    # (not exactly 0: the 10 Hz zero-order hold leaves millimetres of along-track lag)
    sp = out[-1][1]
    assert sp.gamma_dot == pytest.approx(1.0 - w_t * 25.0 + sp.g_e, abs=1e-12)
    assert abs(sp.g_e) < 0.01
    assert out[-1][1].g_w == pytest.approx(-w_t * 25.0)


NO_SLEW = dict(speed_slew_ms2=math.inf, rate_slew_rads2=math.inf)


def _point_case(point_body, **limits):
    """A controller whose virtual point sits at ``point_body`` (body frame) from the vehicle (the
    commands' slew limits off unless given: the first step then shows Remark 4.1's own setpoint)."""
    cfg = ControllerConfig(limits=Limits(**{**NO_SLEW, **limits}))
    path = Line(start_m=(0.0, 0.0), heading_rad=0.0)   # gamma=0 -> the origin
    pos = -np.asarray(point_body, dtype=float)          # heading north: body == NED
    return CmpfController(cfg, path), pos


@pytest.mark.parametrize("point, expected_sign", [((-10.0, 3.0), +1.0), ((-10.0, -3.0), -1.0), ((-10.0, 0.0), -1.0)])
def test_turning_manoeuvre_turns_towards_the_point(point, expected_sign):
    """Remark 4.1 in NED: a point behind and to starboard (+y) gives a clockwise (+) turn;
    sgn(0) = +1, so a point dead astern gives -w_C (it still turns)."""
    ctrl, pos = _point_case(point)
    sp = ctrl.step(0.0, pos, rot2(0.0), STILL)
    assert sp.law_speed_ms < 0.0
    assert sp.mode == "turning"
    assert sp.speed_ms == pytest.approx(1.7)
    assert sp.yaw_rate_rads == pytest.approx(expected_sign * 1.0)


def test_turning_manoeuvre_brings_the_point_ahead_and_has_hysteresis():
    ctrl, pos = _point_case((-15.0, 2.0))
    yaw, modes = 0.0, []
    for k in range(600):
        sp = ctrl.step(0.1 * k, pos, rot2(yaw), STILL)
        modes.append(sp.mode)
        pos, yaw = step2(pos, yaw, sp.speed_ms, sp.yaw_rate_rads, 0.1)
    switches = sum(a != b for a, b in zip(modes, modes[1:]))
    assert modes[0] == "turning" and modes[-1] == "law"
    assert switches == 1                     # one clean exit, no chattering


def test_hysteresis_holds_the_manoeuvre_until_the_exit_speed():
    cfg = ControllerConfig(limits=Limits(turn_exit_ms=0.5, **NO_SLEW))
    ctrl = CmpfController(cfg, Line(start_m=(0.0, 0.0), heading_rad=0.0))
    lim = lambda v: ctrl._limit(v, np.array([0.0]), 0.0, 0.1)      # noqa: E731
    assert lim(-0.05)[:3:2] == (0.0, "law")          # a little behind: wait at speed_min
    assert lim(-0.2)[2] == "turning"                 # below -turn_enter_ms (0.1): turn round
    assert lim(0.3)[2] == "turning"                  # 0 < v < exit: stay
    assert lim(0.6)[2] == "law"
    assert lim(0.3)[2] == "law"
    assert lim(-0.1)[2] == "law"                     # re-enter only below -0.1


def test_commands_move_at_most_their_slew_rates():
    """Into the manoeuvre at v_C = 1.7 m/s and w_C = 1 rad/s from rest: the speed takes
    1.7 / 0.5 = 3.4 s, the rate 1 / 2 = 0.5 s; back out, the same way down."""
    ctrl, pos = _point_case((-30.0, 3.0), speed_slew_ms2=0.5, rate_slew_rads2=2.0)
    speeds, rates, modes = [], [], []
    for k in range(100):
        sp = ctrl.step(0.1 * k, pos, rot2(0.0), STILL)       # held still
        speeds.append(sp.speed_ms)
        rates.append(sp.yaw_rate_rads)
        modes.append(sp.mode)
    assert modes[:10] == ["turning"] * 10
    assert np.max(np.abs(np.diff(speeds))) <= 0.05 + 1e-12
    assert np.max(np.abs(np.diff(rates))) <= 0.2 + 1e-12
    assert speeds[0] == rates[0] == 0.0                           # from rest (the first step, dt = 0)
    np.testing.assert_allclose(speeds[:10], 0.05 * np.arange(10), atol=1e-12)
    assert rates[4] == pytest.approx(0.8) and rates[5] == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="speed_slew_ms2"):
        Limits(speed_slew_ms2=0.0)
    with pytest.raises(ConfigError, match="rate_slew_rads2"):
        Limits(rate_slew_rads2=float("nan"))


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(px=finite, py=finite, yaw=st.floats(-10, 10), tx=finite, ty=finite, tyaw=st.floats(-10, 10),
       vn=st.floats(-20, 20), ve=st.floats(-20, 20), r=st.floats(-2, 2), gamma=finite,
       rho=st.sampled_from([0.0, 0.2, 5.0]), observer=st.booleans())
def test_setpoints_are_finite_and_within_limits(px, py, yaw, tx, ty, tyaw, vn, ve, r, gamma, rho, observer):
    cfg = ControllerConfig(rho_ms=rho, observer=observer)
    ctrl = CmpfController(cfg, Circle(radius_m=25.0), gamma0=gamma)
    lim = cfg.limits
    tgt = TargetInput(np.array([tx, ty]), tyaw, np.array([vn, ve]), r)
    for k in range(3):
        sp = ctrl.step(0.1 * k, np.array([px, py]), rot2(yaw), tgt)
        assert math.isfinite(sp.speed_ms) and all(math.isfinite(x) for x in sp.rates_rads)
        assert lim.speed_min_ms <= sp.speed_ms <= lim.speed_max_ms
        assert all(abs(x) <= lim.rate_max_rads for x in sp.rates_rads)


@pytest.mark.parametrize("bad", ["pos", "R", "target", "t"])
def test_non_finite_input_gives_a_stop_and_is_counted(bad):
    ctrl = CmpfController(ControllerConfig(observer=True), Circle(radius_m=25.0))
    pos, R, tgt, t = np.array([1.0, 2.0]), rot2(0.3), STILL, 0.0
    if bad == "pos":
        pos = np.array([np.nan, 0.0])
    elif bad == "R":
        R = np.full((2, 2), np.inf)
    elif bad == "target":
        tgt = TargetInput(np.zeros(2), float("nan"), np.zeros(2), 0.0)
    else:
        t = float("nan")
    sp = ctrl.step(t, pos, R, tgt)
    assert sp.mode == "invalid_input" and sp.speed_ms == 0.0 and sp.rates_rads == (0.0,)
    assert ctrl.invalid_inputs == 1
    # and the controller still works afterwards
    assert ctrl.step(1.0, np.array([1.0, 2.0]), rot2(0.3), STILL).mode in ("law", "turning")


def test_no_target_gives_a_stop():
    ctrl = CmpfController(ControllerConfig(), Circle(radius_m=25.0))
    sp = ctrl.step(0.0, np.zeros(2), rot2(0.0), None)
    assert sp.mode == "no_target" and sp.speed_ms == 0.0


def test_gap_resets_the_observer_instead_of_integrating_over_it():
    cfg = ControllerConfig(rho_ms=0.2, observer=True, limits=WIDE)
    ctrl, out = run_2d(cfg, Circle(radius_m=25.0), np.array([30.0, 0.0]), math.pi / 2, T=60.0, d_v=(0.2, 0.0))
    assert np.linalg.norm(ctrl.observer.d_v_ned_ms) > 0.1
    t_last, _, pos, yaw = out[-1]
    sp = ctrl.step(t_last + 30.0, pos, rot2(yaw), STILL)   # 30 s without a step
    assert np.allclose(sp.d_v_hat_ned_ms, 0.0)             # re-initialised at this pose
    assert math.isfinite(sp.gamma) and sp.gamma - out[-1][1].gamma < 2.0   # gamma advanced <= 1 s


def test_3d_law_converges_on_a_helix():
    """n = 3: u = [v_f, p, q, r] from the 3x4 Delta; the nose point converges onto a helix."""
    lim = Limits(speed_max_ms=3.0, rate_max_rads=1.0)
    cfg = ControllerConfig(dim=3, epsilon_m=(1.0, 0.0, 0.0), kp=(0.3, 0.3, 0.3), limits=lim)
    path = Helix(radius_m=20.0, climb_per_turn_m=10.0)
    ctrl = CmpfController(cfg, path)
    pos, R = np.array([-5.0, -10.0, 3.0]), rot3(0.0, 0.0, 0.5)
    tgt = TargetInput(np.zeros(3), 0.0, np.zeros(3), 0.0)
    errs = []
    dt = 0.1
    for k in range(int(200 / dt)):
        sp = ctrl.step(k * dt, pos, R, tgt)
        errs.append(np.linalg.norm(sp.e_body_m))
        assert len(sp.rates_rads) == 3
        pos, R = step3(pos, R, sp.speed_ms, sp.rates_rads, dt)
    assert errs[0] > 10.0
    assert max(errs[-300:]) < 0.05
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
    # The vehicle really descends with the helix (z grows with gamma).
    assert pos[2] > 3.0 + 5.0


def test_config_validation_names_the_field():
    from mpf_outer.errors import ConfigError
    with pytest.raises(ConfigError, match="controller.kp"):
        ControllerConfig(kp=(0.2, -1.0))
    with pytest.raises(ConfigError, match="limits.turn_speed_ms"):
        Limits(turn_speed_ms=2.0, speed_max_ms=1.7)
    with pytest.raises(ConfigError, match="controller.dim"):
        ControllerConfig(dim=4)
    with pytest.raises(ValueError, match="3D"):
        CmpfController(ControllerConfig(), Helix(radius_m=5.0, climb_per_turn_m=1.0))


PATHS = {"circle": lambda: Circle(radius_m=25.0, phase_rad=1.0),
         "ellipse": lambda: Ellipse(semi_major_m=40.0, semi_minor_m=15.0),
         "line": lambda: Line(start_m=(-5.0, 3.0), heading_rad=0.7)}


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("rho, observer, eps", [(0.0, False, (1.0, 0.0)), (0.2, False, (1.0, 0.3)),
                                                (0.2, True, (0.8, -0.2))])
def test_planar_fast_path_equals_the_generic_law(rho, observer, eps, path):
    """The planar forms the 2D step runs compute the numpy forms of (3)-(24), step by step in closed loop."""
    rng = np.random.default_rng(21)
    cfg = ControllerConfig(rho_ms=rho, observer=observer, epsilon_m=eps)
    a = CmpfController(cfg, PATHS[path](), gamma0=3.0)
    b = CmpfController(cfg, PATHS[path](), gamma0=3.0, generic=True)
    pos, yaw = np.array([10.0, -20.0]), 0.4
    for k in range(400):
        t = 0.1 * k
        if k % 10 == 0:
            g_nb = 3.0 + t + rng.normal(0, 2)
            for c in (a, b):
                c.receive_neighbour(7, g_nb, 1.0, t)
        tgt = TargetInput(rng.normal(0, 1, 2) + [t * 0.5, 0], 0.01 * t, np.array([0.5, 0.02]), 0.01)
        sa, sb = a.step(t, pos, rot2(yaw), tgt), b.step(t, pos, rot2(yaw), tgt)
        for f in ("speed_ms", "rates_rads", "law_speed_ms", "law_rates_rads", "e_body_m", "gamma",
                  "gamma_dot", "v_r", "g_e", "g_w", "d_v_hat_ned_ms", "d_w_hat_rads", "mode"):
            va, vb = getattr(sa, f), getattr(sb, f)
            if isinstance(va, str):
                assert va == vb
            else:
                assert np.allclose(va, vb, rtol=1e-9, atol=1e-9), f
        pos, yaw = step2(pos, yaw, sa.speed_ms, sa.yaw_rate_rads, 0.1, (0.1, 0.05), 0.01)


def test_the_formation_rotation_correction_runs_the_same_in_the_planar_and_generic_steps():
    """rotation_correction = "formation": g_w is the formation's one value of (22) at this vehicle's
    gamma, in both steps, and not the vehicle's own (23) (here a circle off the formation's others)."""
    paths = [Ellipse(semi_major_m=40.0, semi_minor_m=15.0), Circle(radius_m=10.0), Circle(radius_m=25.0)]
    cfg = ControllerConfig(rotation_correction="formation")
    a = CmpfController(cfg, paths[0], gamma0=3.0, formation_paths=paths)
    b = CmpfController(cfg, paths[0], gamma0=3.0, generic=True, formation_paths=paths)
    own = CmpfController(ControllerConfig(), paths[0], gamma0=3.0)
    pos, yaw = np.array([10.0, -20.0]), 0.4
    tgt = TargetInput(np.zeros(2), 0.0, np.array([0.5, 0.0]), 0.03)
    for k in range(50):
        t = 0.1 * k
        sa, sb, so = (c.step(t, pos, rot2(yaw), tgt) for c in (a, b, own))
        assert sa.g_w == pytest.approx(sb.g_w, rel=1e-12)
        assert sa.g_w == pytest.approx(coord.formation_rotation_correction(paths, a.gamma, 0.03), rel=1e-12)
        assert sa.speed_ms == pytest.approx(sb.speed_ms, rel=1e-9, abs=1e-12)
        pos, yaw = step2(pos, yaw, sa.speed_ms, sa.yaw_rate_rads, 0.1, (0.0, 0.0), 0.0)
    p, g = paths[0].evaluate(own.gamma)
    assert so.g_w == pytest.approx(coord.rotation_correction(p, g, 0.03), rel=1e-12)
    assert abs(so.g_w - coord.formation_rotation_correction(paths, own.gamma, 0.03)) > 0.05


def test_the_feasible_progress_runs_the_same_in_the_planar_and_generic_steps():
    """rotation_correction = "feasible" (a target fast enough that the projection acts on some steps,
    with the observer's current estimate in it): both steps give the same gamma_dot, g_w and setpoints."""
    paths = [Ellipse(semi_major_m=40.0, semi_minor_m=15.0), Circle(radius_m=10.0), Circle(radius_m=25.0)]
    cfg = ControllerConfig(rotation_correction="feasible", observer=True)
    a = CmpfController(cfg, paths[0], gamma0=3.0, formation_paths=paths)
    b = CmpfController(cfg, paths[0], gamma0=3.0, generic=True, formation_paths=paths)
    pos, yaw = np.array([10.0, -20.0]), 0.4
    tgt = TargetInput(np.zeros(2), 0.2, np.array([1.1, 0.3]), 0.03)
    projected = 0
    for k in range(200):
        t = 0.1 * k
        sa, sb = (c.step(t, pos, rot2(yaw), tgt) for c in (a, b))
        assert sa.gamma_dot == pytest.approx(sb.gamma_dot, rel=1e-9, abs=1e-12)
        assert sa.g_w == pytest.approx(sb.g_w, rel=1e-9, abs=1e-12)
        assert sa.speed_ms == pytest.approx(sb.speed_ms, rel=1e-9, abs=1e-12)
        projected += abs(sa.g_w - coord.formation_rotation_correction(paths, a.gamma, 0.03)) > 1e-6
        pos, yaw = step2(pos, yaw, sa.speed_ms, sa.yaw_rate_rads, 0.1, (0.1, 0.05), 0.0)
    assert 0 < projected < 200


def test_the_formation_rotation_correction_needs_the_formation_and_a_known_name():
    with pytest.raises(ConfigError, match="rotation_correction = 'formation' needs the formation's paths"):
        CmpfController(ControllerConfig(rotation_correction="formation"), Circle(radius_m=25.0))
    with pytest.raises(ConfigError, match="controller.rotation_correction: expected one of 'vehicle', 'formation'"):
        ControllerConfig(rotation_correction="fleet")
