"""Gravity alignment: the rotation that makes world +z point up.

Sources, in order of preference (docs/design.md step 1): the recording's pose; the
accelerometer (specific force reads +g along up when still); the dominant
RANSAC plane of the cloud (Open3D), its normal taken as up, pointing towards
the camera.
"""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d

from evland3d.errors import FrameError

log = logging.getLogger(__name__)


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


def up_from_accel(accel_cam: np.ndarray, min_norm_mps2: float) -> np.ndarray:
    """Unit up vector in the camera frame from a specific-force sample (m/s^2)."""
    a = np.asarray(accel_cam, float)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < min_norm_mps2:
        raise FrameError(f"accelerometer reading {a.tolist()} is not a usable gravity estimate")
    return a / n


def dominant_plane(
    points_cam: np.ndarray, voxel_m: float, distance_m: float, iterations: int, seed: int = 0
) -> tuple[np.ndarray, float, float]:
    """Largest plane of a camera-frame cloud by Open3D RANSAC.

    points_cam: (N, 3) metres, camera frame.
    Returns (normal, offset, inlier_fraction): unit normal n pointing towards the
    camera (n . p + offset = 0 on the plane, offset > 0 means the camera is on
    the normal's side), and the share of down-sampled points on the plane.
    """
    if len(points_cam) < 50:
        raise FrameError(f"only {len(points_cam)} points: too few to find the ground plane")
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
