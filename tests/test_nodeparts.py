"""The node's parts on their own (mpf_outer/nodeparts.py): each one job, values and t in, values out."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.nodeparts import CommandQueue, EffectCheck, Pose, SeparationGuard, VehicleClock


def _ack(command, result):
    return M.MAVLink_command_ack_message(command, result)


def _queue(**kw):
    sent, said = [], []
    return CommandQueue(emit=sent.append, say=said.append, **kw), sent, said


def test_a_command_is_resent_with_its_confirmation_counting_then_given_up():
    failed = []
    q, sent, said = _queue(target_sysid=7, retry_s=1.0, attempts=3)
    q.enqueue(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, on_fail=lambda: failed.append(len(said)))
    q.enqueue(M.MAV_CMD_DO_SET_MODE, 1, 15)
    for t in (0.0, 0.5, 1.0, 2.0, 3.0):
        n = len(sent)
        q.pump(t)
        sent[n:] = [(t, m.command, m.confirmation, m.target_system) for m in sent[n:]]
    # three tries of the first (confirmation 0, 1, 2), then given up and the next one sent at once
    assert sent == [(0.0, 400, 0, 7), (1.0, 400, 1, 7), (2.0, 400, 2, 7), (3.0, 176, 0, 7)]
    assert [s.text for s in said] == ["mpf: command 400 not acknowledged"]
    assert failed == [1]                                   # its fallback runs after the words about it
    assert q.busy and q.next_due == 4.0


def test_an_ack_ends_the_command_and_a_refusal_says_so():
    failed = []
    q, sent, said = _queue(target_sysid=1)
    q.enqueue(M.MAV_CMD_DO_SET_MODE, 1, 15, on_fail=lambda: failed.append(1))
    q.pump(0.0)
    q.ack(_ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_IN_PROGRESS))
    q.ack(_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED))         # not the one in flight
    assert q.busy and not said
    q.ack(_ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED))
    assert [s.text for s in said] == ["mpf: command 176 refused (2)"] and failed == [1] and not q.busy
    assert q.next_due == math.inf


def test_the_vehicle_clock_drops_a_forged_stamp_and_believes_a_reboot_after_five():
    clock = VehicleClock(gate_s=2.0, confirm=5)
    for k in range(20):                                    # boot clock 100 s behind the node's
        assert clock.check(k * 0.1, 100.0 + k * 0.1) == VehicleClock.OK
        clock.map(k * 0.1, 100.0 + k * 0.1)
    assert clock.offset == pytest.approx(100.0)
    assert clock.check(4e6, 102.0) == VehicleClock.DROP     # one hostile stamp: dropped...
    assert clock.check(2.1, 102.1) == VehicleClock.OK       # ...and the clock is as it was
    verdicts = [clock.check(0.1 * k, 110.0 + 0.1 * k) for k in range(5)]      # booted again at 110 s
    assert verdicts == [VehicleClock.DROP] * 4 + [VehicleClock.REBOOTED] and clock.offset is None
    jumped = VehicleClock()
    jumped.map(0.0, 100.0)
    assert [jumped.check(50.0 + k, 101.0 + k) for k in range(5)][-1] == VehicleClock.JUMPED


def test_separation_slows_in_proportion_and_only_for_a_vehicle_ahead():
    g = SeparationGuard(sysid=1, min_m=3.0, slow_m=6.0, turn_rate_rads=1.0)
    pos, yaw = np.zeros(2), 0.0                            # heading north
    g.heard(2, 0.0, np.array([-4.5, 0.0]))                 # 4.5 m behind: no effect
    assert g.step(0.0, pos, yaw, 0.2)[:2] == (1.0, 0.2)
    g.heard(2, 0.0, np.array([4.5, 0.0]))                  # 4.5 m ahead: half way between 3 and 6 m
    factor, rate, said = g.step(0.0, pos, yaw, 0.2)
    assert factor == pytest.approx(0.5) and rate == 0.2 and said[0].text == "mpf: separation 4.5 m: slowing"
    assert g.step(5.0, pos, yaw, 0.2)[0] == 1.0            # its position is stale after 2 s: free again
    assert SeparationGuard(1, 0.0, 0.0, 1.0).step(0.0, pos, yaw, 0.3) == (1.0, 0.3, [])   # off


def test_the_effect_check_reports_a_vehicle_that_ignores_its_setpoints_once():
    chk = EffectCheck(window_s=5.0)
    chk.engaged(0.0)
    said = [chk.add(0.1 * k, 1.2, 0.0, (0.1, 0.0)) for k in range(200)]     # told 1.2 m/s, does 0.1
    reports = [s for s in said if s is not None]
    assert len(reports) == 1 and reports[0].text == "mpf: vehicle ignores setpoints: speed 0.10/1.20 m/s"
    assert said.index(reports[0]) == 100                   # not before two windows
    obeys = EffectCheck(window_s=5.0)
    obeys.engaged(0.0)
    assert all(obeys.add(0.1 * k, 1.2, 0.3, (1.1, 0.28)) is None for k in range(200))


def test_the_pose_is_named():
    p = Pose(1.0, np.array([2.0, 3.0]), 0.5, np.zeros(2), 0.1)
    assert (p.t_s, p.yaw_rad, p.yaw_rate_rads) == (1.0, 0.5, 0.1) and p.pos_ned_m[1] == 3.0


def test_the_target_watch_says_each_change_once_and_knows_a_fresh_loss():
    from types import SimpleNamespace

    from mpf_outer.nodeparts import TargetWatch
    w = TargetWatch(max_speed_ms=5.0, action="hold")
    fine, fast = SimpleNamespace(vel_ned_ms=np.array([0.5, 0.0])), SimpleNamespace(vel_ned_ms=np.array([7.6, 0.0]))
    assert w.judge(fine) == (fine, None, None, False)
    est, kind, said, lost = w.judge(fast)
    assert est is None and kind == "implausible" and said.text == "mpf: target implausible (7.6 m/s): hold" and lost
    est, kind, said, lost = w.judge(None)                 # silent now: said, but not a fresh loss
    assert kind == "silent" and said.text == "mpf: target silent: hold" and not lost and w.lost
    assert w.judge(None)[2] is None                       # the same fault: nothing more to say
    est, kind, said, lost = w.judge(fine)
    assert est is fine and said.text == "mpf: target back: following" and not w.lost


def test_saturation_watch_says_once_when_the_law_stays_saturated_and_once_when_it_is_free():
    from types import SimpleNamespace as NS

    from mpf_outer.config import Limits
    from mpf_outer.nodeparts import SaturationWatch

    w, lim, said = SaturationWatch(hold_s=5.0), Limits(), []

    def step(k, sat, v=1.0, mode="law"):
        s = w.add(0.1 * k, NS(mode=mode, saturated=sat, law_speed_ms=v, law_rates_rads=(0.2,), speed_ms=v), lim)
        if s is not None:
            said.append((round(0.1 * k, 1), s))

    for k in range(30):
        step(k, k % 2 == 0)                   # half the steps: flickering, not saturated
    assert said == []
    for k in range(30, 120):
        step(k, True, v=2.1 if k == 50 else 1.8)
    # 80 % of the 5 s window's 51 steps: the 30 since 3.0 s, 11 of the flickering ones, at 5.9 s
    assert [t for t, _ in said] == [pytest.approx(5.9, abs=0.15)]
    assert said[0][1].severity == M.MAV_SEVERITY_WARNING
    assert said[0][1].text == ("mpf: saturated for 5 s (clamped, slew-limited or turning round): the law asks up "
                               "to 2.10 m/s and 11 deg/s against 1.70 m/s and 57 deg/s")
    for k in range(120, 250):
        step(k, False)
    # at most 20 % (10 of 51) saturated: from 16.0 s
    assert [t for t, _ in said][1] == pytest.approx(16.0, abs=0.15) and len(said) == 2
    assert said[1][1].text == "mpf: no longer saturated (after 10 s)"
    assert w.episodes == 1 and not w.saturated
    for k in range(250, 400):
        step(k, True, mode="no_target")       # a stop is not saturation
    assert len(said) == 2
