"""The SITL vehicle's behaviour as ArduPilot Rover's, on the pure object (no sockets):
identity, commands and their ACKs, parameters, guided type-mask semantics, the
guided timeout, and what is dropped and counted."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl.params import Params
from sitl.rover import CAPABILITIES, GUIDED, HOLD, RoverVehicle

HOME = (41.185, -8.705, 0.0)


class Peer:
    """Builds messages as a GCS with sysid 255 would send them (decoded form)."""

    def __init__(self):
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)

    def __call__(self, msg):
        # round-trip through the wire format so fields have their on-wire types and the source ids
        return self.mav.decode(bytearray(msg.pack(self.mav)))


GCS = Peer()


def vehicle(**params):
    return RoverVehicle(sysid=1, home=HOME, params=Params(params))


def sent(v, kind):
    return [m for m in v.pop_outgoing() if m.get_type() == kind]


def command(v, cmd, *p, t=None):
    p = list(p) + [0.0] * (7 - len(p))
    v.handle(GCS(M.MAVLink_command_long_message(1, 1, cmd, 0, *p)), v.t if t is None else t)
    out = v.pop_outgoing()
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    v._out.extend(m for m in out if m.get_type() != "COMMAND_ACK")   # keep the follow-ups for the test
    assert len(acks) == 1 and acks[0].command == cmd
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    return acks[0].result


def guided_armed(v):
    v.advance(0.5)
    assert command(v, M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    v.pop_outgoing()


def velocity(v, vx, vy, yaw_rate, mask=0x05C7, frame=M.MAV_FRAME_BODY_NED, yaw=0.0):
    v.handle(GCS(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0,
                                                                 0, 0, 0, yaw, yaw_rate)), v.t)


def test_heartbeat_identity_and_boot_state():
    v = vehicle()
    v.advance(0.01)
    hb = sent(v, "HEARTBEAT")[0]
    assert hb.type == M.MAV_TYPE_SURFACE_BOAT and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == HOLD and hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == M.MAV_STATE_STANDBY
    rover = vehicle(FRAME_CLASS=1)
    rover.advance(0.01)
    assert sent(rover, "HEARTBEAT")[0].type == M.MAV_TYPE_GROUND_ROVER


def test_base_mode_flags_in_guided_armed():
    v = vehicle()
    guided_armed(v)
    v.advance(1.2)
    hb = sent(v, "HEARTBEAT")[-1]
    # ArduPilot: GUIDED armed = CUSTOM_MODE_ENABLED | GUIDED_ENABLED | SAFETY_ARMED = 137
    assert hb.base_mode == 137 and hb.custom_mode == GUIDED and hb.system_status == M.MAV_STATE_ACTIVE


def test_arming_needs_a_position_unless_forced():
    v = vehicle(SIM_GPS_DELAY=10.0)
    v.advance(1.0)
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert not v.armed
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == M.MAV_RESULT_ACCEPTED
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    v.advance(11.0)
    assert command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert v.armed


def test_arming_statustexts():
    v = vehicle(SIM_GPS_DELAY=10.0)
    v.advance(1.0)
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    v.handle(GCS(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), v.t)
    texts = [m.text for m in v.pop_outgoing() if m.get_type() == "STATUSTEXT"]
    assert "PreArm: Need Position Estimate" in texts
    v.advance(11.0)
    v.handle(GCS(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), v.t)
    assert "Throttle armed" in [m.text for m in v.pop_outgoing() if m.get_type() == "STATUSTEXT"]


@pytest.mark.parametrize("mode, result", [(GUIDED, M.MAV_RESULT_ACCEPTED), (5, M.MAV_RESULT_ACCEPTED),
                                          (0, M.MAV_RESULT_ACCEPTED), (2, M.MAV_RESULT_FAILED),
                                          (99, M.MAV_RESULT_FAILED), (10, M.MAV_RESULT_FAILED)])
def test_do_set_mode(mode, result):
    v = vehicle()
    assert command(v, M.MAV_CMD_DO_SET_MODE, 1, mode) == result
    assert (v.mode == mode) == (result == M.MAV_RESULT_ACCEPTED)


def test_do_set_mode_without_custom_flag_is_denied_and_set_mode_message_works():
    v = vehicle()
    assert command(v, M.MAV_CMD_DO_SET_MODE, 0, GUIDED) == M.MAV_RESULT_DENIED
    v.handle(GCS(M.MAVLink_set_mode_message(1, 1, GUIDED)), 0.0)
    assert v.mode == GUIDED


def test_unknown_commands_are_unsupported_at_once():
    v = vehicle()
    assert command(v, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_UNSUPPORTED
    assert command(v, 31999) == M.MAV_RESULT_UNSUPPORTED
    assert v.counters.commands_unsupported == 2


def test_request_message_autopilot_version_has_honest_capabilities():
    v = vehicle()
    assert command(v, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    av = v.pop_outgoing()
    av = [m for m in av if m.get_type() == "AUTOPILOT_VERSION"]
    assert len(av) == 1
    caps = av[0].capabilities
    assert caps == CAPABILITIES
    assert caps & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and caps & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert not caps & M.MAV_PROTOCOL_CAPABILITY_FTP          # we do not speak FTP
    assert command(v, M.MAV_CMD_REQUEST_MESSAGE, 12345) == M.MAV_RESULT_FAILED


def test_gps_origin_and_home_arrive_once_the_gps_has_a_fix():
    v = vehicle(SIM_GPS_DELAY=5.0)
    v.advance(4.0)
    first = v.pop_outgoing()
    assert not [m for m in first if m.get_type() in ("GPS_GLOBAL_ORIGIN", "GLOBAL_POSITION_INT")]
    assert command(v, M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_FAILED
    v.advance(6.0)
    types = [m.get_type() for m in v.pop_outgoing()]
    assert "GPS_GLOBAL_ORIGIN" in types and "HOME_POSITION" in types and "GLOBAL_POSITION_INT" in types


def _count(v, kind, t0, t1):
    v.advance(t0)
    v.pop_outgoing()
    v.advance(t1)
    return len(sent(v, kind))


def test_set_message_interval_per_message():
    v = vehicle()
    assert _count(v, "GLOBAL_POSITION_INT", 1.0, 11.0) == 40            # default 4 Hz
    assert command(v, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100000) == 0
    assert _count(v, "GLOBAL_POSITION_INT", 11.0, 21.0) == pytest.approx(100, abs=1)
    assert _count(v, "ATTITUDE", 21.0, 31.0) == 40                       # others untouched
    assert command(v, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == 0
    assert _count(v, "GLOBAL_POSITION_INT", 31.0, 41.0) == 0
    assert command(v, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) == 0
    assert _count(v, "GLOBAL_POSITION_INT", 41.0, 51.0) == pytest.approx(40, abs=1)   # back to the default
    assert command(v, M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100000) == M.MAV_RESULT_DENIED
    v.handle(GCS(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                                 M.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0)), v.t)
    mi = [m for m in v.pop_outgoing() if m.get_type() == "MESSAGE_INTERVAL"]
    assert mi[0].interval_us == 250000


def test_request_data_stream_sets_a_group():
    v = vehicle()
    v.handle(GCS(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)), 0.0)
    assert _count(v, "GLOBAL_POSITION_INT", 1.0, 11.0) == pytest.approx(100, abs=1)
    assert _count(v, "LOCAL_POSITION_NED", 11.0, 21.0) == pytest.approx(100, abs=1)
    v.handle(GCS(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0)), v.t)
    assert _count(v, "ATTITUDE", 21.0, 31.0) == 0


def test_parameter_round_trip_and_effect():
    v = vehicle()
    v.handle(GCS(M.MAVLink_param_request_list_message(1, 1)), 0.0)
    pv = sent(v, "PARAM_VALUE")
    assert len(pv) == len(v.params) and {p.param_count for p in pv} == {len(v.params)}
    assert [p.param_index for p in pv] == list(range(len(v.params)))
    wp = [p for p in pv if p.param_id == "WP_SPEED"][0]
    # ArduPilot's WP_SPEED default 0 means "CRUISE_SPEED" (2.0), the guided limit this SITL had before
    assert wp.param_value == 0.0 and wp.param_type == M.MAV_PARAM_TYPE_REAL32
    assert [p for p in pv if p.param_id == "CRUISE_SPEED"][0].param_value == 2.0
    assert v.wp_speed_ms == 2.0
    v.handle(GCS(M.MAVLink_param_set_message(1, 1, b"WP_SPEED", 1.2, M.MAV_PARAM_TYPE_REAL32)), 0.0)
    reply = sent(v, "PARAM_VALUE")
    assert len(reply) == 1 and reply[0].param_value == pytest.approx(1.2) and reply[0].param_index == 65535
    v.handle(GCS(M.MAVLink_param_request_read_message(1, 1, b"WP_SPEED", -1)), 0.0)
    assert sent(v, "PARAM_VALUE")[0].param_value == pytest.approx(1.2)
    v.handle(GCS(M.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, 9)), 0.0)
    assert sent(v, "PARAM_VALUE") == []                 # ArduPilot: unknown names get no reply
    # WP_SPEED now limits the guided speed
    guided_armed(v)
    for k in range(100):
        velocity(v, 3.0, 0.0, 0.0)
        v.advance(v.t + 0.1)
    assert v.state.speed_ms == pytest.approx(1.2, abs=0.01)


def test_velocity_and_yaw_rate_mask_0x05c7():
    v = vehicle()
    guided_armed(v)
    for k in range(100):
        velocity(v, 1.5, 0.0, 0.2)
        v.advance(v.t + 0.1)
    assert v.guided.submode == "turn_rate_speed"
    assert v.state.speed_ms == pytest.approx(1.5, abs=1e-3)
    assert float(v.state.rates_rads[0]) == pytest.approx(0.2, abs=1e-3)


def test_a_set_velocity_ignore_bit_turns_in_place():
    """The trap: any of bits 3-5... here bit 3 alone makes Rover ignore vx and turn at zero speed."""
    v = vehicle()
    guided_armed(v)
    for k in range(50):
        velocity(v, 1.5, 0.0, 0.3, mask=0x05C7 | 0b1000)
        v.advance(v.t + 0.1)
    assert v.state.speed_ms == pytest.approx(0.0, abs=1e-6)
    assert float(v.state.rates_rads[0]) == pytest.approx(0.3, abs=1e-3)


def test_velocity_alone_heading_follows_the_velocity():
    v = vehicle()
    guided_armed(v)
    for k in range(200):   # LOCAL_NED velocity towards east, yaw and yaw rate ignored
        velocity(v, 0.0, 1.0, 0.0, mask=0x05C7 | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
                 frame=M.MAV_FRAME_LOCAL_NED)
        v.advance(v.t + 0.1)
    assert v.guided.submode == "heading_speed"
    assert math.remainder(v.state.yaw_rad - math.pi / 2, 2 * math.pi) == pytest.approx(0.0, abs=0.02)
    assert v.state.speed_ms == pytest.approx(1.0, abs=1e-3)


def test_negative_vx_with_yaw_rate_reverses_only_if_the_vehicle_can():
    v = vehicle()
    guided_armed(v)
    velocity(v, -1.0, 0.0, 0.1)
    assert v.guided.speed_ms == pytest.approx(-1.0)      # Rover's speed sign(vx)
    v.advance(v.t + 5.0)
    assert v.state.speed_ms >= v.vehicle.speed_min_ms    # the model's actuator cannot go below its minimum


def test_position_target_drives_there_and_reports_reached():
    v = vehicle()
    guided_armed(v)
    v.handle(GCS(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8,
                                                                 30.0, 20.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)), v.t)
    reached = []
    for k in range(1200):
        v.advance(v.t + 0.1)
        reached += sent(v, "MISSION_ITEM_REACHED")
    assert reached and np.hypot(v.state.pos_ned_m[0] - 30, v.state.pos_ned_m[1] - 20) < 3.0


def test_guided_timeout_stops_and_holds_position():
    v = vehicle(GUID_TIMEOUT=2.0)
    guided_armed(v)
    for k in range(50):
        velocity(v, 1.5, 0.0, 0.0)
        v.advance(v.t + 0.1)
    texts = []
    for k in range(300):
        v.advance(v.t + 0.1)
        texts += [m.text for m in v.pop_outgoing() if m.get_type() == "STATUSTEXT"]
    assert texts == ["target not received last 2.0 secs, stopping"]
    assert v.counters.guided_timeouts == 1 and v.guided.submode == "loiter"
    held = np.array(v.hold_ned_m)
    assert np.linalg.norm(v.state.pos_ned_m - held) < 5.0 and v.state.speed_ms < 0.2


def test_setpoints_dropped_and_counted():
    v = vehicle(SIM_GPS_DELAY=5.0)
    velocity(v, 1.0, 0.0, 0.0)                                  # HOLD: not guided
    assert v.counters.setpoints_not_guided == 1
    v.handle(GCS(M.MAVLink_set_mode_message(1, 1, GUIDED)), 0.0)
    velocity(v, 1.0, 0.0, 0.0)                                  # no EKF origin yet
    assert v.counters.setpoints_no_origin == 1
    v.advance(6.0)
    velocity(v, 1.0, 0.0, 0.0)                                  # disarmed
    assert v.counters.setpoints_disarmed == 1
    command(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    velocity(v, float("nan"), 0.0, 0.0)
    assert v.counters.setpoints_non_finite == 1
    velocity(v, 1.0, 0.0, 0.0, frame=M.MAV_FRAME_GLOBAL_INT)
    assert v.counters.setpoints_bad_frame == 1
    velocity(v, 1.0, 0.0, 0.0, mask=0x0000)                     # position + everything: position wins
    velocity(v, 1.0, 0.0, 0.1, mask=0x01C7)                     # velocity + yaw + yaw rate: no branch
    assert v.counters.setpoints_unsupported_mask == 1
    v.handle(GCS(M.MAVLink_set_position_target_local_ned_message(0, 7, 1, 8, 0x05C7, 0, 0, 0, 1, 0, 0, 0, 0, 0,
                                                                 0, 0)), v.t)
    assert v.counters.wrong_target == 1


def test_set_attitude_target_thrust_is_a_fraction_of_wp_speed():
    v = vehicle(WP_SPEED=1.6)
    guided_armed(v)
    for k in range(100):
        v.handle(GCS(M.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000011, [1, 0, 0, 0], 0, 0, 0.25, 0.5)),
                 v.t)
        v.advance(v.t + 0.1)
    assert v.state.speed_ms == pytest.approx(0.8, abs=1e-3)
    assert float(v.state.rates_rads[0]) == pytest.approx(0.25, abs=1e-3)


def test_empty_mission_and_timesync():
    v = vehicle()
    v.handle(GCS(M.MAVLink_mission_request_list_message(1, 1, 0)), 0.0)
    assert sent(v, "MISSION_COUNT")[0].count == 0
    v.handle(GCS(M.MAVLink_mission_count_message(1, 1, 0, 0)), 0.0)
    assert sent(v, "MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED
    v.advance(2.5)
    v.pop_outgoing()
    v.handle(GCS(M.MAVLink_timesync_message(0, 123456)), 2.5)
    ts = sent(v, "TIMESYNC")[0]
    assert ts.ts1 == 123456 and ts.tc1 == 2_500_000_000


def test_physics_is_the_same_at_any_speedup():
    """The server maps wall time to simulation time; what the vehicle does depends only on the
    simulation time of each input, not on how finely it is advanced (5 ms ticks at 1x vs 50x)."""
    finals = []
    for tick in (0.005 * 1, 0.005 * 50):
        v = vehicle()
        guided_armed(v)
        t = v.t
        for k in range(int(60 / tick)):
            t += tick
            if int(t * 10) != int((t - tick) * 10):   # the outer loop's 10 Hz setpoints, in sim time
                velocity(v, 1.2, 0.0, 0.3 * math.sin(0.1 * t))
            v.advance(t)
        finals.append((v.state.pos_ned_m.copy(), v.state.yaw_rad))
    (p1, y1), (p2, y2) = finals
    assert np.linalg.norm(p1 - p2) < 0.3 and abs(y1 - y2) < 0.05


def test_fast_geodesy_matches_pymap3d():
    import pymap3d
    from sitl.geodesy import LocalGeodetic
    geo = LocalGeodetic(HOME)
    rng = np.random.default_rng(3)
    walk = np.cumsum(rng.normal(0, 3.0, (3000, 2)), axis=0)      # a vehicle wandering ~km
    for n, e in walk[::37]:
        lat, lon, alt = geo.geodetic(n, e)
        lat0, lon0, alt0 = pymap3d.ned2geodetic(n, e, 0.0, *HOME)
        n2, e2, _ = pymap3d.geodetic2ned(lat, lon, alt0, *HOME)
        assert math.hypot(n2 - n, e2 - e) < 1e-3                  # below a millimetre
        assert abs(alt - alt0) < 1e-3


def test_target_broadcasts_its_pose_at_1_hz_on_mavlink_and_for_nmea2000():
    import pymap3d
    from mpf_outer.nmea2000 import TargetFixDecoder
    from sitl.nmea2000 import target_pgns
    from sitl.target_link import ReportSpec, TargetBroadcaster
    # a pose-only target (the default) says its pose only: FOLLOW_TARGET, no GLOBAL_POSITION_INT
    tb = TargetBroadcaster(sysid=100, origin=HOME, period_s=1.0)
    tb.advance(0.0)
    tb.advance(30.0)
    out = tb.pop_outgoing()
    ft = [m for m in out if m.get_type() == "FOLLOW_TARGET"]
    assert len(ft) == 31 and len([m for m in out if m.get_type() == "HEARTBEAT"]) == 31
    assert not [m for m in out if m.get_type() in ("GLOBAL_POSITION_INT", "ATTITUDE")]
    # the last fix is where the model says the target is, 0.5 m/s clockwise on the 60 m circle
    n, e, _ = pymap3d.geodetic2ned(ft[-1].lat * 1e-7, ft[-1].lon * 1e-7, 0.0, *HOME)
    assert math.hypot(n - tb.truth.pos_ned_m[0], e - tb.truth.pos_ned_m[1]) < 0.05
    assert ft[-1].est_capabilities == 0b1001 and all(math.isnan(v) for v in (*ft[-1].vel, *ft[-1].rates))
    fixes = tb.pop_fixes()
    assert len(fixes) == 31
    dec = TargetFixDecoder()
    got = [dec.feed(f, 30.0) for f in target_pgns(fixes[-1], HOME, sid=1)]
    fix = [g for g in got if g is not None][-1]
    assert fix.lat_deg == pytest.approx(ft[-1].lat * 1e-7, abs=2e-7)
    assert fix.heading_rad == pytest.approx(fixes[-1].yaw_rad % (2 * math.pi), abs=2e-4)
    assert fix.sog_ms is None and fix.yaw_rate_rads is None
    # one that reports its velocity and yaw rate (here noise-free) says them too
    tb = TargetBroadcaster(sysid=100, origin=HOME, period_s=1.0, reports=ReportSpec(("velocity", "yaw_rate"), 0.0, 0.0))
    tb.advance(0.0)
    tb.advance(30.0)
    out = tb.pop_outgoing()
    gpi = [m for m in out if m.get_type() == "GLOBAL_POSITION_INT"]
    ft = [m for m in out if m.get_type() == "FOLLOW_TARGET"]
    assert len(gpi) == len(ft) == 31
    assert math.hypot(gpi[-1].vx, gpi[-1].vy) == pytest.approx(50, abs=1)      # cm/s
    assert ft[-1].est_capabilities == 0b1011 and ft[-1].rates[2] == pytest.approx(0.5 / 60, rel=1e-3)
    got = [dec.feed(f, 31.0) for f in target_pgns(tb.pop_fixes()[-1], HOME, sid=2)]
    fix = [g for g in got if g is not None][-1]
    assert fix.sog_ms == pytest.approx(0.5, abs=0.01) and fix.yaw_rate_rads == pytest.approx(0.5 / 60, rel=1e-3)


def test_target_dropouts_and_noise():
    from sitl.target_link import TargetBroadcaster
    tb = TargetBroadcaster(sysid=100, origin=HOME, period_s=1.0, dropout=0.3, pos_noise_m=1.0,
                           rng=np.random.default_rng(5))
    tb.advance(0.0)
    tb.advance(999.5)
    assert tb.fixes_sent + tb.fixes_dropped == 1000
    assert 250 < tb.fixes_dropped < 350


def test_gcs_failsafe_holds_and_reports_critical():
    v = vehicle(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=3.0)
    guided_armed(v)
    hb = GCS(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    for k in range(20):
        v.handle(hb, v.t)
        v.advance(v.t + 0.5)
    assert v.mode == GUIDED and not v.failsafe
    v.pop_outgoing()
    v.advance(v.t + 4.0)                                    # the GCS goes silent
    out = v.pop_outgoing()
    assert v.mode == HOLD and v.failsafe
    assert "GCS Failsafe" in [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert [m for m in out if m.get_type() == "HEARTBEAT"][-1].system_status == M.MAV_STATE_CRITICAL
    v.handle(hb, v.t)
    assert not v.failsafe and "GCS Failsafe Cleared" in [m.text for m in v.pop_outgoing()
                                                           if m.get_type() == "STATUSTEXT"]


def test_a_reboot_is_silent_then_boots_as_at_power_on_where_the_boat_is():
    v = vehicle()
    v.advance(10.0)
    v.set_mode(GUIDED)
    v.armed = True
    v.intervals[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] = 0.1
    pos = v.state.pos_ned_m.copy()
    v.reboot(down_s=3.0)
    v.pop_outgoing()
    v.advance(12.9)
    v.handle(GCS(M.MAVLink_timesync_message(0, 1)), 12.9)
    assert v.pop_outgoing() == []                                         # booting: deaf and mute
    v.advance(14.0)
    out = v.pop_outgoing()
    gpi = [m for m in out if m.get_type() == "GLOBAL_POSITION_INT"]
    assert gpi and gpi[-1].time_boot_ms < 1200                            # its clock starts again
    assert v.mode != GUIDED and not v.armed and v.reboots == 1
    assert v.intervals[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] != 0.1      # the default streams
    assert np.allclose(v.state.pos_ned_m, pos, atol=0.5)


def _gpi_times(v, t_end, dt=0.005):
    times, t = [], v.t
    while t < t_end - 1e-9:
        t += dt
        v.advance(t)
        times += [round(v.t, 6) for m in v.pop_outgoing() if m.get_type() == "GLOBAL_POSITION_INT"]
    return times


def test_a_stream_phase_staggers_the_telemetry_and_phase_zero_keeps_the_old_schedule():
    home = (41.185, -8.705, 0.0)
    plain, late = RoverVehicle(sysid=1, home=home), RoverVehicle(sysid=2, home=home)
    late.set_stream_phase(0.5)
    for v in (plain, late):
        v.advance(1.0)
        v.pop_outgoing()
        v._set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000)
    a, b = _gpi_times(plain, 2.0), _gpi_times(late, 2.0)
    assert a[:3] == pytest.approx([1.005, 1.1, 1.2], abs=1e-6)          # at the next step, then every 0.1 s (as before)
    assert b[:3] == pytest.approx([1.05, 1.15, 1.25], abs=1e-6)         # half a period out of step
    assert len(a) == 11 and len(b) == 10


def test_next_due_says_when_advance_has_work_and_a_message_makes_it_now():
    v = RoverVehicle(sysid=1, home=(41.185, -8.705, 0.0))
    v.advance(2.0)
    assert 2.0 < v.next_due <= 2.0 + 0.05 + 1e-9                       # a telemetry message or a physics step
    v.handle(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            M.MAVLINK_MSG_ID_ATTITUDE, 20_000, 0, 0, 0, 0, 0), 2.0)
    assert v.next_due == -math.inf                                      # worked out again at the next advance
    v.advance(2.001)
    assert v.next_due <= 2.001 + 0.02 + 1e-9
