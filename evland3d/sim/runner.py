"""Closed-loop simulated flight: vehicle + autopilot + ray-cast camera + the search pipeline.

``simulate_flight`` flies the vehicle from its start position: an outward
square spiral at search altitude while every camera frame is fused into the
belief grid, until a site is committed (or the search time runs out), then a
descent onto the committed site, until touchdown. The companion's commands
reach the simulated autopilot as real MAVLink messages (in-process here; the
UDP path is ``sim.autopilot.UdpAutopilotServer``).

Descent: the execution phase of DESIGN.md step 7 (``execution.controller``):
ORB features tracked on the committed region, IBVS on their centroid,
body-frame velocity setpoints gated by the landing supervisor, LAND mode for
the last ``SupervisorLimits.land_handover_m``.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evland3d.config import Config, dump_config
from evland3d.errors import FrameError, OutputError
from evland3d.execution.controller import LandingController, world_to_body_frd
from evland3d.execution.mavlink_messages import COPTER_MODES, CompanionEncoder
from evland3d.pipeline import SitePipeline
from evland3d.sim.depth_camera import DepthCamera, NoiseModel, motion_blur
from evland3d.sim.recording import GRAVITY_MPS2, TumRecorder
from evland3d.sim.scenes import with_obstacle
from evland3d.sim.search import WaypointFollower, square_spiral
from evland3d.geometry.frames import DEFAULT_MOUNT
from evland3d.types import CameraIntrinsics, Candidate, Frame

log = logging.getLogger(__name__)

GUIDED_MODE = COPTER_MODES["GUIDED"]
LAND_MODE = COPTER_MODES["LAND"]

#: footprint overlap with terrain higher than this above the touchdown point is a crash
STEP_TOLERANCE_M = 0.05
CAMERA_HEIGHT_M = 0.15      # camera above the landing-gear contact point (the body origin)


def camera_mount() -> np.ndarray:
    """T_body_cam: the contract's downward mount, CAMERA_HEIGHT_M above the skids (FRD: -z is up)."""
    T = DEFAULT_MOUNT.copy()
    T[2, 3] = -CAMERA_HEIGHT_M
    return T


@dataclass
class FlightOutcome:
    """What landing.json reports (DESIGN.md "Contract: outputs")."""

    outcome: str
    selected_site: Candidate | None
    center_pixel: list[float] | None
    decision_time_s: float | None
    touchdown_world: np.ndarray | None
    duration_s: float
    max_lateral_speed_mps: float
    max_descent_speed_mps: float
    frames: int
    wall_time_s: float
    site_true_clearance_m: float | None
    reason: str

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    def to_json(self, extra: dict | None = None) -> dict:
        site = None
        if self.selected_site is not None:
            c = self.selected_site.to_json()
            site = {k: c[k] for k in ("region_id", "center_world", "radius_m", "belief")}
            site["center_pixel"] = self.center_pixel
        td = None if self.touchdown_world is None else [round(float(v), 4) for v in self.touchdown_world]
        err = None
        if self.touchdown_world is not None and self.selected_site is not None:
            err = round(float(np.linalg.norm(self.touchdown_world[:2] - self.selected_site.center_world[:2])), 4)
        out = {
            "outcome": self.outcome,
            "selected_site": site,
            "decision_time_s": None if self.decision_time_s is None else round(self.decision_time_s, 3),
            "touchdown_world": td,
            "touchdown_error_m": err,
            "max_lateral_speed_mps": round(self.max_lateral_speed_mps, 4),
            "max_descent_speed_mps": round(self.max_descent_speed_mps, 4),
            "duration_s": round(self.duration_s, 3),
            "reason": self.reason,
            "speeds_measured_from": "the vehicle slowing to the landing limits after the commit",
            "site_true_clearance_m": None if self.site_true_clearance_m is None
            else round(self.site_true_clearance_m, 4),
            "frames": self.frames,
            "wall_time_s": round(self.wall_time_s, 3),
            "real_time_factor": round(self.real_time_factor, 3),
        }
        out.update(extra or {})
        return out


def camera_intrinsics(cfg: Config) -> CameraIntrinsics:
    c = cfg.sim.camera
    return CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy)


def noise_model(cfg: Config) -> NoiseModel:
    c = cfg.sim.camera
    return NoiseModel(range_sigma_per_m2=c.range_sigma_per_m2, dropout_prob=c.dropout_prob,
                      edge_dropout_prob=c.edge_dropout_prob, flying_pixel_prob=c.flying_pixel_prob,
                      min_range_m=c.min_range_m, max_range_m=c.max_range_m,
                      attitude_jitter_deg=c.attitude_jitter_deg)


def image_motion_px(vehicle, T_world_cam: np.ndarray, T_body_cam: np.ndarray, depth_m: np.ndarray,
                    intr: CameraIntrinsics) -> np.ndarray:
    """(2,) pixels/s at the image centre: camera translation over the mean depth, plus rotation.

    For a point at depth Z, du/dt = -fx (v_x / Z) - fx w_y (optical frame, small angles).
    """
    v_cam = T_world_cam[:3, :3].T @ vehicle.velocity_world
    w_cam = T_body_cam[:3, :3].T @ vehicle.body_rates_rps
    valid = depth_m > 0
    Z = float(depth_m[valid].mean()) if np.any(valid) else 1.0
    du = -intr.fx * (v_cam[0] / Z + w_cam[1])
    dv = -intr.fy * (v_cam[1] / Z - w_cam[0])
    return np.array([du, dv])


def _ground(heights, x: float, y: float) -> float:
    """Surface height under (x, y); off the mesh (or a hole) the ground is far below."""
    z = float(heights.at(x, y))
    return z if math.isfinite(z) else -1e3


def simulate_flight(scene, cfg: Config, start_world: np.ndarray, seed: int, out_dir: str | Path,
                    record_dir: str | Path | None = None, progress: bool = False,
                    collector=None) -> FlightOutcome:
    """Fly one closed-loop landing in ``scene``; writes landing.json, trajectory.csv, config.yaml.

    ``collector`` (a ``diagnostics.collect.RunCollector``, only for ``--report``) sees
    every frame's result and the landing controller's steps; it changes nothing.
    """
    from evland3d.sim.autopilot import SimAutopilot
    from evland3d.sim.ground_truth import scene_ground_truth
    from evland3d.sim.vehicle import Vehicle

    mount = camera_mount()

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        dump_config(cfg, out / "config.yaml")
    except OSError as exc:
        raise OutputError(f"{out}: cannot write the results ({exc.strerror or exc.__class__.__name__})") from None
    wall0 = time.perf_counter()
    heights, clearance = scene_ground_truth(scene)
    radius = cfg.sim.vehicle.footprint_diameter_m / 2.0

    vehicle = Vehicle(cfg.sim.vehicle, np.asarray(start_world, float), yaw_rad=0.0, seed=seed,
                      ground_height_fn=lambda x, y: _ground(heights, x, y))
    autopilot = SimAutopilot(vehicle, range_fn=lambda p: float(p[2] - _ground(heights, p[0], p[1])),
                             land_speed_mps=cfg.ibvs.v_z_max_mps)
    enc = CompanionEncoder()
    camera = DepthCamera(camera_intrinsics(cfg), noise_model(cfg))
    rng = np.random.default_rng(seed)
    pipeline = SitePipeline(cfg)
    recorder = TumRecorder(record_dir, camera.intrinsics) if record_dir is not None else None

    dt = 1.0 / cfg.sim.step_hz
    frame_period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else dt
    steps_per_frame = max(1, int(round(frame_period / dt)))
    search = WaypointFollower(square_spiral(start_world[:2], cfg.sim.search.spiral_step_m),
                              float(start_world[2]), cfg.sim.search.speed_mps)
    controller = LandingController(cfg, camera.intrinsics, mount, search_speed_mps=cfg.sim.search.speed_mps)
    site: Candidate | None = None
    image_error = None
    aborts = 0
    intruder_due, intruder_used = None, False
    center_pixel = None
    decision_time = None
    landing_clock = None
    state = "SEARCH"
    outcome, reason = None, ""
    v_cmd = np.zeros(3)
    max_lat = max_desc = 0.0
    landing_phase = False
    n_frames = frames_skipped = 0
    now = 0.0
    prev_v = vehicle.state.velocity_world.copy()

    for msg in (enc.heartbeat(), enc.set_mode("GUIDED"), enc.arm(True)):
        autopilot.handle(msg, now)

    traj = open(out / "trajectory.csv", "w", newline="")
    writer = csv.writer(traj)
    writer.writerow(["time_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                     "cmd_fwd_mps", "cmd_right_mps", "cmd_down_mps", "state", "image_error_norm"])
    step = 0
    try:
        while outcome is None:
            s = vehicle.state
            if step % steps_per_frame == 0:
                T_cam = vehicle.T_world_cam(mount)
                want_color = recorder is not None or controller.site is not None   # lock-on from the frame after the commit
                rendered = camera.render(scene, T_cam, rng, with_color=want_color)
                if rendered.color is not None and cfg.sim.camera.motion_blur:
                    rendered.color = motion_blur(rendered.color, image_motion_px(
                        vehicle, T_cam, mount, rendered.depth_m, camera.intrinsics) * cfg.sim.camera.exposure_s)
                frame = Frame(index=n_frames, timestamp=now, source=f"sim:{scene.name}",
                              depth_m=rendered.depth_m, intrinsics=camera.intrinsics, T_world_cam=T_cam)
                if recorder is not None:
                    accel_world = (s.velocity_world - prev_v) / (dt * steps_per_frame) + [0.0, 0.0, GRAVITY_MPS2]
                    recorder.add(1000.0 + now, rendered.depth_m, rendered.color, T_cam,
                                 T_cam[:3, :3].T @ accel_world)
                prev_v = s.velocity_world.copy()
                n_frames += 1
                try:
                    result = pipeline.step(frame)
                except FrameError as exc:
                    frames_skipped += 1
                    # below the camera's minimum range in the last centimetres of LAND: expected
                    (log.debug if state == "TOUCHDOWN" else log.warning)("t=%.1f s: frame skipped: %s", now, exc)
                    result = None
                committed_now = (controller.site is None and controller.supervisor.state == "SEARCH"
                                 and result is not None and result.commit)
                if collector is not None and result is not None:
                    collector.on_frame(pipeline, frame, result, committed_now)
                if committed_now:
                    site = result.best
                    center_pixel = pipeline.site_pixel(site, frame, T_cam)
                    decision_time = now
                    landing_clock = (now, time.perf_counter())    # the landing phase's RTF from here
                    controller.commit(site, pipeline.region_cells(result.labels, site.region_id))
                    if cfg.sim.intruder_after_commit_s >= 0 and not intruder_used:
                        intruder_due, intruder_used = now + cfg.sim.intruder_after_commit_s, True
                    log.info("t=%.1f s: committed site at (%.2f, %.2f) m, radius %.2f m", now,
                             site.center_world[0], site.center_world[1], site.radius_m)
                # the companion's step at the camera rate: what a vehicle runs, bar the transport
                search_v = world_to_body_frd(search.command(s.position_world), s.yaw_rad)
                belief = None if controller.site is None else pipeline.site_belief(
                    controller.site.center_world, cfg.feasibility.rho_min_m)
                directive, info = controller.step(now, 0.0, rendered.color, rendered.depth_m, T_cam, True,
                                                  autopilot.mode == GUIDED_MODE, belief, search_v,
                                                  in_land=autopilot.mode == LAND_MODE)
                state = directive.state
                image_error = info.image_error
                if collector is not None:
                    collector.on_landing(now, state, controller, info, rendered.color)
                if (intruder_due is not None and now >= intruder_due):
                    c = site.center_world
                    scene = with_obstacle(scene, c[:2], cfg.sim.intruder_size_m, cfg.sim.intruder_height_m, c[2])
                    heights, clearance = scene_ground_truth(scene)    # the vehicle's ground follows
                    log.info("t=%.1f s: an obstacle drops onto the committed site at (%.2f, %.2f)", now, *c[:2])
                    intruder_due = None
                aborts += directive.release_site
                if directive.request_mode is not None:
                    autopilot.handle(enc.set_mode(directive.request_mode), now)
                v_cmd = np.zeros(3) if directive.velocity is None else directive.velocity
                if directive.velocity is not None:
                    autopilot.handle(enc.velocity_body(int(now * 1000), directive.velocity), now)
                if directive.landing_target:
                    autopilot.handle(enc.landing_target(int(now * 1e6), *info.landing_target), now)
                if state == "SEARCH" and now >= cfg.sim.search.time_limit_s:
                    outcome = "aborted" if aborts else "no_site"
                    reason = (f"no feasible site committed in {now:.0f} s of search"
                              + (f" ({aborts} abort(s))" if aborts else ""))
                    break
                if progress and n_frames % 50 == 0:
                    log.info("t=%.1f s state %s position (%.2f, %.2f, %.2f)", now, state, *s.position_world)

            autopilot.step(dt, now)
            now += dt
            step += 1
            s = vehicle.state
            lateral = float(np.linalg.norm(s.velocity_world[:2]))
            if state not in ("SEARCH", "ABORT") and not landing_phase and lateral <= cfg.ibvs.v_xy_max_mps:
                landing_phase = True      # slowed from search speed to the landing limits
            if landing_phase:
                max_lat = max(max_lat, lateral)
                max_desc = max(max_desc, float(-s.velocity_world[2]))
            writer.writerow([f"{now:.3f}", *(f"{v:.4f}" for v in s.position_world),
                             *(f"{v:.4f}" for v in s.velocity_world), *(f"{v:.4f}" for v in v_cmd), state,
                             "" if image_error is None else f"{image_error:.5f}"])
            terrain = heights.max_within(s.position_world[0], s.position_world[1], radius)
            if not s.landed and s.position_world[2] < terrain - STEP_TOLERANCE_M:
                outcome, reason = "crashed", f"footprint hit terrain {terrain:.2f} m high at t={now:.1f} s"
            elif s.landed and state in ("ALIGN", "DESCEND", "TOUCHDOWN"):
                ground = _ground(heights, *s.position_world[:2])
                if terrain - ground > STEP_TOLERANCE_M:
                    outcome, reason = "crashed", (f"touched down with the footprint over a "
                                                  f"{terrain - ground:.2f} m step")
                else:
                    outcome, reason = "landed", "touchdown"
            elif now >= cfg.sim.duration_limit_s:
                outcome, reason = "timeout", f"flight not finished after {now:.0f} s"
    finally:
        traj.close()
        if recorder is not None:
            recorder.close()
            clearance.save_npz(Path(record_dir) / "ground_truth.npz")

    s = vehicle.state
    touchdown = s.position_world.copy() if outcome in ("landed", "crashed") else None
    result = FlightOutcome(outcome, site, center_pixel, decision_time, touchdown, now, max_lat, max_desc,
                           n_frames, time.perf_counter() - wall0,
                           None if site is None else float(clearance.at(*site.center_world[:2])), reason)
    landing_rtf = None
    if landing_clock is not None and time.perf_counter() > landing_clock[1]:
        landing_rtf = round((now - landing_clock[0]) / (time.perf_counter() - landing_clock[1]), 3)
    extra = {"descent_controller": cfg.execution.mode, "landing_real_time_factor": landing_rtf,
             "scene": scene.name, "seed": seed, "start_world": [float(v) for v in start_world],
             "frames_skipped": frames_skipped, "aborts": aborts,
             "transitions": [[round(t.time_s, 2), t.from_state, t.to_state, t.reason]
                             for t in controller.supervisor.transitions]}
    (out / "landing.json").write_text(json.dumps(result.to_json(extra), indent=2) + "\n")
    return result
