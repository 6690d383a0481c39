"""The readers' findings of the sixth hostile pass (hostile pass h9 4, 6, 9, 10).

- a path that is a symbolic-link loop is said to be one (``inputs.SYMLINK_LOOP``, as a broken link is), in one
  line, exit 2, as a source (also when the default output folder is named after it), an output, a scene, a
  config or key file (h9 6);
- a principal point far from the image centre (a corner, an edge: written as an offset from the centre?) is
  refused by the one camera check, ``geometry.camera.intrinsics_problem`` (h9 9);
- the pose-glitch check of pose files and of poses that come with the frames bounds the rotation too
  (``io.max_pose_rate_dps``), not only the position (h9 4);
- a pose file is parsed in bounded memory (h9 10).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest
from scenario_helpers import one_error_line as _one_error
from scenario_helpers import sample_copy as _rec
from scenario_helpers import step_each as _run

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


# ------------------------------------------------------------------------------ a symbolic-link loop (h9 6)


@pytest.fixture
def loop(tmp_path, monkeypatch) -> str:
    """``of/loop``, a link to itself, with the current folder tmp_path (the default --out is relative)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "of").mkdir()
    os.symlink("loop", tmp_path / "of" / "loop")
    return "of/loop"


@pytest.mark.parametrize("argv", [["process", "{loop}", "--no-progress"], ["inspect", "{loop}"]])
def test_a_source_that_is_a_symlink_loop_is_one_line_also_with_the_default_out(loop, capsys, argv):
    """The default --out was named after Path(source).resolve(): RuntimeError: Symlink loop, a traceback."""
    assert main([a.format(loop=loop) for a in argv]) == 2
    assert _one_error(capsys) == f"evland3d: error: {loop}: symbolic link loop (it leads back to itself)"


def test_a_source_through_a_symlink_loop_names_the_loop(loop, capsys):
    assert main(["process", f"{loop}/x", "--out", "o", "--no-progress"]) == 2
    assert _one_error(capsys) == f"evland3d: error: {loop}/x: runs through a symbolic link loop ({loop})"


def test_an_output_that_is_a_symlink_loop_is_no_dangling_link(loop, capsys):
    """It was "is a dangling symbolic link (to loop)": it points to itself, not to a missing file."""
    assert main(["process", str(SAMPLE), "--out", loop, "--no-progress"]) == 2
    err = _one_error(capsys)
    assert f"{loop}: is a symbolic link loop (to loop)" in err and "dangling" not in err


@pytest.mark.parametrize("scene", ["{loop}", "{loop}/x.obj"])
def test_a_scene_that_is_a_symlink_loop_is_no_unknown_scene(loop, capsys, scene):
    """It was "unknown scene 'of/loop' (built-in: ...)": a path that is there."""
    scene = scene.format(loop=loop)
    assert main(["simulate", scene, "--out", "o"]) == 2
    err = _one_error(capsys)
    assert f"{scene}: " in err and "symbolic link loop" in err and "unknown scene" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["process", str(SAMPLE), "--out", "o", "--no-progress", "--config", "{loop}"],
        ["onboard", "--source", "{loop}", "--dry-run", "--log", "l.jsonl"],
    ],
)
def test_an_input_file_that_is_a_symlink_loop_is_said_to_be_one(loop, capsys, argv):
    assert main([a.format(loop=loop) for a in argv]) == 2
    err = _one_error(capsys)
    assert f"{loop}: symbolic link loop (it leads back to itself)" in err, err


def test_file_problem_says_what_a_loop_is(tmp_path):
    from evland3d.inputs import SYMLINK_LOOP, file_problem

    os.symlink("a", tmp_path / "b")
    os.symlink("b", tmp_path / "a")  # a -> b -> a
    assert file_problem(tmp_path / "a") == SYMLINK_LOOP
    assert file_problem(tmp_path / "a" / "f") == f"runs through a symbolic link loop ({tmp_path / 'a'})"


# ------------------------------------------------------------------------------ the principal point (h9 9)


@pytest.mark.parametrize(
    ("cx", "cy", "hint"),
    [(0, 0, True), (0, 240, False), (639.9, 240, False), (320, 480, False), (640, 480, False), (100, 240, False)],
)
def test_a_principal_point_far_from_the_centre_is_refused_naming_camera_json(tmp_path, capsys, cx, cy, hint):
    """cx = cy = 0 moved the site from (-1.95, 1.25) to (3.75, -3.75) m, cx = 639.9 to (-5.15, 1.25) m, silently."""
    rec = _rec(tmp_path)
    cam = json.loads((rec / "camera.json").read_text())
    cam["intrinsic_matrix"][6:8] = [cx, cy]
    (rec / "camera.json").write_text(json.dumps(cam))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = _one_error(capsys)
    assert err.startswith(f"evland3d: error: {rec / 'camera.json'}: principal point ("), err
    assert "far from the centre of the 640x480 image" in err or "outside the 640x480 image" in err
    assert ("offset from the centre?" in err) == hint
    assert not (tmp_path / "o" / "decision.json").exists()


@pytest.mark.parametrize(("cx", "cy"), [(320, 240), (331.388, 244.2), (160, 120), (480, 360), (318.6, 255.3)])
def test_a_principal_point_in_the_middle_half_is_read(cx, cy):
    from evland3d.geometry.camera import intrinsics_problem
    from evland3d.types import CameraIntrinsics

    assert intrinsics_problem(CameraIntrinsics(640, 480, 390, 390, cx, cy)) is None


def test_the_simulated_camera_is_held_to_the_same_principal_point_rule():
    from evland3d.config import load_config
    from evland3d.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.camera.*principal point .* far from the centre"):
        load_config(overrides=["sim.camera.width=640", "sim.camera.height=480", "sim.camera.cx=0", "sim.camera.cy=0"])


# ------------------------------------------------------------------------------ a rotation glitch (h9 4)


def _turned(q_xyzw, axis: str, deg: float):
    from scipy.spatial.transform import Rotation

    return (Rotation.from_euler(axis, deg, degrees=True) * Rotation.from_quat(q_xyzw)).as_quat()


def _glitch_groundtruth(rec: Path, axis: str, deg: float, samples=(1,)) -> None:
    """Turn the groundtruth samples ``samples`` (data lines, 0-based) by ``deg`` about ``axis``; the others stay."""
    lines = (rec / "groundtruth.txt").read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
    for k in samples:
        f = lines[data[k]].split()
        q = _turned([float(v) for v in f[4:8]], axis, deg)
        lines[data[k]] = " ".join(f[:4] + [f"{v:.9f}" for v in q])
    (rec / "groundtruth.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(("axis", "deg"), [("z", 90.0), ("y", 25.0)])
def test_one_pose_sample_turned_out_and_back_is_a_glitch_not_fused(tmp_path, caplog, axis, deg):
    """A 90 deg yaw or a 25 deg tilt of groundtruth line 5 alone (900, 250 deg/s out and back) was fused
    silently: the site moved from (-1.95, 1.25) to (-1.55, 1.65) m or (0.35, 1.35) m."""
    rec, clean = _rec(tmp_path), tmp_path / "clean"
    _glitch_groundtruth(rec, axis, deg)
    assert main(["process", str(SAMPLE), "--out", str(clean), "--no-progress"]) == 0
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    err = caplog.text
    assert f"{rec / 'groundtruth.txt'}: 1 pose(s) off the trajectory and back" in err
    assert f"line 5: a {deg:.1f} deg turn in 0.100 s from line 4, more than io.max_pose_rate_dps = 180 deg/s" in err
    a = json.loads((clean / "decision.json").read_text())
    b = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert a["status"] == b["status"] == "selected"
    assert a["site"]["center_world"][:2] == pytest.approx(b["site"]["center_world"][:2], abs=0.11)
    assert a["site"]["radius_m"] == pytest.approx(b["site"]["radius_m"], abs=0.05)
    frames = [json.loads(ln) for ln in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    assert not any(f.get("index") == 1 and f.get("skipped") is False for f in frames)


def test_a_turn_that_stays_is_refused_naming_the_rate_key(tmp_path):
    from evland3d.errors import SourceError
    from evland3d.io.common import read_tum_trajectory

    rec = _rec(tmp_path)
    _glitch_groundtruth(rec, "z", 90.0, samples=range(3, 10))  # turned at line 7 and never back
    with pytest.raises(SourceError, match=r"line 7: a 90\.0 deg turn .* io\.max_pose_rate_dps = 180 deg/s\).*raise "):
        read_tum_trajectory(rec / "groundtruth.txt")
    stamps, _T, glitch = read_tum_trajectory(rec / "groundtruth.txt", max_rate_dps=1000.0)  # 900 deg/s: read
    assert not glitch.any() and len(stamps) == 10


def test_a_steady_fast_turn_is_no_glitch(tmp_path):
    """150 deg/s of yaw at 100 Hz (a quick pirouette), with 0.3 deg of noise on each sample: all read."""
    import numpy as np

    from evland3d.io.common import read_tum_trajectory

    rng = np.random.default_rng(0)
    lines = []
    for k in range(300):
        q = _turned([1, 0, 0, 0], "z", 1.5 * k + rng.normal(0, 0.3))
        lines.append(f"{1000 + 0.01 * k:.6f} 0 0 4 " + " ".join(f"{v:.9f}" for v in q))
    (tmp_path / "gt.txt").write_text("\n".join(lines) + "\n")
    assert not read_tum_trajectory(tmp_path / "gt.txt")[2].any()


def test_a_cloud_folders_poses_txt_is_held_to_the_same_rotation_bound(tmp_path, caplog):
    """cc/rot (line 3 of poses.txt yawed 90 deg) was committed at the glitched frame, 1 m off."""
    from evland3d.io.registry import open_source

    folder = tmp_path / "c"
    folder.mkdir()
    ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    for k in range(6):
        (folder / f"{k:02d}.ply").write_text(ply + "0 0 4\n1 0 4\n0 1 4\n")
    lines = [f"{1000 + 0.1 * k:.6f} 0 0 4 1 0 0 0" for k in range(6)]
    lines[2] = "1000.200000 0 0 4 " + " ".join(f"{v:.9f}" for v in _turned([1, 0, 0, 0], "z", 90.0))
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING), open_source(str(folder)) as reader:
        assert reader.pose_glitch.tolist() == [False, False, True, False, False, False]
    assert "poses.txt: 1 pose(s) off the trajectory and back" in caplog.text and "90.0 deg turn" in caplog.text


def _turned_frame(i: int, deg: float = 0.0, axis: str = "z"):
    """A good 10 Hz frame ``i`` looking down from 3 m, its pose turned ``deg`` about its own ``axis``."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from evland3d.types import Frame

    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = 3.0
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    g = (np.arange(70) - 35) * 0.04
    x, y = np.meshgrid(g, g)
    z = 3.0 + np.random.default_rng(i).normal(0, 0.003, x.shape)
    return Frame(
        index=i,
        timestamp=0.1 * i,
        source="live",
        points=np.column_stack((x.ravel(), y.ravel(), z.ravel())),
        T_world_cam=T,
    )


@pytest.mark.parametrize(("axis", "deg"), [("z", 90.0), ("x", 25.0)])
def test_a_live_pose_turned_out_and_back_is_skipped_and_changes_nothing(axis, deg):
    """A pose that comes with the frames (a bag's tf, the link's attitude) turned for two frames and back:
    the position-only step check fused them; now they are skipped naming the turn, the belief as without."""

    from evland3d.config import Config
    from evland3d.pipeline import SitePipeline

    frames = [_turned_frame(i) for i in range(3)] + [_turned_frame(i, deg, axis) for i in (3, 4)]
    frames += [_turned_frame(i) for i in (5, 6, 7)]
    p, clean = SitePipeline(Config()), SitePipeline(Config())
    said = _run(p, frames)
    assert said[:3] == ["ok"] * 3 and said[5:] == ["ok"] * 3, said
    assert f"{deg:.1f} deg from frame 2's" in said[3] and "faster than io.max_pose_rate_dps = 180 deg/s" in said[3]
    assert f"still {deg:.1f} deg off frame 2's" in said[4]
    _run(clean, frames[:3] + frames[5:])
    for k in clean.grid.layers:
        assert clean.grid.layers[k].tobytes() == p.grid.layers[k].tobytes(), k


def test_a_live_turn_that_stays_is_a_reset():
    from evland3d.config import Config
    from evland3d.errors import SourceError
    from evland3d.pipeline import SitePipeline

    p = SitePipeline(Config())
    assert _run(p, [_turned_frame(i) for i in range(3)]) == ["ok"] * 3
    assert all("90.0 deg" in s for s in _run(p, [_turned_frame(i, 90.0) for i in range(3, 12)]))
    with pytest.raises(SourceError, match=r"pose jumped 90\.0 deg at frame 3 and stayed off for 1\.0 s"):
        p.step(_turned_frame(13, 90.0))


@pytest.mark.parametrize("value", ["0", "-1", "2001", "nan", "inf"])
def test_the_turn_rate_bound_is_range_checked(value):
    from evland3d.config import load_config
    from evland3d.errors import ConfigError

    with pytest.raises(ConfigError, match=r"io\.max_pose_rate_dps"):
        load_config(None, [f"io.max_pose_rate_dps={value}"])
    assert load_config(None, ["io.max_pose_rate_dps=500"]).io.max_pose_rate_dps == 500


# ------------------------------------------------------------------------------ a pose file's size (h9 10)


def test_a_pose_file_of_more_than_max_poses_lines_is_refused_before_it_is_parsed(tmp_path):
    """9.5 M poses (247 MB, under the 256 MiB metadata bound) took 54 s and 4.2 GB: an OOM kill on a companion.
    Now a file of more than MAX_POSES lines is one SourceError, found by counting its lines, not parsing them."""
    import time
    import tracemalloc

    from evland3d.errors import SourceError
    from evland3d.io.common import MAX_POSES, read_tum_trajectory

    gt = tmp_path / "groundtruth.txt"
    line = "1000.000001 0 0 4 1 0 0 0\n"
    gt.write_text("# timestamp tx ty tz qx qy qz qw\n" + line * (MAX_POSES + 1))
    size = gt.stat().st_size
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(SourceError) as exc:
            read_tum_trajectory(gt)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(exc.value).startswith(f"{gt}: about 1,000,001 lines, more than 1,000,000 poses: no recording")
    assert peak < 3 * size, (peak, size)  # the text (bytes, then str), never the parsed table
    assert time.perf_counter() - t0 < 20


def test_a_pose_file_at_the_bound_is_read_and_one_larger_than_its_bytes_is_refused(tmp_path, monkeypatch):
    from evland3d.errors import SourceError
    from evland3d.io import common

    gt = tmp_path / "groundtruth.txt"
    gt.write_text("# comment\n\n" + "".join(f"{1000 + 0.01 * k:.6f} 0 0 4 1 0 0 0\n" for k in range(1000)))
    monkeypatch.setattr(common, "MAX_POSES", 1000)
    assert len(common.read_tum_trajectory(gt)[0]) == 1000  # comments and blank lines are not counted
    monkeypatch.setattr(common, "MAX_POSES", 999)
    with pytest.raises(SourceError, match="more than 999 poses"):
        common.read_tum_trajectory(gt)
    monkeypatch.setattr(common, "MAX_POSE_FILE_BYTES", 10 << 10)
    with pytest.raises(SourceError, match=r"larger than 0 MiB, more than a file of 999 poses"):
        common.read_tum_trajectory(gt)
