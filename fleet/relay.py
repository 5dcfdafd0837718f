"""A lossy UDP link between two MAVLink endpoints, for fault injection (this
machine's kernel has no ``netem``).

``FaultRelay(listen_port, server=(host, port), up=Faults(...), down=Faults(...))``
listens on ``127.0.0.1:listen_port``; the first peer that sends to it is the
client, and every datagram goes client -> server through ``up`` and
server -> client through ``down``. Point a node's ``udpout:`` at the relay
instead of at its autopilot, target or hub, and that one link is faulty.

Each direction draws its faults (``sitl.network.Faults``: loss, delay and jitter,
reordering, duplication, blackouts counted from the relay's start) on the
wall clock.

Counters per direction say what happened to every datagram.
"""

from __future__ import annotations

import heapq
import itertools
import select
import socket
import time

from sitl.network import DirectionStats, FaultDirection, Faults

from .pump import Pumped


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
        self.up, self.down = FaultDirection(up), FaultDirection(down)
        self._queue: list = []
        self._seq = itertools.count()
        self._t0 = time.monotonic()
        self._init_pump()

    def _enqueue(self, direction: FaultDirection, data: bytes, dest_sock, dest) -> None:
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


__all__ = ["Faults", "FaultRelay", "DirectionStats"]   # Faults and DirectionStats re-exported from sitl.network
