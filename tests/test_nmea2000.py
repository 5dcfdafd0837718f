"""The target on NMEA 2000: geodesy, PGN encoding, CAN ids, the fix decoder, the publisher.

Tolerances are the wire's resolutions (canboat, checked against the codec's
database below): lat/lon 1e-7 deg, COG/heading 1e-4 rad, SOG 0.01 m/s, rate of
turn 3.125e-8 rad/s; a round trip is within half a step of each (plus float noise).
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import can
import numpy as np
import pytest

from mpf_outer.errors import MpfError
from mpf_outer.nmea2000 import (
    ANGLE_RES_RAD,
    LATLON_RES_DEG,
    PGN_COG_SOG_RAPID,
    PGN_POSITION_RAPID,
    PGN_RATE_OF_TURN,
    PGN_VESSEL_HEADING,
    RATE_MAX_RADS,
    RATE_RES_RADS,
    SOG_MAX_MS,
    SOG_RES_MS,
    TARGET_PGNS,
    DecoderStats,
    Nmea2000Error,
    TargetFix,
    TargetFixDecoder,
    can_id,
    ned_from_geodetic,
)
from sitl.nmea2000 import Nmea2000Publisher, geodetic_from_ned, target_pgns
from sitl.target import TargetTruth

ORIGIN = (41.185, -8.705, 0.0)  # Leixoes, Porto
REPO = Path(__file__).resolve().parents[1]

# WGS84, for closed forms independent of pymap3d
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def truth(t=1.0, pos=(120.0, -75.0), yaw=math.radians(300.0), vel=(0.4, -0.3), rate=-0.0123456):
    return TargetTruth(float(t), np.array(pos, float), float(yaw), np.array(vel, float), float(rate))


def not_available(pgn, source=35):
    """``pgn`` with every field "not available", as the codec encodes omitted fields
    (0xFF.., but 0x7F.. for a signed field: lat/lon, rate of turn)."""
    from nmea2000 import NMEA2000Message, create_encoder

    msg = NMEA2000Message(PGN=pgn, priority=2, source=source, destination=255)
    (f,) = create_encoder("python_can", units="si").encode(msg)
    return f


def frame(pgn, data, source=35, priority=2, **kw):
    return can.Message(arbitration_id=can_id(pgn, source, priority), data=data,
                       is_extended_id=True, **kw)


def pgn_of(f):
    """The PGN of a PDU2 (broadcast) frame: bits 8..25 of its id."""
    return (f.arbitration_id >> 8) & 0x3FFFF


def assert_stats_consistent(s: DecoderStats):
    drops = (s.not_n2k + s.other_pgn + s.other_source + s.malformed + s.not_available
             + s.out_of_range + s.wrong_reference)
    assert s.frames == s.accepted + drops
    assert s.dropped == drops


# --------------------------------------------------------------------------- resolutions


def test_wire_resolutions_are_the_codecs():
    from nmea2000 import backend

    def field(pgn, fid):
        (variant,) = backend.DATABASE.pgn_variants(pgn)
        assert variant.packet_type == "Single"
        return next(f for f in variant.fields if f.id == fid)

    assert field(129025, "latitude").resolution == LATLON_RES_DEG
    assert field(129025, "latitude").unit == "deg"
    assert (field(129026, "cog").resolution, field(129026, "cog").unit) == (ANGLE_RES_RAD, "rad")
    assert (field(129026, "sog").resolution, field(129026, "sog").unit) == (SOG_RES_MS, "m/s")
    assert (field(127250, "heading").resolution, field(127250, "heading").unit) == (ANGLE_RES_RAD, "rad")
    rate = field(127251, "rate")
    assert (rate.resolution, rate.unit, rate.bit_length) == (RATE_RES_RADS, "rad/s", 32)
    # the top three raw values of a field are reserved (0x..FD, 0x..FE, 0x..FF = n/a)
    assert RATE_MAX_RADS == (2**31 - 4) * RATE_RES_RADS
    assert SOG_MAX_MS == pytest.approx((2**16 - 4) * SOG_RES_MS, abs=1e-12)


# --------------------------------------------------------------------------- geodesy


def test_100_m_north_and_east_match_the_wgs84_radii_of_curvature():
    lat0 = math.radians(ORIGIN[0])
    w = 1.0 - WGS84_E2 * math.sin(lat0) ** 2
    meridian_m = WGS84_A * (1.0 - WGS84_E2) / w**1.5  # M, 6.36313e6 m here
    normal_m = WGS84_A / math.sqrt(w)  # N
    lat, lon = geodetic_from_ned(*ORIGIN, 100.0, 0.0)
    assert lat - ORIGIN[0] == pytest.approx(math.degrees(100.0 / meridian_m), abs=1e-10)
    assert lat - ORIGIN[0] == pytest.approx(0.00090043, abs=5e-9)  # not 0.0008993 (sphere R 6371 km)
    assert lon == pytest.approx(ORIGIN[1], abs=1e-12)
    lat, lon = geodetic_from_ned(*ORIGIN, 0.0, 100.0)
    assert lon - ORIGIN[1] == pytest.approx(math.degrees(100.0 / (normal_m * math.cos(lat0))), abs=1e-10)
    assert lat == pytest.approx(ORIGIN[0], abs=1e-8)  # the tangent plane curves away: ~6e-9 deg


def test_geodesy_round_trip():
    rng = np.random.default_rng(7)
    for origin in (ORIGIN, (-33.9, 18.4, 12.0), (78.2, 15.6, -3.0), (0.0, 179.99, 0.0)):
        for half_width_m, tol_m in ((5000.0, 1e-7), (20000.0, 1e-5)):  # ~ d (r / R)^2
            for n, e in rng.uniform(-half_width_m, half_width_m, size=(50, 2)):
                lat, lon = geodetic_from_ned(*origin, n, e)
                assert ned_from_geodetic(*origin, lat, lon) == pytest.approx((n, e), abs=tol_m)
    assert geodetic_from_ned(*ORIGIN, 0.0, 0.0) == pytest.approx(ORIGIN[:2], abs=1e-12)


@pytest.mark.parametrize("origin", [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0),
                                    (0.0, 0.0, math.inf)])
def test_bad_origin_is_rejected(origin):
    with pytest.raises(Nmea2000Error, match="origin"):
        geodetic_from_ned(*origin, 0.0, 0.0)
    with pytest.raises(Nmea2000Error, match="origin"):
        ned_from_geodetic(*origin, 0.0, 0.0)


# --------------------------------------------------------------------------- encoding


def test_can_ids_carry_priority_pgn_and_source():
    frames = target_pgns(truth(), ORIGIN, sid=0)
    assert [pgn_of(f) for f in frames] == list(TARGET_PGNS)
    ids = {pgn_of(f): f.arbitration_id for f in frames}
    assert ids == {129025: 0x09F80123, 129026: 0x09F80223, 127250: 0x09F11223, 127251: 0x09F11323}
    for f in frames:
        assert f.is_extended_id and not f.is_fd and not f.is_remote_frame and f.dlc == 8
    (pos,) = [f for f in target_pgns(truth(), ORIGIN, sid=0, source_address=0, priority=3)
              if pgn_of(f) == PGN_POSITION_RAPID]
    assert pos.arbitration_id == 3 << 26 | 129025 << 8 | 0 == 0x0DF80100
    assert can_id(129025, 251, 7) == 0x1DF801FB
    assert can_id(59904, 35, 6, destination=0x42) == 0x18EA4223  # PDU1: the low byte is the destination


def test_frames_decode_back_to_the_truth():
    """Through the codec alone (no bus), field by field, with the wire's resolutions."""
    tr = truth()
    dec = TargetFixDecoder()
    fixes = [dec.feed(f, 10.0) for f in target_pgns(tr, ORIGIN, sid=5)]
    assert fixes[:3] == [None, None, None]
    fix = fixes[3]
    lat, lon = geodetic_from_ned(*ORIGIN, *tr.pos_ned_m)
    assert fix.lat_deg == pytest.approx(lat, abs=LATLON_RES_DEG / 2 + 1e-12)
    assert fix.lon_deg == pytest.approx(lon, abs=LATLON_RES_DEG / 2 + 1e-12)
    assert fix.heading_rad == pytest.approx(tr.yaw_rad % math.tau, abs=ANGLE_RES_RAD / 2 + 1e-12)
    assert fix.cog_rad == pytest.approx(math.atan2(-0.3, 0.4) % math.tau, abs=ANGLE_RES_RAD / 2 + 1e-12)
    assert fix.sog_ms == pytest.approx(0.5, abs=SOG_RES_MS / 2)
    assert fix.yaw_rate_rads == pytest.approx(tr.yaw_rate_rads, abs=RATE_RES_RADS / 2 + 1e-15)
    assert (fix.t, fix.source) == (10.0, 35)


def test_sid_is_on_the_three_pgns_that_have_one():
    frames = {pgn_of(f): f for f in target_pgns(truth(), ORIGIN, sid=171)}
    for pgn in (PGN_VESSEL_HEADING, PGN_RATE_OF_TURN, PGN_COG_SOG_RAPID):
        assert frames[pgn].data[0] == 171


@pytest.mark.parametrize("yaw, wire_raw", [
    (-0.1, round((math.tau - 0.1) / 1e-4)),
    (math.tau - 1e-6, 0),  # rounds to 2 pi: sent as north, never as 62832
    (4 * math.pi + 0.5, 5000),
    (0.0, 0),
])
def test_heading_is_sent_in_0_to_2pi(yaw, wire_raw):
    frames = {pgn_of(f): f for f in
              target_pgns(truth(yaw=yaw, vel=(0.0, 0.0)), ORIGIN, sid=0)}
    assert int.from_bytes(frames[PGN_VESSEL_HEADING].data[1:3], "little") == wire_raw
    # still target: COG is the heading (TargetTruth.course_rad), SOG 0
    assert int.from_bytes(frames[PGN_COG_SOG_RAPID].data[2:4], "little") == wire_raw
    assert int.from_bytes(frames[PGN_COG_SOG_RAPID].data[4:6], "little") == 0


@pytest.mark.parametrize("bad", [
    dict(pos=(math.nan, 0.0)), dict(pos=(0.0, math.inf)), dict(yaw=math.nan),
    dict(vel=(math.nan, 0.0)), dict(vel=(0.0, -math.inf)), dict(rate=math.nan), dict(t=math.nan),
])
def test_non_finite_truth_is_rejected(bad):
    with pytest.raises(ValueError, match="not finite") as info:
        target_pgns(truth(**bad), ORIGIN, sid=0)
    assert isinstance(info.value, MpfError)


@pytest.mark.parametrize("kwargs, match", [
    (dict(sid=253), "sid"), (dict(sid=-1), "sid"), (dict(sid=True), "sid"), (dict(sid=1.0), "sid"),
    (dict(sid=0, source_address=252), "source_address"),
    (dict(sid=0, source_address=-1), "source_address"),
    (dict(sid=0, priority=8), "priority"),
])
def test_out_of_range_parameters_are_rejected(kwargs, match):
    with pytest.raises(Nmea2000Error, match=match):
        target_pgns(truth(), ORIGIN, **kwargs)


def test_values_the_pgns_cannot_carry_are_rejected():
    with pytest.raises(Nmea2000Error, match="rate of turn"):
        target_pgns(truth(rate=70.0), ORIGIN, sid=0)
    with pytest.raises(Nmea2000Error, match="SOG"):
        target_pgns(truth(vel=(600.0, 300.0)), ORIGIN, sid=0)
    with pytest.raises(Nmea2000Error, match="origin"):
        target_pgns(truth(), ORIGIN[:2], sid=0)
    # the limits themselves go through
    assert len(target_pgns(truth(rate=-67.1, vel=(655.0, 0.0)), ORIGIN, sid=0)) == 4


# --------------------------------------------------------------------------- decoder


def pgn_frames(sid=0, source=35, **kw):
    return {pgn_of(f): f for f in
            target_pgns(truth(**kw), ORIGIN, sid=sid, source_address=source)}


def test_position_alone_is_a_fix_without_the_rest():
    dec = TargetFixDecoder()
    fix = dec.feed(pgn_frames()[PGN_POSITION_RAPID], 3.0)
    assert isinstance(fix, TargetFix)
    assert (fix.heading_rad, fix.cog_rad, fix.sog_ms, fix.yaw_rate_rads) == (None, None, None, None)
    assert dec.stats.fixes == 1


def test_decoder_combines_the_latest_fresh_pgns_of_the_same_source():
    dec = TargetFixDecoder(freshness_s=2.0)
    old, new = pgn_frames(yaw=1.0, rate=0.1), pgn_frames(yaw=2.0, rate=0.2)
    dec.feed(old[PGN_VESSEL_HEADING], 0.0)
    dec.feed(new[PGN_VESSEL_HEADING], 0.5)  # the latest wins
    dec.feed(old[PGN_RATE_OF_TURN], 0.0)
    dec.feed(old[PGN_COG_SOG_RAPID], 1.0)
    fix = dec.feed(new[PGN_POSITION_RAPID], 2.0)
    assert fix.heading_rad == pytest.approx(2.0, abs=1e-4)
    assert fix.yaw_rate_rads == pytest.approx(0.1, abs=1e-7)  # exactly 2 s old: still fresh
    assert fix.sog_ms == pytest.approx(0.5, abs=0.01)
    fix = dec.feed(new[PGN_POSITION_RAPID], 2.01)
    assert fix.yaw_rate_rads is None  # 2.01 s old: stale
    assert fix.heading_rad == pytest.approx(2.0, abs=1e-4)
    fix = dec.feed(new[PGN_POSITION_RAPID], 2.6)
    assert (fix.heading_rad, fix.yaw_rate_rads) == (None, None)
    assert fix.cog_rad is not None
    # a clock that went back: a sample from after the position is not used
    fix = dec.feed(new[PGN_POSITION_RAPID], 0.9)
    assert fix.cog_rad is None and fix.heading_rad == pytest.approx(2.0, abs=1e-4)
    assert dec.stats.fixes == 4 and dec.stats.accepted == 8


def test_decoder_keeps_sources_apart():
    dec = TargetFixDecoder()  # any source
    dec.feed(pgn_frames(source=36)[PGN_VESSEL_HEADING], 0.0)
    fix = dec.feed(pgn_frames(source=35)[PGN_POSITION_RAPID], 0.1)
    assert (fix.source, fix.heading_rad) == (35, None)
    fix = dec.feed(pgn_frames(source=36)[PGN_POSITION_RAPID], 0.2)
    assert fix.source == 36 and fix.heading_rad is not None

    only35 = TargetFixDecoder(source_address=35)
    for f in pgn_frames(source=36).values():
        assert only35.feed(f, 0.0) is None
    assert only35.stats.other_source == 4 and only35.stats.accepted == 0


def test_freshness_zero_takes_only_same_instant_samples():
    dec = TargetFixDecoder(freshness_s=0.0)
    fr = pgn_frames()
    dec.feed(fr[PGN_VESSEL_HEADING], 1.0)
    assert dec.feed(fr[PGN_POSITION_RAPID], 1.0).heading_rad is not None
    assert dec.feed(fr[PGN_POSITION_RAPID], 1.001).heading_rad is None


@pytest.mark.parametrize("kwargs", [dict(freshness_s=-1.0), dict(freshness_s=math.nan),
                                    dict(source_address=252), dict(source_address=True)])
def test_decoder_config_is_validated(kwargs):
    with pytest.raises(Nmea2000Error):
        TargetFixDecoder(**kwargs)


def test_decoder_refuses_a_non_finite_receive_time():
    with pytest.raises(ValueError, match="t_rx"):
        TargetFixDecoder().feed(pgn_frames()[PGN_POSITION_RAPID], math.nan)


def test_decoder_drops_and_counts_what_it_cannot_use():
    dec = TargetFixDecoder(source_address=35)
    ff = b"\xff" * 8
    cases = [
        # (frame, counter)
        (can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False), "not_n2k"),
        (can.Message(arbitration_id=can_id(129025, 35), is_extended_id=True, is_remote_frame=True),
         "not_n2k"),
        (can.Message(arbitration_id=can_id(129025, 35), is_extended_id=True, is_error_frame=True,
                     data=b"\x00" * 8), "not_n2k"),
        (can.Message(arbitration_id=can_id(129025, 35), is_extended_id=True, is_fd=True,
                     data=b"\x00" * 8), "not_n2k"),
        (None, "not_n2k"),
        (b"\x00" * 8, "not_n2k"),
        (frame(130306, b"\x00" * 8), "other_pgn"),  # wind data
        (frame(60928, b"\x00" * 8), "other_pgn"),  # ISO address claim
        (can.Message(arbitration_id=can_id(59904, 35, 6, destination=0), data=b"\x14\xf0\x01",
                     is_extended_id=True), "other_pgn"),  # ISO request
        (frame(129025, b"\x00" * 8, source=36), "other_source"),
        (frame(129025, b"\x00" * 7), "malformed"),
        (frame(127250, b""), "malformed"),
        (frame(129026, b"\x00" * 3), "malformed"),
        (not_available(129025), "not_available"),
        (frame(129025, b"\xff\xff\xff\x7f" + b"\x00" * 4), "not_available"),  # latitude n/a
        (not_available(127250), "not_available"),
        (frame(127250, b"\x00\xff\xff\xff\x7f\xff\x7f\xfc"), "not_available"),  # True, heading n/a
        (not_available(127251), "not_available"),
        (not_available(129026), "not_available"),
        (frame(129026, ff), "not_available"),
        (frame(129025, (0x7FFFFFF0).to_bytes(4, "little") + b"\x00" * 4), "out_of_range"),  # 214 deg
        (frame(129025, b"\x00" * 4 + (0x7FFFFFF0).to_bytes(4, "little")), "out_of_range"),
        (frame(127250, b"\x00" + (63000).to_bytes(2, "little") + b"\xff\x7f\xff\x7f\xfc"),
         "out_of_range"),  # 6.3 rad
        (frame(127250, b"\x00" + (1000).to_bytes(2, "little") + b"\xff\x7f\xff\x7f\xfd"),
         "wrong_reference"),  # magnetic
        (frame(129026, b"\x00\xfd" + (1000).to_bytes(2, "little") + b"\xff\xff\xff\xff"),
         "wrong_reference"),  # magnetic COG, SOG n/a
    ]
    for i, (f, counter) in enumerate(cases):
        before = asdict(dec.stats)
        assert dec.feed(f, float(i)) is None
        after = asdict(dec.stats)
        changed = {k for k in after if after[k] != before[k]}
        assert changed == {"frames", counter}, (i, changed)
    assert_stats_consistent(dec.stats)
    assert dec.stats.accepted == 0 and dec.stats.fixes == 0
    # dropped frames left nothing behind
    fix = dec.feed(pgn_frames()[PGN_POSITION_RAPID], 100.0)
    assert (fix.heading_rad, fix.cog_rad, fix.sog_ms, fix.yaw_rate_rads) == (None,) * 4


def test_cog_sog_with_one_usable_field_is_accepted_partially():
    dec = TargetFixDecoder()
    # COG not available (as sent when still), SOG 0.25 m/s
    dec.feed(frame(129026, b"\x00\xfc\xff\xff" + (25).to_bytes(2, "little") + b"\xff\xff"), 0.0)
    fix = dec.feed(pgn_frames()[PGN_POSITION_RAPID], 0.1)
    assert fix.cog_rad is None and fix.sog_ms == pytest.approx(0.25)
    # magnetic COG with a SOG: the SOG is kept
    dec.feed(frame(129026, b"\x00\xfd" + (1000).to_bytes(2, "little") + (50).to_bytes(2, "little")
                   + b"\xff\xff"), 0.2)
    fix = dec.feed(pgn_frames()[PGN_POSITION_RAPID], 0.3)
    assert fix.cog_rad is None and fix.sog_ms == pytest.approx(0.5)
    assert dec.stats.partial == 2 and dec.stats.accepted == 4


def test_north_sent_as_2pi_reads_as_0():
    dec = TargetFixDecoder()
    dec.feed(frame(127250, b"\x00" + (62832).to_bytes(2, "little") + b"\xff\x7f\xff\x7f\xfc"), 0.0)
    assert dec.feed(pgn_frames()[PGN_POSITION_RAPID], 0.0).heading_rad == 0.0


def test_decoder_survives_random_garbage_with_our_pgn_ids():
    rng = random.Random(20190121)
    dec = TargetFixDecoder(source_address=35)
    for i in range(4000):
        pgn = rng.choice(TARGET_PGNS + (130306, 126992, 129029))
        n = rng.choice((8, 8, 8, rng.randrange(0, 9)))
        data = bytes(rng.randrange(256) for _ in range(n))
        f = can.Message(arbitration_id=can_id(pgn, rng.choice((35, 35, 35, 7)), rng.randrange(8)),
                        data=data, is_extended_id=True, timestamp=rng.choice((0.0, 1e12, -5.0)))
        fix = dec.feed(f, i * 0.01)
        if fix is not None:
            assert -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0
            for angle in (fix.heading_rad, fix.cog_rad):
                assert angle is None or 0.0 <= angle < math.tau
            assert fix.sog_ms is None or 0.0 <= fix.sog_ms <= SOG_MAX_MS
            assert all(v is None or math.isfinite(v) for v in
                       (fix.heading_rad, fix.cog_rad, fix.sog_ms, fix.yaw_rate_rads))
    s = dec.stats
    assert s.frames == 4000
    assert_stats_consistent(s)
    assert min(s.accepted, s.fixes, s.other_pgn, s.other_source, s.malformed, s.out_of_range,
               s.wrong_reference) > 0, s


# --------------------------------------------------------------------------- publisher


@pytest.fixture
def channel():
    return f"nmea2000-test-{uuid.uuid4().hex}"


def recv_all(bus, n, timeout_s=2.0):
    out = []
    while len(out) < n:
        msg = bus.recv(timeout=timeout_s)
        if msg is None:
            break
        out.append(msg)
    return out


def test_round_trip_through_a_virtual_bus(channel):
    tr = truth(pos=(-250.0, 810.0), yaw=math.radians(12.5), vel=(1.2, 0.35), rate=0.0314159)
    with can.Bus(interface="virtual", channel=channel) as rx, \
            Nmea2000Publisher("virtual", channel, source_address=35) as pub:
        sent = pub.publish(tr, ORIGIN)
        got = recv_all(rx, 4)
    assert [f.arbitration_id for f in got] == [f.arbitration_id for f in sent]
    assert [bytes(f.data) for f in got] == [bytes(f.data) for f in sent]
    dec = TargetFixDecoder(source_address=35)
    fixes = [dec.feed(f, 50.0 + 0.01 * i) for i, f in enumerate(got)]
    assert fixes[:3] == [None] * 3
    fix = fixes[3]
    lat, lon = geodetic_from_ned(*ORIGIN, -250.0, 810.0)
    assert fix.lat_deg == pytest.approx(lat, abs=LATLON_RES_DEG)
    assert fix.lon_deg == pytest.approx(lon, abs=LATLON_RES_DEG)
    assert ned_from_geodetic(*ORIGIN, fix.lat_deg, fix.lon_deg) == pytest.approx((-250.0, 810.0), abs=0.01)
    assert fix.heading_rad == pytest.approx(math.radians(12.5), abs=ANGLE_RES_RAD)
    assert fix.cog_rad == pytest.approx(math.atan2(0.35, 1.2), abs=ANGLE_RES_RAD)
    assert fix.sog_ms == pytest.approx(math.hypot(1.2, 0.35), abs=SOG_RES_MS)
    assert fix.yaw_rate_rads == pytest.approx(0.0314159, abs=RATE_RES_RADS)
    assert (fix.t, fix.source) == (50.03, 35)
    assert dec.stats == DecoderStats(frames=4, accepted=4, fixes=1)


def test_publisher_increments_and_wraps_the_sid(channel):
    with can.Bus(interface="virtual", channel=channel) as rx, \
            Nmea2000Publisher("virtual", channel) as pub:
        sids = []
        for _ in range(255):
            pub.publish(truth(), ORIGIN)
            sids.append(recv_all(rx, 4)[0].data[0])  # the heading's SID
    assert sids[:3] == [0, 1, 2] and sids[252:] == [252, 0, 1]


def test_publisher_sends_nothing_for_a_bad_truth(channel):
    with can.Bus(interface="virtual", channel=channel) as rx, \
            Nmea2000Publisher("virtual", channel) as pub:
        with pytest.raises(Nmea2000Error):
            pub.publish(truth(yaw=math.nan), ORIGIN)
        assert rx.recv(timeout=0.05) is None
        assert pub.next_sid == 0


def test_publisher_close_is_idempotent_and_final(channel):
    pub = Nmea2000Publisher("virtual", channel)
    pub.close()
    pub.close()
    with pytest.raises(RuntimeError, match="closed"):
        pub.publish(truth(), ORIGIN)
    with pytest.raises(Nmea2000Error, match="source_address"):
        Nmea2000Publisher("virtual", channel, source_address=255)


# --------------------------------------------------------------------------- udp_multicast

MULTICAST_GROUP = "239.74.163.2"
NETNS_SETUP = ("set -e; ip link set lo up; ip link set lo multicast on; "
               "ip route add 224.0.0.0/4 dev lo; ")
MULTICAST_TRUTH = dict(t=3.0, pos=[-40.0, 65.0], yaw=math.radians(200.0), vel=[-0.45, -0.2],
                       rate=-0.0087)

# Runs in its own process: publishes one fixed pose at 20 Hz until killed or argv[2] s pass.
PUBLISHER_CODE = r"""
import json, sys, time
import numpy as np
from sitl.nmea2000 import Nmea2000Publisher
from sitl.target import TargetTruth
a = json.loads(sys.argv[1])
tr = TargetTruth(a["t"], np.array(a["pos"]), a["yaw"], np.array(a["vel"]), a["rate"])
with Nmea2000Publisher("udp_multicast", a["group"], source_address=35, fd=False) as pub:
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        pub.publish(tr, a["origin"])
        time.sleep(0.05)
"""

# Runs inside the namespace: receives with the decoder, starts and ends the publisher.
HARNESS_CODE = r"""
import json, os, subprocess, sys, time
from dataclasses import asdict
import can
from mpf_outer.nmea2000 import TargetFixDecoder
a = json.loads(os.environ["MPF_N2K_ARGS"])
out = {"fix": None}
bus = can.Bus(interface="udp_multicast", channel=a["group"], fd=False)
try:
    pub = subprocess.Popen([sys.executable, "-c", os.environ["MPF_N2K_PUBLISHER"],
                            json.dumps(a), "15"])
    try:
        dec = TargetFixDecoder(source_address=35)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and pub.poll() is None:
            msg = bus.recv(timeout=0.2)
            if msg is None:
                continue
            fix = dec.feed(msg, time.monotonic())
            if fix is not None and None not in asdict(fix).values():
                out["fix"] = asdict(fix)
                break
        out["stats"] = asdict(dec.stats)
    finally:
        pub.terminate()
        try:
            pub.wait(timeout=3)
        except subprocess.TimeoutExpired:
            pub.kill()
            pub.wait()
        out["publisher_rc"] = pub.returncode
finally:
    bus.shutdown()
print(json.dumps(out))
"""


def _netns_unavailable():
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root to create a network namespace (unshare -n)"
    for tool in ("unshare", "ip", "bash"):
        if shutil.which(tool) is None:
            return f"{tool!r} not found"
    import importlib.util
    if importlib.util.find_spec("msgpack") is None:      # python-can's udp_multicast needs it
        return "msgpack is not installed (python-can's udp_multicast needs it)"
    probe = subprocess.run(["unshare", "-n", "bash", "-c", NETNS_SETUP + "true"],
                           capture_output=True, text=True, timeout=10)
    if probe.returncode != 0:
        return f"cannot set up a network namespace here: {probe.stderr.strip()}"
    return None


def test_udp_multicast_across_processes_in_a_network_namespace():
    """A publisher process and a decoder in one private network namespace, where
    multicast is routed on lo only (it can never leave on a real interface)."""
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    args = dict(MULTICAST_TRUTH, group=MULTICAST_GROUP, origin=list(ORIGIN))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
               MPF_N2K_ARGS=json.dumps(args), MPF_N2K_PUBLISHER=PUBLISHER_CODE,
               MPF_N2K_HARNESS=HARNESS_CODE)
    proc = subprocess.Popen(
        ["unshare", "-n", "bash", "-c", NETNS_SETUP + 'exec "$0" -c "$MPF_N2K_HARNESS"', sys.executable],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the harness and the publisher: our session only
        proc.communicate()
        pytest.fail("udp_multicast harness did not finish in 30 s")
    assert proc.returncode == 0, stderr
    out = json.loads(stdout.strip().splitlines()[-1])
    assert out["fix"] is not None, (out, stderr)
    fix = TargetFix(**out["fix"])
    lat, lon = geodetic_from_ned(*ORIGIN, *MULTICAST_TRUTH["pos"])
    assert fix.lat_deg == pytest.approx(lat, abs=LATLON_RES_DEG)
    assert fix.lon_deg == pytest.approx(lon, abs=LATLON_RES_DEG)
    assert fix.heading_rad == pytest.approx(MULTICAST_TRUTH["yaw"], abs=ANGLE_RES_RAD)
    vn, ve = MULTICAST_TRUTH["vel"]
    assert fix.cog_rad == pytest.approx(math.atan2(ve, vn) % math.tau, abs=ANGLE_RES_RAD)
    assert fix.sog_ms == pytest.approx(math.hypot(vn, ve), abs=SOG_RES_MS)
    assert fix.yaw_rate_rads == pytest.approx(MULTICAST_TRUTH["rate"], abs=RATE_RES_RADS)
    assert fix.source == 35
    s = DecoderStats(**out["stats"])
    assert s.malformed == s.other_pgn == s.other_source == s.not_available == 0
    assert out["publisher_rc"] is not None


def _socketcan_unavailable_reason():
    import socket as _s
    if not hasattr(_s, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = _s.socket(_s.AF_CAN, _s.SOCK_RAW, _s.CAN_RAW)
        s.close()
    except OSError as exc:
        return f"the kernel refuses AF_CAN sockets ({exc}); no vcan/socketcan here"
    if not os.path.exists("/sys/class/net/vcan0"):
        return "no vcan0 interface (modprobe vcan; ip link add vcan0 type vcan; ip link set vcan0 up)"
    return None


def test_socketcan_round_trip_where_the_kernel_allows():
    """The same publisher and decoder on a real socketcan bus (vcan0)."""
    reason = _socketcan_unavailable_reason()
    if reason:
        pytest.skip(f"socketcan: {reason}")
    import can
    truth = TargetTruth(3.0, np.array([12.0, -7.0]), 1.0, np.array([0.3, 0.4]), 0.01)
    with can.Bus(interface="socketcan", channel="vcan0") as rx, Nmea2000Publisher("socketcan", "vcan0") as pub:
        sent = pub.publish(truth, (41.185, -8.705, 0.0))
        dec = TargetFixDecoder()
        fix = None
        deadline = time.monotonic() + 5.0
        while fix is None and time.monotonic() < deadline:
            m = rx.recv(0.5)
            if m is not None:
                fix = dec.feed(m, 3.0) or fix
        assert len(sent) == 4 and fix is not None and fix.heading_rad == pytest.approx(1.0, abs=2e-4)
