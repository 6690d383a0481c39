"""The precision-landing mode (``execution.mode=landing_target``): LANDING_TARGET to ArduPilot's LAND.

The chain under test: tracked centroid pixel -> line-of-sight angles through the camera
mount (``landing_target_angles``) -> ArduPilot's own line of sight (-tan(angle_y),
tan(angle_x), 1) in body FRD -> the vehicle steering onto the target while LAND descends.
"""

import json
import math

import numpy as np
import pytest

from evland3d.cli import main
from evland3d.config import SimVehicleConfig
from evland3d.execution.controller import landing_target_angles
from evland3d.execution.mavlink_messages import CompanionEncoder
from evland3d.execution.supervisor import ABORT, ALIGN, DESCEND, HOLD, SEARCH, TOUCHDOWN, LandingSupervisor, Observation
from evland3d.geometry.camera import project
from evland3d.geometry.frames import DEFAULT_MOUNT, rotation_world_body
from evland3d.sim.autopilot import LAND, SimAutopilot
from evland3d.sim.vehicle import Vehicle
from evland3d.types import CameraIntrinsics

INTR = CameraIntrinsics(width=848, height=480, fx=424.0, fy=424.0, cx=424.0, cy=240.0)


def ardupilot_los_body(angle_x, angle_y):
    """AC_PrecLand_Companion: the unit line of sight in body FRD from LANDING_TARGET's angles."""
    los = np.array([-math.tan(angle_y), math.tan(angle_x), 1.0])
    return los / np.linalg.norm(los)


def test_default_mount_angles_are_the_pixel_offsets_over_the_focal_length():
    u, v = 600.0, 100.0
    ax, ay, d = landing_target_angles((u, v), INTR, DEFAULT_MOUNT, 3.0)
    assert ax == pytest.approx(math.atan((u - INTR.cx) / INTR.fx))
    assert ay == pytest.approx(math.atan((v - INTR.cy) / INTR.fy))
    ray = np.array([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, 1.0])
    assert d == pytest.approx(3.0 * np.linalg.norm(ray))
    # right of the image centre = body right; above it = towards the nose
    los = ardupilot_los_body(ax, ay)
    assert los[1] > 0 and los[0] > 0
    assert landing_target_angles((u, v), INTR, DEFAULT_MOUNT, None)[2] == 0.0  # rangefinder instead


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 180.0, -37.0])
def test_angles_rebuild_the_true_body_direction_for_any_mount_yaw(yaw_deg):
    """A camera turned about the body's down axis: ArduPilot's LOS still points at the target."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    mount = DEFAULT_MOUNT.copy()
    mount[:3, :3] = turn @ DEFAULT_MOUNT[:3, :3]
    target_body = np.array([0.7, -0.4, 3.0])  # forward, right, down (m)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = mount[:3, :3]  # body = world here, only to project
    uv = project(target_body, T_world_cam, INTR)
    ax, ay, d = landing_target_angles(uv, INTR, mount, float((mount[:3, :3].T @ target_body)[2]))
    assert ardupilot_los_body(ax, ay) == pytest.approx(target_body / np.linalg.norm(target_body), abs=1e-9)
    assert d == pytest.approx(np.linalg.norm(target_body))


def test_no_ray_below_the_horizon_gives_no_target():
    up = DEFAULT_MOUNT.copy()
    up[:3, :3] = np.diag([1.0, 1.0, -1.0]) @ DEFAULT_MOUNT[:3, :3]  # a camera looking up
    assert landing_target_angles((424.0, 240.0), INTR, up, 2.0) is None


def test_sim_autopilot_in_land_steers_onto_the_target_from_the_angles():
    """End to end through the message: a target 0.8 m north-west of the vehicle is where it lands."""
    target = np.array([0.5, 0.6, 0.0])  # world NWU, on the ground
    vehicle = Vehicle(SimVehicleConfig(), [0.0, 0.0, 3.0], yaw_rad=0.4)
    ap = SimAutopilot(vehicle, range_fn=lambda p: float(p[2]), land_speed_mps=0.3)
    enc = CompanionEncoder()
    for msg in (enc.heartbeat(), enc.set_mode("GUIDED"), enc.arm(True), enc.set_mode("LAND")):
        ap.handle(msg, 0.0)
    assert ap.mode == LAND
    t, dt = 0.0, 0.02
    while not vehicle.landed and t < 30.0:
        if round(t / dt) % 5 == 0 and vehicle.state.position_world[2] > 0.6:  # the camera at 10 Hz
            s = vehicle.state
            T_world_body = np.eye(4)
            T_world_body[:3, :3] = rotation_world_body(s.roll_rad, s.pitch_rad, s.yaw_rad)
            T_world_body[:3, 3] = s.position_world
            T_world_cam = T_world_body @ DEFAULT_MOUNT
            uv = project(target, T_world_cam, INTR)
            depth = float((np.linalg.inv(T_world_cam) @ np.append(target, 1.0))[2])
            ax, ay, d = landing_target_angles(uv, INTR, DEFAULT_MOUNT, depth)
            ap.handle(enc.landing_target(int(t * 1e6), ax, ay, d), t)
        ap.step(dt, t + dt)
        t += dt
    assert vehicle.landed
    assert np.hypot(*(vehicle.state.position_world[:2] - target[:2])) < 0.08


def obs(t, **kw):
    base = dict(
        now_s=t,
        frame_age_s=0.05,
        link_ok=True,
        in_guided=True,
        committed=True,
        locked=True,
        aligned=True,
        servo_velocity=np.array([0.02, 0.0, 0.3]),
        site_belief=0.95,
        height_m=3.0,
    )
    base.update(kw)
    return Observation(**base)


def to_precision_descent(sup):
    assert sup.step(obs(0.0, committed=False)).state == SEARCH
    sup.step(obs(0.1, locked=False))
    d = sup.step(obs(0.2, aligned=False))
    assert d.state == ALIGN and d.velocity[2] == 0.0  # aligns in GUIDED first, no descent
    d = sup.step(obs(0.3))
    assert d.state == DESCEND and d.request_mode == "LAND" and d.velocity is None and d.landing_target
    d = sup.step(obs(0.4, in_guided=False, in_land=True))
    assert d.state == DESCEND and d.landing_target and d.velocity is None
    return sup


def test_supervisor_precision_descent_streams_targets_and_lets_land_finish():
    sup = to_precision_descent(LandingSupervisor(precision_landing=True))
    d = sup.step(obs(5.0, in_guided=False, in_land=True, height_m=0.5))
    assert d.state == TOUCHDOWN and d.velocity is None and not d.landing_target and d.request_mode is None


def test_supervisor_waits_in_guided_until_land_is_reported():
    sup = LandingSupervisor(precision_landing=True)
    sup.step(obs(0.0, committed=False)), sup.step(obs(0.1, locked=False)), sup.step(obs(0.2))
    d = sup.step(obs(0.3))  # still reported as GUIDED: hold; asked again once LAND_ASK_EVERY_S has passed
    assert d.state == DESCEND and d.request_mode is None and np.all(d.velocity == 0) and d.reason == "waiting for LAND"
    d = sup.step(obs(1.2))
    assert d.state == DESCEND and d.request_mode == "LAND" and np.all(d.velocity == 0)


def test_short_track_loss_sends_no_target_long_loss_takes_guided_back_and_holds():
    sup = to_precision_descent(LandingSupervisor(precision_landing=True))
    d = sup.step(obs(1.0, in_guided=False, in_land=True, track_lost=True))
    assert d.state == DESCEND and not d.landing_target and d.velocity is None
    d = sup.step(obs(1.4, in_guided=False, in_land=True, track_lost=True))
    assert d.state == HOLD and d.request_mode == "GUIDED" and np.all(d.velocity == 0)
    d = sup.step(obs(1.5, in_guided=False, in_land=True, track_lost=True))  # mode change not reported yet
    assert d.state == HOLD and d.request_mode == "GUIDED" and d.velocity is None and not d.release_site
    d = sup.step(obs(1.6, aligned=False))  # GUIDED again, re-acquired
    assert d.state == ALIGN and d.velocity[2] == 0.0


def test_belief_drop_in_land_takes_guided_back_then_climbs_the_full_metre():
    sup = to_precision_descent(LandingSupervisor(precision_landing=True, v_z_max_mps=0.3))
    d = sup.step(obs(2.0, in_guided=False, in_land=True, site_belief=0.2))
    assert d.state == ABORT and d.release_site and d.request_mode == "GUIDED" and d.velocity is None
    d = sup.step(obs(2.1, in_guided=False, in_land=True, committed=False))
    assert d.state == ABORT and d.request_mode == "GUIDED" and d.velocity is None
    d = sup.step(obs(3.0, committed=False, height_m=None))  # GUIDED back: the climb starts now
    assert d.state == ABORT and d.velocity[2] < 0
    d = sup.step(obs(6.2, committed=False, height_m=None))  # 1 m at 0.3 m/s: 3.33 s from t=3.0
    assert d.state == ABORT and d.velocity[2] < 0
    assert sup.step(obs(6.4, committed=False, height_m=None)).state == SEARCH


def test_pilot_taking_over_during_the_precision_descent_is_handed_back():
    sup = to_precision_descent(LandingSupervisor(precision_landing=True))
    d = sup.step(obs(2.0, in_guided=False, in_land=False))  # LOITER, say
    assert d.state == ABORT and d.velocity is None and d.release_site and not d.landing_target


def test_the_pilot_taking_over_while_an_abort_waits_for_guided_is_left_alone_and_the_climb_waits():
    """The belief falls in LAND (GUIDED asked for, the climb owed), then the autopilot reports LOITER (the
    pilot took over before GUIDED came): GUIDED is no longer asked for (was: asked again at every frame,
    taking the vehicle back from the pilot, **fixed**); the climb is flown when the pilot gives GUIDED back."""
    sup = to_precision_descent(LandingSupervisor(precision_landing=True, v_z_max_mps=0.3))
    d = sup.step(obs(2.0, in_guided=False, in_land=True, site_belief=0.2))
    assert d.state == ABORT and d.request_mode == "GUIDED"
    for t in (2.1, 3.0, 5.0, 9.0):  # LOITER: the pilot's
        d = sup.step(obs(t, in_guided=False, in_land=False, committed=False))
        assert d.state == ABORT and d.request_mode is None and d.velocity is None
    d = sup.step(obs(10.0, committed=False, height_m=None))  # GUIDED given back: the climb starts now
    assert d.state == ABORT and d.velocity[2] == -0.3
    assert sup.step(obs(13.2, committed=False, height_m=None)).state == ABORT  # 3.33 s from t=10
    assert sup.step(obs(13.4, committed=False, height_m=None)).state == SEARCH


def test_unknown_execution_mode_is_refused(capsys):
    assert main(["simulate", "--set", "execution.mode=autoland"]) == 2
    err = capsys.readouterr().err
    assert "execution.mode" in err and "landing_target" in err


@pytest.mark.slow
def test_simulated_flight_lands_by_precision_landing(tmp_path):
    from test_simulate import SMALL_CAMERA

    out = tmp_path / "plnd"
    argv = ["simulate", "warehouse", "--seed", "0", "--out", str(out), "--set", "execution.mode=landing_target"]
    for s in SMALL_CAMERA:
        argv += ["--set", s]
    assert main(argv) == 0
    landing = json.loads((out / "landing.json").read_text())
    assert landing["outcome"] == "landed" and landing["descent_controller"] == "landing_target"
    moves = [(a, b, r) for _, a, b, r in landing["transitions"]]
    assert (ALIGN, DESCEND) in [(a, b) for a, b, _ in moves]
    assert any(b == TOUCHDOWN and "LAND finishes" in r for _, b, r in moves)
    assert landing["touchdown_error_m"] <= 0.10
    assert landing["site_true_clearance_m"] >= 0.475
    assert landing["max_descent_speed_mps"] <= 0.30 + 1e-6


@pytest.mark.slow
def test_onboard_dry_run_in_precision_mode_sends_landing_targets_not_setpoints_in_land(tmp_path):
    """The onboard loop over a recorded descent: after LAND is asked for, only LANDING_TARGETs go out."""
    from test_simulate import SMALL_CAMERA

    # started above the warehouse's site: aligned within a second, then 5 s of descent
    argv = [
        "simulate",
        "warehouse",
        "--start=-0.55,2.15,4.0",
        "--out",
        str(tmp_path / "sim"),
        "--record",
        str(tmp_path / "rec"),
        "--set",
        "sim.duration_limit_s=6.0",
    ]
    for s in SMALL_CAMERA:
        argv += ["--set", s]
    assert main(argv) == 0
    log = tmp_path / "onboard.jsonl"
    assert (
        main(
            [
                "onboard",
                "--source",
                str(tmp_path / "rec"),
                "--dry-run",
                "--log",
                str(log),
                "--set",
                "cloud.pixel_stride=1",
                "--set",
                "execution.mode=landing_target",
            ]
        )
        == 0
    )
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    i_land = next(i for i, r in enumerate(recs) if r.get("request_mode") == "LAND")
    i_back = next((i for i, r in enumerate(recs) if i > i_land and r.get("request_mode") == "GUIDED"), len(recs))
    in_land = recs[i_land + 1 : i_back]
    targets = [r["landing_target"] for r in in_land if "landing_target" in r]
    assert len(targets) >= 5
    for ax, ay, d in targets:
        assert abs(ax) < 0.5 and abs(ay) < 0.5 and d > 0.5  # near the image centre, metres away
    assert not any("command_body_frd" in r for r in in_land)  # LAND has the vehicle: no setpoints


def test_frames_lost_below_the_handover_height_let_land_finish_and_above_it_take_guided_back():
    """Verification pass: on PX4, frames about 1 s apart near the ground missed the handover sample; after
    touchdown they were "no valid depth" then frozen, and the stale-frame hold took the vehicle from
    AUTO.PRECLAND to OFFBOARD on the ground, armed. Below the handover height by now (the last height seen,
    LAND's descent at most v_z_max) LAND finishes alone; above it the stale frames still take GUIDED back."""
    for stale_at, state, mode in ((4.4, TOUCHDOWN, None), (1.0, HOLD, "GUIDED")):
        sup = to_precision_descent(LandingSupervisor(precision_landing=True, v_z_max_mps=0.3))
        d = sup.step(obs(0.5, in_guided=False, in_land=True, height_m=1.5))  # 1.5 m at t=0.5: LAND descends
        assert d.state == DESCEND
        d = sup.step(obs(stale_at, in_guided=False, in_land=True, frame_age_s=2.0, height_m=None))
        assert d.state == state and d.request_mode == mode and (d.velocity is None) == (mode is None), d
        d = sup.step(obs(stale_at + 0.1, in_guided=False, in_land=True, frame_age_s=2.1, height_m=None))
        assert d.request_mode in (None, "GUIDED") and (state != TOUCHDOWN or d.request_mode is None)
