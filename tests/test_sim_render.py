"""Quick checks of the synthetic world: scenes, ray-cast depth camera, recordings."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel, look_down_pose
from evland3d.sim.recording import hover_poses, record_sequence
from evland3d.sim.scenes import Obstacle, Scene, flat_floor_with_boxes, floor_with_pit, ramp, rough_field
from evland3d.types import CameraIntrinsics

SMALL = CameraIntrinsics(160, 120, 97.5, 97.5, 80.0, 60.0)  # D435_640 / 4: same field of view


@pytest.fixture(scope="module")
def floor() -> Scene:
    return flat_floor_with_boxes(seed=0, n_boxes=0)


def _project(K: CameraIntrinsics, T_world_cam: np.ndarray, p_world) -> np.ndarray:
    """(u, v, z) of a world point in the image."""
    p = np.linalg.inv(T_world_cam) @ np.append(np.asarray(p_world, float), 1.0)
    return np.array([K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy, p[2]])


def test_flat_floor_depth_exact_without_noise(floor):
    frame = DepthCamera(D435_640, NoiseModel.none()).render(
        floor, look_down_pose(0.3, -0.2, 4.0), np.random.default_rng(0)
    )
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    np.testing.assert_allclose(frame.depth_m, 4.0, atol=1e-4)
    np.testing.assert_array_equal(frame.T_world_cam_true, look_down_pose(0.3, -0.2, 4.0))


def test_flat_floor_depth_within_noise(floor):
    frame = DepthCamera(D435_640, NoiseModel()).render(floor, look_down_pose(0, 0, 4.0), np.random.default_rng(1))
    d = frame.depth_m[frame.depth_m > 0]
    assert 0.97 < d.size / frame.depth_m.size < 1.0  # ~1 % dropouts
    sigma = 0.0015 * 4.0**2
    assert abs(np.median(d) - 4.0) < 0.01
    assert 0.7 * sigma < np.std(d) < 1.6 * sigma  # range noise plus the small attitude jitter
    assert not np.allclose(frame.T_world_cam_true, look_down_pose(0, 0, 4.0))


def test_pit_gives_no_returns_inside():
    scene = floor_with_pit(pit=(-1.0, -0.8, 1.2, 0.9))
    T = look_down_pose(0.1, 0.0, 4.0)
    frame = DepthCamera(SMALL, NoiseModel.none()).render(scene, T)
    x0, y0, x1, y1 = scene.regions["pit"]
    u0, v1, _ = _project(SMALL, T, (x0, y0, 0.0))  # image y grows towards world -y
    u1, v0, _ = _project(SMALL, T, (x1, y1, 0.0))
    u, v = np.meshgrid(np.arange(SMALL.width), np.arange(SMALL.height))
    inside = (u > u0 + 1) & (u < u1 - 1) & (v > v0 + 1) & (v < v1 - 1)
    outside = (u < u0 - 1) | (u > u1 + 1) | (v < v0 - 1) | (v > v1 + 1)
    assert inside.sum() > 500
    assert np.all(frame.depth_m[inside] == 0)
    np.testing.assert_allclose(frame.depth_m[outside], 4.0, atol=1e-4)  # no cracks around the hole


def test_look_down_pose_orientation():
    T = look_down_pose(0.0, 0.0, 3.0)
    u, v, z = _project(D435_640, T, (1.0, 0.5, 0.0))
    assert u > D435_640.cx and v < D435_640.cy and z == pytest.approx(3.0)
    Ty = look_down_pose(0.0, 0.0, 3.0, yaw_rad=np.pi / 2)
    np.testing.assert_allclose(Ty[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)  # image x -> world +y


def test_box_and_flat_top_heights():
    scene = rough_field(seed=3, flat_tops=[(0.0, 0.0, 0.8, 0.5)])
    assert scene.flat_tops == scene.obstacles and len(scene.obstacles) == 1
    n_terrain = (round(14.0 / 0.05) + 1) ** 2  # the heightfield's vertices come first
    terrain_z = np.asarray(scene.mesh.vertices)[:n_terrain, 2]
    assert np.abs(terrain_z).max() <= 0.12 and terrain_z.std() > 0.03
    frame = DepthCamera(SMALL, NoiseModel.none()).render(scene, look_down_pose(0.0, 0.0, 4.0))
    np.testing.assert_allclose(frame.depth_m[50:70, 70:90], 3.5, atol=1e-4)  # crate top, 0.5 m high
    slope = ramp(angle_deg=20.0)
    frame = DepthCamera(SMALL, NoiseModel.none()).render(slope, look_down_pose(1.0, 0.0, 4.0))
    assert frame.depth_m[60, 80] == pytest.approx(4.0 + np.tan(np.radians(20.0)), abs=1e-4)


def test_clearance():
    scene = Scene("t", o3d.geometry.TriangleMesh(), [Obstacle(0.0, 0.0, 1.0, 2.0, 0.5)], [], {})
    assert scene.clearance_m(0.5, 1.0) == 0.0
    assert scene.clearance_m(4.0, 6.0) == pytest.approx(5.0)  # (3, 4) from the corner (1, 2)
    assert scene.clearance_m(-0.25, 1.0) == pytest.approx(0.25)
    d = scene.clearance_m(np.array([0.5, 4.0]), np.array([1.0, 6.0]))
    np.testing.assert_allclose(d, [0.0, 5.0])
    boxes = flat_floor_with_boxes(seed=5, keep_clear=(-1.0, -1.0, 1.0, 1.0))
    assert len(boxes.obstacles) == 8 and boxes.clearance_m(0.0, 0.0) >= 1.0
    for ob in boxes.obstacles:
        cx, cy = ob.center
        assert boxes.clearance_m(cx, cy) == 0.0


def test_tum_round_trip(tmp_path, floor):
    cam = DepthCamera(SMALL, NoiseModel())
    poses = hover_poses(0.0, 0.0, 3.0, n=3, drift_m=0.2, seed=1)
    rendered = []
    out = record_sequence(
        floor,
        cam,
        poses,
        tmp_path / "tum",
        seed=7,
        write_accel=True,
        depth_hook=lambda i, d, T: rendered.append(d.copy()),
    )
    lines = [ln.split() for ln in (out / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    assert [float(ln[0]) for ln in lines] == pytest.approx([1000.0, 1000.1, 1000.2])
    cam_json = json.loads((out / "camera.json").read_text())
    scale = cam_json["depth_scale"]
    for (_ts, rel), depth in zip(lines, rendered):
        png = cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == depth.shape
        assert np.abs(png / scale - depth).max() <= 1.0 / scale
        assert (out / "rgb" / rel.split("/")[1]).exists()
    K = o3d.io.read_pinhole_camera_intrinsic(str(out / "camera.json")).intrinsic_matrix
    np.testing.assert_allclose(K, SMALL.matrix())
    gt = np.loadtxt(out / "groundtruth.txt")
    np.testing.assert_allclose(gt[:, 1:4], [T[:3, 3] for T in poses], atol=1e-9)
    acc = np.loadtxt(out / "accelerometer.txt")
    np.testing.assert_allclose(acc[:, 1:], [[0.0, 0.0, -9.81]] * 3, atol=0.1)  # camera z points down


def test_ply_clouds_match_depth(tmp_path, floor):
    cam = DepthCamera(SMALL, NoiseModel.none())
    out = record_sequence(floor, cam, hover_poses(0, 0, 2.0, n=2), tmp_path / "ply", seed=0, fmt="ply")
    assert sorted(p.name for p in out.glob("*.ply")) == ["000000.ply", "000001.ply"]
    pts = np.asarray(o3d.io.read_point_cloud(str(out / "000000.ply")).points)
    assert pts.shape == (SMALL.width * SMALL.height, 3)
    np.testing.assert_allclose(pts[:, 2], 2.0, atol=1e-9)
    assert np.loadtxt(out / "poses.txt").shape == (2, 8)


def test_determinism(floor):
    scene = flat_floor_with_boxes(seed=2)
    cam = DepthCamera(SMALL, NoiseModel())
    a = cam.render(scene, look_down_pose(0, 0, 3.0), np.random.default_rng(11))
    b = cam.render(flat_floor_with_boxes(seed=2), look_down_pose(0, 0, 3.0), np.random.default_rng(11))
    c = cam.render(scene, look_down_pose(0, 0, 3.0), np.random.default_rng(12))
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.color, b.color)
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_motion_blur_smears_along_the_image_motion_only():
    from evland3d.sim.depth_camera import motion_blur

    img = np.zeros((41, 41, 3), np.uint8)
    img[20, 20] = 255
    assert np.array_equal(motion_blur(img, np.array([0.2, 0.1])), img)  # under half a pixel: sharp
    horiz = motion_blur(img, np.array([10.0, 0.0]))[..., 0]
    assert np.nonzero(horiz[20])[0].tolist() == list(range(15, 26))
    assert np.nonzero(horiz[:, 20])[0].tolist() == [20]
    vert = motion_blur(img, np.array([0.0, -6.0]))[..., 0]
    assert np.nonzero(vert[:, 20])[0].tolist() == list(range(17, 24))
    assert np.nonzero(vert[20])[0].tolist() == [20]
