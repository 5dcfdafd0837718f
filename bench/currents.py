"""How the fleet degrades as the current grows past the rho the gains were designed for.

    python3 bench/currents.py [--speeds 0.25,0.6,1.0,1.3,1.5] [--direction 45] [--duration 360]

`paper-dob3` (rho = 0.2 m/s, vehicles at most 1.7 m/s, the target at 0.5 m/s) in-process
(fleet/memfleet.py: the nodes and the SITL on a simulated network), one constant current per row.
Prints, per current, the worst vehicle's true MPF error p95 and max after the transient, the
path-variable disagreement p95, the share of engaged time at the speed limit, and the observer's
estimate of the current against the truth. Rows run two at a time.
"""

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import numpy as np  # noqa: E402

from fleet import faults  # noqa: E402
from fleet.memfleet import MemFleet  # noqa: E402
from fleet.metrics import common_period, gamma_spread  # noqa: E402


def one(args):
    speed, direction, duration = args
    patch = {"environment": {"current": {"type": "constant", "speed_ms": speed, "direction_deg": direction}}}
    scn = faults.row_scenario(faults.Row("current", patch=patch)).with_overrides(duration_s=duration)
    fleet = MemFleet(scn)
    sat, d_hat = [], []
    limit = scn.vehicles[0].controller.limits.speed_max_ms

    def watch(_t):
        for node in fleet.nodes:
            sp = node.last_setpoint if node is not None else None
            if sp is not None and node.state == "engaged":
                sat.append(node.applied[0] >= limit - 1e-6)
                if sp.d_v_hat_ned_ms:
                    d_hat.append(math.hypot(*sp.d_v_hat_ned_ms[:2]))
    run = fleet.run(duration, on_tick=watch)
    tr = run.trace
    late = tr.t >= faults.TRANSIENT_S
    worst = np.nanmax(tr.mpf_error_m[late], axis=1)
    spread = gamma_spread(tr.gamma_m[late], common_period(run))
    return {"current_ms": speed, "err_p95_m": float(np.percentile(worst, 95)), "err_max_m": float(worst.max()),
            "gamma_p95_m": float(np.percentile(spread, 95)), "at_speed_limit": float(np.mean(sat)) if sat else 0.0,
            "observer_current_ms": float(np.median(d_hat)) if d_hat else math.nan}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="0.25,0.6,1.0,1.3,1.5")
    ap.add_argument("--direction", type=float, default=45.0)
    ap.add_argument("--duration", type=float, default=faults.DURATION_S)
    a = ap.parse_args()
    speeds = [float(s) for s in a.speeds.split(",")]
    import multiprocessing
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        rows = pool.map(one, [(s, a.direction, a.duration) for s in speeds])
    print(f"paper-dob3, rho = 0.2 m/s, current towards {a.direction:g} deg, {a.duration:g} s, "
          f"judged after {faults.TRANSIENT_S:g} s")
    print(f"{'current':>8s} {'x rho':>6s} {'err p95':>8s} {'err max':>8s} {'gamma p95':>9s} {'at v_max':>8s} "
          f"{'observer':>9s}")
    print(f"{'[m/s]':>8s} {'':>6s} {'[m]':>8s} {'[m]':>8s} {'[m]':>9s} {'':>8s} {'[m/s]':>9s}")
    for r in rows:
        print(f"{r['current_ms']:8.2f} {r['current_ms'] / 0.2:6.1f} {r['err_p95_m']:8.2f} {r['err_max_m']:8.2f} "
              f"{r['gamma_p95_m']:9.2f} {100 * r['at_speed_limit']:7.1f}% {r['observer_current_ms']:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
