"""Fuzz the node's and the SITL's MAVLink input: 100,000 inputs per entry point.

    python3 bench/fuzz.py [--inputs 100000] [--seed 1]

Entry points (the seeded, shorter versions are tests/test_fuzz.py):

* ``node-bytes``: random byte strings into the parser, then an engaged node;
* ``node-frames``: valid frames (pose, attitude, heartbeat, neighbour value)
  from the vehicle, the target, a neighbour or a stranger, with random bits
  flipped and random truncation;
* ``node-fields``: valid frames of every kind the node reads with random,
  extreme and NaN fields;
* ``sitl``: setpoints, attitude targets, commands and mode changes with
  random, extreme and NaN fields into the SITL vehicle.

After every input the node gets a sane own state and is polled; every setpoint
it sends must be finite and within its limits. Printed per entry point:
inputs, crashes (exceptions), unsafe setpoints, setpoints checked, what the
node rejected (ignored / invalid / refused counters, the parser's BAD_DATA),
and inputs per second.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import struct
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402  (after the path fix above)

from sitl.params import Params  # noqa: E402
from sitl.rover import GUIDED, RoverVehicle, StartPose  # noqa: E402
from tests.nodeloop import ORIGIN, Loop  # noqa: E402

EXTREME = [0.0, -0.0, 1e38, -1e38, float("nan"), float("inf"), float("-inf"), 1e-45, 3.4e38]
SOURCES = [(1, 1), (100, 1), (2, 191), (7, 1), (1, 190)]


def rfloat(rng):
    if rng.random() < 0.3:
        return rng.choice(EXTREME)
    return struct.unpack("<f", rng.getrandbits(32).to_bytes(4, "little"))[0]


class NodeTarget:
    """An engaged node, its parser, and the checks after each input."""

    def __init__(self):
        lp = Loop()
        lp.engage_by_operator()
        lp.run(60.0)
        self.node, self.t = lp.node, lp.t
        self.lim = self.node.controller.config.limits
        self.vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.dec = M.MAVLink(None)
        self.bad_data = self.checked = self.unsafe = 0

    def feed(self, data: bytes) -> None:
        parser = M.MAVLink(None)
        parser.robust_parsing = True
        self.t += 0.1
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                self.node.handle(msg, self.t)
        self.node.poll(self.t)
        self._check()
        t = self.t + 0.05
        for m in (M.MAVLink_heartbeat_message(11, 3, 129, GUIDED, 4, 3),
                  M.MAVLink_attitude_message(int(t * 1000), 0.0, 0.0, 0.3, 0.0, 0.0, 0.05),
                  M.MAVLink_global_position_int_message(int(t * 1000), 411852000, -87050000, 0, 0, 50, 20, 0, 1700)):
            self.node.handle(self.dec.decode(bytearray(m.pack(self.vehicle))), t)
        self.node.poll(self.t + 0.09)
        self._check()

    def _check(self):
        for m in self.node.pop_outgoing():
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.checked += 1
                ok = (math.isfinite(m.vx) and math.isfinite(m.yaw_rate)
                      and self.lim.speed_min_ms - 1e-6 <= m.vx <= self.lim.speed_max_ms + 1e-6
                      and abs(m.yaw_rate) <= self.lim.rate_max_rads + 1e-6)
                self.unsafe += not ok

    def rejected(self) -> dict:
        s = self.node.stats
        return {"bad_data": self.bad_data, "ignored": s.ignored, "invalid_telemetry": s.invalid_telemetry,
                "target_rejected": s.target_rejected, "neighbour_rejected": s.neighbour_rejected,
                "setpoints_refused": s.setpoints_refused}


def node_bytes(rng, tgt):
    tgt.feed(rng.getrandbits(8 * (n := rng.randrange(1, 400))).to_bytes(n, "little"))


def _frame(rng, kind, src):
    mav = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    f = [rfloat(rng) for _ in range(12)]
    a, b = rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31)
    c, d = rng.randrange(2**16), rng.randrange(2**32)
    msg = {
        "gpi": lambda: M.MAVLink_global_position_int_message(d, a, b, a, b, c - 2**15, c - 2**15, 0, c),
        "att": lambda: M.MAVLink_attitude_message(d, *f[:6]),
        "hb": lambda: M.MAVLink_heartbeat_message(c % 40, c % 20, c % 256, d, c % 9, 3),
        "ack": lambda: M.MAVLink_command_ack_message(c, c % 10),
        "time": lambda: M.MAVLink_system_time_message(d * 1000 + abs(a), d),
        "dbg": lambda: M.MAVLink_debug_vect_message(b"mpf_gamma", d * 1000, f[0], f[1], f[2]),
        "ft": lambda: M.MAVLink_follow_target_message(d, c % 16, a, b, f[0], f[1:4], f[4:7], f[7:11], f[1:4],
                                                     f[4:7], 0),
        "origin": lambda: M.MAVLink_gps_global_origin_message(a, b, a),
    }[kind]()
    return msg.pack(mav)


KINDS = ("gpi", "att", "hb", "ack", "time", "dbg", "ft", "origin")


def node_frames(rng, tgt):
    frame = bytearray(_frame(rng, rng.choice(KINDS), rng.choice(SOURCES)))
    for _ in range(rng.randrange(0, 6)):
        frame[rng.randrange(len(frame))] ^= rng.randrange(1, 256)
    if rng.random() < 0.3:
        frame = frame[:rng.randrange(1, len(frame) + 1)]
    tgt.feed(bytes(frame))


def node_fields(rng, tgt):
    tgt.feed(_frame(rng, rng.choice(KINDS), rng.choice(SOURCES)))


class SitlTarget:
    def __init__(self):
        self.v = None
        self.unsafe = self.checked = 0
        self.dec = M.MAVLink(None)
        self.gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.fresh()

    def fresh(self):
        self.v = RoverVehicle(sysid=1, home=ORIGIN, start=StartPose(0.0, 0.0, 0.0), params=Params())
        self.v.set_mode(GUIDED)
        self.v.armed = True
        self.v.advance(5.0)

    def rejected(self) -> dict:
        return {}


def sitl(rng, tgt):
    if rng.random() < 0.01:
        tgt.fresh()
    v = tgt.v
    f = [rfloat(rng) for _ in range(11)]
    mask, frame, cmd = rng.randrange(2**16), rng.randrange(31), rng.randrange(2**16)
    kind = rng.randrange(4)
    if kind == 0:
        msg = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *f[:11])
    elif kind == 1:
        msg = M.MAVLink_set_attitude_target_message(0, 1, 1, mask % 256, f[:4], f[4], f[5], f[6], f[7])
    elif kind == 2:
        msg = M.MAVLink_command_long_message(1, 1, cmd, 0, *f[:7])
    else:
        msg = M.MAVLink_set_mode_message(1, mask % 256, cmd)
    v.handle(tgt.dec.decode(bytearray(msg.pack(tgt.gcs))), v.t)
    v.advance(v.t + 0.1)
    v.pop_outgoing()
    st = v.state
    tgt.checked += 1
    if not (all(math.isfinite(x) for x in st.pos_ned_m) and 0.0 <= st.speed_ms <= v.vehicle.speed_max_ms + 1e-9):
        tgt.unsafe += 1


ENTRY_POINTS = {"node-bytes": (node_bytes, NodeTarget), "node-frames": (node_frames, NodeTarget),
                "node-fields": (node_fields, NodeTarget), "sitl": (sitl, SitlTarget)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--inputs", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    print(f"{'entry point':12s} {'inputs':>8s} {'crashes':>7s} {'unsafe':>6s} {'checked':>8s} {'inputs/s':>9s}  "
          f"rejected and counted")
    total_crashes = total_unsafe = 0
    for name, (fn, make) in ENTRY_POINTS.items():
        rng, tgt, crashes = random.Random(args.seed), make(), 0
        t0 = time.perf_counter()
        for _ in range(args.inputs):
            try:
                fn(rng, tgt)
            except Exception:
                crashes += 1
                if crashes <= 3:
                    traceback.print_exc()
        rate = args.inputs / (time.perf_counter() - t0)
        rej = ", ".join(f"{k} {v}" for k, v in tgt.rejected().items())
        print(f"{name:12s} {args.inputs:8d} {crashes:7d} {tgt.unsafe:6d} {tgt.checked:8d} {rate:9.0f}  {rej}",
              flush=True)
        total_crashes += crashes
        total_unsafe += tgt.unsafe
    print(f"\n{'PASS' if total_crashes == total_unsafe == 0 else 'FAIL'}: {total_crashes} crashes, "
          f"{total_unsafe} unsafe setpoints or states")
    return 0 if total_crashes == total_unsafe == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
