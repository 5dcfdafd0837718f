"""Waves and a fluctuating current (sitl.sea, issue 12 item 2): the sampled sea has the file's Hs
and peak period, the turbulence its standard deviation and correlation time, both are the same for a
seed and another for another, and they reach the simulation and the SITL through the model's two
disturbance arguments."""

import math

import numpy as np
import pytest
from scipy.signal import welch

from fleet.loopback import sitl_endpoints
from fleet.scenario import load_scenario
from mpf_outer.errors import ConfigError
from sitl.sea import G_MS2, TurbulentCurrent, WaveField, jonswap, sea_from_config

HS, TP = 0.5, 4.0


def _series(f, T: float, dt: float, p=(10.0, -5.0)):
    t = np.arange(0.0, T, dt)
    return t, np.array([f(tk, np.array(p)) for tk in t])


def test_jonswap_integrates_to_the_significant_height_and_peaks_at_tp():
    w = np.linspace(0.05, 20.0, 200_000)
    for gamma in (1.0, 3.3):
        S = jonswap(w, HS, TP, gamma)
        m0 = float(np.sum(S) * (w[1] - w[0]))
        assert 4.0 * math.sqrt(m0) == pytest.approx(HS, rel=0.02)     # DNV's (1 - 0.287 ln gamma) normalisation
        assert 2 * math.pi / w[np.argmax(S)] == pytest.approx(TP, rel=0.01)


def test_sampled_sea_has_the_files_hs_and_peak_period():
    """An hour of the elevation at one point, sampled at 4 Hz: 4 sigma = Hs within 3 %, the Welch
    spectrum's peak at Tp within 10 %, and the orbital speed's variance that of the spectrum's
    w^2-moment (sum (a_i w_i)^2 / 2)."""
    sea = WaveField(HS, TP, math.radians(30.0), np.random.default_rng(11))
    t, eta = _series(sea.elevation, 3600.0, 0.25)
    assert 4.0 * float(np.std(eta)) == pytest.approx(HS, rel=0.03)
    f, P = welch(eta, fs=4.0, nperseg=2048)
    assert 1.0 / f[np.argmax(P)] == pytest.approx(TP, rel=0.10)
    _, u = _series(sea.velocity_ned, 3600.0, 0.25)
    assert float(np.mean(np.sum(u * u, axis=1))) == pytest.approx(float(np.sum((sea.a * sea.w) ** 2) / 2.0), rel=0.05)
    # the orbit goes the way the waves do: along 30 degrees
    assert float(np.std(u[:, 1] - math.tan(math.radians(30.0)) * u[:, 0])) < 1e-9
    # Hs 0.5 m, Tp 4 s: orbital speed ~ wp Hs / 4 = 0.2 m/s rms; the yaw rate a few deg/s
    assert 0.12 < math.sqrt(float(np.mean(np.sum(u * u, axis=1)))) < 0.3


def test_a_wave_travels_at_the_deep_water_phase_speed():
    """One component: the elevation 10 m down-wave (along direction_deg) is the elevation here 10 m / c
    earlier, c = g / w."""
    sea = WaveField(HS, TP, math.radians(60.0), np.random.default_rng(2), components=1)
    w = float(sea.w[0])
    c = G_MS2 / w
    d = np.array([math.cos(math.radians(60.0)), math.sin(math.radians(60.0))])
    p = np.array([1.0, 2.0])
    for t in (5.0, 33.3):
        assert sea.elevation(t, p + 10.0 * d) == pytest.approx(sea.elevation(t - 10.0 / c, p), abs=1e-9)
        assert sea.elevation(t, p + 10.0 * np.array([-d[1], d[0]])) == pytest.approx(sea.elevation(t, p), abs=1e-9)


def test_same_seed_same_sea_other_seed_other_sea():
    a = sea_from_config({"waves": {"hs_m": HS, "tp_s": TP}, "turbulence": {"sigma_ms": 0.05, "tau_s": 30.0}}, 3)
    b = sea_from_config({"waves": {"hs_m": HS, "tp_s": TP}, "turbulence": {"sigma_ms": 0.05, "tau_s": 30.0}}, 3)
    c = sea_from_config({"waves": {"hs_m": HS, "tp_s": TP}, "turbulence": {"sigma_ms": 0.05, "tau_s": 30.0}}, 4)
    p = np.array([3.0, 4.0])
    for t in (0.0, 17.3, 400.0):
        assert np.array_equal(a.velocity_ned(t, p), b.velocity_ned(t, p))
        assert a.yaw_rate(t, p) == b.yaw_rate(t, p)
    assert not np.array_equal(a.velocity_ned(17.3, p), c.velocity_ned(17.3, p))
    assert sea_from_config({"current": {"type": "none"}}, 3) is None


def test_turbulence_has_its_sigma_and_gauss_markov_correlation_time():
    """A Gauss-Markov process's autocorrelation is exp(-|lag| / tau): at lag tau, 1/e; 400 tau long."""
    tau = 20.0
    turb = TurbulentCurrent(0.05, tau, np.random.default_rng(8))
    t, v = _series(turb.velocity_ned, 400 * tau, 1.0)
    for ax in range(2):
        x = v[:, ax] - v[:, ax].mean()
        assert float(np.std(x)) == pytest.approx(0.05, rel=0.10)
        lag = int(tau)
        rho = float(np.mean(x[:-lag] * x[lag:]) / np.mean(x * x))
        assert rho == pytest.approx(math.exp(-1.0), abs=0.08)
    assert float(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) == pytest.approx(0.0, abs=0.1)


def test_bad_sea_values_are_named():
    base = load_scenario("paper-dob3")
    with pytest.raises(ConfigError, match=r"environment\.waves\.tp_s: must be > 0"):
        base.with_overrides(patch={"environment": {"waves": {"hs_m": 0.5, "tp_s": 0.0}}})
    with pytest.raises(ConfigError, match=r"environment\.waves: unknown key\(s\) 'height'"):
        base.with_overrides(patch={"environment": {"waves": {"height": 0.5, "tp_s": 4.0}}})
    with pytest.raises(ConfigError, match=r"environment\.waves\.gamma"):
        base.with_overrides(patch={"environment": {"waves": {"hs_m": 0.5, "tp_s": 4.0, "gamma": 0.5}}})
    with pytest.raises(ConfigError, match=r"environment\.turbulence\.tau_s: required"):
        base.with_overrides(patch={"environment": {"turbulence": {"sigma_ms": 0.05}}})


def test_the_sea_reaches_the_sitl_vehicles():
    sc = load_scenario("paper-dob3").with_overrides(patch={"environment": {"waves": {"hs_m": HS, "tp_s": TP}}})
    eps = sitl_endpoints(sc)
    veh = eps[0].entity
    assert veh.yaw_disturbance is sc.sea
    p = np.array([5.0, 5.0])
    assert np.allclose(veh.current.velocity_ned(12.0, p), sc.current.velocity_ned(12.0, p) + sc.sea.velocity_ned(12.0, p))
    veh.advance(30.0)              # in HOLD, at rest: the waves move and turn it
    assert abs(veh.state.yaw_rad - sc.vehicles[0].start_yaw_rad) > 1e-3


def test_three_sigma_of_the_sea_for_the_gain_check():
    """What the gain check takes for the sea is passed a few times in a thousand, as 3 sigma of a
    Gaussian: the waves are a sum of many sinusoids of random phases."""
    sea = sea_from_config({"waves": {"hs_m": HS, "tp_s": TP}, "turbulence": {"sigma_ms": 0.05, "tau_s": 30.0}}, 1)
    _, v = _series(sea.velocity_ned, 4000.0, 0.5)
    _, r = _series(sea.yaw_rate, 4000.0, 0.5)
    assert float(np.mean(np.linalg.norm(v, axis=1) > sea.velocity_3sigma_ms())) < 0.01
    assert float(np.mean(np.abs(r) > sea.yaw_rate_3sigma_rads())) < 0.01
    assert float(np.mean(np.abs(r) > sea.yaw_rate_3sigma_rads() / 2.0)) > 0.05     # and not far above it
