"""The ``ardupilot_boat`` vehicle model (sitl.boat): it matches ArduPilot Rover 4.5.4's motorboat SITL
step table through the SITL's MAVLink surface, takes the ATC_* parameters there, loads from fleet files
and ``mpf-sitl --vehicle-model``, runs in the in-process simulation, and leaves the default model alone."""

import math
import tomllib

import numpy as np
import pytest
import tomli_w

from fleet.loopback import sitl_endpoints
from fleet.metrics import compute_metrics
from fleet.scenario import load_scenario
from fleet.sim import simulate
from mpf_outer.errors import ConfigError
from sitl import model as vm
from sitl.boat import BoatConfig, vehicle_config_from_mapping
from sitl.cli import build_endpoints, build_parser
from sitl.steptest import step_table

# Issue 12's measurement of ArduPilot Rover 4.5.4's motorboat SITL (BODY_NED, mask 0x05C7, 10 Hz):
# (t10 s, t90 s, peak) of speed 0 -> 1.5 m/s and of yaw rate 0 -> 20 deg/s at 1.5 m/s
ARDUPILOT_SPEED = (0.36, 1.26, 1.85)
ARDUPILOT_RATE = (0.06, 0.25, math.radians(19.9))
# ... and of this SITL's default model, the same way (the first row of the table)
OURS_SPEED = (0.35, 3.20, 1.50)
OURS_RATE = (0.05, 0.70, math.radians(20.0))


def _close(rise, ref, rel):
    return (rise.t90_s == pytest.approx(ref[1], rel=rel) and rise.peak == pytest.approx(ref[2], rel=rel))


def test_the_preset_matches_ardupilots_step_table_within_25_percent_through_the_sitl():
    speed, rate = step_table(BoatConfig())
    assert speed.final == pytest.approx(1.5, abs=0.02) and rate.final == pytest.approx(math.radians(20), rel=0.02)
    assert _close(speed, ARDUPILOT_SPEED, 0.25), speed
    assert _close(rate, ARDUPILOT_RATE, 0.25), rate
    assert speed.peak > 1.15 * speed.final            # the overshoot is there (23 % on ArduPilot)


def test_the_default_model_is_unchanged_the_tables_first_row():
    speed, rate = step_table(vm.VehicleConfig())
    assert speed.t10_s == pytest.approx(OURS_SPEED[0], abs=0.01) and _close(speed, OURS_SPEED, 0.01)
    assert rate.t10_s == pytest.approx(OURS_RATE[0], abs=0.01) and _close(rate, OURS_RATE, 0.01)


def test_deterministic():
    a = step_table(BoatConfig(), hold_s=6.0)
    assert a == step_table(BoatConfig(), hold_s=6.0)


def test_in_the_sitl_a_lower_atc_str_rat_max_caps_its_turn_rate_and_atc_accel_max_its_rise():
    _, rate = step_table(BoatConfig(), hold_s=8.0, params={"ATC_STR_RAT_MAX": 10.0})
    assert rate.final == pytest.approx(math.radians(10.0), rel=0.02)
    assert rate.peak <= math.radians(10.0) * 1.03
    slow, _ = step_table(BoatConfig(), hold_s=8.0, params={"ATC_ACCEL_MAX": 0.25})
    assert slow.t90_s > 5.0                            # 1.35 m/s at 0.25 m/s/s is 5.4 s of ramp
    soft, _ = step_table(BoatConfig(), hold_s=8.0, params={"CRUISE_THROTTLE": 40})
    assert soft.peak < 1.78                            # less feed-forward, less overshoot (1.85)


def test_turns_slip_sideways_and_ground_velocity_includes_it():
    st = vm.VehicleState.start(2, [0.0, 0.0], 0.0)
    c = BoatConfig()
    for _ in range(100):
        st = vm.step(st, c, 1.5, 0.35, 0.1)
    assert st.sway_ms < -0.05                           # a starboard turn slides the hull to port
    pose = vm.measure_pose(st)
    assert np.hypot(*pose.vel_ned_ms) == pytest.approx(math.hypot(st.speed_ms, st.sway_ms))


def test_commands_are_saturated_and_non_finite_inputs_ignored():
    c = BoatConfig()
    st = vm.VehicleState.start(2, [0.0, 0.0], 0.0)
    for _ in range(300):
        st = vm.step(st, c, float("nan"), float("inf"), 0.1, current_ned_ms=np.array([np.nan, 0.0]))
    assert np.all(np.isfinite(st.pos_ned_m)) and abs(st.speed_ms) < 0.11
    for _ in range(300):
        st = vm.step(st, c, 99.0, 99.0, 0.1)
    assert st.speed_ms <= c.speed_max_ms * 1.3 and abs(st.rates_rads[0]) <= c.rate_max_rads * 1.05
    assert vm.step(st, c, 1.0, 0.0, 0.0) is st


@pytest.mark.parametrize("spec, message", [
    ({"type": "ardupilot_boat", "speed_tau_s": 1.0}, r"vehicle_model: unknown key\(s\) 'speed_tau_s' for type"),
    ({"type": "ardupilot_boat", "m11_kg": 0.0}, r"^vehicle_model\.m11_kg: must be > 0"),
    ({"type": "ardupilot_boat", "dim": 3}, r"^vehicle_model\.dim: the ardupilot_boat model is planar"),
    ({"type": "sailboat"}, r"^vehicle_model\.type: 'lag' \(default\) or 'ardupilot_boat', got 'sailboat'"),
    ({"type": "ardupilot_boat", "x_u": "fast"}, r"^vehicle_model\.x_u: must be a number"),
])
def test_bad_tables_name_the_key(spec, message):
    with pytest.raises(ConfigError, match=message):
        vehicle_config_from_mapping(spec)


def _fleet_file(tmp_path, second):
    d = {"extends": "paper-dob3", "duration_s": 60.0}
    d["vehicles"] = [{"id": k, "start": {"north_m": -90.0 - 5 * k, "east_m": -100.0, "yaw_deg": 45.0},
                      "path": {"type": "circle", "radius_m": 25.0, "phase_deg": 120.0 * k}} for k in (1, 2, 3)]
    d["vehicles"][1].update(tomllib.loads(second))
    p = tmp_path / "fleet.toml"
    p.write_text(tomli_w.dumps(d))
    return str(p)


def test_a_fleet_file_picks_it_per_vehicle_and_the_in_process_simulation_runs_it(tmp_path):
    sc = load_scenario(_fleet_file(tmp_path, 'vehicle_model = { type = "ardupilot_boat", x_uu = 6.0 }\n'))
    kinds = [type(v.model) for v in sc.vehicles]
    assert kinds == [vm.VehicleConfig, BoatConfig, vm.VehicleConfig]
    assert sc.vehicles[1].model.x_uu == 6.0
    eps = sitl_endpoints(sc)                                # the loopback fleet's SITL vehicles too
    assert [type(ep.entity.model) for ep in eps[:3]] == kinds
    m = compute_metrics(simulate(sc))
    assert m["setpoints_nan"] == 0 and m["setpoints_out_of_limits"] == 0
    assert m["vehicles"]["2"]["mpf_error_rms_m"] < 40.0
    with pytest.raises(ConfigError, match=r"vehicles\[1\]\.vehicle_model: unknown key\(s\) 'x_q'"):
        load_scenario(_fleet_file(tmp_path, 'vehicle_model = { type = "ardupilot_boat", x_q = 6.0 }\n'))


def test_mpf_sitl_vehicle_model_flag():
    args = build_parser().parse_args(["--port", "0", "--vehicle-model", "ardupilot_boat"])
    (ep,) = build_endpoints(args)
    assert isinstance(ep.entity.vehicle, BoatConfig) and isinstance(ep.entity.model, BoatConfig)
    (ep,) = build_endpoints(build_parser().parse_args(["--port", "0"]))
    assert ep.entity.vehicle == vm.VehicleConfig()
