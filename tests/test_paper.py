"""Reproduction of the paper's experiments (section 4.2) on the built-in
scenarios, medians over 10 seeds of 900 s, with the sea state of a real trial.

One module-scoped run of the whole matrix (40 simulations, two processes)
feeds every test here; ``mpf-fleet paper`` prints the same table.
"""

import pytest

from fleet import paper


@pytest.fixture(scope="module")
def summary():
    runs = paper.run_matrix(seeds=range(1, 11), duration_s=900.0, workers=2)
    s = {name: paper.summarise(r) for name, r in runs.items()}
    print("\n" + paper.table(s))
    return s


def test_error_ranks_as_the_paper_nominal_sliding_observer(summary):
    e = [summary[n]["mpf_error_rms_m"] for n in ("paper-exp1", "paper-exp2", "paper-dob3")]
    assert e[0] > e[1] > e[2]
    p95 = [summary[n]["mpf_error_p95_m"] for n in ("paper-exp1", "paper-exp2", "paper-dob3")]
    assert p95[0] > p95[1] > p95[2]


def test_observer_variants_beat_the_field_figures_by_a_wide_margin(summary):
    # the paper's field figure was < 3 m; we hold <= 0.6 m for the worst vehicle's median p95
    assert summary["paper-dob3"]["mpf_error_p95_worst_vehicle_m"] <= 0.6
    assert summary["paper-exp3"]["mpf_error_p95_worst_vehicle_m"] <= 0.6


def test_path_variables_agree(summary):
    # the paper's field figure was < 4 m
    assert summary["paper-dob3"]["gamma_disagreement_p95_m"] <= 2.0
    assert summary["paper-exp3"]["gamma_disagreement_p95_m"] <= 3.0


def test_target_velocity_estimate(summary):
    for name, s in summary.items():
        assert s["target_velocity_error_rms_ms"] <= 0.05, name


def test_no_setpoint_is_ever_nan_or_out_of_limits(summary):
    assert all(s["bad_setpoints"] == 0 for s in summary.values())


def test_the_observer_adds_no_chattering(summary):
    """The paper reports less chattering with the observer (4.2.3). In our sea state neither law
    chatters: the yaw-rate variation is set by the target-fix noise passing through the gain
    Kp + rho/eps_w, which both laws share inside the boundary layer (equal to 3 digits over 10
    seeds with the two-model estimator; with the three-model one, whose onset model re-learns
    the heading from a fix at once, the observer's per-seed ratio is 1.027 median, sd 0.02,
    min 0.99, max 1.05, seeds 1-10, so the medians' ratio sits within +-1 % of that). What we
    hold is that the observer does not add chattering beyond that: its variation is not above
    the sliding-mode law's by more than 5 % (with a faster, jumpier target estimate the
    authors' observer gains measured 8 % above, which this test would catch)."""
    tv_sliding = summary["paper-exp2"]["yaw_rate_total_variation_rads"]
    tv_observer = summary["paper-dob3"]["yaw_rate_total_variation_rads"]
    assert tv_observer <= 1.05 * tv_sliding
    # and the nominal law, with the lowest gain on the noise, varies least
    assert summary["paper-exp1"]["yaw_rate_total_variation_rads"] < tv_observer
