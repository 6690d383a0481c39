"""The warehouse scene: pallet-rack rows and aisles around an open bay, pallets, cartons, a tilted sheet."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import open3d as o3d

from evland3d.sim.scenes.layout import Placer, SceneParts, extent_rect, place_mesh
from evland3d.sim.scenes.mesh import (
    axis_box,
    finish_mesh,
    flat_floor,
    merge_meshes,
    posed_box,
    rest_on,
    rot_axis,
    rot_z,
)
from evland3d.sim.scenes.scene import Obstacle, Rect, Scene

logger = logging.getLogger(__name__)


def warehouse(seed: int, *, extent_m: float = 14.0) -> Scene:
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
    build = SceneParts([flat_floor(extent_m)])
    regions: dict[str, Rect] = {"extent": extent_rect(extent_m)}
    ylo, yhi = -half + 0.2, half - 0.2
    bay_half, aisles = _rack_rows(rng, build, regions, half, ylo, yhi)

    # the guaranteed feasible site: a cleared square in the bay, 1.3-1.7 m from the origin
    r_clear = float(rng.uniform(0.8, 0.9))
    fx = float(rng.uniform(-1.0, 1.0) * max(bay_half - r_clear - 0.05, 0.0))
    fy = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.3, 1.7))
    feasible = (fx - r_clear, fy - r_clear, fx + r_clear, fy + r_clear)
    regions["feasible"] = feasible

    _floor_items(rng, seed, build, Placer(rng, keep_out=[feasible], gap_m=0.15), bay_half, aisles, ylo, yhi)
    mesh = merge_meshes(build.parts)
    logger.debug("warehouse(seed=%d): %d triangles, %d obstacles", seed, len(mesh.triangles), len(build.obstacles))
    return Scene("warehouse", finish_mesh(mesh), build.obstacles, build.flat_tops, regions)


def _rack_rows(
    rng: np.random.Generator, build: SceneParts, regions: dict[str, Rect], half: float, ylo: float, yhi: float
) -> tuple[float, dict[str, Rect]]:
    """Lay out the bay, the cross aisle, the rack rows and the aisles; add the racks to ``build``.

    Sets ``regions['bay']``, ``'cross_aisle'``, ``'aisle_w'``, ``'aisle_e'``.
    Returns the bay's half width (metres) and the aisles ``{'w': rect, 'e': rect}``.
    """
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
            build.parts.extend(rp)
            build.obstacles.append(Obstacle(xa, ya, xb, yb, z_top=top))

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
    return bay_half, aisles


def _floor_items(
    rng: np.random.Generator,
    seed: int,
    build: SceneParts,
    placer: Placer,
    bay_half: float,
    aisles: dict[str, Rect],
    ylo: float,
    yhi: float,
) -> None:
    """Place the pallets, the platform, the tilted sheet and the dropped cartons in the bay and aisles."""
    m = 0.1
    bay_all = (-bay_half + m, ylo, bay_half - m, yhi)
    bay_view = (-bay_half + m, -2.4, bay_half - m, 2.4)
    near_origin = (-min(1.0, bay_half - m), -1.1, min(1.0, bay_half - m), 1.1)
    aisle_all = {t: (r[0] + m, ylo, r[2] - m, yhi) for t, r in aisles.items()}
    aisle_view = {t: (r[0] + m, -2.4, r[2] - m, 2.4) for t, r in aisles.items()}
    sides = list(aisles)
    if rng.random() < 0.5:
        sides.reverse()

    def put(
        item_parts: list[o3d.geometry.TriangleMesh], areas: Sequence[Rect], flat: bool = False, what: str = "object"
    ) -> None:
        placed = place_mesh(placer, item_parts, areas)
        if placed is None:
            logger.warning("warehouse(seed=%d): could not place %s", seed, what)
            return
        build.add(*placed, flat=flat)

    put(_pallet(rng, False), [near_origin, bay_view, bay_all], flat=True, what="pallet near the origin")
    put(_pallet(rng, True), [bay_view, bay_all], what="loaded pallet")
    put(_platform(rng), [aisle_view[sides[0]], bay_view, aisle_all[sides[0]]], flat=True, what="platform")
    put(_tilted_sheet(rng), [aisle_view[sides[1]], aisle_all[sides[1]], bay_all], what="tilted sheet")
    put(_pallet(rng, False), [bay_view, aisle_view[sides[0]], aisle_view[sides[1]], bay_all], flat=True, what="pallet")
    for area in (bay_all, aisle_all["w"], aisle_all["e"]):
        put(_pallet(rng, True), [area], what="loaded pallet")
    for _ in range(int(rng.integers(2, 4))):
        put(_carton(rng), [bay_view, bay_all], what="dropped carton")
    for t in ("w", "e"):
        for _ in range(int(rng.integers(2, 4))):
            put(_carton(rng), [aisle_view[t], aisle_all[t]], what="dropped carton")


def _rack_parts(
    x0: float, x1: float, y0: float, y1: float, height: float, rng: np.random.Generator, bay_m: float = 2.7
) -> tuple[list[o3d.geometry.TriangleMesh], float]:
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
        parts.append(axis_box(x0, ya, x0 + post, yb, 0.0, height))
        parts.append(axis_box(x1 - post, ya, x1, yb, 0.0, height))
    depth = x1 - x0
    top = height
    for i in range(n_bays):
        ya, yb = edges[i], edges[i + 1]
        for k, zt in enumerate(deck_tops):
            parts.append(axis_box(x0, ya, x1, yb, zt - deck_t, zt))
            if rng.random() < 0.6:
                room = (deck_tops[k + 1] - deck_t - zt - 0.1) if k + 1 < levels else 0.8
                if room < 0.2:
                    continue
                sx = rng.uniform(0.7, 0.95) * depth
                sy = rng.uniform(0.8, min(1.2, yb - ya - 0.2))
                sz = rng.uniform(0.2, room)
                cx = 0.5 * (x0 + x1) + rng.uniform(-0.5, 0.5) * (depth - sx)
                cy = rng.uniform(ya + 0.5 * sy + 0.05, yb - 0.5 * sy - 0.05)
                parts.append(axis_box(cx - 0.5 * sx, cy - 0.5 * sy, cx + 0.5 * sx, cy + 0.5 * sy, zt, zt + sz))
                if k + 1 == levels:
                    top = max(top, zt + sz)
    return parts, float(top)


def _pallet_parts(
    cx: float, cy: float, sx: float, sy: float, height: float = 0.144, z0: float = 0.0
) -> list[o3d.geometry.TriangleMesh]:
    """A block pallet, axis aligned: a solid top deck on 3 x 3 blocks; top at ``z0 + height``."""
    deck = 0.022
    parts = [axis_box(cx - 0.5 * sx, cy - 0.5 * sy, cx + 0.5 * sx, cy + 0.5 * sy, z0 + height - deck, z0 + height)]
    bw = 0.145
    for fx in (-0.5, 0.0, 0.5):
        for fy in (-0.5, 0.0, 0.5):
            bx = cx + fx * (sx - bw)
            by = cy + fy * (sy - bw)
            parts.append(axis_box(bx - 0.5 * bw, by - 0.5 * bw, bx + 0.5 * bw, by + 0.5 * bw, z0, z0 + height - deck))
    return parts


def _pallet(rng: np.random.Generator, loaded: bool) -> list[o3d.geometry.TriangleMesh]:
    """A 1.2 x 1.0 m block pallet around (0, 0), yawed 0 or 90 deg; ``loaded``: a wrapped block or cartons on it."""
    sx, sy = (1.2, 1.0) if rng.random() < 0.5 else (1.0, 1.2)
    pp = _pallet_parts(0.0, 0.0, sx, sy)
    if loaded:
        if rng.random() < 0.5:  # wrapped block
            lx, ly, lz = sx - rng.uniform(0.0, 0.15), sy - rng.uniform(0.0, 0.15), rng.uniform(0.6, 1.4)
            pp.append(axis_box(-0.5 * lx, -0.5 * ly, 0.5 * lx, 0.5 * ly, 0.144, 0.144 + lz))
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
                        pp.append(axis_box(ox - 0.5 * cw, oy - 0.5 * cd, ox + 0.5 * cw, oy + 0.5 * cd, z0, z0 + cz))
    return pp


def _carton(rng: np.random.Generator) -> list[o3d.geometry.TriangleMesh]:
    """A dropped carton 0.25-0.55 m wide, 0.2-0.5 m tall, at random yaw, standing on z = 0 around (0, 0)."""
    sx, sy = rng.uniform(0.25, 0.55, size=2)
    sz = rng.uniform(0.2, 0.5)
    yaw = rng.uniform(0.0, 0.5 * math.pi)
    return [posed_box((sx, sy, sz), rot_z(yaw), (0.0, 0.0, 0.5 * sz))]


def _tilted_sheet(rng: np.random.Generator) -> list[o3d.geometry.TriangleMesh]:
    """A 2.44 x 1.22 m plywood sheet tilted 15-25 deg about x, its high end on a prop."""
    length, width, thick = 2.44, 1.22, 0.018
    tilt = math.radians(rng.uniform(15.0, 25.0))
    R = rot_axis((1.0, 0.0, 0.0), tilt)  # rises towards +y
    sheet = rest_on(posed_box((width, length, thick), R, (0.0, 0.0, 0.0)), 0.0)
    # underside of the sheet at world y: tan(tilt) (y - t/2 sin(tilt)) + L/2 sin(tilt)
    y_lo = 0.5 * length * math.cos(tilt) - 0.45  # the prop spans [y_lo, y_lo + 0.4] under the high end
    z_prop = math.tan(tilt) * (y_lo - 0.5 * thick * math.sin(tilt)) + 0.5 * length * math.sin(tilt) - 0.005
    prop = axis_box(-0.3, y_lo, 0.3, y_lo + 0.4, 0.0, z_prop)
    if rng.random() < 0.5:  # falls towards -y instead
        flip = rot_z(math.pi)
        sheet.rotate(flip, center=(0.0, 0.0, 0.0))
        prop.rotate(flip, center=(0.0, 0.0, 0.0))
    return [sheet, prop]


def _platform(rng: np.random.Generator) -> list[o3d.geometry.TriangleMesh]:
    """A low platform 1.0 m wide, 1.8-2.4 m long, 0.25-0.4 m high (a flat-topped decoy)."""
    w, length, h = 1.0, rng.uniform(1.8, 2.4), rng.uniform(0.25, 0.4)
    return [axis_box(-0.5 * w, -0.5 * length, 0.5 * w, 0.5 * length, 0.0, h)]
