"""The paper's laws under a real sea (issue 12 item 5): paper-exp2-sea and paper-dob3-sea load, carry
the same sea and navigation over the set-ups of paper-exp2 and paper-dob3, and run."""

import numpy as np

from fleet.metrics import compute_metrics
from fleet.scenario import BUILTIN, load_scenario
from fleet.sim import simulate
from sitl.navigation import NavConfig


def test_sea_scenarios_are_built_in_and_load():
    gnss = NavConfig(pos_sigma_m=0.05, drift_sigma_m=1.2, drift_tau_s=60.0, heading_sigma_deg=0.2,
                     heading_drift_sigma_deg=0.7, heading_drift_tau_s=120.0, delay_s=0.2)
    rtk = NavConfig(**{**vars(gnss), "pos_sigma_m": 0.02, "drift_sigma_m": 0.02})
    for name, base, nav in (("paper-exp2-sea", "paper-exp2", gnss), ("paper-dob3-sea", "paper-dob3", gnss),
                            ("paper-exp2-sea-rtk", "paper-exp2", rtk), ("paper-dob3-sea-rtk", "paper-dob3", rtk)):
        assert name in BUILTIN
        sc, b = load_scenario(name), load_scenario(base)
        assert sc.vehicles[0].controller == b.vehicles[0].controller      # the law of its base, unchanged
        assert sc.sea.waves.hs_m == 0.5 and sc.sea.waves.tp_s == 4.0 and sc.sea.turbulence.sigma_ms == 0.05
        assert all(v.navigation == nav for v in sc.vehicles)
        assert sc.node["nav_delay_s"] == nav.delay_s       # each node told its navigation's latency


def test_the_two_laws_meet_one_sea():
    """Same tables, same seed: the same waves at the same place and time, the same navigation."""
    a, b = load_scenario("paper-exp2-sea"), load_scenario("paper-dob3-sea")
    for key in ("environment", "navigation", "node"):
        assert a.source[key] == b.source[key]
    a_rtk, b_rtk = load_scenario("paper-exp2-sea-rtk"), load_scenario("paper-dob3-sea-rtk")
    assert a_rtk.source["navigation"] == b_rtk.source["navigation"]
    assert a_rtk.source["environment"] == a.source["environment"]
    p = np.array([12.0, -30.0])
    assert np.array_equal(a.sea.velocity_ned(77.0, p), b.sea.velocity_ned(77.0, p))
    assert a.sea.yaw_rate(77.0, p) == b.sea.yaw_rate(77.0, p)


def test_a_sea_run_is_deterministic_and_keeps_to_the_limits():
    sc = load_scenario("paper-dob3-sea").with_overrides(duration_s=120.0, patch={"transient_s": 60.0})
    m1, m2 = compute_metrics(simulate(sc)), compute_metrics(simulate(sc))
    m1.pop("wall_s"), m2.pop("wall_s")
    assert m1 == m2
    assert m1["setpoints_nan"] == 0 and m1["setpoints_out_of_limits"] == 0


def test_mpf_fleet_paper_sea_claims():
    """``mpf-fleet paper --sea``'s claims on a summary made up to pass the goal and fail the chattering one."""
    from fleet import paper

    row = dict(seeds=5, mpf_error_rms_m=0.3, mpf_error_p95_m=0.5, mpf_error_p95_worst_vehicle_m=0.6,
               yaw_rate_total_variation_rads=0.2, saturated_fraction=0.1, gamma_disagreement_p95_m=0.9,
               target_velocity_error_rms_ms=0.01, bad_setpoints=0, wall_s_median=10.0)
    summary = {"paper-exp2-sea": dict(row, mpf_error_p95_worst_vehicle_m=1.2),
               "paper-dob3-sea": dict(row, yaw_rate_total_variation_rads=0.3, mpf_error_p95_worst_vehicle_m=3.0),
               "paper-exp2-sea-rtk": dict(row, yaw_rate_total_variation_rads=0.3),
               "paper-dob3-sea-rtk": dict(row, yaw_rate_total_variation_rads=0.25, gamma_disagreement_p95_m=1.1)}
    got = {c.text: c.ok for c in paper.claims(summary)}
    assert got["in the sea, chattering (yaw-rate TV): sliding mode > observer"] is False
    assert got["in the sea, RTK-class position, chattering (yaw-rate TV): sliding mode > observer"] is True
    assert got["paper-dob3-sea-rtk: mpf_error_p95 <= 0.8 m (worst vehicle)"] is True
    assert got["paper-dob3-sea-rtk: gamma_disagreement_p95 <= 1.0 m"] is False
    assert not any(text.startswith("paper-dob3-sea:") and "mpf_error_p95" in text for text in got)   # no goal on GNSS
    assert all(name in paper.table(summary) for name in paper.SEA)
