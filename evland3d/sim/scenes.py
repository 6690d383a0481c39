"""Procedural, seeded test worlds as Open3D triangle meshes.

Every scene is in the world frame W of the contract: gravity-aligned, +z up,
metres, centred at the origin and covering ``[-extent_m/2, extent_m/2]`` in x
and y. The ground datum is z = 0.

The meshes are built for ray casting (``open3d.t.geometry.RaycastingScene``):
surfaces that must be closed (floors, terrain) are single indexed meshes whose
triangles share vertices along every common edge, so no ray slips through a
crack. Objects standing on the ground (boxes, crates) are separate closed boxes
that overlap the ground; overlapping geometry is harmless for ray casting.

Builders (all registered in :data:`SCENE_BUILDERS`):

* :func:`flat_floor_with_boxes`, :func:`rough_field`, :func:`ramp`,
  :func:`floor_with_pit`: the basic test worlds;
* :func:`warehouse`: concrete floor, pallet-rack rows with aisles, pallets
  with and without loads, dropped boxes, a tilted sheet, a low platform;
* :func:`rubble`: rough ground with broken slabs and blocks and one cleared
  2 m flat patch away from the origin;
* :func:`crates`: small flat crates on rough ground and exactly one 1.7 m
  pallet, away from the origin;
* :func:`open_clutter`: open floor with boxes, tubes, drums, cones, chairs;
* :func:`undersized`: flat patches all smaller than the footprint on rough ground (no site).

:func:`build_scene` picks one by name and :func:`mesh_file_scene` wraps a
user mesh file (raising :class:`evland3d.errors.SourceError` for a bad one).
Ground truth (height and clearance maps) comes from the mesh itself:
:mod:`evland3d.sim.ground_truth`, :meth:`Scene.ground_truth`,
:meth:`Scene.ground_height`.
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

from evland3d.errors import SourceError
from evland3d.geometry.checks import MAX_COORD_M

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
               ...) for :func:`flat_floor_with_boxes` when requested; the
               newer builders document theirs (e.g. ``'feasible'``,
               ``'cleared'``, ``'pallet'``: where their landing site is).

    Obstacles of rotated objects (dropped boxes, slabs, tubes, chairs) are
    their axis-aligned bounding footprints, so :meth:`clearance_m` is a lower
    bound there; the exact truth is :meth:`ground_truth`.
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

    def ground_truth(self, resolution_m: float = 0.02):
        """``(HeightMap, ClearanceMap)`` of this scene, computed from the mesh (cached).

        See :func:`evland3d.sim.ground_truth.scene_ground_truth` and
        :func:`evland3d.sim.ground_truth.clearance_map` for the definitions.
        """
        from evland3d.sim.ground_truth import scene_ground_truth

        return scene_ground_truth(self, resolution_m)

    def ground_height(self, x, y, radius_m: float = 0.0, resolution_m: float = 0.02):
        """World z (metres) of the topmost surface under (x, y), for the vehicle's ground contact.

        Read from the scene's top-down height map (:meth:`ground_truth`,
        built on first use, about half a second for a 14 m scene at 2 cm,
        then cached): the nearest cell, so within ``resolution_m`` of (x, y).
        ``radius_m > 0``: the highest surface among the cells within that
        radius (what a footprint of that radius would rest on; scalars only).
        x, y: scalars or arrays. NaN where there is no surface (a pit) or
        outside the scene's extent.
        """
        hm, _ = self.ground_truth(resolution_m)
        if radius_m > 0.0:
            return hm.max_within(float(x), float(y), float(radius_m))
        return hm.at(x, y)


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


def _rough_heights(rng: np.random.Generator, extent_m: float, amplitude_m: float, feature_m: float,
                   spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(xs, z)``: (N,) node coordinates (x and y alike) and (N, N) heights of rough terrain.

    See :func:`rough_field` for the height model. Draws one (N, N) standard
    normal array from ``rng``.
    """
    half = 0.5 * extent_m
    n = int(round(extent_m / spacing_m)) + 1
    xs = np.linspace(-half, half, n)
    step = xs[1] - xs[0]
    noise = rng.standard_normal((n, n))
    smooth = ndimage.gaussian_filter(noise, sigma=0.5 * feature_m / step, mode="reflect")
    g = (smooth - smooth.mean()) / max(float(smooth.std()), 1e-12)
    return xs, amplitude_m * np.tanh(0.6 * g)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (radians) about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _posed_box(size, R: np.ndarray, center) -> o3d.geometry.TriangleMesh:
    """Closed box of ``size = (sx, sy, sz)`` centred at ``center``, rotated by ``R`` (world frame)."""
    sx, sy, sz = (float(v) for v in size)
    box = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    box.translate((-0.5 * sx, -0.5 * sy, -0.5 * sz))
    box.rotate(np.asarray(R, dtype=np.float64), center=(0.0, 0.0, 0.0))
    box.translate(np.asarray(center, dtype=np.float64))
    return box


def _rest_on(mesh: o3d.geometry.TriangleMesh, z_bottom: float) -> o3d.geometry.TriangleMesh:
    """Shift ``mesh`` vertically so that its lowest vertex is at ``z_bottom``."""
    mesh.translate((0.0, 0.0, float(z_bottom) - float(mesh.get_min_bound()[2])))
    return mesh


def _footprint(mesh: o3d.geometry.TriangleMesh) -> Obstacle:
    """Axis-aligned footprint and top height of ``mesh``."""
    lo = mesh.get_min_bound()
    hi = mesh.get_max_bound()
    return Obstacle(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), z_top=float(hi[2]))


def _merge(parts: Sequence[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    """One legacy mesh holding all ``parts`` (vertices and triangles concatenated)."""
    verts, tris, offset = [], [], 0
    for p in parts:
        v = np.asarray(p.vertices)
        verts.append(v)
        tris.append(np.asarray(p.triangles) + offset)
        offset += len(v)
    if not verts:
        return o3d.geometry.TriangleMesh()
    return _mesh(np.concatenate(verts), np.concatenate(tris))


def _pallet_parts(cx: float, cy: float, sx: float, sy: float, height: float = 0.144,
                  z0: float = 0.0) -> list[o3d.geometry.TriangleMesh]:
    """A block pallet, axis aligned: a solid top deck on 3 x 3 blocks; top at ``z0 + height``."""
    deck = 0.022
    parts = [_box(cx - 0.5 * sx, cy - 0.5 * sy, cx + 0.5 * sx, cy + 0.5 * sy, z0 + height - deck, z0 + height)]
    bw = 0.145
    for fx in (-0.5, 0.0, 0.5):
        for fy in (-0.5, 0.0, 0.5):
            bx = cx + fx * (sx - bw)
            by = cy + fy * (sy - bw)
            parts.append(_box(bx - 0.5 * bw, by - 0.5 * bw, bx + 0.5 * bw, by + 0.5 * bw, z0, z0 + height - deck))
    return parts


def _cylinder(radius: float, length: float, R: np.ndarray, center, resolution: int = 20) -> o3d.geometry.TriangleMesh:
    """Closed cylinder of ``radius``, ``length`` along its local z, rotated by ``R``, centred at ``center``."""
    cyl = o3d.geometry.TriangleMesh.create_cylinder(float(radius), float(length), resolution=resolution, split=1)
    cyl.rotate(np.asarray(R, dtype=np.float64), center=(0.0, 0.0, 0.0))
    cyl.translate(np.asarray(center, dtype=np.float64))
    return cyl


def _chair_parts(cx: float, cy: float, yaw: float, seat_m: float = 0.44, seat_z: float = 0.45,
                 back_m: float = 0.42) -> list[o3d.geometry.TriangleMesh]:
    """A four-legged chair (seat, legs, backrest), yawed about its seat centre."""
    R = _rot_z(yaw)
    c = np.array([cx, cy, 0.0])
    h = 0.5 * seat_m
    leg, seat_t, back_t = 0.035, 0.04, 0.03
    parts = [_posed_box((seat_m, seat_m, seat_t), R, c + R @ np.array([0.0, 0.0, seat_z - 0.5 * seat_t]))]
    for fx in (-1, 1):
        for fy in (-1, 1):
            off = np.array([fx * (h - leg / 2), fy * (h - leg / 2), 0.5 * (seat_z - seat_t)])
            parts.append(_posed_box((leg, leg, seat_z - seat_t), R, c + R @ off))
    parts.append(_posed_box((seat_m, back_t, back_m), R, c + R @ np.array([0.0, h - back_t / 2, seat_z + 0.5 * back_m])))
    return parts


class _Placer:
    """Rejection sampling of axis-aligned footprints that keep a gap to each other and avoid keep-out rects."""

    def __init__(self, rng: np.random.Generator, keep_out: Sequence[Rect] = (), gap_m: float = 0.15):
        self.rng = rng
        self.taken: list[Rect] = list(keep_out)
        self.gap = gap_m

    def free(self, rect: Rect) -> bool:
        return not any(_rects_overlap(rect, t, margin=self.gap) for t in self.taken)

    def take(self, rect: Rect) -> None:
        self.taken.append(rect)

    def place(self, half_xy: tuple[float, float], areas: Sequence[Rect], tries: int = 200):
        """Centre (x, y) for a footprint of half-sizes ``half_xy`` inside one of ``areas`` (tried in order), or None."""
        hx, hy = half_xy
        for area in areas:
            x0, y0, x1, y1 = area
            if x1 - x0 < 2 * hx or y1 - y0 < 2 * hy:
                continue
            for _ in range(tries):
                cx = float(self.rng.uniform(x0 + hx, x1 - hx))
                cy = float(self.rng.uniform(y0 + hy, y1 - hy))
                rect = (cx - hx, cy - hy, cx + hx, cy + hy)
                if self.free(rect):
                    self.take(rect)
                    return cx, cy
        return None


# ---------------------------------------------------------------------------
# builders


def with_obstacle(scene: Scene, center_xy, size_m: float, height_m: float, z_base: float) -> Scene:
    """A copy of ``scene`` with one more box (square footprint ``size_m``, ``height_m`` tall on ``z_base``).

    For dynamic events: something rolling onto a site during a landing.
    """
    cx, cy = float(center_xy[0]), float(center_xy[1])
    h = size_m / 2.0
    box = _box(cx - h, cy - h, cx + h, cy + h, z_base - 0.05, z_base + height_m)
    mesh = _finish(_merge([scene.mesh, box]))
    obstacle = Obstacle(cx - h, cy - h, cx + h, cy + h, z_base + height_m)
    return Scene(f"{scene.name}+obstacle", mesh, [*scene.obstacles, obstacle], list(scene.flat_tops),
                 dict(scene.regions))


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
    xs, z = _rough_heights(rng, extent_m, amplitude_m, feature_m, spacing_m)
    n = len(xs)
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


def _rack_parts(x0: float, x1: float, y0: float, y1: float, height: float, rng: np.random.Generator,
                bay_m: float = 2.7) -> tuple[list[o3d.geometry.TriangleMesh], float]:
    """One pallet-rack section over ``[x0, x1] x [y0, y1]``: uprights, 3-4 decks (the top one at ``height``), loads.

    Returns the parts and the section's top height (top deck or the loads on it).
    """
    n_bays = max(1, int(round((y1 - y0) / bay_m)))
    edges = np.linspace(y0, y1, n_bays + 1)
    levels = int(rng.integers(3, 5))
    deck_tops = height * np.arange(1, levels + 1) / levels
    post, deck_t = 0.08, 0.05
    parts = []
    for ye in edges:
        ya, yb = max(ye - 0.5 * post, y0), min(ye + 0.5 * post, y1)
        parts.append(_box(x0, ya, x0 + post, yb, 0.0, height))
        parts.append(_box(x1 - post, ya, x1, yb, 0.0, height))
    depth = x1 - x0
    top = height
    for i in range(n_bays):
        ya, yb = edges[i], edges[i + 1]
        for k, zt in enumerate(deck_tops):
            parts.append(_box(x0, ya, x1, yb, zt - deck_t, zt))
            if rng.random() < 0.6:
                room = (deck_tops[k + 1] - deck_t - zt - 0.1) if k + 1 < levels else 0.8
                if room < 0.2:
                    continue
                sx = rng.uniform(0.7, 0.95) * depth
                sy = rng.uniform(0.8, min(1.2, yb - ya - 0.2))
                sz = rng.uniform(0.2, room)
                cx = 0.5 * (x0 + x1) + rng.uniform(-0.5, 0.5) * (depth - sx)
                cy = rng.uniform(ya + 0.5 * sy + 0.05, yb - 0.5 * sy - 0.05)
                parts.append(_box(cx - 0.5 * sx, cy - 0.5 * sy, cx + 0.5 * sx, cy + 0.5 * sy, zt, zt + sz))
                if k + 1 == levels:
                    top = max(top, zt + sz)
    return parts, float(top)


def _place_mesh(placer: _Placer, parts: list[o3d.geometry.TriangleMesh], areas: Sequence[Rect]):
    """Place ``parts`` (built around (0, 0)) at a free spot in ``areas``; returns (merged mesh, Obstacle) or None."""
    mesh = _merge(parts)
    fp = _footprint(mesh)
    cx0, cy0 = fp.center
    spot = placer.place((0.5 * (fp.xmax - fp.xmin), 0.5 * (fp.ymax - fp.ymin)), areas)
    if spot is None:
        return None
    mesh.translate((spot[0] - cx0, spot[1] - cy0, 0.0))
    return mesh, _footprint(mesh)


def warehouse(seed: int, extent_m: float = 14.0) -> Scene:
    """A warehouse floor like the paper's Isaac Sim scene (seeded layout).

    Concrete floor z = 0. A central open bay ``regions['bay']`` (3.6-3.9 m
    wide, along y, through the origin) between two pallet-rack rows; behind
    each, an aisle 2.5-2.9 m wide (``regions['aisle_w']``, ``'aisle_e'``) and
    an outer rack row where it fits. Racks are 0.9-1.0 m deep, 2-3 m tall,
    with uprights, 3-4 decks and loads, in 2.7 m bays, interrupted by a
    cross aisle (``regions['cross_aisle']``, 2.6 m, 3-4 m from the origin).

    In the bay and aisles: block pallets (1.2 x 1.0 x 0.144 m, flat tops,
    clearance 0.5 m: decoys, one within about 1 m of the origin), pallets
    with loads (carton stacks or wrapped blocks), dropped cartons at random
    yaw, a plywood sheet tilted 15-25 deg on a prop, a low platform 1.0 m
    wide and 0.25-0.4 m high (flat top, clearance 0.5 m: a decoy).

    Feasible site: ``regions['feasible']``, a square of side 1.6-1.8 m in
    the bay whose centre is 1.3-1.7 m from the origin along y, kept clear of
    everything (floor clearance >= 0.8 m at its centre); the aisles' free
    floor is feasible too. A downward camera 4-5 m above the origin sees the
    site, the racks and the decoys. ``flat_tops``: empty pallets and the
    platform; ``obstacles``: every rack section and object (rotated ones by
    their bounding footprint).
    """
    rng = np.random.default_rng(seed)
    half = 0.5 * extent_m
    parts: list[o3d.geometry.TriangleMesh] = [_grid_mesh(np.array([-half, half]), np.array([-half, half]), np.zeros((2, 2)))]
    obstacles: list[Obstacle] = []
    flat_tops: list[Obstacle] = []
    regions: dict[str, Rect] = {"extent": _extent_rect(extent_m)}
    ylo, yhi = -half + 0.2, half - 0.2

    bay_half = float(rng.uniform(1.8, 1.95))
    regions["bay"] = (-bay_half, -half, bay_half, half)
    yc = float(rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 4.0))
    cross = (yc - 1.3, yc + 1.3)
    regions["cross_aisle"] = (-half, cross[0], half, cross[1])
    sections = [(ylo, cross[0]), (cross[1], yhi)]

    def add_rack_row(xa: float, xb: float, height: float) -> None:
        for ya, yb in sections:
            if yb - ya < 1.0:
                continue
            rp, top = _rack_parts(xa, xb, ya, yb, height, rng)
            parts.extend(rp)
            obstacles.append(Obstacle(xa, ya, xb, yb, z_top=top))

    aisles: dict[str, Rect] = {}
    for side, tag in ((-1.0, "w"), (1.0, "e")):
        rd_in, aw, rd_out = rng.uniform(0.9, 1.0), rng.uniform(2.5, 2.9), rng.uniform(0.9, 1.0)
        h_in, h_out = rng.uniform(2.0, 3.0), rng.uniform(2.0, 3.0)
        a, b = bay_half, bay_half + rd_in
        add_rack_row(*sorted((side * a, side * b)), h_in)
        c = min(b + aw, half)
        aisles[tag] = (min(side * b, side * c), -half, max(side * b, side * c), half)
        if c + rd_out <= half - 0.05:
            add_rack_row(*sorted((side * c, side * (c + rd_out))), h_out)
        regions[f"aisle_{tag}"] = aisles[tag]

    # the guaranteed feasible site: a cleared square in the bay, 1.3-1.7 m from the origin
    r_clear = float(rng.uniform(0.8, 0.9))
    fx = float(rng.uniform(-1.0, 1.0) * max(bay_half - r_clear - 0.05, 0.0))
    fy = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.3, 1.7))
    feasible = (fx - r_clear, fy - r_clear, fx + r_clear, fy + r_clear)
    regions["feasible"] = feasible

    placer = _Placer(rng, keep_out=[feasible], gap_m=0.15)
    m = 0.1
    bay_all = (-bay_half + m, ylo, bay_half - m, yhi)
    bay_view = (-bay_half + m, -2.4, bay_half - m, 2.4)
    near_origin = (-min(1.0, bay_half - m), -1.1, min(1.0, bay_half - m), 1.1)
    aisle_all = {t: (r[0] + m, ylo, r[2] - m, yhi) for t, r in aisles.items()}
    aisle_view = {t: (r[0] + m, -2.4, r[2] - m, 2.4) for t, r in aisles.items()}
    sides = list(aisles)
    if rng.random() < 0.5:
        sides.reverse()

    def put(item_parts, areas, flat: bool = False, what: str = "object") -> None:
        placed = _place_mesh(placer, item_parts, areas)
        if placed is None:
            logger.warning("warehouse(seed=%d): could not place %s", seed, what)
            return
        parts.append(placed[0])
        obstacles.append(placed[1])
        if flat:
            flat_tops.append(placed[1])

    def pallet(loaded: bool):
        sx, sy = (1.2, 1.0) if rng.random() < 0.5 else (1.0, 1.2)
        pp = _pallet_parts(0.0, 0.0, sx, sy)
        if loaded:
            if rng.random() < 0.5:  # wrapped block
                lx, ly, lz = sx - rng.uniform(0.0, 0.15), sy - rng.uniform(0.0, 0.15), rng.uniform(0.6, 1.4)
                pp.append(_box(-0.5 * lx, -0.5 * ly, 0.5 * lx, 0.5 * ly, 0.144, 0.144 + lz))
            else:  # a stack of cartons, 2 x 2 per layer
                layers = int(rng.integers(1, 4))
                cz = rng.uniform(0.3, 0.45)
                for layer in range(layers):
                    for qx in (-1, 1):
                        for qy in (-1, 1):
                            if layer == layers - 1 and rng.random() < 0.25:
                                continue
                            cw, cd = 0.5 * sx - rng.uniform(0.02, 0.08), 0.5 * sy - rng.uniform(0.02, 0.08)
                            ox, oy = qx * 0.25 * sx, qy * 0.25 * sy
                            z0 = 0.144 + layer * cz
                            pp.append(_box(ox - 0.5 * cw, oy - 0.5 * cd, ox + 0.5 * cw, oy + 0.5 * cd, z0, z0 + cz))
        return pp

    def carton():
        sx, sy = rng.uniform(0.25, 0.55, size=2)
        sz = rng.uniform(0.2, 0.5)
        yaw = rng.uniform(0.0, 0.5 * math.pi)
        return [_posed_box((sx, sy, sz), _rot_z(yaw), (0.0, 0.0, 0.5 * sz))]

    def tilted_sheet():
        length, width, thick = 2.44, 1.22, 0.018
        tilt = math.radians(rng.uniform(15.0, 25.0))
        R = _rot_axis((1.0, 0.0, 0.0), tilt)  # rises towards +y
        sheet = _rest_on(_posed_box((width, length, thick), R, (0.0, 0.0, 0.0)), 0.0)
        # underside of the sheet at world y: tan(tilt) (y - t/2 sin(tilt)) + L/2 sin(tilt)
        y_lo = 0.5 * length * math.cos(tilt) - 0.45  # the prop spans [y_lo, y_lo + 0.4] under the high end
        z_prop = math.tan(tilt) * (y_lo - 0.5 * thick * math.sin(tilt)) + 0.5 * length * math.sin(tilt) - 0.005
        prop = _box(-0.3, y_lo, 0.3, y_lo + 0.4, 0.0, z_prop)
        if rng.random() < 0.5:  # falls towards -y instead
            flip = _rot_z(math.pi)
            sheet.rotate(flip, center=(0.0, 0.0, 0.0))
            prop.rotate(flip, center=(0.0, 0.0, 0.0))
        return [sheet, prop]

    def platform():
        w, l, h = 1.0, rng.uniform(1.8, 2.4), rng.uniform(0.25, 0.4)
        return [_box(-0.5 * w, -0.5 * l, 0.5 * w, 0.5 * l, 0.0, h)]

    put(pallet(False), [near_origin, bay_view, bay_all], flat=True, what="pallet near the origin")
    put(pallet(True), [bay_view, bay_all], what="loaded pallet")
    put(platform(), [aisle_view[sides[0]], bay_view, aisle_all[sides[0]]], flat=True, what="platform")
    put(tilted_sheet(), [aisle_view[sides[1]], aisle_all[sides[1]], bay_all], what="tilted sheet")
    put(pallet(False), [bay_view, aisle_view[sides[0]], aisle_view[sides[1]], bay_all], flat=True, what="pallet")
    for area in (bay_all, aisle_all["w"], aisle_all["e"]):
        put(pallet(True), [area], what="loaded pallet")
    for _ in range(int(rng.integers(2, 4))):
        put(carton(), [bay_view, bay_all], what="dropped carton")
    for t in ("w", "e"):
        for _ in range(int(rng.integers(2, 4))):
            put(carton(), [aisle_view[t], aisle_all[t]], what="dropped carton")
    mesh = _merge(parts)
    logger.debug("warehouse(seed=%d): %d triangles, %d obstacles", seed, len(mesh.triangles), len(obstacles))
    return Scene("warehouse", _finish(mesh), obstacles, flat_tops, regions)


def rubble(
    seed: int,
    extent_m: float = 14.0,
    amplitude_m: float = 0.12,
    n_slabs: int = 12,
    n_blocks: int = 26,
    n_pipes: int = 5,
    patch_m: float = 2.0,
    spacing_m: float = 0.05,
) -> Scene:
    """Rough ground strewn with broken concrete slabs, blocks and pipes; one cleared flat patch.

    Terrain: as :func:`rough_field` (``amplitude_m``, 0.25 m features).
    Slabs: 0.7-1.5 x 0.5-1.0 m, 0.10-0.18 m thick, random yaw, tilted
    12-35 deg (about half are broken in two pieces tilted differently), so
    none is flat. Blocks: 0.15-0.6 m, random yaw; a third of them level
    (flat tops too small to land on: decoys, in ``flat_tops``), the rest
    tilted 5-30 deg. Pipes: thin cylinders lying on the ground.

    Feasible site: ``regions['cleared']``, a ``patch_m`` square whose terrain
    is levelled to z = 0, centred 3-4.5 m from the origin (seeded direction),
    with nothing on it (clearance about ``patch_m / 2`` at its centre).
    Nothing else is feasible.
    """
    rng = np.random.default_rng(seed)
    half = 0.5 * extent_m
    xs, z = _rough_heights(rng, extent_m, amplitude_m, 0.25, spacing_m)
    ang = rng.uniform(0.0, 2.0 * math.pi)
    hp = 0.5 * patch_m
    dist = rng.uniform(3.0, 4.5)
    pcx = float(np.clip(dist * math.cos(ang), -half + hp + 0.6, half - hp - 0.6))
    pcy = float(np.clip(dist * math.sin(ang), -half + hp + 0.6, half - hp - 0.6))
    cleared = (pcx - hp, pcy - hp, pcx + hp, pcy + hp)
    gx, gy = np.meshgrid(xs, xs)
    inside = (gx >= cleared[0]) & (gx <= cleared[2]) & (gy >= cleared[1]) & (gy <= cleared[3])
    z = np.where(inside, 0.0, z)
    parts = [_grid_mesh(xs, xs, z)]
    obstacles: list[Obstacle] = []
    flat_tops: list[Obstacle] = []
    keep_out = (cleared[0] - 0.3, cleared[1] - 0.3, cleared[2] + 0.3, cleared[3] + 0.3)
    lim = half - 0.6

    def drop(piece_parts, flat: bool = False) -> bool:
        mesh = _merge(piece_parts)
        fp = _footprint(mesh)
        for _ in range(100):
            cx, cy = rng.uniform(-lim, lim, size=2)
            moved = Obstacle(fp.xmin + cx, fp.ymin + cy, fp.xmax + cx, fp.ymax + cy, fp.z_top)
            if _rects_overlap(moved.rect, keep_out) or not (-half < moved.xmin and moved.xmax < half
                                                             and -half < moved.ymin and moved.ymax < half):
                continue
            mesh.translate((cx, cy, 0.0))
            parts.append(mesh)
            obstacles.append(moved)
            if flat:
                flat_tops.append(moved)
            return True
        return False

    def horizontal_axis():
        a = rng.uniform(0.0, 2.0 * math.pi)
        return (math.cos(a), math.sin(a), 0.0)

    for _ in range(n_slabs):
        a, b, t = rng.uniform(0.7, 1.5), rng.uniform(0.5, 1.0), rng.uniform(0.10, 0.18)
        yaw = rng.uniform(0.0, 2.0 * math.pi)
        if rng.random() < 0.5:
            f = rng.uniform(0.35, 0.65)
            gap = rng.uniform(0.04, 0.1)
            pieces = []
            for length, off in ((a * f, -0.5 * a * (1 - f) - 0.5 * gap), (a * (1 - f), 0.5 * a * f + 0.5 * gap)):
                R = _rot_axis(horizontal_axis(), math.radians(rng.uniform(12.0, 35.0))) @ _rot_z(yaw)
                centre = _rot_z(yaw) @ np.array([off, 0.0, 0.0])
                pieces.append(_rest_on(_posed_box((length, b, t), R, centre), -rng.uniform(0.02, 0.08)))
        else:
            R = _rot_axis(horizontal_axis(), math.radians(rng.uniform(12.0, 35.0))) @ _rot_z(yaw)
            pieces = [_rest_on(_posed_box((a, b, t), R, (0.0, 0.0, 0.0)), -rng.uniform(0.02, 0.08))]
        drop(pieces)
    for _ in range(n_blocks):
        sx, sy = rng.uniform(0.15, 0.6, size=2)
        sz = rng.uniform(0.1, 0.45)
        level = rng.random() < 1.0 / 3.0
        R = _rot_z(rng.uniform(0.0, 2.0 * math.pi))
        if not level:
            R = _rot_axis(horizontal_axis(), math.radians(rng.uniform(5.0, 30.0))) @ R
        drop([_rest_on(_posed_box((sx, sy, sz), R, (0.0, 0.0, 0.0)), -rng.uniform(0.02, 0.06))], flat=level)
    for _ in range(n_pipes):
        r, length = rng.uniform(0.02, 0.06), rng.uniform(0.8, 2.0)
        R = _rot_z(rng.uniform(0.0, math.pi)) @ _rot_axis((0.0, 1.0, 0.0), 0.5 * math.pi)
        drop([_cylinder(r, length, R, (0.0, 0.0, amplitude_m * 0.5 + r), resolution=12)])
    mesh = _merge(parts)
    regions = {"extent": _extent_rect(extent_m), "cleared": cleared}
    logger.debug("rubble(seed=%d): %d triangles, %d pieces", seed, len(mesh.triangles), len(obstacles))
    return Scene("rubble", _finish(mesh), obstacles, flat_tops, regions)


def crates(
    seed: int,
    extent_m: float = 14.0,
    n_crates: int = 24,
    pallet_size_m: float = 1.7,
    pallet_height_m: float = 0.3,
    amplitude_m: float = 0.12,
) -> Scene:
    """A field of small flat crates on rough ground with exactly one pallet big enough to land on.

    Terrain: :func:`rough_field` with the same ``seed`` (identical ground).
    Crates: up to ``n_crates`` squares 0.6-0.9 m, tops 0.3-0.6 m, flat
    (clearance at most 0.45 m: decoys), at least 0.25 m apart; one within
    0.8 m of the origin, about six more in view of a camera 4-5 m above it.
    Feasible site: the pallet, ``regions['pallet']``, a ``pallet_size_m``
    square with a flat top at ``pallet_height_m``, centred 2-3 m from the
    origin along +-x (and within 1 m of the x axis). All in ``flat_tops``
    (the pallet last) and ``obstacles``.
    """
    rng = np.random.default_rng([int(seed), 0xC8A7E5])  # layout; the terrain uses default_rng(seed)
    half = 0.5 * extent_m
    hp = 0.5 * pallet_size_m
    px = float(rng.choice([-1.0, 1.0]) * rng.uniform(2.0, 3.0))
    py = float(rng.uniform(-1.0, 1.0))
    pallet = (px - hp, py - hp, px + hp, py + hp)
    placer = _Placer(rng, keep_out=[pallet], gap_m=0.25)
    lim = half - 0.5
    tops = []
    for i in range(n_crates):
        size = float(rng.uniform(0.6, 0.9))
        height = float(rng.uniform(0.3, 0.6))
        areas = [(-lim, -lim, lim, lim)]
        if i < 7:
            areas.insert(0, (-4.0, -2.3, 4.0, 2.3))
        if i == 0:
            areas.insert(0, (-0.8 - 0.5 * size, -0.8 - 0.5 * size, 0.8 + 0.5 * size, 0.8 + 0.5 * size))
        spot = placer.place((0.5 * size, 0.5 * size), areas)
        if spot is None:
            logger.warning("crates(seed=%d): could not place crate %d", seed, i + 1)
            continue
        tops.append((spot[0], spot[1], size, height))
    tops.append((px, py, float(pallet_size_m), float(pallet_height_m)))
    scene = rough_field(seed, extent_m=extent_m, amplitude_m=amplitude_m, flat_tops=tops)
    scene.name = "crates"
    scene.regions["pallet"] = pallet
    return scene


def open_clutter(seed: int, extent_m: float = 14.0, n_items: int = 26) -> Scene:
    """Open flat floor (z = 0) with scattered small clutter.

    Items (random yaw, at least 0.3 m apart, a third of them in view of a
    camera 4-5 m above the origin): cartons 0.2-0.7 m, tubes lying down
    (radius 0.04-0.15 m, 0.5-1.6 m long), upright drums (0.5-0.6 m across,
    flat tops: decoys), traffic cones, and chair-like shapes (seat at
    0.45 m, four legs, a backrest). Feasible sites: the open floor between
    the items (most of the scene). ``flat_tops``: cartons and drums
    (bounding footprints).
    """
    rng = np.random.default_rng(seed)
    half = 0.5 * extent_m
    parts = [_grid_mesh(np.array([-half, half]), np.array([-half, half]), np.zeros((2, 2)))]
    obstacles: list[Obstacle] = []
    flat_tops: list[Obstacle] = []
    placer = _Placer(rng, gap_m=0.3)
    lim = half - 0.5
    everywhere = (-lim, -lim, lim, lim)
    view = (-4.0, -2.3, 4.0, 2.3)
    kinds = ["carton", "tube", "drum", "cone", "chair", "carton", "tube", "carton"]
    for i in range(n_items):
        kind = kinds[i % len(kinds)]
        yaw = rng.uniform(0.0, 2.0 * math.pi)
        flat = False
        if kind == "carton":
            sx, sy = rng.uniform(0.2, 0.7, size=2)
            sz = rng.uniform(0.15, 0.6)
            item = [_posed_box((sx, sy, sz), _rot_z(yaw), (0.0, 0.0, 0.5 * sz))]
            flat = True
        elif kind == "tube":
            r, length = rng.uniform(0.04, 0.15), rng.uniform(0.5, 1.6)
            R = _rot_z(yaw) @ _rot_axis((0.0, 1.0, 0.0), 0.5 * math.pi)
            item = [_cylinder(r, length, R, (0.0, 0.0, r))]
        elif kind == "drum":
            r, h = rng.uniform(0.25, 0.3), rng.uniform(0.85, 0.95)
            item = [_cylinder(r, h, np.eye(3), (0.0, 0.0, 0.5 * h), resolution=24)]
            flat = True
        elif kind == "cone":
            r, h = rng.uniform(0.15, 0.2), rng.uniform(0.45, 0.7)
            item = [o3d.geometry.TriangleMesh.create_cone(r, h, resolution=16, split=1)]
        else:
            item = _chair_parts(0.0, 0.0, yaw)
        areas = [view, everywhere] if i % 3 == 0 else [everywhere]
        placed = _place_mesh(placer, item, areas)
        if placed is None:
            logger.warning("open_clutter(seed=%d): could not place %s %d", seed, kind, i + 1)
            continue
        parts.append(placed[0])
        obstacles.append(placed[1])
        if flat:
            flat_tops.append(placed[1])
    mesh = _merge(parts)
    return Scene("open_clutter", _finish(mesh), obstacles, flat_tops, {"extent": _extent_rect(extent_m)})


def undersized(seed: int, extent_m: float = 14.0, n_patches: int = 12, amplitude_m: float = 0.12) -> Scene:
    """Rough ground with flat crate tops that are all smaller than the vehicle footprint: no feasible site.

    Terrain: :func:`rough_field` with the same ``seed`` (nowhere flat enough:
    its true clearance stays below 0.25 m). Patches: up to ``n_patches`` flat
    squares 0.55-0.8 m (clearance at most 0.4 m, below the 0.475 m radius
    of the 0.95 m footprint), tops 0.25-0.45 m, at least 0.3 m apart, six of
    them in view of a camera 4 m above the origin. They look like perfect
    landing pads to any test that ignores the footprint; the correct answer
    is no site. All in ``flat_tops`` and ``obstacles``.
    """
    rng = np.random.default_rng([int(seed), 0x5A11])  # layout; the terrain uses default_rng(seed)
    half = 0.5 * extent_m
    lim = half - 0.5
    placer = _Placer(rng, gap_m=0.3)
    tops = []
    for i in range(n_patches):
        size = float(rng.uniform(0.55, 0.8))
        height = float(rng.uniform(0.25, 0.45))
        areas = [(-3.5, -2.0, 3.5, 2.0), (-lim, -lim, lim, lim)] if i < 6 else [(-lim, -lim, lim, lim)]
        spot = placer.place((0.5 * size, 0.5 * size), areas)
        if spot is None:
            logger.warning("undersized(seed=%d): could not place patch %d", seed, i + 1)
            continue
        tops.append((spot[0], spot[1], size, height))
    scene = rough_field(seed, extent_m=extent_m, amplitude_m=amplitude_m, flat_tops=tops)
    scene.name = "undersized"
    return scene


SCENE_BUILDERS = {
    "flat_floor_with_boxes": flat_floor_with_boxes,
    "rough_field": rough_field,
    "ramp": ramp,
    "floor_with_pit": floor_with_pit,
    "warehouse": warehouse,
    "rubble": rubble,
    "crates": crates,
    "open_clutter": open_clutter,
    "undersized": undersized,
}
"""Built-in scene names -> builders."""

_SEEDED = {"flat_floor_with_boxes", "rough_field", "warehouse", "rubble", "crates", "open_clutter", "undersized"}


def build_scene(name: str, seed: int = 0, **kwargs) -> Scene:
    """Build the built-in scene ``name`` (a key of :data:`SCENE_BUILDERS`).

    ``seed`` is passed to the builders that are random (all but ``ramp`` and
    ``floor_with_pit``, which ignore it); other keyword arguments go to the
    builder. Raises ``KeyError`` for an unknown name.
    """
    if name not in SCENE_BUILDERS:
        raise KeyError(f"unknown scene {name!r}; built-in scenes: {', '.join(sorted(SCENE_BUILDERS))}")
    builder = SCENE_BUILDERS[name]
    if name in _SEEDED:
        return builder(seed, **kwargs)
    return builder(**kwargs)


MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
"""File name endings :func:`mesh_file_scene` accepts (case-insensitive)."""


class MeshFileError(SourceError, ValueError):
    """A user mesh file cannot be used as a scene (a :class:`SourceError`; also a ``ValueError``, as before)."""


def _ply_header(path: Path) -> dict | None:
    """``{'vertex': n, 'face': m, ...}`` element counts of a PLY header, or None if the file has no PLY header."""
    try:
        with path.open("rb") as f:
            head = f.read(65536)
    except OSError:
        return None
    if not head.startswith(b"ply"):
        return None
    counts: dict[str, int] = {}
    for line in head.split(b"\n")[1:200]:
        words = line.strip().split()
        if not words:
            continue
        if words[0] == b"end_header":
            return counts
        if words[0] == b"element" and len(words) >= 3:
            try:
                counts[words[1].decode("ascii", "replace")] = int(words[2])
            except ValueError:
                return None
    return None


#: largest scene mesh file read (a 10 M-triangle binary PLY is ~300 MiB)
MAX_MESH_FILE_BYTES = 512 << 20


def mesh_file_scene(path: str | Path) -> Scene:
    """A scene from a triangle-mesh file (PLY/OBJ/STL/OFF/GLB/glTF, world +z up, metres).

    No obstacles are known for such a scene; ``regions['extent']`` is the
    mesh's axis-aligned x/y bounds; its ground truth comes from the mesh
    (:meth:`Scene.ground_truth`). Raises :class:`MeshFileError` (a
    :class:`evland3d.errors.SourceError`) with a one-line message naming the
    file when it is missing, not a file, of an unsupported type, not a
    triangle mesh (unreadable, or a point cloud without faces), empty, or has
    non-finite vertices or bad triangle indices. Open3D's own warnings are
    silenced while reading.
    """
    path = Path(path)
    if not path.exists():
        raise MeshFileError(f"{path}: no such mesh file")
    if not path.is_file():
        raise MeshFileError(f"{path}: not a file (expected a triangle-mesh file)")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshFileError(f"{path}: unsupported mesh file type '{suffix or '(none)'}' "
                            f"(expected one of {', '.join(MESH_SUFFIXES)})")
    size = path.stat().st_size
    if size == 0:
        raise MeshFileError(f"{path}: empty file, not a mesh")
    if size > MAX_MESH_FILE_BYTES:   # Open3D would read it whole into memory before anything is checked
        raise MeshFileError(f"{path}: {size / 2**20:.0f} MiB, larger than the {MAX_MESH_FILE_BYTES >> 20} MiB "
                            "a scene mesh may have (decimate it)")
    if suffix == ".ply":
        header = _ply_header(path)
        if header is None:
            raise MeshFileError(f"{path}: not a PLY mesh (no valid PLY header)")
        if header.get("vertex", 0) == 0:
            raise MeshFileError(f"{path}: empty mesh (0 vertices)")
        if header.get("face", 0) == 0:
            raise MeshFileError(f"{path}: a point cloud ({header['vertex']} vertices, no faces), not a triangle mesh")
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        mesh = o3d.io.read_triangle_mesh(str(path))
    except Exception as exc:  # Open3D raises RuntimeError on some malformed files
        raise MeshFileError(f"{path}: cannot be read as a triangle mesh ({exc})") from None
    finally:
        o3d.utility.set_verbosity_level(level)
    verts = np.asarray(mesh.vertices)
    tris = np.asarray(mesh.triangles)
    if len(tris) == 0:
        if len(verts):
            raise MeshFileError(f"{path}: {len(verts)} vertices but no triangles (a point cloud?), not a triangle mesh")
        raise MeshFileError(f"{path}: no triangles could be read (not a triangle mesh, or an empty one)")
    if not np.isfinite(verts).all():
        raise MeshFileError(f"{path}: mesh has non-finite vertex coordinates")
    if np.abs(verts).max() >= MAX_COORD_M:
        raise MeshFileError(f"{path}: mesh has vertex coordinates at {MAX_COORD_M:g} m or more (metres expected)")
    if tris.min() < 0 or tris.max() >= len(verts):
        raise MeshFileError(f"{path}: mesh has triangle indices outside its {len(verts)} vertices")
    lo = mesh.get_min_bound()
    hi = mesh.get_max_bound()
    if not (hi[0] > lo[0] and hi[1] > lo[1]):
        raise MeshFileError(f"{path}: mesh has no extent in x/y (all vertices on one vertical line or plane)")
    regions = {"extent": (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))}
    return Scene(path.stem, _finish(mesh), [], [], regions)
