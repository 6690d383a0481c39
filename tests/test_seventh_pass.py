"""Findings of the seventh hostile pass (and the sixth's leftovers) over what a user names as a source.

- a file inside a recording folder given in place of the folder (``depth.txt``, ``rgb.txt``, ``camera.json``,
  a ROS 2 bag's ``metadata.yaml``) is said to be that file, and the folder to give is named;
- a URL is said to be one, as the user wrote it (``Path`` would have made ``http://x`` into ``http:/x``);
- a ``camera.json`` value of the wrong kind is named with what it holds; a whole width written ``640.0`` is
  read, as Open3D reads it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from scenario_helpers import SAMPLE_TUM as SAMPLE
from scenario_helpers import one_error_line as _one_error

from evland3d.cli import main
from evland3d.io.registry import open_source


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


def _camera(tmp_path: Path, **changes) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    cam = json.loads((rec / "camera.json").read_text())
    cam.update(changes)
    (rec / "camera.json").write_text(json.dumps(cam))
    return rec


def test_a_whole_width_written_as_a_decimal_is_read_as_open3d_reads_it(tmp_path):
    """``"width": 640.0``: Open3D's reader takes it (jsoncpp ``asInt``); the same intrinsics as 640."""
    rec = _camera(tmp_path, width=640.0, height=480.0)
    reader = open_source(str(rec))
    try:
        assert (reader.intrinsics.width, reader.intrinsics.height) == (640, 480)
        assert isinstance(reader.intrinsics.width, int)
    finally:
        reader.close()


@pytest.mark.parametrize(
    "key, value, said",
    [
        ("width", 640.5, "'width' is 640.5, not an integer"),
        ("height", "480", "'height' is a string (\"480\")"),
        ("width", True, "'width' is a JSON boolean (true)"),
        ("height", None, "'height' is missing (or null)"),
        ("intrinsic_matrix", "390 0 0 0 390 0 320 240 1", "'intrinsic_matrix' is a string"),
    ],
)
def test_a_camera_json_value_of_the_wrong_kind_is_named_with_what_it_holds(tmp_path, capsys, key, value, said):
    rec = _camera(tmp_path, **{key: value})
    assert main(["process", str(rec), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    line = _one_error(capsys)
    assert f"{rec / 'camera.json'}: needs integer 'width', 'height'" in line and said in line


@pytest.mark.parametrize("given", ["grid=null", "grid={}", "sim.camera=null"])
def test_a_set_that_gives_a_section_nothing_is_refused_not_a_silent_no_op(tmp_path, capsys, given):
    """``--set grid=null`` changed nothing and kept an earlier ``--set grid.resolution_m=0.2``, silently."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(argv + ["--set", "grid.resolution_m=0.2", "--set", given]) == 2
    section = given.split("=")[0]
    assert _one_error(capsys).endswith(
        f"--set {given} sets nothing: '{section}' is a section; set its keys ({section}.KEY=VALUE)"
    )
    assert not (tmp_path / "out").exists()


def test_a_set_that_gives_a_section_a_mapping_sets_its_keys():
    from evland3d.config import load_config

    assert load_config(None, ["grid={resolution_m: 0.2}"], simulating=False).grid.resolution_m == 0.2


@pytest.mark.parametrize("text", ["١", "１", "1٠", "0x10", "1e", "1__0", "_1", ""])
def test_a_number_option_takes_plain_ascii_numbers_only(text):
    """``int("١")`` is 1 and ``float("１")`` 1.0: digits of another script, which ``--set`` (YAML) does not
    read as a number. Digits grouped by ``_`` are read as Python and YAML read them (``1_0`` is 10)."""
    from evland3d.cli_parser import plain_number

    assert plain_number(text) is None


@pytest.mark.parametrize(
    "text, value", [("4e-2", 0.04), ("-1.5", -1.5), (".5", 0.5), ("+3", 3.0), (" 2 ", 2.0), ("1_000.5", 1000.5)]
)
def test_plain_numbers_are_read(text, value):
    from evland3d.cli_parser import plain_number

    assert plain_number(text) == value


@pytest.mark.parametrize(
    "argv, said",
    [
        (["process", str(SAMPLE), "--max-frames", "١"], "argument --max-frames: expected a whole number in [1, "),
        (["process", str(SAMPLE), "--max-frames", "１"], "argument --max-frames: expected a whole number in [1, "),
        (["sitl", "--speedup", "١"], "argument --speedup: expected a number, got '١'"),
        (["simulate", "--start", "0,0,١"], "--start expects X,Y,Z in metres, got '0,0,١'"),
    ],
)
def test_a_number_in_another_script_is_one_line_exit_2(tmp_path, capsys, argv, said):
    code = main(argv + ([] if argv[0] == "sitl" else ["--out", str(tmp_path / "out")]))
    assert code == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_interrupted_process_says_the_site_it_committed_before_the_stop(tmp_path, capsys, monkeypatch):
    """It said only "interrupted after 7 frames", though decision.json held the site committed at frame 2."""
    from evland3d.io.tum import TumReader

    real_read = TumReader.read

    def read(self, i):
        if i == 7:
            raise KeyboardInterrupt
        return real_read(self, i)

    monkeypatch.setattr(TumReader, "read", read)
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "out"), "--no-progress"]) == 130
    out = capsys.readouterr().out
    saved = json.loads((tmp_path / "out" / "decision.json").read_text())
    assert saved["status"] == "selected" and saved["interrupted"] is True
    assert f"site selected at frame {saved['frame_index']} " in out
    assert f"interrupted: results so far in {tmp_path / 'out'}/" in out


def test_a_cell_minimum_no_cell_reaches_is_said_once_at_the_end(tmp_path, caplog):
    """``cues.min_points_per_cell=100000``: every cell unobserved, and "no site committed" with nothing said."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "out"), "--no-progress", "--max-frames", "3"]
    with caplog.at_level("WARNING", logger="evland3d"):
        assert main(argv + ["--set", "cues.min_points_per_cell=100000"]) == 0
    said = [r.getMessage() for r in caplog.records if "cues.min_points_per_cell" in r.getMessage()]
    assert (
        len(said) == 1 and "no grid cell held cues.min_points_per_cell (100,000) points in any of 3 frames" in said[0]
    )
    caplog.clear()
    with caplog.at_level("WARNING", logger="evland3d"):
        assert main(argv[:3] + [str(tmp_path / "default")] + argv[4:]) == 0
    assert not [r for r in caplog.records if "cues.min_points_per_cell" in r.getMessage()]
