"""A run folder holding another kind of run or recording is refused, not mixed (hostile pass h4i 2, 3).

Kinds: a process/inspect/simulate run (``RESULT_NAMES``), a ``simulate --record`` TUM recording
(``RECORDING_NAMES``), an ``evaluate`` folder (``EVALUATION_NAMES``), a ``sitl`` folder (``SITL_NAMES``), and a
ROS 2 bag's folder (no evland3d lock). A run of one kind into a folder of another kind would neither clear nor
replace the other kind's files (decision.json beside a new recording, results inside a recording, a bag still
read as the bag): refused in one line naming the folder, what it holds and the option, nothing touched.
The same kind is reused as before (cleared).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from evland3d.errors import OutputError
from evland3d.outputs import (
    EVALUATION_NAMES,
    FOLDER_NAMES,
    LOCK_NAME,
    RECORDING_NAMES,
    RESULT_NAMES,
    SITL_NAMES,
    RunFolder,
    refuse_outputs_over_inputs,
)

WRITERS = {
    "results": (RESULT_NAMES, "--out"),
    "recording": (RECORDING_NAMES, "--record"),
    "evaluation": (EVALUATION_NAMES, "--out"),
    "sitl": (SITL_NAMES, "--out"),
}
KINDS = [*WRITERS, "ros2 bag", "world clouds", "camera clouds"]

#: a PLY of three points, as a user's cloud folder holds (hostile pass h7 7)
_PLY = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
_PLY += "0 0 0\n1 0 0\n0 1 0\n"


def _clouds(path: Path, posed: bool) -> Path:
    """A folder of point clouds no evland3d run made: world-frame, or camera-frame with poses.txt."""
    path.mkdir()
    for name in ("000.ply", "001.ply", "002.PCD" if posed else "002.ply"):
        (path / name).write_text(_PLY)
    if posed:
        (path / "poses.txt").write_text("".join(f"{1000 + i / 10:.6f} 0 0 4 1 0 0 0\n" for i in range(3)))
    return path


def _folder_of(kind: str, path: Path) -> Path:
    if kind == "ros2 bag":  # what rosbags writes: no evland3d lock
        path.mkdir()
        (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        (path / "b_0.mcap").write_bytes(b"\x89MCAP0\r\n")
        return path
    if kind.endswith("clouds"):
        return _clouds(path, posed=kind == "camera clouds")
    names, option = WRITERS[kind]
    with RunFolder(path, names=names, option=option):
        pass
    for name in names:
        if name in FOLDER_NAMES:
            (path / name).mkdir()
            (path / name / "a.png").write_bytes(b"an earlier run's image")
        else:
            (path / name).write_text("an earlier run's\n")
    return path


def _listing(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("writer", list(WRITERS))
def test_a_folder_of_another_kind_is_refused_and_the_same_kind_is_cleared(tmp_path, writer, kind):
    names, option = WRITERS[writer]
    folder = _folder_of(kind, tmp_path / "f")
    if writer == kind:
        refuse_outputs_over_inputs([], folders=[(option, str(folder), names, False)])
        with RunFolder(folder, names=names, option=option):
            pass
        assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]  # the earlier run's files cleared
        return
    before = _listing(folder)
    with pytest.raises(OutputError) as cli_check:
        refuse_outputs_over_inputs([], folders=[(option, str(folder), names, False)])
    with pytest.raises(OutputError) as run_folder:
        RunFolder(folder, names=names, option=option)
    for exc in (cli_check.value, run_folder.value):
        line = str(exc)
        assert "\n" not in line
        assert line.startswith(f"{option} {folder}: holds "), line
        assert line.endswith(f"give another {option}"), line
        if kind == "ros2 bag":
            assert "a ROS 2 bag (" in line and "metadata.yaml" in line, line
            assert "not written by evland3d" not in line
        elif kind == "recording":
            assert "holds a recording (" in line, line
        elif kind.endswith("clouds"):
            assert "holds a recording of point clouds (000.ply, 001.ply, " in line, line
            assert ("results never go into a recording" in line) == (writer != "recording"), line
    assert _listing(folder) == before  # nothing touched


def test_a_simulated_bag_with_its_ground_truth_is_said_to_be_a_bag(tmp_path):
    """`simulate --record-format mcap` leaves ground_truth.npz beside its bag (no lock): said to be a bag."""
    folder = _folder_of("ros2 bag", tmp_path / "bm2")
    (folder / "ground_truth.npz").write_bytes(b"PK")
    with pytest.raises(OutputError, match=r"^--record .*bm2: holds a ROS 2 bag \(.*metadata\.yaml"):
        refuse_outputs_over_inputs([], folders=[("--record", str(folder), RECORDING_NAMES, True)])


def test_a_live_record_inside_the_run_folder_does_not_block_its_reuse(tmp_path):
    """`process --out o --live-record o/live.mcap`: an .mcap a run of ours made beside its results is no bag."""
    folder = _folder_of("results", tmp_path / "o")
    (folder / "live.mcap").write_bytes(b"\x89MCAP0\r\n")
    refuse_outputs_over_inputs([], folders=[("--out", str(folder), RESULT_NAMES, False)])


def test_the_reported_outputs_into_a_cloud_folder_are_one_line_at_the_cli(tmp_path, capsys, monkeypatch):
    """The repros (hostile pass h7 7): `process base --out wc3` wrote its results among the clouds,
    `simulate --record wc4` made the cloud folder a TUM recording (read as such from then on), and
    `process wc2/000.ply --out wc2` put the results in the folder of the source file."""
    from evland3d.cli import main

    sample = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"
    monkeypatch.chdir(tmp_path)
    for argv, folder, option in (
        (["process", str(sample), "--out", "wc3", "--no-progress"], "wc3", "--out"),
        (["simulate", "--record", "wc4", "--out", "s", "--set", "sim.duration_limit_s=0.5"], "wc4", "--record"),
        (["process", "wc2/000.ply", "--out", "wc2", "--no-progress"], "wc2", "--out"),
        (["inspect", "cc/001.ply", "--out", "cc"], "cc", "--out"),
    ):
        _clouds(tmp_path / folder, posed=folder == "cc")
        before = _listing(tmp_path / folder)
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"evland3d: error: {option} {folder}: holds a recording of point clouds (000.ply, "), err
        assert "\n" not in err and err.endswith(f"give another {option}"), err
        assert _listing(tmp_path / folder) == before
    assert not (tmp_path / "s").exists()
