"""The compiled render steps (rays, hit points, texture coordinates, shading) give the same images.

The reference is tests/reference_render.py (the numpy formulation). Same generator
state in, bit-identical depth and colour out, on views that hit everything and
views that see past the scene's edge.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_render import ReferenceDepthCamera
from reference_render import solid_texture as reference_texture

from evland3d.sim.depth_camera import DepthCamera, NoiseModel, look_down_pose, solid_texture
from evland3d.sim.scenes import build_scene
from evland3d.types import CameraIntrinsics

K = CameraIntrinsics(212, 120, 106.0, 106.0, 106.0, 60.0)  # D435 848x480 / 4: same field of view


@pytest.mark.parametrize("scene_name", ["warehouse", "rubble"])
def test_frames_identical(scene_name):
    scene = build_scene(scene_name, seed=2)
    new, ref = DepthCamera(K, NoiseModel()), ReferenceDepthCamera(K, NoiseModel())
    poses = [
        look_down_pose(0.3, 0.2, 3.0),
        look_down_pose(6.5, -6.0, 5.0, 0.7),  # 2nd: past the edge
        look_down_pose(-1.0, 2.0, 1.2, -2.0),
    ]
    for k, T in enumerate(poses):
        for with_color in (True, False):
            a = new.render(scene, T, np.random.default_rng(k), with_color=with_color)
            b = ref.render(scene, T, np.random.default_rng(k), with_color=with_color)
            np.testing.assert_array_equal(a.depth_m, b.depth_m)
            np.testing.assert_array_equal(a.T_world_cam_true, b.T_world_cam_true)
            if with_color:
                np.testing.assert_array_equal(a.color, b.color)
            else:
                assert a.color is None and b.color is None
    assert np.mean(new.render(scene, poses[1], np.random.default_rng(0)).depth_m == 0) > 0.3


def test_texture_identical_at_far_and_negative_coordinates():
    """Texture coordinates wrap the same way as numpy's mod, far from the origin and below zero."""
    rng = np.random.default_rng(4)
    pts = np.concatenate(
        [
            rng.uniform(-500.0, 500.0, (3000, 3)),
            rng.uniform(-0.05, 0.05, (3000, 3)),
            np.array([[0.0, 0.0, 0.0], [-20.48, 20.48, -40.96]]),
        ]
    ).astype(np.float32)
    nrm = rng.normal(size=(len(pts), 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[:4] = [[0.0, 0.0, 0.35], [0.0, 0.0, -0.35], [0.6, -0.6, 0.2], [-0.6, 0.6, 0.2]]  # on the plane-choice ties
    for normals in (None, nrm):
        np.testing.assert_array_equal(solid_texture(pts, normals), reference_texture(pts, normals))
    assert solid_texture(pts[:0]).shape == (0, 3)


@pytest.mark.parametrize(
    "noise",
    [
        NoiseModel.none(),
        NoiseModel(range_sigma_per_m2=0.0),
        NoiseModel(dropout_prob=0.0, edge_dropout_prob=0.0),
        NoiseModel(flying_pixel_prob=0.0, min_range_m=3.5, max_range_m=5.0),
    ],
)
def test_depth_identical_for_each_noise_component(noise):
    scene = build_scene("crates", seed=1)
    T = look_down_pose(0.5, -0.5, 4.0, 0.3)
    a = DepthCamera(K, noise).render(scene, T, np.random.default_rng(3), with_color=False)
    b = ReferenceDepthCamera(K, noise).render(scene, T, np.random.default_rng(3), with_color=False)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
