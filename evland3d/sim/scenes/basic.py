"""The basic test worlds: flat floor with boxes, rough field, ramp, floor with a pit; and :func:`with_obstacle`."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from evland3d.sim.scenes.layout import (
    as_rect_list,
    extent_rect,
    rects_overlap,
    rough_heights,
)
from evland3d.sim.scenes.mesh import (
    axis_box,
    finish_mesh,
    flat_floor,
    grid_mesh,
    indexed_mesh,
    merge_meshes,
)
from evland3d.sim.scenes.scene import Obstacle, Rect, Scene

logger = logging.getLogger(__name__)


def with_obstacle(scene: Scene, center_xy, size_m: float, height_m: float, z_base: float) -> Scene:
    """A copy of ``scene`` with one more box (square footprint ``size_m``, ``height_m`` tall on ``z_base``).

    For dynamic events: something rolling onto a site during a landing.
    """
    cx, cy = float(center_xy[0]), float(center_xy[1])
    h = size_m / 2.0
    box = axis_box(cx - h, cy - h, cx + h, cy + h, z_base - 0.05, z_base + height_m)
    mesh = finish_mesh(merge_meshes([scene.mesh, box]))
    obstacle = Obstacle(cx - h, cy - h, cx + h, cy + h, z_base + height_m)
    return Scene(
        f"{scene.name}+obstacle", mesh, [*scene.obstacles, obstacle], list(scene.flat_tops), dict(scene.regions)
    )


def flat_floor_with_boxes(
    seed: int,
    *,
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
    clear = as_rect_list(keep_clear)
    obstacles: list[Obstacle] = []
    mesh = flat_floor(extent_m)
    lo = -half + 0.5
    for _ in range(n_boxes):
        for _attempt in range(200):
            w, d = rng.uniform(box_size_m[0], box_size_m[1], size=2)
            h = rng.uniform(box_height_m[0], box_height_m[1])
            x0 = rng.uniform(lo, half - 0.5 - w)
            y0 = rng.uniform(lo, half - 0.5 - d)
            rect = (float(x0), float(y0), float(x0 + w), float(y0 + d))
            if any(rects_overlap(rect, c) for c in clear):
                continue
            if any(rects_overlap(rect, o.rect, margin=0.1) for o in obstacles):
                continue
            obstacles.append(Obstacle(*rect, z_top=float(h)))
            mesh += axis_box(*rect, 0.0, float(h))
            break
        else:
            logger.warning("flat_floor_with_boxes: could not place box %d of %d", len(obstacles) + 1, n_boxes)
    regions: dict[str, Rect] = {"extent": extent_rect(extent_m)}
    for i, c in enumerate(clear):
        regions["keep_clear" if i == 0 else f"keep_clear_{i}"] = c
    logger.debug("flat_floor_with_boxes(seed=%d): %d boxes", seed, len(obstacles))
    return Scene("flat_floor_with_boxes", finish_mesh(mesh), obstacles, [], regions)


def rough_field(
    seed: int,
    *,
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
    xs, z = rough_heights(rng, extent_m, amplitude_m, feature_m, spacing_m)
    n = len(xs)
    mesh = grid_mesh(xs, xs, z)
    tops: list[Obstacle] = []
    for cx, cy, size, height in flat_tops:
        s = 0.5 * float(size)
        ob = Obstacle(float(cx) - s, float(cy) - s, float(cx) + s, float(cy) + s, z_top=float(height))
        if ob.z_top <= amplitude_m:
            logger.warning("rough_field: flat top at (%.2f, %.2f) with z_top %.2f m may be buried", cx, cy, height)
        tops.append(ob)
        mesh += axis_box(*ob.rect, -amplitude_m - 0.05, ob.z_top)
    logger.debug("rough_field(seed=%d): %d vertices, %d flat tops", seed, n * n, len(tops))
    return Scene("rough_field", finish_mesh(mesh), list(tops), list(tops), {"extent": extent_rect(extent_m)})


def ramp(angle_deg: float = 20.0, *, extent_m: float = 14.0) -> Scene:
    """One plane through the origin, tilted by ``angle_deg`` about the world y axis.

    The plane is z = 0 rotated by R_y(angle) (right-handed): z = -tan(angle) x,
    unit normal (sin(angle), 0, cos(angle)); it descends towards +x. Its
    footprint covers the whole ``[-extent/2, extent/2]^2``.
    """
    half = 0.5 * extent_m
    xs = np.array([-half, half])
    t = math.tan(math.radians(angle_deg))
    z = np.tile(-t * xs, (2, 1))
    mesh = grid_mesh(xs, xs, z)
    return Scene("ramp", finish_mesh(mesh), [], [], {"extent": extent_rect(extent_m)})


def floor_with_pit(
    *,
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
    mesh = grid_mesh(xs, ys, np.zeros((4, 4)), keep)
    if walls:
        rim = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        top = np.column_stack([rim, np.zeros(4)])
        bottom = np.column_stack([rim, np.full(4, -float(pit_depth_m))])
        verts = np.vstack([top, bottom])
        tris = []
        for i in range(4):
            j = (i + 1) % 4
            tris += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
        mesh += indexed_mesh(verts, np.array(tris))
    regions = {"extent": extent_rect(extent_m), "pit": (x0, y0, x1, y1)}
    return Scene("floor_with_pit", finish_mesh(mesh), [], [], regions)
