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

Modules: :mod:`.scene` (the :class:`Scene` and :class:`Obstacle` types),
:mod:`.mesh` (mesh building blocks), :mod:`.layout` (placing things on the
ground), :mod:`.basic`, :mod:`.warehouse`, :mod:`.rubble`, :mod:`.decoys`
(crates, undersized), :mod:`.clutter` (the builders), :mod:`.mesh_file`
(user mesh files). Imports go one way: builders -> layout -> mesh ->
scene -> :mod:`evland3d.sim.ground_truth`.
"""

from __future__ import annotations

from evland3d.sim.scenes.basic import flat_floor_with_boxes, floor_with_pit, ramp, rough_field, with_obstacle
from evland3d.sim.scenes.clutter import open_clutter
from evland3d.sim.scenes.decoys import crates, undersized
from evland3d.sim.scenes.mesh_file import MESH_SUFFIXES, MeshFileError, mesh_file_scene
from evland3d.sim.scenes.rubble import rubble
from evland3d.sim.scenes.scene import Obstacle, Rect, Scene
from evland3d.sim.scenes.warehouse import warehouse

__all__ = [
    "MESH_SUFFIXES",
    "SCENE_BUILDERS",
    "MeshFileError",
    "Obstacle",
    "Rect",
    "Scene",
    "build_scene",
    "crates",
    "flat_floor_with_boxes",
    "floor_with_pit",
    "mesh_file_scene",
    "open_clutter",
    "ramp",
    "rough_field",
    "rubble",
    "undersized",
    "warehouse",
    "with_obstacle",
]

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
