"""Per-frame height field: the points of one frame binned into the grid's cells."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evland3d.jit import kernel, warm_up_by


@dataclass
class HeightField:
    """Cell statistics of one frame's world-frame points, on a window of the grid.

    The arrays cover only the grid cells ``window`` = (row slice, column slice)
    around what the frame saw, plus ``margin`` cells on each side, so that the
    per-frame cost does not grow with the grid. Arrays are (rows, cols), row = y.
    count:    int32, points that fell in the cell.
    mean_z:   float64 metres (world z), NaN where the cell is not observed.
    observed: bool, count >= the configured minimum.
    """

    window: tuple[slice, slice]
    count: np.ndarray
    mean_z: np.ndarray
    observed: np.ndarray


@kernel
def _bin_points(points, ox, oy, inv_res, nx, ny, count, sum_z, bounds):  # pragma: no cover - compiled
    """Add each point inside the grid to its cell (linear index row * nx + col), in point order.

    count: (ny * nx,) int32, sum_z: (ny * nx,) float64, both accumulated into;
    bounds: (4,) int64 set to the inside points' column min, column max, row min, row max.
    Returns the number of points inside.
    """
    n_in = 0
    x_lo, x_hi, y_lo, y_hi = nx, -1, ny, -1
    for i in range(points.shape[0]):
        fx = np.floor((points[i, 0] - ox) * inv_res)
        fy = np.floor((points[i, 1] - oy) * inv_res)
        if fx >= 0 and fx < nx and fy >= 0 and fy < ny:
            ix, iy = int(fx), int(fy)
            k = iy * nx + ix
            count[k] += 1
            sum_z[k] += points[i, 2]
            n_in += 1
            x_lo, x_hi = min(x_lo, ix), max(x_hi, ix)
            y_lo, y_hi = min(y_lo, iy), max(y_hi, iy)
    bounds[0], bounds[1], bounds[2], bounds[3] = x_lo, x_hi, y_lo, y_hi
    return n_in


def build_height_field(
    points_world: np.ndarray,
    origin_xy: np.ndarray,
    resolution_m: float,
    shape: tuple[int, int],
    min_points: int,
    margin: int = 0,
) -> HeightField | None:
    """Bin (N, 3) world-frame points (metres) into grid cells, in one pass over the points.

    Points outside the grid are ignored; returns None when none falls inside.
    """
    ny, nx = shape
    pts = np.asarray(points_world)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    count = np.zeros(ny * nx, np.int32)
    sum_z = np.zeros(ny * nx, np.float64)
    bounds = np.empty(4, np.int64)
    n_in = _bin_points(
        pts, np.float64(origin_xy[0]), np.float64(origin_xy[1]), 1.0 / resolution_m, nx, ny, count, sum_z, bounds
    )
    if n_in == 0:
        return None
    x0, x1 = max(int(bounds[0]) - margin, 0), min(int(bounds[1]) + 1 + margin, nx)
    y0, y1 = max(int(bounds[2]) - margin, 0), min(int(bounds[3]) + 1 + margin, ny)
    win = (slice(y0, y1), slice(x0, x1))
    count = count.reshape(ny, nx)[win].copy()
    sum_z = sum_z.reshape(ny, nx)[win]
    observed = count >= min_points
    mean_z = np.full(count.shape, np.nan)
    mean_z[observed] = sum_z[observed] / count[observed]
    return HeightField(win, count, mean_z, observed)


@warm_up_by
def _warm_up() -> None:
    """The kernel for float32 and float64 points, row-major and column-major (backproject's world cloud)."""
    pts = np.zeros((2, 3))
    for points in (pts.astype(np.float32), pts, np.asfortranarray(pts)):
        build_height_field(points, np.zeros(2), 1.0, (2, 2), 1)
