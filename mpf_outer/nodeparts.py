"""The parts :class:`mpf_outer.node.NodeCore` is made of, each one job, pure (values and ``t`` in,
values out; no clock, no socket) and tested on its own:

* :class:`Pose`: the vehicle's own pose as the node last heard it;
* :class:`StampMapper` and :class:`VehicleClock`: a sender's stamps on the node's clock, and the
  autopilot's boot clock with its reboot and forged-stamp detection;
* :class:`CommandQueue`: COMMAND_LONGs one at a time, retried, acknowledged or given up;
* :class:`ControlGrid`: when the control steps are taken, phase-locked to the poses, and
  :class:`Every` for the node's other periodic messages;
* :class:`SeparationGuard`: slowing and stopping for a fleet vehicle ahead, and the nose-to-nose rule;
* :class:`TargetWatch`: is the target estimate one to follow (not silent, not implausibly fast)?
* :class:`EffectCheck`: does the vehicle do what its guided setpoints tell it?
* :class:`Reports`: what the node tells the others besides setpoints;
* :class:`Waiting`: what the node still waits for before it may engage, said when it is long.

What a part has to say to the operator it returns as :class:`Say` values; the node sends them
as STATUSTEXT (and its log).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma


class Say(NamedTuple):
    text: str
    severity: int = M.MAV_SEVERITY_INFO


class Pose(NamedTuple):
    """The vehicle's own pose: its sample time on the node's clock, NED position, yaw, ground
    velocity and yaw rate."""

    t_s: float
    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_ms: np.ndarray
    yaw_rate_rads: float


# -- clocks -------------------------------------------------------------------------

class StampMapper:
    """Maps a sender's timestamps onto the node's clock, de-jittered.

    The offset is the smallest ``t_rx - t_sent`` seen over the last ``window``
    messages: the least-delayed message is the best estimate of the clock
    offset, and network jitter only ever adds delay. A sender that restarts
    (its clock jumps back) is re-learnt within one window.
    """

    def __init__(self, window: int = 30):
        self._offsets = deque(maxlen=window)

    def __call__(self, t_sent: float, t_rx: float) -> float:
        self._offsets.append(t_rx - t_sent)
        return t_sent + min(self._offsets)

    @property
    def offset(self) -> float | None:
        """Our clock minus the sender's, or None before the first stamp."""
        return min(self._offsets) if self._offsets else None


class VehicleClock:
    """The autopilot's boot clock (``time_boot_ms``) on the node's clock.

    :meth:`check` judges a pose's stamp against the clock learnt so far: one off by more than
    ``gate_s`` (a corrupt or hostile stamp) is dropped and cannot skew the clock; ``confirm`` in
    a row that agree on a new clock are believed: behind the old one, the autopilot rebooted;
    ahead of it, its clock jumped (re-learnt).
    """

    OK, DROP, REBOOTED, JUMPED = "ok", "drop", "rebooted", "jumped"

    def __init__(self, gate_s: float = 2.0, confirm: int = 5):
        self.gate_s, self.confirm = gate_s, confirm
        self.mapper = StampMapper()
        self._candidate = None           # (offset, count) of stamps off the clock

    @property
    def offset(self) -> float | None:
        return self.mapper.offset

    def map(self, t_s: float, t: float) -> float:
        """The stamp ``t_s`` on the node's clock (least-delay mapping)."""
        return self.mapper(t_s, t)

    def check(self, t_s: float, t: float) -> str:
        ref = self.mapper.offset
        off = t - t_s
        if ref is None or abs(off - ref) < self.gate_s:
            self._candidate = None
            return self.OK
        cand = self._candidate
        count = cand[1] + 1 if cand is not None and abs(off - cand[0]) < 0.5 else 1
        self._candidate = (off if count == 1 else cand[0], count)
        if count < self.confirm:
            return self.DROP
        self._candidate = None
        self.mapper = StampMapper()
        return self.REBOOTED if off > ref else self.JUMPED


# -- commands -----------------------------------------------------------------------

@dataclass
class Command:
    command: int
    params: list
    on_fail: object = None
    t_sent: float = -math.inf
    attempts: int = 0


class CommandQueue:
    """COMMAND_LONGs to the autopilot, one in flight at a time: resent every ``retry_s`` (with
    ``confirmation`` counting up), given up after ``attempts``; an ACK other than ACCEPTED (or
    IN_PROGRESS) fails it, and a failed command's ``on_fail`` is called after saying why.

    ``emit(msg)`` sends, ``say(Say)`` tells the operator, in the order things happen (a failed
    command's fallback goes out after the words about it, and before the next command)."""

    def __init__(self, target_sysid: int, retry_s: float = 1.0, attempts: int = 3, *, emit, say):
        self.target_sysid, self.retry_s, self.attempts = target_sysid, retry_s, attempts
        self.emit, self.say = emit, say
        self._queue: deque = deque()
        self.pending: Command | None = None

    def enqueue(self, command: int, *params, on_fail=None) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._queue.append(Command(command, p, on_fail))

    @property
    def busy(self) -> bool:
        return self.pending is not None or bool(self._queue)

    @property
    def next_due(self) -> float:
        return math.inf if self.pending is None else self.pending.t_sent + self.retry_s

    def pump(self, t: float) -> None:
        """What is due at ``t``: a resend or a give-up, then the next command."""
        cmd = self.pending
        if cmd is not None and t - cmd.t_sent >= self.retry_s:
            if cmd.attempts >= self.attempts:
                self.pending = None
                self._failed(cmd, f"mpf: command {cmd.command} not acknowledged")
            else:
                self._send(cmd, t)
        if self.pending is None and self._queue:
            self.pending = self._queue.popleft()
            self._send(self.pending, t)

    def _send(self, cmd: Command, t: float) -> None:
        cmd.t_sent = t
        cmd.attempts += 1
        self.emit(ma.command_long(self.target_sysid, cmd.command, cmd.attempts - 1, cmd.params))

    def _failed(self, cmd: Command, why: str) -> None:
        self.say(Say(why, M.MAV_SEVERITY_WARNING))
        if cmd.on_fail is not None:
            cmd.on_fail()

    def ack(self, msg) -> None:
        """A COMMAND_ACK from the autopilot: the command in flight is done (or failed)."""
        cmd = self.pending
        if cmd is None or msg.command != cmd.command or msg.result == M.MAV_RESULT_IN_PROGRESS:
            return
        self.pending = None
        if msg.result != M.MAV_RESULT_ACCEPTED:
            self._failed(cmd, f"mpf: command {msg.command} refused ({msg.result})")


# -- the control steps ----------------------------------------------------------------

LATE_STEP_PERIODS = 0.75        # a control step this many periods after its grid instant is late (the loop
#                                 woke late; a pose a slow or lossy link made old is not the loop's lateness)


class ControlGrid:
    """One control step per period, on the grid instant :attr:`next`.

    A new pose arriving within half a period of the grid instant takes it at once, and without
    one the step is taken half a period late with the latest pose. The grid is phase-locked to
    the poses (each pose-driven step moves it by half the pose's offset, at most a tenth of a
    period), so poses come to arrive on it and the pose-to-setpoint latency is one computation;
    a pose stream faster than the control rate is decimated. The grid keeps the rate when the
    loop wakes late; a stall of more than a period restarts it.
    """

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz
        self.next = 0.0
        self.last = -math.inf

    def restart(self, t: float) -> None:
        """Engaged at ``t``: the first step is due now."""
        self.last, self.next = -math.inf, t

    def next_due(self, pose_new: bool) -> float:
        return self.next + (-0.5 if pose_new else 0.5) * self.period

    def take(self, t: float, pose_new: bool) -> tuple[bool, float] | None:
        """Is a step due at ``t``? None if not; else (late, engaged time since the last step)."""
        period, g = self.period, self.next
        if not ((pose_new and t + 1e-9 >= g - 0.5 * period) or t + 1e-9 >= g + 0.5 * period):
            return None
        late = t - g > LATE_STEP_PERIODS * period      # a starved loop (wall clock): the run is not the controller's
        engaged = min(t - self.last, 2.0 * period) if self.last > -math.inf else 0.0
        lock = max(-0.1 * period, min(0.1 * period, 0.5 * (t - g))) if pose_new else 0.0
        self.last = t
        self.next = g + period + lock if t < g + 1.5 * period else t + period
        return late, engaged

    def hold_tick(self, t: float) -> bool:
        """Not engaged, streaming hold setpoints: one per period, on no grid."""
        if t + 1e-9 < self.next:
            return False
        self.next = t + self.period
        return True


class Every:
    """A period on the node's clock: :meth:`due` at ``t`` says yes at most once per ``period_s``
    (within ``slack`` of the instant), and the next instant is :attr:`next`."""

    def __init__(self, period_s: float, slack: float = 1e-9):
        self.period_s, self.slack = period_s, slack
        self.next = 0.0

    def due(self, t: float) -> bool:
        if t + self.slack < self.next:
            return False
        self.next = t + self.period_s
        return True


# -- failsafes -----------------------------------------------------------------------

OTHERS_FRESH_S = 2.0            # another vehicle's position older than this does not count for separation
DEADLOCK_S = 10.0               # stopped for separation this long: the higher system id turns away


class SeparationGuard:
    """The speed factor (1 free, 0 stopped) and the yaw rate, for the nearest fleet vehicle ahead.

    Only a vehicle ahead (within 90 degrees of our heading) makes us yield, by distance:
    slower below ``slow_m``, stopped below ``min_m``. A stopped vehicle may still turn in place
    as the law asks. Two vehicles stopped nose to nose for ``DEADLOCK_S`` would wait for ever:
    the one with the higher system id then turns away from the other until it is no longer
    ahead, and drives off.
    """

    def __init__(self, sysid: int, min_m: float, slow_m: float, turn_rate_rads: float):
        self.sysid, self.min_m, self.slow_m, self.turn_rate_rads = sysid, min_m, slow_m, turn_rate_rads
        self.others: dict = {}              # sysid -> (t_rx, pos_ned) of other fleet vehicles
        self.active = False                 # slowing or stopped now
        self._stopped_since = None
        self._deadlock_said = False

    def heard(self, sysid: int, t: float, pos_ned_m) -> None:
        self.others[sysid] = (t, pos_ned_m)

    def step(self, t: float, pos, yaw: float, rate: float) -> tuple[float, float, list]:
        """(speed factor, yaw rate, :class:`Say` s) at ``t`` for our ``pos`` and ``yaw``."""
        if self.min_m <= 0.0:
            return 1.0, rate, []
        said = []
        fwd = (math.cos(yaw), math.sin(yaw))
        nearest, nearest_id, bearing = math.inf, None, 0.0
        for sysid, (t_rx, p) in self.others.items():
            if t - t_rx > OTHERS_FRESH_S:
                continue
            dn, de = float(p[0] - pos[0]), float(p[1] - pos[1])
            d = math.hypot(dn, de)
            if dn * fwd[0] + de * fwd[1] > 0.0 and d < nearest:
                nearest, nearest_id = d, sysid
                bearing = math.remainder(math.atan2(de, dn) - yaw, 2.0 * math.pi)
        lo, hi = self.min_m, self.slow_m
        factor = 1.0 if nearest >= hi else 0.0 if nearest <= lo else (nearest - lo) / (hi - lo)
        if (factor < 1.0) != self.active:
            self.active = factor < 1.0
            said.append(Say(f"mpf: separation {nearest:.1f} m: slowing", M.MAV_SEVERITY_WARNING) if self.active
                        else Say("mpf: separation restored"))
        if factor > 0.0:
            self._stopped_since = None
            return factor, rate, said
        if self._stopped_since is None:
            self._stopped_since = t
        if t - self._stopped_since > DEADLOCK_S and self.sysid > nearest_id:
            if not self._deadlock_said:
                self._deadlock_said = True
                said.append(Say(f"mpf: stopped {DEADLOCK_S:.0f} s nose to nose with {nearest_id}: turning away",
                                M.MAV_SEVERITY_WARNING))
            return 0.0, (-self.turn_rate_rads if bearing > 0.0 else self.turn_rate_rads), said
        return 0.0, rate, said


class TargetWatch:
    """Is the target estimate one to follow? Not when silent (no estimate: the estimator's own
    staleness) or implausibly fast (faster than ``max_speed_ms``: a bad fix or a wrong target).

    :meth:`judge` gives the estimate (or None) and, when the verdict's kind changes, what to say
    and whether the target was just lost (for the ``loiter`` action's one mode command).
    """

    SILENT, IMPLAUSIBLE = "silent", "implausible"

    def __init__(self, max_speed_ms: float, action: str):
        self.max_speed_ms, self.action = max_speed_ms, action
        self.lost = False
        self._kind = None

    def valid(self, est) -> tuple[object, str | None, str | None]:
        """(the estimate or None, the kind of fault or None, its words)."""
        if est is None:
            return None, self.SILENT, self.SILENT
        speed = math.hypot(*est.vel_ned_ms[:2])
        if speed > self.max_speed_ms:
            return None, self.IMPLAUSIBLE, f"{self.IMPLAUSIBLE} ({speed:.1f} m/s)"
        return est, None, None

    def judge(self, est) -> tuple[object, str | None, Say | None, bool]:
        """(estimate to follow or None, kind of fault, what to say on a change, just lost)."""
        est, kind, words = self.valid(est)
        said, just_lost = None, False
        if kind != self._kind:
            self._kind = kind
            if kind is not None:
                said = Say(f"mpf: target {words}: {self.action}", M.MAV_SEVERITY_WARNING)
                just_lost = not self.lost
            else:
                said = Say("mpf: target back: following")
            self.lost = kind is not None
        return est, kind, said, just_lost


class SaturationWatch:
    """Tell the operator, once, when the law has been saturated for ``hold_s`` (the sea asks more
    than the vehicle can give: it will fall behind its point), and once when it has been free
    of it for ``hold_s`` again. Saturated means :attr:`Setpoint.saturated` (clamped, turning
    round, or slew-limited) in at least 80 % of the steps of the last ``hold_s``; free, in at
    most 20 %. A warning names the largest speed and rate the law asked in that window against
    the limits."""

    def __init__(self, hold_s: float = 5.0):
        self.hold_s = hold_s
        self.saturated = False
        self.episodes = 0
        self._steps: deque = deque()           # (t, saturated, law speed, law rate)
        self._since = None

    def add(self, t: float, sp, limits) -> Say | None:
        """The setpoint ``sp`` of the step at ``t``; what to say when the verdict changes."""
        if getattr(sp, "mode", "law") not in ("law", "turning"):
            self._steps.clear()                 # a stop (no target, bad input) is not saturation
            return None
        rates = getattr(sp, "law_rates_rads", ())
        self._steps.append((t, bool(getattr(sp, "saturated", False)), getattr(sp, "law_speed_ms", sp.speed_ms),
                            rates[-1] if rates else 0.0))
        while self._steps and self._steps[0][0] < t - self.hold_s:
            self._steps.popleft()
        if t - self._steps[0][0] < 0.95 * self.hold_s:
            return None                          # not a full window yet
        share = sum(s[1] for s in self._steps) / len(self._steps)
        if not self.saturated and share >= 0.8:
            self.saturated, self._since = True, t
            self.episodes += 1
            v = max(s[2] for s in self._steps)
            r = max(abs(s[3]) for s in self._steps)
            return Say(f"mpf: saturated for {self.hold_s:.0f} s (clamped, slew-limited or turning round): the law "
                       f"asks up to {v:.2f} m/s and {math.degrees(r):.0f} deg/s against {limits.speed_max_ms:.2f} m/s "
                       f"and {math.degrees(limits.rate_max_rads):.0f} deg/s", M.MAV_SEVERITY_WARNING)
        if self.saturated and share <= 0.2:
            self.saturated = False
            return Say(f"mpf: no longer saturated (after {t - self._since:.0f} s)")
        return None


class EffectCheck:
    """Guided setpoints are never acknowledged: compare what the vehicle does with what it is told.

    Over a sliding ``window_s``, judged only once engaged for two windows and only over a window
    in which the command asked for motion throughout (a vehicle accelerating from a stop is not
    ignoring anything): achieved speed or turn rate under 30 % of the commanded is reported, once
    per engagement.
    """

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._rows: deque = deque()          # (t, cmd speed, |cmd rate|, ground speed, |yaw rate|)
        self._sums = [0.0, 0.0, 0.0, 0.0]    # of the last four columns over the window, kept as rows come and go
        self._slow = self._straight = 0      # rows commanding under 0.5 m/s / under 0.1 rad/s
        self._since = 0.0
        self.reported = False

    def engaged(self, t: float) -> None:
        self._rows.clear()
        self._sums = [0.0, 0.0, 0.0, 0.0]
        self._slow = self._straight = 0
        self._since, self.reported = t, False

    def _count(self, row, sign: int) -> None:
        sums = self._sums
        for k in range(4):
            sums[k] += sign * row[k + 1]
        self._slow += sign * (row[1] <= 0.5)
        self._straight += sign * (row[2] <= 0.1)

    def add(self, t: float, speed: float, rate: float, achieved: tuple) -> Say | None:
        row = (t, speed, abs(rate), achieved[0], abs(achieved[1]))
        self._rows.append(row)
        self._count(row, 1)
        while self._rows and self._rows[0][0] < t - self.window_s:
            self._count(self._rows.popleft(), -1)
        if self.reported or t - self._since < 2.0 * self.window_s:
            return None
        n = len(self._rows)
        cmd_v, cmd_r, ach_v, ach_r = (x / n for x in self._sums)
        what = []
        if not self._slow and ach_v < 0.3 * cmd_v:
            what.append(f"speed {ach_v:.2f}/{cmd_v:.2f} m/s")
        if not self._straight and ach_r < 0.3 * cmd_r:
            what.append(f"turn {ach_r:.2f}/{cmd_r:.2f} rad/s")
        if not what:
            return None
        self.reported = True
        return Say("mpf: vehicle ignores setpoints: " + ", ".join(what), M.MAV_SEVERITY_WARNING)


# -- reports ---------------------------------------------------------------------------

class Reports:
    """What the node tells the others besides setpoints: NAMED_VALUE_FLOAT values for the ground
    station every ``operator_period_s``, its path variable for its neighbours every
    ``neighbour_period_s`` (stamped in the fleet's time base), and which neighbours it hears."""

    def __init__(self, operator_period_s: float, neighbour_period_s: float, has_neighbours: bool):
        self._operator, self._neighbours = Every(operator_period_s), Every(neighbour_period_s)
        self.has_neighbours = has_neighbours
        self.live: set = set()

    def operator(self, t: float, values) -> list:
        """``values``: (name, value) pairs, a callable so that they are only worked out when due."""
        if not self._operator.due(t):
            return []
        return [ma.named_value(t, name, value) for name, value in values() if math.isfinite(value)]

    def neighbour(self, t: float, gamma: float, gamma_dot: float, fleet_offset_s: float | None,
                  reference=None) -> list:
        """The path variable's DEBUG_VECT when due, and the reference-speed entry ``reference``
        ``(origin, c, t_origin)`` if given (raises :class:`~.mavlink_adapter.SetpointError` for a
        value that must not go out)."""
        if not self.has_neighbours or not self._neighbours.due(t):
            return []
        off = fleet_offset_s if fleet_offset_s is not None else 0.0
        out = [ma.neighbour_message(gamma, gamma_dot, t - off)]
        if reference is not None:
            origin, c, t_origin = reference
            out.append(ma.reference_message(origin, c, t_origin - off))
        return out

    def heard(self, live: set) -> list:
        """What to say of the neighbours that fell silent or were heard since the last call."""
        said = [Say(f"mpf: neighbour {j} silent: dropped", M.MAV_SEVERITY_NOTICE) for j in sorted(self.live - live)]
        said += [Say(f"mpf: neighbour {j} heard: joined") for j in sorted(live - self.live)]
        self.live = live
        return said


class Waiting:
    """What the node waits for before it may engage: said once it has waited ``say_after_s``,
    and again whenever the list changes."""

    def __init__(self, say_after_s: float = 10.0):
        self.say_after_s = say_after_s
        self.start()

    def start(self) -> None:
        """A new wait (a restart)."""
        self.began = self._since = self._said = None

    def began_at(self, t: float) -> float:
        """When this wait began (its first call)."""
        if self.began is None:
            self.began = t
        return self.began

    def missing(self, t: float, missing: list) -> Say | None:
        """What to say of the ``missing`` things at ``t`` (nothing missing: nothing to say)."""
        if not missing:
            return None
        if self._since is None:
            self._since = t
        elif t - self._since > self.say_after_s and missing != self._said:
            self._said = missing
            return Say("mpf: waiting for " + ", ".join(missing), M.MAV_SEVERITY_NOTICE)
        return None


__all__ = ["Say", "Pose", "StampMapper", "VehicleClock", "Command", "CommandQueue", "ControlGrid", "Every",
           "SeparationGuard",
           "TargetWatch", "SaturationWatch", "EffectCheck", "Reports", "Waiting", "OTHERS_FRESH_S", "DEADLOCK_S"]
