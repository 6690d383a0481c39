"""Bad input: one line 'evland3d: error: ...' naming the file or key, exit 2, no traceback.

A bad frame inside a recording is skipped, logged and counted; the run completes.
"""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from evland3d.cli import main
from evland3d.sim import scenes
from scenario_helpers import record

K_JSON = {"width": 64, "height": 48, "intrinsic_matrix": [50.0, 0, 0, 0, 50.0, 0, 32.0, 24.0, 1], "depth_scale": 1000}


def _tum(root: Path, n=1, depth=None, camera=K_JSON, gt_lines=None):
    """A tiny TUM folder: n frames of a 64x48 flat floor 2 m away."""
    (root / "depth").mkdir(parents=True)
    lines = []
    for i in range(n):
        img = np.full((48, 64), 2000, np.uint16) if depth is None else depth
        name = f"depth/{i}.{'tiff' if img.dtype.kind == 'f' else 'png'}"
        cv2.imwrite(str(root / name), img)
        lines.append(f"{1000 + 0.1 * i:.3f} {name}")
    (root / "depth.txt").write_text("# depth\n" + "\n".join(lines) + "\n")
    if camera is not None:
        (root / "camera.json").write_text(json.dumps(camera))
    if gt_lines is not None:
        (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def _fails(argv, capsys, *needles):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1, err
    assert err[0].startswith("evland3d: error: ") and "Traceback" not in err[0]
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def test_missing_folder(tmp_path, capsys):
    _fails(["process", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], capsys, "nope", "no such")


def test_missing_cloud_file(tmp_path, capsys):
    _fails(["process", str(tmp_path / "cloud.ply"), "--out", str(tmp_path / "o")], capsys, "cloud.ply")


def test_png_that_does_not_decode(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    (root / "depth" / "0.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "0.png", "decode")


def test_depth_image_of_the_wrong_size(tmp_path, capsys):
    root = _tum(tmp_path / "rec", depth=np.full((40, 60), 2000, np.uint16))
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "0.png", "60x40")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0])
def test_nan_inf_negative_depth(tmp_path, capsys, bad):
    depth = np.full((48, 64), 2000.0, np.float32)
    depth[10:20, 10:20] = bad
    root = _tum(tmp_path / "rec", depth=depth)
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "0.tiff", "NaN, inf or negative")


def test_non_positive_focal_length(tmp_path, capsys):
    cam = dict(K_JSON, intrinsic_matrix=[0.0, 0, 0, 0, 50.0, 0, 32.0, 24.0, 1])
    root = _tum(tmp_path / "rec", camera=cam)
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "camera.json", "fx=0")


def test_empty_cloud(tmp_path, capsys):
    f = tmp_path / "empty.ply"
    f.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                 "property float z\nend_header\n")
    _fails(["process", str(f), "--out", str(tmp_path / "o")], capsys, "empty.ply", "empty")


def test_malformed_groundtruth_line(tmp_path, capsys):
    root = _tum(tmp_path / "rec", gt_lines=["1000.0 0 0 2 1 0 0 0", "1000.1 0 0 2 1 0 zero 0"])
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "groundtruth.txt:2")


def test_unknown_set_key(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    _fails(["process", str(root), "--out", str(tmp_path / "o"), "--set", "belief.tua=0.8"], capsys, "belief.tua")


def test_bad_config_value_type(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    _fails(["process", str(root), "--set", "feasibility.enforce=maybe"], capsys, "feasibility.enforce")


def test_console_script_exit_code_and_single_line(tmp_path):
    exe = Path(sys.executable).with_name("evland3d")
    if not exe.exists():
        pytest.skip("the evland3d console script is not installed beside this interpreter")
    r = subprocess.run([str(exe), "process", str(tmp_path / "missing")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"evland3d: error: {tmp_path / 'missing'}: no such file or folder"]


def test_bad_frame_in_the_middle_is_skipped_counted_and_the_run_completes(tmp_path, capsys, caplog):
    rec = record(scenes.flat_floor_with_boxes(seed=0), tmp_path / "rec", n=8)
    bad = sorted((rec / "depth").iterdir())[3]
    bad.write_bytes(b"not a png")
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    frames = [json.loads(x) for x in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert len(frames) == 8
    assert frames[3]["skipped"] and bad.name in frames[3]["error"]
    assert [f["frame_index"] for f in frames if f["skipped"]] == [3]
    assert d["frames_skipped"] == 1 and d["frames_processed"] == 7
    assert d["status"] == "selected"
    assert any(bad.name in r.getMessage() for r in caplog.records if r.levelname == "WARNING")


def test_output_folder_that_is_a_file(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    (tmp_path / "taken").write_text("x")
    _fails(["process", str(root), "--out", str(tmp_path / "taken")], capsys, "taken", "cannot write")


def test_max_frames_must_be_positive(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    _fails(["process", str(root), "--max-frames", "0"], capsys, "--max-frames")
