"""`evland3d sitl` + `evland3d onboard --source sitl://...`: the shipped companion against the simulated vehicle,
over MAVLink 2 on UDP loopback and the camera socket, and the documented reactions when either side fails."""

from __future__ import annotations

import csv
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.evaluation.suite import SMALL_CAMERA
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.io.sitl import SitlReader
from evland3d.sim import scenes
from evland3d.sim.sitl import Sitl
from evland3d.sim.trajectory import TRAJECTORY_COLUMNS

PY = [sys.executable, "-m", "evland3d"]


def _sets(overrides):
    out = []
    for s in overrides:
        out += ["--set", s]
    return out


def start_sitl(tmp_path, scene="open_clutter", seed=3, extra=()):
    """`evland3d sitl` in lockstep on free ports; returns (process, companion port, gcs port, camera url)."""
    proc = subprocess.Popen(
        PY
        + [
            "sitl",
            scene,
            "--seed",
            str(seed),
            "--lockstep",
            "--companion-port",
            "0",
            "--gcs-port",
            "0",
            "--camera-port",
            "0",
            "--out",
            str(tmp_path / "sitl"),
            *_sets(SMALL_CAMERA),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    line = proc.stdout.readline()
    assert line.startswith("sitl: "), (line, proc.stderr.read() if proc.poll() is not None else "")
    words = line.split()
    companion = int(next(w for w in words if w.startswith("127.0.0.1:")).split(":")[1].rstrip(","))
    gcs = int(words[words.index("GCS") + 2].split(":")[1])
    camera = next(w for w in words if w.startswith("sitl://")).rstrip(",")
    return proc, companion, gcs, camera


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.slow
def test_onboard_flies_a_landing_against_sitl_over_udp_to_touchdown(tmp_path):
    sitl, companion_port, gcs_port, camera = start_sitl(tmp_path)
    gcs = MavlinkLink(f"udpout:127.0.0.1:{gcs_port}", system_id=255, component_id=190)
    try:
        # a ground station on the GCS port sees the vehicle (armed, GUIDED) before the companion comes
        deadline = time.monotonic() + 20
        while not (gcs.link_ok(time.monotonic()) and gcs.mode == "GUIDED") and time.monotonic() < deadline:
            gcs.poll(time.monotonic())
            time.sleep(0.05)
        assert gcs.link_ok(time.monotonic()) and gcs.mode == "GUIDED" and gcs.armed
        log = tmp_path / "onboard.jsonl"
        onboard = subprocess.run(
            PY
            + [
                "onboard",
                "--source",
                camera,
                "--mavlink",
                f"udpout:127.0.0.1:{companion_port}",
                "--log",
                str(log),
                *_sets(SMALL_CAMERA),
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert onboard.returncode == 0, onboard.stderr
        assert sitl.wait(timeout=60) == 0
    finally:
        gcs.close()
        if sitl.poll() is None:
            sitl.kill()
    recs = _records(log)
    assert any(r.get("event") == "site_committed" for r in recs)
    assert any(r.get("event") == "landed_and_disarmed" for r in recs)
    assert recs[-1]["event"] == "summary" and recs[-1]["state"] == "TOUCHDOWN" and recs[-1]["refused"] == 0
    assert "dry_run" not in recs[-1]
    assert "ended_by" not in recs[-1] and not any("hold_sent" in r for r in recs)  # touchdown: no failsafe
    # the server's own events are its output, at INFO: a normal flight's end is no warning
    served = sitl.stderr.read()
    assert "INFO evland3d.sim.sitl: sitl: landed (touchdown)" in served, served
    assert "WARNING" not in served, served
    verdict = json.loads((tmp_path / "sitl" / "sitl.json").read_text())
    assert verdict["outcome"] == "landed" and not verdict["armed"], verdict
    site = next(r["best"]["center_world"] for r in recs if r.get("event") == "site_committed")
    assert np.hypot(*(np.array(verdict["position_world"][:2]) - site[:2])) <= 0.10  # landed on the site


@pytest.mark.parametrize(
    "url, problem",
    [
        ("sitl://127.0.0.1:notaport", "bad port"),
        ("sitl://10.1.2.3:5599", "loopback only"),
        ("sitl:/127.0.0.1", "expected sitl://HOST:PORT"),
        (None, "cannot connect"),  # nothing listens there
    ],
)
def test_bad_sitl_address_is_one_error_line_exit_2(tmp_path, capsys, url, problem):
    if url is None:
        with socket.socket() as s:  # a port that was free a moment ago
            s.bind(("127.0.0.1", 0))
            url = f"sitl://127.0.0.1:{s.getsockname()[1]}"
    code = main(["onboard", "--source", url, "--dry-run", "--log", str(tmp_path / "l.jsonl")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("evland3d: error: "), err
    assert problem in err[0] and url.split("//")[-1].split(":")[0] in err[0]


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_sitl_that_dies_mid_flight_leaves_a_hold_a_record_and_one_error_line(tmp_path, autopilot):
    dialect = ["--set", f"execution.autopilot={autopilot}"]
    sitl, companion_port, _, camera = start_sitl(tmp_path, extra=dialect)
    log = tmp_path / "onboard.jsonl"
    onboard = subprocess.Popen(
        PY
        + [
            "onboard",
            "--source",
            camera,
            "--mavlink",
            f"udpout:127.0.0.1:{companion_port}",
            "--log",
            str(log),
            *_sets(SMALL_CAMERA),
            *dialect,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # commanding the descent: ALIGN after the commit at 0.2 s
            if log.exists() and sum('"ALIGN"' in line for line in log.read_text().splitlines()) >= 5:
                break
            time.sleep(0.1)
        sitl.send_signal(signal.SIGKILL)
        out, err = onboard.communicate(timeout=60)
    finally:
        for p in (sitl, onboard):
            if p.poll() is None:
                p.kill()
    lines = err.strip().splitlines()
    # the killed sitl's socket closes (FIN) or resets (RST), as the kernel has it: one line either way
    assert onboard.returncode == 2 and len(lines) == 1, err
    assert "closed the camera stream" in lines[0] or "camera stream failed" in lines[0], err
    *_, last, summary = _records(log)
    assert last["event"] == "source_failed" and last["state"] not in ("SEARCH", "TOUCHDOWN")
    assert last["hold_sent"] is True  # the hold went out before the companion stopped
    # then the run's summary: its record and its line before the error line (the sixth pass, F13)
    assert summary["event"] == "summary" and summary["ended_by"] == last["error"]
    assert out.strip().startswith("onboard: ") and out.strip().endswith(f"log: {log}")


@pytest.mark.slow
def test_a_companion_that_stops_answering_does_not_hang_the_sitl_and_guid_timeout_stops_the_vehicle(caplog):
    cfg = load_config(overrides=SMALL_CAMERA)
    scene = scenes.build_scene("flat_floor_with_boxes", seed=0)
    sitl = Sitl(
        scene,
        cfg,
        np.array([0.0, 0.0, 4.0]),
        0,
        companion_port=0,
        gcs_port=0,
        camera_port=0,
        lockstep=True,
        lockstep_timeout_s=1.0,
    )
    result = {}
    runner = threading.Thread(target=lambda: result.update(sitl.run()), daemon=True)
    caplog.set_level(logging.WARNING, logger="evland3d.sim.sitl")
    runner.start()
    reader = SitlReader(f"sitl://127.0.0.1:{sitl.camera_port}")
    link = MavlinkLink(f"udpout:127.0.0.1:{sitl.companion_port}", v_xy_max_mps=0.5)
    try:
        frames = reader.frames()
        for k, _frame in enumerate(frames):  # fly forward at 0.4 m/s for 3 s of simulated time
            link.poll(reader.clock())
            link.send_velocity_body(np.array([0.4, 0.0, 0.0]), 0.0, reader.clock())
            if k == 30:
                break  # ... then stop answering (the socket stays open)
        speed_at_stop = float(np.linalg.norm(sitl.world.vehicle.velocity_world[:2]))
        time.sleep(1.0 + 3.0 + 1.5)  # lockstep timeout, GUID_TIMEOUT (3 s), the stop
        speed_after = float(np.linalg.norm(sitl.world.vehicle.velocity_world[:2]))
        assert runner.is_alive()  # not hung: free-running on the wall clock
        t_sim = sitl.world.now
    finally:
        sitl.stop()
        runner.join(timeout=10)
        reader.close()
        link.close()
    assert speed_at_stop > 0.3  # it was flying the setpoints
    assert speed_after < 0.02  # GUID_TIMEOUT stopped it
    assert t_sim > 3.0 + 4.0  # simulated time went on without the companion
    assert any("did not answer" in r.getMessage() for r in caplog.records)
    assert not runner.is_alive() and result["outcome"] == "stopped"


def _lockstep_flight(tmp_path, name, out_dir=None):
    """3 s of flight: the sitl in a thread, the shipped onboard loop on its camera and companion port."""
    from evland3d.errors import SourceError
    from evland3d.execution.mavlink_link import link_options
    from evland3d.onboard import run_onboard

    cfg = load_config(overrides=SMALL_CAMERA + ["sim.duration_limit_s=3.0"])
    sitl = Sitl(
        scenes.build_scene("flat_floor_with_boxes", seed=2),
        cfg,
        np.array([0.0, 0.0, 4.0]),
        2,
        companion_port=0,
        gcs_port=0,
        camera_port=0,
        lockstep=True,
        out_dir=out_dir,
    )
    runner = threading.Thread(target=sitl.run, daemon=True)
    runner.start()
    reader = SitlReader(f"sitl://127.0.0.1:{sitl.camera_port}")
    link = MavlinkLink(f"udpout:127.0.0.1:{sitl.companion_port}", **link_options(cfg))
    log = tmp_path / f"{name}.jsonl"
    try:
        with pytest.raises(SourceError, match="closed the camera stream"):  # the sitl's time limit
            run_onboard(cfg, reader, link, log)
    finally:
        link.close()
        runner.join(timeout=30)
    return _records(log), sitl.summary()


@pytest.mark.slow
def test_lockstep_runs_are_the_same_whatever_the_timing(tmp_path):
    """Same seed, same flight: the companion's records (times on the simulator's clock, states, commands)
    and the vehicle's end state agree exactly between two lockstep runs, with load from the other run's
    leftovers and the test machine in between."""
    a, end_a = _lockstep_flight(tmp_path, "a")
    b, end_b = _lockstep_flight(tmp_path, "b")
    assert any(r.get("event") == "site_committed" for r in a)
    assert len([r for r in a if r.get("sent")]) > 10
    sum_a, sum_b = a.pop(), b.pop()  # the summary, then the source_failed record: they name the (OS-picked) port
    assert sum_a["event"] == sum_b["event"] == "summary"
    assert {**sum_a, "ended_by": None} == {**sum_b, "ended_by": None}
    last_a, last_b = a.pop(), b.pop()
    assert last_a["event"] == last_b["event"] == "source_failed" and last_a["state"] == last_b["state"]
    assert a == b and end_a == end_b


def test_sitl_writes_the_trajectory_of_simulate(tmp_path):
    """trajectory.csv from the sitl: simulate's columns (one writer), a row per physics step on the
    simulator's clock, ending where the summary says; the command columns are the companion's
    setpoints as the autopilot flew them and the state column the flight mode."""
    recs, end = _lockstep_flight(tmp_path, "t", out_dir=tmp_path / "sitl")
    with open(tmp_path / "sitl" / "trajectory.csv", newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert tuple(header) == TRAJECTORY_COLUMNS
    t = np.array([float(r[0]) for r in rows])
    np.testing.assert_allclose(np.diff(t), 1.0 / load_config().sim.step_hz, atol=1.5e-3)
    assert t[-1] == pytest.approx(end["duration_s"], abs=1e-3)
    np.testing.assert_allclose([float(v) for v in rows[-1][1:4]], end["position_world"], atol=1e-4)
    assert {r[10] for r in rows} == {"GUIDED"} and {r[11] for r in rows} == {""}
    by_time = {round(float(r[0]), 3): np.array([float(v) for v in r[7:10]]) for r in rows}
    sent = [r for r in recs if r.get("sent") and "command_body_frd" in r]
    assert len(sent) > 10
    for r in sent:  # the setpoint of the frame at t reaches the vehicle in the step after t
        step_after = round(r["t"] + 1.0 / load_config().sim.step_hz, 3)
        np.testing.assert_allclose(by_time[step_after], r["command_body_frd"], atol=2e-4)


# ------------------------------------------------- issue 14, fourth pass: PX4 free-running, the companion leaving


def _sitl_in_thread(autopilot="ardupilot", lockstep=True, out_dir=None, overrides=(), **kwargs):
    cfg = load_config(overrides=[*SMALL_CAMERA, f"execution.autopilot={autopilot}", *overrides])
    sitl = Sitl(
        scenes.build_scene("flat_floor_with_boxes", seed=0),
        cfg,
        np.array([0.0, 0.0, 4.0]),
        0,
        companion_port=0,
        gcs_port=0,
        camera_port=0,
        lockstep=lockstep,
        out_dir=out_dir,
        **kwargs,
    )
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(sitl.run()), daemon=True)
    runner.start()
    return sitl, runner, result


def _wait(cond, timeout_s, link=None):
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        if link is not None:
            link.poll(time.monotonic())
        time.sleep(0.01)
    return cond()


def test_a_free_running_px4_sitl_waits_in_hold_and_hands_the_companion_offboard_once_its_stream_runs(caplog):
    """Was: the free-running PX4 started in OFFBOARD with no stream, failed safe to POSCTL at t=1.02 s before any
    companion could connect, and the companion then waited for ever. PX4 needs the offboard signal before the
    switch (offboard docs, offboardCheck.cpp): the vehicle waits in Hold; the companion's link offers its
    zero-velocity stream to the armed vehicle on its own (``_offer_stream``: PX4 takes no setpoint outside
    OFFBOARD), and the operator switches once it has run a second. The link never asks for OFFBOARD here."""
    caplog.set_level(logging.INFO, logger="evland3d.sim.sitl")
    sitl, runner, _ = _sitl_in_thread("px4", lockstep=False, speedup=1.0)
    ap = sitl.world.autopilot
    link = MavlinkLink(f"udpout:127.0.0.1:{sitl.companion_port}", autopilot="px4")
    try:
        assert _wait(lambda: link.autopilot_mode is not None, 5.0, link)
        t_first = sitl.world.now
        assert link.autopilot_mode == "AUTO.LOITER" and not link.in_guided and link.setpoint_stream_active
        assert _wait(lambda: link.in_guided, 5.0, link), ap.px4_mode
        assert 1.0 <= sitl.world.now - t_first < 4.0  # PX4's "more than a second" of signal first
        assert not [c for c in link.sent if c.name == "COMMAND_LONG"]  # the switch was the operator's
        assert _wait(lambda: link.send_velocity_body(np.array([0.2, 0.0, 0.0]), 0.0, time.monotonic()), 2.0, link)
        assert _wait(lambda: sitl.world.vehicle.velocity_world[0] > 0.1, 10.0, link)  # the companion flies it
    finally:
        sitl.stop()
        runner.join(timeout=10)
        link.close()
    switched = [r.getMessage() for r in caplog.records if "the operator switched to OFFBOARD" in r.getMessage()]
    assert len(switched) == 1, [r.getMessage() for r in caplog.records]
    assert not any("POSCTL" in r.getMessage() for r in caplog.records)


def test_a_free_running_px4_sitl_says_once_that_it_waits_for_the_companions_stream(caplog):
    caplog.set_level(logging.INFO, logger="evland3d.sim.sitl")
    sitl, runner, _ = _sitl_in_thread("px4", lockstep=False, speedup=20.0)
    camera = socket.socket()  # a companion's camera that connects (and takes its first frame in its buffer) ...
    camera.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    camera.connect(("127.0.0.1", sitl.camera_port))
    try:  # ... and no MAVLink companion at all: nothing streams setpoints
        deadline = time.monotonic() + 20.0
        while sitl.world.now <= 14.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sitl.world.now > 14.0
    finally:
        sitl.stop()
        runner.join(timeout=10)
        camera.close()
    waits = [r for r in caplog.records if "waits in Hold" in r.getMessage()]
    assert len(waits) == 1 and waits[0].levelno == logging.WARNING
    assert sitl.world.autopilot.px4_mode == "AUTO.LOITER"


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_lockstep_simulates_the_vehicles_reaction_after_the_companion_leaves(tmp_path, autopilot):
    """Was: a lockstep sitl stood still once the camera client left, so trajectory.csv ended on the last setpoint
    and the vehicle's reaction (ArduPilot GUID_TIMEOUT, PX4 Hold) was never simulated."""
    sitl, runner, result = _sitl_in_thread(autopilot, out_dir=tmp_path / "o")
    reader = SitlReader(f"sitl://127.0.0.1:{sitl.camera_port}")
    link = MavlinkLink(f"udpout:127.0.0.1:{sitl.companion_port}", autopilot=autopilot, v_xy_max_mps=0.5)
    try:
        if autopilot == "px4":  # lockstep PX4 starts in OFFBOARD: the link's stream keeps it there
            link.poll(reader.clock())
        for k, _frame in enumerate(reader.frames()):
            link.poll(reader.clock())
            link.send_velocity_body(np.array([0.4, 0.0, 0.0]), 0.0, reader.clock())
            if k == 20:
                break
        left_at = reader.clock()
        if autopilot == "px4":
            assert link.final_hold(reader.clock())  # the companion's last act: the setpoint, then Hold
    finally:
        reader.close()  # the camera client leaves
        runner.join(timeout=20)
        link.close()
    assert not runner.is_alive()
    assert result["outcome"] == "companion_left" and result["companion_left_s"] == pytest.approx(left_at, abs=0.2)
    assert result["duration_s"] == pytest.approx(result["companion_left_s"] + 5.0, abs=0.15)
    saved = json.loads((tmp_path / "o" / "sitl.json").read_text())
    assert saved["outcome"] == "companion_left" and saved["companion_left_s"] == result["companion_left_s"]
    with open(tmp_path / "o" / "trajectory.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    t = np.array([float(r[0]) for r in rows])
    speed = np.hypot([float(r[4]) for r in rows], [float(r[5]) for r in rows])
    assert t[-1] == pytest.approx(result["duration_s"], abs=1e-3)
    assert speed[t < result["companion_left_s"]].max() > 0.3  # it was flying the setpoints
    assert speed[-1] < 0.02  # ... and the autopilot stopped it, on the record
    if autopilot == "ardupilot":  # GUID_TIMEOUT (3 s) zeroed the command, still in GUIDED
        assert rows[-1][10] == "GUIDED" and float(rows[-1][7]) == 0.0
    else:
        assert rows[-1][10] == "AUTO.LOITER"  # the Hold the companion asked for, not the offboard-loss POSCTL
        assert "POSCTL" not in {r[10] for r in rows}


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--address", "::1"], "--address ::1: IPv6 is not supported"),
        (["--address", "0.0.0.0"], "--address 0.0.0.0: the wildcard address"),
        (["--address", "nosuch.invalid"], "--address nosuch.invalid: cannot resolve the host name"),
        (["--address", "192.0.2.7"], "--address 192.0.2.7: not an address of this machine"),
        (["--gcs-out", "nosuch.invalid:14550"], "--gcs-out nosuch.invalid:14550: cannot resolve the host name"),
        (["--gcs-out", "[::1]:14550"], "--gcs-out [::1]:14550: IPv6 is not supported"),
        (["--gcs-out", "0.0.0.0:14550"], "--gcs-out 0.0.0.0:14550: the wildcard address is no destination"),
    ],
)
def test_every_sitl_address_option_is_checked_in_one_line_naming_it(argv, says, tmp_path, capsys):
    """`--address localhost` was called a wildcard by an internal class; `--address ::1` printed a
    `--mavlink udpout:::1:PORT` nothing can use; an unresolvable or IPv6 `--gcs-out` went nowhere in silence."""
    free = ["--companion-port", "0", "--gcs-port", "0", "--camera-port", "0"]
    assert main(["sitl", *free, *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"evland3d: error: {says}"), err
    assert "UdpAutopilotServer" not in err[0]


def test_a_host_name_of_the_loopback_is_the_loopback():
    sitl, runner, _ = _sitl_in_thread(address="localhost", gcs_out=("localhost", 14999))
    try:
        assert sitl.world.server.bind == "127.0.0.1"
        assert "--mavlink udpout:127.0.0.1:" in sitl.describe() and "GCS stream to 127.0.0.1:14999" in sitl.describe()
    finally:
        sitl.stop()
        runner.join(timeout=10)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_vehicle_disarmed_in_the_air_is_judged_a_fall_not_a_timeout(autopilot):
    """A GCS force-disarm in the air (the kill switch; MAV_CMD_COMPONENT_ARM_DISARM, param2 21196): the
    simulated vehicle falls. Was: a fall onto flat ground is no landing (no descent under way), so the
    judge waited for sim.duration_limit_s and said "timeout" (onto a slope: "footprint hit terrain", not
    why). Now: "crashed", naming the height it fell from and when."""
    from pymavlink.dialects.v20 import common as M

    from evland3d.sim.autopilot import FORCE_DISARM_MAGIC
    from evland3d.sim.sitl import SimulatedVehicle

    cfg = load_config(overrides=[f"execution.autopilot={autopilot}"], simulating=True)
    world = SimulatedVehicle(scenes.build_scene("flat_floor_with_boxes", seed=0), cfg, (0.0, 0.0, 4.0), 0)
    try:
        kill = M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0
        )
        verdicts = []
        for k in range(int(10 * cfg.sim.step_hz)):  # 10 s simulated
            if k == 5:
                world.autopilot.handle(kill, world.now)
            world.step()
            verdict = world.judge(landing=False)
            if verdict is not None:
                verdicts.append((world.now, verdict))
                break
        assert not world.autopilot.armed
        assert verdicts, "no verdict in 10 s of a fall from 4 m"
        t, (outcome, reason) = verdicts[0]
        assert outcome == "crashed" and t < 2.0
        assert re.fullmatch(r"disarmed 4\.\d m above the ground at t=0\.\d s: fell", reason), reason
    finally:
        world.close()
