"""The MAVLink mapping: setpoint bytes per profile against the field meanings the
autopilots' sources give, poses from GLOBAL_POSITION_INT, neighbour encoding."""

import math

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer import mavlink_adapter as ma
from mpf_outer.config import Limits
from mpf_outer.profiles import profile_from_heartbeat
from sitl.params import Params
from sitl.rover import GUIDED, RoverVehicle

ORIGIN = (41.185, -8.705, 0.0)
WIRE = M.MAVLink(None, srcSystem=1, srcComponent=191)


def wire(msg):
    """Encode and decode again: what a receiver sees."""
    return WIRE.decode(bytearray(msg.pack(WIRE)))


def test_rover_setpoint_fields_and_mask_bits():
    m = wire(ma.rover_setpoint(1.3, -0.4, 12345, target_system=7))
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.target_system, m.target_component, m.coordinate_frame) == (7, 1, M.MAV_FRAME_BODY_NED)
    assert m.type_mask == 0x05C7
    T = M  # the mask means: position, acceleration and yaw ignored; velocity and yaw rate used
    ignored = (T.POSITION_TARGET_TYPEMASK_X_IGNORE | T.POSITION_TARGET_TYPEMASK_Y_IGNORE
               | T.POSITION_TARGET_TYPEMASK_Z_IGNORE | T.POSITION_TARGET_TYPEMASK_AX_IGNORE
               | T.POSITION_TARGET_TYPEMASK_AY_IGNORE | T.POSITION_TARGET_TYPEMASK_AZ_IGNORE
               | T.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
    assert m.type_mask == ignored
    assert not m.type_mask & (T.POSITION_TARGET_TYPEMASK_VX_IGNORE | T.POSITION_TARGET_TYPEMASK_VY_IGNORE
                              | T.POSITION_TARGET_TYPEMASK_VZ_IGNORE | T.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    assert (m.vx, m.vy, m.vz) == (pytest.approx(1.3), 0.0, 0.0) and m.yaw_rate == pytest.approx(-0.4)
    assert m.time_boot_ms == 12345


def test_rover_setpoint_drives_a_rover_as_rover_reads_it():
    """Our SITL applies Rover's dispatch (GCS_Mavlink.cpp): 0x05C7 -> turn rate and speed."""
    v = RoverVehicle(sysid=7, home=ORIGIN, params=Params())
    v.set_mode(GUIDED)
    v.armed = True
    for k in range(80):
        v.handle(wire(ma.rover_setpoint(1.2, 0.3, k * 100, 7)), v.t)
        v.advance(v.t + 0.1)
    assert v.guided.submode == "turn_rate_speed"
    assert v.state.speed_ms == pytest.approx(1.2, abs=1e-3)
    assert float(v.state.rates_rads[0]) == pytest.approx(0.3, abs=1e-3)   # positive = clockwise (NED)


def test_px4_rover_setpoint_uses_velocity_and_yaw():
    m = wire(ma.px4_rover_setpoint(1.0, math.radians(120.0), 5, target_system=2))
    assert m.coordinate_frame == M.MAV_FRAME_LOCAL_NED and m.type_mask == 0x09C7
    assert not m.type_mask & (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
    assert m.type_mask & M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert (m.vx, m.vy) == (pytest.approx(-0.5, abs=1e-6), pytest.approx(math.sqrt(3) / 2, abs=1e-6))
    assert m.yaw == pytest.approx(math.radians(120.0))


def test_attitude_rates_setpoint_for_3d():
    m = wire(ma.attitude_rates_setpoint(0.85, (0.0, -0.1, 0.2), 1.7, 9, target_system=3))
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == (0.0, pytest.approx(-0.1), pytest.approx(0.2))
    assert m.thrust == pytest.approx(0.5)


@pytest.mark.parametrize("speed, rate", [(float("nan"), 0.0), (1.0, float("inf")), (2.0, 0.0), (1.0, -1.5),
                                         (-0.1, 0.0)])
def test_bad_setpoints_never_reach_the_wire(speed, rate):
    with pytest.raises(ma.SetpointError):
        ma.rover_setpoint(speed, rate, 0, 1, limits=Limits())


@pytest.mark.parametrize("autopilot, mav_type, profile", [
    (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_SURFACE_BOAT, "ardupilot_rover"),
    (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_GROUND_ROVER, "ardupilot_rover"),
    (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_SUBMARINE, "ardusub"),
    (M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_GROUND_ROVER, "px4_rover"),
    (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_QUADROTOR, None),
])
def test_profile_from_heartbeat(autopilot, mav_type, profile):
    found = profile_from_heartbeat(autopilot, mav_type)
    assert (found and found.name) == profile


def test_pose_from_global_position_int():
    lat, lon, alt = pymap3d.ned2geodetic(120.0, -35.0, 0.0, *ORIGIN)
    msg = wire(M.MAVLink_global_position_int_message(61500, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                     int(round(alt * 1000)), 0, 150, -20, 0, 27000))
    fix = ma.pose_from_global_position_int(msg, ORIGIN)
    assert fix.t_s == pytest.approx(61.5)
    assert np.allclose(fix.pos_ned_m[:2], [120.0, -35.0], atol=0.02)    # 1e-7 deg is ~1 cm
    assert np.allclose(fix.vel_ned_ms, [1.5, -0.2, 0.0]) and fix.heading_rad == pytest.approx(1.5 * math.pi)
    no_fix = wire(M.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 65535))
    assert ma.pose_from_global_position_int(no_fix, ORIGIN) is None
    unknown_heading = wire(M.MAVLink_global_position_int_message(0, msg.lat, msg.lon, 0, 0, 0, 0, 0, 65535))
    assert ma.pose_from_global_position_int(unknown_heading, ORIGIN).heading_rad is None


@pytest.mark.parametrize("gamma", [0.0, 1.25, -3.7, 157.0796, 12345.678901, 999999.123456, 1e6])
def test_neighbour_encoding_keeps_gamma_to_a_tenth_of_a_millimetre_at_1e6_m(gamma):
    m = wire(ma.neighbour_message(gamma, 0.79, 1234.5678))
    g, rate, t = ma.neighbour_from_message(m)
    assert abs(g - gamma) < 1e-4
    assert rate == pytest.approx(0.79, rel=1e-6) and t == pytest.approx(1234.5678, abs=1e-6)


def test_one_float32_alone_would_not_do():
    gamma = 999999.09                     # float32 steps are 1/16 m up here
    assert abs(float(np.float32(gamma)) - gamma) > 0.02       # why gamma travels as a float32 pair
    g, _, _ = ma.neighbour_from_message(wire(ma.neighbour_message(gamma, 1.0, 0.0)))
    assert abs(g - gamma) < 1e-6


def test_neighbour_decoding_ignores_others_and_rejects_bad_values():
    other = wire(M.MAVLink_debug_vect_message(b"other", 0, 1.0, 2.0, 3.0))
    assert ma.neighbour_from_message(other) is None
    nan = wire(M.MAVLink_debug_vect_message(ma.NEIGHBOUR_NAME, 0, float("nan"), 0.0, 1.0))
    assert ma.neighbour_from_message(nan) is None
    with pytest.raises(ma.SetpointError):
        ma.neighbour_message(float("inf"), 1.0, 0.0)
