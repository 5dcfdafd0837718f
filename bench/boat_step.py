"""The SITL's vehicle models against ArduPilot's motorboat: step table and step cost.

    python3 bench/boat_step.py [--repeat N]

Prints, for speed 0 -> 1.5 m/s and yaw rate 0 -> 20 deg/s at 1.5 m/s
(SET_POSITION_TARGET_LOCAL_NED BODY_NED, mask 0x05C7, 10 Hz, read from
GLOBAL_POSITION_INT / ATTITUDE at 20 Hz), t10 / t90 and peak of: this SITL's
default (lag) model, its ``ardupilot_boat`` model (both through the SITL's
MAVLink surface in simulation time, :func:`sitl.steptest.step_table`), and
ArduPilot Rover 4.5.4's motorboat SITL as issue 12 measured it; then the
ardupilot_boat's error against ArduPilot, and the microseconds one 0.1 s
model step costs for each model (the in-process simulation's load).
Over UDP in wall time the same protocol is the team's step_response.py tool (kept beside this repository)
against ``mpf-sitl --vehicle-model ardupilot_boat``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import numpy as np

from sitl import model as vm
from sitl.boat import BoatConfig
from sitl.steptest import step_table

# issue 12: ArduPilot Rover 4.5.4 motorboat SITL, (t10, t90, peak) of the speed and the yaw-rate step
ARDUPILOT = ((0.36, 1.26, 1.85), (0.06, 0.25, 19.9))


def _row(name: str, speed, rate) -> str:
    return (f"{name:<28} {speed[0]:5.2f} / {speed[1]:5.2f} s, {speed[2]:4.2f} m/s   "
            f"{rate[0]:5.2f} / {rate[1]:5.2f} s, {rate[2]:5.1f} deg/s")


def _measured(cfg) -> tuple:
    s, r = step_table(cfg)
    return (s.t10_s, s.t90_s, s.peak), (r.t10_s, r.t90_s, math.degrees(r.peak))


def step_cost_us(cfg, repeat: int, n: int = 20000) -> float:
    """Best-of-``repeat`` microseconds per 0.1 s step of ``cfg`` under a turning command."""
    st = vm.VehicleState.start(2, [0.0, 0.0], 0.0)
    st = vm.step(st, cfg, 1.0, 0.2, 0.1)
    cur = np.zeros(2)
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            vm.step(st, cfg, 1.0, 0.2, 0.1, current_ned_ms=cur)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    lag, boat = _measured(vm.VehicleConfig()), _measured(BoatConfig())
    print(f"{'':<28} {'speed 0 -> 1.5 m/s: t10 / t90, peak':<38} yaw rate 0 -> 20 deg/s at 1.5 m/s")
    print(_row("ours, default (lag)", *lag))
    print(_row("ours, ardupilot_boat", *boat))
    print(_row("ArduPilot 4.5.4 motorboat", *ARDUPILOT))
    err = [f"{100 * (b - r) / r:+.0f} %" for pair_b, pair_r in zip(boat, ARDUPILOT) for b, r in zip(pair_b, pair_r)]
    print(f"{'ardupilot_boat vs ArduPilot':<28} t10 {err[0]}, t90 {err[1]}, peak {err[2]};   "
          f"t10 {err[3]}, t90 {err[4]}, peak {err[5]}")
    c_lag, c_boat = step_cost_us(vm.VehicleConfig(), a.repeat), step_cost_us(BoatConfig(), a.repeat)
    print(f"one 0.1 s model step: lag {c_lag:.1f} us, ardupilot_boat {c_boat:.1f} us ({c_boat / c_lag:.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
