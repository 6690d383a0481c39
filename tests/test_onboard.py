"""`evland3d onboard`: dry run, the MAVLink path to the simulated autopilot, a crash-safe log, SIGTERM and a
full disk at the CLI (the failsafe against both simulated autopilots: tests/test_onboard_faults.py)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scenario_helpers import record_simulated_flight
from test_simulate import SMALL_CAMERA

from evland3d.cli import main

pytestmark = pytest.mark.slow  # every test flies the onboard loop on the recorded `flight`

LIMITS = (0.25, 0.30)
SEARCH_SPEED = 0.5  # search.speed_mps: the spiral flown in SEARCH (search.pattern: spiral, the default)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A recorded simulated flight (commit at 0.2 s, then alignment and descent)."""
    return record_simulated_flight(tmp_path_factory.mktemp("flight"), 6.0, SMALL_CAMERA)


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _check_commands(records):
    """Every logged setpoint finite, within the landing limits, or in SEARCH within the spiral's speed."""
    cmds = [(r["state"], np.array(r["command_body_frd"])) for r in records if "command_body_frd" in r]
    for state, v in cmds:
        assert np.all(np.isfinite(v))
        # the log rounds to 5 decimals; the link itself refuses anything over the limit
        v_xy_max = SEARCH_SPEED if state == "SEARCH" else LIMITS[0]
        assert np.hypot(v[0], v[1]) <= v_xy_max + 2e-5 and abs(v[2]) <= LIMITS[1] + 2e-5
    return [v for state, v in cmds if state != "SEARCH"]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_dry_run_logs_the_whole_decision_chain_and_sends_nothing(tmp_path, flight, capsys, autopilot):
    """Without a flight controller every command the companion would send is logged, on either dialect.
    Was (PX4): every horizontal setpoint refused ("no ATTITUDE yet": offline none ever comes), so the log of
    a PX4 dry run showed no landing; now logged in MAV_FRAME_BODY_NED, the heading frame."""
    log = tmp_path / "onboard.jsonl"
    args = ["--set", "cloud.pixel_stride=1", "--set", f"execution.autopilot={autopilot}"]
    assert main(["onboard", "--source", str(flight), "--dry-run", "--log", str(log), *args]) == 0
    recs = _records(log)
    assert any(r.get("event") == "site_committed" for r in recs)
    summary = recs[-1]
    assert summary["event"] == "summary" and summary["dry_run"] is True  # "sent" meant logged only
    # the recording's end while commanding: the real run's failsafe, its hold logged as sent (a rehearsal)
    end = recs[-2]
    assert end["event"] == "source_ended" and end["hold_sent"] is True and end["state"] not in ("SEARCH", "TOUCHDOWN")
    assert summary["ended_by"] == "the source ended"
    assert [t[2] for t in summary["transitions"]][:2] == ["LOCKED", "ALIGN"]
    assert len(_check_commands(recs)) > 10
    commanded = [r for r in recs if "command_body_frd" in r]
    assert commanded and all(r["sent"] for r in commanded) and summary["refused"] == 0
    assert "dry run" in capsys.readouterr().out


def test_mavlink_path_against_the_simulated_autopilot(tmp_path, flight):
    from evland3d.config import SimVehicleConfig
    from evland3d.sim.autopilot import SimAutopilot, UdpAutopilotServer
    from evland3d.sim.vehicle import Vehicle

    vehicle = Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0])  # airborne, armed, GUIDED
    server = UdpAutopilotServer(SimAutopilot(vehicle))
    server.start(step_hz=50)
    try:
        log = tmp_path / "onboard.jsonl"
        assert (
            main(
                [
                    "onboard",
                    "--source",
                    str(flight),
                    "--mavlink",
                    f"udpout:127.0.0.1:{server.port}",
                    "--log",
                    str(log),
                    "--set",
                    "cloud.pixel_stride=1",
                    "--bench-replay",  # a recording commanding a (simulated) vehicle
                ]
            )
            == 0
        )
        recs = _records(log)
        sent = [r for r in recs if r.get("sent")]
        deadline = time.monotonic() + 2.0  # the server thread reads the last datagrams at its own pace
        while server.packets_received < len(sent) and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        server.stop()
    assert any(r.get("link_ok") and r.get("mode") == "GUIDED" for r in recs)
    assert len(sent) > 5
    _check_commands(recs)
    assert server.packets_received >= len(sent)  # the setpoints arrived
    assert np.linalg.norm(vehicle.velocity_world) > 0 or vehicle.landed  # the setpoints moved it


def test_log_survives_kill_9(tmp_path, flight):
    """Killed mid-run (the process still running, no summary yet): every line that was in the log just
    before the kill is there afterwards, unchanged, and every complete line parses."""
    log = tmp_path / "onboard.jsonl"
    exe = [sys.executable, "-m", "evland3d", "onboard", "--source", str(flight), "--dry-run", "--log", str(log)]
    proc = subprocess.Popen(exe, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 12):
        time.sleep(0.05)
    seen = log.read_text()
    assert proc.poll() is None  # still running: the kill lands mid-run
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    after = log.read_text()
    complete_seen = seen[: seen.rfind("\n") + 1]
    assert after.startswith(complete_seen)  # nothing written before the kill was lost
    lines = after.splitlines()
    assert len(complete_seen.splitlines()) >= 12
    parsed = [json.loads(line) for line in (lines if after.endswith("\n") else lines[:-1])]
    assert len(parsed) >= 12 and all("t" in r for r in parsed)
    assert not any(r.get("event") == "summary" for r in parsed)  # the run did not get to finish


def test_onboard_needs_a_flight_controller_or_dry_run(tmp_path, flight, capsys):
    assert main(["onboard", "--source", str(flight), "--log", str(tmp_path / "l.jsonl")]) == 2
    assert "--mavlink" in capsys.readouterr().err


def test_log_on_a_full_disk_is_one_error_line_exit_2(tmp_path, flight, capsys):
    assert main(["onboard", "--source", str(flight), "--dry-run", "--log", "/dev/full"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: /dev/full: cannot write the onboard log"), err


def _held_at_the_end(flight, root, extra_frames):
    """``flight`` with its last frame repeated ``extra_frames`` times at 10 Hz after its end.

    The repeats are one frozen image: the companion reads and skips each (and holds on stale frames), so a
    test that must stop the replay while it runs still finds it running on a loaded machine; the flight's
    own frames are unchanged.
    """
    root.mkdir()
    for item in flight.iterdir():
        if not item.name.endswith(".txt"):
            os.symlink(item, root / item.name)
    for name in ("depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt"):
        if not (flight / name).exists():
            continue
        lines = (flight / name).read_text().splitlines()
        last = lines[-1].split(" ", 1)
        t_end = float(last[0])
        held = [f"{t_end + 0.1 * (i + 1):.6f} {last[1]}" for i in range(extra_frames)]
        (root / name).write_text("\n".join(lines + held) + "\n")
    return root


def test_sigterm_holds_and_writes_the_final_summary_like_ctrl_c(tmp_path, flight):
    log = tmp_path / "onboard.jsonl"
    source = _held_at_the_end(flight, tmp_path / "rec", extra_frames=3000)
    exe = [
        sys.executable,
        "-m",
        "evland3d",
        "onboard",
        "--source",
        str(source),
        "--dry-run",
        "--log",
        str(log),
        "--set",
        "cloud.pixel_stride=1",
    ]
    proc = subprocess.Popen(exe, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:  # wait until it commands the landing
        text = log.read_text() if log.exists() else ""
        if "site_committed" in text and len(text.split("site_committed", 1)[1].splitlines()) >= 4:
            break
        time.sleep(0.005)  # the replay runs at full speed: about 20 ms a frame on an idle machine
    tail = log.read_text().splitlines()[-3:] if log.exists() else []
    assert proc.poll() is None, f"the replay ended before it was stopped; last records: {tail}"
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    recs = _records(log)
    stop = next(r for r in recs if r.get("event") == "interrupted")
    assert "SIGTERM" in stop["error"] and stop["state"] not in ("SEARCH", "TOUCHDOWN") and stop["hold_sent"] is True
    assert recs[-1]["event"] == "summary" and recs[-1]["interrupted"] is True


def test_a_recording_whose_every_frame_is_unusable_is_one_error_line_as_in_process(tmp_path, capsys):
    """Issue 14, fourth pass: `onboard --dry-run` on a recording whose every depth PNG is 8-bit printed
    "0 frames, final state SEARCH" and exited 0 with nothing on stderr, where `process` says it in one
    line and exits 2. Now the same line (the first frame's problem, the count of the others), exit 2;
    the log keeps every skip and the summary."""
    import shutil

    import cv2

    from evland3d.cli import main

    sample = Path(__file__).resolve().parents[1] / "sample_clouds" / "floor_boxes_tum"
    rec = tmp_path / "rec"
    shutil.copytree(sample, rec)
    for png in (rec / "depth").glob("*.png"):
        cv2.imwrite(str(png), np.zeros((480, 640), np.uint8))
    log = tmp_path / "onboard.jsonl"
    assert main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unsupported depth pixel type uint8" in err[0] and "more unusable frames" in err[0], err
    recs = _records(log)
    assert recs[-1]["event"] == "summary" and recs[-1]["frames"] == 0 and recs[-1]["skipped"] > 1
    assert main(["process", str(rec), "--out", str(tmp_path / "p"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == err[0]
