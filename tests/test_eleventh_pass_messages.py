"""The eleventh hostile pass (h19): messages

Each test pins the one line a case now gives (exit 2 where it is refused)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scenario_helpers import SAMPLE_TUM, one_error_line, sample_copy

from evland3d.cli import main


def _refused(capsys, *argv: str) -> str:
    """The one error line of a command that exits 2."""
    assert main([str(a) for a in argv]) == 2
    return one_error_line(capsys)


# --- 6: an input folder is said to be what it is, not "the source recording" ------------------------------------


def test_a_config_folder_is_said_to_be_a_folder_before_the_outputs_are_checked(tmp_path, capsys):
    """h19 6: `--config DIR --log DIR/l.jsonl` said "lies inside the source recording DIR"."""
    folder = tmp_path / "DIR"
    folder.mkdir()
    line = _refused(
        capsys, "onboard", "--source", SAMPLE_TUM, "--dry-run", "--config", folder, "--log", folder / "l.jsonl"
    )
    assert line == f"evland3d: error: {folder}: is a folder, not a config file"
    line = _refused(capsys, "process", SAMPLE_TUM, "--config", folder, "--out", folder / "o")
    assert line == f"evland3d: error: {folder}: is a folder, not a config file"


def test_a_signing_key_folder_is_said_to_be_a_folder(tmp_path, capsys):
    folder = tmp_path / "DIR"
    folder.mkdir()
    line = _refused(
        capsys, "onboard", "--source", SAMPLE_TUM, "--dry-run", "--signing-key", folder, "--log", folder / "l.jsonl"
    )
    assert line == f"evland3d: error: signing key file {folder}: is a folder"


def test_a_source_folder_that_is_no_recording_is_said_so_not_that_the_output_lies_in_it(tmp_path, capsys):
    """h19 6: `process / --out o1` said "--out o1: lies inside the source recording /"."""
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("no recording\n")
    line = _refused(capsys, "process", plain, "--out", plain / "o1")
    assert line == (
        f"evland3d: error: {plain}: folder holds no .ply or .pcd files, no depth.txt (TUM) and no metadata.yaml "
        "(ROS 2 bag)"
    )
    assert not (plain / "o1").exists()


def test_an_output_inside_a_real_source_recording_is_still_refused(tmp_path, capsys):
    rec = sample_copy(tmp_path)
    line = _refused(capsys, "process", rec, "--out", rec / "o1")
    assert line.startswith(f"evland3d: error: --out {rec / 'o1'}: lies inside the source recording {rec}; ")


# --- 7: a MAVLink url with an extra field is no IPv6 address -------------------------------------------------


@pytest.mark.parametrize(
    ("url", "said"),
    [
        (
            "udpout:127.0.0.1:14550:5",
            "an IPv4 address and a port with an extra field (5); give udpout:HOST:PORT, e.g. udpout:127.0.0.1:14550",
        ),
        (
            "tcp:localhost:5760:9",
            "a host and a port with an extra field (9); give tcp:HOST:PORT, e.g. tcp:localhost:5760",
        ),
        ("udpout:::1:14550", "an IPv6 address; pymavlink's UDP and TCP links are IPv4 only"),
    ],
)
def test_a_mavlink_url_with_an_extra_field_says_so(url, said, capsys):
    """h19 7: `udpout:127.0.0.1:14550:5` was "an IPv6 address; ... e.g. udpout:127.0.0.1:5"."""
    line = _refused(capsys, "onboard", "--source", SAMPLE_TUM, "--bench-replay", "--mavlink", url)
    assert line.startswith(f"evland3d: error: MAVLink url {url!r}: {said}"), line


# --- 8: a config of two YAML documents -----------------------------------------------------------------------


def test_a_config_of_two_yaml_documents_says_so(tmp_path, capsys):
    """h19 8: was "not valid YAML (but found another document)"."""
    path = tmp_path / "y3.yaml"
    path.write_text("rate_hz: 10\n---\nrate_hz: 5\n")
    line = _refused(capsys, "process", SAMPLE_TUM, "--config", path, "--out", tmp_path / "o")
    assert line == f"evland3d: error: {path}: holds more than one YAML document (a second one at line 2)"


# --- 9, 10: a ROS 2 bag's metadata.yaml --------------------------------------------------------------------


@pytest.fixture
def ros2_bag(tmp_path) -> Path:
    """Three frames in an MCAP ROS 2 bag written by the repo's recorder."""
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.sim.depth_camera import look_down_pose
    from evland3d.types import CameraIntrinsics

    path = tmp_path / "bag"
    with RosBagRecorder(path, CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt="mcap") as rec:
        for i in range(3):
            depth = np.full((12, 16), 2.0, np.float32)
            rec.add(1.0 + 0.1 * i, depth, None, look_down_pose(0.1 * i, 0.0, 2.0), np.array([0.0, 0.0, -9.81]))
    return path


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("", "is empty (a ROS 2 bag's metadata is a rosbag2_bagfile_information mapping)"),
        ("- 1\n", "is not a mapping (it holds a list), not a ROS 2 bag's metadata"),
        (
            "rosbag2_bagfile_information: 5\n",
            "rosbag2_bagfile_information is no mapping (holds the number 5), not a ROS 2 bag's metadata",
        ),
        ("[" * 100_000 + "\n", "not valid YAML (nested too deeply)"),
    ],
)
def test_a_malformed_ros2_metadata_file_is_said_in_words_not_python_internals(ros2_bag, text, said, tmp_path, capsys):
    """h19 9: was "unreadable or damaged ROS 2 bag (ReaderError: Invalid bag metadata: 'NoneType' object is not
    subscriptable.)", "(RecursionError: maximum recursion depth exceeded)"."""
    (ros2_bag / "metadata.yaml").write_text(text)
    line = _refused(capsys, "process", ros2_bag, "--out", tmp_path / "o")
    assert line == f"evland3d: error: {ros2_bag / 'metadata.yaml'}: {said}"


def test_a_ros2_metadata_file_listing_its_storage_file_twice_is_refused(ros2_bag, tmp_path, capsys):
    """h19 10: every frame was read twice (exit 0, 11 stderr lines)."""
    meta = ros2_bag / "metadata.yaml"
    text = meta.read_text()
    assert "relative_file_paths:\n  - bag.mcap\n" in text
    meta.write_text(
        text.replace("relative_file_paths:\n  - bag.mcap\n", "relative_file_paths:\n  - bag.mcap\n  - bag.mcap\n")
    )
    line = _refused(capsys, "process", ros2_bag, "--out", tmp_path / "o")
    assert line == (
        f"evland3d: error: {meta}: relative_file_paths lists the storage file bag.mcap twice (its messages would be "
        "read twice); list each file once"
    )


# --- 11: camera.json parse errors say where --------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("", "is empty (it should hold Open3D's camera JSON: width, height, intrinsic_matrix)"),
        ('{"width": 640 "height": 480}', "not valid JSON (Expecting ',' delimiter at line 1 column 15)"),
        (
            '{\n  "width": 640,\n',
            "not valid JSON (Expecting property name enclosed in double quotes at line 3 column 1)",
        ),
    ],
)
def test_a_camera_json_that_is_no_json_says_where(text, said, tmp_path, capsys):
    """h19 11: was "not valid JSON (JSONDecodeError)"."""
    rec = sample_copy(tmp_path)
    (rec / "camera.json").write_text(text)
    line = _refused(capsys, "process", rec, "--out", tmp_path / "o")
    assert line == f"evland3d: error: {rec / 'camera.json'}: {said}"


# --- 13: YAML 1.2's octal (and YAML 1.1's binary) get both readings ----------------------------------------


@pytest.mark.parametrize(
    ("text", "said"),
    [
        (
            "%YAML 1.2\n---\nrate_hz: 0o12\n",
            "'0o12', YAML 1.2's octal form, which YAML 1.1 reads as a string and YAML 1.2 as 10: write 10",
        ),
        (
            "rate_hz: 0b1010\n",
            "'0b1010', YAML 1.1's binary form, which YAML 1.1 reads as 10 and YAML 1.2 as a string: write 10",
        ),
    ],
)
def test_a_number_yaml_1_1_and_1_2_read_differently_names_both_readings(text, said, tmp_path, capsys):
    """h19 13: `rate_hz: 0o12` was "must be a number, got '0o12'" (YAML 1.2 reads 10); `0b1010` was 10, silently."""
    path = tmp_path / "c.yaml"
    path.write_text(text)
    line = _refused(capsys, "process", SAMPLE_TUM, "--config", path, "--out", tmp_path / "o")
    assert line == f"evland3d: error: {path}: config key 'rate_hz' is {said}"


# --- 14: a ROS bag of another version -------------------------------------------------------------------


def test_a_ros_bag_of_another_version_names_it_as_written(tmp_path, capsys):
    """h19 14: was "unsupported ROS bag (Bag version 102 is not supported.)"."""
    bag = tmp_path / "old.bag"
    bag.write_bytes(b"#ROSBAG V1.2\n" + b"\0" * 64)
    line = _refused(capsys, "process", bag, "--out", tmp_path / "o")
    assert line == (
        f"evland3d: error: {bag}: unsupported ROS bag version 'V1.2' (its header); evland3d reads version 2.0 "
        "(#ROSBAG V2.0, what ROS 1's rosbag writes)"
    )


# --- 15: a PLY header holding a NUL byte; a decoder's complaint is escaped ---------------------------------


def _ply(comment: bytes) -> bytes:
    rows = "".join(f"{x:.2f} {y:.2f} 2.0\n" for x in np.linspace(-1, 1, 10) for y in np.linspace(-1, 1, 10))
    header = b"ply\nformat ascii 1.0\n" + comment + b"\nelement vertex 100\n"
    return header + b"property float x\nproperty float y\nproperty float z\nend_header\n" + rows.encode()


def test_a_ply_header_holding_a_nul_byte_is_refused_naming_the_line(tmp_path, capsys):
    """h19 15: RPly's complaint was echoed with raw binary ("RPly: Unexpected token 'W\\ufffdq=...'")."""
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    (clouds / "a.ply").write_bytes(_ply(b"comment a\x00 W\xffq=\x1b[31m"))
    line = _refused(capsys, "process", clouds, "--out", tmp_path / "o")
    assert line == (
        f"evland3d: error: {clouds / 'a.ply'}: PLY header line 3 holds a NUL byte, which Open3D cannot read: "
        "'comment a\\x00 W\ufffdq=\\x1b[31m'"
    )


def test_a_ply_header_comment_holding_other_bytes_is_read(tmp_path):
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    (clouds / "a.ply").write_bytes(_ply(b"comment W\xffq=\xfe"))
    assert main(["process", str(clouds), "--out", str(tmp_path / "o")]) == 0


def test_what_a_decoder_prints_is_kept_escaped_and_on_one_line():
    """h19 15: a decoder's echo of a file's bytes (RPly) is shown escaped, never raw."""
    import os

    from evland3d.io.common import native_stderr_to_log

    with native_stderr_to_log() as native:
        os.write(2, b"RPly: Unexpected token 'W\xffq=\x1b[31m'\n")
    assert native == ["RPly: Unexpected token 'W\\xffq=\\x1b[31m'"]


# --- 16: inspect says why frame K is not shown; depth in other units --------------------------------------


def test_inspect_says_a_frame_was_thinned_by_rate_hz(tmp_path, capsys, monkeypatch):
    """h19 16: was "frame 1 was skipped or thinned". (The panels, drawn after the line, are not drawn here.)"""
    from evland3d.diagnostics import evolution, panels

    monkeypatch.setattr(panels, "write_panels", lambda *a, **k: {})
    monkeypatch.setattr(evolution, "write_evolution", lambda *a, **k: {})
    argv = ["inspect", str(SAMPLE_TUM), "--frame", "1", "--set", "rate_hz=5", "--set", "cloud.pixel_stride=8"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert (
        "frame 1 was thinned by rate_hz = 5 Hz (--set rate_hz=0 uses every frame): showing frame 0, the last one "
        "processed before it"
    ) in out.splitlines()


def test_millimetre_depth_read_with_depth_scale_1_says_so(tmp_path, capsys):
    """h19 16: `depth_scale: 1` on millimetre PNGs said only "no valid depth in range"."""
    import json

    rec = sample_copy(tmp_path)
    camera = json.loads((rec / "camera.json").read_text())
    (rec / "camera.json").write_text(json.dumps({**camera, "depth_scale": 1}))
    argv = ["process", str(rec), "--max-frames", "1", "--set", "cloud.pixel_stride=8", "--out", str(tmp_path / "o")]
    line = _refused(capsys, *argv)
    assert line.startswith(f"evland3d: error: {rec / 'depth' / '1000.000000.png'}: frame 0 has no valid depth in ")
    assert line.endswith(
        "range (0.2..10 m): its median depth reads 3999 m (depth_scale: a 16-bit PNG in millimetres needs "
        "depth_scale 1000, one in TUM's fifths of a millimetre 5000; the recording's maker says which)"
    )


def test_inspect_says_a_frame_was_skipped_and_why(tmp_path, capsys, monkeypatch):
    from evland3d.diagnostics import evolution, panels

    monkeypatch.setattr(panels, "write_panels", lambda *a, **k: {})
    monkeypatch.setattr(evolution, "write_evolution", lambda *a, **k: {})
    rec = sample_copy(tmp_path)
    (rec / "depth" / "1000.100000.png").write_bytes(b"not a png")
    argv = ["inspect", str(rec), "--frame", "1", "--set", "cloud.pixel_stride=8", "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("frame 1 ")]
    assert line.startswith(f"frame 1 was skipped ({rec / 'depth' / '1000.100000.png'}: ")
    assert line.endswith("): showing frame 0, the last one processed before it")
