"""A lossy UDP link between two MAVLink endpoints, for fault injection (this
machine's kernel has no ``netem``).

``FaultRelay(listen_port, server=(host, port), up=Faults(...), down=Faults(...))``
listens on ``127.0.0.1:listen_port``; the first peer that sends to it is the
client, and every datagram goes client -> server through ``up`` and
server -> client through ``down``. Point a node's ``udpout:`` at the relay
instead of at its autopilot, target or hub, and that one link is faulty.

Each direction draws, per datagram, from its own seeded generator:

* ``loss``: dropped with this probability;
* ``delay_s`` + uniform ``jitter_s``: held this long (packets may overtake one
  another when the jitter exceeds their spacing, as on a real radio);
* ``reorder``: with this probability held ``reorder_s`` longer (out of order);
* ``duplicate``: with this probability sent twice;
* ``blackouts``: ``[(t0, t1), ...]`` seconds after the relay started during
  which everything is dropped (a link that goes silent, then comes back).

Counters per direction say what happened to every datagram.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import select
import socket
import time
from dataclasses import dataclass, field

from mpf_outer.errors import ConfigError

from .pump import Pumped


@dataclass(frozen=True)
class Faults:
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.05
    blackouts: tuple = ()
    seed: int = 1

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ConfigError(f"faults.{name}: a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"faults.{name}: seconds >= 0, got {v!r}")
        for w in self.blackouts:
            if len(w) != 2 or not 0.0 <= w[0] < w[1]:
                raise ConfigError(f"faults.blackouts: (start_s, end_s) pairs with start < end, got {w!r}")


@dataclass
class DirectionStats:
    received: int = 0
    dropped: int = 0
    blacked_out: int = 0
    duplicated: int = 0
    reordered: int = 0
    sent: int = 0


@dataclass
class _Direction:
    faults: Faults
    stats: DirectionStats = field(default_factory=DirectionStats)

    def __post_init__(self):
        self.rng = random.Random(self.faults.seed)

    def schedule(self, now_rel: float, now: float) -> list[float]:
        """Release times of the copies of one datagram (empty: dropped)."""
        f, st = self.faults, self.stats
        st.received += 1
        if any(t0 <= now_rel < t1 for t0, t1 in f.blackouts):
            st.blacked_out += 1
            return []
        if self.rng.random() < f.loss:
            st.dropped += 1
            return []
        t = now + f.delay_s + (self.rng.uniform(0.0, f.jitter_s) if f.jitter_s else 0.0)
        if f.reorder and self.rng.random() < f.reorder:
            st.reordered += 1
            t += f.reorder_s
        out = [t]
        if f.duplicate and self.rng.random() < f.duplicate:
            st.duplicated += 1
            out.append(t + 0.001)
        return out


class FaultRelay(Pumped):
    def __init__(self, server: tuple, up: Faults = Faults(), down: Faults = Faults(), listen_port: int = 0,
                 bind: str = "127.0.0.1"):
        self.server = server
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # faces the client
        self.sock.bind((bind, listen_port))
        self.port = self.sock.getsockname()[1]
        self.upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the server
        self.upstream.bind((bind, 0))
        self.client = None
        self.up, self.down = _Direction(up), _Direction(down)
        self._queue: list = []
        self._seq = itertools.count()
        self._t0 = time.monotonic()
        self._init_pump()

    def _enqueue(self, direction: _Direction, data: bytes, dest_sock, dest) -> None:
        now = time.monotonic()
        for t in direction.schedule(now - self._t0, now):
            heapq.heappush(self._queue, (t, next(self._seq), data, dest_sock, dest, direction))

    def poll(self, timeout_s: float = 0.01) -> None:
        wait = timeout_s
        if self._queue:
            wait = max(0.0, min(wait, self._queue[0][0] - time.monotonic()))
        ready, _, _ = select.select([self.sock, self.upstream], [], [], wait)
        for s in ready:
            try:
                data, addr = s.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            if s is self.sock:
                self.client = addr
                self._enqueue(self.up, data, self.upstream, self.server)
            elif self.client is not None:
                self._enqueue(self.down, data, self.sock, self.client)
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            _, _, data, dest_sock, dest, direction = heapq.heappop(self._queue)
            try:
                dest_sock.sendto(data, dest)
                direction.stats.sent += 1
            except OSError:                  # the far end is gone: the datagram is lost, as on a radio
                direction.stats.dropped += 1

    def restart_clock(self) -> None:
        """Blackout windows count from now."""
        self._t0 = time.monotonic()

    _kind = "relay"

    def _sockets(self) -> list:
        return [self.sock, self.upstream]


__all__ = ["Faults", "FaultRelay", "DirectionStats"]
