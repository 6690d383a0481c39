"""Pinhole back-projection and projection (camera frame: x right, y down, z forward)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from evland3d.types import CameraIntrinsics


@lru_cache(maxsize=8)
def _pixel_rays(intr: CameraIntrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the strided pixel grid.

    Returns (x_over_z, y_over_z), each (H//stride, W//stride) float32: a pixel
    (u, v) at depth Z back-projects to (x_over_z * Z, y_over_z * Z, Z).
    """
    u = np.arange(0, intr.width, stride, dtype=np.float32)
    v = np.arange(0, intr.height, stride, dtype=np.float32)
    xs = (u - intr.cx) / intr.fx
    ys = (v - intr.cy) / intr.fy
    x_over_z = np.broadcast_to(xs[None, :], (len(v), len(u))).copy()
    y_over_z = np.broadcast_to(ys[:, None], (len(v), len(u))).copy()
    x_over_z.setflags(write=False)
    y_over_z.setflags(write=False)
    return x_over_z, y_over_z


def backproject(depth_m: np.ndarray, intr: CameraIntrinsics, stride: int = 1,
                min_range_m: float = 0.0, max_range_m: float = np.inf) -> np.ndarray:
    """Back-project valid pixels of a depth image.

    depth_m: (H, W) float, metres along the optical axis, 0 = no return.
    Returns (N, 3) float32 points in the camera frame, metres; pixels outside
    [min_range_m, max_range_m] are dropped.
    """
    z = depth_m[::stride, ::stride]
    x_over_z, y_over_z = _pixel_rays(intr, stride)
    valid = (z > max(min_range_m, 0.0)) & (z <= max_range_m)
    zv = z[valid].astype(np.float32, copy=False)
    return np.stack((x_over_z[valid] * zv, y_over_z[valid] * zv, zv), axis=1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points; returns float64 (N, 3)."""
    R = T[:3, :3]
    return points @ R.T.astype(points.dtype, copy=False) + T[:3, 3]


def project(point_world: np.ndarray, T_world_cam: np.ndarray, intr: CameraIntrinsics) -> list[float] | None:
    """Pixel (u, v) of a world point in the image, or None if it is behind the camera."""
    T_cam_world = np.linalg.inv(T_world_cam)
    p = T_cam_world[:3, :3] @ np.asarray(point_world, float) + T_cam_world[:3, 3]
    if p[2] <= 1e-6:
        return None
    return [float(intr.fx * p[0] / p[2] + intr.cx), float(intr.fy * p[1] / p[2] + intr.cy)]
