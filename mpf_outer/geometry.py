"""Frames and rotations shared by the core, the SITL and the fleet.

One horizontal frame: local NED (x north, y east, z down). Yaw is about down,
positive clockwise seen from above, as in MAVLink. Body frames are FRD
(x forward, y right, z down). ``R`` always maps body vectors into NED, so
``v_ned = R @ v_body`` and ``R_dot = R S(omega_body)`` as in eq. (1).

All angles are radians.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle into [-pi, pi)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def rot2(yaw_rad: float) -> np.ndarray:
    """Planar rotation from body (forward, right) into (north, east)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def skew(omega) -> np.ndarray:
    """The skew-symmetric matrix S(omega) of eq. (1).

    For a scalar ``omega`` (n = 2) this is ``[[0, -w], [w, 0]]``; for a
    3-vector it is the cross-product matrix, ``S(w) @ x == np.cross(w, x)``.
    """
    w = np.asarray(omega, dtype=float)
    if w.ndim == 0 or w.size == 1:
        wz = float(w.reshape(-1)[0])
        return np.array([[0.0, -wz], [wz, 0.0]])
    if w.shape != (3,):
        raise ValueError(f"skew: expected a scalar or a 3-vector, got shape {w.shape}")
    wx, wy, wz = w
    return np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])


def rot3(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body FRD to NED rotation from ZYX Euler angles (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_from_rot3(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a body-to-NED rotation, inverse of :func:`rot3`."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def so3_exp(omega_dt) -> np.ndarray:
    """Rotation matrix exp(S(phi)) for a rotation vector ``phi`` (Rodrigues)."""
    phi = np.asarray(omega_dt, dtype=float)
    angle = float(np.linalg.norm(phi))
    K = skew(phi)
    if angle < 1e-9:
        return np.eye(3) + K + 0.5 * (K @ K)
    a = math.sin(angle) / angle
    b = (1.0 - math.cos(angle)) / (angle * angle)
    return np.eye(3) + a * K + b * (K @ K)


def rotation(yaw_rad: float, dim: int) -> np.ndarray:
    """The rotation of a frame that only yaws (a surface target), in n = 2 or 3."""
    if dim == 2:
        return rot2(yaw_rad)
    if dim == 3:
        return rot3(0.0, 0.0, yaw_rad)
    raise ValueError(f"dim must be 2 or 3, got {dim}")
