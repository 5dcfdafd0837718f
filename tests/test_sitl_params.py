"""The SITL's ArduPilot parameters: their defaults, that each acting one changes the vehicle,
and (over MAVLink on 127.0.0.1) the list, a PARAM_SET round trip and a turn-rate cap."""

import math
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl import model as vm
from sitl.params import SPECS, Params
from sitl.rover import GUIDED, RTL, RoverVehicle, autopilot_model
from sitl.server import Endpoint, SitlServer
from tests.test_sitl_rover import GCS, HOME, command, guided_armed, sent, vehicle, velocity
from tests.test_sitl_wire import Client

# ArduPilot Rover 4.5's defaults (Rover/Parameters.cpp, AR_AttitudeControl.cpp, AR_WPNav.cpp,
# Rover/GCS_Mavlink.cpp, AP_Arming.cpp)
ARDUPILOT_DEFAULTS = {
    "CRUISE_SPEED": 2.0, "CRUISE_THROTTLE": 50, "WP_SPEED": 0.0, "WP_RADIUS": 2.0,
    "ATC_STR_RAT_MAX": 120.0, "ATC_STR_ACC_MAX": 120.0, "ATC_ACCEL_MAX": 1.0, "ATC_DECEL_MAX": 0.0,
    "ATC_SPEED_P": 0.2, "ATC_SPEED_I": 0.2, "ATC_SPEED_D": 0.0, "ATC_SPEED_IMAX": 1.0,
    "ATC_STR_RAT_FF": 0.2, "ATC_STR_RAT_P": 0.2, "ATC_STR_RAT_I": 0.2, "ATC_STR_ANG_P": 2.0,
    "ATC_STOP_SPEED": 0.1, "ARMING_CHECK": 1, "FS_ACTION": 2, "FS_TIMEOUT": 1.5, "FS_THR_ENABLE": 1,
    "FS_GCS_ENABLE": 0, "FS_CRASH_CHECK": 0, "FS_EKF_ACTION": 1, "FS_EKF_THRESH": 0.8,
    "GUID_OPTIONS": 0, "SYSID_MYGCS": 255, "SR0_POSITION": 1, "SR0_EXTRA1": 1, "SR0_PARAMS": 10,
}


def test_defaults_are_ardupilots_and_every_name_is_in_the_docstring_table():
    import sitl.params as sp
    p = Params()
    for name, value in ARDUPILOT_DEFAULTS.items():
        assert p[name] == pytest.approx(value), name
    for s in SPECS:
        assert f"\n{s.name} " in sp.__doc__, f"{s.name} missing from the params table"


def test_at_ardupilots_defaults_the_lag_model_is_unchanged():
    cfg = vm.VehicleConfig()
    m = autopilot_model(cfg, Params())
    assert (m.rate_max_rads, m.ang_accel_max_radss, m.accel_max_mss) == (
        cfg.rate_max_rads, cfg.ang_accel_max_radss, cfg.accel_max_mss)
    assert m.decel_max_mss == cfg.accel_max_mss      # 0 on the config: the same limit


def _drive(v, vx, rate, seconds):
    for _ in range(int(round(seconds / 0.1))):
        velocity(v, vx, 0.0, rate)
        v.advance(v.t + 0.1)


def test_atc_accel_and_decel_max_limit_the_speed_change():
    v = vehicle(ATC_ACCEL_MAX=0.2, ATC_DECEL_MAX=0.1)
    guided_armed(v)
    _drive(v, 1.5, 0.0, 2.0)
    assert v.state.speed_ms == pytest.approx(0.4, abs=0.02)    # 0.2 m/s/s for 2 s
    _drive(v, 1.5, 0.0, 10.0)
    v0 = v.state.speed_ms
    _drive(v, 0.0, 0.0, 2.0)
    assert v0 - v.state.speed_ms == pytest.approx(0.2, abs=0.02)   # 0.1 m/s/s for 2 s


def test_atc_str_acc_max_limits_the_turn_rate_change():
    v = vehicle(ATC_STR_ACC_MAX=10.0)
    guided_armed(v)
    _drive(v, 1.0, 0.8, 1.0)
    assert float(v.state.rates_rads[0]) == pytest.approx(math.radians(10.0), abs=0.01)


def test_wp_speed_zero_means_cruise_speed():
    v = vehicle(CRUISE_SPEED=1.1)
    guided_armed(v)
    _drive(v, 3.0, 0.0, 10.0)
    assert v.state.speed_ms == pytest.approx(1.1, abs=0.01)
    v.handle(GCS(M.MAVLink_param_set_message(1, 1, b"WP_SPEED", 0.7, M.MAV_PARAM_TYPE_REAL32)), v.t)
    _drive(v, 3.0, 0.0, 10.0)
    assert v.state.speed_ms == pytest.approx(0.7, abs=0.01)


def test_wp_radius_ends_a_position_target():
    v = vehicle(WP_RADIUS=8.0)
    guided_armed(v)
    v.handle(GCS(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8,
                                                                 20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)), v.t)
    for _ in range(600):
        v.advance(v.t + 0.1)
        if sent(v, "MISSION_ITEM_REACHED"):
            break
    else:
        raise AssertionError("never reached")
    assert 11.0 < v.state.pos_ned_m[0] < 12.5                  # 8 m short of 20 m, not 2 m


def test_atc_str_ang_p_is_the_heading_gain():
    for gain in (1.0, 4.0):
        v = vehicle(ATC_STR_ANG_P=gain)
        guided_armed(v)
        assert v._steer_to_heading(0.1) == pytest.approx(0.1 * gain)


def test_fs_action_picks_the_gcs_failsafe_mode():
    hb = GCS(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    for action, mode in ((1, RTL), (0, GUIDED)):
        v = vehicle(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=2.0, FS_ACTION=action)
        guided_armed(v)
        v.handle(hb, v.t)
        v.advance(v.t + 3.0)
        assert v.failsafe and v.mode == mode


def test_arming_check_zero_skips_the_position_check():
    v = vehicle(SIM_GPS_DELAY=100.0)
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    v = vehicle(SIM_GPS_DELAY=100.0, ARMING_CHECK=0)
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED


def test_sr0_sets_a_stream_and_request_data_stream_writes_it_back():
    v = vehicle()
    v.handle(GCS(M.MAVLink_param_set_message(1, 1, b"SR0_EXTRA1", 10, M.MAV_PARAM_TYPE_INT16)), 0.0)
    assert v.intervals[M.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(0.1)
    v.handle(GCS(M.MAVLink_param_set_message(1, 1, b"SR0_EXTRA1", 0, M.MAV_PARAM_TYPE_INT16)), 0.0)
    assert M.MAVLINK_MSG_ID_ATTITUDE not in v.intervals
    v.handle(GCS(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 5, 1)), 0.0)
    assert v.params["SR0_POSITION"] == 5


# --------------------------------------------------------------------------- over MAVLink


@pytest.fixture
def server():
    started = []

    def start(speedup=5.0, **params):
        v = RoverVehicle(sysid=1, home=HOME, params=Params(params))
        ep = Endpoint(v, 1, 0, "127.0.0.1", (), None)
        srv = SitlServer([ep], speedup=speedup)
        srv.open()
        th = threading.Thread(target=srv.run, daemon=True)
        th.start()
        started.append((srv, th))
        return ep, v

    yield start
    for srv, th in started:
        srv.stop()
        th.join(timeout=5)
        srv.close()
        assert not th.is_alive()


def _param_list(c: Client, timeout_s: float = 5.0) -> dict:
    c.send(M.MAVLink_param_request_list_message(1, 1))
    got, count = {}, None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (count is None or len(got) < count):
        m, _ = c.expect("PARAM_VALUE", timeout=deadline - time.monotonic())
        got[m.param_id] = m.param_value
        count = m.param_count
    assert count is not None and len(got) == count
    return got


def test_over_mavlink_the_list_has_ardupilots_defaults_and_cruise_speed_round_trips(server):
    ep, _ = server()
    c = Client(ep.port)
    try:
        c.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        c.expect("HEARTBEAT")
        params = _param_list(c)
        for name, value in ARDUPILOT_DEFAULTS.items():
            assert params[name] == pytest.approx(value), name
        c.send(M.MAVLink_param_set_message(1, 1, b"CRUISE_SPEED", 1.25, M.MAV_PARAM_TYPE_REAL32))
        echo, _ = c.expect("PARAM_VALUE", where=lambda m: m.param_id == "CRUISE_SPEED")
        assert echo.param_value == pytest.approx(1.25) and echo.param_type == M.MAV_PARAM_TYPE_REAL32
        c.send(M.MAVLink_param_request_read_message(1, 1, b"CRUISE_SPEED", -1))
        read, _ = c.expect("PARAM_VALUE", where=lambda m: m.param_id == "CRUISE_SPEED")
        assert read.param_value == pytest.approx(1.25)
    finally:
        c.close()


def _mean_yawspeed(c: Client, rate_rads: float, seconds: float) -> float:
    """Stream a 1 m/s, ``rate_rads`` setpoint for ``seconds`` (wall) and average ATTITUDE.yawspeed
    over the last third."""
    samples = []
    t0 = time.monotonic()
    while (now := time.monotonic()) < t0 + seconds:
        c.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_BODY_NED, 0x05C7,
                                                               0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, rate_rads))
        try:
            m, _ = c.expect("ATTITUDE", timeout=0.1)
        except AssertionError:
            continue
        if now > t0 + 2.0 * seconds / 3.0:
            samples.append(m.yawspeed)
    assert samples, "no ATTITUDE in the window"
    return sum(samples) / len(samples)


def test_over_mavlink_a_lower_atc_str_rat_max_caps_the_turn_rate(server):
    ep, _ = server(speedup=5.0)
    c = Client(ep.port)
    try:
        c.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
        c.expect("COMMAND_ACK", where=lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
        c.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        ack, _ = c.expect("COMMAND_ACK", where=lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        free = _mean_yawspeed(c, 0.8, 1.5)                     # 7.5 simulated s
        assert free == pytest.approx(0.8, abs=0.03)
        c.send(M.MAVLink_param_set_message(1, 1, b"ATC_STR_RAT_MAX", 15.0, M.MAV_PARAM_TYPE_REAL32))
        c.expect("PARAM_VALUE", where=lambda m: m.param_id == "ATC_STR_RAT_MAX")
        capped = _mean_yawspeed(c, 0.8, 1.5)
        assert capped == pytest.approx(math.radians(15.0), abs=0.01)
    finally:
        c.close()
