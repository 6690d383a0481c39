"""The compiled per-point stages (back-projection, height field) reproduce the plain numpy stages.

The reference is tests/reference_stages.py. Checked on rendered frames and on a
synthetic depth image with every kind of invalid pixel, at strides 1, 2 and 3.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_stages as ref

from evland3d.config import load_config
from evland3d.geometry.camera import backproject
from evland3d.mapping.height_field import build_height_field
from evland3d.pipeline import SitePipeline
from evland3d.sim.depth_camera import DepthCamera, NoiseModel, look_down_pose
from evland3d.sim.scenes import build_scene
from evland3d.types import CameraIntrinsics, Frame

K = CameraIntrinsics(424, 240, 212.0, 212.0, 212.0, 120.0)  # D435 848x480 / 2: same field of view
STRIDES = (1, 2, 3)


def _tilted_pose(x, y, z, yaw, tilt_rad):
    T = look_down_pose(x, y, z, yaw)
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    T[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return T


@pytest.fixture(scope="module")
def rendered():
    """Noisy frames of a cluttered scene (dropouts included), level and tilted, with their poses."""
    scene = build_scene("rubble", seed=3)
    cam = DepthCamera(K, NoiseModel())
    rng = np.random.default_rng(7)
    poses = [
        look_down_pose(0.0, 0.0, 2.5),
        _tilted_pose(1.3, -0.7, 2.1, 0.6, 0.35),
        _tilted_pose(-2.0, 1.5, 4.0, -2.2, -0.2),
    ]
    return [(cam.render(scene, T, rng).depth_m, T) for T in poses]


def _edge_depth(dtype):
    """Depth with zeros, negatives, NaN, values at and beyond both range limits, float ``dtype``."""
    rng = np.random.default_rng(11)
    d = rng.uniform(0.0, 12.0, (K.height, K.width)).astype(dtype)
    flat = d.ravel()
    flat[::7] = 0.0
    flat[1::13] = -1.0
    flat[2::17] = np.nan
    flat[3::19] = 0.2  # == min range: dropped
    flat[4::23] = 10.0  # == max range: kept
    flat[5::29] = np.nextafter(dtype(0.2), dtype(1.0))
    return d


def _same_height_field(a, b):
    assert (a is None) == (b is None)
    if a is None:
        return
    assert a.window == b.window
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_array_equal(a.observed, b.observed)
    np.testing.assert_array_equal(a.mean_z, b.mean_z)  # NaN where unobserved, in both


@pytest.mark.parametrize("stride", STRIDES)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_camera_frame_points_identical(rendered, stride, dtype):
    depths = [d.astype(dtype) for d, _ in rendered] + [_edge_depth(dtype)]
    for d in depths:
        new = backproject(d, K, stride, 0.2, 10.0)
        old = ref.backproject(d, K, stride, 0.2, 10.0)
        assert new.dtype == old.dtype == np.float32
        np.testing.assert_array_equal(new, old)


@pytest.mark.parametrize("stride", STRIDES)
def test_world_points_within_float_rounding(rendered, stride):
    for d, T in rendered + [(_edge_depth(np.float32), rendered[1][1])]:
        new = backproject(d, K, stride, 0.2, 10.0, T_world_cam=T)
        old = ref.transform_points(T, ref.backproject(d, K, stride, 0.2, 10.0))
        assert new.shape == old.shape and new.dtype == np.float64
        # the reference rotates in float32: its rounding, ~1e-7 of the range
        np.testing.assert_allclose(new, old, rtol=0, atol=2e-6)


@pytest.mark.parametrize("stride", STRIDES)
def test_height_field_identical(rendered, stride):
    for d, T in rendered:
        pts = backproject(d, K, stride, 0.2, 10.0, T_world_cam=T)
        origin = np.round((pts[:, :2].mean(axis=0) - 5.0) / 0.1) * 0.1
        for margin in (0, 3):
            for layout in (pts, np.ascontiguousarray(pts), pts.astype(np.float32)):
                _same_height_field(
                    build_height_field(layout, origin, 0.1, (100, 100), 3, margin),
                    ref.build_height_field(layout, origin, 0.1, (100, 100), 3, margin),
                )
        # points partly and wholly off the grid
        for off in ((4.0, 0.0), (0.0, -3.5), (50.0, 50.0)):
            o = origin + off
            _same_height_field(
                build_height_field(pts, o, 0.1, (100, 100), 3, 2), ref.build_height_field(pts, o, 0.1, (100, 100), 3, 2)
            )
    assert build_height_field(pts, origin + 50.0, 0.1, (100, 100), 3) is None


def _cells_reached_by_points_in_another_cell(new_pts, old_pts, origin_xy, cfg, window):
    """(rows, cols) bool on the cue ``window``: the cells whose cue windows hold a point that the two stages
    put into different grid cells (a point within float32 rounding, ~1e-6 m, of a cell edge)."""
    res = cfg.grid.resolution_m
    c = cfg.cues
    reach = int(np.ceil(max(c.flatness_window_m, c.slope_window_m, 2 * c.obstacle_radius_m) / res))
    cell_new = np.floor((new_pts[:, :2] - origin_xy) / res).astype(int)[:, ::-1]  # (row, col)
    cell_old = np.floor((old_pts[:, :2] - origin_xy) / res).astype(int)[:, ::-1]
    moved = (cell_new != cell_old).any(axis=1)
    rows, cols = window
    reached = np.zeros((rows.stop - rows.start, cols.stop - cols.start), bool)
    for r, col in np.concatenate([cell_new[moved], cell_old[moved]]):
        r0, c0 = r - rows.start, col - cols.start
        reached[max(r0 - reach, 0) : max(r0 + reach + 1, 0), max(c0 - reach, 0) : max(c0 + reach + 1, 0)] = True
    return reached


@pytest.mark.parametrize("stride", STRIDES)
def test_pipeline_decisions_unchanged(rendered, stride):
    """Frame by frame, the same cues, belief and ranked sites as the reference stages.

    The reference rotates in float32, so a point within ~1e-6 m of a cell edge can land in
    the neighbouring cell: the cues of the few cells whose windows hold such a point move
    by that point's share (here 0.16 deg of slope, frame 2 at stride 2, from one point 3e-9 m
    from an edge), and the belief keeps that share; everything else agrees to rounding.
    """
    cfg = load_config()
    cfg.cloud.pixel_stride = stride
    new, old = SitePipeline(cfg), ref.ReferencePipeline(cfg)
    ever_reached = set()  # world cells (row, col from the world origin): the belief keeps a moved point's share
    for k, (d, T) in enumerate(rendered * 2):
        # 1 s apart: the viewpoints are up to 4.4 m apart, a plausible step (io.max_pose_speed_mps)
        frame = Frame(index=k, timestamp=1.0 * k, source="test", depth_m=d, intrinsics=K, T_world_cam=T)
        new_pts, old_pts = new.world_points(frame)[0], old.world_points(frame)[0]
        origin_xy = new.grid.origin_for(new_pts[:, :2].mean(axis=0))
        a, b = new.step(frame), old.step(frame)
        assert a.n_points == b.n_points
        assert a.window == b.window
        assert np.mean(a.cues.valid != b.cues.valid) < 0.005
        reached = _cells_reached_by_points_in_another_cell(new_pts, old_pts, origin_xy, cfg, a.window)
        assert reached.mean() < 0.02  # a few points, not a different frame
        offset = np.round(origin_xy[::-1] / cfg.grid.resolution_m).astype(int)  # this grid's cell (0, 0) in world cells
        ever_reached |= {tuple(rc) for rc in np.argwhere(reached) + (a.window[0].start, a.window[1].start) + offset}
        reached_now = np.zeros(new.grid.shape, bool)
        for r, col in np.array(sorted(ever_reached)).reshape(-1, 2) - offset:
            if 0 <= r < reached_now.shape[0] and 0 <= col < reached_now.shape[1]:
                reached_now[r, col] = True
        both = a.cues.valid & b.cues.valid
        assert both.sum() > 100
        for name, rounding, tol in (("flatness_m", 1e-6, 1e-3), ("slope_deg", 1e-4, 0.1), ("obstacle_m", 1e-6, 0.01)):
            diff = np.abs(getattr(a.cues, name) - getattr(b.cues, name))
            assert np.mean(diff[both] < rounding) > 0.98, name
            assert diff[both & ~reached].max() < tol, name
        belief_diff = np.abs(new.grid.layers["belief"] - old.grid.layers["belief"])
        assert np.mean(belief_diff < 1e-6) > 0.99 and belief_diff[~reached_now].max() < 0.01
        assert len(a.candidates) == len(b.candidates) and a.commit == b.commit
        for ca, cb in zip(a.candidates, b.candidates):
            np.testing.assert_allclose(ca.center_world, cb.center_world, atol=0.01)


def test_static_camera_uses_the_first_frames_pose(rendered):
    """Without a recorded pose, frames after the first go straight to the world frame with its pose."""
    cfg = load_config()
    new, old = SitePipeline(cfg), ref.ReferencePipeline(cfg)
    d, _ = rendered[0]
    for k in range(3):
        frame = Frame(
            index=k, timestamp=0.1 * k, source="test", depth_m=d, intrinsics=K, accel_cam=np.array([0.0, -0.3, -9.8])
        )
        (pa, Ta, sa), (pb, Tb, sb) = new.world_points(frame), old.world_points(frame)
        assert sa == sb == "accelerometer"
        np.testing.assert_array_equal(Ta, Tb)
        np.testing.assert_allclose(pa, pb, rtol=0, atol=2e-6)


def test_depth_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="does not match"):
        backproject(np.ones((K.height, K.width + 2), np.float32), K)
