"""The companion step: one camera frame through SitePipeline -> LandingController -> Link, and its log record.

This is the one loop body of the companion computer. ``evland3d onboard``
(a camera or a recording, a flight controller over MAVLink), ``evland3d
simulate`` (the simulated vehicle over MAVLink on UDP loopback) and the ROS 2
node all feed frames to :meth:`CompanionStep.step`; what differs between a
vehicle and the simulator is configuration (``search.pattern``, limits), not
code.

Per frame (``step``):

1. ``link.poll``; a thinned frame stops there (the first announced and recorded, all counted).
2. Freshness: an unreadable frame, a timestamp not later than the last
   accepted one (duplicate, out of order) or a depth image bit-for-bit equal
   to the last one (frozen stream) or to a recent one (a repeated image:
   ``io.freshness.HISTORY``), or bit-for-bit equal to one of them in most of its blocks (a frame
   counter or an overlay on a frozen stream: ``io.freshness.NEAR_SAME_BLOCK_FRACTION``) is skipped and logged
   (``frame_skipped``);
   while commanding (the landing or the spiral search), no fresh frame for
   ``SupervisorLimits.stale_frame_s`` holds (``hold``).
3. Pose: a frame without ``T_world_cam`` takes it from the link (ATTITUDE at
   the frame time, LOCAL_POSITION_NED).
4. ``SitePipeline.step`` fuses it; the first commit hands the site to the
   ``LandingController`` (``site_committed``).
5. The search velocity (``search.pattern: spiral``): an outward square spiral
   centred on, and at the altitude of, the body position of the first frame
   with a pose at which the companion may command (link up, armed, GUIDED),
   flown for at most ``search.time_limit_s`` from then, then a hold
   (``search_time_limit``). ``hover``: none, the pilot or mission
   flies the search.
6. ``LandingController.step`` -> directive -> link calls (mode requests,
   velocity setpoints, LANDING_TARGET); the link refuses anything over its
   limits or outside GUIDED (see :func:`~evland3d.execution.mavlink_link.link_options`).
7. One JSON record per frame.

Idle ticks (:meth:`CompanionStep.idle`): while a live source sends nothing the
loop calls ``idle`` every ``execution.frame_wait.IDLE_TICK_S`` (0.1 s): the link
is polled (HEARTBEAT, PX4's setpoint stream) and the stale-frame rule of step 2
holds, so a stalled camera gives a hold, not the last velocity flown blind nor
PX4's offboard-loss failsafe. The same ticks run while a slow frame is in the
pipeline when the loop runs on wall time (``poll_while_computing``: the pipeline
on a worker thread, ``execution.frame_wait.SlowCallGuard``), so a frame that
takes longer than PX4's COM_OF_LOSS_T (1 s) to fuse neither silences the
setpoint stream nor lets ArduPilot fly the last velocity on past
``stale_frame_s``.

Failsafe (:meth:`CompanionStep.failsafe`): whatever ends the run before a
touchdown (the source running out or ``max_frames`` read, the source failing,
the log not writable, SIGINT/SIGTERM, a bug in a stage), the
companion's last act is a hold that outlives it (``link.final_hold``: on
ArduPilot a zero-velocity setpoint, GUIDED then holds position; on PX4 that
setpoint and a switch to Hold, AUTO.LOITER) while it was commanding, and
nothing (the autopilot keeps control) in TOUCHDOWN or before anything was
commanded; then one record says why, where the log can still be written.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evland3d.config import Config
from evland3d.errors import FrameError, OutputError, OutputGone
from evland3d.execution.controller import LandingController, world_to_body_frd
from evland3d.execution.frame_wait import SlowCallGuard
from evland3d.execution.link import ModeRole
from evland3d.execution.search import WaypointFollower, square_spiral
from evland3d.execution.supervisor import ABORT, LAND_NOT_TAKEN, NOT_IN_GUIDED, SEARCH, TOUCHDOWN
from evland3d.geometry.frames import DEFAULT_MOUNT, rotation_world_body, world_yaw_from_mavlink
from evland3d.io.base import Thinned
from evland3d.io.freshness import FrameFreshness
from evland3d.observers import SkipWarnings, ThinNotes
from evland3d.outputs import JsonLines, Overwritable, make_folder
from evland3d.pipeline import SitePipeline
from evland3d.signals import deferred, raise_if_swallowed
from evland3d.types import Frame

log = logging.getLogger(__name__)

#: no autopilot HEARTBEAT this long after the start (s) is said once: ArduPilot and PX4 send one a second
NO_HEARTBEAT_WARN_S = 5.0
#: what stops a vehicle the companion was landing when the link is lost (nothing reaches it any more)
LINK_LOSS_STOP = " (ArduPilot's GUID_TIMEOUT stops the vehicle; PX4 takes its offboard-loss failsafe)"


class WaitNotes:
    """The companion's waits said once per episode on stderr (WARNING): the records say it every frame,
    the operator needs it once, and again after the wait was over (one definition for every wait: the
    autopilot in a mode the companion did not ask for, disarmed, the link lost, no HEARTBEAT yet, LAND
    not taken). ``episodes[kind]``: how many episodes of ``kind`` were announced."""

    def __init__(self, logger: logging.Logger) -> None:
        self.log = logger
        self.since: dict[str, float] = {}  # kind -> loop time its announced episode began
        self.episodes: dict[str, int] = {}

    def note(self, kind: str, now: float, waiting: bool, over: bool, say: Callable[[], str], back=None) -> None:
        """``waiting``: the wait of ``kind`` holds this step (said once: ``say()``); ``over``: it has ended
        (the next wait is a new episode; ``back(seconds it lasted)``, if given, is said then)."""
        if over:
            began = self.since.pop(kind, None)
            if began is not None and back is not None:
                self.log.warning("%s", back(now - began))
        elif waiting and kind not in self.since:
            self.since[kind] = now
            self.episodes[kind] = self.episodes.get(kind, 0) + 1
            self.log.warning("%s", say())


def is_onboard_log_record(line: bytes) -> bool:
    """Whether ``line`` is a record of an onboard log (``JsonLinesLog``): a JSON object whose first key is
    ``t`` (every record ``CompanionStep`` writes; a number, or null where a clock was not finite), or the
    summary record (a log whose run ended before any other record)."""
    from evland3d.inputs import loads_json

    try:
        rec = loads_json(line, max_depth=100)
    except (ValueError, RecursionError):  # also a UnicodeDecodeError (a binary file), a key given twice, too deep
        return False
    if not isinstance(rec, dict) or not rec:
        return False
    first = next(iter(rec))
    t = rec.get("t")
    stamped = first == "t" and (t is None or (isinstance(t, (int, float)) and not isinstance(t, bool)))
    return stamped or (first == "event" and rec.get("event") == "summary")


#: what an onboard log is, for ``outputs.LineFile``: a file given as ``--log`` that is none is never emptied
ONBOARD_LOG = Overwritable("an evland3d onboard log", is_onboard_log_record, "--log")


class JsonLinesLog(JsonLines):
    """The onboard log of one run: JSON lines, each written whole (crash-safe), locked against a second
    writer (``outputs.LineFile``). An earlier log at ``path`` is emptied once locked (a log holds one run,
    as ``frames.jsonl`` does: two runs appended into one mixed two flights' records); a file that is no
    onboard log (``ONBOARD_LOG``: the user's notes given as ``--log``) is refused in one line, untouched.
    A failed write raises OutputError; closing never does (already reported). A log removed, moved or replaced
    while the run wrote it (``OutputGone``: nothing reported it) is kept in ``gone`` for the run's end to say."""

    def __init__(self, path: str | Path):
        make_folder(Path(path).parent, "cannot write the onboard log")
        super().__init__(path, mode="w", what=" the onboard log", default=_jsonable, ours=ONBOARD_LOG)
        self.gone: OutputGone | None = None

    def close(self) -> None:
        try:
            super().close()
        except OutputGone as exc:  # nothing reported it: the run must not end saying "log: PATH"
            self.gone = exc
        except OutputError:  # the last bytes could not be synced either: the write already reported it
            pass


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [round(float(x), 5) for x in v.ravel()]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


#: what a frozen pose from the link is, in the skip's line (``io.freshness.FrameFreshness.frozen_pose``)
LINK_POSE_SOURCE = "the autopilot's LOCAL_POSITION_NED stuck: its estimator, or the link's stream"


def pose_from_link(link, t_s: float, T_body_cam: np.ndarray) -> np.ndarray | None:
    """T_world_cam from the autopilot's ATTITUDE (matched by time) and LOCAL_POSITION_NED, else None."""
    att = link.attitude_at(t_s)
    pos = getattr(link, "local_position", None)
    if att is None or pos is None:
        return None
    T_world_body = np.eye(4)
    T_world_body[:3, :3] = rotation_world_body(att.roll_rad, att.pitch_rad, world_yaw_from_mavlink(att.yaw_rad))
    T_world_body[:3, 3] = pos.position_world
    return T_world_body @ T_body_cam


class CompanionStep:
    """Frame -> pipeline -> controller -> link, one frame per :meth:`step` (stateful; one thread).

    cfg:         the run's configuration.
    link:        a :class:`~evland3d.execution.link.Link` (``MavlinkLink`` on a vehicle and in ``simulate``).
    record_log:  where the records go (``write(dict)``; :class:`JsonLinesLog`).
    T_body_cam:  (4, 4) camera mount in the body FRD frame.
    clock:       seconds, monotonic; the loop time ``t`` of the records is ``clock()`` minus its value
                 at construction (frames' ``host_time_s`` are on this clock).
    collector:   diagnostics hooks (``on_frame``, ``on_landing``); they change nothing.
    poll_while_computing: the loop runs on wall time (a vehicle, not a lockstep simulator): the
                 pipeline runs on a worker thread while the link is polled and the stale-frame rule
                 applied every ``IDLE_TICK_S`` (ignored offline: no vehicle to keep informed).
    source:      the source as messages name it (the warning of frames thinned to ``rate_hz``).

    A dry run without a flight controller (``link.dry_run`` and not ``link.connected``) assumes a
    healthy link in GUIDED, so the whole decision chain runs and every command it would send is
    logged; with a flight controller, a dry run uses the real link state.
    """

    def __init__(
        self,
        cfg: Config,
        link,
        record_log,
        T_body_cam: np.ndarray = DEFAULT_MOUNT,
        clock: Callable[[], float] = time.monotonic,
        collector=None,
        poll_while_computing: bool = False,
        source: str = "",
    ):
        self.cfg, self.link, self.record_log = cfg, link, record_log
        self.T_body_cam = np.asarray(T_body_cam, float)
        self._clock, self._t0 = clock, clock()
        self.collector = collector
        self.offline = getattr(link, "dry_run", False) and not link.connected
        self.pipeline = SitePipeline(cfg)
        self._slow_call = SlowCallGuard() if poll_while_computing and not self.offline else None
        self.controller: LandingController | None = None
        self._counts = {"frames": 0, "skipped": 0, "sent": 0}
        #: frames unusable after the handover to LAND (the camera below its range on the ground): recorded,
        #: neither announced nor counted as skipped (the landing working, not a fault)
        self._after_handover = 0
        #: why the first unusable frame was skipped (a recording whose every frame is unusable says it)
        self.first_skip_error: str | None = None
        #: the skips announced on stderr, as process announces them (held until a frame is used, bounded)
        self.skips = SkipWarnings(log, "the onboard log")
        self._refused_before = self._link_refusals()
        self.state = SEARCH
        self.min_period_s = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0
        #: frames thinned to rate_hz: announced once and counted, as process does (one definition)
        self.thin_notes = ThinNotes(log, source or "the source", cfg.rate_hz)
        self.finished = False  # touchdown confirmed (landed and disarmed): the run may end
        self.failed: str | None = None  # why the run ended early (failsafe taken)
        self._failed_event: str | None = None  # the failsafe record's event ("interrupted", "source_ended", ...)
        self._offline_mode = ModeRole.GUIDED  # a dry run without a flight controller: the modes it asked for
        self._freshness = FrameFreshness()  # the one rule of a fresh frame (io/freshness.py)
        self._last_fresh = 0.0  # loop time of the last accepted frame
        self._search: WaypointFollower | None = None
        self._search_done = False
        self._search_t0 = 0.0  # loop time the spiral search started (its time limit counts from it)
        self._commanding = False  # a setpoint has been sent: a failsafe must hold
        self.waits = WaitNotes(log)  # the waits said once per episode (_note_waits)
        self._armed_seen = False  # the autopilot has reported itself armed (a later disarm ends the landing)

    def _link_refusals(self) -> int:
        return int(getattr(self.link, "stats", {}).get("refused", 0))

    @property
    def counts(self) -> dict:
        """Frames, skipped frames, commands sent; ``refused``: the link's own count of the commands it
        refused since the companion started (one count: the log's and the stderr warnings' refusals)."""
        return {**self._counts, "refused": self._link_refusals() - self._refused_before}

    def now(self) -> float:
        """Loop time, seconds since construction."""
        return self._clock() - self._t0

    # ------------------------------------------------------------------

    def _write(self, record: dict) -> None:
        try:
            self.record_log.write(record)
        except OutputError as exc:
            self.failsafe(str(exc), log_it=False)
            raise

    def _send_velocity(self, v: np.ndarray, now: float) -> bool:
        # the link bounds a search setpoint by the search's speed, every other by the landing's
        ok = self.link.send_velocity_body(v, 0.0, now, searching=self.state == SEARCH)
        self._counts["sent"] += bool(ok)
        self._commanding = self._commanding or bool(ok)
        return bool(ok)

    def _hold(self, now: float) -> bool:
        ok = self.link.hold(now)
        self._commanding = self._commanding or bool(ok)
        return bool(ok)

    def _skip(self, now: float, error: str) -> None:
        """Skip and log an unusable frame; hold once no fresh frame came for stale_frame_s while commanding.
        After the handover (TOUCHDOWN: LAND has the vehicle, the camera nears the ground and drops below its
        minimum range, then repeats the same image) a skip is only recorded (``after_handover``)."""
        if self.state == TOUCHDOWN:
            self._after_handover += 1
            self._write({"t": now, "event": "frame_skipped", "error": error, "after_handover": True})
            return
        self._counts["skipped"] += 1
        if self.first_skip_error is None:
            self.first_skip_error = error
        self.skips.skipped(None, error)
        self._write({"t": now, "event": "frame_skipped", "error": error})
        self._hold_if_stale(now)

    def _hold_if_stale(self, now: float) -> None:
        """The stale-frame rule between fresh frames (a skipped frame, an idle tick): while commanding (the
        landing, or the spiral search), no fresh frame for ``stale_frame_s`` holds (zero velocity;
        precision landing in LAND first asks for GUIDED) and writes a ``hold`` record."""
        c = self.controller
        flying_search = self.state == SEARCH and self._search is not None and not self._search_done
        if (
            c is not None
            and (self.state not in (SEARCH, TOUCHDOWN) or (flying_search and self._commanding))
            and now - self._last_fresh > c.supervisor.limits.stale_frame_s
        ):
            if c.precision_landing and self.link.mode == ModeRole.LAND:
                self.link.request_mode(ModeRole.GUIDED, now)  # LAND would go on towards a target nobody sees
            ok = self._hold(now)
            self._write(
                {
                    "t": now,
                    "event": "hold",
                    "state": self.state,
                    "sent": ok,
                    "reason": f"no fresh frame for {now - self._last_fresh:.2f} s",
                }
            )

    def idle(self) -> None:
        """A tick without a frame (the source is late or stalled; ``execution.frame_wait``): poll the link
        (our HEARTBEAT, PX4's setpoint stream), notice a touchdown, apply the stale-frame rule."""
        now = self.now()
        self.link.poll(now)
        if self._touched_down(now):
            return
        self._land_taken(now)
        self._note_no_heartbeat(now)
        self._hold_if_stale(now)

    def _land_taken(self, now: float) -> None:
        """Between frames (an idle tick, a skipped frame, the failsafe): the HEARTBEAT reports the LAND the
        supervisor waits for at the handover (``LandingSupervisor.land_reported``): TOUCHDOWN now, so a
        stale-frame hold or the failsafe's final hold does not take the vehicle out of that LAND (ArduPilot's
        final hold asks GUIDED back from the companion's own LAND)."""
        c = self.controller
        if c is None or self.state == TOUCHDOWN:
            return
        link_ok, _, in_land, _ = self._link_state(now)
        if link_ok and in_land and c.supervisor.land_reported(now):
            self.state = TOUCHDOWN
            self._write({"t": now, "event": "land_taken", "state": TOUCHDOWN, "reason": "the autopilot reports LAND"})

    def _search_velocity(self, now: float, T_world_cam: np.ndarray | None, pose_known: bool) -> np.ndarray | None:
        """(3,) body FRD m/s of the spiral search this frame, or None (hover pattern, no pose, done, or
        the companion may not command yet).

        The spiral starts (its centre, its altitude, its time limit) at the first frame with a pose at
        which the companion may command: the link up, the vehicle armed and in GUIDED. Anchored at the
        run's first frame instead, a companion started before the flight (on the ground, disarmed; or
        while the pilot climbed in LOITER) flew its search at the altitude it was started at: a spiral
        whose altitude is the ground commands a descent to it (in ArduCopter a setpoint during a GUIDED
        take-off ends the take-off: ``ModeGuided::set_velaccel``), and a time limit counted from the
        run's start could be spent before the pilot gave GUIDED."""
        se = self.cfg.search
        if se.pattern != "spiral" or self._search_done or not pose_known or T_world_cam is None:
            return None
        if self._search is None and not self._may_command(now):
            return None
        T_world_body = T_world_cam @ np.linalg.inv(self.T_body_cam)
        p = T_world_body[:3, 3]
        fwd = T_world_body[:3, 0]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(fwd))):
            return None
        if self._search is None:
            altitude_m = max(float(p[2]), se.min_altitude_m)  # lower: straight up first (WaypointFollower)
            self._search = WaypointFollower(
                square_spiral(p[:2], se.spiral_step_m), altitude_m, se.speed_mps, vz_max_mps=self.cfg.ibvs.v_z_max_mps
            )
            self._search_t0 = now
            self._write(
                {
                    "t": now,
                    "event": "search_started",
                    "center_world": p.copy(),
                    "altitude_m": altitude_m,
                    "pattern": se.pattern,
                    "speed_mps": se.speed_mps,
                }
            )
            if altitude_m - p[2] > self._search.climb_first_m:
                log.warning(
                    "search: handed GUIDED %.1f m up, below search.min_altitude_m = %g m: climbing straight up to "
                    "it before the spiral",
                    p[2],
                    se.min_altitude_m,
                )
        if now - self._search_t0 >= se.time_limit_s:
            self._search_done = True
            sent = self._hold(now) if self.link_in_guided() else False
            self._write(
                {
                    "t": now,
                    "event": "search_time_limit",
                    "sent": sent,
                    "reason": f"no site committed in {se.time_limit_s:.0f} s: holding, the pilot takes over",
                }
            )
            return None
        return world_to_body_frd(self._search.command(p), math.atan2(fwd[1], fwd[0]))

    def _may_command(self, now: float) -> bool:
        """The companion may command the vehicle now: the link up, the autopilot armed and in GUIDED
        (offline: the modes it asked for)."""
        if self.offline:
            return self.link_in_guided()
        return bool(self.link.link_ok(now)) and self._link_armed() and self.link_in_guided()

    def link_in_guided(self) -> bool:
        return self._offline_mode == ModeRole.GUIDED if self.offline else bool(self.link.in_guided)

    # ------------------------------------------------------------------

    def step(self, item) -> dict | None:
        """Handle one item of ``Reader.frames``: a Frame, a FrameError or a Thinned. Returns the frame's
        record (also written to the log), None for an item that was skipped or thinned.

        The steps: keep the link current and take only a fresh frame; the frame's age and pose; the
        pipeline; the record; the commit when the site is due; the controller; its directive to the link.
        """
        raise_if_swallowed()  # a stop signal a library caught (an optional import): the run stops here all the same
        now = self.now()
        frame = self._fresh_frame(now, item)
        if frame is None:
            return None
        received = self._received_at(frame)
        if frame.T_world_cam is None and frame.depth_m is not None:
            frame.T_world_cam = pose_from_link(self.link, now, self.T_body_cam)
            if frame.T_world_cam is None and not self.offline:
                # a vehicle's camera moves: without the autopilot's pose the frame cannot be placed (a static
                # pose would put it metres off, and every later posed frame off its map)
                self._skip(
                    now,
                    f"{frame.source}: frame {frame.index}: no pose from the autopilot for it (an ATTITUDE within "
                    "0.1 s of the frame and a LOCAL_POSITION_NED are needed): skipped",
                )
                return None
            # the autopilot's position frozen under a moving camera, as a recording's (the one rule, io/freshness)
            frozen = None if frame.T_world_cam is None else self._freshness.frozen_pose(frame, LINK_POSE_SOURCE)
            if frozen is not None:
                self._skip(now, frozen)
                return None
        pose_known = frame.T_world_cam is not None
        try:
            result = self._fuse(frame)
        except FrameError as exc:
            self._skip(now, str(exc))
            return None
        self._last_fresh = now
        self._counts["frames"] += 1
        self.skips.frame_used()
        if self.controller is None and frame.intrinsics is not None:
            self.controller = LandingController(
                self.cfg, frame.intrinsics, self.T_body_cam, search_speed_mps=self.cfg.search.speed_mps
            )
        controller = self.controller
        link_ok, in_guided, in_land, armed = self._link_state(now)
        rec = self._frame_record(now, frame, result, link_ok)
        committed_now = (
            controller is not None
            and controller.site is None
            and controller.supervisor.state == SEARCH
            and result.commit
        )
        if self.collector is not None:
            self.collector.on_frame(self.pipeline, frame, result, committed_now)
        if controller is None:
            self._write(rec)
            return rec
        if committed_now:
            self._commit(now, controller, frame, result, rec)
        belief = (
            None
            if controller.site is None
            else self.pipeline.site_belief(controller.site.center_world, self.cfg.feasibility.rho_min_m)
        )
        search_v = None
        if controller.supervisor.state in (SEARCH, ABORT) and controller.site is None:
            search_v = self._search_velocity(now, result.T_world_cam, pose_known)
        # frame age: time since this frame reached us; a stream that stops is caught by the
        # reader's timeout (realsense.timeout_s), which ends the loop with a hold
        directive, info = controller.step(
            now,
            self.now() - received,
            frame.color,
            frame.depth_m,
            result.T_world_cam,
            link_ok,
            in_guided,
            belief,
            search_v,
            in_land=in_land,
            armed=armed,
            colour_age_s=self._freshness.colour_age_s(frame.timestamp) if frame.color is not None else 0.0,
        )
        state_before, self.state = self.state, directive.state
        self._note_waits(now, directive.reason, state_before, link_ok, in_guided, armed)
        if self.collector is not None:
            self.collector.on_landing(now, self.state, controller, info, frame.color)
        rec.update(
            state=self.state,
            reason=directive.reason,
            site_belief=belief,
            n_tracked=info.n_tracked,
            image_error=info.image_error,
            centroid_px=info.centroid_px,
        )
        self._follow(now, directive, info, search_v, rec, received)
        self._write(rec)
        self._touched_down(now)
        return rec

    def _note_waits(
        self, now: float, reason: str, state_before: str, link_ok: bool, in_guided: bool, armed: bool
    ) -> None:
        """The waits of this frame said once per episode (``WaitNotes``): the autopilot in a mode the
        companion did not ask for, disarmed, the link lost (and back), LAND not taken."""
        w, link = self.waits, self.link
        self._note_no_heartbeat(now)
        # an autopilot of the other dialect than configured (``link.dialect_problem``) is never in the
        # companion's mode and no mode the pilot gives helps: the link said once why (ERROR), nothing more here
        wrong_dialect = getattr(link, "dialect_problem", None) is not None
        w.note("mode", now, reason == NOT_IN_GUIDED and not wrong_dialect, in_guided, self._mode_wait_text)
        if self.offline:
            return
        w.note(
            "disarmed",
            now,
            link_ok and not armed,
            armed,
            lambda: "the autopilot is disarmed: the companion waits, commanding nothing, until it is armed",
        )
        had_link = getattr(link, "last_heartbeat_s", None) is not None
        w.note(
            "link",
            now,
            had_link and not link_ok,
            link_ok,
            lambda: (
                f"MAVLink link lost at t={now:.1f} s in {state_before}: nothing is sent until the autopilot's "
                f"HEARTBEAT is back{'' if state_before == SEARCH else LINK_LOSS_STOP}"
            ),
            back=lambda lasted: f"MAVLink link back at t={now:.1f} s (lost for {lasted:.1f} s)",
        )
        c = self.controller
        asked = None if c is None else c.supervisor.land_requested
        w.note("land", now, reason == LAND_NOT_TAKEN, asked is None, lambda: self._land_wait_text(now, asked))

    def _mode_wait_text(self) -> str:
        native = getattr(self.link, "autopilot_mode", None) or self.link.mode
        wanted = "OFFBOARD" if getattr(self.link, "dialect", None) == "px4" else "GUIDED"
        return (
            f"the autopilot is in {native}, not {wanted}: the companion waits, commanding nothing, "
            f"until the pilot gives it {wanted}"
        )

    @staticmethod
    def _land_wait_text(now: float, asked: tuple[float, float | None] | None) -> str:
        t, h = asked if asked is not None else (now, None)
        where = "" if h is None else f" at {h:.2f} m"
        return (
            f"the autopilot has not taken LAND{where} ({now - t:.1f} s after it was asked for): holding and "
            "asking again; the pilot may land"
        )

    def _note_no_heartbeat(self, now: float) -> None:
        """No autopilot HEARTBEAT ``NO_HEARTBEAT_WARN_S`` after the start: said once (the records say "no link")."""
        link = self.link
        if self.offline or not hasattr(link, "last_heartbeat_s"):
            return
        none_yet = link.last_heartbeat_s is None
        self.waits.note(
            "heartbeat",
            now,
            none_yet and now >= NO_HEARTBEAT_WARN_S,
            not none_yet,
            lambda: (
                f"no HEARTBEAT from the autopilot on {getattr(link, 'url', 'the link')} after "
                f"{now:.0f} s: wrong port, system id or a dead link? (nothing is commanded until one comes)"
            ),
            back=lambda lasted: f"first HEARTBEAT from the autopilot at t={now:.1f} s",
        )

    def _fuse(self, frame: Frame):
        """``pipeline.step(frame)``; with ``poll_while_computing`` on a worker thread, ticking meanwhile."""
        if self._slow_call is None:
            return self.pipeline.step(frame)
        return self._slow_call.call(self._tick_while_fusing, self.pipeline.step, frame)

    def _tick_while_fusing(self) -> None:
        """A tick while a frame is in the pipeline: poll the link (our HEARTBEAT, PX4's stream) and apply
        the stale-frame rule (the vehicle is still flying on the last fused frame's command)."""
        now = self.now()
        self.link.poll(now)
        self._hold_if_stale(now)

    def close(self) -> None:
        """The worker thread of ``poll_while_computing`` ends (after a step it may still be computing)."""
        if self._slow_call is not None:
            self._slow_call.close()

    def _fresh_frame(self, now: float, item) -> Frame | None:
        """Poll the link, then the frame in ``item`` if it is one that carries new evidence, else None.

        None after touchdown (the frames below the camera's range give no step), for a thinned item
        (the first announced and recorded, ``frames_thinned``; all counted, the summary's ``thinned``),
        and for an unusable, duplicated, reordered or frozen frame (skipped and logged): fusing an old
        frame again would count the same observation twice (and servo on an old image).
        """
        self.link.poll(now)
        if self._touched_down(now):
            return None
        if isinstance(item, Thinned):
            if self.thin_notes.thinned(item.index, item.timestamp):  # the first: said once, recorded once
                self._write(
                    {
                        "t": now,
                        "event": "frames_thinned",
                        "frame_index": item.index,
                        "frame_time": item.timestamp,
                        "rate_hz": self.cfg.rate_hz,
                    }
                )
            return None
        self._land_taken(now)
        if isinstance(item, FrameError):
            self._skip(now, str(item))
            return None
        stale = self._freshness.check(item)
        if stale is not None:
            self._skip(now, stale)
            return None
        return item

    def _received_at(self, frame: Frame) -> float:
        """When the frame reached the host, on this loop's clock (s): the source's ``host_time_s`` when
        it queues frames and stamps their arrival, else now."""
        host_time = getattr(frame, "host_time_s", None)
        return host_time - self._t0 if host_time is not None and math.isfinite(host_time) else self.now()

    def _link_state(self, now: float) -> tuple[bool, bool, bool, bool]:
        """(link ok, in GUIDED, in LAND, armed) for the controller; offline, the modes the companion asked
        for, armed."""
        link_ok = True if self.offline else self.link.link_ok(now)
        in_land = self._offline_mode == ModeRole.LAND if self.offline else self.link.mode == ModeRole.LAND
        return link_ok, self.link_in_guided(), in_land, self._link_armed()

    def _link_armed(self) -> bool:
        return True if self.offline else bool(getattr(self.link, "armed", True))

    def _frame_record(self, now: float, frame: Frame, result, link_ok: bool) -> dict:
        """The log record of a frame the pipeline took (the controller's fields are added later)."""
        rec = {
            "t": now,
            "frame_index": frame.index,
            "frame_time": frame.timestamp,
            "link_ok": link_ok,
            "mode": self.link.mode,
            "best": None,
            "commit": result.commit,
        }
        if result.best is not None:
            rec["best"] = result.best.to_json()
        if result.crosscheck is not None:
            rec["crosscheck"] = result.crosscheck.to_json()
        return rec

    def _commit(self, now: float, controller: LandingController, frame: Frame, result, rec: dict) -> None:
        """Hand the pipeline's best region to the controller as the site; note it in ``rec``."""
        site = result.best
        controller.commit(site, self.pipeline.region_cells(result.labels, site.region_id))
        rec["event"] = "site_committed"
        rec["site_center_pixel"] = self.pipeline.site_pixel(site, frame, result.T_world_cam)
        log.info(
            "t=%.1f s: committed site at (%.2f, %.2f) m, radius %.2f m",
            now,
            site.center_world[0],
            site.center_world[1],
            site.radius_m,
        )

    def _follow(self, now: float, directive, info, search_v, rec: dict, received: float) -> None:
        """Carry the controller's directive out on the link: release the site, ask for a mode, send the
        velocity or the landing target; each noted in ``rec``.

        The stale-frame rule once more at the moment of sending: a companion frozen (SIGSTOP, a swap
        storm) after the controller looked at the frame would send a command from an old image; when the
        frame (``received``, on the loop's clock) is older than ``stale_frame_s`` by now, a velocity that
        moves the vehicle becomes a hold and a landing target is not sent (LAND keeps its last estimate,
        as on a short track loss; the next step's stale-frame rule takes GUIDED back). A site release and
        a mode request are carried out whatever the frame's age: they make the vehicle safer, never less."""
        if directive.release_site:
            rec["released_site"] = True
        if directive.release_site or directive.recheck_commit:
            self.pipeline.release_site()  # the next commit is cross-checked afresh
        if directive.request_mode is not None:
            rec["request_mode"] = directive.request_mode
            self.link.request_mode(directive.request_mode, now)
            self._offline_mode = directive.request_mode
        assert self.controller is not None  # a directive comes from the controller
        stale = not self.now() - received <= self.controller.supervisor.limits.stale_frame_s
        if stale:
            rec["stale_at_send_s"] = round(self.now() - received, 3)
        # in SEARCH only the spiral is commanded (hover: the pilot or mission flies, nothing is sent)
        if directive.velocity is not None and (self.state != SEARCH or search_v is not None):
            if stale and np.any(np.asarray(directive.velocity) != 0.0):
                rec["command_body_frd"] = np.zeros(3)
                rec["sent"] = self._hold(now)
            else:
                rec["command_body_frd"] = directive.velocity
                rec["sent"] = self._send_velocity(directive.velocity, now)
        if directive.landing_target and not stale:
            ok = self.link.send_landing_target(*info.landing_target, now)
            self._counts["sent"] += bool(ok)
            rec["landing_target"] = info.landing_target
            rec["sent"] = bool(ok)

    def _touched_down(self, now: float) -> bool:
        """The run is done: in TOUCHDOWN the autopilot reports itself disarmed (LAND finished), or it
        disarmed while the companion commanded (``_disarmed_while_commanding``)."""
        if self.finished or self.offline or not self.link.link_ok(now):
            return self.finished
        armed = self._link_armed()
        if self.state == TOUCHDOWN and not armed:
            self._write({"t": now, "event": "landed_and_disarmed"})
            self.finished = True
        elif armed:
            self._armed_seen = True
        elif self._armed_seen and self.commanding:
            self._disarmed_while_commanding(now)
        return self.finished

    def _disarmed_while_commanding(self, now: float) -> None:
        """The autopilot disarmed while the companion commanded, before any LAND it handed over to: the
        pilot's kill switch, a crash or motor-failure detector, a touchdown short of the handover height
        (the land detector disarms: ArduCopter after DISARM_DELAY, PX4 after COM_DISARM_LAND). The vehicle
        is not flying: the landing is over. Nothing more is sent, no final hold either (a setpoint stream,
        a Hold or a climb kept up for a disarmed vehicle would fly it off the ground if it were armed
        again: PX4 in OFFBOARD follows the setpoints); one WARNING, a ``disarmed`` record, the summary's
        ``ended_by``; the run ends (exit as after the source's end)."""
        why = (
            f"the autopilot disarmed in {self.state} while the companion commanded (not after a LAND it "
            "handed over to): the vehicle is not flying, the landing is over; nothing more is sent"
        )
        self.failed, self.finished = why, True
        log.warning("t=%.2f s: %s", now, why)
        self._write({"t": now, "event": "disarmed", "state": self.state, "error": why, "hold_sent": False})

    # ------------------------------------------------------------------

    @property
    def commanding(self) -> bool:
        """The companion may be commanding the vehicle: a landing under way (not SEARCH, not TOUCHDOWN), or
        a search it has sent setpoints for. Whether the autopilot is still in the companion's mode is the
        link's to say (``final_hold`` leaves a pilot's mode alone)."""
        return self.state not in (SEARCH, TOUCHDOWN) or (self.state == SEARCH and self._commanding)

    def failsafe(self, why: str, event: str = "failsafe", log_it: bool = True) -> bool:
        """The companion's last act: hold while commanding (hand the autopilot a stopped vehicle),
        nothing in TOUCHDOWN or before anything was commanded; then a record, where the log works.
        Taken once (True: this call sent the hold); raises nothing of its own (a stop signal that
        arrived during it, after it)."""
        if self.failed is not None:
            return False
        with deferred():  # a stop signal arriving meanwhile never cuts the hold short: raised after it
            return self._failsafe(why, event, log_it)

    def _failsafe(self, why: str, event: str, log_it: bool) -> bool:
        self.failed, self._failed_event = why, event
        now = self.now()
        sent = False
        try:
            self._land_taken(now)  # LAND has the vehicle: nothing to hold
        except OutputError:  # the log failing too (its own error is reported) must not skip the hold
            pass
        if self.commanding:
            try:
                sent = bool(self.link.final_hold(now))  # a hold that outlives the companion (per autopilot)
            except Exception:  # noqa: BLE001 - the link failing too must not hide the first failure
                log.exception("failsafe: the hold could not be sent")
        # a failing source or log reaches the user as its own error line; a bug gets its traceback
        log.info("%s: %s (state %s, hold sent: %s)", event, why, self.state, sent)
        if log_it:
            try:
                self.record_log.write({"t": now, "event": event, "error": why, "state": self.state, "hold_sent": sent})
            except Exception:  # noqa: BLE001
                log.warning("failsafe: the onboard log cannot be written either")
        return sent

    def summary(self) -> dict:
        """The run's final record (also written to the log)."""
        self.pipeline.warn_refusals()  # no site after refusals: said once on stderr (the log lists them)
        c = self.controller
        s = {
            "event": "summary",
            "state": self.state,
            **self.counts,
            "transitions": []
            if c is None
            else [[round(t.time_s, 3), t.from_state, t.to_state, t.reason] for t in c.supervisor.transitions],
        }
        if self.finished and self.failed is None and self.state == TOUCHDOWN:
            s["landed"] = True  # LAND finished: the autopilot disarmed on the ground (``landed_and_disarmed``)
        if self._after_handover:
            s["skipped_after_handover"] = self._after_handover
        if self.thin_notes.count:
            s["thinned"] = self.thin_notes.count  # frames thinned to rate_hz (the first has its record)
        if self.waits.episodes.get("link"):
            s["link_losses"] = self.waits.episodes["link"]
        if self.failed is not None:
            s["ended_by"] = self.failed
        if getattr(self.link, "dry_run", False):
            s["dry_run"] = True  # "sent" meant logged: nothing reached a vehicle
        if not self.offline and getattr(self.link, "last_heartbeat_s", 0.0) is None:
            s["no_heartbeat"] = True  # no autopilot answered: nothing was commanded
            # a run shorter than the wait's own warning ended unsaid; one a stop signal ended has its own line
            # ("interrupted": a simulate stopped at t=0 blamed its own simulated autopilot's link, h14)
            if self.now() < NO_HEARTBEAT_WARN_S and self._failed_event != "interrupted":
                log.warning(
                    "no HEARTBEAT from the autopilot on %s in the whole run (%.1f s): nothing was commanded "
                    "(wrong port, system id or a dead link?)",
                    getattr(self.link, "url", "the link"),
                    self.now(),
                )
        return s
