"""Geometric paths p_d^t(gamma) in the target frame, with their gradients.

A path is fixed in the frame {T} of the moving target (NED axes: x north,
y east, z down) and is parameterised by the path variable gamma (metres).
Every path returns its position p_d^t(gamma) and its gradient
nabla p_d^t = d p_d^t / d gamma, the two quantities the law (10)/(17), the
error correction (21) and the rotation correction (23) use.

Assumption 3.2 (the gradient never vanishes) is checked when a path is
built; a violation raises :class:`~mpf_outer.errors.PathError`.

Parameterisations (all gamma in metres, all near arc length, |grad| ~ 1):

- :class:`Circle`: exactly eq. (28), p = R [cos(gamma/R + phi), sin(gamma/R + phi)];
  arc length, closed, period 2 pi R.
- :class:`Ellipse`, :class:`Lemniscate`: a closed curve q(theta) re-parameterised
  numerically by arc length (theta(s) is a periodic cubic spline), period = length.
- :class:`Line`, :class:`Helix`: arc length, open.
- :class:`WaypointPath`: C2 cubic spline through the waypoints, parameterised by
  cumulative chord length; open paths continue as straight lines past their ends.

Every constructor error message starts with the name of the offending argument
(``"radius_m: must be > 0, got 0"``); :func:`path_from_config` prefixes it with
where the path sits in the config (``"path.radius_m: ..."``).
"""

from __future__ import annotations

import difflib
import math
from abc import ABC, abstractmethod
from bisect import bisect_right
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from mpf_outer.errors import PathError
from mpf_outer.geometry import TWO_PI

# Samples per period (or per sampled span of an open path) for the Assumption 3.2
# check, max_radius() and min_gradient_norm().
_SAMPLES = 2000
# Assumption 3.2 is taken as violated when min |grad| < this fraction of max |grad|:
# (23) divides by |grad|^2, so a nearly vanishing gradient is as bad as a zero one.
_MIN_GRADIENT_RATIO = 1e-2
# Consecutive waypoints closer than this are duplicates.
_MIN_CHORD_M = 1e-6


# ---------------------------------------------------------------------------
# Validation helpers: each names the field and the reason.


def _number(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PathError(f"{field}: must be a number, got {type(value).__name__} {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise PathError(f"{field}: must be finite, got {x}")
    return x


def _positive(field: str, value: Any) -> float:
    x = _number(field, value)
    if x <= 0.0:
        raise PathError(f"{field}: must be > 0, got {x:g}")
    return x


def _vector(field: str, value: Any, sizes: tuple[int, ...]) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise PathError(f"{field}: must be a list of numbers, got {value!r}") from None
    if v.ndim != 1 or v.size not in sizes:
        want = " or ".join(str(n) for n in sizes)
        raise PathError(f"{field}: must have {want} entries, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise PathError(f"{field}: entries must be finite, got {v.tolist()}")
    return v


def _span(field: str, value: Any) -> tuple[float, float]:
    v = _vector(field, value, (2,))
    if not v[0] < v[1]:
        raise PathError(f"{field}: must be [gamma_min_m, gamma_max_m] with min < max, got {v.tolist()}")
    return float(v[0]), float(v[1])


def _depth(value: Any) -> float | None:
    return None if value is None else _number("depth_m", value)


# ---------------------------------------------------------------------------


class Path(ABC):
    """A path p_d^t(gamma) in the target frame, with gradient nabla p_d^t.

    Subclasses set ``dim``, ``closed``, ``period`` (and ``_gamma_span_m`` if open)
    and implement :meth:`evaluate`, then call :meth:`_finish` to check
    Assumption 3.2 and record the sampled bounds used by the gain design (12)
    and the bound on (23).
    """

    dim: int
    closed: bool
    period: float | None
    _max_radius_m: float
    _min_gradient_norm: float

    @abstractmethod
    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """(p_d^t(gamma), nabla p_d^t(gamma)), each a new array of shape (dim,)."""

    def position(self, gamma: float) -> np.ndarray:
        """p_d^t(gamma), shape (dim,)."""
        return self.evaluate(gamma)[0]

    def evaluate_planar(self, gamma: float) -> tuple[float, float, float, float]:
        """:meth:`evaluate` of a planar path as four floats ``(p_x, p_y, grad_x, grad_y)``, the same
        numbers (the planar control step's form; a path may override it to skip the arrays)."""
        p, g = self.evaluate(gamma)
        px, py = p.tolist()
        gx, gy = g.tolist()
        return px, py, gx, gy

    def gradient(self, gamma: float) -> np.ndarray:
        """nabla p_d^t(gamma) = d p_d^t / d gamma, shape (dim,)."""
        return self.evaluate(gamma)[1]

    def wrap_difference(self, dgamma: float) -> float:
        """A difference of path variables, wrapped into [-period/2, period/2) if closed."""
        if self.period is None:
            return float(dgamma)
        half = 0.5 * self.period
        return (dgamma + half) % self.period - half

    def max_radius(self) -> float:
        """max_gamma |p_d^t(gamma)| (m), over one period or the sampled span if open."""
        return self._max_radius_m

    def min_gradient_norm(self) -> float:
        """min_gamma |nabla p_d^t(gamma)| (Assumption 3.2), sampled like max_radius."""
        return self._min_gradient_norm

    @property
    def gamma_span_m(self) -> tuple[float, float]:
        """The gamma range max_radius() and min_gradient_norm() cover: one period if closed."""
        return (0.0, self.period) if self.period is not None else self._gamma_span_m

    def _sample_gammas(self) -> np.ndarray:
        return np.linspace(*self.gamma_span_m, _SAMPLES, endpoint=not self.closed)

    def _finish(self, shape_field: str) -> None:
        """Sample the path, check Assumption 3.2 and store the bounds."""
        gammas = self._sample_gammas()
        radii = np.empty(gammas.size)
        grad_norms = np.empty(gammas.size)
        for k, g in enumerate(gammas):
            p, dp = self.evaluate(float(g))
            radii[k] = math.sqrt(float(p @ p))
            grad_norms[k] = math.sqrt(float(dp @ dp))
        k_min = int(np.argmin(grad_norms))
        if not grad_norms[k_min] > _MIN_GRADIENT_RATIO * float(np.max(grad_norms)):  # also catches 0 and NaN
            raise PathError(
                f"{shape_field}: violates Assumption 3.2 (non-vanishing gradient): "
                f"|dp/dgamma| = {grad_norms[k_min]:.3g} at gamma = {gammas[k_min]:.6g} m, "
                f"less than {_MIN_GRADIENT_RATIO:g} of its maximum {np.max(grad_norms):.3g}"
            )
        self._max_radius_m = float(np.max(radii))
        self._min_gradient_norm = float(grad_norms[k_min])

    def _embed(self, xy: tuple[float, float], dxy: tuple[float, float], depth_m: float | None):
        """Planar (north, east) position and gradient, lifted to z = depth_m when given."""
        if depth_m is None:
            return np.array(xy), np.array(dxy)
        return np.array((xy[0], xy[1], depth_m)), np.array((dxy[0], dxy[1], 0.0))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._params.items())
        return f"{type(self).__name__}({args})"


class Circle(Path):
    """The circle of eq. (28): p = c + R [cos(gamma/R + phi), sin(gamma/R + phi)].

    Arc-length parameterised (|grad| = 1), closed with period 2 pi R. In NED,
    increasing gamma goes north -> east, i.e. clockwise seen from above.
    With ``depth_m`` the circle is 3D at constant z = depth_m (gradient z = 0).
    """

    def __init__(
        self,
        radius_m: float,
        phase_rad: float = 0.0,
        center_m=(0.0, 0.0),
        depth_m: float | None = None,
    ) -> None:
        self._radius_m = _positive("radius_m", radius_m)
        self._phase_rad = _number("phase_rad", phase_rad)
        self._cn_m, self._ce_m = (float(c) for c in _vector("center_m", center_m, (2,)))
        self._depth_m = _depth(depth_m)
        self._inv_radius = 1.0 / self._radius_m
        self._params = dict(radius_m=self._radius_m, phase_rad=self._phase_rad,
                            center_m=(self._cn_m, self._ce_m), depth_m=self._depth_m)
        self.dim = 2 if self._depth_m is None else 3
        self.closed = True
        self.period = TWO_PI * self._radius_m
        # Closed forms instead of samples: |c| + R (with the depth), and |grad| = 1.
        rho_m = math.hypot(self._cn_m, self._ce_m) + self._radius_m
        self._max_radius_m = math.hypot(rho_m, self._depth_m or 0.0)
        self._min_gradient_norm = 1.0

    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        angle = gamma * self._inv_radius + self._phase_rad  # (28)
        c, s = math.cos(angle), math.sin(angle)
        r = self._radius_m
        if self._depth_m is None:
            return np.array((self._cn_m + r * c, self._ce_m + r * s)), np.array((-s, c))
        return (np.array((self._cn_m + r * c, self._ce_m + r * s, self._depth_m)),
                np.array((-s, c, 0.0)))

    def evaluate_planar(self, gamma: float) -> tuple[float, float, float, float]:
        if self._depth_m is not None:
            raise ValueError("evaluate_planar: this circle is 3D (depth_m is set)")
        angle = gamma * self._inv_radius + self._phase_rad  # (28), as evaluate
        c, s = math.cos(angle), math.sin(angle)
        r = self._radius_m
        return self._cn_m + r * c, self._ce_m + r * s, -s, c


class _ArcLengthCurve(Path):
    """A closed planar curve q(theta), theta in [0, 2 pi), re-parameterised by arc length.

    The arc length s(theta_k) at knots uniform in theta is integrated with
    8-point Gauss-Legendre per knot interval; the total is the period L. The
    inverse theta(s) = 2 pi s / L + r(s) uses a periodic cubic spline for the
    residual r, so p(gamma) = c + Rot(orientation) q(theta(s)) with
    s = (gamma + phase / (2 pi) L) mod L, and grad = Rot q'(theta) theta'(s),
    the exact derivative of that composition, with |grad| = 1 up to the spline
    error: 512 knots, doubled up to 8192 until | |grad| - 1 | < 1e-5 at the
    knot midpoints (met by the lemniscate and by ellipses with a/b up to
    ~100; flatter ones keep exact positions and gradients but only roughly
    arc length, still checked against Assumption 3.2). ``phase_rad`` shifts
    along the path by a fraction phase / (2 pi) of a lap, as phi does for the
    circle in (28).
    """

    _KNOTS = (512, 1024, 2048, 4096, 8192)  # tried in turn until |grad| is within tolerance
    _ARC_LENGTH_TOL = 1e-5

    @abstractmethod
    def _shape(self, theta: float) -> tuple[float, float, float, float]:
        """(x, y, dx/dtheta, dy/dtheta) of the unrotated curve, scalar math."""

    @abstractmethod
    def _speed(self, theta: np.ndarray) -> np.ndarray:
        """|q'(theta)|, vectorised."""

    def _build(self, phase_rad, orientation_rad, center_m, depth_m, shape_field: str) -> None:
        phase_rad = _number("phase_rad", phase_rad)
        orientation_rad = _number("orientation_rad", orientation_rad)
        self._cn_m, self._ce_m = (float(c) for c in _vector("center_m", center_m, (2,)))
        self._depth_m = _depth(depth_m)
        self._cos_o, self._sin_o = math.cos(orientation_rad), math.sin(orientation_rad)

        for n_knots in self._KNOTS:
            s_k, spline = self._arc_length_spline(n_knots)
            if self._arc_length_error(s_k, spline) < self._ARC_LENGTH_TOL:
                break
        length_m = float(s_k[-1])
        self._knots_m = s_k[:-1].tolist()
        self._coef = [tuple(float(c) for c in spline.c[:, k]) for k in range(s_k.size - 1)]
        self._theta_per_m = TWO_PI / length_m
        self._phase_offset_m = phase_rad / TWO_PI * length_m

        self.dim = 2 if self._depth_m is None else 3
        self.closed = True
        self.period = length_m
        self._params.update(phase_rad=phase_rad, orientation_rad=orientation_rad,
                            center_m=(self._cn_m, self._ce_m), depth_m=self._depth_m)
        self._finish(shape_field)

    def _arc_length_spline(self, n_knots: int) -> tuple[np.ndarray, CubicSpline]:
        """Knots s(theta_k) and the periodic spline of r(s) = theta(s) - 2 pi s / L."""
        step_rad = TWO_PI / n_knots
        theta_k = np.linspace(0.0, TWO_PI, n_knots + 1)
        nodes, weights = np.polynomial.legendre.leggauss(8)
        mid = 0.5 * (theta_k[:-1] + theta_k[1:])
        seg_m = 0.5 * step_rad * (self._speed(mid[:, None] + 0.5 * step_rad * nodes) @ weights)
        s_k = np.concatenate(([0.0], np.cumsum(seg_m)))
        residual = theta_k - TWO_PI * s_k / s_k[-1]
        residual[0] = residual[-1] = 0.0
        return s_k, CubicSpline(s_k, residual, bc_type="periodic")

    def _arc_length_error(self, s_k: np.ndarray, spline: CubicSpline) -> float:
        """max | |grad| - 1 | at the knot-interval midpoints."""
        s_mid = 0.5 * (s_k[:-1] + s_k[1:])
        slope = TWO_PI / s_k[-1]
        theta = slope * s_mid + spline(s_mid)
        return float(np.max(np.abs(self._speed(theta) * (slope + spline(s_mid, 1)) - 1.0)))

    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        s_m = (gamma + self._phase_offset_m) % self.period
        k = bisect_right(self._knots_m, s_m) - 1
        c3, c2, c1, c0 = self._coef[k]
        ds = s_m - self._knots_m[k]
        theta = self._theta_per_m * s_m + ((c3 * ds + c2) * ds + c1) * ds + c0
        dtheta_dm = self._theta_per_m + (3.0 * c3 * ds + 2.0 * c2) * ds + c1
        x, y, dx, dy = self._shape(theta)
        dx *= dtheta_dm
        dy *= dtheta_dm
        co, so = self._cos_o, self._sin_o
        return self._embed(
            (self._cn_m + co * x - so * y, self._ce_m + so * x + co * y),
            (co * dx - so * dy, so * dx + co * dy),
            self._depth_m,
        )


class Ellipse(_ArcLengthCurve):
    """Ellipse q(theta) = [a cos theta, b sin theta], major axis along ``orientation_rad``.

    ``orientation_rad`` is a yaw (0 = major axis north, pi/2 = east); theta = 0 is
    the end of the major axis. Re-parameterised by arc length (see
    :class:`_ArcLengthCurve`); closed, period = perimeter 4 a E(1 - b^2/a^2).
    """

    def __init__(
        self,
        semi_major_m: float,
        semi_minor_m: float,
        phase_rad: float = 0.0,
        orientation_rad: float = 0.0,
        center_m=(0.0, 0.0),
        depth_m: float | None = None,
    ) -> None:
        self._a_m = _positive("semi_major_m", semi_major_m)
        self._b_m = _positive("semi_minor_m", semi_minor_m)
        if self._b_m > self._a_m:
            raise PathError(
                f"semi_minor_m: must be <= semi_major_m ({self._a_m:g}), got {self._b_m:g}; "
                "use orientation_rad to turn the ellipse"
            )
        self._params = dict(semi_major_m=self._a_m, semi_minor_m=self._b_m)
        self._build(phase_rad, orientation_rad, center_m, depth_m, "semi_minor_m")

    def _shape(self, theta):
        c, s = math.cos(theta), math.sin(theta)
        return self._a_m * c, self._b_m * s, -self._a_m * s, self._b_m * c

    def _speed(self, theta):
        return np.hypot(self._a_m * np.sin(theta), self._b_m * np.cos(theta))


class Lemniscate(_ArcLengthCurve):
    """Figure-eight of Gerono, q(t) = a [sin t, sin t cos t], long axis along ``orientation_rad``.

    It spans [-a, a] along its long axis and [-a/2, a/2] across; t = 0 is the
    centre crossing, heading 45 degrees off the long axis. |q'(t)| =
    a sqrt(cos^2 t + cos^2 2t) >= a sqrt(7/16) > 0. Re-parameterised by arc
    length (see :class:`_ArcLengthCurve`); closed, period = its length ~ 6.10 a.
    """

    def __init__(
        self,
        half_width_m: float,
        phase_rad: float = 0.0,
        orientation_rad: float = 0.0,
        center_m=(0.0, 0.0),
        depth_m: float | None = None,
    ) -> None:
        self._a_m = _positive("half_width_m", half_width_m)
        self._params = dict(half_width_m=self._a_m)
        self._build(phase_rad, orientation_rad, center_m, depth_m, "half_width_m")

    def _shape(self, theta):
        a, s, c = self._a_m, math.sin(theta), math.cos(theta)
        return a * s, a * s * c, a * c, a * (c * c - s * s)

    def _speed(self, theta):
        return self._a_m * np.hypot(np.cos(theta), np.cos(2.0 * theta))


class Line(Path):
    """Straight open line p = start + gamma u, |u| = 1 (arc length).

    Give exactly one of ``heading_rad`` (a yaw: 0 = north, pi/2 = east; a
    horizontal line, 3D if ``start_m`` has 3 entries) or ``direction`` (any
    non-zero vector with as many entries as ``start_m``; normalised).
    ``gamma_span_m`` is the range of gamma over which :meth:`max_radius` is
    taken (the line itself is unbounded); the default (0, 100) m is ours.
    """

    def __init__(
        self,
        start_m,
        heading_rad: float | None = None,
        direction=None,
        gamma_span_m=(0.0, 100.0),
    ) -> None:
        start = _vector("start_m", start_m, (2, 3))
        if (heading_rad is None) == (direction is None):
            raise PathError("heading_rad: give exactly one of heading_rad and direction")
        if heading_rad is not None:
            h = _number("heading_rad", heading_rad)
            u = np.array([math.cos(h), math.sin(h), 0.0][: start.size])
        else:
            u = _vector("direction", direction, (start.size,))
            norm = float(np.linalg.norm(u))
            if norm < 1e-12:
                raise PathError(f"direction: must be non-zero (Assumption 3.2), got {u.tolist()}")
            u = u / norm
        self._start_m, self._u = start, u
        self._gamma_span_m = _span("gamma_span_m", gamma_span_m)
        self._params = dict(start_m=start.tolist(), direction=u.tolist(), gamma_span_m=self._gamma_span_m)
        self.dim = start.size
        self.closed = False
        self.period = None
        self._finish("direction")

    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        return self._start_m + gamma * self._u, self._u.copy()


class Helix(Path):
    """3D open helix about the down axis, arc-length parameterised.

    With L = sqrt((2 pi R)^2 + h^2) the length of one turn and h = climb_per_turn_m,
    theta = 2 pi gamma / L + phi and
    p = c + [R cos theta, R sin theta, h gamma / L], so |grad| = 1 and z (down)
    changes by h per turn (h < 0 ascends). The horizontal motion is clockwise
    seen from above, as for the circle (28). ``gamma_span_m`` (default: one
    turn, ours) is the range :meth:`max_radius` samples.
    """

    def __init__(
        self,
        radius_m: float,
        climb_per_turn_m: float,
        phase_rad: float = 0.0,
        center_m=(0.0, 0.0, 0.0),
        gamma_span_m=None,
    ) -> None:
        self._radius_m = _positive("radius_m", radius_m)
        self._climb_per_turn_m = _number("climb_per_turn_m", climb_per_turn_m)
        self._phase_rad = _number("phase_rad", phase_rad)
        center = _vector("center_m", center_m, (2, 3))
        self._center_m = np.append(center, 0.0) if center.size == 2 else center
        turn_m = math.hypot(TWO_PI * self._radius_m, self._climb_per_turn_m)
        self._rad_per_m = TWO_PI / turn_m
        self._climb_per_m = self._climb_per_turn_m / turn_m
        self._gamma_span_m = (0.0, turn_m) if gamma_span_m is None else _span("gamma_span_m", gamma_span_m)
        self._params = dict(radius_m=self._radius_m, climb_per_turn_m=self._climb_per_turn_m,
                            phase_rad=self._phase_rad, center_m=self._center_m.tolist(),
                            gamma_span_m=self._gamma_span_m)
        self.dim = 3
        self.closed = False
        self.period = None
        self._finish("radius_m")

    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        theta = self._rad_per_m * gamma + self._phase_rad
        c, s = math.cos(theta), math.sin(theta)
        r, w = self._radius_m, self._rad_per_m
        cn, ce, cd = self._center_m
        return (np.array((cn + r * c, ce + r * s, cd + self._climb_per_m * gamma)),
                np.array((-r * w * s, r * w * c, self._climb_per_m)))


class WaypointPath(Path):
    """C2 cubic spline through waypoints, parameterised by cumulative chord length.

    gamma = 0 at the first waypoint and gamma = s_k (sum of the chords so far)
    at waypoint k, so |grad| ~ 1. Open paths use natural end conditions and,
    beyond [0, s_end], continue along the end tangent as straight lines
    (C2 there, since the natural spline has zero curvature at its ends).
    Closed paths join the last waypoint back to the first with a periodic
    spline; period = the closed chord length. 2D or 3D from the waypoints.
    """

    def __init__(self, waypoints_m, closed: bool = False) -> None:
        if not isinstance(closed, bool):
            raise PathError(f"closed: must be true or false, got {closed!r}")
        try:
            pts = np.asarray(waypoints_m, dtype=float)
        except (TypeError, ValueError):
            raise PathError(
                f"waypoints_m: must be a list of [north, east(, down)] points, got {waypoints_m!r}"
            ) from None
        n_min = 3 if closed else 2
        if pts.ndim != 2 or pts.shape[1] not in (2, 3) or pts.shape[0] < n_min:
            raise PathError(
                f"waypoints_m: must be >= {n_min} points of 2 or 3 coordinates "
                f"({'closed' if closed else 'open'} path), got shape {pts.shape}"
            )
        if not np.all(np.isfinite(pts)):
            raise PathError("waypoints_m: coordinates must be finite")
        knots = np.vstack([pts, pts[:1]]) if closed else pts
        chords_m = np.linalg.norm(np.diff(knots, axis=0), axis=1)
        for k, chord in enumerate(chords_m):
            if chord < _MIN_CHORD_M:
                j = (k + 1) % len(pts)
                hint = "; a closed path joins the last waypoint to the first itself" if closed and j == 0 else ""
                raise PathError(f"waypoints_m: waypoint [{j}] repeats waypoint [{k}] {pts[k].tolist()}{hint}")
        s_m = np.concatenate(([0.0], np.cumsum(chords_m)))
        self._spline = CubicSpline(s_m, knots, bc_type="periodic" if closed else "natural")
        self._dspline = self._spline.derivative()
        self._s_end_m = float(s_m[-1])
        self._gamma_span_m = (0.0, self._s_end_m)
        self._knots_m = s_m
        self._params = dict(waypoints_m=pts.tolist(), closed=closed)
        self.dim = pts.shape[1]
        self.closed = closed
        self.period = self._s_end_m if closed else None
        if not closed:
            self._p_ends = (self._spline(0.0), self._spline(self._s_end_m))
            self._g_ends = (self._dspline(0.0), self._dspline(self._s_end_m))
        self._finish("waypoints_m")

    def evaluate(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        if self.closed:
            s = gamma % self._s_end_m
        elif gamma < 0.0:
            return self._p_ends[0] + gamma * self._g_ends[0], self._g_ends[0].copy()
        elif gamma > self._s_end_m:
            return self._p_ends[1] + (gamma - self._s_end_m) * self._g_ends[1], self._g_ends[1].copy()
        else:
            s = gamma
        return self._spline(s), self._dspline(s)

    def _sample_gammas(self) -> np.ndarray:
        return np.union1d(super()._sample_gammas(), self._knots_m[:-1] if self.closed else self._knots_m)


# ---------------------------------------------------------------------------
# Config: {"type": "circle", "radius_m": 25, "phase_deg": 120, ...}

# type -> (class, required keys, optional keys, angles given as <name>_rad or <name>_deg)
_CONFIG_TYPES: dict[str, tuple[type[Path], tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "circle": (Circle, ("radius_m",), ("center_m", "depth_m"), ("phase",)),
    "ellipse": (Ellipse, ("semi_major_m", "semi_minor_m"), ("center_m", "depth_m"), ("phase", "orientation")),
    "lemniscate": (Lemniscate, ("half_width_m",), ("center_m", "depth_m"), ("phase", "orientation")),
    "line": (Line, ("start_m",), ("direction", "gamma_span_m"), ("heading",)),
    "waypoints": (WaypointPath, ("waypoints_m",), ("closed",), ()),
    "helix": (Helix, ("radius_m", "climb_per_turn_m"), ("center_m", "gamma_span_m"), ("phase",)),
}


def path_from_config(spec: Mapping[str, Any], *, where: str = "path") -> Path:
    """Build a path from a TOML-style table with a ``type`` key.

    Types and keys (SI units; every angle may be given as ``<name>_rad`` or
    ``<name>_deg``, not both):

    - ``circle``: radius_m; phase, center_m, depth_m
    - ``ellipse``: semi_major_m, semi_minor_m; phase, orientation, center_m, depth_m
    - ``lemniscate``: half_width_m; phase, orientation, center_m, depth_m
    - ``line``: start_m and heading or direction; gamma_span_m
    - ``waypoints``: waypoints_m; closed
    - ``helix``: radius_m, climb_per_turn_m; phase, center_m, gamma_span_m

    Errors are :class:`PathError` naming ``f"{where}.{field}"``.
    """
    if not isinstance(spec, Mapping):
        raise PathError(f"{where}: must be a table with a 'type' key, got {type(spec).__name__}")
    if "type" not in spec:
        raise PathError(f"{where}.type: missing; expected one of {', '.join(_CONFIG_TYPES)}")
    kind = spec["type"]
    if kind not in _CONFIG_TYPES:
        close = difflib.get_close_matches(str(kind), _CONFIG_TYPES, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise PathError(f"{where}.type: unknown path type {kind!r}, expected one of {', '.join(_CONFIG_TYPES)}{hint}")
    cls, required, optional, angles = _CONFIG_TYPES[kind]

    known = {"type", *required, *optional, *(f"{a}_{u}" for a in angles for u in ("rad", "deg"))}
    for key in spec:
        if key not in known:
            close = difflib.get_close_matches(str(key), sorted(known - {"type"}), n=1)
            hint = f"; did you mean {close[0]}?" if close else f"; {kind} takes {', '.join(sorted(known - {'type'}))}"
            raise PathError(f"{where}.{key}: unknown key for a {kind} path{hint}")
    for key in required:
        if key not in spec:
            raise PathError(f"{where}.{key}: missing (required for a {kind} path)")

    kwargs = {key: spec[key] for key in (*required, *optional) if key in spec}
    for angle in angles:
        rad, deg = f"{angle}_rad", f"{angle}_deg"
        if rad in spec and deg in spec:
            raise PathError(f"{where}.{deg}: give {rad} or {deg}, not both")
        if rad in spec:
            kwargs[rad] = spec[rad]
        elif deg in spec:
            kwargs[rad] = math.radians(_number(f"{where}.{deg}", spec[deg]))
    try:
        return cls(**kwargs)
    except PathError as e:
        raise PathError(f"{where}.{e}") from e
