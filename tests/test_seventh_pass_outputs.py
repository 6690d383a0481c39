"""Findings of the seventh hostile pass over the output folder and the output files.

- a ``--live-record`` inside ``--out`` is this run's own file: the run folder it is made in takes it (it
  was refused as "holds a ROS bag", the MCAP left behind and every later run refused);
- an output file given with a trailing slash (``--live-record newdir/``, ``--log newdir2/``) names a folder:
  refused in one line before anything is created (a file ``newdir`` was left, the log written to ``newdir2``);
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from evland3d.cli import main
from evland3d.outputs import LOCK_NAME, FileLock, a_folders_name, another_kind, this_runs_file

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: "), err
    return err[0]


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
