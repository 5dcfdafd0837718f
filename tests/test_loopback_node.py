"""Loopback end to end over UDP on 127.0.0.1: mpf-sitl (vehicle + target) and
mpf-outer as separate processes, in lockstep as fast as the machine allows
(so the counts below are the simulation's, not the machine's); the node
engages by itself and the vehicle converges to its circle around the moving
target. A second test runs the node on its own clock (no lockstep) and stops it."""

import re
import socket
import subprocess
import sys
import time

from mpf_outer.lockstep import LOCKSTEP_COMPID


def _free_pair():
    for _ in range(50):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        p = s.getsockname()[1]
        s.close()
        t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            t.bind(("127.0.0.1", p + 1))
            return p
        except OSError:
            continue
        finally:
            t.close()
    raise RuntimeError("no free pair of UDP ports")


def test_node_drives_the_sitl_onto_its_moving_path(tmp_path):
    port = _free_pair()
    duration = 300.0
    sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--port", str(port), "--target", "--lockstep",
                             "--speedup", "max", "--duration", str(duration + 60)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = None
    try:
        assert "vehicle" in sitl.stdout.readline() and "target" in sitl.stdout.readline()
        node = subprocess.Popen([sys.executable, "-m", "mpf_outer.run", "run",
                                 "--connect", f"udpout:127.0.0.1:{port}",
                                 "--target-connect", f"udpout:127.0.0.1:{port + 1}",
                                 "--sysid", "1", "--target-sysid", "100", "--origin", "41.185,-8.705,0",
                                 "--auto-engage", "--lockstep", "--duration", str(duration),
                                 "--log-dir", str(tmp_path)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out, _ = node.communicate(timeout=300)
        assert node.returncode == 0, out
        assert "engaged" in out
        m = re.search(r"setpoints sent (\d+), refused (\d+), target fixes (\d+), max MPF error .* ([\d.]+) m", out)
        assert m, out
        sent, refused, fixes, err = int(m[1]), int(m[2]), int(m[3]), float(m[4])
        assert refused == 0 and fixes > 0.97 * duration          # 1 Hz, every one (lockstep: nothing is late)
        assert re.search(r"control steps \d+, late 0 ", out), out
        assert sent > 0.8 * 10 * duration          # close to 10 Hz of node time
        assert err < 1.5                           # the in-process simulation's noise-free figure is ~0.02 m
        # the logs open in the tools people already have: pymavlink reads the .tlog, csv the CSV
        import csv
        import os
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        log = mavutil.mavlink_connection(str(tmp_path / "node1.tlog"))
        kinds, stamps, comps = {}, [], set()
        while True:
            msg = log.recv_match()
            if msg is None:
                break
            kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
            stamps.append(msg._timestamp)
            comps.add((msg.get_srcSystem(), msg.get_srcComponent()))
        log.close()
        # in the order it came (frames decoded or filtered alike), without the SITL's lockstep clock
        assert stamps == sorted(stamps) and kinds.get("BAD_DATA", 0) == 0
        assert not any(c == LOCKSTEP_COMPID for _, c in comps), comps
        # everything sent (the control setpoints and the one zero setpoint on exit)...
        assert kinds.get("SET_POSITION_TARGET_LOCAL_NED", 0) == sent + 1
        assert "sent one zero setpoint" in out
        assert kinds.get("GLOBAL_POSITION_INT", 0) > 0.9 * duration        # ...and received
        rows = list(csv.DictReader(open(tmp_path / "node1.csv")))
        assert len(rows) == sent and float(rows[-1]["t_s"]) > 0.9 * duration
        assert abs(float(rows[-1]["e_x_m"])) < 1.5 and rows[-1]["state"] == "engaged"
    finally:
        for p in (node, sitl):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if sitl.stdout:
            sitl.stdout.close()


def test_sigterm_sends_one_zero_setpoint_and_exits_cleanly(tmp_path):
    import os
    import signal
    port = _free_pair()
    sitl = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--port", str(port), "--target", "--speedup", "5",
                             "--duration", "600"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = None
    try:
        sitl.stdout.readline(), sitl.stdout.readline()
        node = subprocess.Popen([sys.executable, "-m", "mpf_outer.run", "run", "--connect", f"udpout:127.0.0.1:{port}",
                                 "--target-connect", f"udpout:127.0.0.1:{port + 1}", "--sysid", "1",
                                 "--target-sysid", "100", "--origin", "41.185,-8.705,0", "--auto-engage",
                                 "--speedup", "5", "--log-dir", str(tmp_path)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 30
        lines = []
        while time.monotonic() < deadline:
            line = node.stdout.readline()
            lines.append(line)
            if "engaged" in line:
                break
        assert any("engaged" in ln for ln in lines), lines
        time.sleep(1.0)
        node.send_signal(signal.SIGTERM)
        out, _ = node.communicate(timeout=10)
        assert node.returncode == 0 and "sent one zero setpoint" in out
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        log = mavutil.mavlink_connection(str(tmp_path / "node1.tlog"))
        last = None
        while True:
            msg = log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")
            if msg is None:
                break
            last = msg
        log.close()
        assert last is not None and last.vx == 0.0 and last.yaw_rate == 0.0 and last.type_mask == 0x05C7
    finally:
        for p in (node, sitl):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        sitl.stdout.close()
