"""The rasterising renderer gives the depth images of Open3D ray casting, on every built-in scene.

Same pose, no noise: per pixel the same hit or miss, the same depth within 1e-5 relative
(0.05 mm at 5 m), the same depth edges and holes (the masks the noise model draws its
edge dropouts and flying pixels on), the same colour but at triangle edges. Grazing rays
(a pixel centre on a silhouette edge, within float32 of it) may fall either way: at most
two per image.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evland3d.sim.depth_camera import D435_848, DepthCamera, NoiseModel, _discontinuities, look_down_pose
from evland3d.sim.raster import mesh_arrays, rasterise_depth
from evland3d.sim.scenes import SCENE_BUILDERS, build_scene
from evland3d.types import CameraIntrinsics

K = CameraIntrinsics(212, 120, 106.0, 106.0, 106.0, 60.0)  # D435 848x480 / 4: the same field of view
GRAZING_PX = 2


def _pose(x, y, z, yaw, tilt_x_deg, tilt_y_deg):
    T = look_down_pose(x, y, z, yaw)
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("xy", [tilt_x_deg, tilt_y_deg], degrees=True).as_matrix()
    return T


POSES = [
    _pose(0.0, 0.0, 4.15, 0.0, 0, 0),  # the search altitude, nadir
    _pose(1.3, -2.1, 2.0, 0.7, 8, 4),  # descending: the warehouse racks reach above the camera
    _pose(-2.0, 1.5, 0.8, 2.0, 15, -7),
    _pose(5.5, 5.0, 3.0, -1.0, 25, 12),  # past the scene's edge: rays that hit nothing
    _pose(0.2, -0.4, 0.5, 0.3, 60, 10),  # low and oblique: triangles behind the camera plane
]


def assert_same_images(a, b, grazing_px=GRAZING_PX):
    """Depth and colour of two renders (raycast a, raster b) of the same view agree."""
    da, db = a.depth_m, b.depth_m
    ha, hb = da > 0, db > 0
    assert np.count_nonzero(ha != hb) <= grazing_px
    both = ha & hb
    rel = np.abs(da[both] - db[both]) / da[both]
    assert np.count_nonzero(rel > 1e-5) <= grazing_px, np.sort(rel)[-5:]
    for mask_a, mask_b in zip(_discontinuities(da, ha, 0.08)[:2], _discontinuities(db, hb, 0.08)[:2], strict=True):
        assert np.count_nonzero(mask_a != mask_b) <= 2 * grazing_px
    same_colour = np.all(a.color == b.color, axis=-1)
    assert same_colour.mean() >= 0.99  # the rest: pixels on a shared edge shaded by the other triangle


@pytest.mark.parametrize("scene_name", sorted(SCENE_BUILDERS))
def test_raster_matches_raycast_on_every_scene(scene_name):
    scene = build_scene(scene_name, seed=1)
    raycast = DepthCamera(K, NoiseModel.none(), renderer="raycast")
    raster = DepthCamera(K, NoiseModel.none(), renderer="raster")
    for T in POSES:
        assert_same_images(raycast.render(scene, T), raster.render(scene, T))


def test_raster_matches_raycast_at_848x480_with_noise():
    """The flights' camera, with the noise model: the same generator state gives the same frame."""
    scene = build_scene("warehouse", seed=0)
    raycast = DepthCamera(D435_848, NoiseModel(), renderer="raycast")
    raster = DepthCamera(D435_848, NoiseModel(), renderer="raster")
    for k, T in enumerate(POSES[:3]):
        a = raycast.render(scene, T, np.random.default_rng(k))
        b = raster.render(scene, T, np.random.default_rng(k))
        np.testing.assert_array_equal(a.T_world_cam_true, b.T_world_cam_true)
        assert_same_images(a, b)  # the same draws on the same pixels: the depths still agree to 1e-5


def test_raster_is_deterministic_and_leaves_no_crack():
    """A closed floor of shared-edge triangles seen from anywhere: every pixel a hit, every time."""
    scene = build_scene("rough_field", seed=3)
    cam = DepthCamera(K, NoiseModel(), renderer="raster")
    T = _pose(0.37, -0.21, 1.7, 0.4, 3, -2)
    a = cam.render(scene, T, np.random.default_rng(5))
    b = cam.render(scene, T, np.random.default_rng(5))
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.color, b.color)
    verts, tris, _ = mesh_arrays(scene.mesh.vertices, scene.mesh.triangles)
    for T in POSES[:3]:
        depth, ids = rasterise_depth(verts, tris, T, K.fx, K.fy, K.cx, K.cy, K.width, K.height)
        assert np.all(depth > 0) and np.all(ids >= 0)


def test_triangle_behind_and_in_front_of_the_camera():
    """A wall through the camera plane is drawn where it is in front, never mirrored from behind."""
    verts = np.array([[-1.0, 1.0, -5.0], [1.0, 1.0, -5.0], [0.0, 1.0, 5.0]])  # the plane y = 1, z from -5 to 5
    T = np.eye(4)  # camera at the origin looking along +z, image y down: the wall fills the lower image
    depth, ids = rasterise_depth(
        *mesh_arrays(verts, [[0, 1, 2]])[:2], T, K.fx, K.fy, K.cx, K.cy, K.width, K.height
    )  # fmt: skip
    depth = depth.reshape(K.height, K.width)
    rows = np.nonzero((depth > 0).any(axis=1))[0]
    assert rows.min() > K.cy  # only below the horizon (y > 0 in the camera frame)
    v, u = rows.max(), int(K.cx)
    expected = 1.0 / ((v - K.cy) / K.fy)  # y = 1 on the ray (0, (v - cy) / fy, 1) at z = fy / (v - cy)
    assert depth[v, u] == pytest.approx(expected, rel=1e-6)
    assert not (depth[: int(K.cy)] > 0).any()


def test_unknown_renderer_is_refused():
    with pytest.raises(ValueError, match="renderer"):
        DepthCamera(K, renderer="opengl")
