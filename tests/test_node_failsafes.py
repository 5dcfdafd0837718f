"""The node's failsafes, neighbour links and stream requests, in memory against
the SITL vehicle and target, with what goes on the wire checked."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.estimator import TargetEstimator
from mpf_outer.node import NodeConfig
from sitl.rover import GUIDED, HOLD
from sitl.target import StraightTarget
from sitl.target_link import TargetBroadcaster

from .nodeloop import ORIGIN, FleetLoop, Loop, Wire


def _config(**kw):
    return NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, **kw)


# -- neighbours --------------------------------------------------------------------------------

def test_consensus_across_node_clocks_that_share_only_the_fleet_time():
    # three nodes started at unrelated moments: their clocks differ by 37 s and 1000 s, and only
    # the vehicles' SYSTEM_TIME (the fleet's time base) relates them
    fl = FleetLoop(clock_offsets=(0.0, 37.2, 1000.0))
    fl.run(150.0)
    assert all(n.state == "engaged" for n in fl.nodes)
    assert all(n.stats.neighbour_messages > 250 and n.stats.neighbour_rejected == 0 for n in fl.nodes)
    assert fl.gamma_spread() < 0.3
    # each node holds the others' values stamped on its own clock, less than one period old
    for k, node in enumerate(fl.nodes):
        now = fl.t + fl.offsets[k]
        for held in node.controller.neighbours._table.values():
            assert -1e-3 <= now - held.t_stamp < 1.0 + 0.2          # (stamps travel in whole microseconds)


def test_without_the_fleet_time_the_stamps_would_not_meet():
    # the control for the test above: sender clocks taken at face value would be 1000 s apart,
    # so the far node's values would all be timed out
    fl = FleetLoop(clock_offsets=(0.0, 37.2, 1000.0))
    fl.run(20.0)
    raw_age = fl.t + fl.offsets[0] - (fl.t + fl.offsets[2])
    assert abs(raw_age) > fl.nodes[0].controller.neighbours.timeout_s


def test_a_silent_neighbour_is_dropped_and_rejoins():
    fl = FleetLoop()
    fl.mute(2, 150.0, 180.0)                 # after the formation has converged (about 130 s)
    fl.run(240.0)
    log = fl.nodes[0].log
    dropped = [s for s in log if s == "mpf: neighbour 2 silent: dropped"]
    assert len(dropped) == 1 and log.index(dropped[0]) < len(log) - 1
    assert log.count("mpf: neighbour 2 heard: joined") == 2     # at the start, and after the silence
    assert fl.gamma_spread() < 0.3


# -- separation ----------------------------------------------------------------------------------

def _other_vehicle(lp, distance_m, bearing_rel_rad, t_on=0.0, t_off=math.inf):
    """A GLOBAL_POSITION_INT from fleet vehicle 2 placed relative to vehicle 1's true pose."""
    import pymap3d
    w = Wire(2, 1)

    def inject(t):
        if not t_on <= t < t_off or int(round(t / 0.02)) % 5:
            return []
        st = lp.vehicle.state
        yaw = math.atan2(st.R[1, 0], st.R[0, 0]) + bearing_rel_rad
        n, e = st.pos_ned_m + distance_m * np.array([math.cos(yaw), math.sin(yaw)])
        lat, lon, alt = pymap3d.ned2geodetic(n, e, 0.0, *ORIGIN)
        return w([M.MAVLink_global_position_int_message(int(t * 1000), int(lat * 1e7), int(lon * 1e7), 0, 0,
                                                        0, 0, 0, 0)])
    return inject


@pytest.mark.parametrize("distance, bearing, expect", [
    (3.0, 0.0, "stop"), (7.5, 0.0, "half"), (3.0, math.pi, "free"), (20.0, 0.0, "free")])
def test_minimum_separation(distance, bearing, expect):
    lp = Loop(config=_config(fleet_sysids=(1, 2), min_separation_m=5.0, slow_separation_m=10.0))
    lp.engage_by_operator()
    lp.run(60.0)
    lp.inject = _other_vehicle(lp, distance, bearing, t_on=60.0, t_off=70.0)
    law, law_rates, sent = [], [], []
    for _ in range(100):
        lp.run(0.1)
        if lp.node.last_setpoint is not None and lp.t > 61.0:
            law.append(lp.node.last_setpoint.speed_ms)
            law_rates.append(lp.node.last_setpoint.yaw_rate_rads)
            sent.append(lp.node.applied)
    speeds = np.array([s for s, _ in sent])
    if expect == "stop":
        assert np.all(speeds == 0.0)                               # (turning in place is allowed)
        assert [r for _, r in sent] == pytest.approx([sp for sp in law_rates])
        assert any(s.startswith("mpf: separation 3.0 m") for s in lp.node.log)
        assert lp.node.controller._applied_speed == 0.0          # the observer sees the stop
    elif expect == "half":
        assert speeds == pytest.approx(0.5 * np.array(law), abs=0.05)
        assert lp.node.stats.separation_steps > 0
    else:
        assert speeds == pytest.approx(np.array(law)) and lp.node.stats.separation_steps == 0
    lp.run(10.0)                                                   # the other vehicle has gone
    if expect != "free":
        assert lp.node.log[-1] == "mpf: separation restored"
        assert lp.node.applied[0] > 0.3
    wire = [m for _, m in lp.setpoints_since(61.0)]
    assert all(math.isfinite(m.vx) and 0.0 <= m.vx <= np.float32(1.7) for m in wire)   # 1.7 as float32


# -- target --------------------------------------------------------------------------------------

def test_an_implausibly_fast_target_is_never_engaged_on():
    lp = Loop(config=_config(target_max_speed_ms=5.0), auto_engage=True)
    lp.target = TargetBroadcaster(sysid=100, origin=ORIGIN, model=StraightTarget(speed_ms=8.0, heading_rad=0.3))
    lp.engage_by_operator()
    lp.run(30.0)
    assert lp.node.state == "wait_position" and lp.setpoints_since(0.0) == []


def _shift_target_fixes(lp, north_m_at):
    """Move every target fix north by ``north_m_at(t)`` metres (a target that suddenly races off)."""
    inner = lp.target.pop_outgoing

    def shifted():
        out = inner()
        for m in out:
            if m.get_type() in ("GLOBAL_POSITION_INT", "FOLLOW_TARGET"):
                m.lat += int(north_m_at(lp.t) / 111_320.0 * 1e7)
        return out
    lp.target.pop_outgoing = shifted


def test_a_target_that_races_off_is_implausible_and_the_vehicle_holds():
    lp = Loop(config=_config(target_max_speed_ms=5.0))
    lp.engage_by_operator()
    _shift_target_fixes(lp, lambda t: 8.0 * max(0.0, t - 100.0))
    lp.run(100.0)
    assert lp.node.state == "engaged" and not any(s.startswith("mpf: target") for s in lp.node.log)
    lp.run(30.0)
    assert any(s.startswith("mpf: target implausible (7.") and s.endswith(" m/s): hold") for s in lp.node.log)
    assert lp.node.stats.target_implausible > 0
    sps = [m for _, m in lp.setpoints_since(120.0)]
    assert sps and all(m.vx == 0.0 and m.yaw_rate == 0.0 for m in sps)


def test_a_50_m_outlier_fix_is_rejected_without_a_failsafe():
    lp = Loop()
    lp.engage_by_operator()
    inner = lp.target.pop_outgoing

    def jumpy():
        out = inner()
        if 100.0 <= lp.t < 101.0:
            for m in out:
                if m.get_type() in ("GLOBAL_POSITION_INT", "FOLLOW_TARGET"):
                    m.lat += int(50.0 / 111_320.0 * 1e7)           # 50 m north, once
        return out
    lp.target.pop_outgoing = jumpy
    lp.run(150.0)
    assert lp.node.stats.target_rejected >= 1
    assert not any(s.startswith("mpf: target") for s in lp.node.log)
    assert lp.node.errors[-1][1] < 0.5


class SpyEstimator(TargetEstimator):
    def __init__(self):
        super().__init__()
        self.calls = []

    def update(self, t_fix, pos_ned_m, yaw_rad=None, **reported):
        self.calls.append((t_fix, tuple(pos_ned_m), yaw_rad))
        return super().update(t_fix, pos_ned_m, yaw_rad, **reported)


def _follow_target(t_ms, lat, lon, vel, caps, yaw=0.0):
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return M.MAVLink_follow_target_message(t_ms, caps, lat, lon, 0.0, vel, [0.0] * 3, q, [0.0] * 3, [0.0] * 3, 0)


def _gpi(t_ms, lat, lon, hdg=65535, vn=0, ve=0):
    return M.MAVLink_global_position_int_message(t_ms, lat, lon, 0, 0, vn, ve, 0, hdg)


def test_follow_target_is_preferred_and_an_unknown_heading_falls_back_to_the_course():
    from mpf_outer.node import NodeCore
    lp = Loop()
    spy = SpyEstimator()
    # a node that fuses no reported field: the heading's choice alone (the velocities here jump)
    node = NodeCore(_config(target_fields=()), lp.node.controller, spy)
    w = Wire(100, 1)
    lat, lon = int(41.1855e7), int(-8.7045e7)
    # position + velocity, no attitude: 1 m/s due east -> the course, 90 degrees
    node.handle(w([_follow_target(1000, lat, lon, [0.0, 1.0, 0.0], caps=0b011)])[0], 1.0)
    node.handle(w([_gpi(1000, lat, lon, hdg=4500)])[0], 1.05)       # ignored: FOLLOW_TARGET is coming
    # slower than cog_min_speed_ms: no heading at all, left to the estimator
    node.handle(w([_follow_target(2000, lat + 10, lon, [0.2, 0.0, 0.0], caps=0b011)])[0], 2.0)
    # attitude valid: the quaternion's yaw
    node.handle(w([_follow_target(3000, lat + 20, lon, [0.2, 0.0, 0.0], caps=0b1011, yaw=1.5)])[0], 3.0)
    node.handle(w([_follow_target(4000, 0, 0, [0.0, 0.0, 0.0], caps=0b011)])[0], 4.0)   # lat = lon = 0: no fix
    assert len(spy.calls) == 3
    assert spy.calls[0][2] == pytest.approx(math.pi / 2)
    assert spy.calls[1][2] is None
    assert spy.calls[2][2] == pytest.approx(1.5)
    assert node.stats.target_rejected == 1 and node.stats.ignored == 1
    # once FOLLOW_TARGET has stopped for a while, GLOBAL_POSITION_INT is used (hdg 65535: unknown)
    node.handle(w([_gpi(20000, lat + 30, lon, vn=0, ve=-80)])[0], 20.0)
    assert len(spy.calls) == 4 and spy.calls[3][2] == pytest.approx(-math.pi / 2)


# -- stream requests -----------------------------------------------------------------------------

class Script:
    """A scripted autopilot: the node's messages out, chosen replies in."""

    def __init__(self, node, autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=M.MAV_TYPE_SURFACE_BOAT):
        self.node, self.w = node, Wire(1, 1)
        self.autopilot, self.type = autopilot, mav_type
        self.t = 0.0

    def heartbeat(self, custom_mode=4, armed=False):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(M.MAVLink_heartbeat_message(self.type, self.autopilot, base, custom_mode, M.MAV_STATE_ACTIVE, 3))

    def send(self, msg):
        self.node.handle(self.w([msg])[0], self.t)

    def step(self, dt=0.1):
        self.t += dt
        self.node.poll(self.t)
        return Wire(1, 191)(self.node.pop_outgoing())


def test_set_message_interval_refused_or_unanswered_falls_back_to_request_data_stream():
    from mpf_outer.node import NodeCore
    lp = Loop()
    node = NodeCore(_config(command_retry_s=0.5, command_attempts=3), lp.node.controller, lp.node.estimator)
    ap = Script(node)
    ap.heartbeat()
    out = ap.step()
    cmd = [m for m in out if m.get_type() == "COMMAND_LONG"]
    assert len(cmd) == 1 and cmd[0].command == M.MAV_CMD_SET_MESSAGE_INTERVAL
    assert cmd[0].param1 == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and cmd[0].param2 == 100_000
    assert cmd[0].target_system == 1 and cmd[0].target_component == 1
    ap.send(M.MAVLink_command_ack_message(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_UNSUPPORTED))
    out = ap.step()
    rds = [m for m in out if m.get_type() == "REQUEST_DATA_STREAM"]
    assert len(rds) == 1 and rds[0].req_stream_id == M.MAV_DATA_STREAM_POSITION
    assert rds[0].req_message_rate == 10 and rds[0].start_stop == 1 and rds[0].target_system == 1
    nxt = [m for m in out if m.get_type() == "COMMAND_LONG"]
    assert nxt[0].param1 == M.MAVLINK_MSG_ID_ATTITUDE and nxt[0].confirmation == 0
    # no answer at all: resent (confirmation counts up), then given up and the fallback used
    sent = []
    for _ in range(20):
        sent += ap.step()
    retries = [m for m in sent if m.get_type() == "COMMAND_LONG" and m.param1 == M.MAVLINK_MSG_ID_ATTITUDE]
    assert [m.confirmation for m in retries] == [1, 2]
    assert any(m.get_type() == "REQUEST_DATA_STREAM" and m.req_stream_id == M.MAV_DATA_STREAM_EXTRA1 for m in sent)
    assert any("not acknowledged" in s for s in node.log)


# -- own telemetry, bad telemetry, other systems ----------------------------------------------------

def test_stale_own_telemetry_stops_the_setpoints_and_they_resume():
    lp = Loop()
    lp.engage_by_operator()
    lp.run(30.0)
    assert lp.node.state == "engaged"
    lp.vehicle_out = lp.vehicle.pop_outgoing
    silent = {"on": True}
    lp.vehicle.pop_outgoing = lambda: [] if silent["on"] else lp.vehicle_out()
    t0 = lp.t
    lp.run(5.0)
    late = [t for t, _ in lp.setpoints_since(t0 + lp.node.config.telemetry_timeout_s + 0.1 + 1e-6)]
    assert late == [] and "mpf: wait_guided: own telemetry stale; setpoints stopped" in lp.node.log
    silent["on"] = False
    lp.run(5.0)
    assert lp.node.state == "engaged" and len(lp.setpoints_since(lp.t - 2.0)) >= 18


def _setpoints(lp):
    return [(round(t, 3), m.vx, m.yaw_rate) for t, m in lp.setpoints_since(0.0)]


def test_nan_attitude_is_counted_and_changes_nothing():
    clean = Loop()
    clean.engage_by_operator()
    clean.run(60.0)
    lp = Loop()
    lp.engage_by_operator()
    w = Wire(1, 1)
    lp.inject = lambda t: w([M.MAVLink_attitude_message(int(t * 1000), 0.0, 0.0, float("nan"), 0.0, 0.0, 0.0)])
    lp.run(60.0)
    assert lp.node.stats.invalid_telemetry == 3000
    assert _setpoints(lp) == _setpoints(clean) and len(_setpoints(lp)) > 500


def test_other_systems_and_components_on_the_link_are_ignored():
    clean = Loop()
    clean.engage_by_operator()
    clean.run(60.0)
    lp = Loop()
    lp.engage_by_operator()
    other, gcs = Wire(7, 1), Wire(1, 190)
    hold = M.MAVLink_heartbeat_message(M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, M.MAV_STATE_ACTIVE, 3)
    gpi = M.MAVLink_global_position_int_message(0, int(41.2e7), int(-8.7e7), 0, 0, 0, 0, 0, 0)
    lp.inject = lambda t: other([hold, gpi]) + gcs([hold, gpi])
    lp.run(60.0)
    assert lp.node.state == "engaged" and lp.node.vehicle_mode == 15
    assert lp.node.stats.ignored >= 4 * 3000 and not lp.node.separation.others
    assert _setpoints(lp) == _setpoints(clean) and len(_setpoints(lp)) > 500


def test_a_vehicle_that_ignores_its_setpoints_is_reported():
    lp = Loop()
    lp.engage_by_operator()
    lp.drop_to_vehicle = lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    lp.run(30.0)
    assert lp.node.stats.ignored_setpoint_reports == 1
    texts = [m.text for _, m in lp.sent("STATUSTEXT")]
    assert any(t.startswith("mpf: vehicle ignores setpoints: speed") for t in texts)


def test_a_late_node_joins_the_formation_where_it_is():
    # node 3 starts 120 s after the others (a late start, or a restart): it takes the formation's
    # path variable instead of pulling the others back to its own gamma0 = 0
    fl = FleetLoop(start_times=(0.0, 0.0, 120.0))
    fl.run(125.0)
    late = fl.nodes[2]
    assert any(s.startswith("mpf: joined the formation at gamma") for s in late.log)
    early_gammas = [n.controller.gamma for n in fl.nodes[:2]]
    assert abs(late.controller.gamma - sum(early_gammas) / 2) < 5.0 and min(early_gammas) > 50.0
    fl.run(120.0)                            # (the others' own transient ends at about 210 s)
    assert fl.gamma_spread() < 0.3


def test_two_vehicles_nose_to_nose_stop_turn_in_place_and_part():
    from sitl.rover import StartPose
    fl = FleetLoop(phases_deg=(0.0, 180.0), clock_offsets=(0.0, 0.0), start_times=(0.0, 0.0),
                   starts=[StartPose(0.0, 0.0, 0.0), StartPose(2.5, 0.0, math.pi)],
                   node_kwargs={"min_separation_m": 3.0})
    closest = math.inf
    for _ in range(60):
        fl.run(0.5)
        a, b = (v.state.pos_ned_m for v in fl.vehicles)
        closest = min(closest, float(np.linalg.norm(a - b)))
    assert all("mpf: separation 2.5 m: slowing" in n.log and "mpf: separation restored" in n.log for n in fl.nodes)
    assert closest > 1.5                                                        # they never touched
    a, b = (v.state.pos_ned_m for v in fl.vehicles)
    assert np.linalg.norm(a - b) > 10.0


@pytest.mark.parametrize("sysid, other, gives_way", [(2, 1, True), (1, 2, False)])
def test_a_nose_to_nose_deadlock_is_broken_by_the_higher_id(sysid, other, gives_way):
    # both laws point at each other (rate 0): only the tie-break can part them
    from mpf_outer.nodeparts import DEADLOCK_S, SeparationGuard
    guard = SeparationGuard(sysid, min_m=3.0, slow_m=6.0, turn_rate_rads=1.0)
    pos, yaw = np.array([0.0, 0.0]), 0.0
    rates, said = [], []
    for k in range(200):
        t = 0.1 * k
        guard.heard(other, t, np.array([2.0, 0.3]))          # 2 m ahead, a little to the right
        factor, rate, s = guard.step(t, pos, yaw, 0.0)
        said += [x.text for x in s]
        assert factor == 0.0
        rates.append((t, rate))
    before = [r for t, r in rates if t <= DEADLOCK_S]
    after = [r for t, r in rates if t > DEADLOCK_S + 0.1]
    assert all(r == 0.0 for r in before)
    if gives_way:
        assert all(r == -1.0 for r in after)                 # away from the other (it is to the right)
        assert any("nose to nose with 1: turning away" in s for s in said)
    else:
        assert all(r == 0.0 for r in after)                  # the lower id waits for the other to leave


# -- the target on NMEA 2000 ---------------------------------------------------------------------------

def test_the_target_on_nmea_2000_alone_drives_the_node_onto_its_path():
    from mpf_outer.nmea2000 import TargetFixDecoder
    from sitl.nmea2000 import target_pgns
    from mpf_outer.paths import Circle
    lp = Loop()
    lp.engage_by_operator()
    decoder, sid = TargetFixDecoder(), [0]

    def via_n2k(t):
        for truth in lp.target.pop_fixes():              # the target's 1 Hz fixes, as PGNs on a bus
            for frame in target_pgns(truth, ORIGIN, sid=sid[0] % 253):
                fix = decoder.feed(frame, t)
                if fix is not None:
                    lp.node.handle_n2k_fix(fix, t)
            sid[0] += 1
        return []
    lp.inject = via_n2k
    inner = lp.target.pop_outgoing
    lp.target.pop_outgoing = lambda: [m for m in inner() if m.get_type() == "HEARTBEAT"]   # no MAVLink fixes
    lp.run(300.0)
    assert lp.node.state == "engaged" and lp.node.stats.target_fixes > 290 and lp.node.stats.target_rejected == 0
    tgt = lp.target.truth
    R_t = np.array([[math.cos(tgt.yaw_rad), -math.sin(tgt.yaw_rad)], [math.sin(tgt.yaw_rad), math.cos(tgt.yaw_rad)]])
    p_d = tgt.pos_ned_m + R_t @ Circle(radius_m=25.0).position(lp.node.controller.gamma)
    st = lp.vehicle.state
    assert np.linalg.norm(st.pos_ned_m + st.R[:, 0] - p_d) < 0.5


def test_the_shell_reads_the_target_bus():
    from mpf_outer.run import N2kLink
    from sitl.nmea2000 import Nmea2000Publisher
    lp = Loop()
    link = N2kLink("virtual", "mpf-test-target")
    try:
        published = 0
        with Nmea2000Publisher("virtual", "mpf-test-target") as pub:
            for k in range(3):
                lp.target.advance(float(k + 1))
                for truth in lp.target.pop_fixes():
                    pub.publish(truth, ORIGIN)
                    published += 1
            fixes = list(link.fixes(10.0))
        assert published >= 3 and len(fixes) == published and all(f.heading_rad is not None for f in fixes)
        for f in fixes:
            lp.node.handle_n2k_fix(f, 10.0)
        assert lp.node.stats.target_fixes == 1            # one receive time: the later two are stale
    finally:
        link.close()


def test_an_autopilot_that_reboots_mid_run_is_engaged_again_with_its_streams_asked_for_again():
    lp = Loop(auto_engage=True)
    lp.run(120.0)
    assert lp.node.state == "engaged" and lp.node.stats.engagements == 1
    t_reboot = lp.t
    applied = lp.vehicle.counters.setpoints_applied
    lp.vehicle.reboot(down_s=3.0)
    lp.run(2.5)
    assert lp.vehicle.counters.setpoints_applied == applied and lp.vehicle.pop_outgoing() == []   # booting
    lp.run(1.0)
    assert lp.node.state != "engaged"
    lp.run(60.0)
    node = lp.node
    assert node.stats.autopilot_restarts == 1 and any("autopilot restarted" in s for s in node.log)
    assert node.state == "engaged" and node.stats.engagements == 2 and lp.vehicle.mode == GUIDED and lp.vehicle.armed
    asked = [m.param1 for _, m in lp.sent("COMMAND_LONG", since=t_reboot + 3.0)
             if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in asked                     # its default streams are slower
    assert lp.vehicle.intervals[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(0.1)
    assert math.hypot(*node.last_setpoint.e_body_m) < 1.0


def test_an_operator_who_takes_the_vehicle_keeps_it_until_handing_it_back_even_with_auto_engage():
    lp = Loop(auto_engage=True)
    lp.run(100.0)
    assert lp.node.state == "engaged"
    t_hold = lp.t
    lp.vehicle.set_mode(HOLD)                       # from the RC transmitter or the ground station
    lp.run(30.0)
    assert lp.node.state == "wait_guided" and lp.vehicle.mode == HOLD
    assert not [m for _, m in lp.sent("COMMAND_LONG", since=t_hold) if m.command == M.MAV_CMD_DO_SET_MODE]
    assert not lp.sent("SET_POSITION_TARGET_LOCAL_NED", since=t_hold + 0.1)   # stopped within one period
    assert any("operator has the vehicle" in s for s in lp.node.log)
    t_back = lp.t
    lp.vehicle.set_mode(GUIDED)
    lp.run(1.0)
    assert lp.node.state == "engaged" and lp.node.stats.engagements == 2
    assert lp.sent("SET_POSITION_TARGET_LOCAL_NED", since=t_back + 0.2)


@pytest.mark.parametrize("boot_ms", [0, 10, 4_000_000_000])
def test_a_pose_stamped_off_the_autopilots_clock_is_dropped_and_is_not_a_reboot(boot_ms):
    lp = Loop(auto_engage=True)
    lp.run(100.0)
    assert lp.node.state == "engaged"
    bad = lp.node.stats.invalid_telemetry
    forged = M.MAVLink_global_position_int_message(boot_ms, 411850000, -87050000, 0, 0, 0, 0, 0, 0)
    for _ in range(3):                                # a few, among the real ones
        lp.inject = lambda t, m=forged: lp.w_vehicle([m])
        lp.run(0.02)
        lp.inject = None
        lp.run(0.2)
    lp.run(5.0)
    assert lp.node.stats.invalid_telemetry == bad + 3 and lp.node.stats.autopilot_restarts == 0
    assert lp.node.state == "engaged" and lp.node.stats.engagements == 1
    assert math.hypot(*lp.node.last_setpoint.e_body_m) < 0.5
