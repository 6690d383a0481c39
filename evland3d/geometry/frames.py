"""Frames of the vehicle: world NWU, MAVLink local NED, body FRD, and the camera mount.

World W is gravity-aligned with x north, y west, z up (NWU); MAVLink's local
frame is NED = (x, -y, -z). Body B is FRD. Shared by the simulator and the
vehicle-side code (execution, onboard).
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2 (along world -z; an accelerometer at rest reads it along +z)."""

_NED_FROM_WORLD = np.diag([1.0, -1.0, -1.0])

DEFAULT_MOUNT = np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""(4, 4) T_body_cam of the contract's default mount: looking down, image top
towards the nose (x_C = +y_B, y_C = -x_B, z_C = +z_B; the columns of the
rotation are the camera axes in body coordinates), camera at the body origin."""


# ---------------------------------------------------------------------------
# frame helpers


def ned_from_world(v) -> np.ndarray:
    """World NWU (3,) vector or point -> MAVLink local NED: (x, -y, -z)."""
    return _NED_FROM_WORLD @ np.asarray(v, dtype=np.float64)


def world_from_ned(v) -> np.ndarray:
    """MAVLink local NED (3,) -> world NWU: (x, -y, -z) (the map is its own inverse)."""
    return _NED_FROM_WORLD @ np.asarray(v, dtype=np.float64)


def wrap_pi(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (float(angle) + math.pi) % (2.0 * math.pi) - math.pi


def mavlink_yaw_from_world(yaw_rad: float) -> float:
    """World yaw (CCW about up) -> MAVLink NED yaw (clockwise from north), radians in [-pi, pi)."""
    return wrap_pi(-yaw_rad)


def world_yaw_from_mavlink(yaw_ned_rad: float) -> float:
    """MAVLink NED yaw (clockwise from north) -> world yaw (CCW about up), radians in [-pi, pi)."""
    return wrap_pi(-yaw_ned_rad)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_world_body(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """(3, 3) R_world_body of an FRD body in the NWU world.

    ``roll_rad``/``pitch_rad`` aerospace convention (roll > 0 right side down,
    pitch > 0 nose up), ``yaw_rad`` world-frame (CCW about up, 0 = north).
    Columns: the body's forward, right and down axes in world coordinates.
    """
    return _rz(yaw_rad) @ _ry(-pitch_rad) @ _rx(roll_rad) @ _NED_FROM_WORLD


def rotation_ned_body(roll_rad: float, pitch_rad: float, yaw_ned_rad: float) -> np.ndarray:
    """(3, 3) R_ned_body, ZYX Euler angles as in MAVLink (yaw clockwise from north)."""
    return _rz(yaw_ned_rad) @ _ry(pitch_rad) @ _rx(roll_rad)


def rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) float64 rotation matrix of the quaternion (x, y, z, w), normalised here.

    Scalar last, the order of ROS messages, TUM trajectories and scipy's ``Rotation.from_quat``;
    a (w, x, y, z) quaternion (Open3D, Eigen's constructor, MAVLink's ATTITUDE_QUATERNION) is
    passed as ``rotation_from_quaternion(q[1], q[2], q[3], q[0])``. The one definition of this
    conversion in evland3d. Raises ValueError for a non-finite or zero-length quaternion.
    """
    q = np.array([[x, y, z, w]], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("degenerate quaternion")
    return rotations_from_quaternions(q)[0]


def rotations_from_quaternions(q_xyzw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) float64 rotations of the (N, 4) quaternions (x, y, z, w), each normalised here.

    The vectorised form of ``rotation_from_quaternion`` (which calls it); the caller checks that no
    quaternion is degenerate (non-finite or of zero length).
    """
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R
