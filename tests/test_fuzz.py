"""Hostile and bad MAVLink input, seeded and short (bench/fuzz.py runs 100,000
inputs per entry point): random bytes, corrupted frames and valid frames with
extreme or NaN fields into an engaged node and into the SITL vehicle. Nothing
may raise, nothing may hang, and no setpoint may leave finite limits."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl.params import Params
from sitl.rover import GUIDED, RoverVehicle, StartPose

from .nodeloop import ORIGIN, Loop

FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                   st.sampled_from([0.0, -0.0, 1e38, -1e38, float("nan"), float("inf"), 1e-45]))
i32 = st.integers(-2**31, 2**31 - 1)
u16 = st.integers(0, 2**16 - 1)
u32 = st.integers(0, 2**32 - 1)


@pytest.fixture(scope="module")
def engaged():
    lp = Loop()
    lp.engage_by_operator()
    lp.run(60.0)
    assert lp.node.state == "engaged"
    return lp


def _outgoing_is_safe(node):
    lim = node.controller.config.limits
    for m in node.pop_outgoing():
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            CHECKED["setpoints"] += 1
            assert math.isfinite(m.vx) and math.isfinite(m.yaw_rate)
            assert lim.speed_min_ms - 1e-6 <= m.vx <= lim.speed_max_ms + 1e-6
            assert abs(m.yaw_rate) <= lim.rate_max_rads + 1e-6 and m.vy == 0.0 and m.vz == 0.0


_VEHICLE = M.MAVLink(None, srcSystem=1, srcComponent=1)
_DEC = M.MAVLink(None)
CHECKED = {"setpoints": 0}


def _good_pose(t: float):
    """A sane own state (GUIDED, armed, a pose) after each hostile input, so the node keeps computing
    setpoints (a fuzzed heartbeat may rightly take it out of GUIDED)."""
    return [_DEC.decode(bytearray(m.pack(_VEHICLE))) for m in (
        M.MAVLink_heartbeat_message(M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, GUIDED, 4, 3),
        M.MAVLink_attitude_message(int(t * 1000), 0.0, 0.0, 0.3, 0.0, 0.0, 0.05),
        M.MAVLink_global_position_int_message(int(t * 1000), 411852000, -87050000, 0, 0, 50, 20, 0, 1700))]


def _feed(node, data: bytes, t: float):
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    for msg in parser.parse_buffer(data) or []:
        if msg.get_type() != "BAD_DATA":
            node.handle(msg, t)
    node.poll(t)
    _outgoing_is_safe(node)
    for msg in _good_pose(t + 0.05):
        node.handle(msg, t + 0.05)
    node.poll(t + 0.1)
    _outgoing_is_safe(node)


def _exercised(engaged, fuzz) -> None:
    """Run ``fuzz`` (a hypothesis test) and check it kept the node engaged and computing setpoints: a
    fuzz run that stopped the node would check nothing (each test checks its own, in any order)."""
    before = CHECKED["setpoints"]
    fuzz()
    assert engaged.node.state == "engaged" and CHECKED["setpoints"] - before > 150, CHECKED["setpoints"] - before


def test_random_bytes_into_an_engaged_node(engaged):
    @FUZZ
    @given(data=st.binary(max_size=400))
    def fuzz(data):
        engaged.t += 0.1
        _feed(engaged.node, data, engaged.t)
    _exercised(engaged, fuzz)


def _valid_frames(sysid, compid):
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return [m.pack(mav) for m in (
        M.MAVLink_global_position_int_message(1000, 411855000, -87045000, 0, 0, 10, 10, 0, 9000),
        M.MAVLink_attitude_message(1000, 0.0, 0.0, 0.5, 0.0, 0.0, 0.1),
        M.MAVLink_heartbeat_message(11, 3, 129, 15, 4, 3),
        M.MAVLink_debug_vect_message(b"mpf_gamma", 1_700_000_001_000_000, 10.0, 0.0, 1.0),
    )]


def test_corrupted_and_truncated_frames(engaged):
    @FUZZ
    @given(which=st.integers(0, 3), src=st.sampled_from([(1, 1), (100, 1), (2, 191), (7, 1)]),
           flips=st.lists(st.tuples(st.integers(0, 60), st.integers(1, 255)), max_size=6),
           cut=st.integers(0, 60))
    def fuzz(which, src, flips, cut):
        frame = bytearray(_valid_frames(*src)[which])
        for pos, x in flips:
            if pos < len(frame):
                frame[pos] ^= x
        engaged.t += 0.1
        _feed(engaged.node, bytes(frame[:max(cut, 1)] if cut < len(frame) else frame), engaged.t)
    _exercised(engaged, fuzz)


def test_valid_frames_with_extreme_fields(engaged):
    @FUZZ
    @given(kind=st.sampled_from(["gpi", "att", "hb", "ack", "time", "dbg", "ft", "unknown"]),
           src=st.sampled_from([(1, 1), (100, 1), (2, 191), (3, 1), (9, 9)]),
           f=st.lists(floats, min_size=12, max_size=12), a=i32, b=i32, c=u16, d=u32)
    def fuzz(kind, src, f, a, b, c, d):
        _extreme_frame(engaged, kind, src, f, a, b, c, d)
    _exercised(engaged, fuzz)


def _extreme_frame(engaged, kind, src, f, a, b, c, d):
    mk = {
        "gpi": lambda: M.MAVLink_global_position_int_message(d, a, b, a, b, c - 2**15, c - 2**15, 0, c),
        "att": lambda: M.MAVLink_attitude_message(d, f[0], f[1], f[2], f[3], f[4], f[5]),
        "hb": lambda: M.MAVLink_heartbeat_message(c % 40, c % 20, c % 256, d, c % 9, 3),
        "ack": lambda: M.MAVLink_command_ack_message(c, c % 10),
        "time": lambda: M.MAVLink_system_time_message(d * 1000 + abs(a), d),
        "dbg": lambda: M.MAVLink_debug_vect_message(b"mpf_gamma", d * 1000, f[0], f[1], f[2]),
        "ft": lambda: M.MAVLink_follow_target_message(d, c % 16, a, b, f[0], f[1:4], f[4:7], f[7:11],
                                                     f[1:4], f[4:7], 0),
        "unknown": lambda: M.MAVLink_named_value_float_message(d, b"x", f[0]),
    }[kind]
    mav = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    engaged.t += 0.1
    _feed(engaged.node, mk().pack(mav), engaged.t)


@FUZZ
@given(f=st.lists(floats, min_size=11, max_size=11), mask=u16, frame=st.integers(0, 30), cmd=u16,
       which=st.sampled_from(["sp", "att", "cmd", "mode"]))
def test_the_sitl_vehicle_survives_extreme_commands(f, mask, frame, cmd, which):
    v = RoverVehicle(sysid=1, home=ORIGIN, start=StartPose(0.0, 0.0, 0.0), params=Params())
    v.set_mode(GUIDED)
    v.armed = True
    v.advance(5.0)
    msg = {
        "sp": lambda: M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *f[:9], f[9], f[10]),
        "att": lambda: M.MAVLink_set_attitude_target_message(0, 1, 1, mask % 256, f[:4], f[4], f[5], f[6], f[7]),
        "cmd": lambda: M.MAVLink_command_long_message(1, 1, cmd, 0, *f[:7]),
        "mode": lambda: M.MAVLink_set_mode_message(1, mask % 256, cmd),
    }[which]()
    dec = M.MAVLink(None).decode(bytearray(msg.pack(M.MAVLink(None, srcSystem=255, srcComponent=190))))
    v.handle(dec, 5.0)
    for k in range(10):
        v.advance(5.1 + 0.1 * k)
    st_ = v.state
    assert np.all(np.isfinite(st_.pos_ned_m)) and math.isfinite(st_.speed_ms)
    assert 0.0 <= st_.speed_ms <= v.vehicle.speed_max_ms + 1e-9
