"""Faults scheduled inside the SITL at simulation times: what an operator, a
rebooting autopilot or a GNSS glitch does to one entity, for fault-injection
runs (``mpf-fleet sitl --event ...``, ``fleet.memfleet``).

Syntax of one event (``ID`` a system id, ``T`` simulation seconds)::

    reboot:ID@T            the vehicle's autopilot restarts at T (3 s silent, then power-on state)
    mode:ID:NAME@T         its mode set at T as from an RC transmitter or a ground station
                           (NAME: HOLD, GUIDED, MANUAL, LOITER, ...)
    outlier:ID:DN,DE@T     the target's first fix at or after T is displaced DN m north, DE m east
"""

from __future__ import annotations

from dataclasses import dataclass

from mpf_outer.errors import ConfigError

from .rover import MODE_NAMES, RoverVehicle
from .target_link import TargetBroadcaster

MODES = {name: num for num, name in MODE_NAMES.items()}


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: str            # reboot | mode | outlier
    sysid: int
    arg: object = None   # the mode number, or the (north, east) displacement

    def __str__(self) -> str:
        if self.kind == "mode":
            return f"mode:{self.sysid}:{MODE_NAMES[self.arg]}@{self.t_s:g}"
        if self.kind == "outlier":
            return f"outlier:{self.sysid}:{self.arg[0]:g},{self.arg[1]:g}@{self.t_s:g}"
        return f"reboot:{self.sysid}@{self.t_s:g}"


def parse_event(text: str) -> Event:
    """One event from its text; a ConfigError that names what is wrong otherwise."""
    what, at, when = text.partition("@")
    parts = what.split(":")
    try:
        t_s = float(when)
        sysid = int(parts[1])
    except (ValueError, IndexError):
        raise ConfigError(f"event {text!r}: expected KIND:ID[:ARG]@T (see sitl/events.py)") from None
    if not at or not t_s >= 0.0 or not 1 <= sysid <= 255:
        raise ConfigError(f"event {text!r}: a time >= 0 s and a system id 1..255 are needed")
    kind = parts[0]
    if kind == "reboot" and len(parts) == 2:
        return Event(t_s, kind, sysid)
    if kind == "mode" and len(parts) == 3:
        if parts[2].upper() not in MODES:
            raise ConfigError(f"event {text!r}: unknown mode {parts[2]!r}; one of {', '.join(sorted(MODES))}")
        return Event(t_s, kind, sysid, MODES[parts[2].upper()])
    if kind == "outlier" and len(parts) == 3:
        try:
            dn, de = (float(x) for x in parts[2].split(","))
        except ValueError:
            raise ConfigError(f"event {text!r}: the displacement is DN,DE in metres") from None
        return Event(t_s, kind, sysid, (dn, de))
    raise ConfigError(f"event {text!r}: unknown kind; reboot:ID@T, mode:ID:NAME@T or outlier:ID:DN,DE@T")


class EventSchedule:
    """Applies each event once, when the simulation reaches its time (call it every tick)."""

    def __init__(self, events, entities: dict):
        self.pending = sorted(events, key=lambda e: e.t_s)
        self.entities = entities
        self.applied: list = []
        for e in self.pending:
            ent = entities.get(e.sysid)
            want = TargetBroadcaster if e.kind == "outlier" else RoverVehicle
            if not isinstance(ent, want):
                raise ConfigError(f"event {e}: no {'target' if want is TargetBroadcaster else 'vehicle'} "
                                  f"with system id {e.sysid}")

    def __call__(self, t: float) -> None:
        while self.pending and self.pending[0].t_s <= t + 1e-9:
            e = self.pending.pop(0)
            ent = self.entities[e.sysid]
            if e.kind == "reboot":
                ent.reboot()
            elif e.kind == "mode":
                ent.set_mode(e.arg)
            else:
                ent.displace_next_fix(*e.arg)
            self.applied.append((t, e))


__all__ = ["Event", "EventSchedule", "parse_event"]
