"""``mpf-outer``: run one vehicle's node over a MAVLink connection.

    mpf-outer run --connect udpout:127.0.0.1:5760 --sysid 1 --target-sysid 100
                  --origin LAT,LON,ALT [--radius 25] [--phase-deg 0] [--law observer]
                  [--auto-engage] [--speedup X] [--duration S] [--key PASSPHRASE]

The connection string is pymavlink's (``udpin:``, ``udpout:``, ``tcp:``, a
serial device with ``--baud``). One thread owns the connection: it reads,
feeds the node (:class:`mpf_outer.node.NodeCore`), and writes what the node
asks for, so pymavlink's non-thread-safe ``send`` is only ever called there.

Clock: monotonic time times ``--speedup`` (give the SITL's speed-up so the
node runs in simulation time); 1 on hardware. This is the first cut of the
node's shell (issue 4): the fleet file, failsafes beyond the engage logic,
logs and the operator view come next.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time

from .errors import MpfError


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what}: expected {n} finite numbers, got {text!r}")
    return vals


CSV_FIELDS = ("t_s", "state", "mode", "speed_cmd_ms", "yaw_rate_cmd_rads", "law_speed_ms", "law_yaw_rate_rads",
              "e_x_m", "e_y_m", "gamma_m", "gamma_dot_ms", "v_r_ms", "g_e_ms", "g_w_ms",
              "d_v_hat_n_ms", "d_v_hat_e_ms", "d_w_hat_rads", "saturated")


class TlogWriter:
    """A MAVLink .tlog: each frame after its 8-byte big-endian Unix time in microseconds (as MAVProxy writes)."""

    def __init__(self, path: str):
        self._fh = open(path, "wb")

    def write(self, frame: bytes) -> None:
        self._fh.write(int(time.time() * 1e6).to_bytes(8, "big") + bytes(frame))

    def close(self) -> None:
        self._fh.close()


def _csv_row(t: float, node) -> list:
    sp = node.last_setpoint
    e = sp.e_body_m or (float("nan"),) * 2
    d_v = sp.d_v_hat_ned_ms or (float("nan"),) * 2
    d_w = sp.d_w_hat_rads or (float("nan"),)
    return [f"{t:.3f}", node.state, sp.mode, sp.speed_ms, sp.yaw_rate_rads, sp.law_speed_ms,
            (sp.law_rates_rads or (float("nan"),))[-1], e[0], e[1], sp.gamma, sp.gamma_dot, sp.v_r, sp.g_e,
            sp.g_w, d_v[0], d_v[1], d_w[-1], int(sp.saturated)]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpf-outer", description="CMPF outer loop for one vehicle over MAVLink")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the node")
    r.add_argument("--connect", required=True, help="pymavlink connection string, e.g. udpout:127.0.0.1:5760")
    r.add_argument("--baud", type=int, default=57600)
    r.add_argument("--sysid", type=int, required=True, help="the vehicle's system id")
    r.add_argument("--target-sysid", type=int, required=True)
    r.add_argument("--origin", type=lambda s: _floats(s, 3, "--origin"), required=True, metavar="LAT,LON,ALT")
    r.add_argument("--radius", type=float, default=25.0, help="circle radius around the target, m")
    r.add_argument("--phase-deg", type=float, default=0.0)
    r.add_argument("--law", choices=("nominal", "sliding", "observer"), default="observer")
    r.add_argument("--auto-engage", action="store_true", help="set GUIDED and arm (default: wait for an operator)")
    r.add_argument("--speedup", type=float, default=1.0, help="the SITL's speed-up (node clock), 1 on hardware")
    r.add_argument("--duration", type=float, default=None, help="stop after S seconds of node time")
    r.add_argument("--key", default=None, help="MAVLink 2 signing passphrase")
    r.add_argument("--log-dir", default=None, metavar="DIR",
                   help="write DIR/node<sysid>.tlog (everything sent and received) and DIR/node<sysid>.csv")
    r.add_argument("--target-connect", default=None,
                   help="a second connection for the target's messages (default: the vehicle's)")
    return p


def run(args) -> int:
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    from .config import ControllerConfig
    from .controller import CmpfController
    from .estimator import TargetEstimator
    from .node import NODE_COMPID, NodeConfig, NodeCore
    from .paths import Circle

    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        raise MpfError("--speedup: must be a positive number")
    rho, obs = {"nominal": (0.0, False), "sliding": (0.2, False), "observer": (0.2, True)}[args.law]
    ctrl = CmpfController(ControllerConfig(rho_ms=rho, observer=obs),
                          Circle(radius_m=args.radius, phase_rad=math.radians(args.phase_deg)), vehicle_id=args.sysid)
    node = NodeCore(NodeConfig(vehicle_sysid=args.sysid, target_sysid=args.target_sysid, origin=tuple(args.origin),
                               auto_engage=args.auto_engage), ctrl, TargetEstimator())
    conns = []
    for url in [args.connect] + ([args.target_connect] if args.target_connect else []):
        c = mavutil.mavlink_connection(url, baud=args.baud, source_system=args.sysid,
                                       source_component=NODE_COMPID, dialect="ardupilotmega")
        if args.key:
            import hashlib
            c.setup_signing(hashlib.sha256(args.key.encode()).digest(), sign_outgoing=True)
        conns.append(c)
    conn = conns[0]
    tlog = csv_writer = csv_fh = None
    if args.log_dir:
        import csv
        os.makedirs(args.log_dir, exist_ok=True)
        tlog = TlogWriter(os.path.join(args.log_dir, f"node{args.sysid}.tlog"))
        csv_fh = open(os.path.join(args.log_dir, f"node{args.sysid}.csv"), "w", newline="")
        csv_writer = csv.writer(csv_fh)
        csv_writer.writerow(CSV_FIELDS)
    last_logged = None
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    mono0 = time.monotonic()
    last_state = None
    try:
        while not stop:
            t = (time.monotonic() - mono0) * args.speedup
            if args.duration is not None and t >= args.duration:
                break
            for c in conns:
                while True:
                    msg = c.recv_match(blocking=False)
                    if msg is None:
                        break
                    if msg.get_type() != "BAD_DATA":
                        if tlog is not None:
                            tlog.write(msg.get_msgbuf())
                        node.handle(msg, t)
            node.poll(t)
            for m in node.pop_outgoing():
                # heartbeats on every link (a udpin peer learns us from them), the rest to the vehicle
                for c in (conns if m.get_type() == "HEARTBEAT" else conns[:1]):
                    c.mav.send(m)
                    if tlog is not None:
                        tlog.write(m.get_msgbuf())
            if csv_writer is not None and node.last_setpoint is not None and node.last_setpoint is not last_logged:
                last_logged = node.last_setpoint
                csv_writer.writerow(_csv_row(t, node))
            if node.state != last_state:
                last_state = node.state
                print(f"t={t:8.1f} s  {node.log[-1] if node.log else node.state}", flush=True)
            # wake for the next control instant (node time runs `speedup` times faster than the wall)
            time.sleep(min(0.005, max(0.0005, (node.next_due - t) / args.speedup)))
    finally:
        if node.state == "engaged":     # one zero setpoint on the way out
            from . import mavlink_adapter as ma
            zero = ma.rover_setpoint(0.0, 0.0, int(t * 1000), args.sysid)
            conn.mav.send(zero)
            if tlog is not None:
                tlog.write(zero.get_msgbuf())
            print("stopping: sent one zero setpoint", flush=True)
        for c in conns:
            c.close()
    recent = [e for tt, e in node.errors if tt >= t - 100.0]
    err = f"{max(recent):.2f} m" if recent else "n/a"
    print(f"setpoints sent {node.stats.setpoints_sent}, refused {node.stats.setpoints_refused}, "
          f"target fixes {node.stats.target_fixes}, max MPF error (estimated) over the last 100 s {err}", flush=True)
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except MpfError as exc:
        print(f"mpf-outer: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
