"""Peer baseline: PX4-Avoidance's safe_landing_planner, ported from its code.

Port of the landing decision of ``PX4/PX4-Avoidance`` (BSD-3-Clause, Copyright
(c) PX4 Development Team; https://github.com/PX4/PX4-Avoidance), package
``safe_landing_planner``:

- ``src/nodes/safe_landing_planner.cpp`` (``processPointcloud``,
  ``computeOnlineMeanVariance``, ``isLandingPossible``) and
  ``include/safe_landing_planner/grid.hpp`` (``Grid::combine``): per frame, the
  grid is reset and every point's height updates its cell's count, mean and
  variance with Welford's online algorithm (population variance, M2 / n);
  then ``mean = alpha prev_mean + (1 - alpha) mean`` and the same for the
  variance, cell by cell with the previous frame's grid (the count is this
  frame's only). A cell is land when ``count >= n_points_threshold`` and
  ``sqrt(variance) <= std_dev_threshold``. With ``smoothing_size`` s > 0, over
  the (2s+1)^2 square window around each cell (zero padding outside the
  grid): the number of land cells must exceed ``min_n_land_cells`` and the
  number of cells whose mean differs from the centre's by more than
  ``mean_diff_thr`` must be at most ``max_n_mean_diff_cells``; the land layer
  becomes the AND of the two (the centre's own land bit is not part of it).
- ``src/nodes/waypoint_generator.cpp`` (``runLoiter``, ``runEvaluateGrid``,
  ``evaluatePatch``, ``initializeMask``): while loitering, per grid,
  ``h = beta h + (1 - beta) land``; after 20 grids (``abs(seq - start) <= 20``:
  21 accumulated), ``h > can_land_thr`` is the can-land layer; a patch is
  landable when every cell of the circular mask (cells with
  ``hypot(i - r, j - r) < r + 0.5``, r = ``smoothing_land_cell``) is can-land.
  The patch under the vehicle is tried first, then outward rings at offsets
  ``i * stride`` (i = 1 .. n_iterations - 1) along the 8 directions of
  ``exploration_pattern`` in its order; the first landable patch is the site.

Defaults are the published ones (the config section ``baselines.px4_slp``,
:class:`evland3d.assessment.baseline_params.Px4SlpParams`): ``cfg/safe_landing_planner_node.cfg``
(n_points_threshold 100, std_dev_threshold 0.2 m, smoothing_size 5,
mean_diff_thr 0.1 m, max_n_mean_diff_cells 70, min_n_land_cells 70, grid_size
10 m, cell_size 0.25 m, alpha 0.9) and ``cfg/waypoint_generator_node.cfg``
(beta 0.9, can_land_thr 0.4, smoothing_land_cell 6; loiter_height 8 m).

Scaling to this vehicle and sensor (written down, not silently changed):

- The planner decides at ``loiter_height`` 8 m with a D435-class camera; the
  evaluation's camera (424x240, fx 212) at 4 m has the same ground sampling
  (4 / 212 = 1.9 cm per pixel) as an 848x480 D435 (fx ~ 423) at 8 m, about 175
  points per 0.25 m cell per frame, so ``n_points_threshold`` 100 is kept.
- The depth noise (std = k Z^2) at 4 m is a quarter of that at 8 m (2.4 cm
  against 9.6 cm with k = 0.0015); ``std_dev_threshold`` 0.2 m therefore
  leaves more room for true height spread here. It is swept (0.1, 0.3) in the
  evaluation rather than re-tuned.
- ``smoothing_land_cell`` 6 makes the landing patch a disk of radius
  6.5 cells = 1.625 m, three times this vehicle's footprint radius (0.475 m;
  ``feasibility.rho_min_m`` 0.55 m). The published value is the main row; the
  sweep includes 2 (radius 0.625 m >= 0.55 m: scaled to this vehicle).

Where this port differs from the code, and why:

- Cells are aligned to the world and the history is shifted by whole cells
  when the vehicle moves (the original re-centres its grid on the continuous
  position each frame and combines the two grids index by index, which
  smears the history when the vehicle moves). The two agree while the vehicle
  hovers, which is when the original decides; the evaluation's search flight
  moves, and the aligned grid is the more favourable choice for the baseline.
- The evaluation flies a search spiral and never loiters, so the loiter
  window is continuous: the hysteresis layer runs from the first frame
  (shifted with the grid, new cells 0) and the grid is evaluated on every
  frame once 21 grids have been accumulated (the original's window length).
  The commit is the first landable patch (the original then flies there and
  descends).
- The mean and variance of a cell's points in one frame are computed with
  two passes over the frame's points in float64; Welford's float32 recurrence
  gives the same values up to rounding.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from evland3d.assessment.baseline_params import Px4SlpParams
from evland3d.assessment.baselines import BaselineResult, frame_depth_pose
from evland3d.geometry.camera import backproject, transform_points
from evland3d.mapping.belief_grid import shifted
from evland3d.types import Candidate, Frame

if TYPE_CHECKING:
    from evland3d.config import CloudConfig, Config

__all__ = ["EXPLORATION_PATTERN", "Px4SafeLandingPlanner", "Px4SlpParams", "land_mask", "neighbourhood_tests"]

#: waypoint_generator.hpp ``exploration_pattern``: (x index, y index) steps, in this order
EXPLORATION_PATTERN = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


def land_mask(smoothing_land_cell: int) -> np.ndarray:
    """(2r+1, 2r+1) bool: ``initializeMask``, cells with hypot(i - r, j - r) < r + 0.5."""
    r = int(smoothing_land_cell)
    i, j = np.mgrid[0 : 2 * r + 1, 0 : 2 * r + 1]
    return np.hypot(i - r, j - r) < r + 0.5


def neighbourhood_tests(land: np.ndarray, mean: np.ndarray, p: Px4SlpParams) -> tuple[np.ndarray, np.ndarray]:
    """``isLandingPossible``'s smoothing: (enough land neighbours, few mean-difference neighbours), both (n, n) bool.

    land: (n, n) bool per-cell land test; mean: (n, n) smoothed mean height (m).
    Zero padding outside the grid for both, as in the original.
    """
    s = int(p.smoothing_size)
    n_land = ndimage.correlate(
        land.astype(np.int32), np.ones((2 * s + 1, 2 * s + 1), np.int32), mode="constant", cval=0
    )
    padded = np.pad(mean, s, mode="constant", constant_values=0.0)
    n_diff = np.zeros(mean.shape, np.int32)
    ny, nx = mean.shape
    for k in range(2 * s + 1):
        for t in range(2 * s + 1):
            n_diff += np.abs(mean - padded[k : k + ny, t : t + nx]) > p.mean_diff_thr_m
    return n_land > p.min_n_land_cells, n_diff <= p.max_n_mean_diff_cells


class Px4SafeLandingPlanner:
    """The ported planner. Layers are (n, n), row = y index; cell (0, 0)'s lower-left corner is ``origin_xy``.

    ``cloud``: the point cloud settings (the config's ``cloud`` section).
    """

    def __init__(self, params: Px4SlpParams, *, cloud: CloudConfig):
        self.p = params
        self.cloud = cloud
        self.n = int(np.ceil(self.p.grid_size_m / self.p.cell_size_m - 1e-9))
        self.origin_xy: np.ndarray | None = None
        self.mean = np.zeros((self.n, self.n))
        self.var = np.zeros((self.n, self.n))
        self.count = np.zeros((self.n, self.n))
        self.land = np.zeros((self.n, self.n), bool)
        self.hysteresis = np.zeros((self.n, self.n))
        self.n_grids = 0
        self.mask = land_mask(self.p.smoothing_land_cell)

    @classmethod
    def from_config(cls, cfg: Config) -> Px4SafeLandingPlanner:
        """``baselines.px4_slp`` and the ``cloud`` section."""
        return cls(cfg.baselines.px4_slp, cloud=cfg.cloud)

    def _recentre(self, position_xy: np.ndarray) -> None:
        cell = self.p.cell_size_m
        new_origin = np.floor(np.asarray(position_xy, float) / cell) * cell - (self.n // 2) * cell
        if self.origin_xy is not None:
            shift = np.round((new_origin - self.origin_xy) / cell).astype(int)
            if shift.any():
                self.mean = shifted(self.mean, shift[1], shift[0], 0.0)
                self.var = shifted(self.var, shift[1], shift[0], 0.0)
                self.hysteresis = shifted(self.hysteresis, shift[1], shift[0], 0.0)
        self.origin_xy = new_origin

    def update_points(self, points_world: np.ndarray, position_xy: np.ndarray) -> None:
        """One grid: bin (N, 3) world points (m), combine with the previous grid, land test, hysteresis."""
        p = self.p
        self._recentre(position_xy)
        n = self.n
        assert self.origin_xy is not None  # set by _recentre
        ix = np.floor((points_world[:, 0] - self.origin_xy[0]) / p.cell_size_m).astype(np.int64)
        iy = np.floor((points_world[:, 1] - self.origin_xy[1]) / p.cell_size_m).astype(np.int64)
        inside = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n) & np.isfinite(points_world[:, 2])
        flat = iy[inside] * n + ix[inside]
        z = points_world[inside, 2]
        c = np.bincount(flat, minlength=n * n).astype(float)
        m = np.bincount(flat, weights=z, minlength=n * n) / np.maximum(c, 1.0)
        v = np.bincount(flat, weights=(z - m[flat]) ** 2, minlength=n * n) / np.maximum(c, 1.0)
        a = p.alpha
        self.count = c.reshape(n, n)
        self.mean = a * self.mean + (1.0 - a) * m.reshape(n, n)  # Grid::combine
        self.var = a * self.var + (1.0 - a) * v.reshape(n, n)
        land = (self.count >= p.n_points_threshold) & (np.sqrt(self.var) <= p.std_dev_threshold_m)
        if p.smoothing_size > 0:
            enough_land, few_diff = neighbourhood_tests(land, self.mean, p)
            land = enough_land & few_diff
        self.land = land
        self.hysteresis = p.beta * self.hysteresis + (1.0 - p.beta) * land
        self.n_grids += 1

    def _patch_ok(self, can_land: np.ndarray, ci: int, cj: int) -> bool:
        r = self.p.smoothing_land_cell
        if ci - r < 0 or cj - r < 0 or ci + r >= self.n or cj + r >= self.n:
            return False
        block = can_land[cj - r : cj + r + 1, ci - r : ci + r + 1]  # rows = y index, cols = x index
        return bool(block[self.mask].all())

    def evaluate_grid(self) -> tuple[int, int] | None:
        """``runEvaluateGrid``: (x index, y index) of the first landable patch centre, or None."""
        can_land = self.hysteresis > self.p.can_land_thr
        r, s = self.p.smoothing_land_cell, self.p.stride
        c = self.n // 2
        if self._patch_ok(can_land, c, c):
            return c, c
        n_iterations = (1 + (self.n - (2 * r + 1)) // s) // 2
        for i in range(1, n_iterations):
            for dx, dy in EXPLORATION_PATTERN:
                ci, cj = c + dx * i * s, c + dy * i * s
                if self._patch_ok(can_land, ci, cj):
                    return ci, cj
        return None

    def step(self, frame: Frame) -> BaselineResult:
        """Fuse one depth frame with its pose; commits the first landable patch once the loiter window is full."""
        p = self.p
        depth_m, intrinsics, T = frame_depth_pose(frame)
        cl = self.cloud
        pts = backproject(depth_m, intrinsics, cl.pixel_stride, cl.min_range_m, cl.max_range_m)
        self.update_points(transform_points(T, pts), T[:2, 3])
        n_landable = int((self.hysteresis > p.can_land_thr).sum())
        if self.n_grids < p.loiter_grids:
            return BaselineResult(frame.index, None, False, n_landable)
        found = self.evaluate_grid()
        if found is None:
            return BaselineResult(frame.index, None, False, n_landable)
        ci, cj = found
        assert self.origin_xy is not None
        cx = self.origin_xy[0] + (ci + 0.5) * p.cell_size_m
        cy = self.origin_xy[1] + (cj + 0.5) * p.cell_size_m
        site = Candidate(
            region_id=1,
            center_world=np.array([cx, cy, self.mean[cj, ci]]),
            radius_m=(p.smoothing_land_cell + 0.5) * p.cell_size_m,
            belief=float(self.hysteresis[cj, ci]),
            area_m2=float(self.mask.sum()) * p.cell_size_m**2,
            feasible=True,
            mean_flatness_m=float(np.sqrt(self.var[cj, ci])),
            mean_slope_deg=float("nan"),
            mean_obstacle_m=float("nan"),
        )
        return BaselineResult(frame.index, site, True, n_landable)
