"""Issue 14, tenth pass: the ninth pass's leftovers and what a further hostile pass found.

Each test names the case it pins; RELIABILITY.md ("tenth pass") has the class beside it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from evland3d.cli import main

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


# --- h14: a live recording is written beside the earlier one and replaces it only at a good end --------------


def _live_view(record):
    pytest.importorskip("foxglove")
    from evland3d.config import load_config
    from evland3d.live import LiveView

    return LiveView(load_config(None), None, record)


def test_an_earlier_live_recording_stays_whole_while_a_run_writes_and_when_it_records_no_frame(tmp_path):
    """h14: `--live-record view.mcap` truncated an earlier recording when the run started, and a run that
    then recorded no frame (refused, stopped at once) removed it: the earlier flight's record was lost with
    nothing in its place. The run writes `view.mcap.partial`; the earlier file is untouched until then."""
    view = tmp_path / "view.mcap"
    earlier = MCAP_MAGIC + b"an earlier flight" + MCAP_MAGIC
    view.write_bytes(earlier)
    live = _live_view(view)
    assert view.read_bytes() == earlier  # during the run
    assert (tmp_path / "view.mcap.partial").is_file()  # what the SDK writes (buffered: maybe empty yet)
    live.close()
    assert view.read_bytes() == earlier and sorted(os.listdir(tmp_path)) == ["view.mcap"]


def test_a_run_that_records_frames_replaces_the_earlier_recording_and_leaves_no_partial(tmp_path, capsys):
    view = tmp_path / "view.mcap"
    view.write_bytes(MCAP_MAGIC + b"an earlier flight" + MCAP_MAGIC)
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(view)]) == 0, capsys.readouterr().err
    data = view.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC) and b"an earlier flight" not in data
    assert sorted(os.listdir(tmp_path)) == ["o", "view.mcap"]


def test_a_recording_an_earlier_run_left_cut_short_is_kept_aside_and_the_run_goes_on(tmp_path, caplog):
    """A run killed mid-flight leaves `view.mcap.partial` (what it recorded, no footer). h16 P1: refusing the next
    run (as this pass first did) kept a companion restarted after a crash from flying until someone moved the
    file; it is kept as `view.mcap.partial.1` instead, said once, and the run records."""
    import logging

    view = tmp_path / "view.mcap"
    cut = tmp_path / "view.mcap.partial"
    cut.write_bytes(MCAP_MAGIC + b"a flight that was killed")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    pytest.importorskip("foxglove")
    with caplog.at_level(logging.WARNING):
        assert main([*argv, "--live-record", str(view)]) == 0
    kept = tmp_path / "view.mcap.partial.1"
    assert kept.read_bytes() == MCAP_MAGIC + b"a flight that was killed"
    assert view.read_bytes().endswith(MCAP_MAGIC) and not cut.exists()
    said = [r.getMessage() for r in caplog.records if "cut short, is kept as" in r.getMessage()]
    assert said == [f"{cut}: an earlier run's live recording, cut short, is kept as {kept}"]


@pytest.mark.parametrize("other", ["--log", "--out", "--config"])
def test_the_partial_of_a_live_recording_is_an_output_of_the_run(tmp_path, capsys, other):
    """h16 P3: `--log A.mcap.partial --live-record A.mcap` was "another evland3d run is writing this file";
    `--config ecf.partial --live-record ecf` wrote into the config file and renamed it away (the input lost)."""
    pytest.importorskip("foxglove")
    partial = tmp_path / "v.mcap.partial"
    if other == "--config":
        partial.write_text("")
    command = "onboard" if other == "--log" else "process"
    argv = [command, "--source" if command == "onboard" else "", str(SAMPLE), "--max-frames", "1"]
    argv = [a for a in argv if a] + (["--dry-run"] if command == "onboard" else ["--no-progress"])
    if other != "--out":
        argv += ["--out", str(tmp_path / "o")] if command == "process" else []
    argv += [other, str(partial), "--live-record", str(tmp_path / "v.mcap")]
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"evland3d: error: --live-record (its .partial) {partial}: "), line
    assert not (tmp_path / "v.mcap").exists() and (other != "--config" or partial.read_text() == "")


def test_a_partial_that_is_a_link_is_refused(tmp_path, capsys):
    """h16 P4: a `FILE.partial` link to /dev/null took the recording there, one to the user's file wrote into it."""
    pytest.importorskip("foxglove")
    users = tmp_path / "users.txt"
    users.write_text("")
    (tmp_path / "v.mcap.partial").symlink_to(users)
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(tmp_path / "v.mcap")]) == 2
    assert "and it is a symbolic link; move it or give another --live-record" in _one_line(capsys.readouterr().err)
    assert users.read_text() == ""


def test_a_live_record_name_too_long_for_its_partial_is_written_directly(tmp_path, capsys):
    """h16 P2: a 254-character name was refused ("File name too long") for its partial's 262 characters."""
    pytest.importorskip("foxglove")
    view = tmp_path / ("a" * 250 + ".mcap")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(view)]) == 0, capsys.readouterr().err
    assert view.read_bytes().endswith(MCAP_MAGIC)


def test_a_ros2_bags_mcap_is_never_written_over_by_a_live_recording(tmp_path, capsys):
    """h16 P5: `--live-record flight.mcap` over a ROS 2 bag's MCAP (which `process` reads) replaced it: any file
    starting with the MCAP magic was taken for a live recording. The Header's profile tells them apart."""
    import numpy as np

    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    pytest.importorskip("foxglove")
    rec = RosBagRecorder(tmp_path / "b", CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt="mcap")
    rec.add(1000.0, np.full((12, 16), 2.0, np.float32))
    rec.close()
    flight = tmp_path / "flight.mcap"
    flight.write_bytes((tmp_path / "b" / "b.mcap").read_bytes())
    before = flight.read_bytes()
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(flight)]) == 2
    assert _one_line(capsys.readouterr().err) == (
        f"evland3d: error: {flight}: an MCAP recording of profile 'ros2' (a ROS 2 bag: no live recording), and "
        "--live-record writes the file anew; move it or give another --live-record"
    )
    assert flight.read_bytes() == before


def test_a_live_recording_through_a_link_writes_the_file_it_names_and_keeps_the_link(tmp_path, capsys):
    target = tmp_path / "flights" / "today.mcap"
    target.parent.mkdir()
    target.write_bytes(MCAP_MAGIC + b"an earlier flight" + MCAP_MAGIC)
    link = tmp_path / "latest.mcap"
    link.symlink_to(target)
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(link)]) == 0, capsys.readouterr().err
    assert link.is_symlink() and Path(os.readlink(link)) == target
    assert b"an earlier flight" not in target.read_bytes() and target.read_bytes().endswith(MCAP_MAGIC)
    assert sorted(os.listdir(target.parent)) == ["today.mcap"]


def test_the_users_notes_at_the_live_record_path_are_refused_before_anything_is_created(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    pytest.importorskip("foxglove")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(notes)]) == 2
    assert "not an MCAP file" in _one_line(capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["notes.txt"] and notes.read_text() == "my notes\n"


# --- h14: the 1,000-repeat stop is said where a person looks: inspect's lines and the report ---------------


def test_inspect_of_a_frame_past_the_frozen_stop_says_the_recording_was_frozen(tmp_path, monkeypatch, capsys):
    """h14: `inspect --frame K` past the frozen stop said "frame K was skipped or thinned", and the report
    showed only a raw `frozen_from_frame` key."""
    from scenario_helpers import sample_copy

    import evland3d.process as process

    monkeypatch.setattr(process, "FROZEN_RUN_FRAMES", 20)
    rec = sample_copy(tmp_path)
    first = next(ln for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#"))
    t0, name = first.split()
    (rec / "depth.txt").write_text("".join(f"{float(t0) + 0.1 * i:.6f} {name}\n" for i in range(200)))
    for other in ("groundtruth.txt", "rgb.txt", "accelerometer.txt"):  # a static camera
        (rec / other).unlink(missing_ok=True)
    assert main(["inspect", str(rec), "--frame", "150", "--out", str(tmp_path / "i")]) == 0
    out = capsys.readouterr().out.splitlines()
    frozen = (
        "the recording is frozen from frame 1 (20 frames in a row repeat earlier ones): reading stopped after frame 20"
    )
    assert frozen in out
    assert (
        "frame 150 is in the frozen end of the recording (frozen from frame 1): showing frame 0, the last one "
        "processed before it" in out
    )
    assert main(["process", str(rec), "--out", str(tmp_path / "p"), "--no-progress", "--report"]) == 0
    capsys.readouterr()
    assert frozen in (tmp_path / "p" / "report.html").read_text()


# --- a colour stream slower than the depth stream: the lock waits for a colour image of its own frame ------


def test_the_simulated_colour_stream_repeats_its_last_image_between_fresh_ones_at_every_frame():
    """`sim.camera.color_every_frames` N: a fresh colour image every N depth frames, the last one again in
    between, handed over at every frame (searching too), as a camera's colour stream is."""
    import numpy as np

    from evland3d.config import load_config
    from evland3d.sim import scenes
    from evland3d.sim.sitl import SimulatedVehicle

    small = ["sim.camera.width=160", "sim.camera.height=120", "sim.camera.fx=80", "sim.camera.fy=80"]
    small += ["sim.camera.cx=80", "sim.camera.cy=60", "sim.camera.color_every_frames=3"]
    cfg = load_config(overrides=small, simulating=True)
    world = SimulatedVehicle(scenes.build_scene("flat_floor_with_boxes", seed=0), cfg, (0.0, 0.0, 4.0), 0)
    try:
        colours = []
        for _ in range(7):
            colours.append(world.render(with_color=False).color)
            world.vehicle.state.position_world[0] += 0.3  # the camera moves: each fresh image differs
    finally:
        world.close()
    assert all(c is not None for c in colours)
    same = [bool(np.array_equal(colours[k], colours[k - 1])) for k in range(1, 7)]
    assert same == [True, True, False, True, True, False]


def test_the_lock_waits_for_a_colour_image_of_its_frame():
    """The lock projects the site with this frame's pose into the colour image: one the colour stream repeats
    from an earlier frame was seen from elsewhere (features seeded off the site: 0.21 m at touchdown). A
    camera 4 m over a textured floor, the site under it: no lock on a colour image 0.3 s old, a lock on one
    of this frame."""
    from scenario_helpers import committed_controller

    controller, at = committed_controller()

    def step(colour_age_s: float):
        return at(0.0, colour_age_s)

    info = step(0.3)
    assert info.lock_reason == "the colour image is 0.30 s old: waiting for one of this frame"
    assert not controller.tracker.locked
    info = step(0.0)
    assert controller.tracker.locked, info.lock_reason


@pytest.mark.slow
def test_a_colour_stream_at_a_fifth_of_the_depth_rate_still_lands_on_the_site(tmp_path):
    """Closed loop (a replay cannot answer the commands): the warehouse with a colour image every 5 depth frames
    (a RealSense's colour at 6 Hz beside depth at 30 Hz) touched down 0.21 m off the site, the features seeded on
    a colour image 3 frames old; it lands within 0.1 m now (0.033 m measured)."""
    import json

    assert (
        main(
            ["simulate", "warehouse", "--seed", "1", "--out", str(tmp_path / "s")]
            + ["--set", "sim.camera.color_every_frames=5"]
        )
        == 0
    )
    landing = json.loads((tmp_path / "s" / "landing.json").read_text())
    assert landing["outcome"] == "landed" and landing["touchdown_error_m"] <= 0.10, landing


# --- the companion asks for the telemetry it places frames with (ArduCopter streams none unasked) ----------


def _from_a_ground_station(r, msg) -> None:
    """``msg`` handled by the rig's simulated autopilot as a ground station (system 255) on its port sends it."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    (decoded,) = M.MAVLink(None).parse_buffer(msg.pack(M.MAVLink(None, srcSystem=255, srcComponent=190)))
    r.ap.handle(decoded, r.t)


def test_the_link_asks_for_attitude_and_position_and_asks_again_when_they_stop(rig, caplog):
    """ArduCopter's SRn_EXTRA1 / SRn_POSITION default to 0 Hz: the link never asked, so a camera without poses
    of its own (a RealSense) had every frame skipped as "no pose from the autopilot" on a real ArduCopter,
    while the simulated one streamed at 10 Hz unasked. The link asks at its first HEARTBEAT and again when
    ATTITUDE or LOCAL_POSITION_NED stays silent (an autopilot that rebooted forgets the request)."""
    import logging

    from pymavlink.dialects.v20 import ardupilotmega as M

    r = rig()
    assert r.run_until(lambda: r.link.attitude is not None and r.link.local_position is not None, 2.0)
    assert r.link.stats["tx_telemetry_requests"] == 1
    n = len(r.times("COMMAND_LONG"))
    r.run(1.0)
    assert sum(t > r.t - 0.1 for t in r.link.telemetry_rx_s.values()) == 2  # both flowing
    assert len(r.times("COMMAND_LONG")) == n  # and not asked for again
    # the autopilot forgets (as after a reboot; here a ground station stops both streams): the link asks again
    for msg_id in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
        stop = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0)
        _from_a_ground_station(r, stop)
    t_stop = r.t
    assert r.run_until(lambda: r.link.stats["tx_telemetry_requests"] == 2, 3.0)
    assert 0.5 <= r.t - t_stop <= 1.5  # once their measured rate fell below half the rate asked for
    assert r.run_until(lambda: r.t - r.link.telemetry_rx_s["ATTITUDE"] < 0.1, 1.0)
    # an autopilot that will not stream: asked once a second, said once after 5 s
    for msg_id in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
        stop = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0)
        _from_a_ground_station(r, stop)
    r.ap._set_interval = lambda *_: M.MAV_RESULT_DENIED  # from now on a firmware that refuses the request
    asked = r.link.stats["tx_telemetry_requests"]
    with caplog.at_level(logging.WARNING):
        r.run(7.0)
    said = [rec.getMessage() for rec in caplog.records if "although asked" in rec.getMessage()]
    assert said == [
        "the autopilot sends no ATTITUDE and LOCAL_POSITION_NED although asked for 20 Hz (SET_MESSAGE_INTERVAL) "
        "for 5 s: frames without a pose of their own cannot be placed (ArduPilot: set SRn_EXTRA1 and SRn_POSITION "
        "of this port; PX4: MAV_n_MODE onboard)"
    ]
    assert 5 <= r.link.stats["tx_telemetry_requests"] - asked <= 8  # once a second


# --- h15 P1: a pose stuck in a two-deep buffer, or frozen under a flicker of its last digit ---------------------


@pytest.mark.parametrize("stuck", ["alternating", "jitter"])
def test_a_pose_stuck_between_two_values_or_under_a_flicker_is_a_frozen_pose(stuck):
    """h15 P1: poses alternating A, B, A, B (a two-deep buffer) or one pose whose x flickered by 1 nm were each a
    "new position" to the bit-for-bit check against the last one; the camera descended and the mapped site rose
    1.4 m in the descent. A position within 1 mm of one of the last 8 is a repeat of it."""
    import numpy as np

    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(8)
    fr = FrameFreshness()

    def frame(k: int, range_m: float):
        T = np.eye(4)
        if stuck == "alternating":
            T[:3, 3] = (0.0, 0.0, 4.0) if k % 2 == 0 else (0.0, 0.03, 3.99)
        else:
            T[:3, 3] = (1e-9 * (-1) ** k, 0.0, 4.0)
        depth = (range_m + 0.01 * rng.standard_normal((48, 64))).astype(np.float32)
        return Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth, T_world_cam=T)

    assert [fr.check(frame(k, 4.0 - 0.01 * k)) for k in range(4)] == [None] * 4  # the descent begins
    why = fr.check(frame(21, 3.5))  # 0.5 m lower, under the same two (or one flickering) positions
    assert why is not None and "a frozen pose source" in why, why
    assert (" bit for bit " in why) == (stuck == "alternating")


def test_a_camera_that_moves_a_centimetre_a_frame_is_never_a_frozen_pose():
    """The tolerance does not catch a slow real motion: 1 cm a frame down (0.3 m/s at 30 Hz) over 60 frames."""
    import numpy as np

    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(9)
    fr = FrameFreshness()
    for k in range(60):
        T = np.eye(4)
        T[:3, 3] = (0.0, 0.0, 4.0 - 0.01 * k)
        depth = (4.0 - 0.01 * k + 0.01 * rng.standard_normal((48, 64))).astype(np.float32)
        assert fr.check(Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth, T_world_cam=T)) is None


# --- h15 P4: the advice for a base-60 value is a value that is taken --------------------------------------------


@pytest.mark.parametrize(("text", "meant"), [("0:30", "30"), ("1:00", "60"), ("-0:30.5", "-30.5")])
def test_the_advice_for_a_base60_value_is_the_number_it_means(tmp_path, capsys, text, meant):
    """h15 P4: `0:30` (a string to YAML 1.1 and 1.2 alike) was advised as "write '0:30'", which then failed as
    "must be a number"; the advice is the number it means, and that number is taken."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--set", f"supervisor.lost_abort_s={text}"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.endswith(f": write {meant} (from --set supervisor.lost_abort_s={text})"), line
    if float(meant) > 0:
        assert main([*argv, "--set", f"supervisor.lost_abort_s={meant}"]) == 0, capsys.readouterr().err


# --- h15 P3: a timestamp far before 1970, or one of 309 digits, gets a short true line ------------------------


@pytest.mark.parametrize(
    ("stamp", "said"),
    [
        (
            "-1000000000000.0",
            "timestamp -1000000000000.0 is no time in seconds (earlier than the year 1654 as Unix time)",
        ),
        (
            "17" + "0" * 307 + ".0",
            "timestamp 1.7e+308 is no time in seconds, nor in nanoseconds (later than the year 2286 as Unix time)",
        ),
    ],
)
def test_a_timestamp_no_unit_explains_is_said_in_a_short_true_line(tmp_path, capsys, stamp, said):
    """h15 P3: -1e12 was "later than the year 2286 ... nanoseconds?"; 1.7e308 printed its 309 digits twice."""
    from scenario_helpers import sample_copy

    rec = sample_copy(tmp_path)
    lines = (rec / "depth.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    lines[k] = f"{stamp} {lines[k].split()[1]}"
    (rec / "depth.txt").write_text("\n".join(lines) + "\n")
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == f"evland3d: error: {rec}/depth.txt:{k + 1}: {said}" and len(line) < 250, line


# --- h15 P5: a bag file being written is said to be being written, not damaged -------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "mcap", "sqlite3"])
def test_a_bag_file_being_recorded_is_refused_to_a_reader_as_being_written(tmp_path, fmt):
    """h15 P5: `process rec/rec.mcap` while simulate wrote it was "unreadable or damaged ROS 2 bag (File end magic
    is invalid.)", `process rec.bag` "bag has no index (recording interrupted?)": the folder form alone said a run
    was writing it. The bag file itself (ROS 1) or its folder (ROS 2) is held while it is written."""
    import numpy as np

    from evland3d.errors import SourceError
    from evland3d.io.registry import open_source
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    out = tmp_path / ("b.bag" if fmt == "ros1" else "b")
    rec = RosBagRecorder(out, CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt=fmt)
    rec.add(1000.0, np.full((12, 16), 2.0, np.float32))
    storage = out if fmt == "ros1" else out / f"b.{'mcap' if fmt == 'mcap' else 'db3'}"
    with pytest.raises(SourceError) as caught:
        open_source(str(storage))
    assert (
        str(caught.value)
        == f"{storage}: an evland3d run is writing this recording (wait for it to end, or read a copy)"
    )
    rec.close()
    with open_source(str(out)) as reader:
        assert len(reader) == 1


# --- h15 P2: a viewer's backlog bounded in bytes, not only in messages ------------------------------------------


def test_a_viewers_backlog_is_bounded_in_bytes_by_the_largest_message():
    """h15 P2: each live size bound held alone, their product did not (1,024 messages of a 1e6-point cloud: a
    stalled viewer took 1.6 GB, three 2.9 GB). The backlog times the largest message is at most 256 MB."""
    from evland3d.config import MAX_LIVE_BACKLOG_BYTES, live_message_bytes, load_config
    from evland3d.errors import ConfigError

    cfg = load_config(None)
    assert cfg.live.backlog_messages * live_message_bytes(cfg.live) <= MAX_LIVE_BACKLOG_BYTES  # the defaults
    big = ["live.cloud_max_points=1000000", "live.backlog_messages=1024"]
    with pytest.raises(ConfigError, match=r"must be at most 256 MB a viewer, got 1024: at most 22 here"):
        load_config(None, big)
    load_config(None, ["live.cloud_max_points=1000000", "live.backlog_messages=22"])


def test_the_frozen_stop_counts_from_the_first_repeat_with_frames_thinned_between(tmp_path, monkeypatch, capsys):
    """h16 P6: 5 real frames, then 3,399 lines at 30 Hz of one image (thinned to rate_hz 10) said "frozen from
    frame 2005": the thinned frames were counted into where the run began. h16 P7: "frames from 1005 on were
    not read" of a recording with none past 1004; now where reading stopped."""
    import json

    from scenario_helpers import sample_copy

    import evland3d.process as process

    monkeypatch.setattr(process, "FROZEN_RUN_FRAMES", 20)
    rec = sample_copy(tmp_path)
    lines = [ln for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    t4, name4 = lines[4].split()
    frozen = [f"{float(t4) + (k + 1) / 30:.6f} {name4}" for k in range(300)]
    (rec / "depth.txt").write_text("\n".join(lines[:5] + frozen) + "\n")
    for other in ("groundtruth.txt", "rgb.txt", "accelerometer.txt"):  # a static camera
        (rec / other).unlink(missing_ok=True)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress", "--report"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert 5 <= d["frozen_from_frame"] <= 7 and d["frozen_read_to_frame"] <= 5 + 3 * 21, d
    said = f"reading stopped after frame {d['frozen_read_to_frame']}"
    assert said in (tmp_path / "o" / "report.html").read_text()


def test_the_link_asks_again_when_a_ground_station_slows_the_telemetry(rig, caplog):
    """h16 P9: a ground station on the autopilot's port asked for everything at 4 Hz; frames went unplaced (no
    ATTITUDE within 0.1 s of them) and a 4 Hz stream is never silent 1 s, so the link never asked again. A
    stream at less than half the rate asked for is asked for again, once a second."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    r = rig()
    assert r.run_until(lambda: r.link.telemetry_rate_hz("ATTITUDE", r.t) > 15, 3.0)
    asked = r.link.stats["tx_telemetry_requests"]
    _from_a_ground_station(r, M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1))
    assert r.run_until(lambda: r.link.stats["tx_telemetry_requests"] > asked, 4.0)
    assert r.run_until(lambda: r.link.telemetry_rate_hz("ATTITUDE", r.t) > 15, 3.0)


def test_a_whole_bag_in_a_folder_a_run_writes_is_read_and_a_link_into_a_bag_being_written_is_refused(tmp_path):
    """h16 P10: a complete rec.bag in a run folder another run was writing into was "being written"; h16 P11: a
    link to the .mcap of a ROS 2 bag being written was read and called damaged."""
    import numpy as np

    from evland3d.errors import SourceError
    from evland3d.inputs import FolderLock
    from evland3d.io.registry import open_source
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    K = CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0)
    (tmp_path / "d2").mkdir()
    whole = RosBagRecorder(tmp_path / "d2" / "rec.bag", K, fmt="ros1")
    whole.add(1000.0, np.full((12, 16), 2.0, np.float32))
    whole.close()
    (tmp_path / "d2" / ".evland3d.lock").write_text("")  # a run folder (simulate --out d2 --record d2/rec.bag)
    held = FolderLock(tmp_path / "d2", exclusive=True)  # and another run writing into it now
    try:
        with open_source(str(tmp_path / "d2" / "rec.bag")) as reader:
            assert len(reader) == 1
    finally:
        held.close()
    writing = RosBagRecorder(tmp_path / "b", K, fmt="mcap")
    writing.add(1000.0, np.full((12, 16), 2.0, np.float32))
    link = tmp_path / "lk.mcap"
    link.symlink_to(tmp_path / "b" / "b.mcap")
    with pytest.raises(SourceError, match="an evland3d run is writing this recording"):
        open_source(str(link))
    writing.close()


@pytest.mark.parametrize(
    ("stamp", "said"),
    [
        ("१०००.०", "'१०००.०' is not a number (ASCII digits, as 1000.25 or 1e3)"),
        ("1_000.0", "'1_000.0' is not a number (ASCII digits, as 1000.25 or 1e3)"),
        ("9" * 309, f"'{'9' * 27}... (309 characters)' is not a finite number"),
    ],
)
def test_a_timed_list_takes_ascii_numbers_and_says_a_bad_one_briefly(tmp_path, capsys, stamp, said):
    """h16 P14: depth.txt stamps in Devanagari digits (or with "_") were read as 1000.0; h16 P13: a 309-digit
    stamp (no float) was echoed whole in a 369-character line."""
    from scenario_helpers import sample_copy

    rec = sample_copy(tmp_path)
    lines = (rec / "depth.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    lines[k] = f"{stamp} {lines[k].split()[1]}"
    (rec / "depth.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert _one_line(capsys.readouterr().err) == f"evland3d: error: {rec}/depth.txt:{k + 1}: {said}"


def test_an_age_at_the_stale_limit_is_not_stale_past_it_is():
    """h16 P8: a colour image every 6 frames at 10 Hz is 0.5 s old at the worst, the limit itself; the difference
    of two stamps made it 0.5000000001 s and the vehicle held at every cycle, "stale (0.50 s)"."""
    import numpy as np

    from evland3d.execution.params import SupervisorLimits
    from evland3d.execution.supervisor import ALIGN, HOLD, LandingSupervisor, Observation

    limit = SupervisorLimits().stale_frame_s

    def state_at(age_s: float) -> str:
        sup = LandingSupervisor()
        common = dict(link_ok=True, in_guided=True, committed=True, locked=True, servo_velocity=np.zeros(3))
        sup.step(Observation(now_s=0.0, frame_age_s=0.05, site_belief=0.95, **common))
        return sup.step(Observation(now_s=0.1, frame_age_s=age_s, site_belief=0.95, **common)).state

    assert state_at(limit + 1e-10) == ALIGN  # at the limit but for the rounding of two stamps
    assert state_at(limit + 0.01) == HOLD
    assert state_at(float("nan")) == HOLD


def test_images_larger_than_the_sized_camera_are_sent_decimated_to_its_size():
    """h16 P12: the backlog bound assumed a 1280x720 camera; 4096x4096 depth images were 33.5 MB a message, +1.08 GB
    for one stalled viewer. An image larger than that is sent at a stride that keeps its message to that size."""
    from evland3d.config import LIVE_SIZING_IMAGE_PX, live_image_stride

    assert live_image_stride((480, 848), 4) == 4 and live_image_stride((720, 1280), 1) == 1
    for shape, configured in [((4096, 4096), 1), ((4096, 4096), 4), ((2160, 3840, 3), 2)]:
        k = live_image_stride(shape, configured)
        sent = -(-shape[0] // k) * -(-shape[1] // k)
        assert sent <= LIVE_SIZING_IMAGE_PX / configured**2 * 1.01, (shape, configured, k)


# --- h17: a third pass on this session's code ------------------------------------------------------------------


def test_a_live_record_that_is_another_runs_partial_is_refused(tmp_path, capsys):
    """h17 P1: `--live-record A.mcap.partial` while a run wrote A.mcap.partial: the second run's recording was
    renamed over the first's file at its end, and the first run's recording was lost, nothing said."""
    from evland3d.outputs import FileLock

    pytest.importorskip("foxglove")
    partial = tmp_path / "A.mcap.partial"
    first = FileLock(partial, " the live recording")  # the first run writing its partial
    try:
        argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
        assert main([*argv, "--live-record", str(partial)]) == 2
        assert _one_line(capsys.readouterr().err) == (
            f"evland3d: error: {partial}: another evland3d run is writing this file (give another path)"
        )
    finally:
        first.close()


def test_an_earlier_partial_is_kept_whenever_its_kept_name_fits(tmp_path):
    """h17 P2: a 241-character name whose partial fits but whose partial's partial did not was "no free name"
    (exit 2: the restart refused again)."""
    pytest.importorskip("foxglove")
    view = tmp_path / ("a" * 236 + ".mcap")
    cut = view.with_name(view.name + ".partial")
    cut.write_bytes(MCAP_MAGIC + b"cut")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(view)]) == 0
    assert view.with_name(cut.name + ".1").read_bytes() == MCAP_MAGIC + b"cut" and view.exists()


@pytest.mark.parametrize("value", ["1" + ":59" * 200 + ".5", "9" * 5000 + ":00"])
def test_a_base60_value_too_large_is_one_short_line(tmp_path, capsys, value):
    """h17 P3: 200 parts of ":59" or 5,000 digits before ":00" ended in a traceback (OverflowError, the 4,300-digit
    int limit); the value is shown shortened."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--set", f"execution.telemetry_hz={value}"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "a base-60 number too large to be any setting's value" in line and len(line) < 400, line


@pytest.mark.parametrize(("value", "shown"), [("9.999999", "got 9.999999"), ("400.0000001", "got 400.0000001")])
def test_a_refused_value_is_shown_as_it_was(tmp_path, capsys, value, shown):
    """h17 P5: 9.999999 was refused as "must be in [10, 400] Hz ..., got 10"."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--set", f"execution.telemetry_hz={value}"]) == 2
    assert _one_line(capsys.readouterr().err).endswith(f"{shown} (from --set execution.telemetry_hz={value})")


def test_a_telemetry_stream_too_slow_to_place_frames_is_asked_for_again_whatever_the_rate_asked(rig):
    """h17 P4: with execution.telemetry_hz 10, a 6 Hz stream was above half of it: never asked again, 40 % of the
    frames unplaced. Short is below half the rate asked for, or below 9 Hz (a frame needs an ATTITUDE within
    0.1 s)."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    r = rig(telemetry_hz=10.0)
    assert r.run_until(lambda: r.link.telemetry_rate_hz("ATTITUDE", r.t) > 8, 3.0)
    asked = r.link.stats["tx_telemetry_requests"]
    _from_a_ground_station(r, M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 6, 1))
    assert r.run_until(lambda: r.link.stats["tx_telemetry_requests"] > asked, 4.0)


def test_a_hard_link_to_a_ros2_bags_storage_file_being_written_is_refused(tmp_path):
    """h17 P6: a hard link to rec/rec.mcap while it was written was "damaged": the lock was on the folder only."""
    import numpy as np

    from evland3d.errors import SourceError
    from evland3d.io.registry import open_source
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    rec = RosBagRecorder(tmp_path / "b", CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt="mcap")
    rec.add(1000.0, np.full((12, 16), 2.0, np.float32))
    os.link(tmp_path / "b" / "b.mcap", tmp_path / "hard.mcap")
    try:
        with pytest.raises(SourceError, match="an evland3d run is writing this recording"):
            open_source(str(tmp_path / "hard.mcap"))
    finally:
        rec.close()


def test_with_no_free_name_for_an_earlier_partial_nothing_is_replaced(tmp_path, capsys):
    """h18: after 999 kept partials the run wrote FILE directly: through a link it left the target a link to itself
    (the recording lost, exit 0), and a run that recorded nothing deleted an earlier recording at FILE. It is
    refused in one line now, everything kept."""
    pytest.importorskip("foxglove")
    real = tmp_path / "real.mcap"
    real.write_bytes(MCAP_MAGIC + b"an earlier flight" + MCAP_MAGIC)
    (tmp_path / "link.mcap").symlink_to(real)
    cut = tmp_path / "real.mcap.partial"
    cut.write_bytes(MCAP_MAGIC + b"cut")
    for n in range(1, 1000):
        (tmp_path / f"real.mcap.partial.{n}").write_bytes(b"")
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--live-record", str(tmp_path / "link.mcap")]) == 2
    assert "no free name beside it to keep it" in _one_line(capsys.readouterr().err)
    assert (
        real.read_bytes() == MCAP_MAGIC + b"an earlier flight" + MCAP_MAGIC and cut.read_bytes() == MCAP_MAGIC + b"cut"
    )
    assert (tmp_path / "link.mcap").is_symlink()


def test_a_computed_bound_is_shown_short_and_takes_its_own_value(tmp_path, capsys):
    """h18: `release_belief` 0.3 with `belief.tau` 0.7 was refused (1 - 0.7 is 0.30000000000000004), and the bound
    then showed as 0.30000000000000004 once values were shown exactly."""
    argv = ["process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress", "--max-frames", "1"]
    assert main([*argv, "--set", "belief.tau=0.7", "--set", "supervisor.release_belief=0.3"]) == 0
    capsys.readouterr()
    assert main([*argv, "--set", "belief.tau=0.7", "--set", "supervisor.release_belief=0.1"]) == 2
    assert "must be in [0.3, 0.7)" in _one_line(capsys.readouterr().err)
