"""Sixth hostile pass (issue 14), round h9: how a run starts and ends.

``evland3d ros2`` given ROS arguments or a ROS environment that rcl, the RMW or Fast DDS refuse (h9 finding 5):
one ``evland3d: error:`` line naming what is wrong and exit 2, as for every other bad option, instead of a
traceback (exit 1), Fast DDS's own coloured line (exit 1) or rcl's ``exit(102)``.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent


def _rclpy():
    """rclpy, or a skip where the [ros2] extra is not installed (in CI, which installs it, a failure)."""
    try:
        import rclpy
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("the [ros2] extra (ros-rclpy wheels) is not installed")
    return rclpy


@pytest.mark.parametrize(
    ("ros_args", "said"),
    [
        (["--bogus"], "--ros-args: not a ROS argument: --bogus"),
        (["-e"], "--ros-args: Couldn't parse trailing -e flag. No enclave path provided."),
        (["-p", "x:=["], "--ros-args: Couldn't parse parameter override rule: '-p x:=['"),
        (["--log-level", "bogus"], "--ros-args: Couldn't parse log level: '--log-level bogus'"),
        (["--params-file", "MISSING"], "--ros-args --params-file MISSING: not found"),
    ],
)
def test_ros_arguments_rcl_refuses_are_one_line_and_exit_2(monkeypatch, tmp_path, capsys, ros_args, said):
    """``rclpy.init`` raised rclpy's own exceptions (UnknownROSArgsError, RCLError "failed to initialize rcl:
    Couldn't parse ...") through the CLI: a 35-line traceback, exit 1. They are caught where rclpy.init and
    the node's creation run (``ros2.node.ros_refusal``), rcl's source locations cut; rcl's own "[ERROR] [rcl]:
    Failed to parse global arguments" line is held back (``rcl_lines_held``): the error line says it all."""
    _rclpy()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    missing = str(tmp_path / "nonexistent.yaml")
    args = [missing if a == "MISSING" else a for a in ros_args]
    code = main(["ros2", "--dry-run", "--log", str(tmp_path / "r2.jsonl"), "--ros-args", *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("evland3d: error: " + said.replace("MISSING", missing)), err
    assert ", at /" not in err  # rcl's "at /project/src/rcl/arguments.c:550" is no help to a user


@pytest.mark.parametrize(
    ("env", "said"),
    [
        ({"ROS_DOMAIN_ID": "abc"}, "ROS_DOMAIN_ID='abc': must be a whole number from 0 to 232"),
        ({"ROS_DOMAIN_ID": "99999"}, "ROS_DOMAIN_ID='99999': must be a whole number from 0 to 232"),
        (
            {"RMW_IMPLEMENTATION": "rmw_bogus"},
            "RMW_IMPLEMENTATION='rmw_bogus': ROS 2 cannot use it (Expected RMW implementation identifier of "
            "'rmw_bogus' but instead found",
        ),
    ],
)
def test_a_ros_environment_rcl_or_fast_dds_would_die_on_is_one_line_and_exit_2(tmp_path, env, said):
    """In a process of its own, as a user runs it: ``ROS_DOMAIN_ID=abc`` was a traceback (exit 1), 99999 only
    Fast DDS's coloured "Calculated port number is too high" and exit 1 (Fast DDS calls exit()), and
    ``RMW_IMPLEMENTATION=rmw_bogus`` rcl's exit(102) as its library loads. Each is checked before rclpy is
    imported (``ros2.node.check_ros_environment``): one line naming the variable, exit 2, nothing else."""
    _rclpy()
    full = dict(os.environ, PYTHONPATH=str(ROOT), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", **env)
    full.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))
    cmd = [sys.executable, "-m", "evland3d", "ros2", "--dry-run", "--log", str(tmp_path / "r2.jsonl")]
    run = subprocess.run(cmd, env=full, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 2, (run.returncode, run.stdout, run.stderr)
    assert run.stderr.startswith("evland3d: error: " + said), run.stderr
    assert run.stderr.count("\n") == 1 and run.stdout == "", (run.stdout, run.stderr)


def test_the_domain_id_bound_is_fast_dds_port_range():
    """232 is the last domain Fast DDS has ports for (7400 + 250 * 232 + offsets <= 65535); an empty value is
    rcl's default domain; rcl reads ``010`` as octal 8, so a leading zero is refused rather than guessed."""
    from evland3d.errors import EvlandError
    from evland3d.ros2.node import MAX_ROS_DOMAIN_ID, check_ros_environment

    assert MAX_ROS_DOMAIN_ID == 232 and 7400 + 250 * 232 + 11 <= 65535 < 7400 + 250 * 233
    for good in ("", "0", "7", "232", " 42 "):
        check_ros_environment({"ROS_DOMAIN_ID": good})
    for bad in ("233", "-1", "010", "0x10", "1.5", "5abc"):
        with pytest.raises(EvlandError, match="ROS_DOMAIN_ID"):
            check_ros_environment({"ROS_DOMAIN_ID": bad})


def test_a_ros_2_start_that_worked_still_shows_what_rcl_said(monkeypatch, tmp_path, capfd):
    """The held rcl lines are written out when rcl started: its warning of an unknown
    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` value is not lost."""
    _rclpy()
    from evland3d.ros2 import node as ros2_node

    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "bogus")
    monkeypatch.setattr(
        ros2_node.EvlandNode, "run", lambda self, *a, **k: {"frames": 0, "state": "SEARCH", "sent": 0, "refused": 0}
    )
    assert main(["ros2", "--dry-run", "--log", str(tmp_path / "r2.jsonl")]) == 0
    err = capfd.readouterr().err
    assert "Invalid value 'bogus' specified for 'ROS_AUTOMATIC_DISCOVERY_RANGE'" in err, err


SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
REFUSED = (
    "no site committed: the cross-check refused 8 commits (the last: 0 observed 0.04 m cells: too few to check "
    "the site); crosscheck.* sets its thresholds"
)


def _warnings(caplog) -> list[str]:
    return [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.levelno >= logging.WARNING]


def test_process_that_the_cross_check_left_without_a_site_says_so_once(tmp_path, capsys, caplog):
    """h9 finding 7: with a cross-check no site can pass (here ``crosscheck.min_points_per_cell`` above what a
    cell of this camera holds: a bound of the data, not of the config) the run ended "no site committed in 10
    frames" with nothing on stderr, the 8 refusals only in decision.json. Now one WARNING at the run's end
    (``SitePipeline.warn_refusals``) with their count and the last reason."""
    caplog.set_level(logging.WARNING)
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress"]
    assert main([*argv, "--set", "crosscheck.min_points_per_cell=100000"]) == 0
    assert capsys.readouterr().out.startswith("no site committed in 10 frames")
    assert _warnings(caplog) == ["evland3d.pipeline: " + REFUSED]
    caplog.clear()
    assert main(argv) == 0  # a run that commits says nothing of the cross-check
    assert capsys.readouterr().out.startswith("site selected at frame 2")
    assert _warnings(caplog) == []


def test_onboard_that_the_cross_check_left_without_a_site_says_so_once(tmp_path, capsys, caplog):
    """The same end in ``onboard`` (and ``ros2``, ``simulate``: ``CompanionStep.summary`` is where they all end)."""
    caplog.set_level(logging.WARNING)
    argv = ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(tmp_path / "onb.jsonl")]
    assert main([*argv, "--set", "crosscheck.min_points_per_cell=100000"]) == 0
    assert capsys.readouterr().out.startswith("onboard: 10 frames, final state SEARCH")
    # the spiral search was commanded: the recording's end holds, as in a real run (seventh pass, finding 3)
    assert _warnings(caplog) == [
        "evland3d.onboard: the source ended while commanding: holding and stopping",
        "evland3d.pipeline: " + REFUSED,
    ]
