"""The scene model: :class:`Scene` (a world mesh with its known obstacles and regions) and :class:`Obstacle`.

World frame W of the contract: gravity-aligned, +z up, metres; the ground
datum is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from evland3d.sim.ground_truth import Rect, scene_ground_truth

__all__ = ["Obstacle", "Rect", "Scene"]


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
