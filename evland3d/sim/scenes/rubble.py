"""The rubble scene: rough ground strewn with broken slabs, blocks and pipes around one cleared patch."""

from __future__ import annotations

import logging
import math

import numpy as np
import open3d as o3d

from evland3d.sim.scenes.layout import (
    SceneParts,
    extent_rect,
    rects_overlap,
    rough_heights,
)
from evland3d.sim.scenes.mesh import (
    cylinder,
    finish_mesh,
    footprint,
    grid_mesh,
    merge_meshes,
    posed_box,
    rest_on,
    rot_axis,
    rot_z,
)
from evland3d.sim.scenes.scene import Obstacle, Rect, Scene

logger = logging.getLogger(__name__)


def rubble(
    seed: int,
    *,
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
    xs, z, cleared = _levelled_terrain(rng, extent_m, amplitude_m, patch_m, spacing_m)
    build = SceneParts([grid_mesh(xs, xs, z)])
    keep_out = (cleared[0] - 0.3, cleared[1] - 0.3, cleared[2] + 0.3, cleared[3] + 0.3)

    def drop(piece_parts: list[o3d.geometry.TriangleMesh], flat: bool = False) -> bool:
        return _drop(rng, build, piece_parts, keep_out, half, flat)

    for _ in range(n_slabs):
        drop(_slab(rng))
    for _ in range(n_blocks):
        block, level = _block(rng)
        drop(block, flat=level)
    for _ in range(n_pipes):
        drop(_pipe(rng, amplitude_m))
    mesh = merge_meshes(build.parts)
    regions = {"extent": extent_rect(extent_m), "cleared": cleared}
    logger.debug("rubble(seed=%d): %d triangles, %d pieces", seed, len(mesh.triangles), len(build.obstacles))
    return Scene("rubble", finish_mesh(mesh), build.obstacles, build.flat_tops, regions)


def _levelled_terrain(
    rng: np.random.Generator, extent_m: float, amplitude_m: float, patch_m: float, spacing_m: float
) -> tuple[np.ndarray, np.ndarray, Rect]:
    """``(xs, z, cleared)``: rough terrain nodes and heights, a ``patch_m`` square levelled to z = 0, 3-4.5 m out."""
    half = 0.5 * extent_m
    xs, z = rough_heights(rng, extent_m, amplitude_m, 0.25, spacing_m)
    ang = rng.uniform(0.0, 2.0 * math.pi)
    hp = 0.5 * patch_m
    dist = rng.uniform(3.0, 4.5)
    pcx = float(np.clip(dist * math.cos(ang), -half + hp + 0.6, half - hp - 0.6))
    pcy = float(np.clip(dist * math.sin(ang), -half + hp + 0.6, half - hp - 0.6))
    cleared = (pcx - hp, pcy - hp, pcx + hp, pcy + hp)
    gx, gy = np.meshgrid(xs, xs)
    inside = (gx >= cleared[0]) & (gx <= cleared[2]) & (gy >= cleared[1]) & (gy <= cleared[3])
    z = np.where(inside, 0.0, z)
    return xs, z, cleared


def _drop(
    rng: np.random.Generator,
    build: SceneParts,
    piece_parts: list[o3d.geometry.TriangleMesh],
    keep_out: Rect,
    half: float,
    flat: bool,
) -> bool:
    """Move one piece (built around (0, 0)) to a random spot inside the scene and outside ``keep_out``; add it.

    Tries 100 spots; returns whether it was placed.
    """
    lim = half - 0.6
    mesh = merge_meshes(piece_parts)
    fp = footprint(mesh)
    for _ in range(100):
        cx, cy = rng.uniform(-lim, lim, size=2)
        moved = Obstacle(fp.xmin + cx, fp.ymin + cy, fp.xmax + cx, fp.ymax + cy, fp.z_top)
        if rects_overlap(moved.rect, keep_out) or not (
            -half < moved.xmin and moved.xmax < half and -half < moved.ymin and moved.ymax < half
        ):
            continue
        mesh.translate((cx, cy, 0.0))
        build.add(mesh, moved, flat=flat)
        return True
    return False


def _horizontal_axis(rng: np.random.Generator) -> tuple[float, float, float]:
    """A unit vector in the ground plane at a random angle."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    return (math.cos(a), math.sin(a), 0.0)


def _slab(rng: np.random.Generator) -> list[o3d.geometry.TriangleMesh]:
    """A concrete slab at random yaw, tilted 12-35 deg, half the time broken in two pieces tilted differently."""
    a, b, t = rng.uniform(0.7, 1.5), rng.uniform(0.5, 1.0), rng.uniform(0.10, 0.18)
    yaw = rng.uniform(0.0, 2.0 * math.pi)
    if rng.random() < 0.5:
        f = rng.uniform(0.35, 0.65)
        gap = rng.uniform(0.04, 0.1)
        pieces = []
        for length, off in ((a * f, -0.5 * a * (1 - f) - 0.5 * gap), (a * (1 - f), 0.5 * a * f + 0.5 * gap)):
            R = rot_axis(_horizontal_axis(rng), math.radians(rng.uniform(12.0, 35.0))) @ rot_z(yaw)
            centre = rot_z(yaw) @ np.array([off, 0.0, 0.0])
            pieces.append(rest_on(posed_box((length, b, t), R, centre), -rng.uniform(0.02, 0.08)))
        return pieces
    R = rot_axis(_horizontal_axis(rng), math.radians(rng.uniform(12.0, 35.0))) @ rot_z(yaw)
    return [rest_on(posed_box((a, b, t), R, (0.0, 0.0, 0.0)), -rng.uniform(0.02, 0.08))]


def _block(rng: np.random.Generator) -> tuple[list[o3d.geometry.TriangleMesh], bool]:
    """``(parts, level)``: a block 0.15-0.6 m at random yaw; a third are level (flat tops), the rest tilted 5-30 deg."""
    sx, sy = rng.uniform(0.15, 0.6, size=2)
    sz = rng.uniform(0.1, 0.45)
    level = rng.random() < 1.0 / 3.0
    R = rot_z(rng.uniform(0.0, 2.0 * math.pi))
    if not level:
        R = rot_axis(_horizontal_axis(rng), math.radians(rng.uniform(5.0, 30.0))) @ R
    return [rest_on(posed_box((sx, sy, sz), R, (0.0, 0.0, 0.0)), -rng.uniform(0.02, 0.06))], bool(level)


def _pipe(rng: np.random.Generator, amplitude_m: float) -> list[o3d.geometry.TriangleMesh]:
    """A thin pipe (radius 0.02-0.06 m, 0.8-2.0 m long) lying on the ground at random yaw."""
    r, length = rng.uniform(0.02, 0.06), rng.uniform(0.8, 2.0)
    R = rot_z(rng.uniform(0.0, math.pi)) @ rot_axis((0.0, 1.0, 0.0), 0.5 * math.pi)
    return [cylinder(r, length, R, (0.0, 0.0, amplitude_m * 0.5 + r), resolution=12)]
