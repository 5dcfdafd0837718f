"""Does this machine deliver a loopback datagram before ``sendto`` returns? The one assumption a lockstep
run makes of the machine (``sitl/lockstep.py``): what a sender put on one socket before a datagram on
another is there when the second is read.

A sender process sends a datagram to socket X, then one to socket Y, then waits for an answer; the
receiver wakes on Y and reads X without waiting. A round where X is still empty is a datagram that
arrived after one sent later (on Linux, loopback traffic deferred to ``ksoftirqd`` and the sender moved
to another core between its two sends could do it). Run it beside a CPU hog and a loopback flood
(``--load``), the conditions under which a deferral is likeliest:

    python3 bench/loopback_order.py [--rounds N] [--load]

It prints the rounds, how many were out of order, and the rate of rounds per second.
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import time

FLOOD = """
import socket
r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); r.bind(("127.0.0.1", 0)); r.setblocking(False)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); a = r.getsockname(); b = bytes(200)
while True:
    for _ in range(50):
        s.sendto(b, a)
    try:
        while True:
            r.recv(2048)
    except BlockingIOError:
        pass
"""


def _udp(blocking: bool = False) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(blocking)
    return s


def rounds(n: int) -> tuple[int, float]:
    """(rounds out of order, wall seconds) of ``n`` rounds between two processes."""
    x, y, back = _udp(), _udp(), _udp(blocking=True)
    xa, ya, ba = x.getsockname(), y.getsockname(), back.getsockname()
    pid = os.fork()
    if pid == 0:                                  # the sender: X, then Y, then wait for the answer
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for _ in range(n):
            s.sendto(b"x" * 100, xa)
            s.sendto(b"y", ya)
            back.recv(16)
        os._exit(0)
    late = 0
    answer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.perf_counter()
    for _ in range(n):
        select.select([y], [], [])
        y.recv(16)
        try:
            x.recv(200)
        except BlockingIOError:                   # sent first, not there yet
            late += 1
            select.select([x], [], [])
            x.recv(200)
        answer.sendto(b"k", ba)
    os.waitpid(pid, 0)
    return late, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=200_000)
    ap.add_argument("--load", action="store_true", help="a CPU hog and a loopback UDP flood beside the rounds")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds: at least 1")
    load = []
    if args.load:
        load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]),
                subprocess.Popen([sys.executable, "-c", FLOOD])]
    try:
        late, wall = rounds(args.rounds)
    finally:
        for p in load:
            p.kill()
            p.wait()
    print(f"{args.rounds} rounds{' beside a CPU hog and a loopback flood' if args.load else ''} on "
          f"{os.cpu_count()} cores: {late} datagram(s) read after one sent later on another socket "
          f"({args.rounds / wall:.0f} rounds/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
