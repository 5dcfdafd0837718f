"""Targets that manoeuvre as real ones do (issue 10): a straight target's speed schedule with a finite
acceleration and its turns with a finite yaw acceleration, exact under any step; recorded tracks
(CSV, GPX, MAVLink tlog) replayed as the target; and the built-in target scenarios."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from sitl.target import StraightTarget, target_from_config, turn_duration_s, turn_peak_rate


def run(target, dt: float, until_s: float, truth=None):
    """Truths every ``dt`` from ``target.initial()`` (or ``truth``) up to ``until_s``."""
    s = target.initial() if truth is None else truth
    out = [s]
    for _ in range(round((until_s - s.t) / dt)):
        s = target.step(s, dt)
        out.append(s)
    return out


# --------------------------------------------------------------------------- straight: speeds


def test_speed_schedule_ramps_at_the_acceleration_and_holds():
    """1 m/s, stop at 100 s, go again at 200 s to 1.5 m/s, at 0.1 m/s^2: 10 s down, 15 s up."""
    t = StraightTarget(speed_ms=1.0, speeds=((100.0, 0.0), (200.0, 1.5)), accel_ms2=0.1)
    assert [t.speed_at(x) for x in (99.9, 100.0, 105.0, 110.0, 150.0, 200.0, 207.5, 215.0, 900.0)] == \
        pytest.approx([1.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.75, 1.5, 1.5], abs=1e-12)
    truths = run(t, 0.1, 300.0)
    speed = np.array([np.linalg.norm(s.vel_ned_ms) for s in truths])
    assert np.abs(np.diff(speed)).max() <= 0.1 * 0.1 + 1e-12        # never faster than accel_ms2
    # distance: 100 m, the 5 m of the stop ramp, nothing while stopped, 11.25 m of the start ramp, 85 s at 1.5
    end = truths[-1]
    assert end.pos_ned_m == pytest.approx([100.0 + 5.0 + 11.25 + 85.0 * 1.5, 0.0], abs=1e-9)
    stopped = [s for s in truths if 110.0 <= s.t <= 200.0]
    assert all(np.all(s.vel_ned_ms == 0.0) for s in stopped)
    assert stopped[0].pos_ned_m == pytest.approx(stopped[-1].pos_ned_m, abs=1e-12)


def test_a_speed_change_begun_before_the_last_one_ended_ramps_from_where_it_is():
    t = StraightTarget(speed_ms=0.0, speeds=((0.0, 2.0), (5.0, 0.0)), accel_ms2=0.2)
    assert t.speed_at(5.0) == pytest.approx(1.0)         # half-way up when the stop begins
    assert t.speed_at(7.5) == pytest.approx(0.5) and t.speed_at(10.0) == 0.0 and t.speed_at(50.0) == 0.0


# --------------------------------------------------------------------------- straight: turns


def test_trapezoidal_turn_reaches_its_angle_and_peak_rate():
    """90 deg at 3 deg/s peak with 1 deg/s^2: 3 s ramps, 27 s at the peak, 33 s in all."""
    a, w = math.radians(1.0), math.radians(3.0)
    D = turn_duration_s(math.pi / 2, w, a)
    assert D == pytest.approx(33.0)
    assert turn_peak_rate(math.pi / 2, D, a) == pytest.approx(w, rel=1e-12)
    t = StraightTarget(speed_ms=1.0, turns=((10.0, D, math.pi / 2),), yaw_accel_rads2=a)
    truths = run(t, 0.05, 60.0)
    rates = np.array([s.yaw_rate_rads for s in truths])
    assert rates.max() == pytest.approx(w, rel=1e-12) and rates.min() == 0.0
    assert np.abs(np.diff(rates)).max() <= a * 0.05 + 1e-12             # the rate ramps, never steps
    assert truths[-1].yaw_rad == pytest.approx(math.pi / 2, abs=1e-12)
    assert t.yaw_rate_at(11.5) == pytest.approx(math.radians(1.5))   # 1.5 s up the ramp
    yaw = np.unwrap([s.yaw_rad for s in truths])
    assert np.gradient(yaw, 0.05)[200:400] == pytest.approx(rates[200:400], abs=1e-3)  # yaw rate = d yaw / dt


def test_a_short_turn_is_a_triangle_and_a_too_short_one_is_refused():
    a = math.radians(2.0)
    # 10 deg at up to 5 deg/s with 2 deg/s^2: never reaches 5 deg/s; 2 sqrt(10 / 2) s
    D = turn_duration_s(math.radians(10.0), math.radians(5.0), a)
    assert D == pytest.approx(2.0 * math.sqrt(5.0))
    assert turn_peak_rate(math.radians(-10.0), D, a) == pytest.approx(-math.radians(2.0 * math.sqrt(5.0)))
    with pytest.raises(ConfigError, match=r"turns\[0\]: a turn of 90 deg in 10 s needs a yaw acceleration >= 3\.6"):
        StraightTarget(turns=((0.0, 10.0, math.pi / 2),), yaw_accel_rads2=a)


def test_a_turn_with_finite_yaw_acceleration_ends_where_todays_does_in_heading_and_time():
    step = StraightTarget(speed_ms=1.0, turns=((10.0, 40.0, -math.pi / 2),))
    ramp = StraightTarget(speed_ms=1.0, turns=((10.0, 40.0, -math.pi / 2),), yaw_accel_rads2=math.radians(1.0))
    a, b = run(step, 1.0, 60.0)[-1], run(ramp, 1.0, 60.0)[-1]
    assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=1e-12) == pytest.approx(-math.pi / 2)
    assert np.linalg.norm(a.pos_ned_m - b.pos_ned_m) < 1.0   # the same turn, the corners eased


@pytest.mark.parametrize("yaw_accel_dps2", [None, 0.5])
def test_step_composition_is_exact(yaw_accel_dps2):
    """One step of 10 s lands where ten of 1 s and a hundred of 0.1 s do, through ramps and turns."""
    spec = {"type": "straight", "speed_ms": 1.2, "heading_deg": 30.0, "turn_rate_dps": 3.0, "accel_ms2": 0.15,
            "turns": [{"start_s": 13.3, "turn_deg": 90.0}, {"start_s": 71.0, "turn_deg": -135.0}],
            "speeds": [{"start_s": 41.7, "speed_ms": 0.0}, {"start_s": 55.0, "speed_ms": 1.6}]}
    if yaw_accel_dps2 is not None:
        spec["yaw_accel_dps2"] = yaw_accel_dps2
    t = target_from_config(spec)
    ends = [run(t, dt, 150.0)[-1] for dt in (10.0, 1.0, 0.1, 0.7 * 150.0 / 105.0)]
    for e in ends[1:]:
        assert e.t == pytest.approx(150.0)
        assert e.pos_ned_m == pytest.approx(ends[0].pos_ned_m, abs=1e-9)
        assert e.yaw_rad == pytest.approx(ends[0].yaw_rad, abs=1e-12)
        assert e.vel_ned_ms == pytest.approx(ends[0].vel_ned_ms, abs=1e-12)
        assert e.yaw_rate_rads == ends[0].yaw_rate_rads


def test_truth_is_consistent_velocity_is_the_derivative_of_position():
    t = target_from_config({"type": "straight", "speed_ms": 1.0, "yaw_accel_dps2": 1.0, "turn_rate_dps": 4.0,
                            "turns": [{"start_s": 5.0, "turn_deg": 120.0}],
                            "speeds": [{"start_s": 20.0, "speed_ms": 0.3}]})
    truths = run(t, 0.01, 60.0)
    pos = np.array([s.pos_ned_m for s in truths])
    vel = np.array([s.vel_ned_ms for s in truths])
    yaw = np.array([s.yaw_rad for s in truths])
    assert np.gradient(pos, 0.01, axis=0)[1:-1] == pytest.approx(vel[1:-1], abs=1e-3)  # (at the corners of v(t))
    assert np.arctan2(vel[:, 1], vel[:, 0]) == pytest.approx(yaw, abs=1e-12)


def test_current_is_added_to_the_scripted_motion():
    t = StraightTarget(speed_ms=1.0, speeds=((0.0, 0.0),), accel_ms2=0.5)
    s = run(t, 1.0, 10.0)[-1]
    d = t.step(s, 10.0, np.array([0.1, 0.2]))
    assert d.pos_ned_m - s.pos_ned_m == pytest.approx([1.0, 2.0]) and d.vel_ned_ms == pytest.approx([0.1, 0.2])


def test_straight_config_keys():
    t = target_from_config({"type": "straight", "speed_ms": 1.0, "yaw_accel_dps2": 1.0, "turn_rate_dps": 3.0,
                            "accel_ms2": 0.05,
                            "turns": [{"start_s": 10, "turn_deg": 90}, {"start_s": 100, "rate_dps": 5, "turn_deg": -90},
                                      {"start_s": 200, "duration_s": 60, "turn_deg": 45}],
                            "speeds": [{"start_s": 300, "speed_ms": 0}]})
    assert np.array(t.turns) == pytest.approx(np.array([(10.0, 33.0, math.pi / 2), (100.0, 23.0, -math.pi / 2),
                                                        (200.0, 60.0, math.pi / 4)]))
    assert t.speeds == ((300.0, 0.0),) and t.accel_ms2 == 0.05 and t.yaw_accel_rads2 == pytest.approx(math.radians(1))
    old = target_from_config({"type": "straight", "turns": [{"start_s": 10, "duration_s": 30, "turn_deg": 90}]})
    assert old == StraightTarget(turns=((10.0, 30.0, math.radians(90.0)),)) and math.isinf(old.yaw_accel_rads2)


@pytest.mark.parametrize("spec, message", [
    ({"turns": [{"start_s": 0, "turn_deg": 90}]}, r"target\.turns\[0\]\.duration_s: required"),
    ({"turns": [{"start_s": 0, "turn_deg": 90, "duration_s": 9, "rate_dps": 3}]},
     r"target\.turns\[0\]: give duration_s or rate_dps, not both"),
    ({"turns": [{"start_s": 0, "turn_deg": 90, "rate_dps": 0}]}, r"target\.turns\[0\]\.rate_dps: must be > 0"),
    ({"yaw_accel_dps2": 0}, r"target\.yaw_accel_dps2: must be > 0"),
    ({"yaw_accel_dps2": 1, "turns": [{"start_s": 0, "turn_deg": 90, "duration_s": 10}]},
     r"target\.turns\[0\]: a turn of 90 deg in 10 s needs a yaw acceleration >= 3\.6 deg/s\^2, got 1"),
    ({"speeds": [{"start_s": 0, "speed_ms": -1}]}, r"target\.speeds\[0\]\.speed_ms: must be >= 0"),
    ({"speeds": [{"start_s": 0, "speed": 1}]}, r"target\.speeds\[0\]: unknown key\(s\) 'speed'"),
    ({"speeds": [[0, 1]]}, r"target\.speeds\[0\]: expected a table"),
    ({"speeds": [{"start_s": 5, "speed_ms": 1}, {"start_s": 5, "speed_ms": 0}]}, r"target\.speeds: two changes at 5\.0 s"),
    ({"accel_ms2": 0}, r"target\.accel_ms2: must be > 0"),
])
def test_straight_config_errors_name_the_field(spec, message):
    with pytest.raises(ConfigError, match=message):
        target_from_config({"type": "straight", **spec})


# --------------------------------------------------------------------------- tracks: loaders

ORIGIN = (41.185, -8.705, 0.0)


def geodetic(n, e):
    import pymap3d

    lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *ORIGIN)
    return lat, lon


def ned(lat, lon):
    import pymap3d

    n, e, _ = pymap3d.geodetic2ned(lat, lon, 0.0, *ORIGIN)
    return np.array([n, e])


def write_csv(path, rows, header="t_s,lat_deg,lon_deg"):
    path.write_text(header + "\n" + "\n".join(",".join(str(c) for c in r) for r in rows) + "\n")
    return path


def circle_rows(n=61, dt=1.0, r=50.0, v=1.0, columns=("sog", "cog", "heading")):
    """Samples of a clockwise 50 m circle at 1 m/s round the origin, from north of it."""
    rows = []
    for k in range(n):
        a = v * k * dt / r
        lat, lon = geodetic(r * math.cos(a), r * math.sin(a))
        row = [k * dt, f"{lat:.9f}", f"{lon:.9f}"]
        course = math.degrees(a) + 90.0
        row += [{"sog": v, "cog": course % 360.0, "heading": (course + 5.0) % 360.0}[c] for c in columns]
        rows.append(row)
    return rows


def test_csv_loads_every_column_and_skips_comments_and_blanks(tmp_path):
    from sitl.track import load_csv

    p = tmp_path / "boat.csv"
    p.write_text("# logged by hand\n t_s , lat_deg,lon_deg,heading_deg,sog_ms,cog_deg\n\n"
                 "100.0,41.1,-8.7,10,1.5,12\n# a gap\n101.5,41.2,-8.6,370,1.0,350\n")
    tr = load_csv(p)
    assert tr.t_s.tolist() == [0.0, 1.5] and tr.lat_deg.tolist() == [41.1, 41.2] and tr.lon_deg.tolist() == [-8.7, -8.6]
    assert tr.heading_deg.tolist() == [10.0, 370.0] and tr.sog_ms.tolist() == [1.5, 1.0]
    assert tr.cog_deg.tolist() == [12.0, 350.0] and tr.source == str(p)
    only = load_csv(write_csv(tmp_path / "pos.csv", [[0, 41.1, -8.7], [1, 41.2, -8.7]]))
    assert only.sog_ms is None and only.cog_deg is None and only.heading_deg is None


def test_gpx_loads_the_track_points_of_every_segment(tmp_path):
    from sitl.track import load_gpx

    p = tmp_path / "ride.gpx"
    p.write_text("""<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">
  <wpt lat="1" lon="2"><time>2024-05-01T09:00:00Z</time></wpt>
  <trk><name>survey</name>
    <trkseg>
      <trkpt lat="41.1850" lon="-8.7050"><ele>0</ele><time>2024-05-01T10:00:00Z</time></trkpt>
      <trkpt lat="41.1851" lon="-8.7050"><time>2024-05-01T10:00:01.5Z</time></trkpt>
    </trkseg>
    <trkseg>
      <trkpt lat="41.1852" lon="-8.7049"><time>2024-05-01T11:00:03+01:00</time></trkpt>
    </trkseg>
  </trk>
</gpx>
""")
    tr = load_gpx(p)
    assert tr.t_s.tolist() == [0.0, 1.5, 3.0]          # the last one's zone is +01:00
    assert tr.lat_deg.tolist() == [41.185, 41.1851, 41.1852] and tr.lon_deg.tolist() == [-8.705, -8.705, -8.7049]
    assert tr.sog_ms is None and tr.heading_deg is None


def write_tlog(path, samples):
    """``samples``: (t_s, sysid, lat, lon, vn, ve, hdg_deg or None); each GLOBAL_POSITION_INT after its
    8-byte big-endian microsecond timestamp, as MAVProxy and QGroundControl write them."""
    import struct

    from pymavlink.dialects.v20 import ardupilotmega as M

    with open(path, "wb") as fh:
        for t, sysid, lat, lon, vn, ve, hdg in samples:
            mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
            hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
            gpi = M.MAVLink_global_position_int_message(
                int(t * 1000), int(round(lat * 1e7)), int(round(lon * 1e7)), 0, 0, int(round(vn * 100)),
                int(round(ve * 100)), 0, 65535 if hdg is None else int(round(hdg * 100)) % 36000)
            for m in (hb, gpi):
                fh.write(struct.pack(">Q", int((1.7e9 + t) * 1e6)) + m.pack(mav))
    return path


def test_tlog_takes_one_vessels_global_position_int(tmp_path):
    from sitl.track import load_tlog

    samples = []
    for k in range(5):
        samples.append((10.0 + k, 7, 41.185 + 1e-5 * k, -8.705, 1.0, 0.5, 30.0))
        samples.append((10.0 + k, 9, 0.0, 0.0, 0.0, 0.0, None) if k == 0 else (10.0 + k, 9, 41.0, -8.0, 0.0, 0.0, None))
    samples.append((14.0, 7, 41.185 + 4e-5, -8.705, 1.0, 0.5, 30.0))    # the same sample logged twice
    p = write_tlog(tmp_path / "flight.tlog", samples)
    tr = load_tlog(p, system_id=7)
    assert tr.t_s.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert tr.lat_deg == pytest.approx(41.185 + 1e-5 * np.arange(5), abs=1e-9)
    assert tr.sog_ms == pytest.approx(math.hypot(1.0, 0.5)) and tr.cog_deg == pytest.approx(math.degrees(math.atan2(0.5, 1.0)))
    assert tr.heading_deg.tolist() == [30.0] * 5
    other = load_tlog(p, system_id=9)                  # no heading (65535), the fix-less first sample skipped
    assert other.t_s.tolist() == [0.0, 1.0, 2.0, 3.0] and other.heading_deg is None
    alone = write_tlog(tmp_path / "one.tlog", [s for s in samples if s[1] == 7])
    assert load_tlog(alone).t_s.tolist() == tr.t_s.tolist()          # one vessel: no system id needed
    with pytest.raises(ConfigError, match=r"flight\.tlog: no GLOBAL_POSITION_INT from system id 5 "
                                          r"\(systems that sent them: 7, 9\)"):
        load_tlog(p, system_id=5)
    with pytest.raises(ConfigError, match=r"flight\.tlog: GLOBAL_POSITION_INT from systems 7, 9: give the vessel's system_id"):
        load_tlog(p)


# --------------------------------------------------------------------------- tracks: bad files

@pytest.mark.parametrize("text, message", [
    ("t_s,lat_deg,lon_deg\n0,41,-8\n1,41.0001,x\n", r"bad\.csv: line 3, column 3 \(lon_deg\): expected a number, got 'x'"),
    ("# c\nt_s,lat_deg,lon_deg\n0,41,-8\n1,91,-8\n", r"bad\.csv: line 4, column 2 \(lat_deg\): 91 is out of range \[-90, 90\]"),
    ("t_s,lat_deg,lon_deg,sog_ms\n0,41,-8,1\n1,41,-8,nan\n", r"line 3, column 4 \(sog_ms\): expected a finite number, got 'nan'"),
    ("t_s,lat_deg,lon_deg\n0,41,-8\n0,41,-8\n", r"bad\.csv: line 3, column 1 \(t_s\): time 0 is not after the previous sample's 0"),
    ("t_s,lat_deg,lon_deg\n0,41,-8\n1,41\n", r"bad\.csv: line 3: 2 fields, the header has 3"),
    ("t_s,lat_deg\n0,41\n", r"bad\.csv: line 1: the header has no column 'lon_deg'"),
    ("t_s,lat_deg,lon_deg,speed\n", r"bad\.csv: line 1, column 4: unknown column 'speed'"),
    ("# nothing\n", r"bad\.csv: no header line"),
    ("t_s,lat_deg,lon_deg\n0,41,-8\n", r"bad\.csv: a track needs at least 2 samples, got 1"),
])
def test_a_bad_csv_names_the_file_line_and_column(tmp_path, text, message):
    from sitl.track import load_csv

    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_csv(tmp_path / "bad.csv")


GPX_HEAD = '<?xml version="1.0"?>\n<gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1">\n<trk><trkseg>\n'


@pytest.mark.parametrize("body, message", [
    ('<trkpt lat="41" lon="-8"><time>2024-01-01T00:00:00Z</time></trkpt>\n<trkpt lat="41" lon="-8"></trkpt>\n',
     r"bad\.gpx: line 5, column 1: <trkpt> \(track point 2\): no <time>"),
    ('<trkpt lat="north" lon="-8"><time>2024-01-01T00:00:00Z</time></trkpt>\n',
     r"bad\.gpx: line 4, column 1: <trkpt> \(track point 1\): lat='north' is not a number"),
    ('  <trkpt lon="-8"><time>2024-01-01T00:00:00Z</time></trkpt>\n',
     r"bad\.gpx: line 4, column 3: <trkpt> \(track point 1\): no lat attribute"),
    ('<trkpt lat="41" lon="-8"><time>yesterday</time></trkpt>\n',
     r"bad\.gpx: line 4, column \d+: <time>: 'yesterday' is not an ISO 8601 time"),
    (('<trkpt lat="41" lon="-8"><time>2024-01-01T00:00:01Z</time></trkpt>\n'
      '<trkpt lat="41" lon="-8"><time>2024-01-01T00:00:00Z</time></trkpt>\n'),
     r"bad\.gpx: line 5, column \d+: <time>: 2024-01-01T00:00:00Z is not after the previous track point's time"),
    ('<trkpt lat="41" lon="-8"><time>2024-01-01T00:00:00Z</time></trkpt>\n<trkpt lat="41"',
     r"bad\.gpx: line 5, column \d+: not GPX \(XML\)"),
])
def test_a_bad_gpx_names_the_file_and_the_element(tmp_path, body, message):
    from sitl.track import load_gpx

    tail = "" if body.endswith('lat="41"') else "</trkseg></trk>\n</gpx>\n"
    (tmp_path / "bad.gpx").write_text(GPX_HEAD + body + tail)
    with pytest.raises(ConfigError, match=message):
        load_gpx(tmp_path / "bad.gpx")


def test_a_gpx_without_a_track_says_so(tmp_path):
    from sitl.track import load_gpx

    (tmp_path / "route.gpx").write_text('<gpx version="1.1"><rte><rtept lat="1" lon="2"/></rte></gpx>')
    with pytest.raises(ConfigError, match=r"route\.gpx: no <trkpt> in a <trk><trkseg>"):
        load_gpx(tmp_path / "route.gpx")


@pytest.mark.parametrize("spec, message", [
    ({}, r"target\.file: required"),
    ({"file": "nowhere.csv"}, r"target\.file: no such file '.*nowhere\.csv'"),
    ({"file": "boat.txt"}, r"boat\.txt: unknown track format '\.txt'"),
    ({"file": "boat.csv", "format": "kml"}, r"target\.format: 'csv', 'gpx' or 'tlog', got 'kml'"),
    ({"file": "boat.csv", "system_id": 7}, r"target\.system_id: only for a tlog track"),
    ({"file": "boat.csv", "time_scale": 0}, r"target\.time_scale: must be > 0"),
    ({"file": "boat.csv", "start_s": 60}, r"target\.start_s: must be in \[0, 60\) s \(the track's length\)"),
    ({"file": "boat.csv", "speed_ms": 1}, r"target: unknown key\(s\) 'speed_ms'"),
])
def test_track_config_errors_name_the_field(tmp_path, spec, message):
    write_csv(tmp_path / "boat.csv", circle_rows(columns=()))
    (tmp_path / "boat.txt").write_text("")
    with pytest.raises(ConfigError, match=message):
        target_from_config({"type": "track", **spec}, origin=ORIGIN, base_dir=tmp_path)


# --------------------------------------------------------------------------- tracks: replay

SCENARIOS = Path(__file__).resolve().parent.parent / "mpf_outer" / "scenarios"


def shipped(**kw):
    return target_from_config({"type": "track", "file": "track-example.csv", **kw}, origin=ORIGIN,
                              base_dir=SCENARIOS)


def test_the_replayed_track_reproduces_the_files_positions_and_a_smooth_heading():
    from sitl.track import load_csv

    tgt = shipped()
    rec = load_csv(SCENARIOS / "track-example.csv")
    got = np.array([tgt.truth_at(t).pos_ned_m for t in rec.t_s])
    assert np.abs(got - ned(rec.lat_deg, rec.lon_deg).T).max() < 1e-6            # through every sample
    heading = np.array([tgt.truth_at(t).yaw_rad for t in rec.t_s])
    assert np.abs(np.remainder(heading - np.radians(rec.heading_deg) + math.pi, 2 * math.pi) - math.pi).max() < 1e-9
    # between the samples: within 0.5 m (in fact centimetres) of the boat the file was made from
    from tests.track_example import BOAT

    boat = target_from_config(BOAT)
    truths = run(tgt, 0.1, rec.duration_s)
    model = run(boat, 0.1, rec.duration_s)
    err = [np.linalg.norm(a.pos_ned_m - b.pos_ned_m) for a, b in zip(truths, model)]
    assert max(err) < 0.05
    assert max(np.linalg.norm(a.vel_ned_ms - b.vel_ned_ms) for a, b in zip(truths, model)) < 0.05
    # a smooth heading: its rate as the boat's turns (6 deg/s, and the crab changing with the course), no
    # jumps, and consistent with the yaw
    rate = np.array([s.yaw_rate_rads for s in truths])
    yaw = np.unwrap([s.yaw_rad for s in truths])
    assert np.abs(rate).max() < math.radians(7.0)
    assert np.abs(np.diff(rate)).max() < math.radians(3.0) * 0.1 * 1.5            # ~ the boat's 3 deg/s^2
    assert np.gradient(yaw, 0.1) == pytest.approx(rate, abs=math.radians(0.2))


def test_time_scale_stretches_time_on_the_recorded_positions_and_start_s_skips_in():
    full, slow = shipped(), shipped(time_scale=0.25, start_s=200.0)
    for t in (0.0, 13.7, 400.0, 1111.1):
        a, b = full.truth_at(200.0 + 0.25 * t), slow.truth_at(t)
        assert b.t == t and b.pos_ned_m == pytest.approx(a.pos_ned_m, abs=1e-9)
        assert b.vel_ned_ms == pytest.approx(0.25 * a.vel_ned_ms, abs=1e-12)
        assert b.yaw_rad == pytest.approx(a.yaw_rad, abs=1e-12)
        assert b.yaw_rate_rads == pytest.approx(0.25 * a.yaw_rate_rads, abs=1e-15)
    assert slow.initial().pos_ned_m == pytest.approx(full.truth_at(200.0).pos_ned_m)


def test_past_its_end_the_track_stops_at_its_last_point():
    from sitl.track import load_csv

    tgt = shipped(time_scale=2.0)
    rec = load_csv(SCENARIOS / "track-example.csv")
    end = tgt.truth_at(rec.duration_s / 2.0 + 100.0)
    assert end.pos_ned_m == pytest.approx(ned(rec.lat_deg[-1], rec.lon_deg[-1]), abs=1e-6)
    assert np.all(end.vel_ned_ms == 0.0) and end.yaw_rate_rads == 0.0
    assert end.yaw_rad == pytest.approx(math.radians(rec.heading_deg[-1]), abs=1e-9)


def test_steps_compose_exactly_and_a_current_is_ignored():
    tgt = shipped()
    s = tgt.initial(5.0)
    ten = s
    for _ in range(10):
        ten = tgt.step(ten, 1.0)
    one = tgt.step(s, 10.0, current_ned_ms=np.array([0.3, 0.3]))
    assert one.t == ten.t == 15.0 and one.pos_ned_m == pytest.approx(ten.pos_ned_m, abs=1e-12)
    assert tgt.step(s, 0.0) is s and tgt.step(s, -1.0) is s


@pytest.mark.parametrize("columns", [(), ("sog", "cog")])
def test_without_a_heading_the_yaw_is_the_course(tmp_path, columns):
    """A clockwise 50 m circle at 1 m/s: the yaw is the tangent (the spline's course, or the COG), turning
    at v / r."""
    tgt = target_from_config({"type": "track", "file": str(write_csv(
        tmp_path / "c.csv", circle_rows(columns=columns), "t_s,lat_deg,lon_deg" + "".join(f",{c}_{u}" for c, u in zip(
            columns, ("ms", "deg")))))}, origin=ORIGIN)
    for t in np.arange(5.0, 55.0, 0.7):
        s = tgt.truth_at(t)
        a = t / 50.0
        assert s.pos_ned_m == pytest.approx([50.0 * math.cos(a), 50.0 * math.sin(a)], abs=0.01)
        assert s.yaw_rad == pytest.approx(wrap(a + math.pi / 2), abs=math.radians(0.1))
        assert s.yaw_rate_rads == pytest.approx(1.0 / 50.0, rel=0.01)
        assert s.vel_ned_ms == pytest.approx([-math.sin(a), math.cos(a)], abs=0.005)


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_a_stopped_boat_keeps_its_course_as_heading(tmp_path):
    """No heading column and a stop: the course is held through the samples slower than 0.2 m/s."""
    rows = []
    for k in range(40):                              # east at 1 m/s, 10 s at rest, north at 1 m/s
        n, e = (0.0, float(k)) if k <= 15 else (0.0, 15.0) if k <= 25 else (float(k - 25), 15.0)
        rows.append([k, *(f"{x:.9f}" for x in geodetic(n, e))])
    tgt = target_from_config({"type": "track", "file": str(write_csv(tmp_path / "s.csv", rows))}, origin=ORIGIN)
    assert tgt.truth_at(20.0).yaw_rad == pytest.approx(math.pi / 2, abs=math.radians(1.0))
    assert tgt.truth_at(5.0).yaw_rad == pytest.approx(math.pi / 2, abs=math.radians(1.0))
    assert tgt.truth_at(33.0).yaw_rad == pytest.approx(0.0, abs=math.radians(1.0))


def test_smoothing_takes_the_noise_off_a_noisy_track(tmp_path):
    """1 Hz fixes with 0.3 m of noise on the 50 m circle: interpolated, the velocity is off by tenths of
    a m/s; with smooth_s = 20 s, by a few hundredths, the positions within 0.5 m."""
    rng = np.random.default_rng(3)
    rows = []
    for k in range(301):
        a = k / 50.0
        lat, lon = geodetic(50.0 * math.cos(a) + rng.normal(0, 0.3), 50.0 * math.sin(a) + rng.normal(0, 0.3))
        rows.append([k, f"{lat:.9f}", f"{lon:.9f}"])
    p = write_csv(tmp_path / "noisy.csv", rows)

    def errors(tgt):
        ts = np.arange(20.0, 280.0, 0.5)
        v = [np.linalg.norm(tgt.truth_at(t).vel_ned_ms - [-math.sin(t / 50), math.cos(t / 50)]) for t in ts]
        p = [np.linalg.norm(tgt.truth_at(t).pos_ned_m - 50.0 * np.array([math.cos(t / 50), math.sin(t / 50)]))
             for t in ts]
        return np.sqrt(np.mean(np.square(v))), max(p)

    raw = errors(target_from_config({"type": "track", "file": str(p)}, origin=ORIGIN))
    smooth = errors(target_from_config({"type": "track", "file": str(p), "smooth_s": 20.0}, origin=ORIGIN))
    assert raw[0] > 0.2 and smooth[0] < 0.05 and smooth[1] < 0.5


def test_the_tracks_origin_defaults_to_its_first_point(tmp_path):
    p = write_csv(tmp_path / "c.csv", circle_rows(columns=()))
    tgt = target_from_config({"type": "track", "file": str(p)})
    assert tgt.initial().pos_ned_m == pytest.approx([0.0, 0.0], abs=1e-9)
    assert tgt.origin == pytest.approx((41.185 + 50.0 / 111_000, -8.705, 0.0), abs=1e-5)


def test_a_tlog_track_replays_with_its_velocity_and_heading(tmp_path):
    samples = []
    for k in range(30):                              # north at 2 m/s from the origin, heading 10 deg
        lat, lon = geodetic(2.0 * k, 0.0)
        samples.append((100.0 + k, 1, lat, lon, 2.0, 0.0, 10.0))
    p = write_tlog(tmp_path / "boat.tlog", samples)
    tgt = target_from_config({"type": "track", "file": str(p), "system_id": 1}, origin=ORIGIN)
    s = tgt.truth_at(10.5)
    # (the positions on the wire are rounded to 1e-7 deg, 1 cm)
    assert s.pos_ned_m == pytest.approx([21.0, 0.0], abs=0.01) and s.vel_ned_ms == pytest.approx([2.0, 0.0], abs=0.01)
    assert s.yaw_rad == pytest.approx(math.radians(10.0)) and s.yaw_rate_rads == pytest.approx(0.0, abs=1e-12)


def test_the_shipped_track_is_what_its_generator_writes():
    from tests.track_example import PATH, rows

    assert PATH == SCENARIOS / "track-example.csv"
    assert PATH.read_text() == "\n".join(rows()) + "\n"


# --------------------------------------------------------------------------- tracks in fleet files


def test_a_fleet_files_track_is_found_beside_it_and_made_absolute(tmp_path, monkeypatch):
    from fleet.scenario import load_scenario

    (tmp_path / "fleet").mkdir()
    (tmp_path / "fleet" / "tracks").mkdir()
    csv_path = write_csv(tmp_path / "fleet" / "tracks" / "boat.csv", circle_rows(columns=()))
    (tmp_path / "fleet" / "mission.toml").write_text(
        'extends = "paper-dob3"\n[target]\ntype = "track"\nfile = "tracks/boat.csv"\ntime_scale = 0.5\n')
    monkeypatch.chdir(tmp_path)                     # not the fleet file's directory
    sc = load_scenario("fleet/mission.toml")
    assert sc.source["target"]["file"] == str(csv_path.resolve()) == sc.target.track.source
    assert sc.target.time_scale == 0.5 and sc.target.origin == ORIGIN     # paper-dob3's [origin]
    child = tmp_path / "child.toml"                 # a file extending that one keeps its parent's track
    child.write_text('extends = "fleet/mission.toml"\nduration_s = 60.0\n')
    assert load_scenario(str(child)).target.track.source == str(csv_path.resolve())


def test_the_run_directorys_fleet_file_still_finds_the_track(tmp_path):
    """fleet.launch writes the resolved fleet file into the run directory, where the SITL and the nodes
    read it: the track's path in it is absolute."""
    import tomli_w

    from fleet.launch import resolved_fleet
    from fleet.scenario import load_scenario

    sc = load_scenario("track-example")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "fleet.toml").write_text(tomli_w.dumps(resolved_fleet(sc, 15000, 15100, 60.0)))
    again = load_scenario(str(run_dir / "fleet.toml"))
    assert again.target.track.source == str(SCENARIOS / "track-example.csv")
    assert again.target.initial().pos_ned_m == pytest.approx(sc.target.initial().pos_ned_m)


def test_a_bad_track_stops_the_fleet_file_from_loading(tmp_path):
    from fleet.scenario import load_scenario

    (tmp_path / "bad.csv").write_text("t_s,lat_deg,lon_deg\n0,41,-8\n1,41.0001,x\n")
    (tmp_path / "m.toml").write_text('extends = "track-example"\n[target]\ntype = "track"\nfile = "bad.csv"\n')
    with pytest.raises(ConfigError, match=r"bad\.csv: line 3, column 3 \(lon_deg\): expected a number, got 'x'"):
        load_scenario(str(tmp_path / "m.toml"))


def test_the_sitl_broadcasts_a_replayed_target_on_mavlink_and_nmea2000():
    """The SITL's target (fleet.loopback.sitl_endpoints) replaying track-example: its GLOBAL_POSITION_INT
    and FOLLOW_TARGET carry the track, and its fixes go out on NMEA 2000 and decode back to it."""
    import uuid

    import can

    from fleet.loopback import sitl_endpoints
    from fleet.scenario import load_scenario
    from mpf_outer.nmea2000 import TargetFixDecoder
    from sitl.nmea2000 import Nmea2000Publisher
    from sitl.target_link import TargetBroadcaster

    # reporting its velocity and rate of turn too (noise-free), so that GLOBAL_POSITION_INT and
    # 129026 / 127251 are sent: a pose-only target sends neither
    sc = load_scenario("track-example").with_overrides(
        noise_free=True, patch={"target_fixes": {"reports": ["velocity", "yaw_rate"]}})
    tgt = next(ep.entity for ep in sitl_endpoints(sc) if isinstance(ep.entity, TargetBroadcaster))
    channel = f"targets-test-{uuid.uuid4().hex}"
    n_gpi = 0
    dec = TargetFixDecoder(source_address=35)
    fixes = []
    with can.Bus(interface="virtual", channel=channel) as rx, \
            Nmea2000Publisher("virtual", channel, source_address=35) as pub:
        for t in np.arange(0.0, 600.5, 0.5):
            tgt.advance(float(t))
            for fix in tgt.pop_fixes():
                pub.publish(fix, tgt.origin)
                while (frame := rx.recv(timeout=0.5)) is not None:
                    got = dec.feed(frame, fix.t)
                    if got is not None:
                        fixes.append((fix.t, got))
                        break
            msgs = tgt.pop_outgoing()
            for m in msgs:
                if m.get_type() == "GLOBAL_POSITION_INT":
                    n_gpi += 1
                    truth = sc.target.truth_at(m.time_boot_ms / 1000.0)
                    assert ned(m.lat * 1e-7, m.lon * 1e-7) == pytest.approx(truth.pos_ned_m, abs=0.02)
                    assert [m.vx / 100, m.vy / 100] == pytest.approx(truth.vel_ned_ms, abs=0.006)
                    assert m.hdg / 100 == pytest.approx(math.degrees(truth.yaw_rad) % 360, abs=0.006)
    assert len(fixes) == 601 and n_gpi == 601
    for t, fix in fixes[::50]:
        truth = sc.target.truth_at(t)
        assert ned(fix.lat_deg, fix.lon_deg) == pytest.approx(truth.pos_ned_m, abs=0.02)
        assert fix.sog_ms == pytest.approx(np.linalg.norm(truth.vel_ned_ms), abs=0.01)
        assert fix.yaw_rate_rads == pytest.approx(truth.yaw_rate_rads, abs=1e-4)


# --------------------------------------------------------------------------- the built-in scenarios


def _speeds_and_rates(sc, dt=0.5):
    truths = run(sc.target, dt, sc.duration_s)
    return (np.array([s.t for s in truths]), np.array([np.linalg.norm(s.vel_ned_ms) for s in truths]),
            np.array([s.yaw_rate_rads for s in truths]))


@pytest.mark.parametrize("name", ["survey-zigzag", "stop-and-go", "track-example"])
def test_the_target_scenarios_load_with_the_paper_dob3_fleet_and_sea(name):
    from fleet.scenario import BUILTIN, load_scenario

    assert name in BUILTIN
    sc = load_scenario(name)
    dob3 = load_scenario("paper-dob3")
    pose_only = dataclasses.replace(sc.fixes, reports=(), velocity_noise_ms=0.1, yaw_rate_noise_dps=0.1)
    assert pose_only == dob3.fixes and (sc.fixes.pos_noise_m, sc.fixes.heading_noise_deg) == (1.0, 1.0)
    assert sc.fixes.reports == (("velocity", "yaw_rate") if name == "stop-and-go" else ())
    # what the target reports (or would, with --target-reports) has one noise, and the nodes know it
    assert (sc.fixes.velocity_noise_ms, sc.fixes.yaw_rate_noise_dps) == (0.05, 0.2)
    assert (sc.nodes.estimator.vel_noise_ms, sc.nodes.estimator.yaw_rate_noise_rads) == \
        pytest.approx((0.05, math.radians(0.2)), rel=1e-3)
    assert sc.current_spec == dob3.current_spec == {"type": "constant", "speed_ms": 0.25, "direction_deg": 45.0}
    assert sc.origin == dob3.origin and sc.communication == dob3.communication
    for v, w in zip(sc.vehicles, dob3.vehicles):
        assert v.path_spec == w.path_spec and v.model == w.model
        assert v.controller == w.controller.__class__(**{**vars(w.controller), "vd_ms": 0.4})
    _, speed, rate = _speeds_and_rates(sc)
    lim = sc.vehicles[0].controller.limits.speed_max_ms
    assert speed.max() + 0.4 + 0.25 < lim                     # the followers can keep up (see survey-zigzag.toml)
    assert np.degrees(np.abs(rate).max()) >= 3.0 - 1e-9      # turns at 3 deg/s or faster
    assert np.abs(np.diff(rate)).max() / 0.5 <= math.radians(1.0) + 1e-9   # with a finite yaw acceleration


def test_survey_zigzag_turns_right_angles_between_its_lines():
    from fleet.scenario import load_scenario

    sc = load_scenario("survey-zigzag")
    assert sc.target.speeds == () and sc.target.speed_ms == 1.0
    assert [round(math.degrees(a)) for _, _, a in sc.target.turns] == [90, 90, -90, -90] * 2
    assert all(d == pytest.approx(33.0) for _, d, _ in sc.target.turns)
    legs = [b[0] - (a[0] + a[1]) for a, b in zip(sc.target.turns, sc.target.turns[1:])]
    assert legs == pytest.approx([60.0, 200.0] * 3 + [60.0])


def test_stop_and_go_stops_twice_for_60_s():
    from fleet.scenario import load_scenario

    sc = load_scenario("stop-and-go")
    t, speed, _ = _speeds_and_rates(sc, dt=0.1)
    stopped = speed == 0.0
    starts = t[1:][stopped[1:] & ~stopped[:-1]]
    ends = t[1:][~stopped[1:] & stopped[:-1]]
    assert ends - starts == pytest.approx([60.0, 60.0], abs=0.11)
    assert np.abs(np.diff(speed)).max() / 0.1 <= 0.1 + 1e-9  # at 0.1 m/s^2
