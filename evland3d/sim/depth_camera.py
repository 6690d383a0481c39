"""Depth + colour camera, one ray per pixel, with a RealSense-like noise model.

Each pixel's ray is answered by the scene mesh's z-buffer rasteriser
(:mod:`evland3d.sim.raster`, ``renderer="raster"``) or by Open3D ray casting
(``"raycast"``); see :data:`RENDERERS`.

Frames (see docs/design.md): world W is +z up, metres; the camera frame C is
optical (x right, y down, z forward). ``T_world_cam`` (4, 4) maps camera
coordinates to world coordinates.

Pixel convention: pixel (u, v) (column, row, integers from 0) looks along
camera direction ((u - cx) / fx, (v - cy) / fy, 1), the same convention as
back-projection ``x = (u - cx) z / fx`` in Open3D's ``create_from_depth_image``
and in the readers, so a rendered depth image back-projects onto the surface
exactly.
"""

from __future__ import annotations

import logging
import math
import weakref
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from evland3d.config import SIM_RENDERERS
from evland3d.jit import kernel
from evland3d.sim.raster import hit_surface, mesh_arrays, rasterise_depth
from evland3d.sim.scenes import Scene
from evland3d.types import CameraIntrinsics

logger = logging.getLogger(__name__)

D435_640 = CameraIntrinsics(640, 480, 390.0, 390.0, 320.0, 240.0)
"""Intel RealSense D435 depth stream at 640x480 (approximate intrinsics, pixels)."""
D435_848 = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
"""Intel RealSense D435 depth stream at 848x480 (approximate intrinsics, pixels)."""

_LIGHT_DIR = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])  # world frame, towards the light
_BACKGROUND_RGB = np.array([18, 18, 22], dtype=np.uint8)  # pixels whose ray hits nothing


@dataclass
class NoiseModel:
    """Sensor imperfections applied by :meth:`DepthCamera.render`.

    range_sigma_per_m2: depth error std = k * Z^2 (metres, Z in metres);
                        0.0015 is realistic for a D435 at 848x480.
    dropout_prob:       probability that any pixel is missing (depth 0).
    edge_threshold_m:   a pixel is at a depth discontinuity when a 4-neighbour's
                        depth differs by more than this (metres); a pixel next
                        to a no-return pixel is also an edge pixel.
    edge_dropout_prob:  probability that an edge pixel is missing.
    flying_pixel_prob:  probability that an edge pixel becomes a "flying
                        pixel" instead (exclusive with dropout; the two add up
                        to at most 1): depth drawn uniformly between the
                        nearest and farthest depth of its 4-neighbourhood,
                        along the same ray. Only at discontinuities between
                        two surfaces (not next to a no-return pixel).
    min_range_m, max_range_m: returns outside [min, max] (after noise) are
                        missing (depth 0).
    attitude_jitter_deg: std (per axis, degrees) of a random rotation of the
                        camera attitude, about the camera centre, drawn per
                        frame; the rendered (true) pose contains it, the
                        reported pose does not.
    """

    range_sigma_per_m2: float = 0.0015
    dropout_prob: float = 0.01
    edge_threshold_m: float = 0.08
    edge_dropout_prob: float = 0.3
    flying_pixel_prob: float = 0.3
    min_range_m: float = 0.2
    max_range_m: float = 10.0
    attitude_jitter_deg: float = 0.3

    @classmethod
    def none(cls) -> NoiseModel:
        """A perfect sensor: no noise, no dropouts, no jitter, unlimited range."""
        return cls(
            range_sigma_per_m2=0.0,
            dropout_prob=0.0,
            edge_threshold_m=math.inf,
            edge_dropout_prob=0.0,
            flying_pixel_prob=0.0,
            min_range_m=0.0,
            max_range_m=math.inf,
            attitude_jitter_deg=0.0,
        )


@dataclass
class RenderedFrame:
    """One rendered view.

    depth_m:          (H, W) float32, metres along the optical axis (camera z,
                      not ray length); 0 = no return.
    color:            (H, W, 3) uint8 RGB, procedural solid texture of the hit
                      point with Lambert shading (view independent).
    T_world_cam_true: (4, 4) float64, the jittered camera-to-world pose that
                      was actually rendered.
    """

    depth_m: np.ndarray
    color: np.ndarray
    T_world_cam_true: np.ndarray


#: longest smear :func:`motion_blur` draws (pixels): its kernel is n x n, so its cost grows with the square
#: of the length (a 1000 s exposure took minutes per frame, uninterruptible); an image smeared over 256 px
#: holds no texture a tracker could use (ORB's patch is 31 px), so a longer smear looks the same
MAX_BLUR_PX = 256.0


def motion_blur(image: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """Linear motion blur of an (H, W, 3) uint8 image over ``shift_px`` (2,) pixels (u, v).

    The image-plane displacement during one exposure: a box kernel along it,
    so a point smears into a line of that length (at most :data:`MAX_BLUR_PX`,
    same direction). Under half a pixel: unchanged.
    """
    shift = np.asarray(shift_px, float)
    length = float(np.hypot(*shift))
    if not np.isfinite(length) or length < 0.5:
        return image
    if length > MAX_BLUR_PX:
        shift, length = shift * (MAX_BLUR_PX / length), MAX_BLUR_PX
    n = int(np.ceil(length)) | 1  # odd kernel side
    kernel = np.zeros((n, n), np.float32)
    c = n // 2
    for t in np.linspace(-0.5, 0.5, 2 * n + 1):
        kernel[int(round(c + t * shift[1])), int(round(c + t * shift[0]))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def look_down_pose(x: float, y: float, z: float, yaw_rad: float = 0.0) -> np.ndarray:
    """(4, 4) float64 T_world_cam of a camera at (x, y, z) looking straight down.

    At yaw 0 image x (camera +x) points to world +x, camera +y to world -y and
    camera +z (optical axis) to world -z; ``yaw_rad`` rotates the camera about
    world +z (counter-clockwise seen from above).
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r0 = np.diag([1.0, -1.0, -1.0])  # columns: camera x, y, z axes in world
    T = np.eye(4)
    T[:3, :3] = rz @ r0
    T[:3, 3] = (x, y, z)
    return T


# ---------------------------------------------------------------------------
# procedural texture


_TEX_SIZE = 2048  # texels per side, a power of two; the texture tiles seamlessly every _TEX_SIZE * _TEXEL_M
_TEXEL_M = 0.01
# (cell size in texels, weight) of the value-noise octaves; the finest, 4 cm,
# gives ORB corners from about 0.5 m to 8 m range.
_OCTAVES = ((64, 0.34), (32, 0.26), (16, 0.19), (8, 0.13), (4, 0.08))
_TINT_CELL = 256
# Per dominant normal axis (x, y, z): the two world axes spanning the
# projection plane, and an offset (metres) so that the planes' patterns differ.
_PLANE_A = np.array([1, 0, 0])
_PLANE_B = np.array([2, 2, 1])
_PLANE_OFFSET = np.array([3.7, 9.1, 0.0], dtype=np.float32)
_HORIZONTAL_NZ = 0.35  # faces with |n_z| above this (slope < ~70 deg) use the (x, y) plane
_texture_cache: list[np.ndarray] = []
_NO_AXIS = np.zeros(0, np.int8)


def _periodic_value_noise(rng: np.random.Generator, cell: int) -> np.ndarray:
    """(S, S) float32 value noise in [0, 1], cubic-interpolated lattice of ``cell`` texels, tiling."""
    n = _TEX_SIZE // cell
    pad = 3
    grid = np.pad(rng.random((n, n)).astype(np.float32), pad, mode="wrap")
    big = cv2.resize(grid, ((n + 2 * pad) * cell,) * 2, interpolation=cv2.INTER_CUBIC)
    return big[pad * cell : pad * cell + _TEX_SIZE, pad * cell : pad * cell + _TEX_SIZE]


def _texture() -> np.ndarray:
    """(S, S, 3) uint8 RGB tiling texture, built once (fixed seed) on first use."""
    if not _texture_cache:
        rng = np.random.default_rng(20240611)
        lum = sum(w * _periodic_value_noise(rng, c) for c, w in _OCTAVES)
        lum = 0.5 + 0.5 * np.tanh(7.0 * (lum - 0.5))  # stretch contrast
        tint = _periodic_value_noise(rng, _TINT_CELL)
        gain = 255.0 * (0.08 + 0.92 * lum)
        rgb = np.stack([gain * (0.55 + 0.35 * tint), gain * (0.60 + 0.10 * tint), gain * (0.75 - 0.35 * tint)], -1)
        _texture_cache.append(np.clip(rgb, 0, 255).astype(np.uint8))
    return _texture_cache[0]


def solid_texture(points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) uint8 RGB of a procedural texture at (N, 3) world points (metres).

    The colour is a function of the 3-D hit point and its surface normal
    only, so it is identical from every view: a tiling multi-octave
    value-noise image (1 cm texels, high contrast, trackable) is projected
    onto the surface along one world axis chosen by the normal (tri-planar:
    faces with |n_z| >= 0.35 use (x, y), steeper faces facing mostly +-x use
    (y, z), the others (x, z)); Lambert shading from a fixed light makes faces of different
    orientation differ in brightness. ``normals`` (N, 3), world frame; None
    = all faces horizontal, no shading.
    """
    if normals is None:
        return textured(points, None, None)
    return textured(points, *surface_look(normals))


def surface_look(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`solid_texture` takes from (N, 3) world unit normals: the texture plane of each
    ((N,) int8: 0 = (y, z), 1 = (x, z), 2 = (x, y)) and its Lambert shade ((N,) float32)."""
    nrm = np.asarray(normals, dtype=np.float32)
    axis = np.empty(len(nrm), np.int8)
    _plane_axis(nrm, np.float32(_HORIZONTAL_NZ), axis)
    shade = 0.45 + 0.55 * np.abs(nrm @ _LIGHT_DIR.astype(np.float32))
    return axis, shade


def textured(points: np.ndarray, axis: np.ndarray | None, shade: np.ndarray | None) -> np.ndarray:
    """(N, 3) uint8 RGB of :func:`solid_texture` from (N, 3) world points and their
    :func:`surface_look` (None, None: all on the (x, y) plane, unshaded)."""
    pts = np.asarray(points, dtype=np.float32)
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    tex = _texture()
    # texture-plane coordinates (texels, wrapped into the tile) of every point, by its plane;
    # cv2.remap wants a 2-D map with sides < 32767: rows of 1024, zero-padded
    cols = 1024
    rows = -(-n // cols)
    map_a = np.empty((rows, cols), np.float32)
    map_b = np.empty((rows, cols), np.float32)
    _texture_coords(
        pts,
        _NO_AXIS if axis is None else axis,
        axis is not None,
        _PLANE_A,
        _PLANE_B,
        _PLANE_OFFSET,
        np.float32(1.0 / _TEXEL_M),
        np.float32(_TEX_SIZE),
        map_a.reshape(-1),
        map_b.reshape(-1),
    )
    rgb = cv2.remap(tex, map_a, map_b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1, 3)[:n]
    if shade is not None:
        _shade_in_place(rgb, shade)
    return rgb


@kernel
def _plane_axis(nrm, horizontal_nz, axis):  # pragma: no cover - compiled
    """axis (N,) int8: 2 where |n_z| >= horizontal_nz, else 0 where |n_x| > |n_y|, else 1 (NaN: not horizontal)."""
    for i in range(nrm.shape[0]):
        k = 2
        if not abs(nrm[i, 2]) >= horizontal_nz:  # as numpy: NaN is not horizontal
            k = 0 if abs(nrm[i, 0]) > abs(nrm[i, 1]) else 1
        axis[i] = k


@kernel
def _texture_coords(
    pts, axis, with_axis, plane_a, plane_b, offset, scale, period, map_a, map_b
):  # pragma: no cover - compiled
    """Texel coordinates of (N, 3) float32 points on their projection planes, into the first N
    entries of ``map_a`` / ``map_b`` (the rest set to 0).

    The plane ``axis[i]`` (see :func:`surface_look`; all (x, y) without ``with_axis``), then
    ((p[a] + offset) * scale) mod period, float32 throughout. ``period`` is a
    power of two, so x - floor(x / period) * period rounds once, exactly as numpy's mod
    (fmod, then + period below zero) does.
    """
    n = pts.shape[0]
    for i in range(n):
        k = axis[i] if with_axis else 2
        a = (pts[i, plane_a[k]] + offset[k]) * scale
        b = (pts[i, plane_b[k]] + offset[k]) * scale
        map_a[i] = a - np.floor(a / period) * period
        map_b[i] = b - np.floor(b / period) * period
    for i in range(n, map_a.shape[0]):
        map_a[i] = 0.0
        map_b[i] = 0.0


@kernel
def _shade_in_place(rgb, shade):  # pragma: no cover - compiled
    """rgb (N, 3) uint8 *= shade (N,) float32, truncated, as ``(rgb * shade[:, None]).astype(uint8)``."""
    for i in range(rgb.shape[0]):
        for c in range(3):
            rgb[i, c] = np.uint8(np.float32(rgb[i, c]) * shade[i])


@kernel
def _fill_rays(origin, dirs, rays):  # pragma: no cover - compiled
    """rays (N, 6) float32 = (origin, dirs[i]) per row."""
    for i in range(dirs.shape[0]):
        rays[i, 0] = origin[0]
        rays[i, 1] = origin[1]
        rays[i, 2] = origin[2]
        rays[i, 3] = dirs[i, 0]
        rays[i, 4] = dirs[i, 1]
        rays[i, 5] = dirs[i, 2]


@kernel
def _hit_points(origin, dirs, t_hit, hit, out):  # pragma: no cover - compiled
    """out (M, 3) float32 = origin + t_hit[i] * dirs[i] for the rays with hit[i], in ray order."""
    n = 0
    for i in range(dirs.shape[0]):
        if hit[i]:
            t = t_hit[i]
            out[n, 0] = origin[0] + t * dirs[i, 0]
            out[n, 1] = origin[1] + t * dirs[i, 1]
            out[n, 2] = origin[2] + t * dirs[i, 2]
            n += 1


# ---------------------------------------------------------------------------
# camera


RENDERERS = SIM_RENDERERS
"""How :class:`DepthCamera` finds each pixel's nearest surface: ``raster`` (z-buffer of the
mesh, :mod:`evland3d.sim.raster`) or ``raycast`` (Open3D ``RaycastingScene``, Embree)."""


class DepthCamera:
    """A pinhole depth + colour camera: one ray per pixel, nearest surface of a scene's mesh.

    intrinsics: the image model (pixels).
    noise:      sensor imperfections, :class:`NoiseModel` (``NoiseModel()``
                defaults when None).
    renderer:   one of :data:`RENDERERS`. ``raycast`` builds one
                ``open3d.t.geometry.RaycastingScene`` per scene on first use;
                ``raster`` rasterises the mesh (the same rays answered per
                pixel, see :mod:`evland3d.sim.raster` for the agreement).
                Either keeps its per-scene data for later frames of the same
                scene object.
    """

    def __init__(self, intrinsics: CameraIntrinsics, noise: NoiseModel | None = None, renderer: str = "raycast"):
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}, got {renderer!r}")
        self.intrinsics = intrinsics
        self.noise = noise if noise is not None else NoiseModel()
        self.renderer = renderer
        W, H = intrinsics.width, intrinsics.height
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        # (H*W, 3) camera-frame ray directions with z = 1, so t_hit is depth z.
        self._dirs_cam = (
            np.stack(
                [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], axis=-1
            )
            .reshape(-1, 3)
            .astype(np.float32)
        )
        self._scenes: dict[int, tuple[weakref.ref, o3d.t.geometry.RaycastingScene]] = {}
        self._meshes: dict[int, tuple[weakref.ref, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}

    def raycasting_scene(self, scene: Scene) -> o3d.t.geometry.RaycastingScene:
        """The (cached) ray-casting scene of ``scene``'s mesh."""
        key = id(scene)
        cached = self._scenes.get(key)
        if cached is not None and cached[0]() is scene:
            return cached[1]
        rcs = o3d.t.geometry.RaycastingScene()
        verts = o3d.core.Tensor(np.asarray(scene.mesh.vertices, dtype=np.float32))
        tris = o3d.core.Tensor(np.asarray(scene.mesh.triangles, dtype=np.uint32))
        rcs.add_triangles(verts, tris)
        self._scenes = {k: v for k, v in self._scenes.items() if v[0]() is not None}
        self._scenes[key] = (weakref.ref(scene), rcs)
        logger.debug("built ray-casting scene for %s (%d triangles)", scene.name, len(scene.mesh.triangles))
        return rcs

    def raster_mesh(self, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Cached) ``scene``'s mesh for the rasteriser: :func:`evland3d.sim.raster.mesh_arrays`'
        vertices and triangles, and each triangle's :func:`surface_look` (texture plane, shade)."""
        key = id(scene)
        cached = self._meshes.get(key)
        if cached is not None and cached[0]() is scene:
            return cached[1]
        verts, tris, normals = mesh_arrays(scene.mesh.vertices, scene.mesh.triangles)
        arrays = (verts, tris, *surface_look(normals))
        self._meshes = {k: v for k, v in self._meshes.items() if v[0]() is not None}
        self._meshes[key] = (weakref.ref(scene), arrays)
        return arrays

    def _jitter(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        T = np.array(T_world_cam, dtype=np.float64, copy=True)
        sigma = math.radians(self.noise.attitude_jitter_deg)
        if sigma > 0.0:
            rot = Rotation.from_rotvec(rng.normal(0.0, sigma, size=3)).as_matrix()
            T[:3, :3] = T[:3, :3] @ rot  # rotation about the camera centre, in the camera frame
        return T

    def nearest_hits(
        self, scene: Scene, T_world_cam: np.ndarray, with_surface: bool
    ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
        """Every pixel's ray from the (true) pose ``T_world_cam`` against ``scene``, by :attr:`renderer`.

        Returns (depth (H*W,) float32 row-major, the camera z of the nearest hit, 0 where the
        ray hits nothing; hit (H*W,) bool; and, with ``with_surface`` (else None), for the M
        pixels with a hit in pixel order: the world hit points (M, 3) float32 and the hit
        surfaces' :func:`surface_look` (texture plane (M,) int8, shade (M,) float32)).
        """
        K = self.intrinsics
        if self.renderer == "raster":
            verts, tris, tri_axis, tri_shade = self.raster_mesh(scene)
            depth, ids = rasterise_depth(verts, tris, T_world_cam, K.fx, K.fy, K.cx, K.cy, K.width, K.height)
            hit = ids >= 0
            if not with_surface:
                return depth, hit, None
            n_hit = int(np.count_nonzero(hit))
            pts = np.empty((n_hit, 3), np.float32)
            axis, shade = np.empty(n_hit, np.int8), np.empty(n_hit, np.float32)
            hit_surface(T_world_cam, K, depth, ids, tri_axis, tri_shade, pts, axis, shade)
            return depth, hit, (pts, axis, shade)
        dirs = self._dirs_cam @ T_world_cam[:3, :3].T.astype(np.float32)  # (H*W, 3) world, camera z = 1
        origin32 = T_world_cam[:3, 3].astype(np.float32)
        rays = np.empty((K.height * K.width, 6), dtype=np.float32)
        _fill_rays(origin32, dirs, rays)
        ans = self.raycasting_scene(scene).cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()  # inf = miss
        hit = np.isfinite(t_hit)
        depth = np.where(hit, t_hit, np.float32(0.0))
        if not with_surface:
            return depth, hit, None
        n_hit = int(np.count_nonzero(hit))
        pts = np.empty((n_hit, 3), np.float32)
        _hit_points(origin32, dirs, t_hit, hit, pts)
        normals = ans["primitive_normals"].numpy()
        return depth, hit, (pts, *surface_look(normals if n_hit == len(t_hit) else normals[hit]))

    def render(
        self, scene: Scene, T_world_cam: np.ndarray, rng: np.random.Generator | None = None, with_color: bool = True
    ) -> RenderedFrame:
        """Render ``scene`` from the reported pose ``T_world_cam`` ((4, 4), camera -> world).

        with_color: False skips the texture lookup (``color`` is None); the depth
             and the noise drawn from ``rng`` are the same either way.
        rng: the source of all noise (same generator state -> same frame);
             None uses a fresh unseeded generator.
        Returns a :class:`RenderedFrame`; its ``T_world_cam_true`` is the pose
        with the attitude jitter applied, which is what was rendered.
        """
        if rng is None:
            rng = np.random.default_rng()
        K = self.intrinsics
        H, W = K.height, K.width
        if np.shape(T_world_cam) != (4, 4):
            raise ValueError(f"T_world_cam must be (4, 4), got {np.shape(T_world_cam)}")
        T_true = self._jitter(T_world_cam, rng)
        depth, hit, surface = self.nearest_hits(scene, T_true, with_surface=with_color)

        if surface is None:
            color = None
        elif len(surface[0]) == H * W:
            color = textured(*surface)
        else:
            color = np.empty((H * W, 3), dtype=np.uint8)
            color[:] = _BACKGROUND_RGB
            color[hit] = textured(*surface)

        depth = self._apply_noise(depth.reshape(H, W), rng)
        return RenderedFrame(
            depth_m=depth, color=None if color is None else color.reshape(H, W, 3), T_world_cam_true=T_true
        )

    def _apply_noise(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Edge artefacts, range noise, dropouts, range gating on (H, W) depth (0 = none).

        The random draws, in this order: per edge pixel a uniform (drop / fly) and a
        fraction (float32); per valid pixel after that a standard normal (float32); per
        pixel a uniform (float32) for the dropouts. Each pixel's arithmetic is float32.
        """
        nm = self.noise
        out = depth.copy()
        valid = depth > 0
        if nm.edge_dropout_prob > 0 or nm.flying_pixel_prob > 0:
            step_edge, void_edge, near, far = _discontinuities(depth, valid, nm.edge_threshold_m)
            edge = step_edge | void_edge
            n_edge = int(np.count_nonzero(edge))
            if n_edge:
                u = rng.random(n_edge)
                frac = rng.random(n_edge).astype(np.float32)
                _edge_artefacts(
                    out.reshape(-1),
                    edge.reshape(-1),
                    step_edge.reshape(-1),
                    near.reshape(-1),
                    far.reshape(-1),
                    u,
                    frac,
                    float(nm.edge_dropout_prob),
                    float(nm.edge_dropout_prob + nm.flying_pixel_prob),
                )
        flat = out.reshape(-1)
        if nm.range_sigma_per_m2 > 0:
            normal = rng.standard_normal(int(np.count_nonzero(flat > 0)), dtype=np.float32)
        else:
            normal = np.zeros(0, np.float32)
        if nm.dropout_prob > 0:
            drop_u = rng.random(out.shape, dtype=np.float32).reshape(-1)
        else:
            drop_u = np.ones(0, np.float32)
        _range_noise_and_gating(
            flat,
            nm.range_sigma_per_m2 > 0,
            normal,
            np.float32(nm.range_sigma_per_m2),
            nm.dropout_prob > 0,
            drop_u,
            np.float32(nm.dropout_prob),
            np.float32(nm.min_range_m),
            np.float32(nm.max_range_m),
        )
        return out


@kernel
def _edge_artefacts(out, edge, step_edge, near, far, u, frac, p_drop, p_drop_or_fly):  # pragma: no cover
    """The j-th edge pixel (row-major) is dropped if u[j] < p_drop, else becomes a flying pixel
    near + frac[j] * (far - near) if u[j] < p_drop_or_fly and it is a step edge."""
    j = 0
    for i in range(out.shape[0]):
        if edge[i]:
            if u[j] < p_drop:
                out[i] = 0.0
            elif u[j] < p_drop_or_fly and step_edge[i]:
                out[i] = near[i] + frac[j] * (far[i] - near[i])
            j += 1


@kernel
def _range_noise_and_gating(out, noisy, normal, sigma_per_m2, dropouts, drop_u, p_drop, lo, hi):  # pragma: no cover
    """Per pixel: z += normal[j] * (k z z) on the j-th valid one; 0 if drop_u < p; 0 outside [lo, hi]
    or not finite."""
    j = 0
    for i in range(out.shape[0]):
        z = out[i]
        if noisy and z > 0:
            z = z + normal[j] * (sigma_per_m2 * z * z)
            j += 1
        if dropouts and drop_u[i] < p_drop:
            z = np.float32(0.0)  # a float32 literal: z stays float32 throughout
        if z < lo or z > hi or not np.isfinite(z):
            z = np.float32(0.0)
        out[i] = z


def _discontinuities(depth: np.ndarray, valid: np.ndarray, threshold_m: float):
    """Depth-discontinuity masks of an (H, W) depth image (0 = no return).

    Returns (step_edge, void_edge, near, far): valid pixels with a valid
    4-neighbour more than ``threshold_m`` away; valid pixels with a no-return
    4-neighbour (outside the image does not count); per pixel the min / max
    depth over itself and its valid 4-neighbours (metres, float32; a no-return
    pixel's own depth). One compiled pass, float32 arithmetic
    (tests/reference_render.py has the same as OpenCV morphology).
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    step_edge = np.empty(d.shape, np.bool_)
    void_edge = np.empty(d.shape, np.bool_)
    near = np.empty(d.shape, np.float32)
    far = np.empty(d.shape, np.float32)
    _edge_masks(d, np.ascontiguousarray(valid), np.float32(threshold_m), step_edge, void_edge, near, far)
    return step_edge, void_edge, near, far


@kernel
def _edge_masks(d, valid, threshold, step_edge, void_edge, near, far):  # pragma: no cover - compiled
    """See :func:`_discontinuities`; ``threshold`` float32, every difference float32."""
    h, w = d.shape
    for r in range(h):
        for c in range(w):
            z = d[r, c]
            if not valid[r, c]:
                step_edge[r, c] = False
                void_edge[r, c] = False
                near[r, c] = z
                far[r, c] = z
                continue
            lo = z
            hi = z
            void = False
            for k in range(4):
                rr = r + (-1 if k == 0 else (1 if k == 1 else 0))
                cc = c + (-1 if k == 2 else (1 if k == 3 else 0))
                if rr < 0 or rr >= h or cc < 0 or cc >= w:
                    continue
                if valid[rr, cc]:
                    n = d[rr, cc]
                    lo = min(lo, n)
                    hi = max(hi, n)
                else:
                    void = True
                    hi = max(hi, d[rr, cc])  # as a dilation of the depth: a no-return 0 never wins
            near[r, c] = lo
            far[r, c] = hi
            void_edge[r, c] = void
            step_edge[r, c] = (hi - z) > threshold or (z - lo) > threshold
