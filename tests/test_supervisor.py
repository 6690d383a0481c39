"""The landing supervisor's transitions and every failsafe, step by step."""

import numpy as np
import pytest

from evland3d.execution.supervisor import (
    ABORT,
    ALIGN,
    DESCEND,
    HOLD,
    LAND_NOT_TAKEN,
    LOCKED,
    SEARCH,
    TOUCHDOWN,
    WAITING_FOR_LAND,
    LandingSupervisor,
    Observation,
)

V = np.array([0.1, -0.05, 0.3])


def ob(t, **kw):
    base = dict(
        now_s=t,
        frame_age_s=0.05,
        link_ok=True,
        in_guided=True,
        committed=True,
        locked=True,
        aligned=False,
        servo_velocity=V,
        site_belief=0.95,
        height_m=3.0,
    )
    base.update(kw)
    return Observation(**base)


def nominal_to_descend(sup):
    assert sup.step(ob(0.0, committed=False, search_velocity=np.array([0.5, 0, 0]))).state == SEARCH
    assert sup.step(ob(0.1, locked=False)).state == LOCKED
    d = sup.step(ob(0.2))
    assert d.state == ALIGN and d.velocity[2] == 0.0  # no descent before alignment
    d = sup.step(ob(0.3, aligned=True))
    assert d.state == DESCEND and d.velocity[2] == pytest.approx(0.3)
    return sup


def test_nominal_sequence_and_land_handover():
    sup = nominal_to_descend(LandingSupervisor())
    d = sup.step(ob(5.0, aligned=True, height_m=0.5))  # LAND asked for: held until the autopilot reports it
    assert d.state == DESCEND and d.request_mode == "LAND" and np.all(d.velocity == 0)
    d = sup.step(ob(5.1, in_guided=False, in_land=True, height_m=0.5))
    assert d.state == TOUCHDOWN and d.request_mode is None and d.velocity is None
    assert [t.to_state for t in sup.transitions] == [LOCKED, ALIGN, DESCEND, TOUCHDOWN]
    assert all(t.reason for t in sup.transitions)


@pytest.mark.parametrize("precision", [False, True], ids=["ibvs", "landing_target"])
def test_a_land_the_autopilot_does_not_take_is_held_asked_again_and_said_until_it_is_reported(precision):
    """The class "a mode request the autopilot refuses or never gets", on the LAND handover, one mechanism
    for both descents: until the HEARTBEAT reports LAND the vehicle holds in GUIDED (zero velocity; never
    TOUCHDOWN, which would stop commanding a vehicle still in GUIDED), LAND is asked again every
    LAND_ASK_EVERY_S (not at the frame rate), the reason says "LAND not taken" from mode_switch_s on, and
    TOUCHDOWN comes only when LAND is reported."""
    sup = LandingSupervisor(precision_landing=precision)
    nominal_to_descend(sup) if not precision else [sup.step(ob(t, **k)) for t, k in _PRECISION_START]
    t0 = 0.3 if precision else 5.0
    if not precision:
        assert sup.step(ob(t0, aligned=True, height_m=0.5)).request_mode == "LAND"
    asks, reasons = [], []
    for t in (round(t0 + k / 10, 6) for k in range(1, 41)):  # LAND refused: the autopilot stays in GUIDED
        d = sup.step(ob(t, aligned=True, height_m=0.5 if not precision else 3.0))
        assert d.state == DESCEND and np.all(d.velocity == 0) and not d.landing_target
        asks += [round(t - t0, 1)] if d.request_mode == "LAND" else []
        reasons.append((round(t - t0, 1), d.reason))
    assert asks == [1.0, 2.0, 3.0, 4.0]
    assert {r for dt, r in reasons if dt < 2.0} == {WAITING_FOR_LAND}
    assert {r for dt, r in reasons if dt >= 2.0} == {LAND_NOT_TAKEN}
    d = sup.step(ob(t0 + 4.1, aligned=True, in_guided=False, in_land=True, height_m=0.5))
    assert d.state == TOUCHDOWN and d.velocity is None and d.request_mode is None


_PRECISION_START = [(0.0, {"committed": False}), (0.1, {"locked": False}), (0.2, {}), (0.3, {"aligned": True})]


def test_a_precision_land_left_for_guided_is_a_new_wait_with_its_own_clock():
    """LAND reported (the precision descent streams targets), then the autopilot back in GUIDED (a GCS): the
    wait for LAND starts again, "waiting for LAND" first, not "LAND not taken" at once from the first ask's
    clock (the wait said once per episode: companion ``WaitNotes``)."""
    sup = LandingSupervisor(precision_landing=True)
    [sup.step(ob(t, **k)) for t, k in _PRECISION_START]
    d = sup.step(ob(0.4, aligned=True, in_guided=False, in_land=True, height_m=3.0))
    assert d.state == DESCEND and d.landing_target and sup.land_requested is None
    d = sup.step(ob(5.0, aligned=True, height_m=2.5))  # GUIDED again, 4.7 s after LAND was asked for
    assert d.state == DESCEND and np.all(d.velocity == 0) and d.request_mode == "LAND"
    assert d.reason == WAITING_FOR_LAND and sup.land_requested == (5.0, 2.5)
    assert sup.step(ob(7.0, aligned=True, height_m=2.5)).reason == LAND_NOT_TAKEN


def test_lost_track_holds_then_recovers_then_aborts_when_lost_too_long():
    sup = nominal_to_descend(LandingSupervisor())
    d = sup.step(ob(1.0, aligned=True, track_lost=True))
    assert d.state == HOLD and np.all(d.velocity == 0) and d.reacquire
    d = sup.step(ob(1.2, aligned=True))  # re-acquired, still aligned
    assert d.state == DESCEND
    assert [(t.from_state, t.to_state) for t in sup.transitions[-3:]] == [
        (DESCEND, HOLD),
        (HOLD, ALIGN),
        (ALIGN, DESCEND),
    ]
    for t in np.arange(2.0, 6.0, 0.1):
        d = sup.step(ob(t, track_lost=True))
        assert d.velocity is not None and np.all(np.isfinite(d.velocity))
        if d.state == ABORT:
            break
    assert d.state == ABORT and d.release_site and d.velocity[2] < 0  # climbs (FRD: -z is up)
    assert t - 2.0 == pytest.approx(3.0, abs=0.11)


def test_site_belief_dropping_during_descent_aborts_and_climbs_then_searches():
    sup = nominal_to_descend(LandingSupervisor())
    d = sup.step(ob(2.0, aligned=True, site_belief=0.3, height_m=2.0))
    assert d.state == ABORT and "belief" in sup.transitions[-1].reason and d.velocity[2] < 0
    d = sup.step(ob(2.1, committed=False, height_m=None))  # released: no site to range
    assert d.state == ABORT and d.velocity[2] < 0
    d = sup.step(ob(5.2, committed=False, height_m=None))  # 1 m at 0.3 m/s takes 3.33 s
    assert d.state == ABORT and d.velocity[2] < 0
    d = sup.step(ob(5.4, committed=False, height_m=None, search_velocity=np.array([0.5, 0, 0])))
    assert d.state == SEARCH


@pytest.mark.parametrize(
    "fault, expect_velocity",
    [
        (dict(frame_age_s=1.0), "zero"),
        (dict(servo_velocity=np.array([np.nan, 0, 0])), "zero"),
        (dict(link_ok=False), "none"),
    ],
)
def test_faults_hold_or_stop_commanding(fault, expect_velocity):
    sup = nominal_to_descend(LandingSupervisor())
    d = sup.step(ob(1.0, aligned=True, **fault))
    assert d.state == HOLD
    if expect_velocity == "zero":
        assert d.velocity is not None and np.all(d.velocity == 0)
    else:
        assert d.velocity is None


def test_leaving_guided_hands_back_and_never_commands():
    sup = nominal_to_descend(LandingSupervisor())
    d = sup.step(ob(1.0, aligned=True, in_guided=False))
    assert d.state == ABORT and d.velocity is None and d.release_site
    for t in (1.1, 1.5, 3.0):
        assert sup.step(ob(t, in_guided=False)).velocity is None


def test_guided_given_back_after_a_hand_back_flies_the_abort_climb_then_searches_afresh():
    """The pilot takes LOITER during DESCEND and gives GUIDED back 4 s later: ABORT flew nothing in LOITER,
    so the climb it promised is flown from when GUIDED is back (abort_climb_m at v_z_max, 3.33 s), and only
    then "abort climb done" and SEARCH, asking for a fresh cross-check (``recheck_commit``), so that a commit
    afterwards is checked on what the camera sees after the climb. (Was: "abort climb done" at GUIDED's first step,
    no climb flown, and the same site re-committed 0.2 s later from the check taken before, **fixed**.)"""
    sup = nominal_to_descend(LandingSupervisor(v_z_max_mps=0.3))
    d = sup.step(ob(1.0, aligned=True, in_guided=False))  # LOITER
    assert d.state == ABORT and d.velocity is None and d.release_site
    for t in np.arange(1.1, 5.0, 0.1):  # the pilot flies: nothing commanded, GUIDED never asked for
        d = sup.step(ob(t, committed=False, in_guided=False, height_m=None))
        assert d.state == ABORT and d.velocity is None and d.request_mode is None
    for t in np.arange(5.0, 8.3, 0.1):  # GUIDED again at t=5: the climb, 1 m at 0.3 m/s, until t=8.33
        d = sup.step(ob(t, committed=False, height_m=None))
        assert d.state == ABORT and list(d.velocity) == [0.0, 0.0, -0.3] and not d.recheck_commit
    d = sup.step(ob(8.4, committed=False, height_m=None, search_velocity=np.zeros(3)))
    assert d.state == SEARCH and d.recheck_commit and not d.release_site  # (no site left to release)
    last = sup.transitions[-1]
    assert (last.from_state, last.to_state, last.time_s) == (ABORT, SEARCH, 8.4) and "climb done" in last.reason
    assert sup.step(ob(8.5, locked=False)).state == LOCKED  # a commit from now on


@pytest.mark.parametrize(("precision", "at"), [(False, "ALIGN"), (True, "ALIGN"), (False, "DESCEND")])
def test_a_land_the_pilot_chose_is_handed_back_and_never_taken_back(precision, at):
    """Verification pass: the pilot switched to LAND during ALIGN; the companion handed back, then asked for
    GUIDED (the climb it owed after the hand-back read as an abort out of its own LAND), took the vehicle out
    of the pilot's LAND, climbed and landed elsewhere (both autopilots, both landing modes). A LAND the
    companion did not ask for is the pilot's: handed back, GUIDED never asked for while it lasts. (In a
    precision descent the companion asked for LAND itself: that LAND is its own.)"""
    sup = LandingSupervisor(v_z_max_mps=0.3, precision_landing=precision)
    if at == "DESCEND":
        nominal_to_descend(sup)
    else:
        assert sup.step(ob(0.0, committed=False)).state == SEARCH
        sup.step(ob(0.1, locked=False))
        assert sup.step(ob(0.2, aligned=False)).state == ALIGN
    d = sup.step(ob(1.0, aligned=at == "DESCEND", in_guided=False, in_land=True))  # the pilot's LAND
    assert d.state == ABORT and d.velocity is None and d.request_mode is None and d.release_site
    for t in np.arange(1.1, 6.0, 0.1):  # LAND flies the vehicle down: nothing commanded, nothing asked for
        d = sup.step(ob(t, committed=False, in_guided=False, in_land=True, height_m=None))
        assert d.state == ABORT and d.velocity is None and d.request_mode is None, (t, d)


def test_the_companion_carries_a_fresh_cross_check_out_on_the_pipeline():
    """``recheck_commit`` (the end of an abort climb) reaches ``SitePipeline.release_site``, as
    ``release_site`` does; only a released site is logged as one (``released_site``: what counts aborts)."""
    from types import SimpleNamespace

    from evland3d.config import load_config
    from evland3d.execution.companion import CompanionStep
    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.execution.params import SupervisorLimits
    from evland3d.execution.supervisor import Directive

    companion = CompanionStep(load_config(), MavlinkLink(None, dry_run=True), SimpleNamespace(write=lambda r: None))
    companion.controller = SimpleNamespace(supervisor=SimpleNamespace(limits=SupervisorLimits()))
    calls = []
    companion.pipeline = SimpleNamespace(release_site=lambda: calls.append(1))
    for d, released in (
        (Directive(SEARCH, None, recheck_commit=True), False),
        (Directive(ABORT, None, release_site=True), True),
    ):
        rec: dict = {}
        companion._follow(1.0, d, None, None, rec, received=companion.now())
        assert rec.get("released_site", False) is released
    assert len(calls) == 2


def test_search_never_passes_on_a_non_finite_search_command():
    sup = LandingSupervisor()
    d = sup.step(ob(0.0, committed=False, search_velocity=np.array([np.inf, 0, 0])))
    assert d.state == SEARCH and np.all(d.velocity == 0)


def test_regression_a_stale_frame_in_search_holds_the_search_and_the_site_is_still_committed():
    """A slow first frame (the pipeline's first step took 1 s on a loaded machine) was "stale" in SEARCH:
    the supervisor went to HOLD with no site, so the commit was never taken (**fixed**): in SEARCH a
    stale frame stops the search velocity (zero) and the search goes on."""
    sup = LandingSupervisor()
    d = sup.step(ob(0.0, frame_age_s=1.03, committed=False, search_velocity=np.array([0.5, 0, 0])))
    assert d.state == SEARCH and np.all(d.velocity == 0) and sup.transitions == []
    assert sup.step(ob(0.1, locked=False)).state == LOCKED  # the next fresh frame commits


def _to(state, precision=False):
    """A supervisor in ``state`` (with the observation that keeps it there), for the disarm members."""
    sup = LandingSupervisor(precision_landing=precision)
    if state == SEARCH:
        sup.step(ob(0.0, committed=False, search_velocity=np.array([0.5, 0, 0])))
        return sup, {"committed": False, "search_velocity": np.array([0.5, 0, 0])}
    if state in (DESCEND, HOLD) and not precision:
        nominal_to_descend(sup)
    if state == ALIGN or precision:
        sup.step(ob(0.0, committed=False))
        sup.step(ob(0.1, locked=False))
        sup.step(ob(0.2))
    if state == HOLD:
        sup.step(ob(1.0, aligned=True, frame_age_s=2.0))
    if state == ABORT:  # the pilot took LOITER in DESCEND: handed back, the climb owed
        nominal_to_descend(sup)
        sup.step(ob(1.0, in_guided=False))
        return sup, {"committed": False}
    if precision:  # aligned: LAND asked for, then reported
        assert sup.step(ob(0.3, aligned=True)).request_mode == "LAND"
        assert sup.step(ob(0.4, aligned=True, in_guided=False, in_land=True)).landing_target
        return sup, {"aligned": True, "in_guided": False, "in_land": True}
    return sup, {"aligned": state != ALIGN}


@pytest.mark.parametrize(
    "state, precision",
    [(SEARCH, False), (ALIGN, False), (DESCEND, False), (HOLD, False), (ABORT, False), (DESCEND, True)],
    ids=["search", "align", "descend", "hold", "abort-owed-climb", "precision-land"],
)
def test_a_disarmed_vehicle_is_never_commanded_and_a_disarm_ends_the_landing(state, precision):
    """The class "the autopilot reports itself disarmed" (the kill switch or a crash detector in the air,
    a touchdown short of the handover, a vehicle not yet armed), in every state the companion can be in:
    no velocity, no mode request, no landing target while disarmed; the site released and no abort
    climb owed, so the vehicle armed again on the ground is not flown off it (a climb owed after a
    hand-back, the spiral's altitude); armed again, the supervisor searches afresh, commanding
    nothing until a new commit."""
    sup, keep = _to(state, precision)
    assert sup.state == state
    d = sup.step(ob(2.0, armed=False, **keep))
    assert d.velocity is None and d.request_mode is None and not d.landing_target
    assert d.state == SEARCH and d.reason.startswith("disarmed")
    assert d.release_site == (state != SEARCH)
    if state != SEARCH:
        assert "disarmed in " + state in sup.transitions[-1].reason
    for t in np.arange(2.1, 4.0, 0.1):  # disarmed on the ground: nothing, whatever the frames say
        d = sup.step(ob(t, armed=False, aligned=True, frame_age_s=5.0 if t > 3 else 0.05))
        assert d.velocity is None and d.request_mode is None and not d.landing_target and d.state == SEARCH
    # armed again (in GUIDED) by the crew: no climb owed, no site: nothing but a fresh search
    d = sup.step(ob(4.0, committed=False))
    assert d.state == SEARCH and not np.any(d.velocity)
