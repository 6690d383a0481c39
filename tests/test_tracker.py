"""Region tracker (docs/design.md step 7) on rendered image sequences with known camera motion."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from evland3d.execution.region_image import project_region, region_depth
from evland3d.execution.tracker import RegionTracker, TrackerParams
from evland3d.geometry.camera import project
from evland3d.sim.depth_camera import D435_848, DepthCamera, NoiseModel, look_down_pose
from evland3d.sim.scenes import flat_floor_with_boxes
from evland3d.types import CameraIntrinsics

SMALL = CameraIntrinsics(424, 240, 212.0, 212.0, 212.0, 120.0)  # D435_848 / 2: same field of view
RES_M = 0.10


@pytest.fixture(scope="module")
def scene():
    # boxes only away from the region and the camera paths below
    return flat_floor_with_boxes(seed=1, keep_clear=(-2.5, -2.5, 7.5, 2.5))


@pytest.fixture(scope="module")
def cam():
    return DepthCamera(SMALL, NoiseModel.none())


def square_cells(center, side_m=1.2, res=RES_M) -> np.ndarray:
    """(N, 3) centres of the grid cells of a square region on the floor (z = 0)."""
    n = int(round(side_m / res))
    g = (np.arange(n) + 0.5) * res - 0.5 * side_m
    return np.array([[center[0] + a, center[1] + b, 0.0] for a in g for b in g])


def gray_of(frame) -> np.ndarray:
    return cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)


def pixel_dist_outside(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance (px) of each point from the mask (0 inside)."""
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    u = np.clip(np.round(pts[:, 0]).astype(int), 0, mask.shape[1] - 1)
    v = np.clip(np.round(pts[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return dist[v, u]


# ---------------------------------------------------------------------------
# region masks


def test_project_region_is_the_projected_square():
    c = np.array([0.4, -0.3, 0.0])
    T = look_down_pose(0.0, 0.0, 4.0)
    mask = project_region(square_cells(c), T, SMALL)
    assert mask.shape == (240, 424) and mask.dtype == bool
    side_px = 1.2 * SMALL.fx / 4.0  # 63.6 px
    assert abs(mask.sum() - side_px**2) < 4 * side_px  # within a pixel ring
    ys, xs = np.nonzero(mask)
    np.testing.assert_allclose([xs.mean(), ys.mean()], project(c, T, SMALL), atol=0.5)
    # same with an explicit cell size, and a different mask size is honoured
    np.testing.assert_array_equal(project_region(square_cells(c), T, SMALL, cell_size_m=RES_M), mask)
    assert project_region(square_cells(c), T, SMALL, shape=(100, 50)).shape == (100, 50)


def test_project_region_edge_cases():
    T = look_down_pose(0.0, 0.0, 4.0)
    assert not project_region(np.zeros((0, 3)), T, SMALL).any()
    assert not project_region(square_cells((50.0, 0.0)), T, SMALL).any()  # far outside the view
    assert not project_region(square_cells((0.0, 0.0)) + [0, 0, 5.0], T, SMALL).any()  # above the camera
    assert project_region(np.array([[0.0, 0.0, 0.0]]), T, SMALL).sum() > 0  # a single cell


def test_region_depth_is_median_of_valid_pixels():
    d = np.full((4, 5), 2.0, np.float32)
    d[0, 0] = 0.0
    d[1, 1] = np.nan
    d[2, 2] = 9.0
    m = np.ones((4, 5), bool)
    assert region_depth(d, m) == 2.0
    assert region_depth(None, m) is None
    assert region_depth(np.zeros((4, 5)), m) is None
    with pytest.raises(ValueError):
        region_depth(d, np.ones((3, 3), bool))


# ---------------------------------------------------------------------------
# lock and track


def test_lock_on_spreads_features_inside_the_region(scene, cam):
    c = (0.4, -0.3)
    T = look_down_pose(0.0, 0.0, 4.0)
    f = cam.render(scene, T)
    mask = project_region(square_cells(c), T, SMALL)
    tr = RegionTracker()
    lock = tr.lock_on(gray_of(f), mask, f.depth_m)
    p = tr.params
    assert lock.ok and tr.locked
    assert p.lock_min_features <= lock.n_features <= p.max_features
    assert lock.spread >= p.min_spread and lock.grown_px == 0 and lock.fast_threshold == p.fast_thresholds[0]
    assert np.all(pixel_dist_outside(mask, lock.points) == 0)
    assert lock.depth_m == pytest.approx(4.0, abs=1e-3)
    np.testing.assert_allclose(lock.center_px, project((*c, 0.0), T, SMALL), atol=0.5)
    # the features cover the region: each quadrant of it holds some
    centre = lock.center_px
    quads = {(bool(x > centre[0]), bool(y > centre[1])) for x, y in lock.points}
    assert len(quads) == 4


@pytest.mark.slow
def test_centroid_follows_region_centre_while_descending_and_moving(scene, cam):
    """Known motion: lateral drift and descent from 4 m to 2.1 m; the region doubles in size."""
    c = np.array([0.4, -0.3, 0.0])
    cells = square_cells(c)
    tr = RegionTracker()
    p0 = None
    for k in range(25):
        T = look_down_pose(0.03 * k, -0.02 * k, 4.0 - 0.08 * k, yaw_rad=0.004 * k)
        f = cam.render(scene, T)
        truth = np.array(project(c, T, SMALL))
        mask = project_region(cells, T, SMALL)
        if k == 0:
            assert tr.lock_on(gray_of(f), mask).ok
            p0 = truth
            continue
        res = tr.update(gray_of(f))
        assert not res.lost and res.centroid is not None
        assert res.n_tracked >= tr.params.min_features
        assert np.linalg.norm(res.centroid - truth) < 2.0, (k, res.centroid, truth)
        assert np.all(pixel_dist_outside(mask, res.points) <= 2.5)  # the features stay on the region
        assert res.points.dtype == np.float32 and res.points.shape == (res.n_tracked, 2)
    assert np.linalg.norm(truth - p0) > 20  # the region did move in the image
    assert res.feature_centroid is not None


@pytest.mark.slow
def test_tracks_at_848x480_with_sensor_noise(scene):
    """Default noise model (attitude jitter, rendered pose differs from the reported one)."""
    cam = DepthCamera(D435_848, NoiseModel())
    rng = np.random.default_rng(3)
    c = np.array([0.3, 0.2, 0.0])
    cells = square_cells(c)
    tr = RegionTracker()
    for k in range(8):
        f = cam.render(scene, look_down_pose(0.02 * k, 0.01 * k, 3.0 - 0.05 * k, yaw_rad=0.01 * k), rng)
        Tt = f.T_world_cam_true
        truth = np.array(project(c, Tt, D435_848))
        if k == 0:
            lock = tr.lock_on(gray_of(f), project_region(cells, Tt, D435_848), f.depth_m, center_px=truth)
            assert lock.ok and lock.depth_m == pytest.approx(3.0, abs=0.05)
            continue
        res = tr.update(gray_of(f))
        assert not res.lost
        assert np.linalg.norm(res.centroid - truth) < 2.0


@pytest.mark.slow
def test_redetects_when_features_leave_the_view_then_reports_lost(scene, cam):
    """Camera flies +x at 3 m: the region slides out of the image's left edge."""
    c = np.array([0.5, 0.0, 0.0])
    cells = square_cells(c)
    tr = RegionTracker()
    saw_redetect = False
    counts = []
    lost_at = None
    for k in range(32):
        T = look_down_pose(0.15 * k, 0.0, 3.0)
        f = cam.render(scene, T)
        truth = np.array(project(c, T, SMALL))
        mask = project_region(cells, T, SMALL)
        if k == 0:
            assert tr.lock_on(gray_of(f), mask).ok
            continue
        res = tr.update(gray_of(f))
        counts.append(res.n_tracked)
        if res.lost:
            lost_at = k
            assert res.centroid is None
            break
        assert np.linalg.norm(res.centroid - truth) < 2.0, (k, res.centroid, truth)
        assert np.all(pixel_dist_outside(mask, res.points) <= 2.5)
        saw_redetect |= res.redetected
    assert saw_redetect
    assert lost_at is not None
    # lost only once (almost) all of the region has left the image
    T = look_down_pose(0.15 * lost_at, 0.0, 3.0)
    assert project_region(cells, T, SMALL).sum() < 0.1 * (1.2 * SMALL.fx / 3.0) ** 2
    # and it stays lost until re-acquired
    assert tr.update(gray_of(cam.render(scene, T))).lost


def test_reacquire_on_a_reprojected_mask(scene, cam):
    c = np.array([0.5, 0.0, 0.0])
    cells = square_cells(c)
    tr = RegionTracker()
    blank = np.full((SMALL.height, SMALL.width), 90, np.uint8)
    T0 = look_down_pose(0.0, 0.0, 3.0)
    assert tr.lock_on(gray_of(cam.render(scene, T0)), project_region(cells, T0, SMALL)).ok
    assert tr.update(blank).lost  # e.g. a blinded frame: every track fails
    T1 = look_down_pose(0.2, 0.1, 2.9)
    f1 = cam.render(scene, T1)
    lock = tr.reacquire(gray_of(f1), project_region(cells, T1, SMALL))
    assert lock.ok
    T2 = look_down_pose(0.25, 0.12, 2.85)
    res = tr.update(gray_of(cam.render(scene, T2)))
    assert not res.lost
    assert np.linalg.norm(res.centroid - project(c, T2, SMALL)) < 2.0


def test_low_contrast_lowers_the_fast_threshold(scene, cam, caplog):
    c = np.array([0.4, -0.3, 0.0])
    T = look_down_pose(0.0, 0.0, 4.0)
    g = gray_of(cam.render(scene, T)).astype(np.float32)
    faint = np.clip(128 + 0.25 * (g - 128), 0, 255).astype(np.uint8)
    mask = project_region(square_cells(c), T, SMALL)
    tr = RegionTracker()
    with caplog.at_level(logging.INFO, logger="evland3d.execution.tracker"):
        lock = tr.lock_on(faint, mask)
    assert lock.ok and lock.n_features >= tr.params.lock_min_features
    assert lock.fast_threshold < tr.params.fast_thresholds[0] and lock.grown_px == 0
    assert np.all(pixel_dist_outside(mask, lock.points) == 0)
    assert "lowering" in caplog.text


def test_untextured_patch_grows_the_mask_and_still_tracks(scene, cam, caplog):
    """The region (and a 3 px margin) is a flat grey patch: no corners inside at any threshold."""
    c = np.array([0.4, -0.3, 0.0])
    cells = square_cells(c)
    kern = np.ones((7, 7), np.uint8)

    def frame(T):
        g = gray_of(cam.render(scene, T))
        mask = project_region(cells, T, SMALL)
        g[cv2.dilate(mask.astype(np.uint8), kern) > 0] = 128
        return g, mask

    tr = RegionTracker()
    T = look_down_pose(0.0, 0.0, 4.0)
    g, mask = frame(T)
    with caplog.at_level(logging.INFO, logger="evland3d.execution.tracker"):
        lock = tr.lock_on(g, mask)
    assert "growing the region mask" in caplog.text and "lowering" in caplog.text
    assert lock.ok and lock.grown_px > 0 and lock.fast_threshold == tr.params.fast_thresholds[-1]
    assert lock.n_features >= tr.params.min_features
    assert np.all(pixel_dist_outside(mask, lock.points) > 0)  # all on the ring around it
    assert np.all(pixel_dist_outside(mask, lock.points) <= lock.grown_px + 1)
    for k in range(1, 6):
        T = look_down_pose(0.03 * k, -0.02 * k, 4.0 - 0.08 * k)
        g, _ = frame(T)
        res = tr.update(g)
        assert not res.lost
        assert np.linalg.norm(res.centroid - project(c, T, SMALL)) < 2.0


def test_textureless_image_reports_failure_clearly(caplog):
    g = np.full((SMALL.height, SMALL.width), 128, np.uint8)
    mask = project_region(square_cells((0.4, -0.3)), look_down_pose(0.0, 0.0, 4.0), SMALL)
    tr = RegionTracker()
    with caplog.at_level(logging.INFO, logger="evland3d.execution.tracker"):
        lock = tr.lock_on(g, mask)
    assert not lock.ok and lock.n_features < tr.params.min_features
    assert "low texture" in lock.reason and "lock_on failed" in caplog.text
    assert not tr.locked
    res = tr.update(g)
    assert res.lost and res.centroid is None and res.n_tracked == 0


def test_empty_mask_and_bad_input():
    tr = RegionTracker()
    g = np.zeros((SMALL.height, SMALL.width), np.uint8)
    res = tr.update(g)  # before any lock
    assert res.lost and res.centroid is None
    lock = tr.lock_on(g, np.zeros(g.shape, bool))
    assert not lock.ok and "empty" in lock.reason
    with pytest.raises(ValueError):
        tr.lock_on(np.zeros((10, 10, 3), np.uint8), np.ones((10, 10), bool))
    with pytest.raises(ValueError):
        tr.lock_on(g.astype(np.float32), np.ones(g.shape, bool))
    with pytest.raises(ValueError):
        tr.lock_on(g, np.ones((5, 5), bool))
    with pytest.raises(ValueError):
        TrackerParams(min_features=10, lock_min_features=5)


def test_trackers_are_independent(scene, cam):
    T = look_down_pose(0.0, 0.0, 4.0)
    g = gray_of(cam.render(scene, T))
    a, b = RegionTracker(), RegionTracker()
    la = a.lock_on(g, project_region(square_cells((0.4, -0.3)), T, SMALL))
    lb = b.lock_on(g, project_region(square_cells((-1.2, 0.8)), T, SMALL))
    assert la.ok and lb.ok
    assert np.linalg.norm(a.center_px - b.center_px) > 50
    assert a.region_mask().sum() > 0 and not (a.region_mask() & b.region_mask()).any()
