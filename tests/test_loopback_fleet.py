"""Loopback end to end of a fleet, all over UDP on 127.0.0.1, in lockstep as fast
as the machine allows: the SITL of the `paper-dob3` fleet file (three vehicles
and the target, `mpf-fleet sitl --lockstep`, with the hub the nodes share,
mavlink-router's part, on its clock), and one `mpf-outer run --fleet ...
--vehicle ID --lockstep` process per vehicle.

Bounds are those the control-core issue set for the in-process simulation of
`paper-dob3` (MPF error p95 < 0.6 m, path-variable disagreement p95 < 2 m);
the in-process simulation reaches 0.30 m and 0.37 m. Here the error is the
node's own, against its target estimate (the CSV's), and the disagreement is
taken at equal fleet time (the CSV's `t_fleet_s`)."""

import csv
import re
import textwrap

import numpy as np

from fleet.launch import free_udp_block

from .procs import Procs

DURATION = 400.0


def _fleet_file(tmp_path, base, hub):
    text = textwrap.dedent(f"""
        extends = "paper-dob3"
        name = "loopback-dob3"
        [communication]
        connection = "udpout:127.0.0.1:{hub}"
        [target]
        connection = "udpout:127.0.0.1:{base + 3}"
        [node]
        auto_engage = true
        min_separation_m = 3.0
        """)
    for k, (n, e, phase) in enumerate([(-90, -110, 0), (-95, -100, 120), (-100, -90, -120)]):
        text += textwrap.dedent(f"""
            [[vehicles]]
            id = {k + 1}
            start = {{ north_m = {n}.0, east_m = {e}.0, yaw_deg = 45.0 }}
            path = {{ type = "circle", radius_m = 25.0, phase_deg = {phase}.0 }}
            connection = "udpout:127.0.0.1:{base + k}"
            """)
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    return str(path)


def _read(path):
    rows = list(csv.DictReader(open(path)))
    col = lambda k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows])   # noqa: E731
    return {k: col(k) for k in ("t_s", "t_fleet_s", "e_x_m", "e_y_m", "gamma_m")}, rows


def test_three_nodes_over_the_hub_converge_and_agree(tmp_path):
    base = free_udp_block(5)         # the vehicles, the target, the hub: one block, no two alike
    hub = base + 4
    fleet = _fleet_file(tmp_path, base, hub)
    logs = tmp_path / "logs"
    with Procs() as procs:
        procs.start("sitl", ["-m", "fleet.cli", "sitl", fleet, "--port", str(base), "--lockstep", "--speedup", "max",
                             "--hub-port", str(hub), "--duration", str(DURATION + 100), "--log-dir", str(logs)])
        lines = [procs.readline("sitl") for _ in range(5)]
        assert [ln.split()[0] for ln in lines] == ["vehicle"] * 3 + ["target", "hub"], lines
        for vid in (1, 2, 3):
            procs.start(f"node{vid}", ["-m", "mpf_outer.run", "run", "--fleet", fleet, "--vehicle", str(vid),
                                       "--lockstep", "--duration", str(DURATION), "--log-dir", str(logs)])
        outs = {vid: procs.wait(f"node{vid}", 300) for vid in (1, 2, 3)}
        procs.children["sitl"].terminate()          # (with every node gone it holds time, and waits to be stopped)
        rc, sitl_out = procs.wait("sitl", 60)
    assert rc == 0 and "ticks that went on without a node: none" in sitl_out, sitl_out

    data = {}
    for vid, (rc, out) in outs.items():
        assert rc == 0, out
        assert "engaged" in out and "stopping: sent one zero setpoint" in out
        others = {1, 2, 3} - {vid}
        assert all(f"neighbour {j} heard: joined" in out for j in others), out
        # (a neighbour whose run ended first is dropped in the last seconds: that is the end, not a fault)
        stamped = [(float(m[1]), ln) for ln in out.splitlines() if (m := re.match(r"t=\s*([\d.]+) s", ln))]
        early = [ln for t, ln in stamped if t < DURATION - 20.0]
        assert not [ln for ln in early if "dropped" in ln or "mpf: target" in ln or "ignores setpoints" in ln], out
        m = re.search(r"setpoints sent (\d+), refused (\d+), target fixes (\d+)", out)
        assert int(m[2]) == 0 and int(m[1]) > 0.9 * 10 * (DURATION - 10) and int(m[3]) > 0.9 * DURATION
        m = re.search(r"neighbour values (\d+) \(rejected (\d+)\)", out)
        assert int(m[1]) > 0.9 * 2 * (DURATION - 10) and int(m[2]) == 0          # 1 Hz from each of two
        assert re.search(r"control steps \d+, late 0 ", out), out
        data[vid], _ = _read(logs / f"node{vid}.csv")

    # the MPF error over the last 100 s, by the node's estimate
    for vid, d in data.items():
        last = d["t_s"] > DURATION - 100.0
        err = np.hypot(d["e_x_m"][last], d["e_y_m"][last])
        assert np.percentile(err, 95) < 0.6, (vid, np.percentile(err, 95))
    # path-variable disagreement at equal fleet time, over the same window
    t_end = min(np.nanmax(d["t_fleet_s"]) for d in data.values())
    grid = np.arange(t_end - 100.0, t_end, 0.5)
    gammas = np.array([np.interp(grid, d["t_fleet_s"], d["gamma_m"]) for d in data.values()])
    spread = gammas.max(axis=0) - gammas.min(axis=0)
    assert np.percentile(spread, 95) < 2.0, np.percentile(spread, 95)
