"""Depth by z-buffer rasterisation of a triangle mesh: the same depth image as casting one ray per pixel.

:class:`DepthCamera` (``renderer="raster"``) uses this instead of Open3D's
``RaycastingScene`` (Embree). Each pixel still gets the exact ray-triangle
answer for its own ray (pixel (u, v) looks along ``((u - cx) / fx, (v - cy) / fy, 1)``
in the camera frame), but a triangle is visited once, over the pixels of its
screen bounding box (per row, only the span where its edge functions can hold),
instead of every ray walking a BVH:

- vertices go to the camera frame once per frame (float64);
- a pixel's ray d hits a triangle (a, b, c) in front of the camera when the three
  signed volumes ``(a x b) . d``, ``(b x c) . d``, ``(c x a) . d`` all have the sign
  of ``det(a, b, c)`` (both faces count, as for Embree; zero counts, so two
  triangles sharing an edge leave no crack: the edge's function for one is
  exactly the negation of the other's, evaluated the same way at every pixel);
- its depth (camera z, which is the ray parameter for d_z = 1) is
  ``(n . a) / (n . d)`` with n the triangle's normal, kept when > 0 and nearer than
  what the pixel has;
- the bounding box is that of the triangle clipped to ``z >= _NEAR_M`` (a triangle
  reaching behind the camera, a rack's side with the camera below its top, is
  bounded by its visible part). The homogeneous edge test needs no clipping itself.

Agreement with Open3D ray casting (float32 Embree) is pinned per built-in scene by
``tests/test_raster.py``: depth within 1e-5 relative where both hit, the same
hit/miss mask but for pixels whose ray grazes a silhouette edge.
"""

from __future__ import annotations

import numpy as np

from evland3d.jit import kernel

_NEAR_M = 1e-6  # a hit nearer than this to the camera centre (metres, camera z) is not counted


def mesh_arrays(vertices, triangles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arrays :func:`rasterise_depth` reads, from a mesh's (V, 3) vertices and (T, 3) triangles.

    Returns (vertices (V, 3) float64, the float32-rounded coordinates Embree would see;
    triangles (T, 3) int32; unit face normals (T, 3) float32, world frame, the
    right-hand normal of (v1 - v0, v2 - v0), zero for a degenerate triangle).
    """
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32), dtype=np.float64)
    t = np.ascontiguousarray(np.asarray(triangles), dtype=np.int32)
    if t.size and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError("triangle vertex index out of range")
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    normals = np.divide(n, length, out=np.zeros_like(n), where=length > 0).astype(np.float32)
    return v, t, normals


def rasterise_depth(
    vertices: np.ndarray, triangles: np.ndarray, T_world_cam: np.ndarray, fx: float, fy: float, cx: float, cy: float,
    width: int, height: int,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Per-pixel nearest hit of the pinhole camera's rays on a mesh.

    vertices (V, 3) float64 world metres, triangles (T, 3) int32 (:func:`mesh_arrays`);
    ``T_world_cam`` (4, 4) camera -> world (optical camera frame).
    Returns (depth (H*W,) float32 row-major, metres along the optical axis, 0 where no
    triangle is hit; triangle index (H*W,) int32, -1 where none).
    """
    T = np.ascontiguousarray(T_world_cam, dtype=np.float64)
    xs = (np.arange(width, dtype=np.float64) - cx) / fx
    ys = (np.arange(height, dtype=np.float64) - cy) / fy
    verts_cam = np.empty_like(vertices)
    pix = np.empty((len(vertices), 2))
    zbuf = np.full(height * width, np.inf)
    ids = np.full(height * width, -1, np.int32)
    _to_camera(vertices, T, float(fx), float(fy), float(cx), float(cy), _NEAR_M, verts_cam, pix)
    depth = np.empty(height * width, np.float32)
    _rasterise(verts_cam, pix, triangles, xs, ys, float(fx), float(fy), float(cx), float(cy), _NEAR_M, zbuf, ids)
    _to_depth(zbuf, ids, depth)
    return depth, ids


@kernel
def _to_depth(zbuf, ids, depth):  # pragma: no cover - compiled
    """depth (N,) float32 = zbuf where a triangle was hit (ids >= 0), else 0."""
    for i in range(zbuf.shape[0]):
        depth[i] = np.float32(zbuf[i]) if ids[i] >= 0 else np.float32(0.0)


def hit_surface(T_world_cam, intrinsics, depth, ids, tri_axis, tri_shade, pts_out, axis_out, shade_out) -> None:
    """The world hit points of the pixels with a hit (``ids >= 0``), in pixel order, and their
    triangles' attributes.

    ``depth`` (H*W,) float32 camera z and ``ids`` (H*W,) int32 from :func:`rasterise_depth`;
    ``tri_axis`` (T,) int8 and ``tri_shade`` (T,) float32 per triangle (the camera's texture
    plane and shade). Writes ``pts_out`` (M, 3) float32 (the camera centre plus z times the
    pixel's ray ((u - cx) / fx, (v - cy) / fy, 1) in the camera frame, rotated to the
    world; float64 arithmetic), ``axis_out`` (M,) and ``shade_out`` (M,).
    """
    K = intrinsics
    _hit_surface(
        np.ascontiguousarray(T_world_cam, dtype=np.float64), float(K.fx), float(K.fy), float(K.cx), float(K.cy),
        int(K.width), depth, ids, tri_axis, tri_shade, pts_out, axis_out, shade_out,
    )  # fmt: skip


@kernel
def _hit_surface(T, fx, fy, cx, cy, width, depth, ids, tri_axis, tri_shade, pts, axis, shade):  # pragma: no cover
    """See :func:`hit_surface`."""
    j = 0
    height = ids.shape[0] // width
    for v in range(height):
        y_over_z = (v - cy) / fy
        for u in range(width):
            k = ids[v * width + u]
            if k < 0:
                continue
            z = np.float64(depth[v * width + u])
            x = (u - cx) / fx * z
            y = y_over_z * z
            for c in range(3):
                pts[j, c] = T[c, 0] * x + T[c, 1] * y + T[c, 2] * z + T[c, 3]
            axis[j] = tri_axis[k]
            shade[j] = tri_shade[k]
            j += 1


@kernel
def _to_camera(verts, T, fx, fy, cx, cy, near, out, pix):  # pragma: no cover - compiled
    """out (V, 3) = R^T (v - o) per vertex, R, o of ``T`` (camera -> world); pix (V, 2) its pixel
    coordinates (u, v) when z >= near (else not set)."""
    for i in range(verts.shape[0]):
        dx = verts[i, 0] - T[0, 3]
        dy = verts[i, 1] - T[1, 3]
        dz = verts[i, 2] - T[2, 3]
        for j in range(3):
            out[i, j] = T[0, j] * dx + T[1, j] * dy + T[2, j] * dz
        if out[i, 2] >= near:
            pix[i, 0] = fx * (out[i, 0] / out[i, 2]) + cx
            pix[i, 1] = fy * (out[i, 1] / out[i, 2]) + cy


@kernel
def _rasterise(verts, pix, tris, xs, ys, fx, fy, cx, cy, near, zbuf, ids):  # pragma: no cover - compiled
    """Z-buffer every triangle of ``tris`` (camera-frame ``verts``, their pixel coordinates ``pix``)
    into ``zbuf`` / ``ids`` (H*W,).

    One function, in three steps per triangle (its screen bounding box, its edge functions, the scan
    of its rows), because compiled code can call only compiled functions and ``@kernel`` hands back a
    Python wrapper that compiles on first use: the steps cannot be kernels of their own."""
    width = xs.shape[0]
    height = ys.shape[0]
    px = np.empty(6)
    py = np.empty(6)
    for k in range(tris.shape[0]):
        ia, ib, ic = tris[k, 0], tris[k, 1], tris[k, 2]
        ax, ay, az = verts[ia, 0], verts[ia, 1], verts[ia, 2]
        bx, by, bz = verts[ib, 0], verts[ib, 1], verts[ib, 2]
        qx, qy, qz = verts[ic, 0], verts[ic, 1], verts[ic, 2]
        if az < near and bz < near and qz < near:
            continue
        if az >= near and bz >= near and qz >= near:
            umin = min(pix[ia, 0], pix[ib, 0], pix[ic, 0])
            umax = max(pix[ia, 0], pix[ib, 0], pix[ic, 0])
            vmin = min(pix[ia, 1], pix[ib, 1], pix[ic, 1])
            vmax = max(pix[ia, 1], pix[ib, 1], pix[ic, 1])
        else:  # the screen bounding box of the part of the triangle with z >= near
            m = 0
            for e in range(3):
                if e == 0:
                    x0, y0, z0, x1, y1, z1 = ax, ay, az, bx, by, bz
                elif e == 1:
                    x0, y0, z0, x1, y1, z1 = bx, by, bz, qx, qy, qz
                else:
                    x0, y0, z0, x1, y1, z1 = qx, qy, qz, ax, ay, az
                if z0 >= near:
                    px[m] = fx * (x0 / z0) + cx
                    py[m] = fy * (y0 / z0) + cy
                    m += 1
                if (z0 >= near) != (z1 >= near):
                    s = (near - z0) / (z1 - z0)
                    px[m] = fx * ((x0 + s * (x1 - x0)) / near) + cx
                    py[m] = fy * ((y0 + s * (y1 - y0)) / near) + cy
                    m += 1
            umin = umax = px[0]
            vmin = vmax = py[0]
            for i in range(1, m):
                umin = min(umin, px[i])
                umax = max(umax, px[i])
                vmin = min(vmin, py[i])
                vmax = max(vmax, py[i])
        if umax < -1e-3 or vmax < -1e-3 or umin > width - 1 + 1e-3 or vmin > height - 1 + 1e-3:
            continue
        u0 = max(int(np.ceil(umin - 1e-3)), 0)
        u1 = min(int(np.floor(umax + 1e-3)), width - 1)
        v0 = max(int(np.ceil(vmin - 1e-3)), 0)
        v1 = min(int(np.floor(vmax + 1e-3)), height - 1)
        if u0 > u1 or v0 > v1:
            continue
        # the rays that hit the triangle in front of the camera are those with (a x b) . d,
        # (b x c) . d, (c x a) . d all of the sign of det(a, b, c) (zero included)
        e0x, e0y, e0z = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        e1x, e1y, e1z = by * qz - bz * qy, bz * qx - bx * qz, bx * qy - by * qx
        e2x, e2y, e2z = qy * az - qz * ay, qz * ax - qx * az, qx * ay - qy * ax
        det = e0x * qx + e0y * qy + e0z * qz
        if det == 0.0:
            continue  # the triangle's plane contains the camera centre: seen edge-on
        if det < 0.0:
            e0x, e0y, e0z, e1x, e1y, e1z = -e0x, -e0y, -e0z, -e1x, -e1y, -e1z
            e2x, e2y, e2z = -e2x, -e2y, -e2z
        ux, uy, uz = bx - ax, by - ay, bz - az
        wx, wy, wz = qx - ax, qy - ay, qz - az
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        na = nx * ax + ny * ay + nz * az
        for v in range(v0, v1 + 1):
            yv = ys[v]
            r0 = e0y * yv + e0z
            r1 = e1y * yv + e1z
            r2 = e2y * yv + e2z
            # narrow [u0, u1] to where each f_x * x + f_r >= 0 can hold (x = (u - cx) / fx), with a
            # 1e-3 pixel margin for the rounding of the bound: each pixel is then tested exactly
            lo, hi = u0, u1
            for i in range(3):
                f_x, f_r = (e0x, r0) if i == 0 else ((e1x, r1) if i == 1 else (e2x, r2))
                if f_x == 0.0:
                    if f_r < 0.0:
                        hi = lo - 1
                    continue
                bound = fx * (-f_r / f_x) + cx
                if f_x > 0.0:
                    if bound - 1e-3 > lo:
                        lo = int(np.ceil(bound - 1e-3)) if bound - 1e-3 <= hi else hi + 1
                elif bound + 1e-3 < hi:
                    hi = int(np.floor(bound + 1e-3)) if bound + 1e-3 >= lo else lo - 1
            rn = ny * yv + nz
            row = v * width
            for u in range(lo, hi + 1):
                xu = xs[u]
                if e0x * xu + r0 < 0.0 or e1x * xu + r1 < 0.0 or e2x * xu + r2 < 0.0:
                    continue
                den = nx * xu + rn
                if den == 0.0:
                    continue
                t = na / den
                if t >= near and t < zbuf[row + u]:
                    zbuf[row + u] = t
                    ids[row + u] = k
