"""`mpf-fleet run`, `report`, `plot` and `compare` end to end over MAVLink on
127.0.0.1: a 5-vehicle ring on a lemniscate (not a circle) around a target
that steams straight, with the SITL (and the nodes' hub on its clock) and one
node process per vehicle, in lockstep as fast as the machine allows; the
figures are those of the same fleet in one process (``fleet.memfleet``) within
a quarter; then the logs are turned into metrics and plots again, and nothing
the run started is left behind. A wall-clock run asked for more than the
machine can give is reported unhealthy, with the speed-up it sustained."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .procs import processes_mentioning

DURATION = 240.0


def _fleet(tmp_path):
    text = textwrap.dedent("""
        extends = "paper-dob3"
        name = "ring5-lemniscate"
        transient_s = 150.0
        [target]
        type = "straight"
        speed_ms = 0.3
        heading_deg = 30.0
        start_m = [-60.0, -60.0]
        [communication]
        graph = "ring"
        """)
    for k in range(5):
        text += textwrap.dedent(f"""
            [[vehicles]]
            id = {k + 1}
            start = {{ north_m = {-80.0 + 4 * k}, east_m = {-75.0 - 4 * k}, yaw_deg = 30.0 }}
            path = {{ type = "lemniscate", half_width_m = 30.0, phase_deg = {72 * k} }}
            """)
    p = tmp_path / "ring5.toml"
    p.write_text(text)
    return p


_ours = processes_mentioning


def _fleet_cli(*args, timeout):
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_run_report_plot_compare_for_a_5_vehicle_ring_on_a_lemniscate(tmp_path):
    fleet = _fleet(tmp_path)
    out = tmp_path / "run"
    r = _fleet_cli("run", str(fleet), "--out", str(out), "--speedup", "max", "--duration", str(DURATION),
                   "--no-progress", timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _ours(str(tmp_path)) == []                            # every process stopped
    rec = json.loads((out / "run.json").read_text())
    assert rec["healthy"] and set(rec["exit_codes"].values()) == {0}
    assert rec["clock"] == "lockstep" and rec["speedup_reached"] > 1.0, rec
    assert set(rec["clock_health"]["sitl"]["timeouts"].values()) == {0}
    assert all(n["late_steps"] == 0 for n in rec["clock_health"]["nodes"].values())
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "ring5-lemniscate" and len(m["vehicles"]) == 5
    assert m["setpoints_nan"] == 0 and m["setpoints_out_of_limits"] == 0
    # on its figure-eight, each vehicle within the field bound of the paper (MPF error < 3 m) after the
    # transient, and the ring in agreement (< 4 m), with 1 m target-fix noise and the current
    assert max(v["mpf_error_p95_m"] for v in m["vehicles"].values()) < 3.0, m
    assert m["gamma_disagreement_p95_m"] < 4.0, m
    for name in ("trajectories", "errors", "setpoints", "corrections", "disturbances", "target_velocity"):
        assert (out / f"{name}.png").stat().st_size > 20_000
    for vid in range(1, 6):
        assert (out / f"node{vid}.tlog").stat().st_size > 100_000
        assert "engaged" in (out / f"node{vid}.log").read_text()

    # the same fleet in one process (the same nodes and SITL on a simulated network): within a quarter
    from fleet.faults import Row, judge
    from fleet.memfleet import MemFleet
    from fleet.report import load_run
    from fleet.scenario import load_scenario
    scn = load_scenario(str(fleet)).with_overrides(duration_s=DURATION)
    mem, mav = judge(MemFleet(scn).run(DURATION), Row("ring")), judge(load_run(out), Row("ring"))
    for k in ("mpf_error_p95_m", "gamma_disagreement_p95_m"):
        assert abs(mav[k] - mem[k]) <= 0.25 * mem[k] + 0.02, (k, mav[k], mem[k])

    # report and plot recompute the same from the logs alone
    for f in out.glob("*.png"):
        f.unlink()
    (out / "metrics.json").unlink()
    r = _fleet_cli("report", str(out), "--json", timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    again = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("{")))
    assert again["vehicles"] == m["vehicles"] and again["gamma_disagreement_p95_m"] == m["gamma_disagreement_p95_m"]
    r = _fleet_cli("plot", str(out), timeout=120)
    assert r.returncode == 0 and len(list(out.glob("*.png"))) == 6, r.stdout + r.stderr

    # a field run has no truth.csv: the report then stands on the nodes' own logs, and says so
    field = tmp_path / "field"
    field.mkdir()
    for f in out.iterdir():
        if f.name.startswith("node") and f.suffix == ".csv" or f.name == "fleet.toml":
            (field / f.name).write_bytes(f.read_bytes())
    r = _fleet_cli("report", str(field), "--json", timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    est = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("{")))
    assert est["truth"] == "node estimates" and len(est["vehicles"]) == 5
    assert max(v["mpf_error_p95_m"] for v in est["vehicles"].values()) < 3.0

    # compare: the run against a copy of itself
    twin = tmp_path / "twin"
    twin.mkdir()
    for f in out.iterdir():
        if f.suffix in (".csv", ".toml", ".json"):
            (twin / f.name).write_bytes(f.read_bytes())
    r = _fleet_cli("compare", str(out), str(twin), "--out", str(tmp_path / "cmp.png"), timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "run" in r.stdout and "twin" in r.stdout and (tmp_path / "cmp.png").stat().st_size > 20_000


def test_report_of_a_directory_that_is_not_a_run_fails_clearly(tmp_path):
    r = _fleet_cli("report", str(tmp_path), timeout=60)
    assert r.returncode == 1 and "no fleet.toml" in r.stdout


def test_print_commands_for_a_distributed_deployment():
    r = _fleet_cli("run", "fleet/examples/field-3-boats.toml", "--print-commands", timeout=60)
    assert r.returncode == 0
    assert r.stdout.split("\n")[:3] == [f"mpf-outer run --fleet fleet/examples/field-3-boats.toml --vehicle {k}"
                                        for k in (1, 2, 3)]


@pytest.mark.parametrize("args, match", [(["run", "nope.toml"], "no such file"),
                                         (["demo", "--speedup", "0"], "expected a positive number")])
def test_fleet_cli_errors(args, match):
    r = _fleet_cli(*args, timeout=60)
    assert r.returncode == 2 and match in r.stderr


def test_ctrl_c_stops_every_process_and_frees_every_port(tmp_path):
    import signal
    import socket
    import time
    import tomllib
    fleet = _fleet(tmp_path)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", str(fleet), "--out", str(out), "--speedup", "5",
                          "--duration", "3000", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not all(
                (out / f"node{k}.log").is_file() and "engaged: " in (out / f"node{k}.log").read_text()
                for k in range(1, 6)):
            time.sleep(0.5)
        assert len(_ours(str(tmp_path))) >= 7                   # SITL (with the hub), five nodes, and the fleet
        signals = Path(f"/proc/{p.pid}/status").read_text()      # for the message, should it not stop
        signals = " ".join(line.strip() for line in signals.splitlines() if line.startswith(("SigBlk", "SigIgn")))
        p.send_signal(signal.SIGINT)
        try:
            output, _ = p.communicate(timeout=30)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"the launcher did not stop within 30 s of SIGINT ({signals}); it said: "
                                 f"{exc.output}") from None
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130 and "every process it started has been stopped" in output
    assert _ours(str(tmp_path)) == []
    run = tomllib.loads((out / "fleet.toml").read_text())
    ports = [int(v["connection"].rsplit(":", 1)[1]) for v in run["vehicles"]]
    ports += [int(run["target"]["connection"].rsplit(":", 1)[1]),
              int(run["communication"]["connection"].rsplit(":", 1)[1])]
    for port in ports:                                         # nothing still listens on them
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", port))
    for k in range(1, 6):                                      # each node said goodbye properly
        assert "stopping: sent one zero setpoint" in (out / f"node{k}.log").read_text()


def test_a_node_that_dies_fails_the_run_and_everything_is_stopped(tmp_path):
    import signal
    import time
    fleet = _fleet(tmp_path)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", str(fleet), "--out", str(out), "--speedup", "5",
                          "--duration", "3000", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    try:
        deadline = time.monotonic() + 120
        victim = None
        while time.monotonic() < deadline and victim is None:
            victim = next((pid for pid, cmd in _ours(str(out)) if "mpf_outer.run" in cmd and "--vehicle 3 " in cmd),
                          None)
            time.sleep(0.5)
        assert victim is not None
        while time.monotonic() < deadline and not ((out / "node3.log").is_file()
                                                   and "engaged: " in (out / "node3.log").read_text()):
            time.sleep(0.5)
        os.kill(victim, signal.SIGKILL)                         # node 3 crashes mid-run
        output, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, output
    assert "PROBLEM: stopped early: node3 exited" in output and "PROBLEM: node 3 exited with -9" in output
    assert _ours(str(tmp_path)) == []


def test_a_wall_clock_run_that_cannot_keep_up_is_unhealthy_and_says_by_how_much(tmp_path):
    """Without lockstep nothing waits: five nodes and the SITL asked for 200x on this machine fall behind,
    and the run says so (exit 1, healthy false, the speed-up sustained and what to do) instead of
    reporting the machine's numbers as the controller's."""
    fleet = _fleet(tmp_path)
    out = tmp_path / "starved"
    r = _fleet_cli("run", str(fleet), "--out", str(out), "--wall-clock", "--speedup", "200", "--duration", "240",
                   "--no-progress", timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr
    rec = json.loads((out / "run.json").read_text())
    assert rec["clock"] == "wall" and not rec["healthy"]
    fell = [p for p in rec["problems"] if p.startswith("fell behind: sustained ")]
    assert fell and "of the 200x asked" in fell[0] and "rerun with" in fell[0] and "use lockstep" in fell[0], rec["problems"]
    assert rec["speedup_reached"] < 200 * 0.98
    assert "PROBLEM: fell behind: sustained" in r.stdout
    assert _ours(str(tmp_path)) == []


def test_a_launcher_killed_outright_takes_every_process_with_it(tmp_path):
    """SIGKILL leaves the launcher no time to clean up (a CI timeout, an OOM kill): its SITL and nodes must
    still go (they are told by the kernel: PR_SET_PDEATHSIG), so the tests after it run on a quiet machine."""
    import signal
    import time
    fleet = _fleet(tmp_path)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", str(fleet), "--out", str(out), "--speedup", "5",
                          "--duration", "3000", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(_ours(str(out))) < 6:         # the SITL and five nodes
            time.sleep(0.2)
        assert len(_ours(str(out))) >= 6, _ours(str(out))
        p.kill()
        p.wait()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and _ours(str(tmp_path)):
            time.sleep(0.2)
        assert _ours(str(tmp_path)) == []
    finally:
        for pid, _ in _ours(str(tmp_path)):
            os.kill(pid, signal.SIGKILL)


def test_a_sped_up_wall_clock_run_whose_nodes_never_stepped_fell_behind(tmp_path):
    """At 200x a 240 s mission lasts 1.2 s of wall time; on a loaded machine the nodes may not even
    have engaged by then. That is the machine, not the controller: said as falling behind (it was
    only 'never engaged', with a SITL that kept up), with the speed-up sustained, 0."""
    from fleet.health import clock_health

    (tmp_path / "sitl.json").write_text(json.dumps({"clock": "wall", "speedup": 200.0, "t_sim_s": 240.0,
                                                    "late_s": 0.0}))
    for vid in (1, 2):
        (tmp_path / f"node{vid}.json").write_text(json.dumps({"vehicle": vid, "runs": [
            {"clock": "wall", "control_steps": 0, "late_steps": 0, "wall_s": 1.1}]}))
    figures, problems = clock_health(tmp_path, {"speedup": 200.0, "vehicles": [1, 2], "wall_s": 1.3})
    assert figures["speedup_sustained"] == 0.0
    assert problems == ["fell behind: sustained 0.0x of the 200x asked; no node took a control step in the 1.3 s "
                        "of wall time the mission lasted (a node takes seconds of wall time to start and engage): "
                        "rerun with a much lower --speedup or use lockstep (without --wall-clock)"]
    (tmp_path / "sitl.json").write_text(json.dumps({"clock": "wall", "speedup": 1.0, "t_sim_s": 240.0,
                                                    "late_s": 0.0}))
    _, at_1x = clock_health(tmp_path, {"speedup": 1.0, "vehicles": [1, 2], "wall_s": 240.0})
    assert at_1x == []                      # at 1x, a node that never engaged is its own problem, not the clock's


def test_a_port_taken_between_the_check_and_the_bind_starts_the_run_again_on_new_ports(tmp_path, monkeypatch,
                                                                                       capsys):
    """A free port is only free until someone binds it: another process can take one of the block the
    launcher checked before the SITL binds it. The SITL then fails to open it, says which error, and the
    launcher starts the run again on a new block instead of failing a run the fleet had nothing to do with."""
    import socket

    from fleet import launch
    from fleet.scenario import load_scenario

    real, blocks, squatter = launch.free_udp_block, [], socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def racy_block(n, attempts=200):
        base = real(n, attempts)
        if not blocks:                    # the first block: its target port is taken once it was checked
            squatter.bind(("127.0.0.1", base + n - 2))
        blocks.append(base)
        return base

    monkeypatch.setattr(launch, "free_udp_block", racy_block)
    try:
        rec = launch.run_loopback(load_scenario("paper-dob3"), tmp_path / "run", speedup=None, duration_s=20.0)
    finally:
        squatter.close()
    out = capsys.readouterr().out
    assert len(blocks) == 2, out
    assert "a UDP port was taken before the SITL bound it; again on new ports" in out
    assert "Address already in use" in out
    assert rec["healthy"], rec["problems"]
    assert f"127.0.0.1:{blocks[1]}" in (tmp_path / "run" / "sitl.log").read_text()
    assert _ours(str(tmp_path)) == []
