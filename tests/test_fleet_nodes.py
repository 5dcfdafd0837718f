"""One schema everywhere: a vehicle's node from the fleet file, its validation,
and `mpf-outer run --fleet ... --vehicle ...` on the command line (including a
dry run against the SITL over loopback)."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fleet.nodes import neighbour_ids, node_config, node_for, node_links
from fleet.scenario import load_scenario, scenario_from_dict
from mpf_outer.errors import ConfigError


def _fleet(tmp_path, extra="", vehicles=3, graph="all_to_all", head=""):
    text = head + 'extends = "paper-dob3"\n' + textwrap.dedent(extra)
    text += f'[communication]\ngraph = "{graph}"\n'
    for k in range(1, vehicles + 1):
        text += textwrap.dedent(f"""
            [[vehicles]]
            id = {k}
            start = {{ north_m = {-90 - 5 * k}, east_m = -100.0, yaw_deg = 45.0 }}
            path = {{ type = "circle", radius_m = 25.0, phase_deg = {360 * k / vehicles} }}
            connection = "udpout:127.0.0.1:{5760 + k}"
            """)
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    return str(p)


def test_a_vehicle_node_from_the_built_in_scenario():
    scn = load_scenario("paper-dob3")
    cfg = node_config(scn, 2)
    assert cfg.vehicle_sysid == 2 and cfg.target_sysid == 100 and cfg.neighbours == (1, 3)
    assert cfg.fleet_sysids == (1, 2, 3) and cfg.control_rate_hz == 10.0 and cfg.neighbour_period_s == 1.0
    assert cfg.origin == (41.185, -8.705, 0.0) and cfg.profile == "auto" and not cfg.auto_engage
    node = node_for(scn, 2)
    c = node.controller.config
    assert c.observer and c.rho_ms == 0.2
    assert node.controller.path.position(0.0) == pytest.approx(25.0 * np.array([-0.5, 0.8660254]))   # 120 deg
    assert node_links(scn, 2).vehicle == "sitl"


def test_ring_neighbours_and_node_settings(tmp_path):
    path = _fleet(tmp_path, vehicles=5, graph="ring", extra="""
        [node]
        auto_engage = true
        min_separation_m = 4.0
        target_lost_action = "loiter"
        """)
    scn = load_scenario(path)
    assert neighbour_ids(scn, 1) == (2, 5) and neighbour_ids(scn, 3) == (2, 4)
    cfg = node_config(scn, 1)
    assert cfg.auto_engage and cfg.min_separation_m == 4.0 and cfg.target_lost_action == "loiter"
    assert node_links(scn, 4).vehicle == "udpout:127.0.0.1:5764"


@pytest.mark.parametrize("extra, vid, match", [
    ("", 9, r"--vehicle 9: not in the fleet \(ids 1, 2, 3\)"),
    ("[node]\nwarp = 9\n", 1, r"node.warp: unknown key"),
    ("[node]\nvehicle_sysid = 4\n", 1, r"node.vehicle_sysid: set elsewhere"),
    ("[node]\nmin_separation_m = -1.0\n", 1, r"node.min_separation_m: must be >= 0"),
    ("[node]\ntarget_lost_action = 'panic'\n", 1, r"node.target_lost_action"),
    ("[target]\nsysid = 300\n", 1, r"target.sysid: a MAVLink system id"),
    ("[target]\nsource = 'carrier-pigeon'\n", 1, r"target.source"),
    ("[origin]\nlat_deg = 95.0\nlon_deg = 0.0\n", 1, r"origin: latitude/longitude out of range"),
])
def test_fleet_file_errors_name_the_field(tmp_path, extra, vid, match):
    with pytest.raises(ConfigError, match=match):
        node_for(load_scenario(_fleet(tmp_path, extra=extra)), vid)


def test_vehicle_connection_and_profile_are_validated():
    base = {"origin": {"lat_deg": 41.0, "lon_deg": -8.0}, "target": {"type": "external"}}
    with pytest.raises(ConfigError, match=r"vehicles\[0\].profile: one of auto"):
        scenario_from_dict({**base, "vehicles": [{"id": 1, "path": {"type": "circle", "radius_m": 25.0}, "profile": "ardurover"}]})
    with pytest.raises(ConfigError, match=r"vehicles\[0\].connection"):
        scenario_from_dict({**base, "vehicles": [{"id": 1, "path": {"type": "circle", "radius_m": 25.0}, "connection": 5760}]})
    with pytest.raises(ConfigError, match=r"vehicles\[0\].id: 300 is not a MAVLink system id"):
        scenario_from_dict({**base, "vehicles": [{"id": 300, "path": {"type": "circle", "radius_m": 25.0}}]})
    scn = scenario_from_dict({**base, "vehicles": [{"id": 1, "path": {"type": "circle", "radius_m": 25.0}}]})
    from fleet.sim import simulate
    with pytest.raises(ConfigError, match="external"):
        simulate(scn)


def _cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "mpf_outer.run", "run", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("args, match", [
    (["--fleet", "paper-dob3"], "the fleet has several vehicles; give an id"),
    (["--fleet", "paper-dob3", "--vehicle", "7"], "--vehicle 7: not in the fleet"),
    (["--fleet", "paper-dob3", "--vehicle", "1"], "connection is 'sitl'"),
    (["--fleet", "no-such.toml", "--vehicle", "1"], "no such file"),
    (["--connect", "udpout:127.0.0.1:9"], "give --fleet FLEET.toml --vehicle ID, or --connect, --sysid"),
    (["--fleet", "paper-dob3", "--vehicle", "1,2", "--connect", "udpout:127.0.0.1:9"], "--connect names one"),
])
def test_cli_errors_are_clear_and_exit_2(args, match):
    r = _cli(*args)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr


def _free_pair():
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as t:
            try:
                t.bind(("127.0.0.1", p + 1))
                return p
            except OSError:
                continue
    raise RuntimeError("no free pair of UDP ports")


def test_dry_run_prints_and_sends_only_its_heartbeat(tmp_path):
    port = _free_pair()
    sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--port", str(port), "--target", "--speedup", "5",
                             "--duration", "120"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        sitl.stdout.readline(), sitl.stdout.readline()
        r = _cli("--connect", f"udpout:127.0.0.1:{port}", "--target-connect", f"udpout:127.0.0.1:{port + 1}",
                 "--sysid", "1", "--origin", "41.185,-8.705,0", "--auto-engage", "--speedup", "5",
                 "--duration", "60", "--dry-run", "--log-dir", str(tmp_path), timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "DRY RUN" in r.stdout and "dry-run, not sent: COMMAND_LONG" in r.stdout
        assert "command : 511" in r.stdout                # SET_MESSAGE_INTERVAL, shown, never sent
        assert "REQUEST_DATA_STREAM" in r.stdout          # (unanswered, so the fallback is shown too)
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        log = mavutil.mavlink_connection(str(tmp_path / "node1.tlog"))
        ours, vehicle_modes = set(), set()
        while (m := log.recv_match()) is not None:
            if m.get_srcComponent() == 191:
                ours.add(m.get_type())
            elif m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                vehicle_modes.add((m.custom_mode, bool(m.base_mode & 128)))
        log.close()
        assert ours == {"HEARTBEAT"}                    # nothing but the node's own heartbeat went out
        assert vehicle_modes == {(4, False)}            # the vehicle stayed in HOLD, disarmed
    finally:
        sitl.terminate()
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait()
        sitl.stdout.close()


def test_a_failing_link_is_reported_and_never_spins():
    import time

    from mpf_outer.run import Link

    class Broken:
        def recv_match(self, blocking=False):
            raise OSError(9, "Bad file descriptor")

    link = Link.__new__(Link)
    link.role, link.url, link.conn = "vehicle", "/dev/ttyUSB0", Broken()
    link.bad = link.errors = link.errors_reported = 0
    link.last_error, link.t_reported = None, -1.0
    t0 = time.monotonic()
    assert list(link.read()) == [] and time.monotonic() - t0 < 0.1
    assert link.errors == 1 and isinstance(link.last_error, OSError)


def test_example_fleet_files_are_valid():
    from pathlib import Path
    files = sorted(Path(__file__).parent.parent.joinpath("fleet", "examples").glob("*.toml"))
    assert files
    for f in files:
        scn = load_scenario(str(f))
        for v in scn.vehicles:
            node = node_for(scn, v.id)
            assert node.config.neighbours and node_links(scn, v.id).vehicle != "sitl"


@pytest.mark.parametrize("what", ["neighbour value", "target pose"])
def test_with_a_key_unsigned_and_wrongly_signed_messages_are_dropped_and_counted(what):
    import argparse
    import time

    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as M

    from mpf_outer import mavlink_adapter as ma
    from mpf_outer.run import Link

    from .nodeloop import sender

    port = _free_pair()
    args = argparse.Namespace(baud=57600, key="fleet-secret")
    link = Link("mesh", f"udpin:127.0.0.1:{port}", args, 1, 191)
    try:
        src, comp = (2, 191) if what == "neighbour value" else (100, 1)

        msg = ma.neighbour_message(123.0, 1.0, 1.7e9) if what == "neighbour value" else \
            M.MAVLink_global_position_int_message(1000, 411850000, -87050000, 0, 0, 50, 0, 0, 9000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for key in (None, "wrong-secret", "fleet-secret", None):
                s.sendto(msg.pack(sender(src, comp, key)), ("127.0.0.1", port))
            deadline, got = time.monotonic() + 2.0, []
            while time.monotonic() < deadline and link.bad + len(got) < 4:
                got += list(link.read())
                time.sleep(0.01)
        assert [m.get_type() for m in got] == [msg.get_type()] and got[0].get_srcSystem() == src
        assert link.bad == 3
    finally:
        link.conn.close()
