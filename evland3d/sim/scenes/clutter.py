"""The open-clutter scene: an open floor with cartons, tubes, drums, cones and chairs."""

from __future__ import annotations

import logging
import math

import numpy as np
import open3d as o3d

from evland3d.sim.scenes.layout import Placer, SceneParts, extent_rect, place_mesh
from evland3d.sim.scenes.mesh import (
    cylinder,
    finish_mesh,
    flat_floor,
    merge_meshes,
    posed_box,
    rot_axis,
    rot_z,
)
from evland3d.sim.scenes.scene import Scene

logger = logging.getLogger(__name__)

_KINDS = ("carton", "tube", "drum", "cone", "chair", "carton", "tube", "carton")
"""The item kinds, drawn in this order (cyclically)."""


def open_clutter(seed: int, *, extent_m: float = 14.0, n_items: int = 26) -> Scene:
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
    build = SceneParts([flat_floor(extent_m)])
    placer = Placer(rng, gap_m=0.3)
    lim = half - 0.5
    everywhere = (-lim, -lim, lim, lim)
    view = (-4.0, -2.3, 4.0, 2.3)
    for i in range(n_items):
        kind = _KINDS[i % len(_KINDS)]
        item, flat = _item(rng, kind)
        areas = [view, everywhere] if i % 3 == 0 else [everywhere]
        placed = place_mesh(placer, item, areas)
        if placed is None:
            logger.warning("open_clutter(seed=%d): could not place %s %d", seed, kind, i + 1)
            continue
        build.add(*placed, flat=flat)
    mesh = merge_meshes(build.parts)
    return Scene("open_clutter", finish_mesh(mesh), build.obstacles, build.flat_tops, {"extent": extent_rect(extent_m)})


def _item(rng: np.random.Generator, kind: str) -> tuple[list[o3d.geometry.TriangleMesh], bool]:
    """``(parts, flat)``: one item of ``kind`` (a name in ``_KINDS``) at random yaw around (0, 0), on z = 0."""
    yaw = rng.uniform(0.0, 2.0 * math.pi)
    if kind == "carton":
        sx, sy = rng.uniform(0.2, 0.7, size=2)
        sz = rng.uniform(0.15, 0.6)
        return [posed_box((sx, sy, sz), rot_z(yaw), (0.0, 0.0, 0.5 * sz))], True
    if kind == "tube":
        r, length = rng.uniform(0.04, 0.15), rng.uniform(0.5, 1.6)
        R = rot_z(yaw) @ rot_axis((0.0, 1.0, 0.0), 0.5 * math.pi)
        return [cylinder(r, length, R, (0.0, 0.0, r))], False
    if kind == "drum":
        r, h = rng.uniform(0.25, 0.3), rng.uniform(0.85, 0.95)
        return [cylinder(r, h, np.eye(3), (0.0, 0.0, 0.5 * h), resolution=24)], True
    if kind == "cone":
        r, h = rng.uniform(0.15, 0.2), rng.uniform(0.45, 0.7)
        return [o3d.geometry.TriangleMesh.create_cone(r, h, resolution=16, split=1)], False
    return _chair_parts(0.0, 0.0, yaw), False


def _chair_parts(
    cx: float, cy: float, yaw: float, seat_m: float = 0.44, seat_z: float = 0.45, back_m: float = 0.42
) -> list[o3d.geometry.TriangleMesh]:
    """A four-legged chair (seat, legs, backrest), yawed about its seat centre."""
    R = rot_z(yaw)
    c = np.array([cx, cy, 0.0])
    h = 0.5 * seat_m
    leg, seat_t, back_t = 0.035, 0.04, 0.03
    parts = [posed_box((seat_m, seat_m, seat_t), R, c + R @ np.array([0.0, 0.0, seat_z - 0.5 * seat_t]))]
    for fx in (-1, 1):
        for fy in (-1, 1):
            off = np.array([fx * (h - leg / 2), fy * (h - leg / 2), 0.5 * (seat_z - seat_t)])
            parts.append(posed_box((leg, leg, seat_z - seat_t), R, c + R @ off))
    parts.append(posed_box((seat_m, back_t, back_m), R, c + R @ np.array([0.0, h - back_t / 2, seat_z + 0.5 * back_m])))
    return parts
