"""The SITL over real UDP on 127.0.0.1: bytes on the wire, udpin/udpout peers,
signing, and hostile input. Each test runs the server on its own thread with
free ports and stops it; every wait is bounded."""

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl.params import Params
from sitl.rover import GUIDED, RoverVehicle
from sitl.server import Endpoint, SitlServer, signing_key, signing_timestamp

HOME = (41.185, -8.705, 0.0)


class Client:
    """A GCS on a UDP socket, with its own MAVLink 2 encoder/decoder."""

    def __init__(self, port, key=None, sysid=255, bind_port=0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp(time.time())

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def raw(self, data: bytes):
        self.sock.sendto(data, self.addr)

    def expect(self, kind, timeout=3.0, where=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == kind and where(m):
                    return m, data
        raise AssertionError(f"no {kind} within {timeout} s")

    def drain(self):
        """Forget what is queued, so the next expect sees fresh telemetry."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.05)

    def close(self):
        self.sock.close()


@pytest.fixture
def sitl():
    started = []

    def start(key=None, outs=(), speedup=5.0, **params):
        v = RoverVehicle(sysid=1, home=HOME, params=Params(params))
        ep = Endpoint(v, 1, 0, "127.0.0.1", tuple(outs), key)
        srv = SitlServer([ep], speedup=speedup)
        srv.open()
        th = threading.Thread(target=srv.run, daemon=True)
        th.start()
        started.append((srv, th))
        return srv, ep, v

    yield start
    for srv, th in started:
        srv.stop()
        th.join(timeout=5)
        srv.close()
        assert not th.is_alive()


def test_heartbeat_bytes_on_the_wire(sitl):
    _, ep, _ = sitl()
    c = Client(ep.port)
    try:
        c.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        hb, data = c.expect("HEARTBEAT")
        # MAVLink 2 frame: magic 0xFD, payload length 9, sysid 1, compid 1, msgid 0
        assert data[0] == 0xFD and data[1] == 9 and data[5] == 1 and data[6] == 1 and data[7:10] == b"\0\0\0"
        assert hb.type == M.MAV_TYPE_SURFACE_BOAT and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == 4 and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    finally:
        c.close()


def test_udpin_client_gets_the_stream_via_out(sitl):
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    listener.close()
    c = Client(0, bind_port=port)     # a GCS that only listens (udpin:)
    try:
        _, ep, _ = sitl(outs=[("127.0.0.1", port)])
        c.addr = ("127.0.0.1", ep.port)
        c.expect("HEARTBEAT")
        c.expect("GLOBAL_POSITION_INT")
    finally:
        c.close()


def test_guided_drive_and_timeout_over_udp(sitl):
    _, ep, v = sitl(speedup=5.0, GUID_TIMEOUT=1.0)
    c = Client(ep.port)
    try:
        c.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
        assert c.expect("COMMAND_ACK", where=lambda m: m.command == 176)[0].result == M.MAV_RESULT_ACCEPTED
        c.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert c.expect("COMMAND_ACK", where=lambda m: m.command == 400)[0].result == M.MAV_RESULT_ACCEPTED
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            c.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_BODY_NED, 0x05C7,
                                                                   0, 0, 0, 1.5, 0, 0, 0, 0, 0, 0, 0.1))
            time.sleep(0.02)
        c.drain()
        hud, _ = c.expect("VFR_HUD")
        assert hud.groundspeed == pytest.approx(1.5, abs=0.05)
        st, _ = c.expect("STATUSTEXT", timeout=3.0, where=lambda m: "stopping" in m.text)
        assert st.text == "target not received last 1.0 secs, stopping"
    finally:
        c.close()


def test_garbage_and_unknown_messages_do_not_hurt(sitl):
    _, ep, v = sitl()
    c = Client(ep.port)
    rng = np.random.default_rng(0)
    try:
        for k in range(300):
            c.raw(rng.bytes(int(rng.integers(1, 300))))
            if k % 20 == 0:
                time.sleep(0.01)      # pace it: a burst would only overflow the kernel's socket buffer
        good = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(c.mav)
        c.raw(good[:-3])                                    # truncated
        bad = bytearray(good)
        bad[12] ^= 0xFF
        c.raw(bytes(bad))                                   # corrupted CRC
        c.raw(b"\xfd\x05\x00\x00\x07\xff\xbe\x39\x30\x00" + b"\0" * 7)   # unknown msgid 12345
        ack = None
        for attempt in range(5):                            # UDP may drop one; a GCS retries too
            c.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
            try:
                ack, _ = c.expect("COMMAND_ACK", timeout=1.0, where=lambda m: m.command == 176)
                break
            except AssertionError:
                continue
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED   # still alive and answering
        assert ep.stats.bad_data > 0 and v.mode == GUIDED
    finally:
        c.close()


def test_signing_rejects_unsigned_and_wrongly_signed(sitl):
    key = signing_key("mpf-test")
    _, ep, v = sitl(key=key)
    unsigned, wrong, right = Client(ep.port), Client(ep.port, key=signing_key("other")), Client(ep.port, key=key)
    try:
        for c in (unsigned, wrong):
            c.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
        time.sleep(0.5)
        assert v.mode != GUIDED and ep.stats.bad_signature >= 2
        right.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0))
        ack, data = right.expect("COMMAND_ACK", where=lambda m: m.command == 176)
        assert ack.result == M.MAV_RESULT_ACCEPTED and v.mode == GUIDED
        assert data[2] & 0x01                                # the vehicle signs its own frames
        assert right.mav.signing.goodsig_count > 0
    finally:
        for c in (unsigned, wrong, right):
            c.close()


def test_with_signing_unsigned_and_wrongly_signed_setpoints_and_mode_changes_do_nothing(sitl):
    """An attacker in radio range, without the key, can neither drive the boat nor take it out of GUIDED."""
    key = signing_key("mpf-test")
    _, ep, v = sitl(key=key)
    right = Client(ep.port, key=key)
    attackers = [Client(ep.port), Client(ep.port, key=signing_key("guess")), Client(ep.port, sysid=1)]
    try:
        for m in (M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0),
                  M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)):
            right.send(m)
            assert right.expect("COMMAND_ACK", where=lambda a, c=m.command: a.command == c)[0].result == 0
        assert v.mode == GUIDED and v.armed
        full = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_BODY_NED, 0x05C7,
                                                               0, 0, 0, 1.7, 0, 0, 0, 0, 0, 0, 1.0)
        hold = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        disarm = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
        applied, bad = v.counters.setpoints_applied, ep.stats.bad_signature
        for _ in range(10):
            for a in attackers:
                for m in (full, hold, disarm):
                    a.send(m)
            time.sleep(0.02)
        time.sleep(0.3)
        assert v.counters.setpoints_applied == applied and v.mode == GUIDED and v.armed
        assert ep.stats.bad_signature - bad == 10 * len(attackers) * 3          # every one counted
        right.send(full)
        deadline = time.monotonic() + 2.0
        while v.counters.setpoints_applied == applied and time.monotonic() < deadline:
            time.sleep(0.01)
        assert v.counters.setpoints_applied == applied + 1                     # the key holder still drives
    finally:
        for c in (right, *attackers):
            c.close()


def test_cli_runs_and_stops_on_sigterm(tmp_path):
    import signal
    import subprocess
    import sys
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    p = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--port", str(port), "--count", "2", "--target"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = [p.stdout.readline() for _ in range(3)]
        assert f"127.0.0.1:{port}" in lines[0] and "target" in lines[2]
        c = Client(port + 1)
        c.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        hb, _ = c.expect("HEARTBEAT")
        assert hb.get_srcSystem() == 2
        c.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=5) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.parametrize("argv, message", [(["--home", "91,0,0,0"], "out of range"), (["--out", "nowhere"], "HOST:PORT"),
                                           (["--speedup", "0"], "positive")])
def test_cli_rejects_bad_arguments(argv, message, capsys):
    from sitl.cli import main
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_toml_config_builds_the_fleet(tmp_path, capsys):
    """One schema: a SITL from a file is the fleet file's, as `mpf-fleet sitl FLEET.toml` builds it
    (start poses, frames, the target's model and fixes, the file's speed-up); `mpf-sitl --config` is refused
    and names that replacement."""
    import subprocess
    import sys

    from fleet.loopback import sitl_endpoints
    from fleet.scenario import load_scenario
    from mpf_outer.errors import ConfigError
    from sitl.cli import main
    f = tmp_path / "fleet.toml"
    f.write_text('speedup = 4.0\n[origin]\nlat_deg = 41.185\nlon_deg = -8.705\n'
                 '[target]\ntype = "circle"\nsysid = 100\n[target_fixes]\npos_noise_m = 1.0\n'
                 '[[vehicles]]\nid = 3\nstart = { north_m = 10.0, east_m = -5.0, yaw_deg = 90.0 }\nframe = "rover"\n'
                 'path = { type = "circle", radius_m = 25.0 }\n')
    scn = load_scenario(str(f))
    eps = sitl_endpoints(scn)
    assert scn.speedup == 4.0 and [e.sysid for e in eps] == [3, 100]
    v = eps[0].entity
    assert tuple(v.state.pos_ned_m) == (10.0, -5.0) and v.state.yaw_rad == pytest.approx(np.pi / 2)
    assert not v.is_boat and eps[1].entity.pos_noise_m == 1.0
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "sitl", str(f), "--port", "0", "--duration", "2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "vehicle sysid   3 on udp 127.0.0.1:" in r.stdout and "target  sysid 100" in r.stdout
    assert "wall clock at 4x, 2.0 s simulated" in r.stdout                 # the file's speed-up
    f.write_text('[[vehicles]]\nid = 1\npath = { type = "circle", radius_m = 25.0 }\nstart = { norht_m = 3 }\n')
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.start\.norht_m: unknown key"):
        load_scenario(str(f))
    f.write_text('[[vehicles]]\nid = 1\npath = { type = "circle", radius_m = 25.0 }\nframe = "yacht"\n')
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.frame: 'boat' or 'rover'"):
        load_scenario(str(f))
    assert main(["--config", str(f)]) == 2
    assert "--config: a SITL from a file is `mpf-fleet sitl FLEET.toml`" in capsys.readouterr().err
