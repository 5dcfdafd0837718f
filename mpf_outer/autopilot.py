"""The node's side of the conversation with its autopilot.

:class:`AutopilotSession` knows which autopilot it speaks to (the :mod:`profile <.profiles>`
its HEARTBEAT calls for, or the configured one), the mode and arming it reports, whether it has
sent its EKF origin (GPS_GLOBAL_ORIGIN: ArduPilot drops guided setpoints without one), and the
commands in flight: the telemetry streams asked for with MAV_CMD_SET_MESSAGE_INTERVAL (falling
back to REQUEST_DATA_STREAM when refused), the origin asked for again until it comes, and the
mode and arming commands, each acknowledged or retried (:class:`~.nodeparts.CommandQueue`).

It also keeps the engage rules: with ``auto_engage`` it asks for the guided mode and arms, once
(an operator who takes the vehicle to another mode keeps it until handing it back; the node
engages by itself again only after the autopilot restarts), and for a profile that must see
setpoints before its guided mode (PX4's OFFBOARD) only after ``pre_stream_s`` of them.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as M

from . import mavlink_adapter as ma
from .nodeparts import CommandQueue, Say
from .profiles import PROFILES, Profile, profile_from_heartbeat

# the telemetry the node needs, with intervals (s), and the REQUEST_DATA_STREAM group that carries each
STREAMS = ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.1, M.MAV_DATA_STREAM_POSITION),
           (M.MAVLINK_MSG_ID_ATTITUDE, 0.1, M.MAV_DATA_STREAM_EXTRA1),
           (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0, M.MAV_DATA_STREAM_EXTRA3))
ORIGIN_RETRY_S = 5.0            # no EKF origin yet: ask again this often
STREAM_REFRESH_S = 5.0          # a stream asked for by REQUEST_DATA_STREAM (no ACK): asked again this often
# ArduPilot's default streams the node never reads, stopped (interval -1) with ``quiet_streams``
QUIET_STREAMS = (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 M.MAVLINK_MSG_ID_VFR_HUD)


class AutopilotSession:
    """One autopilot's profile, mode, arming and EKF origin, and the commands to it.

    ``emit(msg)`` sends a message to it, ``say(Say)`` tells the operator.
    """

    HEARD, IGNORED, UNSUPPORTED = "heard", "ignored", "unsupported"   # what a HEARTBEAT was

    def __init__(self, sysid: int, profile: str = "auto", retry_s: float = 1.0, attempts: int = 3,
                 auto_engage: bool = False, pre_stream_s: float = 1.0, quiet_streams: bool = False, *, emit, say):
        self.sysid, self.emit, self.say = sysid, emit, say
        self.quiet_streams = quiet_streams
        self.auto_engage, self.pre_stream_s = auto_engage, pre_stream_s
        self.may_engage = auto_engage       # engage by ourselves (once: until the operator takes over)
        self._pre_stream_t = None           # since when hold setpoints stream before the guided mode
        self.profile: Profile | None = None if profile == "auto" else PROFILES[profile]
        self.mode = None                    # custom_mode of the last HEARTBEAT
        self.armed = False
        self.has_origin = False
        self.commands = CommandQueue(sysid, retry_s, attempts, emit=emit, say=say)
        self._streams_requested = False
        self._fallbacks: dict = {}          # stream group -> interval, asked for by REQUEST_DATA_STREAM
        self._fallback_sent = -math.inf
        self._origin_asked = 0.0
        self.turn_rate_max_dps = None       # the autopilot's own limit, once read
        self._limit_asked, self._limit_asks = -math.inf, 0

    # -- what it says -----------------------------------------------------------------
    def heartbeat(self, msg) -> str:
        """The autopilot's HEARTBEAT: its profile (the first time), mode and arming."""
        if msg.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER):
            return self.IGNORED
        if self.profile is None:
            self.profile = profile_from_heartbeat(msg.autopilot, msg.type)
            if self.profile is None:
                return self.UNSUPPORTED
        self.mode = msg.custom_mode
        self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        return self.HEARD

    def origin_heard(self) -> None:
        self.has_origin = True

    def ack(self, msg) -> None:
        self.commands.ack(msg)

    @property
    def in_guided_mode(self) -> bool:
        return self.profile.is_guided(self.mode)

    @property
    def guided(self) -> bool:
        """In the profile's guided mode and armed: setpoints will be obeyed."""
        return self.in_guided_mode and self.armed

    # -- what it is asked --------------------------------------------------------------
    @property
    def busy(self) -> bool:
        return self.commands.busy

    @property
    def next_due(self) -> float:
        return self.commands.next_due

    def pump(self, t: float) -> None:
        """Ask for the streams the first time, then send what is due."""
        if not self._streams_requested:
            self._request_streams()
        if self._fallbacks and self._fallback_sent == -math.inf:
            self._fallback_sent = t                 # (the first went out as the command failed)
        elif self._fallbacks and t - self._fallback_sent >= STREAM_REFRESH_S:
            self._fallback_sent = t                 # REQUEST_DATA_STREAM has no ACK: one lost on a lossy
            for stream, interval_s in self._fallbacks.items():      # link would leave the default rate for good
                self.emit(ma.request_data_stream(self.sysid, stream, interval_s))
        self._ask_limit(t)
        self.commands.pump(t)

    def _ask_limit(self, t: float) -> None:
        """Read the autopilot's turn-rate limit (three tries, 2 s apart: PARAM_VALUE may be lost)."""
        name = getattr(self.profile, "turn_rate_param", None)
        if name is None or self.turn_rate_max_dps is not None or self._limit_asks >= 3 or t - self._limit_asked < 2.0:
            return
        self._limit_asked, self._limit_asks = t, self._limit_asks + 1
        self.emit(ma.param_request_read(self.sysid, name))

    def param_value(self, msg, limits) -> Say | None:
        """A PARAM_VALUE: the turn-rate limit, said once when ``limits`` (the controller's) ask more."""
        val = ma.param_value(msg)
        name = getattr(self.profile, "turn_rate_param", None)
        if val is None or name is None or val[0] != name or self.turn_rate_max_dps is not None:
            return None
        self.turn_rate_max_dps = val[1]
        ours = math.degrees(limits.rate_max_rads)
        if 0.0 < val[1] < ours - 1e-6:
            return Say(f"mpf: [controller.limits] rate_max_rads asks {ours:.0f} deg/s of an autopilot that allows "
                       f"{val[1]:.0f} deg/s ({name}): the law's sharpest turns will be cut there",
                       M.MAV_SEVERITY_WARNING)
        return None

    def _request_streams(self) -> None:
        self._streams_requested = True
        for mid, interval_s, stream in STREAMS:
            def fallback(stream=stream, interval_s=interval_s, mid=mid):
                self.say(Say(f"mpf: no SET_MESSAGE_INTERVAL for {mid}; REQUEST_DATA_STREAM", M.MAV_SEVERITY_NOTICE))
                self.emit(ma.request_data_stream(self.sysid, stream, interval_s))
                self._fallbacks[stream] = interval_s          # and again every STREAM_REFRESH_S (pump)
            self.commands.enqueue(M.MAV_CMD_SET_MESSAGE_INTERVAL, *ma.message_interval_params(mid, interval_s),
                                  on_fail=fallback)
        self.commands.enqueue(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        if self.quiet_streams:          # on this link only (ArduPilot keeps message intervals per link)
            for mid in QUIET_STREAMS:
                self.commands.enqueue(M.MAV_CMD_SET_MESSAGE_INTERVAL, *ma.message_interval_params(mid, -1e-6))

    def ask_origin(self, t: float) -> None:
        """The origin is sent once, on request: a lost reply (or a lost request) is asked again."""
        if not self.has_origin and not self.busy and t - self._origin_asked > ORIGIN_RETRY_S:
            self._origin_asked = t
            self.commands.enqueue(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def set_mode(self, t: float, hold: bool = False) -> None:
        """Ask for the profile's guided mode (or its hold mode)."""
        self.commands.enqueue(M.MAV_CMD_DO_SET_MODE, *self.profile.set_mode_params(hold))
        self.commands.pump(t)

    def arm(self, t: float) -> None:
        self.commands.enqueue(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.commands.pump(t)

    def engage_step(self, t: float, fresh: bool) -> None:
        """Not in the guided mode and armed: ask for what is missing, when the rules allow."""
        prof = self.profile
        if not (prof.stream_before_mode and fresh):
            self._pre_stream_t = None
        elif self._pre_stream_t is None:
            self._pre_stream_t = t          # the caller streams hold setpoints from now
        if not self.may_engage or self.busy or not fresh:
            return
        if not self.in_guided_mode:
            streamed = self._pre_stream_t is not None and t - self._pre_stream_t >= self.pre_stream_s
            if not prof.stream_before_mode or streamed:
                self.set_mode(t)
        elif not self.armed:
            self.arm(t)

    def operator_took(self) -> Say | None:
        """The vehicle left the guided mode under us: we do not take it back by ourselves."""
        if not self.may_engage:
            return None
        self.may_engage = False
        return Say(f"mpf: the operator has the vehicle; select {self.profile.guided_name} to hand it back")

    def restarted(self) -> None:
        """It booted again: its default streams, no EKF origin yet, disarmed in its start-up mode."""
        self._streams_requested = False
        self._fallbacks.clear()
        self._fallback_sent = -math.inf
        self.has_origin = False
        self.may_engage = self.auto_engage


__all__ = ["AutopilotSession", "STREAMS", "ORIGIN_RETRY_S", "QUIET_STREAMS", "STREAM_REFRESH_S"]
