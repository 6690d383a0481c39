"""Flat-topped decoys on rough ground.

:func:`crates` has one pallet to land on; :func:`undersized` has nothing to land on.
"""

from __future__ import annotations

import logging

import numpy as np

from evland3d.sim.scenes.basic import rough_field
from evland3d.sim.scenes.layout import Placer
from evland3d.sim.scenes.scene import Scene

logger = logging.getLogger(__name__)


def crates(
    seed: int,
    *,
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
    placer = Placer(rng, keep_out=[pallet], gap_m=0.25)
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


def undersized(seed: int, *, extent_m: float = 14.0, n_patches: int = 12, amplitude_m: float = 0.12) -> Scene:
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
    placer = Placer(rng, gap_m=0.3)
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
