"""Reference per-point stages: the plain numpy formulation the compiled stages must reproduce.

Used by tests/test_point_stages.py (equivalence at every stride) and
scripts/bench.py (the speed ratio on the same frames). Not used by the package.
"""

from __future__ import annotations

from functools import lru_cache
from unittest import mock

import numpy as np

from evland3d.mapping.height_field import HeightField
from evland3d.pipeline import SitePipeline


@lru_cache(maxsize=8)
def _pixel_rays(intr, stride):
    u = np.arange(0, intr.width, stride, dtype=np.float32)
    v = np.arange(0, intr.height, stride, dtype=np.float32)
    xs = (u - intr.cx) / intr.fx
    ys = (v - intr.cy) / intr.fy
    x_over_z = np.broadcast_to(xs[None, :], (len(v), len(u))).copy()
    y_over_z = np.broadcast_to(ys[:, None], (len(v), len(u))).copy()
    return x_over_z, y_over_z


def backproject(depth_m, intr, stride=1, min_range_m=0.0, max_range_m=np.inf):
    """(N, 3) float32 camera-frame points of the in-range pixels (cached (H, W) ray tables, boolean masks)."""
    z = depth_m[::stride, ::stride]
    x_over_z, y_over_z = _pixel_rays(intr, stride)
    valid = (z > max(min_range_m, 0.0)) & (z <= max_range_m)
    zv = z[valid].astype(np.float32, copy=False)
    return np.stack((x_over_z[valid] * zv, y_over_z[valid] * zv, zv), axis=1)


def transform_points(T, points):
    """(N, 3) float64: ``points @ R.T + t`` (float32 matmul for float32 points)."""
    R = T[:3, :3]
    return points @ R.T.astype(points.dtype, copy=False) + T[:3, 3]


def build_height_field(points_world, origin_xy, resolution_m, shape, min_points, margin=0):
    """Cell statistics by boolean masks, a window from min/max and np.bincount."""
    ny, nx = shape
    ix = np.floor((points_world[:, 0] - origin_xy[0]) * (1.0 / resolution_m)).astype(np.int32)
    iy = np.floor((points_world[:, 1] - origin_xy[1]) * (1.0 / resolution_m)).astype(np.int32)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    if not np.any(inside):
        return None
    ix, iy = ix[inside], iy[inside]
    x0, x1 = max(int(ix.min()) - margin, 0), min(int(ix.max()) + 1 + margin, nx)
    y0, y1 = max(int(iy.min()) - margin, 0), min(int(iy.max()) + 1 + margin, ny)
    w = x1 - x0
    flat = (iy - y0) * w + (ix - x0)
    n_cells = (y1 - y0) * w
    z = points_world[inside, 2]
    count = np.bincount(flat, minlength=n_cells).astype(np.int32)
    sum_z = np.bincount(flat, weights=z, minlength=n_cells)
    observed = count >= min_points
    mean_z = np.full(n_cells, np.nan)
    mean_z[observed] = sum_z[observed] / count[observed]
    sh = (y1 - y0, w)
    return HeightField((slice(y0, y1), slice(x0, x1)), count.reshape(sh), mean_z.reshape(sh), observed.reshape(sh))


class ReferencePipeline(SitePipeline):
    """SitePipeline with the reference per-point stages: camera-frame points (C order), then the pose."""

    def world_points(self, frame):
        if frame.depth_m is None:
            return super().world_points(frame)
        c = self.cfg.cloud
        pts_cam = backproject(frame.depth_m, frame.intrinsics, c.pixel_stride, c.min_range_m, c.max_range_m)
        T, source = self.camera_pose(frame, pts_cam)
        return transform_points(T, pts_cam), T, source

    def step(self, frame):
        with mock.patch("evland3d.pipeline.build_height_field", build_height_field):
            return super().step(frame)
