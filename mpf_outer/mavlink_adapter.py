"""The MAVLink mapping of the outer loop: setpoints out, poses and path variables in.

The only module where MAVLink's wire units (deg*1e7, cdeg, mm, cm/s, us)
appear; everything it hands back is SI in the fleet's NED frame.

Setpoints, per autopilot profile (the bytes are checked against what each
autopilot's source accepts, see tests/test_mavlink_adapter.py):

* ArduPilot Rover/Boat: ``SET_POSITION_TARGET_LOCAL_NED`` in
  ``MAV_FRAME_BODY_NED`` with type mask ``0x05C7`` (use vx, vy, vz and
  yaw_rate): vx = forward speed, vy = vz = 0, yaw_rate in rad/s, positive
  clockwise seen from above (NED). Any velocity-ignore bit (3-5) would make
  Rover ignore the speed and turn in place.
* ArduSub (GUIDED 4): the same message and mask; ``ArduSub/GCS_MAVLink_Sub.cpp``
  rotates a BODY_NED velocity by yaw and passes it with the yaw rate to
  ``guided_set_velocity`` (vz = 0: constant depth). This is how the planar law
  drives a Sub; the 3D law is not carried to ArduSub: its SET_ATTITUDE_TARGET
  handler never reads body rates and takes thrust as a climb rate.
* PX4 rover (OFFBOARD): PX4's differential rover takes speed = |(vx, vy)| and
  bearing = atan2(vy, vx) from a ``MAV_FRAME_LOCAL_NED`` velocity and ignores
  yaw and yaw rate, so the caller integrates the commanded heading from the
  yaw rate and the velocity vector along it is sent (mask ``0x09C7``, yaw set
  as well for other PX4 vehicles). PX4 only acts on it with ``MAV_FWDEXTSP``.
* 3D vehicles in general: ``SET_ATTITUDE_TARGET`` with body rates (p, q, r) and
  thrust as the forward speed over a speed scale, attitude ignored (no profile
  uses it yet).

Neighbour path variables travel in ``DEBUG_VECT`` (common.xml, so they cross
mavlink-router and autopilot links): ``name = "mpf_gamma"``,
``time_usec`` = the sender's fleet time in microseconds, ``x + y`` = gamma in
metres as a float32 pair (x = float32(gamma), y = float32(gamma - x)), which
keeps gamma to better than 1e-7 m relative -- 0.06 mm at 1e6 m, where one
float32 alone would only resolve 6 cm -- and ``z`` = gamma_dot (float32).
With ``adaptive_speed`` (coordination.ReferenceSpeed) each is followed by a second
``DEBUG_VECT``, ``name = "mpf_vref"``: ``time_usec`` = the fleet time at which the entry was
measured by its origin, ``x`` = the origin's progress speed (m/s), ``y`` = the origin's vehicle
id, ``z`` = 0 (reserved). A node that does not know the name ignores it, and a node whose
neighbours send none has only its own entry (it then behaves as without the option).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from .errors import MpfError

ROVER_TYPE_MASK = 0x05C7          # ignore position, acceleration, yaw; use velocity and yaw rate
PX4_ROVER_TYPE_MASK = 0x09C7      # ignore position, acceleration, yaw rate; use velocity and yaw
ATTITUDE_RATES_TYPE_MASK = M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
NEIGHBOUR_NAME = b"mpf_gamma"
REFERENCE_NAME = b"mpf_vref"
PX4_STOP_SPEED_MS = 1e-3

class SetpointError(MpfError, ValueError):
    """A setpoint that must not go on the wire (non-finite or outside its limits)."""


# -- time on the wire ----------------------------------------------------------------

def boot_ms(t_s: float) -> int:
    """A time in seconds as a ``time_boot_ms`` field (uint32, wraps after 49.7 days)."""
    return int(t_s * 1000) & 0xFFFFFFFF


def system_time_s(msg) -> float | None:
    """SYSTEM_TIME's Unix time in seconds (the fleet's time base), or None while the sender has none."""
    return msg.time_unix_usec * 1e-6 if msg.time_unix_usec > 0 else None


def system_time_message(t_unix_s: float, time_boot_ms: int):
    return M.MAVLink_system_time_message(int(round(t_unix_s * 1e6)), time_boot_ms)


def timesync_request(t_s: float):
    """A TIMESYNC request stamped with our clock ``t_s`` (``tc1 = 0``, ``ts1`` in ns)."""
    return M.MAVLink_timesync_message(0, int(round(t_s * 1e9)))


def timesync_answer(msg) -> tuple[float, int] | None:
    """(the answerer's clock in s, the ``ts1`` it echoes); None for a request (``tc1 = 0``)."""
    return None if msg.tc1 == 0 else (msg.tc1 * 1e-9, msg.ts1)


def timesync_stamp_s(ts1: int) -> float:
    """A TIMESYNC ``ts1`` (ns) in seconds."""
    return ts1 * 1e-9


# -- the node's own messages ----------------------------------------------------------

def onboard_heartbeat():
    """The node's HEARTBEAT: an onboard controller, no autopilot of its own, active."""
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                       0, 0, M.MAV_STATE_ACTIVE, 3)


def statustext(text: str, severity: int = M.MAV_SEVERITY_INFO):
    """STATUSTEXT, cut to the field's 50 bytes."""
    return M.MAVLink_statustext_message(severity, text.encode()[:50])


def named_value(t_s: float, name: bytes, value: float):
    return M.MAVLink_named_value_float_message(boot_ms(t_s), name, float(value))


def command_long(target_system: int, command: int, confirmation: int, params):
    return M.MAVLink_command_long_message(target_system, 1, command, confirmation, *params)


def message_interval_params(message_id: int, interval_s: float) -> tuple:
    """MAV_CMD_SET_MESSAGE_INTERVAL's param1-2: the message and its interval in microseconds."""
    return message_id, interval_s * 1e6


def request_data_stream(target_system: int, stream: int, interval_s: float):
    """The old REQUEST_DATA_STREAM for a stream group at about ``1 / interval_s`` Hz."""
    return M.MAVLink_request_data_stream_message(target_system, 1, stream, max(1, round(1.0 / interval_s)), 1)


def attitude_yaw(msg) -> tuple[float, float] | None:
    """ATTITUDE's (yaw, yaw rate) in rad and rad/s, or None when not finite or not an angle."""
    yaw, rate = float(msg.yaw), float(msg.yawspeed)
    if not (math.isfinite(yaw) and math.isfinite(rate) and abs(yaw) <= 4.0):
        return None
    return yaw, rate


# -- setpoints ----------------------------------------------------------------------------

def _check(speed_ms: float, rates, limits) -> None:
    vals = (speed_ms, *rates)
    if not all(math.isfinite(v) for v in vals):
        raise SetpointError(f"non-finite setpoint {vals}")
    tol = 1e-9
    if limits is not None:
        if not limits.speed_min_ms - tol <= speed_ms <= limits.speed_max_ms + tol:
            raise SetpointError(f"speed {speed_ms} outside [{limits.speed_min_ms}, {limits.speed_max_ms}]")
        if any(abs(r) > limits.rate_max_rads + tol for r in rates):
            raise SetpointError(f"rates {rates} outside +-{limits.rate_max_rads}")


def rover_setpoint(speed_ms: float, yaw_rate_rads: float, time_boot_ms: int, target_system: int,
                   target_component: int = 1, limits=None):
    """ArduPilot Rover/Boat: forward speed and yaw rate in BODY_NED, mask 0x05C7, vy = vz = 0."""
    _check(speed_ms, (yaw_rate_rads,), limits)
    return M.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, M.MAV_FRAME_BODY_NED, ROVER_TYPE_MASK,
        0.0, 0.0, 0.0, float(speed_ms), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rate_rads))


def px4_rover_setpoint(speed_ms: float, heading_rad: float, time_boot_ms: int, target_system: int,
                       target_component: int = 1, limits=None):
    """PX4 rover: the velocity vector along the commanded heading in LOCAL_NED, with that yaw."""
    _check(speed_ms, (0.0,), limits)
    if not math.isfinite(heading_rad):
        raise SetpointError(f"non-finite heading {heading_rad}")
    # PX4's differential rover steers to atan2(vy, vx): a zero vector would turn
    # it to face north, so a stop keeps a 1 mm/s vector along the heading.
    speed_ms = max(speed_ms, PX4_STOP_SPEED_MS)
    return M.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, M.MAV_FRAME_LOCAL_NED,
        PX4_ROVER_TYPE_MASK, 0.0, 0.0, 0.0, float(speed_ms * math.cos(heading_rad)),
        float(speed_ms * math.sin(heading_rad)), 0.0, 0.0, 0.0, 0.0, float(math.remainder(heading_rad, 2 * math.pi)),
        0.0)


def attitude_rates_setpoint(speed_ms: float, rates_rads, speed_scale_ms: float, time_boot_ms: int,
                            target_system: int, target_component: int = 1, limits=None):
    """ArduSub / 3D: body rates (p, q, r) and thrust = speed / speed_scale in [-1, 1], attitude ignored."""
    rates = tuple(float(r) for r in rates_rads)
    if len(rates) != 3:
        raise SetpointError(f"3 body rates needed, got {rates}")
    _check(speed_ms, rates, limits)
    if not speed_scale_ms > 0:
        raise SetpointError("speed_scale_ms must be > 0")
    thrust = min(max(speed_ms / speed_scale_ms, -1.0), 1.0)
    return M.MAVLink_set_attitude_target_message(int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component,
                                                 ATTITUDE_RATES_TYPE_MASK, [1.0, 0.0, 0.0, 0.0], *rates, thrust)


@dataclass(frozen=True)
class PoseFix:
    """A position fix in the fleet's NED frame; ``t_s`` is the sender's stamp in seconds.

    ``vel_ned_ms`` is NaN where the sender gives no velocity, ``heading_rad`` and
    ``yaw_rate_rads`` None where it gives none (or says they are not valid)."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_ms: np.ndarray
    heading_rad: float | None
    yaw_rate_rads: float | None = None


_WGS84_A = 6378137.0                        # semi-major axis, m
_WGS84_B = 6356752.31424518                 # semi-minor axis, m (pymap3d's WGS-84)
_FRAMES: dict = {}                          # origin -> (its ECEF, sin/cos of its lat and lon)


def _ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    a, b = _WGS84_A, _WGS84_B
    cl, sl = math.cos(lat_rad), math.sin(lat_rad)
    n = a * a / math.hypot(a * cl, b * sl)              # radius of curvature in the prime vertical
    return (n + alt_m) * cl * math.cos(lon_rad), (n + alt_m) * cl * math.sin(lon_rad), \
        (n * (b / a) ** 2 + alt_m) * sl


def geodetic2ned(lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float,
                 alt0_m: float) -> tuple[float, float, float]:
    """``pymap3d.geodetic2ned`` (WGS-84, degrees), its formulas exactly (ECEF difference rotated into the
    origin's NED), with the origin's ECEF and rotation worked out once per origin: a few microseconds
    instead of pymap3d's ten, on every message (the two agree to nanometres)."""
    key = (lat0_deg, lon0_deg, alt0_m)
    frame = _FRAMES.get(key)
    if frame is None:
        lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        frame = _FRAMES[key] = (_ecef(lat0, lon0, alt0_m), math.sin(lat0), math.cos(lat0), math.sin(lon0),
                                math.cos(lon0))
    (x0, y0, z0), slat, clat, slon, clon = frame
    x, y, z = _ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m)
    u, v, w = x - x0, y - y0, z - z0
    t = clon * u + slon * v
    return -slat * t + clat * w, -slon * u + clon * v, -(clat * t + slat * w)


def pose_from_global_position_int(msg, origin: tuple) -> PoseFix | None:
    """GLOBAL_POSITION_INT -> NED at the fleet origin (:func:`geodetic2ned`, on every message); None if unusable.

    lat = lon = 0 (no fix), out-of-range coordinates and non-finite values are
    rejected; hdg = 65535 (unknown) gives ``heading_rad = None``.
    """
    lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
    if (msg.lat == 0 and msg.lon == 0) or not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    n, e, d = geodetic2ned(lat, lon, msg.alt * 1e-3, *origin)
    if not all(math.isfinite(v) for v in (n, e, d)):
        return None
    heading = None if msg.hdg == 65535 else math.radians(msg.hdg * 0.01)
    return PoseFix(msg.time_boot_ms * 1e-3, np.array([n, e, d]),
                   np.array([msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01]), heading)


FT_POS, FT_VEL, FT_ATT_RATES = 1, 2, 8      # FOLLOW_TARGET est_capabilities bits 0, 1, 3


def pose_from_follow_target(msg, origin: tuple) -> PoseFix | None:
    """FOLLOW_TARGET -> NED at the fleet origin; None without a valid position.

    The heading comes from ``attitude_q`` (yaw of the NED-to-body quaternion) and
    the yaw rate from ``rates[2]`` only when the sender says attitude and rates are
    valid (bit 3; a NaN rate there means the sender has none); the velocity only
    when bit 1 is set (else NaN, with ``heading_rad`` then decided by the caller).
    """
    if not msg.est_capabilities & FT_POS:
        return None
    lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
    if (msg.lat == 0 and msg.lon == 0) or not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    alt = float(msg.alt) if math.isfinite(msg.alt) else 0.0
    n, e, d = geodetic2ned(lat, lon, alt, *origin)
    vel = np.array([float(v) for v in msg.vel]) if msg.est_capabilities & FT_VEL else np.full(3, np.nan)
    heading = rate = None
    if msg.est_capabilities & FT_ATT_RATES:
        w, x, y, z = (float(q) for q in msg.attitude_q)
        heading = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        if not math.isfinite(heading):
            heading = None
        rate = float(msg.rates[2])
    if not all(math.isfinite(v) for v in (n, e, d)):
        return None
    return PoseFix(msg.timestamp * 1e-3, np.array([n, e, d]), vel, heading, rate)


def target_yaw_rate(msg) -> float | None:
    """A target's ATTITUDE yawspeed (rad/s), or None when not finite."""
    rate = float(msg.yawspeed)
    return rate if math.isfinite(rate) else None


def boot_time_s(msg) -> float:
    """A message's ``time_boot_ms`` in seconds."""
    return msg.time_boot_ms * 1e-3


def neighbour_message(gamma_m: float, gamma_rate_ms: float, t_fleet_s: float):
    """DEBUG_VECT carrying a path variable to better than 1e-7 relative (see the module docstring)."""
    if not (math.isfinite(gamma_m) and math.isfinite(gamma_rate_ms) and math.isfinite(t_fleet_s)) or t_fleet_s < 0:
        raise SetpointError(f"non-finite neighbour value {(gamma_m, gamma_rate_ms, t_fleet_s)}")
    hi = float(np.float32(gamma_m))
    lo = float(np.float32(gamma_m - hi))
    return M.MAVLink_debug_vect_message(NEIGHBOUR_NAME, int(round(t_fleet_s * 1e6)), hi, lo, float(gamma_rate_ms))


def param_request_read(target_system: int, name: str):
    """PARAM_REQUEST_READ of one parameter by name (index -1), to the autopilot's component 1."""
    return M.MAVLink_param_request_read_message(target_system, 1, name.encode(), -1)


def param_value(msg) -> tuple[str, float] | None:
    """(name, value) of a PARAM_VALUE, or None when the value is not finite."""
    name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
    value = float(msg.param_value)
    return (name.rstrip("\0"), value) if math.isfinite(value) else None


def reference_message(origin_id: int, capability_ms: float, t_fleet_s: float):
    """DEBUG_VECT carrying one reference-speed entry (see the module docstring)."""
    if not (math.isfinite(capability_ms) and math.isfinite(t_fleet_s)) or t_fleet_s < 0 or capability_ms < 0:
        raise SetpointError(f"bad reference entry {(origin_id, capability_ms, t_fleet_s)}")
    return M.MAVLink_debug_vect_message(REFERENCE_NAME, int(round(t_fleet_s * 1e6)), float(capability_ms),
                                        float(origin_id), 0.0)


def debug_vect_name(msg) -> bytes:
    name = msg.name if isinstance(msg.name, bytes) else msg.name.encode()
    return name.rstrip(b"\0")


def reference_from_message(msg) -> tuple[int, float, float] | None:
    """(origin vehicle id, progress speed m/s, t_fleet_s) from an ``mpf_vref`` DEBUG_VECT, or None."""
    if debug_vect_name(msg) != REFERENCE_NAME:
        return None
    c, origin, t = float(msg.x), float(msg.y), msg.time_usec * 1e-6
    if not (math.isfinite(c) and math.isfinite(origin)) or c < 0.0 or origin != int(origin) or not 0 <= origin < 1 << 24:
        return None
    return int(origin), c, t


def neighbour_from_message(msg) -> tuple[float, float, float] | None:
    """(gamma_m, gamma_rate_ms, t_fleet_s) from a DEBUG_VECT, or None if it is not ours or not finite."""
    name = msg.name if isinstance(msg.name, bytes) else msg.name.encode()
    if name.rstrip(b"\0") != NEIGHBOUR_NAME:
        return None
    gamma = float(msg.x) + float(msg.y)
    vals = (gamma, float(msg.z), msg.time_usec * 1e-6)
    return vals if all(math.isfinite(v) for v in vals) else None
