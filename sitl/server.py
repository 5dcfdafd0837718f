"""The UDP shell around the pure SITL entities (:class:`~sitl.rover.RoverVehicle`,
:class:`~sitl.target_link.TargetBroadcaster`).

Each entity owns one UDP socket (one owner per socket, one thread for all):
it answers every peer that has sent to it, like ArduPilot's ``udpin``, and
also streams to configured ``--out`` endpoints, like ArduPilot SITL's
outputs, so both ``udpout:`` and ``udpin:`` clients connect.

Time: simulation time is ``speedup`` times the monotonic wall time since
start; every MAVLink timestamp is simulation time except the MAVLink 2
signing timestamp, which is wall-clock (10 us units since 2015-01-01) and
monotonic, or peers reject it.

Input is parsed per peer with ``robust_parsing`` (garbage becomes BAD_DATA
and is counted, never raised); with a signing key, unsigned or wrongly
signed messages are dropped and counted.
"""

from __future__ import annotations

import hashlib
import selectors
import socket
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as M

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01, the MAVLink 2 signing epoch


def signing_key(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing key PASSPHRASE`` derives (SHA-256)."""
    return hashlib.sha256(passphrase.encode()).digest()


def signing_timestamp(now_unix_s: float) -> int:
    return int((now_unix_s - SIGNING_EPOCH_UNIX_S) * 1e5)


class _Sink:
    """pymavlink wants a file to pack into; we only use the returned bytes."""

    def write(self, data):  # pragma: no cover - never called: we pack, not send
        pass


MAX_REFUSALS_PER_BATCH = 64      # ICMP errors read past in one batch (each is one datagram of ours refused)


def waiting_datagrams(sock, stats):
    """Every datagram waiting on a non-blocking UDP socket, as (bytes, address). An ICMP port
    unreachable (a datagram of ours that nobody took) surfaces on a receive: it is counted in
    ``stats.send_errors`` and read past, so that the datagrams behind it are in this batch (under
    lockstep, a batch cut short would move them to the next tick); any other failure ends the batch."""
    refusals = 0
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return
        except ConnectionRefusedError:
            stats.send_errors += 1
            refusals += 1
            if refusals > MAX_REFUSALS_PER_BATCH:
                return
            continue
        except OSError:
            stats.send_errors += 1
            return
        yield data, addr


@dataclass
class LinkStats:
    datagrams_in: int = 0
    messages_in: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    datagrams_out: int = 0
    send_errors: int = 0


@dataclass
class Endpoint:
    """One entity on one UDP socket."""

    entity: object
    sysid: int
    port: int
    bind_host: str = "127.0.0.1"
    outs: tuple = ()
    key: bytes | None = None
    stats: LinkStats = field(default_factory=LinkStats)

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((self.bind_host, self.port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peers: dict = {}
        self.peer_sysids: dict = {}           # address -> the system id it speaks as (its first message)
        self.encoder = M.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
        if self.key is not None:
            self.encoder.signing.secret_key = self.key
            self.encoder.signing.sign_outgoing = True
            self.encoder.signing.link_id = 0

    def close(self) -> None:
        self.sock.close()

    def _parser(self, addr):
        p = self.peers.get(addr)
        if p is None:
            p = M.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
            p.robust_parsing = True
            if self.key is not None:
                p.signing.secret_key = self.key
                p.signing.allow_unsigned_callback = lambda mav, msg_id: False
            self.peers[addr] = p
        return p

    def datagrams(self):
        """Every datagram waiting on the socket, as (bytes, address)."""
        for data, addr in waiting_datagrams(self.sock, self.stats):
            self.stats.datagrams_in += 1
            yield data, addr

    def decode(self, data: bytes, addr, now_unix_s: float) -> list:
        """The good messages of one datagram from ``addr`` (garbage, bad signatures counted and dropped)."""
        parser = self._parser(addr)
        if self.key is not None:
            parser.signing.timestamp = max(parser.signing.timestamp, signing_timestamp(now_unix_s))
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; never let a datagram kill the loop
            self.stats.bad_data += 1
            return []
        # A datagram is a unit: never let a truncated frame swallow the next datagram.
        if len(parser.buf) > parser.buf_index:
            self.stats.bad_data += 1
        parser.buf, parser.buf_index = bytearray(), 0
        parser.expected_length = M.HEADER_LEN_V1 + 2
        good = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.stats.bad_signature += 1
                else:
                    self.stats.bad_data += 1
                continue
            self.stats.messages_in += 1
            self.peer_sysids.setdefault(addr, msg.get_srcSystem())
            good.append(msg)
        return good

    def deliver(self, msg, t_sim: float) -> None:
        """One message to the entity (a hostile field must not crash the vehicle: counted as bad data)."""
        try:
            self.entity.handle(msg, t_sim)
        except Exception:
            self.stats.bad_data += 1

    def receive(self, t_sim: float, now_unix_s: float) -> None:
        """Drain the socket, handing each good message to the entity."""
        for data, addr in self.datagrams():
            for msg in self.decode(data, addr, now_unix_s):
                self.deliver(msg, t_sim)

    def pack(self, msgs: list, now_unix_s: float) -> list:
        """Each message as the bytes of one MAVLink 2 frame from this entity (signed with a key)."""
        if self.key is not None:
            self.encoder.signing.timestamp = max(self.encoder.signing.timestamp, signing_timestamp(now_unix_s))
        self.encoder.srcSystem = getattr(self.entity, "sysid", self.sysid)
        return [(msg, msg.pack(self.encoder)) for msg in msgs]

    def destinations(self) -> list:
        """Everyone who has sent to us, then the ``--out`` endpoints."""
        return list(self.peers) + [o for o in self.outs if o not in self.peers]

    def sendto(self, buf: bytes, addr) -> None:
        try:
            self.sock.sendto(buf, addr)
            self.stats.datagrams_out += 1
        except OSError:
            self.stats.send_errors += 1

    def flush(self, now_unix_s: float) -> None:
        msgs = self.entity.pop_outgoing()
        if not msgs:
            return
        dests = self.destinations()
        for _, buf in self.pack(msgs, now_unix_s):
            for addr in dests:
                self.sendto(buf, addr)


LATE_GAP_S = 0.1     # a wall-clock SITL whose loop turns are further apart than this (the 10 Hz pose period)
#                      in simulation time has fallen behind: the turn is counted late


class SitlServer:
    """Runs endpoints on one thread: advance simulation time (``speedup`` x the wall clock), receive, send.

    The loop ticks every ``tick_s`` of wall time (at most a quarter of LATE_GAP_S of simulated time):
    each tick advances the entities that have something due by then (a telemetry message, a
    physics step: :attr:`~sitl.rover.RoverVehicle.next_due`; every tick for an entity that does
    not say) and sends what they queued (only they can have queued anything). A datagram arriving between ticks advances only its own
    entity to its arrival instant, is handled there, and the entity's answer goes out at once; a
    hundred vehicles do not all step for every setpoint.

    ``stagger``: vehicle ``k`` of ``n`` runs its telemetry streams ``k / n`` of a period out of phase
    with vehicle 0, as independent autopilots do (booted at different instants); False keeps them
    in step (every vehicle's telemetry in the same tick).

    Nothing here waits for anyone: on a starved machine the ticks come late and the
    simulation takes bigger steps; ``late_ticks`` counts the ticks that came too late for the 10 Hz
    telemetry. :class:`sitl.lockstep.LockstepServer` is the alternative that never falls behind.
    """

    def __init__(self, endpoints: list[Endpoint], speedup: float = 1.0, tick_s: float = 0.005,
                 stagger: bool = True):
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        self.endpoints = endpoints
        self.speedup = float(speedup)
        self.tick_s = tick_s
        self.stagger = stagger
        self._stop = False
        self.t_sim = 0.0
        self.ticks = 0
        self.late_ticks = 0                 # ticks more than LATE_GAP_S of simulation time apart
        self.late_s = 0.0                   # the simulation time those ticks spanned
        self.max_gap_s = 0.0
        self.wakeups = 0                    # datagram arrivals served between ticks

    def open(self) -> None:
        for ep in self.endpoints:
            ep.open()
        staggered = [ep.entity for ep in self.endpoints if hasattr(ep.entity, "set_stream_phase")]
        if self.stagger:
            for k, entity in enumerate(staggered):
                entity.set_stream_phase(k / len(staggered))

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()

    def stop(self, *_args) -> None:
        self._stop = True

    def status(self) -> dict:
        """What the run did, for ``sitl.json``: the clock, and how often the loop was late."""
        return {"clock": "wall", "speedup": self.speedup, "t_sim_s": round(self.t_sim, 3), "ticks": self.ticks,
                "late_ticks": self.late_ticks, "late_s": round(self.late_s, 3), "max_gap_s": round(self.max_gap_s, 3)}

    def _tick(self, t_prev: float, unix: float) -> None:
        self.ticks += 1
        gap = self.t_sim - t_prev
        self.max_gap_s = max(self.max_gap_s, gap)
        if gap > LATE_GAP_S:                # starved: telemetry can no longer go out at 10 Hz
            self.late_ticks += 1
            self.late_s += gap
        t = self.t_sim
        advanced = []
        for ep in self.endpoints:
            due = getattr(ep.entity, "next_due", None)
            if due is None or due <= t + 1e-9:
                ep.entity.advance(t)
                advanced.append(ep)
        return advanced

    @staticmethod
    def _flush(endpoints, unix: float) -> None:
        for ep in endpoints:
            ep.flush(unix)

    def run(self, duration_s: float | None = None, on_tick=None, clock_start_unix: float | None = None) -> None:
        """Serve until stopped or ``duration_s``; ``clock_start_unix``: simulation time 0 is this wall-clock
        instant (several SITL processes, e.g. one per network namespace, then share one simulated clock)."""
        sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            sel.register(ep.sock, selectors.EVENT_READ, ep)
        mono0 = time.monotonic()
        if clock_start_unix is not None:
            mono0 -= time.time() - clock_start_unix
        # a tick at most a quarter of LATE_GAP_S of simulated time apart, so that only a starved loop is
        # ever late (at 200x this is a busy loop: what 200x asks for)
        period = min(self.tick_s, 0.25 * LATE_GAP_S / self.speedup)
        next_tick = time.monotonic()
        t_tick = 0.0                        # simulation time of the last tick
        try:
            while not self._stop:
                now = time.monotonic()
                self.t_sim = max(self.t_sim, (now - mono0) * self.speedup, 0.0)
                if now >= next_tick:
                    if duration_s is not None and self.t_sim >= duration_s:
                        break
                    unix = time.time()
                    advanced = self._tick(t_tick, unix)
                    t_tick = self.t_sim
                    if on_tick is not None:         # (events, the truth log, NMEA 2000: an event that
                        on_tick(self.t_sim)         # changes a vehicle makes it due at the next tick)
                    self._flush(advanced, unix)
                    next_tick = next_tick + period if next_tick + period > now else now + period
                for key, _ in sel.select(timeout=max(0.0, next_tick - time.monotonic())):
                    ep = key.data
                    t = self.t_sim = max(self.t_sim, (time.monotonic() - mono0) * self.speedup)
                    unix = time.time()
                    self.wakeups += 1
                    ep.entity.advance(t)
                    ep.receive(t, unix)
                    ep.flush(unix)
        finally:
            sel.close()
