"""Peer baseline: the landing rule of PX4's safe_landing_planner, re-implemented from its description.

Method ``px4_rule_description`` of the evaluation. Written from the published
description of PX4-Avoidance's safe_landing_planner (README and the PX4 user
guide's "Safe Landing" page), not from its code; the port of the code is
:mod:`evland3d.assessment.px4_slp` (its differences from this rule are listed
in docs/evaluation.md). Kept beside the port because the gap between the two
shows what the code adds to the description:

1. A 2-D grid centred on the vehicle (here ``grid_size_m`` square, cells of
   ``cell_m``; cells are aligned to the world so that they keep their
   statistics while the vehicle moves, and cells that leave the window are
   forgotten).
2. Every frame, the points of the downward cloud are binned by (x, y); per
   cell the number of points and the mean and variance of their heights
   (world z).
3. The per-cell mean and variance are smoothed over time with a moving
   average: ``s = alpha s_prev + (1 - alpha) s_frame`` (``alpha`` 0.9, the
   weight of the history); a cell's first observation initialises it.
4. A cell is "land" when its point count reaches ``n_points_min`` and its
   smoothed height standard deviation is at most ``std_dev_max_m``.
5. Neighbourhood vote: a cell is landable when at least ``vote_share`` of the
   cells within the vehicle footprint around it (a disk of ``footprint_radius_m``,
   the config's ``feasibility.rho_min_m``) are land (unknown cells vote no).
6. The site is the landable cell nearest the vehicle; it is committed as soon as
   one exists (the planner lands when the area under it is land).

Thresholds and where they come from: ``alpha`` 0.9 is the published
smoothing weight; the cell size (0.25 m), the point threshold (20 points per
cell, a few per cent of what a D435 at 4 m puts in a 0.25 m cell), the
standard deviation threshold (0.1 m) and the vote share (0.9 over the
0.55 m footprint disk) are typical values chosen here for this vehicle,
because the description gives their meaning but not one fixed set. They are
the config section ``baselines.px4_description``
(:class:`evland3d.assessment.baseline_params.Px4DescriptionParams`).
The rule sees only per-cell height spread: a smooth slope or a step between
cells does not show in it, which is its known failure mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from evland3d.assessment.baseline_params import Px4DescriptionParams
from evland3d.assessment.cues import disk_mask
from evland3d.errors import FrameError
from evland3d.geometry.camera import backproject, transform_points
from evland3d.mapping.belief_grid import shifted
from evland3d.types import CameraIntrinsics, Candidate, Frame

if TYPE_CHECKING:
    from evland3d.config import CloudConfig, Config

__all__ = ["BaselineResult", "Px4DescriptionParams", "Px4DescriptionRule", "frame_depth_pose"]


def frame_depth_pose(frame: Frame) -> tuple[np.ndarray, CameraIntrinsics, np.ndarray]:
    """A baseline's inputs: (H, W) depth (m), its intrinsics and T_world_cam (4, 4); FrameError without them."""
    if frame.depth_m is None or frame.intrinsics is None or frame.T_world_cam is None:
        raise FrameError(f"{frame.source}: frame {frame.index}: the baselines need depth, intrinsics and a pose")
    return frame.depth_m, frame.intrinsics, np.asarray(frame.T_world_cam, float)


@dataclass
class BaselineResult:
    """What one frame gave: the nearest landable cell (``best``, or None) and whether it commits."""

    frame_index: int
    best: Candidate | None
    commit: bool
    n_landable: int


class Px4DescriptionRule:
    """Vehicle-centred running height statistics, land test, neighbourhood vote (see the module docstring).

    Layers are (n, n), row = y index; cell (0, 0)'s lower-left corner is ``origin_xy``.
    ``cloud``: the point cloud settings (the config's ``cloud`` section); ``footprint_radius_m``:
    the radius of the vote's footprint disk (m).
    """

    def __init__(self, params: Px4DescriptionParams, *, cloud: CloudConfig, footprint_radius_m: float):
        self.p = params
        self.cloud = cloud
        self.footprint_radius_m = float(footprint_radius_m)
        self.n = int(round(self.p.grid_size_m / self.p.cell_m))
        self.origin_xy: np.ndarray | None = None
        self.count = np.zeros((self.n, self.n))  # smoothed points per cell
        self.mean_z = np.full((self.n, self.n), np.nan)
        self.var_z = np.full((self.n, self.n), np.nan)
        r = int(np.floor(self.footprint_radius_m / self.p.cell_m + 1e-9))
        self._vote_fp = disk_mask(r).astype(float)

    @classmethod
    def from_config(cls, cfg: Config) -> Px4DescriptionRule:
        """``baselines.px4_description``, the ``cloud`` section, and ``feasibility.rho_min_m`` as the footprint."""
        return cls(cfg.baselines.px4_description, cloud=cfg.cloud, footprint_radius_m=cfg.feasibility.rho_min_m)

    def _recentre(self, center_xy: np.ndarray) -> None:
        cell = self.p.cell_m
        new_origin = np.floor(np.asarray(center_xy, float) / cell) * cell - 0.5 * self.n * cell
        if self.origin_xy is not None:
            shift = np.round((new_origin - self.origin_xy) / cell).astype(int)
            if shift.any():
                self.count = shifted(self.count, shift[1], shift[0], 0.0)
                self.mean_z = shifted(self.mean_z, shift[1], shift[0], np.nan)
                self.var_z = shifted(self.var_z, shift[1], shift[0], np.nan)
        self.origin_xy = new_origin

    def step(self, frame: Frame) -> BaselineResult:
        """Fuse one depth frame with a pose; returns the landable cell nearest the vehicle."""
        p = self.p
        depth_m, intrinsics, T = frame_depth_pose(frame)
        cl = self.cloud
        pts = transform_points(T, backproject(depth_m, intrinsics, cl.pixel_stride, cl.min_range_m, cl.max_range_m))
        self._recentre(T[:2, 3])
        assert self.origin_xy is not None  # set by _recentre
        ix = np.floor((pts[:, 0] - self.origin_xy[0]) / p.cell_m).astype(np.int64)
        iy = np.floor((pts[:, 1] - self.origin_xy[1]) / p.cell_m).astype(np.int64)
        inside = (ix >= 0) & (ix < self.n) & (iy >= 0) & (iy < self.n)
        flat = iy[inside] * self.n + ix[inside]
        z = pts[inside, 2]
        nc = self.n * self.n
        c = np.bincount(flat, minlength=nc).astype(float)
        s1 = np.bincount(flat, weights=z, minlength=nc)
        s2 = np.bincount(flat, weights=z * z, minlength=nc)
        seen = c > 0
        m = np.where(seen, s1 / np.maximum(c, 1), np.nan)
        v = np.where(seen, np.maximum(s2 / np.maximum(c, 1) - m * m, 0.0), np.nan)
        c, m, v, seen = (a.reshape(self.n, self.n) for a in (c, m, v, seen))
        a = p.alpha
        first = seen & ~np.isfinite(self.mean_z)
        again = seen & np.isfinite(self.mean_z)
        self.count[first], self.mean_z[first], self.var_z[first] = c[first], m[first], v[first]
        self.count[again] = a * self.count[again] + (1 - a) * c[again]
        self.mean_z[again] = a * self.mean_z[again] + (1 - a) * m[again]
        self.var_z[again] = a * self.var_z[again] + (1 - a) * v[again]

        land = (self.count >= p.n_points_min) & (np.sqrt(np.nan_to_num(self.var_z, nan=np.inf)) <= p.std_dev_max_m)
        votes = ndimage.correlate(land.astype(float), self._vote_fp, mode="constant", cval=0.0)
        landable = land & (votes >= p.vote_share * self._vote_fp.sum() - 1e-9)
        n_landable = int(landable.sum())
        if n_landable == 0:
            return BaselineResult(frame.index, None, False, 0)
        yy, xx = np.nonzero(landable)
        assert self.origin_xy is not None
        cx = self.origin_xy[0] + (xx + 0.5) * p.cell_m
        cy = self.origin_xy[1] + (yy + 0.5) * p.cell_m
        k = int(np.argmin(np.hypot(cx - T[0, 3], cy - T[1, 3])))
        site = Candidate(
            region_id=1,
            center_world=np.array([cx[k], cy[k], self.mean_z[yy[k], xx[k]]]),
            radius_m=self.footprint_radius_m,
            belief=float(votes[yy[k], xx[k]] / self._vote_fp.sum()),
            area_m2=p.cell_m**2,
            feasible=True,
            mean_flatness_m=float(np.sqrt(self.var_z[yy[k], xx[k]])),
            mean_slope_deg=float("nan"),
            mean_obstacle_m=float("nan"),
        )
        return BaselineResult(frame.index, site, True, n_landable)
