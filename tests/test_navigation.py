"""A vehicle's own navigation (sitl.navigation, issue 12 item 1): the error model's statistics
recovered from a long sample, the delay in the solution and in the SITL's telemetry, the fleet
file's [navigation] and its per-vehicle overrides, and the simulation's controllers on it."""

import math

import numpy as np
import pytest

from fleet.metrics import compute_metrics
from fleet.scenario import load_scenario
from fleet.sim import simulate
from mpf_outer.errors import ConfigError
from sitl.environment import ConstantCurrent
from sitl.navigation import NavConfig, Navigation
from sitl.params import Params
from sitl.rover import RoverVehicle


def _errors(cfg: NavConfig, n: int, dt: float, seed: int = 7) -> np.ndarray:
    """``n`` solutions ``dt`` apart of a vehicle standing still at the origin, heading north: the errors."""
    nav = Navigation(cfg, np.random.default_rng(seed))
    nav.record(0.0, np.zeros(2), 0.0)
    out = np.empty((n, 3))
    for k in range(n):
        s = nav.solution(k * dt)
        out[k] = (s.pos_ned_m[0], s.pos_ned_m[1], s.yaw_rad)
    return out


def test_white_sigma_and_gauss_markov_correlation_recovered_from_a_long_sample():
    """e = w + b: Cov(e_k, e_k+L) = sigma_b^2 exp(-L dt / tau) for L >= 1, and Var e = sigma_w^2 + sigma_b^2.
    2000 correlation times on each of two axes: the estimates' spread is ~ sqrt(tau / T) ~ 2-3 %."""
    cfg = NavConfig(pos_sigma_m=0.4, drift_sigma_m=1.0, drift_tau_s=10.0, heading_sigma_deg=0.8)
    dt = 0.2
    e = _errors(cfg, 100_000, dt)
    pos = e[:, :2] - e[:, :2].mean(axis=0)

    def cov(lag):
        return float(np.mean(pos[:-lag] * pos[lag:])) if lag else float(np.mean(pos * pos))

    lags = np.arange(1, 60)
    c = np.array([cov(L) for L in lags])
    slope, intercept = np.polyfit(lags * dt, np.log(c), 1)       # log C(L) = log sigma_b^2 - L dt / tau
    assert -1.0 / slope == pytest.approx(10.0, rel=0.15)
    assert math.exp(intercept / 2.0) == pytest.approx(1.0, rel=0.08)
    sigma_w = math.sqrt(cov(0) - math.exp(intercept))
    assert sigma_w == pytest.approx(0.4, rel=0.15)
    assert math.degrees(float(np.std(e[:, 2]))) == pytest.approx(0.8, rel=0.03)
    # heading noise is white: no correlation from one solution to the next
    assert abs(float(np.corrcoef(e[:-1, 2], e[1:, 2])[0, 1])) < 0.02


def test_gauss_markov_discretisation_holds_for_uneven_solution_intervals():
    """The SITL makes a solution per message, not on a grid: the drift's stationary spread must not
    depend on the intervals (exact discretisation), here alternating 0.05 s and 1.3 s."""
    cfg = NavConfig(drift_sigma_m=2.0, drift_tau_s=5.0)
    nav = Navigation(cfg, np.random.default_rng(3))
    nav.record(0.0, np.zeros(2), 0.0)
    t, xs = 0.0, []
    for k in range(40_000):
        t += 0.05 if k % 2 else 1.3
        xs.append(nav.solution(t).pos_ned_m)
    assert float(np.std(np.array(xs))) == pytest.approx(2.0, rel=0.06)


def test_same_seed_same_errors_and_one_solution_per_instant():
    cfg = NavConfig(pos_sigma_m=0.3, drift_sigma_m=1.0, heading_sigma_deg=0.5)
    assert np.array_equal(_errors(cfg, 200, 0.1, seed=5), _errors(cfg, 200, 0.1, seed=5))
    assert not np.array_equal(_errors(cfg, 200, 0.1, seed=5), _errors(cfg, 200, 0.1, seed=6))
    nav = Navigation(cfg, np.random.default_rng(1))
    nav.record(0.0, np.zeros(2), 0.0)
    assert nav.solution(1.0) is nav.solution(1.0)


def test_the_solution_is_the_truth_of_delay_s_ago():
    """A vehicle at 1.5 m/s north turning at 0.1 rad/s, recorded at 10 Hz: the solution at t is the truth
    at t - 0.35 s (linear between records), heading through the wrap at +-pi included."""
    nav = Navigation(NavConfig(delay_s=0.35), np.random.default_rng(0))
    for k in range(400):
        t = 0.1 * k
        nav.record(t, np.array([1.5 * t, 0.0]), math.remainder(3.0 + 0.1 * t, 2 * math.pi), (1.5,))
        s = nav.solution(t)
        if t >= 1.0:
            assert s.pos_ned_m[0] == pytest.approx(1.5 * (t - 0.35), abs=1e-9)
            assert math.remainder(s.yaw_rad - (3.0 + 0.1 * (t - 0.35)), 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
            assert s.extra[0] == 1.5


def test_sitl_telemetry_lags_the_truth_by_the_delay():
    """A rover in HOLD drifting north at 1 m/s in a current: every LOCAL_POSITION_NED and
    GLOBAL_POSITION_INT it sends is where it was 0.5 s before, and ATTITUDE the heading then."""
    v = RoverVehicle(sysid=1, home=(41.185, -8.705, 0.0), params=Params({"FRAME_CLASS": 1}),
                     current=ConstantCurrent((1.0, 0.0)), navigation=NavConfig(delay_s=0.5))
    v.advance(20.0)
    local = [m for m in v.pop_outgoing() if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= 1000]
    assert len(local) > 20
    for m in local:
        t = m.time_boot_ms / 1000.0
        assert m.x == pytest.approx(t - 0.5, abs=2e-3)         # (time_boot_ms is whole milliseconds)
        assert m.vx == pytest.approx(1.0, abs=1e-9)
    assert v.state.pos_ned_m[0] == pytest.approx(20.0, abs=1e-6)


def test_sitl_position_messages_of_one_instant_carry_one_solution():
    v = RoverVehicle(sysid=2, home=(41.185, -8.705, 0.0), navigation=NavConfig(pos_sigma_m=1.0, drift_sigma_m=1.0),
                     nav_rng=np.random.default_rng(4))
    v.advance(15.0)
    out = v.pop_outgoing()
    local = {m.time_boot_ms: m for m in out if m.get_type() == "LOCAL_POSITION_NED"}
    glob = {m.time_boot_ms: m for m in out if m.get_type() == "GLOBAL_POSITION_INT"}
    both = sorted(set(local) & set(glob))
    assert len(both) > 10
    xs = [local[k].x for k in both]
    assert float(np.std(xs)) > 0.3                           # the boat stands still; the reports do not
    for k in both:                                           # 1e-7 deg of latitude is ~1.1 cm
        assert (glob[k].lat * 1e-7 - 41.185) * 111_120.0 == pytest.approx(local[k].x, abs=0.03)


def test_fleet_file_navigation_and_per_vehicle_overrides():
    sc = load_scenario("paper-dob3")
    assert all(v.navigation is None for v in sc.vehicles)
    vehicles = [dict(v) for v in sc.source["vehicles"]]
    vehicles[1]["navigation"] = {"delay_s": 0.4}
    sc2 = sc.with_overrides(patch={"navigation": {"pos_sigma_m": 0.2, "heading_sigma_deg": 0.5}, "vehicles": vehicles})
    assert sc2.vehicles[0].navigation == NavConfig(pos_sigma_m=0.2, heading_sigma_deg=0.5)
    assert sc2.vehicles[1].navigation == NavConfig(pos_sigma_m=0.2, heading_sigma_deg=0.5, delay_s=0.4)
    with pytest.raises(ConfigError, match=r"^navigation\.drift_tau_s: must be > 0"):
        sc.with_overrides(patch={"navigation": {"drift_sigma_m": 1.0, "drift_tau_s": 0.0}})
    with pytest.raises(ConfigError, match=r"^navigation\.pos_sigma: unknown key"):
        sc.with_overrides(patch={"navigation": {"pos_sigma": 1.0}})
    vehicles[1]["navigation"] = {"delay_s": "slow"}
    with pytest.raises(ConfigError, match=r"^vehicles\[1\]\.navigation\.delay_s: must be a finite number"):
        sc.with_overrides(patch={"vehicles": vehicles})


def test_controllers_see_the_navigation_the_metrics_the_truth():
    """A drift of 2 m (1-sigma) that hardly moves in the run: each controller holds its path as it sees
    it, so the true MPF error is about the drift; the same seed gives the same run; an empty
    [navigation] is the truth's run exactly."""
    sc = load_scenario("paper-dob3").with_overrides(duration_s=240.0)
    base = compute_metrics(simulate(sc))
    again = compute_metrics(simulate(sc.with_overrides(patch={"navigation": {}})))
    assert again["vehicles"] == base["vehicles"]
    drift = sc.with_overrides(patch={"navigation": {"drift_sigma_m": 2.0, "drift_tau_s": 1e5}})
    m1, m2 = compute_metrics(simulate(drift)), compute_metrics(simulate(drift))
    assert m1["vehicles"] == m2["vehicles"]
    worst = max(v["mpf_error_p95_m"] for v in m1["vehicles"].values())
    assert worst > max(v["mpf_error_p95_m"] for v in base["vehicles"].values()) + 0.5


def test_heading_drift_is_a_gauss_markov_bias_under_the_white_noise():
    """Heading error = white (0.2 deg) + Gauss-Markov bias (1 deg over 30 s): the bias's spread from the
    lag-1..50 autocovariance, its correlation time from their decay, and the white part from lag 0."""
    cfg = NavConfig(heading_sigma_deg=0.2, heading_drift_sigma_deg=1.0, heading_drift_tau_s=30.0)
    dt = 0.5
    e = np.degrees(_errors(cfg, 80_000, dt)[:, 2])
    e = e - e.mean()
    lags = np.arange(1, 50)
    c = np.array([np.mean(e[:-L] * e[L:]) for L in lags])
    slope, intercept = np.polyfit(lags * dt, np.log(c), 1)
    assert -1.0 / slope == pytest.approx(30.0, rel=0.2)
    assert math.exp(intercept / 2.0) == pytest.approx(1.0, rel=0.1)
    assert math.sqrt(float(np.mean(e * e)) - math.exp(intercept)) == pytest.approx(0.2, rel=0.3)


def test_noise_free_keeps_the_navigation_delay_and_drops_its_noise():
    sc = load_scenario("paper-dob3-sea").with_overrides(noise_free=True)
    assert all(v.navigation == NavConfig(drift_tau_s=60.0, heading_drift_tau_s=120.0, delay_s=0.2)
               for v in sc.vehicles)
