"""The node's parts that meet the wire, on their own: the autopilot session (profile, engage rules,
stream requests), the own navigation (pose, clocks, reboot), the target and neighbour feeds, the
helm (setpoints to the wire), the control grid and the reports. Messages cross as packed bytes."""

import math
from types import SimpleNamespace

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer import mavlink_adapter as ma
from mpf_outer.autopilot import AutopilotSession
from mpf_outer.config import Limits
from mpf_outer.feeds import NeighbourFeed, TargetFeed
from mpf_outer.helm import Helm
from mpf_outer.latency import PosePredictor
from mpf_outer.node import NodeStats
from mpf_outer.nodeparts import (
    ControlGrid,
    EffectCheck,
    Every,
    Pose,
    Reports,
    SeparationGuard,
    Waiting,
)
from mpf_outer.ownnav import OwnNavigation
from mpf_outer.profiles import PROFILES, px4_custom_mode

from .nodeloop import ORIGIN, Wire

AUTOPILOT = Wire(1, 1)


def _one(msg):
    return AUTOPILOT([msg])[0]


def _heartbeat(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=M.MAV_TYPE_SURFACE_BOAT, mode=0, armed=False):
    flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return _one(M.MAVLink_heartbeat_message(mav_type, autopilot, flags, mode, M.MAV_STATE_ACTIVE, 3))


def _session(**kw):
    sent, said = [], []
    return AutopilotSession(1, emit=sent.append, say=said.append, **kw), sent, said


def _commands(sent):
    return [(m.command, m.param1, m.param2, m.param3) for m in sent if m.get_type() == "COMMAND_LONG"]


# -- the autopilot session -----------------------------------------------------------------

def test_the_session_picks_the_profile_from_the_heartbeat_and_ignores_ground_stations():
    ap, _, _ = _session()
    gcs = _one(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    assert ap.heartbeat(gcs) == ap.IGNORED and ap.profile is None
    assert ap.heartbeat(_heartbeat(mode=15, armed=True)) == ap.HEARD
    assert ap.profile is PROFILES["ardupilot_rover"] and ap.guided
    copter = _one(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3))
    fresh, _, _ = _session()
    assert fresh.heartbeat(copter) == fresh.UNSUPPORTED and fresh.profile is None


def test_the_session_asks_for_each_stream_in_microseconds_and_falls_back_when_refused():
    ap, sent, said = _session()
    ap.heartbeat(_heartbeat())
    ap.pump(0.0)
    assert _commands(sent) == [(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100000.0, 0)]
    ap.ack(M.MAVLink_command_ack_message(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_UNSUPPORTED))
    ap.pump(0.1)
    rds = [m for m in sent if m.get_type() == "REQUEST_DATA_STREAM"]
    assert [(m.req_stream_id, m.req_message_rate, m.start_stop) for m in rds] == [(M.MAV_DATA_STREAM_POSITION, 10, 1)]
    assert "no SET_MESSAGE_INTERVAL for 33" in said[-1].text
    assert _commands(sent)[-1] == (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100000.0, 0)
    # REQUEST_DATA_STREAM has no ACK: on a lossy link it may never have arrived, so it is said again
    # every STREAM_REFRESH_S (the autopilot takes a repeat as a no-op), and not again after a reboot
    from mpf_outer.autopilot import STREAM_REFRESH_S
    for k in range(1, 101):
        ap.pump(0.1 + 0.1 * k)
    position = [m for m in sent if m.get_type() == "REQUEST_DATA_STREAM" and m.req_stream_id == M.MAV_DATA_STREAM_POSITION]
    assert len(position) == 1 + int(10.0 / STREAM_REFRESH_S)    # (the unanswered ATTITUDE's fell back too)
    ap.restarted()
    n = len(sent)
    ap.pump(20.0)
    assert not any(m.get_type() == "REQUEST_DATA_STREAM" for m in sent[n:])


def test_quiet_streams_stops_the_default_streams_the_node_never_reads_after_its_own():
    from mpf_outer.autopilot import QUIET_STREAMS

    for quiet in (False, True):
        ap, sent, _ = _session(quiet_streams=quiet)
        ap.heartbeat(_heartbeat())
        for k in range(12):             # every command acknowledged
            ap.pump(0.1 * k)
            if ap.commands.pending is not None:
                ap.ack(M.MAVLink_command_ack_message(ap.commands.pending.command, M.MAV_RESULT_ACCEPTED))
        stopped = [(c[1], c[2]) for c in _commands(sent) if c[0] == M.MAV_CMD_SET_MESSAGE_INTERVAL and c[2] < 0]
        assert stopped == ([(mid, -1.0) for mid in QUIET_STREAMS] if quiet else [])
        assert _commands(sent)[:3] == [(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us, 0) for mid, us in (
            (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100000.0), (M.MAVLINK_MSG_ID_ATTITUDE, 100000.0),
            (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1000000.0))]


def test_the_session_engages_once_and_leaves_the_vehicle_to_an_operator_who_takes_it():
    ap, sent, _ = _session(auto_engage=True)
    ap.heartbeat(_heartbeat(mode=0))
    ap.engage_step(1.0, fresh=True)
    assert _commands(sent) == [(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0)]
    ap.ack(M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED))
    ap.heartbeat(_heartbeat(mode=15))
    ap.engage_step(2.0, fresh=True)
    assert _commands(sent)[-1][:2] == (M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ap.ack(M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED))
    assert ap.operator_took().text.startswith("mpf: the operator has the vehicle; select GUIDED")
    assert ap.operator_took() is None                      # said once
    n = len(sent)
    ap.heartbeat(_heartbeat(mode=0))
    ap.engage_step(3.0, fresh=True)
    assert len(sent) == n                                  # it does not take the vehicle back
    ap.restarted()                                         # after a reboot it engages by itself again
    ap.engage_step(4.0, fresh=True)
    assert _commands(sent)[-1][:3] == (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)


def test_px4_asks_for_offboard_only_after_setpoints_have_streamed_and_in_main_and_sub_mode():
    ap, sent, _ = _session(auto_engage=True, pre_stream_s=1.0)
    ap.heartbeat(_heartbeat(M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_GROUND_ROVER, mode=px4_custom_mode(3)))
    for t in (0.0, 0.5, 0.9):
        ap.engage_step(t, fresh=True)
    assert _commands(sent) == []
    ap.engage_step(1.0, fresh=True)
    assert _commands(sent) == [(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)]
    assert PROFILES["px4_rover"].set_mode_params(hold=True) == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    assert PROFILES["px4_rover"].is_guided(px4_custom_mode(6, 2)) and not PROFILES["px4_rover"].is_guided(None)


def test_the_session_reads_the_turn_rate_limit_and_says_once_when_ours_asks_more():
    """A fleet file asking 60 deg/s of an ArduPilot limited to 40 deg/s (ATC_STR_RAT_MAX): one
    warning naming both; asked three times 2 s apart while no answer comes; PX4 is not asked."""
    ap, sent, _ = _session()
    ap.heartbeat(_heartbeat())
    for k in range(12):
        ap.pump(0.5 * k)
    asks = [m for m in sent if m.get_type() == "PARAM_REQUEST_READ"]
    assert [(m.param_id, m.param_index, m.target_component) for m in asks] == [("ATC_STR_RAT_MAX", -1, 1)] * 3
    value = lambda v: _one(M.MAVLink_param_value_message(b"ATC_STR_RAT_MAX", v, M.MAV_PARAM_TYPE_REAL32, 50, 7))  # noqa: E731
    said = ap.param_value(value(40.0), Limits(rate_max_rads=math.radians(60.0)))
    assert said.severity == M.MAV_SEVERITY_WARNING and ap.turn_rate_max_dps == 40.0
    assert said.text == ("mpf: [controller.limits] rate_max_rads asks 60 deg/s of an autopilot that allows 40 deg/s "
                         "(ATC_STR_RAT_MAX): the law's sharpest turns will be cut there")
    assert ap.param_value(value(40.0), Limits(rate_max_rads=math.radians(60.0))) is None      # once
    other = _one(M.MAVLink_param_value_message(b"WP_SPEED", 2.0, M.MAV_PARAM_TYPE_REAL32, 50, 3))
    fresh, _, _ = _session()
    fresh.heartbeat(_heartbeat())
    assert fresh.param_value(other, Limits()) is None and fresh.turn_rate_max_dps is None
    assert fresh.param_value(value(120.0), Limits()) is None and fresh.turn_rate_max_dps == 120.0   # within
    px4, sent4, _ = _session()
    px4.heartbeat(_heartbeat(autopilot=M.MAV_AUTOPILOT_PX4, mav_type=M.MAV_TYPE_GROUND_ROVER))
    px4.pump(0.0)
    assert not [m for m in sent4 if m.get_type() == "PARAM_REQUEST_READ"]


def test_a_node_on_a_sitl_rover_limited_below_its_law_warns_once():
    from .nodeloop import Loop

    loop = Loop(auto_engage=True)
    loop.vehicle.params.set("ATC_STR_RAT_MAX", 40.0)     # our law's default limit is 1 rad/s = 57 deg/s
    loop.run(5.0)
    warn = [t for t in loop.node.log if "ATC_STR_RAT_MAX" in t]
    assert warn == ["mpf: [controller.limits] rate_max_rads asks 57 deg/s of an autopilot that allows 40 deg/s "
                    "(ATC_STR_RAT_MAX): the law's sharpest turns will be cut there"]


def test_the_origin_is_asked_again_until_it_comes():
    ap, sent, _ = _session()
    ap.heartbeat(_heartbeat())
    for t in (6.0, 8.0, 12.0):
        ap.ask_origin(t)
        ap.commands.pump(t)
        ap.ack(M.MAVLink_command_ack_message(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED))
    assert [c[:2] for c in _commands(sent)] == [(M.MAV_CMD_REQUEST_MESSAGE, 49.0)] * 2       # at 6 s and 12 s
    ap.origin_heard()
    ap.ask_origin(20.0)
    assert not ap.busy


# -- the own navigation ---------------------------------------------------------------------

def _gpi(t_ms, north, east, vn=1.0, ve=0.0):
    lat, lon, alt = pymap3d.ned2geodetic(north, east, 0.0, *ORIGIN)
    return _one(M.MAVLink_global_position_int_message(t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                      int(alt * 1000), 0, int(vn * 100), int(ve * 100), 0, 65535))


def _attitude(yaw, rate=0.0):
    return _one(M.MAVLink_attitude_message(0, 0.0, 0.0, yaw, 0.0, 0.0, rate))


def test_own_navigation_makes_a_pose_after_the_first_attitude_and_unwraps_the_heading():
    nav = OwnNavigation(ORIGIN, latency_compensation=False)
    assert nav.handle("GLOBAL_POSITION_INT", _gpi(1000, 10.0, 5.0), 5.0) is None and nav.pose is None
    for yaw in (3.0, -3.0):                                 # across +-pi: 2 pi - 6 rad further, not -6 rad
        assert nav.handle("ATTITUDE", _attitude(yaw, 0.2), 5.05) is None
    assert nav.heading_unwrapped_rad == pytest.approx(3.0 + (2 * math.pi - 6.0))
    nav.handle("GLOBAL_POSITION_INT", _gpi(1100, 10.0, 5.0), 5.15)
    nav.handle("GLOBAL_POSITION_INT", _gpi(1200, 10.0, 5.0), 5.4)
    p = nav.pose
    assert p.t_s == pytest.approx(5.25) and p.yaw_rad == -3.0 and p.yaw_rate_rads == pytest.approx(0.2)   # least delay: 4.05 s
    assert np.allclose(p.pos_ned_m, [10.0, 5.0], atol=0.02) and nav.pose_new and nav.achieved == (1.0, p.yaw_rate_rads)
    assert nav.handle("ATTITUDE", _attitude(float("nan")), 5.3) == OwnNavigation.INVALID


def test_own_navigation_drops_a_forged_stamp_and_starts_over_on_a_reboot():
    nav = OwnNavigation(ORIGIN)
    nav.handle("ATTITUDE", _attitude(0.0), 0.0)
    for k in range(5):
        assert nav.handle("GLOBAL_POSITION_INT", _gpi(100_000 + 100 * k, 0.0, 0.0), 10.0 + 0.1 * k) is None
    assert nav.handle("GLOBAL_POSITION_INT", _gpi(900_000, 0.0, 0.0), 10.5) == OwnNavigation.INVALID
    results = [nav.handle("GLOBAL_POSITION_INT", _gpi(100 * k, 0.0, 0.0), 11.0 + 0.1 * k) for k in range(5)]
    assert results == [OwnNavigation.INVALID] * 4 + [OwnNavigation.REBOOTED]
    assert nav.pose.t_s == pytest.approx(11.4) and nav.timesync.rtt_s is None     # the new clock's first pose


def test_own_navigation_takes_the_fleet_time_and_its_own_timesync_answers_only():
    nav = OwnNavigation(ORIGIN)
    assert nav.handle("SYSTEM_TIME", _one(M.MAVLink_system_time_message(0, 0)), 1.0) is None
    assert nav.fleet_offset_s is None                       # 0: no time yet
    nav.handle("SYSTEM_TIME", _one(M.MAVLink_system_time_message(1_700_000_000_500_000, 0)), 3.0)
    assert nav.fleet_offset_s == pytest.approx(3.0 - 1_700_000_000.5)
    req = nav.timesync_request(4.0)[0]
    assert nav.timesync_request(4.2) == []
    assert nav.handle("TIMESYNC", _one(M.MAVLink_timesync_message(2_000_000_000, req.ts1 + 1)), 4.1) \
        == OwnNavigation.IGNORED
    assert nav.handle("TIMESYNC", _one(M.MAVLink_timesync_message(2_000_000_000, req.ts1)), 4.2) is None
    assert nav.link_delay_s == pytest.approx(0.1)
    assert OwnNavigation(ORIGIN, latency_compensation=False).timesync_request(0.0) == []


# -- the feeds --------------------------------------------------------------------------------

class _Estimator:
    def __init__(self):
        self.fixes, self.extras, self.accept = [], [], True

    def update(self, t, pos, heading, **extra):
        self.fixes.append((t, tuple(pos), heading))
        self.extras.append(extra)
        return self.accept


def test_the_target_feed_prefers_follow_target_and_uses_the_course_only_when_moving():
    est = _Estimator()
    feed = TargetFeed(est, ORIGIN, cog_min_speed_ms=0.5, fields=())
    assert feed.handle("GLOBAL_POSITION_INT", _gpi(2000, 30.0, 0.0, vn=0.0, ve=1.0), 7.0) == TargetFeed.FIX
    assert feed.handle("GLOBAL_POSITION_INT", _gpi(3000, 30.0, 1.0, vn=0.2, ve=0.0), 8.0) == TargetFeed.FIX
    (t1, p1, h1), (t2, _, h2) = est.fixes
    assert (t1, t2) == (7.0, 8.0) and h1 == pytest.approx(math.pi / 2) and h2 is None
    lat, lon, _ = pymap3d.ned2geodetic(40.0, 0.0, 0.0, *ORIGIN)
    ft = _one(M.MAVLink_follow_target_message(9000, 1, int(lat * 1e7), int(lon * 1e7), 0.0, [0.0] * 3, [0.0] * 3,
                                              [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 0))
    assert feed.handle("FOLLOW_TARGET", ft, 9.0) == TargetFeed.FIX
    assert feed.handle("GLOBAL_POSITION_INT", _gpi(4000, 30.0, 0.0), 10.0) == TargetFeed.IGNORED
    assert feed.handle("GLOBAL_POSITION_INT", _gpi(10000, 30.0, 0.0), 14.1) == TargetFeed.FIX   # 5 s on
    bad = _one(M.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 65535))
    assert feed.handle("GLOBAL_POSITION_INT", bad, 15.0) == TargetFeed.REJECTED
    assert TargetFeed.FIX in vars(NodeStats()) and TargetFeed.REJECTED in vars(NodeStats())


def test_the_target_feed_takes_nmea2000_with_heading_else_course():
    from mpf_outer.nmea2000 import TargetFix
    est = _Estimator()
    feed = TargetFeed(est, ORIGIN, fields=())
    lat, lon, _ = pymap3d.ned2geodetic(0.0, 20.0, 0.0, *ORIGIN)
    assert feed.n2k(TargetFix(3.0, lat, lon, None, 4.0, 1.0, None, 7), 3.0) == TargetFeed.FIX
    est.accept = False                                      # outside the estimator's gate
    assert feed.n2k(TargetFix(4.0, lat, lon, 1.0, None, None, None, 7), 4.0) == TargetFeed.REJECTED
    (t, pos, heading), (_, _, own) = est.fixes
    assert own == 1.0                                       # its own heading first
    assert t == 3.0 and np.allclose(pos, (0.0, 20.0), atol=1e-6) and heading == pytest.approx(4.0 - 2 * math.pi)


def _follow_target(t_ms, north, east, caps, vel=(float("nan"),) * 3, rates=(0.0, 0.0, float("nan")), yaw=0.0):
    lat, lon, _ = pymap3d.ned2geodetic(north, east, 0.0, *ORIGIN)
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return _one(M.MAVLink_follow_target_message(t_ms, caps, int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0,
                                                list(vel), [0.0] * 3, q, list(rates), [0.0] * 3, 0))


def test_the_target_feed_fuses_what_the_target_reports_and_counts_what_it_cannot_use():
    est, ignored = _Estimator(), []
    feed = TargetFeed(est, ORIGIN, count=ignored.append)
    # FOLLOW_TARGET with position, velocity and attitude + rates valid: all of it goes in
    feed.handle("FOLLOW_TARGET", _follow_target(1000, 0.0, 0.0, 0b1011, vel=(1.0, 0.5, 0.0), rates=(0, 0, 0.05)), 1.2)
    assert est.extras[-1] == {"vel_ned_ms": (1.0, 0.5), "yaw_rate_rads": pytest.approx(0.05)} and ignored == []
    # position and heading only (bit 1 clear, a NaN rate): the fields are left out and counted
    feed.handle("FOLLOW_TARGET", _follow_target(2000, 1.0, 0.0, 0b1001, yaw=0.3), 2.2)
    assert est.extras[-1] == {} and est.fixes[-1][2] == pytest.approx(0.3, abs=1e-6)
    assert ignored == [TargetFeed.FIELD_IGNORED] * 2
    # the target's ATTITUDE yawspeed stands in for a rate FOLLOW_TARGET does not carry, while fresh
    feed.handle("ATTITUDE", _one(M.MAVLink_attitude_message(0, 0.0, 0.0, 0.3, 0.0, 0.0, -0.02)), 2.9)
    feed.handle("FOLLOW_TARGET", _follow_target(3000, 2.0, 0.0, 0b0011, vel=(1.0, 0.0, 0.0)), 3.2)
    assert est.extras[-1] == {"vel_ned_ms": (1.0, 0.0), "yaw_rate_rads": pytest.approx(-0.02)}
    feed.handle("FOLLOW_TARGET", _follow_target(5000, 4.0, 0.0, 0b0011, vel=(99.0, 0.0, 0.0)), 5.2)
    assert est.extras[-1] == {} and len(ignored) == 3       # 99 m/s: garbage; the ATTITUDE is stale now
    only_pose = TargetFeed(_Estimator(), ORIGIN, fields=())
    only_pose.handle("FOLLOW_TARGET", _follow_target(1000, 0.0, 0.0, 0b1011, vel=(1.0, 0.5, 0.0)), 1.2)
    assert only_pose.estimator.extras == [{}]


def test_with_the_targets_own_clock_a_fix_is_stamped_at_its_sample_time_not_its_arrival():
    est = _Estimator()
    feed = TargetFeed(est, ORIGIN, fields=())
    fleet_offset = 5.0 - 1_700_000_000.0                     # our clock minus fleet time
    feed.handle("GLOBAL_POSITION_INT", _gpi(10_000, 0.0, 0.0), 12.0)    # no target clock yet: least delay
    assert est.fixes[-1][0] == 12.0
    st = _one(M.MAVLink_system_time_message(int((1_700_000_000.0 + 4.0) * 1e6), 11_000))   # boot 11 s = fleet 4 s
    assert feed.handle("SYSTEM_TIME", st, 12.5, fleet_offset) is None
    feed.handle("GLOBAL_POSITION_INT", _gpi(12_000, 1.0, 0.0), 13.0, fleet_offset)       # sampled at fleet 5 s
    assert est.fixes[-1][0] == pytest.approx(5.0 + 5.0)       # = our 10 s: 3 s of link delay taken out
    feed.handle("GLOBAL_POSITION_INT", _gpi(13_000, 2.0, 0.0), 14.0, None)               # no fleet time: as before
    assert est.fixes[-1][0] == pytest.approx(13.0 + 1.0)       # the least delay seen: 1 s


def test_the_neighbour_feed_places_fleet_stamps_and_refuses_the_future():
    got = []
    ctrl = SimpleNamespace(receive_neighbour=lambda *a: got.append(a) or True)
    feed = NeighbourFeed(ctrl)
    msg = Wire(2, 191)([ma.neighbour_message(123.456789, 0.5, 1000.0)])[0]
    assert feed.handle(2, msg, 50.0, None) == NeighbourFeed.IGNORED          # no fleet time yet
    assert feed.handle(2, msg, 50.0, -950.2) == NeighbourFeed.TAKEN
    assert got[0][:3] == (2, pytest.approx(123.456789, abs=1e-5), pytest.approx(0.5))
    assert got[0][3] == pytest.approx(49.8)
    assert feed.handle(2, msg, 47.0, -950.0) == NeighbourFeed.REJECTED       # 3 s in our future
    assert {NeighbourFeed.TAKEN, NeighbourFeed.REJECTED} <= set(vars(NodeStats()))


# -- the helm ---------------------------------------------------------------------------------

def _helm(min_sep=0.0):
    applied, sent, said = [], [], []
    ctrl = SimpleNamespace(config=SimpleNamespace(limits=Limits()), applied=lambda v, r: applied.append((v, r)))
    sep = SeparationGuard(1, min_sep, 2 * min_sep, 0.3)
    stats = NodeStats()
    helm = Helm(ctrl, sep, EffectCheck(5.0), PosePredictor(), stats, 1, 10.0, emit=sent.append,
                tell=lambda *s: said.extend(s))
    return helm, sep, stats, applied, sent, said


def _sp(speed, rate):
    return SimpleNamespace(speed_ms=speed, yaw_rate_rads=rate)


def test_the_helm_sends_the_rover_setpoint_and_integrates_the_px4_heading():
    helm, _, stats, _, sent, _ = _helm()
    pose = Pose(0.0, np.zeros(2), 0.0, np.zeros(2), 0.0)
    helm.engaged(0.0, 0.0)
    helm.steer(0.5, PROFILES["ardupilot_rover"], _sp(1.2, 0.2), pose, 0.0, (0.0, 0.0))
    m = sent[-1]
    assert (m.type_mask, m.vx, m.vy, m.yaw_rate, m.time_boot_ms) == (0x05C7, pytest.approx(1.2), 0.0,
                                                                     pytest.approx(0.2), 500)
    helm.steer(0.6, PROFILES["px4_rover"], _sp(1.0, 0.2), pose, 0.0, (0.0, 0.0))
    assert helm.heading_cmd == pytest.approx(0.04)         # two steps of 0.2 rad/s at 10 Hz
    assert math.atan2(sent[-1].vy, sent[-1].vx) == pytest.approx(0.04) and stats.setpoints_sent == 2
    assert helm.applied == (1.0, 0.2)


def test_the_helm_refuses_a_non_finite_setpoint_and_slows_for_a_vehicle_ahead():
    helm, sep, stats, applied, sent, said = _helm(min_sep=5.0)
    pose = Pose(0.0, np.zeros(2), 0.0, np.zeros(2), 0.0)
    helm.engaged(0.0, 0.0)
    helm.steer(0.1, PROFILES["ardupilot_rover"], _sp(float("nan"), 0.0), pose, 0.0, (0.0, 0.0))
    assert sent == [] and stats.setpoints_refused == 1
    sep.heard(2, 0.2, np.array([7.5, 0.0]))                 # 7.5 m ahead: half way from 10 m to 5 m
    helm.steer(0.2, PROFILES["ardupilot_rover"], _sp(1.2, 0.0), pose, 0.0, (0.0, 0.0))
    assert sent[-1].vx == pytest.approx(0.6) and applied == [(pytest.approx(0.6), (0.0,))]
    assert stats.separation_steps == 1 and "slowing" in said[0].text


# -- grid, periods, reports, waiting --------------------------------------------------------

def test_the_control_grid_takes_a_pose_early_waits_half_a_period_without_and_counts_late_steps():
    g = ControlGrid(10.0)
    g.restart(1.0)
    assert g.take(0.94, pose_new=False) is None and g.take(0.96, pose_new=True) == (False, 0.0)
    assert g.next == pytest.approx(1.09)                    # locked towards the pose, a tenth of a period at most
    assert g.take(1.10, pose_new=False) is None            # no pose: half a period late
    late, engaged = g.take(1.15, pose_new=False)
    assert not late and engaged == pytest.approx(0.19)
    assert g.take(1.35, pose_new=True) == (True, pytest.approx(0.2))   # woke late: counted, 2 periods at most
    assert g.next == pytest.approx(1.45)                    # more than a period behind: restarted


def test_every_and_the_reports():
    e = Every(1.0)
    assert [e.due(t) for t in (0.0, 0.5, 1.0 - 1e-10, 1.5, 1.9)] == [True, False, True, False, False]
    r = Reports(1.0, 0.5, has_neighbours=True)
    values = r.operator(2.0, lambda: ((b"mpf_err", float("nan")), (b"mpf_gamma", 3.5)))
    assert [(m.name, m.value, m.time_boot_ms) for m in values] == [("mpf_gamma", 3.5, 2000)]
    assert r.operator(2.5, lambda: 1 / 0) == []             # not due: the values are not even worked out
    nb, = r.neighbour(2.0, 10.0, 0.5, fleet_offset_s=-100.0)
    assert nb.time_usec == 102_000_000 and nb.x + nb.y == pytest.approx(10.0)
    with pytest.raises(ma.SetpointError):
        r.neighbour(3.0, float("inf"), 0.5, None)
    assert Reports(1.0, 1.0, has_neighbours=False).neighbour(0.0, 1.0, 0.0, None) == []
    assert [s.text for s in r.heard({2, 3})] == ["mpf: neighbour 2 heard: joined", "mpf: neighbour 3 heard: joined"]
    assert [s.text for s in r.heard({3})] == ["mpf: neighbour 2 silent: dropped"]


def test_waiting_says_what_is_missing_after_ten_seconds_and_again_when_it_changes():
    w = Waiting()
    assert w.began_at(3.0) == 3.0 and w.began_at(9.0) == 3.0
    assert w.missing(3.0, ["target"]) is None and w.missing(13.0, ["target"]) is None
    assert w.missing(13.5, ["target"]).text == "mpf: waiting for target"
    assert w.missing(14.0, ["target"]) is None
    assert w.missing(15.0, ["target", "position"]).text == "mpf: waiting for target, position"
    w.start()
    assert w.began is None and w.missing(20.0, ["target"]) is None
