"""Peer baseline: a robot-centric elevation map with a traversability filter chain and a footprint check.

What many users reach for instead of a dedicated landing method: ANYbotics'
``elevation_mapping`` (BSD-3-Clause, https://github.com/ANYbotics/elevation_mapping)
for the height map, then the traversability filters of
``leggedrobotics/traversability_estimation`` (BSD-3-Clause) on top of
``grid_map`` (https://github.com/ANYbotics/grid_map), then a circular
footprint check; the site is the most traversable feasible cell.

1. Sensor model (``elevation_mapping/src/sensor_processors/StructuredLightSensorProcessor.cpp``):
   per point, std in the sensor's normal (depth) direction
   ``a + b (Z - c)^2 + d Z^e`` and lateral std ``lateral_factor * Z``; the
   height variance is ``J diag(lat^2, lat^2, normal^2) J^T`` with ``J`` the map
   z axis in the sensor frame (robot-pose covariance is not modelled). Here
   ``b`` is the simulated camera's ``range_sigma_per_m2`` (std = k Z^2, the
   D435 model of :mod:`evland3d.sim.depth_camera`), a = c = d = 0, and
   ``lateral_factor`` 0 (the simulator adds no lateral noise).
2. Fusion (``elevation_mapping/src/ElevationMap.cpp``, ``ElevationMap::add``):
   per point, in cloud order, in its cell: an empty cell takes the point;
   else if the Mahalanobis distance ``|z - h| / sqrt(var)`` is below
   ``mahalanobis_distance_threshold`` the 1-D Kalman update
   ``h = (var z + var_p h) / (var + var_p)``, ``var = var var_p / (var + var_p)``;
   else ``var += multi_height_noise``. Then ``clean()``: variances below
   ``min_variance`` are raised to it, cells above ``max_variance`` are
   cleared. Defaults of ``ElevationMapping::readParameters``: min_variance
   0.003^2, max_variance 0.03^2, mahalanobis_distance_threshold 2.5,
   multi_height_noise 0.003^2 m^2. The map is robot-centric, world-aligned,
   and moves by whole cells (``grid_map::GridMap::move``).
3. Traversability (``traversability_estimation/config/default.yaml`` chain):
   surface normals by PCA of the cell heights within ``estimation_radius``
   (the eigenvector of the smallest eigenvalue, as ``computeSurfaceNormals``),
   slope = acos(n_z); step = highest minus lowest height within the step
   window; roughness = the plane-fit residual std, ``sqrt(sum d^2 / (N - 1))``.
   Each filter maps its value v to ``1 - v / critical`` below its critical
   value and to 0 (not traversable) above; the traversability is their
   weighted mean with weights (slope, step, roughness) = (2, 2, 1).
4. Footprint (``TraversabilityMap::isTraversable`` for a circular footprint):
   every cell within ``radius + 0.15 m`` of the centre must pass every filter;
   the footprint's traversability is the mean over those cells. The site is
   the feasible cell of highest footprint traversability (ties: the nearest
   to the vehicle), committed as soon as one exists.

The parameters are the config section ``baselines.elevation_map``
(:class:`evland3d.assessment.baseline_params.ElevationMapParams`).

Scaling to this vehicle and sensor, and differences from the code:

- The map resolution is 0.1 m (the main method's grid cell; the demos use
  0.01-0.1 m for legged robots). The estimation radii of default.yaml (0.1 m
  normals, 0.05 m roughness, 0.08 m step windows) are smaller than or equal
  to one cell here, so all three use 0.1 m (a cell and its 4 neighbours).
- Critical values: default.yaml's are a walking robot's (slope 0.61 rad =
  35 deg, step 0.12 m); they are scaled to a landing multirotor's tolerance,
  the one the evaluation's ground truth uses: slope 10 deg, step 0.05 m. The
  roughness critical value 0.02 m is kept. All three are swept.
- Unknown cells in the footprint fail it (traversability_estimation counts
  them as ``traversability_default`` 0.5, traversable: not acceptable for a
  landing).
- The raw map is used; ``ElevationMap::fuse`` (smoothing by horizontal
  variance, which grows only with robot motion uncertainty, not modelled
  here) is left out. The step filter's second window (``critical_cell_number``)
  is left out: one cell above the critical step is enough to fail.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from evland3d.assessment.baseline_params import ElevationMapParams
from evland3d.assessment.baselines import BaselineResult, frame_depth_pose
from evland3d.assessment.cues import disk_mask
from evland3d.geometry.camera import backproject, transform_points
from evland3d.mapping.belief_grid import shifted
from evland3d.types import Candidate, Frame

if TYPE_CHECKING:
    from evland3d.config import CloudConfig, Config

__all__ = ["ElevationMapBaseline", "ElevationMapParams", "fuse_points", "traversability"]


def fuse_points(
    h: np.ndarray, var: np.ndarray, cell: np.ndarray, z: np.ndarray, var_p: np.ndarray, p: ElevationMapParams
) -> None:
    """``ElevationMap::add`` for one cloud, in place on the flat (n*n,) layers ``h`` (m) and ``var`` (m^2).

    cell: (N,) flat cell index per point, z: (N,) heights (m), var_p: (N,) height variances (m^2),
    in cloud order. Points are processed one by one per cell in that order (vectorised over cells:
    round k handles the k-th point of every cell), then the variances are clamped as ``clean()`` does.
    """
    if len(cell):
        order = np.argsort(cell, kind="stable")
        cs = cell[order]
        start = np.r_[0, np.flatnonzero(np.diff(cs)) + 1]
        counts = np.diff(np.r_[start, len(cs)])
        rank = np.arange(len(cs)) - np.repeat(start, counts)
        by_rank = np.argsort(rank, kind="stable")
        bounds = np.r_[0, np.cumsum(np.bincount(rank))]
        for k in range(len(bounds) - 1):
            sel = order[by_rank[bounds[k] : bounds[k + 1]]]  # the k-th point of every cell that has one
            c, zk, vk = cell[sel], z[sel], var_p[sel]
            hc, vc = h[c], var[c]
            empty = ~np.isfinite(hc)
            with np.errstate(invalid="ignore", divide="ignore"):
                close = ~empty & (np.abs(zk - hc) / np.sqrt(vc) < p.mahalanobis_distance_threshold)
            far = ~empty & ~close
            h_new = np.where(empty, zk, np.where(close, (vc * zk + vk * hc) / (vc + vk), hc))
            v_new = np.where(empty, vk, np.where(close, vk * vc / (vk + vc), vc + p.multi_height_noise_m2 * far))
            h[c], var[c] = h_new, v_new
    np.maximum(var, p.min_variance_m2, out=var, where=np.isfinite(var))
    cleared = var > p.max_variance_m2
    h[cleared] = np.nan
    var[cleared] = np.nan


def _offsets(radius_cells: float) -> np.ndarray:
    r = int(np.floor(radius_cells + 1e-9))
    m = disk_mask(r)
    yy, xx = np.nonzero(m)
    return np.stack((yy - r, xx - r), axis=1)


def _neighbours(a: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """(K, n, n): ``a`` seen at each (dy, dx) offset, NaN outside the grid."""
    r = int(np.abs(offs).max()) if len(offs) else 0
    pad = np.pad(a, r, mode="constant", constant_values=np.nan)
    n_y, n_x = a.shape
    return np.stack([pad[r + dy : r + dy + n_y, r + dx : r + dx + n_x] for dy, dx in offs])


def traversability(h: np.ndarray, p: ElevationMapParams) -> dict[str, np.ndarray]:
    """Slope (deg), step (m), roughness (m), per-filter pass and the weighted traversability, each (n, n).

    h: (n, n) elevation (m), NaN where unknown. Cells with fewer than 3 known
    heights within the estimation radius get NaN (and fail every filter).
    """
    res = p.resolution_m
    offs = _offsets(p.estimation_radius_m / res)
    z = _neighbours(h, offs)  # (K, n, n)
    x = np.broadcast_to((offs[:, 1] * res)[:, None, None], z.shape)
    y = np.broadcast_to((offs[:, 0] * res)[:, None, None], z.shape)
    ok = np.isfinite(z)
    cnt = ok.sum(axis=0)
    P = np.stack([np.where(ok, x, 0.0), np.where(ok, y, 0.0), np.where(ok, z, 0.0)], axis=-1)  # (K, n, n, 3)
    mean = P.sum(axis=0) / np.maximum(cnt, 1)[..., None]
    D = np.where(ok[..., None], P - mean, 0.0)
    C = np.einsum("kyxi,kyxj->yxij", D, D)  # (n, n, 3, 3) scatter
    good = (cnt >= 3) & np.isfinite(h)
    C[~good] = np.eye(3)
    evals, evecs = np.linalg.eigh(C)  # ascending eigenvalues
    normal = evecs[..., :, 0]
    slope = np.degrees(np.arccos(np.clip(np.abs(normal[..., 2]), 0.0, 1.0)))
    rough = np.sqrt(np.maximum(evals[..., 0], 0.0) / np.maximum(cnt - 1, 1))
    step = np.where(ok, z, -np.inf).max(axis=0) - np.where(ok, z, np.inf).min(axis=0)
    slope[~good], rough[~good], step[~good] = np.nan, np.nan, np.nan

    def score(v, crit):
        with np.errstate(invalid="ignore"):
            return np.where(v < crit, 1.0 - v / crit, 0.0)

    s_slope = score(slope, p.slope_critical_deg)
    s_step = score(step, p.step_critical_m)
    s_rough = score(rough, p.roughness_critical_m)
    w = np.asarray(p.weights, float)
    trav = (w[0] * s_slope + w[1] * s_step + w[2] * s_rough) / w.sum()
    passes = good & (s_slope > 0) & (s_step > 0) & (s_rough > 0)
    return {
        "slope_deg": slope,
        "step_m": step,
        "roughness_m": rough,
        "passes": passes,
        "traversability": np.where(good, trav, np.nan),
    }


class ElevationMapBaseline:
    """Elevation map + traversability + footprint (see the module docstring). Layers (n, n), row = y index.

    ``cloud``: the point cloud settings (the config's ``cloud`` section); ``vehicle_radius_m``: the
    footprint's radius before ``footprint_offset_m`` (m); ``normal_factor_b``: the sensor model's
    depth std coefficient b (m^-1: std = b Z^2 with a = c = d = 0).
    """

    def __init__(
        self, params: ElevationMapParams, *, cloud: CloudConfig, vehicle_radius_m: float, normal_factor_b: float
    ):
        self.p = params
        self.cloud = cloud
        self.vehicle_radius_m = float(vehicle_radius_m)
        self.normal_factor_b = float(normal_factor_b)
        self.n = int(round(self.p.length_m / self.p.resolution_m))
        self.origin_xy: np.ndarray | None = None
        self.h = np.full((self.n, self.n), np.nan)
        self.var = np.full((self.n, self.n), np.nan)
        r_cells = (self.vehicle_radius_m + self.p.footprint_offset_m) / self.p.resolution_m
        self.footprint = disk_mask(int(np.floor(r_cells + 1e-9)))

    @classmethod
    def from_config(cls, cfg: Config) -> ElevationMapBaseline:
        """``baselines.elevation_map``, the ``cloud`` section, ``sim.vehicle.footprint_diameter_m`` / 2 as the
        vehicle radius and ``sim.camera.range_sigma_per_m2`` as ``normal_factor_b`` (the simulated D435)."""
        return cls(
            cfg.baselines.elevation_map,
            cloud=cfg.cloud,
            vehicle_radius_m=cfg.sim.vehicle.footprint_diameter_m / 2.0,
            normal_factor_b=cfg.sim.camera.range_sigma_per_m2,
        )

    def _recentre(self, center_xy: np.ndarray) -> None:
        res = self.p.resolution_m
        new_origin = np.floor(np.asarray(center_xy, float) / res) * res - 0.5 * self.n * res
        if self.origin_xy is not None:
            shift = np.round((new_origin - self.origin_xy) / res).astype(int)
            if shift.any():
                self.h = shifted(self.h, shift[1], shift[0], np.nan)
                self.var = shifted(self.var, shift[1], shift[0], np.nan)
        self.origin_xy = new_origin

    def point_variances(self, pts_cam: np.ndarray, R_world_cam: np.ndarray) -> np.ndarray:
        """(N,) height variance (m^2) of (N, 3) camera-frame points: the structured-light model."""
        p = self.p
        Z = pts_cam[:, 2]
        sd_n = (
            p.normal_factor_a
            + self.normal_factor_b * (Z - p.normal_factor_c) ** 2
            + p.normal_factor_d * Z**p.normal_factor_e
        )
        sd_l = p.lateral_factor * Z
        J = R_world_cam[2, :]  # the map's z axis seen in the sensor frame
        return (J[0] ** 2 + J[1] ** 2) * sd_l**2 + J[2] ** 2 * sd_n**2

    def add_points(self, pts_cam: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Fuse (N, 3) camera-frame points (m) seen from ``T_world_cam`` into the map."""
        p = self.p
        T = np.asarray(T_world_cam, float)
        self._recentre(T[:2, 3])
        var_p = self.point_variances(pts_cam, T[:3, :3])
        pw = transform_points(T, pts_cam)
        assert self.origin_xy is not None  # set by _recentre
        ix = np.floor((pw[:, 0] - self.origin_xy[0]) / p.resolution_m).astype(np.int64)
        iy = np.floor((pw[:, 1] - self.origin_xy[1]) / p.resolution_m).astype(np.int64)
        inside = (ix >= 0) & (ix < self.n) & (iy >= 0) & (iy < self.n) & np.isfinite(pw[:, 2])
        h, var = self.h.reshape(-1), self.var.reshape(-1)
        fuse_points(h, var, iy[inside] * self.n + ix[inside], pw[inside, 2], var_p[inside], p)

    def select(self, vehicle_xy: np.ndarray) -> tuple[Candidate | None, int]:
        """The most traversable feasible footprint centre (or None) and the number of feasible cells."""
        p = self.p
        t = traversability(self.h, p)
        k = self.footprint.astype(np.float32)
        n_fp = float(k.sum())

        def disk_sum(a):  # sum over the footprint disk around each cell, zero outside the map
            return cv2.filter2D(a.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)

        passes_all = disk_sum(t["passes"]) >= n_fp - 0.5
        fp_trav = disk_sum(np.nan_to_num(t["traversability"], nan=0.0)) / n_fp
        n_ok = int(passes_all.sum())
        if n_ok == 0:
            return None, 0
        yy, xx = np.nonzero(passes_all)
        assert self.origin_xy is not None
        cx = self.origin_xy[0] + (xx + 0.5) * p.resolution_m
        cy = self.origin_xy[1] + (yy + 0.5) * p.resolution_m
        d = np.hypot(cx - vehicle_xy[0], cy - vehicle_xy[1])
        best = np.lexsort((d, -np.round(fp_trav[yy, xx], 9)))[0]
        j, i = yy[best], xx[best]
        site = Candidate(
            region_id=1,
            center_world=np.array([cx[best], cy[best], self.h[j, i]]),
            radius_m=self.vehicle_radius_m + p.footprint_offset_m,
            belief=float(fp_trav[j, i]),
            area_m2=float(n_fp) * p.resolution_m**2,
            feasible=True,
            mean_flatness_m=float(t["roughness_m"][j, i]),
            mean_slope_deg=float(t["slope_deg"][j, i]),
            mean_obstacle_m=float(t["step_m"][j, i]),
        )
        return site, n_ok

    def step(self, frame: Frame) -> BaselineResult:
        """Fuse one depth frame with its pose; commits the most traversable feasible cell as soon as one exists."""
        depth_m, intrinsics, T = frame_depth_pose(frame)
        cl = self.cloud
        pts = backproject(depth_m, intrinsics, cl.pixel_stride, cl.min_range_m, cl.max_range_m)
        self.add_points(pts, T)
        site, n_ok = self.select(T[:2, 3])
        return BaselineResult(frame.index, site, site is not None, n_ok)
