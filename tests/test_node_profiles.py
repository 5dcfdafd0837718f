"""Autopilot profiles: PX4 OFFBOARD (setpoints streamed before the mode switch,
velocity along an integrated heading), ArduSub GUIDED, and an autopilot with
no profile. The project's SITL is an ArduPilot Rover; PX4 and ArduSub are
emulated here from what their sources accept (see mpf_outer/profiles.py and
mpf_outer/mavlink_adapter.py):

* PX4 ``mavlink_receiver.cpp`` takes SET_POSITION_TARGET_LOCAL_NED in
  LOCAL_NED; the offboard check refuses OFFBOARD unless setpoints arrived
  within ``COM_OF_LOSS_T`` (1 s); the differential rover drives at
  ``|(vx, vy)|`` towards ``atan2(vy, vx)`` and ignores yaw and yaw rate.
* ArduSub's GUIDED is custom mode 4 and takes the Rover's BODY_NED velocity
  with yaw rate.
"""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.config import ControllerConfig
from mpf_outer.controller import CmpfController
from mpf_outer.node import NodeConfig, NodeCore
from mpf_outer.paths import Circle
from mpf_outer.profiles import PROFILES, px4_custom_mode
from sitl.geodesy import LocalGeodetic
from sitl.target import CircleTarget
from sitl.target_link import TargetBroadcaster

from .nodeloop import ORIGIN, Wire, quiet_estimator

PX4_POSCTL = px4_custom_mode(3)
PX4_OFFBOARD = px4_custom_mode(6)
COM_OF_LOSS_T = 1.0


class FakePX4Rover:
    """A PX4 differential rover as far as OFFBOARD velocity control goes."""

    def __init__(self, autopilot=M.MAV_AUTOPILOT_PX4, mav_type=M.MAV_TYPE_GROUND_ROVER, guided=PX4_OFFBOARD,
                 start_mode=PX4_POSCTL):
        self.autopilot, self.type, self.guided = autopilot, mav_type, guided
        self.mode, self.armed = start_mode, False
        self.pos, self.yaw, self.speed = np.array([-30.0, -20.0]), 0.5, 0.0
        self.cmd = None                     # (t, speed, bearing)
        self.t, self._next = 0.0, 0.0
        self.geo = LocalGeodetic(ORIGIN)
        self.out, self.log = [], []
        self.mode_requests = []             # (t, param2, param3, accepted)

    def handle(self, m, t):
        kind = m.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.log.append((t, m))
            self.cmd = (t, math.hypot(m.vx, m.vy), math.atan2(m.vy, m.vx))
        elif kind == "COMMAND_LONG":
            ok = True
            if m.command == M.MAV_CMD_DO_SET_MODE:
                mode = px4_custom_mode(int(m.param2), int(m.param3)) if self.autopilot == M.MAV_AUTOPILOT_PX4 \
                    else int(m.param2)
                ok = mode != PX4_OFFBOARD or (self.cmd is not None and t - self.cmd[0] < COM_OF_LOSS_T)
                self.mode_requests.append((t, m.param2, m.param3, ok))
                if ok:
                    self.mode = mode
            elif m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1
            self.out.append(M.MAVLink_command_ack_message(
                m.command, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_TEMPORARILY_REJECTED))

    def advance(self, t):
        dt, self.t = t - self.t, t
        if self.mode == self.guided and self.armed and self.cmd is not None and t - self.cmd[0] < COM_OF_LOSS_T:
            _, v, bearing = self.cmd
            turn = math.remainder(bearing - self.yaw, 2 * math.pi)
            self.yaw += max(-1.0 * dt, min(1.0 * dt, 2.0 * turn * dt))
            self.speed += (v - self.speed) * min(1.0, dt / 0.5)
        else:
            self.speed = 0.0
        self.pos = self.pos + self.speed * dt * np.array([math.cos(self.yaw), math.sin(self.yaw)])
        if t >= self._next:
            self._next = t + 0.1
            lat, lon, _ = self.geo.geodetic(float(self.pos[0]), float(self.pos[1]))
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            vn, ve = self.speed * math.cos(self.yaw), self.speed * math.sin(self.yaw)
            self.out += [
                M.MAVLink_heartbeat_message(self.type, self.autopilot, base, self.mode, M.MAV_STATE_ACTIVE, 3),
                M.MAVLink_attitude_message(int(t * 1000), 0.0, 0.0, math.remainder(self.yaw, 2 * math.pi), 0, 0, 0),
                M.MAVLink_global_position_int_message(int(t * 1000), int(lat * 1e7), int(lon * 1e7), 0, 0,
                                                      int(vn * 100), int(ve * 100), 0, 65535),
                M.MAVLink_gps_global_origin_message(int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), 0),
                M.MAVLink_system_time_message(int((1.7e9 + t) * 1e6), int(t * 1000)),
            ]

    def pop_outgoing(self):
        out, self.out = self.out, []
        return out


def _run(vehicle, seconds, auto_engage=True, profile="auto", dt=0.02):
    ctrl = CmpfController(ControllerConfig(rho_ms=0.2, observer=True), Circle(radius_m=25.0))
    node = NodeCore(NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, auto_engage=auto_engage,
                               profile=profile), ctrl, quiet_estimator())
    target = TargetBroadcaster(sysid=100, origin=ORIGIN, model=CircleTarget(center_ned_m=(0.0, 60.0)))
    wv, wt, wn = Wire(1, 1), Wire(100, 1), Wire(1, 191)
    t, sent = 0.0, []
    for _ in range(int(round(seconds / dt))):
        t += dt
        vehicle.advance(t)
        target.advance(t)
        for m in wv(vehicle.pop_outgoing()) + wt(target.pop_outgoing()):
            node.handle(m, t)
        node.poll(t)
        for m in wn(node.pop_outgoing()):
            sent.append((t, m))
            vehicle.handle(m, t)
    return node, target, sent


def test_px4_streams_before_asking_for_offboard_then_drives_along_an_integrated_heading():
    px4 = FakePX4Rover()
    node, target, sent = _run(px4, 300.0)
    assert node.profile is PROFILES["px4_rover"] and node.state == "engaged"
    # the mode request came after at least pre_stream_s of hold setpoints, and was accepted first time
    (t_req, main, sub, ok), = px4.mode_requests
    assert ok and main == 6 and sub == 0
    before = [m for t, m in px4.log if t < t_req]
    assert len(before) >= 10 and before[0].coordinate_frame == M.MAV_FRAME_LOCAL_NED
    # hold: a 1 mm/s vector along the present heading (a zero vector would turn the rover north)
    assert all(m.type_mask == 0x09C7 and math.hypot(m.vx, m.vy) == pytest.approx(1e-3, rel=1e-3) for m in before)
    assert all(abs(math.remainder(math.atan2(m.vy, m.vx) - 0.5, 2 * math.pi)) < 1e-3 for m in before)
    # engaged: speed within limits, bearing never more than 60 degrees from the vehicle's heading, yaw = bearing
    late = [m for t, m in px4.log if t > 250.0]
    assert all(0.0 <= math.hypot(m.vx, m.vy) <= 1.7 + 1e-6 for m in late)
    assert all(abs(math.remainder(m.yaw - math.atan2(m.vy, m.vx), 2 * math.pi)) < 1e-5 for m in late)
    # and the law closes through PX4's speed-and-bearing interface: on the circle around the target
    tr = target.truth
    R_t = np.array([[math.cos(tr.yaw_rad), -math.sin(tr.yaw_rad)], [math.sin(tr.yaw_rad), math.cos(tr.yaw_rad)]])
    p_d = tr.pos_ned_m + R_t @ Circle(radius_m=25.0).position(node.controller.gamma)
    nose = px4.pos + np.array([math.cos(px4.yaw), math.sin(px4.yaw)])
    assert np.linalg.norm(nose - p_d) < 1.0


def test_px4_operator_mode_needs_the_stream_the_node_keeps_up():
    px4 = FakePX4Rover()
    node, _, sent = _run(px4, 20.0, auto_engage=False)
    assert node.state == "wait_guided" and not px4.mode_requests
    rate = len([m for t, m in px4.log if t > 10.0]) / 10.0
    assert rate == pytest.approx(10.0, abs=0.5)          # the operator can switch to OFFBOARD at any time


def test_ardusub_guided_is_mode_4_with_the_rover_setpoint():
    sub = FakePX4Rover(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=M.MAV_TYPE_SUBMARINE, guided=4,
                       start_mode=19)                    # MANUAL
    node, _, sent = _run(sub, 30.0)
    assert node.profile is PROFILES["ardusub"] and node.state == "engaged"
    assert [(r[1], r[3]) for r in sub.mode_requests] == [(4.0, True)]
    sps = [m for t, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert sps and all(m.coordinate_frame == M.MAV_FRAME_BODY_NED and m.type_mask == 0x05C7
                       and m.vy == 0.0 and m.vz == 0.0 for m in sps)


def test_an_autopilot_without_a_profile_is_never_commanded():
    generic = FakePX4Rover(autopilot=M.MAV_AUTOPILOT_GENERIC)
    node, _, sent = _run(generic, 10.0)
    assert node.state == "unsupported"
    assert {m.get_type() for t, m in sent} == {"HEARTBEAT", "STATUSTEXT"}
    assert any("no profile" in m.text for t, m in sent if m.get_type() == "STATUSTEXT")


def test_a_forced_profile_overrides_the_heartbeat():
    generic = FakePX4Rover(autopilot=M.MAV_AUTOPILOT_GENERIC, guided=15, start_mode=4)
    node, _, sent = _run(generic, 10.0, profile="ardupilot_rover")
    assert node.profile is PROFILES["ardupilot_rover"] and node.state == "engaged"
