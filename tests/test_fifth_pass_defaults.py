"""The fifth hostile pass (issue 14), its later findings: a pose that turns the camera up, defaults that
change the answer (no pose, thinning), a rule between keys applied by a command that does not use one of
them, a simulated start the camera cannot see the ground from, a source ``onboard`` cannot fly on."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
UP_HINT = "the pose turns the camera to look up"


def _copy_sample(tmp_path: Path, name: str = "rec") -> Path:
    rec = tmp_path / name
    shutil.copytree(SAMPLE, rec, ignore=shutil.ignore_patterns(".evland3d.lock"))
    return rec


def _rewrite(path: Path, line_of) -> None:
    """Each non-comment line of ``path`` through ``line_of(fields, k)`` (k counts the data lines)."""
    out, k = [], 0
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            out.append(line)
            continue
        out.append(" ".join(line_of(line.split(), k)))
        k += 1
    path.write_text("\n".join(out) + "\n")


def _one_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("evland3d: error: "), err
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


# -- finding 1: a pose that turns the camera to look up (gravity that points up, from a pose) -------------


def test_groundtruth_poses_that_turn_the_camera_up_are_refused_not_mapped_above_it(tmp_path, capsys):
    """Identity rotations in groundtruth.txt (the camera's optical z, its view, along world up): the site
    was placed 4 m above the camera, exit 0. Now every such frame is skipped, naming the pose."""
    rec = _copy_sample(tmp_path)
    _rewrite(rec / "groundtruth.txt", lambda f, k: [*f[:4], "0", "0", "0", "1"])
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    _one_error(capsys, UP_HINT, "100% of the points seen would be above the camera")


def test_one_pose_turned_up_skips_its_frame_and_the_rest_are_fused(tmp_path, capsys, caplog):
    """One flipped pose among good ones: that frame is left out, the others commit as before. In a pose file
    the flip out and back is a glitch of the pose-step check (a 180 deg turn in 0.1 s, faster than
    io.max_pose_rate_dps: hostile pass h9 4), so it is not read. Every pose turned up is the per-frame check's
    (``SitePipeline._check_pose_looks_down``: the test above, and the cloud folder's below)."""
    caplog.set_level(logging.WARNING)
    rec = _copy_sample(tmp_path)
    _rewrite(rec / "groundtruth.txt", lambda f, k: [*f[:4], "0", "0", "0", "1"] if k == 1 else f)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "site selected" in out.out
    said = [r.getMessage() for r in caplog.records]
    assert any("off the trajectory and back" in m and "180.0 deg turn" in m for m in said), said
    assert any("1 of 10 depth frames have no groundtruth pose" in m for m in said), said


def _camera_cloud(path: Path) -> None:
    """A 2 m x 2 m floor 3 m in front of the camera (its optical z), camera frame, ascii PLY."""
    u, v = np.meshgrid(np.linspace(-1, 1, 30), np.linspace(-1, 1, 30))
    pts = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, 3.0)])
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path.write_text(head + "\n".join(f"{x:.3f} {y:.3f} {z:.3f}" for x, y, z in pts) + "\n")


@pytest.mark.parametrize("quaternion, refused", [("0 0 0 1", True), ("1 0 0 0", False)])
def test_a_cloud_folders_pose_that_turns_the_camera_up_is_refused(tmp_path, capsys, quaternion, refused):
    """poses.txt beside camera-frame clouds goes through the same check: the identity (looking up) is
    refused; a half turn about x (looking down, the floor 3 m below) is read."""
    d = tmp_path / "clouds"
    d.mkdir()
    for k in range(3):
        _camera_cloud(d / f"{k:03d}.ply")
    (d / "poses.txt").write_text("".join(f"{k * 0.1:.1f} 0 0 4 {quaternion}\n" for k in range(3)))
    code = main(["process", str(d), "--out", str(tmp_path / "o"), "--no-progress"])
    if refused:
        assert code == 2
        _one_error(capsys, UP_HINT)
    else:
        assert code == 0, capsys.readouterr().err
        assert UP_HINT not in capsys.readouterr().err


# -- finding 6: no pose, no accelerometer: the static camera is announced once ---------------------------


def test_a_recording_without_poses_says_once_that_the_camera_is_taken_as_static(tmp_path, capsys, caplog):
    rec = _copy_sample(tmp_path)
    (rec / "groundtruth.txt").unlink()
    (rec / "accelerometer.txt").unlink()
    caplog.set_level(logging.WARNING)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    said = [r.getMessage() for r in caplog.records if "no camera pose with the frames" in r.getMessage()]
    assert len(said) == 1, said
    assert "as if the camera had not moved since frame 0" in said[0]
    assert "gravity from the ground plane" in said[0]


def test_a_recording_with_poses_says_nothing_of_a_static_camera(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert not [r for r in caplog.records if "no camera pose" in r.getMessage()]


# -- finding 5: thinning to rate_hz is announced; --max-frames says what it counts ------------------------


def _at_30_hz(tmp_path: Path) -> Path:
    rec = _copy_sample(tmp_path)
    for name in ("depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt"):
        _rewrite(rec / name, lambda f, k: [f"{1000 + k / 30:.6f}", *f[1:]])
    return rec


def test_a_30_hz_recording_thinned_to_rate_hz_says_so_once_and_counts_it(tmp_path, capsys, caplog):
    """The sample's frames at 30 Hz: 6 of 10 were thrown away with the default rate_hz 10 and nothing said."""
    rec = _at_30_hz(tmp_path)
    caplog.set_level(logging.WARNING)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    said = [r.getMessage() for r in caplog.records if "thinned" in r.getMessage()]
    assert len(said) == 1, said
    assert "faster than rate_hz = 10 Hz" in said[0] and "--set rate_hz=0 uses every frame" in said[0]
    assert "6 frames thinned to rate_hz" in capsys.readouterr().out
    caplog.clear()
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress", "--set", "rate_hz=0"]) == 0
    assert not [r for r in caplog.records if "thinned" in r.getMessage()]
    assert "frames thinned" not in capsys.readouterr().out


def test_max_frames_help_says_thinned_frames_count(capsys):
    assert main(["process", "--help"]) == 0
    assert "thinned to rate_hz count" in " ".join(capsys.readouterr().out.split())


# -- finding 14: a rule between keys only where both are used ------------------------------------------------


@pytest.mark.parametrize("command", ["process", "inspect"])
def test_a_minimum_range_past_the_landing_handover_is_no_error_of_a_command_that_lands_nothing(
    tmp_path, capsys, command
):
    """``cloud.min_range_m=0.5`` (a D455) was refused by process and inspect for supervisor.land_handover_m."""
    argv = [command, str(SAMPLE), "--out", str(tmp_path / "o"), "--set", "cloud.min_range_m=0.5"]
    assert main(argv + (["--no-progress"] if command == "process" else [])) == 0, capsys.readouterr().err


def test_the_handover_rule_still_holds_for_onboard(tmp_path, capsys):
    argv = ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(tmp_path / "l.jsonl")]
    assert main([*argv, "--set", "cloud.min_range_m=0.5"]) == 2
    _one_error(capsys, "supervisor.land_handover_m", "cloud.min_range_m")
    assert not (tmp_path / "l.jsonl").exists()


# -- finding 15: a simulated start the camera cannot see the ground from ----------------------------------


def test_a_simulated_start_beyond_the_cameras_range_is_refused(tmp_path, capsys):
    """``--start 0,0,40`` flew 90 s to ``no_site`` without a word (the camera sees 10 m)."""
    assert main(["simulate", "--start", "0,0,40", "--out", str(tmp_path / "s")]) == 2
    _one_error(capsys, "--start 0,0,40", "beyond the simulated camera's range (sim.camera.max_range_m = 10 m)")
    narrow = ["--set", "sim.camera.max_range_m=5"]
    assert main(["simulate", "--start", "0,0,8", *narrow, "--out", str(tmp_path / "s")]) == 2
    _one_error(capsys, "sim.camera.max_range_m = 5 m")


def test_a_camera_that_sees_nothing_is_not_called_a_frozen_stream():
    """From 40 m every image was all zero: frame 0 "no valid depth in range", then 901 frames "identical to the
    last fresh frame's (frozen stream)", which sent the operator after the wrong fault."""
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    fresh = FrameFreshness()
    empty = np.zeros((4, 6), np.float32)
    assert fresh.check(Frame(index=0, timestamp=0.0, source="cam", depth_m=empty.copy())) is None
    why = fresh.check(Frame(index=1, timestamp=0.1, source="cam", depth_m=empty.copy()))
    assert why is not None and "no valid depth" in why and "frozen" not in why
    seen = np.full((4, 6), 2.0, np.float32)
    assert fresh.check(Frame(index=2, timestamp=0.2, source="cam", depth_m=seen.copy())) is None
    why = fresh.check(Frame(index=3, timestamp=0.3, source="cam", depth_m=seen.copy()))
    assert why is not None and "(frozen stream)" in why


# -- finding 11: onboard on a source it cannot fly on -----------------------------------------------------


def test_onboard_refuses_point_clouds_before_it_logs_or_commands(tmp_path, capsys):
    """A cloud folder searched, committed, then commanded nothing and said nothing (no camera image)."""
    d = tmp_path / "clouds"
    d.mkdir()
    for k in range(3):
        _camera_cloud(d / f"{k:03d}.ply")
    log_path = tmp_path / "l.jsonl"
    assert main(["onboard", "--source", str(d), "--dry-run", "--log", str(log_path)]) == 2
    _one_error(capsys, str(d), "point clouds have no camera image", "process and inspect")
    assert not log_path.exists()
