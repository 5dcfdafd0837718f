"""``mpf-outer run``'s loop (:class:`mpf_outer.run.WallLoop`) on links that misbehave: nodes whose
sockets never drain must not starve a quiet node's timers or hold off a stop, and a link whose
descriptor changes (a ``tcpin:`` link answering on the socket it accepted) is still read."""

from __future__ import annotations

import socket
import threading
import time
from types import SimpleNamespace

from mpf_outer.run import WallLoop


class FakeShell:
    """What WallLoop needs of a node's shell: its links' descriptors, take() and serve()."""

    def __init__(self, socks, period_s=0.1, drain=True):
        self.links = [SimpleNamespace(conn=SimpleNamespace(fd=s.fileno()), sock=s) for s in socks]
        self.period_s, self.drain = period_s, drain
        self.node = SimpleNamespace(next_due=0.0)
        self.served, self.taken = [], 0

    @property
    def readable(self):
        return [(link.conn.fd, link) for link in self.links]

    n_links = property(lambda self: len(self.links))

    def take(self, link) -> bool:
        self.taken += 1
        if self.drain:
            try:
                while True:
                    link.sock.recv(65536)
            except BlockingIOError:
                pass
        return False

    def serve(self, t, t_wake=None):
        self.served.append(t)
        if t >= self.node.next_due:
            self.node.next_due = t + self.period_s


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def test_nodes_whose_sockets_never_drain_do_not_starve_a_quiet_node_or_hold_off_a_stop():
    socks = [_udp() for _ in range(3)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for s in socks[:2]:                   # always readable: their shells never read them
            tx.sendto(b"x", s.getsockname())
        busy = [FakeShell([s], drain=False) for s in socks[:2]]
        quiet = FakeShell([socks[2]], period_s=0.1)
        loop = WallLoop([*busy, quiet])
        stop = []
        runner = threading.Thread(target=loop.run, args=(5.0, stop), daemon=True)
        runner.start()
        time.sleep(1.0)
        stop.append(True)
        runner.join(0.3)
        assert not runner.is_alive()          # the stop is seen within a pass
        loop.close()
        assert len(quiet.served) >= 7         # its 10 Hz timer kept, near enough, for the second
    finally:
        tx.close()
        for s in socks:
            s.close()


def test_a_link_whose_descriptor_changes_is_still_read():
    first, second = _udp(), _udp()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sh = FakeShell([first])
        link = sh.links[0]
        loop = WallLoop([sh])
        stop = []

        def swap():                           # as a tcpin: link does on accepting its client
            time.sleep(0.2)
            link.conn.fd, link.sock = second.fileno(), second
            time.sleep(0.1)
            for _ in range(5):
                tx.sendto(b"telemetry", second.getsockname())
                time.sleep(0.1)
            time.sleep(0.6)
            stop.append(True)

        th = threading.Thread(target=swap)
        th.start()
        loop.run(5.0, stop)
        th.join()
        loop.close()
        assert sh.taken >= 1                  # the new socket's datagrams were read...
        assert second.fileno() in loop.fds and first.fileno() not in loop.fds   # ...on the new descriptor
    finally:
        tx.close()
        first.close()
        second.close()
