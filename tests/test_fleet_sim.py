"""Fleet files and the in-process simulation: schema validation, determinism,
the CLI and its JSON, other paths and graphs, and the 3D case."""

import json
import math
import textwrap

import numpy as np
import pytest

from fleet.cli import main as fleet_main
from fleet.metrics import compute_metrics, gamma_spread
from fleet.scenario import BUILTIN, load_scenario, scenario_from_dict
from fleet.sim import simulate
from mpf_outer.errors import ConfigError

SCHEMA_TOP = {"scenario", "seed", "duration_s", "transient_s", "vehicles", "gamma_disagreement_p95_m",
              "target_velocity_error_rms_ms", "setpoints", "setpoints_out_of_limits", "setpoints_nan", "wall_s"}
SCHEMA_VEHICLE = {"mpf_error_rms_m", "mpf_error_p95_m", "mpf_error_max_m", "yaw_rate_total_variation_rads",
                  "min_target_distance_m", "speed_cmd_total_variation_ms2", "limit_switches_per_min",
                  "saturated_fraction"}


def test_limit_switches_count_arrivals_at_the_other_end_of_the_range():
    from fleet.metrics import limit_switches

    # 0 -> 1.7 (one), stays, 1.65 is within 10 % of 1.7 (no new one), back to 0.1 (two), a
    # visit to the middle only (none), up to 1.6 (three); slowly or at once, both count
    x = np.array([0.0, 0.5, 1.7, 1.7, 1.65, 0.9, 0.1, 0.85, 0.2, 1.6, np.nan])
    assert limit_switches(x[:-1], 0.0, 1.7) == 3
    assert limit_switches(np.linspace(-1.0, 1.0, 50), -1.0, 1.0) == 1
    assert limit_switches(np.full(20, 0.8), 0.0, 1.7) == 0


@pytest.mark.parametrize("name", [n for n in BUILTIN if n.startswith("paper-")])
def test_builtins_carry_the_paper_values(name):
    sc = load_scenario(name)
    assert sc.duration_s == 900.0 and sc.control_rate_hz == 10.0
    assert sc.fixes.period_s == 1.0 and sc.fixes.pos_noise_m == 1.0 and sc.fixes.heading_noise_deg == 1.0
    assert sc.communication.link.period_s == 1.0
    assert np.linalg.norm(sc.current.velocity_ned(0.0, np.zeros(2))) == pytest.approx(0.25)
    for v in sc.vehicles:
        c = v.controller
        assert c.kp == (0.2, 0.2) and c.k_e == 2.0 and c.k_c == 0.1 and c.vd_ms == 1.0
        assert c.epsilon_m == (1.0, 0.0) and c.limits.turn_speed_ms == 1.7 and c.limits.turn_rate_rads == 1.0
        assert v.path.period == pytest.approx(2 * math.pi * 25.0)
    variants = {v.controller.variant for v in sc.vehicles}
    assert variants == {"nominal" if name == "paper-exp1" else "sliding" if name.startswith("paper-exp2") else "observer"}
    if name != "paper-exp1":
        assert sc.vehicles[0].controller.rho_ms == 0.2 and sc.vehicles[0].controller.eps_w_m == 0.5
    phases = [v.path_spec["phase_deg"] for v in sc.vehicles]
    assert phases == ([0.0, 180.0] if name == "paper-exp3" else [0.0, 120.0, -120.0])


def test_same_seed_same_run_other_seed_other_run():
    sc = load_scenario("paper-dob3").with_overrides(duration_s=60.0)
    a, b = compute_metrics(simulate(sc)), compute_metrics(simulate(sc))
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b
    c = compute_metrics(simulate(sc.with_overrides(seed=2)))
    assert c["vehicles"] != a["vehicles"]


def test_cli_sim_writes_the_metrics_schema(tmp_path, capsys):
    out = tmp_path / "m.json"
    rc = fleet_main(["sim", "paper-exp2", "--seed", "3", "--duration", "60", "--json", str(out)])
    assert rc == 0
    m = json.loads(out.read_text())
    assert set(m) == SCHEMA_TOP
    assert set(m["vehicles"]) == {"1", "2", "3"}
    assert all(set(v) == SCHEMA_VEHICLE for v in m["vehicles"].values())
    assert m["seed"] == 3 and m["duration_s"] == 60.0 and m["transient_s"] == pytest.approx(20.0)
    assert m["setpoints"] == 3 * 600 and m["setpoints_nan"] == 0 and m["setpoints_out_of_limits"] == 0
    text = capsys.readouterr().out
    assert "MPF err rms" in text and "VIOLATES bound (12)" in text   # the sea trial runs below (12)


@pytest.mark.parametrize("argv, message", [
    (["sim", "no-such-scenario"], "no such file"),
    (["sim", "paper-exp1", "--duration", "-5"], None),
    (["sim", "paper-exp1", "--seed", "x"], None),
])
def test_cli_rejects_bad_arguments(argv, message, capsys):
    if message is None:
        with pytest.raises(SystemExit) as exc:
            fleet_main(argv)
        assert exc.value.code == 2
    else:
        assert fleet_main(argv) == 2
        assert message in capsys.readouterr().err


def _minimal(**over):
    d = {"name": "t", "duration_s": 30.0, "target": {"type": "stationary"},
         "vehicles": [{"id": 1, "path": {"type": "circle", "radius_m": 10.0}}]}
    d.update(over)
    return d


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(durration_s=3), "unknown top-level key"),
    (lambda d: d["vehicles"][0]["path"].update(radius_m=0), "vehicles[0].path.radius_m"),
    (lambda d: d["vehicles"][0].update(controller={"rho": 1}), "vehicles[0].controller.rho: unknown key; did you mean 'rho_ms'"),
    (lambda d: d["vehicles"][0].update(controller={"kp": [0.2, -1]}), "controller.kp[1]"),
    (lambda d: d.update(communication={"graph": "star"}), "unknown graph"),
    (lambda d: d.update(communication={"graph": [[1, 9]]}), "bad edge"),
    (lambda d: d.update(communication={"loss": 1.5}), "communication.loss"),
    (lambda d: d.update(target_fixes={"period_s": 0}), "target_fixes.period_s"),
    (lambda d: d.update(control_rate_hz=1.0), "control_rate_hz"),
    (lambda d: d.update(vehicles=[]), "at least one"),
    (lambda d: d["vehicles"].append({"id": 1, "path": {"type": "circle", "radius_m": 5}}), "duplicate vehicle id"),
    (lambda d: d.update(environment={"current": {"type": "whirlpool"}}), "environment.current"),
    (lambda d: d["vehicles"][0].update(start={"north": 3}), "vehicles[0].start.north"),
    (lambda d: d["vehicles"][0].update(controller={"epsilon_m": [0.0, 1.0]}), "rank-deficient"),
])
def test_bad_fleet_files_name_the_field(mutate, message):
    d = _minimal()
    mutate(d)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        scenario_from_dict(d)


def test_extends_and_toml_errors(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(textwrap.dedent("""
        extends = "paper-exp1"
        name = "mine"
        duration_s = 120.0
        [controller]
        rho_ms = 0.1
    """))
    sc = load_scenario(str(f))
    assert sc.name == "mine" and sc.duration_s == 120.0 and len(sc.vehicles) == 3
    assert all(v.controller.rho_ms == 0.1 and v.controller.kp == (0.2, 0.2) for v in sc.vehicles)
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(str(bad))
    loop = tmp_path / "loop.toml"
    loop.write_text(f'extends = "{loop}"')
    with pytest.raises(ConfigError, match="cycle"):
        load_scenario(str(loop))


def test_gamma_spread_wraps():
    P = 100.0
    g = np.array([[0.0, 99.0, 1.0], [10.0, 10.0, 10.0 + 3 * P]])
    assert np.allclose(gamma_spread(g, P), [2.0, 0.0])
    assert np.allclose(gamma_spread(g, None), [99.0, 3 * P])


def test_five_vehicle_ring_on_a_lemniscate_agrees():
    """Not a circle, not all-to-all: a figure-eight, a ring of five, phases a fifth of a lap apart."""
    d = {
        "name": "ring5", "duration_s": 400.0, "seed": 4,
        "target": {"type": "straight", "speed_ms": 0.3, "heading_deg": 30.0},
        "target_fixes": {"pos_noise_m": 0.5, "heading_noise_deg": 0.5},
        "communication": {"graph": "ring", "period_s": 1.0, "loss": 0.1},
        "environment": {"current": {"type": "constant", "speed_ms": 0.1, "direction_deg": 90.0}},
        "controller": {"rho_ms": 0.2, "observer": True},
        "vehicles": [{"id": i + 1, "start": {"north_m": -30.0 - 5 * i, "east_m": -20.0, "yaw_deg": 0.0},
                      "path": {"type": "lemniscate", "half_width_m": 40.0, "phase_deg": 72.0 * i}}
                     for i in range(5)],
    }
    sc = scenario_from_dict(d)
    assert len(sc.communication.edges) == 5
    m = compute_metrics(simulate(sc))
    assert m["setpoints_nan"] == 0 and m["setpoints_out_of_limits"] == 0
    assert m["gamma_disagreement_p95_m"] < 3.0
    assert max(v["mpf_error_p95_m"] for v in m["vehicles"].values()) < 1.5


def test_the_formation_rotation_correction_keeps_figure_eights_together_through_a_turn():
    """ring5-strong-current's first turn (350-415 s), fed the true target so that only the law is
    measured. Each vehicle's own (23) slides its path variable by up to 1.3 m/s against its
    neighbours', and the paper's consensus gain holds them 10 m apart; the formation's one
    value of (22) (rotation_correction = "formation") leaves the consensus nothing to fight."""
    out = {}
    for mode in ("vehicle", "formation"):
        sc = load_scenario("ring5-strong-current").with_overrides(
            seed=1, duration_s=450.0, patch={"transient_s": 330.0, "controller": {"rotation_correction": mode}})
        res = simulate(sc, true_target=True)
        out[mode] = compute_metrics(res)
        turning = (res.trace.t >= 350.0) & (res.trace.t < 415.0)
        g_w = res.trace.g_w[turning]
        if mode == "formation":   # one value (each at its own gamma, the formation's agreed one)
            assert np.ptp(g_w, axis=1).max() < 0.05
        else:
            assert np.ptp(g_w, axis=1).max() > 0.8
    assert out["vehicle"]["gamma_disagreement_p95_m"] > 8.0
    assert out["formation"]["gamma_disagreement_p95_m"] < 1.5
    assert max(v["mpf_error_p95_m"] for v in out["formation"]["vehicles"].values()) < 0.5


def test_the_feasible_progress_keeps_every_vehicle_on_its_path_where_one_formation_rate_cannot():
    """ring5-strong-current's last turn (950-1020 s, the current then against the far lobes), fed the
    true target. With the paper's (23) the law asks more than 1.7 m/s there, saturates and the worst
    vehicle's error reaches 2.3 m; with rotation_correction = "feasible" each vehicle's gamma_dot is
    held to what it can follow: the formation parts for the turn (no rate is feasible for all five)
    and every vehicle stays within half a metre of its point; then the consensus brings them together."""
    out = {}
    for mode in ("vehicle", "feasible"):
        sc = load_scenario("ring5-strong-current").with_overrides(
            seed=1, duration_s=1100.0, patch={"transient_s": 900.0, "controller": {"rotation_correction": mode}})
        res = simulate(sc, true_target=True)
        t, spread = res.trace.t, gamma_spread(res.trace.gamma_m, res.scenario.vehicles[0].path.period)
        out[mode] = (max(v["mpf_error_max_m"] for v in compute_metrics(res)["vehicles"].values()),
                     spread[(t > 950.0) & (t < 1030.0)].max(), spread[t > 1060.0].max())
    assert out["vehicle"][0] > 1.5
    assert out["feasible"][0] < 0.5
    assert out["feasible"][1] > 5.0 and out["feasible"][2] < 1.0


def test_3d_scenario_runs_and_converges():
    d = {
        "name": "auv3d", "dim": 3, "duration_s": 300.0,
        "target": {"type": "circle", "radius_m": 60.0, "speed_ms": 0.5},
        "target_fixes": {"pos_noise_m": 0.0, "heading_noise_deg": 0.0},
        "controller": {"epsilon_m": [1.0, 0.0, 0.0], "kp": [0.2, 0.2, 0.2]},
        "vehicles": [{"id": 1, "start": {"north_m": 40.0, "east_m": 0.0, "down_m": 0.0, "yaw_deg": 90.0},
                      "path": {"type": "circle", "radius_m": 25.0, "depth_m": 5.0}}],
    }
    res = simulate(scenario_from_dict(d))
    tr = res.trace
    assert tr.pos_ned_m.shape[2] == 3
    assert np.mean(tr.mpf_error_m[-600:]) < 0.3
    assert abs(np.mean(tr.pos_ned_m[-600:, 0, 2]) - 5.0) < 0.3      # it dived to the path's depth
    assert res.setpoints_nan == 0 and res.setpoints_out_of_limits == 0
