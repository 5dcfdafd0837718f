"""``mpf-outer``: run one vehicle's node over MAVLink.

    mpf-outer run --fleet FLEET.toml --vehicle ID [--connect URL] [--target-connect URL] [--mesh URL]
    mpf-outer run --connect URL --sysid 1 --target-sysid 100 --origin LAT,LON,ALT
                  [--radius 25] [--phase-deg 0] [--law observer]
    common:       [--profile auto] [--auto-engage] [--speedup X | --lockstep] [--duration S] [--key PASSPHRASE]
                  [--log-dir DIR] [--dry-run] [--baud 57600]

The first form is the node of one vehicle of a fleet file (the schema of
``mpf_outer/fleetfile.py``: its path, gains, neighbours, target and failsafes); the
second builds a one-vehicle fleet from the flags. Connection strings are
pymavlink's (``udpin:``, ``udpout:``, ``tcp:``, a serial device with ``--baud``).
Links, each owned by the one thread that reads and writes them all:

* the vehicle's (``--connect`` or ``vehicles[k].connection``): telemetry in,
  setpoints and commands out;
* the target's (``--target-connect`` or ``target.connection``), when it is
  not on the vehicle's link;
* the mesh (``--mesh`` or ``communication.connection``): the link the nodes
  share, e.g. a mavlink-router endpoint; neighbour path variables go out on it
  (else on the vehicle's link, which an autopilot forwards) and other vehicles'
  positions come in for the separation failsafe.

Clock: monotonic time times ``--speedup`` (give the SITL's speed-up so the
node runs in simulation time); 1 on hardware. With ``--lockstep`` the node has
no clock of its own: it steps on each tick of a lockstep SITL's clock and
answers it (``mpf_outer/lockstep.py``), so a slow machine makes the run slower,
never different.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import select
import signal
import sys
import time

from . import datagrams, heap, lifeline, lockstep
from .cliargs import floats as _floats
from .cliargs import positive as _positive
from .errors import ConfigError, MpfError

GLOBAL_POSITION_INT_ID = 33                  # MAVLINK_MSG_ID_GLOBAL_POSITION_INT: an own pose, a control step

CSV_FIELDS = ("t_s", "t_fleet_s", "state", "mode", "speed_cmd_ms", "yaw_rate_cmd_rads", "law_speed_ms", "law_yaw_rate_rads",
              "e_x_m", "e_y_m", "gamma_m", "gamma_dot_ms", "v_r_ms", "g_e_ms", "g_w_ms",
              "d_v_hat_n_ms", "d_v_hat_e_ms", "d_w_hat_rads", "saturated", "pos_n_m", "pos_e_m",
              "heading_unwrapped_rad", "target_n_m", "target_e_m", "target_yaw_rad", "target_vn_ms",
              "target_ve_ms", "target_yaw_rate_rads", "neighbours", "separation")


class TlogWriter:
    """A MAVLink .tlog: each frame after its 8-byte big-endian Unix time in microseconds (as MAVProxy writes)."""

    def __init__(self, path: str):
        self._fh = open(path, "ab")         # a restarted node carries on its log

    def write(self, frame: bytes) -> None:
        self._fh.write(int(time.time() * 1e6).to_bytes(8, "big") + bytes(frame))

    def close(self) -> None:
        self._fh.close()


def _csv_row(t: float, node) -> list:
    nan = float("nan")
    sp = node.last_setpoint
    e = sp.e_body_m or (nan,) * 2
    d_v = sp.d_v_hat_ned_ms or (nan,) * 2
    d_w = sp.d_w_hat_rads or (nan,)
    pos = node.pose.pos_ned_m if node.pose is not None else (nan, nan)
    est = node.estimator.estimate(t)
    tgt = (nan,) * 6 if est is None else (*est.pos_ned_m[:2], est.yaw_rad, *est.vel_ned_ms[:2], est.yaw_rate_rads)
    speed, rate = node.applied
    offset = node.fleet_offset_s
    t_fleet = f"{t - offset:.3f}" if offset is not None else ""
    return [f"{t:.3f}", t_fleet, node.state, sp.mode, speed, rate, sp.law_speed_ms,
            (sp.law_rates_rads or (nan,))[-1], e[0], e[1], sp.gamma, sp.gamma_dot, sp.v_r, sp.g_e,
            sp.g_w, d_v[0], d_v[1], d_w[-1], int(sp.saturated), pos[0], pos[1], node.heading_unwrapped_rad,
            *tgt, len(node.controller.neighbours.estimates(t)), int(node.separation.active)]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpf-outer", description="CMPF outer loop for one vehicle over MAVLink")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the node of one vehicle", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    f = r.add_argument_group("from a fleet file")
    f.add_argument("--fleet", metavar="FLEET.toml", help="a fleet file or built-in scenario (see mpf-fleet scenarios)")
    f.add_argument("--vehicle", metavar="ID", help="the vehicle's id in the fleet file (its system id); "
                                                   "ID,ID,... or 'all' runs several nodes in this one process")
    s = r.add_argument_group("without a fleet file")
    s.add_argument("--sysid", type=int, help="the vehicle's system id")
    s.add_argument("--target-sysid", type=int, default=100)
    s.add_argument("--origin", type=lambda x: _floats(x, 3, "--origin"), metavar="LAT,LON,ALT",
                   help="the fleet's geodetic origin")
    s.add_argument("--radius", type=_positive, default=25.0, help="circle radius around the target, m")
    s.add_argument("--phase-deg", type=float, default=0.0)
    s.add_argument("--law", choices=("nominal", "sliding", "observer"), default="observer")
    r.add_argument("--connect", help="the vehicle's link (pymavlink string, e.g. udpout:127.0.0.1:5760)")
    r.add_argument("--target-connect", default=None, help="a link for the target's messages (default: vehicle's)")
    r.add_argument("--mesh", default=None, help="the nodes' shared link (neighbour messages, other vehicles)")
    r.add_argument("--baud", type=int, default=57600)
    r.add_argument("--profile", default=None, help="auto (from the heartbeat), ardupilot_rover, ardusub, px4_rover")
    r.add_argument("--auto-engage", action="store_true", help="set GUIDED and arm (default: wait for an operator)")
    r.add_argument("--speedup", type=_positive, default=1.0, help="the SITL's speed-up (node clock), 1 on hardware")
    r.add_argument("--lockstep", action="store_true",
                   help="take the node's time from a lockstep SITL's clock (mpf-sitl --lockstep; mpf_outer/lockstep.py)")
    r.add_argument("--duration", type=_positive, default=None, help="stop after S seconds of node time")
    r.add_argument("--key", default=None, help="MAVLink 2 signing passphrase (its SHA-256 is the key)")
    r.add_argument("--log-dir", default=None, metavar="DIR",
                   help="write DIR/node<id>.tlog (everything sent and received) and DIR/node<id>.csv")
    r.add_argument("--dry-run", action="store_true",
                   help="connect and print what would be sent, sending only the node's HEARTBEAT")
    return p


def _scenario(args):
    """The fleet file's nodes' part, or a one-vehicle fleet built from the flags (one schema either way)."""
    from .fleetfile import fleet_nodes_from_dict, load_fleet_nodes

    if args.fleet:
        if args.sysid is not None or args.origin is not None:
            raise ConfigError("--sysid / --origin come from the fleet file with --fleet")
        return load_fleet_nodes(args.fleet), None
    if args.sysid is None or args.origin is None or args.connect is None:
        raise ConfigError("give --fleet FLEET.toml --vehicle ID, or --connect, --sysid and --origin")
    rho, obs = {"nominal": (0.0, False), "sliding": (0.2, False), "observer": (0.2, True)}[args.law]
    lat, lon, alt = args.origin
    d = {"name": f"vehicle-{args.sysid}", "origin": {"lat_deg": lat, "lon_deg": lon, "alt_m": alt},
         "target": {"type": "external", "sysid": args.target_sysid},
         "controller": {"rho_ms": rho, "observer": obs},
         "vehicles": [{"id": args.sysid, "connection": args.connect,
                       "path": {"type": "circle", "radius_m": args.radius, "phase_deg": args.phase_deg}}]}
    return fleet_nodes_from_dict(d), args.sysid


class Link:
    """One pymavlink connection and its role; only the node's loop thread touches it.

    A UDP link (``udpin:``, ``udpout:``) is read datagram by datagram here rather than through
    pymavlink's ``recv_match``: each datagram is split into frames by their headers
    (:mod:`mpf_outer.datagrams`) and only the frames ``wants(sysid, compid, msgid)`` accepts are
    decoded (by pymavlink, with its CRC and signing checks); the others are counted in ``filtered``
    and dropped undecoded. Serial and TCP links, streams rather than datagrams, go through
    ``recv_match`` as before and are not filtered.

    ``tap`` (the tlog) gets the bytes of every frame the link takes, in the order they came: those
    decoded as pymavlink checked them, those filtered as they arrived (their CRC unchecked, so a
    corrupt one is in the log as it was on the wire; a reader counts it as bad data). Bad data
    and the lockstep clock (component ``LOCKSTEP_COMPID``, the SITL's, not the vehicle's) are not.
    """

    wants = None                             # (sysid, compid, msgid) -> bool: the frames worth decoding; None: all
    tap = None                               # the bytes of every frame taken, in order (the tlog), or None
    filtered = 0                             # frames dropped undecoded: nothing the node would act on
    _udp = False
    MAX_PER_READ = 500                       # then the loop gets a turn (a flood cannot starve it)
    MAX_BYTES_PER_READ = 65536               # ...or once this much is read: a datagram that is not whole
                                             # frames costs pymavlink's parser ~0.6 ms a kilobyte

    def __init__(self, role: str, url: str, args, sysid: int, compid: int):
        from pymavlink import mavutil

        self.role, self.url = role, url
        try:
            self.conn = mavutil.mavlink_connection(url, baud=args.baud, source_system=sysid,
                                                   source_component=compid, dialect="ardupilotmega")
        except Exception as exc:             # pymavlink raises bare OSErrors / serial errors
            raise MpfError(f"{role} link {url!r}: {exc}") from None
        if args.key:
            import hashlib
            self.conn.setup_signing(hashlib.sha256(args.key.encode()).digest(), sign_outgoing=True)
        self._keyed = bool(args.key)
        self._udp = isinstance(self.conn, mavutil.mavudp)
        self.bad = 0                         # BAD_DATA: corrupt, foreign, unsigned or wrongly signed
        self.errors = 0                      # reads that raised (the link itself failing)
        self.last_error = None
        self.errors_reported, self.t_reported = 0, -math.inf

    def read(self):
        if self._udp:
            yield from self._datagrams()
            return
        for _ in range(self.MAX_PER_READ):
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as exc:         # a hostile datagram, or a link gone (an unplugged radio)
                self.bad += 1
                self.errors += 1
                self.last_error = exc
                return                       # this link's turn ends; the loop goes on
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            self._tap(msg)
            yield msg

    def _tap(self, msg) -> None:
        if self.tap is not None and msg.get_srcComponent() != lockstep.LOCKSTEP_COMPID:
            self.tap(msg.get_msgbuf())

    def _datagrams(self):
        """The good messages of every datagram waiting, what ``wants`` drops left undecoded."""
        conn = self.conn
        sock, mav, wants, tap, keyed = conn.port, conn.mav, self.wants, self.tap, self._keyed
        budget = self.MAX_BYTES_PER_READ
        for _ in range(self.MAX_PER_READ):
            if budget <= 0:
                return
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:   # an ICMP port unreachable for something we sent (nobody there
                continue                     # yet): the socket's error, consumed; the datagrams behind it wait
            except OSError as exc:           # the link itself failing
                self.bad += 1
                self.errors += 1
                self.last_error = exc
                return
            if conn.udp_server:              # a udpin link answers whoever sent (pymavlink's clients)
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            elif conn.broadcast:
                conn.last_address = addr
            budget -= len(data)
            if conn.first_byte:
                conn.auto_mavlink_version(data)
            frames = datagrams.split(data)
            if frames is None:               # not whole frames: the robust parser finds what is good
                yield from self._robust(mav, data)
                continue
            for start, end, sysid, compid, msgid, signed, flags_ok in frames:
                if wants is not None and not wants(sysid, compid, msgid):
                    if keyed and not signed:
                        self.bad += 1        # unsigned on a signed link: bad data, whatever it is
                    else:
                        self.filtered += 1
                        if tap is not None and compid != lockstep.LOCKSTEP_COMPID:
                            tap(data[start:end])
                    continue
                if not flags_ok:
                    self.bad += 1            # incompat flags this MAVLink does not know
                    continue
                try:
                    msg = mav.decode(bytearray(data[start:end]))
                except Exception:            # CRC, signature, length: pymavlink's MAVError (or worse)
                    self.bad += 1
                    continue
                if tap is not None and compid != lockstep.LOCKSTEP_COMPID:
                    tap(data[start:end])
                yield msg

    def _robust(self, mav, data: bytes):
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as exc:
            msgs = []
            self.bad += 1
            self.last_error = exc
        if len(mav.buf) > mav.buf_index:     # a truncated frame: a datagram is a unit, drop it
            self.bad += 1
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = 8
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
            else:
                self._tap(msg)
                yield msg


class N2kLink:
    """The target's NMEA 2000 bus (python-can: ``virtual``, ``socketcan``, ``udp_multicast``), read-only."""

    role, url = "n2k", None
    MAX_PER_READ = 200

    def __init__(self, interface: str, channel: str):
        import can

        from .nmea2000 import TargetFixDecoder

        self.url = f"{interface}:{channel}"
        try:
            self.bus = can.Bus(interface=interface, channel=channel)
        except Exception as exc:             # python-can raises per-interface error types
            raise MpfError(f"NMEA 2000 bus {self.url}: {exc}") from None
        self.decoder = TargetFixDecoder()
        self.conn = self                     # the shell closes links through .conn
        self.bad = self.errors = self.errors_reported = 0
        self.last_error, self.t_reported = None, -math.inf

    @property
    def fd(self):
        try:
            return self.bus.fileno()
        except Exception:                    # interfaces without a descriptor are polled
            return None

    def fixes(self, t: float):
        for _ in range(self.MAX_PER_READ):
            try:
                frame = self.bus.recv(timeout=0.0)
            except Exception as exc:
                self.errors += 1
                self.last_error = exc
                return
            if frame is None:
                return
            fix = self.decoder.feed(frame, t)
            if fix is not None:
                yield fix
        self.bad = self.decoder.stats.dropped

    def close(self) -> None:
        self.bus.shutdown()


def _route(kind: str, links: dict) -> list:
    if kind == "HEARTBEAT":                  # on every link: a udpin peer learns us from it
        return list(links.values())
    if kind == "DEBUG_VECT" and "mesh" in links:
        return [links["mesh"]]
    return [links["vehicle"]]


class DryRunPrinter:
    """What a dry run would have sent: every command and text, setpoints once a second."""

    def __init__(self):
        self._last = {}

    def __call__(self, t: float, msg) -> None:
        kind = msg.get_type()
        if kind == "STATUSTEXT":             # the node's log line says it already
            return
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_FLOAT", "DEBUG_VECT") \
                and t - self._last.get(kind, -math.inf) < 1.0:
            return
        self._last[kind] = t
        print(f"t={t:8.1f} s  dry-run, not sent: {msg}", flush=True)


class NodeShell:
    """One node with its links and logs: reads every link, feeds the node, sends what it asks for.

    ``latency`` (a list), when given, collects the wall time from the loop's
    wake-up on a datagram carrying a new own pose to the setpoint computed
    from it leaving (``bench/latency.py``).
    """

    def __init__(self, node, links: dict, *, log_dir=None, dry_run=False, latency=None, n2k=None):
        self.node, self.links, self.n2k = node, links, n2k
        self.vid = node.config.vehicle_sysid
        self.dry = DryRunPrinter() if dry_run else None
        self.latency = latency
        self.tlog = self._csv_fh = self._csv = None
        if log_dir:
            os.makedirs(log_dir, exist_ok=True)
            self.tlog = TlogWriter(os.path.join(log_dir, f"node{self.vid}.tlog"))
            path = os.path.join(log_dir, f"node{self.vid}.csv")
            fresh = not os.path.exists(path) or os.path.getsize(path) == 0
            self._csv_fh = open(path, "a", newline="")     # a restarted node appends (t_fleet_s goes on)
            self._csv = csv.writer(self._csv_fh)
            if fresh:
                self._csv.writerow(CSV_FIELDS)
        self._last_logged = None
        self._n_log = 0
        self.last_service = -math.inf
        self.prefix = ""                     # "[2] " when one process runs several nodes
        self.log_dir = log_dir
        self.clock = lockstep.NodeClock()    # under lockstep: the SITL's ticks
        self._clock_msg = None               # a clock read, not yet acted on
        self.last_clock_wall = -math.inf
        self._held: list = []                # under lockstep: what arrived since the last clock
        self._tray: list = []                # (link, message) read by take(), not yet handled

    def set_filters(self) -> None:
        """Each link decodes only what the node would act on (:func:`mpf_outer.node.wanted`): on the vehicle
        link also the lockstep clock; on the others not our own autopilot heard again. What is
        dropped still goes to the tlog, raw (each link writes what it takes, in order: :class:`Link`)."""
        from .node import wanted

        cfg, vid = self.node.config, self.vid
        clock = (vid, lockstep.LOCKSTEP_COMPID, lockstep.SYSTEM_TIME_ID)
        tap = self.tlog.write if self.tlog is not None else None
        for link in self.links.values():
            if link.role == "vehicle":
                link.wants = lambda s, c, m: wanted(cfg, s, c, m) or (s, c, m) == clock
            else:
                link.wants = lambda s, c, m: wanted(cfg, s, c, m) and not (s == vid and c == 1)
            link.tap = tap

    @property
    def fds(self) -> list:
        fds = [link.conn.fd for link in self.links.values() if getattr(link.conn, "fd", None) is not None]
        return fds + ([self.n2k.fd] if self.n2k is not None and self.n2k.fd is not None else [])

    @property
    def readable(self) -> list:
        """(descriptor, link) of each link a selector can watch (the NMEA 2000 bus as link None)."""
        out = [(link.conn.fd, link) for link in self.links.values() if getattr(link.conn, "fd", None) is not None]
        return out + ([(self.n2k.fd, None)] if self.n2k is not None and self.n2k.fd is not None else [])

    @property
    def n_links(self) -> int:
        return len(self.links) + (self.n2k is not None)

    def service(self, t: float, t_wake: float | None = None) -> None:
        """Everything that has arrived, handled at node time ``t``; then the node's step at ``t``."""
        for link in self.links.values():
            self.take(link)
        self.serve(t, t_wake)

    def take(self, link) -> bool:
        """Read what waits on ``link`` (one of ours) into the node's in-tray; True if it holds a new
        own position (a control step will follow at once)."""
        vid, pose = self.vid, False
        n = len(self._tray)
        self._tray.extend((link, msg) for msg in self._read_link(link))
        if link.role == "vehicle":
            for _, msg in self._tray[n:]:
                if msg.get_msgId() == GLOBAL_POSITION_INT_ID and msg.get_srcSystem() == vid and msg.get_srcComponent() == 1:
                    pose = True
                    break
        return pose

    def serve(self, t: float, t_wake: float | None = None) -> None:
        """What :meth:`take` read, handled at node time ``t``; then the node's step at ``t``."""
        self.last_service = time.monotonic()
        poses = self.node.stats.poses
        self._handle_n2k(t)
        tray, self._tray = self._tray, []
        self._handle(tray, t)
        self._step(t, self.node.stats.poses > poses, t_wake)

    def service_lockstep(self) -> bool:
        """Under lockstep: read every link, and when the SITL's clock has come, handle what arrived
        before it at the clock's time, step, and ack the tick. False while no new clock has come."""
        self.last_service = time.monotonic()
        for link, msg in self._read():
            if link.role == "vehicle" and lockstep.is_clock(msg, self.vid):
                self._clock_msg = msg if self.clock.advance(msg) else self._clock_msg
            else:
                self._held.append((link, msg))
        if self._clock_msg is None:
            return False
        self._clock_msg = None
        self.last_clock_wall = time.monotonic()
        t = self.clock.t
        poses = self.node.stats.poses
        self._handle_n2k(t)
        held, self._held = self._held, []
        # link by link (each link's in its order): what was read on an earlier wake, before the clock,
        # would otherwise be handled first, and a target fix or a neighbour value stamped with the fleet
        # time before or after this tick's SYSTEM_TIME depending on the machine's timing
        rank = {id(link): k for k, link in enumerate(self.links.values())}
        held.sort(key=lambda lm: rank.get(id(lm[0]), len(rank)))
        self._handle(held, t)
        self._step(t, self.node.stats.poses > poses, None)
        self.links["vehicle"].conn.mav.send(lockstep.ack_message(self.clock.tick, t))
        return True

    def say_hello(self) -> None:
        """Under lockstep, before the first clock: tell the SITL to wait for this node."""
        self.links["vehicle"].conn.mav.send(lockstep.hello_message())

    def _read(self) -> list:
        return [(link, msg) for link in self.links.values() for msg in self._read_link(link)]

    def _read_link(self, link) -> list:
        msgs = list(link.read())
        if self.tlog is not None and link.tap is None:       # (set_filters gives each link the tlog)
            for msg in msgs:
                if msg.get_srcComponent() != lockstep.LOCKSTEP_COMPID:
                    self.tlog.write(msg.get_msgbuf())
        if link.errors and link.errors != link.errors_reported and time.monotonic() - link.t_reported > 10.0:
            link.errors_reported, link.t_reported = link.errors, time.monotonic()
            print(f"{self.prefix}{link.role} link {link.url}: reads failing "
                  f"({link.errors} so far): {link.last_error}", file=sys.stderr, flush=True)
        return msgs

    def _handle_n2k(self, t: float) -> None:
        if self.n2k is not None:
            for fix in self.n2k.fixes(t):
                self.node.handle_n2k_fix(fix, t)

    def _handle(self, items: list, t: float) -> None:
        node, vid = self.node, self.vid
        for link, msg in items:
            if link.role != "vehicle" and msg.get_srcSystem() == vid and msg.get_srcComponent() == 1:
                continue                     # our own autopilot, heard again through the mesh
            node.handle(msg, t)

    def _step(self, t: float, new_pose: bool, t_wake: float | None) -> None:
        node = self.node
        node.poll(t)
        for m in node.pop_outgoing():
            kind = m.get_type()
            if self.dry is not None and kind != "HEARTBEAT":
                self.dry(t, m)
                continue
            for link in _route(kind, self.links):
                link.conn.mav.send(m)
                if self.tlog is not None:
                    self.tlog.write(m.get_msgbuf())
            if kind == "SET_POSITION_TARGET_LOCAL_NED" and new_pose and self.latency is not None \
                    and t_wake is not None and node.state == "engaged":
                self.latency.append(time.perf_counter() - t_wake)
        sp = node.last_setpoint
        if self._csv is not None and sp is not None and sp is not self._last_logged:
            self._last_logged = sp
            self._csv.writerow(_csv_row(t, node))
        while self._n_log < len(node.log):
            print(f"{self.prefix}t={t:8.1f} s  {node.log[self._n_log]}", flush=True)
            self._n_log += 1

    def close(self, t: float, lockstep_run: bool = False, wall_s: float | None = None) -> None:
        node = self.node
        try:
            if node.state == "engaged" and self.dry is None:     # one zero setpoint on the way out
                zero = node.profile.setpoint(0.0, 0.0, node.pose.yaw_rad, t, self.vid)
                self.links["vehicle"].conn.mav.send(zero)
                if self.tlog is not None:
                    self.tlog.write(zero.get_msgbuf())
                print(f"{self.prefix}stopping: sent one zero setpoint", flush=True)
            if lockstep_run:                 # the lockstep SITL need not wait for us any more
                self.links["vehicle"].conn.mav.send(lockstep.bye_message())
            if self.log_dir:
                self._write_stats(t, lockstep_run, wall_s)
        finally:
            for link in self.links.values():
                link.conn.close()
            if self.n2k is not None:
                self.n2k.close()
            if self.tlog is not None:
                self.tlog.close()
            if self._csv_fh is not None:
                self._csv_fh.close()

    def _write_stats(self, t: float, lockstep_run: bool, wall_s: float | None) -> None:
        """``node<id>.json``: the node's counters and its clock, for the launcher's and the report's health checks."""
        import json
        path = os.path.join(self.log_dir, f"node{self.vid}.json")
        runs = []
        if os.path.exists(path):                 # a restarted node adds its run to the earlier ones'
            try:
                runs = json.loads(open(path).read()).get("runs", [])
            except (OSError, ValueError):
                runs = []
        st = self.node.stats
        runs.append({"clock": "lockstep" if lockstep_run else "wall", "t_end_s": round(t, 3),
                     "wall_s": None if wall_s is None else round(wall_s, 2),
                     "control_rate_hz": self.node.config.control_rate_hz,
                     "control_steps": st.control_steps, "late_steps": st.late_steps,
                     "engaged_s": round(st.engaged_s, 3), "stats": vars(st).copy(),
                     "filtered": sum(getattr(link, "filtered", 0) for link in self.links.values())})
        with open(path, "w") as fh:
            json.dump({"vehicle": self.vid, "runs": runs}, fh, indent=1)

    def summary(self, t: float) -> str:
        node, st = self.node, self.node.stats
        recent = [e for tt, e in node.errors if tt >= t - 100.0]
        err = f"{max(recent):.2f} m" if recent else "n/a"
        return (f"{self.prefix}setpoints sent {st.setpoints_sent}, refused {st.setpoints_refused}, "
                f"target fixes {st.target_fixes}, max MPF error (estimated) over the last 100 s {err}\n"
                f"{self.prefix}neighbour values {st.neighbour_messages} (rejected {st.neighbour_rejected}), "
                f"ignored {st.ignored} (and {sum(getattr(link, 'filtered', 0) for link in self.links.values())} "
                f"not decoded), bad data {sum(link.bad for link in self.links.values())} "
                f"(link errors {sum(link.errors for link in self.links.values())}), "
                f"separation steps {st.separation_steps}\n"
                f"{self.prefix}control steps {st.control_steps}, late {st.late_steps}"
                f"{f' ({100.0 * st.late_steps / st.control_steps:.1f} %)' if st.control_steps else ''}")


def _vehicle_ids(text: str | None, scn) -> list:
    if text is None:
        return [scn.vehicles[0].id] if len(scn.vehicles) == 1 else []
    if text == "all":
        return [v.id for v in scn.vehicles]
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"--vehicle: an id, a comma-separated list of ids, or 'all'; got {text!r}") from None


def open_shells(args, scn, ids, latency=None) -> list:
    """A node and its links per vehicle id (each node speaks as its vehicle, component 191)."""
    from .fleetfile import node_for, node_links
    from .node import NODE_COMPID

    shells = []
    try:
        for vid in ids:
            node = node_for(scn, vid, auto_engage=True if args.auto_engage else None, profile=args.profile)
            urls = node_links(scn, vid)
            vehicle_url = args.connect if args.connect and len(ids) == 1 else urls.vehicle
            if vehicle_url == "sitl":
                raise ConfigError(f"vehicle {vid}: connection is 'sitl' in the fleet file; give --connect "
                                  f"(mpf-fleet run assigns it)")
            links = {"vehicle": Link("vehicle", vehicle_url, args, vid, NODE_COMPID)}
            tl = scn.target_link
            n2k = N2kLink(tl.n2k_interface, tl.n2k_channel) if tl.source == "nmea2000" else None
            shell = NodeShell(node, links, log_dir=args.log_dir, dry_run=args.dry_run, latency=latency, n2k=n2k)
            shells.append(shell)
            for role, url in (("target", args.target_connect or urls.target), ("mesh", args.mesh or urls.mesh)):
                if url:
                    links[role] = Link(role, url, args, vid, NODE_COMPID)
            shell.set_filters()
            if len(ids) > 1:
                shell.prefix = f"[{vid}] "
            cfg = node.config
            heard = f" on NMEA 2000 {n2k.url}" if n2k is not None else ""
            print(f"mpf-outer: vehicle {vid} of {scn.name!r} on {vehicle_url}; target {cfg.target_sysid}{heard}; "
                  f"neighbours {list(cfg.neighbours) or 'none'}; profile {cfg.profile}"
                  f"{'; DRY RUN' if args.dry_run else ''}", flush=True)
    except BaseException:
        for shell in shells:
            shell.close(0.0)
        raise
    return shells


class WallLoop:
    """The nodes' loop on their own clock (monotonic time x ``speedup``), the one ``mpf-outer run`` runs
    (and ``bench/latency.py`` measures). It sleeps in one ``epoll`` (``selectors``) on every node's
    links until a datagram arrives or a node has something due; on waking it reads only the links
    that are readable, into their nodes' in-trays, and serves first the nodes that now hold a new
    own position (their control step is what the latency is), then the others with something read
    or due. Between two services it looks again, without waiting, for datagrams that have come
    meanwhile, so that a node with a new pose never waits behind more than one other service (a
    burst of target fixes to a hundred nodes does not delay their setpoints). Each node's next due
    instant is kept from its last service (it changes only then), and every node is served at least
    every ``SAFETY_S`` of wall time. ``t`` runs on across calls of :meth:`run`."""

    SAFETY_S = 0.5

    def __init__(self, shells: list, speedup: float = 1.0):
        import selectors

        self.shells, self.speedup = shells, speedup
        self.sel = selectors.DefaultSelector()
        self.fds = []
        self._register()
        self.polled = len(self.fds) < sum(sh.n_links for sh in shells)   # links without a descriptor
        self.mono0 = time.monotonic()
        self.t = 0.0
        self._due = {sh: -math.inf for sh in shells}     # node time each shell is next due
        self._urgent: dict = {}                          # shell -> t_wake: a new own pose waits
        self._read: dict = {}                            # shell -> t_wake: something else was read

    def now(self) -> float:
        return (time.monotonic() - self.mono0) * self.speedup

    def _register(self) -> None:
        """Watch every link's descriptor as it is now: at the start, and every ``SAFETY_S`` after, for a
        link whose descriptor changes (a ``tcpin:`` link answers its client on the socket it accepted,
        a ``tcp:`` or serial link reopens)."""
        import selectors

        now = {fd: (sh, link) for sh in self.shells for fd, link in sh.readable}
        watched = self.sel.get_map()
        for fd in [fd for fd in watched if fd not in now]:
            self.sel.unregister(fd)
        for fd, data in now.items():
            key = watched.get(fd)
            if key is None:
                self.sel.register(fd, selectors.EVENT_READ, data)
            elif key.data != data:
                self.sel.modify(fd, selectors.EVENT_READ, data)
        self.fds = list(now)
        self._registered = time.monotonic()

    def _take(self, events, t_wake: float) -> None:
        for key, _ in events:
            sh, link = key.data
            if link is None:                 # the NMEA 2000 bus: read in the service
                self._read.setdefault(sh, t_wake)
            elif sh.take(link):
                self._urgent.setdefault(sh, t_wake)
            else:
                self._read.setdefault(sh, t_wake)

    def run(self, duration_s: float | None, stop, service=None) -> float:
        """Until ``stop`` is true (a list signal handlers append to, or any object whose truth says
        stop) or node time ``duration_s``; ``service(shell, t, t_wake)`` replaces ``shell.serve``."""
        serve = service or (lambda sh, t, t_wake: sh.serve(t, t_wake))
        due, urgent, read, select = self._due, self._urgent, self._read, self.sel.select
        safety = self.SAFETY_S * self.speedup
        while not stop:
            t = self.t = self.now()
            if duration_s is not None and t >= duration_s:
                break
            t_wake = time.perf_counter()
            for sh, d in due.items():        # what is due now joins what was read
                if d <= t or self.polled:
                    read.setdefault(sh, t_wake)
            budget = len(self.shells)        # one pass serves each node at most once (on average), then
            while (urgent or read) and budget > 0 and not stop:      # stop and the timers are looked at
                budget -= 1
                if urgent:
                    sh = next(iter(urgent))
                    t_pose = urgent.pop(sh)
                    read.pop(sh, None)
                else:
                    sh = next(iter(read))
                    t_pose = read.pop(sh)
                t = self.t = self.now()
                serve(sh, t, t_pose)
                due[sh] = min(sh.node.next_due, t + safety)
                if self.fds and (urgent or read):
                    self._take(select(0), time.perf_counter())
            # node time runs `speedup` times faster than the wall; polled links every 5 ms
            t = self.now()
            wait = min(0.05, max(0.0, (min(due.values()) - t) / self.speedup))
            if self.polled:
                wait = min(wait, 0.005)
            if urgent or read:               # the pass ran out with nodes still waiting: no sleep
                wait = 0.0
            if time.monotonic() - self._registered >= self.SAFETY_S:
                self._register()
            if self.fds:
                events = select(wait)
                self._take(events, time.perf_counter())
            else:
                time.sleep(wait)
        return self.t

    def close(self) -> None:
        self.sel.close()


HELLO_PERIOD_S = 0.2        # under lockstep, before the first clock: say hello this often (wall time)
HELLO_AGAIN_S = 2.0         # ...and again when no clock has come for this long
CLOCK_SILENT_S = 10.0       # under lockstep: no clock for this long (wall time) is said once


def serve_lockstep(shells: list, duration_s: float | None, stop: list) -> float:
    """The nodes' loop under lockstep (:mod:`mpf_outer.lockstep`): no clock of their own, each node steps
    when its SITL's clock comes, and acks it. Returns the node time it ended at."""
    owner = {fd: sh for sh in shells for fd in sh.fds}
    fds = list(owner)
    polled = len(fds) < sum(sh.n_links for sh in shells)
    last_hello = -math.inf
    last_clock = time.monotonic()
    said_silent = False
    while not stop:
        if fds:
            ready, _, _ = select.select(fds, [], [], 0.005 if polled else HELLO_PERIOD_S)
        else:
            ready = []
            time.sleep(0.005)                # links without a descriptor are polled
        now = time.monotonic()
        for sh in (shells if polled else dict.fromkeys(owner[fd] for fd in ready)):
            if sh.service_lockstep():
                last_clock, said_silent = now, False
        if now - last_hello >= HELLO_PERIOD_S:
            last_hello = now
            for sh in shells:                # before the first clock, and while none comes (held, or the
                if sh.clock.t is None or now - sh.last_clock_wall > HELLO_AGAIN_S:   # SITL forgot us)
                    sh.say_hello()
        if not said_silent and now - last_clock > CLOCK_SILENT_S:
            said_silent = True
            print(f"lockstep: no clock from the SITL for {CLOCK_SILENT_S:.0f} s; waiting (is it running with "
                  f"--lockstep?)", file=sys.stderr, flush=True)
        if duration_s is not None and all(sh.clock.t is not None and sh.clock.t >= duration_s for sh in shells):
            break
    ts = [sh.clock.t for sh in shells if sh.clock.t is not None]
    return max(ts) if ts else 0.0


def run(args) -> int:
    os.environ["MAVLINK20"] = "1"
    scn, _ = _scenario(args)
    ids = _vehicle_ids(args.vehicle, scn) if args.fleet else [scn.vehicles[0].id]
    if not ids:
        raise ConfigError("--vehicle: the fleet has several vehicles; give an id, a list, or 'all'")
    if args.connect and len(ids) > 1:
        raise ConfigError("--connect names one vehicle's link; several nodes take theirs from the fleet file")
    if args.lockstep and args.speedup != 1.0:
        raise ConfigError("--speedup: under --lockstep the SITL's clock is the node's; give the speed-up to the SITL")
    shells = open_shells(args, scn, ids)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    heap.settle()                        # the nodes are built: out of the collector's sight (mpf_outer.heap)
    wall0 = time.monotonic()
    t = 0.0
    try:
        if args.lockstep:
            t = serve_lockstep(shells, args.duration, stop)
        else:
            loop = WallLoop(shells, args.speedup)
            try:
                t = loop.run(args.duration, stop)
            finally:
                loop.close()
    finally:
        for sh in shells:
            try:
                sh.close(sh.clock.t if args.lockstep and sh.clock.t is not None else t, lockstep_run=args.lockstep,
                         wall_s=time.monotonic() - wall0)
            except Exception as exc:         # one failing link must not keep the others from stopping
                print(f"{sh.prefix}error while stopping: {exc}", file=sys.stderr, flush=True)
    for sh in shells:
        print(sh.summary(t), flush=True)
    return 0


def main(argv=None) -> int:
    lifeline.hold()                          # a launcher's child dies with it
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except MpfError as exc:
        print(f"mpf-outer: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
