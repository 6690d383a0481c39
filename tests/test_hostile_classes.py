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
  answers; paths that are not UTF-8 (real processes: OpenCV segfaulted), JSON keys given twice,
  accelerometers that read no gravity or point it up, images larger than any depth camera's and MemoryError
  in a frame, a depth.txt into nothing, clouds Open3D misreads (z before x, fewer PCD rows, a coordinate
  twice), camera metadata ignored silently (distortion, unknown keys, binning, ROI), and messages that named
  the wrong cause (a BOM, an OBJ face index, a float TIFF named .png); a stop signal during numba's
  compilation, after the first one and after the run; a stop signal while --report is written; a frame that
  waited while the companion was frozen; MAVLink and sitl ports that cannot serve (port 0, in use, twice);
  an evaluation's cases or seeds given twice; config ranges: every tracker key (what OpenCV takes),
  supervisor limits that switch a safety off, numbers YAML 1.1 and 1.2 read differently, every simulator
  key, the sitl pace, an error naming its key and its source; output paths the system refuses (a component
  too long, a file where a folder is needed); the user's data under a result name (never removed); output
  folders of every command locked and cleared (evaluate, sitl); trajectory.csv on a full disk (whole rows);
  every pair of a run's paths (cli.PATH_OPTIONS, read against the parser): no output is an input or another
  output.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import functools
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import socket
import sqlite3
import stat
import struct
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
from evland3d.execution.supervisor import Observation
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


@functools.cache
def _unprivileged() -> list[str] | None:
    """A command prefix that drops root (permissions mean nothing to root), [] if not root, None if impossible:
    no setpriv, or a checkout the unprivileged user cannot import evland3d from (a 0700 folder above it)."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    prefix = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]
    probe = subprocess.run([*prefix, sys.executable, "-c", "import evland3d"], capture_output=True, timeout=60)
    return prefix if probe.returncode == 0 else None


@pytest.mark.slow
@pytest.mark.skipif(
    _unprivileged() is None,
    reason="running as root and cannot drop it: no setpriv, or the checkout is not readable by another user",
)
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
    without another pose within 20 ms are skipped (FrameError; a TUM folder leaves them out at open)."""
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
        if role == "groundtruth.txt":  # frames no pose is near are left out of the index at open, not read
            assert len(reader) == 10 - glitch  # the sample lists 10 frames
            kept = [i for i in range(10) if not 4 <= i < 4 + glitch]
            for k, i in enumerate(kept):
                T = reader.read(k).T_world_cam
                assert T is not None and abs(T[0, 3] - 0.1 * i) < 1e-6
            return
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
    "fmt, case",
    [
        (fmt, case)
        for fmt in ("ros1", "mcap", "sqlite3")
        for case in (
            "truncated",
            "no_camera_info_topic",
            "unusable_camera_info",
            "depth_topic_absent",
            "metadata_folder",
        )
        if not (fmt == "ros1" and case == "metadata_folder")  # a ROS 1 bag is one file: no metadata.yaml
    ],
)
def test_every_error_of_a_bag_names_the_bag(tmp_path, fmt, case):
    """Whatever is wrong with a bag, its SourceError and each skipped frame's FrameError start with its path."""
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


@pytest.mark.parametrize(
    "signum",
    [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2, signal.SIGINT],
    ids=lambda s: s.name,
)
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
    """The sample's 13 frames repeated with advancing timestamps, no poses (a static camera); each line names a
    file of its own (a link to the sample's image), so that no image is listed twice (h19: one warning)."""
    rec = tmp_path / "long"
    (rec / "depth").mkdir(parents=True)
    os.symlink(SAMPLE / "camera.json", rec / "camera.json")
    lines = [line for line in (SAMPLE / "depth.txt").read_text().splitlines() if line and not line.startswith("#")]
    t0 = float(lines[0].split()[0])
    body = []
    for i in range(n):
        os.symlink(SAMPLE / lines[i % len(lines)].split()[1], rec / "depth" / f"{i:05d}.png")
        body.append(f"{t0 + 0.1 * i:.3f} depth/{i:05d}.png")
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
    static, *rest = err.strip().splitlines()  # the recording has no poses: that default is said first
    assert "no camera pose with the frames" in static, err
    assert _one_line("\n".join(rest)).startswith("evland3d: interrupted after ")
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
    if kind == "missing":  # every listed image missing: refused when the folder is opened
        assert line.startswith(
            f"evland3d: error: {rec / 'depth.txt'}: the {len(pngs)} depth images it lists are all missing"
        ), line
        return
    assert line.startswith(f"evland3d: error: {pngs[0]}") and f"(and {len(pngs) - 1} more unusable frames)" in line


@pytest.mark.slow
def test_skip_warnings_are_bounded_and_held_until_a_frame_is_used(tmp_path):
    from evland3d.observers import MAX_SKIP_WARNINGS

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
        first.write({"t": 0.0, "n": 1})  # a log's records start with their time
        with pytest.raises(OutputError, match="another evland3d run is writing this file"):
            make(path)
        first.write({"t": 0.1, "n": 2})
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
    from evland3d.io import common

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]  # keeps its .png name: the decoder goes by content
    first.write_bytes(BOMBS[kind])
    decoded = []
    real_decode = common.decode_image
    monkeypatch.setattr(common, "decode_image", lambda data, *a: decoded.append(bytes(data)) or real_decode(data, *a))
    with _within(10):
        reader = open_source(str(rec))
        with pytest.raises(FrameError) as exc:
            reader.read(0)
        assert str(first) in str(exc.value) and "\n" not in str(exc.value), exc.value
        assert BOMBS[kind] not in decoded  # refused from its header, never given to the decoder
        assert reader.read(1).depth_m.shape == (480, 640)
        reader.close()


def test_a_float64_tiff_depth_image_of_the_camera_size_is_read(tmp_path):
    import cv2
    import numpy as np

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    depth = np.full((480, 640), 1500.0, np.float64)  # the recording's units: 1.5 m at depth_scale 1000
    assert cv2.imwrite(str(first.with_suffix(".tiff")), depth)
    first.with_suffix(".tiff").rename(first)
    reader = open_source(str(rec))
    got = reader.read(0).depth_m
    reader.close()
    assert got.shape == (480, 640) and np.allclose(got * reader.depth_scale, 1500.0)


def test_a_decoder_error_is_the_frames_error_naming_it(tmp_path, monkeypatch):
    import cv2

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]

    def refuse(data, *a):
        raise cv2.error("OpenCV(4.x) loadsave.cpp:77: error: (-215:Assertion failed) pixels <= CV_IO_MAX_IMAGE_PIXELS")

    monkeypatch.setattr(cv2, "imdecode", refuse)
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
        # issue 14, third pass: an output inside the source recording mixes results into its folders
        ["process", "{R}", "--out", "{R}/depth", "--no-progress"],
        ["process", "{R}", "--out", "{R}/rgb", "--no-progress"],
        ["process", "{R}", "--out", "{R}/sub", "--no-progress"],
        ["process", "{R}", "--out", "{R}/depth/sub", "--no-progress"],
        ["process", "{R}", "--out", "{DL}", "--no-progress"],  # a symbolic link to REC/depth
        ["process", "{R}", "--out", "{T}/o", "--live-record", "{R}/new.mcap", "--no-progress"],
        ["inspect", "{R}", "--out", "{R}/rgb"],
        ["onboard", "--source", "{R}", "--dry-run", "--log", "{R}/new.jsonl"],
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
    (tmp_path / "dl").symlink_to(rec / "depth")
    names = {"R": rec, "C": conf, "T": tmp_path, "LINK": tmp_path / "link.txt", "DL": tmp_path / "dl"}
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
        [("--log", tmp_path / "new.jsonl"), ("--live-record", tmp_path / "l.mcap")],
        [
            ("--out", tmp_path / "runs", RESULT_NAMES),
            ("--out", tmp_path, RESULT_NAMES),
            ("--record", tmp_path / "r", None),
        ],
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
    with _within(60):  # a hang guard: the bound itself is the equality (the smear capped at MAX_BLUR_PX)
        for length in (1e4, 1e8, 1e300):  # was an n x n kernel of n = length: minutes, uninterruptible
            assert np.array_equal(motion_blur(image, direction * length), longest)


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
    import evland3d.evaluation.engines as engines
    from evland3d.evaluation import run_evaluation

    real_open = os.open

    def refused(path, *a, **k):  # the folder's lock file, the first file a run creates in it (os.open: a FIFO
        if str(path).endswith(".evland3d.lock"):  # there is never waited on)
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    def ran(*a, **k):
        raise AssertionError("the suite ran before the folder was found unwritable")

    monkeypatch.setattr(os, "open", refused)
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
        (_MESH_HEAD.format(faces=2_000_000_000), "2,000,000,000 face elements"),  # was flown on its one face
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
        (["process", "{S}", "--out", "{O}", "--no-progress"], "belief.npz"),
    ],
    ids=["inspect-panel", "inspect-evolution", "process-report", "process-belief"],
)
def test_a_whole_file_result_on_a_full_disk_is_one_line_naming_that_file(tmp_path, capsys, monkeypatch, argv, name):
    """`inspect --out FULL` said "an output file: No space left on device" (a figure written by Pillow).
    A full disk at belief.npz (written before decision.json) lost the committed decision: no decision.json
    and no "site selected" line; now decision.json is written all the same, marked "failed" (the small
    file fits once the large one's temporary file is gone), and the summary is printed."""
    out = tmp_path / "o"
    _disk_full_at(monkeypatch, Path(name).name)
    rc = main([a.format(S=SAMPLE, O=out) for a in argv])
    assert rc == 2
    cap = capsys.readouterr()
    refused = f"{out / name}: cannot write (No space left on device)"
    kept = f'the decision is kept in {out / "decision.json"}, marked "failed"'
    assert _one_line(cap.err) == f"evland3d: error: {refused}; {kept}"
    assert not (out / name).exists()
    decision = json.loads((out / "decision.json").read_text())  # what was written before is kept, whole
    assert decision["failed"] == refused and decision["status"] == "selected"  # and says the run stopped
    if argv[0] == "process":  # the committed site is said too
        assert cap.out.startswith(f"site selected at frame {decision['frame_index']} ")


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
        (b" " * 32, "only whitespace"),  # 32 bytes: was taken as a raw key
        (KEY_HEX[:32].encode(), "32 hex digits, not 64"),  # 32 bytes: was a raw key of their ASCII codes
        (KEY_HEX[:32].encode() + b"\n", "32 hex digits, not 64"),
        (b"\xef\xbb\xbfabcd\n", "4 hex digits, not 64"),  # a BOM: "9 bytes, not text"
        (b"\xef\xbb\xbf", "nothing"),
    ],
    ids=[
        "text",
        "64-non-hex",
        "one-bad-digit",
        "short-hex",
        "long-hex",
        "empty",
        "whitespace",
        "binary",
        "31-raw",
        "32-spaces",
        "32-hex-digits",
        "32-hex-digits-newline",
        "bom-short-hex",
        "bom-only",
    ],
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
        b"\xef\xbb\xbf" + KEY_HEX.encode() + b"\n",  # an editor's BOM: was "67 bytes, not text"
    ],
    ids=["hex", "upper-crlf", "spaced", "bom"],
)
def test_a_hex_signing_key_is_read_whatever_its_whitespace(tmp_path, content):
    from evland3d.execution.mavlink_link.signing import load_signing_key

    (tmp_path / "key").write_bytes(content)
    assert load_signing_key(tmp_path / "key") == bytes.fromhex(KEY_HEX)


@pytest.mark.parametrize(
    "raw", [bytes(range(100, 132)), b"\xef\xbb\xbf" + bytes(range(200, 229))], ids=["binary", "starts-like-a-bom"]
)
def test_a_raw_signing_key_is_its_32_bytes_as_they_are(tmp_path, raw):
    """The rule: a file of hex digits and whitespace only is hex, whatever its size; any other 32 bytes are a raw
    key, also one whose first bytes are a BOM's (not stripped from a key that is not text)."""
    from evland3d.execution.mavlink_link.signing import load_signing_key

    (tmp_path / "key").write_bytes(raw)
    assert len(raw) == 32 and load_signing_key(tmp_path / "key") == raw


MCAP_MAGIC = b"\x89MCAP0\r\n"


@pytest.mark.parametrize("second", ["process", "onboard"])
def test_a_second_run_recording_into_a_live_record_in_use_is_refused_and_the_first_file_stays_whole(
    tmp_path, capsys, second
):
    """Two runs with one --live-record both exited 0 and wrote one interleaved file; the lock of
    outputs.LineFile (outputs.FileLock) is taken before the SDK opens the file."""
    pytest.importorskip("foxglove")
    from evland3d.io.registry import open_source
    from evland3d.live import LiveView
    from evland3d.pipeline import SitePipeline

    rec = tmp_path / "view.mcap"
    first = LiveView(load_config(), None, str(rec))
    reader = open_source(str(SAMPLE))
    frame = next(iter(reader.frames(None)))
    reader.close()
    pipe = SitePipeline(load_config())
    first.on_frame(pipe, frame, pipe.step(frame), False)  # a recording of a frame (one of none is removed)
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
    (out / ".evland3d.lock").touch()  # an earlier run's folder (outputs.is_run_folder)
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
    assert run["interrupted"] is True and run["stopped_by"] == "SIGTERM" and run["complete"] is False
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
    assert run["complete"] is True  # written first with "complete": false (a run stopped part-way says so)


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


# ------------------------------------------------------------------------ issue 14, the third pass (g3)


def _cli(args: list, timeout: int = 120) -> subprocess.CompletedProcess:
    """A real ``evland3d`` process: a crash of a native library (SIGSEGV) is its exit code, not pytest's."""
    return subprocess.run(
        [sys.executable, "-m", "evland3d", *args],
        env=ENV,
        capture_output=True,
        timeout=timeout,
        cwd=tempfile.gettempdir(),
    )


NOT_UTF8 = os.fsdecode(b"bad\xff\xfename")  # lone surrogates in Python's str: cv2.imread crashed on them


@pytest.mark.parametrize("where", ["recording", "parent folder"])
@pytest.mark.parametrize(
    "command",
    [
        "process",
        "onboard",
        pytest.param("process --report", marks=pytest.mark.slow),
        pytest.param("inspect", marks=pytest.mark.slow),
    ],
)
def test_a_recording_path_that_is_not_utf8_is_read_in_a_real_process(tmp_path, where, command):
    rec = tmp_path / NOT_UTF8 if where == "recording" else tmp_path / NOT_UTF8 / "rec"
    rec.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(SAMPLE, rec)
    out = tmp_path / "o"
    args = {
        "process": ["process", rec, "--out", out, "--no-progress"],
        "process --report": ["process", rec, "--out", out, "--no-progress", "--report"],  # the panels' titles
        "inspect": ["inspect", rec, "--out", out],
        "onboard": ["onboard", "--source", rec, "--dry-run", "--log", tmp_path / "x.jsonl"],
    }[command]
    p = _cli(args)
    assert p.returncode == 0, (p.returncode, p.stderr.decode(errors="replace")[-2000:])  # -11: SIGSEGV
    assert b"Traceback" not in p.stderr


@pytest.mark.parametrize("kind", ["cloud", "cloud folder", "scene mesh"])
def test_cloud_and_mesh_paths_that_are_not_utf8_are_read(tmp_path, kind):
    import open3d as o3d

    folder = tmp_path / NOT_UTF8
    folder.mkdir()
    if kind == "scene mesh":
        from evland3d.sim.scenes.mesh_file import mesh_file_scene

        mesh = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 0.1)
        path = folder / f"{NOT_UTF8}.obj"
        assert o3d.io.write_triangle_mesh(str(path), mesh)
        assert mesh_file_scene(str(path)) is not None
        return
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 60), np.linspace(-1, 1, 60)), -1).reshape(-1, 2)
    pts = np.c_[g, np.full(len(g), -2.0)]
    path = folder / f"{NOT_UTF8}.ply"
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    reader = open_source(str(folder if kind == "cloud folder" else path))
    assert len(reader.read(0).points) == len(pts)
    reader.close()


def test_no_reader_gives_opencv_a_path():
    """Every image goes through ``io.common.read_image`` (Python reads, ``cv2.imdecode`` decodes)."""
    offenders = [
        f"{p.relative_to(ROOT)}:{no}"
        for p in (ROOT / "evland3d").rglob("*.py")
        for no, line in enumerate(p.read_text().splitlines(), 1)
        if "cv2.imread(" in line or "cv2.imwrite(" in line
    ]
    assert not offenders, offenders


def _camera_json(rec: Path, text: str) -> Path:
    (rec / "camera.json").write_text(text)
    return rec / "camera.json"


@pytest.mark.parametrize("key", ["intrinsic_matrix", "depth_scale", "width"])
def test_a_json_key_given_twice_is_one_error_naming_the_file_and_the_key(tmp_path, key):
    rec = _tum_copy(tmp_path)
    cam = json.loads((rec / "camera.json").read_text())
    again = {"intrinsic_matrix": [300, 0, 0, 0, 300, 0, 320, 240, 1], "depth_scale": 1000, "width": 640}[key]
    body = json.dumps(cam)[:-1] + f', "{key}": {json.dumps(again)}}}'
    path = _camera_json(rec, body)
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    assert str(exc.value) == f"{path}: key '{key}' is given twice (which one is the camera's?)"


def test_every_json_input_goes_through_the_one_strict_parser():
    from evland3d.inputs import DuplicateKey, loads_json

    with pytest.raises(DuplicateKey):
        loads_json('{"a": {"b": 1, "b": 2}}')  # at any depth
    assert loads_json('{"a": 1, "b": [{"a": 2}]}') == {"a": 1, "b": [{"a": 2}]}
    offenders = [
        f"{p.relative_to(ROOT)}:{no}"
        for p in (ROOT / "evland3d").rglob("*.py")
        for no, line in enumerate(p.read_text().splitlines(), 1)
        if ("json.load(" in line or "json.loads(" in line) and p.name not in ("inputs.py", "cli.py", "panels.py")
    ]
    assert not offenders, offenders  # cli.py and panels.py read only our own results


def _accelerometer(rec: Path, scale: np.ndarray) -> Path:
    """The recording's accelerometer.txt with each axis multiplied by ``scale``; its pose file removed."""
    (rec / "groundtruth.txt").unlink()
    path = rec / "accelerometer.txt"
    out = []
    for line in path.read_text().splitlines():
        f = line.split()
        if line.startswith("#") or len(f) != 4:
            out.append(line)
            continue
        a = np.array([float(v) for v in f[1:]]) * scale
        out.append(f"{f[0]} {a[0]:.6f} {a[1]:.6f} {a[2]:.6f}")
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.mark.parametrize(
    ("scale", "g"), [((0, 0, 0), "= 0 g"), ((100, 100, 100), "= 100 g"), ((0.3, 0.3, 0.3), "= 0.3 g")]
)
def test_an_accelerometer_that_reads_no_gravity_is_one_error_naming_the_file_and_line(tmp_path, scale, g):
    rec = _tum_copy(tmp_path)
    path = _accelerometer(rec, np.array(scale, float))
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    msg = str(exc.value)
    assert msg.startswith(f"{path}:4: specific force") and g in msg and "0.5-2 g" in msg and "\n" not in msg, msg


@pytest.mark.parametrize(("bad", "says"), [("0.5 1 2", "got 3"), ("0.5 1 x 2", "'x'"), ("0.5 1 nan 2", "nan")])
def test_a_malformed_accelerometer_line_is_named_though_the_file_is_read_at_once(tmp_path, bad, says):
    """accelerometer.txt goes through numeric_table (one numpy pass); a bad line still gets its number."""
    rec = _tum_copy(tmp_path)
    path = _accelerometer(rec, np.array([1.0, 1.0, 1.0]))
    lines = path.read_text().splitlines()
    lines[5] = bad
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    msg = str(exc.value)
    assert msg.startswith(f"{path}:6: ") and says in msg and "\n" not in msg, msg


def test_an_inverted_accelerometer_is_refused_as_gravity_pointing_up(tmp_path, capsys):
    rec = _tum_copy(tmp_path)
    _accelerometer(rec, np.array([1.0, 1.0, -1.0]))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "gravity points up: accelerometer sign or axes wrong?" in line and str(rec) in line, line


def test_the_upright_accelerometer_still_gives_the_site_below_the_camera(tmp_path):
    rec = _tum_copy(tmp_path)
    _accelerometer(rec, np.array([1.0, 1.0, 1.0]))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    site = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert site["site"]["center_world"][2] < -3.0, site  # the floor, 4 m below the camera


@pytest.mark.parametrize("accel", [(0.0, 0.0, 0.0), (0.0, 0.0, -981.0), (0.0, np.nan, -9.8)])
def test_every_sources_frame_accelerometer_goes_through_the_one_check(accel):
    """A bag, a live camera or a SITL frame: the pipeline's pose step refuses it naming the frame's source."""
    from evland3d.pipeline import SitePipeline
    from evland3d.types import CameraIntrinsics, Frame

    pipe = SitePipeline(load_config(None))
    frame = Frame(
        index=3,
        timestamp=0.3,
        source="some.bag",
        depth_m=np.full((48, 64), 2.0, np.float32),
        intrinsics=CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0),
        accel_cam=np.array(accel),
    )
    with pytest.raises(FrameError, match=r"^some\.bag: frame 3: accelerometer: specific force .* 0\.5-2 g"):
        pipe.world_points(frame)


@pytest.mark.parametrize(("w", "h"), [(12000, 12000), (4097, 480), (640, 5000), (4096, 4097)])
def test_an_image_larger_than_any_depth_cameras_is_refused_by_the_one_camera_check(tmp_path, w, h):
    from evland3d.geometry.camera import intrinsics_problem
    from evland3d.types import CameraIntrinsics

    assert "not plausible for a depth camera" in intrinsics_problem(CameraIntrinsics(w, h, w / 2, w / 2, w / 2, h / 2))
    rec = _tum_copy(tmp_path)
    path = _camera_json(
        rec,
        json.dumps(
            {
                "width": w,
                "height": h,
                "intrinsic_matrix": [w / 2, 0, 0, 0, w / 2, 0, w / 2, h / 2, 1],
                "depth_scale": 1000,
            }
        ),
    )
    with pytest.raises(SourceError, match=f"^{path}: image size {w}x{h} is not plausible for a depth camera"):
        open_source(str(rec))
    from evland3d.types import CameraIntrinsics as K

    assert intrinsics_problem(K(4096, 4096, 2048.0, 2048.0, 2048.0, 2048.0)) is None  # the bound itself


@pytest.mark.parametrize("where", ["reading", "processing"])
def test_a_frame_that_runs_out_of_memory_is_that_frames_error(tmp_path, monkeypatch, capsys, where):
    from evland3d.io.tum import TumReader
    from evland3d.pipeline import SitePipeline

    def boom(self, *a):
        if getattr(a[0], "index", a[0]) == 1:
            raise MemoryError(
                "Unable to allocate 537. MiB for an array with shape (12000, 12000) and data type float32"
            )
        return real(self, *a)

    real = TumReader.read if where == "reading" else SitePipeline._step
    monkeypatch.setattr(
        TumReader if where == "reading" else SitePipeline, "read" if where == "reading" else "_step", boom
    )
    rec = _tum_copy(tmp_path)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [json.loads(x) for x in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    bad = [x for x in lines if x.get("skipped")]
    assert len(bad) == 1 and "frame 1: out of memory" in bad[0]["error"] and "Unable to allocate" in bad[0]["error"], (
        bad
    )


def test_a_depth_txt_into_nothing_is_refused_at_once_in_one_line(tmp_path, capsys):
    from evland3d.io.tum import MISSING_FIRST_FRAMES

    rec = _tum_copy(tmp_path)
    shutil.rmtree(rec / "depth")
    (rec / "groundtruth.txt").unlink()
    (rec / "depth.txt").write_text("".join(f"{1000 + 0.1 * i:.6f} depth/x{i}.png\n" for i in range(200_000)))
    with _within(60):  # a hang guard; was a frame-by-frame skip of every line (47 s for 2,000,000)
        assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"depth.txt: the first {MISSING_FIRST_FRAMES} depth images it lists are all missing" in line, line


@pytest.mark.parametrize(
    "n_listed, says",
    [(1, "the one depth image it lists is missing"), (3, "the 3 depth images it lists are all missing")],
)
def test_a_short_depth_txt_into_nothing_counts_its_images_right(tmp_path, capsys, n_listed, says):
    rec = _tum_copy(tmp_path)
    shutil.rmtree(rec / "depth")
    (rec / "depth.txt").write_text("".join(f"{1000 + 0.1 * i:.6f} depth/x{i}.png\n" for i in range(n_listed)))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"depth.txt: {says} (e.g. depth/x0.png not found in" in line, line


def test_some_missing_first_images_are_skipped_as_before(tmp_path):
    from evland3d.io.tum import MISSING_FIRST_FRAMES

    rec = _tum_copy(tmp_path)
    lines = [x for x in (rec / "depth.txt").read_text().splitlines() if x and not x.startswith("#")]
    t0 = float(lines[0].split()[0])
    body = [f"{t0 - 20 + 0.1 * i:.3f} depth/none_{i}.png" for i in range(MISSING_FIRST_FRAMES - 1)] + lines
    (rec / "depth.txt").write_text("\n".join(body) + "\n")
    (rec / "groundtruth.txt").unlink()  # no pose is near the added times: they would be left out at open
    reader = open_source(str(rec))  # one image there among the first N: a recording with gaps, read
    with pytest.raises(FrameError, match="not found"):
        reader.read(0)
    reader.close()


def _ply(path: Path, fmt: str, props: list[str], rows: np.ndarray, before: str = "") -> Path:
    head = f"ply\nformat {fmt} 1.0\n{before}element vertex {len(rows)}\n"
    head += "".join(f"property float {p}\n" for p in props) + "end_header\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        if fmt == "ascii":
            np.savetxt(f, rows, fmt="%.6f")
        else:
            f.write(rows.astype(">f4" if fmt == "binary_big_endian" else "<f4").tobytes())
    return path


_XYZ = np.random.default_rng(3).uniform(-2, 2, (300, 3)).astype(np.float32)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("order", ["x y z", "z y x", "x z y", "y z x", "i z x y", "y x z i"])
def test_a_valid_ply_is_read_alike_whatever_its_property_order(tmp_path, fmt, order):
    from evland3d.io.cloud import read_cloud_points

    props = order.split()
    cols = {"x": _XYZ[:, 0], "y": _XYZ[:, 1], "z": _XYZ[:, 2], "i": np.ones(len(_XYZ), np.float32)}
    path = _ply(tmp_path / "c.ply", fmt, props, np.stack([cols[p] for p in props], axis=1))
    assert np.allclose(read_cloud_points(path), _XYZ, atol=1e-5)  # z before x or y: RPly "Aborted by user"


def test_a_ply_open3d_cannot_read_and_we_cannot_either_says_why_in_one_line(tmp_path):
    from evland3d.io.cloud import read_cloud_points

    rows = _XYZ[:, ::-1]
    path = _ply(tmp_path / "c.ply", "ascii", ["z", "y", "x"], rows, before="element camera 0\nproperty float k\n")
    with pytest.raises(FrameError) as exc:
        read_cloud_points(path)
    assert "z before x or y" in str(exc.value) and "Open3D cannot read it" in str(exc.value), exc.value


@pytest.mark.parametrize("kind", ["ply z twice", "ply x twice", "pcd z twice"])
def test_a_cloud_declaring_a_coordinate_twice_is_refused(tmp_path, kind):
    from evland3d.io.cloud import read_cloud_points

    twice = kind.split()[1]
    if kind.startswith("ply"):
        path = _ply(tmp_path / "c.ply", "ascii", ["x", "y", "z", twice], np.c_[_XYZ, _XYZ[:, 2] + 5])
    else:
        path = tmp_path / "c.pcd"
        head = "VERSION 0.7\nFIELDS x y z z\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        path.write_text(head + f"WIDTH {len(_XYZ)}\nHEIGHT 1\nPOINTS {len(_XYZ)}\nDATA ascii\n")
        with open(path, "a") as f:
            np.savetxt(f, np.c_[_XYZ, _XYZ[:, 2] + 5], fmt="%.6f")
    with pytest.raises(FrameError, match=f"declares '{twice}' twice"):
        read_cloud_points(path)


def _pcd_ascii(path: Path, rows: np.ndarray, claim: int, end: str = "\n") -> Path:
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
    body = "\n".join(" ".join(f"{v:.5f}" for v in r) for r in rows) + end
    path.write_text(head + f"WIDTH {claim}\nHEIGHT 1\nPOINTS {claim}\nDATA ascii\n" + body)
    return path


@pytest.mark.parametrize("missing", [1, 50, 150])
def test_an_ascii_pcd_claiming_more_points_than_its_rows_is_refused_naming_it(tmp_path, missing):
    from evland3d.io.cloud import read_cloud_points

    path = _pcd_ascii(tmp_path / "c.pcd", _XYZ[: len(_XYZ) - missing], len(_XYZ))
    with pytest.raises(FrameError) as exc:  # Open3D filled the missing points with (0, 0, 0)
        read_cloud_points(path)
    assert str(exc.value).startswith(f"{path}: PCD header claims {len(_XYZ)} points") and "rows" in str(exc.value)


@pytest.mark.parametrize("end", ["\n", ""])
def test_an_ascii_pcd_whose_rows_match_is_read(tmp_path, end):
    from evland3d.io.cloud import read_cloud_points

    assert len(read_cloud_points(_pcd_ascii(tmp_path / "c.pcd", _XYZ, len(_XYZ), end))) == len(_XYZ)


# ------------------------------------------------------ clouds whose header and body disagree (the fourth pass)

_PROMISE_XYZ = np.random.default_rng(14).integers(1, 100, (300, 3)).astype(np.float64)  # exact in every type
_PCD_TYPES = ["F2", "F4", "F8", "I1", "I2", "I4", "I8", "U1", "U2", "U4", "U8"]


def _lzf_literal(data: bytes) -> bytes:
    """LZF of ``data`` as literal runs only (what a decoder must accept; no PCD writer is needed)."""
    return b"".join(bytes([len(data[i : i + 32]) - 1]) + data[i : i + 32] for i in range(0, len(data), 32))


def _ascii_value(v: float, kind: str) -> str:
    return f"{v:.6f}" if kind == "F" else str(int(v))  # as wide as a writer's: longer than the binary rows


def _promise_pcd(data: str, xyz: str = "F4 F4 F4", count: int = 1, width: str = "", tail: bytes = b"") -> bytes:
    """A PCD of _PROMISE_XYZ behind a double field, x y z of the TYPE/SIZE ``xyz``; WIDTH/POINTS as ``width``."""
    kinds = {"F": "f", "I": "i", "U": "u"}
    fields = [("t", "F8")] + list(zip("xyz", xyz.split()))
    dtype = np.dtype([(n, f"<{kinds[ts[0]]}{ts[1]}", (count if n in "xyz" else 1,)) for n, ts in fields])
    rec = np.zeros(len(_PROMISE_XYZ), dtype)
    for k, n in enumerate("xyz"):
        rec[n][:, 0] = _PROMISE_XYZ[:, k]
    width = width or str(len(rec))
    head = "VERSION 0.7\nFIELDS t x y z\nSIZE " + " ".join(ts[1] for _, ts in fields)
    head += "\nTYPE " + " ".join(ts[0] for _, ts in fields) + "\nCOUNT 1" + f" {count}" * 3
    head += f"\nWIDTH {width}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {width}\nDATA {data}\n"
    if data == "ascii":
        body = "".join(" ".join(_ascii_value(v, ts[0]) for n, ts in fields for v in r[n].ravel()) + "\n" for r in rec)
        return head.encode() + body.encode() + tail
    if data == "binary":
        return head.encode() + rec.tobytes() + tail
    soa = b"".join(np.ascontiguousarray(rec[n]).tobytes() for n, _ in fields)  # one field after the other
    packed = _lzf_literal(soa)
    return head.encode() + struct.pack("<II", len(packed), len(soa)) + packed + tail


def _promise_ply(
    fmt: str,
    count: str = "",
    faces: list[list[int]] | None = None,
    tail: bytes = b"",
    comments=0,
    comment: str = "c",
    end: str = "end_header\n",
    crlf: bool = False,
):
    """A PLY of _PROMISE_XYZ (float x y z), ``faces`` after the vertices; its vertex count written as ``count``,
    ``comments`` lines ``comment COMMENT`` (one when ``comment`` is given), its last line ``end``, its lines
    ended in CRLF when ``crlf``."""
    comments = comments or (comment != "c")
    head = "ply\nformat " + fmt + " 1.0\n" + f"comment {comment}\n" * comments
    head += f"element vertex {count or len(_PROMISE_XYZ)}\nproperty float x\nproperty float y\nproperty float z\n"
    if faces is not None:
        head += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    head = (head.replace("\n", "\r\n") + "end_header\r\n") if crlf else head + end
    if fmt == "ascii":
        body = _ASCII_AS_BINARY.decode()
        body += "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces or [])
        return head.encode() + body.encode() + tail
    order = ">" if fmt == "binary_big_endian" else "<"
    body = _PROMISE_XYZ.astype(order + "f4").tobytes()
    for f in faces or []:
        body += bytes([len(f)]) + np.asarray(f, order + "i4").tobytes()
    return head.encode() + body + tail


def _pcl_padded(data: bytes, fill: bytes = b"\0") -> bytes:
    """A binary PCD as PCL before 1.8 wrote it: zeros after the data, to a file of a page (4096) + the data."""
    return data + fill * (4096 - data.index(b"\n", data.index(b"\nDATA ") + 1) - 1)


_ASCII_AS_BINARY = b"".join(f"{x:.6f} {y:.6f} {z:.6f}\n".encode() for x, y, z in _PROMISE_XYZ)
_TRIS = [[0, 1, 2], [1, 2, 3], [2, 3, 4]]
_MIXED = [[0, 1, 2], [1, 2, 3, 4], [2, 3, 4]]  # a quad among triangles: no fixed row size


# (name, suffix, file bytes, what reading it must give: the points, or an error naming this)
_PROMISES = [
    *[
        (
            f"pcd {data} {ts}{' z only' if z else ''}{' COUNT 2' if count > 1 else ''}",
            ".pcd",
            _promise_pcd(data, f"F4 F4 {ts}" if z else f"{ts} {ts} {ts}", count),
            # binary_compressed with an 8-byte or half x / y / z: Open3D gives 0, and LZF is not decoded here
            f"PCD field {'z' if z else 'x'} is TYPE {ts[0]} SIZE {ts[1]} in binary_compressed data"
            if data == "binary_compressed" and (ts[1] == "8" or ts == "F2")
            else None,
        )
        for data in ("ascii", "binary", "binary_compressed")
        for ts in _PCD_TYPES
        for z in (False, True)
        for count in (1, 2)
    ],
    (
        "pcd F1",
        ".pcd",
        _promise_pcd("binary", "U1 U1 U1").replace(b"TYPE F U U U", b"TYPE F F F F"),
        "TYPE F SIZE 1: no such number",
    ),
    *[  # a count with an underscore: int() read 300, Open3D (atoi / stoi) 3
        (f"{fmt} count 3_00", suffix, build, "'3_00' is not an integer of plain digits 0-9")
        for fmt, suffix, build in [
            ("ply ascii", ".ply", _promise_ply("ascii", "3_00")),
            ("ply binary", ".ply", _promise_ply("binary_little_endian", "3_00")),
            ("ply binary big endian", ".ply", _promise_ply("binary_big_endian", "3_00")),
            ("pcd ascii", ".pcd", _promise_pcd("ascii", width="3_00")),
            ("pcd binary", ".pcd", _promise_pcd("binary", width="3_00")),
            ("pcd binary_compressed", ".pcd", _promise_pcd("binary_compressed", width="3_00")),
        ]
    ],
    ("ply count +300", ".ply", _promise_ply("ascii", "+300"), "'+300' is not an integer of plain digits"),
    # a body whose size is not the header's: ascii rows under a binary header, bytes after it, more rows
    (
        "ply binary header over ascii rows",
        ".ply",
        _promise_ply("binary_little_endian").split(b"end_header\n")[0] + b"end_header\n" + _ASCII_AS_BINARY,
        f"which take 3,600 bytes, but the file holds {len(_ASCII_AS_BINARY):,} after the header",
    ),
    (
        "pcd binary header over ascii rows",
        ".pcd",
        _promise_pcd("ascii").replace(b"DATA ascii", b"DATA binary"),
        "which take 6,000 bytes (binary), but the file holds 11",
    ),
    (
        "ply binary 1000 bytes appended",
        ".ply",
        _promise_ply("binary_little_endian", tail=bytes(1000)),
        "which take 3,600 bytes, but the file holds 4,600 after the header (not what the header says)",
    ),
    (
        "ply binary big endian 1 byte appended",
        ".ply",
        _promise_ply("binary_big_endian", tail=b"\n"),
        "which take 3,600 bytes, but the file holds 3,601",
    ),
    ("ply binary faces after the vertices", ".ply", _promise_ply("binary_little_endian", faces=_TRIS), None),
    (
        "ply binary faces, bytes appended",
        ".ply",
        _promise_ply("binary_little_endian", faces=_TRIS, tail=bytes(7)),
        "which take 3,639 bytes, but the file holds 3,646",
    ),
    ("ply binary faces of 3 and 4", ".ply", _promise_ply("binary_little_endian", faces=_MIXED), None),
    (
        "ply binary faces of 3 and 4, bytes appended",
        ".ply",
        _promise_ply("binary_little_endian", faces=_MIXED, tail=bytes(4)),
        "which take 3,643 bytes, but the file holds 3,647",
    ),
    (
        "ply binary faces, the last cut",
        ".ply",
        _promise_ply("binary_little_endian", faces=_MIXED)[:-4],
        "which take 3,643 bytes, but the file holds 3,639 after the header (truncated or corrupt)",
    ),
    (
        "pcd binary 12 bytes appended",
        ".pcd",
        _promise_pcd("binary", tail=bytes(12)),
        "which take 6,000 bytes (binary), but the file holds 6,012",
    ),
    (
        "pcd binary_compressed bytes appended",
        ".pcd",
        _promise_pcd("binary_compressed", tail=bytes(3)),
        "(binary_compressed), but the file holds",
    ),
    (
        "ply ascii 50 rows more",
        ".ply",
        _promise_ply("ascii", str(len(_PROMISE_XYZ) - 50)),
        "claims 250 vertices (250 rows) but the data holds 300 lines",
    ),
    (
        "ply ascii faces, 1 row more",
        ".ply",
        _promise_ply("ascii", faces=_TRIS, tail=b"3 0 1 2\n"),
        "(303 rows) but the data holds 304 lines",
    ),
    (
        "pcd ascii 50 rows more",
        ".pcd",
        _promise_pcd("ascii", width=str(len(_PROMISE_XYZ) - 50)),
        "claims 250 points (POINTS, WIDTH x HEIGHT) but the data holds 300 rows",
    ),
    ("pcd binary padded like old PCL", ".pcd", _pcl_padded(_promise_pcd("binary")), None),
    ("pcd binary_compressed padded like old PCL", ".pcd", _pcl_padded(_promise_pcd("binary_compressed")), None),
    ("pcd binary padded, not with zeros", ".pcd", _pcl_padded(_promise_pcd("binary"), b"1"), "the file holds 9"),
    ("ply ascii blank lines at the end", ".ply", _promise_ply("ascii", tail=b"\n\n \r\n"), None),
    ("pcd ascii blank lines at the end", ".pcd", _promise_pcd("ascii", tail=b"\n\n"), None),
    # the header ends at the line that is end_header, not at the word in a comment (hostile pass h7 12)
    *[
        (f"ply {fmt} comment naming end_header", ".ply", _promise_ply(fmt, comment="written before end_header"), None)
        for fmt in ("ascii", "binary_little_endian", "binary_big_endian")
    ],
    ("ply binary CRLF header", ".ply", _promise_ply("binary_little_endian", crlf=True), None),
    ("ply ascii end_header and blanks", ".ply", _promise_ply("ascii", end="end_header \t\n"), None),
    *[  # Open3D reads the data from the byte after end_header and one delimiter: one byte off, garbage
        (
            f"ply binary {name}",
            ".ply",
            _promise_ply("binary_little_endian", end=end),
            f"line {end!r} does not end as its 'ply' line does (LF): Open3D would read the binary data from byte",
        )
        for name, end in (("end_header and a blank", "end_header \n"), ("end_header CRLF in LF", "end_header\r\n"))
    ],
    (
        "ply end_header only in a comment",
        ".ply",
        _promise_ply("ascii").replace(b"\nend_header\n", b"\n"),
        "no end_header line",
    ),
    # a header longer than the old 64 KiB bound (a valid file), and one longer than the bound
    ("ply header of 100 KiB", ".ply", _promise_ply("binary_little_endian", comments=10_000), None),
    ("ply header over 1 MiB", ".ply", _promise_ply("ascii", comments=110_000), "PLY header longer than 1024 KiB"),
]


@pytest.mark.parametrize(("name", "suffix", "data", "refused"), _PROMISES, ids=[p[0] for p in _PROMISES])
def test_a_cloud_is_read_as_its_file_says_or_refused_naming_the_disagreement(tmp_path, name, suffix, data, refused):
    """Open3D decoded a binary PCD's 8-byte x / y / z as 0 (obstacles flattened into the floor, a site chosen
    over a box), read ``40_000`` as 40, and a binary header over ascii rows, or bytes appended, or rows past the
    count, silently as garbage or cut. Each is read right (numpy for what Open3D misreads) or one FrameError."""
    from evland3d.io.cloud import read_cloud_points

    path = tmp_path / f"c{suffix}"
    path.write_bytes(data)
    if refused is not None:
        with pytest.raises(FrameError) as exc:
            read_cloud_points(path)
        assert str(exc.value).startswith(f"{path}: ") and refused in str(exc.value), exc.value
        return
    got = read_cloud_points(path)
    assert got.shape == _PROMISE_XYZ.shape and np.array_equal(got, _PROMISE_XYZ), (got.min(0), got.max(0))


def test_a_scene_mesh_whose_comment_names_end_header_is_read(tmp_path):
    """The header's end is found by the one PLY header check, the scene meshes' too (hostile pass h7 12)."""
    from evland3d.sim.scenes.mesh_file import mesh_file_scene

    path = tmp_path / "m.ply"
    path.write_bytes(_promise_ply("binary_little_endian", faces=_TRIS, comment="end_header: written by hand"))
    mesh_file_scene(path)  # refused before: "PLY header claims , which take 0 bytes, but the file holds 3643"


def test_a_scene_mesh_with_bytes_after_its_faces_is_refused_like_a_cloud(tmp_path):
    """The one PLY header check (``ply_element_counts``) serves the scene meshes too."""
    from evland3d.sim.scenes.mesh_file import MeshFileError, mesh_file_scene

    path = tmp_path / "m.ply"
    path.write_bytes(_promise_ply("binary_little_endian", faces=_MIXED, tail=bytes(4)))
    with pytest.raises(MeshFileError, match="which take 3,643 bytes, but the file holds 3,647"):
        mesh_file_scene(path)


def test_camera_json_distortion_and_unknown_keys_are_one_warning(tmp_path, caplog):
    rec = _tum_copy(tmp_path)
    cam = json.loads((rec / "camera.json").read_text())
    path = _camera_json(rec, json.dumps({**cam, "distortion_coeffs": [0.9, 0.5, 0, 0, 0], "depht_unit": "mm"}))
    with caplog.at_level("WARNING"):
        open_source(str(rec)).close()
    said = [r.getMessage() for r in caplog.records if str(path) in r.getMessage()]
    assert len(said) == 1, said
    assert "'distortion_coeffs' = [0.9, 0.5, 0, 0, 0] is not undone" in said[0] and "'depht_unit' ignored" in said[0]


def test_camera_json_zero_distortion_and_open3ds_own_keys_say_nothing(tmp_path, caplog):
    rec = _tum_copy(tmp_path)
    cam = json.loads((rec / "camera.json").read_text())
    extra = {"distortion_coeffs": [0, 0, 0, 0, 0], "class_name": "PinholeCameraIntrinsic", "version_major": 1}
    _camera_json(rec, json.dumps({**cam, **extra}))
    with caplog.at_level("WARNING"):
        open_source(str(rec)).close()
    assert not [r for r in caplog.records if "camera.json" in r.getMessage()]


def _camera_info(ros1: bool, binning=(0, 0), roi=(0, 0, 0, 0)):
    from types import SimpleNamespace

    k = [300.0, 0, 320, 0, 300.0, 240, 0, 0, 1]
    x, y, w, h = roi
    msg = SimpleNamespace(width=640, height=480, distortion_model="plumb_bob", binning_x=binning[0])
    msg.binning_y = binning[1]
    msg.roi = SimpleNamespace(x_offset=x, y_offset=y, width=w, height=h, do_rectify=False)
    setattr(msg, "K" if ros1 else "k", k)
    return msg


@pytest.mark.parametrize("ros1", [True, False])
@pytest.mark.parametrize(
    ("binning", "roi", "says"),
    [
        ((2, 2), (0, 0, 0, 0), "binning_x=2, binning_y=2"),
        ((1, 4), (0, 0, 0, 0), "binning_x=1, binning_y=4"),
        ((0, 0), (100, 50, 320, 240), "x_offset=100, y_offset=50, 320x240"),
        ((0, 0), (0, 0, 320, 240), "region of interest"),
    ],
)
def test_a_camera_info_with_binning_or_a_roi_is_refused_not_ignored(ros1, binning, roi, says):
    from evland3d.io.ros_messages import camera_intrinsics

    with pytest.raises(ValueError, match=says):
        camera_intrinsics(_camera_info(ros1, binning, roi))


@pytest.mark.parametrize(("binning", "roi"), [((0, 0), (0, 0, 0, 0)), ((1, 1), (0, 0, 640, 480))])
def test_a_camera_info_without_binning_or_roi_is_read(binning, roi):
    from evland3d.io.ros_messages import camera_intrinsics

    assert camera_intrinsics(_camera_info(False, binning, roi)).fx == 300.0


@pytest.mark.parametrize("name", ["depth.txt", "camera.json", "groundtruth.txt", "accelerometer.txt", "rgb.txt"])
def test_a_utf8_byte_order_mark_in_any_metadata_file_is_no_text(tmp_path, name):
    rec = _tum_copy(tmp_path)
    path = rec / name
    plain = open_source(str(rec)).describe()
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert open_source(str(rec)).describe() == plain


def test_a_float_tiff_in_metres_read_with_an_integer_scale_says_what_it_is(tmp_path):
    from PIL import Image

    rec = _tum_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    Image.fromarray(np.full((480, 640), 4.0, np.float32)).save(first, format="TIFF")
    reader = open_source(str(rec))
    with pytest.raises(FrameError) as exc:
        reader.read(0)
    reader.close()
    assert str(exc.value).startswith(
        f"{first}: a 32-bit float TIFF named .png (not a 16-bit PNG) whose values look like metres"
    ), exc.value
    assert "give depth_scale 1 in camera.json" in str(exc.value)
    cam = json.loads((rec / "camera.json").read_text())
    _camera_json(rec, json.dumps({**cam, "depth_scale": 1}))  # the way out it names: read, in metres
    reader = open_source(str(rec))
    assert np.allclose(reader.read(0).depth_m, 4.0)
    reader.close()


@pytest.mark.parametrize(
    ("faces", "says"),
    [
        ("f 1 2 3\nf 1 3 99999\n", ":6: face index 99999 is outside the file's 4 vertices"),
        ("f 1 2 3\nf 0 3 4\n", ":6: face index 0 is outside"),
        ("f -4 -3 -2\nf -9 -2 -1\n", ":6: face index -9 is outside"),
        ("f 1/1 2/2 3/3\nf 1/1 3/3 5/5\n", ":6: face index 5 is outside"),
    ],
)
def test_an_obj_face_naming_no_vertex_is_one_line_naming_the_line(tmp_path, faces, says):
    from evland3d.sim.scenes.mesh_file import MeshFileError, mesh_file_scene

    path = tmp_path / "m.obj"
    path.write_text("v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\n" + faces)
    with pytest.raises(MeshFileError) as exc:
        mesh_file_scene(path)
    assert str(exc.value).startswith(f"{path}{says}"), exc.value


def test_an_obj_with_relative_indices_is_read(tmp_path):
    from evland3d.sim.scenes.mesh_file import mesh_file_scene

    path = tmp_path / "m.obj"
    path.write_text("v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\nf -4 -3 -2\nf -4 -2 -1\n")
    assert mesh_file_scene(path) is not None


_SQUARE = "v -10 -10 0\nv 10 -10 0\nv 10 10 0\nv -10 10 0\n"


@pytest.mark.parametrize(
    "faces",
    [
        "f 1 2 3 4\n",  # a quad
        "f 1/1/1 2/1/1 3/1/1 4/1/1\nvt 0 0\nvn 0 0 1\n",  # with texture and normal indices
        "f -4 -3 -2 -1\n",  # relative indices
        "v 0 -12 0\nf 1 5 2 3 4\n",  # a pentagon
        "f 1 2 3\nf 1 3 4\n",  # triangles, as before
    ],
)
def test_an_obj_with_quad_or_polygon_faces_is_read_as_their_triangles(tmp_path, faces):
    """A valid OBJ of quads was refused: "no triangles could be read" (Open3D skips every face of more than 3
    vertices): the polygons are split into fans."""
    from evland3d.sim.scenes.mesh_file import mesh_file_scene

    path = tmp_path / "m.obj"
    path.write_text(_SQUARE + faces)
    scene = mesh_file_scene(path)
    assert scene.regions["extent"] == (-10.0, -12.0 if "v 0 -12" in faces else -10.0, 10.0, 10.0)
    area = scene.mesh.get_surface_area()
    assert area == pytest.approx(400.0 + (20.0 if "v 0 -12" in faces else 0.0))


# ------------------------------------------------ issue 14, third pass: signals in compilation and after the run


def _swallowing_callback(received: list) -> str:
    """What numba's ctypes callbacks do with an exception: print "Exception ignored" and go on. The signal
    is sent from inside and handled there (at the next bytecode); returns what the "compilation" saw."""
    from evland3d.signals import interrupted_by

    try:
        signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
        deadline = time.monotonic() + 5
        while interrupted_by() is None and time.monotonic() < deadline:
            pass
        received.append(interrupted_by())
        return "compiled"
    except KeyboardInterrupt:  # the signal raised inside the callback: lost, the kernel half-built
        return "corrupted"


def test_a_stop_signal_during_compilation_is_raised_when_the_compilation_is_done(monkeypatch):
    import numba

    from evland3d import jit
    from evland3d.signals import Terminated, sigterm_as_interrupt

    received, outcome = [], []
    monkeypatch.setattr(numba, "njit", lambda **kw: lambda func: lambda *a: outcome.append(func(*a)))

    @jit.kernel
    def compiling(x):
        return _swallowing_callback(received)

    with sigterm_as_interrupt(), pytest.raises(Terminated, match="SIGTERM"):
        compiling(1)
    assert outcome == ["compiled"] and received == ["SIGTERM"]  # finished, then the signal raised


def test_a_stop_signal_python_ignores_in_a_callback_is_sent_again_and_raised(capfd):
    """inspect, SIGINT 3.0 s in: raised inside a weakref callback ("Exception ignored in: WeakKeyDictionary...
    KeyboardInterrupt", 8 lines), the signal was lost and the run ended with exit 0."""
    import weakref

    from evland3d.signals import Terminated, sigterm_as_interrupt

    class Key:
        pass

    def callback(ref):  # Python prints and drops what a weakref callback raises
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):
            pass

    with sigterm_as_interrupt(), pytest.raises(Terminated, match="SIGTERM"):
        key = Key()
        ref = weakref.ref(key, callback)
        del key  # the callback runs here
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            time.sleep(0.01)
    assert ref() is None and "Exception ignored" not in capfd.readouterr().err


SIGNAL_IN_THE_LAST_CALLBACK = """
import os, signal, sys, time, weakref
from evland3d.signals import Terminated, sigterm_as_interrupt
class Key:
    pass
def callback(ref):  # Python prints and drops what a weakref callback raises
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):
        pass
try:
    with sigterm_as_interrupt():
        key = Key()
        ref = weakref.ref(key, callback)
        del key  # the callback runs here: the block's last moment
    print("ended", flush=True)
except Terminated as exc:
    print("raised", exc, flush=True)
time.sleep(0.2)  # the signal sent again (RESEND_AFTER_S) would arrive here
print("alive", flush=True)
"""


def test_a_stop_signal_ignored_in_a_blocks_last_callback_is_raised_at_the_blocks_end():
    """process, SIGHUP in the last ``__del__`` of the run (the folder lock's, zipfile's in belief.npz):
    Python ignored it, the resend 20 ms later came after the process had ended, exit 0 with nothing said
    (found by sending the signal at every ``__del__`` of a run). The block that ends first raises it at
    its end; the resend then sends nothing (here, outside any block, it would end the process: SIGTERM's
    default action)."""
    proc = subprocess.run(
        [sys.executable, "-c", SIGNAL_IN_THE_LAST_CALLBACK],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent)),
    )
    assert (proc.returncode, proc.stdout.split("\n")[:2]) == (0, ["raised SIGTERM", "alive"]), proc
    assert "Exception ignored" not in proc.stderr


def test_deferred_sections_nest_and_raise_once_at_the_outermost_end():
    from evland3d.signals import deferred, sigterm_as_interrupt

    with sigterm_as_interrupt():
        with pytest.raises(KeyboardInterrupt):
            with deferred():
                with deferred():
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.05)  # the handler runs (and only notes it)
                reached = True  # the inner end raises nothing
        assert reached
    reached_outside = False
    with pytest.raises(KeyboardInterrupt), deferred():  # outside the CLI's block too: deferred, then raised
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # SIGINT's default handler would have raised here, in a callback
        reached_outside = True
    assert reached_outside


def test_only_the_first_stop_signal_raises_later_ones_never_cut_the_clean_up_short():
    from evland3d.signals import interrupted_by, sigterm_as_interrupt

    cleaned = False
    with sigterm_as_interrupt():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except KeyboardInterrupt:
            for _ in range(3):  # a burst while holding and writing the results
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.02)
            cleaned = True
        assert interrupted_by() == "SIGTERM"
    assert cleaned


def test_the_companion_warms_its_kernels_up_before_commanding(monkeypatch, tmp_path):
    """A stop signal during the warm-up (compilation) ends the run as interrupted: record, summary."""
    import evland3d.onboard as onboard
    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.signals import sigterm_as_interrupt

    received = []
    monkeypatch.setattr(onboard, "warm_up", lambda: onboard_deferred(received))

    def onboard_deferred(got):
        from evland3d.signals import deferred

        with deferred():
            _swallowing_callback(got)

    cfg = load_config(None)
    log = tmp_path / "onboard.jsonl"
    with sigterm_as_interrupt():
        summary = onboard.run_onboard(cfg, open_source(str(SAMPLE)), MavlinkLink(None, dry_run=True), log)
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert summary["interrupted"] is True and summary["frames"] == 0
    assert [r["event"] for r in records if "event" in r] == ["interrupted", "summary"], records
    assert records[0]["error"].startswith("SIGTERM")


@pytest.mark.slow
def test_sigterm_inside_numbas_real_compile_callback_exits_130_with_the_interrupted_record(tmp_path):
    """A cold cache (a fresh NUMBA_CACHE_DIR); SIGTERM sent from inside llvmlite's object-cache callback, the
    ctypes callback that printed "Exception ignored" and left "no compiled object yet for <Library '_bin_points'>"."""
    log = tmp_path / "onboard.jsonl"
    code = f"""
import os, signal, sys
from llvmlite.binding import executionengine as ee
original = ee.ExecutionEngine.set_object_cache
def set_object_cache(self, notify=None, getbuffer=None):
    def notify_and_signal(module, buf):
        os.kill(os.getpid(), signal.SIGTERM)
        return notify(module, buf)
    return original(self, notify_and_signal if notify else None, getbuffer)
ee.ExecutionEngine.set_object_cache = set_object_cache
from evland3d.cli import main
sys.exit(main(["onboard", "--source", {str(SAMPLE)!r}, "--dry-run", "--log", {str(log)!r}]))
"""
    env = dict(ENV, NUMBA_CACHE_DIR=str(tmp_path / "nbc"))
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 130, p.stderr
    assert "Exception ignored" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["event"] for r in records if "event" in r] == ["interrupted", "summary"], records
    assert records[-1]["interrupted"] is True


def test_a_stop_signal_after_the_command_until_the_process_exits_is_130_not_143():
    code = """
import os, signal, time
from evland3d.signals import sigterm_as_interrupt
with sigterm_as_interrupt(until_exit=True):
    pass
os.kill(os.getpid(), signal.SIGTERM)  # the command's work done, the interpreter not yet gone
time.sleep(5)
"""
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=30)
    assert p.returncode == 130 and p.stderr == "", (p.returncode, p.stderr)


@pytest.mark.slow
def test_a_burst_of_sigterms_to_onboard_holds_once_and_exits_130(tmp_path):
    """pair2.sh: three TERMs 20 and 50 ms apart (the second cut the hold short, the third found the
    default action: exit 143)."""
    log = tmp_path / "onboard.jsonl"
    cmd = [sys.executable, "-m", "evland3d", "onboard", "--source", str(_long_recording(tmp_path))]
    proc = subprocess.Popen(
        [*cmd, "--dry-run", "--log", str(log)], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (log.exists() and log.read_text().count("\n") >= 5):
        time.sleep(0.02)
    for pause in (0.02, 0.05, 0):
        proc.send_signal(signal.SIGTERM)
        time.sleep(pause)
    proc.wait(timeout=60)
    err = proc.stderr.read()
    assert proc.returncode == 130, err
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["event"] for r in records if r.get("event") == "interrupted"] == ["interrupted"]
    assert records[-1]["event"] == "summary" and records[-1]["interrupted"] is True


def _report_cut_short_by_sigterm(monkeypatch) -> list:
    """``write_report`` whose first call a SIGTERM cuts short after one panel; a second SIGTERM arrives while
    it is written again (noted only). Returns the list of calls."""
    import evland3d.diagnostics.report as report

    real = report.write_report
    calls: list = []

    def cut_short(out, *a, **kw):
        calls.append(1)
        if len(calls) == 1:
            (Path(out) / "panels").mkdir(exist_ok=True)
            (Path(out) / "panels" / "depth.png").write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        os.kill(os.getpid(), signal.SIGTERM)
        return real(out, *a, **kw)

    monkeypatch.setattr(report, "write_report", cut_short)
    return calls


def test_a_stop_signal_while_process_writes_its_report_keeps_the_report_and_says_interrupted(
    tmp_path, monkeypatch, capsys
):
    """sig.sh TERM 2.0 s into `process --report`: the frames done, the panels half drawn (exit 130, decision.json
    "interrupted": false, 3 PNGs, no report.html)."""
    calls = _report_cut_short_by_sigterm(monkeypatch)
    out = tmp_path / "o"
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress", "--report"]) == 130
    assert len(calls) == 2 and (out / "report.html").is_file()
    assert json.loads((out / "decision.json").read_text())["interrupted"] is True
    assert "interrupted: true" in (out / "report.html").read_text()  # the result it shows says so
    assert _one_line(capsys.readouterr().err).startswith("evland3d: interrupted")


@pytest.mark.slow
def test_a_stop_signal_while_simulate_writes_its_report_keeps_the_report_and_says_interrupted(
    tmp_path, monkeypatch, capsys
):
    """The same definition after a flight that ended by itself: its outcome stays, landing.json says interrupted."""
    from evland3d.evaluation.suite import SMALL_CAMERA

    calls = _report_cut_short_by_sigterm(monkeypatch)
    out = tmp_path / "o"
    argv = ["simulate", "open_clutter", "--seed", "3", "--report", "--out", str(out)]
    for s in SMALL_CAMERA:
        argv += ["--set", s]
    assert main(argv) == 130
    landing = json.loads((out / "landing.json").read_text())
    assert len(calls) == 2 and (out / "report.html").is_file()
    assert landing["interrupted"] is True and landing["outcome"] != "interrupted"
    assert "interrupted: true" in (out / "report.html").read_text()
    assert _one_line(capsys.readouterr().err).startswith("evland3d: interrupted")


# ---------------------------------------------------- issue 14, third pass: a frame that waited while we were frozen


def _fake_sitl_camera(frames: list[tuple[int, float]], w: int = 16, h: int = 12):
    """A listening socket that serves ``evland3d sitl``'s camera (free-running, x1): the hello, then all of
    ``frames`` ((index, timestamp)) at once, so that every frame after the first waits in the socket."""
    from evland3d.io.sitl import PROTOCOL, pack_frame, pack_message

    server = socket.create_server(("127.0.0.1", 0))
    hello = {"protocol": PROTOCOL, "intrinsics": [w, h, 10.0, 10.0, w / 2, h / 2], "lockstep": False}
    hello.update(speedup=1.0, rate_hz=10.0, time_s=0.0, scene="fake")

    looking_down = np.diag([1.0, -1.0, -1.0, 1.0])  # a landing camera's pose: its optical axis along world down
    looking_down[2, 3] = 2.0

    def serve():
        conn, _ = server.accept()
        conn.sendall(pack_message(hello))
        for index, t in frames:
            conn.sendall(pack_frame(index, t, looking_down, np.full((h, w), 2.0 + 0.01 * index, np.float32), None))
        conn.recv(64)  # until the reader closes
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return server


def test_a_frame_that_waited_in_the_sitl_socket_is_as_old_as_it_is_and_the_clock_never_goes_back(monkeypatch):
    """stopcont.sh: onboard SIGSTOPped 6 s flying a free-running sitl; the frame queued meanwhile set the loop's
    clock back (13.14 -> 7.2 s) and, stamped as received 'now', looked fresh: a command computed from it was sent."""
    from types import SimpleNamespace

    import evland3d.io.sitl as sitl_io

    wall = [0.0]
    monkeypatch.setattr(sitl_io, "time", SimpleNamespace(monotonic=lambda: wall[0]))
    server = _fake_sitl_camera([(0, 1.0), (1, 1.1), (2, 8.1)])
    reader = sitl_io.SitlReader(f"sitl://127.0.0.1:{server.getsockname()[1]}")
    try:
        frames = reader.frames()
        wall[0] = 1.0
        first = next(frames)
        assert (first.host_time_s, reader.clock()) == (1.0, 1.0)
        wall[0] = 8.0  # frozen 7 s: an idle tick after SIGCONT
        told = reader.clock()
        assert told == 8.0
        queued = next(frames)  # frame 1 waited in the socket since t=1.1
        assert reader.clock() >= told, "the loop's clock went back"
        assert queued.host_time_s == 1.1 and reader.clock() - queued.host_time_s > 6.0  # its true age
        wall[0] = 8.1
        fresh = next(frames)
        assert reader.clock() == 8.1 and reader.clock() - fresh.host_time_s == 0.0
    finally:
        reader.close()
        server.close()


def test_the_companion_holds_on_a_frame_that_waited_while_it_was_frozen(monkeypatch, tmp_path):
    """The frame's age reaches the supervisor's stale-frame rule: it is held on, never acted on."""
    from types import SimpleNamespace

    import evland3d.execution.companion as companion_mod
    import evland3d.io.sitl as sitl_io
    from evland3d.execution.mavlink_link import MavlinkLink

    wall = [0.0]
    monkeypatch.setattr(sitl_io, "time", SimpleNamespace(monotonic=lambda: wall[0]))
    ages = []
    real_step = companion_mod.LandingController.step

    def step(self, now_s, frame_age_s, *a, **kw):
        directive, info = real_step(self, now_s, frame_age_s, *a, **kw)
        ages.append((frame_age_s, directive.reason, directive.velocity.tolist()))
        return directive, info

    monkeypatch.setattr(companion_mod.LandingController, "step", step)
    server = _fake_sitl_camera([(0, 1.0), (1, 1.1)])
    reader = sitl_io.SitlReader(f"sitl://127.0.0.1:{server.getsockname()[1]}")
    cfg = load_config(None)
    try:
        companion = companion_mod.CompanionStep(
            cfg, MavlinkLink(None, dry_run=True), companion_mod.JsonLinesLog(tmp_path / "l.jsonl"), clock=reader.clock
        )
        frames = reader.frames()
        wall[0] = 1.0
        companion.step(next(frames))
        wall[0] = 8.0
        companion.idle()
        companion.step(next(frames))
    finally:
        reader.close()
        server.close()
    stale = cfg.supervisor.stale_frame_s
    (age0, _, _), (age1, why, velocity) = ages
    assert age0 <= stale and age1 > 6.0 > stale, ages
    assert why == "stale frames" and velocity == [0.0, 0.0, 0.0], ages  # held, not flown on the old image


def test_a_companion_frozen_between_the_frame_and_its_command_sends_a_hold_instead(monkeypatch, tmp_path):
    """SIGSTOP after the controller looked at the frame: by the time the command would go out, the image it
    comes from is older than stale_frame_s."""
    import evland3d.execution.companion as companion_mod
    from evland3d.execution.mavlink_link import MavlinkLink

    t = [100.0]
    real_step = companion_mod.LandingController.step

    def step_then_frozen(self, *a, **kw):
        out = real_step(self, *a, **kw)
        if frozen:
            t[0] += 6.0  # SIGSTOP, 6 s, SIGCONT
        return out

    monkeypatch.setattr(companion_mod.LandingController, "step", step_then_frozen)
    link = MavlinkLink(None, dry_run=True)
    holds = []
    real_hold = link.hold
    monkeypatch.setattr(link, "hold", lambda now=None: holds.append(now) or real_hold(now))
    companion = companion_mod.CompanionStep(
        load_config(None), link, companion_mod.JsonLinesLog(tmp_path / "l.jsonl"), clock=lambda: t[0]
    )
    frames = open_source(str(SAMPLE)).frames()
    frozen = False
    first = companion.step(next(frames))
    assert "command_body_frd" in first and not holds  # the search flown on a fresh frame
    sent_before = len(link.sent)
    t[0] += 0.1
    frozen = True
    rec = companion.step(next(frames))
    assert rec["stale_at_send_s"] >= 6.0 and not np.any(rec["command_body_frd"]) and len(holds) == 1, rec
    after = [c for c in list(link.sent)[sent_before:] if c.name == "SET_POSITION_TARGET_LOCAL_NED"]
    assert after and all(c.fields[k] == 0 for c in after for k in ("vx", "vy", "vz")), after  # only the hold


def test_a_stale_directive_still_releases_the_site_and_asks_for_the_mode(monkeypatch, tmp_path):
    """An abort (release the site, GUIDED, climb) whose frame went stale before sending: the climb becomes a
    hold, but the site is released (the next commit is cross-checked afresh) and the mode is asked for."""
    import dataclasses

    import evland3d.execution.companion as companion_mod
    from evland3d.execution.link import ModeRole
    from evland3d.execution.mavlink_link import MavlinkLink

    t = [100.0]
    real_step = companion_mod.LandingController.step

    def abort_then_frozen(self, *a, **kw):
        directive, info = real_step(self, *a, **kw)
        t[0] += 6.0  # frozen after the controller decided
        abort = dataclasses.replace(
            directive, velocity=np.array([0.0, 0.0, -0.3]), release_site=True, request_mode=ModeRole.GUIDED
        )
        return abort, info

    monkeypatch.setattr(companion_mod.LandingController, "step", abort_then_frozen)
    link = MavlinkLink(None, dry_run=True)
    companion = companion_mod.CompanionStep(
        load_config(None), link, companion_mod.JsonLinesLog(tmp_path / "l.jsonl"), clock=lambda: t[0]
    )
    released, asked = [], []
    monkeypatch.setattr(companion.pipeline, "release_site", lambda: released.append(True))
    real_request = link.request_mode
    monkeypatch.setattr(link, "request_mode", lambda mode, now=None: asked.append(mode) or real_request(mode, now))
    rec = companion.step(next(open_source(str(SAMPLE)).frames()))
    assert rec["stale_at_send_s"] >= 6.0 and not np.any(rec["command_body_frd"]), rec
    assert released == [True] and rec["released_site"] and asked == [ModeRole.GUIDED], rec


# ----------------------------------------------------------------- issue 14, third pass: MAVLink and sitl ports


@pytest.mark.parametrize(
    "url, says",
    [
        ("udpin:127.0.0.1:0", "listening port 0"),
        ("tcpin:127.0.0.1:0", "listening port 0"),
        ("udp:127.0.0.1:0", "listening port 0"),
        ("udpout:127.0.0.1:0", "destination port 0"),
        ("tcp:127.0.0.1:0", "destination port 0"),
    ],
)
def test_a_mavlink_url_with_port_0_is_refused_in_one_line(url, says, tmp_path, capsys):
    """udpin/tcpin port 0 ran the whole recording, 0 setpoints sent, exit 0, the port it got never printed."""
    log = tmp_path / "l.jsonl"
    assert main(["onboard", "--source", str(SAMPLE), "--mavlink", url, "--log", str(log)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert err.startswith(f"evland3d: error: MAVLink url '{url}': {says}"), err
    assert not log.exists()


def test_a_listening_port_0_read_back_stays_open_to_the_library():
    from evland3d.execution.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True)
    try:
        assert link.local_port > 0
    finally:
        link.close()


def _busy_ports():
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    tcp = socket.create_server(("127.0.0.1", 0))
    return udp, tcp


@pytest.mark.parametrize("option", ["--companion-port", "--gcs-port", "--camera-port", "equal", "--gcs-out"])
def test_a_sitl_port_that_cannot_serve_names_its_option_and_port(option, tmp_path, capsys):
    """sitl's port clash said "MAVLink port on 127.0.0.1: cannot bind (Address already in use)" (which port, given
    by which option?), also when --companion-port equals --gcs-port; --gcs-out 127.0.0.1:0 was accepted."""
    udp, tcp = _busy_ports()
    busy_udp, busy_tcp = udp.getsockname()[1], tcp.getsockname()[1]
    ports = {"--companion-port": "0", "--gcs-port": "0", "--camera-port": "0"}  # each given once
    ports.update(
        {
            "--companion-port": {"--companion-port": str(busy_udp)},
            "--gcs-port": {"--gcs-port": str(busy_udp)},
            "--camera-port": {"--camera-port": str(busy_tcp)},
            "equal": {"--companion-port": "24990", "--gcs-port": "24990"},
            "--gcs-out": {"--gcs-out": "127.0.0.1:0"},
        }[option]
    )
    argv = [text for pair in ports.items() for text in pair]
    expected = {
        "--companion-port": f"--companion-port {busy_udp}: cannot bind on 127.0.0.1 (Address already in use)",
        "--gcs-port": f"--gcs-port {busy_udp}: cannot bind on 127.0.0.1 (Address already in use)",
        "--camera-port": f"--camera-port {busy_tcp}: cannot listen on 127.0.0.1 (Address already in use)",
        "equal": "--gcs-port 24990: the same port as --companion-port",
        "--gcs-out": "--gcs-out 127.0.0.1:0: destination port 0",
    }[option]
    try:
        assert main(["sitl", *argv, "--out", str(tmp_path / "o")]) == 2
    finally:
        udp.close()
        tcp.close()
    err = _one_line(capsys.readouterr().err)
    assert err.startswith(f"evland3d: error: {expected}"), err


# ------------------------------------------------------------ issue 14, third pass: an evaluation's repeats


@pytest.mark.parametrize("cases", ["warehouse,warehouse", "warehouse,transient,warehouse"])
def test_an_evaluation_case_given_twice_is_refused_in_one_line(cases, tmp_path, capsys):
    """`evaluate --cases warehouse,warehouse --seeds 1` ran seed 0 twice: every rate counted it twice."""
    out = tmp_path / "ev"
    assert main(["evaluate", "--cases", cases, "--seeds", "1", "--out", str(out), "--no-progress"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert err.startswith("evland3d: error: evaluation case(s) warehouse given more than once"), err
    assert not out.exists()


def test_an_evaluation_seed_given_twice_is_refused():
    from evland3d.evaluation.suite import make_jobs

    with pytest.raises(ConfigError, match=r"evaluation seed\(s\) 1 given more than once"):
        make_jobs(["warehouse"], [0, 1, 1])
    assert len(make_jobs(["warehouse", "transient"], [0, 1])) == 4


# ---------------------------------------------------------------------------
# config ranges (issue 14, the third pass): every tracker key, limits that switch a safety off,
# YAML 1.1 number forms, the simulator's physics, sitl --speedup, whose value an error names

#: every tracker key with values outside its range; the hostile pass's tracebacks at the first lock
#: (grid_cells [0, 0], orb_levels 0, ...) and silently accepted values (orb_nfeatures 0, fb_max_px -1, ...)
BAD_TRACKER_VALUES = [
    ("max_features", "19"),
    ("max_features", "2000000000"),
    ("grid_cells", "[0,0]"),
    ("grid_cells", "[1000000,1000000]"),
    ("grid_cells", "[16,16]"),  # 256 cells for 80 features
    ("min_features", "2"),
    ("lock_min_features", "5"),
    ("min_spread", "5"),
    ("min_spread", "-0.1"),
    ("redetect_fraction", "1.5"),
    ("redetect_interval", "0"),
    ("fast_thresholds", "[100000]"),
    ("fast_thresholds", "[0]"),
    ("fast_thresholds", "[]"),
    ("fast_thresholds", "[3,6,12]"),  # tried in turn: each lower
    ("grow_fractions", "[-1]"),
    ("grow_fractions", "[0]"),
    ("grow_fractions", "[1,0.5]"),
    ("grow_fractions", "[5]"),
    ("min_distance_px", "-1"),
    ("orb_levels", "0"),
    ("orb_levels", "17"),
    ("orb_levels", "6"),  # at orb_scale 1.2 fine; see the next
    ("orb_scale", "0"),
    ("orb_scale", "1"),
    ("orb_scale", "1.000000001"),  # 1 as a float32: OpenCV's "scaleFactor > 1" fails
    ("orb_scale", "3"),
    ("orb_edge_px", "-5"),
    ("orb_edge_px", "1"),
    ("orb_edge_px", "100"),
    ("detect_max_px", "0"),
    ("detect_max_px", "10000"),
    ("orb_nfeatures", "0"),
    ("orb_nfeatures", "79"),
    ("inset_px", "-100"),
    ("klt_win_px", "0"),
    ("klt_win_px", "2"),
    ("klt_win_px", "1001"),
    ("klt_levels", "-1"),
    ("klt_levels", "1000000"),
    ("klt_margin_px", "-64"),
    ("klt_margin_px", "14"),  # smaller than the 15 px window
    ("fb_max_px", "-1"),
    ("fb_max_px", "0"),
    ("fb_max_px", "100"),
    ("ransac_px", "0"),
    ("ransac_px", "1000"),
    ("homography_min_spread", "-0.1"),
    ("homography_min_spread", "1"),
]


@pytest.mark.parametrize("key, value", BAD_TRACKER_VALUES)
def test_every_tracker_key_out_of_range_is_one_config_error_naming_it(key, value):
    """A tracker value outside what OpenCV takes was a traceback at the first lock (a companion in flight);
    one outside what makes sense never locked or tracked nonsense. Both are one line naming the key."""
    extra = ["tracker.orb_scale=2"] if (key, value) == ("orb_levels", "6") else []  # 2 ** 5 = 32 > 16
    with pytest.raises(ConfigError, match=rf"config key 'tracker\.{key}' (must|has|and)") as err:
        load_config(None, [f"tracker.{key}={value}", *extra])
    assert "\n" not in str(err.value) and len(str(err.value)) < 400


def test_every_tracker_key_is_in_the_list_of_bad_values():
    import dataclasses

    from evland3d.execution.params import TrackerParams

    assert {f.name for f in dataclasses.fields(TrackerParams)} == {k for k, _ in BAD_TRACKER_VALUES}


#: each end of each tracker range, with what it needs of the others (orb_nfeatures >= max_features, ...)
TRACKER_RANGE_ENDS = [
    {"max_features": 20},
    {"max_features": 10000, "orb_nfeatures": 10000},
    {"grid_cells": (1, 1)},
    {"grid_cells": (32, 32), "max_features": 1024, "orb_nfeatures": 1024},
    {"min_features": 3},
    {"lock_min_features": 80},
    {"min_spread": 0.0},
    {"min_spread": 1.0},
    {"redetect_fraction": 1.0, "redetect_interval": 1},
    {"redetect_interval": 1000},
    {"fast_thresholds": (100, 1)},
    {"grow_fractions": ()},
    {"grow_fractions": (1e-9, 2.0), "fast_thresholds": (100,)},
    {"min_distance_px": 0.0},
    {"min_distance_px": 64.0},
    {"orb_levels": 1},
    {"orb_levels": 16, "orb_scale": 1.2, "orb_edge_px": 2},
    {"orb_levels": 5, "orb_scale": 2.0, "orb_edge_px": 2, "detect_max_px": 64},
    {"orb_scale": 1.01},
    {"orb_edge_px": 64, "detect_max_px": 64},
    {"detect_max_px": 4096},
    {"orb_nfeatures": 100000},
    {"inset_px": 32},
    {"klt_win_px": 3, "klt_margin_px": 3},
    {"klt_win_px": 63, "klt_margin_px": 63, "klt_levels": 8},
    {"klt_levels": 0},
    {"klt_margin_px": 4096},
    {"fb_max_px": 0.1, "ransac_px": 0.1},
    {"fb_max_px": 10.0, "ransac_px": 20.0},
    {"homography_min_spread": 0.0},
    {"homography_min_spread": 0.5},
]


@pytest.fixture(scope="module")
def tracked_frames():
    """Four grey images of a textured floor seen from 4 m while drifting and descending, and the masks of a
    1.2 m square region in each (tests/test_tracker.py's scene at 424 x 240)."""
    import cv2

    from evland3d.execution.region_image import project_region
    from evland3d.sim.depth_camera import DepthCamera, NoiseModel, look_down_pose
    from evland3d.sim.scenes import flat_floor_with_boxes
    from evland3d.types import CameraIntrinsics

    small = CameraIntrinsics(424, 240, 212.0, 212.0, 212.0, 120.0)
    scene = flat_floor_with_boxes(seed=1, keep_clear=(-2.5, -2.5, 7.5, 2.5))
    cam = DepthCamera(small, NoiseModel.none())
    side = (np.arange(12) + 0.5) * 0.1 - 0.6
    cells = np.array([[0.4 + a, -0.3 + b, 0.0] for a in side for b in side])
    frames = []
    for k in range(4):
        T = look_down_pose(0.03 * k, -0.02 * k, 4.0 - 0.08 * k)
        f = cam.render(scene, T)
        frames.append((cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY), project_region(cells, T, small)))
    return frames


@pytest.mark.parametrize("values", TRACKER_RANGE_ENDS, ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()))
def test_every_tracker_value_the_ranges_admit_locks_and_tracks_without_an_error(tracked_frames, values):
    """The other side of the ranges: each end runs in OpenCV, on the region and on a one-pixel region at each
    image corner (a crop clipped by the image edge; ORB's smallest pyramid level must keep a pixel)."""
    from evland3d.execution.params import TrackerParams
    from evland3d.execution.tracker import RegionTracker

    params = TrackerParams(**values)
    assert load_config(None, [f"tracker.{k}={list(v) if isinstance(v, tuple) else v}" for k, v in values.items()])
    gray, mask = tracked_frames[0]
    tracker = RegionTracker(params)
    tracker.lock_on(gray, mask)
    for g, _ in tracked_frames[1:]:
        tracker.update(g)
    h, w = gray.shape
    for v, u in ((0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1)):
        corner = np.zeros_like(mask)
        corner[v, u] = True
        RegionTracker(params).lock_on(gray, corner)


def test_the_default_tracker_locks_on_the_test_region(tracked_frames):
    from evland3d.execution.tracker import RegionTracker

    tracker = RegionTracker()
    assert tracker.lock_on(*tracked_frames[0]).ok
    assert all(not tracker.update(g).lost for g, _ in tracked_frames[1:])


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["supervisor.abort_climb_m=1e5"], "abort_climb_m"),  # climbed to 14 m and hovered in ABORT, ground lost
        (["supervisor.abort_climb_m=5.5"], "abort_climb_m"),
        (["supervisor.abort_climb_m=5", "sim.search.altitude_m=6"], "abort_climb_m"),  # 11 m: past the 10 m range
        (["supervisor.release_belief=0"], "release_belief"),  # landed on the intruder and said "landed"
        (["supervisor.release_belief=0.2"], "release_belief"),  # below 1 - tau
        (["supervisor.release_belief=0.75"], "release_belief"),  # tau: released as it commits
        (["belief.tau=0.9", "supervisor.release_belief=0.05"], "release_belief"),
        (["supervisor.land_handover_m=1e5"], "land_handover_m"),  # handed over at commit, 0.214 m off
        (["supervisor.land_handover_m=2"], "land_handover_m"),
        (["supervisor.land_handover_m=0.25"], "land_handover_m"),  # near the camera's range: aborted low, crashed
        (["cloud.min_range_m=0.5"], "land_handover_m"),
    ],
)
def test_a_supervisor_limit_that_switches_a_safety_off_is_refused(overrides, key):
    with pytest.raises(ConfigError, match=rf"config key 'supervisor\.{key}' must be") as err:
        load_config(None, overrides)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ["supervisor.abort_climb_m=5"],
        ["supervisor.release_belief=0.25"],
        ["supervisor.release_belief=0.74"],
        ["belief.tau=0.9", "supervisor.release_belief=0.1"],
        ["supervisor.land_handover_m=1.5"],
        ["supervisor.land_handover_m=0.3"],
    ],
)
def test_the_supervisor_limits_the_ranges_admit_are_accepted(overrides):
    load_config(None, overrides)


def test_the_lowest_release_belief_still_aborts_when_something_moves_in():
    """At the range's low end (1 - tau) a footprint the intruder took (belief ~0.001: p_min through the
    Markov floor) releases the site: the supervisor climbs instead of landing on it."""
    import numpy as np

    from evland3d.execution.params import SupervisorLimits
    from evland3d.execution.supervisor import LandingSupervisor

    cfg = load_config(None, ["supervisor.release_belief=0.25"])
    sup = LandingSupervisor(limits=SupervisorLimits.from_config(cfg.supervisor))
    common = dict(frame_age_s=0.0, link_ok=True, in_guided=True, committed=True, locked=True, height_m=3.0)
    v = np.array([0.0, 0.0, 0.3])
    for t, belief, aligned in ((0.0, 0.9, False), (0.1, 0.9, True), (0.2, 0.9, True)):
        sup.step(Observation(now_s=t, site_belief=belief, aligned=aligned, servo_velocity=v, **common))
    assert sup.state == "DESCEND"
    d = sup.step(Observation(now_s=0.3, site_belief=0.001, aligned=True, servo_velocity=v, **common))
    assert sup.state == "ABORT" and d.release_site and d.velocity[2] < 0  # climbing (FRD: up is -z)


#: YAML 1.1 forms YAML 1.2 reads otherwise (PyYAML reads every document as 1.1, %YAML 1.2 or not)
AMBIGUOUS_NUMBERS = [
    ("belief.min_frames", "010", "octal \\(8\\) and YAML 1.2 as decimal \\(10\\)"),
    ("seed", "0777", "octal \\(511\\)"),
    ("seed", "-010", "octal \\(-8\\)"),
    ("seed", "0_7", "leading zero"),
    ("belief.min_frames", "09", "as a string and YAML 1.2 as decimal \\(9\\)"),
    ("tracker.grid_cells", "[04, 4]", "leading zero"),
    ("grid.size_m", "2:0", "base-60 number, which YAML 1.1 reads as 120 and YAML 1.2 as a string: write 120"),
    ("sim.duration_limit_s", "1:30", "reads as 90 "),
    ("sim.duration_limit_s", "1:30.5", "reads as 90.5 "),
    ("seed", "190:20:30", "reads as 685230 "),
]


@pytest.mark.parametrize("key, text, says", AMBIGUOUS_NUMBERS)
@pytest.mark.parametrize("where", ["--set", "file", "file with %YAML 1.2"])
def test_a_number_yaml_1_1_and_1_2_read_differently_is_refused_naming_the_key(tmp_path, key, text, says, where):
    """`--set belief.min_frames=010` gave 8, `seed: 0777` 511 under a %YAML 1.2 directive, `grid.size_m=2:0`
    120: YAML 1.1's octal and base-60 forms changed values silently. Refused, both readings named, like
    the duplicate key whose meaning is unknown; `4e-2` (a string in 1.1, a number in 1.2) stays a number."""
    if where == "--set":
        with pytest.raises(ConfigError, match=rf"^config key '{key}(\[0\])?' is .*{says}") as err:
            load_config(None, [f"{key}={text}"])
    else:
        nested = text
        for part in reversed(key.split(".")):
            nested = f"{{{part}: {nested}}}"
        f = tmp_path / "c.yaml"
        f.write_text(("%YAML 1.2\n---\n" if "1.2" in where else "") + nested + "\n")
        with pytest.raises(ConfigError, match=rf"^{f}: config key '{key}(\[0\])?' is .*{says}") as err:
            load_config(f)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "text, value",
    [("10", 10), ("0", 0), ("-0", 0), ("+5", 5), ("1_000", 1000), ("0x1F", 31), ("4e-2", 0.04), ("010.5", 10.5)],
)
def test_numbers_both_yaml_versions_read_alike_are_read(text, value):
    from evland3d.config import _yaml_value

    assert _yaml_value(text) == value and type(_yaml_value(text)) is type(value)


def test_an_ambiguous_number_is_its_text_where_a_string_is_wanted():
    from evland3d.config import _check_value

    assert _check_value("io.depth_topic", _yaml_of("2:0"), str) == "2:0"
    assert type(_check_value("io.depth_topic", _yaml_of("010"), str)) is str


def _yaml_of(text):
    from evland3d.config import _yaml_value

    return _yaml_value(text)


#: every simulator key with a value outside its physical range (the hostile pass: range_sigma_per_m2 -1,
#: attitude_jitter_deg -3 and 1e5, footprint_diameter_m 1e5, velocity_time_constant_s 1e5, all accepted)
BAD_SIM_VALUES = [
    ("sim.step_hz", "0"),
    ("sim.step_hz", "20000"),
    ("sim.duration_limit_s", "0"),
    ("sim.duration_limit_s", "1e6"),
    ("sim.intruder_after_commit_s", "-2"),
    ("sim.intruder_after_commit_s", "1000"),  # after the flight's time limit
    ("sim.intruder_size_m", "0"),
    ("sim.intruder_size_m", "50"),
    ("sim.intruder_height_m", "-1"),
    ("sim.intruder_height_m", "50"),
    ("sim.camera.width", "0"),
    ("sim.camera.width", "10000"),
    ("sim.camera.height", "-480"),
    ("sim.camera.fx", "0"),
    ("sim.camera.fy", "0.5"),
    ("sim.camera.cx", "-5000"),
    ("sim.camera.cy", "1e5"),
    ("sim.camera.range_sigma_per_m2", "-1"),
    ("sim.camera.range_sigma_per_m2", "0.5"),
    ("sim.camera.dropout_prob", "1.5"),
    ("sim.camera.edge_dropout_prob", "-0.1"),
    ("sim.camera.flying_pixel_prob", "2"),
    ("sim.camera.min_range_m", "-1"),
    ("sim.camera.min_range_m", "20"),
    ("sim.camera.max_range_m", "0.1"),
    ("sim.camera.max_range_m", "5000"),
    ("sim.camera.attitude_jitter_deg", "-3"),
    ("sim.camera.attitude_jitter_deg", "1e5"),
    ("sim.camera.motion_blur", "2"),
    ("sim.camera.exposure_s", "1"),
    ("sim.camera.renderer", "pathtrace"),
    ("sim.camera.color_every_frames", "0"),
    ("sim.camera.color_every_frames", "31"),
    ("sim.vehicle.footprint_diameter_m", "1e5"),
    ("sim.vehicle.footprint_diameter_m", "0.01"),
    ("sim.vehicle.velocity_time_constant_s", "1e5"),
    ("sim.vehicle.velocity_time_constant_s", "0"),
    ("sim.vehicle.accel_max_mps2", "0"),
    ("sim.vehicle.accel_max_mps2", "1000"),
    ("sim.vehicle.tilt_max_deg", "0"),
    ("sim.vehicle.tilt_max_deg", "80"),
    ("sim.vehicle.wind_mps", "-100"),
    ("sim.vehicle.gust_mps", "-1"),
    ("sim.search.altitude_m", "0.1"),  # below the camera's 0.2 m minimum range
    ("sim.search.altitude_m", "12"),  # beyond its 10 m range: the search sees no ground
]


@pytest.mark.parametrize("key, value", BAD_SIM_VALUES)
def test_every_simulator_key_outside_its_physical_range_is_refused(key, value):
    with pytest.raises(
        ConfigError, match=rf"config key '{key.replace('.', '[.]')}'|config key 'sim[.]camera' is no"
    ) as e:
        load_config(None, [f"{key}={value}"])
    assert "\n" not in str(e.value)


def test_every_simulator_key_is_in_the_list_of_bad_values():
    import dataclasses

    from evland3d.config import SimConfig

    def keys(section, prefix):
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            yield from keys(value, f"{prefix}{f.name}.") if dataclasses.is_dataclass(value) else [prefix + f.name]

    assert set(keys(SimConfig(), "sim.")) == {k for k, _ in BAD_SIM_VALUES}


@pytest.mark.parametrize(
    "overrides",
    [
        ["sim.camera.range_sigma_per_m2=0", "sim.camera.attitude_jitter_deg=0"],  # a perfect camera
        ["sim.camera.range_sigma_per_m2=0.02", "sim.camera.attitude_jitter_deg=10"],
        ["sim.vehicle.footprint_diameter_m=5", "sim.vehicle.velocity_time_constant_s=2"],
        ["sim.vehicle.footprint_diameter_m=0.1", "sim.vehicle.velocity_time_constant_s=0.01"],
        ["sim.intruder_after_commit_s=0", "sim.intruder_size_m=10", "sim.intruder_height_m=10"],
        ["sim.search.altitude_m=9"],
    ],
)
def test_the_simulator_values_the_ranges_admit_are_accepted(overrides):
    load_config(None, overrides)


@pytest.mark.parametrize(
    "option, value",
    [
        ("speedup", 1e-310),  # accepted: the simulated time stood still
        ("speedup", 0.001),
        ("speedup", 0.0),
        ("speedup", -1.0),
        ("speedup", 1000.0),
        ("speedup", float("nan")),
        ("lockstep_timeout_s", 1e-310),  # every companion taken as hung at once
        ("lockstep_timeout_s", 0.01),
        ("lockstep_timeout_s", 1e308),
    ],
)
def test_a_sitl_pace_outside_its_range_is_refused_before_anything_runs(option, value):
    from evland3d.sim.sitl import Sitl

    flag = "--speedup" if option == "speedup" else "--lockstep-timeout"
    with pytest.raises(EvlandError, match=rf"^{flag} must be in \[[0-9.]+, [0-9.]+\]( s)? \(.*\), got "):
        Sitl(None, load_config(), (0.0, 0.0, 4.0), 0, **{option: value})  # refused before the scene is used


def test_sitl_speedup_below_its_range_is_one_line_at_the_cli(tmp_path, capsys):
    assert main(["sitl", "--speedup", "1e-310", "--out", str(tmp_path / "o")]) == 2
    assert _one_line(capsys.readouterr().err).startswith("evland3d: error: --speedup must be in [0.01, 100]")
    assert not (tmp_path / "o").exists()


def _flow_yaml(key: str, text: str) -> str:
    """``a.b.c`` = ``text`` as one YAML line ``{a: {b: {c: text}}}``."""
    for part in reversed(key.split(".")):
        text = f"{{{part}: {text}}}"
    return text + "\n"


#: one member of each range check's kind outside the tracker and simulator lists
BAD_OTHER_VALUES = [
    ("search.time_limit_s", "1e6"),  # was "config key 'sim.duration_limit_s' and search.time_limit_s ..."
    ("ibvs.v_xy_max_mps", "1e6"),
    ("supervisor.release_belief", "0"),
    ("likelihood.p_max", "0.3"),
    ("likelihood.p_min", "0.7"),
    ("realsense.fps", "0"),
    ("realsense.height", "100000"),
    ("live.backlog_messages", "0"),
    ("gravity.ransac_distance_m", "0"),
    ("gravity.voxel_m", "100"),
    ("belief.min_frames", "010"),
]
ALL_BAD_VALUES = (
    [(f"tracker.{k}", v) for k, v in BAD_TRACKER_VALUES if (k, v) != ("orb_levels", "6")]
    + BAD_SIM_VALUES
    + BAD_OTHER_VALUES
)


@pytest.mark.parametrize("key, value", ALL_BAD_VALUES)
def test_a_bad_value_is_one_line_naming_its_key_and_where_it_came_from(tmp_path, key, value):
    """Every ConfigError of a config file starts with the file's path (a range error did not: /tmp/h1/y9.yaml
    said only "config key 'ibvs.v_xy_max_mps' must be in (0, 5] m/s"); one from --set ends with it; the key
    named is the key set (search.time_limit_s=1e6 was reported as sim.duration_limit_s)."""
    named = rf"config key '{key.replace('.', '[.]')}(\[0\])?'|config key 'sim[.]camera' is no plausible"
    f = tmp_path / "bad.yaml"
    f.write_text(_flow_yaml(key, value))
    with pytest.raises(ConfigError) as from_file:
        load_config(f)
    assert re.match(rf"{re.escape(str(f))}: ({named})", str(from_file.value)), str(from_file.value)
    with pytest.raises(ConfigError) as from_set:
        load_config(None, [f"{key}={value}"])
    assert re.match(named, str(from_set.value)) and str(from_set.value).endswith(f"(from --set {key}={value})")
    assert "\n" not in str(from_file.value) + str(from_set.value)


def test_a_default_the_file_puts_out_of_range_names_the_file(tmp_path):
    f = tmp_path / "coarse.yaml"
    f.write_text("grid: {resolution_m: 0.5}\n")  # the cues' 0.5 m windows now span one cell
    # named after the key the file set, with the default it breaks (the fourth pass: a rule between two keys)
    want = rf"^{re.escape(str(f))}: config key 'grid.resolution_m' 0.5 conflicts with 'cues.flatness_window_m' "
    with pytest.raises(ConfigError, match=want):
        load_config(f)
    assert load_config(f, ["cues.flatness_window_m=1", "cues.slope_window_m=1"]).grid.resolution_m == 0.5


def test_an_override_may_mend_a_files_value(tmp_path):
    f = tmp_path / "fast.yaml"
    f.write_text("ibvs: {v_xy_max_mps: 1e6}\n")
    assert load_config(f, ["ibvs.v_xy_max_mps=0.2"]).ibvs.v_xy_max_mps == 0.2
    with pytest.raises(ConfigError, match="ibvs.v_xy_max_mps.*from --set ibvs.v_xy_max_mps=9"):
        load_config(f, ["ibvs.v_xy_max_mps=9"])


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
    (out / ".evland3d.lock").touch()  # an earlier run's folder (outputs.is_run_folder)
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
    RunFolder(out, clear=False, names=names, option=option).close()  # the lock was released


def test_a_run_folder_removes_an_earlier_runs_results_and_nothing_else(tmp_path):
    from evland3d.outputs import FOLDER_NAMES, RESULT_NAMES, RunFolder

    out = tmp_path / "o"
    out.mkdir()
    (out / ".evland3d.lock").touch()  # an earlier run's folder (outputs.is_run_folder)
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
    (out / ".evland3d.lock").touch()  # an earlier run's folder (outputs.is_run_folder)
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


def _every_path_option():
    from evland3d.cli import PATH_OPTIONS

    for command, roles in PATH_OPTIONS.items():
        for dest in roles:
            yield pytest.param(command, dest, id=f"{command}-{dest}")


@pytest.mark.parametrize(("command", "dest"), list(_every_path_option()))
def test_an_empty_path_for_any_path_option_is_one_line_naming_it_and_nothing_runs(tmp_path, capsys, command, dest):
    """Issue 14, fourth pass: `process --out ""` used the default, `evaluate --out ""` wrote into the
    current folder ("results in /"), `simulate --record ""` recorded nothing, `--config ""` said
    ".: is a folder". Every path option of cli.PATH_OPTIONS given "": refused in one line, exit 2."""
    argv = list(_BASE_ARGV[command])
    if command in ("process", "inspect", "onboard") and dest != "source":
        argv += [str(SAMPLE)] if command != "onboard" else ["--source", str(SAMPLE)]
    argv += [""] if (command, dest) in _POSITIONAL else ["--" + dest.replace("_", "-"), ""]
    before = _listing(tmp_path)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        with _within(30):
            rc = main(argv)
    finally:
        os.chdir(cwd)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2, argv
    assert "is an empty path" in line, (argv, line)
    if dest in ("source", "scene"):
        assert f"the {dest} is an empty path" in line, line
    else:
        assert f"--{dest.replace('_', '-')} is an empty path" in line, line
    assert _listing(tmp_path) == before, argv


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--seeds", "2", "--sensitivity-seeds", "5"], "--sensitivity-seeds 5 is more than the seeds run (the 2 of"),
        (["--quick", "--land-seeds", "3"], "--land-seeds 3 is more than the seeds run (the default 2)"),
    ],
)
def test_a_seed_subset_larger_than_the_seeds_run_is_refused(tmp_path, capsys, argv, says):
    """Issue 14, fourth pass: `evaluate --sensitivity-seeds 5 --seeds 2` ran the sweep on 2 seeds and
    run.json said 5. Refused in one line before anything runs; the default (3) is cut to the seeds run."""
    assert main(["evaluate", *argv, "--out", str(tmp_path / "e")]) == 2
    assert says in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize(
    ("argv", "seeds", "frames"),
    [
        (["--quick"], [0, 1], 60),
        (["--quick", "--seeds", "1"], [0], 60),  # ran 2 seeds, run.json [0, 1], no word
        (["--quick", "--frames", "500"], [0, 1], 500),  # ran 60
        (["--quick", "--frames", "3"], [0, 1], 3),
        ([], list(range(10)), 150),
        (["--seeds", "3", "--frames", "20"], [0, 1, 2], 20),
    ],
)
def test_an_option_given_with_quick_wins_over_its_defaults(tmp_path, monkeypatch, argv, seeds, frames):
    """Fourth pass (verification): `evaluate --quick --seeds 1` ran 2 seeds and `--quick --frames 500` 60
    frames without a word, while `--quick --cases` and `--quick --frames 3` were honoured."""
    import evland3d.evaluation as evaluation

    seen = {}

    def run_evaluation(out, cases, seeds_, frames_, *rest):
        seen.update(seeds=seeds_, frames=frames_)
        return []

    monkeypatch.setattr(evaluation, "run_evaluation", run_evaluation)
    assert main(["evaluate", *argv, "--out", str(tmp_path / "e"), "--no-progress"]) == 0
    assert seen == {"seeds": seeds, "frames": frames}


def test_run_json_records_the_seed_subsets_that_ran(tmp_path, monkeypatch):
    """The library cuts the subsets to the seeds it runs, so run.json never names seeds that did not run."""
    import evland3d.evaluation as evaluation

    seen = {}
    monkeypatch.setattr(evaluation, "_run", lambda folder, specs, scheduler, progress, run: seen.update(run) or [])
    evaluation.run_evaluation(tmp_path / "e", ["warehouse"], [0], 10, sensitivity_seeds=3, land_seeds=5)
    assert seen["sensitivity_seeds"] == 1 and seen["land_seeds"] == 1, seen


@pytest.mark.parametrize(
    ("override", "says"),
    [
        ("belief={tau: 0.8, tau: 0.9}", "--set belief: not valid YAML (key 'tau' is given twice"),
        ("belief={<<: {tau: 0.8}}", "--set belief: not valid YAML (merge keys (<<) are not allowed"),
        ("belief.tau=[0.8", "--set belief.tau: not valid YAML (expected ',' or ']'"),
        ("tracker.grid_cells=[2]", "must be a list of 2 values, got a list of 1 value"),
        ("tracker.grid_cells=[1, 2, 3]", "must be a list of 2 values, got a list of 3 values"),
    ],
)
def test_a_set_value_meant_as_a_mapping_or_list_says_what_is_wrong_with_it(override, says):
    """Issue 14, fourth pass: a flow mapping with a key twice or a merge key was "config section 'belief'
    must be a mapping" (the value fell back to a string); a list of the wrong length said "got a list"."""
    from evland3d.config import ConfigError

    with pytest.raises(ConfigError) as exc:
        load_config(None, [override])
    assert says in str(exc.value), str(exc.value)


@pytest.mark.parametrize("text", [".8e0", "+.8e0", ".8E+0", "0.8e0", "8e-1", "80e-2", ".8", "0.8"])
def test_every_yaml_1_2_float_form_is_a_number(text):
    """Issue 14, fourth pass: `.8e0` (YAML 1.2's float) was "must be a number" while `.8` and `8e-1` were read."""
    assert load_config(None, [f"belief.tau={text}"]).belief.tau == pytest.approx(0.8)
    assert load_config(None, [f"ibvs.v_xy_max_mps={text}"]).ibvs.v_xy_max_mps == pytest.approx(0.8)


# --- issue 14, third pass: an error line is one line, whatever the path holds -----------------------------


@pytest.mark.parametrize("char", ["\n", "\r", "\x1b", "\t"])
def test_an_error_naming_a_path_with_a_control_character_is_one_line(tmp_path, capsys, char):
    rec = tmp_path / f"nl{char}name"
    shutil.copytree(SAMPLE, rec)
    (rec / "camera.json").write_text("garbage\n")
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n") and char not in err[:-1], repr(err)
    escaped = char.encode("unicode_escape").decode()
    assert f"nl{escaped}name/camera.json: not valid JSON" in err, err


def test_a_warning_naming_a_path_with_a_newline_is_one_line(tmp_path):
    """Issue 14, fourth pass: control characters were escaped in error lines only; a WARNING naming a
    folder with a newline split in two (and an autopilot's STATUSTEXT could forge a line). The CLI's log
    formatter (cli.OneLineFormatter) escapes every record's message."""
    rec = tmp_path / "nl\nname"
    shutil.copytree(SAMPLE, rec)
    camera = json.loads((rec / "camera.json").read_text())
    camera["lens_note"] = "x"
    (rec / "camera.json").write_text(json.dumps(camera))
    run = subprocess.run(
        [sys.executable, "-m", "evland3d", "process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]
        + ["--max-frames", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    lines = run.stderr.splitlines()
    assert any("nl\\nname/camera.json" in ln and ln.startswith("WARNING ") for ln in lines), run.stderr
    assert all(ln.startswith(("WARNING ", "INFO ", "ERROR ", "evland3d: ")) for ln in lines), run.stderr


def test_an_error_quoting_megabytes_of_user_data_is_bounded_in_the_line_and_the_log(tmp_path, caplog):
    """Issue 14, fourth pass: a depth.txt line naming a 5 MB path made a 5 MB warning line and log record
    (52 MB for a 50 MB path). Every EvlandError's message is bounded (errors.bounded_message), head and
    tail kept."""
    from evland3d.errors import MAX_MESSAGE_CHARS, FrameError

    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    lines = (rec / "depth.txt").read_text().splitlines()
    k = [i for i, ln in enumerate(lines) if not ln.startswith("#")][1]
    lines[k] = lines[k].split()[0] + " depth/" + "a" * 5_000_000 + ".png"
    (rec / "depth.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING):
        assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    warned = [r.getMessage() for r in caplog.records if "skipping frame 1" in r.getMessage()]
    assert len(warned) == 1 and len(warned[0]) < 2 * MAX_MESSAGE_CHARS and "characters cut" in warned[0]
    log = (tmp_path / "o" / "frames.jsonl").read_text()
    assert len(log) < 100_000 and "characters cut" in log
    msg = str(FrameError("x" * 10_000 + "END"))
    assert len(msg) <= MAX_MESSAGE_CHARS + 60 and msg.endswith("END") and msg.startswith("xxx")


def test_a_flood_of_failed_live_view_handshakes_is_said_once():
    """Issue 14, fourth pass: a local script's garbage connections to `--live` put 210 lines of the
    Foxglove SDK's "Dropping client 127.0.0.1:PORT: handshake failed" on the run's stderr. The CLI's
    handlers carry cli.OncePerKind("foxglove"): the first of each kind passes, evland3d's own records all."""
    from evland3d.cli import OncePerKind

    once = OncePerKind("foxglove")

    def record(name, msg, level=logging.ERROR):
        return logging.LogRecord(name, level, __file__, 1, msg, None, None)

    sdk = [record("foxglove.websocket.server", f"Dropping client 127.0.0.1:{p}: handshake failed") for p in range(200)]
    assert sum(once.filter(r) for r in sdk) == 1
    assert once.filter(record("foxglove.websocket.server", "another kind of failure"))
    assert all(once.filter(record("evland3d.live", f"frame {k} dropped", logging.WARNING)) for k in range(50))


@pytest.mark.parametrize(
    ("host", "url", "beyond"),
    [
        ("127.0.0.1", "ws://127.0.0.1:8765", False),
        ("localhost", "ws://localhost:8765", False),
        ("::1", "ws://[::1]:8765", False),
        ("::", "ws://[::]:8765", True),
        ("0.0.0.0", "ws://0.0.0.0:8765", True),
        ("192.168.1.5", "ws://192.168.1.5:8765", True),
    ],
)
def test_the_live_views_address_is_a_url_a_viewer_can_open_and_a_wide_one_is_announced(host, url, beyond):
    """Issue 14, fourth pass: `--live ::1:18771` printed `ws://::1:18771` (no viewer opens it) and
    `--live 0.0.0.0:8765` served the unauthenticated view on every interface without a word."""
    from evland3d.live.publisher import listen_url, serves_beyond_this_machine

    assert listen_url(host, 8765) == url
    assert serves_beyond_this_machine(host) is beyond


@pytest.mark.parametrize(
    ("remove", "says"),
    [
        ("depth.txt", "holds rgb.txt, groundtruth.txt, accelerometer.txt, camera.json, depth but no depth.txt"),
        ("metadata.yaml", "holds "),  # a ROS 2 bag whose metadata is missing
        ("everything", "folder holds no .ply or .pcd files, no depth.txt (TUM) and no metadata.yaml"),
    ],
)
def test_a_folder_that_is_no_recording_says_what_it_looks_like_and_lacks(tmp_path, capsys, remove, says):
    """Issue 14, fourth pass: a TUM folder without depth.txt and a ROS 2 bag folder without metadata.yaml
    were both "folder holds no .ply or .pcd files", a cause the user could not act on."""
    if remove == "metadata.yaml":
        rec = tmp_path / "bag"
        shutil.copytree(ROOT / "tests" / "data" / "ros2_bag_containers" / "mcap_talker", rec)
        (rec / "metadata.yaml").unlink()
        says = "holds talker.mcap but no metadata.yaml, so it is no complete ROS 2 bag"
    else:
        rec = tmp_path / "rec"
        shutil.copytree(SAMPLE, rec)
        if remove == "everything":
            for f in list(rec.iterdir()):
                shutil.rmtree(f) if f.is_dir() else f.unlink()
            (rec / "notes.txt").write_text("x\n")
        else:
            (rec / remove).unlink()
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert says in line and str(rec) in line, line


def test_the_parsers_error_is_one_line_too(capsys):
    assert main(["process", str(SAMPLE), "--no-such\noption"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "\\n" in err, repr(err)


@pytest.mark.parametrize(
    ("value", "says"),
    [
        ("", "argument --cases: the list is empty"),
        (" ", "argument --cases: the list is empty"),
        ("warehouse,", "argument --cases: an empty item in 'warehouse,'"),
        (",", "argument --cases: an empty item in ','"),
        ("warehouse,,flat", "argument --cases: an empty item"),
    ],
)
def test_an_empty_comma_list_or_an_empty_item_is_one_line_and_nothing_runs(tmp_path, capsys, value, says):
    assert main(["evaluate", "--cases", value, "--out", str(tmp_path / "oe")]) == 2
    assert says in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "oe").exists()


@pytest.mark.parametrize(
    ("override", "got"),
    [
        ("belief.tau=-0.0", "got -0.0"),
        ("belief.tau=-1", "got -1"),
        ("belief.b0=1", "got 1"),
        ("ibvs.v_xy_max_mps=9", "got 9"),
        ("grid.recenter_m=1e6", "got 1000000.0"),
        ("search.speed_mps=7", "got 7"),
        ("crosscheck.min_coverage=2", "got 2"),
    ],
)
def test_every_range_error_shows_the_value_it_got(override, got):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
    message = str(err.value)
    assert got in message and f"(from --set {override})" in message, message
    assert "must be" in message, message


def test_list_scenes_refuses_a_scene_given_with_it(capsys):
    assert main(["simulate", "--list-scenes", "extra"]) == 2
    assert "--list-scenes lists the scenes and takes no scene (got 'extra')" in _one_line(capsys.readouterr().err)
    assert main(["simulate", "--list-scenes"]) == 0
    assert "warehouse" in capsys.readouterr().out


def test_a_rate_above_the_physics_rate_names_the_key_the_user_set_and_both_values(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(None, ["rate_hz=60"])
    assert str(err.value) == (
        "config key 'rate_hz' 60 must be <= sim.step_hz 50 when simulating (the simulated camera takes at most "
        "one frame per physics step; raise sim.step_hz too) (from --set rate_hz=60)"
    )
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("rate_hz: 60\n")
    with pytest.raises(ConfigError, match=r"^.*c\.yaml: config key 'rate_hz' 60 must be <= sim\.step_hz 50"):
        load_config(cfg_file)
    with pytest.raises(ConfigError, match=r"'sim\.step_hz' 5 must be >= rate_hz 10 .*\(from --set sim\.step_hz=5\)$"):
        load_config(None, ["sim.step_hz=5"])


@pytest.mark.parametrize("override", ["rate_hz=60", "rate_hz=200", "sim.step_hz=5"])
def test_a_command_that_simulates_nothing_is_not_refused_over_the_simulators_rate(override):
    cfg = load_config(None, [override], simulating=False)  # process, inspect, onboard, ros2
    assert cfg is not None
    with pytest.raises(ConfigError):
        load_config(None, [override])  # simulate, sitl, evaluate


def test_process_runs_at_a_rate_above_the_simulators_physics_rate(tmp_path, capsys):
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--set", "rate_hz=60"]) == 0


# --- issue 14, third pass: a recording is never rewritten under a running reader ----------------------------


def test_a_recording_being_read_is_refused_to_a_recorder_and_left_whole(tmp_path, capsys):
    rec = _tum_copy(tmp_path)
    before = _digest(rec)
    reader = open_source(str(rec))  # what process / inspect / onboard hold while they read
    try:
        argv = ["simulate", "warehouse", "--out", str(tmp_path / "s"), "--record", str(rec)]
        assert main([*argv, "--set", "sim.duration_limit_s=1"]) == 2
        line = _one_line(capsys.readouterr().err)
        assert line == (
            f"evland3d: error: {rec}: a running evland3d command is reading this recording "
            "(give another --record, or wait for it to end)"
        ), line
        assert _digest(rec) == before
    finally:
        reader.close()
        del reader
    from evland3d.outputs import RECORDING_NAMES, RunFolder

    with RunFolder(rec, clear=False, names=RECORDING_NAMES, option="--record"):  # the reader gone: free again
        pass


@pytest.mark.parametrize("kind", ["tum", "clouds", "ros2-bag"])
def test_a_recording_being_written_is_refused_to_every_reader(tmp_path, kind):
    from contextlib import closing

    from evland3d.outputs import RECORDING_NAMES, RunFolder, lock_written_folder

    rec = _tum_copy(tmp_path)
    if kind == "clouds":
        rec = tmp_path / "clouds"
        rec.mkdir()
        (rec / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    elif kind == "ros2-bag":
        rec = tmp_path / "bag"
        rec.mkdir()
        (rec / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    writer = (  # a ROS 2 bag's folder is rosbags' (simulate --record-format mcap), a cloud folder
        # (sim.recording.record_sequence, fmt "ply") no --record's: only locked, no RunFolder
        closing(lock_written_folder(rec))
        if kind in ("ros2-bag", "clouds")
        else RunFolder(rec, clear=False, names=RECORDING_NAMES, option="--record")
    )
    with (
        writer,
        pytest.raises(SourceError, match=r"an evland3d run is writing this recording \(wait for it to end"),
    ):
        open_source(str(rec))


def test_readers_share_a_recording(tmp_path):
    rec = _tum_copy(tmp_path)
    first, second = open_source(str(rec)), open_source(str(rec))  # two `process` runs of one recording
    assert first is not second
    first.close()
    second.close()


def test_every_reader_of_a_folder_takes_the_one_folder_lock():
    """``open_source`` is the one entry point of the readers; the lock is ``inputs.FolderLock``, used by it and
    by ``outputs.RunFolder`` only."""
    users = []
    for path in (ROOT / "evland3d").rglob("*.py"):
        if "FolderLock(" in path.read_text() and path.name != "inputs.py":
            users.append(path.relative_to(ROOT).as_posix())
    assert sorted(users) == ["evland3d/io/registry.py", "evland3d/outputs.py"]


# -- the sitl:// camera's messages, every field checked in one place (issue 14, third pass) ------


def _sitl_camera_sending(hello: bytes, frames: list[bytes]) -> int:
    """A loopback server that sends ``hello`` then ``frames`` (each answered) to one client; its port."""
    import socket
    import threading

    server = socket.create_server(("127.0.0.1", 0))

    def serve():
        client, _ = server.accept()
        with client:
            try:
                client.sendall(hello)
                for f in frames:
                    client.sendall(f)
                    client.settimeout(5)
                    client.recv(1)
            except OSError:
                pass
        server.close()

    threading.Thread(target=serve, daemon=True).start()
    return server.getsockname()[1]


def _hello(**changes) -> dict:
    from evland3d.io.sitl import PROTOCOL

    h = {"protocol": PROTOCOL, "intrinsics": [64, 48, 50.0, 50.0, 32.0, 24.0], "lockstep": True}
    h.update({"speedup": 1.0, "rate_hz": 10.0, "time_s": 0.0, "scene": "x"})
    h.update(changes)
    return h


def _frame_bytes(**changes) -> bytes:
    import struct

    T = np.eye(4)
    T[2, 3] = 4.0
    head = {"index": 0, "timestamp": 0.1, "T_world_cam": T.ravel().tolist(), "has_color": False}
    head.update(changes)
    data = json.dumps(head).encode()
    return struct.pack("<I", len(data)) + data + np.full((48, 64), 4.0, "<f4").tobytes()


def _raw(text: str) -> bytes:
    import struct

    data = text.encode()
    return struct.pack("<I", len(data)) + data


@pytest.mark.parametrize(
    "change, why",
    [
        ({"index": "abc"}, "index is 'abc', not an integer"),
        ({"index": 1e300}, "index is 1e+300, not an integer"),
        ({"index": -1}, "index = -1 is outside"),
        ({"timestamp": float("nan")}, "timestamp is nan, not a finite number"),
        ({"timestamp": "x"}, "timestamp is 'x', not a number"),
        ({"has_color": "no"}, "has_color is 'no', not true or false"),
        ({"T_world_cam": [1.0] * 16}, "T_world_cam is not a rigid transform"),
        ({"T_world_cam": [float("inf")] * 16}, "T_world_cam is inf"),
        ({"T_world_cam": 3}, "T_world_cam is not a list of 16 numbers"),
        ({"index": None}, "index is None"),
    ],
)
def test_a_malformed_sitl_frame_header_is_a_source_error_naming_the_field(change, why):
    """``"index": "abc"`` was read outside the reader's try: a 27-line ValueError traceback killed the companion."""
    from evland3d.io.sitl import SitlReader, pack_message

    port = _sitl_camera_sending(pack_message(_hello()), [_frame_bytes(**change)])
    reader = SitlReader(f"sitl://127.0.0.1:{port}", frame_timeout_s=5)
    try:
        with pytest.raises(SourceError, match="malformed frame from the simulator: ") as err:
            next(iter(reader.frames()))
        assert why in str(err.value) and "\n" not in str(err.value)
    finally:
        reader.close()


@pytest.mark.parametrize(
    "hello, why",
    [
        (_raw("[" * 60000), "nested 60000 deep"),  # was a RecursionError traceback
        (_raw('{"a": ' * 5 + "1" + "}" * 5), "nested 5 deep"),
        (_hello(intrinsics=[64, 48, -50.0, 50.0, 32.0, 24.0]), "focal lengths must be > 0"),  # was flown
        (_hello(intrinsics=[64, 48, float("nan"), 50.0, 32.0, 24.0]), "fx is nan"),
        (_hello(intrinsics=[64, 48, 5000.0, 5000.0, 32.0, 24.0]), "field of view"),
        (_hello(intrinsics=[True, True, 50.0, 50.0, 0.5, 0.5]), "width is True, not an integer"),
        (_hello(intrinsics=[64.9, 48.9, 50.0, 50.0, 32.0, 24.0]), "width is 64.9"),
        (_hello(intrinsics=[5000, 5000, 50.0, 50.0, 32.0, 24.0]), "image size 5000x5000"),
        (_hello(intrinsics="abcdef"), "not [w, h, fx, fy, cx, cy]"),
        (_hello(speedup=float("inf"), lockstep=False), "speedup is inf"),  # was a NaN clock, NaN in the log
        (_hello(speedup=1e3), "speedup = 1000 is outside [0.01, 100]"),
        (_hello(rate_hz=float("nan")), "rate_hz is nan"),
        (_hello(rate_hz=0), "rate_hz = 0 is outside"),
        (_hello(time_s=-1.0), "time_s = -1 is outside"),
        (_hello(lockstep="yes"), "lockstep is 'yes'"),
        (_hello(scene=7), "scene is 7"),
    ],
)
def test_a_sitl_hello_is_checked_like_every_camera_model(hello, why):
    from evland3d.io.sitl import SitlReader, pack_message

    port = _sitl_camera_sending(hello if isinstance(hello, bytes) else pack_message(hello), [])
    with pytest.raises(SourceError) as err:
        SitlReader(f"sitl://127.0.0.1:{port}")
    assert why in str(err.value) and "\n" not in str(err.value)


def test_the_sitl_speedup_range_is_one_definition():
    from evland3d.io import sitl as wire
    from evland3d.sim import sitl as server

    assert server.SPEEDUP_RANGE is wire.SPEEDUP_RANGE


def test_a_malformed_sitl_frame_fails_the_companion_with_one_line_and_exit_2(tmp_path, capsys):
    """The CLI: one line, exit 2, the failsafe's record in the log (was exit 1 after a traceback); then the
    run's summary record, and its summary line on stdout (was neither: the sixth pass, F13)."""
    from evland3d.io.sitl import pack_message

    port = _sitl_camera_sending(pack_message(_hello()), [_frame_bytes(index="abc")])
    log_path = tmp_path / "x.jsonl"
    rc = main(["onboard", "--source", f"sitl://127.0.0.1:{port}", "--dry-run", "--log", str(log_path)])
    assert rc == 2
    out, err = capsys.readouterr()
    assert "malformed frame from the simulator: index is 'abc'" in _one_line(err)
    summary_line = f"onboard: 0 frames, final state SEARCH, 0 setpoints sent, 0 refused (dry run); log: {log_path}"
    assert _one_line(out) == summary_line
    last = [json.loads(line) for line in log_path.read_text().splitlines()[-2:]]
    assert [r["event"] for r in last] == ["source_failed", "summary"]
    assert "index is 'abc'" in last[1]["ended_by"]


def test_the_json_lines_writer_keeps_every_line_valid_json(tmp_path):
    """A NaN clock (a ``sitl://`` speed-up of inf) wrote ``"t": NaN`` on every onboard log line: no JSON."""
    from evland3d.outputs import JsonLines

    path = tmp_path / "l.jsonl"
    with JsonLines(path, default=lambda o: o.tolist()) as out:
        out.write({"t": float("nan"), "v": [1.0, float("inf"), {"w": -float("inf")}], "ok": 2.5})
        out.write({"a": np.array([np.nan, 1.0]), "b": (float("nan"),)})
        out.write({"t": 1.0})
    lines = [json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in the log")) for line in path.open()]
    assert lines == [
        {"t": None, "v": [1.0, None, {"w": None}], "ok": 2.5},
        {"a": [None, 1.0], "b": [None]},
        {"t": 1.0},
    ]


# -- a tcp: MAVLink link the autopilot closes (issue 14, third pass) ------------------------------


def _tcp_autopilot(heartbeats: int) -> int:
    """A loopback TCP 'autopilot': accepts one client, sends ``heartbeats`` HEARTBEATs, closes; its port."""
    import socket
    import threading

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    server = socket.create_server(("127.0.0.1", 0))

    def serve():
        client, _ = server.accept()
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        for _ in range(heartbeats):
            msg = mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 4, 3
            )
            client.sendall(msg.pack(mav))
        client.close()
        server.close()

    threading.Thread(target=serve, daemon=True).start()
    return server.getsockname()[1]


def test_a_tcp_autopilot_that_closes_before_any_heartbeat_is_a_link_error_with_nothing_printed(capfd):
    """eofsrv.py: pymavlink printed "EOF on TCP socket" on stdout at every poll, the run exited 0, 0 setpoints."""
    import time

    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.execution.mavlink_link.connection import LinkError

    link = MavlinkLink(f"tcp:127.0.0.1:{_tcp_autopilot(0)}")
    try:
        with pytest.raises(LinkError, match=r"^MAVLink tcp:127\.0\.0\.1:\d+: the autopilot closed the connection$"):
            for k in range(200):
                link.poll(k * 0.01)
                time.sleep(0.01)
        assert not link.link_ok(2.0)
    finally:
        link.close()
    out, err = capfd.readouterr()
    assert "EOF" not in out + err


def test_a_tcp_autopilot_that_closes_mid_flight_is_link_loss_reported_once(capfd, caplog):
    import time

    from evland3d.execution.mavlink_link import MavlinkLink

    link = MavlinkLink(f"tcp:127.0.0.1:{_tcp_autopilot(1)}")
    try:
        t = 0.0
        while link.last_heartbeat_s is None and t < 2.0:
            link.poll(t)
            time.sleep(0.01)
            t += 0.01
        assert link.last_heartbeat_s is not None
        for _ in range(50):  # the close arrives; polling goes on without a word more
            link.poll(t)
            time.sleep(0.005)
            t += 0.005
        assert link.peer_closed and not link.link_ok(t)
        assert not link.send_velocity_body(np.zeros(3), 0.0, t)
        assert "the autopilot closed the connection" in link.refused[-1].reason
    finally:
        link.close()
    out, err = capfd.readouterr()
    assert "EOF" not in out + err and "reset" not in out + err
    closed = [r for r in caplog.records if "the autopilot closed the connection at" in r.getMessage()]
    assert len(closed) == 1


def test_onboard_on_a_tcp_autopilot_that_closes_says_so_in_one_line_and_exits_2(tmp_path, capfd):
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    log_path = tmp_path / "l.jsonl"
    port = _tcp_autopilot(0)
    argv = ["onboard", "--source", str(rec), "--mavlink", f"tcp:127.0.0.1:{port}", "--log", str(log_path)]
    rc = main([*argv, "--bench-replay"])  # a recording commanding a (simulated) vehicle: a bench test
    out, err = capfd.readouterr()
    assert rc == 2 and "EOF" not in out
    assert _one_line(err) == f"evland3d: error: MAVLink tcp:127.0.0.1:{port}: the autopilot closed the connection"
    # the run's summary line before the error line, its record after the failsafe's (the sixth pass, F13)
    assert _one_line(out).startswith("onboard: ") and _one_line(out).endswith(f"log: {log_path}")
    last = [json.loads(line) for line in log_path.read_text().splitlines()[-2:]]
    assert [r["event"] for r in last] == ["link_failed", "summary"]


# -- refused commands: one count, one warning per link-loss episode (issue 14, third pass) ---------


def _heartbeat_to(port: int) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    quad, ardupilot = mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    msg = mavlink2.MAVLink_heartbeat_message(quad, ardupilot, 0, 4, 4, 3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(msg.pack(mav), ("127.0.0.1", port))


def test_refusals_on_link_loss_are_one_count_and_one_warning_per_episode(caplog):
    """4 s of a SIGSTOPped sitl: 4 stderr lines "refused ...: link not ok", the summary "0 refused"."""
    import logging
    import time

    from evland3d.execution.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True, link_timeout_s=1.0)
    caplog.set_level(logging.WARNING, logger="evland3d.execution.mavlink_link.link")
    try:

        def heartbeat_at(t: float) -> None:
            _heartbeat_to(link.local_port)
            for _ in range(200):
                link.poll(t)
                if link.last_heartbeat_s == t:
                    return
                time.sleep(0.005)
            pytest.fail("no heartbeat")

        heartbeat_at(0.0)
        for episode in range(2):
            base = 10.0 * episode
            for k in range(40):  # 4 s without a heartbeat, a hold and a setpoint each 0.1 s
                t = base + 1.5 + 0.1 * k
                link.poll(t)
                assert not link.hold(t) and not link.send_velocity_body(np.zeros(3), 0.0, t)
            heartbeat_at(base + 6.0)
        assert link.stats["refused"] == len(link.refused) == 160
        lost = [r for r in caplog.records if "until the link is back" in r.getMessage()]
        back = [r for r in caplog.records if "the link is back at" in r.getMessage()]
        assert len(lost) == 2 and len(back) == 2 and "(80 commands refused while lost)" in back[0].getMessage()
    finally:
        link.close()


def test_the_companion_reports_the_links_count_of_refusals(tmp_path):
    from evland3d.execution import companion as companion_mod
    from evland3d.execution.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True)
    try:
        step = companion_mod.CompanionStep(load_config(None), link, companion_mod.JsonLinesLog(tmp_path / "l.jsonl"))
        for k in range(5):
            step._hold(0.1 * k)  # a hold the link refuses (no heartbeat) counted as every other refusal
            step._send_velocity(np.zeros(3), 0.1 * k)
        assert step.counts["refused"] == link.stats["refused"] == 10 and step.counts["sent"] == 0
        assert step.summary()["refused"] == 10
    finally:
        link.close()


# -- what the autopilot says reaches our log: escaped, bounded (issue 14, fourth pass) -------------


def _fc(kind: str) -> tuple[int, int]:
    """(MAV_TYPE, MAV_AUTOPILOT) of a flight controller: "ardupilot" / "px4" quadrotor, "plane" (ArduPilot)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    return {
        "ardupilot": (mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA),
        "px4": (mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4),
        "plane": (mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA),
    }[kind]


def _fc_heartbeat(kind: str, mode: str):
    """An armed HEARTBEAT of flight controller ``kind`` in ``mode`` (GUIDED / LOITER; PX4: OFFBOARD / POSCTL)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from evland3d.execution.mavlink_messages import PX4_MODES

    if kind == "px4":
        main_mode, sub_mode = PX4_MODES[mode]
        custom = (main_mode << 16) | (sub_mode << 24)
    else:
        custom = {"GUIDED": 4, "LOITER": 5, "ACRO": 1}[mode]
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink2.MAVLink_heartbeat_message(*_fc(kind), base, custom, mavlink2.MAV_STATE_ACTIVE, 3)


class _Autopilot:
    """Sends MAVLink 2 from 1/1 (or ``src``) to a ``udpin:127.0.0.1:0`` link and polls it until every
    datagram was taken or counted (bounded), at the simulated time the caller gives."""

    COUNTED = ("rx", "bad", "unknown", "foreign", "other_component", "identity_mismatch")

    def __init__(self, link):
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        self.link = link
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.encoders = {}
        self.mavlink2 = mavlink2

    def send(self, t: float, *msgs, src=(1, 1)) -> None:
        enc = self.encoders.setdefault(src, self.mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
        before = sum(self.link.stats[k] for k in self.COUNTED)
        for msg in msgs:
            self.sock.sendto(msg.pack(enc), ("127.0.0.1", self.link.local_port))
        for _ in range(400):
            self.link.poll(t)
            if sum(self.link.stats[k] for k in self.COUNTED) >= before + len(msgs):
                return
            time.sleep(0.001)
        pytest.fail("the link did not take the datagrams")

    def close(self) -> None:
        self.sock.close()


@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_every_logged_kind_of_peer_message_300_times_is_a_bounded_log_of_one_line_each(caplog, dialect):
    """fakeap.py esc: STATUSTEXT "\\x1b[31mline1\\nevland3d: error: FAKE\\r" printed raw (a forged error line, a
    terminal escape), 112 stderr lines for 20 frames; inj.py ackdeny: 600 lines in 8 s; futboot: 300 lines
    "time_boot_ms went back". Every kind of message the link logs, 300 times in 6 s."""
    import logging

    from pymavlink.dialects.v20 import ardupilotmega as M

    from evland3d.execution.mavlink_link import MavlinkLink

    caplog.set_level(logging.DEBUG, logger="evland3d.execution.mavlink_link")
    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True, autopilot=dialect)
    ap = _Autopilot(link)
    ours, other = ("OFFBOARD", "POSCTL") if dialect == "px4" else ("GUIDED", "LOITER")
    forged_text = b"\x1b[31mline1\nevland3d: error: FAKE\r"
    try:
        ap.send(0.0, _fc_heartbeat(dialect, ours))
        caplog.clear()
        for k in range(300):
            t = 0.02 * (k + 1)
            ap.send(
                t,
                M.MAVLink_statustext_message(M.MAV_SEVERITY_ERROR, forged_text),
                M.MAVLink_statustext_message(M.MAV_SEVERITY_WARNING, b"\xff\xfe\x00\n" * 12),
                M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"\x07bell\x1b]0;title\x07"),
                M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED, 0, 0, 1, 191),
                M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_FAILED, 0, 0, 1, 191),
                M.MAVLink_command_ack_message(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED, 0, 0, 1, 191),
                M.MAVLink_attitude_message(4_000_000_000 if k % 2 else 1000, 0.1, 0.1, 3.0, 0, 0, 0),  # boot back
                _fc_heartbeat(dialect, other if k % 2 else ours),  # a mode change each message
                _fc_heartbeat("plane" if dialect == "ardupilot" else "ardupilot", "GUIDED"),  # another vehicle
            )
            ap.send(t, M.MAVLink_statustext_message(M.MAV_SEVERITY_ERROR, forged_text), src=(1, 2))  # debug
            link.send_velocity_body([1.0, 0.0, 0.0], 0.0, t)  # refused: over the limit
        seen = len(caplog.records)
    finally:
        ap.close()
        link.close()  # says what was not shown
    lines = [r.getMessage() for r in caplog.records]
    assert all(line.isprintable() for line in lines), [line for line in lines if not line.isprintable()]
    # 15 kinds (PX4: 16, its zero stream offered again after each hand-back; both: the link's telemetry request
    # and, no LOCAL_POSITION_NED coming, its warning): the first of each, one more at t=5 s, one count at close
    # (without the rate limit: 3600)
    kinds = 16 if dialect == "px4" else 15
    assert seen <= 2 * kinds and len(lines) <= 3 * kinds, "\n".join(lines)
    first = next(line for line in lines if line.startswith("autopilot: "))
    assert first == "autopilot: \\x1b[31mline1\\nevland3d: error: FAKE\\r"
    for needle in (
        "autopilot ACK MAV_CMD_DO_SET_MODE: MAV_RESULT_DENIED",
        "autopilot ACK MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_FAILED",
        "time_boot_ms went back",
        "autopilot mode",
        "ignored a HEARTBEAT",
        "MAVLink 1/2: ",
        "refused SET_POSITION_TARGET_LOCAL_NED: over limit",
    ):
        assert any(needle in line for line in lines), needle
    assert any("more like it not shown since t=0.0 s" in line for line in lines)
    told = r"MAVLink: \d+ more 'ACK refusal MAV_CMD_COMPONENT_ARM_DISARM' lines not shown since t=5\.\d s"
    assert any(re.fullmatch(told, line) for line in lines)
    assert (M.MAV_SEVERITY_ERROR, forged_text.decode()) in [(sev, text) for _, sev, text in link.statustexts]


@pytest.mark.parametrize("dialect", ["ardupilot", "px4", "auto"])
def test_a_heartbeat_of_another_vehicle_type_or_autopilot_from_the_autopilots_ids_is_counted_and_ignored(
    caplog, dialect
):
    """inj.py plane: one FIXED_WING heartbeat was read with Plane's modes as ACRO, and the companion handed back
    (the vehicle was in GUIDED); on PX4 one ArduPilot heartbeat latched "refusing every command" for the run."""
    import logging

    from evland3d.execution.mavlink_link import MavlinkLink

    caplog.set_level(logging.WARNING, logger="evland3d.execution.mavlink_link")
    fc = "ardupilot" if dialect == "ardupilot" else "px4"
    ours = "GUIDED" if fc == "ardupilot" else "OFFBOARD"
    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True, autopilot=dialect)
    ap = _Autopilot(link)
    try:
        ap.send(0.0, _fc_heartbeat(fc, ours))
        assert link.in_guided and link.dialect == fc
        other_autopilot = _fc_heartbeat("ardupilot", "LOITER") if fc == "px4" else _fc_heartbeat("px4", "POSCTL")
        impostors = [_fc_heartbeat("plane", "ACRO"), _fc_heartbeat("plane", "GUIDED"), other_autopilot]
        for k in range(10):
            ap.send(0.1 + 0.1 * k, *impostors)
        assert link.stats["identity_mismatch"] == 10 * len(impostors)
        assert link.in_guided and link.autopilot_mode == ours and link.dialect == fc  # nothing changed
        assert link.hold(1.1)  # still commanding
        assert not any("refusing every command" in r.getMessage() for r in caplog.records)
        (warned,) = [r.getMessage() for r in caplog.records if "ignored a HEARTBEAT" in r.getMessage()]
        assert "sign the link" in warned and "the autopilot's heartbeats say type QUADROTOR" in warned
        ap.send(1.2, _fc_heartbeat(fc, "LOITER" if fc == "ardupilot" else "POSCTL"))  # the real one still counts
        assert not link.in_guided
    finally:
        ap.close()
        link.close()


def test_a_tcp_autopilot_that_refuses_the_connection_is_one_error_and_nothing_printed(capfd, caplog):
    """`--mavlink tcp:127.0.0.1:1`: pymavlink's "[Errno 111] Connection refused sleeping" twice on stdout."""
    import logging

    from evland3d.execution.mavlink_link import LinkError, MavlinkLink

    caplog.set_level(logging.DEBUG, logger="evland3d.execution.mavlink_link")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(LinkError, match="Connection refused"):
        MavlinkLink(f"tcp:127.0.0.1:{port}")
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert any(r.getMessage().startswith("pymavlink: ") and "sleeping" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("url", ["udpout:::1:14550", "udpout:[::1]:14550", "udpin:[::1]:14550", "tcp:[::1]:5760"])
def test_an_ipv6_mavlink_address_is_one_line_saying_the_link_is_ipv4(tmp_path, capsys, url):
    """`sitl --address ::1` printed `--mavlink udpout:::1:27101`; onboard ended in pymavlink's "UDP ports must be
    specified as host:port"."""
    argv = ["onboard", "--source", str(SAMPLE), "--mavlink", url, "--log", str(tmp_path / "l.jsonl")]
    assert main(argv) == 2
    scheme, port = url.split(":")[0], url.rsplit(":", 1)[1]
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: MAVLink url {url!r}: an IPv6 address; pymavlink's UDP and TCP links are IPv4 only "
        f"(give an IPv4 address or a host name, e.g. {scheme}:127.0.0.1:{port})"
    )


def test_listening_on_all_interfaces_is_refused_naming_what_a_user_can_give(tmp_path, capsys):
    """The refusal said "or pass allow_any_bind=True", a library argument no command line can pass."""
    argv = ["onboard", "--source", str(SAMPLE), "--mavlink", "tcpin:0.0.0.0:5760", "--log", str(tmp_path / "l")]
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert "allow_any_bind" not in line and "e.g. tcpin:127.0.0.1:5760" in line


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_second_sitl_camera_client_is_told_the_camera_is_busy(tmp_path, lockstep):
    """A second `onboard` on a served sitl camera waited 5 s: "not an evland3d sitl camera (timed out)"."""
    import threading

    from evland3d.io.sitl import SitlReader

    sitl = _sitl(tmp_path)
    sitl.lockstep = lockstep
    runner = threading.Thread(target=sitl.run, daemon=True)
    runner.start()
    url = f"sitl://127.0.0.1:{sitl.camera_port}"
    first = SitlReader(url, frame_timeout_s=10)
    try:
        frames = first.frames()
        next(frames)  # served; lockstep: the simulator now waits for this frame's answer
        with pytest.raises(SourceError) as err:
            SitlReader(url)
        # the busy message, not the 5 s hello timeout ("not an evland3d sitl camera (timed out)")
        assert str(err.value) == f"the sitl camera at 127.0.0.1:{sitl.camera_port} already serves a companion"
        next(frames)  # the first client is served on
    finally:
        sitl.stop()
        first.close()
        runner.join(10)


def _long_groundtruth(path: Path, n: int, last: str | None = None) -> None:
    t = 1000.0 + np.arange(n) * 1e-5
    text = "".join(f"{x:.6f} 0 4 1 0 0 0 1\n" for x in t)
    path.write_text("# timestamp tx ty tz qx qy qz qw\n" + text + (last + "\n" if last else ""))


def test_a_long_groundtruth_is_read_in_a_second_and_a_bad_line_is_still_named(tmp_path):
    """200,000 pose lines took 14 s line by line (2,000,000: killed at 60 s, 1.09 GB): now parsed at once."""
    from evland3d.io.common import read_tum_trajectory

    gt = tmp_path / "groundtruth.txt"
    _long_groundtruth(gt, 200_000)
    with _within(60):  # a hang guard; the speed is scripts/bench_pose_reader.py's to measure
        stamps, poses, glitch = read_tum_trajectory(gt)
    assert len(stamps) == 200_000 and not glitch.any()
    np.testing.assert_allclose(poses[7], [[1, 0, 0, 0], [0, 1, 0, 4], [0, 0, 1, 1], [0, 0, 0, 1]])
    for last, tail in [
        ("1.0 0 4 1 0 0 1", "expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got 7"),
        ("1.0 0 4 1 0 0 zero 1", "'zero' is not a number (ASCII digits, as 1000.25 or 1e3)"),
        ("1.0 0 4 1 0 0 0 nan", "'nan' is not a finite number"),
        ("1.0 0 4 1 0 0 0 0", "quaternion has zero length"),
        (
            "1.0 0 4 20000 0 0 0 1",
            "is beyond 10000 m (in millimetres, or a map frame's far origin such as UTM? give poses from a local "
            "origin)",
        ),
        (
            "1000.000010 0 5 1 0 0 0 1",
            "timestamp 1000.000010 repeats line 3 with another pose (which one is the camera's?)",
        ),
    ]:
        _long_groundtruth(gt, 2_000, last)
        with pytest.raises(SourceError) as exc:
            read_tum_trajectory(gt)
        assert str(exc.value).startswith(f"{gt}:2002: ") and str(exc.value).endswith(tail), str(exc.value)


# ------------------------------------------------------------------------- camera metadata (third pass)


@pytest.mark.parametrize(("cx", "cy"), [(-320, 240), (-100, 240), (700, 240), (320, -1), (320, 481)])
def test_a_principal_point_off_the_image_is_refused_by_the_one_camera_check(tmp_path, capsys, cx, cy):
    """cx = -320 or -100 on a 640 px image was accepted: the site moved 4-6 m."""
    from evland3d.cli import main
    from evland3d.geometry.camera import intrinsics_problem
    from evland3d.types import CameraIntrinsics

    assert "outside the 640x480 image" in intrinsics_problem(CameraIntrinsics(640, 480, 390, 390, cx, cy))
    rec = _tum_copy(tmp_path)
    cam = {"width": 640, "height": 480, "intrinsic_matrix": [390, 0, 0, 0, 390, 0, cx, cy, 1], "depth_scale": 1000}
    path = _camera_json(rec, json.dumps(cam))
    assert main(["process", str(rec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"evland3d: error: {path}: principal point"), err
    with pytest.raises(ConfigError, match="sim.camera.*principal point"):
        load_config(
            overrides=["sim.camera.width=640", "sim.camera.height=480", f"sim.camera.cx={cx}", f"sim.camera.cy={cy}"]
        )


@pytest.mark.parametrize(("cx", "cy"), [(160, 120), (480, 360), (318.6, 255.3)])
def test_a_principal_point_in_the_middle_half_of_the_image_is_accepted(cx, cy):
    """On the edge (0, 0) or (640, 480) it is refused since the sixth pass (h9 9: tests/test_sixth_pass_inputs.py)."""
    from evland3d.geometry.camera import intrinsics_problem
    from evland3d.types import CameraIntrinsics

    assert intrinsics_problem(CameraIntrinsics(640, 480, 390, 390, cx, cy)) is None


@pytest.mark.parametrize("coeffs", ["[NaN, NaN, NaN, NaN, NaN]", "[0.1, Infinity, 0, 0, 0]", "NaN"])
def test_a_camera_json_distortion_of_nan_or_inf_is_refused(tmp_path, coeffs):
    rec = _tum_copy(tmp_path)
    cam = (rec / "camera.json").read_text().rstrip().rstrip("}")
    path = _camera_json(rec, cam + f', "distortion_coeffs": {coeffs}}}')
    with pytest.raises(SourceError) as exc:
        open_source(str(rec))
    assert str(exc.value).startswith(f"{path}: distortion 'distortion_coeffs'") and "NaN or inf" in str(exc.value)


def _camera_info_pr(P=None, R=None):
    msg = _camera_info(False)
    msg.p = P if P is not None else [300.0, 0, 320, 0, 0, 300.0, 240, 0, 0, 0, 1, 0]
    msg.r = R if R is not None else [1.0, 0, 0, 0, 1, 0, 0, 0, 1]
    return msg


def test_a_camera_info_whose_p_or_r_is_not_k_is_named():
    """P's focal lengths 2x K's, or R rotated 30 deg, were processed silently with K."""
    from evland3d.io.ros_messages import projection_problem

    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    assert projection_problem(_camera_info_pr()) is None
    assert projection_problem(_camera_info_pr(P=[0.0] * 12, R=[0.0] * 9)) is None  # unset: says nothing
    said = projection_problem(_camera_info_pr(P=[600.0, 0, 320, 0, 0, 600.0, 240, 0, 0, 0, 1, 0]))
    assert "P's fx, fy, cx, cy = [600.0, 600.0, 320.0, 240.0] are not K's [300.0, 300.0, 320.0, 240.0]" in said
    said = projection_problem(_camera_info_pr(R=[c, -s, 0, s, c, 0, 0, 0, 1]))
    assert said.startswith("R rotates 30 deg") and "camera is P" in said


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_a_bag_whose_camera_info_p_is_not_k_is_one_warning_naming_the_bag(tmp_path, caplog, monkeypatch, fmt):
    import dataclasses

    from evland3d.io.rosbag_writer import RosBagRecorder

    plain = RosBagRecorder._camera_info
    name = "P" if fmt == "ros1" else "p"

    def doubled(self, t_ns):
        msg = plain(self, t_ns)
        P = np.array(getattr(msg, name), float)
        P[[0, 5]] *= 2
        return dataclasses.replace(msg, **{name: P})

    monkeypatch.setattr(RosBagRecorder, "_camera_info", doubled)
    bag = _small_bag(tmp_path / ("p.bag" if fmt == "ros1" else "p"), fmt)
    with caplog.at_level("WARNING"):
        open_source(str(bag)).close()
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert said == [
        f"{bag}: depth CameraInfo on /camera/depth/camera_info: P's fx, fy, cx, cy = [40.0, 40.0, 8.0, 6.0] are "
        "not K's [20.0, 20.0, 8.0, 6.0]: the depth image is read with K (a rectified stream's camera is P)"
    ], said


@pytest.mark.parametrize(("viewpoint", "warned"), [("10 0 0 0 1 0 0", True), ("0 0 0 1 0 0 0", False)])
def test_a_pcd_viewpoint_is_announced_once_a_folder_not_applied(tmp_path, caplog, viewpoint, warned):
    """A PCD VIEWPOINT (the sensor's pose; PCL does not move the points by it, Open3D ignores it) was
    accepted without a word."""
    from evland3d.io import cloud

    folder = tmp_path / "clouds"
    folder.mkdir()
    for k in range(3):
        path = _pcd_ascii(folder / f"{k}.pcd", _XYZ, len(_XYZ))
        path.write_text(path.read_text().replace("POINTS", f"VIEWPOINT {viewpoint}\nPOINTS"))
    with caplog.at_level("WARNING"):
        pts = [cloud.read_cloud_points(folder / f"{k}.pcd") for k in range(3)]
    np.testing.assert_allclose(pts[0], _XYZ, atol=1e-5)  # the points as they are
    said = [r.getMessage() for r in caplog.records if "VIEWPOINT" in r.getMessage()]
    assert len(said) == (1 if warned else 0), said
    if warned:
        assert said[0].startswith(f"{folder / '0.pcd'}: PCD VIEWPOINT {viewpoint} (the sensor's pose) is not applied")


@pytest.mark.parametrize("viewpoint", ["nan 0 0 1 0 0 0", "0 0 0 1 0 0", "0 0 0 one 0 0 0", "0 0 inf 1 0 0 0"])
def test_a_pcd_viewpoint_that_is_not_seven_finite_numbers_is_refused(tmp_path, viewpoint):
    from evland3d.io.cloud import read_cloud_points

    path = _pcd_ascii(tmp_path / "c.pcd", _XYZ, len(_XYZ))
    path.write_text(path.read_text().replace("POINTS", f"VIEWPOINT {viewpoint}\nPOINTS"))
    with pytest.raises(FrameError) as exc:
        read_cloud_points(path)
    assert (
        str(exc.value) == f"{path}: PCD header VIEWPOINT {viewpoint!r} is not 7 finite numbers (tx ty tz qw qx qy qz)"
    )


def test_frames_that_no_pose_is_near_are_counted_at_open_and_not_read(tmp_path, caplog):
    """3,000,000 index lines whose frames exist but have no pose: 15,173 frames skipped in 60 s (hours, 1.1 GB)."""
    rec = _tum_copy(tmp_path)
    listing = rec / "depth.txt"
    first = listing.read_text().split("\n")[3].split()[1]
    listing.write_text(listing.read_text() + "".join(f"{k}.5 {first}\n" for k in range(2000, 202_000)))
    with caplog.at_level("WARNING"), _within(60):  # a hang guard: the frames are left out at open (below)
        reader = open_source(str(rec))
    with reader:
        assert len(reader) == 10 and reader.read(0).T_world_cam is not None
    said = [r.getMessage() for r in caplog.records if "groundtruth pose" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith(f"{listing}: 200000 of 200010 depth frames have no groundtruth pose")


def test_a_recording_where_no_frame_can_get_a_pose_is_one_line(tmp_path, capsys):
    from evland3d.cli import main

    rec = _tum_copy(tmp_path)
    gt = rec / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    shifted = [
        ln if ln.startswith("#") else f"{float(ln.split()[0]) + 50:.6f} {' '.join(ln.split()[1:])}" for ln in lines
    ]
    gt.write_text("\n".join(shifted) + "\n")
    assert main(["process", str(rec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"evland3d: error: {rec / 'depth.txt'}: none of its 10 depth frames has a groundtruth pose within 20 ms"
    ), err


def test_a_simulated_vehicle_that_cannot_bind_leaves_the_earlier_recording_whole_and_unlocked(tmp_path):
    """A routine start failure (the MAVLink port in use) must not first clear the earlier recording in
    --record, nor keep its folder locked: the folder is taken last, once the ports are bound."""
    from evland3d.outputs import RECORDING_NAMES, RunFolder
    from evland3d.sim.scenes import build_scene
    from evland3d.sim.sitl import PortBindError, SimulatedVehicle

    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / ".evland3d.lock").touch()  # an earlier run's folder (outputs.is_run_folder)
    (rec / "depth.txt").write_text("# an earlier recording\n")
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        cfg = load_config(None)
        with pytest.raises(PortBindError):
            SimulatedVehicle(build_scene("ramp", seed=0), cfg, (0.0, 0.0, 4.0), 0, rec, busy.getsockname()[1])
    finally:
        busy.close()
    assert (rec / "depth.txt").read_text() == "# an earlier recording\n"
    RunFolder(rec, names=RECORDING_NAMES, option="--record").close()  # not left locked


def test_the_supervisors_limits_are_checked_against_the_simulated_camera_only_where_it_flies():
    """process/inspect/onboard/ros2 fly no simulated camera: a sim.camera setting must not refuse them over a
    supervisor limit (abort_climb_m, land_handover_m), while simulate, sitl and evaluate still are."""
    odd_sim_camera = ["sim.camera.min_range_m=0.5", "sim.camera.max_range_m=6.0", "supervisor.abort_climb_m=2.5"]
    load_config(None, odd_sim_camera, simulating=False)  # the real camera's rules only: fine
    with pytest.raises(ConfigError, match="supervisor.abort_climb_m|supervisor.land_handover_m"):
        load_config(None, odd_sim_camera)


def test_a_stop_in_one_block_does_not_swallow_the_next_runs_ctrl_c():
    """Library use (a test, a notebook calling run_onboard twice): after one run stopped on Ctrl-C, the next
    run's Ctrl-C, even inside a deferred kernel call, still raises."""
    from evland3d.signals import deferred, sigterm_as_interrupt

    for _ in range(2):
        with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
            with deferred():
                signal.raise_signal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), deferred():  # and outside any block
        signal.raise_signal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), deferred():
        signal.raise_signal(signal.SIGINT)


@pytest.mark.parametrize("command", ["process", "inspect"])
def test_a_default_output_inside_the_source_says_it_is_the_default(tmp_path, monkeypatch, capsys, command):
    """`cd REC && evland3d process .`: the default runs/NAME would land inside the recording. It is refused (an
    output never goes into an input), and the line says the default was refused, not an --out never given."""
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    monkeypatch.chdir(rec)
    assert main([command, ".", "--no-progress"] if command == "process" else [command, "."]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("evland3d: error: the default --out runs/") and "inside the source recording" in line
    assert not (rec / "runs").exists()


def test_a_readers_close_releases_its_folder_lock(tmp_path):
    """open_source holds a recording folder shared while it is read; close() lets a recorder have it at once
    (not only when the reader is garbage-collected)."""
    from evland3d.inputs import FolderInUse, FolderLock

    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    reader = open_source(str(rec))
    with pytest.raises(FolderInUse):
        FolderLock(rec, exclusive=True)
    reader.close()
    FolderLock(rec, exclusive=True).close()  # free while the reader object still exists
    reader.close()  # twice is fine


# ------------------------------------ fourth pass (issue 14): a simulated flight recorded as a ROS bag

_TINY_SIM = ["--set", "sim.duration_limit_s=0.5"] + [
    a
    for s in ("sim.camera.width=160", "sim.camera.height=120", "sim.camera.fx=80", "sim.camera.fy=80")
    + ("sim.camera.cx=80", "sim.camera.cy=60")
    for a in ("--set", s)
]


def _bag_path(tmp_path: Path, fmt: str, name: str = "rec") -> Path:
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else name)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
@pytest.mark.parametrize("kind", ["folder", "file", "link", "dangling-link"])
def test_a_bag_record_path_that_exists_is_refused_in_one_line_before_anything_flies(tmp_path, capsys, fmt, kind):
    """rosbags' writers refuse an existing output ("exists already, not overwriting"), which came after the
    flight had started; now refused first, the path and --out untouched."""
    rec = _bag_path(tmp_path, fmt)
    if kind == "folder":
        rec.mkdir()
        (rec / "mine.txt").write_text("mine\n")
    elif kind == "file":
        rec.write_text("mine\n")
    elif kind == "link":
        (tmp_path / "target").write_text("mine\n")
        rec.symlink_to(tmp_path / "target")
    else:
        rec.symlink_to(tmp_path / "nowhere")
    before = _listing(tmp_path)
    argv = ["simulate", "warehouse", *_TINY_SIM, "--out", str(tmp_path / "o"), "--record", str(rec)]
    assert main([*argv, "--record-format", fmt]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"evland3d: error: {rec}: "), line
    assert ("dangling symbolic link" if kind == "dangling-link" else "exists already") in line, line
    assert _listing(tmp_path) == before  # nothing flown: no --out, the path as it was


def test_the_bag_writer_itself_refuses_an_existing_path_with_an_output_error(tmp_path):
    """The library's guard (a path taken between the CLI's check and the writer: another run)."""
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    for fmt, path in (("mcap", tmp_path / "b"), ("ros1", tmp_path / "b.bag")):
        path.mkdir()
        with pytest.raises(OutputError, match=f"^{re.escape(str(path))}: exists already"):
            RosBagRecorder(path, CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt=fmt)
        assert list(path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, needle",
    [
        (
            ["--record", "{T}/r.mcap", "--record-format", "ros1"],
            "{T}/r.mcap: a ROS 1 bag (--record-format ros1) is a .bag",
        ),
        (["--record-format", "mcap"], "--record-format mcap: what --record writes; give --record PATH too"),
        (["--record", "{T}/x", "--record-format", "mcap", "--out", "{T}/x"], "--record {T}/x: is the --out folder"),
        (["--record", "{T}/b", "--record-format", "sqlite3", "--out", "{T}/b/o"], "--out {T}/b/o: lies inside {T}/b"),
        (
            ["--record", "{T}/b", "--record-format", "mcap", "--live-record", "{T}/b/l.mcap"],
            "--live-record {T}/b/l.mcap: lies inside {T}/b, the --record output",
        ),
        (
            ["--record", "{T}/o/panels", "--record-format", "mcap", "--out", "{T}/o"],
            "--record {T}/o/panels: is the --out folder's panels",
        ),
        (
            ["--record", "{T}/x.bag", "--record-format", "ros1", "--live-record", "{T}/x.bag"],
            "--live-record {T}/x.bag: is also the --record file",
        ),
        (["--record", "{T}/f/b", "--record-format", "mcap"], "{T}/f/b: runs through {T}/f, which is a file"),
    ],
    ids=["ros1-suffix", "format-alone", "record-is-out", "out-in-bag", "live-in-bag", "bag-at-result", "two", "file"],
)
def test_a_bag_record_path_that_cannot_be_one_is_refused_in_one_line_before_anything_runs(
    tmp_path, capsys, monkeypatch, argv, needle
):
    """Every --record rule (cli.PATH_OPTIONS through refuse_outputs_over_inputs) holds for a bag too: a bag is
    one output its writer owns whole, and nothing else goes inside it (`--out BAG/o` made the writer fail
    after the flight had started)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "f").write_text("a file\n")
    before = _listing(tmp_path)
    default_out = ["--out", str(tmp_path / "o")] if "--out" not in argv else []
    assert main(["simulate", "warehouse", *_TINY_SIM, *default_out, *[a.format(T=tmp_path) for a in argv]]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("evland3d: error: ") and needle.format(T=tmp_path) in line, line
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3"])
def test_a_bag_record_through_a_dangling_link_on_the_way_is_one_line(tmp_path, capsys, fmt):
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out").symlink_to(tmp_path / "elsewhere" / "x")
    argv = ["simulate", *_TINY_SIM, "--out", str(tmp_path / "o"), "--record", str(tmp_path / "out" / "b")]
    assert main([*argv, "--record-format", fmt]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"runs through {tmp_path / 'out'}, which is a dangling symbolic link" in line, line
    assert list((tmp_path / "elsewhere").iterdir()) == [] and not (tmp_path / "o").exists()


def test_a_stop_signal_while_a_frame_is_written_is_raised_after_the_frame(tmp_path, monkeypatch):
    """A SIGTERM between a frame's depth and its pose left a depth image without its pose in the bag; the
    frame's messages are written whole (signals.deferred), then the stop is raised and close finalises."""
    from rosbags.highlevel import AnyReader

    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.signals import Terminated, sigterm_as_interrupt
    from evland3d.sim.depth_camera import look_down_pose
    from evland3d.types import CameraIntrinsics

    write_depth = RosBagRecorder._write_depth

    def depth_then_signal(self, t_ns, depth_m):
        write_depth(self, t_ns, depth_m)
        if self._seq == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(RosBagRecorder, "_write_depth", depth_then_signal)
    rec = RosBagRecorder(tmp_path / "b", CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt="mcap")
    depth = np.full((12, 16), 2.0, np.float32)
    with sigterm_as_interrupt():
        with pytest.raises(Terminated):
            for i in range(5):
                rec.add(1000.0 + 0.1 * i, depth, None, look_down_pose(0.0, 0.0, 2.0), np.array([0.0, 0.0, 9.8]))
        assert i == 2
        rec.close()
    with AnyReader([tmp_path / "b"]) as bag:
        counts = {c.topic: c.msgcount for c in bag.connections}
    assert counts["/camera/depth/image_rect_raw"] == counts["/odom"] == counts["/camera/imu"] == 3, counts


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_a_bag_write_the_disk_refuses_is_one_output_error_naming_its_file(tmp_path, fmt):
    """In process, a file-size limit (RLIMIT_FSIZE -> EFBIG, a kernel refusal like ENOSPC) while frames are
    written: one OutputError naming the bag's file; the bag takes nothing more, close says it again."""
    import resource

    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    rec = RosBagRecorder(_bag_path(tmp_path, fmt), CameraIntrinsics(200, 200, 100.0, 100.0, 100.0, 100.0), fmt=fmt)
    depth = np.full((200, 200), 2.0, np.float32)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, hard))
        with pytest.raises(OutputError) as exc:
            for i in range(100):  # 80 KB a frame: over the limit at a chunk (1 MiB) or at close
                rec.add(1000.0 + 0.1 * i, depth)
            rec.close()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    assert str(exc.value).startswith(f"{rec.file}: cannot write the recording ("), exc.value
    with pytest.raises(OutputError, match=re.escape(str(exc.value))):
        rec.add(2000.0, depth)
    with pytest.raises(OutputError, match=re.escape(str(exc.value))):
        rec.close()


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_a_bag_recording_on_a_full_disk_is_one_line_naming_its_file_in_a_real_process(tmp_path, fmt):
    """A genuine kernel refusal (RLIMIT_FSIZE -> EFBIG) of the bag's file: rosbags' OSError named no file
    (cli's last resort said "an output file"), sqlite's error (no OSError) a traceback."""
    from evland3d.evaluation.suite import SMALL_CAMERA

    limit = 100_000  # config.yaml and the logs fit, the bag of 424x240 frames does not
    rec = _bag_path(tmp_path, fmt)
    small = [a for s in SMALL_CAMERA for a in ("--set", s)]
    argv = ["simulate", "warehouse", "--set", "sim.duration_limit_s=0.5", *small, "--out", str(tmp_path / "o")]
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); from evland3d.cli import main; "
        f"sys.exit(main({[*argv, '--record', str(rec), '--record-format', fmt]!r}))"
    )
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    line = _one_line(p.stderr)
    storage = rec if fmt == "ros1" else rec / f"rec.{'mcap' if fmt == 'mcap' else 'db3'}"
    assert line.startswith(f"evland3d: error: {storage}: cannot write the recording ("), line
    assert ("disk I/O error" if fmt == "sqlite3" else "File too large") in line, line  # sqlite's word for EFBIG


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3"])
def test_a_ros2_bag_being_recorded_is_refused_to_a_reader_until_it_is_closed(tmp_path, fmt):
    """Its metadata.yaml comes at close: a reader took the half-written folder for a cloud folder."""
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    rec = RosBagRecorder(tmp_path / "b", CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt=fmt)
    rec.add(1000.0, np.full((12, 16), 2.0, np.float32))
    with pytest.raises(SourceError, match=r"an evland3d run is writing this recording \(wait for it to end"):
        open_source(str(tmp_path / "b"))
    rec.close()
    with open_source(str(tmp_path / "b")) as reader:
        assert len(reader) == 1


# ------------------------------------------- a run stopped part-way says so (fourth pass, outputs/CLI tester)


def _then_stop(monkeypatch, module, name: str) -> None:
    """``module.name`` does its work, then a SIGTERM arrives (raised at once, in the code that called it)."""
    real = getattr(module, name)

    def work_then_stop(*a, **kw):
        result = real(*a, **kw)
        os.kill(os.getpid(), signal.SIGTERM)
        return result

    monkeypatch.setattr(module, name, work_then_stop)


@pytest.mark.parametrize(
    ("command", "where"),
    [("inspect", "panels"), ("inspect", "evolution"), ("process", "belief.npz")],
    ids=["inspect-panels", "inspect-evolution", "process-results"],
)
def test_a_stop_signal_after_the_frames_leaves_results_that_say_interrupted(
    tmp_path, capsys, monkeypatch, command, where
):
    """SIGTERM while `inspect` drew its panels: exit 130, but decision.json said "interrupted": false and
    panels/ held 11 of 17 panels; a stop while `process` wrote belief.npz lost decision.json."""
    import evland3d.diagnostics.evolution as evolution
    import evland3d.diagnostics.panels as panels
    import evland3d.process as process

    module, name = {"panels": (panels, "write_panels"), "evolution": (evolution, "write_evolution")}.get(
        where, (process, "_write_grid")
    )
    _then_stop(monkeypatch, module, name)
    out = tmp_path / "o"
    try:
        rc = main([command, str(SAMPLE), "--out", str(out), *(["--no-progress"] if command == "process" else [])])
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    assert rc == 130
    decision = json.loads((out / "decision.json").read_text())
    assert decision["interrupted"] is True and decision["status"] == "selected"  # the commit kept
    if command == "inspect":
        drawn = sorted(p.name for p in (out / "panels").iterdir())
        assert drawn and ("belief_over_time.png" in drawn) == (where == "evolution")  # what was drawn is kept
        assert capsys.readouterr().out == ""  # no report as if complete
    else:
        assert (out / "belief.npz").exists()


def _intrinsics():
    from evland3d.types import CameraIntrinsics

    return CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def _frame(rec, t: float) -> None:
    rec.add(t, np.full((48, 64), 2.0, np.float32), np.zeros((48, 64, 3), np.uint8), np.eye(4), np.zeros(3))


def _stamps(rec_dir: Path) -> dict[str, list[str]]:
    return {
        name: [ln.split()[0] for ln in (rec_dir / name).read_text().splitlines() if not ln.startswith("#")]
        for name in ("depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt")
    }


@pytest.mark.parametrize("fault", ["stop", "refused"])
def test_a_recording_stopped_between_a_frames_images_closes_every_list_on_one_frame(tmp_path, monkeypatch, fault):
    """SIGTERM to `simulate --record R` (timeout 40): depth.txt ended a frame later than groundtruth.txt and
    rgb.txt, and every later reader warned. A frame's images and lines are one unit (TumRecorder.add)."""
    import evland3d.sim.recording as recording
    from evland3d.signals import sigterm_as_interrupt

    real = recording._imwrite

    def imwrite(path, image):  # between the frame's depth image and its colour image
        if path.parent.name == "rgb" and path.name.startswith("1000.2"):
            if fault == "refused":
                raise OutputError(f"{path}: cannot write (No space left on device)")
            os.kill(os.getpid(), signal.SIGTERM)
        return real(path, image)

    monkeypatch.setattr(recording, "_imwrite", imwrite)
    rec = recording.TumRecorder(tmp_path / "rec", _intrinsics())
    expected = {"stop": KeyboardInterrupt, "refused": OutputError}[fault]
    with _within(20), sigterm_as_interrupt(), pytest.raises(expected):
        for t in (1000.0, 1000.1, 1000.2, 1000.3):
            _frame(rec, t)
    with contextlib.suppress(OutputError):  # the refused image's error again, once the lists are written
        rec.close()
    stamps = _stamps(tmp_path / "rec")
    last = "1000.200000" if fault == "stop" else "1000.100000"  # a stop: raised after the frame, written whole
    assert all(s == stamps["depth.txt"] for s in stamps.values()) and stamps["depth.txt"][-1] == last, stamps
    for folder in ("depth", "rgb"):  # no image a list does not name
        assert sorted(p.name for p in (tmp_path / "rec" / folder).iterdir()) == [
            f"{s}.png" for s in stamps["depth.txt"]
        ]


@pytest.mark.slow
def test_a_live_recording_the_disk_refuses_names_the_cause_and_leaves_no_cut_file_at_its_path(tmp_path):
    """`--live-record` on a full disk said "FoxgloveError: MCAP error: attempted another write after a write
    method failed" after the whole run, and left a cut MCAP at the path. A genuine kernel refusal
    (RLIMIT_FSIZE -> EFBIG) in a real process; a full tmpfs gives "No space left on device" the same way."""
    pytest.importorskip("foxglove")
    limit = 40_000  # the onboard log fits, the MCAP of the run does not
    rec = tmp_path / "view.mcap"
    argv = ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(tmp_path / "l.jsonl")]
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); from evland3d.cli import main; "
        f"sys.exit(main({[*argv, '--live-record', str(rec)]!r}))"
    )
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=180)
    assert p.returncode == 2, p.stderr
    partial = tmp_path / "view.mcap.partial"
    # the recording's end in ALIGN: the dry run holds as the real run would (seventh pass, finding 3), its
    # WARNING line first; then the one error line
    hold = "WARNING evland3d.onboard: the source ended while commanding: holding and stopping\n"
    assert p.stderr.startswith(hold), p.stderr
    assert _one_line(p.stderr[len(hold) :]) == (
        f"evland3d: error: {rec}: cannot write the live recording (File too large); what was written is kept, "
        f"cut short (no MCAP footer), as {partial}"
    )
    assert not rec.exists() and partial.read_bytes().startswith(MCAP_MAGIC)


def test_a_live_recording_on_a_full_file_system_says_no_space(tmp_path, monkeypatch):
    """The cause as the kernel gave it to the SDK, found from the file system (the SDK keeps only its words)."""
    from evland3d.live.publisher import recording_failed

    cut = tmp_path / "view.mcap"
    cut.write_bytes(MCAP_MAGIC + b"\x00" * 100)  # no footer
    whole = tmp_path / "whole.mcap"
    whole.write_bytes(MCAP_MAGIC + b"\x00" * 100 + MCAP_MAGIC)
    real = os.statvfs
    monkeypatch.setattr(os, "statvfs", lambda p: os.statvfs_result((4096, 4096, 100, 0, 0, 10, 0, 0, 0, 255)))
    sdk = RuntimeError("MCAP error: attempted another write after a write method failed")
    assert str(recording_failed(cut, sdk)).startswith(f"{cut}: cannot write the live recording (No space left on")
    assert not cut.exists() and (tmp_path / "view.mcap.partial").exists()
    assert str(recording_failed(whole, sdk)) == f"{whole}: cannot write the live recording (No space left on device)"
    assert whole.exists()  # a finished file stays where it is
    monkeypatch.setattr(os, "statvfs", real)  # room on the disk: the SDK's own words
    assert "RuntimeError: MCAP error: attempted another" in str(recording_failed(whole, sdk))


@pytest.mark.parametrize("full", [["summary.png"], ["summary.png", "run.json"]], ids=["summary", "and-run-json"])
def test_an_evaluation_stopped_by_a_full_disk_leaves_a_run_json_that_says_so(tmp_path, capsys, monkeypatch, full):
    """`evaluate` stopped by "summary.png: cannot write (No space left on device)" left results.csv,
    summary.csv, summary.md and cost.csv with no run.json: nothing recorded the run or that it was cut."""
    import evland3d.evaluation.engines as engines

    monkeypatch.setattr(engines, "run_job", _fake_scored_job)
    _disk_full_at(monkeypatch, "summary.png")
    if "run.json" in full:  # the first run.json fits, the disk is full by the time the summary is written
        fsync, written = os.fsync, []

        def fsync_once(fd):
            if os.path.basename(os.readlink(f"/proc/self/fd/{fd}")).startswith(".run.json."):
                written.append(fd)
                if len(written) > 1:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return fsync(fd)

        monkeypatch.setattr(os, "fsync", fsync_once)
    out = tmp_path / "ev"
    argv = ["evaluate", "--cases", "warehouse", "--seeds", "1", "--sensitivity-seeds", "0", "--jobs", "1"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: {out / 'summary.png'}: cannot write (No space left on device)"
    )
    run = json.loads((out / "run.json").read_text())
    assert run["complete"] is False and run["cases"] == ["warehouse"]  # the run's options, and not complete
    if full == ["summary.png"]:
        assert run["failed"] == f"{out / 'summary.png'}: cannot write (No space left on device)"
        assert run["jobs_finished"] == run["jobs_total"] == 1
    else:  # run.json could not be rewritten either: its first version, written before anything ran
        assert "failed" not in run and run["jobs_finished"] == 0
