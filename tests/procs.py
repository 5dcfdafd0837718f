"""Processes for loopback tests (free ports: fleet.launch.free_udp_block): a
group of child processes that is always stopped (terminate, then kill) and
whose pipes are always closed, however the test ends."""

from __future__ import annotations

import subprocess
import sys
import time


class Procs:
    """``with Procs() as procs: p = procs.start("name", [args])``: every child is stopped on exit."""

    def __init__(self):
        self.children: dict = {}
        self._buf: dict = {}

    def start(self, name: str, args: list, **kw) -> subprocess.Popen:
        from mpf_outer.lifeline import child_env     # a test killed outright takes its children with it
        kw.setdefault("env", child_env())
        p = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)
        self.children[name] = p
        self._buf[name] = b""
        return p

    def readline(self, name: str, timeout_s: float = 20.0) -> str:
        """One line of a child's output (the child must print and flush it within ``timeout_s``).

        Reads the pipe's file descriptor itself (a buffered reader would hide
        lines from select)."""
        import os
        import select
        p = self.children[name]
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf[name]:
            ready, _, _ = select.select([p.stdout], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(p.stdout.fileno(), 4096) if ready else b""
            if not chunk:
                raise TimeoutError(f"{name}: no line within {timeout_s} s (so far {self._buf[name]!r})")
            self._buf[name] += chunk
        line, _, self._buf[name] = self._buf[name].partition(b"\n")
        return line.decode() + "\n"

    def wait(self, name: str, timeout_s: float) -> tuple[int, str]:
        """The exit code and the whole output not yet read by :meth:`readline`."""
        p = self.children[name]
        out, _ = p.communicate(timeout=timeout_s)
        return p.returncode, (self._buf[name] + out).decode()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.children.values():
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10.0
        for p in self.children.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()
        return False


def processes_mentioning(marker: str) -> list:
    """(pid, command line) of the processes whose command line mentions ``marker`` (a test's
    directory), this one excepted: what a test started and has not stopped."""
    import os
    from pathlib import Path
    found = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd and int(pid) != os.getpid():
                found.append((int(pid), cmd))
    return found
