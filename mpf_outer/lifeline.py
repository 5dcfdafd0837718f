"""A child process that dies with its parent: the launchers' (and tests') children ask the kernel
for SIGTERM when the process that started them dies (Linux ``PR_SET_PDEATHSIG``), so a launcher
killed outright (a CI timeout, an OOM kill) leaves no SITL or node loading the machine.

The parent sets ``MPF_PARENT_PID`` in the child's environment; the child calls :func:`hold` first
thing. It is the child that asks (not a ``preexec_fn`` in the parent, which is unsafe while the
parent runs threads, as the fault relays do); if the parent died before the child asked, the child
stops at once. The variable is removed, so the child's own children are not bound to it.
"""

from __future__ import annotations

import os
import signal
import sys

ENV = "MPF_PARENT_PID"
PR_SET_PDEATHSIG = 1


def child_env(env: dict | None = None) -> dict:
    """An environment for a child that must die with this process."""
    return dict(os.environ if env is None else env, **{ENV: str(os.getpid())})


def hold() -> None:
    """Die (SIGTERM) with the parent named in ``MPF_PARENT_PID``, if any; Linux only, else nothing."""
    parent = os.environ.pop(ENV, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:      # it died before we asked: follow it now
        os.kill(os.getpid(), signal.SIGTERM)


__all__ = ["child_env", "hold", "ENV"]
