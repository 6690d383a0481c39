"""Only what evland3d wrote is cleared or written over (RELIABILITY.md, fourth pass).

- A run folder is a folder an evland3d run made: it holds ``.evland3d.lock`` (``outputs.is_run_folder``,
  the one definition). Result-named files in a folder without it are the user's: refused in one line
  naming the folder and the file, exit 2, nothing touched (``simulate --record`` into a TUM recording of
  PNGs replaced its depth images and lists; a hand-written ``config.yaml`` in ``--out`` was overwritten).
- An output at (or inside) a result name of another run folder is refused like an input
  (``--live-record cx/decision.json`` made cx's decision an MCAP; ``--log cx/frames.jsonl`` appended to it).
- A run folder reused by a later run is cleared of the earlier run's files, as before.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from evland3d.cli import PATH_OPTIONS, main
from evland3d.cli_parser import build_parser
from evland3d.errors import OutputError
from evland3d.outputs import (
    EVALUATION_NAMES,
    FOLDER_NAMES,
    LOCK_NAME,
    RECORDING_NAMES,
    RESULT_NAMES,
    RUN_FOLDER_NAMES,
    SITL_NAMES,
    RunFolder,
)

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _listing(folder: Path) -> tuple:
    """Every path under ``folder`` (links not followed), with the bytes of each regular file."""
    return tuple(
        (p.relative_to(folder).as_posix(), p.read_bytes() if p.is_file() and not p.is_symlink() else None)
        for p in sorted(folder.rglob("*"))
    )


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _users_recording(path: Path) -> Path:
    """A TUM recording evland3d did not make: the sample's files (PNG depth and colour), no lock."""
    shutil.copytree(SAMPLE, path)
    (path / LOCK_NAME).unlink()
    for jpg in (path / "rgb").glob("*"):  # a TUM download: every image a PNG
        jpg.rename(jpg.with_suffix(".png"))
    return path


def _folder_kinds():
    for names, option in (
        (RESULT_NAMES, "--out"),
        (RECORDING_NAMES, "--record"),
        (EVALUATION_NAMES, "--out"),
        (SITL_NAMES, "--out"),
    ):
        for name in names:
            yield pytest.param(names, option, name, id=f"{option}-{name}-of-{names[0]}")


@pytest.mark.parametrize(("names", "option", "name"), list(_folder_kinds()))
def test_a_folder_evland3d_did_not_make_is_never_cleared_of_a_result_named_file(tmp_path, names, option, name):
    """Any result name, of any command's folder, as a regular file (or a folder of PNGs) the user made."""
    out = tmp_path / "mine"
    out.mkdir()
    if name in FOLDER_NAMES:
        (out / name).mkdir()
        (out / name / "0001.png").write_bytes(b"the user's image")
    else:
        (out / name).write_text("the user's\n")
    (out / "notes.txt").write_text("mine\n")
    before = _listing(tmp_path)
    with pytest.raises(OutputError) as exc:
        RunFolder(out, names=names, option=option)
    assert str(exc.value) == (
        f"{out / name}: not written by evland3d ({out} holds no {LOCK_NAME}: no evland3d run made this folder); "
        f"move it or give another {option}"
    )
    assert _listing(tmp_path) == before  # nothing removed, not even a lock file created


def test_simulate_record_into_a_users_tum_recording_is_refused_and_it_stays_whole(tmp_path, capsys):
    rec = _users_recording(tmp_path / "tum")
    before = _listing(tmp_path)
    argv = ["simulate", "ramp", "--out", str(tmp_path / "sim"), "--record", str(rec)]
    assert main([*argv, "--set", "sim.duration_limit_s=1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"evland3d: error: {rec}/") and f"({rec} holds no {LOCK_NAME}" in line, line
    assert _listing(tmp_path) == before  # refused before anything was written: no --out folder either


@pytest.mark.parametrize("name", ["config.yaml", "decision.json"])
def test_process_into_a_folder_holding_a_hand_written_result_file_is_refused(tmp_path, capsys, name):
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / name).write_text("belief:\n  tau: 0.85\n# my tuned config\n")
    before = _listing(tmp_path)
    assert main(["process", str(SAMPLE), "--out", str(proj), "--no-progress"]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: {proj / name}: not written by evland3d ({proj} holds no {LOCK_NAME}: no evland3d run "
        "made this folder); move it or give another --out"
    )
    assert _listing(tmp_path) == before


def test_a_run_folder_reused_by_a_later_run_is_cleared_as_before(tmp_path, capsys):
    """The earlier behaviour that stays: the folder a run made is the next run's, its files replaced."""
    out = tmp_path / "o"
    (tmp_path / "notes").mkdir()
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress"]) == 0
    (out / "report.html").write_text("an earlier --report run's\n")  # a result this run does not write
    (out / "notes.txt").write_text("mine\n")
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress", "--max-frames", "1"]) == 0
    assert not (out / "report.html").exists() and (out / "notes.txt").read_text() == "mine\n"
    assert json.loads((out / "decision.json").read_text())["frames_processed"] == 1
    capsys.readouterr()


def _output_file_options():
    """Every option of every command that names an output file (cli.PATH_OPTIONS: the one list)."""
    for command, options in PATH_OPTIONS.items():
        for dest, role in options.items():
            if role == "output file":
                yield pytest.param(command, "--" + dest.replace("_", "-"), id=f"{command}-{dest}")


def _argv(command: str, option: str, path: Path, tmp_path: Path) -> list[str]:
    base = {
        "process": ["process", str(SAMPLE), "--out", str(tmp_path / "cy")],
        "simulate": ["simulate", "ramp", "--out", str(tmp_path / "cy")],
        "onboard": ["onboard", "--source", str(SAMPLE), "--dry-run"],
        "ros2": ["ros2", "--dry-run"],
    }[command]
    return [*base, option, str(path)]


def _earlier_run(tmp_path: Path) -> Path:
    """A folder of an earlier run: made by RunFolder, holding a file (or folder of images) at every result name."""
    cx = tmp_path / "cx"
    with RunFolder(cx):
        pass
    for name in RUN_FOLDER_NAMES:
        if name in FOLDER_NAMES:
            (cx / name).mkdir()
            (cx / name / "a.png").write_bytes(b"an earlier run's image")
        elif name != LOCK_NAME:
            (cx / name).write_text("an earlier run's\n")
    return cx


@pytest.mark.parametrize(("command", "option"), list(_output_file_options()))
def test_no_output_file_is_written_over_another_run_folders_results(tmp_path, command, option):
    """Every output-file option, at every result name of an earlier run's folder (and inside its image folders)."""
    from evland3d.cli import _refuse_outputs_over_inputs

    cx = _earlier_run(tmp_path)
    before = _listing(cx)
    parser = build_parser()
    targets = [cx / name for name in RUN_FOLDER_NAMES] + [cx / "panels" / "b.png", cx / "depth" / "a.png"]
    for target in targets:
        args = parser.parse_args(_argv(command, option, target, tmp_path))
        with pytest.raises(OutputError) as exc:
            _refuse_outputs_over_inputs(args)
        name = target.relative_to(cx).parts[0]
        assert str(exc.value) == (
            f"{option} {target}: would write over {cx / name}, a file of another evland3d run, written or being "
            f"written (its results or its recording, in {cx}); give another path"
        )
    # the earlier run's other files are no result: an output there is the user's choice
    _refuse_outputs_over_inputs(parser.parse_args(_argv(command, option, cx / "notes.mcap", tmp_path)))
    assert _listing(cx) == before


def test_an_output_folder_inside_another_runs_results_is_refused_and_reuse_is_not(tmp_path):
    from evland3d.cli import _refuse_outputs_over_inputs

    cx = _earlier_run(tmp_path)
    parser = build_parser()
    with pytest.raises(
        OutputError,
        match=r"^--out .*/cx/panels: would write over .*/cx/panels, a file of another evland3d run, written",
    ):
        _refuse_outputs_over_inputs(parser.parse_args(["process", str(SAMPLE), "--out", str(cx / "panels")]))
    with pytest.raises(
        OutputError,
        match=r"^--record .*/cx/depth: would write over .*/cx/depth, a file of another evland3d run, written",
    ):
        _refuse_outputs_over_inputs(parser.parse_args(["simulate", "ramp", "--record", str(cx / "depth")]))
    for name in set(RUN_FOLDER_NAMES) - set(RESULT_NAMES) - {LOCK_NAME}:  # another kind's files: refused (below)
        shutil.rmtree(cx / name) if (cx / name).is_dir() else (cx / name).unlink()
    _refuse_outputs_over_inputs(parser.parse_args(["process", str(SAMPLE), "--out", str(cx)]))  # the folder itself


def test_the_reported_live_record_and_log_over_a_process_folder_are_one_line_at_the_cli(tmp_path, capsys):
    """The repros: `process base --out cy --live-record cx/decision.json`, `onboard --dry-run --log cx/frames.jsonl`."""
    cx = tmp_path / "cx"
    assert main(["process", str(SAMPLE), "--out", str(cx), "--no-progress"]) == 0
    capsys.readouterr()
    before = _listing(cx)
    for argv in (
        ["process", str(SAMPLE), "--out", str(tmp_path / "cy"), "--live-record", str(cx / "decision.json")],
        ["process", str(SAMPLE), "--out", str(tmp_path / "cy"), "--live-record", str(cx / "belief.npz")],
        ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(cx / "frames.jsonl")],
    ):
        assert main(argv) == 2
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"evland3d: error: {argv[-2]} {argv[-1]}: would write over {argv[-1]}, "), line
    assert _listing(cx) == before
    assert not (tmp_path / "cy").exists()


# ---- a log holds one run (hostile pass h7 9) ----


def _onboard(log: Path, frames: int = 2) -> list:
    return ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(log), "--max-frames", str(frames)]


def test_a_second_onboard_run_into_one_log_replaces_the_first(tmp_path, capsys):
    """`onboard --log l.jsonl` twice: 24 lines, two summaries, frame indices restarting (the log was opened
    to append). A log holds one run, as frames.jsonl does: emptied once it is locked."""
    log = tmp_path / "l.jsonl"
    assert main(_onboard(log, 3)) == 0
    assert main(_onboard(log, 2)) == 0
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r.get("event") for r in records].count("summary") == 1
    assert records[-1]["event"] == "summary" and records[-1]["frames"] == 2
    assert [r["frame_index"] for r in records if "frame_index" in r] == [0, 1]
    capsys.readouterr()


@pytest.mark.parametrize(
    "text",
    ["my notes\n", "my notes", '{"name": "a JSON file of mine"}\n', "[1, 2]\n", "\n", b"\x89PNG\r\n\x1a\n\0\0"],
    ids=["notes", "no-newline", "json-object", "json-list", "blank-line", "binary"],
)
def test_onboard_never_writes_over_a_file_that_is_no_onboard_log(tmp_path, capsys, text):
    """`onboard --log notes.txt` appended JSON to the user's notes; now refused in one line, the file as it was."""
    log = tmp_path / "notes.txt"
    log.write_bytes(text if isinstance(text, bytes) else text.encode())
    before = log.read_bytes()
    assert main(_onboard(log)) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == (
        f"evland3d: error: {log}: not an evland3d onboard log (its first line is no record of one), and --log "
        "writes the file anew; move it or give another --log"
    )
    assert log.read_bytes() == before


@pytest.mark.parametrize(
    "first",
    [
        '{"t": 0.4, "event": "search_started", "pattern": "spiral"}',
        '{"t": 0.5, "frame_index": 0, "frame_time": 1000.0}',
        '{"t": null, "frame_index": 0}',  # a clock that was not finite
        '{"event": "summary", "state": "SEARCH", "frames": 0}',
        "",  # an empty file
    ],
    ids=["event", "frame", "t-null", "summary-only", "empty"],
)
def test_an_earlier_onboard_log_is_taken_and_emptied(tmp_path, first):
    from evland3d.execution.companion import JsonLinesLog

    log = tmp_path / "onboard.jsonl"
    log.write_text(first + "\n" + '{"t": 9.0, "event": "summary"}\n' if first else "")
    with JsonLinesLog(log) as new:
        new.write({"t": 0.0, "frame_index": 0})
    assert log.read_text() == '{"t": 0.0, "frame_index": 0}\n'


# ---- an output that is the run's own stdout or stderr (hostile pass h7 10) ----


@contextlib.contextmanager
def _fd_onto(fd: int, target: Path | int):
    """fd ``fd`` of this process pointed at the file ``target`` (or the descriptor ``target``) meanwhile."""
    saved = os.dup(fd)
    new = os.open(target, os.O_WRONLY | os.O_CREAT) if isinstance(target, Path) else target
    try:
        os.dup2(new, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        if isinstance(target, Path):
            os.close(new)


@pytest.mark.parametrize("fd, stream", [(1, "stdout"), (2, "stderr")])
@pytest.mark.parametrize(("command", "option"), list(_output_file_options()))
def test_no_output_file_is_the_regular_file_the_runs_stdout_or_stderr_goes_to(tmp_path, command, option, fd, stream):
    """Every output-file option, as /dev/stdout (/dev/stderr) of a run whose stream goes to a file, and as
    that file by its name: refused before anything is written; a pipe (`--log /dev/stdout | jq`) is not."""
    from evland3d.cli import _refuse_outputs_over_inputs

    so = tmp_path / "so.txt"
    parser = build_parser()
    with _fd_onto(fd, so):
        for path in (f"/dev/{stream}", str(so)):
            args = parser.parse_args(_argv(command, option, Path(path), tmp_path))
            with pytest.raises(OutputError) as exc:
                _refuse_outputs_over_inputs(args)
            assert str(exc.value).startswith(
                f"{option} {path}: is the file this run's {stream} goes to, and two writers of one file"
            ), exc.value
    read, write = os.pipe()
    try:
        with _fd_onto(fd, write):
            _refuse_outputs_over_inputs(parser.parse_args(_argv(command, option, Path(f"/dev/{stream}"), tmp_path)))
    finally:
        os.close(read)
        os.close(write)
    assert so.read_bytes() == b""


def test_onboard_log_to_dev_stdout_redirected_to_a_file_is_one_line_in_a_real_process(tmp_path):
    """The repro: `onboard --log /dev/stdout > so.txt` left the summary line over the log's first record."""
    so = tmp_path / "so.txt"
    with open(so, "wb") as out:
        run = subprocess.run(
            [sys.executable, "-m", "evland3d", *_onboard(Path("/dev/stdout"))],
            stdout=out,
            stderr=subprocess.PIPE,
            cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            timeout=120,
        )
    assert run.returncode == 2
    line = _one_line(run.stderr.decode())
    assert line == (
        "evland3d: error: --log /dev/stdout: is the file this run's stdout goes to, and two writers of one file "
        "(each at its own offset) write over each other's lines; give another path (or pipe stdout: | cat > FILE)"
    )
    assert so.read_bytes() == b""


# ---- an output file into a recording no run of ours made (hostile pass h7 8) ----


def _a_recording_of(kind: str, path: Path) -> tuple[Path, list[str], list[str]]:
    """(folder, its files an output must not be, names there an output may take) for a recording of ``kind``
    that evland3d did not make."""
    if kind == "tum":
        rec = _users_recording(path)
        return rec, ["groundtruth.txt", "depth.txt", "accelerometer.txt", "rgb/x.png", "depth/x.png"], ["notes.txt"]
    path.mkdir()
    if kind == "ros2 bag":
        (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        (path / "b_0.mcap").write_bytes(b"\x89MCAP0\r\n")
        return path, ["metadata.yaml", "b_0.mcap"], ["notes.txt"]
    ply = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    for name in ("000.ply", "001.pcd"):
        (path / name).write_text(ply + "0 0 0\n")
    (path / "poses.txt").write_text("1000.0 0 0 4 1 0 0 0\n1000.1 0 0 4 1 0 0 0\n")
    return path, ["000.ply", "001.pcd", "002.PLY", "poses.txt", "camera.json"], ["notes.txt"]


@pytest.mark.parametrize("kind", ["tum", "ros2 bag", "clouds"])
@pytest.mark.parametrize(("command", "option"), list(_output_file_options()))
def test_no_output_file_is_written_into_a_recording_evland3d_did_not_make(tmp_path, command, option, kind):
    """`--live-record other/groundtruth.txt` made a downloaded recording's poses an MCAP, `--log other/depth.txt`
    appended JSON to its index: a recording without .evland3d.lock had no protection. Every output-file option,
    at each file of a recording of each kind (and a file a reader of it would read): refused, nothing touched."""
    from evland3d.cli import _refuse_outputs_over_inputs

    rec, files, free = _a_recording_of(kind, tmp_path / "other")
    before = _listing(rec)
    parser = build_parser()
    for name in files:
        target = rec / name
        args = parser.parse_args(_argv(command, option, target, tmp_path))
        with pytest.raises(OutputError) as exc:
            _refuse_outputs_over_inputs(args)
        first = name.split("/")[0]
        shown = first + ("/" if (rec / first).is_dir() else "")
        if os.path.lexists(rec / first):
            assert str(exc.value).startswith(
                f"{option} {target}: would write over a file of the recording {rec} ({shown}, of a"
            ), exc.value
        else:
            assert str(exc.value).startswith(f"{option} {target}: would add a file to the recording {rec} ("), exc.value
        assert str(exc.value).endswith("; give another path")
    for name in free:  # another file in the folder is the user's choice, as in a run folder
        _refuse_outputs_over_inputs(parser.parse_args(_argv(command, option, rec / name, tmp_path)))
    assert _listing(rec) == before


def test_the_reported_outputs_into_a_users_recording_are_one_line_at_the_cli(tmp_path, capsys, monkeypatch):
    """The repros: `process base --out ol14 --live-record other2/groundtruth.txt`, `onboard --log other2/depth.txt`."""
    monkeypatch.chdir(tmp_path)
    other = _users_recording(tmp_path / "other2")
    before = _listing(other)
    for argv in (
        ["process", str(SAMPLE), "--out", "ol14", "--no-progress", "--live-record", "other2/groundtruth.txt"],
        ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", "other2/depth.txt"],
    ):
        assert main(argv) == 2
        name = argv[-1].split("/")[1]
        assert _one_line(capsys.readouterr().err) == (
            f"evland3d: error: {argv[-2]} {argv[-1]}: would write over a file of the recording other2 ({name}, "
            "of a TUM recording); give another path"
        )
    assert _listing(other) == before
    assert not (tmp_path / "ol14").exists()


def test_a_live_recording_never_writes_over_a_file_that_is_no_mcap(tmp_path, capsys):
    """`--live-record notes.txt` replaced the user's notes with an MCAP without a word (the SDK opens with
    allow_overwrite): the live recording is told by its first bytes, as the onboard log by its first line."""
    pytest.importorskip("foxglove")
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(notes)]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: {notes}: not an MCAP file (it does not start as one does), and --live-record writes "
        "the file anew; move it or give another --live-record"
    )
    assert notes.read_text() == "my notes\n" and not (tmp_path / "o").exists()
    view = tmp_path / "view.mcap"
    for _ in range(2):  # an earlier live recording is written anew
        assert main([*argv, "--live-record", str(view)]) == 0
        assert view.read_bytes().startswith(b"\x89MCAP0\r\n")
    capsys.readouterr()
