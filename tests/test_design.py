"""The gain-design helper: bounds (12)/(19), the ball of Theorem 1, closed-form steady states, consensus."""

import math

import numpy as np
import pytest

from mpf_outer.coordination import laplacian
from mpf_outer.design import consensus_report, rho_bound, steady_state_error, ultimate_bound


def test_rho_bound_12_terms():
    rb = rho_bound(0.2, (1.0, 0.0), d_v_max_ms=0.25, d_w_max_rads=0.1, v_t_err_max_ms=0.05,
                   w_t_err_max_rads=0.001, path_radius_max_m=25.0)
    assert rb.required_ms == pytest.approx(0.25 + 0.1 * 1.0 + 0.05 + 0.025)
    assert not rb.satisfied
    assert "VIOLATES" in rb.describe() and "0.425" in rb.describe()


def test_paper_sea_trial_violates_12_and_says_so():
    """Section 4.2.2 ran rho = 0.2 in currents of about 0.25 m/s: below (12)."""
    rb = rho_bound(0.2, (1.0, 0.0), 0.25, 0.0, 0.0, 0.0, 25.0)
    assert not rb.satisfied and rb.required_ms == pytest.approx(0.25)
    # with an observer, (19) only needs the estimation errors
    assert rho_bound(0.2, (1.0, 0.0), 0.02, 0.0, 0.01, 0.0, 25.0).satisfied


def test_ultimate_bound_is_inside_eps_w():
    mu = ultimate_bound(D_norm_ms=0.15, rho_ms=0.2, eps_w_m=0.5, kp_min=0.2, theta=0.5)
    assert mu == pytest.approx(0.15 * 0.5 / (0.2 * 0.5 * 0.5 + 0.2))
    assert mu <= 0.5
    with pytest.raises(ValueError):
        ultimate_bound(0.3, 0.2, 0.5, 0.2)


def test_steady_state_error_branches():
    assert steady_state_error(0.25, 0.0, 0.5, 0.2) == pytest.approx(1.25)         # nominal: D/kp
    assert steady_state_error(0.25, 0.2, 0.5, 0.2) == pytest.approx(0.25 / 0.6)   # inside the ball
    assert steady_state_error(0.5, 0.05, 0.5, 0.2) == pytest.approx(0.45 / 0.2)   # outside: (D - rho)/kp


def _sampled_consensus_spread(L, k_c: float, period_s: float, t_end_s: float, dt: float = 0.002) -> tuple:
    """(24) as the nodes run it: each vehicle integrates its own gamma, its neighbours' values come
    every period_s (all at once) into a NeighbourTable that carries them on at the rate sent.
    Returns the spread of the path variables at a third of the run and at its end."""
    from mpf_outer.coordination import NeighbourTable, consensus

    n = L.shape[0]
    nb = [[j for j in range(n) if j != i and L[i, j] != 0] for i in range(n)]
    gamma = np.random.default_rng(3).normal(0.0, 5.0, n)
    rate = np.zeros(n)
    tables = [NeighbourTable(timeout_s=10.0) for _ in range(n)]
    steps, every = round(t_end_s / dt), round(period_s / dt)
    spreads = []
    for k in range(steps):
        t = k * dt
        if k % every == 0:
            for i in range(n):
                for j in nb[i]:
                    tables[j].receive(i, gamma[i], rate[i], t)
        rate = np.array([consensus(gamma[i], tables[i].gammas(t), k_c) for i in range(n)])
        gamma = gamma + rate * dt
        spreads.append(np.ptp(gamma))
    return spreads[steps // 3], spreads[-1]


def test_the_consensus_gain_limit_is_where_the_nodes_consensus_stops_converging():
    """sampled_consensus_map against the consensus run as the nodes run it, on the ring of five
    at 1 Hz: below the limit the spread shrinks, above it it grows."""
    from mpf_outer.design import consensus_gain_limit

    ring = laplacian(5, [(i, (i + 1) % 5) for i in range(5)])
    k_max = consensus_gain_limit(ring, 1.0)
    early, late = _sampled_consensus_spread(ring, 0.85 * k_max, 1.0, 90.0)
    assert late < 0.1 * early
    early, late = _sampled_consensus_spread(ring, 1.15 * k_max, 1.0, 90.0)
    assert late > 10.0 * early


def test_consensus_report_rate_and_sampling_warning():
    L = laplacian(3, [(0, 1), (1, 2), (0, 2)])
    rep = consensus_report(L, 0.1, 1.0)
    assert rep.lambda_2 == pytest.approx(3.0) and rep.lambda_max == pytest.approx(3.0)
    assert rep.rate_per_s == pytest.approx(0.3) and rep.warnings == []
    ring = laplacian(5, [(i, (i + 1) % 5) for i in range(5)])
    ring5 = consensus_report(ring, 0.1, 1.0)
    assert ring5.lambda_2 == pytest.approx(2 - 2 * np.cos(2 * np.pi / 5)) and ring5.warnings == []
    assert ring5.k_c_max == pytest.approx(0.724, abs=0.002)
    assert "stable up to k_c = 0.724" in ring5.describe()
    assert any("little margin" in w for w in consensus_report(ring, 0.4, 1.0).warnings)
    assert any("oscillate apart" in w for w in consensus_report(ring, 0.8, 1.0).warnings)
    # twice as often, twice the gain
    assert consensus_report(ring, 0.1, 0.5).k_c_max == pytest.approx(2 * ring5.k_c_max, rel=1e-3)
    split = consensus_report(laplacian(4, [(0, 1), (2, 3)]), 0.1, 1.0)
    assert not split.connected and "not connected" in split.describe()


# -- feasibility (path_demand) ------------------------------------------------------------------

def test_path_demand_on_a_circle_around_a_straight_target_worked_by_hand():
    """A 25 m circle at vd = 1 m/s round a target making 0.5 m/s straight ahead, a 0.25 m/s
    current: the point moves over ground at 0.5 e_x + u (u the unit tangent), fastest where u =
    e_x, 1.5 m/s, so 1.75 m/s through the water against the current (> 1.7); its direction turns
    fastest where u = -e_x: |v x dv/dt| / |v|^2 = (1/R) |V - 1| / (V - 1)^2 = 1 / (25 * 0.5)
    = 0.08 rad/s."""
    from mpf_outer.design import path_demand
    from mpf_outer.paths import Circle

    t = np.arange(0.0, 10.0)
    rep = path_demand(Circle(radius_m=25.0), 1.0, t, np.tile([0.5, 0.0], (10, 1)), np.zeros(10), 0.25,
                      1.7, 1.0, vehicle_id=4, samples=3600)
    assert rep.speed_needed_ms == pytest.approx(1.75, abs=1e-4)
    assert rep.rate_needed_rads == pytest.approx(0.08, rel=2e-3)
    assert rep.at_radius_m == pytest.approx(25.0) and not rep.speed_ok and rep.rate_ok
    text = rep.describe()
    assert "vehicle 4 needs 1.75 m/s" in text and "against 1.70 m/s" in text and "of its circle" in text


def test_a_turning_target_does_not_load_a_circle_centred_on_it_but_loads_a_lemniscate():
    """(23) moves gamma against the rotation, so on a circle round the target its turn costs no
    speed; a figure-eight's far lobes move across the rotation: |w| * distance more."""
    from mpf_outer.design import path_demand
    from mpf_outer.paths import Circle, Lemniscate

    t = np.arange(3.0)
    still, turning = np.zeros(3), np.full(3, math.radians(3.0))
    vb = np.tile([0.5, 0.0], (3, 1))
    circle = Circle(radius_m=25.0)
    a = path_demand(circle, 1.0, t, vb, still, 0.0, 1.7, 1.0)
    b = path_demand(circle, 1.0, t, vb, turning, 0.0, 1.7, 1.0)
    assert b.speed_needed_ms == pytest.approx(a.speed_needed_ms, abs=1e-6)
    lem = Lemniscate(half_width_m=40.0, center_m=(0.0, 30.0))
    c = path_demand(lem, 0.5, t, vb, still, 0.0, 1.7, 1.0)
    d = path_demand(lem, 0.5, t, vb, turning, 0.0, 1.7, 1.0)
    assert d.speed_needed_ms > c.speed_needed_ms + 1.0       # 0.052 rad/s at up to ~50 m
    assert d.speed_needed_ms <= c.speed_needed_ms + math.radians(3.0) * lem.max_radius() + 1e-6


def test_path_demand_with_the_formation_rotation_correction_worked_by_hand():
    """Circles of 10 and 30 m round a target turning at 0.05 rad/s in place, vd = 0, no current.
    Each one's own (23) is -w R, which cancels its rotation exactly: no speed needed. The
    formation's one value is -w (10 + 30) / 2 = -20 w, which leaves each |w (R - 20)| = 0.5 m/s
    along its circle; its point goes round the target at w + gamma_dot / R = w (1 - 20 / R), and
    its velocity turns with it: 0.05 rad/s on the small circle (backwards), 0.0167 on the large."""
    from mpf_outer.design import path_demand
    from mpf_outer.paths import Circle

    small, large = Circle(radius_m=10.0), Circle(radius_m=30.0)
    t, vb, w = np.arange(3.0), np.zeros((3, 2)), np.full(3, 0.05)
    for path in (small, large):
        assert path_demand(path, 0.0, t, vb, w, 0.0, 1.7, 1.0).speed_needed_ms == pytest.approx(0.0, abs=1e-9)
        rep = path_demand(path, 0.0, t, vb, w, 0.0, 1.7, 1.0, formation_paths=[small, large], samples=720)
        assert rep.speed_needed_ms == pytest.approx(0.5, rel=1e-9)
    for path, rate in ((small, 0.05), (large, 0.05 / 3)):
        rep = path_demand(path, 0.0, t, vb, w, 0.0, 1.7, 1.0, formation_paths=[small, large], samples=720)
        assert rep.rate_needed_rads == pytest.approx(rate, rel=1e-3)


def test_path_demand_with_the_feasible_progress_worked_by_hand():
    """The hand case above (1.75 m/s asked of a 1.7 m/s vehicle where the circle runs with the
    target), with rotation_correction = "feasible": there gamma_dot is held to what keeps the point
    within 1.7 - 0.25 = 1.45 m/s over ground, 0.95 m/s instead of 1.0, and nothing is asked above the
    limit. A target making 1.6 m/s with that current asks 1.85 m/s where the circle crosses its
    course, whatever the progress: that is left in the report."""
    from mpf_outer.design import path_demand
    from mpf_outer.paths import Circle

    t, still = np.arange(0.0, 10.0), np.zeros(10)
    circle = Circle(radius_m=25.0)
    rep = path_demand(circle, 1.0, t, np.tile([0.5, 0.0], (10, 1)), still, 0.25, 1.7, 1.0, samples=3600,
                      formation_paths=[circle], feasible=True)
    assert rep.speed_needed_ms == pytest.approx(1.7, abs=1e-9) and rep.speed_ok
    fast = path_demand(circle, 1.0, t, np.tile([1.6, 0.0], (10, 1)), still, 0.25, 1.7, 1.0, samples=3600,
                       formation_paths=[circle], feasible=True)
    assert fast.speed_needed_ms == pytest.approx(1.85, abs=1e-4) and not fast.speed_ok


def test_mpf_fleet_sim_says_before_it_runs_which_vehicle_the_mission_saturates(capsys):
    """paper-dob3: vd 1.0 round a 0.5 m/s target in a 0.25 m/s current asks 1.75 m/s of a 1.7 m/s
    LAUV where its circle runs with the target (the 4-6 % of steps the runs show saturated)."""
    from fleet.cli import main

    assert main(["sim", "paper-dob3", "--duration", "30", "--no-progress"]) == 0
    out = capsys.readouterr().out.splitlines()
    warn = [ln for ln in out if ln.startswith("feasibility: ")]
    assert len(warn) == 3 and all("needs 1.75 m/s" in ln and "against 1.70 m/s" in ln for ln in warn)
    assert main(["sim", "survey-zigzag", "--duration", "30", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "feasibility: every vehicle within its limits (worst: vehicle 1" in out


def test_mpf_fleet_sim_says_where_the_feasible_progress_holds_a_vehicle_at_its_limit(capsys, tmp_path):
    """paper-dob3 with rotation_correction = "feasible": the 1.75 m/s it asked is held to 1.70 by
    slowing the vehicle's progress there, and the line says so instead of warning."""
    from fleet.cli import main

    f = tmp_path / "fleet.toml"
    f.write_text('extends = "paper-dob3"\n[controller]\nrotation_correction = "feasible"\n')
    assert main(["sim", str(f), "--duration", "30", "--no-progress"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("feasibility: "))
    assert line.startswith("feasibility: every vehicle within its limits")
    assert "at most 1.70 of 1.70 m/s" in line and "progress is held back there" in line
