"""The autopilot link's latency: TIMESYNC measures it, the pose is predicted over it, and a
node across a 200 ms radio link follows its path as well as one next to its autopilot."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.latency import PosePredictor, TimeSync
from mpf_outer.node import NodeConfig
from .nodeloop import ORIGIN, DelayedLoop


def _answer(tc1: int, ts1: int):
    return M.MAVLink_timesync_message(tc1, ts1)


def test_timesync_round_trip_and_offset():
    ts = TimeSync()
    req = ts.request(10.0)
    assert req.tc1 == 0 and req.ts1 == 10_000_000_000
    assert ts.request(10.5) is None                                   # one a second
    # the autopilot's clock is 4 s behind ours; 0.1 s up, 0.3 s down
    assert ts.reply(_answer(int((10.1 - 4.0) * 1e9), req.ts1), 10.4)
    assert ts.rtt_s == pytest.approx(0.4) and ts.offset_s == pytest.approx(4.0 + 0.1)   # off by half the asymmetry
    assert not ts.reply(_answer(123, req.ts1), 10.5)                # answered already
    assert not ts.reply(_answer(123, 999), 10.5)                    # someone else's request
    assert not ts.reply(_answer(0, req.ts1), 10.5)                  # a request, not an answer


def test_timesync_takes_the_fastest_exchange_for_the_offset_and_forgets_a_restarted_clock():
    ts = TimeSync()
    for k, rtt in enumerate((0.5, 0.1, 0.3)):
        t = 20.0 + 2 * k
        req = ts.request(t)
        ts.reply(_answer(int((t + rtt / 2 - 7.0) * 1e9), req.ts1), t + rtt)
    assert ts.offset_s == pytest.approx(7.0) and ts.rtt_s == pytest.approx(0.3)
    req = ts.request(40.0)                                            # the autopilot rebooted: its clock restarts
    ts.reply(_answer(int(0.05 * 1e9), req.ts1), 40.1)
    assert ts.offset_s == pytest.approx(40.0) and ts.rtt_s == pytest.approx(0.1)


def test_the_pose_is_carried_along_the_arc_of_the_rates_in_flight():
    p = PosePredictor(step_s=0.001)
    v, r = 2.0, 0.5
    p.sent(0.0, r)                      # acts from 0.2 s
    # sampled at 0.2 s heading north at 2 m/s; the setpoint sent now acts at 1.2 s: a 1 s arc at r
    t, (n, e), yaw = p.predict(0.2, (0.0, 0.0), 0.0, (v, 0.0), rate_measured=0.0, t_act=1.2, d_down=0.2)
    assert t == pytest.approx(1.2) and yaw == pytest.approx(r * 1.0)
    assert n == pytest.approx(v / r * math.sin(r), abs=1e-4) and e == pytest.approx(v / r * (1 - math.cos(r)), abs=1e-4)


def test_before_a_setpoint_acts_the_measured_rate_carries_the_pose_and_the_horizon_is_capped():
    p = PosePredictor(max_horizon_s=0.5)
    p.sent(1.0, -1.0)                   # acts from 1.3 s only
    _, _, yaw = p.predict(1.0, (0.0, 0.0), 0.0, (0.0, 0.0), rate_measured=0.2, t_act=1.3, d_down=0.3)
    assert yaw == pytest.approx(0.2 * 0.3)
    # a pose older than the cap is carried the cap, then over the link delay to the instant it acts
    t, _, yaw = p.predict(1.0, (0.0, 0.0), 0.0, (0.0, 0.0), rate_measured=0.2, t_act=9.0, d_down=0.3)
    assert t == pytest.approx(1.8) and yaw == pytest.approx(0.2 * 0.3 - 1.0 * 0.5)
    # a pose at the cap's age, across a 0.3 s link, is carried all the way (it was cut 0.3 s short)
    t, _, _ = p.predict(1.0, (0.0, 0.0), 0.0, (0.0, 0.0), rate_measured=0.2, t_act=1.8, d_down=0.3)
    assert t == pytest.approx(1.8)


def _run_delayed(compensate: bool, delay_s=0.25, jitter_s=0.05, seconds=300.0):
    cfg = NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, latency_compensation=compensate)
    lp = DelayedLoop(delay_s, jitter_s, config=cfg)
    lp.engage_by_operator()
    errors = []
    while lp.t < seconds:
        lp.run(0.5)
        if lp.t > 150.0:
            errors.append(lp.true_mpf_error_m())
    rates = np.array([m.yaw_rate for t, m in lp.sent("SET_POSITION_TARGET_LOCAL_NED", since=150.0)])
    return lp, np.percentile(errors, 95), rates


def test_over_a_250_ms_link_the_compensated_node_follows_and_the_uncompensated_one_limit_cycles():
    lp, err_p95, rates = _run_delayed(True)
    assert lp.node.timesync.replies > 100
    assert lp.node.link_delay_s == pytest.approx(0.275, abs=0.04)     # 250 ms + half the 50 ms jitter (+ a step)
    assert err_p95 < 0.3 and np.std(rates) < 0.1                      # the true error, as with no delay at all
    _, err_p95_off, rates_off = _run_delayed(False)
    assert err_p95_off > 1.0 and np.std(rates_off) > 0.5              # without it: a yaw-rate limit cycle
    assert np.mean(np.abs(rates_off) > 0.99) > 0.1


def test_an_autopilot_that_never_answers_timesync_costs_only_the_compensation():
    cfg = NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN)
    lp = DelayedLoop(0.0, config=cfg)
    lp.vehicle._on_timesync = lambda msg, t: None                     # e.g. a stripped-down autopilot
    lp.engage_by_operator()
    lp.run(200.0)
    assert lp.node.timesync.rtt_s is None and lp.node.link_delay_s == 0.0
    assert lp.node.state == "engaged" and lp.true_mpf_error_m() < 0.3
    assert len(lp.sent("TIMESYNC")) == pytest.approx(200, abs=3)     # it keeps asking, once a second


def test_timesync_answers_for_other_nodes_are_not_taken():
    cfg = NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN)
    lp = DelayedLoop(0.0, config=cfg)
    other = M.MAVLink_timesync_message(tc1=5_000_000_000, ts1=1_234_567)
    lp.engage_by_operator()
    lp.run(5.0)
    before = lp.node.timesync.replies
    ignored = lp.node.stats.ignored
    for m in lp.w_vehicle([other]):
        lp.node.handle(m, lp.t)
    assert lp.node.timesync.replies == before and lp.node.stats.ignored == ignored + 1


def test_the_latency_benchmark_runs_the_node_loop_end_to_end():
    """bench/latency.py (the README's latency table) still runs: one node against its SITL, briefly.
    Its figures are the machine's; only that it measures something is checked here."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as tmp:
        r = subprocess.run([sys.executable, str(root / "bench" / "latency.py"), "--nodes", "1", "--seconds", "2",
                            "--warmup", "1", "--json", f"{tmp}/latency.json"],
                           capture_output=True, text=True, timeout=180, cwd=root)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        (result,) = json.loads(Path(f"{tmp}/latency.json").read_text())["results"]
    assert result["nodes"] == 1 and result["setpoints"] > 0
    assert result["p50_ms"] <= result["p99_ms"] and 0.0 <= result["late_fraction"] <= 1.0   # the script-checkable keys
