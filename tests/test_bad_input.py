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
from scenario_helpers import record

from evland3d.cli import main
from evland3d.sim import scenes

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
    f.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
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


@pytest.mark.slow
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
    _fails(["process", str(root), "--out", str(tmp_path / "taken")], capsys, "taken", "is a file, not a folder")


def test_max_frames_must_be_positive(tmp_path, capsys):
    root = _tum(tmp_path / "rec")
    _fails(["process", str(root), "--max-frames", "0"], capsys, "--max-frames")


# -- classes of hostile input (RELIABILITY.md "Hostile input"): every member one line, exit 2 -------------


def _good_rec(tmp_path):
    return _tum(tmp_path / "rec", gt_lines=["1000.0 0 0 2 1 0 0 0"])


@pytest.mark.parametrize("name", ["camera.json", "groundtruth.txt", "accelerometer.txt", "rgb.txt"])
@pytest.mark.parametrize("kind", ["folder", "dangling link", "device"])
def test_metadata_that_is_there_but_not_a_file_is_an_error_naming_it(tmp_path, capsys, name, kind):
    root = _tum(tmp_path / "rec")
    p = root / name
    p.unlink(missing_ok=True)
    if kind == "folder":
        p.mkdir()
    elif kind == "dangling link":
        p.symlink_to(tmp_path / "gone")
    else:
        p.symlink_to("/dev/null")
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, name)


@pytest.mark.parametrize("kind", ["folder", "dangling link"])
def test_poses_txt_beside_clouds_that_is_not_a_file_is_an_error(tmp_path, capsys, kind):
    d = tmp_path / "clouds"
    d.mkdir()
    (d / "0.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 1\n"
    )
    (d / "poses.txt").mkdir() if kind == "folder" else (d / "poses.txt").symlink_to(tmp_path / "gone")
    _fails(["process", str(d), "--out", str(tmp_path / "o")], capsys, "poses.txt")


@pytest.mark.parametrize(
    "K, needle",
    [
        ([50.0, 0, 32.0, 0, 50.0, 24.0, 0, 0, 1], "row-major"),
        ("50 0 0 0 50 0 32 24 1", "9 numbers"),
        (["50", 0, 0, 0, 50, 0, 32, 24, 1], "9 numbers"),
        ([50.0, 0, 0, 0, 50.0, 0, 32.0, 24.0, True], "9 numbers"),
        ([50.0, 0, 0, 0, 50.0, 0, 32.0, 24.0, 2], "column-major"),
        ([10**400, 0, 0, 0, 50.0, 0, 32.0, 24.0, 1], "too large"),
        ([50.0, 0, 0, 0, 50.0, 0, 1e9, 24.0, 1], "principal point"),
    ],
)
def test_implausible_intrinsic_matrix_is_an_error(tmp_path, capsys, K, needle):
    root = _tum(tmp_path / "rec", camera=dict(K_JSON, intrinsic_matrix=K))
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "camera.json", needle)


@pytest.mark.parametrize(
    "text",
    [
        '{"width": 64, "height": 48, "intrinsic_matrix": [50, 0, 0, 0, 50, 0, 32, 24, 1]}',
        '{"width": 1e400, "height": 48}',
        '{"width": ' + "9" * 5000 + "}",
        "[" * 100000 + "]" * 100000,
        '"just a string"',
        '{"depth_scale": "1000"}',
    ],
)
def test_camera_json_without_depth_scale_overflowing_or_nested_is_an_error(tmp_path, capsys, text):
    root = _tum(tmp_path / "rec")
    (root / "camera.json").write_text(text)
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "camera.json")


@pytest.mark.parametrize(
    "line, needle",
    [
        ("1000.0 0 0 2 1e200 1e200 0 0", "unit quaternion"),
        ("1000.0 1e25 0 2 1 0 0 0", "beyond"),
        ("1000.0 0 0 2 1e400 0 0 0", "finite"),
    ],
)
def test_overflowing_pose_in_groundtruth_is_an_error(tmp_path, capsys, line, needle):
    root = _tum(tmp_path / "rec", gt_lines=[line])
    _fails(["process", str(root), "--out", str(tmp_path / "o")], capsys, "groundtruth.txt:1", needle)


def test_without_camera_json_the_tum_default_is_announced(tmp_path, caplog):
    root = _tum(tmp_path / "rec", camera=None)
    from evland3d.io.tum import TumReader

    TumReader(root)
    assert [r.levelname for r in caplog.records if "no camera.json" in r.getMessage()] == ["WARNING"]


BOMB = (
    "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 9) if p else '1, 1, 1, 1, 1, 1, 1, 1, 1'}]\n"
        for p, c in zip([None] + list("abcdefgh"), "abcdefghi")
    )
    + "belief: {tau: *i}\n"
)


@pytest.mark.parametrize(
    "content, needle",
    [
        (BOMB, "aliases"),
        ("a: " + "[" * 50000, "YAML"),
        ("belief: {tau: " + "9" * 5000 + "}", "digits"),
        ("seed: 99999999999999999999", "seed"),
        ("gravity: {ransac_iterations: 4000000000}", "ransac_iterations"),
        ("cues: {flatness_window_m: 1e6}", "flatness_window_m"),
        ("cues: {obstacle_radius_m: 1e6}", "obstacle_radius_m"),
        ("cloud: {max_range_m: 1e9}", "max_range_m"),
        ("sim: {camera: {width: 100000}}", "sim.camera.width"),
    ],
)
def test_config_file_bombs_and_extreme_values_are_one_line_within_seconds(tmp_path, capsys, content, needle):
    import time

    cfg = tmp_path / "c.yaml"
    cfg.write_text(content)
    t0 = time.monotonic()
    _fails(["process", str(_good_rec(tmp_path)), "--config", str(cfg), "--out", str(tmp_path / "o")], capsys, needle)
    assert time.monotonic() - t0 < 60  # a hang guard (a bomb took minutes), not a speed target


@pytest.mark.parametrize(
    "override, needle",
    [
        ("belief.tau=[&a [1, 1], *a, *a]", "belief.tau"),
        ("belief.tau=" + "[" * 5000, "belief.tau"),
        ("likelihood.w_f=" + "9" * 400, "likelihood.w_f"),
        ("seed=-1", "seed"),
        ("rate_hz=1e9", "rate_hz"),
        ("cues.slope_window_m=1e6", "slope_window_m"),
        ("belief.min_frames=100000", "min_frames"),
    ],
)
def test_set_bombs_and_extreme_values_are_one_line(tmp_path, capsys, override, needle):
    line = _fails(
        ["process", str(_good_rec(tmp_path)), "--set", override, "--out", str(tmp_path / "o")], capsys, needle
    )
    assert len(line) < 400


def test_yaml_1_1_exponent_floats_are_numbers(tmp_path):
    from evland3d.config import load_config

    assert load_config(None, ["likelihood.flatness_scale_m=4e-2", "belief.tau=8E-1"]).belief.tau == 0.8
    cfg = tmp_path / "c.yaml"
    cfg.write_text("likelihood: {obstacle_scale_m: 5e-2}\n")
    assert load_config(cfg).likelihood.obstacle_scale_m == 0.05


@pytest.mark.parametrize(
    "path, needle", [("/dev/null", None), ("/dev/zero", "1 MiB"), ("dir", "folder"), ("dangling", "not found")]
)
def test_config_paths_that_are_not_config_files(tmp_path, capsys, path, needle):
    if path == "dir":  # beside --out, not holding it (an output inside an input folder is refused first)
        (tmp_path / "cfgdir").mkdir()
        path = str(tmp_path / "cfgdir")
    elif path == "dangling":
        (tmp_path / "l.yaml").symlink_to(tmp_path / "gone")
        path = str(tmp_path / "l.yaml")
    argv = ["process", str(_good_rec(tmp_path)), "--config", path, "--out", str(tmp_path / "o"), "--no-progress"]
    if needle is None:  # an empty config: the defaults
        assert main(argv) == 0
    else:
        _fails(argv, capsys, needle)


def test_a_folder_named_bag_is_not_called_a_ply_folder(tmp_path, capsys):
    (tmp_path / "x.bag").mkdir()
    line = _fails(["process", str(tmp_path / "x.bag"), "--out", str(tmp_path / "o")], capsys, "x.bag", "folder")
    assert "PLY" not in line and ".ply" not in line


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "--seed", "-1"], "--seed"),
        (["simulate", "--seed", str(2**40)], "--seed"),
        (["simulate", "--record", "/proc/evland3d_nope", "--set", "sim.duration_limit_s=0.2"], "/proc/evland3d_nope"),
        (["onboard", "--source", "x", "--dry-run", "--signing-key", "/dev/zero"], "4096"),
    ],
)
def test_command_options_that_used_to_give_a_traceback(tmp_path, capsys, argv, needle):
    if argv[0] == "simulate" and "--out" not in argv:
        argv = argv + ["--out", str(tmp_path / "o")]
    if argv[0] == "onboard":
        argv[2] = str(_good_rec(tmp_path))
        argv += ["--log", str(tmp_path / "log.jsonl")]
    _fails(argv, capsys, needle)


@pytest.mark.parametrize(
    "mesh, needle",
    [
        (
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1e20 0 0\n0 1 0\n3 0 1 2\n",
            "10000 m",
        ),
    ],
)
def test_scene_mesh_with_huge_coordinates_is_one_line(tmp_path, capsys, mesh, needle):
    f = tmp_path / "m.ply"
    f.write_text(mesh)
    _fails(["simulate", str(f), "--out", str(tmp_path / "o")], capsys, "m.ply", needle)


def test_scene_mesh_larger_than_the_limit_is_refused_before_reading(tmp_path, capsys, monkeypatch):
    from evland3d.sim.scenes import mesh_file

    monkeypatch.setattr(mesh_file, "MAX_MESH_FILE_BYTES", 1000)
    f = tmp_path / "m.ply"
    f.write_bytes(b"ply\n" + b" " * 2000)
    _fails(["simulate", str(f), "--out", str(tmp_path / "o")], capsys, "m.ply", "MiB")


@pytest.mark.slow
def test_decoder_noise_does_not_reach_stderr(tmp_path):
    """libpng / RPly print on the process's stderr themselves: a real subprocess sees only the one line."""
    root = _tum(tmp_path / "rec")
    png = root / "depth" / "0.png"
    b = bytearray(png.read_bytes())
    for k in range(60, len(b) - 12, 7):
        b[k] ^= 0x5A
    png.write_bytes(bytes(b))
    ply = tmp_path / "bad.ply"
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 x\n1 1 1\n2 2 2\n"
    )
    for src in (root, ply):
        r = subprocess.run(
            [sys.executable, "-m", "evland3d", "process", str(src), "--out", str(tmp_path / "o"), "--no-progress"],
            capture_output=True,
            text=True,
            timeout=120,
            env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)},
        )
        assert r.returncode == 2, r.stderr
        noise = [l for l in r.stderr.splitlines() if not l.startswith(("evland3d: error: ", "WARNING evland3d."))]
        assert noise == [], r.stderr
