"""The evaluation suite, its engines, the PX4 baseline and the benchmark script (tiny runs only)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evland3d.assessment.baselines import Px4DescriptionRule
from evland3d.cli import main
from evland3d.config import load_config
from evland3d.evaluation.engines import run_dask, run_local
from evland3d.evaluation.suite import (
    BASELINE_DEFAULT_VALUE,
    BASELINE_SENSITIVITY,
    DEFAULT_VALUE,
    METHODS,
    SENSITIVITY,
    make_jobs,
    run_job,
)
from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel, look_down_pose
from evland3d.sim.scenes import build_scene, flat_floor_with_boxes, with_obstacle
from evland3d.types import Frame

ROOT = Path(__file__).resolve().parents[1]


def _by_method(rows):
    return {(r["case"], r["seed"], r["method"]): r for r in rows}


def _comparable(rows):
    """The scores of the rows, without the timings (wall time per job, cost per frame), which differ run to run."""
    return [{k: v for k, v in r.items() if k not in ("job_wall_s", "step_ms_median", "crosscheck_ms")} for r in rows]


@pytest.mark.slow
def test_local_pool_and_loopback_dask_cluster_give_the_same_scores():
    pytest.importorskip("distributed")
    jobs = make_jobs(["warehouse", "transient"], [0], n_frames=10, sensitivity_seeds=0)
    local = run_local(jobs, n_workers=2, progress=False)
    dask = run_dask(jobs, scheduler=None, n_workers=1, progress=False)  # LocalCluster on 127.0.0.1
    assert _comparable(local) == _comparable(dask)
    m = _by_method(local)
    # a site exists in the warehouse: the full method commits on a truly clear one
    full = m[("warehouse", 0, "full")]
    assert full["has_site"] and full["committed"] and not full["unsafe"]
    assert full["true_clearance_m"] >= 0.475
    # the transient flat artefact (frames 4-5) over rough ground: only the frame-wise ablation is fooled by it
    assert m[("transient", 0, "full")]["has_site"] is False
    assert m[("transient", 0, "full")]["correct_no_site"] is True
    fw = m[("transient", 0, "framewise")]
    assert fw["committed"] and fw["unsafe"] and fw["decision_frame"] in (4, 5)
    assert {r["method"] for r in local} == {
        "full",
        "no_crosscheck",
        "framewise",
        "no_footprint",
        "px4_rule_description",
        "px4_slp",
        "elevmap",
    }
    assert all(r["step_ms_median"] > 0 for r in local)


@pytest.mark.slow
def test_undersized_patches_fool_only_the_no_footprint_ablation():
    scene = build_scene("undersized", 0)
    _, clearance = scene.ground_truth()
    assert 0.3 < clearance.clearance_m.max() < 0.475  # flat patches exist, all smaller than the vehicle
    job = make_jobs(["undersized"], [0], n_frames=6, sensitivity_seeds=0)[0]
    job["methods"] = [m for m in job["methods"] if m["name"] in ("full", "no_footprint")]
    m = _by_method(run_job(job))
    assert m[("undersized", 0, "full")]["correct_no_site"] is True
    nf = m[("undersized", 0, "no_footprint")]
    assert nf["committed"] and nf["unsafe"] and nf["true_clearance_m"] < 0.475


def _frame(scene, x=0.0, y=0.0, z=4.0, seed=0, k=0):
    cam = DepthCamera(D435_640, NoiseModel())
    T = look_down_pose(x, y, z)
    depth = cam.render(scene, T, np.random.default_rng([seed, k]), with_color=False).depth_m
    return Frame(index=k, timestamp=0.1 * k, source="test", depth_m=depth, intrinsics=D435_640, T_world_cam=T)


def test_px4_baseline_lands_on_open_floor_and_keeps_its_footprint_off_a_box():
    open_floor = flat_floor_with_boxes(seed=0, n_boxes=0)
    res = Px4DescriptionRule.from_config(load_config()).step(_frame(open_floor))
    assert res.commit and np.hypot(*res.best.center_world[:2]) < 0.3  # the cell under the vehicle

    # a 1.2 m, 0.5 m tall box right under the camera: its top is "land" (flat) but the cells around
    # its edges have a large height spread, so the vote keeps the site off the edges
    box = with_obstacle(open_floor, (0.0, 0.0), 1.2, 0.5, 0.0)
    base = Px4DescriptionRule.from_config(load_config())
    for k in range(3):
        res = base.step(_frame(box, k=k))
    assert res.commit
    x, y = res.best.center_world[:2]
    edge = max(abs(x), abs(y)) - 0.6  # distance outside the box's edge (negative: on top)
    assert abs(edge) >= 0.3


def test_px4_baseline_std_dev_key_set_in_the_config_changes_its_decision():
    """Open floor at 4 m: the depth noise (2.4 cm std) is under the default 0.1 m, far over a 5 mm std_dev_max_m."""
    f = _frame(flat_floor_with_boxes(seed=0, n_boxes=0))
    assert Px4DescriptionRule.from_config(load_config()).step(f).commit
    strict = load_config(None, ["baselines.px4_description.std_dev_max_m=0.005"])
    res = Px4DescriptionRule.from_config(strict).step(f)
    assert not res.commit and res.n_landable == 0


def test_px4_baseline_has_no_site_without_enough_points():
    scene = flat_floor_with_boxes(seed=0, n_boxes=0)
    f = _frame(scene, z=9.5)  # 9.5 m up: a handful of points per 0.25 m cell at stride 8
    res = Px4DescriptionRule.from_config(load_config(None, ["cloud.pixel_stride=8"])).step(f)
    assert not res.commit and res.n_landable == 0


@pytest.mark.slow
def test_evaluate_command_writes_the_tables_and_plots(tmp_path):
    out = tmp_path / "ev"
    rc = main(
        [
            "evaluate",
            "--cases",
            "warehouse",
            "--seeds",
            "1",
            "--frames",
            "4",
            "--sensitivity-seeds",
            "1",
            "--jobs",
            "1",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    for name in ("results.csv", "summary.csv", "summary.md", "summary.png", "sensitivity.png", "run.json"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(out / "results.csv")))
    # every method + every sensitivity variant (the full method's and each baseline's own) on the same frames
    assert len(rows) == len(METHODS) + len(SENSITIVITY) + len(BASELINE_SENSITIVITY) == 7 + 8 + 20
    summary = {(r["method"], r["case"]): r for r in csv.DictReader(open(out / "summary.csv"))}
    assert summary[("full", "warehouse")]["unsafe_commits"] == "0"
    md = (out / "summary.md").read_text()
    for label in (
        "PX4 rule from its description",
        "PX4 safe_landing_planner (code port)",
        "elevation map + traversability",
        "ratio to the full method",
    ):
        assert label in md, label
    sens = list(csv.DictReader(open(out / "sensitivity.csv")))
    assert {r["method"] for r in sens} == {"full", "px4_rule_description", "px4_slp", "elevmap"}
    cost = {r["method"]: r for r in csv.DictReader(open(out / "cost.csv"))}
    assert float(cost["full"]["median_ratio_to_full"]) == 1.0 and float(cost["elevmap"]["median_step_ms"]) > 0


def test_every_swept_parameter_has_a_default_row_and_no_variant_repeats_it():
    """The sweep's plot marks each parameter's default; a variant equal to the default would be a wasted run."""
    assert set(DEFAULT_VALUE) == {p for p, _, _ in SENSITIVITY}
    assert all(v != DEFAULT_VALUE[p] for p, v, _ in SENSITIVITY)
    assert set(BASELINE_DEFAULT_VALUE) == {(m, p) for m, p, _, _, _ in BASELINE_SENSITIVITY}
    assert all(label != BASELINE_DEFAULT_VALUE[(m, p)] for m, p, label, _, _ in BASELINE_SENSITIVITY)


def test_evaluate_rejects_an_unknown_case_in_one_line(tmp_path, capsys):
    rc = main(["evaluate", "--cases", "moon", "--out", str(tmp_path / "x"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("evland3d: error: unknown evaluation case(s) moon") and err.count("\n") == 1


@pytest.mark.slow
def test_bench_script_runs_in_tiny_mode_and_prints_its_figures():
    p = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench.py"), "--tiny", "--long-frames", "120"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert p.returncode == 0, p.stderr
    for needle in (
        "848x480 stride 1,",
        "848x480 stride 2,",
        "reference total",
        "RSS start",
        "slope over the second half",
        "linear fit",
        "cost against flight length",
    ):
        assert needle in p.stdout, needle


@pytest.mark.slow
def test_transient_seed_9_no_longer_commits_on_the_artefact():
    """Regression: the evaluation's one transient commit of the full method (seed 9, frame 5).

    Rough ground spoke against the patch in frames 0-3 (likelihood median 0.34), then two
    frames of a perfectly flat reflection lifted the footprint belief to 0.757 >= tau; the
    gate counted observations, not frames in favour. Frame-wise still commits, as it should.
    """
    (job,) = make_jobs(["transient"], [9], n_frames=12, sensitivity_seeds=0)
    job["methods"] = [m for m in job["methods"] if m["name"] in ("full", "framewise")]
    rows = {r["method"]: r for r in run_job(job)}
    assert rows["full"]["committed"] is False and rows["full"]["frames"] == 12
    assert rows["framewise"]["committed"] is True and rows["framewise"]["unsafe"] is True


@pytest.mark.slow
def test_rubble_seed_0_commits_only_clear_of_the_patch_edge():
    """Regression: the evaluation's last unsafe commit of the full method (rubble seed 0).

    With the obstacle curve's midpoint at 6 cm, the 0.1 m cells over the first 3-6.6 cm of
    rubble beside the cleared patch read steps of 5.5-8.5 cm, weak evidence *for* safe
    (likelihood 0.5-0.6) that ~50 frames accumulated to beliefs of 0.8-0.9: the region
    reached one cell past the patch edge and committed at frame 59 with a true clearance
    of 0.434 m. At 4 cm the same frames commit deeper in the patch. The old midpoint runs
    beside it so the test notices if the scene stops exercising that edge.
    """
    (job,) = make_jobs(["rubble"], [0], n_frames=66, sensitivity_seeds=0)
    job["methods"] = [m for m in job["methods"] if m["name"] == "full"]
    job["methods"].append(
        {
            "name": "midpoint_6cm",
            "kind": "pipeline",
            "param": None,
            "value": None,
            "overrides": ["likelihood.obstacle_scale_m=0.06", "crosscheck.enable=false"],
        }
    )
    job["methods"].append(
        {
            "name": "midpoint_6cm_crosscheck",
            "kind": "pipeline",
            "param": None,
            "value": None,
            "overrides": ["likelihood.obstacle_scale_m=0.06"],
        }
    )
    rows = {r["method"]: r for r in run_job(job)}
    radius = 0.95 / 2
    assert rows["midpoint_6cm"]["committed"] and rows["midpoint_6cm"]["true_clearance_m"] < radius
    # the commit cross-check refuses that edge site on its own
    assert rows["midpoint_6cm_crosscheck"]["crosscheck_refusals"] >= 1
    assert not rows["midpoint_6cm_crosscheck"]["unsafe"]
    assert rows["full"]["committed"] and not rows["full"]["unsafe"]
    assert rows["full"]["true_clearance_m"] >= radius + 0.1
