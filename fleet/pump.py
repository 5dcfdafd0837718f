"""What the UDP hub and the fault relay share: ``poll()`` run in a daemon thread until ``close()``."""

from __future__ import annotations

import threading


class Pumped:
    """Mix-in: the class provides ``poll()`` (waiting at most a fraction of a second), ``port`` and
    ``_sockets()``; :meth:`start` runs ``poll`` in a thread and :meth:`close` stops it and closes them."""

    _kind = "pump"

    def _init_pump(self) -> None:
        self._stop = threading.Event()
        self._thread = None

    def start(self):
        def loop():
            while not self._stop.is_set():
                self.poll()
        self._thread = threading.Thread(target=loop, name=f"{self._kind}:{self.port}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for s in self._sockets():
            s.close()


__all__ = ["Pumped"]
