"""Disturbance observers (15)-(16): exact discretisation, initialisation, convergence, wrap."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mpf_outer.geometry import rot2, rot3
from mpf_outer.observer import DisturbanceObserver, SecondOrderAxis

from .kinematics import step2, step3


def test_axis_step_is_the_exact_solution_for_a_linear_measurement():
    k1, k2, dt = 2.0, 1.0, 0.37
    ax = SecondOrderAxis(k1, k2)
    y_hat, d_hat, y0, y1, f = 1.0, -0.3, 2.5, 2.9, 0.4

    def rhs(t, x):
        y = y0 + (y1 - y0) * t / dt
        return [f + x[1] + k1 * (y - x[0]), k2 * (y - x[0])]

    got = ax.step(y_hat, d_hat, y0, y1, f, dt)
    sol = solve_ivp(rhs, (0, dt), [y_hat, d_hat], rtol=1e-12, atol=1e-12)
    assert np.allclose(got, sol.y[:, -1], atol=1e-10)


@pytest.mark.parametrize("k1, k2", [(2.0, 1.0), (2.0, 1.0 + 1e-7), (3.0, 1.0), (1.0, 2.0), (0.5, 0.05),
                                     (10.0, 0.01), (0.2, 5.0)])
def test_the_closed_form_discretisation_is_the_matrix_exponentials(k1, k2, monkeypatch):
    """Critically damped (the default gains), nearly so, overdamped, underdamped, a slow observer: over
    step lengths from 1 ms to 5 s each block of the closed form is the 6 x 6 exponential's to 1e-9 of
    its size, and at a node's steps (about 0.1 s, every one a different length) no exponential is
    computed at all (it was a third of a hundred nodes' CPU)."""
    from mpf_outer import observer

    ax = SecondOrderAxis(k1, k2)
    for dt in np.geomspace(1e-3, 5.0, 60):
        got, ref = np.array(ax._matrices(dt)), np.array(ax._matrices_expm(dt))
        for b in (0, 4, 8):                                     # Phi, Gamma, Lambda
            assert np.max(np.abs(got[b:b + 4] - ref[b:b + 4])) <= 1e-9 * np.max(np.abs(ref[b:b + 4])), (dt, b)
    calls = []
    monkeypatch.setattr(observer, "expm", lambda a: calls.append(1))
    x = (1.0, -0.3)
    for k in range(50):
        x = SecondOrderAxis(2.0, 1.0).step(*x, 2.5, 2.6, 0.4, 0.1 + 0.003 * math.sin(k))
    assert calls == [] and all(math.isfinite(v) for v in x)


@pytest.mark.parametrize("dt", [0.01, 0.1, 1.0, 10.0])
def test_axis_is_stable_for_any_step(dt):
    ax = SecondOrderAxis(2.0, 1.0)
    y_hat, d_hat = 100.0, 50.0
    for _ in range(int(200 / dt) + 5):
        y_hat, d_hat = ax.step(y_hat, d_hat, 0.0, 0.0, 0.0, dt)
    assert abs(y_hat) < 1e-3 and abs(d_hat) < 1e-3


def test_initialised_at_the_first_pose_not_at_zero():
    obs = DisturbanceObserver(2, (2, 2), (1, 1), 2.0, 1.0)
    obs.update(np.array([1000.0, -500.0]), rot2(2.0), 1.0, (0.0,), 0.1)
    assert obs.pos_hat == [1000.0, -500.0] and obs.yaw_hat == pytest.approx(2.0)
    assert obs.d_v == [0.0, 0.0] and obs.d_w == [0.0]


@pytest.mark.parametrize("gains", [((2, 2), (1, 1), 2.0, 1.0), ((1, 1), (0.25, 0.25), 0.5, 0.0625)])
def test_2d_observer_converges_to_constant_disturbances(gains):
    d_v, d_w = np.array([0.25 * math.cos(0.8), 0.25 * math.sin(0.8)]), -0.04
    obs = DisturbanceObserver(2, *gains)
    pos, yaw, dt = np.array([0.0, 0.0]), 3.0, 0.1
    v = r = 0.0
    for k in range(3000):
        obs.update(pos, rot2(yaw), v, (r,), dt if k else 0.0)   # the command applied over the last step
        v, r = 1.0 + 0.3 * math.sin(0.05 * k), 0.2 * math.cos(0.02 * k)   # vehicle manoeuvres
        pos, yaw = step2(pos, yaw, v, r, dt, d_v, d_w)
    # exact up to the chord-vs-arc heading of a turning step: far below a mm/s
    assert np.allclose(obs.d_v, d_v, atol=2e-4)
    assert obs.d_w[0] == pytest.approx(d_w, abs=1e-6)


def test_yaw_wraps_through_pi():
    obs = DisturbanceObserver(2, (2, 2), (1, 1), 2.0, 1.0)
    pos, yaw, dt = np.zeros(2), 3.0, 0.1
    for k in range(600):   # turning steadily: yaw crosses +-pi many times
        obs.update(pos, rot2(yaw), 1.0 if k else 0.0, (0.5 if k else 0.0,), dt if k else 0.0)
        pos, yaw = step2(pos, yaw, 1.0, 0.5, dt)
    obs.update(pos, rot2(yaw), 1.0, (0.5,), dt)
    assert abs(obs.d_w[0]) < 1e-6          # no disturbance invented by the wrap
    assert abs(math.remainder(obs.yaw_hat - yaw, 2 * math.pi)) < 1e-6


def test_3d_observer_converges():
    d_v = np.array([0.1, -0.2, 0.05])
    obs = DisturbanceObserver(3, (2, 2, 2), (1, 1, 1), 2.0, 1.0)
    pos, R, dt = np.zeros(3), rot3(0.0, 0.1, 0.5), 0.1
    rates = np.zeros(3)
    for k in range(2000):
        obs.update(pos, R, 1.0, rates, dt if k else 0.0)
        rates = np.array([0.0, 0.05 * math.sin(0.03 * k), 0.1])
        pos, R = step3(pos, R, 1.0, rates, dt, d_v)
    assert np.allclose(obs.d_v, d_v, atol=5e-3)
    assert np.allclose(obs.d_w, 0.0, atol=5e-3)
