"""What the simulated target reports (``[target_fixes] reports``), on the wire (MAVLink, NMEA 2000) and
in the in-process simulation; and the simulation's diagnosis options (``--true-target``, ``--out``)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mpf_outer.errors import ConfigError
from mpf_outer.nmea2000 import (
    PGN_COG_SOG_RAPID,
    PGN_POSITION_RAPID,
    PGN_RATE_OF_TURN,
    PGN_VESSEL_HEADING,
    TARGET_PGNS,
    TargetFixDecoder,
)
from sitl.nmea2000 import target_pgns
from sitl.rover import UNIX_EPOCH_AT_BOOT_S
from sitl.target import StationaryTarget, StraightTarget
from sitl.target_link import (
    VELOCITY_NOISE_MS,
    YAW_RATE_NOISE_DPS,
    ReportedFix,
    ReportSpec,
    TargetBroadcaster,
)

HOME = (41.185, -8.705, 0.0)
BOTH = ("velocity", "yaw_rate")


def _wire(tb: TargetBroadcaster, duration_s: float, tick_s: float = 0.025) -> list:
    """Everything the target sent over ``duration_s``, packed and decoded as a node receives it."""
    enc, dec = M.MAVLink(None, srcSystem=tb.sysid, srcComponent=1), M.MAVLink(None)
    tb.advance(0.0)
    out = tb.pop_outgoing()
    for k in range(1, int(round(duration_s / tick_s)) + 1):
        tb.advance(k * tick_s)
        out += tb.pop_outgoing()
    return [dec.decode(bytearray(m.pack(enc))) for m in out]


def _of(msgs: list, kind: str) -> list:
    return [m for m in msgs if m.get_type() == kind]


# -- MAVLink -------------------------------------------------------------------------------------

def test_a_pose_only_target_says_its_pose_and_nothing_more():
    msgs = _wire(TargetBroadcaster(sysid=100, origin=HOME, pos_noise_m=1.0, heading_noise_rad=0.02), 20.0)
    ft = _of(msgs, "FOLLOW_TARGET")
    assert len(ft) == 21
    for m in ft:
        assert m.est_capabilities == 0b1001                    # position (bit 0), attitude (bit 3)
        assert all(math.isnan(v) for v in (*m.vel, *m.acc, *m.rates, *m.position_cov))
        assert math.isfinite(m.alt) and math.hypot(*m.attitude_q[::3]) == pytest.approx(1.0)
    # GLOBAL_POSITION_INT has no validity flags: a target that does not report velocity does not send it
    assert not _of(msgs, "GLOBAL_POSITION_INT") and not _of(msgs, "ATTITUDE")


def test_a_reporting_target_sends_velocity_on_both_messages_and_yaw_rate_on_attitude():
    tb = TargetBroadcaster(sysid=100, origin=HOME, model=StraightTarget(speed_ms=1.0, heading_rad=0.5),
                           reports=ReportSpec(BOTH))
    msgs = _wire(tb, 10.0)
    ft, gpi, att = _of(msgs, "FOLLOW_TARGET"), _of(msgs, "GLOBAL_POSITION_INT"), _of(msgs, "ATTITUDE")
    assert len(ft) == len(gpi) == len(att) == 11
    kinds = [m.get_type() for m in msgs if m.get_type() in ("FOLLOW_TARGET", "GLOBAL_POSITION_INT", "ATTITUDE")]
    assert kinds[:3] == ["FOLLOW_TARGET", "GLOBAL_POSITION_INT", "ATTITUDE"]   # FOLLOW_TARGET first in a fix
    for f, g, a in zip(ft, gpi, att):
        assert f.est_capabilities == 0b1011 and f.timestamp == g.time_boot_ms == a.time_boot_ms
        assert (g.lat, g.lon) == (f.lat, f.lon)
        assert (g.vx, g.vy) == (round(f.vel[0] * 100), round(f.vel[1] * 100))
        assert g.hdg == round(math.degrees(math.atan2(f.attitude_q[3], f.attitude_q[0]) * 2) * 100) % 36000
        assert a.yawspeed == f.rates[2] and f.rates[:2] == [0.0, 0.0]
        assert all(math.isnan(v) for v in f.acc)


def test_reported_velocity_alone_sends_no_attitude_and_yaw_rate_alone_no_position_int():
    vel = _wire(TargetBroadcaster(sysid=100, origin=HOME, reports=ReportSpec(("velocity",))), 5.0)
    assert _of(vel, "GLOBAL_POSITION_INT") and not _of(vel, "ATTITUDE")
    assert all(math.isnan(r) for m in _of(vel, "FOLLOW_TARGET") for r in m.rates)
    rate = _wire(TargetBroadcaster(sysid=100, origin=HOME, reports=ReportSpec(("yaw_rate",))), 5.0)
    assert _of(rate, "ATTITUDE") and not _of(rate, "GLOBAL_POSITION_INT")
    assert all(m.est_capabilities == 0b1001 and math.isnan(m.vel[0]) for m in _of(rate, "FOLLOW_TARGET"))


def test_reported_noise_has_the_stated_standard_deviation():
    turn = math.radians(3.0)                       # a 3 deg/s turn, held: its yaw rate and speed are exact
    model = StraightTarget(speed_ms=0.8, heading_rad=0.0, turns=((0.0, 1e4, turn * 1e4),))
    spec = ReportSpec(BOTH, velocity_noise_ms=0.2, yaw_rate_noise_rads=math.radians(0.5))
    tb = TargetBroadcaster(sysid=100, origin=HOME, model=model, period_s=0.1, reports=spec,
                           report_rng=np.random.default_rng(11))
    t, vel, rate = [], [], []
    for k in range(0, 3000):
        tb.advance(k * 0.1)
        for m in _of(tb.pop_outgoing(), "FOLLOW_TARGET"):
            t.append(m.timestamp * 1e-3)
            vel.append(m.vel[:2])
            rate.append(m.rates[2])
    t, vel, rate = np.array(t), np.array(vel), np.array(rate)
    yaw = turn * t                                   # the truth at each fix's time (to its 1 ms stamp)
    true_vel = 0.8 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    dv, dr = vel - true_vel, rate - turn
    assert len(t) == 3000
    for axis in (0, 1):
        assert abs(dv[:, axis].mean()) < 0.1 * 0.2 and np.std(dv[:, axis]) == pytest.approx(0.2, rel=0.06)
    assert abs(dr.mean()) < 0.1 * spec.yaw_rate_noise_rads
    assert np.std(dr) == pytest.approx(spec.yaw_rate_noise_rads, rel=0.06)
    assert abs(np.corrcoef(dv[:, 0], dr)[0, 1]) < 0.1                      # independent draws


def test_a_pose_only_target_draws_its_noise_as_it_always_did():
    """Dropout, then position, then heading, all from ``rng``: the pose-only stream of before reports
    existed; a target that also reports gets the same poses (its reports come from another stream)."""
    model = StraightTarget(speed_ms=0.5, heading_rad=0.2)
    kw = dict(sysid=100, origin=HOME, model=model, pos_noise_m=1.5, heading_noise_rad=0.03, dropout=0.2)
    plain = TargetBroadcaster(**kw, rng=np.random.default_rng(3))
    both = TargetBroadcaster(**kw, rng=np.random.default_rng(3), reports=ReportSpec(BOTH))
    plain.advance(0.0), both.advance(0.0)
    plain.advance(60.0), both.advance(60.0)
    rng = np.random.default_rng(3)
    expected = []
    for k in range(61):
        if rng.random() < 0.2:
            continue
        truth = model.step(model.initial(), float(k)) if k else model.initial()
        dn, de = rng.normal(0.0, 1.5, 2)
        expected.append((truth.pos_ned_m[0] + dn, truth.pos_ned_m[1] + de, truth.yaw_rad + rng.normal(0.0, 0.03)))
    got, got_both = plain.pop_fixes(), both.pop_fixes()
    assert len(got) == len(expected) == plain.fixes_sent == both.fixes_sent
    for a, b, (n, e, yaw) in zip(got, got_both, expected):
        assert (a.pos_ned_m[0], a.pos_ned_m[1], a.yaw_rad) == pytest.approx((n, e, yaw), abs=1e-9)
        assert np.array_equal(a.pos_ned_m, b.pos_ned_m) and a.yaw_rad == b.yaw_rad
        assert a.vel_ned_ms is None and a.yaw_rate_rads is None and b.vel_ned_ms is not None


def test_system_time_comes_at_1_hz_in_the_fleet_time_base_of_the_sitl_vehicles(tmp_path):
    from fleet.loopback import sitl_endpoints
    from fleet.scenario import load_scenario

    eps = sitl_endpoints(load_scenario("paper-dob3"))
    target, vehicle = eps[-1].entity, eps[0].entity
    seen = {"target": [], "vehicle": []}
    for k in range(0, 1201):
        t = k * 0.025
        for who, ent in (("target", target), ("vehicle", vehicle)):
            ent.advance(t)
            seen[who] += [(t, m) for m in ent.pop_outgoing() if m.get_type() == "SYSTEM_TIME"]
    tgt = seen["target"]
    assert len(tgt) == 31 and [m.time_boot_ms for _, m in tgt] == [1000 * k for k in range(31)]
    for t, m in tgt:            # the epoch plus its boot time, exactly: a fix's stamp maps to fleet time
        assert m.time_unix_usec == round(UNIX_EPOCH_AT_BOOT_S * 1e6) + 1000 * m.time_boot_ms
        assert m.time_unix_usec * 1e-6 == pytest.approx(UNIX_EPOCH_AT_BOOT_S + t, abs=1e-3)
    veh = {round(t, 3): m.time_unix_usec for t, m in seen["vehicle"]}
    common = [(veh[round(t, 3)], m.time_unix_usec) for t, m in tgt if round(t, 3) in veh]
    assert len(common) >= 20 and all(abs(a - b) <= 1000 for a, b in common)     # the same clock, to 1 ms


# -- NMEA 2000 -----------------------------------------------------------------------------------

def _fix(vel=None, rate=None):
    return ReportedFix(12.0, np.array([30.0, -20.0]), 0.7, None if vel is None else np.array(vel), rate)


def _pgns(frames) -> list:
    return [(f.arbitration_id >> 8) & 0x3FFFF for f in frames]


@pytest.mark.parametrize("vel, rate, pgns", [
    (None, None, [PGN_VESSEL_HEADING, PGN_POSITION_RAPID]),
    ((0.3, 0.4), None, [PGN_VESSEL_HEADING, PGN_COG_SOG_RAPID, PGN_POSITION_RAPID]),
    (None, -0.02, [PGN_VESSEL_HEADING, PGN_RATE_OF_TURN, PGN_POSITION_RAPID]),
    ((0.3, 0.4), -0.02, list(TARGET_PGNS)),
])
def test_nmea2000_sends_cog_sog_and_rate_of_turn_only_when_reported(vel, rate, pgns):
    frames = target_pgns(_fix(vel, rate), HOME, sid=9)
    assert _pgns(frames) == pgns
    dec = TargetFixDecoder()
    (got,) = [g for g in (dec.feed(f, 12.0) for f in frames) if g is not None]
    assert dec.stats.dropped == 0 and got.heading_rad == pytest.approx(0.7, abs=1e-4)
    if vel is None:
        assert got.cog_rad is None and got.sog_ms is None
    else:
        assert got.sog_ms == pytest.approx(0.5, abs=0.01) and got.cog_rad == pytest.approx(math.atan2(0.4, 0.3), abs=1e-4)
    assert got.yaw_rate_rads == (None if rate is None else pytest.approx(rate, abs=1e-7))


def test_the_sitl_target_fixes_carry_their_reports_onto_nmea2000():
    """``pop_fixes`` (what ``mpf-sitl --n2k-interface`` publishes) has the same noisy values as MAVLink."""
    tb = TargetBroadcaster(sysid=100, origin=HOME, model=StraightTarget(speed_ms=1.0), reports=ReportSpec(BOTH))
    msgs = _wire(tb, 3.0)
    ft, fixes = _of(msgs, "FOLLOW_TARGET"), tb.pop_fixes()
    assert len(ft) == len(fixes) == 4
    dec = TargetFixDecoder()
    for m, fx in zip(ft, fixes):
        (got,) = [g for g in (dec.feed(f, fx.t) for f in target_pgns(fx, HOME, sid=1)) if g is not None]
        assert got.sog_ms == pytest.approx(math.hypot(*m.vel[:2]), abs=0.006)
        assert got.yaw_rate_rads == pytest.approx(m.rates[2], abs=1e-6)
    pose_only = TargetBroadcaster(sysid=100, origin=HOME)
    pose_only.advance(0.0)
    assert _pgns(target_pgns(pose_only.pop_fixes()[0], HOME, sid=0)) == [PGN_VESSEL_HEADING, PGN_POSITION_RAPID]


# -- the fleet file --------------------------------------------------------------------------------

def _fleet_file(tmp_path, body: str, name: str = "f.toml") -> str:
    p = tmp_path / name
    p.write_text('extends = "paper-dob3"\n' + body)
    return str(p)


def test_reports_default_to_none_and_the_noises_to_a_gnss_and_a_mems_gyro(tmp_path):
    from fleet.scenario import load_scenario

    sc = load_scenario("paper-dob3")
    assert sc.fixes.reports == () and sc.fixes.report_spec == ReportSpec(())
    assert (sc.fixes.velocity_noise_ms, sc.fixes.yaw_rate_noise_dps) == (VELOCITY_NOISE_MS, YAW_RATE_NOISE_DPS) \
        == (0.1, 0.1)
    sc = load_scenario(_fleet_file(tmp_path, '[target_fixes]\nreports = ["yaw_rate", "velocity"]\n'
                                             'velocity_noise_ms = 0.05\nyaw_rate_noise_dps = 0.2\n'))
    assert sc.fixes.report_spec == ReportSpec(("yaw_rate", "velocity"), 0.05, math.radians(0.2))
    assert sc.with_overrides(noise_free=True).fixes.report_spec == ReportSpec(("yaw_rate", "velocity"), 0.0, 0.0)


@pytest.mark.parametrize("body, match", [
    ('reports = "velocity"\n', r'^target_fixes\.reports: a list of "velocity", "yaw_rate"'),
    ('reports = ["heading"]\n', r"^target_fixes\.reports\[0\]: 'heading' is not something a target reports"),
    ('reports = ["velocity", 3]\n', r"^target_fixes\.reports\[1\]: 3 is not"),
    ('reports = ["velocity", "velocity"]\n', r"^target_fixes\.reports\[1\]: 'velocity' is listed twice"),
    ("velocity_noise_ms = -0.1\n", r"^target_fixes\.velocity_noise_ms: must be a number >= 0"),
    ("velocity_noise_ms = nan\n", r"^target_fixes\.velocity_noise_ms: must be a number >= 0"),
    ("yaw_rate_noise_dps = true\n", r"^target_fixes\.yaw_rate_noise_dps: must be a number >= 0"),
    ("yaw_rate_noise_dps = '0.1'\n", r"^target_fixes\.yaw_rate_noise_dps: must be a number >= 0"),
    ("report = ['velocity']\n", r"^target_fixes\.report: unknown key"),
])
def test_a_bad_target_fixes_value_fails_the_load_naming_its_key(tmp_path, body, match):
    from fleet.scenario import load_scenario

    with pytest.raises(ConfigError, match=match):
        load_scenario(_fleet_file(tmp_path, "[target_fixes]\n" + body))


# -- the in-process simulation -------------------------------------------------------------------

def _recording_estimator(monkeypatch):
    """fleet.sim's estimators, recording every update call (and accepting the reported keywords)."""
    import fleet.sim
    from mpf_outer.estimator import TargetEstimator

    calls = []

    class Recording(TargetEstimator):
        def update(self, t_fix, pos_ned_m, yaw_rad=None, **extra):
            calls.append((t_fix, np.array(pos_ned_m), yaw_rad, extra))
            return super().update(t_fix, pos_ned_m, yaw_rad)

    monkeypatch.setattr(fleet.sim, "TargetEstimator", Recording)
    return calls


def _straight_patch(reports=(), **fixes):
    return {"target": {"type": "straight", "speed_ms": 0.6, "heading_deg": 30.0},
            "target_fixes": {"pos_noise_m": 0.5, "heading_noise_deg": 1.0, "reports": list(reports), **fixes},
            "duration_s": 400.0, "transient_s": 100.0}


def test_the_simulation_passes_the_reported_fields_with_their_noise(monkeypatch):
    from fleet.scenario import load_scenario
    from fleet.sim import simulate

    base = load_scenario("paper-dob3")
    calls = _recording_estimator(monkeypatch)
    simulate(base.with_overrides(patch=_straight_patch()))
    plain = list(calls)
    assert plain and all(extra == {} for *_, extra in plain)           # pose only: called exactly as before
    calls.clear()
    simulate(base.with_overrides(patch=_straight_patch(BOTH, velocity_noise_ms=0.15, yaw_rate_noise_dps=0.3)))
    assert len(calls) == len(plain)
    for (t, p, y, _), (t2, p2, y2, extra) in zip(plain, calls):        # the same poses, seed for seed
        assert t == t2 and np.array_equal(p, p2) and y == y2 and set(extra) == {"vel_ned_ms", "yaw_rate_rads"}
    # one call per fix: each went to all three vehicles, whose estimators, fed the same fixes, share one
    # object and apply it once (fleet.sim._Fleet); deduplicated by the fix's time either way
    one_each = list({c[0]: c for c in calls}.values())
    true_vel = 0.6 * np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    dv = np.array([c[3]["vel_ned_ms"] for c in one_each]) - true_vel
    dr = np.array([c[3]["yaw_rate_rads"] for c in one_each])
    assert len(one_each) == 400 and np.std(dv) == pytest.approx(0.15, rel=0.1) and abs(dv.mean()) < 0.02
    assert np.std(dr) == pytest.approx(math.radians(0.3), rel=0.1)


def test_reports_need_an_estimator_that_fuses_them():
    """Until mpf_outer.estimator takes ``vel_ned_ms`` / ``yaw_rate_rads`` a reporting run is refused at start,
    naming the key; once it does, the run goes through."""
    import inspect

    from fleet.scenario import load_scenario
    from fleet.sim import simulate
    from mpf_outer.estimator import TargetEstimator

    sc = load_scenario("paper-dob3").with_overrides(patch=_straight_patch(("velocity",)), duration_s=20.0)
    if "vel_ned_ms" in inspect.signature(TargetEstimator.update).parameters:
        assert simulate(sc).setpoints > 0
    else:
        with pytest.raises(ConfigError, match=r"^target_fixes\.reports: \['velocity'\] needs a target estimator"):
            simulate(sc)


ZIGZAG = """
duration_s = 600.0
transient_s = 150.0
[target]
type = "straight"
speed_ms = 0.5
heading_deg = 0.0
turns = [{start_s = 180.0, duration_s = 30.0, turn_deg = 90.0},
         {start_s = 330.0, duration_s = 30.0, turn_deg = -90.0},
         {start_s = 480.0, duration_s = 30.0, turn_deg = 90.0}]
[target_fixes]
pos_noise_m = 1.0
heading_noise_deg = 1.0
"""


def _sim_cli(*args) -> int:
    from fleet.cli import main
    return main(["sim", *args, "--no-progress"])


def test_true_target_separates_the_estimate_s_error_from_the_control_s(tmp_path, capsys):
    f = _fleet_file(tmp_path, ZIGZAG)
    est_json, true_json = tmp_path / "est.json", tmp_path / "true.json"
    assert _sim_cli(f, "--json", str(est_json)) == 0
    assert _sim_cli(f, "--true-target", "--json", str(true_json)) == 0
    assert "target input: the TRUE target state" in capsys.readouterr().out
    est, true = json.loads(est_json.read_text()), json.loads(true_json.read_text())
    assert "target_input" not in est and true["target_input"] == "truth"
    worst = lambda m: max(v["mpf_error_p95_m"] for v in m["vehicles"].values())     # noqa: E731
    assert worst(est) > 1.0                  # the estimate lags every 3 deg/s turn of the zig-zag
    assert worst(true) < 0.1 and worst(true) < 0.05 * worst(est)


def test_target_reports_switches_what_the_target_reports_on_the_same_scenario(tmp_path, capsys):
    from fleet.cli import main

    f = _fleet_file(tmp_path, ZIGZAG + 'reports = ["velocity", "yaw_rate"]\n')
    rep_json, pose_json = tmp_path / "rep.json", tmp_path / "pose.json"
    assert _sim_cli(f, "--json", str(rep_json)) == 0
    assert _sim_cli(f, "--target-reports", "pose", "--json", str(pose_json)) == 0
    rep, pose = json.loads(rep_json.read_text()), json.loads(pose_json.read_text())
    assert pose["scenario"].endswith("+reports=pose") and "+reports" not in rep["scenario"]
    worst = lambda m: max(v["mpf_error_p95_m"] for v in m["vehicles"].values())     # noqa: E731
    assert worst(rep) < 0.8 * worst(pose)     # a turn's start is seen in the reported rate at once
    with pytest.raises(SystemExit) as e:
        main(["sim", f, "--target-reports", "velocity,heading"])
    assert e.value.code == 2 and "expected 'pose' or a comma-separated list of velocity, yaw_rate" in capsys.readouterr().err


def test_out_writes_a_run_directory_that_report_and_plot_read(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from fleet.cli import main
    from mpf_outer.run import CSV_FIELDS

    out = tmp_path / "run"
    assert _sim_cli("paper-dob3", "--duration", "200", "--seed", "3", "--out", str(out)) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(["trajectories.png", "errors.png", "setpoints.png", "corrections.png",
                           "disturbances.png", "target_velocity.png"])
    assert all((out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    for vid in (1, 2, 3):
        rows = list(csv.DictReader(open(out / f"node{vid}.csv")))
        assert tuple(rows[0]) == CSV_FIELDS and len(rows) == 2000
        assert float(rows[-1]["t_fleet_s"]) == pytest.approx(UNIX_EPOCH_AT_BOOT_S + 199.9)
        assert rows[-1]["mode"] in ("law", "turning") and math.isfinite(float(rows[-1]["target_vn_ms"]))
    truth = list(csv.DictReader(open(out / "truth.csv")))
    assert len(truth) == 4 * 2000 and {r["sysid"] for r in truth} == {"1", "2", "3", "100"}
    run = json.loads((out / "run.json").read_text())
    assert run["clock"] == "in-process" and run["target_input"] == "estimate" and run["seed"] == 3
    sim = json.loads((out / "metrics.json").read_text())
    capsys.readouterr()
    assert main(["report", str(out)]) == 0                     # recomputed from the CSVs, as for a MAVLink run
    assert "plots: trajectories.png" in capsys.readouterr().out
    rep = json.loads((out / "metrics.json").read_text())
    assert rep["truth"] == sim["truth"] == "in-process simulation" and rep["target_input"] == "estimate"
    assert rep["setpoints"] == sim["setpoints"] == 6000 and rep["setpoints_out_of_limits"] == 0
    for vid, v in sim["vehicles"].items():
        assert rep["vehicles"][vid]["mpf_error_p95_m"] == pytest.approx(v["mpf_error_p95_m"], abs=0.01)
    assert main(["plot", str(out)]) == 0
    # the fleet file written is the scenario as run: loading it gives the same run
    from fleet.scenario import load_scenario
    again = load_scenario(str(out / "fleet.toml"))
    assert (again.seed, again.duration_s, again.name) == (3, 200.0, "paper-dob3")


def test_out_refuses_a_3d_scenario_before_running(tmp_path):
    from fleet.simout import RunDirWriter
    from mpf_outer.errors import MpfError

    class Flat:
        dim = 3
    with pytest.raises(MpfError, match="planar"):
        RunDirWriter(tmp_path / "x", Flat())
    assert not (tmp_path / "x").exists()


def test_a_stationary_target_reports_zero_velocity_plus_noise():
    tb = TargetBroadcaster(sysid=100, origin=HOME, model=StationaryTarget(), reports=ReportSpec(("velocity",), 0.0))
    ft = _of(_wire(tb, 3.0), "FOLLOW_TARGET")
    assert all(m.est_capabilities & 0b10 and m.vel[:2] == [0.0, 0.0] for m in ft)


def test_mpf_sitl_target_reports_what_it_is_told():
    from sitl.cli import build_endpoints, build_parser

    def target(*argv):
        return build_endpoints(build_parser().parse_args(["--target", "--port", "0", *argv]))[-1].entity

    assert target().reports == ReportSpec(())
    assert target("--target-reports", "yaw_rate, velocity").reports.names == ("yaw_rate", "velocity")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--target-reports", "heading"])
