"""Fault injection in the onboard loop, against the simulated ArduCopter and the simulated PX4 over UDP loopback.

A recorded simulated flight is replayed through ``run_onboard`` by a reader wrapper that injects the
fault (dropped, duplicated, reordered, late, frozen or stalled frames, a failing source), while hooks
act on the link (the autopilot's replies cut for 5 s, junk packets at the companion, a GCS switching
the autopilot out of the companion's mode) or the process (SIGTERM, a full disk, a bug). Every
vehicle-commanding fault runs against both autopilots (``kind``: ``ardupilot`` in GUIDED, ``px4`` in
OFFBOARD) with the reaction that is right for that autopilot (docs/execution.md, "PX4"). Each test
checks the documented reaction in the JSON-lines log and that every velocity setpoint, as logged and
as received by the simulated autopilot, was finite and within the limits.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import threading
import time

import numpy as np
import pytest
from fake_links import StateLink
from pymavlink.dialects.v20 import ardupilotmega as M
from scenario_helpers import CAMERA_212X120, record_simulated_flight

from evland3d.config import SimVehicleConfig, load_config
from evland3d.errors import OutputError, SourceError
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.execution.mavlink_messages import PX4_MODES, px4_custom_mode
from evland3d.io.base import Reader
from evland3d.io.registry import open_source
from evland3d.onboard import run_onboard
from evland3d.sim.autopilot import GUIDED, UdpAutopilotServer, make_sim_autopilot
from evland3d.sim.autopilot.px4 import COM_OF_LOSS_T_S
from evland3d.sim.vehicle import Vehicle

pytestmark = pytest.mark.slow  # each test flies the onboard loop against the simulated autopilot

LIMITS = (0.25, 0.30)
TINY_CAMERA = [*CAMERA_212X120, "cloud.pixel_stride=1"]
N_FRAMES = 101  # 10 s at 10 Hz
AUTOPILOTS = ("ardupilot", "px4")
both_autopilots = pytest.mark.parametrize("kind", AUTOPILOTS)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A recorded 10 s simulated flight, 212x120 (commit at 0.2 s, then ALIGN in the replay)."""
    return record_simulated_flight(tmp_path_factory.mktemp("faults"), 10.0, TINY_CAMERA)


class FaultyReader(Reader):
    """Wraps a reader: ``fault(k, frame) -> list of items`` replaces the k-th frame, ``hooks[k]()`` runs
    before it is delivered, ``pace_hz`` delivers frames on the wall clock as a live camera would (and
    makes the reader ``live``: the loop waits for it with idle ticks, execution.frame_wait);
    ``ends_after``: the source runs out after that many frames (a recording shorter than the flight)."""

    def __init__(
        self, inner: Reader, fault=None, hooks=None, pace_hz: float | None = None, ends_after: int | None = None
    ):
        self.inner, self.path = inner, inner.path
        self.fault, self.hooks, self.pace_hz = fault, hooks or {}, pace_hz
        self.ends_after = ends_after

    @property
    def live(self) -> bool:
        return self.pace_hz is not None

    def __len__(self):
        return len(self.inner)

    def read(self, index):
        return self.inner.read(index)

    def frames(self, max_frames=None, min_period_s=0.0):
        t0 = time.monotonic()
        for k, item in enumerate(self.inner.frames(max_frames, min_period_s)):
            if self.ends_after is not None and k >= self.ends_after:
                return
            if self.pace_hz:
                delay = t0 + k / self.pace_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            for hook in self.hooks.get(k, ()):
                hook()
            yield from (self.fault(k, item) if self.fault is not None else [item])

    def close(self):
        self.inner.close()


class RecordingServer(UdpAutopilotServer):
    """The simulated autopilot; ``silent`` cuts everything it sends (the link is lost); every setpoint it
    receives is kept with the wall time and the flight mode behaviour it found the autopilot in (GUIDED
    = 4: ArduPilot GUIDED, PX4 OFFBOARD), every mode command with the wall time and its main/sub mode."""

    def __init__(self, autopilot):
        super().__init__(autopilot)
        self.silent = threading.Event()
        self.setpoints = []
        self.mode_commands = []
        real_handle = autopilot.handle

        def handle(msg, now_s):
            kind = msg.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((time.monotonic(), autopilot.mode, msg.vx, msg.vy, msg.vz))
            elif kind == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE:
                self.mode_commands.append((time.monotonic(), msg.get_srcSystem(), int(msg.param2), int(msg.param3)))
            real_handle(msg, now_s)

        autopilot.handle = handle

    def send(self, msg):
        if not self.silent.is_set():
            super().send(msg)


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def fly(
    tmp_path,
    flight,
    fault=None,
    hooks=None,
    pace_hz=None,
    max_frames=None,
    kind="ardupilot",
    raises=None,
    linger_s=0.0,
    ends_after=None,
    link_autopilot=None,
    link_timeout_s=1.5,
):
    """Replay ``flight`` through run_onboard against the simulated autopilot ``kind`` (ardupilot: airborne,
    armed, GUIDED; px4: airborne, armed, OFFBOARD); ``raises``: the exception run_onboard must end with;
    ``linger_s``: the autopilot runs on that long after the companion stopped; ``ends_after``: the source's
    frames (FaultyReader); ``link_autopilot``: the link's dialect (``execution.autopilot``), default
    ``kind`` (another: the flight starts once the link is up, the companion's mode never reported);
    ``link_timeout_s``: the link's (MavlinkLink's default 1.5 s); a test of something else than the link gives
    it room, so a HEARTBEAT the loaded test machine sends late (1.9 s was seen) is no link loss in it.
    Returns (records, server, link)."""
    vehicle = Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0])
    ap_kw = {"initial_mode": "OFFBOARD"} if kind == "px4" else {}
    server = RecordingServer(make_sim_autopilot(kind, vehicle, **ap_kw))
    server.start(step_hz=50)
    dialect = link_autopilot or kind
    link = MavlinkLink(
        f"udpout:127.0.0.1:{server.port}",
        v_xy_max_mps=LIMITS[0],
        v_z_max_mps=LIMITS[1],
        autopilot=dialect,
        link_timeout_s=link_timeout_s,
    )
    log = tmp_path / "onboard.jsonl"

    def ready():
        return link.link_ok(time.monotonic()) and (link.in_guided or dialect != kind)

    try:
        deadline = time.monotonic() + 5
        while not ready() and time.monotonic() < deadline:
            link.poll(time.monotonic())
            time.sleep(0.02)
        assert ready()
        rig = {"server": server, "link": link}
        hooks = hooks(rig) if callable(hooks) else hooks
        reader = FaultyReader(open_source(str(flight), load_color=True), fault, hooks, pace_hz, ends_after)
        # a replay cannot fly the search (its images are recorded): the pilot's pattern, and the link's
        # limits are the landing limits (execution.mavlink_link.link_options)
        cfg = load_config(overrides=["cloud.pixel_stride=1", "search.pattern=hover"])
        if raises is None:
            run_onboard(cfg, reader, link, log, max_frames=max_frames)
        else:
            with pytest.raises(raises):
                run_onboard(cfg, reader, link, log, max_frames=max_frames)
        time.sleep(linger_s)
    finally:
        server.stop()
        link.close()
        server.close()
    return _records(log), server, link


def check_every_command_safe(records, server):
    """Every setpoint logged and every setpoint the autopilot received: finite, within the limits."""
    logged = [np.array(r["command_body_frd"]) for r in records if "command_body_frd" in r]
    for v in logged:
        assert np.all(np.isfinite(v))
        assert np.hypot(v[0], v[1]) <= LIMITS[0] + 2e-5 and abs(v[2]) <= LIMITS[1] + 2e-5
    for _, _, vx, vy, vz in server.setpoints:
        assert all(math.isfinite(x) for x in (vx, vy, vz))
        assert math.hypot(vx, vy) <= LIMITS[0] * (1 + 1e-6) and abs(vz) <= LIMITS[1] * (1 + 1e-6)
    return logged


def max_stream_gap(server, t_from=-math.inf, t_to=math.inf):
    """Largest gap (s) between setpoints the autopilot received in the companion's mode within [t_from, t_to]."""
    ts = [sp[0] for sp in server.setpoints if t_from <= sp[0] <= t_to and sp[1] == GUIDED]
    return max(np.diff(ts)) if len(ts) > 1 else math.inf


def check_companion_kept_control(server, kind):
    """The autopilot stayed in the companion's mode to the end: every setpoint arrived in it (ArduPilot
    GUIDED, PX4 OFFBOARD), PX4's setpoint stream never paused half of COM_OF_LOSS_T (so no offboard-loss
    failsafe was near), and the one mode the companion asked for, if any, is its last act when the replay
    ended while it commanded: PX4's Hold (the failsafe, ``link.final_hold``); ArduPilot stays in GUIDED."""
    ap = server.autopilot
    assert server.setpoints and all(sp[1] == GUIDED for sp in server.setpoints)
    asked = [(t, (main, sub)) for t, src, main, sub in server.mode_commands if src == 1]
    if kind == "px4":
        assert max_stream_gap(server) < COM_OF_LOSS_T_S / 2
        assert [m for _, m in asked] in ([], [(4, 3)])
        assert all(t >= server.setpoints[-1][0] for t, _ in asked)  # after the last setpoint: the end
        assert ap.px4_mode in (("OFFBOARD", "AUTO.LOITER") if asked else ("OFFBOARD",))
    else:
        assert ap.mode == GUIDED and not asked


def steps(records):
    return [r for r in records if "frame_index" in r]


def summary(records):
    assert records[-1]["event"] == "summary"
    return records[-1]


# --------------------------------------------------------------------------- #
# frames
# --------------------------------------------------------------------------- #


@both_autopilots
def test_baseline_flight_commits_and_commands(tmp_path, flight, kind):
    """No fault, frames at the camera's 20 Hz: commits and commands in the companion's mode (PX4: OFFBOARD,
    with a setpoint stream that never pauses long enough for its offboard-loss failsafe)."""
    recs, server, _ = fly(tmp_path, flight, kind=kind, pace_hz=20.0)
    s = summary(recs)
    assert s["frames"] == N_FRAMES and s["skipped"] == 0 and s["sent"] > 50
    assert any(r.get("event") == "site_committed" for r in recs)
    assert all(r["mode"] == "GUIDED" for r in steps(recs))  # PX4's OFFBOARD is reported by its role
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)
    assert len(server.setpoints) >= s["sent"] - 2  # what was sent arrived (UDP on loopback)


@both_autopilots
def test_dropped_frames_are_tolerated(tmp_path, flight, kind):
    """Every third frame and a burst of 10 never arrive: the loop goes on with what comes."""
    dropped = {k for k in range(N_FRAMES) if k % 3 == 1} | set(range(50, 60))
    recs, server, _ = fly(tmp_path, flight, fault=lambda k, f: [] if k in dropped else [f], kind=kind)
    s = summary(recs)
    assert s["frames"] == N_FRAMES - len(dropped) and s["skipped"] == 0
    assert s["sent"] > 20 and any(r.get("event") == "site_committed" for r in recs)
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


@both_autopilots
def test_duplicated_frames_are_skipped_not_fused_twice(tmp_path, flight, kind):
    recs, server, _ = fly(tmp_path, flight, fault=lambda k, f: [f, f] if k % 2 == 0 else [f], kind=kind)
    s = summary(recs)
    n_dup = len(range(0, N_FRAMES, 2))
    assert s["frames"] == N_FRAMES and s["skipped"] == n_dup
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert len(skipped) == n_dup and all("duplicate" in r["error"] for r in skipped)
    assert len({r["frame_index"] for r in steps(recs)}) == len(steps(recs))  # each frame fused once
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


@both_autopilots
def test_timestamps_that_go_backwards_are_skipped(tmp_path, flight, kind):
    def fault(k, f):
        if 30 <= k < 35:
            f.timestamp -= 1.0  # from 1 s ago: out of order
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault, kind=kind)
    s = summary(recs)
    assert s["skipped"] == 5 and s["frames"] == N_FRAMES - 5
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert all("out of order" in r["error"] for r in skipped)
    assert not any(30 <= r["frame_index"] < 35 for r in steps(recs))
    times = [r["frame_time"] for r in steps(recs)]
    assert all(b > a for a, b in zip(times, times[1:]))  # fused in time order only
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


@both_autopilots
def test_late_frames_hold_and_the_loop_resumes(tmp_path, flight, kind):
    """Frames 40-49 reach the loop 1 s after they reached the host (queued): stale, so the supervisor
    holds (zero velocity); fresh frames afterwards resume the servo."""

    def fault(k, f):
        if 40 <= k < 50:
            f.host_time_s = time.monotonic() - 1.0
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault, kind=kind)
    by_index = {r["frame_index"]: r for r in steps(recs)}
    for k in range(40, 50):
        r = by_index[k]
        assert r["state"] == "HOLD" and r["reason"] == "stale frames"
        assert r["command_body_frd"] == [0.0, 0.0, 0.0]
    assert any("stale" in t[3] for t in summary(recs)["transitions"])
    after = [by_index[k] for k in range(50, N_FRAMES)]
    assert any(r["state"] == "ALIGN" and np.any(np.array(r["command_body_frd"]) != 0) for r in after)
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


@both_autopilots
def test_frozen_depth_stream_is_skipped_and_holds(tmp_path, flight, kind):
    """From frame 30 the camera repeats one depth image: first with advancing timestamps, from frame 45
    with the timestamp frozen too; from frame 53 it delivers images with every return out of range
    (which the pipeline refuses). Nothing of it is fused; after stale_frame_s without a fresh frame
    the loop sends hold setpoints (zero velocity) for as long as it lasts."""
    frozen = {}

    def fault(k, f):
        if k == 30:
            frozen["depth"], frozen["color"], frozen["t"] = f.depth_m.copy(), f.color, f.timestamp
        elif 30 < k < 53:
            f.depth_m, f.color = frozen["depth"].copy(), frozen["color"]
            if k >= 45:
                f.timestamp = frozen["t"]
        elif k >= 53:
            f.depth_m = np.full_like(f.depth_m, 50.0 + 0.01 * k)  # all beyond max_range_m; each differs
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault, pace_hz=10.0, max_frames=60, kind=kind)
    s = summary(recs)
    assert s["frames"] == 31 and s["skipped"] == 29
    errors = [r["error"] for r in recs if r.get("event") == "frame_skipped"]
    assert sum("frozen" in e for e in errors) == 14 and sum("duplicate" in e for e in errors) == 8
    assert sum("no valid depth in range" in e for e in errors) == 7  # refused by the pipeline
    holds = [r for r in recs if r.get("event") == "hold"]
    assert len(holds) >= 20 and all(r["sent"] for r in holds)
    t_frozen = next(r["t"] for r in steps(recs) if r["frame_index"] == 30)
    assert holds[0]["t"] - t_frozen >= 0.5  # stale_frame_s after the last fresh frame
    assert all(r["t"] < t_frozen + 0.01 for r in steps(recs) if r.get("sent") and any(r["command_body_frd"]))
    check_every_command_safe(recs, server)
    late = [sp for sp in server.setpoints if sp[0] > server.setpoints[-1][0] - 1.0]
    assert late and all((vx, vy, vz) == (0, 0, 0) for _, _, vx, vy, vz in late)  # the autopilot got holds
    check_companion_kept_control(server, kind)


# --------------------------------------------------------------------------- #
# the link
# --------------------------------------------------------------------------- #


@both_autopilots
def test_link_lost_for_5_s_stops_commanding(tmp_path, flight, kind):
    """The autopilot's replies stop for 5 s (frames 20-69 at 10 Hz): after link_timeout_s the loop sends
    nothing, not even PX4's keep-alive stream (the supervisor holds). ArduPilot: GUID_TIMEOUT stops the
    vehicle, and when heartbeats return in GUIDED commanding resumes. PX4: its own offboard-loss failsafe
    (COM_OBL_RC_ACT: Position mode) takes the vehicle; back online the companion sees POSCTL and does
    not command (its link offers the zero stream, so the pilot can give OFFBOARD back: the next test)."""
    marks = {}

    def hooks(rig):
        def cut():
            marks["cut"] = time.monotonic()
            rig["server"].silent.set()

        def restore():
            marks["restore"] = time.monotonic()
            rig["server"].silent.clear()

        return {20: [cut], 70: [restore]}

    recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=10.0, kind=kind)
    st = steps(recs)
    lost = [r for r in st if not r["link_ok"]]
    assert lost and all(not r.get("sent") for r in lost)
    assert all(r["state"] == "HOLD" for r in lost if r["state"] != "SEARCH")
    assert any(t[2] == "HOLD" and "link lost" in t[3] for t in summary(recs)["transitions"])
    # the setpoints that reached the autopilot: none from link_timeout_s after the cut until the restore
    t_quiet = marks["cut"] + link.link_timeout_s + 0.5  # + one loop iteration, with room for a loaded CPU
    assert not [sp for sp in server.setpoints if t_quiet < sp[0] < marks["restore"]]
    assert sum(1 for r in lost) >= 30  # ~3.5 s of frames knew it
    check_every_command_safe(recs, server)
    after = [r for r in st if r["frame_index"] >= 75]
    if kind == "ardupilot":
        assert any(r["link_ok"] and r.get("sent") for r in after)  # commanding resumed
        assert any(sp[0] > marks["restore"] for sp in server.setpoints)
    else:
        assert server.autopilot.px4_mode == "POSCTL"  # PX4's failsafe, not the companion, has the vehicle
        # back online: handed back, only the zero stream is offered (so the pilot can give OFFBOARD back)
        offered = [sp for sp in server.setpoints if t_quiet < sp[0]]
        assert offered and all(sp[1] != GUIDED and sp[2:] == (0.0, 0.0, 0.0) for sp in offered)
        assert all(not r.get("sent") for r in after) and any(r["mode"] == "POSCTL" for r in after)


def _encoder(src):
    return M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])


def _pack(enc, msg):
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


_ARDUCOPTER_MODE = {"GUIDED": M.COPTER_MODE_GUIDED, "LAND": M.COPTER_MODE_LAND, "STABILIZE": M.COPTER_MODE_STABILIZE}
_PX4_MODE = {"GUIDED": "OFFBOARD", "LAND": "AUTO.LAND", "STABILIZE": "STABILIZED"}


def _heartbeat(kind, role, armed=True):
    """An autopilot HEARTBEAT of the dialect ``kind`` reporting the mode serving ``role``."""
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    if kind == "px4":
        autopilot, custom = M.MAV_AUTOPILOT_PX4, px4_custom_mode(*PX4_MODES[_PX4_MODE[role]])
    else:
        autopilot, custom = M.MAV_AUTOPILOT_ARDUPILOTMEGA, _ARDUCOPTER_MODE[role]
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, base, custom, M.MAV_STATE_ACTIVE, 3)


@both_autopilots
def test_malformed_and_foreign_packets_while_flying_are_ignored(tmp_path, flight, kind):
    """Junk at the companion's port while it flies: garbage, truncated and bad-CRC frames, unknown ids,
    a foreign system's heartbeat claiming LAND, another component's claiming STABILIZE (in the
    autopilot's own dialect), a forged attitude. The flight goes on in the companion's mode,
    commanding, as if nothing came."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(0)

    def hooks(rig):
        dest = ("127.0.0.1", rig["link"].local_port)
        foreign, gimbal = _encoder((42, 1)), _encoder((1, M.MAV_COMP_ID_GIMBAL))
        good = _pack(_encoder((1, 1)), _heartbeat(kind, "GUIDED"))

        def junk():
            sock.sendto(rng.integers(0, 256, 280, dtype=np.uint8).tobytes(), dest)
            sock.sendto(good[:-4], dest)  # truncated
            bad_crc = bytearray(good)
            bad_crc[-3] ^= 0xFF
            sock.sendto(bytes(bad_crc), dest)  # bad CRC
            sock.sendto(bytes([0xFD, 4, 0, 0, 7, 1, 1, 0x39, 0x30, 0xFF, 1, 2, 3, 4, 0xAA, 0xBB]), dest)  # unknown id
            sock.sendto(_pack(foreign, _heartbeat(kind, "LAND", armed=False)), dest)
            sock.sendto(_pack(gimbal, _heartbeat(kind, "STABILIZE")), dest)
            sock.sendto(_pack(foreign, M.MAVLink_attitude_message(1, 1.0, 1.0, 2.0, 0, 0, 0)), dest)

        return {k: [junk] for k in range(10, 90, 2)}

    try:
        recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0, kind=kind)
    finally:
        sock.close()
    st = link.stats
    assert st["bad"] >= 40 * 2 and st["unknown"] >= 40 and st["foreign"] >= 40 * 2 and st["other_component"] >= 40
    steps_ = steps(recs)
    assert all(r["mode"] == "GUIDED" and r["link_ok"] for r in steps_)
    assert sum(1 for r in steps_ if r.get("sent") and r["frame_index"] > 10) > 50
    assert abs(link.attitude.roll_rad) < 0.5  # the forged attitude (roll 1 rad) was not taken
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


def _gcs_mode_change(kind):
    """What a GCS / the pilot sends to take the autopilot out of the companion's mode, and the mode the
    companion then sees: ArduPilot SET_MODE LOITER; PX4 MAV_CMD_DO_SET_MODE POSCTL (main mode 3)."""
    if kind == "px4":
        msg = M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0, 0, 0, 0, 0
        )
        return msg, "POSCTL"
    return M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_LOITER), "LOITER"


def _check_held_once_stale(recs, last_fresh_frame: int) -> None:
    """The landing was commanded up to frame ``last_fresh_frame``; then no fresh frame came (a stalled
    camera, a slow frame), and the loop held: ten or more sent ``hold`` records, the first
    ``stale_frame_s`` (0.5 s) after the last fresh frame, + a tick on a loaded machine."""
    before = [r for r in steps(recs) if r["frame_index"] <= last_fresh_frame]
    assert before[-1]["state"] in ("ALIGN", "DESCEND") and before[-1]["sent"]  # commanding the landing
    holds = [r for r in recs if r.get("event") == "hold"]
    assert len(holds) >= 10 and all(r["sent"] and "no fresh frame" in r["reason"] for r in holds)
    assert 0.5 <= holds[0]["t"] - before[-1]["t"] <= 0.5 + 0.4


def _fly_with_a_gcs_message(tmp_path, flight, kind, msg, at_frame=30, **fly_kwargs):
    """``fly`` (20 Hz) with ``msg`` sent to the autopilot from a ground station (system 255) at frame
    ``at_frame``: (records, server, link, the monotonic time it was sent)."""
    sent = {}
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def hooks(rig):
        def send():
            sent["t"] = time.monotonic()
            gcs.sendto(_pack(_encoder((255, 190)), msg), ("127.0.0.1", rig["server"].port))

        return {at_frame: [send]}

    try:
        recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0, kind=kind, **fly_kwargs)
    finally:
        gcs.close()
    return recs, server, link, sent["t"]


@both_autopilots
def test_autopilot_switched_out_of_guided_stops_commanding_and_hands_back(tmp_path, flight, kind, caplog):
    """A GCS switches the autopilot out of the companion's mode at frame 30 (ArduPilot: LOITER; PX4:
    POSCTL): the loop aborts (hands back, releases the site), sends no further setpoint (PX4: the
    stream stops; only the zero-velocity stream is offered again, so that the pilot can give OFFBOARD
    back, and that ends with the companion) and never asks for its mode back; it says once (WARNING) that
    it waits for its mode (it said so only in each frame's record)."""
    caplog.set_level(logging.WARNING, logger="evland3d.execution.companion")
    msg, new_mode = _gcs_mode_change(kind)
    recs, server, link, t_switch = _fly_with_a_gcs_message(tmp_path, flight, kind, msg)
    st = steps(recs)
    seen = next(i for i, r in enumerate(st) if r["mode"] == new_mode)
    assert all(not r.get("sent") for r in st[seen:])
    assert any(t[2] == "ABORT" and "left GUIDED" in t[3] for t in summary(recs)["transitions"])
    assert not any("request_mode" in r for r in recs)  # it does not grab control back
    # the replay ends after the hand-back: the failsafe of that end leaves the pilot's mode alone
    end = next(r for r in recs if r.get("event") == "source_ended")
    assert end["hold_sent"] is False and end["state"] == "ABORT"
    assert not [m for m in server.mode_commands if m[1] == 1]  # no mode asked for by the companion (sysid 1)
    # at the autopilot: the companion's setpoints outside its mode only before the link heard the new mode
    # (HEARTBEAT 1 s + a step); after it, on PX4, only the zero stream offered for OFFBOARD given back
    late = [sp for sp in server.setpoints if sp[1] != GUIDED and sp[0] - t_switch >= 2.5]
    assert all(sp[2:] == (0.0, 0.0, 0.0) for sp in late) and (len(late) >= 2 if kind == "px4" else not late)
    assert server.autopilot.mode != GUIDED
    assert not link.setpoint_stream_active
    if kind == "px4":
        assert server.autopilot.px4_mode == "POSCTL"
    check_every_command_safe(recs, server)
    waits = [r.getMessage() for r in caplog.records if "the companion waits" in r.getMessage()]
    assert sum(r.get("reason") == "not in GUIDED: the pilot or autopilot has control" for r in st) > 1
    wanted = "OFFBOARD" if kind == "px4" else "GUIDED"
    assert waits == [
        f"the autopilot is in {new_mode}, not {wanted}: the companion waits, commanding nothing, until the pilot "
        f"gives it {wanted}"
    ], waits


def _gcs_give_back(kind):
    """What the pilot sends to give the vehicle back to the companion: ArduPilot SET_MODE GUIDED; PX4
    MAV_CMD_DO_SET_MODE OFFBOARD (main mode 6)."""
    if kind == "px4":
        return M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0
        )
    return M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_GUIDED)


@both_autopilots
def test_the_pilot_giving_the_vehicle_back_after_a_hand_back_gets_the_owed_abort_climb(tmp_path, flight, kind):
    """The pilot takes the vehicle at frame 30 (ArduPilot LOITER, PX4 POSCTL) and gives it back at frame 60
    (GUIDED / OFFBOARD): the companion flies the abort climb it owed, in its mode. Was (PX4): after the
    hand-back the link offered no setpoint stream, so PX4 refused the pilot's OFFBOARD ("Switching to
    Offboard is currently not available", offboardCheck.cpp) and the companion sat in ABORT for good."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    take, _ = _gcs_mode_change(kind)

    def hooks(rig):
        def send(msg):
            return lambda: gcs.sendto(_pack(_encoder((255, 190)), msg), ("127.0.0.1", rig["server"].port))

        return {30: [send(take)], 60: [send(_gcs_give_back(kind))]}

    try:
        # not a test of the link: a HEARTBEAT late under load ("link lost ... for 0.4 s" in ABORT) held the climb
        recs, server, _ = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0, kind=kind, link_timeout_s=5.0)
    finally:
        gcs.close()
    st = steps(recs)
    handed = next(i for i, r in enumerate(st) if r["state"] == "ABORT")
    back = [r for r in st[handed:] if r["mode"] == "GUIDED"]
    assert back, [r["mode"] for r in st[handed:]]
    climb = [r for r in back if r["state"] == "ABORT" and r.get("sent")]
    assert climb and all(r["command_body_frd"][2] < 0 for r in climb)  # up (FRD: down positive)
    # the pilot gave it back: the companion asked for no mode (PX4: but for the Hold of the replay's end)
    asked = [(main, sub) for t, src, main, sub in server.mode_commands if src == 1]
    assert asked in (([], [(4, 3)]) if kind == "px4" else ([],))
    mode = server.autopilot.px4_mode if kind == "px4" else server.autopilot.mode
    assert mode in (("OFFBOARD", "AUTO.LOITER") if kind == "px4" else (GUIDED,))
    check_every_command_safe(recs, server)


@pytest.mark.parametrize(("kind", "configured"), [("px4", "ardupilot"), ("ardupilot", "px4")])
def test_an_autopilot_of_the_other_dialect_is_never_commanded(tmp_path, flight, kind, configured, caplog):
    """``--autopilot ardupilot`` and the HEARTBEATs say PX4 (in OFFBOARD), or the reverse (ArduPilot in
    GUIDED): the companion commands nothing for the whole replay. It stays in SEARCH (no landing it could
    not fly is begun), no setpoint, mode request or LANDING_TARGET reaches the autopilot, nothing is even
    tried (0 refused); one ERROR line says why, and the companion's "waits until the pilot gives it GUIDED"
    is not said (no mode the pilot gives helps). Was: the link reported the autopilot in the companion's
    mode (PX4's OFFBOARD by its role, ArduPilot's GUIDED by its name), so the companion committed and flew
    on to ALIGN and ABORT, every setpoint refused (a WARNING every 5 s), and a PX4 on an ArduPilot link
    was "offered" a stream that never went out."""
    caplog.set_level(logging.WARNING)
    recs, server, link = fly(tmp_path, flight, kind=kind, link_autopilot=configured)
    st = steps(recs)
    assert len(st) == N_FRAMES and all(r["state"] == "SEARCH" and "sent" not in r for r in st)
    assert all(r["mode"].endswith(" (wrong dialect)") for r in st), {r["mode"] for r in st}
    s = summary(recs)
    assert s["sent"] == 0 and s["refused"] == 0 and s["transitions"] == []
    assert server.setpoints == [] and [m for m in server.mode_commands if m[1] == 1] == []
    assert not [m for m in link.sent if m.name == "LANDING_TARGET"] and not link.setpoint_stream_active
    why = [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.WARNING]
    assert len([m for m in why if "refusing every command" in m]) == 1, why
    assert any(f"configured for {configured}" in m for m in why)
    assert not [m for m in why if "the companion waits" in m or "refused" in m], why


@both_autopilots
def test_the_vehicle_disarmed_in_the_air_ends_the_landing_and_nothing_more_is_sent(tmp_path, flight, kind, caplog):
    """A GCS force-disarms the vehicle in the air at frame 30, during ALIGN (the pilot's kill switch; a
    crash or motor-failure detector, a touchdown short of the handover disarm it the same way: ArduPilot
    MAV_CMD_COMPONENT_ARM_DISARM with param2 21196; PX4 the same magic, ``Commander.cpp``). Was: the
    companion flew on in ALIGN, 42-48 setpoints reached the disarmed vehicle, and at the replay's end
    the final hold was "sent" (PX4: Hold asked of a disarmed vehicle); nothing in the log said it.
    Now: nothing reaches the autopilot once the link heard the disarm (a stream kept for a disarmed
    PX4 in OFFBOARD would fly it off the ground if it were armed again), one ``disarmed`` record, one
    WARNING, the run ends there (no ``source_ended`` failsafe, no mode asked for). (The link's own refusal:
    tests/test_mavlink_link.py::test_a_disarmed_autopilot_gets_no_setpoint_and_no_final_hold.)"""
    from evland3d.sim.autopilot import FORCE_DISARM_MAGIC

    caplog.set_level(logging.WARNING, logger="evland3d.execution.companion")
    kill = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0)
    recs, server, link, t_disarm = _fly_with_a_gcs_message(tmp_path, flight, kind, kill, linger_s=0.5)
    assert not server.autopilot.armed
    ends = [r for r in recs if r.get("event") in ("disarmed", "source_ended", "max_frames")]
    assert [r["event"] for r in ends] == ["disarmed"]
    assert ends[0]["state"] == "ALIGN" and ends[0]["hold_sent"] is False
    assert "disarmed in ALIGN" in summary(recs)["ended_by"]
    # at most what left before the link's next HEARTBEAT (1 Hz) told it; nothing after it
    heard = ends[0]["t"]
    assert all(sp[0] - t_disarm < 1.5 for sp in server.setpoints)
    assert not [m for m in server.mode_commands if m[1] == 1]  # no Hold, no GUIDED asked of a disarmed vehicle
    assert max(r["frame_index"] for r in steps(recs)) < 60  # the run ended, the replay did not go on
    assert all(r["t"] <= heard for r in recs if "t" in r)
    warnings = [r.getMessage() for r in caplog.records if "disarmed" in r.getMessage()]
    assert len(warnings) == 1 and "nothing more is sent" in warnings[0]
    check_every_command_safe(recs, server)


def _pose_moved(frames_off, dx=4.0):
    """A fault moving the pose that came with frames ``frames_off`` ``dx`` m along x (a pose glitch, or a
    reset of the pose source when it lasts to the end)."""

    def fault(k, item):
        if k in frames_off:
            item.T_world_cam = item.T_world_cam.copy()
            item.T_world_cam[0, 3] += dx
        return [item]

    return fault


@both_autopilots
def test_a_pose_that_jumps_mid_flight_is_skipped_and_a_jump_that_stays_holds_and_stops(tmp_path, flight, kind):
    """The pose that comes with the frames jumps 4 m (40 m/s at 10 Hz) during ALIGN. Out and back after 3
    frames (a glitch): they are skipped ("faster than io.max_pose_speed_mps"), the landing goes on. For
    good from frame 30 (an EKF origin or lane change, a motion-capture re-zero; was: fused 4 m off, the
    site's evidence moved, the companion flew on): skipped, and after 1 s the source fails: the failsafe
    holds (PX4: then Hold), ``source_failed`` names the jump, SourceError (one line, exit 2)."""
    recs, server, _ = fly(tmp_path / "glitch", flight, fault=_pose_moved({30, 31, 32}), pace_hz=20.0, kind=kind)
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert len(skipped) == 3 and all("io.max_pose_speed_mps" in r["error"] or "is still" in r["error"] for r in skipped)
    assert summary(recs)["frames"] == N_FRAMES - 3 and summary(recs)["ended_by"] == "the source ended"
    check_every_command_safe(recs, server)

    (tmp_path / "reset").mkdir()
    recs, server, _ = fly(
        tmp_path / "reset",
        flight,
        fault=_pose_moved(set(range(30, N_FRAMES))),
        pace_hz=20.0,
        kind=kind,
        raises=SourceError,
    )
    end = [r for r in recs if r.get("event") == "source_failed"]
    assert len(end) == 1 and end[0]["hold_sent"] is True
    assert "pose jumped" in end[0]["error"] and "stayed off for 1.0 s" in end[0]["error"]
    assert max(r["frame_index"] for r in steps(recs)) < 30  # nothing fused after the jump
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


# --------------------------------------------------------------------------- #
# the scene
# --------------------------------------------------------------------------- #


@both_autopilots
def test_obstacle_rolling_onto_the_committed_site_aborts_and_climbs(tmp_path, flight, kind):
    """From frame 25 a 1 m box, 0.5 m tall, rolls in from 3 m away onto the committed site (painted into
    the depth images by back-projection; the site is read from the crash-safe log as it is written).
    The site's belief falls, the supervisor aborts (releases the site) and climbs at v_z_max; a site
    committed afterwards is clear of the box. (The closed-loop simulator shows the same during DESCEND:
    tests/test_simulate.py::test_obstacle_dropping_onto_the_site_aborts_climbs_and_lands_elsewhere.)"""
    log = tmp_path / "onboard.jsonl"
    box = {}
    side, height = 1.0, 0.5

    def site_from_log():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            if r.get("event") == "site_committed":
                return np.array(r["best"]["center_world"][:2])
        return None

    def fault(k, f):
        if k < 25:
            return [f]
        if "site" not in box:
            box["site"] = site_from_log()
            box["from"] = box["site"] + np.array([3.0, 0.0])
        c = box["site"] + (box["from"] - box["site"]) * max(0.0, 1.0 - (k - 25) / 15.0)  # rolls in over 1.5 s
        box["center"] = c
        K, T, d = f.intrinsics, f.T_world_cam, f.depth_m
        v, u = np.mgrid[0 : K.height, 0 : K.width]
        ray = np.stack([(u - K.cx) / K.fx * d, (v - K.cy) / K.fy * d, d], -1).reshape(-1, 3)
        world = ray @ T[:3, :3].T + T[:3, 3]
        on_box = (np.abs(world[:, 0] - c[0]) < side / 2) & (np.abs(world[:, 1] - c[1]) < side / 2) & (d.reshape(-1) > 0)
        cam_z_per_world_z = -T[2, 2]  # optical axis . world down
        d = d.copy().reshape(-1)
        d[on_box] -= height * cam_z_per_world_z
        f.depth_m = d.reshape(K.height, K.width).astype(np.float32)
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault, kind=kind)
    tr = summary(recs)["transitions"]
    abort = next(t for t in tr if t[2] == "ABORT")
    assert "something moved in" in abort[3]
    t_abort = abort[0]
    assert t_abort >= next(r["t"] for r in steps(recs) if r["frame_index"] == 25) - 1e-3  # not before the box
    assert not any(t[2] == "ABORT" for t in tr[: tr.index(abort)])
    climbs = [r for r in steps(recs) if r.get("state") == "ABORT" and r.get("sent")]
    assert climbs and all(r["command_body_frd"] == [0.0, 0.0, -LIMITS[1]] for r in climbs)  # straight up
    assert all(r["t"] >= t_abort - 1e-3 for r in climbs)  # (the summary rounds to ms)
    later = [r for r in recs if r.get("event") == "site_committed" and r["t"] > t_abort]
    for r in later:  # a new site, if any, is clear of the box
        assert np.linalg.norm(np.array(r["best"]["center_world"][:2]) - box["center"]) > side / 2
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


# --------------------------------------------------------------------------- #
# the camera stalls (execution.frame_wait: idle ticks)
# --------------------------------------------------------------------------- #


@both_autopilots
def test_a_camera_stalling_2_s_mid_descent_holds_with_the_link_alive_and_resumes(tmp_path, flight, kind):
    """From frame 25 the camera delivers nothing for 2 s (the RealSense reader gives up only after
    realsense.timeout_s, 2 s). The loop waits with idle ticks (every 0.1 s: the link polled), so the
    setpoint stream never pauses long enough for PX4's offboard-loss failsafe (COM_OF_LOSS_T 1 s,
    commander_params.c; failsafe.cpp) and ArduPilot does not fly the last velocity on until GUID_TIMEOUT
    (3 s, mode_guided.cpp): after stale_frame_s without a fresh frame the companion holds (zero
    velocity, which the vehicle obeys), and when frames come back the landing resumes."""
    marks, speeds = {}, []

    def hooks(rig):
        vehicle = rig["server"].autopilot.vehicle

        def stall():
            marks["stall"] = t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0:
                speeds.append((time.monotonic() - t0, float(np.linalg.norm(vehicle.velocity_world))))
                time.sleep(0.05)
            marks["resume"] = time.monotonic()

        return {25: [stall]}

    recs, server, _ = fly(tmp_path, flight, hooks=hooks, pace_hz=10.0, max_frames=45, kind=kind)
    _check_held_once_stale(recs, last_fresh_frame=24)
    # at the autopilot: a stream without a pause (PX4 stays in OFFBOARD), zero velocity once stale
    assert max_stream_gap(server, marks["stall"], marks["resume"]) < COM_OF_LOSS_T_S / 2
    stale_from = marks["stall"] + 0.5 + 0.3
    held = [sp for sp in server.setpoints if stale_from < sp[0] < marks["resume"]]
    assert held and all((vx, vy, vz) == (0, 0, 0) for _, _, vx, vy, vz in held)
    assert all(v < 0.03 for t, v in speeds if t > 1.5)  # the vehicle holds
    after = [r for r in steps(recs) if r["frame_index"] > 25]
    assert any(r["state"] in ("ALIGN", "DESCEND") and r.get("sent") and any(r["command_body_frd"]) for r in after)
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


# --------------------------------------------------------------------------- #
# the companion stops mid-descent (CompanionStep.failsafe: link.final_hold)
# --------------------------------------------------------------------------- #


def _stop_by(how, monkeypatch):
    """(fly's keywords, failsafe record event) that stop the companion around frame 30 of the replay,
    while it commands the landing: by a failure, a signal, a bug, or the loop simply ending."""
    if how == "max_frames":  # `onboard --max-frames 31` with a live --mavlink
        return {"max_frames": 31}, "max_frames"
    if how == "source_ends":  # a recording shorter than the flight, or a live stream that ends, at 20 Hz
        return {"ends_after": 31, "pace_hz": 20.0}, "source_ended"
    if how == "source_fails":

        def fault(k, f):
            if k == 30:
                raise SourceError("realsense: no frame for 2.0 s (stale stream)")
            return [f]

        return {"fault": fault, "raises": SourceError}, "source_failed"
    if how in ("sigterm", "sigquit", "sigusr1"):  # a stop signal: SIGQUIT's and SIGUSR1's default ended it unheld
        signum = signal.Signals[how.upper()]
        return {"hooks": {30: [lambda: os.kill(os.getpid(), signum)]}}, "interrupted"
    if how in ("sigterm_while_fusing", "bug_while_fusing"):  # on the pipeline's worker thread (SlowCallGuard)
        from evland3d.pipeline import SitePipeline

        real_fuse, fused = SitePipeline.step, {"n": 0}

        def fuse(self, frame):
            fused["n"] += 1
            if fused["n"] == 30:
                if how == "bug_while_fusing":
                    raise ZeroDivisionError("a bug in a stage")
                os.kill(os.getpid(), signal.SIGTERM)  # raised in the loop's thread, while this frame fuses
                time.sleep(1.0)
            return real_fuse(self, frame)

        monkeypatch.setattr(SitePipeline, "step", fuse)
        if how == "bug_while_fusing":
            return {"raises": ZeroDivisionError}, "companion_failed"
        return {}, "interrupted"
    if how == "bug":
        from evland3d.execution.controller import LandingController

        real_step, calls = LandingController.step, {"n": 0}

        def step(self, *a, **k):
            calls["n"] += 1
            if calls["n"] == 30:
                raise ZeroDivisionError("a bug")
            return real_step(self, *a, **k)

        monkeypatch.setattr(LandingController, "step", step)
        return {"raises": ZeroDivisionError}, "companion_failed"
    assert how == "log_fills"
    import evland3d.onboard as onboard
    from evland3d.execution.companion import JsonLinesLog

    class FillingDisk(JsonLinesLog):
        def write(self, record):  # full after the 20th setpoint of the landing
            if record.get("state") not in (None, "SEARCH") and record.get("sent"):
                self.landing = getattr(self, "landing", 0) + 1
                if self.landing > 20:
                    raise OutputError(f"{self.path}: cannot write the onboard log (No space left on device)")
            super().write(record)

    monkeypatch.setattr(onboard, "JsonLinesLog", FillingDisk)
    return {"raises": OutputError}, None  # the failsafe record cannot be written either


@both_autopilots
@pytest.mark.parametrize(
    "how",
    [
        "max_frames",
        "source_ends",
        "source_fails",
        "log_fills",
        "sigterm",
        "sigquit",
        "sigusr1",
        "sigterm_while_fusing",
        "bug",
        "bug_while_fusing",
    ],
)
def test_the_companion_stopping_mid_descent_leaves_a_hold_that_outlives_it(tmp_path, flight, monkeypatch, kind, how):
    """The loop ends by itself (``max_frames`` read; the source runs out: was no hold, ArduPilot flew the
    last setpoint until GUID_TIMEOUT and PX4 took its offboard-loss failsafe, **fixed**), the source fails
    (a stale live stream), the disk fills, SIGTERM (SIGQUIT, SIGUSR1: their default action ended the process
    with no hold, **fixed**) arrives or a stage raises while the companion commands
    the landing: its last act is a hold that outlives it (``link.final_hold``).
    ArduPilot: a zero-velocity setpoint in GUIDED, which then holds. PX4: that setpoint, then Hold
    (MAV_CMD_DO_SET_MODE AUTO.LOITER, main 4 sub 3): 1.3 s later (> COM_OF_LOSS_T) the vehicle is in
    Hold, not in the offboard-loss failsafe (COM_OBL_RC_ACT) that the silence would otherwise trigger."""
    how_kw, event = _stop_by(how, monkeypatch)
    linger_s = 1.3 if kind == "px4" else 0.6  # PX4: past COM_OF_LOSS_T (1 s)
    recs, server, _ = fly(tmp_path, flight, kind=kind, linger_s=linger_s, **how_kw)
    landing = [r for r in steps(recs) if r.get("state") not in (None, "SEARCH") and r.get("sent")]
    assert len(landing) >= 15  # it was commanding the landing
    if event is not None:
        stop = next(r for r in recs if r.get("event") == event)
        assert stop["hold_sent"] is True and stop["state"] not in ("SEARCH", "TOUCHDOWN")
    if how.startswith("sig"):  # the signal named in the record
        assert how.split("_")[0].upper() in stop["error"] and summary(recs)["interrupted"] is True
    if how in ("max_frames", "source_ends"):  # why it ended, in the record and in the summary
        assert summary(recs)["ended_by"] == stop["error"] and "interrupted" not in summary(recs)
        assert summary(recs)["frames"] == 31 and not any(r.get("frame_index", 0) > 30 for r in recs)
    t_last, _, *v_last = server.setpoints[-1]
    assert v_last == [0.0, 0.0, 0.0]  # the autopilot's last setpoint: the hold
    check_every_command_safe(recs, server)
    ap = server.autopilot
    # and the vehicle holds (PX4's Hold brings it back to where it entered Hold, at a few cm/s)
    assert float(np.linalg.norm(ap.vehicle.velocity_world)) < 0.06
    if kind == "px4":
        assert [(main, sub) for _, src, main, sub in server.mode_commands if src == 1] == [(4, 3)]
        assert ap.px4_mode == "AUTO.LOITER"
    else:
        assert ap.mode == GUIDED


@both_autopilots
def test_a_frame_taking_2_s_to_fuse_mid_descent_holds_with_the_link_alive(tmp_path, flight, kind, monkeypatch):
    """The camera is on time but one frame takes 2 s in the pipeline (a large cloud, a loaded companion
    computer). On wall time the pipeline runs on a worker thread (``SlowCallGuard``) while the loop ticks
    the link every 0.1 s: PX4's setpoint stream never pauses long enough for its offboard-loss failsafe
    (COM_OF_LOSS_T 1 s), ArduPilot does not fly the last velocity on (GUID_TIMEOUT 3 s): after
    stale_frame_s on the last fused frame's command the companion holds, as for a stalled camera; the slow
    frame is then used and the landing goes on."""
    from evland3d.pipeline import SitePipeline

    marks, speeds, calls = {}, [], {"n": 0}
    fuse = SitePipeline.step
    vehicle_of = {}

    def slow_step(self, frame):
        calls["n"] += 1
        if calls["n"] == 25:
            marks["slow"] = t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0:
                speeds.append((time.monotonic() - t0, float(np.linalg.norm(vehicle_of["v"].velocity_world))))
                time.sleep(0.05)
            marks["done"] = time.monotonic()
        return fuse(self, frame)

    def hooks(rig):
        vehicle_of["v"] = rig["server"].autopilot.vehicle
        return None

    monkeypatch.setattr(SitePipeline, "step", slow_step)
    recs, server, _ = fly(tmp_path, flight, hooks=hooks, pace_hz=10.0, max_frames=45, kind=kind)
    _check_held_once_stale(recs, last_fresh_frame=23)
    assert max_stream_gap(server, marks["slow"], marks["done"]) < COM_OF_LOSS_T_S / 2
    held = [sp for sp in server.setpoints if marks["slow"] + 0.5 + 0.3 < sp[0] < marks["done"]]
    assert held and all((vx, vy, vz) == (0, 0, 0) for _, _, vx, vy, vz in held)
    assert all(v < 0.03 for t, v in speeds if t > 1.5)  # the vehicle holds
    after = [r for r in steps(recs) if r["frame_index"] > 25]
    assert any(r["state"] in ("ALIGN", "DESCEND") and r.get("sent") and any(r["command_body_frd"]) for r in after)
    check_every_command_safe(recs, server)
    check_companion_kept_control(server, kind)


def test_a_camera_stalling_during_the_spiral_search_holds_it(tmp_path, flight):
    """The companion flies the spiral search (nothing feasible: no commit) and the camera stalls: the idle
    ticks hold (zero velocity) once no fresh frame came for stale_frame_s, as during the landing
    (ArduPilot would fly the spiral on until GUID_TIMEOUT). On the loop's clock, with an offline dry-run
    link (every command it would send is logged)."""
    from evland3d.execution.companion import CompanionStep, JsonLinesLog

    t = {"now": 0.0}
    cfg = load_config(overrides=["cloud.pixel_stride=1", "search.pattern=spiral", "feasibility.rho_min_m=5"])
    link = MavlinkLink(None, dry_run=True, v_xy_max_mps=0.5)
    log = JsonLinesLog(tmp_path / "onboard.jsonl")
    companion = CompanionStep(cfg, link, log, clock=lambda: t["now"])
    reader = open_source(str(flight), load_color=True)
    try:
        for k, item in enumerate(reader.frames(8)):
            t["now"] = 0.1 * k
            companion.step(item)
        assert companion.state == "SEARCH" and any(v.name == "SET_POSITION_TARGET_LOCAL_NED" for v in link.sent)
        assert any(abs(link.sent[-1].fields[k]) > 0.01 for k in ("vx", "vy"))  # flying the spiral
        t_last = t["now"]
        for k in range(10):  # 1 s without a frame, ticks every 0.1 s
            t["now"] = t_last + 0.05 + 0.1 * k
            companion.idle()
    finally:
        reader.close()
        log.close()
    holds = [r for r in _records(tmp_path / "onboard.jsonl") if r.get("event") == "hold"]
    assert holds and all(r["state"] == "SEARCH" and r["sent"] for r in holds)
    assert [round(r["t"] - t_last, 2) for r in holds] == [0.55, 0.65, 0.75, 0.85, 0.95]  # from stale_frame_s on
    assert all(link.sent[-1].fields[k] == 0.0 for k in ("vx", "vy", "vz"))


class _PilotLink(StateLink):
    """A link whose state the test sets (``armed``, ``mode``): the pilot's modes only (a mode the companion
    asks for is refused); every setpoint it would send kept in ``sent`` (t, v body FRD)."""

    def __init__(self):
        super().__init__()
        self.armed = False

    def request_mode(self, name, now_s=None):
        return False


@pytest.mark.parametrize("before", ["disarmed-on-the-ground", "loiter-low", "link-not-up"])
def test_the_spiral_search_starts_where_and_when_the_companion_may_command(tmp_path, flight, before):
    """The class "the companion runs before it may command" (started on the ground disarmed in GUIDED,
    the usual pre-flight order; armed while the pilot flies low in LOITER; no autopilot HEARTBEAT yet),
    for 1.2 s of frames climbing from 3.6 m below the flight's altitude, then the pilot hands over GUIDED at 4 m. Was:
    the spiral was centred on, held at the altitude of, and timed from the run's first frame: at the
    handover every setpoint commanded a descent towards the ground (0.5 m/s; a setpoint in an
    ArduCopter GUIDED take-off ends the take-off, ``ModeGuided::set_velaccel``), and with
    ``search.time_limit_s`` 1 s the search was over before it was flown. Now it starts at the first frame
    at which the companion may command: centred and held there, its time limit counted from then."""
    from evland3d.execution.companion import CompanionStep, JsonLinesLog

    t = {"now": 0.0}
    cfg = load_config(
        overrides=["cloud.pixel_stride=1", "search.pattern=spiral", "feasibility.rho_min_m=5", "search.time_limit_s=1"]
    )
    link = _PilotLink()
    link.armed = before != "disarmed-on-the-ground"
    link.mode = "LOITER" if before == "loiter-low" else "GUIDED"
    if before == "link-not-up":
        link.link_ok = lambda now_s=None: t["now"] >= 1.2
    log = JsonLinesLog(tmp_path / "onboard.jsonl")
    companion = CompanionStep(cfg, link, log, clock=lambda: t["now"])
    reader = open_source(str(flight), load_color=True)
    try:
        for k, item in enumerate(reader.frames(30)):
            t["now"] = 0.1 * k
            if t["now"] < 1.2 - 1e-9:  # before the handover: the camera climbs from 3.6 m lower at 3 m/s
                item.T_world_cam = item.T_world_cam.copy()  # (a take-off: the pose check fuses it)
                item.T_world_cam[2, 3] -= 3.6 * (1.2 - t["now"]) / 1.2
            else:
                link.armed, link.mode = True, "GUIDED"
            companion.step(item)
    finally:
        reader.close()
        log.close()
    recs = _records(tmp_path / "onboard.jsonl")
    started = [r for r in recs if r.get("event") == "search_started"]
    assert len(started) == 1 and started[0]["t"] == pytest.approx(1.2)
    assert started[0]["center_world"][2] > 3.5  # where GUIDED was handed over, not near the ground
    assert link.sent and all(v[2] < 0.05 for _, v in link.sent)  # no descent towards the ground
    assert any(np.hypot(v[0], v[1]) > 0.1 for _, v in link.sent)  # the spiral is flown
    limit = [r for r in recs if r.get("event") == "search_time_limit"]
    assert len(limit) == 1 and limit[0]["t"] == pytest.approx(2.2)  # 1 s after the search started
