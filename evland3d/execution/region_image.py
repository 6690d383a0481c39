"""The committed region in the image: its pixel mask, its depth, its outline as polygons.

Pixels (u, v) = (column, row), the pixel centre of column u at u, as in
:func:`evland3d.geometry.camera.project`.
"""

from __future__ import annotations

import cv2
import numpy as np

from evland3d.types import CameraIntrinsics


def project_region(
    cells_world: np.ndarray,
    T_world_cam: np.ndarray,
    intrinsics: CameraIntrinsics,
    shape: tuple[int, int] | None = None,
    cell_size_m: float | None = None,
) -> np.ndarray:
    """Mask of the image pixels covered by a region's grid cells.

    cells_world: (N, 3) cell centres, world frame (+z up), metres, z = surface height.
    T_world_cam: (4, 4) camera-to-world pose of the image.
    intrinsics:  the image's pinhole model (pixels).
    shape:       (H, W) of the mask; default (intrinsics.height, intrinsics.width).
    cell_size_m: side of a square cell; default the median nearest-neighbour
                 spacing of the cells (the grid resolution).
    Returns (H, W) bool. Each cell's square footprint (at its height) is
    projected and filled, so neighbouring cells tile without gaps; cells with
    a corner behind (or within 5 cm of) the camera are left out.
    """
    H, W = (intrinsics.height, intrinsics.width) if shape is None else (int(shape[0]), int(shape[1]))
    mask = np.zeros((H, W), dtype=np.uint8)
    cells = np.asarray(cells_world, dtype=np.float64).reshape(-1, 3)
    cells = cells[np.all(np.isfinite(cells), axis=1)]
    if cells.shape[0] == 0:
        return mask.astype(bool)
    if cell_size_m is None:
        cell_size_m = _cell_spacing(cells[:, :2])
    h = 0.5 * float(cell_size_m)
    offs = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    corners = (cells[:, None, :] + offs[None]).reshape(-1, 3)  # (4N, 3) world
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    pc = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2].reshape(-1, 4)
    keep = np.all(z > 0.05, axis=1)
    z = np.where(z > 0.05, z, 1.0).reshape(-1)
    uv = np.stack([intrinsics.fx * pc[:, 0] / z + intrinsics.cx, intrinsics.fy * pc[:, 1] / z + intrinsics.cy], 1)
    uv = uv.reshape(-1, 4, 2)[keep]
    # cull squares entirely outside the image, then fill the rest (sub-pixel: shift 4)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    vis = (hi[:, 0] >= -1) & (lo[:, 0] <= W) & (hi[:, 1] >= -1) & (lo[:, 1] <= H)
    shift = 4
    polys = np.round(np.clip(uv[vis], -1e5, 1e5) * (1 << shift)).astype(np.int32)
    for poly in polys:  # one call per cell: fillPoly of all at once would XOR overlaps
        cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _cell_spacing(xy: np.ndarray) -> float:
    """Median nearest-neighbour distance of (N, 2) points (metres); 0.1 for a single cell."""
    if xy.shape[0] < 2:
        return 0.1
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xy).query(xy, k=2)
    d = d[:, 1]
    d = d[d > 1e-9]
    return float(np.median(d)) if d.size else 0.1


def region_depth(depth_m: np.ndarray | None, region_mask: np.ndarray, stride: int = 1) -> float | None:
    """Median valid depth (metres, > 0 and finite) of ``depth_m`` (H, W) over ``region_mask`` (H, W) bool.

    stride: use every ``stride``-th pixel in u and v (2 is 4x cheaper and, for a
    region of thousands of pixels, as good).

    This is Z of the interaction matrix (the paper averages depth over the
    region; the median ignores dropouts and flying pixels). None when there
    is no depth or no valid pixel in the region. The depth image must be
    registered to the tracked image (same pixel grid).
    """
    if depth_m is None:
        return None
    d = np.asarray(depth_m)
    if d.shape != region_mask.shape:
        raise ValueError(f"depth {d.shape} and mask {region_mask.shape} differ in shape")
    st = max(1, int(stride))
    z = d[::st, ::st][np.asarray(region_mask, dtype=bool)[::st, ::st]]
    z = z[np.isfinite(z) & (z > 0)]
    if z.size == 0:
        return None
    k = z.size // 2
    part = np.partition(z, k)  # one partition: several times faster than np.median here
    if z.size % 2:
        return float(part[k])
    return 0.5 * (float(part[:k].max()) + float(part[k]))


def mask_polygons(mask_u8: np.ndarray) -> list[np.ndarray]:
    """Outer outlines of a uint8 mask's connected parts: list of (K, 2) float32 pixels."""
    contours, _ = cv2.findContours(mask_u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in contours:
        if c.shape[0] >= 3:
            c = cv2.approxPolyDP(c, 1.0, True)
        polys.append(c.reshape(-1, 2).astype(np.float32))
    return polys


def fill_polygons(polys: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 mask (255 inside) of outlines (K, 2) float pixels."""
    mask = np.zeros(shape, dtype=np.uint8)
    shift = 4
    for p in polys:
        q = np.round(np.clip(p, -1e5, 1e5) * (1 << shift)).astype(np.int32)
        if q.shape[0] >= 3:
            cv2.fillPoly(mask, [q], 255, lineType=cv2.LINE_8, shift=shift)
        # the outline itself counts (pixels on the boundary, thin parts)
        cv2.polylines(mask, [q], True, 255, 1, lineType=cv2.LINE_8, shift=shift)
    return mask


def check_gray(gray: np.ndarray) -> np.ndarray:
    """``gray`` as a C-contiguous (H, W) uint8 array; ValueError for anything else."""
    g = np.asarray(gray)
    if g.ndim != 2 or g.dtype != np.uint8:
        raise ValueError(f"gray must be an (H, W) uint8 image, got {g.shape} {g.dtype}")
    return np.ascontiguousarray(g)
