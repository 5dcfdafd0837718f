"""The autopilot link's latency, measured, and the vehicle's pose predicted over it.

A node on a companion computer sees its autopilot within a millisecond; a node
on a ground computer sees it across a radio, 100-300 ms each way. A pose that
is ``d_up`` old when it arrives, and a setpoint that takes ``d_down`` to act,
put ``d_up + d_down`` of dead time inside the control loop, and the law (which
assumes none) then limit-cycles on its yaw rate: at 200 ms each way the
loopback fleet's MPF error p95 rose from 0.3 m to 2.2 m, a quarter of its
setpoints saturated. Two pieces remove that dead time, the way a Smith
predictor does:

* :class:`TimeSync` measures the link with MAVLink ``TIMESYNC`` round trips
  (``tc1 = 0``, ``ts1`` = our clock in ns; ArduPilot and PX4 answer with
  ``tc1`` = their boot clock in ns, ``ts1`` echoed, as the project's SITL
  does). The round-trip time of the fastest recent exchange gives the
  autopilot's clock offset, NTP-style (assuming a symmetric link); the median
  round trip gives the typical one-way delay ``rtt / 2``.
* :class:`PosePredictor` dead-reckons a pose from its own sample time to the
  instant a setpoint sent now takes effect (now + ``rtt / 2``), with the yaw
  rates already sent and still in flight (a command sent at ``t`` acts from
  ``t + rtt / 2``) and the measured ground velocity turned with the heading.
  The law then runs at that instant, on that pose, with the target predicted
  to it.

Without a TIMESYNC answer the node runs as before (the pose's least-delay
stamp, no delay assumed): a missing answer costs the compensation, nothing
else. The pose's age is capped at ``max_horizon_s`` (the own-telemetry timeout,
past which the node stops streaming anyway), and carried on over the link's
one-way delay from there: the horizon is at most ``max_horizon_s + d_down``, so
that a pose the node still takes is never carried short of the instant it acts.
"""

from __future__ import annotations

import bisect
import math
import statistics
from collections import deque

from . import mavlink_adapter as ma

TIMESYNC_PERIOD_S = 1.0
CLOCK_JUMP_S = 1.0          # an offset this far from the last: the autopilot restarted, start afresh


class TimeSync:
    """Round trips to one autopilot: its clock offset and the link's delay, on our clock (seconds)."""

    def __init__(self, window: int = 15, period_s: float = TIMESYNC_PERIOD_S):
        self.period_s = period_s
        self._samples: deque = deque(maxlen=window)    # (rtt, offset = ours - theirs)
        self._outstanding: deque = deque(maxlen=8)     # ts1 values we sent and have not heard back
        self._next = 0.0
        self.replies = 0

    def request(self, t: float):
        """A TIMESYNC request when one is due, else None."""
        if t < self._next:
            return None
        self._next = t + self.period_s
        msg = ma.timesync_request(t)
        self._outstanding.append(msg.ts1)
        return msg

    def reply(self, msg, t: float) -> bool:
        """Take a TIMESYNC answer heard at ``t``; False if it answers no request of ours."""
        answer = ma.timesync_answer(msg)
        if answer is None or answer[1] not in self._outstanding:
            return False
        t_remote, ts1 = answer
        self._outstanding.remove(ts1)
        t_sent = ma.timesync_stamp_s(ts1)
        rtt = t - t_sent
        if not (0.0 <= rtt < 10.0):
            return False
        offset = t_sent + 0.5 * rtt - t_remote
        if self._samples and abs(offset - self.offset_s) > CLOCK_JUMP_S + rtt:
            self._samples.clear()
        self._samples.append((rtt, offset))
        self.replies += 1
        return True

    @property
    def rtt_s(self) -> float | None:
        """The median round trip of the recent exchanges, or None before the first."""
        return statistics.median(r for r, _ in self._samples) if self._samples else None

    @property
    def offset_s(self) -> float | None:
        """Our clock minus the autopilot's, from the fastest recent exchange."""
        return min(self._samples)[1] if self._samples else None


class PosePredictor:
    """Dead-reckons the vehicle over the link's latency with the yaw rates already sent."""

    def __init__(self, max_horizon_s: float = 1.0, history_s: float = 5.0, step_s: float = 0.02):
        self.max_horizon_s = max_horizon_s
        self.step_s = step_s
        self._history_s = history_s
        self._sent: deque = deque()          # (t_sent, yaw rate) of the setpoints sent

    def sent(self, t: float, yaw_rate: float) -> None:
        self._sent.append((t, yaw_rate))
        while self._sent and self._sent[0][0] < t - self._history_s:
            self._sent.popleft()

    def clear(self) -> None:
        self._sent.clear()

    def _rate_at(self, times: list, tau: float, d_down: float, measured: float) -> float:
        """The yaw rate acting at ``tau``: the last setpoint sent by ``tau - d_down``, else the measured."""
        k = bisect.bisect_right(times, tau - d_down + 1e-9) - 1
        return self._sent[k][1] if k >= 0 else measured

    def predict(self, t_sample: float, pos, yaw: float, vel_ned, rate_measured: float,
                t_act: float, d_down: float):
        """The pose ``(pos, yaw)`` sampled at ``t_sample``, carried to ``t_act``."""
        horizon = min(max(0.0, t_act - t_sample), self.max_horizon_s + d_down)
        n = max(1, math.ceil(horizon / self.step_s)) if horizon > 0.0 else 0
        north, east = float(pos[0]), float(pos[1])
        vn, ve = float(vel_ned[0]), float(vel_ned[1])
        dpsi = 0.0
        h = horizon / n if n else 0.0
        times = [ts for ts, _ in self._sent]
        for k in range(n):
            tau = t_sample + k * h
            r = self._rate_at(times, tau, d_down, rate_measured)
            mid = dpsi + 0.5 * r * h                      # the heading change at the step's middle
            c, s = math.cos(mid), math.sin(mid)
            north += (c * vn - s * ve) * h
            east += (s * vn + c * ve) * h
            dpsi += r * h
        psi = math.remainder(yaw + dpsi, 2.0 * math.pi)
        return t_sample + horizon, (north, east), psi


__all__ = ["TimeSync", "PosePredictor", "TIMESYNC_PERIOD_S"]
