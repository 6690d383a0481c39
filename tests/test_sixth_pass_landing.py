"""Sixth hostile pass (issue 14), the vehicle side: the LAND handover, the run that ends on a failing source
or link, the frames after the handover, the waits said once.

Fast tests of the companion step (``CompanionStep``) on the sample TUM recording against a link whose state
the test sets (``_Link``); the closed-loop flights against both simulated autopilots are in
tests/test_simulate.py (a LAND refused or lost) and tests/test_hostile_classes.py (the CLI on a failing
source and a closing autopilot).
"""

from __future__ import annotations

import io
import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest
from fake_links import StateLink

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.errors import FrameError, OutputError, SourceError
from evland3d.execution.companion import NO_HEARTBEAT_WARN_S, CompanionStep, JsonLinesLog, WaitNotes
from evland3d.execution.mavlink_link.connection import LinkError
from evland3d.execution.supervisor import DESCEND, TOUCHDOWN, LandingSupervisor, Observation
from evland3d.io.base import Reader
from evland3d.io.registry import open_source
from evland3d.onboard import run_onboard, summary_line

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
COMPANION_LOG = "evland3d.execution.companion"


def _frames():
    reader = open_source(str(SAMPLE), load_color=True)
    try:
        return list(reader.frames())
    finally:
        reader.close()


def _companion(tmp_path, link, t):
    cfg = load_config(overrides=["search.pattern=hover"])
    return CompanionStep(cfg, link, JsonLinesLog(tmp_path / "onboard.jsonl"), clock=lambda: t["now"])


def _records(tmp_path):
    return [json.loads(line) for line in (tmp_path / "onboard.jsonl").read_text().splitlines()]


def _waiting_for_land(companion, t0: float) -> LandingSupervisor:
    """The companion's supervisor driven (its own steps) down to the handover: DESCEND, LAND asked for at
    0.4 m, the autopilot still in GUIDED."""
    sup = companion.controller.supervisor
    v = np.zeros(3)
    base = dict(frame_age_s=0.0, link_ok=True, in_guided=True, servo_velocity=v, height_m=2.0)
    sup.step(Observation(now_s=t0, committed=True, **base))
    sup.step(Observation(now_s=t0 + 0.1, committed=True, locked=True, **base))
    sup.step(Observation(now_s=t0 + 0.2, committed=True, locked=True, aligned=True, **base))
    base["height_m"] = 0.4
    d = sup.step(Observation(now_s=t0 + 0.3, committed=True, locked=True, aligned=True, **base))
    assert d.state == DESCEND and d.request_mode == "LAND" and np.all(d.velocity == 0)
    companion.state = sup.state
    return sup


@pytest.mark.parametrize("between", ["idle-tick", "failsafe"])
def test_a_land_the_heartbeat_reports_between_frames_is_touchdown_and_no_hold_takes_it_back(tmp_path, between):
    """F1: the supervisor holds in DESCEND until the HEARTBEAT reports the LAND it asked for. When the report
    comes between frames (an idle tick of a stalled camera, or the run ending on it: the source's end, a
    failing source), the companion is in TOUCHDOWN at once: neither the stale-frame hold nor the failsafe's
    final hold is sent, and ArduPilot's final hold would ask GUIDED back from the companion's own LAND."""
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)
    try:
        companion.step(_frames()[0])
        sup = _waiting_for_land(companion, 0.1)
        link.mode = "LAND"  # the autopilot took it; the next HEARTBEAT says so
        t["now"] = 2.0  # past stale_frame_s: an idle tick would hold
        if between == "idle-tick":
            companion.idle()
            assert companion.state == TOUCHDOWN and sup.state == TOUCHDOWN
        assert companion.failsafe("the source ended", event="source_ended") is False
    finally:
        companion.record_log.close()
    assert companion.state == TOUCHDOWN and not companion.commanding
    assert link.final_holds == [] and link.sent == [] and ("GUIDED" not in [m for _, m in link.modes])
    recs = _records(tmp_path)
    assert [r["event"] for r in recs if r.get("event") in ("land_taken", "hold", "source_ended")] == [
        "land_taken",
        "source_ended",
    ]
    assert sup.transitions[-1].to_state == TOUCHDOWN and "reports LAND" in sup.transitions[-1].reason


def test_a_land_not_reported_keeps_the_failsafe_hold(tmp_path):
    """F1, the other side: while LAND is asked for and the autopilot still reports GUIDED, the companion is
    commanding (DESCEND): a run that ends there takes the failsafe's final hold."""
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)
    try:
        companion.step(_frames()[0])
        _waiting_for_land(companion, 0.1)
        t["now"] = 2.0
        assert companion.commanding
        assert companion.failsafe("the source ended", event="source_ended") is True
    finally:
        companion.record_log.close()
    assert link.final_holds == [2.0] and companion.state == DESCEND


# --------------------------------------------------------------------------- #
# F4/F5: the waits said once per episode
# --------------------------------------------------------------------------- #


def test_a_wait_is_said_once_per_episode_and_its_end_when_asked():
    said = []

    class _Log:
        def warning(self, fmt, msg):
            said.append(msg)

    w = WaitNotes(_Log())  # type: ignore[arg-type]
    for now, waiting in [(0, True), (1, True), (2, False), (3, True), (4, True)]:
        w.note("link", now, waiting, not waiting, lambda: "lost", back=lambda lasted: f"back after {lasted:.0f} s")
    assert said == ["lost", "back after 2 s", "lost"] and w.episodes == {"link": 2}


def _fly_frames(companion, link, t, frames, plan):
    """``plan(k, link)`` sets the link's state before frame k, at t = 0.5 k s (the frames are stepped once each)."""
    for k, frame in enumerate(frames):
        t["now"] = 0.5 * k
        plan(k, link)
        companion.step(frame)


def _warnings(caplog, text):
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


def test_the_link_lost_and_back_is_said_once_per_episode_and_counted(tmp_path, caplog):
    """F4/F5: the link lost twice (frames 2-3 in SEARCH, 6-7 in ALIGN: the sample commits meanwhile): "link
    lost" once per episode with the state it was lost in, "link back" with how long it lasted, the summary's
    ``link_losses``; the records say it every frame."""
    caplog.set_level(logging.WARNING, logger=COMPANION_LOG)
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)

    def plan(k, link):
        link.up = k not in (2, 3, 6, 7)

    try:
        _fly_frames(companion, link, t, _frames(), plan)
        s = companion.summary()
    finally:
        companion.record_log.close()
    lost, back = _warnings(caplog, "MAVLink link lost"), _warnings(caplog, "MAVLink link back")
    assert lost == [
        "MAVLink link lost at t=1.0 s in SEARCH: nothing is sent until the autopilot's HEARTBEAT is back",
        "MAVLink link lost at t=3.0 s in ALIGN: nothing is sent until the autopilot's HEARTBEAT is back (ArduPilot's "
        "GUID_TIMEOUT stops the vehicle; PX4 takes its offboard-loss failsafe)",
    ]
    assert back == [
        "MAVLink link back at t=2.0 s (lost for 1.0 s)",
        "MAVLink link back at t=4.0 s (lost for 1.0 s)",
    ]
    assert s["link_losses"] == 2
    assert sum(1 for r in _records(tmp_path) if r.get("link_ok") is False) == 4


def test_a_disarmed_autopilot_is_said_once_until_it_is_armed(tmp_path, caplog):
    """F4/F5: a companion started before the flight (on the ground, disarmed, frames 0-3): one WARNING that
    it waits, not one a frame (the records say it every frame); then armed, it commands."""
    from evland3d.execution.supervisor import DISARMED

    caplog.set_level(logging.WARNING, logger=COMPANION_LOG)
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)

    def plan(k, link):
        link.armed = k > 3

    try:
        _fly_frames(companion, link, t, _frames(), plan)
    finally:
        companion.record_log.close()
    assert _warnings(caplog, "disarmed") == [
        "the autopilot is disarmed: the companion waits, commanding nothing, until it is armed"
    ]
    assert [r["frame_index"] for r in _records(tmp_path) if r.get("reason") == DISARMED] == [0, 1, 2, 3]
    assert link.sent  # armed, it commands


def test_no_heartbeat_within_5_s_of_the_start_is_said_once(tmp_path, caplog):
    """F4/F5: no autopilot HEARTBEAT at all (a wrong port or system id): said once, NO_HEARTBEAT_WARN_S after
    the start, with the link's address, whether the frames come or the camera stalls (idle ticks); its
    first HEARTBEAT is said when it comes."""
    caplog.set_level(logging.WARNING, logger=COMPANION_LOG)
    t, link = {"now": 0.0}, StateLink()
    link.up, link.last_heartbeat_s = False, None
    companion = _companion(tmp_path, link, t)
    frames = _frames()
    try:
        for k, frame in enumerate(frames[:4]):  # 0 .. 4.5 s: nothing said yet
            t["now"] = 1.5 * k
            companion.step(frame)
            companion.idle()
        assert not _warnings(caplog, "HEARTBEAT")
        for k in range(20):  # the camera stalls too: idle ticks to 7.5 s
            t["now"] = 5.2 + 0.1 * k
            companion.idle()
        assert t["now"] >= NO_HEARTBEAT_WARN_S
        link.up = True
        t["now"] = 8.0
        companion.step(frames[4])
    finally:
        companion.record_log.close()
    assert _warnings(caplog, "HEARTBEAT") == [
        "no HEARTBEAT from the autopilot on udpout:127.0.0.1:14550 after 5 s: wrong port, system id or a dead "
        "link? (nothing is commanded until one comes)",
        "first HEARTBEAT from the autopilot at t=8.0 s",
    ]


# --------------------------------------------------------------------------- #
# F7: the frames after the handover
# --------------------------------------------------------------------------- #


def test_frames_after_the_handover_are_recorded_not_announced_not_counted(tmp_path, caplog):
    """F7: after the handover (TOUCHDOWN: LAND has the vehicle) the camera nears the ground: below its minimum
    range ("no valid depth"), then the same image again. Those frames are the landing working: each is in the
    log with ``after_handover``, none is announced on stderr nor counted as skipped; the summary says
    ``skipped_after_handover``, and once LAND has disarmed the vehicle, ``landed`` (its line: "(landed)")."""
    caplog.set_level(logging.WARNING, logger=COMPANION_LOG)
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)
    frames = _frames()
    try:
        companion.step(frames[0])
        _waiting_for_land(companion, 0.1)
        link.mode = "LAND"
        t["now"] = 0.5
        companion.step(frames[1])  # the HEARTBEAT reports LAND: TOUCHDOWN
        assert companion.state == TOUCHDOWN
        for k in range(4):
            t["now"] = 0.6 + 0.1 * k
            companion.step(FrameError(f"frame {k + 2}: no valid depth (the camera is below its minimum range)"))
        t["now"] = 1.0
        companion.step(frames[1])  # the same image again
        link.armed = False  # LAND finished: the land detector disarmed it
        t["now"] = 1.2
        companion.idle()
        s = companion.summary()
    finally:
        companion.record_log.close()
    assert companion.finished and s["landed"] is True and "ended_by" not in s
    assert s["skipped"] == 0 and s["skipped_after_handover"] == 5 and s["state"] == TOUCHDOWN
    line = summary_line("onboard", s, False, "onboard.jsonl")
    assert line.startswith("onboard: 2 frames, final state TOUCHDOWN (landed), ") and "skipped" not in line
    skips = [r for r in _records(tmp_path) if r.get("event") == "frame_skipped"]
    assert len(skips) == 5 and all(r["after_handover"] is True for r in skips)
    assert not [r for r in caplog.records if "skipping" in r.getMessage()]
    assert companion.first_skip_error is None


def test_frames_before_the_handover_are_still_announced_and_counted(tmp_path, caplog):
    """F7, the other side: a bad frame while the companion commands (here in DESCEND, LAND asked for and not
    yet reported) is a fault: announced and counted as before."""
    caplog.set_level(logging.WARNING, logger=COMPANION_LOG)
    t, link = {"now": 0.0}, StateLink()
    companion = _companion(tmp_path, link, t)
    try:
        companion.step(_frames()[0])
        _waiting_for_land(companion, 0.1)
        t["now"] = 0.5
        companion.step(FrameError("frame 1: no valid depth"))
        s = companion.summary()
    finally:
        companion.record_log.close()
    assert s["skipped"] == 1 and "skipped_after_handover" not in s
    assert [r.getMessage() for r in caplog.records if "skipping" in r.getMessage()] == [
        "skipping a frame: frame 1: no valid depth"
    ]


# --------------------------------------------------------------------------- #
# F13: a run that ends on a failing source, link or log still has its summary
# --------------------------------------------------------------------------- #


class _FailingReader(Reader):
    """The sample recording whose source fails (``exc``) after ``n`` frames (a camera unplugged, a bag cut)."""

    def __init__(self, exc: Exception, n: int):
        self.inner = open_source(str(SAMPLE), load_color=True)
        self.path, self.exc, self.n = self.inner.path, exc, n

    def __len__(self):
        return len(self.inner)

    def read(self, index):
        return self.inner.read(index)

    def frames(self, max_frames=None, min_period_s=0.0):
        for k, item in enumerate(self.inner.frames(max_frames, min_period_s)):
            if k == self.n:
                raise self.exc
            yield item

    def close(self):
        self.inner.close()


class _ClosingLink(StateLink):
    """The autopilot closes the connection at the 5th poll (``MavlinkLink.poll`` raises LinkError)."""

    polls = 0

    def poll(self, now_s):
        self.polls += 1
        if self.polls == 5:
            raise LinkError("MAVLink tcp:127.0.0.1:5760: the autopilot closed the connection")
        return super().poll(now_s)


@pytest.mark.parametrize("fails", ["source", "link"])
def test_a_run_a_failing_source_or_link_ends_writes_its_summary_record(tmp_path, fails):
    """F13: the failsafe's record, then the summary record (frames, skips, transitions, ``ended_by``); the
    exception carries the summary (``onboard_summary``) for the CLI's line. Was: the log ended on the
    failsafe's record, no summary anywhere."""
    t = {"now": 0.0}
    if fails == "source":
        exc, event = SourceError("the camera stopped: no frame for 2.0 s"), "source_failed"
        reader, link = _FailingReader(exc, 4), StateLink()
    else:
        exc, event = LinkError("the autopilot closed the connection"), "link_failed"
        reader, link = open_source(str(SAMPLE), load_color=True), _ClosingLink()
    with pytest.raises(type(exc)) as err:
        run_onboard(load_config(), reader, link, tmp_path / "onboard.jsonl", clock=lambda: t["now"])
    recs = _records(tmp_path)
    assert [r.get("event") for r in recs[-2:]] == [event, "summary"]
    s = recs[-1]
    assert s["frames"] == 4 and s["ended_by"] == str(err.value) and err.value.onboard_summary == s
    assert "the camera stopped" in s["ended_by"] if fails == "source" else "closed the connection" in s["ended_by"]


def test_a_run_the_log_ends_has_no_summary_record_but_the_exception_carries_it(tmp_path, monkeypatch):
    """F13, the log itself failing (a full disk): nothing more is written to it; the summary still reaches
    the CLI's line through the exception."""
    writes = {"n": 0}
    real_write = JsonLinesLog.write

    def write(self, record):
        writes["n"] += 1
        if writes["n"] > 3:
            raise OutputError("cannot write the onboard log: No space left on device")
        real_write(self, record)

    monkeypatch.setattr(JsonLinesLog, "write", write)
    t = {"now": 0.0}
    reader = open_source(str(SAMPLE), load_color=True)
    with pytest.raises(OutputError) as err:
        run_onboard(load_config(), reader, StateLink(), tmp_path / "onboard.jsonl", clock=lambda: t["now"])
    assert writes["n"] == 4  # the failing write, nothing tried after it
    assert err.value.onboard_summary is not None and err.value.onboard_summary["event"] == "summary"
    assert all(r.get("event") != "summary" for r in _records(tmp_path))


def test_the_cli_prints_the_summary_line_then_the_one_error_line(tmp_path, monkeypatch):
    """F13, the CLI: ``onboard`` on a source failing mid-run prints its summary line (frames, the final state,
    setpoints, the log), then the one error line, and exits 2 (stdout and stderr into one stream: the order
    a terminal shows)."""
    import evland3d.io.registry as registry

    real_open = registry.open_source
    monkeypatch.setattr(registry, "open_source", lambda *a, **k: _FailingReader(SourceError("the camera stopped"), 3))
    both = io.StringIO()
    monkeypatch.setattr(sys, "stdout", both)
    monkeypatch.setattr(sys, "stderr", both)
    log_path = tmp_path / "onboard.jsonl"
    rc = main(["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(log_path)])
    monkeypatch.setattr(registry, "open_source", real_open)
    lines = [line for line in both.getvalue().splitlines() if line.strip()]
    assert rc == 2
    assert lines[-2].startswith("onboard: 3 frames, final state ") and lines[-2].endswith(f"log: {log_path}")
    assert lines[-1] == "evland3d: error: the camera stopped"
    assert json.loads(log_path.read_text().splitlines()[-1])["event"] == "summary"


@pytest.mark.parametrize(
    "signal_name, says",
    [
        ("SIGINT", "Ctrl-C: stopped by the operator"),
        ("SIGTERM", "SIGTERM: stopped by the system"),
        ("SIGHUP", "SIGHUP: the terminal closed"),
    ],
)
def test_a_stopped_run_says_what_stopped_it(tmp_path, signal_name, says):
    """h9 (wording): a SIGHUP's records said "stopped by the operator"; a closed terminal or a dropped SSH
    session is no operator's stop. One wording per stop signal (``signals.stop_reason``), onboard and simulate."""
    from evland3d.signals import Terminated

    exc = KeyboardInterrupt() if signal_name == "SIGINT" else Terminated(signal_name)
    t = {"now": 0.0}
    summary = run_onboard(
        load_config(), _FailingReader(exc, 3), StateLink(), tmp_path / "onboard.jsonl", clock=lambda: t["now"]
    )
    assert summary["interrupted"] is True and summary["ended_by"].startswith(says), summary["ended_by"]
