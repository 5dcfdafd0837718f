"""The paper's fleet as separate hosts: each vehicle (SITL autopilot + node) in its own network
namespace, the target in another, a MAVLink router on a shore namespace, one bridge as the radio
network (fleet/netns.py). It must reach the same formation as the loopback fleet
(tests/test_loopback_fleet.py: MPF error p95 < 0.6 m, path-variable spread p95 < 2 m), here judged
on the true error from the SITLs' own truth logs."""

import csv
import math
import os
import subprocess

import pytest

from fleet import faults
from fleet.netns import run_netns, unavailable
from fleet.report import load_run
from fleet.scenario import load_scenario

WHY = unavailable()


@pytest.mark.skipif(WHY is not None, reason=f"no network namespaces here: {WHY}")
def test_the_fleet_across_network_namespaces_reaches_the_loopback_formation(tmp_path):
    before = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())
    scn = load_scenario("paper-dob3").with_overrides(duration_s=240.0)
    # On the wall clock, eight processes across the hosts, at real time: a SITL loop turn is late when
    # it comes more than a 10 Hz period of simulated time after the last, so at 1x a turn may wait
    # 100 ms for a core before it counts. 2x (50 ms) fell behind, the SITL late for 2 % of the time,
    # with a CPU hog and other multi-process runs beside the suite, 3x and 4x likewise beside a loopback
    # test or a fault matrix. A run that falls behind is unhealthy and says so.
    rec = run_netns(scn, tmp_path, speedup=1.0, duration_s=240.0)
    assert rec["healthy"], rec["problems"]
    assert set(rec["exit_codes"].values()) == {0}
    verdict = faults.judge(load_run(tmp_path), faults.Row("netns"))
    assert verdict["mpf_error_p95_m"] < 0.6 and verdict["gamma_disagreement_p95_m"] < 2.0, verdict
    for vid in rec["vehicles"]:
        rows = list(csv.DictReader(open(tmp_path / f"node{vid}.csv")))
        late = [r for r in rows if float(r["t_s"]) > 150.0]
        # both neighbours heard through the router on the shore host, the target across the radio
        assert late and all(r["neighbours"] == "2" for r in late)
        assert all(math.isfinite(float(r["target_n_m"])) for r in late)      # the CSV writes "nan" when there is none
    # nothing left behind: this run's namespaces, and (with them) its veth legs and bridge (named by
    # this process's id, fleet.netns.Topology: another run's, beside this one, may come and go)
    tag = f"mpf{os.getpid() % 10000}"
    after = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    assert {n for n in after if n.startswith(tag)} <= before
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    assert f"mpfbr{os.getpid() % 10000}:" not in links and f"mpfbr{os.getpid() % 10000}@" not in links
