"""Candidate regions and their largest inscribed disk (docs/design.md step 5)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from evland3d.assessment.cues import disk_mask
from evland3d.types import Candidate

HALF_DIAGONAL = np.sqrt(0.5)  # of a cell, in cells


def inscribed_radius_map(mask: np.ndarray, resolution_m: float) -> np.ndarray:
    """Radius (metres) of a disk centred at each cell that stays inside ``mask``.

    ``mask`` is read as the union of its cells' squares; outside the grid counts
    as outside the region. The Euclidean distance transform gives d, the
    distance (cells) from a cell centre to the nearest outside cell centre; the
    nearest point of any outside square is at least d - sqrt(2)/2 away, so the
    result is a lower bound that never exceeds the true clearance (it
    under-reads by at most 0.21 cell when the nearest outside cell is a side
    neighbour rather than a diagonal one).
    """
    padded = np.pad(mask, 1, constant_values=False)
    edt = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
    return np.where(mask, np.maximum(edt - HALF_DIAGONAL, 0.0) * resolution_m, 0.0)


def footprint_cells(
    cy: int, cx: int, radius_m: float, resolution_m: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the grid cells under a vehicle footprint centred on cell (cy, cx).

    The footprint is the disk of floor(radius_m / resolution_m) cells (at least the
    centre cell), clipped to a grid of ``shape``.
    """
    r = int(np.floor(radius_m / resolution_m + 1e-9))
    fy, fx = np.nonzero(disk_mask(r))
    yy, xx = cy + fy - r, cx + fx - r
    keep = (yy >= 0) & (yy < shape[0]) & (xx >= 0) & (xx < shape[1])
    return yy[keep], xx[keep]


def find_candidates(
    safe_mask: np.ndarray,
    belief: np.ndarray,
    height: np.ndarray,
    flatness: np.ndarray,
    slope: np.ndarray,
    obstacle: np.ndarray,
    origin_xy: np.ndarray,
    resolution_m: float,
    rho_min_m: float,
) -> tuple[list[Candidate], np.ndarray]:
    """Connected components (4-connected) of ``safe_mask`` as candidates.

    All inputs are (ny, nx) grid layers. Each candidate's centre (its landing
    point) is the cell with the largest inscribed radius (ties: higher
    belief). Its belief is the mean posterior of its cells under the vehicle
    footprint there, a disk of radius ``rho_min_m`` (at least the centre
    cell): what the vehicle would land on, not the fringe of the region. Returns the
    candidates (any order) and the (ny, nx) int32 label image (0 = none).
    Work is confined to the bounding box of ``safe_mask``.
    """
    full_labels = np.zeros(safe_mask.shape, np.int32)
    rows = np.flatnonzero(safe_mask.any(axis=1))
    if len(rows) == 0:
        return [], full_labels
    cols = np.flatnonzero(safe_mask.any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    origin_xy = np.asarray(origin_xy, float) + np.array([cols[0], rows[0]]) * resolution_m
    safe_mask, belief, height = safe_mask[box], belief[box], height[box]
    flatness, slope, obstacle = flatness[box], slope[box], obstacle[box]
    labels, n = ndimage.label(safe_mask)
    full_labels[box] = labels
    rho = inscribed_radius_map(safe_mask, resolution_m)
    idx = np.arange(1, n + 1)
    # tie-break equal radii by belief; the bonus (< 1e-4 m) is below any EDT step
    score = rho + 1e-4 * np.clip(belief, 0, 1)
    centers = ndimage.maximum_position(score, labels, idx)
    flat_labels = labels.ravel()
    count = np.bincount(flat_labels, minlength=n + 1)[1:]

    def mean_of(layer):
        v = np.where(np.isfinite(layer), layer, 0.0).ravel()
        k = np.bincount(flat_labels, weights=np.isfinite(layer).ravel().astype(float), minlength=n + 1)[1:]
        s = np.bincount(flat_labels, weights=v, minlength=n + 1)[1:]
        return np.where(k > 0, s / np.maximum(k, 1), np.nan)

    mean_f, mean_s, mean_o = (mean_of(x) for x in (flatness, slope, obstacle))
    ny, nx = safe_mask.shape
    cands = []
    for i, (cy, cx) in enumerate(centers):
        yy, xx = footprint_cells(cy, cx, rho_min_m, resolution_m, (ny, nx))
        under = labels[yy, xx] == i + 1
        footprint_belief = float(belief[yy[under], xx[under]].mean())
        r = float(rho[cy, cx])
        xy = origin_xy + (np.array([cx, cy], float) + 0.5) * resolution_m
        z = float(height[cy, cx]) if np.isfinite(height[cy, cx]) else float("nan")
        cands.append(
            Candidate(
                region_id=int(i + 1),
                center_world=np.array([xy[0], xy[1], z]),
                radius_m=r,
                belief=footprint_belief,
                area_m2=float(count[i] * resolution_m**2),
                feasible=r >= rho_min_m,
                mean_flatness_m=float(mean_f[i]),
                mean_slope_deg=float(mean_s[i]),
                mean_obstacle_m=float(mean_o[i]),
            )
        )
    return cands, full_labels
