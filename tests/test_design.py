"""The gain-design helper: bounds (12)/(19), the ball of Theorem 1, closed-form steady states, consensus."""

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


def test_consensus_report_rate_and_sampling_warning():
    L = laplacian(3, [(0, 1), (1, 2), (0, 2)])
    rep = consensus_report(L, 0.1, 1.0)
    assert rep.lambda_2 == pytest.approx(3.0) and rep.lambda_max == pytest.approx(3.0)
    assert rep.rate_per_s == pytest.approx(0.3) and rep.warnings == []
    bad = consensus_report(L, 0.4, 1.0)   # 0.4 * 3 * 1 >= 1
    assert any(">= 1" in w for w in bad.warnings)
    ring5 = consensus_report(laplacian(5, [(i, (i + 1) % 5) for i in range(5)]), 0.1, 1.0)
    assert ring5.lambda_2 == pytest.approx(2 - 2 * np.cos(2 * np.pi / 5))
    split = consensus_report(laplacian(4, [(0, 1), (2, 3)]), 0.1, 1.0)
    assert not split.connected and "not connected" in split.describe()
