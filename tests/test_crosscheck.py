"""The commit cross-check: RANSAC plane and normals on the site's points, the gate in the pipeline."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from evland3d.assessment.crosscheck import cross_check
from evland3d.config import CrossCheckConfig, load_config
from evland3d.errors import ConfigError
from evland3d.mapping.belief_grid import BeliefGrid
from evland3d.pipeline import SitePipeline
from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel
from evland3d.sim.recording import hover_poses
from evland3d.sim.scenes import flat_floor_with_boxes, with_obstacle
from evland3d.types import Frame
from tests.scenario_helpers import process, record

RHO = 0.55  # the default footprint (feasibility.rho_min_m)
CENTER = np.zeros(3)


def surface(height_fn, n_frames=5, sigma_m=0.024, spacing_m=0.019, extent_m=0.7, seed=0):
    """(N, 3) points of ``n_frames`` noisy samplings of z = height_fn(x, y) around the origin.

    Like the evaluation camera 4 m up: 1.9 cm ground sampling, range noise 2.4 cm (0.0015 z^2).
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        g = np.arange(-extent_m, extent_m, spacing_m) + rng.uniform(0, spacing_m)
        x, y = np.meshgrid(g, g + rng.uniform(0, spacing_m))
        x, y = x.ravel(), y.ravel()
        out.append(np.column_stack((x, y, height_fn(x, y) + rng.normal(0, sigma_m, x.size))))
    return np.concatenate(out)


def box(cx, cy, half_m, h_m):
    return lambda x, y: np.where((np.abs(x - cx) < half_m) & (np.abs(y - cy) < half_m), h_m, 0.0)


def check(height_fn, points=None, **overrides):
    p = dataclasses.replace(CrossCheckConfig(), **overrides)
    return cross_check(surface(height_fn) if points is None else points, CENTER, RHO, p, seed=0)


def test_a_noisy_flat_floor_passes_with_margin_on_every_figure():
    c = check(lambda x, y: 0 * x)
    assert c.ok and c.failed == [] and c.reason == ""
    assert c.coverage == 1.0 and c.tilt_deg < 1.0 and c.inlier_ratio > 0.95
    assert c.rms_m < 0.008 and max(c.max_height_m, c.max_depth_m) < 0.03 and c.normal_spread_deg < 6.0


def test_tilt_threshold():
    def tilted(deg):
        return lambda x, y: np.tan(np.radians(deg)) * x

    c = check(tilted(10.0))
    assert c.failed == ["tilt"] and c.tilt_deg == pytest.approx(10.0, abs=0.3) and "tilt" in c.reason
    assert check(tilted(6.0)).ok
    assert check(tilted(10.0), tilt_max_deg=11.0).ok


def test_step_threshold_a_small_stone_and_a_small_pit():
    stone = check(box(0.2, 0.1, 0.05, 0.06))  # 10 cm wide, 6 cm tall
    assert stone.failed == ["step"] and stone.max_height_m > 0.05 and "above the plane" in stone.reason
    assert check(box(0.2, 0.1, 0.05, 0.04)).ok  # 4 cm: within the 5 cm step tolerance
    assert check(box(0.2, 0.1, 0.05, 0.06), step_max_m=0.08).ok
    pit = check(box(-0.2, 0.1, 0.05, -0.08))
    assert pit.failed == ["step"] and pit.max_depth_m > 0.05 and "below the plane" in pit.reason


def test_inlier_ratio_threshold_a_step_across_the_footprint():
    # a 6 cm step 0.25 m from the centre: a quarter of the footprint on the upper level
    c = check(lambda x, y: np.where(x > 0.25, 0.06, 0.0))
    assert "inliers" in c.failed and c.inlier_ratio < 0.8
    relaxed = check(lambda x, y: np.where(x > 0.25, 0.06, 0.0), inlier_ratio_min=c.inlier_ratio - 0.01)
    assert "inliers" not in relaxed.failed


def test_rms_threshold_gravel():
    rng = np.random.default_rng(5)
    offsets = rng.uniform(-0.02, 0.02, (64, 64))  # +-2 cm per 4 cm patch

    def gravel(x, y):
        return offsets[(np.floor(x / 0.04) % 64).astype(int), (np.floor(y / 0.04) % 64).astype(int)]

    c = check(gravel)
    assert c.ok and 0.008 < c.rms_m < 0.012  # rough, but within the default 1.2 cm
    strict = check(gravel, rms_max_m=0.008)
    assert strict.failed == ["rms"] and "RMS" in strict.reason


def test_normal_spread_threshold_corrugation():
    # 1.5 cm ripples every 0.3 m: no step, no tilt, but the local surface leans up to 17 deg
    c = check(lambda x, y: 0.015 * np.sin(2 * np.pi * x / 0.3))
    assert c.failed == ["normals"] and c.normal_spread_deg > 10.0
    assert check(lambda x, y: 0.015 * np.sin(2 * np.pi * x / 0.3), normal_spread_max_deg=14.0).ok


def test_coverage_threshold_and_no_points():
    pts = surface(lambda x, y: 0 * x)
    half = check(None, points=pts[pts[:, 0] < -0.1])  # 40% of the footprint seen
    assert half.failed == ["coverage"] and half.coverage < 0.5
    assert check(None, points=pts[pts[:, 0] < -0.1], min_coverage=0.4).ok
    empty = check(None, points=np.empty((0, 3)))
    assert not empty.ok and empty.failed == ["coverage"] and math.isnan(empty.tilt_deg)
    json.dumps(empty.to_json())  # NaN figures are written as null


def test_the_check_is_deterministic():
    pts = surface(lambda x, y: np.where(x > 0.25, 0.06, 0.0))
    a = cross_check(pts, CENTER, RHO, CrossCheckConfig(), seed=3).to_json()
    b = cross_check(pts.copy(), CENTER, RHO, CrossCheckConfig(), seed=3).to_json()
    assert a == b


@pytest.mark.parametrize(
    "override",
    [
        "crosscheck.frames_kept=0",
        "crosscheck.frames_kept=31",
        "crosscheck.margin_m=-0.1",
        "crosscheck.margin_m=1.5",
        "crosscheck.cell_m=0.2",
        "crosscheck.cell_m=0.001",
        "crosscheck.min_points_per_cell=0",
        "crosscheck.min_coverage=0",
        "crosscheck.min_coverage=1.1",
        "crosscheck.ransac_distance_m=0",
        "crosscheck.ransac_iterations=5",
        "crosscheck.normal_radius_m=0.05",
        "crosscheck.tilt_max_deg=0",
        "crosscheck.tilt_max_deg=90",
        "crosscheck.inlier_ratio_min=0",
        "crosscheck.inlier_ratio_min=1.5",
        "crosscheck.rms_max_m=0",
        "crosscheck.step_max_m=-0.01",
        "crosscheck.normal_spread_max_deg=0",
        "crosscheck.veto_frames=0",
        "crosscheck.veto_frames=70000",
        "crosscheck.enable=1",
    ],
)
def test_crosscheck_keys_are_range_checked(override):
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(None, [override])


def test_veto_layer_expires_and_moves_with_the_window():
    g = BeliefGrid(0.1, 2.0, 0.3, 0.95, 0.5)
    g.follow(np.zeros(2))
    g.veto(np.array([10]), np.array([10]), 2)
    seen = []
    for _ in range(3):
        seen.append(bool(g.layers["veto"][10, 10] > 0))
        g.tick_veto()
    assert seen == [True, True, False]
    g.veto(np.array([10]), np.array([10]), 5)
    g.follow(np.array([0.5, 0.0]))  # 5 cells to +x: the cell is now column 5
    assert g.layers["veto"][10, 5] == 5 and g.layers["veto"].sum() == 5


# -- in the pipeline -------------------------------------------------------------------------------

STONE_XY = (0.2, 0.1)  # on a corner of four 0.1 m grid cells: each holds a quarter of the stone
#: the grid at every second pixel (a decimation many users run): its cell means smooth the stone away and
#: it commits beside it; at stride 1 the grid alone already keeps the site clear of this stone
STRIDE_2 = "cloud.pixel_stride=2"


@pytest.fixture(scope="module")
def stone_recording(tmp_path_factory):
    """A hovering camera 4 m over a floor with one 8 cm wide, 6 cm tall stone near the view centre."""
    scene = with_obstacle(flat_floor_with_boxes(0, n_boxes=0), STONE_XY, 0.08, 0.06, 0.0)
    out = tmp_path_factory.mktemp("stone")
    return scene, record(scene, out / "rec", n=12)


def _dist_to_stone(site):
    return math.hypot(site["center_world"][0] - STONE_XY[0], site["center_world"][1] - STONE_XY[1])


@pytest.mark.slow
def test_a_stone_the_grid_accepts_is_refused_and_the_search_moves_on(stone_recording, tmp_path):
    scene, rec = stone_recording
    _, clearance = scene.ground_truth()
    radius = 0.95 / 2  # sim.vehicle.footprint_diameter_m / 2
    # the grid alone commits on a site whose footprint holds the stone: unsafe by the mesh's truth
    grid_only, frames_off = process(rec, tmp_path / "off", "crosscheck.enable=false", STRIDE_2)
    assert grid_only["status"] == "selected" and _dist_to_stone(grid_only["site"]) < RHO
    assert clearance.at(*grid_only["site"]["center_world"][:2]) < radius
    assert "crosscheck" not in grid_only and not any("crosscheck" in f for f in frames_off)

    d, frames = process(rec, tmp_path / "on", STRIDE_2)
    refused = [f for f in frames if f.get("crosscheck") and not f["crosscheck"]["ok"]]
    assert refused and refused[0]["frame_index"] == grid_only["frame_index"]  # the same site, refused
    first = refused[0]
    assert first["commit"] is False and first["crosscheck"]["failed"] == ["step"]
    assert first["crosscheck"]["max_height_m"] > 0.05 and "crosscheck" in first["latency_ms"]
    assert d["crosscheck_refusals"] == len(d["crosscheck_refused"]) >= 1
    assert d["crosscheck_refused"][0]["frame_index"] == first["frame_index"]
    # the search moved on: the committed footprint holds no stone, and the truth agrees
    assert d["status"] == "selected" and d["frame_index"] > first["frame_index"]
    assert _dist_to_stone(d["site"]) > RHO
    assert clearance.at(*d["site"]["center_world"][:2]) >= radius
    assert d["crosscheck"]["ok"] is True and d["crosscheck"]["frame_index"] == d["frame_index"]


@pytest.mark.slow
def test_at_stride_1_the_grid_alone_keeps_clear_of_the_stone(stone_recording, tmp_path):
    scene, rec = stone_recording
    _, clearance = scene.ground_truth()
    d, _ = process(rec, tmp_path / "s1", "crosscheck.enable=false", "cloud.pixel_stride=1")
    assert d["status"] == "selected" and clearance.at(*d["site"]["center_world"][:2]) >= 0.95 / 2


@pytest.mark.slow
def test_inspect_shows_the_refusal(stone_recording, tmp_path, capsys):
    from evland3d.cli import main

    _, rec = stone_recording
    first_refusal = 2  # as test above: the grid commits at frame 2
    assert (
        main(["inspect", str(rec), "--frame", str(first_refusal), "--out", str(tmp_path / "i"), "--set", STRIDE_2]) == 0
    )
    text = capsys.readouterr().out
    assert "commit cross-check refused 1 commit(s)" in text
    assert "but the commit cross-check refused it: a point" in text


def _frames(scene, n=10, seed=0):
    cam = DepthCamera(D435_640, NoiseModel())
    rng = np.random.default_rng(seed)
    for i, T in enumerate(hover_poses(0.0, 0.0, 4.0, n, drift_m=0.05, seed=seed)):
        yield Frame(
            index=i,
            timestamp=0.1 * i,
            source="test",
            intrinsics=D435_640,
            T_world_cam=T,
            depth_m=cam.render(scene, T, rng, with_color=False).depth_m,
        )


@pytest.mark.slow
def test_disabled_gives_the_same_decisions_and_a_pass_holds_for_the_run_of_commits():
    frames = list(_frames(flat_floor_with_boxes(3, n_boxes=4)))
    on, off = SitePipeline(load_config()), SitePipeline(load_config(None, ["crosscheck.enable=false"]))
    assert off.recent is None
    ran = []
    for f in frames:
        a, b = on.step(f), off.step(f)
        assert b.crosscheck is None and "crosscheck" not in b.latency_ms
        assert a.commit == b.commit and [c.to_json() for c in a.candidates] == [c.to_json() for c in b.candidates]
        assert (a.crosscheck is not None) == a.commit
        ran.append("crosscheck" in a.latency_ms)
    assert sum(ran) == 1  # one check for the whole run of commits
    assert np.array_equal(on.grid.layers["belief"], off.grid.layers["belief"])
    on.release_site()  # the caller abandons the site: the next commit is checked again
    again = on.step(frames[-1])
    assert again.commit and "crosscheck" in again.latency_ms and again.crosscheck.frame_index == frames[-1].index
    # the checked point drops out of the committed region (something lands on it): checked afresh
    from evland3d.assessment.regions import footprint_cells

    g, c = on.grid, again.crosscheck.center_world
    cx, cy = np.floor((c[:2] - g.origin_xy) / g.resolution_m).astype(int)
    g.veto(*footprint_cells(int(cy), int(cx), 0.3, g.resolution_m, g.shape), 10)
    moved = on.step(frames[-2])
    assert moved.commit and "crosscheck" in moved.latency_ms and moved.crosscheck.frame_index == frames[-2].index


@pytest.mark.parametrize("rho", [0.0, 0.04, 0.05, 0.06, 0.065, 0.08, 0.084, 0.1, 0.12])
def test_a_footprint_the_config_accepts_can_be_checked_and_one_it_refuses_cannot(rho):
    """h9 finding 7: ``feasibility.rho_min_m`` 0 or 0.05 was accepted and every commit then refused ("25 observed
    0.04 m cells: too few to check the site"), the run ending "no site committed" with nothing said. The config
    now refuses a footprint holding fewer than ``MIN_CELLS`` of the check's cells (``footprint_cell_count``, the
    check's own lattice): what it accepts, a flat floor passes at any site; what it refuses, no floor can."""
    from evland3d.assessment.crosscheck import MIN_CELLS, footprint_cell_count

    override = f"feasibility.rho_min_m={rho}"
    held = footprint_cell_count(rho, CrossCheckConfig())
    if held < MIN_CELLS:
        with pytest.raises(ConfigError, match=rf"'feasibility\.rho_min_m' must hold at least {MIN_CELLS} .* holds"):
            load_config(None, [override])
        load_config(None, [override, "crosscheck.enable=false"])  # no cross-check: any footprint >= 0
    else:
        load_config(None, [override])
    pts = surface(lambda x, y: 0 * x, n_frames=3, sigma_m=0.002, spacing_m=0.01, extent_m=0.4)
    for shift in ((0.0, 0.0), (0.013, -0.027), (100.02, -37.5)):
        moved = pts + np.array([*shift, 0.0])
        c = cross_check(moved, np.array([*shift, 0.0]), rho, CrossCheckConfig(), seed=0)
        assert c.ok == (held >= MIN_CELLS), (shift, c.reason)
        if held < MIN_CELLS:
            assert c.reason.endswith("too few to check the site")


@pytest.mark.parametrize("value, ok", [("1e-6", False), ("0.004", False), ("0.005", True), ("0.02", True)])
def test_an_inlier_distance_below_the_cells_noise_is_refused(value, ok):
    """``crosscheck.ransac_distance_m=1e-6`` refused every commit silently; below 5 mm (the cell means' noise at
    the search height: 2 mm already refuses every commit on the sample recording) it is refused, naming why."""
    override = f"crosscheck.ransac_distance_m={value}"
    if ok:
        load_config(None, [override])
    else:
        with pytest.raises(ConfigError, match=r"'crosscheck\.ransac_distance_m' must be >= 0\.005 m .*noise"):
            load_config(None, [override])
