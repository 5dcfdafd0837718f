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

    def receive(self, t_sim: float, now_unix_s: float) -> None:
        """Drain the socket, handing each good message to the entity."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats.send_errors += 1  # e.g. ICMP port unreachable surfacing on recv
                return
            self.stats.datagrams_in += 1
            parser = self._parser(addr)
            if self.key is not None:
                parser.signing.timestamp = max(parser.signing.timestamp, signing_timestamp(now_unix_s))
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # robust_parsing should prevent this; never let a datagram kill the loop
                self.stats.bad_data += 1
                continue
            # A datagram is a unit: never let a truncated frame swallow the next datagram.
            if len(parser.buf) > parser.buf_index:
                self.stats.bad_data += 1
            parser.buf, parser.buf_index = bytearray(), 0
            parser.expected_length = M.HEADER_LEN_V1 + 2
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    if "signature" in str(getattr(msg, "reason", "")).lower():
                        self.stats.bad_signature += 1
                    else:
                        self.stats.bad_data += 1
                    continue
                self.stats.messages_in += 1
                try:
                    self.entity.handle(msg, t_sim)
                except Exception:  # a hostile field must not crash the vehicle
                    self.stats.bad_data += 1

    def flush(self, now_unix_s: float) -> None:
        msgs = self.entity.pop_outgoing()
        if not msgs:
            return
        if self.key is not None:
            self.encoder.signing.timestamp = max(self.encoder.signing.timestamp, signing_timestamp(now_unix_s))
        self.encoder.srcSystem = getattr(self.entity, "sysid", self.sysid)
        dests = list(self.peers) + [o for o in self.outs if o not in self.peers]
        for msg in msgs:
            buf = msg.pack(self.encoder)
            for addr in dests:
                try:
                    self.sock.sendto(buf, addr)
                    self.stats.datagrams_out += 1
                except OSError:
                    self.stats.send_errors += 1


class SitlServer:
    """Runs endpoints on one thread: advance simulation time, receive, send."""

    def __init__(self, endpoints: list[Endpoint], speedup: float = 1.0, tick_s: float = 0.005):
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        self.endpoints = endpoints
        self.speedup = float(speedup)
        self.tick_s = tick_s
        self._stop = False
        self.t_sim = 0.0

    def open(self) -> None:
        for ep in self.endpoints:
            ep.open()

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None, on_tick=None, clock_start_unix: float | None = None) -> None:
        """Serve until stopped or ``duration_s``; ``clock_start_unix``: simulation time 0 is this wall-clock
        instant (several SITL processes, e.g. one per network namespace, then share one simulated clock)."""
        sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            sel.register(ep.sock, selectors.EVENT_READ, ep)
        mono0 = time.monotonic()
        if clock_start_unix is not None:
            mono0 -= time.time() - clock_start_unix
        try:
            while not self._stop:
                now = time.monotonic()
                self.t_sim = max(0.0, (now - mono0) * self.speedup)
                if duration_s is not None and self.t_sim >= duration_s:
                    break
                unix = time.time()
                for ep in self.endpoints:
                    ep.entity.advance(self.t_sim)
                for key, _ in sel.select(timeout=self.tick_s):
                    key.data.receive(self.t_sim, unix)
                for ep in self.endpoints:
                    ep.flush(unix)
                if on_tick is not None:
                    on_tick(self.t_sim)
        finally:
            sel.close()
