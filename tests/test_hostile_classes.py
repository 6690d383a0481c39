"""Hostile inputs and faults by class (RELIABILITY.md "Hostile input and faults, by class", second pass).

Each test draws or lists the members of one class, so a new member goes through the same guard:
- inputs that are no regular file (FIFO, socket, folder, dangling link) in every role a file is read in:
  one typed error naming the file and what it is, within seconds (a FIFO used to block forever);
- a folder on the way that cannot be searched: one line, not a traceback;
- stop signals: SIGTERM, SIGHUP (a closed terminal, a dropped SSH session) and SIGINT stop every run like
  Ctrl-C (exit 130, what was computed kept, the vehicle held), also when a library turned the interrupt
  into another exception;
- a recording of only bad frames: one error line, whatever makes the frames bad; skip warnings bounded;
- writers: a second writer of one log, a FIFO that nothing reads; result files' permissions;
- ROS 2 sqlite3 bags: a read leaves the bag folder byte- and listing-identical, whatever its path holds;
- numbers: implausible cameras (camera.json and the simulated one), config keys that would lift a safety
  limit or switch a failsafe off, duplicate YAML keys, command-line sizes and positions.
- issue 14: cloud headers without x, y or z; pose files that repeat a timestamp with another pose or jump
  faster than io.max_pose_speed_mps; ROS 2 bag folders whose metadata.yaml or storage is no regular file;
  bag errors (unusable CameraInfo, a corrupt compressedDepth PNG) in one line naming the bag; outputs
  through a dangling link, whole-file results on a full disk, signing key files that hold no key, two runs
  into one --live-record, a stopped evaluation's finished jobs, a --scheduler where no Dask scheduler
  answers; output paths the system refuses (a component too long, a file where a folder is needed);
  the user's data under a result name (never removed); output folders of every command locked and
  cleared (evaluate, sitl); trajectory.csv on a full disk (whole rows); every pair of a run's paths
  (cli.PATH_OPTIONS, read against the parser): no output is an input or another output.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import json
import os
import shutil
import signal
import socket
import sqlite3
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.errors import ConfigError, EvlandError, FrameError, OutputError, SourceError
from evland3d.io.registry import open_source

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@contextlib.contextmanager
def _within(seconds: int):
    """Fail (instead of hanging the suite) if the block takes longer than ``seconds``."""

    def boom(signum, frame):
        raise AssertionError(f"took longer than {seconds} s (a hang)")

    previous = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert "Traceback" not in err
    return lines[0]


def _make(kind: str, path: Path) -> str:
    """Put something that is no regular file at ``path``; returns the phrase that must name it."""
    if kind == "fifo":
        os.mkfifo(path)
        return "FIFO"
    if kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.close()
        return "socket"
    if kind == "folder":
        path.mkdir()
        return "folder"
    os.symlink(path.parent / "nowhere", path)
    return "broken symbolic link"


KINDS = ["fifo", "socket", "folder", "dangling"]


def _tum_copy(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    return rec


# --------------------------------------------------------------------------------------------- inputs


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("role", ["camera.json", "depth.txt", "groundtruth.txt", "accelerometer.txt", "rgb.txt"])
def test_tum_metadata_that_is_no_regular_file_is_one_error_naming_it(tmp_path, role, kind):
    rec = _tum_copy(tmp_path)
    (rec / role).unlink()
    what = _make(kind, rec / role)
    with _within(10), pytest.raises(SourceError) as exc:
        open_source(str(rec))
    assert str(rec / role) in str(exc.value) and what in str(exc.value), exc.value


@pytest.mark.parametrize("kind", KINDS)
def test_a_listed_depth_image_that_is_no_regular_file_skips_that_frame_naming_it(tmp_path, kind):
    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    first.unlink()
    what = _make(kind, first)
    with _within(10):
        reader = open_source(str(rec))
        with pytest.raises(FrameError, match=what) as exc:
            reader.read(0)
        assert str(first) in str(exc.value)
        assert reader.read(1).depth_m is not None  # the others are read
        reader.close()


@pytest.mark.parametrize("kind", KINDS)
def test_a_cloud_file_that_is_no_regular_file_skips_that_frame(tmp_path, kind):
    from evland3d.io.cloud import read_cloud_points

    what = _make(kind, tmp_path / "a.ply")
    with _within(10), pytest.raises(FrameError, match=what):
        read_cloud_points(tmp_path / "a.ply")


@pytest.mark.parametrize("kind", ["fifo", "socket"])
@pytest.mark.parametrize("name", ["x.ply", "x.pcd", "x.bag", "x.db3", "x.mcap", "x"])
def test_a_source_that_is_no_regular_file_is_one_error_saying_what_it_is(tmp_path, kind, name):
    """A FIFO named x.ply was "no such file or folder"; one named x was an "unknown source type"."""
    what = _make(kind, tmp_path / name)
    with _within(10), pytest.raises(SourceError, match=what) as exc:
        open_source(str(tmp_path / name))
    assert str(tmp_path / name) in str(exc.value)


def test_a_live_record_that_is_a_fifo_is_one_line_at_once(tmp_path):
    pytest.importorskip("foxglove")
    from evland3d.live import LiveView

    os.mkfifo(tmp_path / "view.mcap")
    with _within(10), pytest.raises(OutputError, match="FIFO"):
        LiveView(load_config(), None, str(tmp_path / "view.mcap"))


@pytest.mark.parametrize("kind", KINDS)
def test_a_config_file_that_is_no_regular_file_is_one_config_error(tmp_path, kind):
    _make(kind, tmp_path / "c.yaml")
    with _within(10), pytest.raises(ConfigError, match=str(tmp_path / "c.yaml")):
        load_config(tmp_path / "c.yaml")


@pytest.mark.parametrize("kind", KINDS)
def test_a_signing_key_that_is_no_regular_file_is_one_error(tmp_path, kind):
    from evland3d.execution.mavlink_link.signing import load_signing_key

    what = _make(kind, tmp_path / "key")
    with _within(10), pytest.raises(EvlandError) as exc:
        load_signing_key(tmp_path / "key")
    assert str(tmp_path / "key") in str(exc.value)
    if kind != "dangling":
        assert what in str(exc.value), exc.value


@pytest.mark.slow
def test_a_fifo_config_through_the_cli_is_one_line_within_seconds(tmp_path):
    os.mkfifo(tmp_path / "c.yaml")
    p = subprocess.run(
        [sys.executable, "-m", "evland3d", "process", str(SAMPLE), "--config", str(tmp_path / "c.yaml")],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert p.returncode == 2
    assert "FIFO" in _one_line(p.stderr)


def _unprivileged() -> list[str] | None:
    """A command prefix that drops root (permissions mean nothing to root), [] if not root, None if impossible."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    return [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]


@pytest.mark.slow
@pytest.mark.skipif(_unprivileged() is None, reason="running as root without setpriv")
@pytest.mark.parametrize(
    "target, mode, expect",
    [
        ("depth", 0, "cannot be accessed (Permission denied)"),  # the images cannot be reached
        (".", 0, "cannot be accessed (Permission denied)"),  # nor anything in the recording
        (".", 0o311, None),  # searchable, not listable: every file is named in depth.txt, so it works
    ],
)
def test_a_folder_that_cannot_be_searched_is_one_line_not_a_traceback(target, mode, expect):
    top = Path(tempfile.mkdtemp(prefix="evland3d-perm-"))  # not under pytest's 0700 tmp: the other user reads it
    rec = top / "rec"
    try:
        os.chmod(top, 0o755)
        shutil.copytree(SAMPLE, rec)
        for p in [rec, *rec.rglob("*")]:
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
        (top / "out").mkdir()
        os.chmod(top / "out", 0o777)
        os.chmod(rec / target, mode)
        p = subprocess.run(
            [
                *_unprivileged(),
                sys.executable,
                "-m",
                "evland3d",
                "process",
                str(rec),
                "--out",
                str(top / "out" / "o"),
                "--no-progress",
            ],
            env=dict(ENV, HOME=str(top / "out"), MPLCONFIGDIR=str(top / "out")),
            capture_output=True,
            text=True,
            timeout=120,
            cwd=top,
        )
        if expect is None:
            assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        else:
            assert p.returncode == 2, p.stderr
            line = _one_line(p.stderr)
            assert expect in line and str(rec / target).rstrip("/.") in line, line
    finally:
        os.chmod(rec / target, 0o755)
        shutil.rmtree(top)


# ------------------------------------------------------------------------- clouds without a coordinate


def _cloud_without(path: Path, fmt: str, missing: str) -> None:
    """A 20-point cloud whose header declares the coordinates other than ``missing`` (and an intensity)."""
    names = [c for c in ("x", "y", "z") if c != missing] + ["intensity"]
    rows = np.arange(20 * len(names), dtype="<f4").reshape(20, len(names))
    text = "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in rows)
    binary = fmt.endswith("binary")
    if fmt.startswith("ply"):
        head = (
            f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex 20\n"
            + "".join(f"property float {n}\n" for n in names)
            + "end_header\n"
        )
    else:
        k = len(names)
        head = (
            f"VERSION 0.7\nFIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
            f"COUNT {' '.join(['1'] * k)}\nWIDTH 20\nHEIGHT 1\nPOINTS 20\nDATA {'binary' if binary else 'ascii'}\n"
        )
    path.write_bytes(head.encode() + (rows.tobytes() if binary else text.encode()))


@pytest.mark.parametrize("missing", ["x", "y", "z"])
@pytest.mark.parametrize("fmt", ["ply_ascii", "ply_binary", "pcd_ascii", "pcd_binary"])
def test_a_cloud_header_without_a_coordinate_is_refused_before_open3d_reads_it(tmp_path, monkeypatch, fmt, missing):
    """A binary PLY with x and y only was read by Open3D with uninitialised z (processed, exit 0): refused from
    the header, naming the file and the coordinate."""
    import open3d as o3d

    from evland3d.io.cloud import read_cloud_points

    path = tmp_path / f"cloud.{fmt[:3]}"
    _cloud_without(path, fmt, missing)

    def never(*args, **kwargs):
        raise AssertionError("Open3D was asked to read a cloud whose header lacks a coordinate")

    monkeypatch.setattr(o3d.io, "read_point_cloud", never)
    with pytest.raises(FrameError, match=f"has no {missing} property") as exc:
        read_cloud_points(path)
    assert str(path) in str(exc.value)


def test_a_cloud_without_z_is_one_line_and_exit_2_at_the_cli(tmp_path, capsys):
    _cloud_without(tmp_path / "xy.ply", "ply_binary", "z")
    assert main(["process", str(tmp_path / "xy.ply"), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(tmp_path / "xy.ply") in line and "has no z property" in line, line


# ---------------------------------------------------------------------------------- pose files' poses


def _pose_file(tmp_path: Path, role: str, lines: list[str]) -> tuple[Path, Path]:
    """(recording, its pose file): a TUM copy with ``lines`` as groundtruth.txt, or a folder of 13 clouds
    with ``lines`` as poses.txt."""
    if role == "groundtruth.txt":
        rec = _tum_copy(tmp_path)
    else:
        rec = tmp_path / "clouds"
        rec.mkdir()
        for i in range(len(lines)):
            (rec / f"{i:03d}.ply").write_text(
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                "end_header\n0 0 2\n1 0 2\n0 1 2\n"
            )
    (rec / role).write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(line + "\n" for line in lines))
    return rec, rec / role


def _trajectory(n: int = 13, dt: float = 0.1) -> list[list[float]]:
    """A 1 m/s straight flight at 4 m, looking down: [t, x, y, z, qx, qy, qz, qw] per sample."""
    return [[1000.0 + dt * i, 0.1 * i, 0.0, 4.0, 1.0, 0.0, 0.0, 0.0] for i in range(n)]


def _lines(samples) -> list[str]:
    return [" ".join(f"{v:.6f}" for v in s) for s in samples]


ROLES = ["groundtruth.txt", "poses.txt"]


@pytest.mark.parametrize("role", ROLES)
def test_a_timestamp_repeated_with_another_pose_is_one_error_naming_the_line(tmp_path, role):
    """Was accepted silently (the frame took whichever pose sorted first)."""
    samples = _trajectory(12)
    other = list(samples[5])
    other[1] += 3.0
    lines = _lines(samples[:6] + [other] + samples[6:])  # line 8 repeats line 7's timestamp
    rec, pose_file = _pose_file(tmp_path, role, lines)
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    assert f"{pose_file}:8: timestamp" in str(exc.value) and "repeats line 7 with another pose" in str(exc.value)


def test_a_timestamp_repeated_with_the_same_pose_is_no_contradiction(tmp_path):
    samples = _trajectory(12)
    lines = _lines(samples[:6] + [samples[5]] + samples[6:])
    open_source(str(_pose_file(tmp_path / "a", "groundtruth.txt", lines)[0])).close()  # TUM: harmless
    (tmp_path / "b").mkdir()
    with pytest.raises(SourceError, match="timestamps must increase"):  # one pose per cloud file: as before
        open_source(str(_pose_file(tmp_path / "b", "poses.txt", lines)[0]))


@pytest.mark.parametrize("glitch", [1, 3])  # samples off the trajectory: a marker swap, an occlusion
@pytest.mark.parametrize("role", ROLES)
def test_a_pose_glitch_out_and_back_is_announced_once_and_its_frames_skipped(tmp_path, caplog, role, glitch):
    """Poses jumping 4 m in 0.1 s and back were used (a frame fused 4 m off): a motion-capture glitch is
    common, so the recording is kept; the glitch's samples are not used, said in one warning, and frames
    without another pose within 20 ms are skipped (FrameError) like any frame without a pose."""
    samples = _trajectory()
    for s in samples[4 : 4 + glitch]:
        s[1] += 4.0
    rec, pose_file = _pose_file(tmp_path, role, _lines(samples))
    with caplog.at_level("WARNING"):
        reader = open_source(str(rec))
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "trajectory" in r.getMessage()]
    assert len(warned) == 1 and str(pose_file) in warned[0], warned
    assert f"{glitch} pose(s) off the trajectory" in warned[0] and "line 6: 4.10 m in 0.100 s from line 5" in warned[0]
    with reader:
        for i in range(len(reader)):
            if 4 <= i < 4 + glitch:
                with pytest.raises(FrameError):
                    reader.read(i)
            else:
                T = reader.read(i).T_world_cam
                assert T is not None and abs(T[0, 3] - 0.1 * i) < 1e-6


@pytest.mark.parametrize("role", ROLES)
def test_a_pose_jump_that_stays_is_one_error_naming_the_line(tmp_path, role):
    """Two trajectories in one file (a restarted SLAM, two recordings joined): no map can hold both."""
    samples = _trajectory()
    for s in samples[6:]:
        s[2] += 4.0
    rec, pose_file = _pose_file(tmp_path, role, _lines(samples))
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    msg = str(exc.value)
    assert msg.startswith(f"{pose_file}: the pose jumps and does not come back") and "line 8: 4.00 m" in msg, msg


def test_a_fast_but_plausible_flight_and_pose_noise_are_accepted(tmp_path):
    """15 m/s at 200 Hz with 2 cm noise on every sample: no glitch."""
    from evland3d.geometry.checks import pose_jumps

    rng = np.random.default_rng(0)
    t = np.arange(400) * 0.005
    p = np.c_[15.0 * t, np.zeros_like(t), np.full_like(t, 4.0)] + rng.normal(0.0, 0.02, (400, 3))
    glitch, stays = pose_jumps(t, p, 20.0)
    assert stays is None and not glitch.any()


@pytest.mark.parametrize("value", ["0", "-1", "1e3", ".nan", ".inf"])
def test_a_pose_speed_bound_out_of_range_is_refused(value):
    with pytest.raises(ConfigError, match="io.max_pose_speed_mps"):
        load_config(None, [f"io.max_pose_speed_mps={value}"])


def test_a_pose_speed_bound_comes_from_the_io_config(tmp_path):
    samples = _trajectory()
    for s in samples[6:]:
        s[2] += 4.0  # 40 m/s for one step
    rec, _ = _pose_file(tmp_path, "groundtruth.txt", _lines(samples))
    cfg = load_config(None, ["io.max_pose_speed_mps=50"])
    open_source(str(rec), io_cfg=cfg.io).close()


# ---------------------------------------------------------------------------- ROS 2 bag folders' files


def _small_bag(path: Path, fmt: str = "mcap", fx: float = 20.0) -> Path:
    """A 3-frame bag of standard messages (the repo's writer); ``fx`` goes into every CameraInfo."""
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    with RosBagRecorder(path, CameraIntrinsics(16, 12, fx, fx, 8.0, 6.0), fmt=fmt) as rec:
        for i in range(3):
            rec.add(1.0 + 0.1 * i, np.full((12, 16), 2.0, np.float32))
    return path


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("part", ["metadata.yaml", "storage"])
@pytest.mark.parametrize("fmt", ["mcap", "sqlite3"])
def test_a_ros2_bag_whose_metadata_or_storage_is_no_regular_file_is_one_line_naming_the_bag(tmp_path, fmt, part, kind):
    """metadata.yaml a folder, FIFO or dangling link: "folder holds no .ply or .pcd files" (the bag taken for a
    cloud folder); the .mcap / .db3 a FIFO: rosbags blocked for ever (**fixed**)."""
    bag = _small_bag(tmp_path / "bag", fmt)
    target = (
        bag / "metadata.yaml"
        if part == "metadata.yaml"
        else next(bag.glob("*.mcap"))
        if fmt == "mcap"
        else next(bag.glob("*.db3"))
    )
    target.unlink()
    what = _make(kind, target)
    with _within(10), pytest.raises(SourceError) as exc:
        open_source(str(bag))
    assert str(exc.value).startswith(f"{bag}: {target.name} ") and what in str(exc.value), exc.value
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("name", ["x.db3", "x.mcap", "x.bag"])
def test_a_folder_named_like_a_bag_file_is_not_taken_for_a_cloud_folder(tmp_path, name):
    (tmp_path / name).mkdir()
    with pytest.raises(SourceError, match=f"is a folder, not a {name[1:]} file"):
        open_source(str(tmp_path / name))


def test_the_cli_says_a_bags_metadata_yaml_is_a_folder_in_one_line(tmp_path, capsys):
    bag = _small_bag(tmp_path / "bag")
    (bag / "metadata.yaml").unlink()
    (bag / "metadata.yaml").mkdir()
    assert main(["process", str(bag), "--out", str(tmp_path / "out")]) == 2
    assert _one_line(capsys.readouterr().err) == f"evland3d: error: {bag}: metadata.yaml is a folder, not a file"


# ------------------------------------------------------------------------------ bag errors, one line each


def _bag_name(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / ("rec.bag" if fmt == "ros1" else f"rec_{fmt}")


@pytest.mark.parametrize("fx", [0.0, float("nan")])  # zero focal length, K of NaN
@pytest.mark.parametrize("fmt", ["ros1", "mcap", "sqlite3"])
def test_an_unusable_camera_info_is_one_line_naming_the_bag_at_the_cli(tmp_path, capsys, fmt, fx):
    """Was one WARNING per CameraInfo message, then the error line (4 lines for 3 frames)."""
    bag = _small_bag(_bag_name(tmp_path, fmt), fmt, fx=fx)
    assert main(["process", str(bag), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"evland3d: error: {bag}: no usable CameraInfo on /camera/depth/camera_info: "), line
    assert ("focal lengths must be > 0" if fx == 0 else "K is not 9 finite numbers") in line
    assert "(3 of 3 messages)" in line


def test_some_unusable_camera_infos_are_one_warning_and_the_bag_is_read(tmp_path, caplog):
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    good, bad = CameraIntrinsics(16, 12, 20.0, 20.0, 8.0, 6.0), CameraIntrinsics(16, 12, 0.0, 0.0, 8.0, 6.0)
    with RosBagRecorder(tmp_path / "rec", good, fmt="mcap") as rec:
        for i in range(4):
            rec.intrinsics = bad if i in (1, 2) else good
            rec.add(1.0 + 0.1 * i, np.full((12, 16), 2.0, np.float32))
    with caplog.at_level("WARNING"):
        reader = open_source(str(tmp_path / "rec"))
    with reader:
        assert all(reader.read(i).intrinsics == good for i in range(4))
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warned == [
        f"{tmp_path / 'rec'}: 2 of 4 CameraInfo messages on /camera/depth/camera_info unusable, skipped "
        "(no valid intrinsics: focal lengths must be > 0 (fx=0.0, fy=0.0))"
    ], warned


def test_a_corrupt_compressed_depth_frame_is_skipped_naming_the_bag_and_libpng_stays_quiet(tmp_path, capfd):
    """libpng printed "libpng error: IDAT: incorrect data check" on fd 2 for each such frame, naming nothing."""
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    bag = tmp_path / "rec.bag"
    rng = np.random.default_rng(0)
    with RosBagRecorder(
        bag, CameraIntrinsics(16, 12, 20.0, 20.0, 8.0, 6.0), fmt="ros1", depth_encoding="compressedDepth"
    ) as rec:
        for i in range(4):
            rec.add(1.0 + 0.1 * i, (2.0 + rng.random((12, 16))).astype(np.float32))
    data = bytearray(bag.read_bytes())
    second = data.find(b"IDAT", data.find(b"IDAT") + 4)
    data[second + 8 : second + 16] = b"\xff" * 8  # into the deflate stream of frame 1's PNG
    bag.write_bytes(bytes(data))
    reader = open_source(str(bag))
    with reader:
        with pytest.raises(FrameError) as exc:
            reader.read(1)
        assert str(exc.value).startswith(f"{bag}: depth frame 1: cannot decode"), exc.value
        assert reader.read(2).depth_m is not None
    assert "libpng" not in capfd.readouterr().err


@pytest.mark.parametrize(
    "case", ["truncated", "no_camera_info_topic", "unusable_camera_info", "depth_topic_absent", "metadata_folder"]
)
@pytest.mark.parametrize("fmt", ["ros1", "mcap", "sqlite3"])
def test_every_error_of_a_bag_names_the_bag(tmp_path, fmt, case):
    """Whatever is wrong with a bag, its SourceError and each skipped frame's FrameError start with its path."""
    if case == "metadata_folder" and fmt == "ros1":
        pytest.skip("a ROS 1 bag has no metadata.yaml")
    bag = _small_bag(_bag_name(tmp_path, fmt), fmt, fx=0.0 if case == "unusable_camera_info" else 20.0)
    storage = bag if fmt == "ros1" else next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    overrides = []
    if case == "truncated":
        data = storage.read_bytes()
        storage.write_bytes(data[: 2 * len(data) // 3])
    elif case == "no_camera_info_topic":
        overrides = ["io.info_topic=/camera/depth/image_rect_raw"]
    elif case == "depth_topic_absent":
        overrides = ["io.depth_topic=/nope"]
    elif case == "metadata_folder":
        (bag / "metadata.yaml").unlink()
        (bag / "metadata.yaml").mkdir()
    cfg = load_config(None, overrides)
    errors = []
    try:
        with open_source(str(bag), io_cfg=cfg.io) as reader:
            errors = [item for item in reader.frames() if isinstance(item, FrameError)]
    except SourceError as exc:
        errors = [exc]
    for e in errors:
        assert str(e).startswith(f"{bag}: ") and "\n" not in str(e), str(e)


# -------------------------------------------------------------------------------------------- signals


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_every_stop_signal_raises_keyboard_interrupt_and_is_named(signum):
    from evland3d.signals import STOP_SIGNALS, interrupted_by, sigterm_as_interrupt

    assert signum in (*STOP_SIGNALS, signal.SIGINT)
    with sigterm_as_interrupt(), pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signum)
        time.sleep(5)  # the handler raises at once
    with sigterm_as_interrupt():
        try:
            os.kill(os.getpid(), signum)
            time.sleep(5)
        except KeyboardInterrupt:
            assert interrupted_by() == signal.Signals(signum).name
    for s in STOP_SIGNALS:  # the handlers are given back
        assert signal.getsignal(s) in (signal.SIG_DFL, signal.SIG_IGN, None) or callable(signal.getsignal(s))


def test_an_interrupt_a_library_turned_into_another_error_still_exits_130(tmp_path, monkeypatch, capsys):
    """Ctrl-C while Open3D's extension is being imported surfaces as "ImportError: initialization failed"."""
    import evland3d.io.registry as registry

    def import_interrupted(*a, **kw):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None

    monkeypatch.setattr(registry, "open_source", import_interrupted)
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "o")]) == 130
    assert _one_line(capsys.readouterr().err) == "evland3d: interrupted"


@pytest.mark.slow
def test_ctrl_c_at_any_moment_of_the_start_up_is_one_line_and_130(tmp_path):
    """The signal lands in the imports (Open3D's extension), the config, the reader, the first frames."""
    rec = _long_recording(tmp_path)
    outcomes = []
    for k in range(8):
        proc = subprocess.Popen(
            [sys.executable, "-m", "evland3d", "process", str(rec), "--out", str(tmp_path / f"o{k}"), "--no-progress"],
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(0.2 + 0.15 * k)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        outcomes.append((proc.returncode, err.strip().splitlines()))
    for rc, err in outcomes:
        assert rc == 130 and len(err) == 1 and err[0].startswith("evland3d: interrupted"), outcomes


def _long_recording(tmp_path: Path, n: int = 4000) -> Path:
    """The sample's 13 frames repeated with advancing timestamps, no poses (a static camera)."""
    rec = tmp_path / "long"
    rec.mkdir()
    for name in ("camera.json", "depth"):
        os.symlink(SAMPLE / name, rec / name)
    lines = [line for line in (SAMPLE / "depth.txt").read_text().splitlines() if line and not line.startswith("#")]
    t0 = float(lines[0].split()[0])
    body = [f"{t0 + 0.1 * i:.3f} {lines[i % len(lines)].split()[1]}" for i in range(n)]
    (rec / "depth.txt").write_text("\n".join(body) + "\n")
    return rec


def _stop_when(proc, path: Path, ready, signum) -> str:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and ready(path.read_text()):
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it was stopped"
    proc.send_signal(signum)
    proc.wait(timeout=60)
    return proc.stderr.read()


@pytest.mark.slow
def test_sighup_stops_a_real_process_run_like_ctrl_c(tmp_path):
    out = tmp_path / "o"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "evland3d",
            "process",
            str(_long_recording(tmp_path)),
            "--out",
            str(out),
            "--no-progress",
        ],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    err = _stop_when(proc, out / "frames.jsonl", lambda text: text.count("\n") >= 5, signal.SIGHUP)
    assert proc.returncode == 130, err
    assert _one_line(err).startswith("evland3d: interrupted after ")
    d = json.loads((out / "decision.json").read_text())
    assert d["interrupted"] is True and d["frames_processed"] >= 5


@pytest.mark.slow
def test_sighup_to_onboard_holds_and_writes_the_final_summary(tmp_path):
    log = tmp_path / "onboard.jsonl"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "evland3d",
            "onboard",
            "--source",
            str(_long_recording(tmp_path)),
            "--dry-run",
            "--log",
            str(log),
        ],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    err = _stop_when(proc, log, lambda text: text.count("\n") >= 5, signal.SIGHUP)
    assert proc.returncode == 130, err
    records = [json.loads(line) for line in log.read_text().splitlines()]
    stop = next(r for r in records if r.get("event") == "interrupted")
    assert stop["error"].startswith("SIGHUP") and stop["hold_sent"] is True
    assert records[-1]["event"] == "summary" and records[-1]["interrupted"] is True


# ------------------------------------------------------------------------------ recordings of bad frames


def _spoil(kind: str, png: Path) -> None:
    import cv2
    import numpy as np

    if kind == "8-bit":
        cv2.imwrite(str(png), np.zeros((480, 640), np.uint8))
    elif kind == "wrong size":
        cv2.imwrite(str(png), np.zeros((10, 10), np.uint16))
    elif kind == "truncated":
        png.write_bytes(png.read_bytes()[:500])
    elif kind == "missing":
        png.unlink()


def _process(rec: Path, tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "evland3d", "process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["8-bit", "wrong size", "truncated", "missing"])
def test_a_recording_of_only_bad_frames_is_one_error_line(tmp_path, kind):
    rec = _tum_copy(tmp_path)
    pngs = sorted((rec / "depth").iterdir())
    for png in pngs:
        _spoil(kind, png)
    p = _process(rec, tmp_path)
    assert p.returncode == 2
    line = _one_line(p.stderr)
    assert line.startswith(f"evland3d: error: {pngs[0]}") and f"(and {len(pngs) - 1} more unusable frames)" in line


@pytest.mark.slow
def test_skip_warnings_are_bounded_and_held_until_a_frame_is_used(tmp_path):
    from evland3d.process import MAX_SKIP_WARNINGS

    rec = _tum_copy(tmp_path)
    lines = [line for line in (rec / "depth.txt").read_text().splitlines() if line and not line.startswith("#")]
    t0 = float(lines[0].split()[0])
    # 40 frames naming a missing image, then the real ones (no poses: a static camera)
    body = [f"{t0 - 10 + 0.1 * i:.3f} depth/none_{i}.png" for i in range(40)] + lines
    (rec / "depth.txt").write_text("\n".join(body) + "\n")
    (rec / "groundtruth.txt").unlink()
    p = _process(rec, tmp_path)
    assert p.returncode == 0, p.stderr
    warnings = [line for line in p.stderr.splitlines() if line.startswith("WARNING evland3d.process")]
    assert len(warnings) == MAX_SKIP_WARNINGS + 1 and "frames.jsonl" in warnings[-1], warnings
    skipped = [json.loads(line) for line in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    assert sum(r["skipped"] for r in skipped) == 40  # every skip recorded


# ------------------------------------------------------------------------------------------- writers


def test_a_second_writer_of_one_log_is_refused_and_the_first_goes_on(tmp_path):
    from evland3d.execution.companion import JsonLinesLog
    from evland3d.outputs import JsonLines, LineFile

    for make in (JsonLinesLog, lambda p: JsonLines(p, mode="a"), lambda p: LineFile(p)):
        path = tmp_path / f"{id(make)}.jsonl"
        first = JsonLinesLog(path)
        first.write({"n": 1})
        with pytest.raises(OutputError, match="another evland3d run is writing this file"):
            make(path)
        first.write({"n": 2})
        first.close()
        assert [json.loads(line)["n"] for line in path.read_text().splitlines()] == [1, 2]
        make(path).close()  # free once the first is closed


def test_onboard_into_a_log_another_run_writes_is_one_line(tmp_path, capsys):
    from evland3d.execution.companion import JsonLinesLog

    log = tmp_path / "onboard.jsonl"
    held = JsonLinesLog(log)
    try:
        assert main(["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(log)]) == 2
    finally:
        held.close()
    assert "another evland3d run is writing this file" in _one_line(capsys.readouterr().err)


def test_a_fifo_log_nothing_reads_is_refused_at_once_and_one_that_is_read_gets_whole_lines(tmp_path):
    from evland3d.outputs import JsonLines

    fifo = tmp_path / "log.fifo"
    os.mkfifo(fifo)
    with _within(5), pytest.raises(OutputError, match="no process reads"):
        JsonLines(fifo, mode="a")
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        with _within(5):
            w = JsonLines(fifo, mode="a")
            w.write({"a": 1})
            w.write({"b": 2})
            w.close()
        assert os.read(reader, 1000).decode().splitlines() == ['{"a": 1}', '{"b": 2}']
    finally:
        os.close(reader)


def test_result_files_get_the_permissions_of_any_file_the_user_writes(tmp_path):
    mask = os.umask(0o022)
    try:
        assert main(["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "3"]) == 0
    finally:
        os.umask(mask)
    for name in ("decision.json", "config.yaml", "belief.npz", "frames.jsonl"):
        mode = stat.S_IMODE((tmp_path / "o" / name).stat().st_mode)
        assert mode & 0o644 == 0o644 and not mode & 0o022, (name, oct(mode))  # readable by the group and others


@pytest.mark.slow
def test_live_record_on_a_full_disk_is_one_line():
    pytest.importorskip("foxglove")
    p = subprocess.run(
        [sys.executable, "-m", "evland3d", "process", str(SAMPLE), "--max-frames", "2", "--live-record", "/dev/full"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tempfile.gettempdir(),
    )
    assert p.returncode == 2, p.stderr
    assert "/dev/full: cannot write the live recording" in _one_line(p.stderr)


# ------------------------------------------------------------------------------------ ROS 2 sqlite3


def _tree(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): (hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "dir")
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def wal_bag(tmp_path_factory):
    """A sqlite3 bag of 3 depth frames in WAL mode, the journal that makes sqlite write -shm / -wal files."""
    from evland3d.io.rosbag_writer import write_rosbag_from_reader

    pytest.importorskip("rosbags")
    out = tmp_path_factory.mktemp("bag") / "bag"
    write_rosbag_from_reader(open_source(str(SAMPLE), rate_hz=0), out, fmt="sqlite3", max_frames=3)
    (db,) = out.glob("*.db3")
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode=wal").fetchone()[0] == "wal"
    con.close()
    for extra in out.glob("*.db3-*"):  # a clean close leaves none; make sure
        extra.unlink()
    return out


@pytest.mark.parametrize("name", ["plain", "run#1", "a?b", "p%20q", "it's a bag"])
def test_reading_a_sqlite3_bag_leaves_its_folder_byte_and_listing_identical(tmp_path, wal_bag, name):
    folder = tmp_path / name
    shutil.copytree(wal_bag, folder)
    (tmp_path / "a").write_bytes((folder / f"{wal_bag.name}.db3").read_bytes())  # what "a?b" used to open
    before, beside = _tree(folder), sorted(os.listdir(tmp_path))
    with _within(60):
        reader = open_source(str(folder))
        frames = [reader.read(i) for i in range(len(reader))]
        reader.close()
    assert len(frames) == 3 and all(f.depth_m is not None for f in frames)
    assert _tree(folder) == before and sorted(os.listdir(tmp_path)) == beside


def test_a_db3_whose_name_holds_an_escape_is_read_and_not_its_namesake(tmp_path, wal_bag):
    """``d%20b.db3`` used to open ``d b.db3`` (the sqlite URI decodes %20): a silent wrong answer."""
    (db,) = wal_bag.glob("*.db3")
    shutil.copy(db, tmp_path / "d b.db3")  # a depth bag
    talker = ROOT / "tests" / "data" / "ros2_bag_containers" / "sqlite3_talker" / "talker.db3"
    shutil.copy(talker, tmp_path / "d%20b.db3")  # no depth in it
    with pytest.raises(SourceError, match="no depth image topic"):
        open_source(str(tmp_path / "d%20b.db3"))
    assert len(open_source(str(tmp_path / "d b.db3"))) == 3


# -------------------------------------------------------------------------------------------- numbers


@pytest.mark.parametrize(
    "overrides",
    [
        ["sim.camera.width=160", "sim.camera.height=120"],  # the principal point left at (424, 240)
        ["sim.camera.fx=1e6"],
        ["sim.camera.fy=10"],
        ["sim.camera.cx=-5000"],
    ],
)
def test_an_implausible_simulated_camera_is_a_config_error(overrides):
    with pytest.raises(ConfigError, match="sim.camera"):
        load_config(overrides=overrides)


@pytest.mark.parametrize(
    "key",
    [
        "ibvs.v_xy_max_mps",
        "ibvs.v_z_max_mps",
        "ibvs.gain",
        "supervisor.lost_hold_s",
        "supervisor.lost_abort_s",
        "supervisor.stale_frame_s",
        "supervisor.mode_switch_s",
    ],
)
@pytest.mark.parametrize("value", ["1e6", "1e300", "100"])
def test_a_config_value_that_would_lift_a_safety_limit_or_a_failsafe_is_refused(key, value):
    with pytest.raises(ConfigError, match=key):
        load_config(overrides=[f"{key}={value}"])


def test_a_tiny_servo_gain_is_refused():
    with pytest.raises(ConfigError, match="ibvs.gain"):
        load_config(overrides=["ibvs.gain=1e-300"])


@pytest.mark.parametrize(
    "text",
    [
        "belief:\n  tau: 0.8\nbelief:\n  tau: 0.99\n",
        "belief:\n  tau: 0.8\n  tau: 0.99\n",
        "sim:\n  camera:\n    width: 640\n    width: 320\n",
        "{rate_hz: 5, rate_hz: 10}\n",
    ],
)
def test_a_key_given_twice_in_a_config_file_is_refused(tmp_path, text):
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match="given twice"):
        load_config(tmp_path / "c.yaml")


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--start", "1e308,0,4"],
        ["simulate", "--start", "0,0,1e5"],
        ["sitl", "--start", "-1e9,0,4"],
        ["sitl", "--lockstep", "--lockstep-timeout", "1e308"],
        ["evaluate", "--sensitivity-seeds", "-1"],
        ["evaluate", "--land-seeds", "-5"],
        ["evaluate", "--jobs", "100000"],
        ["evaluate", "--seeds", "1000000000"],
        ["evaluate", "--frames", "1000000000"],
    ],
)
def test_command_line_sizes_and_positions_out_of_range_are_one_line(tmp_path, capsys, argv):
    with _within(30):
        assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("evland3d: error: ")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("url", ["udpout:127.0.0.1:0", "tcp:127.0.0.1:0"])
def test_a_mavlink_destination_port_0_is_one_line_not_a_silent_run(tmp_path, capsys, url):
    """``udpout:...:0`` used to run the whole recording with nothing ever sent, exit 0."""
    argv = ["onboard", "--source", str(SAMPLE), "--mavlink", url, "--log", str(tmp_path / "l.jsonl")]
    assert main(argv) == 2
    assert "destination port 0" in _one_line(capsys.readouterr().err)


# ------------------------------------------------------------------ decoder bombs and foreign formats


def _tiff_header(width: int, height: int, bits: int = 16, sample_format: int = 1) -> bytes:
    """A little-endian deflate TIFF whose header claims ``width`` x ``height`` pixels of ``bits``, 16 data bytes."""
    tags = [(256, 4, width), (257, 4, height), (258, 3, bits), (259, 3, 8), (262, 3, 1), (273, 4, 0), (278, 4, height)]
    tags += [(279, 4, 16), (339, 3, sample_format)]
    ifd_at = 8 + 16
    data_at = 8
    body = b"".join(
        t.to_bytes(2, "little")
        + k.to_bytes(2, "little")
        + (1).to_bytes(4, "little")
        + (data_at if t == 273 else v).to_bytes(4, "little")
        for t, k, v in tags
    )
    return b"II*\x00" + ifd_at.to_bytes(4, "little") + bytes(16) + len(tags).to_bytes(2, "little") + body + bytes(4)


BOMBS = {
    "pgm 40000x40000": b"P5\n40000 40000\n65535\n" + bytes(1000),
    "pgm 641x480": b"P5\n641 480\n65535\n" + bytes(1000),
    "deflate tiff 16000x16000": _tiff_header(16000, 16000),
    "float64 tiff 16000x16000 (no Pillow mode)": _tiff_header(16000, 16000, bits=64, sample_format=3),
    "bmp 30000x30000": b"BM"
    + bytes(8)
    + (54).to_bytes(4, "little")
    + (40).to_bytes(4, "little")
    + (30000).to_bytes(4, "little")
    + (30000).to_bytes(4, "little")
    + (1).to_bytes(2, "little")
    + (24).to_bytes(2, "little")
    + bytes(24)
    + bytes(100),
    "not an image": b"\x00\x01garbage" * 100,
}


@pytest.mark.parametrize("kind", sorted(BOMBS))
def test_a_depth_image_claiming_another_size_in_any_format_is_skipped_before_decoding(tmp_path, kind, monkeypatch):
    import cv2

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]  # keeps its .png name: the decoder goes by content
    first.write_bytes(BOMBS[kind])
    decoded = []
    real_imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda path, *a: decoded.append(path) or real_imread(path, *a))
    with _within(10):
        reader = open_source(str(rec))
        with pytest.raises(FrameError) as exc:
            reader.read(0)
        assert str(first) in str(exc.value) and "\n" not in str(exc.value), exc.value
        assert str(first) not in decoded  # refused from its header, never given to the decoder
        assert reader.read(1).depth_m.shape == (480, 640)
        reader.close()


def test_a_float64_tiff_depth_image_of_the_camera_size_is_read(tmp_path):
    import cv2
    import numpy as np

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    depth = np.full((480, 640), 1.5, np.float64)
    assert cv2.imwrite(str(first.with_suffix(".tiff")), depth)
    first.with_suffix(".tiff").rename(first)
    reader = open_source(str(rec))
    got = reader.read(0).depth_m
    reader.close()
    assert got.shape == (480, 640) and np.allclose(got * reader.depth_scale, 1.5)


def test_a_decoder_error_is_the_frames_error_naming_it(tmp_path, monkeypatch):
    import cv2

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]

    def refuse(path, *a):
        raise cv2.error("OpenCV(4.x) loadsave.cpp:77: error: (-215:Assertion failed) pixels <= CV_IO_MAX_IMAGE_PIXELS")

    monkeypatch.setattr(cv2, "imread", refuse)
    reader = open_source(str(rec))
    with pytest.raises(FrameError, match="cannot decode the depth image") as exc:
        reader.read(0)
    assert str(first) in str(exc.value) and "\n" not in str(exc.value)
    reader.close()


def test_onboard_skips_a_decoder_bomb_frame_and_goes_on(tmp_path, capsys):
    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    first.write_bytes(BOMBS["pgm 40000x40000"])
    log = tmp_path / "onboard.jsonl"
    rc = main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)])
    assert rc == 0, capsys.readouterr().err
    records = [json.loads(line) for line in log.read_text().splitlines()]
    events = [r.get("event") for r in records]
    assert "companion_failed" not in events and "frame_skipped" in events
    assert any(str(first) in json.dumps(r) for r in records if r.get("event") == "frame_skipped")
    assert records[-1]["event"] == "summary"


def test_process_and_inspect_skip_a_decoder_bomb_frame(tmp_path):
    rec = _tum_copy(tmp_path)
    (sorted((rec / "depth").iterdir())[0]).write_bytes(BOMBS["pgm 40000x40000"])
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0


# ----------------------------------------------------------------------- a stopped evaluation's pool


def _children(pid: int) -> list[int]:
    return [int(c) for f in Path(f"/proc/{pid}/task").glob("*/children") for c in f.read_text().split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


@pytest.mark.parametrize("how", ["SIGTERM to the main process", "Ctrl-C to the process group"])
def test_a_stopped_evaluation_exits_130_at_once_and_leaves_no_worker(tmp_path, how):
    proc = subprocess.Popen(
        [sys.executable, "-m", "evland3d", "evaluate", "--quick", "--jobs", "2", "--out", str(tmp_path / "ev")]
        + ["--no-progress"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:  # both workers inside their jobs
            workers = _children(proc.pid)
            if len(workers) >= 2 and all(_cpu_s(w) > 1.0 for w in workers):
                break
            time.sleep(0.1)
        assert proc.poll() is None and len(workers) >= 2, "the evaluation never got its workers running"
        if how.startswith("SIGTERM"):
            os.kill(proc.pid, signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        time.sleep(0.2)
        survivors = [w for w in workers if _alive(w)]
    finally:  # whatever happened, nothing of this test keeps running
        for pid in [proc.pid, *workers]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("evland3d: interrupted after "), err
    assert not survivors, f"pool workers {survivors} outlived the evaluation"
    run = json.loads((tmp_path / "ev" / "run.json").read_text())
    assert run["interrupted"] is True and run["jobs_total"] == 4
    assert not (tmp_path / "ev" / "summary.md").exists()


# ------------------------------------------------------------------- outputs over inputs, output faults


def _digest(folder: Path) -> dict:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in folder.rglob("*")
        if p.is_file()
    }


@pytest.mark.parametrize(
    "argv",
    [
        ["onboard", "--source", "{R}", "--dry-run", "--log", "{R}/depth.txt"],
        ["onboard", "--source", "{R}", "--dry-run", "--log", "{R}/camera.json"],
        ["onboard", "--source", "{R}", "--dry-run", "--log", "{C}", "--config", "{C}"],
        ["onboard", "--source", "{R}", "--dry-run", "--log", "{LINK}"],  # a hard link to depth.txt
        ["process", "{R}", "--live-record", "{R}/groundtruth.txt", "--out", "{T}/o"],
        ["process", "{R}", "--out", "{R}"],
        ["process", "{R}", "--out", "{T}", "--config", "{T}/config.yaml"],
        ["inspect", "{R}", "--out", "{R}"],
        ["simulate", "--record", "{T}", "--config", "{C}", "--out", "{T}/o"],
        ["sitl", "--out", "{T}", "--config", "{T}/trajectory.csv"],
        ["ros2", "--log", "{C}", "--config", "{C}"],
    ],
)
def test_an_output_that_is_an_input_of_the_run_is_one_line_and_the_input_is_untouched(tmp_path, capsys, argv):
    rec = _tum_copy(tmp_path)
    conf = tmp_path / "C.yaml"
    conf.write_text("belief: {tau: 0.9}\n")
    (tmp_path / "config.yaml").write_text("belief: {tau: 0.9}\n")
    (tmp_path / "trajectory.csv").write_text("belief: {tau: 0.9}\n")
    os.link(rec / "depth.txt", tmp_path / "link.txt")
    before = _digest(tmp_path)
    names = {"R": rec, "C": conf, "T": tmp_path, "LINK": tmp_path / "link.txt"}
    with _within(30):
        assert main([a.format(**names) for a in argv]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("evland3d: error: --") and "an output never overwrites an input" in line
    assert _digest(tmp_path) == before


def test_outputs_beside_the_inputs_are_allowed(tmp_path):
    from evland3d.outputs import RESULT_NAMES, refuse_outputs_over_inputs

    rec = _tum_copy(tmp_path)
    conf = tmp_path / "C.yaml"
    conf.write_text("{}\n")
    refuse_outputs_over_inputs(
        [conf, rec],
        [("--log", rec / "new.jsonl"), ("--live-record", tmp_path / "l.mcap")],
        [("--out", rec / "runs", RESULT_NAMES), ("--out", tmp_path, RESULT_NAMES), ("--record", tmp_path / "r", None)],
    )


@pytest.mark.parametrize("argv", [["process", ""], ["inspect", ""], ["onboard", "--dry-run", "--source", ""]])
def test_an_empty_source_path_is_one_line_not_the_current_folder(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(_tum_copy(tmp_path))  # "" used to be read as this folder
    assert (
        main([*argv, *(["--log", str(tmp_path / "l")] if argv[0] == "onboard" else ["--out", str(tmp_path / "o")])])
        == 2
    )
    assert "empty path" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("wind", ["1e3", "-31", "nan"])
def test_a_wind_beyond_a_storm_is_refused(wind):
    with pytest.raises(ConfigError, match="sim.vehicle.wind_mps"):
        load_config(None, [f"sim.vehicle.wind_mps={wind}"])
    assert load_config(None, ["sim.vehicle.wind_mps=-30"]).sim.vehicle.wind_mps == -30


@pytest.mark.parametrize("gust", ["1e3", "31", "-1"])
def test_a_gust_beyond_a_storm_is_refused(gust):
    """``sim.vehicle.gust_mps`` (a standard deviation) is bounded like the mean wind (was unbounded)."""
    with pytest.raises(ConfigError, match="sim.vehicle.gust_mps"):
        load_config(None, [f"sim.vehicle.gust_mps={gust}"])
    assert load_config(None, ["sim.vehicle.gust_mps=30"]).sim.vehicle.gust_mps == 30


@pytest.mark.parametrize(
    "overrides",
    [
        ["sim.camera.exposure_s=1e3"],  # a 3 s flight ran past 60 s, SIGTERM acted after 77 s
        ["sim.camera.exposure_s=0.11"],  # just over 1 / rate_hz at the default 10 Hz
        ["rate_hz=50", "sim.camera.exposure_s=0.05"],
        ["rate_hz=0", "sim.camera.exposure_s=0.05"],  # every physics step (50 Hz) is a frame
    ],
)
def test_an_exposure_longer_than_a_frame_period_is_refused(overrides):
    with pytest.raises(ConfigError, match="sim.camera.exposure_s.*frame period"):
        load_config(None, overrides)
    assert load_config(None, ["sim.camera.exposure_s=0.1"]).sim.camera.exposure_s == 0.1


def test_the_motion_blur_cost_is_bounded_whatever_the_image_motion():
    import numpy as np

    from evland3d.sim.depth_camera import MAX_BLUR_PX, motion_blur

    image = np.random.default_rng(0).integers(0, 255, (480, 848, 3), dtype=np.uint8)
    direction = np.array([0.8, 0.6])
    longest = motion_blur(image, direction * MAX_BLUR_PX)
    with _within(5):
        for length in (1e4, 1e8, 1e300):  # was an n x n kernel of n = length: minutes, uninterruptible
            t0 = time.perf_counter()
            assert np.array_equal(motion_blur(image, direction * length), longest)
            assert time.perf_counter() - t0 < 1.0


KEYS_WITH_A_POSITIVE_LIMIT = [
    "ibvs.v_xy_max_mps",
    "ibvs.v_z_max_mps",
    "search.speed_mps",
    "sim.vehicle.accel_max_mps2",
    "sim.vehicle.tilt_max_deg",
    "sim.step_hz",
    "supervisor.stale_frame_s",
    "crosscheck.rms_max_m",
    "baselines.elevation_map.min_variance_m2",
]


@pytest.mark.parametrize("value", ["1e-310", "5e-324", "1e-300", "1e-10", "-1e-310"])
@pytest.mark.parametrize("key", KEYS_WITH_A_POSITIVE_LIMIT)
def test_a_subnormal_or_tiny_positive_value_is_refused_for_every_key(key, value):
    """One definition (``param_checks.MIN_POSITIVE``): a speed of 1e-310 m/s was accepted and flown."""
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + ".*too small"):
        load_config(None, [f"{key}={value}"])


def test_a_dataclass_built_directly_refuses_a_subnormal_limit_too():
    from evland3d.execution.ibvs import VisualServo
    from evland3d.execution.params import SupervisorLimits
    from evland3d.types import CameraIntrinsics

    with pytest.raises(ValueError, match="lost_hold_s"):
        SupervisorLimits(lost_hold_s=1e-310)
    with pytest.raises(ValueError, match="v_xy_max_mps"):
        VisualServo(CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0), v_xy_max_mps=1e-310)
    assert load_config(None, ["sim.vehicle.wind_mps=0", "sim.camera.exposure_s=0"]).sim.camera.exposure_s == 0


@pytest.mark.parametrize("code", [28, 122, 13, 1, 30, 27])  # ENOSPC, EDQUOT, EACCES, EPERM, EROFS, EFBIG
def test_an_output_fault_no_writer_reported_is_one_line_naming_the_file(monkeypatch, capsys, code):
    import evland3d.cli as cli

    def full(args):
        print("a result line")
        raise OSError(code, os.strerror(code), "/o/panels/frame.png")

    monkeypatch.setattr(cli, "_cmd_inspect", full)
    assert main(["inspect", str(SAMPLE)]) == 2
    assert _one_line(capsys.readouterr().err) == f"evland3d: error: /o/panels/frame.png: {os.strerror(code)}"


@pytest.mark.parametrize("exc", [OSError(2, "No such file or directory", "/x"), ValueError("a bug")])
def test_any_other_exception_keeps_its_traceback(monkeypatch, exc):
    import evland3d.cli as cli

    def bug(args):
        raise exc

    monkeypatch.setattr(cli, "_cmd_inspect", bug)
    with pytest.raises(type(exc)):
        main(["inspect", str(SAMPLE)])


def test_stdout_on_a_full_disk_is_one_line_naming_stdout(tmp_path):
    with open("/dev/full", "w") as full:
        p = subprocess.run(
            [sys.executable, "-m", "evland3d", "evaluate", "--list-cases"],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=tmp_path,
            timeout=120,
        )
    assert p.returncode == 2
    assert _one_line(p.stderr) == "evland3d: error: <stdout>: No space left on device"


def test_a_reader_of_stdout_that_left_is_a_quiet_exit_141(tmp_path):
    """`evland3d ... | head -c1`: the Python docs' SIGPIPE recipe, exit 128 + SIGPIPE like a shell pipe."""
    r, w = os.pipe()
    os.close(r)  # the reader has gone before the first print
    try:
        p = subprocess.run(
            [sys.executable, "-m", "evland3d", "evaluate", "--list-cases"],
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=tmp_path,
            timeout=120,
        )
    finally:
        os.close(w)
    assert p.returncode == 141
    assert p.stderr == ""


def test_the_trajectory_writer_on_a_full_disk_is_one_output_error_naming_it():
    import numpy as np

    from evland3d.sim.trajectory import TrajectoryCsv

    with pytest.raises(OutputError, match="/dev/full.*No space left on device"):
        t = TrajectoryCsv("/dev/full")  # each row written at once (outputs.LineFile): the header fails
        for k in range(10_000):
            t.row(k * 0.01, np.zeros(3), np.zeros(3), np.zeros(3), "SEARCH", None)
        t.close()


def test_evaluate_into_a_folder_it_cannot_write_says_so_before_running(tmp_path, monkeypatch):
    import builtins

    import evland3d.evaluation.engines as engines
    from evland3d.evaluation import run_evaluation

    real_open = builtins.open

    def refused(path, *a, **k):  # the folder's lock file, the first file a run creates in it
        if str(path).endswith(".evland3d.lock"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    def ran(*a, **k):
        raise AssertionError("the suite ran before the folder was found unwritable")

    monkeypatch.setattr(builtins, "open", refused)
    monkeypatch.setattr(engines, "run_local", ran)
    with pytest.raises(OutputError, match="Permission denied"):
        run_evaluation(tmp_path / "o", ["warehouse"], [0], 10, "local", 1, None, 0, 0, [], False)


# --------------------------------------------------------------------------- scene meshes and their headers

_MESH_HEAD = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    "element face {faces}\nproperty list uchar int vertex_indices\nend_header\n-5 -5 0\n5 -5 0\n0 5 0\n3 0 1 2\n"
)


@pytest.mark.parametrize(
    "body, needle",
    [
        (_MESH_HEAD.format(faces=2_000_000_000), "2000000000 face elements"),  # was flown on its one face
        (_MESH_HEAD.format(faces=2) + "q r s t u v w\n", "RPly: Error reading"),  # the size fits, the data not
        (_MESH_HEAD.format(faces=-1), "negative"),
    ],
)
def test_a_scene_mesh_whose_header_disagrees_with_its_data_is_one_line(tmp_path, capfd, body, needle):
    """The point clouds' PLY header check and RPly-complaint rule (io/cloud.py), one definition for both."""
    mesh = tmp_path / "m.ply"
    mesh.write_text(body)
    assert main(["simulate", str(mesh), "--out", str(tmp_path / "o")]) == 2
    out, err = capfd.readouterr()  # fd level: RPly writes to fd 2 itself
    line = _one_line(err)
    assert line.startswith(f"evland3d: error: {mesh}: ") and needle in line, line
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------- a recording's folder

_SHORT_FLIGHT = ["--set", "sim.duration_limit_s=0.5"]


def _listed(rec: Path, name: str = "depth.txt") -> list[str]:
    return [ln.split()[1] for ln in (rec / name).read_text().splitlines() if not ln.startswith("#")]


def test_a_recording_into_an_earlier_recordings_folder_holds_only_the_new_run(tmp_path, capsys):
    """It mixed two runs (the earlier images beside depth.txt's new lines); now the run folder's rule."""
    rec = tmp_path / "rec"
    argv = ["simulate", "warehouse", *_SHORT_FLIGHT, "--record", str(rec)]
    assert main([*argv, "--out", str(tmp_path / "o1")]) == 0
    (rec / "notes.txt").write_text("mine\n")  # not a recording's file: left alone
    assert main([*argv, "--out", str(tmp_path / "o2"), "--set", "rate_hz=4"]) == 0
    for name, folder in (("depth.txt", "depth"), ("rgb.txt", "rgb")):
        listed = _listed(rec, name)
        assert sorted(f"{folder}/{p.name}" for p in (rec / folder).iterdir()) == sorted(listed)
        assert len(listed) == 3  # 0.5 s at 4 Hz: only this run's frames
    assert (rec / "notes.txt").read_text() == "mine\n"
    assert open_source(str(rec)).describe()


def test_a_recording_folder_in_use_is_refused_in_one_line(tmp_path, capsys):
    from evland3d.outputs import RECORDING_NAMES, RunFolder

    rec = tmp_path / "rec"
    with RunFolder(rec, names=RECORDING_NAMES, option="--record"):  # another run records there
        assert main(["simulate", "warehouse", *_SHORT_FLIGHT, "--record", str(rec), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(rec) in line and "give another --record" in line


@pytest.mark.parametrize("record", ["x", "x/", "./x"])
def test_record_and_out_into_one_folder_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch, record):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "warehouse", *_SHORT_FLIGHT, "--record", record, "--out", "x"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--record" in line and "is also the --out folder" in line
    assert not (tmp_path / "x").exists()


def test_a_recording_image_the_disk_refuses_is_our_line_only(tmp_path, capfd):
    """cv2.imwrite let libpng print "libpng error: Write Error" before our line, which gave no cause."""
    import numpy as np

    from evland3d.sim.recording import TumRecorder
    from evland3d.types import CameraIntrinsics

    rec = TumRecorder(tmp_path / "rec", CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0))
    rec.add(999.0, np.full((48, 64), 2.0, np.float32), np.zeros((48, 64, 3), np.uint8))  # a whole frame
    full = tmp_path / "rec" / "depth" / "1000.000000.png"
    full.symlink_to("/dev/full")  # the disk refuses this image
    with pytest.raises(OutputError, match=f"{full}: cannot write \\(No space left on device\\)"):
        rec.add(1000.0, np.full((48, 64), 2.0, np.float32), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(OutputError, match=str(full)):  # the first error again, once the lists are written
        rec.close()
    assert _listed(tmp_path / "rec") == ["depth/999.000000.png"]
    assert capfd.readouterr().err == ""  # nothing from libpng


@pytest.mark.slow
def test_simulate_record_on_a_full_disk_is_one_line_in_a_real_process(tmp_path):
    """A genuine kernel refusal (RLIMIT_FSIZE -> EFBIG) of the first depth image, nothing simulated."""
    limit = 100_000  # config.yaml and the logs fit, a 848x480 depth PNG does not
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); from evland3d.cli import main; "
        f"sys.exit(main(['simulate', 'warehouse', *{_SHORT_FLIGHT!r}, '--record', {str(tmp_path / 'rec')!r}, "
        f"'--out', {str(tmp_path / 'o')!r}]))"
    )
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    line = _one_line(p.stderr)
    assert line.startswith(f"evland3d: error: {tmp_path / 'rec' / 'depth'}") and "File too large" in line, line


# ------------------------------------------------------------------------- stopped simulated runs


def _sitl(tmp_path: Path):
    import numpy as np

    from evland3d.sim import scenes
    from evland3d.sim.sitl import Sitl

    scene = scenes.build_scene("flat_floor_with_boxes", seed=0)
    ports = dict(companion_port=0, gcs_port=0, camera_port=0)
    return Sitl(scene, load_config(), np.array([0.0, 0.0, 4.0]), 0, **ports, lockstep=True, out_dir=tmp_path / "o")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stopped_sitl_says_interrupted_in_sitl_json_like_simulate(tmp_path, signum):
    """sitl.json had no "interrupted" field and outcome "stopped"; landing.json's definition now serves both."""
    import threading

    from evland3d.signals import sigterm_as_interrupt

    sitl = _sitl(tmp_path)  # lockstep: waits for a companion that never comes
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signum))
    with _within(20), sigterm_as_interrupt(), pytest.raises(KeyboardInterrupt):
        timer.start()
        sitl.run()
    timer.join()
    verdict = json.loads((tmp_path / "o" / "sitl.json").read_text())
    name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    assert verdict["interrupted"] is True and verdict["outcome"] == "interrupted"
    assert verdict["reason"] == f"{name} at t=0.0 s"


def test_a_sitl_that_ends_by_itself_says_not_interrupted(tmp_path):
    sitl = _sitl(tmp_path)
    sitl.stop()
    assert sitl.run()["interrupted"] is False
    assert json.loads((tmp_path / "o" / "sitl.json").read_text())["interrupted"] is False


@pytest.mark.parametrize("stop_after_frames", [1, pytest.param(15, marks=pytest.mark.slow)])  # before, after the commit
def test_an_interrupted_simulate_report_still_writes_the_report_of_what_was_flown(
    tmp_path, capsys, monkeypatch, stop_after_frames
):
    """``simulate --report`` stopped in flight wrote no report.html; now it reports what was flown."""
    from evland3d.evaluation.suite import SMALL_CAMERA
    from evland3d.sim.sitl import SimulatedVehicle

    render = SimulatedVehicle.render

    def render_then_stop(self, with_color):
        frame = render(self, with_color)
        if self.frames == stop_after_frames:
            os.kill(os.getpid(), signal.SIGTERM)
        return frame

    monkeypatch.setattr(SimulatedVehicle, "render", render_then_stop)
    out = tmp_path / "o"
    argv = ["simulate", "open_clutter", "--seed", "3", "--report", "--out", str(out)]
    for s in SMALL_CAMERA:
        argv += ["--set", s]
    try:
        assert main(argv) == 130
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    captured = capsys.readouterr()
    assert _one_line(captured.err).startswith("evland3d: interrupted after ")
    assert f"report: {out / 'report.html'}" in captured.out
    html = (out / "report.html").read_text()
    assert "interrupted" in html and json.loads((out / "landing.json").read_text())["outcome"] == "interrupted"


# ------------------------------------------------------------------------ third pass (issue 14)


@pytest.mark.parametrize(
    "argv",
    [
        ["process", "{S}", "--out", "{L}", "--no-progress"],
        ["process", "{S}", "--out", "{L}/sub", "--no-progress"],
        ["process", "{S}", "--out", "{T}/o", "--no-progress", "--live-record", "{L}"],
        ["inspect", "{S}", "--out", "{L}"],
        ["simulate", "--out", "{L}"],
        ["simulate", "--out", "{T}/o", "--record", "{L}"],
        ["sitl", "--out", "{L}"],
        ["onboard", "--source", "{S}", "--dry-run", "--log", "{L}"],
        ["evaluate", "--out", "{L}", "--no-progress"],
    ],
    ids=[
        "process-out",
        "process-out-under-it",
        "live-record",
        "inspect-out",
        "simulate-out",
        "simulate-record",
        "sitl-out",
        "onboard-log",
        "evaluate-out",
    ],
)
def test_an_output_through_a_dangling_link_is_one_line_and_nothing_is_created_where_it_points(tmp_path, capsys, argv):
    """`ln -s /nonexistent/x out; process ... --out out` said "File exists"; a link into an existing
    folder would have had the run write there. Every writer refuses it (outputs.refuse_dangling_link)."""
    (tmp_path / "elsewhere").mkdir()
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "elsewhere" / "x")
    args = [a.format(S=SAMPLE, L=link, T=tmp_path) for a in argv]
    with _within(60):
        rc = main(args)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2
    assert line.startswith(f"evland3d: error: {link}") and "dangling symbolic link" in line, line
    assert str(tmp_path / "elsewhere" / "x") in line
    assert list((tmp_path / "elsewhere").iterdir()) == []  # nothing written where the link points


def _disk_full_at(monkeypatch, name: str) -> None:
    """The disk fills while the (temporary) file of ``name`` is written: its fsync fails with ENOSPC."""
    real_fsync = os.fsync

    def fsync(fd):
        if os.path.basename(os.readlink(f"/proc/self/fd/{fd}")).startswith(f".{name}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as Pillow's: no file name
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["inspect", "{S}", "--out", "{O}"], "panels/rgb.png"),
        (["inspect", "{S}", "--out", "{O}"], "panels/belief_over_time.png"),
        (["process", "{S}", "--out", "{O}", "--report", "--no-progress"], "report.html"),
    ],
    ids=["inspect-panel", "inspect-evolution", "process-report"],
)
def test_a_whole_file_result_on_a_full_disk_is_one_line_naming_that_file(tmp_path, capsys, monkeypatch, argv, name):
    """`inspect --out FULL` said "an output file: No space left on device" (a figure written by Pillow)."""
    out = tmp_path / "o"
    _disk_full_at(monkeypatch, Path(name).name)
    rc = main([a.format(S=SAMPLE, O=out) for a in argv])
    assert rc == 2
    assert (
        _one_line(capsys.readouterr().err) == f"evland3d: error: {out / name}: cannot write (No space left on device)"
    )
    assert not (out / name).exists()
    assert json.loads((out / "decision.json").read_text())  # what was written before is kept, whole


@pytest.mark.parametrize("name", ["results.csv", "summary.png"])
def test_the_evaluation_tables_and_plots_on_a_full_disk_name_their_file(tmp_path, monkeypatch, name):
    from evland3d.evaluation import report

    rows = [{"case": "warehouse", "seed": 0, "method": "full", "unsafe_commit": 0}]
    _disk_full_at(monkeypatch, name)
    with pytest.raises(OutputError, match=f"^{tmp_path / name}: cannot write \\(No space left on device\\)$"):
        if name.endswith(".csv"):
            report.write_csv(tmp_path / name, rows)
        else:
            report.plot_summary([], tmp_path / name)


KEY_HEX = "0123456789abcdef" * 4


@pytest.mark.parametrize(
    ("content", "holds"),
    [
        (b"not hex at all\n", "11 characters (whitespace ignored), and 'n' is not a hex digit"),
        (b"z" * 64 + b"\n", "64 characters (whitespace ignored), and 'z' is not a hex digit"),
        (KEY_HEX[:-1].encode() + b"g\n", "64 characters (whitespace ignored), and 'g' is not a hex digit"),
        (b"abcd\n", "4 hex digits, not 64"),
        ((KEY_HEX + "00").encode(), "66 hex digits, not 64"),
        (b"", "nothing"),
        (b" \n\t\n", "only whitespace"),
        (bytes(range(200, 240)), "40 bytes, not text"),
        (b"\x01" * 31, "31 bytes, not text"),
    ],
    ids=["text", "64-non-hex", "one-bad-digit", "short-hex", "long-hex", "empty", "whitespace", "binary", "31-raw"],
)
def test_a_signing_key_file_that_holds_no_key_says_what_it_must_hold_in_one_line(tmp_path, capsys, content, holds):
    """A non-hex key said "expected 32 raw bytes or 64 hex characters, got 65 bytes" (the newline counted)."""
    key = tmp_path / "key"
    key.write_bytes(content)
    rc = main(
        ["onboard", "--source", str(SAMPLE), "--dry-run", "--signing-key", str(key)] + ["--log", str(tmp_path / "l")]
    )
    assert rc == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: signing key file {key}: must hold the 32-byte key as 64 hex digits (0-9, a-f; "
        f"e.g. from `openssl rand -hex 32`) or as exactly 32 raw bytes; it holds {holds}"
    )


@pytest.mark.parametrize(
    "content",
    [
        KEY_HEX.encode(),
        KEY_HEX.upper().encode() + b"\r\n",
        " ".join(KEY_HEX[i : i + 2] for i in range(0, 64, 2)).encode(),
    ],
    ids=["hex", "upper-crlf", "spaced"],
)
def test_a_hex_signing_key_is_read_whatever_its_whitespace(tmp_path, content):
    from evland3d.execution.mavlink_link.signing import load_signing_key

    (tmp_path / "key").write_bytes(content)
    assert load_signing_key(tmp_path / "key") == bytes.fromhex(KEY_HEX)


MCAP_MAGIC = b"\x89MCAP0\r\n"


@pytest.mark.parametrize("second", ["process", "onboard"])
def test_a_second_run_recording_into_a_live_record_in_use_is_refused_and_the_first_file_stays_whole(
    tmp_path, capsys, second
):
    """Two runs with one --live-record both exited 0 and wrote one interleaved file; the lock of
    outputs.LineFile (outputs.FileLock) is taken before the SDK opens the file."""
    pytest.importorskip("foxglove")
    from evland3d.live import LiveView

    rec = tmp_path / "view.mcap"
    first = LiveView(load_config(), None, str(rec))
    try:
        argv = {
            "process": ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress"],
            "onboard": ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(tmp_path / "l.jsonl")],
        }[second]
        assert main([*argv, "--live-record", str(rec)]) == 2
        assert _one_line(capsys.readouterr().err) == (
            f"evland3d: error: {rec}: another evland3d run is writing this file (give another path)"
        )
    finally:
        first.close()
    data = rec.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC)  # the first run's file, whole
    again = LiveView(load_config(), None, str(rec))  # released at close
    again.close()


def _fake_job(spec: dict) -> list[dict]:
    """A job of the suite in a millisecond: one row naming it (module level: a pool worker imports it)."""
    return [{"case": spec["case"], "seed": spec["seed"], "method": "full", "frames": 7}]


def _fake_scored_job(spec: dict) -> list[dict]:
    """A job of the suite in a millisecond with every field the summary reads (module level, as above)."""
    return [
        {
            "case": spec["case"],
            "scene": spec["case"],
            "seed": spec["seed"],
            "method": "full",
            "param": "",
            "value": "",
            "sweep_of": "",
            "source": "search frames",
            "has_site": True,
            "committed": True,
            "decision_time_s": 0.2,
            "decision_frame": 2,
            "site_x_m": 0.0,
            "site_y_m": 0.0,
            "site_radius_m": 0.8,
            "true_clearance_m": 1.1,
            "unsafe": False,
            "correct_no_site": None,
            "frames": 3,
            "landed": None,
            "crashed": None,
            "touchdown_error_m": None,
            "outcome": None,
            "crosscheck_runs": 1,
            "crosscheck_refusals": 0,
            "crosscheck_failed": None,
            "crosscheck_ms": 1.0,
            "step_ms_median": 2.0,
            "job_wall_s": 0.01,
        }
    ]


class _StopAfter:
    """A progress bar that turns into a stop signal once ``n`` jobs have finished."""

    def __init__(self, n: int):
        self.n = n

    def update(self, k: int = 1) -> None:
        self.n -= k
        if self.n <= 0:
            from evland3d.signals import Terminated

            raise Terminated("SIGTERM")

    def close(self) -> None:
        pass


@pytest.mark.parametrize("jobs", [1, 2], ids=["in-process", "pool"])
def test_a_stopped_evaluation_writes_the_finished_runs_marked_interrupted_and_no_summary(
    tmp_path, capsys, monkeypatch, jobs
):
    """SIGTERM / Ctrl-C during `evaluate` (exit 130) wrote nothing of the jobs that had finished."""
    import evland3d.evaluation.engines as engines

    out = tmp_path / "ev"
    out.mkdir()
    for name in ("results.csv", "summary.md", "summary.csv", "summary.png", "sensitivity.png"):  # an earlier run
        (out / name).write_text("earlier\n")
    monkeypatch.setattr(engines, "run_job", _fake_job)
    monkeypatch.setattr(engines, "_progress", lambda total, enabled: _StopAfter(2))
    argv = ["evaluate", "--cases", "warehouse", "--seeds", "4", "--sensitivity-seeds", "0"]
    rc = main([*argv, "--jobs", str(jobs), "--out", str(out), "--no-progress"])
    cap = capsys.readouterr()
    assert rc == 130
    assert _one_line(cap.err) == "evland3d: interrupted after 2 of 4 jobs"
    assert f"2 of 4 jobs had finished, their results in {out}/results.csv" in cap.out
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 2 and {r["case"] for r in rows} == {"warehouse"} and {r["frames"] for r in rows} == {"7"}
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] is True and run["stopped_by"] == "SIGTERM"
    assert (run["jobs_finished"], run["jobs_total"]) == (2, 4)
    # no summary claiming the suite (the lock: evaluate's --out is a RunFolder like any other)
    assert sorted(p.name for p in out.iterdir()) == [".evland3d.lock", "results.csv", "run.json"]


def test_a_complete_evaluation_says_it_was_not_interrupted(tmp_path, monkeypatch):
    import evland3d.evaluation.engines as engines
    import evland3d.evaluation.report as report
    from evland3d.evaluation import run_evaluation

    monkeypatch.setattr(engines, "run_job", _fake_job)
    monkeypatch.setattr(report, "write_report", lambda rows, out, header="": [])
    run_evaluation(tmp_path / "ev", ["warehouse"], [0, 1], 10, "local", 1, None, 0, 0, [], False)
    run = json.loads((tmp_path / "ev" / "run.json").read_text())
    assert run["interrupted"] is False and (run["jobs_finished"], run["jobs_total"]) == (2, 2)


@contextlib.contextmanager
def _scheduler_address(kind: str):
    """A loopback address where no Dask scheduler answers: ``kind`` says what is there instead."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()
    if kind == "refused":
        srv.close()  # nothing listens: every connect is refused
    else:
        srv.listen(8)

    def http_proxy():  # what answered 10.255.255.1:1 in the tester's network: an HTTP proxy
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            with conn:
                conn.recv(4096)
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")

    thread = threading.Thread(target=http_proxy, daemon=True) if kind == "http" else None
    if thread is not None:
        thread.start()
    try:
        yield f"127.0.0.1:{port}"
    finally:
        stop.set()
        if thread is not None:
            thread.join(2)
        srv.close()


@pytest.mark.parametrize(
    ("kind", "problem"),
    [
        ("http", "what answers there is not a Dask scheduler (its reply is not Dask's protocol: MemoryError)"),
        ("refused", "cannot reach the Dask scheduler (no answer within 1 s"),  # then ": Connection refused" or ")"
        (
            "silent",
            "cannot reach the Dask scheduler (no answer within 1 s: connected, but nothing answered the handshake)",
        ),
    ],
    ids=["http-proxy", "refused", "silent"],
)
def test_a_scheduler_that_is_no_dask_scheduler_is_one_line_naming_it_within_the_connect_timeout(
    tmp_path, capsys, monkeypatch, kind, problem
):
    """`evaluate --engine dask --scheduler 10.255.255.1:1` ended in a 51-line MemoryError traceback:
    an HTTP proxy answered, and distributed read "HTTP/1.1" as a frame length (3 EiB)."""
    pytest.importorskip("distributed", reason="the dask extra (pip install 'evland3d[dask]') is not installed")
    import evland3d.evaluation.engines as engines

    monkeypatch.setattr(engines, "SCHEDULER_CONNECT_S", 1.0)
    monkeypatch.setattr(engines, "run_job", _fake_job)
    with _scheduler_address(kind) as address:
        t0 = time.monotonic()
        rc = main(
            ["evaluate", "--cases", "warehouse", "--seeds", "1", "--sensitivity-seeds", "0"]
            + ["--engine", "dask", "--scheduler", address, "--out", str(tmp_path / "ev"), "--no-progress"]
        )
        elapsed = time.monotonic() - t0
    assert rc == 2
    assert _one_line(capsys.readouterr().err).startswith(f"evland3d: error: --scheduler {address}: {problem}")
    assert elapsed < 8, f"{elapsed:.1f} s for a connect timeout of 1 s"


def test_the_dask_engine_without_the_dask_extra_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed: ImportError
    rc = main(["evaluate", "--quick", "--engine", "dask", "--out", str(tmp_path / "ev"), "--no-progress"])
    assert rc == 2
    assert _one_line(capsys.readouterr().err) == (
        "evland3d: error: --engine dask needs dask.distributed: pip install 'evland3d[dask]'"
    )


# ------------------------------------------------- third pass (issue 14): output paths of every command

#: every output path of every command, {P} the path under test ({S} the sample recording, {T} tmp_path)
OUTPUT_ROLES = {
    "process-out": ["process", "{S}", "--out", "{P}", "--no-progress"],
    "process-live-record": ["process", "{S}", "--out", "{T}/o", "--no-progress", "--live-record", "{P}"],
    "inspect-out": ["inspect", "{S}", "--out", "{P}"],
    "simulate-out": ["simulate", "--out", "{P}"],
    "simulate-record": ["simulate", "--out", "{T}/o", "--record", "{P}"],
    "sitl-out": ["sitl", "--out", "{P}", "--companion-port", "0", "--gcs-port", "0", "--camera-port", "0"],
    "onboard-log": ["onboard", "--source", "{S}", "--dry-run", "--log", "{P}"],
    "evaluate-out": ["evaluate", "--out", "{P}", "--no-progress", "--quick"],
}
FOLDER_ROLES = ["process-out", "inspect-out", "simulate-out", "simulate-record", "sitl-out", "evaluate-out"]


def _run_role(role: str, path, tmp_path) -> int:
    return main([a.format(S=SAMPLE, P=path, T=tmp_path) for a in OUTPUT_ROLES[role]])


@pytest.mark.parametrize("role", list(OUTPUT_ROLES))
def test_an_output_path_with_a_component_too_long_is_one_line_naming_it(tmp_path, capsys, role):
    """`process base --out $(printf 'd%.0s' $(seq 300))` was a 51-line traceback (ENAMETOOLONG from
    pathlib's is_symlink in the dangling-link check): the user's path, one line, exit 2."""
    path = tmp_path / ("d" * 300) / "x"
    with _within(60):
        rc = _run_role(role, path, tmp_path)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2
    assert line.startswith("evland3d: error: ") and "d" * 300 in line and "(File name too long)" in line, line


@pytest.mark.parametrize("kind", ["file", "fifo", "under-a-file"])
@pytest.mark.parametrize("role", FOLDER_ROLES)
def test_an_output_folder_that_is_a_file_says_so_in_one_line(tmp_path, capsys, role, kind):
    """`evaluate --out FILE` / `sitl --out FILE` said "(File exists)"; every command says what it is."""
    f = tmp_path / "f"
    if kind == "fifo":
        os.mkfifo(f)
    else:
        f.write_text("mine\n")
    path = f / "sub" if kind == "under-a-file" else f
    with _within(60):
        rc = _run_role(role, path, tmp_path)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2
    what = "a FIFO (named pipe)" if kind == "fifo" else "a file"
    where = f"runs through {f}, which is" if kind == "under-a-file" else "is"
    assert line == f"evland3d: error: {path}: {where} {what}, not a folder", line
    if kind != "fifo":
        assert f.read_text() == "mine\n"


def test_the_cli_reports_a_path_error_of_any_writer_in_one_line(capsys, monkeypatch):
    """The last resort (cli.main): an OSError of a path the user gave, from a writer that did not say it."""
    import evland3d.cli as cli

    for code in (errno.ENAMETOOLONG, errno.ELOOP, errno.ENOTDIR, errno.EISDIR):

        def boom(args, code=code):
            raise OSError(code, os.strerror(code), "some/path")

        monkeypatch.setattr(cli, "_cmd_inspect", boom)
        assert main(["inspect", "x"]) == 2
        assert _one_line(capsys.readouterr().err) == f"evland3d: error: some/path: {os.strerror(code)}"


def _listing(folder: Path) -> tuple:
    """Every path under ``folder`` (links not followed), with the bytes of each regular file; the lock aside."""
    return tuple(
        (p.relative_to(folder).as_posix(), p.read_bytes() if p.is_file() and not p.is_symlink() else None)
        for p in sorted(folder.rglob("*"))
        if p.name != ".evland3d.lock"
    )


def _users_thing(kind: str, p: Path) -> None:
    """Something no evland3d run writes at ``p``: the user's data under a result name."""
    if kind == "folder-tree":
        (p / "sub").mkdir(parents=True)
        (p / "sub" / "user.txt").write_text("keep\n")
    elif kind == "file":
        p.write_text("keep\n")
    elif kind == "folder-with-a-note":
        p.mkdir()
        (p / "a.png").write_bytes(b"png")
        (p / "notes.txt").write_text("keep\n")
    elif kind == "symlink":
        (p.parent / "elsewhere.txt").write_text("keep\n")
        p.symlink_to(p.parent / "elsewhere.txt")
    else:
        os.mkfifo(p)


def _users_things():
    from evland3d.outputs import FOLDER_NAMES, RECORDING_NAMES, RESULT_NAMES

    for names, option in ((RESULT_NAMES, "--out"), (RECORDING_NAMES, "--record")):
        for name in names:
            kinds = ["file", "folder-with-a-note"] if name in FOLDER_NAMES else ["folder-tree", "fifo"]
            for kind in [*kinds, "symlink"]:
                yield pytest.param(names, option, name, kind, id=f"{option}-{name}-{kind}")


@pytest.mark.parametrize(("names", "option", "name", "kind"), list(_users_things()))
def test_a_run_folder_removes_only_what_a_run_wrote_and_refuses_the_users_data(tmp_path, names, option, name, kind):
    """`mkdir -p odj/decision.json/sub; process base --out odj` deleted that tree (exit 0); a file named
    `panels` in an inspect --out folder was deleted too. What no run of ours writes is refused, naming it,
    before anything is removed (an earlier run's other files stay too)."""
    from evland3d.outputs import FOLDER_NAMES, RunFolder

    out = tmp_path / "o"
    out.mkdir()
    for other in names:  # an earlier run's results beside the user's thing
        if other in FOLDER_NAMES:
            (out / other).mkdir()
            (out / other / "x.png").write_bytes(b"png")
        elif other != name:
            (out / other).write_text("earlier run\n")
    if (out / name).exists():
        shutil.rmtree(out / name)
    _users_thing(kind, out / name)
    before = _listing(tmp_path)
    with pytest.raises(OutputError) as exc:
        RunFolder(out, names=names, option=option)
    msg = str(exc.value)
    assert msg.startswith(f"{out / name}: ") and msg.endswith(f"; move it or give another {option}"), msg
    assert _listing(tmp_path) == before
    RunFolder(out, clear=False).close()  # the lock was released


def test_a_run_folder_removes_an_earlier_runs_results_and_nothing_else(tmp_path):
    from evland3d.outputs import FOLDER_NAMES, RESULT_NAMES, RunFolder

    out = tmp_path / "o"
    out.mkdir()
    for name in RESULT_NAMES:
        if name in FOLDER_NAMES:
            (out / name).mkdir()
            (out / name / "sheet.png").write_bytes(b"png")
            (out / name / ".sheet.png.abc.tmp").write_bytes(b"pn")
        else:
            (out / name).write_text("earlier\n")
    (out / "notes.txt").write_text("mine\n")
    (out / "mine").mkdir()
    (out / "mine" / "decision.json").write_text("mine\n")
    with RunFolder(out):
        pass
    assert sorted(p.name for p in out.iterdir()) == [".evland3d.lock", "mine", "notes.txt"]
    assert (out / "mine" / "decision.json").read_text() == "mine\n"


@pytest.mark.parametrize(
    "argv", [["process", "{S}", "--out", "{O}", "--no-progress"], ["inspect", "{S}", "--out", "{O}"]]
)
def test_a_run_into_a_folder_holding_the_users_data_under_a_result_name_is_one_line(tmp_path, capsys, argv):
    out = tmp_path / "odj"
    (out / "decision.json" / "sub").mkdir(parents=True)
    (out / "decision.json" / "sub" / "user.txt").write_text("keep\n")
    (out / "panels").write_text("mine\n")
    before = _listing(tmp_path)
    assert main([a.format(S=SAMPLE, O=out) for a in argv]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"evland3d: error: {out}/") and "move it or give another --out" in line, line
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("role", FOLDER_ROLES)
def test_a_second_run_into_any_output_folder_in_use_is_refused_and_the_first_runs_files_untouched(
    tmp_path, capsys, role
):
    """Two `evaluate --out X` at once both exited 0 (one run's results lost); `sitl --out X` while another
    sitl wrote X likewise. Every output folder is a RunFolder: its lock refuses the second run."""
    from evland3d.outputs import EVALUATION_NAMES, RECORDING_NAMES, RESULT_NAMES, SITL_NAMES, RunFolder

    names = {"simulate-record": RECORDING_NAMES, "sitl-out": SITL_NAMES, "evaluate-out": EVALUATION_NAMES}
    option = "--record" if role == "simulate-record" else "--out"
    x = tmp_path / "X"
    with RunFolder(x, names=names.get(role, RESULT_NAMES), option=option) as first:
        (first / names.get(role, RESULT_NAMES)[0]).write_text("the first run's\n")
        before = _listing(x)
        with _within(60):
            rc = _run_role(role, x, tmp_path)
        assert _listing(x) == before
    assert rc == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: {x}: another evland3d run is writing into this folder (give another {option})"
    )


def test_evaluate_clears_an_earlier_runs_results_and_names_only_the_files_it_wrote(tmp_path, capsys, monkeypatch):
    """`evaluate --sensitivity-seeds 1 --out D`, then `--sensitivity-seeds 0 --out D`: the first run's
    sensitivity.csv/.png stayed, and the message listed sensitivity.png (also in a fresh folder)."""
    import evland3d.evaluation.engines as engines
    from evland3d.outputs import EVALUATION_NAMES

    monkeypatch.setattr(engines, "run_job", _fake_scored_job)
    out = tmp_path / "ev"
    out.mkdir()
    for name in EVALUATION_NAMES:
        (out / name).write_text("an earlier run's\n")
    (out / "notes.txt").write_text("mine\n")
    argv = ["evaluate", "--cases", "warehouse", "--seeds", "1", "--sensitivity-seeds", "0", "--jobs", "1"]
    for folder in (out, tmp_path / "fresh"):
        assert main([*argv, "--out", str(folder), "--no-progress"]) == 0
        written = sorted(p.name for p in folder.iterdir() if p.name in EVALUATION_NAMES)
        assert "sensitivity.csv" not in written and "sensitivity.png" not in written
        assert all("an earlier run's" not in (folder / n).read_text(errors="replace") for n in written)
        line = capsys.readouterr().out.strip().splitlines()[-1]
        assert line.startswith(f"results in {folder}/ (") and "sensitivity" not in line, line
        assert sorted(line.split("(", 1)[1].rstrip(")").split(", ")) == written
    assert (out / "notes.txt").read_text() == "mine\n"


_FILL_TRAJECTORY = """
import resource, signal, sys
import numpy as np
from evland3d.errors import OutputError
from evland3d.sim.trajectory import TrajectoryCsv
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the kernel refuses the write (EFBIG) instead of killing us
resource.setrlimit(resource.RLIMIT_FSIZE, (8192 + 37, 8192 + 37))
t = TrajectoryCsv(sys.argv[1])
try:
    for k in range(10_000):
        t.row(k * 0.01, np.array([1.0, 2.0, -3.0]), np.zeros(3), np.ones(3), "DESCEND", 0.12345)
except OutputError as exc:
    print(exc)
    sys.exit(2)
"""


def _whole_rows(path: Path) -> list[list[str]]:
    from evland3d.sim.trajectory import TRAJECTORY_COLUMNS

    text = path.read_text()
    assert text.endswith("\n"), text[-80:]
    rows = list(csv.reader(text.splitlines()))
    assert rows[0] == list(TRAJECTORY_COLUMNS)
    assert all(len(r) == len(TRAJECTORY_COLUMNS) for r in rows), [r for r in rows if len(r) != 12][:2]
    return rows


def test_a_trajectory_on_a_disk_that_fills_keeps_only_whole_rows_in_a_real_process(tmp_path):
    """A streaming trajectory.csv on a full disk ended with a row of 5 of its 12 fields (a buffered
    writer cut at 8192 bytes): it goes through outputs.LineFile, cut back to the last whole row."""
    path = tmp_path / "trajectory.csv"
    r = subprocess.run([sys.executable, "-c", _FILL_TRAJECTORY, str(path)], env=ENV, capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert r.stdout.strip() == f"{path}: cannot write (File too large)"
    rows = _whole_rows(path)
    assert len(rows) > 10 and path.stat().st_size <= 8192 + 37


@pytest.mark.parametrize("fail_after", [1, 7, 40])
def test_a_trajectory_row_the_disk_refuses_mid_way_is_cut_back_and_the_rows_before_kept(
    tmp_path, monkeypatch, fail_after
):
    from evland3d.sim.trajectory import TrajectoryCsv

    path = tmp_path / "trajectory.csv"
    real_write = os.write
    calls = {"n": 0}

    def write(fd, data):
        calls["n"] += 1
        if calls["n"] > fail_after:  # a few bytes go, then the disk is full
            real_write(fd, bytes(data[:5]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    t = TrajectoryCsv(path)
    monkeypatch.setattr(os, "write", write)
    with pytest.raises(OutputError, match=r"trajectory.csv: cannot write \(No space left on device\)"):
        for k in range(100):
            t.row(k * 0.01, np.array([1.0, 2.0, -3.0]), np.zeros(3), np.ones(3), "ALIGN", None)
    monkeypatch.setattr(os, "write", real_write)
    t.close()
    assert len(_whole_rows(path)) == 1 + fail_after


# ------------------------------------- third pass (issue 14): every pair of a run's paths, from the parser


def _value_options(command: str) -> set[str]:
    """Every option (and positional) of ``command`` that takes a value, read from the argparse parser."""
    import argparse

    from evland3d.cli_parser import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest for a in sub.choices[command]._actions if a.nargs != 0 and not isinstance(a, argparse._HelpAction)}


def test_every_option_of_every_command_is_listed_as_a_path_or_not():
    """A new path option is caught: every value-taking option of the parser is in cli.PATH_OPTIONS (the
    one list the outputs-over-inputs check reads) or in cli.OTHER_OPTIONS (no path)."""
    import argparse

    from evland3d.cli import OTHER_OPTIONS, PATH_OPTIONS
    from evland3d.cli_parser import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(PATH_OPTIONS) == set(OTHER_OPTIONS)
    for command in sub.choices:
        listed = set(PATH_OPTIONS[command]) | set(OTHER_OPTIONS[command])
        assert _value_options(command) == listed, command
        assert not set(PATH_OPTIONS[command]) & set(OTHER_OPTIONS[command])


#: the fewest arguments each command runs with ({T}: tmp_path); path options are added by the test
_BASE_ARGV = {
    "process": ["process", "--no-progress"],
    "simulate": ["simulate", "--set", "sim.duration_limit_s=1"],
    "inspect": ["inspect"],
    "sitl": ["sitl", "--companion-port", "0", "--gcs-port", "0", "--camera-port", "0"],
    "onboard": ["onboard", "--dry-run", "--max-frames", "2"],
    "ros2": ["ros2", "--dry-run", "--max-frames", "2"],
    "evaluate": ["evaluate", "--quick", "--no-progress"],
}
_POSITIONAL = {("process", "source"), ("inspect", "source"), ("simulate", "scene"), ("sitl", "scene")}


def _path_pairs():
    """Every (output, input) and (output, output) pair of every command's PATH_OPTIONS."""
    from evland3d.cli import INPUT, PATH_OPTIONS

    for command, roles in PATH_OPTIONS.items():
        outputs = [d for d, r in roles.items() if r != INPUT]
        inputs = [d for d, r in roles.items() if r == INPUT]
        for i, out in enumerate(outputs):
            for other in [*inputs, *outputs[:i]]:
                yield pytest.param(command, out, other, id=f"{command}-{out}-{other}")


def _an_input(command: str, dest: str, path: Path) -> None:
    """An input of role ``dest`` at ``path``: a recording folder, a mesh, a config, a key."""
    if dest == "source":
        shutil.copytree(SAMPLE, path)
    elif dest == "scene":
        path.write_text("v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\nf 1 2 3\nf 1 3 4\n")
    elif dest == "config":
        path.write_text("{}\n")
    else:
        path.write_text("ab" * 32 + "\n")


@pytest.mark.parametrize(("command", "out", "other"), list(_path_pairs()))
def test_no_output_of_a_run_is_one_of_its_inputs_or_another_of_its_outputs(tmp_path, capsys, command, out, other):
    """`simulate m1.obj --live-record m1.obj` made the scene mesh an MCAP; `onboard --log key.bin
    --signing-key key.bin` appended log lines to the key; `process --out o --live-record o/frames.jsonl`
    lost the MCAP; `onboard --log x --live-record x` lost the log. Every pair of cli.PATH_OPTIONS, the
    two made to meet: refused in one line before anything is written, every file as it was."""
    from evland3d.cli import INPUT, OUTPUT_FILE, PATH_OPTIONS

    roles = PATH_OPTIONS[command]
    shared = tmp_path / "shared"
    paths: dict[str, Path] = {}
    if roles[other] == INPUT:
        if roles[out] == OUTPUT_FILE or other == "source":
            # the output file is the input (for a recording: one of its files); a folder is the recording
            _an_input(command, other, shared)
            paths[other] = shared
            paths[out] = shared / "depth.txt" if other == "source" and roles[out] == OUTPUT_FILE else shared
        else:  # a folder whose result (the first name) is the input
            names, _ = roles[out]
            shared.mkdir()
            _an_input(command, other, shared / names[0])
            paths[other], paths[out] = shared / names[0], shared
    elif roles[out] == OUTPUT_FILE and roles[other] == OUTPUT_FILE:
        paths[out] = paths[other] = shared
    else:  # an output file or folder at the other folder's first result name, or two folders in one
        folder, thing = (other, out) if roles[out] == OUTPUT_FILE else (out, other)
        names, _ = roles[folder]
        paths[folder] = shared
        paths[thing] = shared if roles[thing] != OUTPUT_FILE and roles[folder] != OUTPUT_FILE else shared / names[0]
    for dest, role in roles.items():  # the run's other paths, each its own
        if dest not in paths and role == INPUT and dest in ("source",):
            _an_input(command, dest, tmp_path / f"own_{dest}")
            paths[dest] = tmp_path / f"own_{dest}"
    argv = list(_BASE_ARGV[command])
    for dest, path in paths.items():
        argv += [str(path)] if (command, dest) in _POSITIONAL else ["--" + dest.replace("_", "-"), str(path)]
    before = _listing(tmp_path)
    with _within(60):
        rc = main(argv)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2, argv
    assert line.startswith("evland3d: error: --"), (argv, line)
    assert "give another path" in line or "give two different" in line, line
    assert _listing(tmp_path) == before, argv
