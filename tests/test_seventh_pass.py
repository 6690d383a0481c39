"""Findings of the seventh hostile pass (and the sixth's leftovers) over what a user names as a source.

- a file inside a recording folder given in place of the folder (``depth.txt``, ``rgb.txt``, ``camera.json``,
  a ROS 2 bag's ``metadata.yaml``) is said to be that file, and the folder to give is named;
- a URL is said to be one, as the user wrote it (``Path`` would have made ``http://x`` into ``http:/x``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: "), err
    return err[0]


@pytest.mark.parametrize(
    "name, what",
    [
        ("depth.txt", "index of a TUM RGB-D folder's depth images"),
        ("rgb.txt", "colour images"),
        ("camera.json", "camera file"),
        ("metadata.yaml", "metadata of a ROS 2 bag"),
    ],
)
@pytest.mark.parametrize("command", ["process", "inspect"])
def test_a_file_of_a_recording_given_for_the_recording_names_the_folder_to_give(tmp_path, capsys, name, what, command):
    rec = tmp_path / "rec"
    rec.mkdir()
    shutil.copy(SAMPLE / "depth.txt", rec / "depth.txt")
    (rec / name).write_text("# a file of the recording\n")
    argv = [command, str(rec / name)] + (["--out", str(tmp_path / "out")] if command == "process" else [])
    assert main(argv) == 2
    line = _one_error(capsys)
    assert f"{rec / name}: is the " in line and what in line and line.endswith(f"give its folder {rec} as the source")
    assert not (tmp_path / "out").exists()


def test_an_unrelated_text_file_is_still_an_unknown_source_type(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a recording\n")
    assert main(["process", str(notes), "--out", str(tmp_path / "out")]) == 2
    assert "unknown source type" in _one_error(capsys)


@pytest.mark.parametrize("url", ["http://example.org/rec.bag", "HTTPS://host/x", "s3://bucket/rec"])
def test_a_url_is_said_to_be_one_as_it_was_written(tmp_path, capsys, url):
    assert main(["process", url, "--out", str(tmp_path / "out")]) == 2
    line = _one_error(capsys)
    assert line.startswith(f"evland3d: error: {url}: is a URL") and "local files" in line


def test_a_local_folder_whose_name_looks_like_a_url_is_read_as_the_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "http:").mkdir()
    shutil.copytree(SAMPLE, tmp_path / "http:" / "rec")
    (tmp_path / "http:" / "rec" / ".evland3d.lock").unlink(missing_ok=True)
    assert main(["process", "http://rec", "--out", str(tmp_path / "out"), "--max-frames", "2", "--no-progress"]) == 0
    assert (tmp_path / "out" / "frames.jsonl").exists()
