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
  limit or switch a failsafe off, duplicate YAML keys, command-line sizes and positions;
- the third pass (issue 14): outputs through a dangling link, whole-file results on a full disk, signing
  key files that hold no key, two runs into one --live-record, a stopped evaluation's finished jobs, a
  --scheduler where no Dask scheduler answers.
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
        conf,
        rec,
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

    t = TrajectoryCsv("/dev/full")
    with pytest.raises(OutputError, match="/dev/full.*No space left on device"):
        for k in range(10_000):  # past the write buffer
            t.row(k * 0.01, np.zeros(3), np.zeros(3), np.zeros(3), "SEARCH", None)
        t.close()


def test_evaluate_into_a_folder_it_cannot_write_says_so_before_running(tmp_path, monkeypatch):
    import tempfile as tempfile_module

    import evland3d.evaluation.engines as engines
    from evland3d.evaluation import run_evaluation

    def refused(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "o"))

    def ran(*a, **k):
        raise AssertionError("the suite ran before the folder was found unwritable")

    monkeypatch.setattr(tempfile_module, "TemporaryFile", refused)
    monkeypatch.setattr(engines, "run_local", ran)
    with pytest.raises(OutputError, match="Permission denied"):
        run_evaluation(tmp_path / "o", ["warehouse"], [0], 10, "local", 1, None, 0, 0, [], False)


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
    assert sorted(p.name for p in out.iterdir()) == ["results.csv", "run.json"]  # no summary claiming the suite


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
