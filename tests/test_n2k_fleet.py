"""`mpf-fleet run` of a fleet whose nodes take the target from NMEA 2000 (issue: track-example "from
the NMEA 2000 source"): the built-in track-example with ``[target] source = "nmea2000"`` on python-can's
``udp_multicast`` bus, the SITL publishing the target's fixes there and every node process decoding
them, in lockstep as fast as the machine allows. It runs in a private network namespace where
multicast is routed on lo only (as tests/test_nmea2000.py's multicast test), so nothing can leave on
a real interface and no other run's group is heard. The nodes are given no MAVLink target link: every
target fix they count came over the bus. A fleet file on the in-process ``virtual`` bus, which no
other process can hear, is refused before any process is started."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from .procs import processes_mentioning
from .test_nmea2000 import NETNS_SETUP, _netns_unavailable

REPO = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.5"                   # not test_nmea2000's 239.74.163.2
DURATION = 150.0


def _fleet(tmp_path: Path, interface: str, channel: str) -> Path:
    p = tmp_path / "track-n2k.toml"
    p.write_text(textwrap.dedent(f"""
        extends = "track-example"
        name = "track-example-n2k"
        [target]
        source = "nmea2000"
        n2k_interface = "{interface}"
        n2k_channel = "{channel}"
        """))
    return p


_ours = processes_mentioning


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))


def test_a_fleet_run_takes_the_target_from_nmea2000_over_udp_multicast(tmp_path):
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fleet.cli", "run", str(_fleet(tmp_path, "udp_multicast", GROUP)), "--out",
           str(out), "--speedup", "max", "--duration", str(DURATION), "--no-progress"]
    proc = subprocess.Popen(["unshare", "-n", "bash", "-c", NETNS_SETUP + 'exec "$@"', "bash", *cmd], env=_env(),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the launcher; its children die with it (mpf_outer.lifeline)
        proc.communicate()
        pytest.fail(f"mpf-fleet run did not finish in 240 s (see {out})")
    finally:
        leftovers = _ours(str(tmp_path))
        for pid, _ in leftovers:
            os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 0, stdout + stderr
    assert leftovers == []                                       # every process stopped
    assert f"take the target from NMEA 2000 on udp_multicast:{GROUP}" in stdout
    rec = json.loads((out / "run.json").read_text())
    assert rec["healthy"] and set(rec["exit_codes"].values()) == {0}, rec
    assert rec["clock"] == "lockstep", rec
    assert set(rec["clock_health"]["sitl"]["timeouts"].values()) == {0}

    # the SITL published every fix of the target (1 Hz) on the bus, and the bus refused none
    sitl = json.loads((out / "sitl.json").read_text())["nmea2000"]
    assert sitl["bus"] == f"udp_multicast:{GROUP}" and sitl["errors"] == 0, sitl
    assert sitl["fixes_sent"] >= DURATION, sitl
    # the nodes had no MAVLink target link: what they counted came over NMEA 2000, all of it
    ran = tomllib.loads((out / "fleet.toml").read_text())
    assert "connection" not in ran["target"], ran["target"]
    for vid in rec["vehicles"]:
        log = (out / f"node{vid}.log").read_text()
        assert f"target 100 on NMEA 2000 udp_multicast:{GROUP}" in log, log[:500]
        assert "engaged: " in log, log[:2000]
        stats = json.loads((out / f"node{vid}.json").read_text())["runs"][-1]["stats"]
        assert stats["target_rejected"] == 0 and stats["target_implausible"] == 0, stats
        assert stats["target_fixes"] >= sitl["fixes_sent"] - 3, (stats, sitl)   # the last may be past the node's end
    # and they follow it: the target estimate is right, and each vehicle is on its moving path
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "track-example-n2k" and len(m["vehicles"]) == 3
    assert m["setpoints_nan"] == 0 and m["setpoints_out_of_limits"] == 0
    assert m["target_velocity_error_rms_ms"] < 0.05, m
    assert max(v["mpf_error_p95_m"] for v in m["vehicles"].values()) < 1.5, m
    assert m["gamma_disagreement_p95_m"] < 2.0, m


def test_a_fleet_run_refuses_the_virtual_bus_before_starting_anything(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "run", str(_fleet(tmp_path, "virtual", "mpf-target")),
                        "--out", str(out), "--duration", "5", "--no-progress"], env=_env(), cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mpf-fleet: error: target.n2k_interface:"), r.stderr
    assert "udp_multicast" in err[0]
    assert not any(out.glob("*.log"))                            # no process was started
    assert _ours(str(tmp_path)) == []


def test_the_fleet_sitl_says_in_one_line_that_it_cannot_open_the_bus(tmp_path):
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "sitl", str(_fleet(tmp_path, "no-such-interface", "x")),
                        "--port", "0", "--duration", "5"], env=_env(), cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "target.n2k_interface/n2k_channel: cannot open the NMEA 2000 bus" in err[0], r.stderr
