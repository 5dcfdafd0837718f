"""The node's pre-filter: frames split from datagrams by their headers, only what the node acts on
decoded, and every guarantee of the full decode kept (bad data, signing, foreign systems)."""

import argparse
import os
import socket
import time

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from mpf_outer import datagrams  # noqa: E402
from mpf_outer import mavlink_adapter as ma  # noqa: E402
from mpf_outer.lockstep import LOCKSTEP_COMPID  # noqa: E402
from mpf_outer.node import NodeConfig, NodeCore, wanted  # noqa: E402

from .nodeloop import sender  # noqa: E402

ORIGIN = (41.185, -8.705, 0.0)


def _mav(src=1, comp=1, key=None):
    return sender(src, comp, key)


def _gpi():
    return M.MAVLink_global_position_int_message(1000, 411850000, -87050000, 0, 0, 50, 0, 0, 9000)


def _hud():
    return M.MAVLink_vfr_hud_message(1.0, 1.0, 90, 20, 0.0, 0.0)


def test_frames_are_split_by_their_headers():
    a, b = _gpi().pack(_mav(3, 1)), _hud().pack(_mav(4, 191, key="k"))
    c = bytes(_gpi().pack(_mav(5, 1)))
    v1 = M.MAVLink(None, srcSystem=7, srcComponent=1)
    one = bytes(_hud().pack(v1, force_mavlink1=True))
    frames = datagrams.split(bytes(a) + bytes(b) + c + one)
    assert [(f[2], f[3], f[4], f[5], f[6]) for f in frames] == [
        (3, 1, 33, False, True), (4, 191, 74, True, True), (5, 1, 33, False, True), (7, 1, 74, False, True)]
    assert frames[-1][1] == len(a) + len(b) + len(c) + len(one)
    for bad in (bytes(a)[:-1], b"\x00" + bytes(a), bytes(a) + b"\x01", b"", b"\xfd\x01"):
        assert datagrams.split(bad) in (None, [])
    assert datagrams.split(b"") == []


def _node(**kw):
    cfg = NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, neighbours=(2,), fleet_sysids=(1, 2, 3), **kw)
    from mpf_outer.config import ControllerConfig
    from mpf_outer.controller import CmpfController
    from mpf_outer.paths import Circle
    return NodeCore(cfg, CmpfController(ControllerConfig(), Circle(radius_m=25.0)))


KINDS = {
    "HEARTBEAT": lambda: M.MAVLink_heartbeat_message(10, 3, 0, 4, 4, 3),
    "GLOBAL_POSITION_INT": _gpi,
    "ATTITUDE": lambda: M.MAVLink_attitude_message(0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0),
    "SYSTEM_TIME": lambda: M.MAVLink_system_time_message(1_700_000_000_000_000, 1000),
    "TIMESYNC": lambda: M.MAVLink_timesync_message(5, 7),
    "COMMAND_ACK": lambda: M.MAVLink_command_ack_message(511, 0),
    "PARAM_VALUE": lambda: M.MAVLink_param_value_message(b"WP_SPEED", 2.0, 9, 10, 1),
    "GPS_GLOBAL_ORIGIN": lambda: M.MAVLink_gps_global_origin_message(411850000, -87050000, 0),
    "FOLLOW_TARGET": lambda: M.MAVLink_follow_target_message(
        1000, 1, 411850000, -87050000, 0.0, [0.0] * 3, [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 0),
    "DEBUG_VECT": lambda: ma.neighbour_message(3.0, 0.1, 1.7e9),
    "VFR_HUD": _hud,
    "SYS_STATUS": lambda: M.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
    "LOCAL_POSITION_NED": lambda: M.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "GPS_RAW_INT": lambda: M.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 0),
    "STATUSTEXT": lambda: ma.statustext("hello"),
    "SET_POSITION_TARGET_LOCAL_NED": lambda: ma.rover_setpoint(1.0, 0.1, 0, 1),
}
SOURCES = [(1, 1), (1, 191), (1, 25), (2, 191), (2, 1), (3, 1), (3, 191), (100, 1), (100, 5), (9, 1), (255, 190)]


@pytest.mark.parametrize("src", SOURCES)
def test_what_the_node_does_not_want_it_would_have_ignored(src, monkeypatch):
    # wanted() is the shell's pre-filter: for every kind and source it says no to, handle() must
    # do nothing but count the message ignored (no part of the node is called)
    node = _node()
    called = []
    for part, name in ((node.autopilot, "heartbeat"), (node.autopilot, "origin_heard"), (node.autopilot, "ack"),
                       (node.autopilot, "param_value"), (node.nav, "handle")):
        monkeypatch.setattr(part, name, lambda *a, name=name: called.append("vehicle") or ("ignored" if name != "param_value" else None))
    monkeypatch.setattr(node.target_feed, "handle", lambda *a: called.append("target"))
    monkeypatch.setattr(node.neighbour_feed, "handle", lambda *a: called.append("neighbour"))
    monkeypatch.setattr(node.separation, "heard", lambda *a: called.append("separation"))
    acting = {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYSTEM_TIME", "TIMESYNC", "COMMAND_ACK",
              "PARAM_VALUE", "GPS_GLOBAL_ORIGIN"}
    for kind, make in KINDS.items():
        msg = M.MAVLink(None).decode(bytearray(make().pack(_mav(*src))))
        called.clear()
        wants = wanted(node.config, src[0], src[1], msg.get_msgId())
        node.handle(msg, 1.0)
        if not wants:
            assert called == [], (kind, src)
        elif src == (1, 1):
            assert kind in acting and called == ["vehicle"], (kind, src)
        else:
            assert called, (kind, src)


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _read_all(link, n_expected, timeout_s=2.0):
    got, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(got) + link.bad + link.filtered < n_expected:
        got += list(link.read())
        time.sleep(0.005)
    return got


@pytest.mark.parametrize("key", [None, "fleet-secret"])
def test_the_link_decodes_only_what_is_wanted_and_keeps_every_check(key):
    from mpf_outer.run import Link

    port = _free_port()
    link = Link("vehicle", f"udpin:127.0.0.1:{port}", argparse.Namespace(baud=57600, key=key), 1, 191)
    tapped = []
    link.wants = lambda s, c, m: m == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    link.tap = tapped.append
    try:
        good = key                      # the right key, or unsigned on an unsigned link
        sent = [
            _gpi().pack(_mav(key=good)),                    # wanted, good: through
            _hud().pack(_mav(key=good)),                    # not wanted: filtered, tapped
            _gpi().pack(_mav(key="wrong")),                 # wanted, wrongly signed: bad
            _hud().pack(_mav(key=None)),                    # not wanted, unsigned: bad on a signed link
            bytes(_gpi().pack(_mav(key=good)))[:-3],        # truncated: bad
            b"\x00garbage\xfd",                             # garbage: bad
        ]
        corrupt = bytearray(_gpi().pack(_mav(key=good)))
        corrupt[14] ^= 0xFF                                 # a payload byte: the CRC fails
        sent.append(bytes(corrupt))
        sent.append(_gpi().pack(_mav(comp=LOCKSTEP_COMPID, key=good)))   # the SITL's clock: taken, not logged
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for d in sent:
                s.sendto(bytes(d), ("127.0.0.1", port))
            got = _read_all(link, len(sent) + 1)
            assert link.conn.clients                        # a udpin link learns its peer, as pymavlink's
        # the tlog's tap: every frame taken (decoded or filtered), in the order it came
        if key is None:                 # an unsigned link takes signed frames unchecked (as pymavlink does)
            assert [m.get_type() for m in got] == ["GLOBAL_POSITION_INT"] * 3
            assert link.filtered == 2 and link.bad == 4
            assert tapped == [bytes(sent[k]) for k in (0, 1, 2, 3)]
        else:
            assert [m.get_type() for m in got] == ["GLOBAL_POSITION_INT"] * 2
            assert link.filtered == 1 and link.bad == 6
            assert tapped == [bytes(sent[k]) for k in (0, 1)]
    finally:
        link.conn.close()


def test_a_flood_of_unwanted_datagrams_is_cheap_and_bounded():
    from mpf_outer.run import Link

    port = _free_port()
    link = Link("vehicle", f"udpin:127.0.0.1:{port}", argparse.Namespace(baud=57600, key=None), 1, 191)
    link.wants = lambda s, c, m: False
    link.MAX_PER_READ = 50                  # (a socket's default buffer holds a few hundred)
    try:
        frame = bytes(_hud().pack(_mav(9, 1)))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(2 * link.MAX_PER_READ):
                s.sendto(frame, ("127.0.0.1", port))
        time.sleep(0.05)
        assert list(link.read()) == [] and link.filtered == link.MAX_PER_READ   # one turn reads at most this
        assert list(link.read()) == [] and link.filtered == 2 * link.MAX_PER_READ
    finally:
        link.conn.close()


def test_a_flood_of_large_junk_datagrams_costs_one_turn_a_bounded_time():
    """Junk is not whole frames, so it goes to pymavlink's robust parser, which costs about 0.6 ms a
    kilobyte: 500 datagrams of 40 kB in one turn held the loop for seconds. A turn stops once
    MAX_BYTES_PER_READ is read; the rest waits for the next turn, and every one is counted."""
    from mpf_outer.run import Link

    port = _free_port()
    link = Link("vehicle", f"udpin:127.0.0.1:{port}", argparse.Namespace(baud=57600, key=None), 1, 191)
    try:
        junk = bytes(range(1, 251)) * 160                          # 40 kB, no frame in it
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            for _ in range(3):
                s.sendto(junk, ("127.0.0.1", port))
        time.sleep(0.05)
        assert list(link.read()) == [] and link.bad == 2         # 40 kB, then 80 kB: past the budget
        assert list(link.read()) == [] and link.bad == 3
    finally:
        link.conn.close()


def _refused_then(sock, frames):
    """``sock`` (bound) with an ICMP port unreachable pending, then ``frames`` waiting behind it: it is
    connected to a port nobody holds (an unconnected socket is not told), sent to, and then that port's
    new holder sends the frames."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    port = peer.getsockname()[1]
    peer.close()
    sock.connect(("127.0.0.1", port))
    sock.send(b"anyone?")
    time.sleep(0.02)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", port))
        for f in frames:
            again.sendto(bytes(f), sock.getsockname())
    time.sleep(0.02)


def test_a_refusal_on_a_socket_is_read_past_not_the_end_of_the_batch():
    """An ICMP port unreachable surfaces on the next receive. It ended the node's turn on the link and
    the SITL's batch, leaving what came behind it for the next read: under lockstep, the next tick."""
    from types import SimpleNamespace

    from mpf_outer.run import Link
    from sitl.server import waiting_datagrams

    link = Link("mesh", f"udpin:127.0.0.1:{_free_port()}", argparse.Namespace(baud=57600, key=None), 1, 191)
    try:
        _refused_then(link.conn.port, [_gpi().pack(_mav(2, 1)) for _ in range(2)])
        assert [m.get_type() for m in link.read()] == ["GLOBAL_POSITION_INT"] * 2
    finally:
        link.conn.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sitl_side:
        sitl_side.bind(("127.0.0.1", 0))
        sitl_side.setblocking(False)
        _refused_then(sitl_side, [b"one", b"two"])
        stats = SimpleNamespace(send_errors=0)
        assert [d for d, _ in waiting_datagrams(sitl_side, stats)] == [b"one", b"two"] and stats.send_errors == 1
