"""The node's logic against the SITL vehicle and target, in memory (no sockets):
engage sequence, operator mode switches, and convergence to the moving path."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.node import NodeConfig, NodeCore
from mpf_outer.paths import Circle
from sitl.rover import GUIDED, HOLD

from .nodeloop import ORIGIN, Loop


def test_waits_for_the_operator_then_follows_the_moving_path():
    lp = Loop()
    lp.run(20.0)
    assert lp.node.state == "wait_guided" and lp.setpoints_since(0.0) == []
    hb = [m for _, m in lp.to_vehicle if m.get_type() == "HEARTBEAT"]
    assert hb and hb[0].type == M.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].get_srcComponent() == 191
    assert len(hb) == pytest.approx(20, abs=1)
    intervals = [m for _, m in lp.to_vehicle if m.get_type() == "COMMAND_LONG"
                 and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
    # one request per stream, each acknowledged (so never resent, no REQUEST_DATA_STREAM fallback)
    assert sorted(m.param1 for m in intervals) == sorted([M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE,
                                                          M.MAVLINK_MSG_ID_SYSTEM_TIME])
    assert not any(m.get_type() == "REQUEST_DATA_STREAM" for _, m in lp.to_vehicle)
    lp.vehicle.set_mode(GUIDED)                 # the operator
    lp.vehicle.armed = True
    lp.run(300.0)
    assert lp.node.state == "engaged"
    sps = lp.setpoints_since(250.0)
    rate = len(sps) / 70.0
    assert rate == pytest.approx(10.0, abs=0.3)                 # the control rate
    assert all(m.type_mask == 0x05C7 and m.coordinate_frame == M.MAV_FRAME_BODY_NED for _, m in sps)
    assert lp.vehicle.counters.setpoints_applied > 2500 and lp.vehicle.counters.guided_timeouts == 0
    # converged: the nose point sits on its circle around the moving target
    tgt = lp.target.truth
    R_t = np.array([[math.cos(tgt.yaw_rad), -math.sin(tgt.yaw_rad)], [math.sin(tgt.yaw_rad), math.cos(tgt.yaw_rad)]])
    p_d = tgt.pos_ned_m + R_t @ Circle(radius_m=25.0).position(lp.node.controller.gamma)
    st = lp.vehicle.state
    nose = st.pos_ned_m + st.R[:, 0] * 1.0
    assert np.linalg.norm(nose - p_d) < 0.5
    assert lp.node.stats.ignored_setpoint_reports == 0          # no false alarm from the effect check


def test_operator_mode_switch_stops_within_one_period_and_resumes():
    lp = Loop()
    lp.run(5.0)
    lp.vehicle.set_mode(GUIDED)
    lp.vehicle.armed = True
    lp.run(60.0)
    assert lp.node.state == "engaged"
    t_switch = lp.t
    lp.vehicle.set_mode(HOLD)                  # the operator takes over
    lp.run(10.0)
    late = [t for t, _ in lp.setpoints_since(t_switch) if t > t_switch + 0.1 + 1e-6]
    assert late == []                          # nothing after one control period
    assert lp.node.state == "wait_guided" and any("left GUIDED" in s for s in lp.node.log)
    lp.vehicle.set_mode(GUIDED)
    lp.run(10.0)
    assert lp.node.state == "engaged" and lp.node.stats.engagements == 2
    assert len(lp.setpoints_since(lp.t - 5.0)) == pytest.approx(50, abs=2)


def test_auto_engage_sets_guided_and_arms_with_acks():
    lp = Loop(auto_engage=True)
    lp.run(10.0)
    cmds = [m.command for _, m in lp.to_vehicle if m.get_type() == "COMMAND_LONG"]
    assert M.MAV_CMD_DO_SET_MODE in cmds and M.MAV_CMD_COMPONENT_ARM_DISARM in cmds
    assert lp.vehicle.mode == GUIDED and lp.vehicle.armed and lp.node.state == "engaged"


def test_stamp_mapper_takes_the_least_delayed_offset():
    from mpf_outer.nodeparts import StampMapper
    rng = np.random.default_rng(2)
    m = StampMapper(window=30)
    offset = 1234.5                            # the sender booted 1234.5 s after us
    for k in range(100):
        t_sent = float(k)
        t_rx = t_sent + offset + 0.05 + rng.exponential(0.2)   # latency with jitter
        mapped = m(t_sent, t_rx)
    assert mapped == pytest.approx(t_sent + offset + 0.05, abs=0.02)


class SilentTarget:
    """Wraps the broadcaster: from ``t_off`` on, the target sends nothing."""

    def __init__(self, inner, t_off, t_on=float("inf")):
        self.inner, self.t_off, self.t_on = inner, t_off, t_on

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def pop_outgoing(self):
        out = self.inner.pop_outgoing()
        return [] if self.t_off <= self.inner.t < self.t_on else out


@pytest.mark.parametrize("action", ["hold", "loiter"])
def test_target_lost_failsafe(action):
    lp = Loop()
    lp.node = NodeCore(NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, target_lost_action=action),
                       lp.node.controller, lp.node.estimator)
    lp.target = SilentTarget(lp.target, t_off=60.0, t_on=90.0)
    lp.vehicle.set_mode(GUIDED)
    lp.vehicle.armed = True
    lp.run(80.0)
    assert any("target silent: " + action in s for s in lp.node.log)
    if action == "hold":
        sps = [m for t, m in lp.setpoints_since(70.0)]
        assert sps and all(m.vx == 0.0 and m.yaw_rate == 0.0 for m in sps)   # zero-speed setpoints
        assert lp.vehicle.mode == GUIDED
    else:
        assert lp.vehicle.mode == 5                                             # LOITER, by the node's command
    lp.run(20.0)
    if action == "hold":
        assert any("target back" in s for s in lp.node.log)
        assert max(m.vx for t, m in lp.setpoints_since(95.0)) > 0.3


def test_operator_values_for_the_ground_station():
    lp = Loop()
    lp.vehicle.set_mode(GUIDED)
    lp.vehicle.armed = True
    lp.run(30.0)
    named = [m for t, m in lp.to_vehicle if m.get_type() == "NAMED_VALUE_FLOAT" and t > 20.0]
    names = {m.name for m in named}
    assert names == {"mpf_err", "mpf_gamma", "mpf_state"}
    assert len([m for m in named if m.name == "mpf_state"]) == pytest.approx(10, abs=1)   # 1 Hz
    assert all(m.value == 3.0 for m in named if m.name == "mpf_state")                    # engaged
    texts = [m.text for t, m in lp.to_vehicle if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("mpf: engaged") for t in texts)


def test_node_config_validation():
    from mpf_outer.errors import ConfigError
    with pytest.raises(ConfigError, match="target_lost_action"):
        NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, target_lost_action="panic")
    with pytest.raises(ConfigError, match="control_rate_hz"):
        NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, control_rate_hz=1.0)
