"""The formation slows together (controller adaptive_speed, coordination.ReferenceSpeed): the
slowest vehicle's progress floods the graph, the others follow it down and back up, and a node
whose neighbours send nothing behaves as without the option."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_outer import mavlink_adapter as ma
from mpf_outer.config import ControllerConfig
from mpf_outer.controller import CmpfController, TargetInput
from mpf_outer.coordination import ReferenceSpeed
from mpf_outer.paths import Circle


def test_entries_flood_age_out_and_the_reference_moves_at_its_rate_limits():
    r = ReferenceSpeed(1.0, own_id=1, down_ms2=0.2, up_ms2=0.05, expire_s=5.0, tau_s=0.5)
    r.measure(0.0, 1.0, 0.0)
    assert r.update(0.0, 0.1) == 1.0 and r.message(0.0) == (1, 1.0, 0.0)
    assert r.receive(3, 0.4, 0.0)                       # vehicle 3 held back, heard via a neighbour
    assert not r.receive(3, 0.9, -1.0)                  # an older entry of the same origin: no news
    assert not r.receive(1, 0.1, 0.5)                   # our own entry is ours to measure
    assert not r.receive(4, float("nan"), 0.5) and r.invalid_dropped == 1
    v = [r.update(0.1 * k, 0.1) for k in range(1, 51)]  # falls at 0.2 m/s^2 to 0.4: 3 s
    assert v[0] == pytest.approx(0.98) and v[29] == pytest.approx(0.4) and v[-1] == pytest.approx(0.4)
    assert r.message(2.0)[:2] == (3, 0.4)               # we forward the smallest entry
    v = [r.update(5.0 + 0.1 * k, 0.1) for k in range(1, 200)]   # entry older than 5 s: back up at 0.05
    assert v[0] == pytest.approx(0.405) and v[118] == pytest.approx(0.995) and v[119] == pytest.approx(1.0)
    assert v[-1] == 1.0
    own = ReferenceSpeed(1.0, own_id=1)
    own.measure(0.0, 0.3, 0.1)                          # our own slowness is not in our reference
    assert own.update(0.0, 0.1) == 1.0 and own.message(0.0) == (1, 0.3, 0.0)


def _ring(adaptive: bool, slow_max_ms: float = 0.75, steps: int = 4000, share: bool = True):
    """Three vehicles on one 25 m circle round a still target, a lap a third apart, vd = 1 m/s;
    vehicle 2 makes at most ``slow_max_ms``. Perfect kinematics, messages every step."""
    from dataclasses import replace

    from mpf_outer.config import Limits

    base = ControllerConfig(adaptive_speed=adaptive, k_c=0.1)
    cfgs = {i: base if i != 2 else replace(base, limits=Limits(speed_max_ms=slow_max_ms, turn_speed_ms=slow_max_ms))
            for i in (1, 2, 3)}
    path = Circle(radius_m=25.0)
    period = path.period
    ctrls = {i: CmpfController(cfgs[i], path, gamma0=(i - 1) * period / 3, vehicle_id=i) for i in (1, 2, 3)}
    tgt = TargetInput(np.zeros(2), 0.0, np.zeros(2), 0.0)
    pose = {}
    for i, c in ctrls.items():
        p, g = path.evaluate(c.gamma)
        yaw = math.atan2(g[1], g[0])
        pose[i] = (p - np.array([math.cos(yaw), math.sin(yaw)]), yaw)
    spread, vref = [], []
    for k in range(steps):
        t = 0.1 * k
        sps = {}
        for i, c in ctrls.items():
            pos, yaw = pose[i]
            sps[i] = c.step(t, pos, np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]), tgt)
        for i, c in ctrls.items():
            for j in ctrls:
                if j != i:
                    c.receive_neighbour(j, ctrls[j].gamma, sps[j].gamma_dot, t)
                    ref = ctrls[j].reference_message(t)
                    if share and ref is not None:
                        c.receive_reference(*ref)
        for i in ctrls:
            (x, y), yaw = pose[i]
            v, w = sps[i].speed_ms, sps[i].yaw_rate_rads
            pose[i] = (np.array([x + v * math.cos(yaw) * 0.1, y + v * math.sin(yaw) * 0.1]), yaw + w * 0.1)
        g = np.array([ctrls[i].gamma - (i - 1) * period / 3 for i in (1, 2, 3)])
        spread.append(g.max() - g.min())
        if adaptive:
            vref.append(ctrls[1].reference.value)
    return np.array(spread), np.array(vref), ctrls


def test_the_formation_slows_to_its_slowest_vehicle_and_agrees():
    """Vehicle 2 cannot make vd: without the option the others run ahead until the consensus
    holds them (a spread of metres); with it they slow to what vehicle 2 delivers."""
    off, _, _ = _ring(False)
    on, vref, ctrls = _ring(True)
    assert off[-500:].mean() > 1.5
    assert on[-500:].mean() < 0.3 * off[-500:].mean()
    assert vref[-500:].mean() == pytest.approx(0.75, abs=0.02)   # vehicle 2 at its 0.75 m/s on the circle
    assert ctrls[2].reference.value == pytest.approx(1.0, abs=0.05)   # its own point waits through g_e


def test_without_entries_from_the_neighbours_a_node_behaves_as_without_the_option():
    off, _, c_off = _ring(False, steps=600)
    on, _, c_on = _ring(True, steps=600, share=False)
    np.testing.assert_array_equal(off, on)
    assert [c.gamma for c in c_off.values()] == [c.gamma for c in c_on.values()]


def test_the_reference_entry_round_trips_on_the_wire_and_bad_ones_are_dropped():
    msg = ma.reference_message(7, 0.62, 1700000123.25)
    assert msg.get_type() == "DEBUG_VECT" and ma.debug_vect_name(msg) == b"mpf_vref"
    assert ma.reference_from_message(msg) == (7, pytest.approx(0.62), pytest.approx(1700000123.25))
    assert ma.neighbour_from_message(msg) is None                  # not a path variable
    gamma = ma.neighbour_message(12.5, 1.0, 100.0)
    assert ma.reference_from_message(gamma) is None
    for x, y in ((float("nan"), 7.0), (-0.1, 7.0), (0.5, 7.5), (0.5, -1.0)):
        bad = ma.reference_message(7, 0.5, 100.0)
        bad.x, bad.y = x, y
        assert ma.reference_from_message(bad) is None
    with pytest.raises(ma.SetpointError):
        ma.reference_message(7, float("inf"), 100.0)
