"""Findings of the seventh hostile pass over the output folder and the output files.

- a ``--live-record`` inside ``--out`` is this run's own file: the run folder it is made in takes it (it
  was refused as "holds a ROS bag", the MCAP left behind and every later run refused);
- an output file given with a trailing slash (``--live-record newdir/``, ``--log newdir2/``) names a folder:
  refused in one line before anything is created (a file ``newdir`` was left, the log written to ``newdir2``);
- clearing an earlier run's results is all or nothing: a file that cannot be removed (``chattr +i``) leaves
  the earlier run whole (its ``decision.json`` was gone already);
- a lock file that is no regular file (a FIFO) is said to be one, not "(UnsupportedOperation)"; a frame's read
  that ran out of file descriptors (``ulimit -n``) or memory stops the run in one line saying so, not
  blamed on the frames (and an ``EMFILE`` anywhere else, an import, is one line too, not a traceback);
- the result lines on stdout show a path's control characters escaped, as the error lines do (``outputs.say``).
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from scenario_helpers import SAMPLE_TUM as SAMPLE
from scenario_helpers import one_error_line as _one_error

from evland3d.cli import main
from evland3d.outputs import (
    CLEARING_PREFIX,
    LOCK_NAME,
    FileLock,
    RunFolder,
    a_folders_name,
    another_kind,
    this_runs_file,
)


def test_a_live_recording_inside_out_is_this_runs_and_later_runs_take_the_folder(tmp_path, capsys):
    pytest.importorskip("foxglove")
    cy = tmp_path / "cy"
    argv = ["process", str(SAMPLE), "--out", str(cy), "--no-progress", "--max-frames", "2"]
    assert main([*argv, "--live-record", str(cy / "view.mcap")]) == 0, capsys.readouterr().err
    assert (cy / "decision.json").is_file() and (cy / LOCK_NAME).exists()
    assert (cy / "view.mcap").read_bytes().startswith(b"\x89MCAP")
    assert main(argv) == 0, capsys.readouterr().err  # a later run into cy: its folder, its recording kept
    assert (cy / "view.mcap").is_file()


def test_an_mcap_this_process_does_not_hold_is_still_a_ros_bag_in_a_folder_no_run_made(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    lock = FileLock(folder / "view.mcap")  # what the live view takes before the SDK writes it
    try:
        assert this_runs_file(folder / "view.mcap")
        assert another_kind(folder, ("decision.json",), "--out") is None
    finally:
        lock.close()
    assert not this_runs_file(folder / "view.mcap")
    why = another_kind(folder, ("decision.json",), "--out")
    assert why == f"--out {folder}: holds a ROS bag (view.mcap); give another --out"
    os.unlink(folder / "view.mcap")


@pytest.mark.parametrize(
    "command, option",
    [
        (["process", str(SAMPLE), "--no-progress", "--max-frames", "2"], "--live-record"),
        (["onboard", "--source", str(SAMPLE), "--dry-run", "--max-frames", "2"], "--log"),
        (["onboard", "--source", str(SAMPLE), "--dry-run", "--max-frames", "2"], "--live-record"),
        (["simulate", "--record-format", "ros1"], "--record"),
    ],
)
def test_an_output_file_given_a_folders_name_is_refused_before_anything_is_created(tmp_path, capsys, command, option):
    name = "newdir.bag/" if option == "--record" else "newdir/"
    given = f"{tmp_path}/{name}"
    out = ["--out", str(tmp_path / "o_q")] if command[0] != "onboard" else []
    assert main([*command, *out, option, given]) == 2
    assert _one_error(capsys) == (
        f"evland3d: error: {option} {given}: is a folder's name (it ends in /); give a file's path"
    )
    assert sorted(os.listdir(tmp_path)) == []  # no file newdir, no --out folder


def test_a_folders_name_is_any_path_ending_in_a_slash_or_a_dot():
    assert a_folders_name("newdir/") == "is a folder's name (it ends in /)"
    assert a_folders_name("out/.") == "is a folder's name (it ends in .)"
    assert a_folders_name("..") == "is a folder's name (it ends in ..)"
    assert a_folders_name("log.jsonl") is None and a_folders_name("a/.hidden") is None


def test_a_ros2_bag_is_a_folder_and_may_be_given_with_a_slash(tmp_path):
    from evland3d.cli import build_parser, run_paths
    from evland3d.outputs import refuse_outputs_over_inputs

    args = build_parser().parse_args(["simulate", "--record-format", "mcap", "--record", f"{tmp_path}/bag/"])
    inputs, files, folders = run_paths(args)
    assert files == [("--record", str(tmp_path / "bag"))]
    refuse_outputs_over_inputs(inputs, files, folders)  # no refusal


def _earlier_run(tmp_path) -> tuple[Path, dict[str, bytes]]:
    """A run folder holding an earlier run's results (panels with two images), and what each file holds."""
    out = tmp_path / "imm"
    (out / "panels").mkdir(parents=True)
    (out / LOCK_NAME).touch()
    files = {
        "decision.json": b"{}\n",
        "frames.jsonl": b"{}\n",
        "config.yaml": b"a: 1\n",
        "panels/a.png": b"png a",
        "panels/b.png": b"png b",
    }
    for name, data in files.items():
        (out / name).write_bytes(data)
    return out, files


def _held(out: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file() and p.name != LOCK_NAME
    }


@pytest.mark.parametrize("refused", ["frames.jsonl", "b.png", "panels"])
def test_a_file_that_cannot_be_removed_leaves_the_earlier_run_whole(tmp_path, monkeypatch, refused):
    out, files = _earlier_run(tmp_path)
    rename = os.rename

    def no_rename(src, dst):  # what chattr +i does to a removal (and to a rename)
        if Path(src).name == refused:
            raise PermissionError(errno.EPERM, "Operation not permitted")
        rename(src, dst)

    monkeypatch.setattr(os, "rename", no_rename)
    with pytest.raises(Exception) as caught:
        RunFolder(out)
    where = out / ("panels/b.png" if refused == "b.png" else refused)
    assert str(caught.value) == (
        f"{where}: cannot remove the earlier run's file (Operation not permitted); "
        "nothing of the earlier run was removed"
    )
    assert _held(out) == files
    assert sorted(os.listdir(out)) == [LOCK_NAME, "config.yaml", "decision.json", "frames.jsonl", "panels"]


def test_the_earlier_run_is_cleared_whole_when_every_file_can_be_removed(tmp_path):
    out, _ = _earlier_run(tmp_path)
    stale = out / f"{CLEARING_PREFIX}kil_ed12.tmp"  # left by a run killed while it cleared (mkdtemp: 8 characters)
    (stale / "panels.entries").mkdir(parents=True)
    (stale / "panels.entries" / "c.png").write_bytes(b"png c")
    (out / "notes.txt").write_text("the user's\n")
    with RunFolder(out):
        assert sorted(os.listdir(out)) == [LOCK_NAME, "notes.txt"]


def test_an_immutable_result_file_leaves_the_earlier_run_whole(tmp_path, capsys):
    cy = tmp_path / "imm"
    argv = ["process", str(SAMPLE), "--out", str(cy), "--no-progress", "--max-frames", "2"]
    assert main(argv) == 0
    before = _held(cy)
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(cy / "frames.jsonl")], capture_output=True).returncode:
        pytest.skip("chattr +i needs root and a file system that has the flag")
    try:
        capsys.readouterr()
        assert main(argv) == 2
        assert _one_error(capsys) == (
            f"evland3d: error: {cy}/frames.jsonl: cannot remove the earlier run's file (Operation not permitted); "
            "nothing of the earlier run was removed"
        )
        assert _held(cy) == before
    finally:
        subprocess.run([chattr, "-i", str(cy / "frames.jsonl")], check=True)


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_a_lock_file_that_is_no_regular_file_is_said_to_be_what_it_is(tmp_path, capsys, kind):
    out = tmp_path / "lk"
    out.mkdir()
    lock = out / LOCK_NAME
    os.mkfifo(lock) if kind == "fifo" else lock.mkdir()
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress", "--max-frames", "2"]) == 2
    what = "is a FIFO (named pipe)" if kind == "fifo" else "is a folder"
    assert _one_error(capsys) == (
        f"evland3d: error: {lock}: {what}, not the lock file an evland3d run writes; remove it or give another --out"
    )
    assert sorted(os.listdir(out)) == [LOCK_NAME]


@pytest.mark.parametrize(
    "code, what",
    [
        (errno.EMFILE, "this process ran out of file descriptors (Too many open files; ulimit -n is "),
        (errno.ENFILE, "the system ran out of open files (Too many open files in system)"),
        (errno.ENOMEM, "the system ran out of memory (Cannot allocate memory)"),
    ],
)
def test_a_frame_read_out_of_descriptors_or_memory_stops_the_run_not_blamed_on_the_frames(
    tmp_path, capsys, monkeypatch, code, what
):
    from PIL import Image

    def no_descriptor(*args, **kwargs):  # what Pillow raised under ulimit -n 12
        raise OSError(code, os.strerror(code), str(args[0]))

    monkeypatch.setattr(Image, "open", no_descriptor)
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "3"]
    assert main(argv) == 2
    line = _one_error(capsys)
    assert line.startswith(f"evland3d: error: {SAMPLE}: frame 0: cannot be read: {what}"), line
    assert line.endswith("; no fault of the recording, the run stops") and "unusable" not in line
    assert not (tmp_path / "o" / "decision.json").exists()


def test_out_of_descriptors_anywhere_else_is_one_line_not_a_traceback(tmp_path, capsys, monkeypatch):
    import evland3d.cli as cli

    def no_descriptor(*args, **kwargs):  # an import at ulimit -n 11: "OSError: [Errno 24] ... '/work'"
        raise OSError(errno.EMFILE, os.strerror(errno.EMFILE), str(tmp_path))

    monkeypatch.setattr(cli, "_refuse_outputs_over_inputs", no_descriptor)
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "o")]) == 2
    line = _one_error(capsys)
    assert line.startswith("evland3d: error: this process ran out of file descriptors (Too many open files; ulimit")
    assert line.endswith("raise it (ulimit -n 4096); the run stops")


def test_a_frames_own_read_error_is_still_that_frames():
    from evland3d.errors import FrameError, process_fault

    try:
        try:
            raise OSError(errno.EIO, "Input/output error")
        except OSError:
            raise FrameError("x.png: cannot read the depth image (Input/output error)") from None
    except FrameError as exc:
        assert process_fault(exc, "rec: frame 0") is None


@pytest.mark.parametrize("name", ["a\nb", "e\x1b[31mx", "c\rd"])
def test_result_lines_on_stdout_show_a_paths_control_characters_escaped(tmp_path, capsys, name):
    out = tmp_path / name
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress", "--max-frames", "2"]) == 0
    printed = capsys.readouterr().out
    shown = str(out).encode("unicode_escape").decode("ascii")
    assert printed.splitlines()[-1] == f"results in {shown}/ (decision.json, frames.jsonl, config.yaml, belief.npz)"
    assert "\x1b" not in printed and "\r" not in printed and len(printed.splitlines()) == 2


def test_the_onboard_summary_shows_its_log_path_escaped(tmp_path, capsys):
    log = tmp_path / "l\nog"
    assert main(["onboard", "--source", str(SAMPLE), "--dry-run", "--max-frames", "2", "--log", str(log)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-1].endswith(f"; log: {tmp_path}/l\\nog") and len(printed) == 1
