"""Findings of the seventh hostile pass over the output folder and the output files.

- a ``--live-record`` inside ``--out`` is this run's own file: the run folder it is made in takes it (it
  was refused as "holds a ROS bag", the MCAP left behind and every later run refused);
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from evland3d.cli import main
from evland3d.outputs import LOCK_NAME, FileLock, another_kind, this_runs_file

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
