"""End-to-end behaviour of the search phase on synthetic recordings (issue 2, tests 1-6).

Every recording is ray-cast from a procedural mesh with the depth noise model
(error ~ range^2, dropouts, flying pixels at edges, attitude jitter that the
recorded pose does not contain), from a downward camera 3.5-5 m up.
"""

import numpy as np
import pytest
from scenario_helpers import flat_patch_hook, process, record

from evland3d.sim import scenes

pytestmark = pytest.mark.slow  # each test records and processes a rendered flight

RHO_MIN = 0.55
CRATES = [(-1.5, -1.0, 0.8, 0.4), (1.2, 1.0, 0.8, 0.4), (0.5, -1.2, 0.8, 0.45), (-1.0, 1.2, 0.8, 0.35)]


@pytest.mark.parametrize("seed, height", [(0, 4.0), (1, 3.5), (2, 5.0)])
def test_flat_floor_with_boxes_commits_a_clear_site_after_several_frames(tmp_path, seed, height):
    scene = scenes.flat_floor_with_boxes(seed=seed, n_boxes=10)
    rec = record(scene, tmp_path / "rec", height_m=height, seed=seed)
    d, frames = process(rec, tmp_path / "out")
    assert d["status"] == "selected"
    assert 2 <= d["frame_index"] <= 9
    x, y, z = d["site"]["center_world"]
    assert scene.clearance_m(x, y) >= RHO_MIN
    assert abs(z) < 0.05  # on the floor, not on a box
    assert d["site"]["radius_m"] >= RHO_MIN and d["site"]["belief"] >= 0.75
    u, v = d["site"]["center_pixel"]
    assert 0 <= u < 640 and 0 <= v < 480
    assert not any(f["commit"] for f in frames[:2])  # never on the first frames' evidence


@pytest.mark.parametrize("seed", [1, 2])
def test_small_flat_box_tops_are_rejected_and_a_pallet_is_chosen(tmp_path, seed):
    crates = scenes.rough_field(seed=seed, flat_tops=CRATES)
    d, frames = process(record(crates, tmp_path / "crates", seed=seed), tmp_path / "o1")
    assert d["status"] == "no_site"
    assert not any(f["best"] is not None for f in frames)  # no crate top is ever feasible
    # the crates do look safe: only the footprint constraint keeps them out
    d_free, _ = process(
        tmp_path / "crates", tmp_path / "o2", "feasibility.enforce=false", "crosscheck.enable=false"
    )  # the cross-check checks the footprint too
    assert d_free["status"] == "selected"
    on_crate = [
        s
        for s in scenes.rough_field(seed=seed, flat_tops=CRATES).flat_tops
        if s.xmin <= d_free["site"]["center_world"][0] <= s.xmax
        and s.ymin <= d_free["site"]["center_world"][1] <= s.ymax
    ]
    assert on_crate and d_free["site"]["radius_m"] < 0.4

    with_pallet = scenes.rough_field(seed=seed, flat_tops=CRATES + [(1.5, -0.3, 1.7, 0.3)])
    d, _ = process(record(with_pallet, tmp_path / "pallet", seed=seed), tmp_path / "o3")
    assert d["status"] == "selected"
    x, y, z = d["site"]["center_world"]
    assert abs(x - 1.5) <= 0.85 - RHO_MIN + 0.05 and abs(y + 0.3) <= 0.85 - RHO_MIN + 0.05
    assert z == pytest.approx(0.3, abs=0.05)


def test_smooth_20_degree_ramp_is_never_selected(tmp_path):
    d, frames = process(record(scenes.ramp(20.0), tmp_path / "rec"), tmp_path / "out")
    assert d["status"] == "no_site"
    assert all(f["best"] is None or f["best"]["belief"] < 0.75 for f in frames)


def test_transient_flat_artefact_is_suppressed_by_temporal_belief(tmp_path):
    patch = (0.2, -1.1, 2.4, 1.1)  # 2.2 m square, reads flat in frames 4 and 5
    rec = record(
        scenes.rough_field(seed=2), tmp_path / "rec", n=10, depth_hook=flat_patch_hook(patch, 0.0, frames={4, 5})
    )
    d, _ = process(rec, tmp_path / "temporal")
    assert d["status"] == "no_site"
    # the grid's frame-wise ablation alone (the commit cross-check would look at the recent frames too)
    d_fw, _ = process(rec, tmp_path / "framewise", "belief.temporal=false", "crosscheck.enable=false")
    assert d_fw["status"] == "selected" and d_fw["frame_index"] in (4, 5)
    x, y, _ = d_fw["site"]["center_world"]
    assert patch[0] < x < patch[2] and patch[1] < y < patch[3]


def test_region_without_depth_returns_is_never_a_candidate(tmp_path):
    pit = (-1.2, -1.2, 1.2, 1.2)
    scene = scenes.floor_with_pit(pit=pit)
    d, frames = process(record(scene, tmp_path / "rec"), tmp_path / "out")
    grid = np.load(tmp_path / "out" / "belief.npz")
    res, (ox, oy) = float(grid["resolution_m"]), grid["origin_xy"]
    n = grid["belief"].shape[0]
    cx = ox + (np.arange(n) + 0.5) * res
    cy = oy + (np.arange(n) + 0.5) * res
    in_pit = (
        (cx[None, :] > pit[0] + res)
        & (cx[None, :] < pit[2] - res)
        & (cy[:, None] > pit[1] + res)
        & (cy[:, None] < pit[3] - res)
    )
    assert in_pit.sum() > 300
    assert np.all(grid["n_obs"][in_pit] == 0) and np.all(grid["belief"][in_pit] == 0.5)
    assert np.all(grid["regions"][in_pit] == 0)
    # no candidate's landing disk reaches into it by more than one grid cell (the
    # unreported attitude jitter moves edge points by ~2 cm, i.e. into the next cell)
    for f in frames:
        for c in f["candidates"]:
            x, y, _ = c["center_world"]
            dx = max(pit[0] - x, 0, x - pit[2])
            dy = max(pit[1] - y, 0, y - pit[3])
            assert np.hypot(dx, dy) >= c["radius_m"] - res - 1e-6
    assert d["status"] == "selected"  # the floor around it is fine


def test_tum_and_ply_recordings_of_the_same_flight_give_the_same_site(tmp_path):
    scene = scenes.flat_floor_with_boxes(seed=4, n_boxes=10)
    tum = record(scene, tmp_path / "tum", seed=4, fmt="tum")
    ply = record(scene, tmp_path / "ply", seed=4, fmt="ply")
    d_ply, _ = process(ply, tmp_path / "o_ply")
    for stride in (1, 2):  # full resolution, and the default decimation
        d_tum, _ = process(tum, tmp_path / f"o_tum{stride}", f"cloud.pixel_stride={stride}")
        assert d_tum["status"] == d_ply["status"] == "selected"
        a, b = np.array(d_tum["site"]["center_world"]), np.array(d_ply["site"]["center_world"])
        assert np.linalg.norm(a[:2] - b[:2]) <= 0.1 + 1e-9  # one grid cell
        assert d_tum["frame_index"] == d_ply["frame_index"]
