"""Paths p_d^t(gamma) and their gradients: eq. (28), Assumption 3.2, configs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import ellipe

from mpf_outer.errors import ConfigError, PathError
from mpf_outer.paths import (
    Circle,
    Ellipse,
    Helix,
    Lemniscate,
    Line,
    Path,
    WaypointPath,
    path_from_config,
)

RNG_SEED = 20190121

WAYPOINTS_2D = [[0.0, 0.0], [10.0, 5.0], [20.0, 0.0], [25.0, -10.0]]
WAYPOINTS_3D = [[0.0, 0.0, 2.0], [10.0, 5.0, 3.0], [20.0, 0.0, 5.0], [15.0, -10.0, 4.0]]

PATHS = {
    "circle": lambda: Circle(25.0, phase_rad=2.0 * math.pi / 3),
    "circle_offset_3d": lambda: Circle(10.0, phase_rad=-1.0, center_m=(3.0, -4.0), depth_m=5.0),
    "ellipse": lambda: Ellipse(40.0, 20.0, phase_rad=0.5, orientation_rad=0.7, center_m=(1.0, 2.0)),
    "ellipse_3d": lambda: Ellipse(30.0, 5.0, depth_m=10.0),
    "lemniscate": lambda: Lemniscate(40.0, phase_rad=1.0, orientation_rad=-0.4),
    "lemniscate_3d": lambda: Lemniscate(15.0, depth_m=3.0),
    "line": lambda: Line([1.0, 2.0], heading_rad=0.3),
    "line_3d": lambda: Line([1.0, 2.0, 3.0], direction=[1.0, -2.0, 0.5]),
    "waypoints_open": lambda: WaypointPath(WAYPOINTS_2D),
    "waypoints_closed": lambda: WaypointPath(WAYPOINTS_2D, closed=True),
    "waypoints_open_3d": lambda: WaypointPath(WAYPOINTS_3D),
    "waypoints_closed_3d": lambda: WaypointPath(WAYPOINTS_3D, closed=True),
    "helix": lambda: Helix(10.0, 4.0, phase_rad=0.2, center_m=(1.0, 1.0, 2.0)),
    "helix_ascending": lambda: Helix(8.0, -3.0),
}
CLOSED = [name for name in PATHS if name.startswith(("circle", "ellipse", "lemniscate")) or "closed" in name]


def _central_difference(path: Path, gamma: float, h: float = 1e-5) -> np.ndarray:
    return (path.position(gamma + h) - path.position(gamma - h)) / (2.0 * h)


def _span(path: Path) -> float:
    return path.period if path.period is not None else 60.0


# ---------------------------------------------------------------------------
# Every path: shapes, gradient, evaluate


@pytest.mark.parametrize("name", PATHS)
def test_gradient_matches_central_differences(name):
    path = PATHS[name]()
    rng = np.random.default_rng(RNG_SEED)
    # beyond one period / the waypoint span and negative gammas too
    gammas = rng.uniform(-1.5 * _span(path), 2.5 * _span(path), 300)
    for g in gammas:
        grad = path.gradient(g)
        assert grad.shape == (path.dim,)
        np.testing.assert_allclose(grad, _central_difference(path, g), atol=1e-6)


@pytest.mark.parametrize("name", PATHS)
def test_evaluate_is_position_and_gradient_in_fresh_arrays(name):
    path = PATHS[name]()
    p, dp = path.evaluate(3.7)
    assert p.shape == dp.shape == (path.dim,)
    np.testing.assert_array_equal(p, path.position(3.7))
    np.testing.assert_array_equal(dp, path.gradient(3.7))
    p[:] = np.nan
    dp[:] = np.nan
    assert np.all(np.isfinite(path.position(3.7))) and np.all(np.isfinite(path.gradient(3.7)))


@pytest.mark.parametrize("name", PATHS)
def test_sampled_bounds_agree_with_dense_samples(name):
    path = PATHS[name]()
    gammas = np.linspace(*path.gamma_span_m, 5001)
    if path.closed:
        assert path.gamma_span_m == (0.0, path.period)
    radii = [np.linalg.norm(path.position(g)) for g in gammas]
    grads = [np.linalg.norm(path.gradient(g)) for g in gammas]
    assert path.max_radius() == pytest.approx(max(radii), rel=1e-4)
    assert path.min_gradient_norm() == pytest.approx(min(grads), rel=1e-4)
    assert path.min_gradient_norm() > 0.5  # all these are near arc length


def test_path_is_abstract():
    with pytest.raises(TypeError):
        Path()


# ---------------------------------------------------------------------------
# Circle: eq. (28)


def test_circle_matches_eq_28_known_values():
    R = 25.0
    c = Circle(R)
    np.testing.assert_allclose(c.position(0.0), [R, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.position(math.pi * R / 2), [0.0, R], atol=1e-12)
    np.testing.assert_allclose(c.position(math.pi * R), [-R, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.gradient(0.0), [0.0, 1.0], atol=1e-12)
    assert c.closed and c.period == pytest.approx(2 * math.pi * R) and c.dim == 2


@pytest.mark.parametrize("phase_rad", [0.0, 2 * math.pi / 3, -2 * math.pi / 3, math.pi])
def test_circle_is_eq_28_with_phase(phase_rad):
    R = 25.0
    c = Circle(R, phase_rad=phase_rad)
    for g in np.linspace(-100.0, 300.0, 41):
        expected = R * np.array([math.cos(g / R + phase_rad), math.sin(g / R + phase_rad)])
        np.testing.assert_allclose(c.position(g), expected, atol=1e-12)
        assert np.linalg.norm(c.gradient(g)) == pytest.approx(1.0, abs=1e-14)


def test_circle_goes_clockwise_seen_from_above_in_ned():
    c = Circle(10.0)
    # yaw of the tangent (0 = north, positive towards east) increases with gamma
    yaw = [math.atan2(*c.gradient(g)[::-1]) for g in (0.0, 1.0, 2.0)]
    assert yaw[0] < yaw[1] < yaw[2]
    p, dp = c.evaluate(0.0)
    assert p[0] * dp[1] - p[1] * dp[0] > 0.0  # z (down) component of p x dp


def test_circle_center_and_depth():
    c = Circle(10.0, phase_rad=math.pi / 2, center_m=(3.0, -4.0), depth_m=7.5)
    assert c.dim == 3
    np.testing.assert_allclose(c.position(0.0), [3.0, 6.0, 7.5], atol=1e-12)
    np.testing.assert_allclose(c.gradient(0.0), [-1.0, 0.0, 0.0], atol=1e-12)
    assert c.max_radius() == pytest.approx(math.hypot(5.0 + 10.0, 7.5))
    assert c.min_gradient_norm() == 1.0


# ---------------------------------------------------------------------------
# Closed paths: periodicity and wrapping


@pytest.mark.parametrize("name", CLOSED)
def test_closed_paths_are_periodic(name):
    path = PATHS[name]()
    assert path.closed and path.period > 0
    for g in np.linspace(-50.0, 50.0, 23):
        for k in (-2, 1, 3):
            np.testing.assert_allclose(path.position(g + k * path.period), path.position(g), atol=1e-9)
            np.testing.assert_allclose(path.gradient(g + k * path.period), path.gradient(g), atol=1e-7)


def test_wrap_difference_closed():
    c = Circle(10.0)
    P = c.period
    assert c.wrap_difference(0.0) == 0.0
    assert c.wrap_difference(0.25 * P) == pytest.approx(0.25 * P)
    assert c.wrap_difference(0.75 * P) == pytest.approx(-0.25 * P)
    assert c.wrap_difference(-0.75 * P) == pytest.approx(0.25 * P)
    assert c.wrap_difference(3.1 * P) == pytest.approx(0.1 * P)
    assert c.wrap_difference(0.5 * P) == pytest.approx(-0.5 * P)  # [-P/2, P/2)
    rng = np.random.default_rng(RNG_SEED)
    for d in rng.uniform(-10 * P, 10 * P, 200):
        w = c.wrap_difference(d)
        assert -P / 2 <= w < P / 2
        assert (d - w) / P == pytest.approx(round((d - w) / P), abs=1e-9)


@pytest.mark.parametrize("name", ["line", "waypoints_open", "helix"])
def test_wrap_difference_open_is_identity(name):
    path = PATHS[name]()
    assert path.period is None and not path.closed
    for d in (-1234.5, -0.1, 0.0, 7.0, 1e6):
        assert path.wrap_difference(d) == d


# ---------------------------------------------------------------------------
# Ellipse and lemniscate: gamma is (numerically) arc length


ARC_LENGTH_BAND = 1e-4  # | |grad| - 1 | for the arc-length re-parameterised curves


@pytest.mark.parametrize(
    "path",
    [Ellipse(40.0, 20.0), Ellipse(50.0, 50.0), Ellipse(100.0, 1.0), Lemniscate(40.0), Lemniscate(0.5)],
    ids=["ellipse_2to1", "ellipse_round", "ellipse_100to1", "lemniscate_40", "lemniscate_small"],
)
def test_near_arc_length_parameterisation(path):
    norms = [np.linalg.norm(path.gradient(g)) for g in np.linspace(0.0, path.period, 20001)]
    assert max(abs(n - 1.0) for n in norms) < ARC_LENGTH_BAND


def test_ellipse_perimeter_and_shape():
    a, b = 40.0, 20.0
    e = Ellipse(a, b)
    assert e.period == pytest.approx(4 * a * ellipe(1 - (b / a) ** 2), rel=1e-12)
    np.testing.assert_allclose(e.position(0.0), [a, 0.0], atol=1e-9)
    np.testing.assert_allclose(e.position(e.period / 4), [0.0, b], atol=1e-6)  # quarter lap by symmetry
    np.testing.assert_allclose(e.position(e.period / 2), [-a, 0.0], atol=1e-6)
    assert e.max_radius() == pytest.approx(a)
    for g in np.linspace(0.0, e.period, 97):
        x, y = e.position(g)
        assert (x / a) ** 2 + (y / b) ** 2 == pytest.approx(1.0, abs=1e-12)


def test_ellipse_orientation_center_phase():
    e = Ellipse(40.0, 20.0, phase_rad=math.pi / 2, orientation_rad=math.pi / 2, center_m=(5.0, 6.0), depth_m=2.0)
    # a quarter lap in, on the (rotated) minor axis; major axis points east
    np.testing.assert_allclose(e.position(0.0), [5.0 - 20.0, 6.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(e.position(-e.period / 4), [5.0, 6.0 + 40.0, 2.0], atol=1e-6)
    assert e.gradient(1.0)[2] == 0.0


def test_phase_is_a_fraction_of_a_lap():
    base = Lemniscate(30.0)
    shifted = Lemniscate(30.0, phase_rad=2 * math.pi / 3)
    for g in (0.0, 10.0, 77.0):
        np.testing.assert_allclose(shifted.position(g), base.position(g + base.period / 3), atol=1e-9)


def test_lemniscate_length_and_shape():
    a = 40.0
    lem = Lemniscate(a)
    length, _ = quad(lambda t: a * math.hypot(math.cos(t), math.cos(2 * t)), 0.0, 2 * math.pi, epsabs=1e-12, limit=200)
    assert lem.period == pytest.approx(length, rel=1e-12)
    np.testing.assert_allclose(lem.position(0.0), [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(lem.position(lem.period / 2), [0.0, 0.0], atol=1e-6)  # crosses the centre twice
    assert lem.max_radius() == pytest.approx(a, rel=1e-6)
    for g in np.linspace(0.0, lem.period, 97):
        x, y = lem.position(g)
        assert y**2 * a**2 == pytest.approx(x**2 * (a**2 - x**2), abs=1e-6 * a**4)  # Gerono: a^2 y^2 = x^2 (a^2 - x^2)


# ---------------------------------------------------------------------------
# Line and helix


def test_line_heading_and_direction():
    line = Line([1.0, 2.0], heading_rad=math.pi / 2)  # east
    np.testing.assert_allclose(line.position(3.0), [1.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(line.gradient(-100.0), [0.0, 1.0], atol=1e-12)
    line3 = Line([0.0, 0.0, 1.0], direction=[3.0, 0.0, 4.0], gamma_span_m=(0.0, 10.0))
    assert line3.dim == 3
    np.testing.assert_allclose(line3.position(5.0), [3.0, 0.0, 5.0], atol=1e-12)
    assert line3.max_radius() == pytest.approx(np.linalg.norm([6.0, 0.0, 9.0]))
    assert Line([0.0, 0.0, 4.0], heading_rad=0.0).position(1.0).tolist() == [1.0, 0.0, 4.0]
    assert Line([0.0, 0.0], heading_rad=0.0).gamma_span_m == (0.0, 100.0)


def test_helix_climbs_per_turn_and_is_arc_length():
    R, climb = 10.0, 4.0
    h = Helix(R, climb, center_m=(0.0, 0.0, 1.0))
    turn_m = math.hypot(2 * math.pi * R, climb)
    np.testing.assert_allclose(h.position(0.0), [R, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(h.position(turn_m), [R, 0.0, 1.0 + climb], atol=1e-9)
    np.testing.assert_allclose(h.position(3 * turn_m), [R, 0.0, 1.0 + 3 * climb], atol=1e-9)
    for g in np.linspace(-50.0, 200.0, 51):
        assert np.linalg.norm(h.gradient(g)) == pytest.approx(1.0, abs=1e-14)
        assert h.gradient(g)[2] == pytest.approx(climb / turn_m)
    ascending = Helix(R, -climb)
    assert ascending.position(turn_m)[2] == pytest.approx(-climb)
    assert h.gamma_span_m == pytest.approx((0.0, turn_m))  # default: one turn
    assert h.max_radius() == pytest.approx(math.hypot(R, 1.0 + climb), rel=1e-6)


# ---------------------------------------------------------------------------
# Waypoint spline


@pytest.mark.parametrize("waypoints", [WAYPOINTS_2D, WAYPOINTS_3D])
@pytest.mark.parametrize("closed", [False, True])
def test_waypoint_path_passes_through_waypoints(waypoints, closed):
    path = WaypointPath(waypoints, closed=closed)
    pts = np.array(waypoints)
    knots = np.vstack([pts, pts[:1]]) if closed else pts
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(knots, axis=0), axis=1))))
    for s_k, p_k in zip(s, knots):
        np.testing.assert_allclose(path.position(s_k), p_k, atol=1e-9)
    if closed:
        assert path.period == pytest.approx(s[-1])


@pytest.mark.parametrize("closed", [False, True])
def test_waypoint_path_is_c1_across_knots_and_seam(closed):
    path = WaypointPath(WAYPOINTS_3D, closed=closed)
    pts = np.array(WAYPOINTS_3D + (WAYPOINTS_3D[:1] if closed else []))
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    eps = 1e-7
    for s_k in s[1:-1]:
        np.testing.assert_allclose(path.gradient(s_k - eps), path.gradient(s_k + eps), atol=1e-5)
    if closed:  # the seam gamma = 0 = period
        np.testing.assert_allclose(path.gradient(path.period - eps), path.gradient(eps), atol=1e-5)
        np.testing.assert_allclose(path.gradient(-eps), path.gradient(eps), atol=1e-5)
        np.testing.assert_allclose(path.position(path.period), path.position(0.0), atol=1e-9)


def test_waypoint_path_extends_linearly_beyond_its_ends():
    path = WaypointPath(WAYPOINTS_2D)
    end_m = float(np.sum(np.linalg.norm(np.diff(WAYPOINTS_2D, axis=0), axis=1)))
    p_end, g_end = path.evaluate(end_m)
    p_start, g_start = path.evaluate(0.0)
    for extra in (1e-9, 0.5, 10.0, 1e4):
        np.testing.assert_allclose(path.position(end_m + extra), p_end + extra * g_end, atol=1e-9 * (1 + extra))
        np.testing.assert_allclose(path.gradient(end_m + extra), g_end, atol=1e-9)
        np.testing.assert_allclose(path.position(-extra), p_start - extra * g_start, atol=1e-9 * (1 + extra))
        np.testing.assert_allclose(path.gradient(-extra), g_start, atol=1e-9)
    assert np.linalg.norm(g_end) > 0.5 and np.linalg.norm(g_start) > 0.5
    assert path.gamma_span_m == pytest.approx((0.0, end_m))


def test_two_waypoints_make_a_straight_segment():
    path = WaypointPath([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(path.position(2.5), [1.5, 2.0], atol=1e-12)
    np.testing.assert_allclose(path.gradient(10.0), [0.6, 0.8], atol=1e-12)


# ---------------------------------------------------------------------------
# Assumption 3.2 and parameter validation


def test_reversing_waypoints_violate_assumption_3_2():
    # x(s) peaks at the middle waypoint and y stays 0, so dp/dgamma = 0 there
    with pytest.raises(PathError, match=r"waypoints_m: violates Assumption 3.2"):
        WaypointPath([[0.0, 0.0], [10.0, 0.0], [0.0, 0.0]])


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: Circle(0.0), r"radius_m: must be > 0"),
        (lambda: Circle(-3.0), r"radius_m: must be > 0"),
        (lambda: Circle(float("nan")), r"radius_m: must be finite"),
        (lambda: Circle("25"), r"radius_m: must be a number"),
        (lambda: Circle(True), r"radius_m: must be a number"),
        (lambda: Circle(5.0, phase_rad=float("inf")), r"phase_rad: must be finite"),
        (lambda: Circle(5.0, center_m=(1.0, 2.0, 3.0)), r"center_m: must have 2 entries"),
        (lambda: Circle(5.0, depth_m=float("nan")), r"depth_m: must be finite"),
        (lambda: Ellipse(10.0, 20.0), r"semi_minor_m: must be <= semi_major_m"),
        (lambda: Ellipse(10.0, 0.0), r"semi_minor_m: must be > 0"),
        (lambda: Ellipse(10.0, 5.0, orientation_rad=float("nan")), r"orientation_rad: must be finite"),
        (lambda: Lemniscate(0.0), r"half_width_m: must be > 0"),
        (lambda: Line([0.0, 0.0]), r"heading_rad: give exactly one"),
        (lambda: Line([0.0, 0.0], heading_rad=0.0, direction=[1.0, 0.0]), r"heading_rad: give exactly one"),
        (lambda: Line([0.0, 0.0], direction=[0.0, 0.0]), r"direction: must be non-zero"),
        (lambda: Line([0.0, 0.0], direction=[1.0, 0.0, 0.0]), r"direction: must have 2 entries"),
        (lambda: Line([0.0], heading_rad=0.0), r"start_m: must have 2 or 3 entries"),
        (lambda: Line([0.0, 0.0], heading_rad=0.0, gamma_span_m=(5.0, 1.0)), r"gamma_span_m: .*min < max"),
        (lambda: Helix(0.0, 1.0), r"radius_m: must be > 0"),
        (lambda: Helix(5.0, float("inf")), r"climb_per_turn_m: must be finite"),
        (lambda: WaypointPath([[0.0, 0.0]]), r"waypoints_m: must be >= 2 points"),
        (lambda: WaypointPath([[0.0, 0.0], [1.0, 1.0]], closed=True), r"waypoints_m: must be >= 3 points"),
        (lambda: WaypointPath([[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]]), r"waypoints_m: must be >= 2 points of 2 or 3"),
        (lambda: WaypointPath([[0.0, 0.0], [1.0, float("nan")]]), r"waypoints_m: coordinates must be finite"),
        (lambda: WaypointPath([[0.0, 0.0], [5.0, 5.0], [5.0, 5.0]]), r"waypoints_m: waypoint \[2\] repeats waypoint \[1\]"),
        (lambda: WaypointPath([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 0.0]], closed=True),
         r"waypoint \[0\] repeats waypoint \[3\].*joins the last waypoint to the first"),
        (lambda: WaypointPath([[0.0, 0.0], [5.0, 0.0]], closed="yes"), r"closed: must be true or false"),
    ],
)
def test_bad_parameters_raise_path_error_naming_the_field(build, match):
    with pytest.raises(PathError, match=match):
        build()


# ---------------------------------------------------------------------------
# path_from_config


@pytest.mark.parametrize(
    "spec, cls, dim",
    [
        ({"type": "circle", "radius_m": 25, "phase_rad": 2.0944}, Circle, 2),
        ({"type": "circle", "radius_m": 25, "phase_deg": 120, "depth_m": 5}, Circle, 3),
        ({"type": "ellipse", "semi_major_m": 40, "semi_minor_m": 20}, Ellipse, 2),
        ({"type": "ellipse", "semi_major_m": 40, "semi_minor_m": 20, "orientation_deg": 45, "center_m": [1, 2]}, Ellipse, 2),
        ({"type": "lemniscate", "half_width_m": 40}, Lemniscate, 2),
        ({"type": "lemniscate", "half_width_m": 40, "phase_deg": -90, "depth_m": 2.5}, Lemniscate, 3),
        ({"type": "line", "start_m": [0, 0], "heading_deg": 90}, Line, 2),
        ({"type": "line", "start_m": [0, 0, 1], "direction": [1, 1, 0], "gamma_span_m": [0, 50]}, Line, 3),
        ({"type": "waypoints", "waypoints_m": [[0, 0], [10, 5], [20, 0]], "closed": False}, WaypointPath, 2),
        ({"type": "waypoints", "waypoints_m": [[0, 0, 1], [10, 5, 2], [20, 0, 1]], "closed": True}, WaypointPath, 3),
        ({"type": "helix", "radius_m": 10, "climb_per_turn_m": -2, "phase_deg": 30}, Helix, 3),
    ],
)
def test_path_from_config_builds_every_type(spec, cls, dim):
    path = path_from_config(spec)
    assert type(path) is cls and path.dim == dim


def test_path_from_config_degrees_equal_radians():
    a = path_from_config({"type": "circle", "radius_m": 25, "phase_deg": 120})
    b = Circle(25.0, phase_rad=2 * math.pi / 3)
    np.testing.assert_allclose(a.position(3.0), b.position(3.0), atol=1e-12)
    line = path_from_config({"type": "line", "start_m": [0, 0], "heading_deg": 90})
    np.testing.assert_allclose(line.gradient(0.0), [0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize(
    "spec, match",
    [
        ({"type": "circle", "radius": 25}, r"^path\.radius: unknown key .*did you mean radius_m\?"),
        ({"type": "circle", "radius_m": 25, "phase_rad": 1, "phase_deg": 60}, r"^path\.phase_deg: give phase_rad or phase_deg, not both"),
        ({"type": "circle"}, r"^path\.radius_m: missing"),
        ({"type": "circle", "radius_m": 0}, r"^path\.radius_m: must be > 0"),
        ({"type": "circle", "radius_m": 25, "phase_deg": "north"}, r"^path\.phase_deg: must be a number"),
        ({"type": "cirle", "radius_m": 25}, r"^path\.type: unknown path type 'cirle'.*did you mean 'circle'\?"),
        ({"radius_m": 25}, r"^path\.type: missing"),
        ({"type": "ellipse", "semi_major_m": 10, "semi_minor_m": 20}, r"^path\.semi_minor_m: must be <="),
        ({"type": "line", "start_m": [0, 0]}, r"^path\.heading_rad: give exactly one"),
        ({"type": "waypoints", "waypoints_m": [[0, 0], [0, 0]]}, r"^path\.waypoints_m: waypoint \[1\] repeats"),
        ({"type": "waypoints", "waypoints_m": [[0, 0], [10, 0], [0, 0]]}, r"^path\.waypoints_m: violates Assumption 3.2"),
        ({"type": "helix", "radius_m": 10}, r"^path\.climb_per_turn_m: missing"),
        ({"type": "helix", "radius_m": 10, "climb_per_turn_m": 1, "depth_m": 3}, r"^path\.depth_m: unknown key"),
    ],
)
def test_path_from_config_rejects_bad_specs_naming_the_field(spec, match):
    with pytest.raises(PathError, match=match):
        path_from_config(spec)


def test_path_from_config_uses_where_and_project_errors():
    with pytest.raises(ConfigError, match=r"^vehicles\[1\]\.path\.radius_m: must be > 0"):
        path_from_config({"type": "circle", "radius_m": -1}, where="vehicles[1].path")
    with pytest.raises(PathError, match=r"^path: must be a table"):
        path_from_config([("type", "circle")])
