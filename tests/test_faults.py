"""Three rows of the fault matrix over MAVLink loopback (bench/faults.py runs them all): the
healthy fleet, 30 % loss on every node's target link, and the target silent for 30 s. Each is
judged against the bounds of fleet/faults.py (the paper's field figures, a recovery within 60 s)."""

import math

from fleet import faults


def test_three_rows_of_the_fault_matrix_over_mavlink(tmp_path):
    rows = faults.run_matrix(faults.CI_ROWS, speedup=8.0, keep_dir=tmp_path, progress=lambda s: None)
    by = {r["row"]: r for r in rows}
    print(faults.table(rows))
    assert all(r["pass"] and r["healthy_run"] for r in rows), faults.table(rows)
    base, lossy, silent = by["baseline"], by["target loss 30 %"], by["target silent 30 s"]
    assert base["relays"] == [] and base["recovery_s"] is None
    # the faults really happened on the wire...
    assert all(0.25 < r["down"]["dropped"] / r["down"]["received"] < 0.35 for r in lossy["relays"])
    assert all(r["down"]["blacked_out"] > 60 for r in silent["relays"])
    # ...and cost what they should: nothing much for the loss, a hold and a recovery for the silence
    assert lossy["mpf_error_p95_m"] < 2 * base["mpf_error_p95_m"] + 0.2
    assert silent["mpf_error_max_during_fault_m"] > 2.0
    assert math.isfinite(silent["recovery_s"]) and silent["recovery_s"] <= faults.RECOVERY_BOUND_S
