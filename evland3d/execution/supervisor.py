"""Landing supervisor: the state machine that decides what the vehicle may do.

SEARCH -> LOCKED -> ALIGN -> DESCEND -> TOUCHDOWN, with HOLD and ABORT.
Two ways to descend (``execution.mode``): ``ibvs`` streams body velocities
in GUIDED down to ``land_handover_m`` and then hands over to LAND (holding
in GUIDED, asking again, until the HEARTBEAT reports LAND);
``landing_target`` aligns in GUIDED, then switches to LAND at once and
streams LANDING_TARGET line-of-sight angles to ArduPilot's own precision
landing (PLND_TYPE=1) while LAND descends. In that mode a track lost for
longer than ``lost_hold_s``, or the site's belief falling, takes the vehicle
back to GUIDED to hold or abort: a descent never continues on a target the
companion no longer sees.
Each control step takes an ``Observation`` (what the companion knows now)
and returns a ``Directive`` (what to send). Safety first: on any doubt
(stale frames, lost track, a non-finite command, the link down, the
autopilot out of GUIDED) the directive is to hold or to stop commanding,
never to guess. Every transition is logged with its reason and kept in
``transitions``. This and the tracker/link are the only stateful parts of
execution.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from evland3d.execution.link import ModeRole
from evland3d.execution.params import SupervisorLimits
from evland3d.types import StrEnum

log = logging.getLogger(__name__)

#: ``LandingSupervisor.transitions`` keeps the newest this many (a long flight must not grow memory)
TRANSITIONS_MAX = 1000


class SupervisorState(StrEnum):
    """The supervisor's states. Each is also its name as a string: ``SupervisorState.SEARCH == "SEARCH"``,
    and ``str()``, f-strings, ``%s`` and JSON give the bare name."""

    SEARCH = "SEARCH"  # no site committed: fly the search pattern
    LOCKED = "LOCKED"  # a site is committed: lock the tracker on it
    ALIGN = "ALIGN"  # features tracked: centre over the site at constant altitude
    DESCEND = "DESCEND"  # aligned: descend by IBVS (or LAND with LANDING_TARGET)
    TOUCHDOWN = "TOUCHDOWN"  # LAND mode has the vehicle
    HOLD = "HOLD"  # doubt (lost track, stale frames, link): hold, re-acquire
    ABORT = "ABORT"  # site released: climb, then search again; handed back: the climb once GUIDED is back


SEARCH, LOCKED, ALIGN, DESCEND, TOUCHDOWN, HOLD, ABORT = SupervisorState


@dataclass(kw_only=True)
class Observation:
    """What the companion knows at one control step (camera frame, metres, seconds)."""

    now_s: float
    frame_age_s: float
    link_ok: bool
    in_guided: bool
    in_land: bool = False  # the autopilot reports LAND (precision-landing descent)
    armed: bool = True  # the autopilot reports itself armed (HEARTBEAT's MAV_MODE_FLAG_SAFETY_ARMED)
    committed: bool = False  # a site has been committed (the selector's word)
    locked: bool = False  # the tracker has features on the site
    track_lost: bool = False  # the tracker had features on the site and lost them
    no_lock_why: str = ""  # committed, never locked since: why (a lock-on that failed or waits), for the log
    aligned: bool = False  # image error within the alignment tolerance
    servo_velocity: np.ndarray | None = None  # (3,) body FRD, saturated, from the visual servo
    site_belief: float | None = None  # current belief of the committed site's footprint
    height_m: float | None = None  # above the site
    search_velocity: np.ndarray | None = None  # (3,) body FRD, from the search pattern
    stale_what: str = "depth frames"  # what ``frame_age_s`` is the age of: "colour images" when they are older


@dataclass
class Directive:
    """What to do this step: ``send`` a velocity (body FRD, m/s), ``land``, or nothing."""

    state: SupervisorState
    velocity: np.ndarray | None  # None: send no setpoint at all (stop commanding)
    request_mode: ModeRole | None = None
    reacquire: bool = False
    release_site: bool = False  # forget the committed site: the selector must commit afresh
    recheck_commit: bool = False  # no site to forget, but the next commit is cross-checked afresh
    landing_target: bool = False  # send this frame's LANDING_TARGET (precision-landing descent)
    reason: str = ""


@dataclass
class Transition:
    time_s: float
    from_state: SupervisorState
    to_state: SupervisorState
    reason: str


#: the reason of a step that waits because the autopilot is in a mode the companion did not ask for
NOT_IN_GUIDED = "not in GUIDED: the pilot or autopilot has control"
#: the reason of a step while the autopilot reports itself disarmed: nothing is commanded
DISARMED = "disarmed: the vehicle is not flying, nothing is commanded"
#: the reason of a step that holds because LAND was asked for and the autopilot does not report it yet
WAITING_FOR_LAND = "waiting for LAND"
#: the same, once ``mode_switch_s`` has passed since LAND was first asked for (refused, or the request lost)
LAND_NOT_TAKEN = "LAND not taken: holding, asking again"
#: how far an age may exceed its limit by the rounding of the timestamps it is a difference of (s)
AGE_ROUNDING_S = 1e-6
#: while LAND is waited for, it is asked for again at most this often (s): a lost request is repeated,
#: a refusal is not hammered at the frame rate
LAND_ASK_EVERY_S = 1.0


@dataclass
class LandingSupervisor:
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)
    v_z_max_mps: float = 0.30
    precision_landing: bool = False  # execution.mode == "landing_target"
    state: SupervisorState = SEARCH
    transitions: list[Transition] = field(default_factory=list)
    _lost_since: float | None = None
    _lost_a_track: bool = False  # what began at ``_lost_since``: a track lost (else no lock since the commit)
    _abort_until_s: float | None = None
    #: the abort climb is owed and starts once GUIDED is back: an abort out of LAND (GUIDED asked for),
    #: or a hand-back (the pilot's mode is left alone; the climb is flown if the pilot gives GUIDED back)
    _climb_pending: bool = False
    #: GUIDED is to be asked back: only after an abort out of the companion's own LAND (a LAND the pilot
    #: chose is the pilot's: handed back and left alone, never taken back)
    _guided_owed: bool = False
    #: (time s, height m) of the last height above the site seen in a precision descent
    _height_seen: tuple[float, float] | None = None
    _guided_requested_s: float | None = None
    #: the handover to LAND: (time s, height m) it was first asked for in this descent, None before; until
    #: the autopilot reports LAND the vehicle holds in GUIDED and LAND is asked again (``_wait_for_land``)
    land_requested: tuple[float, float | None] | None = None
    _land_asked_s: float | None = None
    #: the directive of the latest step (for observers: the live view shows the command)
    last_directive: Directive | None = None

    def _go(self, now: float, state: SupervisorState, reason: str) -> None:
        if state != self.state:
            self.transitions.append(Transition(now, self.state, state, reason))
            if len(self.transitions) > 2 * TRANSITIONS_MAX:  # trimmed in batches: amortised O(1)
                del self.transitions[:-TRANSITIONS_MAX]
            log.info("t=%.2f s: %s -> %s (%s)", now, self.state, state, reason)
            self.state = state
            if state not in (DESCEND, HOLD):  # a hold (link, stale frames) keeps the handover asked for
                self.land_requested = self._land_asked_s = None

    def step(self, ob: Observation) -> Directive:
        d = self._step(ob)
        if d.request_mode == ModeRole.GUIDED and self._guided_requested_s is None:
            self._guided_requested_s = ob.now_s
        elif ob.in_guided:
            self._guided_requested_s = None
        self.last_directive = d
        return d

    def _step(self, ob: Observation) -> Directive:
        if self.state == TOUCHDOWN:
            return Directive(TOUCHDOWN, None, reason="LAND mode has the vehicle")
        if ob.link_ok and ob.in_land and self.land_reported(ob.now_s):
            return Directive(TOUCHDOWN, None, reason="LAND mode has the vehicle")
        landing_on_target = self.precision_landing and self.state == DESCEND
        d = self._when_nothing_may_be_commanded(ob, landing_on_target)
        climbed = False
        if d is None and self.state == ABORT:
            d = self._abort_climb(ob)
            climbed = d is None
        if d is None and self.state == SEARCH:
            d = self._search(ob)
        if d is None:
            d = self._committed(ob, landing_on_target)
        if climbed:  # a commit after the abort is cross-checked on what the camera sees after the climb
            d.recheck_commit = True
        return d

    def land_reported(self, now: float) -> bool:
        """The autopilot reports (link up, HEARTBEAT) the LAND asked for at the handover of a velocity
        descent: TOUCHDOWN, LAND has the vehicle (True; also between frames: ``CompanionStep``). Not in a
        precision descent, whose LAND streams targets until the handover height (``_servo``)."""
        if self.land_requested is None or self.precision_landing or self.state == TOUCHDOWN:
            return False
        self._go(now, TOUCHDOWN, "the autopilot reports LAND: LAND mode has the vehicle")
        return True

    def _when_nothing_may_be_commanded(self, ob: Observation, landing_on_target: bool) -> Directive | None:
        """Link lost, the autopilot out of GUIDED (or LAND in a precision descent), stale frames; else None."""
        lim, now = self.limits, ob.now_s
        if not ob.link_ok:
            if self.state == SEARCH:  # nothing is commanded in search: just wait for the link
                return Directive(SEARCH, None, reason="no link")
            self._go(now, HOLD, "MAVLink link lost")
            return Directive(HOLD, None, reason="link lost: the autopilot's GUID_TIMEOUT stops the vehicle")
        if not ob.armed:
            return self._disarmed(now)
        if not ob.in_guided and not (landing_on_target and ob.in_land):
            asked = self._guided_requested_s
            if ob.in_land and asked is not None and now - asked < lim.mode_switch_s:
                return Directive(self.state, None, request_mode=ModeRole.GUIDED, reason="waiting for GUIDED")
            if self.state not in (SEARCH, ABORT):
                # nothing is commanded in the pilot's (or the autopilot's) mode; the abort climb is owed:
                # flown, counted from then, if GUIDED is given back (the site released meanwhile)
                self._go(now, ABORT, "autopilot left GUIDED: handing back")
                self._abort_until_s, self._climb_pending, self._guided_owed = None, True, False
                return Directive(ABORT, None, release_site=True, reason="handed back")
            if self.state == ABORT and self._guided_owed and ob.in_land:  # aborted out of our LAND: ask again
                return Directive(ABORT, None, request_mode=ModeRole.GUIDED, reason="abort: waiting for GUIDED")
            return Directive(self.state, None, reason=NOT_IN_GUIDED)
        if landing_on_target and ob.height_m is not None and np.isfinite(ob.height_m):
            self._height_seen = (now, float(ob.height_m))
        # stale past the limit, not at it (an age of data time, a difference of two stamps, is 0.5000000001 s for a
        # colour image every 5 frames at 10 Hz against 0.5 s, h16 P8); NaN (unknown age) is stale too
        if not ob.frame_age_s <= lim.stale_frame_s + AGE_ROUNDING_S:
            if landing_on_target and ob.in_land and self._below_handover_by_now(now):
                return self._land_finishes_alone(now, "frames stale")
            if self.state == SEARCH:  # no site to hold over: stop the search velocity, stay searching
                return Directive(SEARCH, np.zeros(3), reason="stale frames")
            self._go(now, HOLD, f"{ob.stale_what} stale ({ob.frame_age_s:.2f} s)")
            return Directive(
                HOLD, np.zeros(3), request_mode=ModeRole.GUIDED if landing_on_target else None, reason="stale frames"
            )
        return None

    def _disarmed(self, now: float) -> Directive:
        """The autopilot reports itself disarmed: nothing is commanded, in any state. A disarm in the air
        (the pilot's kill switch, a crash or motor failure detector) or a touchdown short of the handover
        ends the landing: the site is released and no abort climb is owed (a climb, or the spiral's
        altitude, commanded to a vehicle armed again on the ground would be a take-off the companion
        chose: PX4 in OFFBOARD follows an upward velocity setpoint off the ground). Disarmed,
        ArduCopter's GUIDED runs no controller (``ModeGuided::velaccel_control_run``:
        ``is_disarmed_or_landed()`` -> ``make_safe_ground_handling``)."""
        if self.state == SEARCH:
            return Directive(SEARCH, None, reason=DISARMED)
        self._go(now, SEARCH, f"the autopilot disarmed in {self.state}: the landing is over, nothing is commanded")
        self._abort_until_s, self._climb_pending, self._guided_owed, self._lost_since = None, False, False, None
        return Directive(SEARCH, None, release_site=True, reason=DISARMED)

    def _abort_climb(self, ob: Observation) -> Directive | None:
        """ABORT (in GUIDED): climb ``abort_climb_m`` at v_z_max (by time: after the release there is no site
        to range), then SEARCH again (None: go on with the search this step). A climb owed since an abort
        out of LAND or a hand-back starts now, when GUIDED is back."""
        now = ob.now_s
        if self._climb_pending:
            self._climb_pending = self._guided_owed = False
            self._abort_until_s = now + self.limits.abort_climb_m / self.v_z_max_mps
            log.info("t=%.2f s: GUIDED back in ABORT: climbing %.1f m", now, self.limits.abort_climb_m)
        if self._abort_until_s is not None and now < self._abort_until_s:
            return Directive(ABORT, np.array([0.0, 0.0, -self.v_z_max_mps]), reason="climbing after abort")
        self._abort_until_s = None
        self._go(now, SEARCH, "abort climb done: searching again")
        return None

    def _search(self, ob: Observation) -> Directive | None:
        """SEARCH: fly the search pattern until a site is committed (None: LOCKED, go on this step)."""
        if ob.committed:
            self._go(ob.now_s, LOCKED, "site committed")
            return None
        v = ob.search_velocity
        return Directive(SEARCH, np.zeros(3) if v is None or not np.all(np.isfinite(v)) else v)

    def _committed(self, ob: Observation, landing_on_target: bool) -> Directive:
        """A site is committed (LOCKED, ALIGN, DESCEND, HOLD): release it, hold on a lost track, or servo."""
        lim = self.limits
        if ob.site_belief is not None and ob.site_belief < lim.release_belief and self.state in (ALIGN, DESCEND, HOLD):
            return self._abort(
                ob, f"site belief fell to {ob.site_belief:.2f} (< {lim.release_belief}): something moved in"
            )
        if ob.track_lost or not ob.locked:
            return self._track_lost(ob, landing_on_target)
        self._lost_since = None
        v = ob.servo_velocity
        if v is None or not np.all(np.isfinite(v)):
            self._go(ob.now_s, HOLD, "non-finite servo command")
            return Directive(
                HOLD,
                np.zeros(3),
                request_mode=ModeRole.GUIDED if landing_on_target else None,
                reason="non-finite command",
            )
        return self._servo(ob, v)

    def _track_lost(self, ob: Observation, landing_on_target: bool) -> Directive:
        """No features on the site: hold and re-acquire after ``lost_hold_s``, abort after ``lost_abort_s``."""
        lim, now = self.limits, ob.now_s
        if self._lost_since is None:
            self._lost_since = now
            self._lost_a_track = ob.track_lost or not ob.no_lock_why  # else none yet since the commit
        lost_for = now - self._lost_since
        # a track lost (and the re-lock failing since), or none yet: the lock-on failed or waits (for a colour
        # image of its own frame); counted from the first of these steps, so named by it (h23 F11)
        why = f" ({ob.no_lock_why})" if ob.no_lock_why else ""
        what = (
            ("track lost" + (f", re-lock{why}" if why else "")) if self._lost_a_track else f"no lock on the site{why}"
        )
        if lost_for >= lim.lost_abort_s:
            return self._abort(ob, f"{what} for {lost_for:.1f} s")
        if landing_on_target:
            if lost_for < lim.lost_hold_s:  # LAND keeps its last estimate; send no new target
                return Directive(DESCEND, None, reacquire=True, reason="no track: no landing target")
            if ob.in_land and self._below_handover_by_now(now):
                return self._land_finishes_alone(now, "track lost")
            self._go(now, HOLD, "track lost during the precision descent: back to GUIDED, holding")
            return Directive(HOLD, np.zeros(3), request_mode=ModeRole.GUIDED, reacquire=True, reason="no track")
        if lost_for >= lim.lost_hold_s or self.state != LOCKED:
            self._go(now, HOLD, f"{what}: holding, re-acquiring from the belief grid")
        return Directive(self.state, np.zeros(3), reacquire=True, reason="no track")

    def _servo(self, ob: Observation, v: np.ndarray) -> Directive:
        """Tracked, finite servo command ``v`` (3,) body FRD: align at constant altitude, descend, hand over."""
        lim, now = self.limits, ob.now_s
        if self.state in (LOCKED, HOLD):
            self._go(now, ALIGN, "features tracked on the site")
        if self.state == ALIGN and ob.aligned:
            self._go(now, DESCEND, "aligned over the site")
            if self.precision_landing:
                self.land_requested, self._land_asked_s = (now, ob.height_m), now
                return Directive(
                    DESCEND,
                    None,
                    request_mode=ModeRole.LAND,
                    landing_target=True,
                    reason="precision landing: LAND with LANDING_TARGET",
                )
        if self.state == DESCEND and self.precision_landing:
            if ob.height_m is not None and ob.height_m < lim.land_handover_m:
                self._go(now, TOUCHDOWN, f"{ob.height_m:.2f} m above the site: LAND finishes alone")
                return Directive(TOUCHDOWN, None)
            if not ob.in_land:  # LAND requested, not yet reported: hold and ask again
                return self._wait_for_land(ob)
            self.land_requested = None  # taken: a later wait (LAND left for GUIDED) is a new one
            return Directive(DESCEND, None, landing_target=True)
        handover = ob.height_m is not None and ob.height_m < lim.land_handover_m
        if self.state == DESCEND and (handover or self.land_requested is not None):
            if self.land_requested is None:
                log.info("t=%.2f s: %.2f m above the site: LAND asked for", now, ob.height_m)
            return self._wait_for_land(ob)  # TOUCHDOWN once the autopilot reports LAND (``_step``)
        if self.state == ALIGN:
            v = np.array([v[0], v[1], 0.0])  # hold altitude until aligned
        return Directive(self.state, v)

    def _wait_for_land(self, ob: Observation) -> Directive:
        """DESCEND with LAND asked for and not reported (yet): hold (zero velocity, in GUIDED) and ask again,
        at most every ``LAND_ASK_EVERY_S``; after ``mode_switch_s`` the reason says LAND was not taken (the
        autopilot refused it, or the request was lost). The hold changes nothing once LAND is in: ArduCopter
        takes SET_POSITION_TARGET_LOCAL_NED in its guided modes only (``ArduCopter/GCS_MAVLink_Copter.cpp``,
        ``handle_message_set_position_target_local_ned`` returns unless ``in_guided_mode()``), PX4 publishes
        a setpoint in OFFBOARD only (``src/modules/mavlink/mavlink_receiver.cpp``: ``trajectory_setpoint``
        only when ``nav_state`` is NAVIGATION_STATE_OFFBOARD). The mode is the HEARTBEAT's word, not the
        COMMAND_ACK's: a refusal leaves the mode as it was (ArduCopter's ``Copter::set_mode``,
        ``ArduCopter/mode.cpp``, returns false before changing ``flightmode``, and
        ``GCS_MAVLINK::_set_mode_common``, ``libraries/GCS_MAVLink/GCS_Common.cpp``, answers
        MAV_RESULT_FAILED; PX4's ``src/modules/commander/Commander.cpp`` answers MAV_CMD_DO_SET_MODE with
        TEMPORARILY_REJECTED when ``_user_mode_intention.change`` refuses), and a lost request gets no
        answer at all."""
        now = ob.now_s
        if self.land_requested is None:
            self.land_requested = (now, ob.height_m)
        ask = self._land_asked_s is None or not 0.0 <= now - self._land_asked_s < LAND_ASK_EVERY_S - 1e-9
        if ask:
            self._land_asked_s = now
        late = now - self.land_requested[0] >= self.limits.mode_switch_s - 1e-9
        return Directive(
            DESCEND,
            np.zeros(3),
            request_mode=ModeRole.LAND if ask else None,
            reason=LAND_NOT_TAKEN if late else WAITING_FOR_LAND,
        )

    def _below_handover_by_now(self, now: float) -> bool:
        """In a precision descent: the vehicle is below ``land_handover_m`` by now, from the last height seen
        and LAND's descent at (at most) v_z_max. Frames a second apart near the ground can miss the handover
        sample; after touchdown the frames are "no valid depth" or frozen, and a stale-frame hold took PX4
        from AUTO.PRECLAND to OFFBOARD on the ground, armed."""
        if self._height_seen is None:
            return False
        t, h = self._height_seen
        return h - self.v_z_max_mps * max(0.0, now - t) < self.limits.land_handover_m

    def _land_finishes_alone(self, now: float, why: str) -> Directive:
        self._go(now, TOUCHDOWN, f"{why} below the handover height (by the last height seen): LAND finishes alone")
        return Directive(TOUCHDOWN, None)

    def _abort(self, ob: Observation, reason: str) -> Directive:
        self._go(ob.now_s, ABORT, reason)
        self._lost_since = None
        if not ob.in_guided:  # precision descent in our LAND: take GUIDED back, then climb
            self._abort_until_s, self._climb_pending, self._guided_owed = None, True, True
            return Directive(ABORT, None, request_mode=ModeRole.GUIDED, release_site=True, reason=reason)
        self._abort_until_s, self._climb_pending = ob.now_s + self.limits.abort_climb_m / self.v_z_max_mps, False
        return Directive(ABORT, np.array([0.0, 0.0, -self.v_z_max_mps]), release_site=True, reason=reason)
