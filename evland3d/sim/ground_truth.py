"""Ground truth of a synthetic (or user) world, computed from its mesh.

Nothing here reads a builder's parameters: the height map is ray cast from
the triangles and the clearance map is derived from the height map, so the
same code gives the truth for built-in scenes and for user mesh files.

Grids follow the mapping convention: an (ny, nx) array indexed ``[iy, ix]``,
cell ``[iy, ix]`` covers ``[x0 + ix r, x0 + (ix + 1) r) x [y0 + iy r, y0 + (iy + 1) r)``
where ``(x0, y0) = origin_xy`` is the lower-left corner of cell ``[0, 0]``
and ``r = resolution_m`` (world frame, +z up, metres).

* :func:`height_map` - top-down orthographic ray cast: the height of the
  topmost surface above every cell centre.
* :func:`clearance_map` - per cell, the radius of the largest flat,
  step-free disk around it (see its docstring for the exact definition).
* :func:`scene_ground_truth` - both, cached per scene object.
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from evland3d.outputs import write_npz_atomic

logger = logging.getLogger(__name__)

Rect = tuple[float, float, float, float]
"""Axis-aligned rectangle ``(xmin, ymin, xmax, ymax)`` on the ground plane, metres, world frame."""


class MeshWorld(Protocol):
    """What :func:`scene_ground_truth` reads of a world (e.g. :class:`evland3d.sim.scenes.Scene`).

    This module depends on no scene type: scenes import it, not the reverse.
    """

    name: str
    mesh: o3d.geometry.TriangleMesh
    regions: dict[str, Rect]


# ---------------------------------------------------------------------------
# grids


class _Grid:
    """Shared indexing of :class:`HeightMap` and :class:`ClearanceMap`.

    Needs ``origin_xy``, ``resolution_m`` and ``shape``.
    """

    origin_xy: tuple[float, float]
    resolution_m: float

    @property
    def shape(self) -> tuple[int, int]:  # pragma: no cover - overridden
        raise NotImplementedError

    @property
    def extent(self) -> Rect:
        """``(xmin, ymin, xmax, ymax)`` covered by the grid, world frame, metres."""
        ny, nx = self.shape
        x0, y0 = self.origin_xy
        r = self.resolution_m
        return (float(x0), float(y0), float(x0 + nx * r), float(y0 + ny * r))

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xs, ys)``: (nx,) and (ny,) world x / y of the cell centres, metres."""
        ny, nx = self.shape
        x0, y0 = self.origin_xy
        r = self.resolution_m
        return x0 + (np.arange(nx) + 0.5) * r, y0 + (np.arange(ny) + 0.5) * r

    def index(self, x, y):
        """``(iy, ix, inside)`` of the cells containing world points (x, y) (scalars or arrays, metres).

        ``iy``, ``ix`` are clipped into the grid; ``inside`` says whether the
        point lies in the grid at all.
        """
        ny, nx = self.shape
        xa, ya = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        fx = np.floor((xa - self.origin_xy[0]) / self.resolution_m)
        fy = np.floor((ya - self.origin_xy[1]) / self.resolution_m)
        inside = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)
        ix = np.clip(np.nan_to_num(fx, nan=-1), 0, nx - 1).astype(np.intp)
        iy = np.clip(np.nan_to_num(fy, nan=-1), 0, ny - 1).astype(np.intp)
        return iy, ix, inside

    def _sample(self, layer: np.ndarray, x, y, outside=np.nan):
        iy, ix, inside = self.index(x, y)
        out = np.where(inside, layer[iy, ix], outside).astype(np.float64)
        return float(out) if out.ndim == 0 else out


@dataclass
class HeightMap(_Grid):
    """Top-down height of the topmost surface.

    origin_xy:    world (x, y) of the lower-left corner of cell ``[0, 0]``, metres.
    resolution_m: cell side, metres.
    z:            (ny, nx) float64, world z of the first surface hit by a ray
                  straight down through the cell centre, metres; NaN where the
                  ray hits nothing.
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    z: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.z.shape)

    def at(self, x, y):
        """Height (metres) of the cell containing (x, y); NaN outside the grid or where no surface."""
        return self._sample(self.z, x, y)

    def max_within(self, x: float, y: float, radius_m: float) -> float:
        """Highest surface (metres) among cells whose centres lie within ``radius_m`` of (x, y).

        NaN cells are ignored; NaN if no cell with a surface is in the disk
        (the containing cell is always included).
        """
        if radius_m <= 0.0:
            return self.at(x, y)
        r = self.resolution_m
        ny, nx = self.shape
        x0, y0 = self.origin_xy
        ix0 = max(int(math.floor((x - radius_m - x0) / r)), 0)
        ix1 = min(int(math.floor((x + radius_m - x0) / r)) + 1, nx)
        iy0 = max(int(math.floor((y - radius_m - y0) / r)), 0)
        iy1 = min(int(math.floor((y + radius_m - y0) / r)) + 1, ny)
        vals = []
        if ix0 < ix1 and iy0 < iy1:
            xs = x0 + (np.arange(ix0, ix1) + 0.5) * r
            ys = y0 + (np.arange(iy0, iy1) + 0.5) * r
            gx, gy = np.meshgrid(xs, ys)
            disk = (gx - x) ** 2 + (gy - y) ** 2 <= radius_m**2
            vals = self.z[iy0:iy1, ix0:ix1][disk]
        centre = self.at(x, y)
        vals = np.append(np.asarray(vals, dtype=np.float64), centre)
        vals = vals[np.isfinite(vals)]
        return float(vals.max()) if vals.size else math.nan

    def save_npz(self, path: str | Path) -> None:
        """Write ``origin_xy``, ``resolution_m``, ``z`` to an ``.npz`` file."""
        write_npz_atomic(
            path,
            origin_xy=np.asarray(self.origin_xy, dtype=np.float64),
            resolution_m=np.float64(self.resolution_m),
            z=self.z,
        )

    @classmethod
    def load_npz(cls, path: str | Path) -> HeightMap:
        """Read a file written by :meth:`save_npz`."""
        with np.load(path) as f:
            return cls(tuple(float(v) for v in f["origin_xy"]), float(f["resolution_m"]), np.array(f["z"]))


@dataclass
class ClearanceMap(_Grid):
    """Per-cell radius of the largest flat, step-free disk (see :func:`clearance_map`).

    origin_xy:    world (x, y) of the lower-left corner of cell ``[0, 0]``, metres.
    resolution_m: cell side, metres.
    clearance_m:  (ny, nx) float64, metres; 0 for cells that are not flat
                  (including no-surface cells).
    plateau:      (ny, nx) int32 plateau label of every flat cell (1, 2, ...),
                  0 where not flat; None if not kept.
    slope_deg:    (ny, nx) float64 local slope, degrees; NaN where it could not
                  be fitted; None if not kept.
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    clearance_m: np.ndarray
    plateau: np.ndarray | None = None
    slope_deg: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.clearance_m.shape)

    @property
    def flat(self) -> np.ndarray:
        """(ny, nx) bool, cells that belong to a plateau."""
        if self.plateau is not None:
            return self.plateau > 0
        return self.clearance_m > 0

    def at(self, x, y):
        """Clearance (metres) of the cell containing (x, y) (nearest cell, no interpolation).

        Scalars or arrays; NaN outside the grid.
        """
        return self._sample(self.clearance_m, x, y)

    def feasible(self, rho_min_m: float) -> np.ndarray:
        """(ny, nx) bool, cells whose clearance is at least ``rho_min_m``."""
        return self.clearance_m >= rho_min_m

    def feasible_regions(self, rho_min_m: float) -> tuple[np.ndarray, int]:
        """``(labels, n)``: 8-connected components of :meth:`feasible` (labels (ny, nx) int32, 0 = none)."""
        labels, n = ndimage.label(self.feasible(rho_min_m), structure=np.ones((3, 3), dtype=bool))
        return labels.astype(np.int32), int(n)

    def best(self) -> tuple[float, float, float]:
        """``(x, y, clearance_m)`` of the cell with the largest clearance (centre, world frame)."""
        iy, ix = np.unravel_index(int(np.argmax(self.clearance_m)), self.shape)
        xs, ys = self.cell_centers()
        return float(xs[ix]), float(ys[iy]), float(self.clearance_m[iy, ix])

    def save_npz(self, path: str | Path) -> None:
        """Write the grid and its layers to an ``.npz`` file (absent layers are left out)."""
        arrays = dict(
            origin_xy=np.asarray(self.origin_xy, dtype=np.float64),
            resolution_m=np.float64(self.resolution_m),
            clearance_m=self.clearance_m,
        )
        if self.plateau is not None:
            arrays["plateau"] = self.plateau
        if self.slope_deg is not None:
            arrays["slope_deg"] = self.slope_deg
        write_npz_atomic(path, **arrays)

    @classmethod
    def load_npz(cls, path: str | Path) -> ClearanceMap:
        """Read a file written by :meth:`save_npz`."""
        with np.load(path) as f:
            return cls(
                tuple(float(v) for v in f["origin_xy"]),
                float(f["resolution_m"]),
                np.array(f["clearance_m"]),
                np.array(f["plateau"]) if "plateau" in f.files else None,
                np.array(f["slope_deg"]) if "slope_deg" in f.files else None,
            )


# ---------------------------------------------------------------------------
# height map


def _raycasting_scene(mesh) -> o3d.t.geometry.RaycastingScene:
    if isinstance(mesh, o3d.t.geometry.RaycastingScene):
        return mesh
    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        verts = mesh.vertex.positions.numpy()
        tris = mesh.triangle.indices.numpy()
    else:
        verts = np.asarray(mesh.vertices)
        tris = np.asarray(mesh.triangles)
    rcs = o3d.t.geometry.RaycastingScene()
    if len(tris):
        rcs.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(verts, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(tris, dtype=np.uint32)),
        )
    return rcs


def _z_top(mesh) -> float:
    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        verts = mesh.vertex.positions.numpy()
    else:
        verts = np.asarray(mesh.vertices)
    return float(verts[:, 2].max()) if len(verts) else 0.0


def height_map(mesh: o3d.geometry.TriangleMesh, extent: Rect, resolution_m: float = 0.02) -> HeightMap:
    """Top-down orthographic height map of ``mesh`` over ``extent``.

    mesh:         legacy or tensor triangle mesh, world frame (+z up), metres.
    extent:       ``(xmin, ymin, xmax, ymax)``, metres; the grid starts at
                  ``(xmin, ymin)`` and has ``ceil(width / resolution_m)`` cells
                  per axis (the last ones may reach slightly past the extent).
    resolution_m: cell side, metres.

    One ray per cell centre, from 1 m above the mesh's highest vertex straight
    down (direction -z), through ``open3d.t.geometry.RaycastingScene``; the
    cell's height is the z of the first hit (the topmost surface), NaN when
    the ray hits nothing. Vertical faces are never seen.
    """
    xmin, ymin, xmax, ymax = (float(v) for v in extent)
    r = float(resolution_m)
    if not (r > 0 and xmax > xmin and ymax > ymin):
        raise ValueError(f"height_map: bad extent {extent!r} or resolution {resolution_m!r}")
    nx = max(int(math.ceil((xmax - xmin) / r - 1e-6)), 1)
    ny = max(int(math.ceil((ymax - ymin) / r - 1e-6)), 1)
    z0 = _z_top(mesh) + 1.0
    xs = xmin + (np.arange(nx) + 0.5) * r
    ys = ymin + (np.arange(ny) + 0.5) * r
    gx, gy = np.meshgrid(xs, ys)
    rays = np.zeros((ny * nx, 6), dtype=np.float32)
    rays[:, 0] = gx.ravel()
    rays[:, 1] = gy.ravel()
    rays[:, 2] = z0
    rays[:, 5] = -1.0
    t_hit = _raycasting_scene(mesh).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    z = np.where(np.isfinite(t_hit), np.float64(np.float32(z0)) - t_hit, np.nan).reshape(ny, nx)
    return HeightMap((xmin, ymin), r, z)


# ---------------------------------------------------------------------------
# clearance map


def _median_axis0(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(median, count)`` over axis 0 of a (K, ny, nx) array, ignoring NaN (median NaN where count is 0)."""
    cnt = np.isfinite(d).sum(axis=0)
    srt = np.sort(d, axis=0)  # NaN sort last
    lo = np.clip((cnt - 1) // 2, 0, None)[None]
    hi = np.clip(cnt // 2, 0, d.shape[0] - 1)[None]
    med = 0.5 * (np.take_along_axis(srt, lo, 0)[0] + np.take_along_axis(srt, hi, 0)[0])
    return np.where(cnt > 0, med, np.nan), cnt


def _local_slope(z: np.ndarray, r: float, step_tol_m: float, radius_cells: int, min_pairs: int):
    """Per-cell slope (degrees) from the median neighbour differences in the window around it.

    Window: the (2w+1)^2 cells centred on the cell. Its x differences are
    ``z[i, j+1] - z[i, j]`` for every horizontally adjacent pair inside it
    ((2w+1) 2w of them), the y differences likewise; pairs with a missing
    height or a difference above ``step_tol_m`` (a step) are left out. The
    gradient is (median x difference, median y difference) / r, the slope
    its angle. A median ignores a minority of pairs that straddle a small
    step (below tolerance) or a step's edge, so steps do not read as slopes,
    while on a ramp every pair shows the incline. NaN where the cell has no
    surface or fewer than ``min_pairs`` pairs remain on either axis.
    """
    ny, nx = z.shape
    w = radius_cells
    zp = np.pad(z.astype(np.float32), w + 1, constant_values=np.nan)  # float32: half the sorting time
    dx = zp[:, 1:] - zp[:, :-1]  # dx[a, b] = zp[a, b+1] - zp[a, b]
    dy = zp[1:, :] - zp[:-1, :]
    dx = np.where(np.abs(dx) <= step_tol_m, dx, np.nan)
    dy = np.where(np.abs(dy) <= step_tol_m, dy, np.nan)
    o = w + 1  # offset of cell (0, 0) in the padded grid
    gx = np.stack([dx[o + a : o + a + ny, o + b : o + b + nx] for a in range(-w, w + 1) for b in range(-w, w)])
    gy = np.stack([dy[o + a : o + a + ny, o + b : o + b + nx] for a in range(-w, w) for b in range(-w, w + 1)])
    mx, cx = _median_axis0(gx)
    my, cy = _median_axis0(gy)
    ok = np.isfinite(z) & (cx >= min_pairs) & (cy >= min_pairs)
    slope = np.degrees(np.arctan(np.hypot(mx.astype(np.float64), my.astype(np.float64)) / r))
    return np.where(ok, slope, np.nan)


def clearance_map(
    hm: HeightMap,
    *,
    step_tol_m: float = 0.05,
    slope_max_deg: float = 10.0,
    slope_radius_cells: int = 2,
) -> ClearanceMap:
    """Radius of the largest flat, step-free disk around every cell of ``hm``.

    Definition (r = ``hm.resolution_m``, heights in metres):

    1. Local slope: in the ``(2w+1) x (2w+1)`` window around a cell
       (w = ``slope_radius_cells``, 2: a 10 cm window at 2 cm cells), take
       the height differences of all horizontally adjacent cell pairs and of
       all vertically adjacent pairs, leaving out pairs with a missing height
       or a difference above ``step_tol_m``. Gradient = (median x
       difference, median y difference) / r; slope = its angle. The medians
       ignore a minority of pairs that straddle a step, so a step (even one
       within tolerance) does not read as a slope next to it, while a ramp
       shows its incline in every pair.
    2. A cell is *flat* when it has a surface, at least 4 pairs remain on
       each axis, and its slope is below ``slope_max_deg``. No-surface cells
       (NaN: pits, holes, outside the mesh) are never flat.
    3. *Plateaus*: flat cells are joined through their 4-neighbours whose
       height differs by at most ``step_tol_m`` (a larger difference is a
       step, which separates plateaus); a plateau is a connected component of
       that graph. (A cell whose 4-neighbour in the same plateau, reached
       round a loop, is more than ``step_tol_m`` away is dropped from the
       plateau, so no step lies inside one.)
    4. Clearance of a flat cell = Euclidean distance from its centre to the
       centre of the nearest cell *not* in its plateau (a non-flat cell, a
       no-surface cell, another plateau's cell, or any cell outside the grid),
       minus r / 2: the distance to that cell's near edge along the axes.
       Clearance of a non-flat cell is 0. Computed with
       ``scipy.ndimage.distance_transform_edt`` per plateau over its bounding
       box; the result is exact along the axes and overestimates by at most
       (sqrt(2) - 1) r / 2 (4 mm at 2 cm) when the nearest outside cell is
       diagonal.

    Because step 1 ignores the pairs across a step, cells right next to a
    step are not eroded: a 2 m box top has clearance 1.0 m (to one
    cell) at its centre and the floor beside it keeps its full clearance.

    Returns a :class:`ClearanceMap` on the same grid, with the plateau labels
    and slopes kept.
    """
    t0 = time.perf_counter()
    z = np.asarray(hm.z, dtype=np.float64)
    r = float(hm.resolution_m)
    ny, nx = z.shape
    slope = _local_slope(z, r, step_tol_m, slope_radius_cells, min_pairs=4)
    flat = np.isfinite(slope) & (slope < slope_max_deg)
    plateau, n_plateaus = _plateaus(z, flat, step_tol_m)
    clearance = _plateau_clearance(plateau, r)
    logger.debug(
        "clearance_map: %dx%d cells, %d plateaus, %.0f ms", ny, nx, n_plateaus, 1e3 * (time.perf_counter() - t0)
    )
    return ClearanceMap(hm.origin_xy, r, clearance, plateau, slope)


_NEIGHBOUR_PAIRS = (
    ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
    ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
)
"""Index pairs of every horizontally and every vertically adjacent cell pair of a 2-D grid."""


def _plateaus(z: np.ndarray, flat: np.ndarray, step_tol_m: float) -> tuple[np.ndarray, int]:
    """``(plateau, n)``: (ny, nx) int32 labels 1..n of the plateaus of :func:`clearance_map` (step 3), 0 elsewhere.

    z: (ny, nx) heights, metres; flat: (ny, nx) bool flat cells.
    """
    ny, nx = z.shape
    # plateaus: components of flat cells linked through small 4-neighbour height differences
    idx = np.arange(ny * nx).reshape(ny, nx)
    rows, cols = [], []
    for a_sl, b_sl in _NEIGHBOUR_PAIRS:
        link = flat[a_sl] & flat[b_sl] & (np.abs(z[a_sl] - z[b_sl]) <= step_tol_m)
        rows.append(idx[a_sl][link])
        cols.append(idx[b_sl][link])
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(ny * nx, ny * nx))
    _, comp = connected_components(graph, directed=False)
    comp = comp.reshape(ny, nx)
    # relabel flat cells 1..K (compact), 0 elsewhere
    uniq, inv = np.unique(comp[flat], return_inverse=True)
    plateau = np.zeros((ny, nx), dtype=np.int32)
    plateau[flat] = inv.astype(np.int32) + 1

    # no step inside a plateau (only possible round a loop): drop both cells
    broken = np.zeros((ny, nx), dtype=bool)
    for a_sl, b_sl in _NEIGHBOUR_PAIRS:
        bad = (plateau[a_sl] > 0) & (plateau[a_sl] == plateau[b_sl]) & (np.abs(z[a_sl] - z[b_sl]) > step_tol_m)
        broken[a_sl] |= bad
        broken[b_sl] |= bad
    if broken.any():
        plateau[broken] = 0
    return plateau, len(uniq)


def _plateau_clearance(plateau: np.ndarray, r: float) -> np.ndarray:
    """(ny, nx) clearance (metres) of every plateau cell (step 4 of :func:`clearance_map`), 0 elsewhere.

    plateau: (ny, nx) int32 labels (0 = not flat); r: cell side, metres.
    """
    clearance = np.zeros(plateau.shape, dtype=np.float64)
    for k, sl in enumerate(ndimage.find_objects(plateau), start=1):
        if sl is None:
            continue
        sub = plateau[sl] == k
        if sub.shape[0] <= 2 or sub.shape[1] <= 2:
            # one or two cells thick: the nearest outside cell is an axis neighbour
            clearance[sl][sub] = 0.5 * r
            continue
        d = ndimage.distance_transform_edt(np.pad(sub, 1), sampling=r)[1:-1, 1:-1]
        clearance[sl][sub] = d[sub] - 0.5 * r
    return clearance


# ---------------------------------------------------------------------------
# per-scene cache


_cache: dict[int, tuple[weakref.ref, dict]] = {}


def _scene_extent(scene: MeshWorld) -> Rect:
    ext = scene.regions.get("extent") if scene.regions else None
    if ext is not None:
        return tuple(float(v) for v in ext)
    lo = scene.mesh.get_min_bound()
    hi = scene.mesh.get_max_bound()
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def scene_ground_truth(
    scene: MeshWorld, resolution_m: float = 0.02, *, step_tol_m: float = 0.05, slope_max_deg: float = 10.0
) -> tuple[HeightMap, ClearanceMap]:
    """``(HeightMap, ClearanceMap)`` of ``scene`` over ``scene.regions['extent']`` (else the mesh's x/y bounds).

    Cached per scene object (weakly, by identity) and per parameter set; the
    cache entry is dropped if the mesh's vertex or triangle count changed.
    A 14 m scene at 0.02 m (700 x 700 cells) takes well under a second.
    """
    key = (float(resolution_m), float(step_tol_m), float(slope_max_deg))
    sig = (len(scene.mesh.vertices), len(scene.mesh.triangles))
    entry = _cache.get(id(scene))
    if entry is None or entry[0]() is not scene:
        for k in [k for k, v in _cache.items() if v[0]() is None]:
            del _cache[k]
        entry = (weakref.ref(scene), {})
        _cache[id(scene)] = entry
    store = entry[1]
    hit = store.get(key)
    if hit is not None and hit[0] == sig:
        return hit[1], hit[2]
    t0 = time.perf_counter()
    hm = height_map(scene.mesh, _scene_extent(scene), resolution_m)
    t1 = time.perf_counter()
    cm = clearance_map(hm, step_tol_m=step_tol_m, slope_max_deg=slope_max_deg)
    t2 = time.perf_counter()
    logger.debug(
        "ground truth of %s: height map %.0f ms, clearance %.0f ms", scene.name, 1e3 * (t1 - t0), 1e3 * (t2 - t1)
    )
    store[key] = (sig, hm, cm)
    return hm, cm
