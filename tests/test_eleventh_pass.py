"""The eleventh hostile pass (RELIABILITY.md "the eleventh pass"): its findings and the tenth pass's leftovers, each
pinned by the behaviour a user sees (the exit code, the one stderr line, the files left, the log line)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scenario_helpers import committed_controller

from evland3d.cli import main

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def test_a_lock_waiting_for_a_colour_image_of_its_frame_is_not_logged_as_a_lost_track():
    """Tenth pass, left open: a committed site whose lock waits for a colour image of its own frame (a colour
    stream slower than the depth one) held with "track lost: holding" although nothing was ever tracked. The
    hold now says why there is no lock; a track that was had and lost still says "track lost"."""
    controller, step = committed_controller()
    for i in range(5):  # a colour image 0.1 s older at every 0.1 s: the lock waits past lost_hold_s (0.3 s)
        step(0.1 * i, 0.1 * (i + 1))
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons, [t.reason for t in controller.supervisor.transitions]
    assert reasons[0].startswith("no lock on the site (the colour image is 0.40 s old: waiting for one of this frame)")
    assert not any("track lost" in r for r in reasons)


def test_a_committed_site_without_colour_images_holds_saying_so():
    controller, step = committed_controller()
    for i in range(5):
        step(0.1 * i, 0.0, colour=None)
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons and reasons[0].startswith("no lock on the site (no colour image)"), reasons


def test_a_track_that_was_had_and_lost_still_holds_as_a_lost_track():
    controller, step = committed_controller()
    step(0.0, 0.0)
    assert controller.tracker.locked
    blank = np.zeros((240, 320, 3), np.uint8)  # every feature gone
    for i in range(1, 8):
        step(0.1 * i, 0.0, colour=blank)
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons and reasons[0].startswith("track lost"), [t.reason for t in controller.supervisor.transitions]


@pytest.mark.parametrize("folder_option", ["--out", "--record"])
def test_an_output_file_over_the_run_folders_lock_is_refused(tmp_path, capsys, folder_option):
    """h18 P6: `--live-record OUT/.evland3d.lock` into a new --out was accepted and replaced the folder's lock
    file (the run's guard against a second run into OUT). The lock is one of the folder's own files: refused
    like its result names, before anything is written."""
    folder = tmp_path / "o"
    if folder_option == "--out":
        argv = ["process", str(SAMPLE), "--out", str(folder), "--no-progress", "--max-frames", "1"]
    else:
        argv = ["simulate", "flat", "--out", str(tmp_path / "s"), "--record", str(folder)]
    assert main([*argv, "--live-record", str(folder / ".evland3d.lock")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(
        f"error: --live-record {folder}/.evland3d.lock: is the {folder_option} folder's .evland3d.lock, another "
        "output of this run; give another path"
    ), err
    assert len(err.splitlines()) == 1
    assert not folder.exists()


def _process_with(tmp_path, at_frame: int, fault, out: Path | None = None):
    """``process`` of the sample into tmp_path/o, ``fault(out)`` done when frame ``at_frame`` has been fused
    (as a person or another program would do it beside the run); returns (the exception raised or None, out)."""
    from evland3d.config import load_config
    from evland3d.io.registry import open_source
    from evland3d.process import run_process

    out = tmp_path / "o" if out is None else out

    class Beside:
        def on_frame(self, pipeline, frame, result, committed) -> None:
            if result.frame_index == at_frame:
                fault(out)

        def on_skip(self, i, why) -> None:
            pass

    cfg = load_config(None)
    try:
        run_process(
            open_source(str(SAMPLE), rate_hz=cfg.rate_hz, io_cfg=cfg.io), cfg, out, progress=False, collector=Beside()
        )
    except Exception as exc:  # noqa: BLE001 - the test looks at it
        return exc, out
    return None, out


def test_a_run_folder_replaced_by_another_runs_mid_run_keeps_the_other_runs_results(tmp_path):
    """h20 F1: `--out pr` removed while run A was stopped, run B wrote its results there, A resumed: A wrote its
    decision.json and belief.npz beside B's frames.jsonl, both exit 0 and "results in pr/". A result is now
    written into a run folder only while it still holds this run's lock file: A stops with one line, B's files
    stay whole."""
    import shutil
    import subprocess
    import sys

    from evland3d.errors import OutputError

    def another_run(out: Path) -> None:  # another process: its own run folder at the same path
        shutil.rmtree(out)
        script = (
            "import sys; from pathlib import Path; from evland3d.outputs import RunFolder, write_json_atomic\n"
            "with RunFolder(sys.argv[1]) as b:\n"
            "    write_json_atomic(b.path / 'decision.json', {'status': \"B's\"})\n"
            "    (b.path / 'frames.jsonl').write_text('{\"frame_index\": 0}\\n')\n"
        )
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env)

    exc, out = _process_with(tmp_path, 2, another_run)
    assert isinstance(exc, OutputError), exc
    assert str(exc).startswith(f"{out}/frames.jsonl: replaced by another file while this run wrote it"), exc
    assert f"decision.json not written either ({out}: removed, moved or replaced while this run wrote" in str(exc)
    assert (out / "decision.json").read_text() == '{\n  "status": "B\'s"\n}\n'
    assert (out / "frames.jsonl").read_text() == '{"frame_index": 0}\n'
    assert not (out / "belief.npz").exists()


def test_a_result_file_removed_mid_run_is_said_and_the_decision_kept_marked_failed(tmp_path):
    """h20 F1: `rm pr/frames.jsonl` during a run: exit 0, "results in pr/ (... frames.jsonl ...)", no such file."""
    import json

    from evland3d.errors import OutputError

    exc, out = _process_with(tmp_path, 2, lambda out: (out / "frames.jsonl").unlink())
    assert isinstance(exc, OutputError), exc
    line = f"{out}/frames.jsonl: removed while this run wrote it; its lines are not there"
    assert str(exc) == f'{line}; the decision is kept in {out}/decision.json, marked "failed"'
    assert json.loads((out / "decision.json").read_text())["failed"] == line


def test_a_line_file_whose_folder_was_moved_says_where_it_went(tmp_path):
    from evland3d.errors import OutputError
    from evland3d.outputs import LineFile

    (tmp_path / "a").mkdir()
    f = LineFile(tmp_path / "a" / "x.jsonl")
    f.write_line("{}")
    (tmp_path / "a").rename(tmp_path / "b")
    with pytest.raises(OutputError) as info:
        f.close()
    assert str(info.value) == (
        f"{tmp_path}/a/x.jsonl: moved to {tmp_path}/b/x.jsonl while this run wrote it; its lines are not there"
    )


def test_a_line_file_still_at_its_path_closes_quietly(tmp_path):
    from evland3d.outputs import LineFile

    with LineFile(tmp_path / "x.jsonl") as f:
        f.write_line("{}")
    assert (tmp_path / "x.jsonl").read_text() == "{}\n"
    with LineFile("/dev/null") as f:  # a device has no path to lose
        f.write_line("{}")


def test_simulate_whose_log_fills_the_disk_keeps_the_flight_marked_failed(tmp_path, capsys, monkeypatch):
    """h20 F2: `simulate` whose onboard.jsonl met a full disk mid-flight wrote no landing.json (process keeps its
    decision marked "failed"): one rule now, what was flown is kept, marked "failed", and the error says so."""
    import errno
    import json
    import os

    real_write, writes = os.write, []

    def write(fd, data):
        try:
            name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            name = ""
        if name == "onboard.jsonl":
            writes.append(1)
            if len(writes) > 30:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", write)
    out = tmp_path / "s"
    from scenario_helpers import CAMERA_212X120

    argv = ["simulate", "open_clutter", "--seed", "3", "--out", str(out)]
    argv += [a for kv in CAMERA_212X120 for a in ("--set", kv)]
    assert main([*argv, "--set", "sim.duration_limit_s=10"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    refused = f"{out}/onboard.jsonl: cannot write the onboard log (No space left on device)"
    assert err[-1] == f'evland3d: error: {refused}; the flight is kept in {out}/landing.json, marked "failed"'
    landing = json.loads((out / "landing.json").read_text())
    assert landing["failed"] == refused and landing["outcome"] == "failed"
    assert landing["duration_s"] > 0


def test_a_second_client_on_a_served_autopilot_port_is_said_once(caplog):
    """h20 F3: a second companion on `sitl`'s companion port took the replies (the last sender's, as ArduPilot
    SITL) and its setpoints reached the vehicle, nothing said. Now one WARNING an address."""
    import logging
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as M

    from evland3d.sim.autopilot.udp import UdpAutopilotServer

    class Autopilot:  # what the server needs of one: its ids, and messages in and out
        system_id, component_id = 1, 1

        def handle(self, msg, now_s) -> None:
            pass

        def outgoing(self, now_s) -> list:
            return []

    server = UdpAutopilotServer(Autopilot(), port=0)
    clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for c in clients:
            c.bind(("127.0.0.1", 0))
        hb = M.MAVLink(None, srcSystem=1, srcComponent=191).heartbeat_encode(18, 8, 0, 0, 0).pack(M.MAVLink(None))
        with caplog.at_level(logging.WARNING, logger="evland3d.sim.autopilot"):
            for c in (clients[0], clients[0], clients[1], clients[1], clients[0]):
                c.sendto(hb, ("127.0.0.1", server.port))
                server.poll(0.0)
        said = [r.getMessage() for r in caplog.records if "on port" in r.getMessage()]
        a, b = (f"127.0.0.1:{c.getsockname()[1]}" for c in clients)
        assert said[0] == (
            f"autopilot: MAVLink from {b} on port {server.port}, which served {a} until now: replies go to {b} from "
            "now on (two clients on one port both command the vehicle: give each its own port; or one restarted at "
            "once)"
        )
        assert len(said) == 2  # b once, then a coming back once
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="evland3d.sim.autopilot"):
            clients[1].sendto(hb, ("127.0.0.1", server.port))  # b again after 3 s of silence: a restart
            server.poll(3.0)
        assert [r.levelname for r in caplog.records if "on port" in r.getMessage()] == ["INFO"], caplog.records
        assert "silent for 3.0 s): replies go to it" in caplog.records[-1].getMessage()
    finally:
        for c in clients:
            c.close()
        server.close()


def test_an_onboard_log_removed_during_the_run_is_said_after_the_runs_line(tmp_path, capsys, monkeypatch):
    """h20 F1: `rm fl.jsonl` during `onboard --log fl.jsonl`: exit 0 and "log: fl.jsonl", no such file. Now the
    run's summary line, then one error line, exit 2."""
    import evland3d.onboard as onboard_mod

    log_path = tmp_path / "fl.jsonl"
    real_end = onboard_mod._end_of_frames

    def end_and_remove(*a, **k):
        log_path.unlink()  # beside the run, before its summary record
        return real_end(*a, **k)

    monkeypatch.setattr(onboard_mod, "_end_of_frames", end_and_remove)
    assert main(["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(log_path)]) == 2
    cap = capsys.readouterr()
    assert cap.out.startswith("onboard: "), cap.out
    assert cap.out.strip().endswith("log: not where it was written (below)"), cap.out  # h23 F6: not "log: PATH"
    assert cap.err.strip().splitlines()[-1] == (
        f"evland3d: error: {log_path}: removed while this run wrote it; its lines are not there"
    )


def test_a_live_recording_failing_at_the_end_still_prints_the_onboard_runs_line(tmp_path, capsys, monkeypatch):
    """h20 F2: `onboard --live-record` whose recording failed at close (a full disk): stdout empty, exit 2."""
    from evland3d.errors import OutputError
    from evland3d.live import LiveView

    view = tmp_path / "v.mcap"

    def close(self):
        raise OutputError(f"{view}: cannot write the live recording (No space left on device)")

    monkeypatch.setattr(LiveView, "close", close)
    argv = ["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(tmp_path / "l.jsonl")]
    assert main([*argv, "--live-record", str(view)]) == 2
    cap = capsys.readouterr()
    assert cap.out.startswith("onboard: "), cap.out
    assert (
        cap.err.strip().splitlines()[-1].endswith("v.mcap: cannot write the live recording (No space left on device)")
    )


def test_the_autopilots_position_frozen_under_a_moving_camera_is_a_frozen_pose(rig, tmp_path):
    """Tenth pass, not covered: a frame without its own pose takes the autopilot's (ATTITUDE, LOCAL_POSITION_NED)
    after the freshness check, so a LOCAL_POSITION_NED frozen while the camera descends was never compared
    with the depth (a recording's frozen pose is: the mapped ground rose 1.66 m). The same rule now: the hovering
    simulated ArduCopter's position is unchanged while the depth says the camera came 0.5 m nearer the ground:
    skipped as a frozen pose, naming the autopilot's position; a frame at the first depth is fused."""
    import json

    from evland3d.config import load_config
    from evland3d.execution.companion import CompanionStep, JsonLinesLog
    from evland3d.io.registry import open_source

    r = rig()
    log_path = tmp_path / "l.jsonl"
    companion = CompanionStep(load_config(None), r.link, JsonLinesLog(log_path), clock=lambda: r.t)
    r.run(1.0)  # telemetry flowing: ATTITUDE and LOCAL_POSITION_NED of a vehicle at rest
    reader = open_source(str(SAMPLE))
    try:
        frames = [reader.read(i) for i in range(3)]
    finally:
        reader.close()
    for k, f in enumerate(frames):
        f.T_world_cam = None  # a camera without its own poses (a RealSense)
        f.timestamp = r.t + 0.1 * k
    frames[1].depth_m = frames[0].depth_m * 0.875  # 4 m -> 3.5 m: the camera descended, its position did not
    assert companion.step(frames[0]) is not None
    r.run(0.1)
    assert companion.step(frames[1]) is None
    companion.record_log.close()
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    skipped = [x["error"] for x in records if x.get("event") == "frame_skipped"]
    assert len(skipped) == 1 and "its position is frame 0's" in skipped[0], skipped
    assert skipped[0].endswith(
        "a frozen pose source (the autopilot's LOCAL_POSITION_NED stuck: its estimator, or the link's stream)?"
    )


# -- h23: the pass on this pass's own rules ------------------------------------------------------------------


def test_a_working_folder_removed_under_a_relative_out_is_one_line_not_a_traceback(tmp_path, monkeypatch):
    """h23 F1: the check that the run folder is still this run's resolved a relative --out through the working
    folder, and a removed working folder gave FileNotFoundError (exit 1); it is the write's own line again."""
    from evland3d.errors import OutputError

    cwd = tmp_path / "cwdx"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    exc, _ = _process_with(tmp_path, 2, lambda out: cwd.rmdir(), out=Path("../o2"))
    assert isinstance(exc, OutputError), repr(exc)


def test_an_out_through_a_link_and_dot_dot_is_the_folder_the_file_system_resolves(tmp_path, monkeypatch, capsys):
    """h23 F2: `--out lnk/..` (lnk -> realp/sub) was refused on a normal run as "removed, moved or replaced": the
    folder was keyed by its path's text, the file system resolves it to realp."""
    (tmp_path / "realp" / "sub").mkdir(parents=True)
    (tmp_path / "lnk").symlink_to(tmp_path / "realp" / "sub")
    monkeypatch.chdir(tmp_path)
    argv = ["process", str(SAMPLE), "--out", "lnk/..", "--no-progress", "--max-frames", "2"]
    assert main(argv) == 0, capsys.readouterr().err
    assert (tmp_path / "realp" / "decision.json").is_file()


def test_a_subfolder_made_in_a_run_folder_and_replaced_is_never_written_into(tmp_path):
    """h23 F3, F4: panels/ (or a recording's depth/) replaced beside the run: "20 PNGs" said over 3, 204 of 305
    depth images in the moved folder. A folder the run made in its run folder is checked as the run folder is."""
    from evland3d.errors import OutputGone
    from evland3d.outputs import RunFolder, make_folder, write_atomic

    with RunFolder(tmp_path / "o") as run:
        panels = make_folder(run.path / "panels")
        write_atomic(panels / "a.png", b"1")
        panels.rename(run.path / "panels_old")
        panels.mkdir()
        with pytest.raises(OutputGone) as info:
            write_atomic(panels / "b.png", b"2")
    assert str(info.value) == (
        f"{os.path.realpath(panels)}: removed, moved or replaced while this run wrote into it; b.png not written there"
    )
    assert list(panels.iterdir()) == []


def test_the_sheet_of_panels_gone_meanwhile_is_one_line(tmp_path):
    """h23 F3: a panel removed before the sheet read it back: FileNotFoundError from imread, exit 1."""
    from evland3d.diagnostics.panels import write_sheet
    from evland3d.errors import OutputGone

    with pytest.raises(OutputGone, match=r"a.png: removed while this run wrote the panels .*; sheet.png not written"):
        write_sheet(tmp_path / "sheet.png", [tmp_path / "a.png"], "t")


def test_a_tum_recording_whose_depth_folder_is_replaced_writes_no_image_there(tmp_path):
    from evland3d.errors import OutputGone
    from evland3d.outputs import RECORDING_NAMES, RunFolder
    from evland3d.sim.recording import TumRecorder
    from evland3d.types import CameraIntrinsics

    depth = np.full((12, 16), 2.0, np.float32)
    with RunFolder(tmp_path / "rec", names=RECORDING_NAMES, option="--record") as run:
        rec = TumRecorder(run.path, CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0))
        rec.add(1.0, depth)
        (run.path / "depth").rename(tmp_path / "moved")
        (run.path / "depth").mkdir()
        with pytest.raises(OutputGone):
            rec.add(1.1, depth)
    assert list((tmp_path / "rec" / "depth").iterdir()) == []


def test_a_ros_2_bag_moved_while_recorded_is_said_at_close(tmp_path):
    """h23 F5: the bag folder moved and replaced by an empty one mid-flight: "ROS 2 bag (mcap) in REC/", exit 0,
    the .mcap elsewhere."""
    from evland3d.errors import OutputGone
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.types import CameraIntrinsics

    rec = RosBagRecorder(tmp_path / "bag", CameraIntrinsics(16, 12, 10.0, 10.0, 8.0, 6.0), fmt="mcap")
    (tmp_path / "bag").rename(tmp_path / "moved")
    (tmp_path / "bag").mkdir()
    with pytest.raises(OutputGone, match=r"bag: removed, moved or replaced while this run recorded into it"):
        rec.close()


def test_a_live_recording_moved_while_written_is_said_at_close(tmp_path):
    """h23 F7: the `.partial` moved mid-run: exit 0, nothing said, no recording at the path."""
    from evland3d.config import load_config
    from evland3d.errors import OutputGone
    from evland3d.live import LiveView

    view = LiveView(load_config(None), record=tmp_path / "v.mcap")
    (tmp_path / "v.mcap.partial").rename(tmp_path / "moved.mcap")
    with pytest.raises(OutputGone, match=r"v.mcap.partial: moved to .*moved.mcap while this run recorded into it"):
        view.close()


def test_a_stop_whose_unwinding_meets_a_removed_frames_file_is_recorded_as_interrupted(tmp_path):
    """h23 F8: SIGTERM while frames.jsonl was removed: decision.json "interrupted": false."""
    import json

    def remove_and_stop(out: Path) -> None:
        (out / "frames.jsonl").unlink()
        raise KeyboardInterrupt

    exc, out = _process_with(tmp_path, 2, remove_and_stop)
    decision = json.loads((out / "decision.json").read_text())
    assert decision["interrupted"] is True and "frames.jsonl: removed" in decision["failed"], decision


def test_simulate_whose_landing_json_cannot_be_written_still_says_the_flight(tmp_path, capsys, monkeypatch):
    """h23 F9: a full disk at landing.json: only the error line; the flight had landed, nothing said so."""
    import evland3d.sim.runner as runner
    from evland3d.errors import OutputError

    real = runner.write_json_atomic

    def full_at_landing(path, obj):
        if Path(path).name == "landing.json":
            raise OutputError(f"{path}: cannot write (No space left on device)")
        return real(path, obj)

    monkeypatch.setattr(runner, "write_json_atomic", full_at_landing)
    from scenario_helpers import CAMERA_212X120

    out = tmp_path / "s"
    argv = ["simulate", "open_clutter", "--seed", "3", "--out", str(out), "--set", "sim.duration_limit_s=3"]
    assert main(argv + [a for kv in CAMERA_212X120 for a in ("--set", kv)]) == 2
    cap = capsys.readouterr()
    assert cap.out.startswith("timeout: "), cap.out
    assert cap.err.strip().splitlines()[-1].endswith("landing.json: cannot write (No space left on device)")


def test_a_track_lost_then_relocks_failing_aborts_as_a_lost_track():
    """h23 F11: ALIGN, the track lost, re-locks failing: the abort said "no lock on the site (...) for 3.0 s",
    counted from the loss."""
    from evland3d.execution.supervisor import LandingSupervisor, Observation

    sup = LandingSupervisor()
    base = dict(frame_age_s=0.0, link_ok=True, in_guided=True, committed=True, site_belief=0.95)
    sup.step(Observation(now_s=0.0, **base, locked=True, servo_velocity=np.zeros(3)))
    sup.step(Observation(now_s=0.1, **base, track_lost=True))
    for k in range(2, 40):
        sup.step(Observation(now_s=0.1 * k, **base, no_lock_why="the lock-on found no features"))
    aborts = [t.reason for t in sup.transitions if t.to_state == "ABORT"]
    assert aborts and aborts[0].startswith("track lost, re-lock (the lock-on found no features) for 3.0 s"), aborts


# -- h24: the pass on the readers' and messages' mends ---------------------------------------------------------


def test_a_folder_named_realsense_does_not_keep_the_camera_from_opening(tmp_path, monkeypatch, capsys):
    """h24 F3: `onboard --source realsense` with a folder `realsense` in the working folder said the folder "holds
    no .ply or .pcd files" (the check of input folders ran before the named sources); the camera is opened."""
    (tmp_path / "realsense").mkdir()
    monkeypatch.chdir(tmp_path)
    assert main(["process", "realsense", "--out", "o", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "folder holds no" not in err and "realsense" in err, err


def test_the_colour_size_check_at_open_looks_past_a_first_frame_without_colour(tmp_path, capsys):
    """h24 F1: with the first rgb.txt line gone (or the first image missing), the check at open gave up and the
    verdict depended on the command again (process: a site; --report, inspect: 9 frames skipped)."""
    import cv2
    from scenario_helpers import sample_copy

    rec = sample_copy(tmp_path)
    for f in sorted((rec / "rgb").iterdir()):
        cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (320, 240)))
    lines = (rec / "rgb.txt").read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    (rec / "rgb.txt").write_text("\n".join(lines[:first] + lines[first + 1 :]) + "\n")
    for argv in (["process", str(rec), "--no-progress"], ["inspect", str(rec)]):
        assert main([*argv, "--out", str(tmp_path / argv[0])]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.endswith(
            "its colour image is 320x240x3, the depth 640x480: the colour must be 640x480x3, "
            "registered to the depth (aligned to its pixels), to track the site in it"
        ), err


def test_poses_tilted_only_after_the_first_frames_are_said(tmp_path, caplog):
    """h24 F4: only the first 100 frames were compared: a tilt from frame 150 of 902 opened silently. The frames
    compared are spread over the recording: the sample tilted from its fourth frame on is said."""
    import logging

    from scenario_helpers import sample_copy

    from evland3d.io.registry import open_source

    rec = sample_copy(tmp_path)
    gt = (rec / "groundtruth.txt").read_text().splitlines()
    data = [i for i, ln in enumerate(gt) if ln and not ln.startswith("#")]
    for i in data[3:]:  # 6 deg about x from the fourth pose on
        t, x, y, z = gt[i].split()[:4]
        gt[i] = f"{t} {x} {y} {z} 0.9986295 0 -0.0523360 0"
    (rec / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    with caplog.at_level(logging.WARNING):
        open_source(str(rec)).close()
    said = [r.getMessage() for r in caplog.records if "its poses tilt the camera" in r.getMessage()]
    assert len(said) == 1, [r.getMessage() for r in caplog.records]


def test_a_negated_accelerometer_is_said_as_its_sign(tmp_path, caplog):
    """h24 F6: a negated accelerometer.txt beside the poses: "tilt the camera 179.8 deg ... is their world frame
    gravity-aligned?"; the sign is the likely cause."""
    import logging

    from scenario_helpers import sample_copy

    from evland3d.io.registry import open_source

    rec = sample_copy(tmp_path)
    acc = (rec / "accelerometer.txt").read_text().splitlines()
    out = []
    for ln in acc:
        if ln and not ln.startswith("#"):
            t, *a = ln.split()
            ln = " ".join([t, *(f"{-float(v):.6f}" for v in a)])
        out.append(ln)
    (rec / "accelerometer.txt").write_text("\n".join(out) + "\n")
    with caplog.at_level(logging.WARNING):
        open_source(str(rec)).close()
    said = [r.getMessage() for r in caplog.records if "its poses tilt the camera" in r.getMessage()]
    assert len(said) == 1 and said[0].endswith("the poses are used; the accelerometer's sign or axes wrong?"), said


@pytest.mark.parametrize(("value", "said"), [("null", "nothing (null)"), ("[5]", "the number 5")])
def test_ros2_metadata_file_names_of_another_kind_are_said_in_words(tmp_path, capsys, value, said):
    """h24 F8: `relative_file_paths:` null was rosbags' "'NoneType' object is not iterable"; `[5]` "no list of
    file names (it holds a list)"."""
    import re
    import shutil

    from scenario_helpers import sample_copy

    from evland3d.io.registry import open_source
    from evland3d.io.rosbag_writer import write_rosbag_from_reader

    rec = sample_copy(tmp_path / "s")
    with open_source(str(rec)) as reader:
        bag = write_rosbag_from_reader(reader, tmp_path / "bag", fmt="mcap", max_frames=2)
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    text = re.sub(r"relative_file_paths:\n(\s+- .*\n)+", f"relative_file_paths: {value}\n", text)
    meta.write_text(text)
    assert main(["process", str(bag), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert said in err and "object is not" not in err and "(it holds a list)" not in err, err
    shutil.rmtree(bag)
