"""A second, independent look at a site before it is committed: RANSAC plane and normals.

The per-frame cues (:mod:`.cues`) are box-filtered plane fits on 0.1 m cell
means: fast, but a stone narrower than a cell is averaged into its cell and a
tilt inside a window fit can be missed. A landing decision is irreversible, so
once per commit :func:`cross_check` re-examines the site from the raw points of
the last few frames, with different estimators:

1. the points within ``footprint + margin`` of the landing point are binned
   into ``cell_m`` cells (mean height, at least ``min_points_per_cell`` points),
   which averages the range noise down while keeping anything twice a cell wide;
2. Open3D ``segment_plane`` (RANSAC, seeded, so deterministic) fits the support
   plane to those cells, then a least-squares fit to its inliers refines it;
3. Open3D ``estimate_normals`` gives each cell's local normal.

Over the cells inside the footprint disk it measures the plane's tilt from
gravity (world +z), the share of cells within ``ransac_distance_m`` of the
plane (inlier ratio), the RMS distance of those inliers, the highest cell
above the plane (the step a landing leg would meet) and the spread of the
local normals about the plane normal (their 90th-percentile angle). The site
passes when the footprint is observed well enough and every figure is within
its threshold (``crosscheck.*`` in the config).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from evland3d.config import CrossCheckConfig
from evland3d.mapping.height_field import build_height_field

#: percentile of the normal angles reported as their spread
NORMAL_SPREAD_PERCENTILE = 90.0
#: fewest observed cells to fit a plane and normals to
MIN_CELLS = 10


@dataclass
class CrossCheck:
    """The verdict and the geometry behind it.

    center_world: (3,) landing point checked (world frame, metres); footprint_radius_m: the
    disk the figures cover. Figures are NaN when the check could not compute them.
    failed: names of the failed tests ("coverage", "tilt", "inliers", "rms", "step", "normals").
    """

    ok: bool
    reason: str
    failed: list[str]
    center_world: np.ndarray
    footprint_radius_m: float
    n_points: int
    n_cells: int
    coverage: float
    tilt_deg: float = math.nan
    inlier_ratio: float = math.nan
    rms_m: float = math.nan
    max_height_m: float = math.nan
    max_depth_m: float = math.nan
    normal_spread_deg: float = math.nan
    #: set by the caller: frame of the check and its cost
    frame_index: int | None = None
    elapsed_ms: float | None = None
    plane: np.ndarray = field(
        default_factory=lambda: np.full(4, np.nan)
    )  # (a, b, c, d), a x + b y + c z + d = 0, c > 0

    def to_json(self) -> dict:
        def r(v, nd):
            return None if v is None or not math.isfinite(v) else round(float(v), nd)

        return {
            "ok": bool(self.ok),
            "reason": self.reason,
            "failed": list(self.failed),
            "center_world": [round(float(v), 4) for v in self.center_world],
            "footprint_radius_m": round(float(self.footprint_radius_m), 4),
            "n_points": int(self.n_points),
            "n_cells": int(self.n_cells),
            "coverage": r(self.coverage, 4),
            "tilt_deg": r(self.tilt_deg, 3),
            "inlier_ratio": r(self.inlier_ratio, 4),
            "rms_m": r(self.rms_m, 5),
            "max_height_m": r(self.max_height_m, 4),
            "max_depth_m": r(self.max_depth_m, 4),
            "normal_spread_deg": r(self.normal_spread_deg, 3),
            "frame_index": self.frame_index,
        }


def surface_cells(
    points_world: np.ndarray, center_xy, radius_m: float, cell_m: float, min_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """The points binned into ``cell_m`` cells around ``center_xy``, as (M, 3) cell centres (z = mean height).

    Returns (cells, all_centres_xy): the observed cells whose centre lies within ``radius_m``,
    and the (K, 2) xy of every cell centre within it, observed or not (for the coverage).
    """
    c = np.asarray(center_xy, float)[:2]
    n = math.ceil(2 * radius_m / cell_m) + 1
    origin = c - 0.5 * n * cell_m
    iy, ix = np.mgrid[0:n, 0:n]
    xy = origin + (np.stack((ix.ravel(), iy.ravel()), axis=1) + 0.5) * cell_m
    inside = np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) <= radius_m
    all_xy = xy[inside]
    if len(points_world) == 0:
        return np.empty((0, 3)), all_xy
    hf = build_height_field(points_world, origin, cell_m, (n, n), min_points)
    if hf is None:
        return np.empty((0, 3)), all_xy
    z = np.full((n, n), np.nan)
    z[hf.window] = np.where(hf.observed, hf.mean_z, np.nan)
    z_flat = z.ravel()
    keep = inside & np.isfinite(z_flat)
    return np.column_stack((xy[keep], z_flat[keep])), all_xy


def footprint_cell_count(footprint_radius_m: float, p: CrossCheckConfig) -> int:
    """How many ``p.cell_m`` cells :func:`cross_check` counts in the footprint disk, observed or not: the most it
    can observe there. Below ``MIN_CELLS`` every site is refused ("too few to check the site"), so the config
    refuses such a footprint (``config._check_crosscheck``). A cell centre on the rim (a footprint of exactly two
    cells) may fall either side of it at another site's rounding: it is not counted."""
    rho = max(float(footprint_radius_m), p.cell_m)
    _, all_xy = surface_cells(np.empty((0, 3)), (0.0, 0.0), rho + p.margin_m, p.cell_m, p.min_points_per_cell)
    return int((np.hypot(all_xy[:, 0], all_xy[:, 1]) <= rho * (1 - 1e-9)).sum())


def cross_check(
    points_world: np.ndarray, center_world: np.ndarray, footprint_radius_m: float, p: CrossCheckConfig, seed: int = 0
) -> CrossCheck:
    """Check the site at ``center_world`` from (N, 3) world-frame points (metres, +z up).

    ``points_world`` should hold the points within ``footprint_radius_m + p.margin_m`` of the
    site (more are ignored). Pure: the same input gives the same verdict (RANSAC is seeded
    with ``seed``).
    """
    center = np.asarray(center_world, float)
    rho = max(float(footprint_radius_m), p.cell_m)
    cells, all_xy = surface_cells(points_world, center, rho + p.margin_m, p.cell_m, p.min_points_per_cell)
    in_fp_all = np.hypot(all_xy[:, 0] - center[0], all_xy[:, 1] - center[1]) <= rho
    in_fp = np.hypot(cells[:, 0] - center[0], cells[:, 1] - center[1]) <= rho
    coverage = float(in_fp.sum() / max(int(in_fp_all.sum()), 1))
    out = CrossCheck(
        ok=False,
        reason="",
        failed=[],
        center_world=center,
        footprint_radius_m=rho,
        n_points=len(points_world),
        n_cells=len(cells),
        coverage=coverage,
    )
    if len(cells) < MIN_CELLS or in_fp.sum() < MIN_CELLS:
        out.failed = ["coverage"]
        out.reason = f"{len(cells)} observed {p.cell_m:g} m cells: too few to check the site"
        return out

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cells))
    normal = _measure_plane(out, pcd, cells, in_fp, p, seed)
    _measure_normal_spread(out, pcd, normal, in_fp, p)
    failed = [(name, why) for name, ok, why in _site_tests(out, p) if not ok]
    out.failed = [name for name, _ in failed]
    out.reason = "; ".join(why for _, why in failed)
    out.ok = not failed
    return out


def _measure_plane(
    out: CrossCheck, pcd, cells: np.ndarray, in_fp: np.ndarray, p: CrossCheckConfig, seed: int
) -> np.ndarray:
    """The seeded RANSAC plane of the (K, 3) ``cells`` and the footprint's fit to it, written to ``out``.

    ``in_fp`` (K,) bool marks the cells inside the footprint. Returns the plane's unit normal (+z up).
    """
    o3d.utility.random.seed(int(seed))
    _, ransac_inliers = pcd.segment_plane(
        distance_threshold=p.ransac_distance_m, ransac_n=3, num_iterations=p.ransac_iterations, probability=1.0
    )
    normal, d = _fit_plane(cells[np.asarray(ransac_inliers, int)])
    dist = cells @ normal + d  # signed, + above the plane (normal points up)
    inlier = np.abs(dist) <= p.ransac_distance_m
    out.plane = np.append(normal, d)
    out.tilt_deg = float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))
    fp_inl = inlier[in_fp]
    out.inlier_ratio = float(fp_inl.mean())
    out.rms_m = float(np.sqrt(np.mean(dist[in_fp][fp_inl] ** 2))) if fp_inl.any() else math.nan
    out.max_height_m = float(dist[in_fp].max())
    out.max_depth_m = float(-dist[in_fp].min())
    return normal


def _measure_normal_spread(out: CrossCheck, pcd, normal: np.ndarray, in_fp: np.ndarray, p: CrossCheckConfig) -> None:
    """The footprint cells' local normals against the plane's ``normal``: their spread, written to ``out``."""
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius_m, max_nn=30))
    normals = np.asarray(pcd.normals)[in_fp]
    angles = np.degrees(np.arccos(np.clip(np.abs(normals @ normal), 0.0, 1.0)))
    out.normal_spread_deg = float(np.percentile(angles, NORMAL_SPREAD_PERCENTILE))


def _site_tests(out: CrossCheck, p: CrossCheckConfig) -> list[tuple[str, bool, str]]:
    """Each test of the measured site: (name, passed, why it failed)."""
    coverage = out.coverage
    return [
        ("coverage", coverage >= p.min_coverage, f"footprint coverage {coverage:.2f} < {p.min_coverage:g}"),
        ("tilt", out.tilt_deg <= p.tilt_max_deg, f"plane tilt {out.tilt_deg:.1f} deg > {p.tilt_max_deg:g} deg"),
        (
            "inliers",
            out.inlier_ratio >= p.inlier_ratio_min,
            f"inlier ratio {out.inlier_ratio:.2f} < {p.inlier_ratio_min:g}",
        ),
        (
            "rms",
            math.isfinite(out.rms_m) and out.rms_m <= p.rms_max_m,
            f"inlier RMS {_cm(out.rms_m)} > {_cm(p.rms_max_m)}",
        ),
        (
            "step",
            max(out.max_height_m, out.max_depth_m) <= p.step_max_m,
            f"a point {_cm(out.max_height_m)} above the plane > step {_cm(p.step_max_m)}"
            if out.max_height_m >= out.max_depth_m
            else f"a point {_cm(out.max_depth_m)} below the plane > step {_cm(p.step_max_m)}",
        ),
        (
            "normals",
            out.normal_spread_deg <= p.normal_spread_max_deg,
            f"normal spread {out.normal_spread_deg:.1f} deg > {p.normal_spread_max_deg:g} deg",
        ),
    ]


def _cm(v: float) -> str:
    return f"{100 * v:.1f} cm" if math.isfinite(v) else "undefined"


def _fit_plane(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane of (M, 3) points: unit normal with +z component and offset d (n . p + d = 0)."""
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    n = vt[-1]
    if n[2] < 0:
        n = -n
    return n, float(-n @ mean)
