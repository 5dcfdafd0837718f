"""A simulated link's faults, drawn per datagram in whatever time its caller runs on.

:class:`Faults` says what a link does wrong and :class:`FaultDirection` draws
it for one direction of one link: the UDP fault relay (``fleet.relay``) runs
it on the wall clock, the lockstep SITL (:mod:`sitl.server`) and the
in-process fleet (``fleet.memfleet``) in simulation time, so a fault row
means the same in all three.

Per datagram, from the direction's own seeded generator:

* ``loss``: dropped with this probability;
* ``delay_s`` + uniform ``jitter_s``: held this long (packets may overtake one
  another when the jitter exceeds their spacing, as on a real radio);
* ``reorder``: with this probability held ``reorder_s`` longer (out of order);
* ``duplicate``: with this probability sent twice;
* ``blackouts``: ``[(t0, t1), ...]`` seconds from the link's start during
  which everything is dropped (a link that goes silent, then comes back).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace

from mpf_outer.errors import ConfigError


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
class FaultDirection:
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


class FaultChain:
    """One direction of a link through several :class:`FaultDirection` s in turn (the faults a run
    is given over the scenario's own link model): each copy the first lets through goes into the
    next at the time it would arrive. With one layer it is that layer, draw for draw."""

    def __init__(self, layers: list):
        self.layers = list(layers)

    def schedule(self, now_rel: float, now: float) -> list[float]:
        times = [now]
        for layer in self.layers:
            times = [t2 for t1 in times for t2 in layer.schedule(now_rel + (t1 - now), t1)]
        return times

    @property
    def stats(self) -> DirectionStats:
        """The layers' counts together: what came in, and what any of them did to it."""
        if len(self.layers) == 1:
            return self.layers[0].stats
        out = DirectionStats(received=self.layers[0].stats.received if self.layers else 0)
        for layer in self.layers:
            for name in ("dropped", "blacked_out", "duplicated", "reordered", "sent"):
                setattr(out, name, getattr(out, name) + getattr(layer.stats, name))
        return out


LINK_KINDS = ("vehicle", "target", "mesh")


def link_directions(faults: dict, vehicles, base: dict | None = None) -> dict:
    """``(kind, vehicle id) -> (up, down)`` :class:`FaultChain` s, for every link with a fault, as the
    lockstep SITL and the in-process fleet draw them (up: node -> autopilot or hub; down: autopilot,
    target or hub -> node).

    ``faults``: a run's faults, ``{"vehicle": Faults, "mesh:2": Faults, ...}`` (a kind alone: every
    vehicle's link of that kind; a vehicle's own outranks it), on both directions, the down one
    seeded ``seed + 1000 + id``. ``base``: the scenario's own link model under them, ``{kind: (up
    Faults or None, down Faults or None)}`` (``fleet.loopback.scenario_links``), seeded ``seed + id``
    per vehicle, so that each vehicle's link draws its own."""
    out = {}
    for kind in LINK_KINDS:
        for vid in vehicles:
            up, down = [], []
            f = faults.get(f"{kind}:{vid}", faults.get(kind))
            if f is not None:
                up.append(FaultDirection(f))
                down.append(FaultDirection(replace(f, seed=f.seed + 1000 + vid)))
            b_up, b_down = (base or {}).get(kind, (None, None))
            if b_up is not None:
                up.append(FaultDirection(replace(b_up, seed=b_up.seed + vid)))
            if b_down is not None:
                down.append(FaultDirection(replace(b_down, seed=b_down.seed + vid)))
            if up or down:
                out[(kind, vid)] = (FaultChain(up), FaultChain(down))
    return out


def faults_from_dict(d: dict, where: str = "faults") -> Faults:
    """A :class:`Faults` from its fields (as ``vars(faults)`` gives them, blackouts as lists)."""
    known = set(Faults.__dataclass_fields__)
    if not isinstance(d, dict) or set(d) - known:
        raise ConfigError(f"{where}: a table of {', '.join(sorted(known))}; got {d!r}")
    d = dict(d)
    d["blackouts"] = tuple(tuple(w) for w in d.get("blackouts", ()))
    return Faults(**d)


__all__ = ["Faults", "FaultDirection", "DirectionStats", "faults_from_dict"]
