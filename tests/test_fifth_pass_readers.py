"""The readers' findings of the fifth hostile pass (RELIABILITY.md "Hostile input and faults, by class: the
fifth pass (issue 14)", hostile pass h7 2, 3, 17, 18).

- every text file a reader or the config reads is decoded one way (``inputs.decode_text``): a file that is
  not UTF-8 says so, with its first bad byte and line, or that it is UTF-16;
- a colour image listed but missing or undecodable is announced (``io.common.UnusableColour``) and its depth
  frame fused without colour, in every command: the commit does not depend on whether colour is read;
- one cloud of a folder whose poses.txt gives each cloud its line is read with its own line.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from scenario_helpers import sample_copy as _rec

from evland3d.cli import main
from evland3d.errors import SourceError
from evland3d.io.registry import open_source
from evland3d.types import Frame

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


# ------------------------------------------------------------------------------ text that is not UTF-8

#: how a text file gets to be not UTF-8: (bytes of it from its UTF-8 text, the message's words)
_ENCODINGS = {
    "latin-1 comment": (lambda text: b"# caf\xe9 recording\n" + text, "not UTF-8 text (byte 0xe9 at line 1)"),
    "latin-1 at line 3": (lambda text: b"\n\r\n# \xe9\n" + text, "not UTF-8 text (byte 0xe9 at line 3)"),
    "UTF-16 LE": (lambda text: text.decode().encode("utf-16"), "UTF-16 text"),  # BOM FF FE, as Notepad writes
    "UTF-16 BE": (lambda text: b"\xfe\xff" + text.decode().encode("utf-16-be"), "UTF-16 text"),
}


@pytest.mark.parametrize("encoding", list(_ENCODINGS))
@pytest.mark.parametrize("name", ["depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt", "camera.json"])
def test_a_recordings_text_that_is_not_utf8_says_so_naming_the_file(tmp_path, name, encoding):
    """A Latin-1 or UTF-16 depth.txt said "cannot read (UnicodeDecodeError)", which reads like an I/O failure."""
    rec = _rec(tmp_path)
    encode, words = _ENCODINGS[encoding]
    path = rec / name
    if name == "camera.json" and encoding.startswith("latin"):  # a JSON file holds no comment: in a string
        path.write_bytes(path.read_bytes().replace(b'"width"', b'"\xe9": 1, "width"', 1))
        words = "not UTF-8 text (byte 0xe9 at line 2)"
    else:
        path.write_bytes(encode(path.read_bytes()))
    with pytest.raises(SourceError) as exc:
        open_source(str(rec), load_color=True)
    assert str(exc.value) == f"{path}: {words}; save it as UTF-8"


@pytest.mark.parametrize("encoding", ["latin-1 comment", "UTF-16 LE"])
def test_a_cloud_folders_poses_and_a_config_not_utf8_say_so_at_the_command_line(tmp_path, capsys, encoding):
    encode, words = _ENCODINGS[encoding]
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (clouds / "0.ply").write_text(ply + "0 0 2\n1 0 2\n0 1 2\n")
    (clouds / "poses.txt").write_bytes(encode(b"1000.0 0 0 4 1 0 0 0\n"))
    assert main(["process", str(clouds), "--out", str(tmp_path / "o1"), "--no-progress"]) == 2
    assert f"{clouds / 'poses.txt'}: {words}; save it as UTF-8" in capsys.readouterr().err
    config = tmp_path / "c.yaml"
    config.write_bytes(encode(b"belief:\n  tau: 0.8\n"))
    assert main(["process", str(_rec(tmp_path)), "--out", str(tmp_path / "o2"), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"{config}: {words}; save it as UTF-8" in err and "codec" not in err, err


# ---------------------------------------------------------------- a colour image listed but unusable

#: the colour images made unusable: frames 1 and 2 (the sample commits at frame 2, so at lock-on)
_UNUSABLE = ("rgb/1000.100000.jpg", "rgb/1000.200000.jpg")
_HOW = {
    "missing": (lambda path: path.unlink(), "colour image not found"),
    "garbage jpg": (lambda path: path.write_bytes(b"not a jpeg" * 10), "colour image cannot be decoded"),
}


def _unusable_colour(tmp_path: Path, how: str) -> Path:
    rec = _rec(tmp_path)
    for name in _UNUSABLE:
        _HOW[how][0](rec / name)
    return rec


def _decision(rec: Path, out: Path, read_color: bool) -> dict:
    """decision.json of ``process`` on ``rec``: with colour read and a report's collector (``--report``,
    ``inspect``), or as plain ``process`` reads it (no colour)."""
    from evland3d.config import load_config
    from evland3d.diagnostics.collect import RunCollector
    from evland3d.process import run_process

    cfg = load_config(None, [], simulating=False)
    with open_source(str(rec), rate_hz=cfg.rate_hz, load_color=read_color, io_cfg=cfg.io) as reader:
        collector = RunCollector.from_config(cfg) if read_color else None
        run_process(reader, cfg, out, progress=False, collector=collector)
    return json.loads((out / "decision.json").read_text())


@pytest.mark.parametrize("how", list(_HOW))
def test_an_unusable_colour_image_is_announced_and_its_frame_fused_without_it(tmp_path, caplog, how):
    """A colour image listed in rgb.txt but missing skipped its whole depth frame when colour was read
    (`process --report`, `inspect`, `onboard`: the commit moved from frame 2 to frame 4) and not in plain
    `process`; an undecodable one was "no colour" without a word (hostile pass h7 2, 3)."""
    rec = _unusable_colour(tmp_path, how)
    plain = _decision(rec, tmp_path / "plain", read_color=False)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        report = _decision(rec, tmp_path / "report", read_color=True)
    assert report == plain and plain["frame_index"] == 2 and plain["frames_skipped"] == 0, (report, plain)
    said = [r.getMessage() for r in caplog.records if "colour" in r.getMessage()]
    words = _HOW[how][1]
    assert said == [f"{rec / name}: {words}: frame {k} is fused without colour" for k, name in enumerate(_UNUSABLE, 1)]


def test_a_frame_with_an_unusable_colour_image_has_its_depth_and_no_colour(tmp_path, caplog):
    rec = _unusable_colour(tmp_path, "garbage jpg")
    with caplog.at_level(logging.WARNING), open_source(str(rec), load_color=True) as reader:
        frames = [reader.read(k) for k in range(3)]
        again = reader.read(1)  # read twice (inspect's frame): said once
    assert [f.color is None for f in frames] == [False, True, True] and again.color is None
    assert all(f.depth_m is not None and f.T_world_cam is not None for f in frames)
    assert len([r for r in caplog.records if "colour image cannot be decoded" in r.getMessage()]) == 2


def test_a_recording_whose_colour_images_were_not_copied_is_one_warning(tmp_path, caplog):
    rec = _rec(tmp_path)
    shutil.rmtree(rec / "rgb")
    with caplog.at_level(logging.WARNING), open_source(str(rec), load_color=True) as reader:
        frames = [reader.read(k) for k in range(len(reader))]
    said = [r.getMessage() for r in caplog.records if "colour" in r.getMessage()]
    assert all(isinstance(f, Frame) and f.color is None for f in frames)
    assert len(said) == 1 and said[0].startswith(f"{rec / 'rgb.txt'}: the first 10 colour images it lists are all "), (
        said
    )
    assert "every frame is fused without it" in said[0]


def test_unusable_colour_is_announced_at_most_max_skip_warnings_times(caplog):
    from evland3d.io.common import UnusableColour
    from evland3d.observers import MAX_SKIP_WARNINGS

    said = UnusableColour("rec", logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        for k in range(3 * MAX_SKIP_WARNINGS):
            said.unusable(k, f"rec/rgb/{k}.jpg: colour image not found")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == MAX_SKIP_WARNINGS + 1 and said.count == 3 * MAX_SKIP_WARNINGS
    assert lines[-1] == "rec: more colour images cannot be used: their frames are fused without colour (not announced)"


def test_onboard_without_colour_at_the_lock_on_holds_as_for_a_source_without_colour(tmp_path, caplog):
    """The commit frame's colour image is missing: the tracker has nothing to lock on to at the commit. The
    frame is not skipped; the companion holds (LOCKED, no track) as for a source with no colour at all, and
    locks on at the next frame with colour."""
    rec = _unusable_colour(tmp_path, "missing")
    log = tmp_path / "l.jsonl"
    with caplog.at_level(logging.WARNING):
        assert main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)]) == 0
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert not [r for r in records if r.get("event") == "frame_skipped"]
    frames = [r for r in records if "frame_index" in r and "state" in r]
    states = [(r["frame_index"], r["state"], r["reason"]) for r in frames]
    assert states[2] == (2, "LOCKED", "no track") and states[3][1] == "ALIGN", states
    assert [r.getMessage() for r in caplog.records if "colour" in r.getMessage()] == [
        f"{rec / name}: colour image not found: frame {k} is fused without colour"
        for k, name in enumerate(_UNUSABLE, 1)
    ]


@pytest.mark.slow
def test_process_process_report_and_inspect_commit_alike_with_two_colour_images_missing(tmp_path, caplog):
    """The commands themselves (the fast tests above drive the same readers and loop): one commit."""
    rec = _unusable_colour(tmp_path, "missing")
    runs = {
        "process": ["process", str(rec), "--out", str(tmp_path / "p"), "--no-progress"],
        "process --report": ["process", str(rec), "--out", str(tmp_path / "r"), "--no-progress", "--report"],
        "inspect": ["inspect", str(rec), "--out", str(tmp_path / "i")],
    }
    decisions, said = {}, {}
    for name, argv in runs.items():
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert main(argv) == 0, name
        said[name] = [r.getMessage() for r in caplog.records if "colour" in r.getMessage()]
        decisions[name] = json.loads((Path(argv[argv.index("--out") + 1]) / "decision.json").read_text())
    assert decisions["process --report"] == decisions["process"] == decisions["inspect"], decisions
    assert decisions["process"]["frame_index"] == 2 and decisions["process"]["frames_skipped"] == 0
    missing = [
        f"{rec / name}: colour image not found: frame {k} is fused without colour"
        for k, name in enumerate(_UNUSABLE, 1)
    ]
    assert said == {"process": [], "process --report": missing, "inspect": missing}, said


# ------------------------------------------------------------------ one cloud of a folder with poses.txt

_PLY = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"


def _posed_clouds(folder: Path, n: int, poses: int | None = None) -> Path:
    """``n`` camera-frame clouds 00.ply ... and a poses.txt of ``poses`` lines (``n`` if None), each its own."""
    folder.mkdir()
    for k in range(n):
        (folder / f"{k:02d}.ply").write_text(
            _PLY + "".join(f"{x} {y} {2 + 0.1 * k}\n" for x, y in ((0, 0), (1, 0), (0, 1)))
        )
    lines = [
        f"{1000 + 0.1 * k:.6f} {0.5 * k} {-0.2 * k} 4 0 0 {0.1 * k:.3f} 1" for k in range(n if poses is None else poses)
    ]
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    return folder


def test_one_cloud_of_a_posed_folder_takes_its_own_line_of_poses_txt(tmp_path):
    """`process cam_clouds/003.ply` of a folder with poses.txt: "cam_clouds/poses.txt: 10 poses for 1 cloud files",
    and no way to read it said (hostile pass h7 17). Its line is the one the folder gives it."""
    import numpy as np

    folder = _posed_clouds(tmp_path / "c", 5)
    with open_source(str(folder)) as whole, open_source(str(folder / "03.ply")) as one:
        assert len(one) == 1
        alone, in_folder = one.read(0), whole.read(3)
    assert alone.timestamp == in_folder.timestamp == pytest.approx(1000.3)
    assert np.array_equal(alone.T_world_cam, in_folder.T_world_cam) and np.array_equal(alone.points, in_folder.points)
    assert alone.points_frame == "camera"


def test_one_cloud_of_a_folder_whose_poses_txt_does_not_fit_says_why(tmp_path, capsys):
    folder = _posed_clouds(tmp_path / "c", 4, poses=5)
    assert main(["process", str(folder / "02.ply"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(
        f"{folder / 'poses.txt'}: 5 poses for 4 cloud files (one line a cloud, in the order of their names, so "
        "02.ply's is not known: give each cloud its line)"
    ), err
