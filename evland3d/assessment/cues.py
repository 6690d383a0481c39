"""Frame-wise geometric cues on the height field (docs/design.md step 2).

Every cue is a (ny, nx) float64 map on the grid, NaN where it cannot be
computed this frame:
- flatness f: RMS residual (metres) of a least-squares plane fitted to the
  cell heights of a small square patch around the cell;
- slope s: angle (degrees) between the normal of a plane fitted over a larger
  patch and world up;
- obstacle o: the largest height difference (metres) between observed cells
  within ``obstacle_radius_m`` of the cell, i.e. the step a landing leg could
  meet there.
Plane fits use box-filtered moment sums, so each costs a few array passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from evland3d.mapping.height_field import HeightField

#: share of a patch's cells that must be observed for its plane fit to count
MIN_PATCH_FILL = 0.6


@dataclass
class CueMaps:
    flatness_m: np.ndarray
    slope_deg: np.ndarray
    obstacle_m: np.ndarray
    valid: np.ndarray  # bool: the cell is observed and every cue is defined


def _odd_cells(length_m: float, resolution_m: float) -> int:
    k = max(int(round(length_m / resolution_m)), 2)
    return k if k % 2 == 1 else k + 1


def plane_fit(
    height: np.ndarray, observed: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane z = a x + b y + c over every k x k patch of cells.

    height: (ny, nx) metres; observed: (ny, nx) bool. Coordinates are in cells.
    Returns (a, b, rms_residual_m, fill): gradients in metres per cell, the RMS
    residual of the patch's observed cells to their plane, and the observed share.
    """
    ny, nx = height.shape
    w = observed.astype(np.float64)
    h = np.where(observed, height, 0.0)
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)

    def box(a):
        return ndimage.uniform_filter(a, size=k, mode="constant", cval=0.0)

    sw = box(w)
    safe = np.maximum(sw, 1e-12)
    mx, my, mh = box(w * xx) / safe, box(w * yy) / safe, box(w * h) / safe
    cxx = box(w * xx * xx) / safe - mx * mx
    cyy = box(w * yy * yy) / safe - my * my
    cxy = box(w * xx * yy) / safe - mx * my
    cxh = box(w * xx * h) / safe - mx * mh
    cyh = box(w * yy * h) / safe - my * mh
    chh = box(w * h * h) / safe - mh * mh
    det = cxx * cyy - cxy * cxy
    ok = det > 1e-9
    det_safe = np.where(ok, det, 1.0)
    a = np.where(ok, (cyy * cxh - cxy * cyh) / det_safe, np.nan)
    b = np.where(ok, (cxx * cyh - cxy * cxh) / det_safe, np.nan)
    resid = np.maximum(chh - a * cxh - b * cyh, 0.0)
    return a, b, np.sqrt(resid), sw  # sw is the mean of w over the patch = observed share


def disk_mask(radius_cells: int) -> np.ndarray:
    """(2r+1, 2r+1) bool: cells whose centre is within ``radius_cells`` of the middle one
    (scikit-image's ``morphology.disk``, the structuring element the field uses)."""
    from skimage.morphology import disk

    return disk(int(radius_cells), dtype=bool)


def compute_cues(
    hf: HeightField, resolution_m: float, flatness_window_m: float, slope_window_m: float, obstacle_radius_m: float
) -> CueMaps:
    """Flatness, slope and obstacle maps of one frame's height field."""
    obs = hf.observed
    kf = _odd_cells(flatness_window_m, resolution_m)
    ks = _odd_cells(slope_window_m, resolution_m)
    a, b, rms, fill_f = plane_fit(hf.mean_z, obs, kf)
    fill_s = fill_f
    if ks != kf:
        a, b, _, fill_s = plane_fit(hf.mean_z, obs, ks)
    slope = np.degrees(np.arctan(np.hypot(a, b) / resolution_m))

    r_cells = int(round(obstacle_radius_m / resolution_m))
    if r_cells >= 1:
        fp = disk_mask(r_cells)
        hi = ndimage.maximum_filter(np.where(obs, hf.mean_z, -np.inf), footprint=fp, mode="constant", cval=-np.inf)
        lo = ndimage.minimum_filter(np.where(obs, hf.mean_z, np.inf), footprint=fp, mode="constant", cval=np.inf)
        step = hi - lo
    else:
        step = np.zeros_like(hf.mean_z)
    valid = (
        obs
        & (fill_f >= MIN_PATCH_FILL)
        & (fill_s >= MIN_PATCH_FILL)
        & np.isfinite(rms)
        & np.isfinite(slope)
        & np.isfinite(step)
    )
    nan = np.nan
    return CueMaps(
        flatness_m=np.where(valid, rms, nan),
        slope_deg=np.where(valid, slope, nan),
        obstacle_m=np.where(valid, step, nan),
        valid=valid,
    )
