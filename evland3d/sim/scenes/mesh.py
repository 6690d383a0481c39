"""Triangle-mesh building blocks of the scene builders (world frame, +z up, metres).

Closed surfaces (floors, terrain) are single indexed meshes from
:func:`grid_mesh`, whose triangles share vertices along every common edge so
no ray slips through a crack; objects are separate closed meshes
(:func:`axis_box`, :func:`posed_box`, :func:`cylinder`) joined with
:func:`merge_meshes`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import open3d as o3d

from evland3d.sim.scenes.scene import Obstacle


def indexed_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    """Legacy mesh from (V, 3) float64 vertices and (T, 3) int triangles."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.ascontiguousarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.ascontiguousarray(triangles, dtype=np.int32)),
    )
    return mesh


def grid_mesh(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, keep: np.ndarray | None = None):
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
    return indexed_mesh(vertices, np.concatenate([t1, t2], axis=0))


def axis_box(xmin: float, ymin: float, xmax: float, ymax: float, zmin: float, zmax: float):
    """Closed axis-aligned box mesh, world frame, metres."""
    box = o3d.geometry.TriangleMesh.create_box(xmax - xmin, ymax - ymin, zmax - zmin)
    box.translate((xmin, ymin, zmin))
    return box


def finish_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """``mesh`` with its vertex normals computed (the last step of every builder)."""
    mesh.compute_vertex_normals()
    return mesh


def flat_floor(extent_m: float) -> o3d.geometry.TriangleMesh:
    """The floor z = 0 over ``[-extent_m/2, extent_m/2]^2``: two triangles."""
    half = 0.5 * extent_m
    return grid_mesh(np.array([-half, half]), np.array([-half, half]), np.zeros((2, 2)))


def rot_z(yaw: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``yaw`` (radians) about the world z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (radians) about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def posed_box(size, R: np.ndarray, center) -> o3d.geometry.TriangleMesh:
    """Closed box of ``size = (sx, sy, sz)`` centred at ``center``, rotated by ``R`` (world frame)."""
    sx, sy, sz = (float(v) for v in size)
    box = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    box.translate((-0.5 * sx, -0.5 * sy, -0.5 * sz))
    box.rotate(np.asarray(R, dtype=np.float64), center=(0.0, 0.0, 0.0))
    box.translate(np.asarray(center, dtype=np.float64))
    return box


def rest_on(mesh: o3d.geometry.TriangleMesh, z_bottom: float) -> o3d.geometry.TriangleMesh:
    """Shift ``mesh`` vertically so that its lowest vertex is at ``z_bottom``."""
    mesh.translate((0.0, 0.0, float(z_bottom) - float(mesh.get_min_bound()[2])))
    return mesh


def footprint(mesh: o3d.geometry.TriangleMesh) -> Obstacle:
    """Axis-aligned footprint and top height of ``mesh``."""
    lo = mesh.get_min_bound()
    hi = mesh.get_max_bound()
    return Obstacle(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), z_top=float(hi[2]))


def merge_meshes(parts: Sequence[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    """One legacy mesh holding all ``parts`` (vertices and triangles concatenated)."""
    verts, tris, offset = [], [], 0
    for p in parts:
        v = np.asarray(p.vertices)
        verts.append(v)
        tris.append(np.asarray(p.triangles) + offset)
        offset += len(v)
    if not verts:
        return o3d.geometry.TriangleMesh()
    return indexed_mesh(np.concatenate(verts), np.concatenate(tris))


def cylinder(radius: float, length: float, R: np.ndarray, center, resolution: int = 20) -> o3d.geometry.TriangleMesh:
    """Closed cylinder of ``radius``, ``length`` along its local z, rotated by ``R``, centred at ``center``."""
    cyl = o3d.geometry.TriangleMesh.create_cylinder(float(radius), float(length), resolution=resolution, split=1)
    cyl.rotate(np.asarray(R, dtype=np.float64), center=(0.0, 0.0, 0.0))
    cyl.translate(np.asarray(center, dtype=np.float64))
    return cyl
