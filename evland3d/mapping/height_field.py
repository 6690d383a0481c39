"""Per-frame height field: the points of one frame binned into the grid's cells."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def build_height_field(points_world: np.ndarray, origin_xy: np.ndarray, resolution_m: float,
                       shape: tuple[int, int], min_points: int, margin: int = 0) -> HeightField | None:
    """Bin (N, 3) world-frame points (metres) into grid cells.

    Points outside the grid are ignored; returns None when none falls inside.
    """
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
    return HeightField((slice(y0, y1), slice(x0, x1)), count.reshape(sh), mean_z.reshape(sh),
                       observed.reshape(sh))
