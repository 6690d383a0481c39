"""`evland3d simulate`: closed-loop flights, recordings that replay, determinism, bad scenes."""

import csv
import json
import logging
import os
import signal

import numpy as np
import pytest
from scenario_helpers import CAMERA_212X120

from evland3d.cli import main

#: a 424x240 camera (the D435 decimated) at full pixel use: the same ground sampling as the
#: default 848x480 at stride 2, four times fewer rays, so the flights stay fast
from evland3d.evaluation.suite import SMALL_CAMERA  # noqa: E402
from evland3d.sim.ground_truth import ClearanceMap


def simulate(tmp_path, name, scene, *extra, seed=0, record=None, fmt="tum", start=None):
    out = tmp_path / name
    argv = ["simulate", scene, "--seed", str(seed), "--out", str(out)]
    if start is not None:
        argv.append(f"--start={start}")
    if record:
        argv += ["--record", str(record), "--record-format", fmt]
    for s in SMALL_CAMERA + list(extra):
        argv += ["--set", s]
    assert main(argv) == 0
    return json.loads((out / "landing.json").read_text()), out


@pytest.mark.slow
def test_recorded_flight_replays_through_process_to_the_same_commit(tmp_path):
    rec = tmp_path / "rec"
    # the commit comes within a second: a 3 s flight is enough to replay it
    landing, out = simulate(tmp_path, "fly", "open_clutter", "sim.duration_limit_s=3.0", seed=3, record=rec)
    assert landing["outcome"] == "timeout" and landing["selected_site"] is not None
    for f in ("depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt", "camera.json", "ground_truth.npz"):
        assert (rec / f).is_file(), f
    assert (
        main(["process", str(rec), "--out", str(tmp_path / "replay"), "--no-progress", "--set", "cloud.pixel_stride=1"])
        == 0
    )
    d = json.loads((tmp_path / "replay" / "decision.json").read_text())
    assert d["status"] == "selected"
    committed_frame = round(landing["decision_time_s"] * 10)
    assert d["frame_index"] == committed_frame
    a, b = np.array(d["site"]["center_world"]), np.array(landing["selected_site"]["center_world"])
    r_a, r_b = d["site"]["radius_m"], landing["selected_site"]["radius_m"]
    # the same site: the replay's footprint (rho_min 0.55 m) lies inside the flown site's
    # inscribed disk, and the radii agree to a cell. Not the same cell: on a wide region many
    # cells are within a few cm of the deepest, and the recording's 1 mm depth quantisation
    # can move one boundary cell (seen: 0.3 m apart, radii 0.93 / 0.96 m)
    assert np.linalg.norm(a[:2] - b[:2]) <= r_b - 0.55
    assert abs(r_a - r_b) <= 0.1 + 1e-9
    gt = ClearanceMap.load_npz(rec / "ground_truth.npz")
    assert gt.at(*b[:2]) >= 0.475 and gt.at(*a[:2]) >= 0.475  # the vehicle's radius: truly safe sites


@pytest.mark.slow
def test_a_recorded_landing_ends_at_the_last_frame_that_saw_the_ground_and_replays_without_a_bad_frame(
    tmp_path, capsys, caplog
):
    """h9 finding 3: every recorded landing ended with the frame taken in the last 0.2 m of the descent (the
    camera 0.17 m over the site, below its 0.2 m minimum range: no depth at all), so ``process`` of a clean
    flight warned "skipping frame N: ... no valid depth in range" and "1 bad frame skipped". The recording now
    ends at the last frame that saw the ground (``SimulatedVehicle._landing_below_min_range``); the flight
    goes on to touchdown, and a replay of it warns of nothing."""
    import logging

    caplog.set_level(logging.WARNING)
    rec = tmp_path / "rec"
    landing, _ = simulate(tmp_path, "fly", "warehouse", record=rec)
    assert landing["outcome"] == "landed", landing["reason"]
    assert [r.getMessage() for r in caplog.records] == []  # the flight warned of nothing either
    lines = [ln for ln in (rec / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    assert 0 < landing["frames"] - len(lines) <= 3  # only the landing's last frames, below the minimum range
    assert main(["process", str(rec), "--out", str(tmp_path / "replay"), "--no-progress"]) == 0
    assert "bad frame" not in capsys.readouterr().out
    d = json.loads((tmp_path / "replay" / "decision.json").read_text())
    assert d["status"] == "selected" and d["frames_skipped"] == 0
    assert [r.getMessage() for r in caplog.records] == []


@pytest.mark.slow
def test_same_seed_same_flight(tmp_path):
    limit = "sim.duration_limit_s=6.0"  # search, commit and part of the descent
    a, out_a = simulate(tmp_path, "a", "flat_floor_with_boxes", limit, seed=2)
    b, out_b = simulate(tmp_path, "b", "flat_floor_with_boxes", limit, seed=2)
    for k in ("wall_time_s", "real_time_factor", "landing_real_time_factor"):
        a.pop(k), b.pop(k)
    assert a == b
    assert (out_a / "trajectory.csv").read_text() == (out_b / "trajectory.csv").read_text()


@pytest.mark.slow
def test_search_spiral_finds_the_only_feasible_site_out_of_view(tmp_path):
    """crates: small crates on rough ground, one 1.7 m pallet 2-3 m away, not under the start."""
    landing, out = simulate(tmp_path, "crates", "crates", seed=1)
    assert landing["outcome"] == "landed", landing["reason"]
    assert landing["decision_time_s"] > 1.0  # it had to fly to find it
    assert landing["site_true_clearance_m"] >= 0.475
    assert abs(landing["selected_site"]["center_world"][2] - 0.3) < 0.05  # on the pallet top
    assert landing["touchdown_error_m"] <= 0.10
    assert landing["max_lateral_speed_mps"] <= 0.25 + 1e-6
    assert landing["max_descent_speed_mps"] <= 0.30 + 1e-6
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    states = [r["state"] for r in rows]
    assert states[0] == "SEARCH" and "ALIGN" in states and "DESCEND" in states and states[-1] == "TOUCHDOWN"
    assert landing["descent_controller"] == "ibvs"
    errors = [float(r["image_error_norm"]) for r in rows if r["state"] == "DESCEND" and r["image_error_norm"]]
    assert len(errors) > 50 and max(errors) < 0.05 + 0.01  # descends only while aligned
    servoed = [
        float(r["image_error_norm"]) for r in rows if r["state"] in ("ALIGN", "DESCEND") and r["image_error_norm"]
    ]
    fifth = len(servoed) // 5
    assert np.median(servoed[-fifth:]) < 0.3 * np.median(servoed[:fifth])  # the error falls over the landing
    path = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows if r["state"] == "SEARCH"])
    assert np.ptp(path, axis=0).max() > 1.0  # it moved during the search


@pytest.mark.slow
def test_no_site_on_a_ramp_ends_the_search_at_its_time_limit(tmp_path):
    landing, _ = simulate(tmp_path, "ramp", "ramp", "search.time_limit_s=8.0")
    assert landing["outcome"] == "no_site" and landing["selected_site"] is None
    assert 8.0 <= landing["duration_s"] < 8.5


@pytest.mark.parametrize("content, problem", [(None, "no such"), (b"", "empty"), (b"hello, not a mesh\n", "")])
def test_bad_scene_file_exits_2_with_one_line(tmp_path, capsys, content, problem):
    path = tmp_path / "scene.ply"
    if content is not None:
        path.write_bytes(content)
    code = main(["simulate", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("evland3d: error: ")
    assert "scene.ply" in err[0] and problem in err[0].lower()


def test_unknown_scene_name_and_bad_start(tmp_path, capsys):
    assert main(["simulate", "nowhere", "--out", str(tmp_path / "o")]) == 2
    assert "unknown scene 'nowhere'" in capsys.readouterr().err
    assert main(["simulate", "ramp", "--start", "1,2", "--out", str(tmp_path / "o")]) == 2
    assert "--start" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["simulate", "sitl"])
@pytest.mark.parametrize("start", ["0,0,0", "0,0,-4", "0,0,0.1", "30,0,4"])
def test_a_start_on_under_or_off_the_scene_is_refused_before_anything_runs(tmp_path, capsys, command, start):
    """warehouse's floor under (0, 0) is 0.14 m high: on it, under it or beside the scene the flight
    could only wait for sim.duration_limit_s and report a timeout."""
    out = tmp_path / "o"
    assert main([command, "warehouse", "--start", start, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"evland3d: error: --start {start}: "), err
    problem = "outside the scene's ground" if start.startswith("30") else "above the scene's surface at (0.00, 0.00)"
    assert problem in err[0]
    assert not out.exists()  # refused before the output folder is touched


def test_start_check_accepts_the_default_start_and_any_height_over_a_pit():
    from evland3d.config import Config
    from evland3d.errors import EvlandError
    from evland3d.sim.scenes import build_scene
    from evland3d.sim.sitl import check_start, start_clearance_m

    cfg = Config()
    margin = start_clearance_m(cfg)
    assert margin >= 0.05  # the judge's tolerance; the camera 0.15 m up sees from 0.2 m
    heights = build_scene("warehouse", seed=0).ground_truth()[0]
    floor = heights.max_within(0.0, 0.0, cfg.sim.vehicle.footprint_diameter_m / 2)
    check_start(heights, cfg, [0.0, 0.0, cfg.sim.search.altitude_m])
    check_start(heights, cfg, [0.0, 0.0, floor + margin])
    with pytest.raises(EvlandError, match="--start"):
        check_start(heights, cfg, [0.0, 0.0, floor + 0.9 * margin])
    pit = build_scene("floor_with_pit", seed=0).ground_truth()[0]
    check_start(pit, cfg, [0.0, 0.0, -2.0])  # nothing under the footprint: nothing to start on


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_simulate_with_a_hold_and_an_interrupted_landing_json(tmp_path, capsys, monkeypatch, signum):
    """Stopped after rendering frame 14 (t = 1.4 s), after the commit: 130, one line, what was flown kept."""
    from evland3d.sim.sitl import SimulatedVehicle

    render = SimulatedVehicle.render

    def render_then_signal(self, with_color):
        frame = render(self, with_color)
        if self.frames == 15:
            os.kill(os.getpid(), signum)
        return frame

    monkeypatch.setattr(SimulatedVehicle, "render", render_then_signal)
    out = tmp_path / "o"
    argv = ["simulate", "open_clutter", "--seed", "3", "--out", str(out)]
    for s in SMALL_CAMERA:
        argv += ["--set", s]
    try:
        rc = main(argv)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    captured = capsys.readouterr()
    assert rc == 130
    assert captured.err.strip().splitlines() == ["evland3d: interrupted after 1.4 s simulated"], captured.err
    landing = json.loads((out / "landing.json").read_text())
    assert landing["interrupted"] is True and landing["outcome"] == "interrupted"
    assert landing["reason"] == f"{'Ctrl-C' if signum == signal.SIGINT else 'SIGTERM'} at t=1.4 s"
    assert landing["selected_site"] is not None and landing["decision_time_s"] < 1.4  # committed before
    assert landing["touchdown_world"] is None and landing["duration_s"] == 1.4
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 70 and float(rows[-1]["time_s"]) == 1.4  # 50 Hz physics up to the stop, whole rows
    records = [json.loads(line) for line in (out / "onboard.jsonl").read_text().splitlines()]
    stop = next(r for r in records if r.get("event") == "interrupted")
    assert stop["hold_sent"] is True  # commanding the landing: the hold is the last command
    assert records[-1]["event"] == "summary" and records[-1]["interrupted"] is True


def test_an_uninterrupted_flight_says_interrupted_false(tmp_path):
    landing, _ = simulate(tmp_path, "short", "warehouse", "sim.duration_limit_s=0.5")
    assert landing["interrupted"] is False and landing["outcome"] == "timeout"


def test_output_folder_that_is_a_file(tmp_path, capsys):
    (tmp_path / "taken").write_text("x")
    assert main(["simulate", "ramp", "--out", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "taken" in err[0] and "is a file, not a folder" in err[0]


@pytest.mark.slow
def test_obstacle_dropping_onto_the_site_aborts_climbs_and_lands_elsewhere(tmp_path):
    landing, out = simulate(tmp_path, "intruder", "open_clutter", "sim.intruder_after_commit_s=6.0", seed=3)
    moves = [(a, b) for _, a, b, _ in landing["transitions"]]
    assert ("ALIGN", "ABORT") in moves or ("DESCEND", "ABORT") in moves
    reason = next(r for _, a, b, r in landing["transitions"] if b == "ABORT")
    assert "belief" in reason
    assert landing["aborts"] == 1 and ("ABORT", "SEARCH") in moves
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    climb = [float(r["vz_mps"]) for r in rows if r["state"] == "ABORT"]
    assert max(climb) > 0.1  # it climbed (world z up)
    assert landing["outcome"] == "landed"
    first_site = (-0.45, -3.05)
    x, y, _ = landing["selected_site"]["center_world"]
    assert np.hypot(x - first_site[0], y - first_site[1]) > 0.6 + 0.55  # clear of the intruder
    assert landing["site_true_clearance_m"] >= 0.475


@pytest.mark.slow
def test_an_abort_low_in_the_descent_climbs_back_to_the_search_altitude_before_it_searches_sideways(tmp_path):
    """The intruder drops 20 s after the commit, when the descent is below 2 m: the abort climbs
    supervisor.abort_climb_m, then the search climbs straight up to its altitude before the spiral moves
    the vehicle (a sideways pass that low can meet a box the camera never looked along)."""
    landing, out = simulate(tmp_path, "low", "open_clutter", "sim.intruder_after_commit_s=20.0", seed=3)
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    search_z = float(rows[0]["z_m"])
    first_abort = next(i for i, r in enumerate(rows) if r["state"] == "ABORT")
    assert float(rows[first_abort]["z_m"]) < search_z - 2.0  # aborted low
    low = [r for r in rows[first_abort:] if r["state"] == "SEARCH" and float(r["z_m"]) < search_z - 0.4]
    assert len(low) > 20  # it searched from low: the case this test is about
    assert all(float(r["cmd_fwd_mps"]) == 0.0 == float(r["cmd_right_mps"]) for r in low)
    assert landing["outcome"] == "landed" and landing["aborts"] == 1
    assert landing["site_true_clearance_m"] >= 0.475


# ---------------------------------------------------------------- --record-format: a flight as a ROS bag


def _process(source, out):
    """``process SOURCE`` at the flight's pixel stride; its decision.json and the number of frames the reader has."""
    from evland3d.io.registry import open_source

    assert main(["process", str(source), "--out", str(out), "--no-progress", "--set", "cloud.pixel_stride=1"]) == 0
    with open_source(str(source)) as reader:
        frames = len(reader)
    return json.loads((out / "decision.json").read_text()), frames


def test_one_flight_recorded_as_tum_and_as_mcap_processes_to_the_same_decision(tmp_path):
    """The truth check of --record-format: the same seeded flight recorded both ways, then `process` of each
    (the commit comes at t = 0.2 s: a 0.5 s flight, 5 frames)."""
    runs = {}
    for fmt in ("tum", "mcap"):
        rec = tmp_path / f"rec_{fmt}"
        landing, _ = simulate(
            tmp_path, f"fly_{fmt}", "open_clutter", "sim.duration_limit_s=0.5", seed=3, record=rec, fmt=fmt
        )
        assert (rec / "ground_truth.npz").is_file()  # beside metadata.yaml in the bag's folder
        runs[fmt] = (landing, *_process(rec, tmp_path / f"p_{fmt}"))
    (l_tum, d_tum, n_tum), (l_mcap, d_mcap, n_mcap) = runs["tum"], runs["mcap"]
    assert l_tum["frames"] == l_mcap["frames"] == n_tum == n_mcap == 5
    assert d_tum["frames_processed"] == d_mcap["frames_processed"]
    assert d_tum["status"] == d_mcap["status"] == "selected" and d_tum["frame_index"] == d_mcap["frame_index"]
    a, b = np.array(d_tum["site"]["center_world"]), np.array(d_mcap["site"]["center_world"])
    assert np.linalg.norm(a[:2] - b[:2]) <= 0.1 + 1e-9  # within a cell (grid.resolution_m)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
@pytest.mark.parametrize("stop", ["SIGTERM", "failure"])
def test_a_flight_stopped_or_failing_mid_way_leaves_a_bag_that_process_reads(tmp_path, capsys, monkeypatch, fmt, stop):
    """The writer is closed (the bag's index and metadata written) whatever ends the flight: a stop signal
    after frame 5, or an exception out of the loop; `process` reads the frames that were flown."""
    from evland3d.sim.sitl import SimulatedVehicle

    render = SimulatedVehicle.render

    def render_then_stop(self, with_color):
        frame = render(self, with_color)
        if self.frames == 5:
            if stop == "SIGTERM":
                os.kill(os.getpid(), signal.SIGTERM)
            else:
                raise RuntimeError("the loop failed")
        return frame

    monkeypatch.setattr(SimulatedVehicle, "render", render_then_stop)
    rec = tmp_path / ("rec.bag" if fmt == "ros1" else "rec")
    argv = ["simulate", "warehouse", "--out", str(tmp_path / "o"), "--record", str(rec), "--record-format", fmt]
    for s in [*SMALL_CAMERA, "sim.camera.width=160", "sim.camera.height=120", "sim.camera.cx=80", "sim.camera.cy=60"]:
        argv += ["--set", s]
    try:
        if stop == "SIGTERM":
            assert main(argv) == 130
        else:
            with pytest.raises(RuntimeError, match="the loop failed"):  # a bug keeps its traceback
                main(argv)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    capsys.readouterr()
    assert main(["process", str(rec), "--out", str(tmp_path / "p"), "--no-progress"]) == 0
    from evland3d.io.registry import open_source

    with open_source(str(rec)) as reader:
        assert len(reader) == 5
        assert reader.read(4).T_world_cam is not None
    if fmt == "ros1":  # a .bag is one file: no ground truth beside it
        assert sorted(p.name for p in tmp_path.iterdir()) == ["o", "p", "rec.bag"]
    else:
        assert (rec / "ground_truth.npz").is_file()


#: the warehouse's site is under this start (x, y, z m): aligned within 3 s, the handover height 3 s later
OVER_THE_SITE = "-0.55,2.15,1.1"
TINY = CAMERA_212X120


def _land_request(kind, msg) -> bool:
    """``msg`` asks for the LAND role: ArduCopter LAND (custom mode 9), PX4 AUTO.LAND / AUTO.PRECLAND."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    if msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE:
        return msg.param2 == 9 if kind == "ardupilot" else (msg.param2 == 4 and msg.param3 in (6, 9))
    return msg.get_type() == "SET_MODE" and kind == "ardupilot" and msg.custom_mode == 9


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["denied", "lost"])
@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_a_land_handover_the_autopilot_refuses_or_never_gets_holds_asks_again_and_says_so(
    tmp_path, monkeypatch, caplog, kind, fault
):
    """The LAND handover refused (COMMAND_ACK DENIED, the mode left as it was: ArduPilot's
    ``GCS_MAVLINK::_set_mode_common``, PX4's ``Commander.cpp``) or its request lost (no answer at all): the
    companion is never in TOUCHDOWN ("LAND has the vehicle") while the autopilot reports GUIDED / OFFBOARD.
    It holds at the handover height (zero velocity, sent and taken in GUIDED / OFFBOARD), asks for LAND
    again every second, says once that LAND was not taken, and stays commanding, so any end of the run
    takes the failsafe hold. Both simulated autopilots, lockstep."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    import evland3d.execution.companion as companion_mod
    import evland3d.sim.autopilot as autopilot_mod
    from evland3d.execution.supervisor import LAND_NOT_TAKEN, WAITING_FOR_LAND

    real_make, land_asked = autopilot_mod.make_sim_autopilot, []

    def make(k, vehicle, **kw):
        ap = real_make(k, vehicle, **kw)
        handle = ap.handle

        def refusing(msg, now_s):
            if not _land_request(kind, msg):
                return handle(msg, now_s)
            land_asked.append((now_s, msg.get_type()))
            if fault == "denied":
                ap._ack(msg, getattr(msg, "command", M.MAVLINK_MSG_ID_SET_MODE), M.MAV_RESULT_DENIED)

        ap.handle = refusing
        return ap

    steps = []
    real_init = companion_mod.CompanionStep.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        steps.append(self)

    monkeypatch.setattr(autopilot_mod, "make_sim_autopilot", make)
    monkeypatch.setattr(companion_mod.CompanionStep, "__init__", init)
    caplog.set_level(logging.WARNING)
    landing, out = simulate(
        tmp_path,
        "land",
        "warehouse",
        f"execution.autopilot={kind}",
        "sim.duration_limit_s=10",
        *TINY,
        start=OVER_THE_SITE,
    )
    assert landing["outcome"] == "timeout", landing["reason"]  # neither landed nor crashed: held
    recs = [json.loads(line) for line in (out / "onboard.jsonl").read_text().splitlines()]
    frames = [r for r in recs if "state" in r and "frame_index" in r]
    assert "TOUCHDOWN" not in {r["state"] for r in frames}
    waiting = [r for r in frames if r["reason"] in (WAITING_FOR_LAND, LAND_NOT_TAKEN)]
    assert len(waiting) >= 20 and waiting[-1] is frames[-1]
    for r in waiting:  # held in the companion's mode, every hold taken by the link
        assert r["state"] == "DESCEND" and r["mode"] == "GUIDED" and r["command_body_frd"] == [0, 0, 0] and r["sent"]
    asked = sorted({round(t, 2) for t, _ in land_asked})
    assert len(asked) >= 3 and min(np.diff(asked)) >= 1.0 - 0.03  # asked again, once a second
    with open(out / "trajectory.csv") as f:
        z = [float(r["z_m"]) for r in csv.DictReader(f) if float(r["time_s"]) >= waiting[0]["t"] + 1.5]
    assert max(z) - min(z) < 0.03  # holding, not descending on the last setpoint
    said = [r.getMessage() for r in caplog.records if "has not taken LAND" in r.getMessage()]
    assert len(said) == 1 and "holding and asking again; the pilot may land" in said[0]
    assert steps[-1].state == "DESCEND" and steps[-1].commanding  # a run's end here takes the failsafe hold
