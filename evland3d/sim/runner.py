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

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evland3d.config import Config, dump_config
from evland3d.errors import OutputError
from evland3d.outputs import RunFolder, keep_marked_failed, write_json_atomic
from evland3d.signals import interrupted_outcome, stop_name, stop_reason
from evland3d.sim.sitl import (  # noqa: F401 (camera_intrinsics, noise_model: callers)
    SimulatedVehicle,
    camera_intrinsics,
    check_start,
    noise_model,
)
from evland3d.sim.trajectory import TrajectoryCsv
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


class FlightInterrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM or SIGHUP stopped :func:`simulate_flight` after it held the vehicle and wrote
    landing.json (``"outcome": "interrupted"``). ``result``: that :class:`FlightOutcome`;
    ``str(exc)``: what stopped it ("Ctrl-C", "SIGTERM", "SIGHUP")."""

    def __init__(self, stopped_by: str, result: FlightOutcome):
        super().__init__(stopped_by)
        self.result = result


def simulate_flight(
    scene,
    cfg: Config,
    start_world: np.ndarray,
    seed: int,
    out_dir: str | Path,
    record_dir: str | Path | None = None,
    progress: bool = False,
    collector=None,
    record_format: str = "tum",
) -> FlightOutcome:
    """Fly one closed-loop landing in ``scene``; writes landing.json, trajectory.csv, config.yaml and
    the companion's log onboard.jsonl.

    ``record_dir``: also record the camera stream there as ``record_format`` (``outputs.RECORD_FORMATS``:
    a TUM folder, or a ROS bag, finalised also when the flight is stopped or fails).
    ``collector`` (a ``diagnostics.collect.RunCollector``, only for ``--report``) sees
    every frame's result and the landing controller's steps; it changes nothing.

    Interrupted in flight (Ctrl-C; SIGTERM and SIGHUP within ``signals.sigterm_as_interrupt``):
    the companion holds, onboard.jsonl gets its ``interrupted`` record and the summary, landing.json
    what was known (``"outcome": "interrupted"``, ``"interrupted": true``), then
    :class:`FlightInterrupted` is raised.
    """
    from evland3d.execution.companion import CompanionStep, JsonLinesLog
    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.sim.ground_truth import scene_ground_truth

    check_start(scene_ground_truth(scene)[0], cfg, start_world)  # a refused start leaves the folder as it was
    folder = RunFolder(out_dir)  # locked for this flight; an earlier run's results removed
    out = folder.path
    try:
        dump_config(cfg, out / "config.yaml")
    except OutputError:
        folder.close()
        raise
    wall0 = time.perf_counter()
    world = link = None
    try:
        world = SimulatedVehicle(scene, cfg, start_world, seed, record_dir, record_format=record_format)
        link = MavlinkLink.for_config(cfg, f"udpout:127.0.0.1:{world.server.port}")
        record_log = JsonLinesLog(out / "onboard.jsonl")
    except BaseException:  # nothing flown: release what was opened, the folder's lock last
        if link is not None:
            link.close()
        if world is not None:
            world.close()
        folder.close()
        raise
    companion = CompanionStep(cfg, link, record_log, world.mount, clock=lambda: world.now, collector=collector)

    # the companion's first HEARTBEAT tells the autopilot where to stream; its own comes back
    link.poll(world.now)
    world.poll()

    flight = _Flight(cfg, world, companion, progress)
    trajectory = TrajectoryCsv(out / "trajectory.csv")
    stopped_by = None
    failed: OutputError | None = None
    try:
        flight.fly(trajectory)
    except KeyboardInterrupt as exc:  # the operator's stop: hold, keep what was flown
        stopped_by = stop_name(exc)
        log.info("interrupted (%s) at t=%.1f s: holding, writing what was flown", stopped_by, world.now)
        companion.failsafe(stop_reason(exc), event="interrupted")
        flight.outcome, flight.reason = interrupted_outcome(stopped_by, world.now)
    except OutputError as exc:  # a result file cannot be written (a full disk): hold, keep what was flown
        companion.failsafe(str(exc), event="companion_failed")
        failed = exc
    except BaseException as exc:
        companion.failsafe(f"{type(exc).__name__}: {exc}", event="companion_failed")
        raise
    finally:
        closing = _close_flight(companion, trajectory, record_log, link, world, stopped_by)
    failed = failed or closing
    if failed is not None and flight.outcome is None:  # cut short in flight (a verdict reached stays)
        flight.outcome, flight.reason = "failed", str(failed)

    result = flight.result(time.perf_counter() - wall0)
    extra = {**flight.landing_extra(scene, seed, start_world), "interrupted": stopped_by is not None}
    with folder:
        try:
            if failed is not None:  # as process keeps its decision: nothing claims a complete flight
                raise OutputError(keep_marked_failed(failed, out / "landing.json", result.to_json(extra), "the flight"))
            write_json_atomic(out / "landing.json", result.to_json(extra))
        except OutputError as exc:  # the flight's line is still said, before this one (h23 F9)
            exc.flight_result = result
            raise
    if stopped_by is not None:
        raise FlightInterrupted(stopped_by, result)
    return result


def _close_flight(companion, trajectory, record_log, link, world, stopped_by: str | None) -> OutputError | None:
    """Close what a flight opened, each whatever the others do (a full disk failing trajectory.csv's close used
    to skip the log's summary and the link's and the world's closes); the summary goes to the log when the
    companion did not fail (or was stopped). Returns the first result file that could not be written."""
    first: OutputError | None = None

    def each(close) -> None:
        nonlocal first
        try:
            close()
        except OutputError as exc:
            first = first or exc

    def summary() -> None:
        if companion.failed is None or stopped_by is not None:
            record = companion.summary()
            if stopped_by is not None:
                record["interrupted"] = True
            record_log.write(record)

    for close in (trajectory.close, summary, record_log.close, link.close, world.close):
        each(close)
    return first or record_log.gone  # the log removed or moved meanwhile (its close says nothing)


class _Flight:
    """The lockstep loop of one flight: frames through the companion, physics steps, the judge.

    It keeps what landing.json reports (the committed site, the aborts, the speeds of the
    landing phase, the outcome) and the companion's last command and image error for
    trajectory.csv. Only :func:`simulate_flight` uses it.
    """

    def __init__(self, cfg: Config, world: SimulatedVehicle, companion, progress: bool):
        self.cfg, self.world, self.companion, self.progress = cfg, world, companion, progress
        self.site: Candidate | None = None
        self.center_pixel = None
        self.site_crosscheck = None
        self.decision_time: float | None = None
        self.landing_clock: tuple[float, float] | None = None  # (simulated, wall) time of the commit
        self.aborts = 0
        self.intruder_due: float | None = None
        self.intruder_used = False
        self.outcome: str | None = None
        self.reason = ""
        self.command_body_frd = np.zeros(3)
        self.image_error: float | None = None
        self.max_lateral_mps = self.max_descent_mps = 0.0
        self.landing_phase = False

    def fly(self, trajectory: TrajectoryCsv) -> None:
        """Frame, then ``steps_per_frame`` physics steps (one trajectory row each), until the outcome."""
        step = 0
        while self.outcome is None:
            if step % self.world.steps_per_frame == 0 and not self._frame():
                break
            self._physics_step(trajectory)
            step += 1

    def _frame(self) -> bool:
        """Render, the shipped companion step (its commands go out as MAVLink), their effects;
        False once the search has run out of time."""
        world, companion, cfg = self.world, self.companion, self.cfg
        controller = companion.controller
        # lock-on from the frame after the commit: colour is rendered for a committed site only
        frame = world.render(with_color=controller is not None and controller.site is not None)
        rec = companion.step(frame)
        world.poll()  # ... and reach the autopilot at this frame's time
        now = world.now
        state = companion.state
        self.image_error = None if rec is None else rec.get("image_error")
        self.command_body_frd = (
            np.zeros(3) if rec is None or "command_body_frd" not in rec else np.asarray(rec["command_body_frd"], float)
        )
        if rec is not None and rec.get("event") == "site_committed":
            self._committed(rec, now)
        if self.intruder_due is not None and now >= self.intruder_due:
            world.drop_obstacle(self.site.center_world)
            self.intruder_due = None
        self.aborts += bool(rec is not None and rec.get("released_site"))
        if state == "SEARCH" and now >= cfg.search.time_limit_s:
            self.outcome = "aborted" if self.aborts else "no_site"
            self.reason = f"no feasible site committed in {now:.0f} s of search" + (
                f" ({self.aborts} abort(s))" if self.aborts else ""
            )
            return False
        if self.progress and world.frames % 50 == 0:
            log.info("t=%.1f s state %s position (%.2f, %.2f, %.2f)", now, state, *world.vehicle.position_world)
        return True

    def _committed(self, rec: dict, now: float) -> None:
        self.site = self.companion.controller.site
        self.site_crosscheck = rec.get("crosscheck")
        self.center_pixel = rec.get("site_center_pixel")
        self.decision_time = now
        self.landing_clock = (now, time.perf_counter())  # the landing phase's RTF from here
        if self.cfg.sim.intruder_after_commit_s >= 0 and not self.intruder_used:
            self.intruder_due, self.intruder_used = now + self.cfg.sim.intruder_after_commit_s, True

    def _physics_step(self, trajectory: TrajectoryCsv) -> None:
        """One physics step, the landing phase's speeds, the trajectory row, the judge."""
        world = self.world
        world.step()
        s = world.vehicle.state
        state = self.companion.state
        lateral = float(np.linalg.norm(s.velocity_world[:2]))
        if state not in ("SEARCH", "ABORT") and not self.landing_phase and lateral <= self.cfg.ibvs.v_xy_max_mps:
            self.landing_phase = True  # slowed from search speed to the landing limits
        if self.landing_phase:
            self.max_lateral_mps = max(self.max_lateral_mps, lateral)
            self.max_descent_mps = max(self.max_descent_mps, float(-s.velocity_world[2]))
        trajectory.row(world.now, s.position_world, s.velocity_world, self.command_body_frd, state, self.image_error)
        verdict = world.judge(landing=state in ("ALIGN", "DESCEND", "TOUCHDOWN"))
        if verdict is not None:
            self.outcome, self.reason = verdict

    def result(self, wall_time_s: float) -> FlightOutcome:
        world = self.world
        s = world.vehicle.state
        touchdown = s.position_world.copy() if self.outcome in ("landed", "crashed") else None
        return FlightOutcome(
            self.outcome,
            self.site,
            self.center_pixel,
            self.decision_time,
            touchdown,
            world.now,
            self.max_lateral_mps,
            self.max_descent_mps,
            world.frames,
            wall_time_s,
            None if self.site is None else world.site_clearance(self.site.center_world),
            self.reason,
        )

    def landing_extra(self, scene, seed: int, start_world) -> dict:
        """landing.json's fields beyond :class:`FlightOutcome`'s."""
        cfg, companion = self.cfg, self.companion
        landing_rtf = None
        if self.landing_clock is not None and time.perf_counter() > self.landing_clock[1]:
            landing_rtf = round(
                (self.world.now - self.landing_clock[0]) / (time.perf_counter() - self.landing_clock[1]), 3
            )
        transitions = [] if companion.controller is None else companion.controller.supervisor.transitions
        return {
            "descent_controller": cfg.execution.mode,
            "landing_real_time_factor": landing_rtf,
            "scene": scene.name,
            "seed": seed,
            "start_world": [float(v) for v in start_world],
            "search_pattern": cfg.search.pattern,
            "autopilot": cfg.execution.autopilot,
            "crosscheck": self.site_crosscheck,
            "frames_skipped": companion.counts["skipped"],
            "aborts": self.aborts,
            "setpoints_sent": companion.counts["sent"],
            "setpoints_refused": companion.counts["refused"],
            "transitions": [[round(t.time_s, 2), t.from_state, t.to_state, t.reason] for t in transitions],
        }
