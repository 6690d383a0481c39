"""Gravity alignment: the rotation that makes world +z point up.

Sources, in order of preference (docs/design.md step 1): the recording's pose; the
accelerometer (specific force reads +g along up when still); the dominant
RANSAC plane of the cloud (Open3D), its normal taken as up, pointing towards
the camera.
"""

from __future__ import annotations

import logging

import numpy as np

from evland3d.errors import FrameError
from evland3d.inputs import counted

log = logging.getLogger(__name__)

#: standard gravity (m/s^2)
G_MPS2 = 9.80665
#: specific-force magnitude of a usable gravity sample, in g: a hovering, descending or landing multirotor
#: reads about 1 g (a 0.5 g drop or a 2 g pull-up is already violent manoeuvring); outside it, the axes'
#: units or scale are wrong (0: a dead sensor, 100 g: cm/s^2 or a wrong scale), or the vehicle is no
#: landing one
SPECIFIC_FORCE_RANGE_G = (0.5, 2.0)
#: the share of a frame's points above the camera beyond which the gravity estimate is refused: a landing
#: camera looks down at the ground
MAX_SHARE_ABOVE = 0.5


def rotation_aligning_up(up_cam: np.ndarray) -> np.ndarray:
    """(3, 3) R_world_cam mapping the camera-frame unit vector ``up_cam`` to world +z.

    Yaw is fixed so that the camera's x axis projects onto world +x (or, when the
    camera x axis is vertical, the camera's y axis onto world -y).
    """
    up = np.asarray(up_cam, float)
    up = up / np.linalg.norm(up)
    x_cam = np.array([1.0, 0.0, 0.0])
    x_h = x_cam - up * (x_cam @ up)  # camera x, made horizontal
    if np.linalg.norm(x_h) < 1e-6:
        y_cam = np.array([0.0, -1.0, 0.0])
        x_h = np.cross(y_cam, up)
    ex = x_h / np.linalg.norm(x_h)
    ey = np.cross(up, ex)
    # rows are the world axes expressed in camera coordinates
    return np.stack((ex, ey, up), axis=0)


def specific_force_problem(accel: np.ndarray) -> str | None:
    """Why a specific-force sample (m/s^2) is no gravity reading (``SPECIFIC_FORCE_RANGE_G``), or None.

    The one definition every source's accelerometer goes through (the TUM file's lines, each frame's
    mean from any reader).
    """
    a = np.asarray(accel, float)
    n = float(np.linalg.norm(a))
    lo, hi = SPECIFIC_FORCE_RANGE_G
    if np.isfinite(n) and lo * G_MPS2 <= n <= hi * G_MPS2:
        return None
    return (
        f"specific force ({', '.join(f'{v:.4g}' for v in a)}) m/s^2 has magnitude {n:.4g} m/s^2 = {n / G_MPS2:.3g} g; "
        f"a hovering or landing camera reads {lo:g}-{hi:g} g (about 9.81 m/s^2): units, scale or a dead sensor?"
    )


def up_from_accel(accel_cam: np.ndarray, min_norm_mps2: float = 0.0) -> np.ndarray:
    """Unit up vector in the camera frame from a specific-force sample (m/s^2).

    FrameError if the sample's magnitude is implausible (``specific_force_problem``) or below
    ``min_norm_mps2`` (``gravity.accel_min_mps2``).
    """
    a = np.asarray(accel_cam, float)
    n = float(np.linalg.norm(a))
    problem = specific_force_problem(a)
    if problem is None and n < min_norm_mps2:
        problem = f"accelerometer magnitude {n:.4g} m/s^2 is below gravity.accel_min_mps2 = {min_norm_mps2:g}"
    if problem is not None:
        raise FrameError(f"accelerometer: {problem}")
    return a / n


#: what ``up_problem`` says is wrong, by where the up direction came from
UP_SOURCE_HINTS = {
    "accelerometer": "accelerometer sign or axes wrong?",
    "pose": "the pose turns the camera to look up: poses in another convention (world-to-camera instead of "
    "camera-to-world, or a body frame, not the camera's optical frame)?",
}


def up_problem(up: np.ndarray, points_rel: np.ndarray, source: str = "accelerometer") -> str | None:
    """Why ``up`` cannot be the camera's up, seeing ``points_rel`` (N, 3), or None.

    ``up`` and ``points_rel`` (metres, relative to the camera's centre) are in one frame: the camera's for an
    accelerometer's up, the world's (up = +z, points minus the camera's position) for a pose's.
    A landing camera looks down: when more than ``MAX_SHARE_ABOVE`` of the points it sees lie above
    it along ``up``, the estimate is upside down (``source``, a key of ``UP_SOURCE_HINTS``, is wrong)
    and every height, the ground's included, would come out mirrored.
    """
    pts = np.asarray(points_rel, float)
    if len(pts) == 0:
        return None
    u = np.asarray(up, float) / np.linalg.norm(up)
    share = float(np.mean(pts @ u > 0))
    if share <= MAX_SHARE_ABOVE:
        return None
    return (
        f"gravity points up: {UP_SOURCE_HINTS[source]} ({100 * share:.0f}% of the points seen would be "
        "above the camera; a landing camera looks down"
        + ("; the accelerometer must read +9.81 m/s^2 along up at rest)" if source == "accelerometer" else ")")
    )


def dominant_plane(
    points_cam: np.ndarray, voxel_m: float, distance_m: float, iterations: int, seed: int = 0
) -> tuple[np.ndarray, float, float]:
    """Largest plane of a camera-frame cloud by Open3D RANSAC.

    points_cam: (N, 3) metres, camera frame.
    Returns (normal, offset, inlier_fraction): unit normal n pointing towards the
    camera (n . p + offset = 0 on the plane, offset > 0 means the camera is on
    the normal's side), and the share of down-sampled points on the plane.
    """
    import open3d as o3d  # here: the readers use this module's accelerometer check without Open3D

    if len(points_cam) < 50:
        raise FrameError(f"only {counted(len(points_cam), 'point')}: too few to find the ground plane")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_cam, np.float64)))
    pcd = pcd.voxel_down_sample(voxel_m)
    if len(pcd.points) < 10:
        raise FrameError("too few points after down-sampling to find the ground plane")
    o3d.utility.random.seed(seed)
    model, inliers = pcd.segment_plane(
        distance_threshold=distance_m, ransac_n=3, num_iterations=iterations, probability=1.0
    )
    n = np.asarray(model[:3], float)
    d = float(model[3])
    norm = np.linalg.norm(n)
    if not (np.isfinite(norm) and norm > 1e-12 and np.isfinite(d)):  # collinear points: no plane
        raise FrameError("the points do not span a plane (degenerate ground-plane fit)")
    n, d = n / norm, float(d / norm)
    if d < 0:  # the camera (origin) must lie on the positive side: n points at it
        n, d = -n, -d
    return n, d, len(inliers) / len(pcd.points)


def gravity_pose(up_cam: np.ndarray, height_m: float = 0.0) -> np.ndarray:
    """(4, 4) T_world_cam for a camera with the given up vector, ``height_m`` above z=0."""
    T = np.eye(4)
    T[:3, :3] = rotation_aligning_up(up_cam)
    T[2, 3] = height_m
    return T


def tilt_deg(up_a: np.ndarray, up_b: np.ndarray) -> float:
    """Angle between two up vectors, degrees."""
    c = float(np.clip(np.dot(up_a, up_b) / (np.linalg.norm(up_a) * np.linalg.norm(up_b)), -1, 1))
    return float(np.degrees(np.arccos(c)))


#: the median angle (deg) between the up a pose file gives the camera and the accelerometer's up beyond which the
#: two disagree (one warning): the sample recording agrees to 0.3 deg, a hovering multirotor's vibration and
#: gentle manoeuvres tilt the specific force a degree or two; a pose file's world frame 6 deg off gravity moved the
#: site 0.5 m and put it 0.24 m above the floor without a word (h19)
POSE_ACCEL_TILT_DEG = 3.0


def pose_tilts_deg(R_world_cam: np.ndarray, accel_cam: np.ndarray) -> np.ndarray:
    """(N,) angles (deg) between the up each pose gives the camera (world +z in the camera frame: the third row
    of R_world_cam (N, 3, 3)) and the up of the specific force (N, 3) m/s^2 in the camera frame at that time."""
    up_pose = np.asarray(R_world_cam, float)[:, 2, :]
    a = np.asarray(accel_cam, float)
    c = np.einsum("ij,ij->i", up_pose, a) / (np.linalg.norm(up_pose, axis=1) * np.linalg.norm(a, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
