"""The sixth hostile pass (issue 14), over the vehicle side: each finding through the guard of its class."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evland3d.config import load_config
from evland3d.errors import FrameError
from evland3d.io.registry import open_source
from evland3d.pipeline import SitePipeline

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _frames(n: int = 6):
    reader = open_source(str(SAMPLE))
    try:
        return [reader.read(i) for i in range(n)]
    finally:
        reader.close()


# -- F10: a pose that goes missing among posed frames ------------------------------------------------------


def test_a_frame_whose_pose_went_missing_is_skipped_not_fused_at_a_static_pose():
    """Frame 3's pose dropped (the autopilot's ATTITUDE late): it was fused at a static pose at the world
    origin, 4 m below the camera, and the static pose was cached for every later such frame."""
    frames = _frames()
    pipeline = SitePipeline(load_config(None))
    for f in frames[:3]:
        pipeline.step(f)
    layers = {k: v.copy() for k, v in pipeline.grid.layers.items()}
    frames[3].T_world_cam = None
    with pytest.raises(FrameError, match=r"frame 3 has no pose, and the frames fused before it had one"):
        pipeline.step(frames[3])
    for name, layer in layers.items():  # nothing of it reached the grid
        np.testing.assert_array_equal(pipeline.grid.layers[name], layer)
    assert pipeline.step(frames[4]).gravity_source == "pose"  # the next posed frame is fused as usual


def test_a_posed_frame_after_static_ones_is_not_mixed_onto_their_map():
    frames = _frames()
    for f in frames[:3]:
        f.T_world_cam = None
    pipeline = SitePipeline(load_config(None))
    for f in frames[:3]:
        assert pipeline.step(f).gravity_source in ("accelerometer", "ransac_plane")
    with pytest.raises(FrameError, match=r"frame 3 has a pose, but the frames fused before it had none"):
        pipeline.step(frames[3])


def test_a_live_link_without_the_autopilots_pose_skips_the_frame(rig, tmp_path):
    """onboard with a flight controller: a frame without its own pose takes the autopilot's; before any
    ATTITUDE (or more than 0.1 s after the last) there is none, and the frame is skipped, not placed."""
    from evland3d.execution.companion import CompanionStep, JsonLinesLog

    r = rig()  # a link to the simulated ArduPilot, not yet polled: no ATTITUDE
    frame = _frames(1)[0]
    frame.T_world_cam = None
    log_path = tmp_path / "l.jsonl"
    companion = CompanionStep(load_config(None), r.link, JsonLinesLog(log_path), clock=lambda: r.t)
    assert companion.step(frame) is None
    companion.record_log.close()
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    skipped = [x for x in records if x.get("event") == "frame_skipped"]
    assert skipped and "no pose from the autopilot for it" in skipped[0]["error"], records


# -- F2: the spiral search handed GUIDED low -------------------------------------------------------------


def _search_commands(tmp_path, z_m: float, n: int = 4) -> list[list[float]]:
    """The body-FRD commands an offline dry run's companion sends in SEARCH over frames posed at height ``z_m``."""
    from evland3d.execution.companion import CompanionStep, JsonLinesLog
    from evland3d.execution.mavlink_link import MavlinkLink

    cfg = load_config(None, ["belief.tau=0.999"])  # no commit: every frame a search frame
    log_path = tmp_path / f"l{z_m}.jsonl"
    t = [0.0]
    companion = CompanionStep(cfg, MavlinkLink(None, dry_run=True), JsonLinesLog(log_path), clock=lambda: t[0])
    for k, frame in enumerate(_frames(n)):
        frame.T_world_cam = frame.T_world_cam.copy()
        frame.T_world_cam[2, 3] = z_m
        t[0] = 0.1 * k
        companion.step(frame)
    companion.record_log.close()
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    return [r["command_body_frd"] for r in records if "command_body_frd" in r]


def test_a_search_handed_guided_below_its_floor_climbs_straight_up_first(tmp_path, caplog):
    """From 0.3 m and 1.2 m the spiral flew sideways at 0.5 m/s into a 2.44 m box: it was flown at the
    altitude it was handed. Below search.min_altitude_m (3 m) it now climbs first, at the landing's
    vertical limit (the link refuses, never clips, a faster climb)."""
    import logging

    caplog.set_level(logging.WARNING)
    low = _search_commands(tmp_path, 1.2)
    assert low, "no search command"
    for v in low:
        assert v[0] == 0.0 and v[1] == 0.0 and v[2] == pytest.approx(-0.30), low  # FRD: up is -z
    assert [r for r in caplog.records if "below search.min_altitude_m = 3 m" in r.getMessage()]
    high = _search_commands(tmp_path, 4.0)
    assert high and max(abs(v[0]) + abs(v[1]) for v in high) > 0.1, high  # at its floor and above: the spiral


# -- F3: a servo faster than the tracker can follow ---------------------------------------------------------


@pytest.mark.parametrize("speed", ["1.5", "2", "5"])
def test_a_servo_speed_the_tracker_cannot_follow_is_refused(speed):
    """ibvs.v_xy_max_mps 1.5 to 5 were accepted: the first alignment slid the tracked point 0.65 m off a warehouse
    site and the vehicle landed beside it on a 0.51 m box (at 1 m/s it landed 0.075 m from the centre)."""
    from evland3d.errors import ConfigError

    with pytest.raises(ConfigError, match=r"ibvs\.v_xy_max_mps.*\(0, 1\] m/s.*slides off the committed site"):
        load_config(None, [f"ibvs.v_xy_max_mps={speed}"])
    assert load_config(None, ["ibvs.v_xy_max_mps=1"]).ibvs.v_xy_max_mps == 1.0


# -- F6: a recording commanding a live vehicle ---------------------------------------------------------------


def test_a_recording_does_not_command_a_vehicle_without_bench_replay(tmp_path, capsys):
    """``onboard --source REC --mavlink LIVE`` replayed 8 s of another flight in 1.1 s and sent 80 setpoints to
    the live vehicle, without a word."""
    import socket

    from evland3d.cli import main

    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(0.2)
    log_path = tmp_path / "l.jsonl"
    url = f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"
    try:
        assert main(["onboard", "--source", str(SAMPLE), "--mavlink", url, "--log", str(log_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "a recording is not this vehicle's camera" in err[0], err
        assert "--dry-run" in err[0] and "--bench-replay" in err[0]
        assert not log_path.exists()
        received = b""
        try:
            while True:
                received += vehicle.recv(65536)
        except TimeoutError:
            pass
        from pymavlink.dialects.v20 import common as M

        parser = M.MAVLink(None)
        names = [m.get_type() for m in (parser.parse_buffer(received) or [])]
        assert "SET_POSITION_TARGET_LOCAL_NED" not in names and "COMMAND_LONG" not in names, names
    finally:
        vehicle.close()


# -- F11, F14: the simulator says what happened ----------------------------------------------------------------


def test_a_simulated_vehicle_that_left_the_scene_is_said_so_in_its_timeout():
    from evland3d.sim import scenes
    from evland3d.sim.sitl import SimulatedVehicle

    cfg = load_config(None, ["sim.duration_limit_s=1"])
    world = SimulatedVehicle(scenes.build_scene("flat_floor_with_boxes", seed=0), cfg, (0.0, 0.0, 4.0), 0)
    try:
        x1 = world.heights.extent[2]
        world.vehicle._s.position_world[0] = x1 + 2.0  # carried off the scene (as by a 50 m spiral leg)
        verdict = None
        while verdict is None:
            world.step()
            verdict = world.judge(landing=False)
        outcome, reason = verdict
        assert outcome == "timeout" and "the vehicle left the scene's ground at (" in reason, verdict
    finally:
        world.close()


def test_sitl_refuses_the_intruder_it_cannot_drop(capsys, tmp_path):
    from evland3d.cli import main

    assert main(["sitl", "--set", "sim.intruder_after_commit_s=8", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sitl cannot drop an obstacle after the commit" in err[0], err
    assert not (tmp_path / "s").exists()
