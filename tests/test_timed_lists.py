"""TUM and cloud-folder metadata that was read with another meaning than the file's, without a word
(RELIABILITY.md "Hostile input and faults, by class: the fourth pass", hostile pass h3a 7, 8, 14, 15, 16).

- every timed side file of a TUM folder (groundtruth.txt, accelerometer.txt, rgb.txt) is checked against
  depth.txt by one rule, whatever the command: none near any frame is refused naming both spans;
- a timestamp that is no time in seconds (ns, as ROS stamps are) is refused in every timed list;
- quaternions far from unit length, poses and clouds in millimetres, fx / fy far from 1: one warning each;
- clouds whose string order is not the order of the numbers in their names: one warning naming the first.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from evland3d.cli import main
from evland3d.errors import SourceError
from evland3d.io.cloud import CloudReader
from evland3d.io.common import read_camera_json, read_tum_trajectory
from evland3d.io.registry import open_source
from evland3d.io.tum import TumReader

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
#: each timed side file: (what a depth frame has of it, what it holds), as the messages word them
SIDE_FILES = {
    "groundtruth.txt": ("a groundtruth pose", "poses"),
    "accelerometer.txt": ("an accelerometer sample", "accelerometer samples"),
    "rgb.txt": ("a colour image", "colour images"),
}
SIDES = list(SIDE_FILES)
PLY = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"


def _rec(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    return rec


def _rewrite(path: Path, change) -> None:
    """Each data line's fields through ``change(k, fields) -> fields`` (k counts data lines)."""
    out, k = [], 0
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            out.append(line)
            continue
        out.append(" ".join(change(k, line.split())))
        k += 1
    path.write_text("\n".join(out) + "\n")


def _shift(path: Path, dt: float, first: int = 0) -> None:
    _rewrite(path, lambda k, f: [f"{float(f[0]) + dt:.6f}", *f[1:]] if k >= first else f)


def _clouds(folder: Path, names: list[str], poses: bool = False, scale: float = 1.0) -> Path:
    folder.mkdir()
    for name in names:
        (folder / name).write_text(PLY + "".join(f"{scale * x} {scale * y} 2\n" for x, y in ((0, 0), (1, 0), (0, 1))))
    if poses:
        (folder / "poses.txt").write_text(
            "".join(f"{1000 + 0.1 * i:.6f} {0.1 * i} 0 4 1 0 0 0\n" for i in range(len(names)))
        )
    return folder


# ----------------------------------------------------------------------- side files of another clock


@pytest.mark.parametrize("load_color", [False, True], ids=["process", "inspect"])
@pytest.mark.parametrize("side", SIDES)
def test_every_timed_side_file_of_another_clock_is_refused_in_the_same_words(tmp_path, side, load_color):
    """accelerometer.txt (and rgb.txt for process) 5 s off were ignored without a word, gravity falling back
    to the ground plane, while groundtruth.txt in the same state was refused."""
    rec = _rec(tmp_path)
    _shift(rec / side, 5.0)
    with pytest.raises(SourceError) as exc:
        TumReader(rec, load_color=load_color)
    assert str(exc.value) == (
        f"{rec / 'depth.txt'}: none of its 10 depth frames has {SIDE_FILES[side][0]} within 20 ms "
        f"(depth.txt 1000.000000-1000.900000 s, {side} 1005.000000-1005.900000 s): timestamps of another clock, "
        f"or {side} of another recording?"
    )


@pytest.mark.parametrize("side", SIDES)
def test_some_frames_without_a_side_sample_are_one_warning_counting_them(tmp_path, caplog, side):
    rec = _rec(tmp_path)
    _shift(rec / side, 5.0, first=7)  # frames 7, 8, 9 have none within 20 ms
    with caplog.at_level(logging.WARNING):
        reader = TumReader(rec, load_color=True)
    said = [r.getMessage() for r in caplog.records if "depth frames have no" in r.getMessage()]
    what = SIDE_FILES[side][0].split(" ", 1)[1]
    assert (
        len(said) == 1
        and f"3 of 10 depth frames have no {what} within 20 ms (first: depth/1000.700000.png" in (said[0])
    ), said
    assert len(reader) == (7 if side == "groundtruth.txt" else 10)  # frames without a pose are not read
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        TumReader(rec, load_color=False)
    said = [r.getMessage() for r in caplog.records if "depth frames have no" in r.getMessage()]
    assert len(said) == (0 if side == "rgb.txt" else 1), said  # colour not read: nothing to say


@pytest.mark.parametrize("side", SIDES)
def test_a_timed_side_file_that_holds_no_sample_is_refused(tmp_path, side):
    rec = _rec(tmp_path)
    (rec / side).write_text("# timestamp ...\n")
    with pytest.raises(SourceError, match=rf"^{rec / side}: holds no {SIDE_FILES[side][1]}$"):
        TumReader(rec)


@pytest.mark.parametrize("command", ["process", "inspect"])
def test_a_garbage_rgb_txt_is_refused_by_process_and_inspect_alike(tmp_path, capsys, command):
    """process read no rgb.txt (colour unused) and exited 0 while inspect refused the same folder."""
    rec = _rec(tmp_path)
    (rec / "rgb.txt").write_text("garbage garbage garbage\n")
    assert main([command, str(rec), "--out", str(tmp_path / "o")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"evland3d: error: {rec / 'rgb.txt'}:1: expected 'timestamp path', got 3 fields"], lines


# ------------------------------------------------------------------------ timestamps not in seconds


def _as_ns(path: Path, epoch: bool) -> None:
    """Every timestamp of ``path`` in integer nanoseconds (of the Unix epoch in 2024, or of the same 1000 s)."""
    base = 1_735_000_000 - 1000 if epoch else 0
    _rewrite(path, lambda k, f: [str(round((float(f[0]) + base) * 1e9)), *f[1:]])


@pytest.mark.parametrize("epoch", [True, False], ids=["epoch-ns", "1000s-in-ns"])
@pytest.mark.parametrize("name", ["depth.txt", *SIDES, "poses.txt"])
def test_a_timestamp_in_nanoseconds_is_refused_in_every_timed_list(tmp_path, name, epoch):
    """ns stamps 1 ms apart were "timestamps of another clock"; matching ones ran at "t=1000200000000.00 s"."""
    if name == "poses.txt":
        rec = _clouds(tmp_path / "clouds", [f"{i:02d}.ply" for i in range(4)], poses=True)
        first_line = 1
    else:
        rec, first_line = _rec(tmp_path), 4
    _as_ns(rec / name, epoch)
    text = (rec / name).read_text().splitlines()[first_line - 1].split()[0]
    with pytest.raises(SourceError) as exc:
        open_source(str(rec), load_color=True)
    msg = str(exc.value)
    assert msg.startswith(f"{rec / name}:{first_line}: timestamp {text} is no time in seconds"), msg
    assert "nanoseconds" in msg and f"({int(text) / 1e9:.9f} if it is ns)" in msg, msg


def test_every_list_in_nanoseconds_is_refused_at_the_first_file_read(tmp_path):
    rec = _rec(tmp_path)
    for name in ("depth.txt", *SIDES):
        _as_ns(rec / name, epoch=True)
    with pytest.raises(SourceError, match=r"depth\.txt:4: timestamp 1735000000000000000 is no time in seconds"):
        open_source(str(rec))


def test_unix_time_in_seconds_is_read_as_before(tmp_path):
    rec = _rec(tmp_path)
    for name in ("depth.txt", *SIDES):
        _shift(rec / name, 1_735_000_000.0 - 1000)
    reader = TumReader(rec, load_color=True)
    assert len(reader) == 10 and reader.timestamp(0) == 1_735_000_000.0
    assert reader.read(3).accel_cam is not None and reader.read(3).T_world_cam is not None


# ------------------------------------------------------------------- implausible numbers, said once


@pytest.mark.parametrize("role", ["groundtruth.txt", "poses.txt"])
def test_quaternions_far_from_unit_length_are_one_warning_naming_the_file_and_line(tmp_path, caplog, role):
    rec = _clouds(tmp_path / "c", [f"{i:02d}.ply" for i in range(10)], poses=True) if role == "poses.txt" else None
    rec = rec or _rec(tmp_path)
    path = rec / role
    unit = read_tum_trajectory(path)[1]
    first = 1 if role == "poses.txt" else 4
    for scale, said in ((1.02, False), (2.0, True), (0.5, True)):
        _rewrite(path, lambda k, f, s=scale: [*f[:4], *(f"{s * float(v):.9f}" for v in f[4:])] if k >= 2 else f)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            poses = read_tum_trajectory(path)[1]
        np.testing.assert_allclose(poses, unit, atol=1e-6)  # normalised: still usable
        msgs = [r.getMessage() for r in caplog.records]
        if said:
            assert len(msgs) == 1 and msgs[0].startswith(f"{path}:{first + 2}: quaternion of norm {scale:g}, not 1"), (
                msgs
            )
            assert "(8 of 10 lines outside 0.9-1.1); normalised" in msgs[0], msgs
        else:
            assert msgs == []
        _rewrite(path, lambda k, f, s=scale: [*f[:4], *(f"{float(v) / s:.9f}" for v in f[4:])] if k >= 2 else f)


def test_poses_in_millimetres_are_said_before_anything_else_about_them(tmp_path, caplog):
    rec = _rec(tmp_path)
    _rewrite(rec / "groundtruth.txt", lambda k, f: [f[0], *(f"{1000 * float(v):.3f}" for v in f[1:4]), *f[4:]])
    with caplog.at_level(logging.WARNING), pytest.raises(SourceError, match="max_pose_speed_mps"):
        TumReader(rec)  # a 1 m/s flight in mm: 11.6 km/s
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[0].startswith(f"{rec / 'groundtruth.txt'}:4: position (0, 0, 4000) is more than 1000 m"), msgs
    assert "poses are read in metres; in millimetres?" in msgs[0], msgs


def test_clouds_in_millimetres_are_one_warning_with_their_extent(tmp_path, caplog):
    folder = _clouds(tmp_path / "c", ["a.ply", "b.ply"], scale=3000.0)
    reader = CloudReader(folder)
    with caplog.at_level(logging.WARNING):
        reader.read(0), reader.read(1)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == [
        f"{folder / 'a.ply'}: the cloud spans 3000 m (x 0..3000, y 0..3000, z 2..2): clouds are read in metres; "
        "in millimetres?"
    ], msgs
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        CloudReader(_clouds(tmp_path / "m", ["a.ply"], scale=300.0)).read(0)  # a lidar's 300 m: said nothing
    assert caplog.records == []


@pytest.mark.parametrize(("fy", "said"), [(390.0, False), (400.0, False), (780.0, True), (195.0, True)])
def test_fx_and_fy_far_apart_are_one_warning(tmp_path, caplog, fy, said):
    cam = json.loads((SAMPLE / "camera.json").read_text())
    cam["intrinsic_matrix"][4] = fy
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(cam))
    with caplog.at_level(logging.WARNING):
        intr, _ = read_camera_json(path)
    assert intr.fy == fy  # read as given
    msgs = [r.getMessage() for r in caplog.records]
    if said:
        assert len(msgs) == 1 and msgs[0].startswith(f"{path}: fx 390 and fy {fy:g} differ by a factor 2 "), msgs
    else:
        assert msgs == []


# ------------------------------------------------------------------------------ clouds' name order


@pytest.mark.parametrize(
    ("names", "first"),
    [
        ([f"f{i}.ply" for i in range(1, 13)], ("f10.ply", 2, "f2.ply", "f02.ply")),
        ([f"{i}.pcd" for i in range(9, 12)], ("10.pcd", 1, "9.pcd", "09.pcd")),
        (["1000.ply", "1000.5.ply", "1001.ply"], ("1000.5.ply", 1, "1000.ply", None)),
        ([f"f{i:02d}.ply" for i in range(1, 13)], None),
        (["1000.1.ply", "1000.15.ply", "1000.2.ply", "1000.25.ply"], None),  # decimal times: right as strings
        (["a.ply", "b.ply", "c.ply"], None),
    ],
    ids=["unpadded", "unpadded-bare", "decimal-and-integer", "padded", "decimal-times", "no-numbers"],
)
@pytest.mark.parametrize("poses", [False, True])
def test_clouds_whose_name_order_is_not_their_numbers_order_are_one_warning(tmp_path, caplog, names, first, poses):
    """f1 ... f12.ply with a poses.txt in time order: f10.ply took line 2's pose without a word."""
    folder = _clouds(tmp_path / "c", names, poses=poses)
    with caplog.at_level(logging.WARNING):
        reader = CloudReader(folder)
    assert [f.name for f in reader.files] == sorted(names)  # still the documented string order
    msgs = [r.getMessage() for r in caplog.records]
    if first is None:
        assert msgs == []
        return
    name, k, before, padded = first
    pose = f", and takes pose {k} of poses.txt" if poses else ""
    hint = f"zero-pad the numbers ({padded} ...)" if padded else "rename them"
    assert msgs == [
        f"{folder}: the clouds are taken in string order of their names, which is not the order of the numbers in "
        f"them: {name} is cloud {k}, before {before}{pose}; if {before} was taken first, {hint}"
    ], msgs


def test_a_folder_named_like_a_cloud_is_left_out_with_one_warning(tmp_path, caplog):
    """Fourth pass (verification): a sub-folder named 13.ply in a cloud folder with poses.txt was counted as a
    cloud ("12 poses for 13 cloud files")."""
    folder = _clouds(tmp_path / "c", ["01.ply", "02.ply"], poses=True)
    (folder / "13.ply").mkdir()
    with caplog.at_level("WARNING"):
        reader = open_source(str(folder))
    with reader:
        assert len(reader) == 2
    said = [r.getMessage() for r in caplog.records if "is a folder, not a cloud" in r.getMessage()]
    assert said == [f"{folder}: 13.ply is a folder, not a cloud: left out"]
