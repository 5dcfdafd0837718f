"""The garbage collector and a loop that keeps a clock.

CPython's cyclic collector runs its oldest generation every so often, and a pass looks at every
object that has survived until then: with a hundred nodes (their controllers, estimators, links,
the imported modules) in one process that pass took 80 ms, every ten seconds or so, on this
project's 2-core machine. A node whose pose arrives during it waits for the whole of it, and a
SITL that stops for it sends a hundred vehicles' telemetry at once afterwards, which the nodes
then serve one after the other (``bench/latency.py``: the 100-node p99).

:func:`settle` is called by each program once its loop's objects are built, just before the
loop starts (``mpf-outer run``, ``mpf-sitl``, ``mpf-fleet sitl``; ``bench/latency.py`` as
``mpf-outer run``), not by the loops themselves, which a test or a user's program may run in a
process of its own: it collects what set-up left behind and moves every object alive then out of
the collector's view (``gc.freeze``, made for this: long-lived objects built at start-up). The collector goes on as usual for what the
loop allocates afterwards, which is small and short-lived. Nothing is leaked: the frozen objects
are the ones the process keeps until it exits anyway.
"""

from __future__ import annotations

import gc


def settle() -> None:
    """Collect, then freeze every object alive now (see the module's docstring)."""
    gc.collect()
    gc.freeze()


__all__ = ["settle"]
