"""The readers' findings of the sixth hostile pass (hostile pass h9 6, 9, 10).

- a path that is a symbolic-link loop is said to be one (``inputs.SYMLINK_LOOP``), in one line, exit 2, as a
  source (also when the default output folder is named after it), an output and a scene (h9 6);
- a principal point far from the image centre (a corner, an edge: written as an offset from the centre?) is
  refused by the one camera check, ``geometry.camera.intrinsics_problem`` (h9 9);
- a pose file is parsed in bounded memory (h9 10).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _rec(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    return rec


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: "), err
    return err[0]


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
    assert _one_error(capsys) == f"evland3d: error: {loop}: is a symbolic link loop (it leads back to itself)"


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
