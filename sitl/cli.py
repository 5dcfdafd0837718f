"""``mpf-sitl``: simulated ArduPilot-Rover-like vehicles (and a target) on MAVLink 2 over UDP.

    mpf-sitl [--count N] [--sysid S] [--port P] [--out HOST:PORT ...] [--speedup X]
             [--home LAT,LON,ALT,HDG] [--spacing M] [--frame boat|rover]
             [--vehicle-model lag|ardupilot_boat]
             [--target] [--target-sysid ID] [--target-port P] [--target-noise M]
             [--target-reports velocity,yaw_rate] [--n2k-interface IFACE [--n2k-channel CH]]
             [--key PASSPHRASE] [--gps-delay S] [--current SPEED,DIR_DEG] [--duration S]

Vehicle ``k`` (0-based) has system id ``S + k`` and listens on UDP port
``P + k`` (answering whoever sends to it, like ArduPilot's ``udpin``); every
vehicle also streams to each ``--out``. Connect with
``mavproxy.py --master udpout:127.0.0.1:5760`` or point QGroundControl's UDP
link at the vehicle's port. Stops cleanly on SIGINT / SIGTERM.

The vehicles and target of a fleet file (start poses, frames, models, the
target's model and fixes, the current): ``mpf-fleet sitl FLEET.toml``, which
builds them with this package's parts from the fleet file, the one schema
(``mpf-sitl --config`` is refused with that advice).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

import numpy as np
import pymap3d

from mpf_outer.cliargs import floats as _floats
from mpf_outer.cliargs import hostport as _hostport
from mpf_outer.cliargs import positive as _positive
from mpf_outer.cliargs import speedup as _speedup
from mpf_outer.cliargs import udp_port as _port
from mpf_outer import lifeline
from mpf_outer.errors import ConfigError

from .environment import ConstantCurrent, NoCurrent
from .boat import preset as _model_preset
from .params import Params
from .rover import RoverVehicle, StartPose
from .server import Endpoint, SitlServer, signing_key
from .target import CircleTarget
from .target_link import REPORTS, ReportSpec, TargetBroadcaster


def _reports(text: str) -> ReportSpec:
    try:
        return ReportSpec(tuple(r.strip() for r in text.split(",") if r.strip()))
    except ConfigError:
        raise argparse.ArgumentTypeError(f"a comma-separated list of {', '.join(REPORTS)}, "
                                         f"got {text!r}") from None


def _home(text: str):
    lat, lon, alt, hdg = _floats(text, 4, "--home")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"--home: latitude/longitude out of range in {text!r}")
    return lat, lon, alt, hdg


CONFIG_GONE = ("a SITL from a file is `mpf-fleet sitl FLEET.toml` (the fleet file is the one schema: its "
               "[[vehicles]] start, frame and vehicle_model, its [target], [target_fixes] and [environment]; "
               "ports from --port)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpf-sitl", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE.toml", help=f"gone: {CONFIG_GONE}")
    p.add_argument("--count", type=int, default=1, help="number of vehicles (default 1)")
    p.add_argument("--sysid", type=int, default=1, help="system id of the first vehicle (default 1)")
    p.add_argument("--port", type=_port, default=5760, help="UDP port of the first vehicle (default 5760)")
    p.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--out", type=_hostport, action="append", default=[], metavar="HOST:PORT",
                   help="also stream every vehicle's telemetry to HOST:PORT (repeatable)")
    p.add_argument("--speedup", type=_speedup, default=1.0,
                   help="simulation time per wall time (default 1); with --lockstep a ceiling, or 'max'")
    p.add_argument("--lockstep", action="store_true",
                   help="advance in ticks that every vehicle's node answers (mpf-outer run --lockstep; "
                        "sitl/lockstep.py); waits for a node per vehicle before the first")
    p.add_argument("--tick", type=_positive, default=0.025, metavar="S", help="lockstep tick (default 0.025 s)")
    p.add_argument("--home", type=_home, default=(41.185, -8.705, 0.0, 0.0), metavar="LAT,LON,ALT,HDG")
    p.add_argument("--spacing", type=float, default=10.0, help="metres east between vehicles (default 10)")
    p.add_argument("--frame", choices=("boat", "rover"), default="boat")
    p.add_argument("--vehicle-model", choices=("lag", "ardupilot_boat"), default="lag",
                   help="lag: the paper's LAUV-like first-order lag (default); ardupilot_boat: a 3-DOF "
                        "motorboat behind Rover's speed and turn-rate controllers, matched to ArduPilot's "
                        "motorboat SITL (sitl.boat)")
    p.add_argument("--gps-delay", type=float, default=0.0, metavar="S",
                   help="seconds from boot to GPS fix and EKF origin (setpoints are dropped before)")
    p.add_argument("--gps-noise", type=float, default=0.0, metavar="M",
                   help="1-sigma noise on reported positions (SIM_GPS_NOISE)")
    p.add_argument("--current", type=lambda s: _floats(s, 2, "--current"), metavar="SPEED,DIR_DEG",
                   help="constant current, m/s and direction it flows towards")
    p.add_argument("--key", metavar="PASSPHRASE", help="MAVLink 2 signing passphrase (SHA-256, as MAVProxy)")
    p.add_argument("--target", action="store_true", help="also run the paper's target vessel")
    p.add_argument("--target-sysid", type=int, default=100)
    p.add_argument("--target-port", type=_port, default=None, help="default: the port after the last vehicle's")
    p.add_argument("--target-period", type=_positive, default=1.0, metavar="S")
    p.add_argument("--target-noise", type=float, default=0.0, metavar="M", help="1-sigma position noise")
    p.add_argument("--target-reports", type=_reports, default=ReportSpec(), metavar="velocity,yaw_rate",
                   help="what the target reports besides its pose, with a GNSS's and a MEMS gyro's noise "
                        "(default: its pose only; sitl/target_link.py)")
    p.add_argument("--n2k-interface", metavar="IFACE",
                   help="also publish the target as NMEA 2000 PGNs on a python-can bus "
                        "(virtual, udp_multicast, socketcan)")
    p.add_argument("--n2k-channel", default=None, metavar="CH",
                   help="the bus channel (udp_multicast: 239.74.163.2; socketcan: can0)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S simulated seconds")
    return p


def build_endpoints(args) -> list[Endpoint]:
    if not 1 <= args.count <= 200:
        raise ConfigError(f"--count: must be 1..200, got {args.count}")
    if not 1 <= args.sysid or args.sysid + args.count - 1 > 250:
        raise ConfigError(f"--sysid: vehicles need ids {args.sysid}..{args.sysid + args.count - 1}, within 1..250")
    lat0, lon0, alt0, hdg = args.home
    key = signing_key(args.key) if args.key else None
    current = NoCurrent()
    if args.current:
        spd, d = args.current[0], math.radians(args.current[1])
        current = ConstantCurrent((spd * math.cos(d), spd * math.sin(d)))
    eps = []
    for k in range(args.count):
        lat, lon, alt = pymap3d.ned2geodetic(0.0, k * args.spacing, 0.0, lat0, lon0, alt0)
        params = Params({"FRAME_CLASS": 2 if args.frame == "boat" else 1, "SIM_GPS_DELAY": args.gps_delay,
                         "SIM_GPS_NOISE": args.gps_noise})
        v = RoverVehicle(sysid=args.sysid + k, home=(lat, lon, alt), start=StartPose(0.0, 0.0, math.radians(hdg)),
                         vehicle=_model_preset(args.vehicle_model), current=current, params=params,
                         rng=np.random.default_rng(args.sysid + k))
        port = 0 if args.port == 0 else args.port + k
        eps.append(Endpoint(v, v.sysid, port, args.bind, tuple(args.out), key))
    if args.target:
        tport = args.target_port if args.target_port is not None else (0 if args.port == 0 else args.port + args.count)
        tgt = TargetBroadcaster(args.target_sysid, (lat0, lon0, alt0), CircleTarget(center_ned_m=(0.0, 60.0)),
                                period_s=args.target_period, pos_noise_m=args.target_noise,
                                reports=args.target_reports)
        eps.append(Endpoint(tgt, tgt.sysid, tport, args.bind, tuple(args.out), key))
    return eps


def main(argv=None) -> int:
    lifeline.hold()                          # a launcher's child dies with it
    args = build_parser().parse_args(argv)
    if args.config:
        print(f"mpf-sitl: error: --config: {CONFIG_GONE}", file=sys.stderr)
        return 2
    try:
        endpoints, speedup = build_endpoints(args), args.speedup
        if args.lockstep:
            from .lockstep import LockstepServer
            server = LockstepServer(endpoints, dt_s=args.tick, speedup=speedup, say=lambda s: print(s, flush=True))
        elif speedup is None:
            raise ConfigError("--speedup max needs --lockstep (without it the SITL runs on the wall clock)")
        else:
            server = SitlServer(endpoints, speedup=speedup)
        server.open()
    except (ConfigError, OSError) as exc:
        print(f"mpf-sitl: error: {exc}", file=sys.stderr)
        return 2
    for ep in endpoints:
        kind = "target " if isinstance(ep.entity, TargetBroadcaster) else "vehicle"
        print(f"{kind} sysid {ep.sysid:3d} on udp {ep.bind_host}:{ep.port}", flush=True)
    signal.signal(signal.SIGINT, server.stop)
    signal.signal(signal.SIGTERM, server.stop)
    n2k = None
    target = next((ep.entity for ep in endpoints if isinstance(ep.entity, TargetBroadcaster)), None)
    if args.n2k_interface and target is not None:
        from .nmea2000 import TargetOnN2k

        try:
            n2k = TargetOnN2k(target, args.n2k_interface, args.n2k_channel)
        except Exception as exc:  # python-can raises its own error types per interface
            print(f"mpf-sitl: error: cannot open the NMEA 2000 bus: {exc}", file=sys.stderr)
            server.close()
            return 2
        print(f"target  NMEA 2000 on {n2k.url}", flush=True)
    from mpf_outer import heap
    heap.settle()                        # the vehicles are built: out of the collector's sight (mpf_outer.heap)
    try:
        if args.lockstep:
            server.run(duration_s=args.duration, on_advance=n2k)
        else:
            server.run(duration_s=args.duration, on_tick=n2k)
    finally:
        server.close()
        if n2k is not None:
            n2k.close()
            print(f"mpf-sitl: NMEA 2000: {n2k.sent} fixes sent, {n2k.errors} the bus refused", flush=True)
        st = server.status()
        if st["clock"] == "wall":
            print(f"mpf-sitl: wall clock at {st['speedup']:g}x, {st['t_sim_s']:.1f} s simulated; late ticks "
                  f"{st['late_ticks']} of {st['ticks']} (longest gap {st['max_gap_s']:.3f} s simulated)", flush=True)
        if st["clock"] == "lockstep":
            print(f"mpf-sitl: lockstep, {st['t_sim_s']:.1f} s simulated in {st['wall_s']:.1f} s wall "
                  f"({st['speedup_reached']}x); ticks that went on without a node: "
                  f"{ {k: v for k, v in st['timeouts'].items() if v} or 'none'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
