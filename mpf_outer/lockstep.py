"""Lockstep simulation time over MAVLink: the messages, and the node's side of the handshake.

In a loopback run the SITL owns simulation time and advances it in ticks (of
``dt``, 25 ms by default); a node started with ``--lockstep`` has no clock of
its own: its time is the tick the SITL last announced. Each tick:

1. the SITL advances its vehicles and target to ``T_k = k dt`` and sends what
   they send (telemetry, target fixes, forwarded neighbour values), then a
   **clock** message to each node on its vehicle link;
2. the node handles everything that arrived since the previous clock at
   ``T_k``, runs :meth:`NodeCore.poll` at ``T_k``, sends what it has to say
   (its setpoint for this tick among it), then an **ack** of ``k``;
3. the SITL does not advance to ``k + 1`` until every node it knows has acked
   ``k``, or a bounded wall-clock wait has expired (counted, per node: a node
   that misses it is not waited for again until it acks again).

So a slow machine makes a run slower, never different, as with PX4's
lockstep scheduler or ArduPilot's JSON SITL (the physics answers each servo
packet with one state packet). Both messages are ``SYSTEM_TIME``, which is
what MAVLink has for "the sender's master clock":

* clock, SITL -> node: source (vehicle sysid, :data:`LOCKSTEP_COMPID`),
  ``time_unix_usec`` = ``T_k`` in microseconds of simulation time (not Unix
  time), ``time_boot_ms`` = ``k`` modulo :data:`TICK_MOD` (2**32 - 2, so a tick
  is never taken for HELLO or BYE);
* ack, node -> SITL: source (vehicle sysid, 191), the same two fields;
  ``time_boot_ms`` = :data:`HELLO` ("wait for me": before the first clock,
  and again while no clock comes) or :data:`BYE` (the node is stopping: "do
  not wait for me"). Only a HELLO makes a node one the SITL waits for; an ack
  from an address it does not know is ignored.

The clock comes from a component of its own, so that it never passes for the
autopilot's SYSTEM_TIME (the fleet time base), and it keeps coming while the
simulated autopilot is silent (rebooting): the node's time runs on as it
would at sea. A node without ``--lockstep`` ignores clocks (counted as
ignored), and a real autopilot never sends them, so nothing outside a
loopback run is affected.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma

SYSTEM_TIME_ID = M.MAVLINK_MSG_ID_SYSTEM_TIME       # the clock's and the ack's message id
LOCKSTEP_COMPID = M.MAV_COMP_ID_USER1       # the simulator's clock (a user component: MAVLink has no "simulator")
HELLO = 0xFFFFFFFF                          # ack before any clock: "I am here, wait for me"
BYE = 0xFFFFFFFE                            # ack on the way out: "do not wait for me"
TICK_MOD = (1 << 32) - 2                     # tick numbers on the wire: never HELLO or BYE


def clock_message(tick: int, t_s: float):
    return ma.system_time_message(t_s, tick % TICK_MOD)


def ack_message(tick: int, t_s: float):
    return ma.system_time_message(t_s, tick % TICK_MOD)


def hello_message():
    return ma.system_time_message(0.0, HELLO)


def bye_message():
    return ma.system_time_message(0.0, BYE)


def is_clock(msg, vehicle_sysid: int) -> bool:
    """Is ``msg`` the SITL's clock for this vehicle's node?"""
    return (msg.get_type() == "SYSTEM_TIME" and msg.get_srcComponent() == LOCKSTEP_COMPID
            and msg.get_srcSystem() == vehicle_sysid)


def clock_of(msg) -> tuple[int, float]:
    """(tick modulo :data:`TICK_MOD`, simulation time in s) of a clock message."""
    return int(msg.time_boot_ms), ma.system_time_s(msg) or 0.0


class NodeClock:
    """A node's time under lockstep: the latest tick announced, never going back.

    ``advance(msg)`` takes a clock message and says whether it moved time on
    (a duplicate or an older clock does not). ``t`` is None before the first.
    """

    def __init__(self):
        self.t: float | None = None
        self.tick: int | None = None
        self.clocks = 0                 # clock messages seen
        self.stale = 0                  # ...that did not move time on (duplicates, reordered)

    def advance(self, msg) -> bool:
        tick, t = clock_of(msg)
        self.clocks += 1
        if self.t is not None and t <= self.t:
            self.stale += 1
            return False
        self.t, self.tick = t, tick
        return True


__all__ = ["LOCKSTEP_COMPID", "HELLO", "BYE", "clock_message", "ack_message", "hello_message", "bye_message",
           "is_clock", "clock_of", "NodeClock"]
