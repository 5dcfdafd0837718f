"""The SITL against the real ground-station programs: MAVProxy and MAVSDK.

Each test runs ``python -m sitl.cli`` as a subprocess on a free UDP port and
drives it with a real client over ``udpout:``; a small pymavlink listener of
our own (another UDP peer of the same port) reads the vehicle's own telemetry,
so what the client claims is checked against what the vehicle says. Every
wait has a deadline, and every process is stopped in a ``finally``.

Needs (skipped with the install line otherwise):

* MAVProxy: ``pip install --no-deps MAVProxy==1.8.75 pyserial``
* MAVSDK-Python >= 4 (native binding): ``pip install "mavsdk>=4"``
"""

from __future__ import annotations

import importlib.util
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

ROOT = Path(__file__).resolve().parents[1]
HOME_LAT_DEG, HOME_LON_DEG = 41.185, -8.705     # sitl.cli's default --home
HOLD, GUIDED = 4, 15                            # Rover custom modes


# --------------------------------------------------------------------------- processes


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Lines:
    """The merged stdout/stderr of a child, read line by line on one thread (the pipe's only reader)."""

    def __init__(self, stream):
        self.seen: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self._q.put(line.rstrip("\r\n"))
        self._q.put(None)                   # EOF

    def expect(self, *patterns: str, timeout_s: float) -> list[str]:
        """New lines until every regex in ``patterns`` has matched one, in any order; the matching lines.

        AssertionError, with the output so far, after ``timeout_s``.
        """
        todo = {p: re.compile(p) for p in patterns}
        found: dict[str, str] = {}
        deadline = time.monotonic() + timeout_s
        while todo and (left := deadline - time.monotonic()) > 0:
            try:
                line = self._q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            if line is None:
                break
            self.seen.append(line)
            for p, rx in list(todo.items()):
                if rx.search(line):
                    found[p] = line
                    del todo[p]
                    break
        if todo:
            tail = "\n".join(self.seen[-40:])
            raise AssertionError(f"no line matched {sorted(todo)!r} within {timeout_s} s; output so far:\n{tail}")
        return [found[p] for p in patterns]

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


class Deadline:
    """One time budget for a whole test; each wait takes what is left of it (at most ``cap_s``)."""

    def __init__(self, budget_s: float):
        self.end = time.monotonic() + budget_s

    def left(self, cap_s: float = math.inf) -> float:
        return max(min(self.end - time.monotonic(), cap_s), 0.0)


def stop_process(p: subprocess.Popen, sig=signal.SIGTERM, timeout_s: float = 5.0) -> int:
    """Signal ``p`` (None: it was already asked to go) and wait; kill it if it lingers."""
    if p.poll() is None and sig is not None:
        p.send_signal(sig)
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait(timeout=5.0)


class Sitl:
    """``python -m sitl.cli --port PORT ...`` as a child process."""

    def __init__(self, *args: str, attempts: int = 3):
        env = dict(os.environ, PYTHONUNBUFFERED="1",
                   PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        for _ in range(attempts):           # the free port may be taken between probe and bind
            self.port = free_udp_port()
            self.proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--port", str(self.port), *args],
                                         cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, text=True)
            self.out = Lines(self.proc.stdout)
            try:
                self.out.expect(re.escape(f"vehicle sysid   1 on udp 127.0.0.1:{self.port}"), timeout_s=10.0)
                return
            except AssertionError:
                if stop_process(self.proc) != 2:      # 2: "mpf-sitl: error: ..." (e.g. address in use)
                    raise
        raise AssertionError(f"the SITL could not bind a free port in {attempts} attempts:\n"
                             + "\n".join(self.out.seen))

    def stop(self) -> int:
        rc = stop_process(self.proc, signal.SIGTERM)
        self.out.join(2.0)
        return rc


@pytest.fixture
def sitl():
    """Start SITLs with ``sitl(*args)``; whatever is still running is stopped at teardown."""
    started: list[Sitl] = []

    def start(*args: str) -> Sitl:
        s = Sitl(*args)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


# --------------------------------------------------------------------------- our own listener


class Listener:
    """A plain UDP peer of the vehicle (like ``udpout:``) that reads its telemetry with pymavlink."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.mav = M.MAVLink(None, srcSystem=254, srcComponent=M.MAV_COMP_ID_MISSIONPLANNER)
        self.mav.robust_parsing = True
        self._last_hb = -math.inf

    def _heartbeat(self) -> None:
        """Make (and keep) us a peer: the SITL answers whoever has sent to it."""
        now = time.monotonic()
        if now - self._last_hb >= 1.0:
            self._last_hb = now
            msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            self.sock.sendto(msg.pack(self.mav), self.addr)

    def messages(self, timeout_s: float):
        """Decoded messages from the vehicle (sysid 1) until ``timeout_s`` has passed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._heartbeat()
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1:
                    yield m

    def expect(self, kind: str, where=lambda m: True, timeout_s: float = 5.0):
        for m in self.messages(timeout_s):
            if m.get_type() == kind and where(m):
                return m
        raise AssertionError(f"no matching {kind} from the vehicle within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


def is_armed(hb) -> bool:
    return bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


# --------------------------------------------------------------------------- MAVProxy


def mavproxy_command() -> list[str] | None:
    """MAVProxy on this interpreter: the installed ``mavproxy.py`` beside it, else the same file as a module.

    (A ``mavproxy.py`` found on PATH may belong to another Python, so it is not used.)
    """
    if importlib.util.find_spec("MAVProxy") is None:
        return None
    script = Path(sys.executable).parent / "mavproxy.py"
    return [sys.executable, str(script)] if script.is_file() else [sys.executable, "-m", "MAVProxy.mavproxy"]


def test_mavproxy_sees_the_vehicle_sets_guided_and_arms(sitl, tmp_path):
    mavproxy = mavproxy_command()
    if mavproxy is None:
        pytest.skip("MAVProxy not installed for this Python: pip install --no-deps MAVProxy==1.8.75 pyserial")
    left = Deadline(30.0).left
    s = sitl()
    listener = Listener(s.port)
    # HOME and cwd in tmp_path: no ~/.mavinit.scr of the user's, no state written into the repository
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    mp = out = None

    def send(command: str) -> None:
        mp.stdin.write(command + "\n")
        mp.stdin.flush()

    try:
        # --cmd is not used: MAVProxy runs it before the first heartbeat; stdin is read like a console
        mp = subprocess.Popen([*mavproxy, f"--master=udpout:127.0.0.1:{s.port}", "--no-state",
                               "--default-modules=link,mode,arm,cmdlong,param"],
                              cwd=tmp_path, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, bufsize=1)
        out = Lines(mp.stdout)
        hb = listener.expect("HEARTBEAT", timeout_s=left())
        assert (hb.type, hb.autopilot, hb.custom_mode, is_armed(hb)) == \
            (M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_ARDUPILOTMEGA, HOLD, False)

        out.expect(r"online system 1", timeout_s=left())
        send("mode GUIDED")
        # the ACK, and the mode: the SITL's STATUSTEXT "AP: Mode GUIDED" or MAVProxy's own mode line
        out.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", r"Mode GUIDED", timeout_s=left())
        hb = listener.expect("HEARTBEAT", lambda m: m.custom_mode == GUIDED, timeout_s=left())
        assert not is_armed(hb)

        send("arm throttle")
        out.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", r"(?<!DIS)ARMED", timeout_s=left())
        hb = listener.expect("HEARTBEAT", is_armed, timeout_s=left())
        assert hb.custom_mode == GUIDED

        mp.stdin.close()                                     # EOF: MAVProxy quits (rc 1 is its normal exit)
        stop_process(mp, sig=None, timeout_s=10.0)
        assert s.stop() == 0
    finally:
        listener.close()
        if mp is not None:
            if not mp.stdin.closed:
                try:
                    mp.stdin.close()
                except BrokenPipeError:
                    pass
            stop_process(mp, sig=None, timeout_s=5.0)
            out.join(2.0)


# --------------------------------------------------------------------------- MAVSDK


def import_mavsdk():
    try:
        import mavsdk
    except ImportError as exc:
        pytest.skip(f"mavsdk not importable ({exc}): pip install 'mavsdk>=4'")
    major = int(str(getattr(mavsdk, "__version__", "0")).split(".")[0] or 0)
    if major < 4:
        pytest.skip(f"mavsdk {mavsdk.__version__} is the gRPC binding; this test needs the native one: "
                    "pip install 'mavsdk>=4'")
    return mavsdk


def poll(predicate, timeout_s: float, period_s: float = 0.1):
    """``predicate()`` until it is truthy (returned) or ``timeout_s`` passes (None)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value or None
        time.sleep(period_s)


# The SITL's inner loop (sitl.model, default VehicleConfig): speed lag tau 1.0 s behind an accel limit of
# 0.5 m/s^2, so from rest v(t) = 0.5 t up to 0.7 m/s at t = 1.4 s, then v(t) = 1.2 - 0.5 exp(-(t - 1.4)):
# 1.195 m/s at 6 s (0.4 % short). Yaw rate: lag 0.3 s, settled long before. 5 % leaves room for the
# offboard start instant, which is known only to a heartbeat.
SPEEDUP = 2.0           # simulated seconds per wall second
FORWARD_MS = 1.2
YAWSPEED_DEGS = 10.0    # MAVSDK's unit; it sends rad/s
SETTLE_S = 6.0          # simulated seconds of offboard before the steady state is read
WINDOW_S = 1.0          # simulated seconds of samples that must all be within tolerance
TOLERANCE = 0.05        # relative


def test_mavsdk_offboard_velocity_reaches_the_commanded_speed_and_rate(sitl):
    import_mavsdk()
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk, log_subscribe, log_unsubscribe
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed
    from mavsdk.plugins.telemetry import Telemetry

    left = Deadline(40.0).left
    s = sitl("--speedup", str(SPEEDUP))
    listener = Listener(s.port)
    log_subscribe(lambda level, message, file, line: True)    # keep MAVSDK's log off the test output
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpout://127.0.0.1:{s.port}") == ConnectionResult.SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot within 10 s"
        assert system.is_connected()
        tel, action, off = Telemetry(system), Action(system), Offboard(system)

        assert poll(lambda: tel.health().is_global_position_ok, left(10.0)), tel.health()
        pos = poll(lambda: p if abs((p := tel.position()).latitude_deg) > 1.0 else None, left(10.0))
        assert pos is not None, "MAVSDK got no position within 10 s"
        assert pos.latitude_deg == pytest.approx(HOME_LAT_DEG, abs=1e-5)     # ~1 m
        assert pos.longitude_deg == pytest.approx(HOME_LON_DEG, abs=1e-5)

        action.arm()
        assert is_armed(listener.expect("HEARTBEAT", is_armed, timeout_s=left(5.0)))

        off.set_velocity_body(VelocityBodyYawspeed(FORWARD_MS, 0.0, 0.0, YAWSPEED_DEGS))
        off.start()                                    # Rover: DO_SET_MODE GUIDED, then 20 Hz body-frame setpoints
        assert off.is_active()
        listener.expect("HEARTBEAT", lambda m: m.custom_mode == GUIDED and is_armed(m), timeout_s=left(5.0))

        # read the vehicle's own telemetry; VFR_HUD carries no time, so it takes the last ATTITUDE's
        t0_ms = listener.expect("ATTITUDE", timeout_s=left(2.0)).time_boot_ms
        t_ms, speeds, rates = t0_ms, [], []
        for m in listener.messages(timeout_s=left((SETTLE_S + WINDOW_S) / SPEEDUP + 5.0)):
            if m.get_type() == "ATTITUDE":
                t_ms = m.time_boot_ms
                if t_ms - t0_ms >= 1000 * SETTLE_S:
                    rates.append(m.yawspeed)
            elif m.get_type() == "VFR_HUD" and t_ms - t0_ms >= 1000 * SETTLE_S:
                speeds.append(m.groundspeed)
            if t_ms - t0_ms >= 1000 * (SETTLE_S + WINDOW_S):
                break
        assert len(speeds) >= 3 and len(rates) >= 3, (speeds, rates)   # 4 Hz each over the window
        yawspeed_rads = math.radians(YAWSPEED_DEGS)
        assert all(abs(v - FORWARD_MS) <= TOLERANCE * FORWARD_MS for v in speeds), speeds
        assert all(abs(r - yawspeed_rads) <= TOLERANCE * yawspeed_rads for r in rates), rates

        off.stop()                                     # Rover: back to HOLD
        hb = listener.expect("HEARTBEAT", lambda m: m.custom_mode == HOLD, timeout_s=left(5.0))
        assert is_armed(hb)
    finally:
        listener.close()
        sdk.destroy()                                  # joins MAVSDK's threads
        log_unsubscribe()
    assert s.stop() == 0
