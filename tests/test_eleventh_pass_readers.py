"""The eleventh hostile pass (h19): silent answers of the readers"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scenario_helpers import SAMPLE_TUM, one_error_line, sample_copy

from evland3d.cli import main
from evland3d.io.registry import open_source


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _opened(source: Path, caplog, **kw) -> list[str]:
    """The warnings opening ``source`` says (the reader closed again)."""
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        open_source(str(source), **kw).close()
    return _warnings(caplog)


def _data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line and not line.startswith("#")]


def test_the_sample_opens_without_a_warning(tmp_path, caplog):
    """The checks below hold the sample's own files silent: its poses and accelerometer agree to 0.3 deg, no
    image is listed twice, its colour is the depth's size, no side file goes unread."""
    assert _opened(SAMPLE_TUM, caplog) == []
    assert _opened(SAMPLE_TUM, caplog, load_color=True) == []


# --- h19 (1): poses that contradict the accelerometer -------------------------------------------------------


def _tilted(rec: Path, tilt_deg: float) -> Path:
    """``rec`` with every pose of its groundtruth.txt turned to look down ``tilt_deg`` off the vertical."""
    half = np.radians(90.0 - tilt_deg / 2)  # 180 deg about an axis tilt/2 off x: looking down, tilted
    q = f"{np.sin(half):.7f} 0 {-np.cos(half):.7f} 0"
    lines = [" ".join(line.split()[:4]) + " " + q for line in _data_lines(rec / "groundtruth.txt")]
    (rec / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return rec


@pytest.mark.parametrize("tilt_deg", [6.0, 12.0])
def test_poses_tilted_from_the_accelerometers_gravity_are_one_warning(tmp_path, caplog, tilt_deg):
    """With both files gravity comes from the poses; poses tilted 6 deg from the accelerometer committed a site
    0.5 m off and 0.24 m above the floor (12 deg: no site) without a word. The poses are still used."""
    rec = _tilted(sample_copy(tmp_path), tilt_deg)
    said = _opened(rec, caplog)
    assert said == [
        f"{rec / 'groundtruth.txt'}: its poses tilt the camera {tilt_deg - 0.1:.1f} deg from the accelerometer's "
        f"gravity in {rec / 'accelerometer.txt'} (median of 10 frames, {tilt_deg - 0.3:.1f}-"
        f"{tilt_deg:.1f} deg; more than 3 deg): the poses are used; is their world frame gravity-aligned (+z up), "
        "or did the camera lean into a steady acceleration (wind)?"
    ], said
    reader = open_source(str(rec))
    assert reader.read(0).T_world_cam is not None  # still used
    reader.close()


# --- h19 (2): a TUM list naming one image more than once ----------------------------------------------------


def test_an_image_listed_again_in_depth_txt_is_one_warning_at_open(tmp_path, caplog):
    """A recording that loops, its lines copied 4 s later (the poses and accelerometer too): past the freshness
    history (32 frames) every listing was fused again as new evidence, without a word. One warning at open
    names the first repeated line and counts the images listed again; the frames are still read."""
    rec = sample_copy(tmp_path)
    for name in ("depth.txt", "groundtruth.txt", "accelerometer.txt"):
        lines = _data_lines(rec / name)
        again = [f"{float(s.split()[0]) + 4.0:.6f} {s.split(' ', 1)[1]}" for s in lines]
        with open(rec / name, "a") as f:
            f.write("\n".join(again) + "\n")
    first = _data_lines(rec / "depth.txt")[0].split()[1]
    said = _opened(rec, caplog)
    assert said == [
        f"{rec / 'depth.txt'}: line 14 names {first} again (first at line 4): 10 images are listed more than "
        "once; each listing is read as a new frame (skipped as a repeated image within 32 fresh frames of the "
        "last, fused again as new evidence after that)"
    ], said
    reader = open_source(str(rec))
    assert len(reader) == 20
    reader.close()


# --- h19 (4), (12): side files a folder's reader does not read ---------------------------------------------


def _cloud_folder(folder: Path, n: int = 3) -> Path:
    """``n`` small PLY clouds of a floor 2 m below, in ``folder``."""
    import open3d as o3d

    folder.mkdir()
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 30), np.linspace(-1, 1, 30)), -1).reshape(-1, 2)
    for i in range(n):
        pts = np.c_[g, np.full(len(g), -2.0 + 0.01 * i)]
        assert o3d.io.write_point_cloud(
            str(folder / f"{i:02d}.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        )
    return folder


def _pose_lines(n: int) -> str:
    return "".join(f"{0.1 * i:.1f} 0 0 2 1 0 0 0\n" for i in range(n))


@pytest.mark.parametrize("name", ["groundtruth.txt", "poses.TXT", "trajectory.txt"])
def test_a_cloud_folders_trajectory_under_another_name_is_said_not_read(tmp_path, caplog, name):
    """A cloud folder's poses are read from poses.txt: a trajectory under TUM's name or another was ignored and
    the clouds read as world-frame, without a word."""
    folder = _cloud_folder(tmp_path / "clouds")
    (folder / name).write_text(_pose_lines(3))
    said = _opened(folder, caplog)
    assert said == [
        f"{folder}: a cloud folder's poses are read from poses.txt; {name} is not read: its clouds are read in the "
        "world frame, +z up"
    ], said


def test_a_cloud_folders_accelerometer_and_unposed_camera_json_are_said_not_read(tmp_path, caplog):
    folder = _cloud_folder(tmp_path / "clouds")
    shutil.copy(SAMPLE_TUM / "accelerometer.txt", folder)
    shutil.copy(SAMPLE_TUM / "camera.json", folder)
    said = _opened(folder, caplog)
    assert said == [
        f"{folder}: accelerometer.txt is not read (a cloud folder reads no accelerometer: its clouds are in the "
        "world frame, or placed by poses.txt); camera.json is not read (a cloud folder reads camera.json only "
        "with poses.txt)"
    ], said
    (folder / "poses.txt").write_text(_pose_lines(3))  # with poses.txt its camera.json is read
    said = _opened(folder, caplog)
    assert said == [
        f"{folder}: accelerometer.txt is not read (a cloud folder reads no accelerometer: its clouds are in the "
        "world frame, or placed by poses.txt)"
    ], said


def test_a_tum_folders_poses_txt_is_said_not_read(tmp_path, caplog):
    """A TUM folder's poses are read from groundtruth.txt (docs/design.md): its poses.txt was ignored (the site
    at z = -3.98) while the advice asked for a poses.txt."""
    rec = sample_copy(tmp_path)
    (rec / "groundtruth.txt").rename(rec / "poses.txt")
    said = _opened(rec, caplog)
    assert said == [
        f"{rec}: a TUM folder's poses are read from groundtruth.txt; poses.txt is not read: its frames have no poses"
    ], said


# --- h19 (5): a colour image of another size, whatever the command ------------------------------------------


@pytest.mark.parametrize("command", ["process", "process --report", "inspect"])
def test_colour_images_of_another_size_are_refused_by_every_command(tmp_path, capsys, command):
    """320x240 colour images for 640x480 depth: ``process`` exit 0 without a word, ``process --report`` and
    ``inspect`` exit 2. Now read at open from the headers of the first and last frames' colour images: one
    line, every command (the line ``process --report`` said)."""
    rec = sample_copy(tmp_path)
    for f in sorted((rec / "rgb").iterdir()):
        cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (320, 240)))
    first = rec / _data_lines(rec / "rgb.txt")[0].split()[1]
    argv = command.split() + [str(rec), "--out", str(tmp_path / "out")]
    argv += ["--no-progress"] if command.startswith("process") else []
    assert main(argv) == 2
    assert one_error_line(capsys) == (
        f"evland3d: error: {first}: frame 0: its colour image is 320x240x3, the depth 640x480: the colour must be "
        "640x480x3, registered to the depth (aligned to its pixels), to track the site in it"
    )


def test_a_bags_poses_tilted_from_its_imus_gravity_are_one_warning(tmp_path, caplog):
    """The same check for a ROS bag with a pose source and an IMU: its poses tilt the camera 6 deg (the bag of
    the sample's 4 first frames, untilted, is silent)."""
    from evland3d.io.rosbag_writer import write_rosbag_from_reader

    bags = []
    for tilt_deg in (6.0, 0.0):
        rec = sample_copy(tmp_path / f"{tilt_deg:g}")
        lines = (rec / "depth.txt").read_text().splitlines()
        (rec / "depth.txt").write_text("\n".join(lines[:7]) + "\n")  # 3 comment lines, 4 frames
        with open_source(str(_tilted(rec, tilt_deg) if tilt_deg else rec)) as reader:
            bags.append(write_rosbag_from_reader(reader, tmp_path / f"bag{tilt_deg:g}", fmt="mcap", pose="pose"))
    said = _opened(bags[0], caplog)
    assert len(said) == 1 and said[0].startswith(f"{bags[0]} /"), said
    assert " its poses tilt the camera 5.9 deg from the accelerometer's gravity in /" in said[0], said
    assert "(median of 4 frames" in said[0], said
    assert said[0].endswith(
        "the poses are used; is their world frame gravity-aligned (+z up), or did the camera lean into a steady "
        "acceleration (wind)?"
    ), said
    assert _opened(bags[1], caplog) == []
