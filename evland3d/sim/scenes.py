"""Procedural, seeded test worlds as Open3D triangle meshes.

Every scene is in the world frame W of the contract: gravity-aligned, +z up,
metres, centred at the origin and covering ``[-extent_m/2, extent_m/2]`` in x
and y. The ground datum is z = 0.

The meshes are built for ray casting (``open3d.t.geometry.RaycastingScene``):
surfaces that must be closed (floors, terrain) are single indexed meshes whose
triangles share vertices along every common edge, so no ray slips through a
crack. Objects standing on the ground (boxes, crates) are separate closed boxes
that overlap the ground; overlapping geometry is harmless for ray casting.

Builders: :func:`flat_floor_with_boxes`, :func:`rough_field`, :func:`ramp`,
:func:`floor_with_pit`; :func:`build_scene` picks one by name and
:func:`mesh_file_scene` wraps a user mesh file.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy import ndimage

logger = logging.getLogger(__name__)

Rect = tuple[float, float, float, float]
"""Axis-aligned rectangle ``(xmin, ymin, xmax, ymax)`` on the ground plane, metres, world frame."""


@dataclass(frozen=True)
class Obstacle:
    """Axis-aligned box footprint on the ground plane (world frame, metres).

    ``z_top`` is the world z of the box's top face.
    """

    xmin: float
    ymin: float
    xmax: float
    ymax: float
    z_top: float

    @property
    def center(self) -> tuple[float, float]:
        """(x, y) of the footprint centre, metres."""
        return (0.5 * (self.xmin + self.xmax), 0.5 * (self.ymin + self.ymax))

    @property
    def rect(self) -> Rect:
        """The footprint as ``(xmin, ymin, xmax, ymax)``."""
        return (self.xmin, self.ymin, self.xmax, self.ymax)


@dataclass
class Scene:
    """A synthetic world.

    name:      builder name (see :data:`SCENE_BUILDERS`).
    mesh:      the whole world as one legacy triangle mesh, world frame, metres.
    obstacles: every box standing on the ground (footprint + top height).
    flat_tops: the subset of ``obstacles`` that are flat-topped landing decoys
               or targets (e.g. crates, pallets on rough ground).
    regions:   named rectangles ``(xmin, ymin, xmax, ymax)``, world frame,
               metres. Always holds ``'extent'``; ``'pit'`` for
               :func:`floor_with_pit`, ``'keep_clear'`` (and ``'keep_clear_1'``
               ...) for :func:`flat_floor_with_boxes` when requested.
    """

    name: str
    mesh: o3d.geometry.TriangleMesh
    obstacles: list[Obstacle] = field(default_factory=list)
    flat_tops: list[Obstacle] = field(default_factory=list)
    regions: dict[str, Rect] = field(default_factory=dict)

    def clearance_m(self, x, y):
        """Horizontal distance from (x, y) to the nearest obstacle footprint.

        x, y: scalars or arrays broadcastable to one shape, world frame, metres.
        Returns the distance in metres to the nearest footprint edge, 0 inside a
        footprint, ``inf`` when the scene has no obstacles; a float for scalar
        input, else an array of the broadcast shape. Pits and other regions are
        not obstacles.
        """
        xa, ya = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        scalar = xa.ndim == 0
        if not self.obstacles:
            out = np.full(xa.shape, np.inf)
        else:
            boxes = np.array([o.rect for o in self.obstacles], dtype=np.float64)  # (M, 4)
            px = xa[..., None]
            py = ya[..., None]
            dx = np.maximum(np.maximum(boxes[:, 0] - px, px - boxes[:, 2]), 0.0)
            dy = np.maximum(np.maximum(boxes[:, 1] - py, py - boxes[:, 3]), 0.0)
            out = np.hypot(dx, dy).min(axis=-1)
        return float(out) if scalar else out


# ---------------------------------------------------------------------------
# mesh helpers


def _mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    """Legacy mesh from (V, 3) float64 vertices and (T, 3) int triangles."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.ascontiguousarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.ascontiguousarray(triangles, dtype=np.int32)),
    )
    return mesh


def _grid_mesh(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, keep: np.ndarray | None = None):
    """Indexed, crack-free mesh over a rectilinear grid.

    xs: (NX,) increasing x coordinates; ys: (NY,) increasing y coordinates;
    z:  (NY, NX) heights (world z, metres) at the grid nodes;
    keep: optional (NY-1, NX-1) bool, which cells get their two triangles.
    Triangles are wound counter-clockwise seen from +z (normals point up).
    """
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.stack([gx.ravel(), gy.ravel(), np.asarray(z, dtype=np.float64).ravel()], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    v00 = idx[:-1, :-1]
    v10 = idx[:-1, 1:]
    v01 = idx[1:, :-1]
    v11 = idx[1:, 1:]
    if keep is None:
        keep = np.ones(v00.shape, dtype=bool)
    t1 = np.stack([v00[keep], v10[keep], v11[keep]], axis=1)
    t2 = np.stack([v00[keep], v11[keep], v01[keep]], axis=1)
    return _mesh(vertices, np.concatenate([t1, t2], axis=0))


def _box(xmin: float, ymin: float, xmax: float, ymax: float, zmin: float, zmax: float):
    """Closed axis-aligned box mesh, world frame, metres."""
    box = o3d.geometry.TriangleMesh.create_box(xmax - xmin, ymax - ymin, zmax - zmin)
    box.translate((xmin, ymin, zmin))
    return box


def _finish(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    mesh.compute_vertex_normals()
    return mesh


def _extent_rect(extent_m: float) -> Rect:
    h = 0.5 * float(extent_m)
    return (-h, -h, h, h)


def _rects_overlap(a: Rect, b: Rect, margin: float = 0.0) -> bool:
    return not (
        a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1]
    )


def _as_rect_list(keep_clear) -> list[Rect]:
    """None, one rectangle, or a sequence of rectangles -> list of rectangles."""
    if keep_clear is None:
        return []
    arr = np.asarray(keep_clear, dtype=np.float64)
    if arr.shape == (4,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"keep_clear must be (xmin, ymin, xmax, ymax) or a list of those, got {keep_clear!r}")
    return [tuple(float(v) for v in row) for row in arr]


# ---------------------------------------------------------------------------
# builders


def flat_floor_with_boxes(
    seed: int,
    extent_m: float = 14.0,
    n_boxes: int = 8,
    box_size_m: tuple[float, float] = (0.3, 0.7),
    box_height_m: tuple[float, float] = (0.2, 0.6),
    keep_clear: Rect | Sequence[Rect] | None = None,
) -> Scene:
    """Floor z = 0 with ``n_boxes`` axis-aligned boxes scattered at random.

    Each box's width and depth are drawn independently from ``box_size_m``
    (uniform, metres) and its height from ``box_height_m``. Boxes do not overlap
    each other (0.1 m gap), stay 0.5 m inside the floor's edge and do not
    touch any ``keep_clear`` rectangle (one ``(xmin, ymin, xmax, ymax)`` or a
    list of them, stored as ``regions['keep_clear']``, ``'keep_clear_1'``, ...).
    If a box cannot be placed after many tries it is left out (logged).
    """
    rng = np.random.default_rng(seed)
    half = 0.5 * extent_m
    clear = _as_rect_list(keep_clear)
    obstacles: list[Obstacle] = []
    mesh = _grid_mesh(np.array([-half, half]), np.array([-half, half]), np.zeros((2, 2)))
    lo = -half + 0.5
    for _ in range(n_boxes):
        for _attempt in range(200):
            w, d = rng.uniform(box_size_m[0], box_size_m[1], size=2)
            h = rng.uniform(box_height_m[0], box_height_m[1])
            x0 = rng.uniform(lo, half - 0.5 - w)
            y0 = rng.uniform(lo, half - 0.5 - d)
            rect = (float(x0), float(y0), float(x0 + w), float(y0 + d))
            if any(_rects_overlap(rect, c) for c in clear):
                continue
            if any(_rects_overlap(rect, o.rect, margin=0.1) for o in obstacles):
                continue
            obstacles.append(Obstacle(*rect, z_top=float(h)))
            mesh += _box(*rect, 0.0, float(h))
            break
        else:
            logger.warning("flat_floor_with_boxes: could not place box %d of %d", len(obstacles) + 1, n_boxes)
    regions: dict[str, Rect] = {"extent": _extent_rect(extent_m)}
    for i, c in enumerate(clear):
        regions["keep_clear" if i == 0 else f"keep_clear_{i}"] = c
    logger.debug("flat_floor_with_boxes(seed=%d): %d boxes", seed, len(obstacles))
    return Scene("flat_floor_with_boxes", _finish(mesh), obstacles, [], regions)


def rough_field(
    seed: int,
    extent_m: float = 14.0,
    amplitude_m: float = 0.12,
    feature_m: float = 0.25,
    flat_tops: Sequence[tuple[float, float, float, float]] = (),
    spacing_m: float = 0.05,
) -> Scene:
    """Rough terrain (a heightfield) with optional flat-topped boxes on it.

    Heights: white noise smoothed by a Gaussian of sigma ``feature_m / 2`` (so
    bumps are about ``feature_m`` across), normalised to unit std and mapped
    through ``amplitude_m * tanh(0.6 * g)``: std about ``amplitude_m / 2``,
    strictly within ``+-amplitude_m`` of z = 0. Vertex spacing ``spacing_m``
    (0.05 m: about 80 k vertices for 14 m).

    flat_tops: ``(cx, cy, size_m, height_m)`` squares (e.g. a 0.8 m crate, a
    1.7 m pallet): a box of footprint ``size_m x size_m`` centred at (cx, cy)
    whose top is flat at world z = ``height_m`` (the terrain datum is z = 0)
    and whose bottom is sunk below the terrain. Listed in ``Scene.flat_tops``
    and in ``Scene.obstacles``.
    """
    rng = np.random.default_rng(seed)
    half = 0.5 * extent_m
    n = int(round(extent_m / spacing_m)) + 1
    xs = np.linspace(-half, half, n)
    step = xs[1] - xs[0]
    noise = rng.standard_normal((n, n))
    smooth = ndimage.gaussian_filter(noise, sigma=0.5 * feature_m / step, mode="reflect")
    g = (smooth - smooth.mean()) / max(float(smooth.std()), 1e-12)
    z = amplitude_m * np.tanh(0.6 * g)
    mesh = _grid_mesh(xs, xs, z)
    tops: list[Obstacle] = []
    for cx, cy, size, height in flat_tops:
        s = 0.5 * float(size)
        ob = Obstacle(float(cx) - s, float(cy) - s, float(cx) + s, float(cy) + s, z_top=float(height))
        if ob.z_top <= amplitude_m:
            logger.warning("rough_field: flat top at (%.2f, %.2f) with z_top %.2f m may be buried", cx, cy, height)
        tops.append(ob)
        mesh += _box(*ob.rect, -amplitude_m - 0.05, ob.z_top)
    logger.debug("rough_field(seed=%d): %d vertices, %d flat tops", seed, n * n, len(tops))
    return Scene("rough_field", _finish(mesh), list(tops), list(tops), {"extent": _extent_rect(extent_m)})


def ramp(angle_deg: float = 20.0, extent_m: float = 14.0) -> Scene:
    """One plane through the origin, tilted by ``angle_deg`` about the world y axis.

    The plane is z = 0 rotated by R_y(angle) (right-handed): z = -tan(angle) x,
    unit normal (sin(angle), 0, cos(angle)); it descends towards +x. Its
    footprint covers the whole ``[-extent/2, extent/2]^2``.
    """
    half = 0.5 * extent_m
    xs = np.array([-half, half])
    t = math.tan(math.radians(angle_deg))
    z = np.tile(-t * xs, (2, 1))
    mesh = _grid_mesh(xs, xs, z)
    return Scene("ramp", _finish(mesh), [], [], {"extent": _extent_rect(extent_m)})


def floor_with_pit(
    extent_m: float = 14.0,
    pit: Rect = (-1.0, -1.0, 1.0, 1.0),
    pit_depth_m: float = 50.0,
    walls: bool = False,
) -> Scene:
    """Floor z = 0 with a bottomless rectangular hole ``pit = (xmin, ymin, xmax, ymax)``.

    Nothing is below the hole, so a camera gets no returns through it from any
    viewpoint. With ``walls=True`` vertical walls go down ``pit_depth_m`` from
    the rim (still no bottom); note that a camera above the pit then sees the
    walls through the hole wherever its rays diverge towards them (returns
    deeper than the floor), so the default is no walls. The floor is one
    indexed mesh whose grid lines pass through the pit's corners: no cracks.
    ``regions['pit']`` holds the rectangle.
    """
    half = 0.5 * extent_m
    x0, y0, x1, y1 = (float(v) for v in pit)
    if not (-half < x0 < x1 < half and -half < y0 < y1 < half):
        raise ValueError(f"pit {pit!r} must lie strictly inside the floor [-{half}, {half}]^2")
    xs = np.array([-half, x0, x1, half])
    ys = np.array([-half, y0, y1, half])
    keep = np.ones((3, 3), dtype=bool)
    keep[1, 1] = False  # the cell spanning [x0, x1] x [y0, y1]
    mesh = _grid_mesh(xs, ys, np.zeros((4, 4)), keep)
    if walls:
        rim = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        top = np.column_stack([rim, np.zeros(4)])
        bottom = np.column_stack([rim, np.full(4, -float(pit_depth_m))])
        verts = np.vstack([top, bottom])
        tris = []
        for i in range(4):
            j = (i + 1) % 4
            tris += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
        mesh += _mesh(verts, np.array(tris))
    regions = {"extent": _extent_rect(extent_m), "pit": (x0, y0, x1, y1)}
    return Scene("floor_with_pit", _finish(mesh), [], [], regions)


SCENE_BUILDERS = {
    "flat_floor_with_boxes": flat_floor_with_boxes,
    "rough_field": rough_field,
    "ramp": ramp,
    "floor_with_pit": floor_with_pit,
}
"""Built-in scene names -> builders."""

_SEEDED = {"flat_floor_with_boxes", "rough_field"}


def build_scene(name: str, seed: int = 0, **kwargs) -> Scene:
    """Build the built-in scene ``name`` (a key of :data:`SCENE_BUILDERS`).

    ``seed`` is passed to the builders that are random; other keyword
    arguments go to the builder. Raises ``KeyError`` for an unknown name.
    """
    if name not in SCENE_BUILDERS:
        raise KeyError(f"unknown scene {name!r}; built-in scenes: {', '.join(sorted(SCENE_BUILDERS))}")
    builder = SCENE_BUILDERS[name]
    if name in _SEEDED:
        return builder(seed, **kwargs)
    return builder(**kwargs)


def mesh_file_scene(path: str | Path) -> Scene:
    """A scene from a triangle-mesh file (PLY/OBJ/STL/GLB, world +z up, metres).

    No obstacles are known for such a scene; ``regions['extent']`` is the
    mesh's axis-aligned x/y bounds. Raises ``ValueError`` if the file holds no
    triangles.
    """
    path = Path(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise ValueError(f"{path}: no triangles could be read")
    lo = mesh.get_min_bound()
    hi = mesh.get_max_bound()
    regions = {"extent": (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))}
    return Scene(path.stem, _finish(mesh), [], [], regions)
