"""Reference colour/depth rendering: the plain numpy formulation the compiled render steps must reproduce.

Used by tests/test_render_equivalence.py and scripts/bench_sim.py (the speed ratio).
Not used by the package.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from evland3d.sim import depth_camera as dc


def solid_texture(points, normals=None):
    """(N, 3) uint8 RGB of the procedural texture (fancy-indexed plane coordinates, np.mod)."""
    pts = np.asarray(points, dtype=np.float32)
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    tex = dc._texture()
    if normals is None:
        axis = np.full(n, 2)
    else:
        nrm = np.asarray(normals, dtype=np.float32)
        axis = np.where(np.abs(nrm[:, 0]) > np.abs(nrm[:, 1]), 0, 1)
        axis[np.abs(nrm[:, 2]) >= dc._HORIZONTAL_NZ] = 2
    rows_i = np.arange(n)
    map_a = pts[rows_i, dc._PLANE_A[axis]] + dc._PLANE_OFFSET[axis]
    map_b = pts[rows_i, dc._PLANE_B[axis]] + dc._PLANE_OFFSET[axis]
    cols = 1024
    rows = -(-n // cols)
    map_a = np.pad(map_a, (0, rows * cols - n))
    map_b = np.pad(map_b, (0, rows * cols - n))
    scale = np.float32(1.0 / dc._TEXEL_M)
    period = np.float32(dc._TEX_SIZE)
    map_a = np.mod(map_a * scale, period).reshape(rows, cols)
    map_b = np.mod(map_b * scale, period).reshape(rows, cols)
    rgb = cv2.remap(tex, map_a, map_b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1, 3)[:n]
    if normals is None:
        return rgb
    shade = 0.45 + 0.55 * np.abs(nrm @ dc._LIGHT_DIR.astype(np.float32))
    return (rgb * shade[:, None]).astype(np.uint8)


def discontinuities(depth, valid, threshold_m):
    """:func:`evland3d.sim.depth_camera._discontinuities` as OpenCV morphology with a cross kernel."""
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    d = depth.astype(np.float32, copy=False)
    far = cv2.dilate(d, cross, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)  # no-return (0) never wins
    near = cv2.erode(
        np.where(valid, d, np.float32(np.inf)), cross, borderType=cv2.BORDER_CONSTANT, borderValue=float("inf")
    )
    near = np.where(valid, near, d)
    far = np.where(valid, far, d)
    step_edge = valid & (((far - d) > threshold_m) | ((d - near) > threshold_m))
    any_void = cv2.erode(valid.view(np.uint8), cross, borderType=cv2.BORDER_CONSTANT, borderValue=1) == 0
    void_edge = valid & any_void
    return step_edge, void_edge, near, far


class ReferenceDepthCamera(dc.DepthCamera):
    """DepthCamera whose rays, hit points, texture and noise are numpy array expressions."""

    def render(self, scene, T_world_cam, rng=None, with_color=True):
        if rng is None:
            rng = np.random.default_rng()
        K = self.intrinsics
        H, W = K.height, K.width
        T_true = self._jitter(T_world_cam, rng)
        R = T_true[:3, :3]
        origin = T_true[:3, 3]
        dirs = self._dirs_cam @ R.T.astype(np.float32)
        rays = np.empty((H * W, 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        ans = self.raycasting_scene(scene).cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        normals = ans["primitive_normals"].numpy()
        if not with_color:
            color = None
        elif hit.all():
            pts = rays[:, :3] + t_hit[:, None] * dirs
            color = solid_texture(pts, normals)
        else:
            color = np.empty((H * W, 3), dtype=np.uint8)
            color[:] = dc._BACKGROUND_RGB
            pts = rays[hit, :3] + t_hit[hit, None] * dirs[hit]
            color[hit] = solid_texture(pts, normals[hit])
        depth = np.where(hit, t_hit, np.float32(0.0)).reshape(H, W)
        depth = self._apply_noise(depth, rng)
        return dc.RenderedFrame(
            depth_m=depth, color=None if color is None else color.reshape(H, W, 3), T_world_cam_true=T_true
        )

    def _apply_noise(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Edge artefacts, range noise, dropouts, range gating on (H, W) depth (0 = none)."""
        nm = self.noise
        out = depth.copy()
        valid = depth > 0
        if nm.edge_dropout_prob > 0 or nm.flying_pixel_prob > 0:
            step_edge, void_edge, near, far = discontinuities(depth, valid, nm.edge_threshold_m)
            edge = step_edge | void_edge
            n_edge = int(edge.sum())
            if n_edge:
                u = rng.random(n_edge)
                frac = rng.random(n_edge).astype(np.float32)
                drop = u < nm.edge_dropout_prob
                fly = (~drop) & (u < nm.edge_dropout_prob + nm.flying_pixel_prob) & step_edge[edge]
                vals = out[edge]
                vals[fly] = near[edge][fly] + frac[fly] * (far[edge][fly] - near[edge][fly])
                vals[drop] = 0.0
                out[edge] = vals
        valid = out > 0
        if nm.range_sigma_per_m2 > 0:
            z = out[valid]
            out[valid] = z + rng.standard_normal(z.shape[0], dtype=np.float32) * (
                np.float32(nm.range_sigma_per_m2) * z * z
            )
        if nm.dropout_prob > 0:
            out[rng.random(out.shape, dtype=np.float32) < nm.dropout_prob] = 0.0
        out[(out < nm.min_range_m) | (out > nm.max_range_m)] = 0.0
        out[~np.isfinite(out)] = 0.0
        return out
