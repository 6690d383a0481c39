"""A user's triangle-mesh file as a :class:`Scene` (:func:`mesh_file_scene`)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.checks import MAX_COORD_M
from evland3d.inputs import counted, file_problem
from evland3d.io.cloud import ply_element_counts, read_with_open3d
from evland3d.sim.scenes.mesh import finish_mesh
from evland3d.sim.scenes.scene import Scene

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
"""File name endings :func:`mesh_file_scene` accepts (case-insensitive)."""


class MeshFileError(SourceError, ValueError):
    """A user mesh file cannot be used as a scene (a :class:`SourceError`; also a ``ValueError``, as before)."""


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
    non-finite vertices or bad triangle indices; a PLY whose header disagrees
    with its size, or that RPly complains about, is refused as a point cloud
    file is (``io.cloud.ply_element_counts``, ``io.cloud.read_with_open3d``).
    Open3D's and RPly's own messages go to the debug log.
    """
    path = Path(path)
    why = file_problem(path)
    if why == "not found":
        raise MeshFileError(f"{path}: no such mesh file")
    if why is not None and not why.startswith("is a"):  # a broken link, a link loop, a folder on the way that
        raise MeshFileError(f"{path}: {why}")  # cannot be searched
    if not path.is_file():
        raise MeshFileError(f"{path}: not a file (expected a triangle-mesh file)")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshFileError(
            f"{path}: unsupported mesh file type '{suffix or '(none)'}' (expected one of {', '.join(MESH_SUFFIXES)})"
        )
    size = path.stat().st_size
    if size == 0:
        raise MeshFileError(f"{path}: empty file, not a mesh")
    if size > MAX_MESH_FILE_BYTES:  # Open3D would read it whole into memory before anything is checked
        raise MeshFileError(
            f"{path}: {size / 2**20:.0f} MiB, larger than the {MAX_MESH_FILE_BYTES >> 20} MiB "
            "a scene mesh may have (decimate it)"
        )
    try:
        if suffix == ".ply":  # the point clouds' header check: Open3D trusts the header
            header = ply_element_counts(path)
            if header.get("vertex", 0) == 0:
                raise MeshFileError(f"{path}: empty mesh (0 vertices)")
            if header.get("face", 0) == 0:
                raise MeshFileError(
                    f"{path}: a point cloud ({counted(header['vertex'], 'vertex', 'vertices')}, no faces), "
                    "not a triangle mesh"
                )
        fanned = _obj_fan_triangulated(path) if suffix == ".obj" else None
        if fanned is None:
            mesh = read_with_open3d(path, "mesh", lambda: o3d.io.read_triangle_mesh(str(path)))
        else:  # Open3D skips every face of more than 3 vertices ("non-triangle primitive")
            with tempfile.TemporaryDirectory() as tmp:
                copy = Path(tmp) / path.name
                copy.write_text(fanned)
                mesh = read_with_open3d(path, "mesh", lambda: o3d.io.read_triangle_mesh(str(copy)))
    except FrameError as exc:  # a header that disagrees with the data, or RPly's complaint
        raise MeshFileError(str(exc)) from None
    except RuntimeError as exc:  # Open3D raises it on some malformed files
        raise MeshFileError(f"{path}: cannot be read as a triangle mesh ({exc})") from None
    verts = np.asarray(mesh.vertices)
    tris = np.asarray(mesh.triangles)
    if len(tris) == 0:
        if len(verts):
            raise MeshFileError(
                f"{path}: {counted(len(verts), 'vertex', 'vertices')} but no triangles (a point cloud?), "
                "not a triangle mesh"
            )
        bad = _obj_index_problem(path) if suffix == ".obj" else None
        if bad is not None:  # Open3D drops the whole mesh for one bad index, and says so only in a warning
            raise MeshFileError(f"{path}:{bad}")
        raise MeshFileError(f"{path}: no triangles could be read (not a triangle mesh, or an empty one)")
    if not np.isfinite(verts).all():
        raise MeshFileError(f"{path}: mesh has non-finite vertex coordinates")
    if np.abs(verts).max() >= MAX_COORD_M:
        raise MeshFileError(f"{path}: mesh has vertex coordinates at {MAX_COORD_M:g} m or more (metres expected)")
    if tris.min() < 0 or tris.max() >= len(verts):
        raise MeshFileError(
            f"{path}: mesh has triangle indices outside its {counted(len(verts), 'vertex', 'vertices')}"
        )
    lo = mesh.get_min_bound()
    hi = mesh.get_max_bound()
    if not (hi[0] > lo[0] and hi[1] > lo[1]):
        raise MeshFileError(f"{path}: mesh has no extent in x/y (all vertices on one vertical line or plane)")
    regions = {"extent": (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))}
    return Scene(path.stem, finish_mesh(mesh), [], [], regions)


def _obj_fan_triangulated(path: Path) -> str | None:
    """The text of an OBJ whose faces of more than 3 vertices (quads, polygons) are split into fans, or None.

    Open3D's OBJ reader skips such faces, so a valid quad mesh read as "no triangles". A face
    ``f a b c d`` becomes ``f a b c`` and ``f a c d`` (a convex polygon's triangles; the vertices, and so
    every index, relative ones included, stay as they are). None when every face is a triangle.
    """
    try:
        lines = path.read_bytes().decode("utf-8", "replace").splitlines()
    except OSError:
        return None
    out, polygons = [], 0
    for line in lines:
        w = line.split()
        if len(w) > 4 and w[0] == "f":
            polygons += 1
            out.extend(f"f {w[1]} {w[k]} {w[k + 1]}" for k in range(2, len(w) - 1))
        else:
            out.append(line)
    return "\n".join(out) + "\n" if polygons else None


def _obj_index_problem(path: Path) -> str | None:
    """``"LINE: face index I is outside ..."`` for the first face of an OBJ naming no vertex of the file, or None.

    Positive indices count from 1 over the file's vertices; negative ones back from the vertices before the face.
    """
    try:
        lines = path.read_bytes().decode("utf-8", "replace").splitlines()
    except OSError:
        return None
    total = sum(1 for line in lines if line.startswith("v ") or line.startswith("v\t"))
    seen = 0
    for no, line in enumerate(lines, 1):
        w = line.split()
        if not w:
            continue
        if w[0] == "v":
            seen += 1
        elif w[0] == "f":
            for token in w[1:]:
                try:
                    i = int(token.split("/")[0])
                except ValueError:
                    return f"{no}: face vertex {token!r} is not an index"
                if i == 0 or i > total or i < -seen:
                    n_verts = counted(total, "vertex", "vertices")
                    return f"{no}: face index {i} is outside the file's {n_verts} (OBJ counts from 1)"
    return None
