"""The law of section 3.1-3.2 on known cases: (5), Delta and its pseudo-inverse,
(8) against the kinematics, (9)/(18), (11), and the Lyapunov decrease (14);
the planar float forms against the n-D forms of the same equations."""

import math

import numpy as np
import pytest

from mpf_outer import law
from mpf_outer.errors import RankDeficientError
from mpf_outer.geometry import rot2, rot3, skew
from mpf_outer.paths import Circle

from .kinematics import step2


@pytest.mark.parametrize("eps", [(1.0, 0.0), (0.5, -0.3), (2.0, 1.0)])
def test_delta_pinv_2d_is_inverse(eps):
    D = law.delta_matrix(eps)
    assert np.allclose(D, [[1.0, -eps[1]], [0.0, eps[0]]])
    assert np.allclose(law.delta_pinv(eps) @ D, np.eye(2))
    assert np.allclose(law.delta_pinv(eps), np.linalg.inv(D))


@pytest.mark.parametrize("eps", [(1.0, 0.0, 0.0), (0.7, 0.2, -0.4)])
def test_delta_pinv_3d_is_moore_penrose(eps):
    D = law.delta_matrix(eps)
    P = law.delta_pinv(eps)
    assert D.shape == (3, 4) and P.shape == (4, 3)
    assert np.allclose(D @ P, np.eye(3))          # right inverse
    assert np.allclose(P, np.linalg.pinv(D))      # the Moore-Penrose one
    assert np.allclose(P @ D @ P, P) and np.allclose((P @ D).T, P @ D)


def test_delta_3d_maps_body_velocity_of_the_point():
    """Delta u = v + w x eps: the body velocity of the point p + R eps (before (8))."""
    eps = np.array([0.8, -0.3, 0.25])
    rng = np.random.default_rng(3)
    u = rng.normal(size=4)
    expected = np.array([u[0], 0.0, 0.0]) + np.cross(u[1:], eps)
    assert np.allclose(law.delta_matrix(eps) @ u, expected)


@pytest.mark.parametrize("eps", [(0.0, 1.0), (0.0, 0.0), (0.0, 0.5, 0.5), (1e-9, 0.0)])
def test_rank_deficient_epsilon_is_refused(eps):
    with pytest.raises(RankDeficientError, match="rank-deficient"):
        law.delta_pinv(eps)


def test_mpf_error_known_case():
    # Vehicle at the origin heading east; the point 1 m ahead is at (0, 1) NED.
    R = rot2(math.pi / 2)
    e = law.mpf_error(np.zeros(2), R, np.array([1.0, 0.0]), np.array([0.0, 3.0]))
    # The desired point is 2 m further ahead: e = R^T (p_bar - p_d) = (-2, 0).
    assert np.allclose(e, [-2.0, 0.0])
    e = law.mpf_error(np.zeros(2), R, np.array([1.0, 0.0]), np.array([1.0, 1.0]))
    # Desired point 1 m north of the nose, i.e. to port when heading east: e_y = +1.
    assert np.allclose(e, [0.0, 1.0])
    e = law.mpf_error(np.zeros(2), R, np.array([1.0, 0.0]), np.array([-1.0, 1.0]))
    # 1 m south of the nose is to starboard (body y points right): e_y = -1.
    assert np.allclose(e, [0.0, -1.0])


def test_sliding_term_inside_outside_and_continuous():
    rho, eps_w = 0.2, 0.5
    e_out = np.array([3.0, 4.0])
    assert np.allclose(law.sliding_term(e_out, rho, eps_w), rho * e_out / 5.0)
    e_in = np.array([0.1, -0.2])
    assert np.allclose(law.sliding_term(e_in, rho, eps_w), rho * e_in / eps_w)
    on = np.array([0.3, 0.4])  # ||e|| = eps_w: both branches agree
    assert np.allclose(law.sliding_term(on, rho, eps_w), rho * on / 0.5)
    assert np.allclose(law.sliding_term(e_out, 0.0, eps_w), 0.0)


def test_total_disturbance_matches_9_and_18():
    eps = np.array([1.0, 0.3])
    R = rot2(0.7)
    d_v, d_w = np.array([0.2, -0.1]), 0.05
    s_eps = np.array([-eps[1], eps[0]])
    assert np.allclose(law.total_disturbance(R, eps, d_v, d_w), R.T @ d_v + s_eps * d_w)
    # 3D: d = R^T d_v + d_w x eps
    R3 = rot3(0.1, -0.2, 0.3)
    eps3, d_v3, d_w3 = np.array([1.0, 0.1, 0.2]), np.array([0.1, 0.2, 0.0]), np.array([0.01, -0.02, 0.03])
    assert np.allclose(law.total_disturbance(R3, eps3, d_v3, d_w3), R3.T @ d_v3 + np.cross(d_w3, eps3))


def _random_case(rng):
    """A random planar state, target, path point and disturbance."""
    eps = np.array([rng.uniform(0.5, 2.0), rng.uniform(-0.5, 0.5)])
    path = Circle(radius_m=25.0, phase_rad=rng.uniform(-3, 3))
    return dict(
        eps=eps, path=path, gamma=rng.uniform(0, 150),
        pos=rng.normal(0, 30, 2), yaw=rng.uniform(-math.pi, math.pi),
        p_t=rng.normal(0, 30, 2), yaw_t=rng.uniform(-math.pi, math.pi),
        v_t=rng.normal(0, 0.5, 2), w_t=rng.normal(0, 0.02),
        d_v=rng.normal(0, 0.2, 2), d_w=rng.normal(0, 0.05),
    )


@pytest.mark.parametrize("seed", range(3))
def test_planar_forms_equal_the_nd_forms(seed):
    """(3)/(5), the feed-forward of (10), (11), (18) and (10)/(17): the float forms the planar
    controller runs compute the numpy forms, on random states, paths and gains."""
    rng = np.random.default_rng(100 + seed)
    for k in range(200):
        c = _random_case(rng)
        R, R_t = rot2(c["yaw"]), rot2(c["yaw_t"])
        cs, cs_t = (R[0, 0], R[1, 0]), (R_t[0, 0], R_t[1, 0])
        eps = c["eps"]
        p_path, grad = rng.normal(0, 20, 2), rng.normal(0, 1, 2)   # any vectors, not only a path's
        gamma_dot = rng.uniform(-0.5, 2.0)
        kp = rng.uniform(0.05, 1.0, 2)
        rho, eps_w = (0.0 if k % 4 == 0 else rng.uniform(0.01, 1.0)), rng.uniform(0.1, 2.0)

        e = law.mpf_error(c["pos"], R, eps, law.desired_position(c["p_t"], R_t, p_path))
        e_p = law.planar_mpf_error(*c["pos"], *cs, *eps, *c["p_t"], *cs_t, *p_path)
        assert e_p == pytest.approx(e, rel=1e-12, abs=1e-12)
        if k % 2:                                     # inside the ball of (11) half of the time
            e = e * (rng.uniform(0.0, 0.9) * eps_w / np.linalg.norm(e))
        w = law.sliding_term(e, rho, eps_w)
        w_p = law.planar_sliding_term(*e, rho, eps_w)
        assert w_p == pytest.approx(w, rel=1e-12, abs=1e-15)
        d_hat = law.total_disturbance(R, eps, c["d_v"], c["d_w"])
        d_p = law.planar_total_disturbance(*cs, *eps, *c["d_v"], c["d_w"])
        assert d_p == pytest.approx(d_hat, rel=1e-12, abs=1e-15)
        ff = law.feedforward(R, R_t, c["v_t"], c["w_t"], p_path, grad, gamma_dot)
        ff_p = law.planar_feedforward(*cs, *cs_t, *c["v_t"], c["w_t"], *p_path, *grad, gamma_dot)
        assert ff_p == pytest.approx(ff, rel=1e-12, abs=1e-12)
        Dpinv = law.delta_pinv(eps)
        for d_nd, d_pl in ((None, (0.0, 0.0)), (d_hat, d_p)):    # (10) and (17)
            u = law.control_law(Dpinv, np.diag(kp), e, ff, w, d_nd)
            u_p = law.planar_control_law(*kp, *e, *ff_p, *w_p, *d_pl, *eps)
            assert u_p == pytest.approx(u, rel=1e-10, abs=1e-12)


def _e_of(c, pos, yaw, p_t, yaw_t, gamma):
    p_path, _ = c["path"].evaluate(gamma)
    return law.mpf_error(pos, rot2(yaw), c["eps"], law.desired_position(p_t, rot2(yaw_t), p_path))


def test_error_dynamics_8_against_the_kinematics():
    """d/dt of (5) along the true motion equals the right-hand side of (8)."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        c = _random_case(rng)
        u = np.array([rng.uniform(0, 1.7), rng.uniform(-1, 1)])
        gamma_dot = rng.uniform(0.5, 1.5)
        h = 1e-6
        e0 = _e_of(c, c["pos"], c["yaw"], c["p_t"], c["yaw_t"], c["gamma"])
        pos1, yaw1 = step2(c["pos"], c["yaw"], u[0], u[1], h, c["d_v"], c["d_w"])
        p_t1 = c["p_t"] + c["v_t"] * h
        e1 = _e_of(c, pos1, yaw1, p_t1, c["yaw_t"] + c["w_t"] * h, c["gamma"] + gamma_dot * h)
        R, R_t = rot2(c["yaw"]), rot2(c["yaw_t"])
        p_path, grad = c["path"].evaluate(c["gamma"])
        d = law.total_disturbance(R, c["eps"], c["d_v"], c["d_w"])
        rhs = (-skew(u[1] + c["d_w"]) @ e0 + law.delta_matrix(c["eps"]) @ u + d - R.T @ c["v_t"]
               - R.T @ R_t @ (grad * gamma_dot + skew(c["w_t"]) @ p_path))
        assert np.allclose((e1 - e0) / h, rhs, atol=1e-4)


def _v_dot(c, e, u, gamma_dot):
    """V_dot = e^T e_dot along (8) with the true target velocities and disturbances."""
    R, R_t = rot2(c["yaw"]), rot2(c["yaw_t"])
    p_path, grad = c["path"].evaluate(c["gamma"])
    d = law.total_disturbance(R, c["eps"], c["d_v"], c["d_w"])
    e_dot = (-skew(u[1] + c["d_w"]) @ e + law.delta_matrix(c["eps"]) @ u + d - R.T @ c["v_t"]
             - R.T @ R_t @ (grad * gamma_dot + skew(c["w_t"]) @ p_path))
    return float(e @ e_dot)


@pytest.mark.parametrize("seed", range(5))
def test_lyapunov_decreases_outside_the_ball_theorem_1(seed):
    """(14): with rho >= ||D||, V_dot <= -(1 - theta) lambda_min(Kp) ||e||^2 for ||e|| >= mu.

    Random states, bounded disturbances and target-velocity estimation errors.
    """
    rng = np.random.default_rng(seed)
    Kp = np.diag([0.2, 0.2])
    theta, eps_w = 0.5, 0.5
    checked = 0
    for _ in range(400):
        c = _random_case(rng)
        v_t_hat = c["v_t"] + rng.normal(0, 0.05, 2)   # estimation errors
        w_t_hat = c["w_t"] + rng.normal(0, 0.002)
        R, R_t = rot2(c["yaw"]), rot2(c["yaw_t"])
        p_path, grad = c["path"].evaluate(c["gamma"])
        e = _e_of(c, c["pos"], c["yaw"], c["p_t"], c["yaw_t"], c["gamma"])
        D = (law.total_disturbance(R, c["eps"], c["d_v"], c["d_w"])
             - R.T @ ((c["v_t"] - v_t_hat) + R_t @ skew(c["w_t"] - w_t_hat) @ p_path))
        rho = float(np.linalg.norm(D)) * 1.05     # satisfies (12)
        gamma_dot = rng.uniform(0.5, 1.5)
        ff = law.feedforward(R, R_t, v_t_hat, w_t_hat, p_path, grad, gamma_dot)
        u = law.control_law(law.delta_pinv(c["eps"]), Kp, e, ff, law.sliding_term(e, rho, eps_w))
        vdot = _v_dot(c, e, u, gamma_dot)
        # (14) exactly:
        w = law.sliding_term(e, rho, eps_w)
        assert vdot == pytest.approx(-e @ Kp @ e + e @ (D - w), abs=1e-9)
        mu = float(np.linalg.norm(D)) * eps_w / (0.2 * theta * eps_w + rho)
        if np.linalg.norm(e) >= mu:
            assert vdot <= -(1 - theta) * 0.2 * float(e @ e) + 1e-9
            checked += 1
        # Scale e into the ball's inside to exercise the second branch too.
        e_small = e / max(np.linalg.norm(e), 1e-9) * rng.uniform(mu, eps_w)
        u_s = law.control_law(law.delta_pinv(c["eps"]), Kp, e_small, ff, law.sliding_term(e_small, rho, eps_w))
        assert _v_dot(c, e_small, u_s, gamma_dot) <= -(1 - theta) * 0.2 * float(e_small @ e_small) + 1e-9
    assert checked > 300


def test_lyapunov_with_observer_theorem_2():
    """(20): with d_hat in (17), V_dot = -e^T Kp e + e^T (D_tilde - w)."""
    rng = np.random.default_rng(7)
    Kp = np.diag([0.2, 0.2])
    for _ in range(100):
        c = _random_case(rng)
        R, R_t = rot2(c["yaw"]), rot2(c["yaw_t"])
        p_path, grad = c["path"].evaluate(c["gamma"])
        e = _e_of(c, c["pos"], c["yaw"], c["p_t"], c["yaw_t"], c["gamma"])
        d_v_hat, d_w_hat = c["d_v"] + rng.normal(0, 0.02, 2), c["d_w"] + rng.normal(0, 0.01)
        d_hat = law.total_disturbance(R, c["eps"], d_v_hat, d_w_hat)
        D_tilde = law.total_disturbance(R, c["eps"], c["d_v"], c["d_w"]) - d_hat
        rho = float(np.linalg.norm(D_tilde)) * 1.05
        w = law.sliding_term(e, rho, 0.5)
        ff = law.feedforward(R, R_t, c["v_t"], c["w_t"], p_path, grad, 1.0)
        u = law.control_law(law.delta_pinv(c["eps"]), Kp, e, ff, w, d_hat)
        assert _v_dot(c, e, u, 1.0) == pytest.approx(-e @ Kp @ e + e @ (D_tilde - w), abs=1e-9)
        assert _v_dot(c, e, u, 1.0) < 0.0 or np.linalg.norm(e) < 0.5
