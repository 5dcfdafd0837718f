"""Three rows of the fault matrix over MAVLink loopback (bench/faults.py runs them all): the
healthy fleet, 30 % loss on every node's target link, and the target silent for 30 s. Each is
judged against the bounds of fleet/faults.py (the paper's field figures, a recovery within 60 s)."""

import math

from fleet import faults


def test_three_rows_of_the_fault_matrix_over_mavlink(tmp_path):
    rows = faults.run_matrix(faults.CI_ROWS, speedup=None, keep_dir=tmp_path, progress=lambda s: None)
    by = {r["row"]: r for r in rows}
    print(faults.table(rows))
    assert all(r["pass"] and r["healthy_run"] for r in rows), faults.table(rows)
    assert all(r["clock"] == "lockstep" for r in rows)
    base, lossy, silent = by["baseline"], by["target loss 30 %"], by["target silent 30 s"]
    # the healthy fleet's links carry paper-dob3's own 0.1 s delays (fleet.loopback.scenario_links), no loss
    assert sorted(r["link"] for r in base["relays"]) == ["mesh"] * 3 + ["target"] * 3 and base["recovery_s"] is None
    assert all(r["down"]["dropped"] == r["down"]["blacked_out"] == 0 for r in base["relays"])
    # the faults really happened on the wire, on the target's links and on those only...
    for row, faulty in ((lossy, lambda r: 0.25 < r["down"]["dropped"] / r["down"]["received"] < 0.35),
                        (silent, lambda r: r["down"]["blacked_out"] > 60)):
        assert all(faulty(r) == (r["link"] == "target") for r in row["relays"]), row["relays"]
    # ...and cost what they should: nothing much for the loss, a hold and a recovery for the silence
    assert lossy["mpf_error_p95_m"] < 2 * base["mpf_error_p95_m"] + 0.2
    assert silent["mpf_error_max_during_fault_m"] > 2.0
    assert math.isfinite(silent["recovery_s"]) and silent["recovery_s"] <= faults.RECOVERY_BOUND_S


def test_the_whole_matrix_in_process():
    """Every row of the matrix (the MAVLink one's nodes, SITL and faults, on a simulated network)."""
    rows = faults.run_matrix_in_process(workers=2, progress=lambda s: None)
    print(faults.table(rows))
    assert len(rows) == len(faults.matrix()) and all(r["pass"] for r in rows), faults.table(rows)
    by = {r["row"]: r for r in rows}
    base = by["baseline"]

    def said(row, vid, text, after=faults.FAULT_AT_S):
        return any(f"[{vid}] " in line and text in line and float(line[2:line.index(" s ")]) >= after
                   for line in by[row]["node_log"])

    # the faults happened...
    for p in (0.1, 0.3, 0.5):
        for name, kind in (("target", "target"), ("neighbour", "mesh"), ("autopilot link", "vehicle")):
            links = by[f"{name} loss {int(p * 100)} %"]["links"]
            assert sum(key.startswith(kind) for key in links) == 3
            for key, st in links.items():       # (the others: paper-dob3's own 0.1 s delays, which lose nothing)
                lost = st["down"]["dropped"] / st["down"]["received"]
                assert abs(lost - p) < 0.05 if key.startswith(kind) else lost == 0.0, (key, st)
    silent = by["target silent 30 s"]["links"]
    assert all(st["down"]["blacked_out"] > 60 for key, st in silent.items() if key.startswith("target"))
    # ...and the node did what the README says it does
    assert said("target silent 30 s", 1, "target silent: hold") and said("target silent 30 s", 1, "target back")
    assert said("neighbour 2 silent 60 s", 1, "neighbour 2 silent") and said("neighbour 2 silent 60 s", 1,
                                                                             "neighbour 2 heard")
    assert said("node 2 killed and restarted 10 s later", 2, "joined the formation")
    assert said("autopilot of vehicle 2 reboots", 2, "autopilot restarted")
    assert said("autopilot of vehicle 2 reboots", 2, "engaged", after=faults.FAULT_AT_S + 3.0)
    hold = "operator: vehicle 2 in HOLD for 30 s then GUIDED"
    assert said(hold, 2, "operator has the vehicle") and said(hold, 2, "engaged", after=faults.FAULT_AT_S + 30.0)
    # an outlier costs nothing (the estimator's gate), the compensated delay and 5 x rho little
    assert by["target fix 50 m off once (outlier)"]["mpf_error_p95_m"] < base["mpf_error_p95_m"] + 0.1
    assert by["200 ms delay + 50 ms jitter on all links"]["mpf_error_p95_m"] < 1.0
    assert by["current 1.0 m/s (5 x rho)"]["mpf_error_p95_m"] < 1.0
