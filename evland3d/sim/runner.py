"""``evland3d simulate``: the simulated vehicle and the onboard companion, one closed-loop flight.

``simulate_flight`` = :class:`~evland3d.sim.sitl.SimulatedVehicle` (scene,
vehicle, simulated ArduCopter on a loopback UDP port, ray-cast camera, the
judge) + the shipped companion step
(:class:`~evland3d.execution.companion.CompanionStep`) talking to it through a
:class:`~evland3d.execution.mavlink_link.MavlinkLink` on
``udpout:127.0.0.1:PORT``: real MAVLink 2 bytes, with every refusal,
heartbeat and link-timeout check of the link a vehicle uses. Lockstep in one
thread: render frame k, the companion step (its commands written to the
socket), the autopilot reads them, ``steps_per_frame`` physics steps (the
autopilot's telemetry written after each), frame k+1. Loopback UDP delivers
a datagram before ``sendto`` returns, so a seed gives the same flight on an
idle or a loaded machine.

Who flies the search is ``search.pattern`` (default ``spiral``: the
companion flies an outward square spiral at the start altitude until a site
is committed or ``search.time_limit_s``, as on a vehicle in GUIDED). Descent:
the execution phase of docs/design.md step 7 (``execution.controller``).
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evland3d.config import Config, dump_config
from evland3d.errors import OutputError
from evland3d.outputs import RunFolder, write_json_atomic
from evland3d.sim.sitl import SimulatedVehicle, camera_intrinsics, noise_model  # noqa: F401 (the last two: callers)
from evland3d.types import Candidate

log = logging.getLogger(__name__)


@dataclass
class FlightOutcome:
    """What landing.json reports (docs/design.md "Contract: outputs")."""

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
            "site_true_clearance_m": None
            if self.site_true_clearance_m is None
            else round(self.site_true_clearance_m, 4),
            "frames": self.frames,
            "wall_time_s": round(self.wall_time_s, 3),
            "real_time_factor": round(self.real_time_factor, 3),
        }
        out.update(extra or {})
        return out


def simulate_flight(
    scene,
    cfg: Config,
    start_world: np.ndarray,
    seed: int,
    out_dir: str | Path,
    record_dir: str | Path | None = None,
    progress: bool = False,
    collector=None,
) -> FlightOutcome:
    """Fly one closed-loop landing in ``scene``; writes landing.json, trajectory.csv, config.yaml and
    the companion's log onboard.jsonl.

    ``collector`` (a ``diagnostics.collect.RunCollector``, only for ``--report``) sees
    every frame's result and the landing controller's steps; it changes nothing.
    """
    from evland3d.execution.companion import CompanionStep, JsonLinesLog
    from evland3d.execution.mavlink_link import MavlinkLink, link_options

    folder = RunFolder(out_dir)  # locked for this flight; an earlier run's results removed
    out = folder.path
    try:
        dump_config(cfg, out / "config.yaml")
    except OutputError:
        folder.close()
        raise
    wall0 = time.perf_counter()
    world = SimulatedVehicle(scene, cfg, start_world, seed, record_dir)
    link = MavlinkLink(f"udpout:127.0.0.1:{world.server.port}", **link_options(cfg))
    record_log = JsonLinesLog(out / "onboard.jsonl")
    companion = CompanionStep(cfg, link, record_log, world.mount, clock=lambda: world.now, collector=collector)
    site: Candidate | None = None
    image_error = None
    aborts = 0
    intruder_due, intruder_used = None, False
    center_pixel = None
    site_crosscheck = None
    decision_time = None
    landing_clock = None
    outcome, reason = None, ""
    v_cmd = np.zeros(3)
    max_lat = max_desc = 0.0
    landing_phase = False

    # the companion's first HEARTBEAT tells the autopilot where to stream; its own comes back
    link.poll(world.now)
    world.poll()

    traj = open(out / "trajectory.csv", "w", newline="")
    writer = csv.writer(traj)
    writer.writerow(
        [
            "time_s",
            "x_m",
            "y_m",
            "z_m",
            "vx_mps",
            "vy_mps",
            "vz_mps",
            "cmd_fwd_mps",
            "cmd_right_mps",
            "cmd_down_mps",
            "state",
            "image_error_norm",
        ]
    )
    step = 0
    try:
        while outcome is None:
            if step % world.steps_per_frame == 0:
                controller = companion.controller
                # lock-on from the frame after the commit: colour is rendered for a committed site only
                frame = world.render(with_color=controller is not None and controller.site is not None)
                rec = companion.step(frame)  # the shipped step; its commands go out as MAVLink
                world.poll()  # ... and reach the autopilot at this frame's time
                now = world.now
                state = companion.state
                image_error = None if rec is None else rec.get("image_error")
                v_cmd = (
                    np.zeros(3)
                    if rec is None or "command_body_frd" not in rec
                    else np.asarray(rec["command_body_frd"], float)
                )
                if rec is not None and rec.get("event") == "site_committed":
                    site = companion.controller.site
                    site_crosscheck = rec.get("crosscheck")
                    center_pixel = rec.get("site_center_pixel")
                    decision_time = now
                    landing_clock = (now, time.perf_counter())  # the landing phase's RTF from here
                    if cfg.sim.intruder_after_commit_s >= 0 and not intruder_used:
                        intruder_due, intruder_used = now + cfg.sim.intruder_after_commit_s, True
                if intruder_due is not None and now >= intruder_due:
                    world.drop_obstacle(site.center_world)
                    intruder_due = None
                aborts += bool(rec is not None and rec.get("released_site"))
                if state == "SEARCH" and now >= cfg.search.time_limit_s:
                    outcome = "aborted" if aborts else "no_site"
                    reason = f"no feasible site committed in {now:.0f} s of search" + (
                        f" ({aborts} abort(s))" if aborts else ""
                    )
                    break
                if progress and world.frames % 50 == 0:
                    log.info("t=%.1f s state %s position (%.2f, %.2f, %.2f)", now, state, *world.vehicle.position_world)

            world.step()
            step += 1
            s = world.vehicle.state
            state = companion.state
            lateral = float(np.linalg.norm(s.velocity_world[:2]))
            if state not in ("SEARCH", "ABORT") and not landing_phase and lateral <= cfg.ibvs.v_xy_max_mps:
                landing_phase = True  # slowed from search speed to the landing limits
            if landing_phase:
                max_lat = max(max_lat, lateral)
                max_desc = max(max_desc, float(-s.velocity_world[2]))
            writer.writerow(
                [
                    f"{world.now:.3f}",
                    *(f"{v:.4f}" for v in s.position_world),
                    *(f"{v:.4f}" for v in s.velocity_world),
                    *(f"{v:.4f}" for v in v_cmd),
                    state,
                    "" if image_error is None else f"{image_error:.5f}",
                ]
            )
            verdict = world.judge(landing=state in ("ALIGN", "DESCEND", "TOUCHDOWN"))
            if verdict is not None:
                outcome, reason = verdict
    except BaseException as exc:
        companion.failsafe(f"{type(exc).__name__}: {exc}", event="companion_failed")
        raise
    finally:
        traj.close()
        try:
            if companion.failed is None:
                record_log.write(companion.summary())
        finally:
            record_log.close()
            link.close()
            world.close()

    now = world.now
    s = world.vehicle.state
    touchdown = s.position_world.copy() if outcome in ("landed", "crashed") else None
    result = FlightOutcome(
        outcome,
        site,
        center_pixel,
        decision_time,
        touchdown,
        now,
        max_lat,
        max_desc,
        world.frames,
        time.perf_counter() - wall0,
        None if site is None else world.site_clearance(site.center_world),
        reason,
    )
    landing_rtf = None
    if landing_clock is not None and time.perf_counter() > landing_clock[1]:
        landing_rtf = round((now - landing_clock[0]) / (time.perf_counter() - landing_clock[1]), 3)
    transitions = [] if companion.controller is None else companion.controller.supervisor.transitions
    extra = {
        "descent_controller": cfg.execution.mode,
        "landing_real_time_factor": landing_rtf,
        "scene": scene.name,
        "seed": seed,
        "start_world": [float(v) for v in start_world],
        "search_pattern": cfg.search.pattern,
        "autopilot": cfg.execution.autopilot,
        "crosscheck": site_crosscheck,
        "frames_skipped": companion.counts["skipped"],
        "aborts": aborts,
        "setpoints_sent": companion.counts["sent"],
        "setpoints_refused": companion.counts["refused"],
        "transitions": [[round(t.time_s, 2), t.from_state, t.to_state, t.reason] for t in transitions],
    }
    with folder:
        write_json_atomic(out / "landing.json", result.to_json(extra))
    return result
