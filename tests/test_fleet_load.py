"""A fleet file is validated when it loads: every component's config (each vehicle's NodeConfig and
controller, the estimator, the target link and model, the links, the vehicle models, the current,
the timing) is built then, so a bad value anywhere fails `mpf-fleet sim` / `mpf-fleet run` / a node's
load with an error naming the key, before anything runs and before any process is started."""

import subprocess
import sys
import textwrap
import tomllib

import pytest
import tomli_w

from fleet.scenario import load_scenario
from mpf_outer.errors import ConfigError
from mpf_outer.fleetfile import load_fleet_nodes


def _fleet(tmp_path, top="", second="", extends="paper-dob3"):
    """Three vehicles on paper-dob3's circles; ``top`` is TOML tables over it, ``second`` keys laid over
    the second vehicle (its per-vehicle overrides)."""
    d = ({"extends": extends} if extends else {}) | tomllib.loads(textwrap.dedent(top))
    d["vehicles"] = [{"id": k, "start": {"north_m": -90.0 - 5 * k, "east_m": -100.0, "yaw_deg": 45.0},
                      "path": {"type": "circle", "radius_m": 25.0, "phase_deg": 120.0 * k}} for k in (1, 2, 3)]
    d["vehicles"][1].update(tomllib.loads(second))
    p = tmp_path / "fleet.toml"
    p.write_text(tomli_w.dumps(d))
    return str(p)


NODE_PART = [   # (top, second vehicle, the error): read by every node (mpf_outer.fleetfile)
    ("[node]\nauto_engage = 'yes'\n", "", r"^node\.auto_engage: expected true or false, got 'yes'"),
    ("[node]\nlatency_compensation = 1\n", "", r"^node\.latency_compensation: expected true or false"),
    ("[node]\nmin_separation_m = -1.0\n", "", r"^node\.min_separation_m: must be >= 0"),
    ("[node]\ncommand_attempts = 0\n", "", r"^node\.command_attempts: an integer >= 1"),
    ("[node]\ntelemetry_timeout_s = 0\n", "", r"^node\.telemetry_timeout_s: must be > 0"),
    ("[node]\nmin_separation_m = 6.0\nslow_separation_m = 3.0\n", "", r"^node\.slow_separation_m: must be >= min"),
    ("[node]\ntarget_lost_action = 'panic'\n", "", r"^node\.target_lost_action: 'hold' or 'loiter'"),
    ("[node]\ncontrol_rate_hz = 1.0\n", "", r"^node\.control_rate_hz: set elsewhere"),
    ("control_rate_hz = 1.0\n", "", r"^control_rate_hz: must be >= 2 Hz"),
    ("", "profile = 'ardurover'\n", r"^vehicles\[1\]\.profile: one of auto"),
    ("", "id = 300\n", r"^vehicles\[1\]\.id: 300 is not a MAVLink system id \(1..255\)"),
    ("", "id = 1\n", r"^vehicles\[1\]\.id: duplicate vehicle id 1"),
    ("[target]\nsysid = 2\n", "", r"^target\.sysid: 2 is vehicles\[1\]\.id too"),
    ("[target]\nsource = 'pigeon'\n", "", r"^target\.source"),
    ("[origin]\nlat_deg = 95.0\n", "", r"^origin: latitude/longitude out of range"),
    ("[origin]\nlat = 41.0\n", "", r"^origin\.lat: unknown key"),
    ("[controller]\nk_e = -1.0\n", "", r"^controller\.k_e: must be > 0"),
    ("[controller]\nwarp = 1.0\n", "controller = { k_c = 0.2 }\n", r"^controller\.warp: unknown key"),
    ("[controller.limits]\nspeed_max_ms = -1.0\n", "", r"^controller\.limits\.speed_max_ms: must be > 0"),
    ("[controller.limits]\nspeed_slew_ms2 = 0.0\n", "", r"^controller\.limits\.speed_slew_ms2: must be > 0 \(inf: no limit\)"),
    ("[controller.limits]\nturn_enter_ms = -0.1\n", "", r"^controller\.limits\.turn_enter_ms: must be >= 0"),
    ("[controller]\nadaptive_speed = 'yes'\n", "", r"^controller\.adaptive_speed: expected true or false"),
    ("[controller]\nadaptive_expire_s = 0.0\n", "", r"^controller\.adaptive_expire_s: must be > 0"),
    ("[controller]\ndim = 3\n", "", r"^controller\.dim: 3 in a dim = 2 fleet file"),
    ("", "controller = { k_e = 0.0 }\n", r"^vehicles\[1\]\.controller\.k_e: must be > 0"),
    ("", "controller = { limits = { rate_max_rads = 0.0 } }\n", r"^vehicles\[1\]\.controller\.limits\.rate_max"),
    ("[estimator]\ngate_sigma = 0.5\n", "", r"^estimator\.gate_sigma: must be >= 1"),
    ("[communication]\ngraph = 'star'\n", "", r"^communication\.graph: unknown graph 'star'"),
    ("[communication]\nperiod_s = 0.0\n", "", r"^communication\.period_s: must be > 0"),
    ("name = 3\n", "", r"^name: expected a non-empty string"),
]

SIMULATION_PART = [   # read on top of it by fleet.scenario (the SITL's and the simulation's)
    ("[target]\nradius_m = -1.0\n", "", r"^target\.radius_m: must be > 0"),
    ("[target_fixes]\nloss = 2.0\n", "", r"^target_fixes\.loss: must be a probability"),
    ("[communication]\nloss = 1.0\n", "", r"^communication\.loss: must be a probability"),
    ("[vehicle_model]\nwarp = 1.0\n", "vehicle_model = { speed_tau_s = 1.0 }\n", r"^vehicle_model\.warp: unknown key"),
    ("[vehicle_model]\ndim = 3\n", "", r"^vehicle_model\.dim: 3 in a dim = 2 fleet file"),
    ("", "vehicle_model = { speed_max_ms = -1.0 }\n", r"^vehicles\[1\]\.vehicle_model\.speed_min_ms: must be <="),
    ("", "start = { north_m = 'far' }\n", r"^vehicles\[1\]\.start\.north_m: expected a finite number"),
    ("", "frame = 'yacht'\n", r"^vehicles\[1\]\.frame: 'boat' or 'rover'"),
    ("[environment]\ncurrent = { type = 'constant', speed_ms = 'x' }\n", "", r"^environment\.current\.speed_ms"),
    ("[environment]\nswell = 1\n", "", r"^environment\.swell: unknown key"),
    ("[environment]\nwaves = 1\n", "", r"^environment\.waves: expected a table"),
    ("[navigation]\ndelay_s = -0.1\n", "", r"^navigation\.delay_s: must be a finite number >= 0"),
    ("", "navigation = { heading_sigma_deg = 'x' }\n", r"^vehicles\[1\]\.navigation\.heading_sigma_deg: must be"),
    ("seed = -1\n", "", r"^seed: an integer >= 0"),
    ("physics_rate_hz = 15.0\n", "", r"^physics_rate_hz: a whole multiple of control_rate_hz \(10 Hz\)"),
    ("transient_s = 5000.0\n", "", r"^transient_s: must be in \[0, duration_s"),
    ("speedup = 0\n", "", r"^speedup: must be > 0"),
    ("description = ['x']\n", "", r"^description: expected a string"),
]


@pytest.mark.parametrize("top, second, match", NODE_PART + SIMULATION_PART)
def test_a_bad_value_fails_the_load_naming_its_key(tmp_path, top, second, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(_fleet(tmp_path, top, second))


@pytest.mark.parametrize("top, second, match", NODE_PART)
def test_a_node_alone_fails_the_same_way(tmp_path, top, second, match):
    with pytest.raises(ConfigError, match=match):          # mpf-outer run --fleet reads only this part
        load_fleet_nodes(_fleet(tmp_path, top, second))


def test_every_vehicle_node_config_is_built_at_load(tmp_path):
    fleet = load_fleet_nodes(_fleet(tmp_path, "[node]\nauto_engage = true\n", "profile = 'px4_rover'\n"))
    assert [c.vehicle_sysid for c in fleet.node_configs] == [1, 2, 3]
    assert [c.profile for c in fleet.node_configs] == ["auto", "px4_rover", "auto"]
    assert all(c.auto_engage and c.target_sysid == 100 for c in fleet.node_configs)
    assert fleet.node_configs[1].neighbours == (1, 3) and fleet.origin_lla == (41.185, -8.705, 0.0)
    # without an [origin] the configs are checked but not kept: a MAVLink run asks for one
    bare = _fleet(tmp_path, extends=None, top="[node]\nauto_engage = 'yes'\n")
    with pytest.raises(ConfigError, match=r"^node\.auto_engage"):
        load_fleet_nodes(bare)
    scn = load_scenario(_fleet(tmp_path, extends=None))
    assert scn.nodes.origin_lla is None and scn.nodes.node_configs == ()
    from fleet.nodes import node_config
    with pytest.raises(ConfigError, match="origin: lat_deg and lon_deg are required to run over MAVLink"):
        node_config(scn, 1)


def _fleet_cli(*args):
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True, timeout=60)


def test_mpf_fleet_sim_refuses_a_bad_node_value(tmp_path):
    r = _fleet_cli("sim", _fleet(tmp_path, "[node]\nmin_separation_m = -1.0\n"), "--duration", "5")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "mpf-fleet: error: node.min_separation_m: must be >= 0" in r.stderr


@pytest.mark.parametrize("top, second, match", [
    ("[node]\nauto_engage = 'yes'\n", "", "node.auto_engage: expected true or false"),
    ("", "controller = { k_e = 0.0 }\n", "vehicles[1].controller.k_e: must be > 0"),
    # valid for the in-process simulation, not for a run over MAVLink: refused before a process starts
    ("[target]\ntype = 'external'\n", "", "target.type: 'external' has no model to run in the SITL"),
])
def test_mpf_fleet_run_refuses_before_starting_a_process(tmp_path, top, second, match):
    out = tmp_path / "run"
    r = _fleet_cli("run", _fleet(tmp_path, top, second), "--out", str(out), "--duration", "5", "--no-progress")
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() or not list(out.glob("*.log"))      # no SITL, hub or node was started


def test_mpf_fleet_run_of_real_vehicles_needs_an_origin_before_starting_nodes(tmp_path):
    path = _fleet(tmp_path, extends=None)
    d = tomllib.loads(open(path).read())
    for v in d["vehicles"]:
        v["connection"] = "udpout:127.0.0.1:9"
    open(path, "w").write(tomli_w.dumps(d))
    r = _fleet_cli("run", path, "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "origin: lat_deg and lon_deg are required to run over MAVLink" in r.stderr
    assert not (tmp_path / "run").exists()


def test_a_node_of_a_formation_correction_fleet_knows_every_vehicles_path(tmp_path):
    """rotation_correction = "formation" needs the formation's paths: each node takes them from the
    fleet file, and its g_w is the formation's value at its own gamma, the simulation's."""
    import math

    import numpy as np

    from mpf_outer import coordination as coord
    from mpf_outer.controller import TargetInput
    from mpf_outer.fleetfile import node_for

    f = tmp_path / "fleet.toml"
    f.write_text('extends = "ring5-strong-current"\n[controller]\nrotation_correction = "formation"\n')
    fleet = load_fleet_nodes(str(f))
    sc = load_scenario(str(f))
    paths = [v.path for v in sc.vehicles]
    node = node_for(fleet, 3)
    ctrl = node.controller
    tgt = TargetInput(np.zeros(2), 0.0, np.array([0.5, 0.0]), math.radians(1.5))
    sp = ctrl.step(0.0, np.array([0.0, 70.0]), np.eye(2), tgt)
    assert sp.g_w == pytest.approx(coord.formation_rotation_correction(paths, ctrl.gamma, math.radians(1.5)),
                                   rel=1e-12)
    own = coord.rotation_correction(*paths[2].evaluate(ctrl.gamma), math.radians(1.5))
    assert abs(sp.g_w - own) > 0.1


def test_a_feasible_progress_node_holds_gamma_dot_to_what_its_vehicle_can_follow(tmp_path):
    """rotation_correction = "feasible": the formation's g_w, then gamma_dot projected onto the rates
    at which the virtual point moves through the water within the 1.7 m/s limit. Round a target
    making 1.2 m/s and turning, some vehicles' formation rate is feasible (kept as it is) and some
    not (held to the nearest end of the interval, the difference carried in g_w); either way the
    feed-forward point then moves within the limit."""
    import math

    import numpy as np

    from mpf_outer import coordination as coord
    from mpf_outer.controller import TargetInput
    from mpf_outer.fleetfile import node_for
    from mpf_outer.geometry import rot2

    f = tmp_path / "fleet.toml"
    f.write_text('extends = "ring5-strong-current"\n[controller]\nrotation_correction = "feasible"\n')
    fleet, sc = load_fleet_nodes(str(f)), load_scenario(str(f))
    paths = [v.path for v in sc.vehicles]
    w, v_t, yaw_t = math.radians(1.5), np.array([1.2, 0.0]), 0.3
    held = kept = 0
    for vid in range(1, 6):
        ctrl = node_for(fleet, vid).controller
        sp = ctrl.step(0.0, np.array([0.0, 70.0]), np.eye(2), TargetInput(np.zeros(2), yaw_t, v_t, w))
        p, g = paths[vid - 1].evaluate(ctrl.gamma)
        R_t = rot2(yaw_t)
        a, b = v_t + R_t @ (w * np.array([-p[1], p[0]])), R_t @ g       # no current estimated yet
        lo, hi = coord.feasible_rate_interval(a, b, 1.7)
        g_wf = coord.formation_rotation_correction(paths, ctrl.gamma, w)
        nominal = sp.gamma_dot - sp.g_w + g_wf
        assert lo - 1e-9 <= sp.gamma_dot <= hi + 1e-9
        assert np.linalg.norm(a + b * sp.gamma_dot) <= 1.7 + 1e-9
        if lo <= nominal <= hi:
            kept += 1
            assert sp.g_w == pytest.approx(g_wf, abs=1e-12)
        else:
            held += 1
            assert sp.gamma_dot == pytest.approx(lo if nominal < lo else hi, abs=1e-12)
    assert held and kept
