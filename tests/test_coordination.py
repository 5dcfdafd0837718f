"""Path-variable dynamics of section 3.3: (21), (23), (24)-(25) and the neighbour table;
the planar float forms of (21) and (23) against the n-D forms."""

import math

import numpy as np
import pytest

from mpf_outer import coordination as coord
from mpf_outer.design import consensus_report
from mpf_outer.geometry import rot2
from mpf_outer.paths import Circle, Ellipse, Lemniscate


@pytest.mark.parametrize("radius, phase, w_t", [(25.0, 0.0, 0.5 / 60), (25.0, 2.1, -0.03), (10.0, -1.0, 0.2)])
def test_rotation_correction_on_a_circle_is_minus_omega_r(radius, phase, w_t):
    path = Circle(radius_m=radius, phase_rad=phase)
    for gamma in np.linspace(0, 2 * math.pi * radius, 7):
        p, g = path.evaluate(gamma)
        assert coord.rotation_correction(p, g, w_t) == pytest.approx(-w_t * radius, rel=1e-12)


def test_rotation_correction_paper_value():
    """Section 4.2.1: 'fixed to a small value (~0.18 m/s)' for R = 25 m, target 0.5 m/s on 60 m."""
    p, g = Circle(radius_m=25.0).evaluate(3.0)
    assert abs(coord.rotation_correction(p, g, 0.5 / 60)) == pytest.approx(0.208, abs=0.001)


def test_rotation_correction_is_the_least_squares_solution_22():
    path = Ellipse(semi_major_m=40.0, semi_minor_m=15.0)
    w_t = 0.05
    S = np.array([[0.0, -w_t], [w_t, 0.0]])
    for gamma in np.linspace(0, path.period, 11):
        p, g = path.evaluate(gamma)
        g_w = coord.rotation_correction(p, g, w_t)
        best = np.linalg.norm(g * g_w + S @ p)
        for delta in (-1e-3, 1e-3):
            assert np.linalg.norm(g * (g_w + delta) + S @ p) > best


def test_formation_rotation_correction_of_one_path_is_23():
    path = Ellipse(semi_major_m=40.0, semi_minor_m=15.0)
    for gamma in np.linspace(0, path.period, 9):
        p, g = path.evaluate(gamma)
        assert coord.formation_rotation_correction([path], gamma, 0.03) == pytest.approx(
            coord.rotation_correction(p, g, 0.03), rel=1e-12)


def test_formation_rotation_correction_of_circles_is_minus_omega_times_their_mean_radius():
    """Unit-speed circles round the target: each (23) is -w R_j, the formation's one value the mean."""
    w_t = -0.02
    paths = [Circle(radius_m=10.0, phase_rad=0.3), Circle(radius_m=30.0, phase_rad=2.0), Circle(radius_m=25.0)]
    for gamma in (0.0, 7.0, 40.0):
        assert coord.formation_rotation_correction(paths, gamma, w_t) == pytest.approx(-w_t * 65.0 / 3, rel=1e-12)
        assert coord.planar_formation_rotation_correction(paths, gamma, w_t) == pytest.approx(
            -w_t * 65.0 / 3, rel=1e-12)


def test_formation_rotation_correction_is_the_least_squares_solution_of_22_over_every_path():
    """One g for all: sum_j ||grad p_j g + S(w) p_j||^2 is least there (and the planar form agrees)."""
    paths = [Lemniscate(half_width_m=30.0, center_m=(0.0, 20.0), phase_rad=math.radians(72.0 * k))
             for k in range(5)]
    w_t = math.radians(1.5)
    S = np.array([[0.0, -w_t], [w_t, 0.0]])

    def cost(gamma, g_w):
        return sum(float(np.sum((g * g_w + S @ p) ** 2)) for p, g in (q.evaluate(gamma) for q in paths))

    for gamma in np.linspace(0, paths[0].period, 13):
        g_f = coord.formation_rotation_correction(paths, gamma, w_t)
        assert coord.planar_formation_rotation_correction(paths, gamma, w_t) == pytest.approx(g_f, rel=1e-12,
                                                                                              abs=1e-15)
        for delta in (-1e-3, 1e-3):
            assert cost(gamma, g_f + delta) > cost(gamma, g_f)
        # each vehicle's own (23) differs from it (the figure-eights' lobes are 5-50 m from the target)
        own = [coord.rotation_correction(*q.evaluate(gamma), w_t) for q in paths]
        assert min(own) < g_f < max(own)


def test_the_feasible_rate_interval_worked_by_hand():
    """|a + b s| <= u. Still water and a still target (a = 0), a unit gradient: s in [-u, u]. The
    target making 1 m/s along the path's tangent: [-u - 1, u - 1]. Across it at 2 m/s, more than u
    = 1.7: no rate is enough, and the one that asks least is s = 0 (the point moves at 2 m/s). A
    gradient of length 2: the rates halve."""
    assert coord.feasible_rate_interval([0.0, 0.0], [1.0, 0.0], 1.7) == pytest.approx((-1.7, 1.7))
    assert coord.feasible_rate_interval([1.0, 0.0], [1.0, 0.0], 1.7) == pytest.approx((-2.7, 0.7))
    assert coord.feasible_rate_interval([0.0, 2.0], [1.0, 0.0], 1.7) == pytest.approx((0.0, 0.0))
    assert coord.feasible_rate_interval([1.0, 0.0], [2.0, 0.0], 1.7) == pytest.approx((-1.35, 0.35))
    # in 3-D: a . b = 0.76, |b| = 1, |a|^2 = 1.13, so s = -0.76 -+ sqrt(0.76^2 + 1.7^2 - 1.13)
    half = math.sqrt(0.76 ** 2 + 1.7 ** 2 - 1.13)
    assert coord.feasible_rate_interval([0.3, 1.0, 0.2], [0.0, 0.6, 0.8], 1.7) == pytest.approx(
        (-0.76 - half, -0.76 + half))


def test_the_feasible_rate_interval_bounds_the_speed_and_shrinks_continuously_to_the_least_demand():
    rng = np.random.default_rng(5)
    for _ in range(300):
        a, b, u = rng.normal(0.0, 1.0, 2), rng.normal(0.0, 1.0, 2), rng.uniform(0.5, 2.0)
        lo, hi = coord.feasible_rate_interval(a, b, u)
        assert (lo, hi) == pytest.approx(coord.planar_feasible_rate_interval(a @ b, b @ b, a @ a, u), rel=1e-12)
        least = float(np.linalg.norm(a + b * (-(a @ b) / (b @ b))))    # the point's least speed, at s0
        if least < u:
            for s in np.linspace(lo, hi, 7):
                assert np.linalg.norm(a + b * s) <= u * (1 + 1e-9)
            for s in (lo - 1e-3, hi + 1e-3):
                assert np.linalg.norm(a + b * s) > u
        else:
            assert lo == hi == pytest.approx(-(a @ b) / (b @ b))
    # the planar form from the target's motion and the path: the n-D one with a and b built from them
    for _ in range(50):
        v_t, w_t, yaw, d = rng.normal(0.0, 1.0, 2), rng.normal(0.0, 0.05), rng.uniform(-3.0, 3.0), rng.normal(0.0, 0.3, 2)
        p, g = rng.normal(0.0, 30.0, 2), rng.normal(0.0, 1.0, 2)
        R_t = rot2(yaw)
        want = coord.feasible_rate_interval(v_t + R_t @ (w_t * np.array([-p[1], p[0]])) - d, R_t @ g, 1.7)
        got = coord.planar_feasible_rates(*v_t, w_t, math.cos(yaw), math.sin(yaw), *p, *g, *d, 1.7)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
    # as the limit comes down to the least speed (here 1.0, at s0 = 0) the interval closes onto s0
    widths = [hi - lo for lo, hi in (coord.feasible_rate_interval([0.0, 1.0], [1.0, 0.0], u)
                                     for u in (1.1, 1.01, 1.0001))]
    assert widths[0] > widths[1] > widths[2] > 0.0 and widths[2] < 0.03
    assert coord.feasible_rate_interval([0.0, 1.0], [1.0, 0.0], 0.999) == (0.0, 0.0)


def test_error_correction_is_the_gradient_of_v_and_saturates():
    path = Circle(radius_m=25.0)
    R, R_t = rot2(0.3), rot2(-0.2)
    p_t = np.array([1.0, 2.0])
    eps = np.array([1.0, 0.0])
    pos = np.array([30.0, 5.0])

    def V(gamma):
        p, _ = path.evaluate(gamma)
        e = R.T @ (pos - p_t - R_t @ p) + eps
        return 0.5 * e @ e

    gamma = 0.4
    p, g = path.evaluate(gamma)
    e = R.T @ (pos - p_t - R_t @ p) + eps
    eta, g_e = coord.error_correction(e, R, R_t, g, k_e=2.0, eta_sat_m=1e6)
    h = 1e-6
    assert eta == pytest.approx((V(gamma + h) - V(gamma - h)) / (2 * h), rel=1e-6)
    assert g_e == pytest.approx(-2.0 * eta)
    _, g_sat = coord.error_correction(e, R, R_t, g, k_e=2.0, eta_sat_m=0.5)
    assert abs(g_sat) == pytest.approx(1.0) and math.copysign(1, g_sat) == math.copysign(1, g_e)


def test_planar_corrections_equal_the_nd_forms():
    """(21) and (23) on floats, as the planar controller runs them, against the numpy forms."""
    rng = np.random.default_rng(5)
    for k in range(500):
        R, R_t = rot2(rng.uniform(-math.pi, math.pi)), rot2(rng.uniform(-math.pi, math.pi))
        e, p, g = rng.normal(0, 3, 2), rng.normal(0, 20, 2), rng.normal(0, 1, 2)
        k_e, sat = rng.uniform(0.1, 3.0), (1e6 if k % 2 else rng.uniform(0.05, 2.0))  # (21) saturated or not
        w_t = rng.normal(0, 0.05)
        eta, g_e = coord.error_correction(e, R, R_t, g, k_e, sat)
        eta_p, g_e_p = coord.planar_error_correction(*e, R[0, 0], R[1, 0], R_t[0, 0], R_t[1, 0], *g, k_e, sat)
        assert eta_p == pytest.approx(eta, rel=1e-12, abs=1e-12)
        assert g_e_p == pytest.approx(g_e, rel=1e-12, abs=1e-12)
        assert coord.planar_rotation_correction(*p, *g, w_t) == pytest.approx(
            coord.rotation_correction(p, g, w_t), rel=1e-12, abs=1e-15)


def test_consensus_wraps_closed_paths():
    period = 2 * math.pi * 25
    # One lap apart is agreement; just behind the seam is a small difference.
    assert coord.consensus(period + 1.0, [1.0], k_c=0.1, period=period) == pytest.approx(0.0, abs=1e-12)
    assert coord.consensus(0.5, [period - 0.5], k_c=0.1, period=period) == pytest.approx(-0.1 * 1.0)
    assert coord.consensus(0.5, [period - 0.5], k_c=0.1, period=None) == pytest.approx(-0.1 * (1.0 - period))


@pytest.mark.parametrize("edges, n", [([(0, 1), (1, 2), (0, 2)], 3), ([(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)], 5),
                                      ([(0, 1), (1, 2), (2, 3)], 4)])
def test_consensus_25_converges_at_k_c_lambda_2(edges, n):
    """gamma_dot = v_d 1 - k_c L gamma: the disagreement decays as exp(-k_c lambda_2 t)."""
    k_c, v_d, dt = 0.1, 1.0, 0.01
    L = coord.laplacian(n, edges)
    rate = consensus_report(L, k_c, 1.0).rate_per_s
    nbrs = {i: [j for a, b in edges for j in ((b,) if a == i else (a,) if b == i else ())] for i in range(n)}
    rng = np.random.default_rng(5)
    gamma = rng.normal(0, 5, n)
    d0 = np.linalg.norm(gamma - gamma.mean())
    T = 30.0
    for _ in range(int(T / dt)):
        rates = [v_d + coord.consensus(gamma[i], [gamma[j] for j in nbrs[i]], k_c) for i in range(n)]
        gamma = gamma + dt * np.array(rates)
    d1 = np.linalg.norm(gamma - gamma.mean())
    measured = -math.log(d1 / d0) / T
    # The slowest mode dominates: the rate is at least k_c lambda_2, and close to it.
    assert measured >= rate * 0.98
    assert measured <= rate * 1.6
    assert np.mean(np.diff(np.sort(gamma))) < 0.1 * d0


def test_neighbour_table_propagates_and_times_out():
    nt = coord.NeighbourTable(timeout_s=5.0)
    assert nt.receive(2, gamma=10.0, gamma_rate=1.2, t_stamp=100.0)
    assert nt.estimates(100.5)[2] == pytest.approx(10.6)      # propagated, not held
    assert nt.estimates(104.9)[2] == pytest.approx(10.0 + 1.2 * 4.9)
    assert 2 not in nt.estimates(105.1)                         # dropped after the timeout
    assert not nt.receive(2, gamma=9.0, gamma_rate=1.0, t_stamp=99.0)   # older than held: stale
    assert nt.stale_dropped == 1
    assert not nt.receive(3, gamma=float("nan"), gamma_rate=1.0, t_stamp=101.0)
    assert nt.invalid_dropped == 1 and 3 not in nt.estimates(101.0)


def test_laplacian_properties():
    L = coord.laplacian(4, [(0, 1), (1, 2), (2, 3)])
    assert np.allclose(L.sum(axis=1), 0.0) and np.allclose(L, L.T)
    assert np.allclose(np.diag(L), [1, 2, 2, 1])
