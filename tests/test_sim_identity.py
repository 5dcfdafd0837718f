"""The in-process simulation gives the same numbers as before it was made faster (issue 13, part 1).

``tests/data/sim_identity_reference.json`` holds, for seeded, shortened runs of built-in
scenarios, every metric of :func:`fleet.metrics.compute_metrics` and a digest of every trace
array (sum, sum of squares and samples every 250 control steps), plus the run's counters,
recorded from the code *before* the speed-up (commit 694eeb8; paper-dob3-sea from e8c5f24,
the same simulation code with the sea scenarios' nodes told their navigation latency; all of it
regenerated once since, below). This test re-runs them and
compares every number to 1e-9 relative, with an absolute floor of 1e-12 for numbers that are
about zero (a sum of signed values can cancel to rounding level). Integers (counters, setpoint
counts) must be equal.

The runs cover the nominal law (paper-exp1), the observer law with the IMM (paper-dob3), a
manoeuvring target (survey-zigzag, which wakes the IMM's onset and manoeuvre models), a target
that reports its velocity and rate (survey-zigzag-reported: the estimator's general measurement
path), a sea with own-navigation noise (paper-dob3-sea) and five vehicles on a ring graph with
10 % loss of fixes and neighbour messages (ring5-strong-current: the vehicles' estimators,
which share their work while their fixes coincide, part as fixes are lost).

No metric needed loosening. The controllers, observers, estimators and vehicle models give the
same numbers bit for bit (the same floating-point operations in the same order; a cached matrix
was the one computed for the same exact ``dt``). One recorded quantity differs in its last bits:
the MPF error against the *true* target (``trace.mpf_error_m`` and the ``mpf_error_*`` metrics),
which the simulation now computes in the float form of (5) (``law.planar_mpf_error``) instead of
2 x 2 numpy products, whose BLAS kernels fuse multiply-adds. It feeds nothing back, so the
difference stays at rounding level: at most 2e-13 relative over these runs.

The reference was regenerated once since, on purpose: the observer's discretisation went from a
6 x 6 matrix exponential (cached per step length, which a node never repeats) to its closed form
(``mpf_outer.observer.SecondOrderAxis``), whose matrices differ from the exponential's by at most
5e-14 relative on these runs' steps. That rounding-level change moved the paper scenarios'
metrics by at most 2e-10 relative (traces 2e-7), survey-zigzag's by 2e-12, ring5-strong-current's
by 1e-7 (traces 2e-5) and paper-dob3-sea's by up to 7.5e-4 (a closest approach; its p95s 8e-6):
in a sea whose waves keep the vehicles at their limits, a yaw-rate sample that rounds the other
way takes a limit a step earlier, and single trace samples then differ outright (the sea's
statistics are stable to 1e-3, its trajectories are not to the bit). paper-exp1, without an
observer, did not move.

Regenerate the reference only from code whose numbers are known good::

    PYTHONPATH=. python3 tests/test_sim_identity.py --write
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

from fleet.metrics import compute_metrics  # noqa: E402
from fleet.scenario import load_scenario  # noqa: E402
from fleet.sim import simulate  # noqa: E402

REFERENCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "sim_identity_reference.json")
RUNS = {  # name: (seed, duration_s); 300 s holds a zig-zag turn and 200 s after the 100 s transient
    "paper-exp1": (1, 300.0),
    "paper-dob3": (2, 300.0),
    "survey-zigzag": (1, 300.0),
    "survey-zigzag-reported": (3, 300.0),
    "paper-dob3-sea": (1, 300.0),
    "ring5-strong-current": (2, 200.0),
}
REL = 1e-9
ABS = 1e-12
SAMPLE_EVERY = 250


def _digest(value) -> dict:
    a = np.asarray(value, dtype=float)
    return {
        "sum": float(np.nansum(a)),
        "sum_sq": float(np.nansum(a * a)),
        "nan_count": int(np.isnan(a).sum()),
        "samples": [None if math.isnan(x) else x for x in a[::SAMPLE_EVERY].reshape(-1).tolist()],
    }


def run_record(name: str) -> dict:
    """Metrics, counters and trace digests of one reference run."""
    seed, duration = RUNS[name]
    res = simulate(load_scenario(name).with_overrides(seed=seed, duration_s=duration))
    metrics = compute_metrics(res)
    metrics.pop("wall_s")
    trace = {k: _digest(v) for k, v in vars(res.trace).items()}
    return {"metrics": metrics, "counters": res.counters, "trace": trace}


def _compare(a, b, path: str, errors: list) -> None:
    if isinstance(b, dict):
        if not isinstance(a, dict) or set(a) != set(b):
            errors.append(f"{path}: keys {sorted(a) if isinstance(a, dict) else a!r} != {sorted(b)}")
            return
        for k in b:
            _compare(a[k], b[k], f"{path}.{k}", errors)
    elif isinstance(b, list):
        if not isinstance(a, list) or len(a) != len(b):
            errors.append(f"{path}: {a!r} != {b!r}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{path}[{i}]", errors)
    elif isinstance(b, bool) or isinstance(b, int) or isinstance(b, str) or b is None:
        if a != b:
            errors.append(f"{path}: {a!r} != {b!r} (must be equal)")
    else:
        x, y = float(a), float(b)
        if math.isnan(y):
            if not math.isnan(x):
                errors.append(f"{path}: {x!r} != nan")
        elif not abs(x - y) <= max(REL * abs(y), ABS):
            errors.append(f"{path}: {x!r} != {y!r} (rel {abs(x - y) / max(abs(y), 1e-300):.2e})")


@pytest.fixture(scope="module")
def reference() -> dict:
    with open(REFERENCE) as fh:
        return json.load(fh)


@pytest.mark.parametrize("name", sorted(RUNS))
def test_run_matches_the_reference(name, reference):
    assert reference[name]["run"] == list(RUNS[name])
    now = json.loads(json.dumps(run_record(name)))  # the same JSON round trip as the reference
    errors: list = []
    _compare(now, reference[name]["record"], name, errors)
    assert not errors, f"{len(errors)} numbers differ:\n" + "\n".join(errors[:30])


def test_a_batch_of_seeds_is_the_runs_one_by_one():
    """fleet.sim.simulate_seeds (bench/step.py's batch figure) on a pool of two processes."""
    from fleet.sim import simulate_seeds

    sc = load_scenario("paper-dob3").with_overrides(duration_s=40.0)
    batch = simulate_seeds(sc, [3, 4], workers=2)
    for seed, res in zip([3, 4], batch):
        alone = simulate(sc.with_overrides(seed=seed))
        assert res.scenario.seed == seed
        for k, v in vars(alone.trace).items():
            np.testing.assert_array_equal(getattr(res.trace, k), v, err_msg=k)
        assert res.counters == alone.counters and res.setpoints == alone.setpoints


def test_the_comparison_catches_a_change():
    errors: list = []
    _compare({"x": 1.0 + 1e-8, "n": 3}, {"x": 1.0, "n": 3}, "r", errors)
    _compare({"x": 1.0 + 1e-10, "z": 1e-13, "n": 3}, {"x": 1.0, "z": 0.0, "n": 3}, "s", errors)
    _compare({"n": 4}, {"n": 3}, "t", errors)
    assert [e.split(":")[0] for e in errors] == ["r.x", "t.n"]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit(__doc__)
    out = {name: {"run": list(RUNS[name]), "record": json.loads(json.dumps(run_record(name)))} for name in sorted(RUNS)}
    with open(REFERENCE, "w") as fh:
        json.dump(out, fh, indent=1, sort_keys=True)
    print(f"written {REFERENCE}")
