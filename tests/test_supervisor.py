"""The landing supervisor's transitions and every failsafe, step by step."""

import numpy as np
import pytest

from evland3d.execution.supervisor import (
    ABORT,
    ALIGN,
    DESCEND,
    HOLD,
    LOCKED,
    SEARCH,
    TOUCHDOWN,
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
    d = sup.step(ob(5.0, aligned=True, height_m=0.5))
    assert d.state == TOUCHDOWN and d.request_mode == "LAND" and d.velocity is None
    assert [t.to_state for t in sup.transitions] == [LOCKED, ALIGN, DESCEND, TOUCHDOWN]
    assert all(t.reason for t in sup.transitions)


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
