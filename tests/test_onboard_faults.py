"""Fault injection in the onboard loop, against the simulated autopilot over UDP loopback.

A recorded simulated flight is replayed through ``run_onboard`` by a reader wrapper that injects the
fault (dropped, duplicated, reordered, late or frozen frames), while hooks act on the link (the
autopilot's replies cut for 5 s, junk packets at the companion, a GCS switching the autopilot out of
GUIDED). Each test checks the documented reaction in the JSON-lines log and that every velocity
setpoint, as logged and as received by the simulated autopilot, was finite and within the limits.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.cli import main
from evland3d.config import SimVehicleConfig, load_config
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.io.base import Reader
from evland3d.io.registry import open_source
from evland3d.onboard import run_onboard
from evland3d.sim.autopilot import UdpAutopilotServer, make_sim_autopilot
from evland3d.sim.vehicle import Vehicle

pytestmark = pytest.mark.slow  # each test flies the onboard loop against the simulated autopilot

LIMITS = (0.25, 0.30)
TINY_CAMERA = [
    "sim.camera.width=212",
    "sim.camera.height=120",
    "sim.camera.fx=106.0",
    "sim.camera.fy=106.0",
    "sim.camera.cx=106.0",
    "sim.camera.cy=60.0",
    "cloud.pixel_stride=1",
]
N_FRAMES = 101  # 10 s at 10 Hz


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A recorded 10 s simulated flight, 212x120 (commit at 0.2 s, then ALIGN in the replay)."""
    root = tmp_path_factory.mktemp("faults")
    argv = [
        "simulate",
        "open_clutter",
        "--seed",
        "3",
        "--out",
        str(root / "sim"),
        "--record",
        str(root / "rec"),
        "--set",
        "sim.duration_limit_s=10.0",
    ]
    for s in TINY_CAMERA:
        argv += ["--set", s]
    assert main(argv) == 0
    return root / "rec"


class FaultyReader(Reader):
    """Wraps a reader: ``fault(k, frame) -> list of items`` replaces the k-th frame, ``hooks[k]()`` runs
    before it is delivered, ``pace_hz`` delivers frames on the wall clock as a live camera would."""

    def __init__(self, inner: Reader, fault=None, hooks=None, pace_hz: float | None = None):
        self.inner, self.path = inner, inner.path
        self.fault, self.hooks, self.pace_hz = fault, hooks or {}, pace_hz

    def __len__(self):
        return len(self.inner)

    def read(self, index):
        return self.inner.read(index)

    def frames(self, max_frames=None, min_period_s=0.0):
        t0 = time.monotonic()
        for k, item in enumerate(self.inner.frames(max_frames, min_period_s)):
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
    receives is kept with the wall time and the flight mode it found the autopilot in."""

    def __init__(self, autopilot):
        super().__init__(autopilot)
        self.silent = threading.Event()
        self.setpoints = []
        real_handle = autopilot.handle

        def handle(msg, now_s):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((time.monotonic(), autopilot.mode, msg.vx, msg.vy, msg.vz))
            real_handle(msg, now_s)

        autopilot.handle = handle

    def send(self, msg):
        if not self.silent.is_set():
            super().send(msg)


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def fly(tmp_path, flight, fault=None, hooks=None, pace_hz=None, max_frames=None, before=None, kind="ardupilot"):
    """Replay ``flight`` through run_onboard against the simulated autopilot ``kind`` (ardupilot: airborne,
    armed, GUIDED; px4: airborne, armed, OFFBOARD); returns (records, server, link)."""
    vehicle = Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0])
    ap_kw = {"initial_mode": "OFFBOARD"} if kind == "px4" else {}
    server = RecordingServer(make_sim_autopilot(kind, vehicle, **ap_kw))
    server.start(step_hz=50)
    link = MavlinkLink(f"udpout:127.0.0.1:{server.port}", v_xy_max_mps=LIMITS[0], v_z_max_mps=LIMITS[1], autopilot=kind)
    try:
        deadline = time.monotonic() + 5
        while not (link.link_ok(time.monotonic()) and link.in_guided) and time.monotonic() < deadline:
            link.poll(time.monotonic())
            time.sleep(0.02)
        assert link.link_ok(time.monotonic()) and link.in_guided
        rig = {"server": server, "link": link}
        hooks = hooks(rig) if callable(hooks) else hooks
        reader = FaultyReader(open_source(str(flight), load_color=True), fault, hooks, pace_hz)
        log = tmp_path / "onboard.jsonl"
        # a replay cannot fly the search (its images are recorded): the pilot's pattern, and the link's
        # limits are the landing limits (execution.mavlink_link.link_options)
        run_onboard(
            load_config(overrides=["cloud.pixel_stride=1", "search.pattern=hover"]),
            reader,
            link,
            log,
            max_frames=max_frames,
        )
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


def steps(records):
    return [r for r in records if "frame_index" in r]


def summary(records):
    assert records[-1]["event"] == "summary"
    return records[-1]


# --------------------------------------------------------------------------- #
# frames
# --------------------------------------------------------------------------- #


def test_baseline_flight_commits_and_commands(tmp_path, flight):
    recs, server, _ = fly(tmp_path, flight)
    s = summary(recs)
    assert s["frames"] == N_FRAMES and s["skipped"] == 0 and s["sent"] > 50
    assert any(r.get("event") == "site_committed" for r in recs)
    check_every_command_safe(recs, server)
    assert len(server.setpoints) >= s["sent"] - 2  # what was sent arrived (UDP on loopback)


def test_dropped_frames_are_tolerated(tmp_path, flight):
    """Every third frame and a burst of 10 never arrive: the loop goes on with what comes."""
    dropped = {k for k in range(N_FRAMES) if k % 3 == 1} | set(range(50, 60))
    recs, server, _ = fly(tmp_path, flight, fault=lambda k, f: [] if k in dropped else [f])
    s = summary(recs)
    assert s["frames"] == N_FRAMES - len(dropped) and s["skipped"] == 0
    assert s["sent"] > 20 and any(r.get("event") == "site_committed" for r in recs)
    check_every_command_safe(recs, server)


def test_duplicated_frames_are_skipped_not_fused_twice(tmp_path, flight):
    recs, server, _ = fly(tmp_path, flight, fault=lambda k, f: [f, f] if k % 2 == 0 else [f])
    s = summary(recs)
    n_dup = len(range(0, N_FRAMES, 2))
    assert s["frames"] == N_FRAMES and s["skipped"] == n_dup
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert len(skipped) == n_dup and all("duplicate" in r["error"] for r in skipped)
    assert len({r["frame_index"] for r in steps(recs)}) == len(steps(recs))  # each frame fused once
    check_every_command_safe(recs, server)


def test_timestamps_that_go_backwards_are_skipped(tmp_path, flight):
    def fault(k, f):
        if 30 <= k < 35:
            f.timestamp -= 1.0  # from 1 s ago: out of order
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault)
    s = summary(recs)
    assert s["skipped"] == 5 and s["frames"] == N_FRAMES - 5
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert all("out of order" in r["error"] for r in skipped)
    assert not any(30 <= r["frame_index"] < 35 for r in steps(recs))
    times = [r["frame_time"] for r in steps(recs)]
    assert all(b > a for a, b in zip(times, times[1:]))  # fused in time order only
    check_every_command_safe(recs, server)


def test_late_frames_hold_and_the_loop_resumes(tmp_path, flight):
    """Frames 40-49 reach the loop 1 s after they reached the host (queued): stale, so the supervisor
    holds (zero velocity); fresh frames afterwards resume the servo."""

    def fault(k, f):
        if 40 <= k < 50:
            f.host_time_s = time.monotonic() - 1.0
        return [f]

    recs, server, _ = fly(tmp_path, flight, fault=fault)
    by_index = {r["frame_index"]: r for r in steps(recs)}
    for k in range(40, 50):
        r = by_index[k]
        assert r["state"] == "HOLD" and r["reason"] == "stale frames"
        assert r["command_body_frd"] == [0.0, 0.0, 0.0]
    assert any("stale" in t[3] for t in summary(recs)["transitions"])
    after = [by_index[k] for k in range(50, N_FRAMES)]
    assert any(r["state"] == "ALIGN" and np.any(np.array(r["command_body_frd"]) != 0) for r in after)
    check_every_command_safe(recs, server)


def test_frozen_depth_stream_is_skipped_and_holds(tmp_path, flight):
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

    recs, server, _ = fly(tmp_path, flight, fault=fault, pace_hz=10.0, max_frames=60)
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


# --------------------------------------------------------------------------- #
# the link
# --------------------------------------------------------------------------- #


def test_link_lost_for_5_s_stops_commanding_and_resumes_after(tmp_path, flight):
    """The autopilot's replies stop for 5 s (frames 20-69 at 10 Hz): after link_timeout_s the loop sends
    nothing (the supervisor holds, GUID_TIMEOUT stops the vehicle); when heartbeats return it resumes."""
    marks = {}

    def hooks(rig):
        def cut():
            marks["cut"] = time.monotonic()
            rig["server"].silent.set()

        def restore():
            marks["restore"] = time.monotonic()
            rig["server"].silent.clear()

        return {20: [cut], 70: [restore]}

    recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=10.0)
    st = steps(recs)
    lost = [r for r in st if not r["link_ok"]]
    assert lost and all(not r.get("sent") for r in lost)
    assert all(r["state"] == "HOLD" for r in lost if r["state"] != "SEARCH")
    assert any(t[2] == "HOLD" and "link lost" in t[3] for t in summary(recs)["transitions"])
    # the setpoints that reached the autopilot: none from link_timeout_s after the cut until the restore
    t_quiet = marks["cut"] + link.link_timeout_s + 0.5  # + one loop iteration, with room for a loaded CPU
    assert not [sp for sp in server.setpoints if t_quiet < sp[0] < marks["restore"]]
    assert sum(1 for r in lost) >= 30  # ~3.5 s of frames knew it
    resumed = [r for r in st if r["frame_index"] >= 70 and r["link_ok"] and r.get("sent")]
    assert resumed  # and commanding resumed
    assert any(sp[0] > marks["restore"] for sp in server.setpoints)
    check_every_command_safe(recs, server)


def _encoder(src):
    return M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])


def _pack(enc, msg):
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return buf


def _ap_heartbeat(mode, armed=True):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, M.MAV_STATE_ACTIVE, 3
    )


def test_malformed_and_foreign_packets_while_flying_are_ignored(tmp_path, flight):
    """Junk at the companion's port while it flies: garbage, truncated and bad-CRC frames, unknown ids,
    a foreign system's heartbeat claiming LAND, another component's claiming STABILIZE, a forged
    setpoint-like flood. The flight goes on in GUIDED, commanding, as if nothing came."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(0)

    def hooks(rig):
        dest = ("127.0.0.1", rig["link"].local_port)
        foreign, gimbal = _encoder((42, 1)), _encoder((1, M.MAV_COMP_ID_GIMBAL))
        good = _pack(_encoder((1, 1)), _ap_heartbeat(M.COPTER_MODE_GUIDED))

        def junk():
            sock.sendto(rng.integers(0, 256, 280, dtype=np.uint8).tobytes(), dest)
            sock.sendto(good[:-4], dest)  # truncated
            bad_crc = bytearray(good)
            bad_crc[-3] ^= 0xFF
            sock.sendto(bytes(bad_crc), dest)  # bad CRC
            sock.sendto(bytes([0xFD, 4, 0, 0, 7, 1, 1, 0x39, 0x30, 0xFF, 1, 2, 3, 4, 0xAA, 0xBB]), dest)  # unknown id
            sock.sendto(_pack(foreign, _ap_heartbeat(M.COPTER_MODE_LAND, armed=False)), dest)
            sock.sendto(_pack(gimbal, _ap_heartbeat(M.COPTER_MODE_STABILIZE)), dest)
            sock.sendto(_pack(foreign, M.MAVLink_attitude_message(1, 1.0, 1.0, 2.0, 0, 0, 0)), dest)

        return {k: [junk] for k in range(10, 90, 2)}

    try:
        recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0)
    finally:
        sock.close()
    st = link.stats
    assert st["bad"] >= 40 * 2 and st["unknown"] >= 40 and st["foreign"] >= 40 * 2 and st["other_component"] >= 40
    steps_ = steps(recs)
    assert all(r["mode"] == "GUIDED" and r["link_ok"] for r in steps_)
    assert sum(1 for r in steps_ if r.get("sent") and r["frame_index"] > 10) > 50
    assert abs(link.attitude.roll_rad) < 0.5  # the forged attitude (roll 1 rad) was not taken
    check_every_command_safe(recs, server)


def test_autopilot_switched_out_of_guided_stops_commanding_and_hands_back(tmp_path, flight):
    """A GCS switches the autopilot to LOITER at frame 30: the loop aborts (hands back, releases the
    site), sends no further setpoint and never asks for GUIDED back."""
    marks = {}
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def hooks(rig):
        def switch():
            marks["switch"] = time.monotonic()
            enc = _encoder((255, 190))
            gcs.sendto(
                _pack(enc, M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_LOITER)),
                ("127.0.0.1", rig["server"].port),
            )

        return {30: [switch]}

    try:
        recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0)
    finally:
        gcs.close()
    st = steps(recs)
    seen = next(i for i, r in enumerate(st) if r["mode"] == "LOITER")
    assert all(not r.get("sent") for r in st[seen:])
    assert any(t[2] == "ABORT" and "left GUIDED" in t[3] for t in summary(recs)["transitions"])
    assert not any("request_mode" in r for r in recs)  # it does not grab control back
    # at the autopilot: setpoints in LOITER only in the window before the link heard the new mode
    in_loiter = [sp for sp in server.setpoints if sp[1] != 4]
    assert all(sp[0] - marks["switch"] < 2.5 for sp in in_loiter)  # HEARTBEAT period 1 s + a loop step
    assert server.autopilot.mode != 4
    check_every_command_safe(recs, server)


# --------------------------------------------------------------------------- #
# the scene
# --------------------------------------------------------------------------- #


def test_obstacle_rolling_onto_the_committed_site_aborts_and_climbs(tmp_path, flight):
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

    recs, server, _ = fly(tmp_path, flight, fault=fault)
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


# --------------------------------------------------------------------------- #
# the same faults against the simulated PX4 (docs/execution.md, "PX4")
# --------------------------------------------------------------------------- #


def _gaps_while_offboard(server, t_from, t_to):
    """Largest gap between setpoints the PX4 received in OFFBOARD (behaviour GUIDED = 4) within [t_from, t_to]."""
    ts = [sp[0] for sp in server.setpoints if t_from <= sp[0] <= t_to and sp[1] == 4]
    return max(np.diff(ts)) if len(ts) > 1 else math.inf


def test_px4_baseline_flight_commands_in_offboard_with_an_unbroken_stream(tmp_path, flight):
    recs, server, link = fly(tmp_path, flight, kind="px4", pace_hz=20.0)
    s = summary(recs)
    assert s["frames"] == N_FRAMES and s["sent"] > 50
    assert all(r["mode"] == "GUIDED" for r in steps(recs))  # OFFBOARD, reported by its role
    assert server.autopilot.px4_mode == "OFFBOARD"  # never fell into the offboard-loss failsafe
    ts = [sp[0] for sp in server.setpoints]
    assert _gaps_while_offboard(server, ts[0], ts[-1]) < 0.5  # COM_OF_LOSS_T is 1 s
    check_every_command_safe(recs, server)


def test_px4_link_lost_stops_the_stream_and_px4_fails_safe(tmp_path, flight):
    """PX4's replies stop at frame 20: after link_timeout_s the companion sends nothing, not even the
    keep-alive stream, so PX4's own offboard-loss failsafe (COM_OBL_RC_ACT: Position mode) takes the
    vehicle; when the heartbeats return the companion sees POSCTL and does not command."""
    marks = {}

    def hooks(rig):
        def cut():
            marks["cut"] = time.monotonic()
            rig["server"].silent.set()

        def restore():
            marks["restore"] = time.monotonic()
            rig["server"].silent.clear()

        return {20: [cut], 70: [restore]}

    recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=10.0, kind="px4")
    t_quiet = marks["cut"] + link.link_timeout_s + 0.5
    assert not [sp for sp in server.setpoints if t_quiet < sp[0]]
    assert server.autopilot.px4_mode == "POSCTL"
    st = steps(recs)
    assert all(not r.get("sent") for r in st if r["frame_index"] >= 75)
    assert any(r["mode"] == "POSCTL" for r in st if r["frame_index"] >= 75)
    check_every_command_safe(recs, server)


def test_px4_pilot_switch_out_of_offboard_stops_commanding_and_hands_back(tmp_path, flight):
    marks = {}
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def hooks(rig):
        def switch():
            marks["switch"] = time.monotonic()
            gcs.sendto(
                _pack(
                    _encoder((255, 190)),
                    M.MAVLink_command_long_message(
                        1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0, 0, 0, 0, 0
                    ),
                ),
                ("127.0.0.1", rig["server"].port),
            )

        return {30: [switch]}

    try:
        recs, server, link = fly(tmp_path, flight, hooks=hooks, pace_hz=20.0, kind="px4")
    finally:
        gcs.close()
    st = steps(recs)
    seen = next(i for i, r in enumerate(st) if r["mode"] == "POSCTL")
    assert all(not r.get("sent") for r in st[seen:])
    assert any(t[2] == "ABORT" and "left GUIDED" in t[3] for t in summary(recs)["transitions"])
    assert not any("request_mode" in r for r in recs)
    assert not link.setpoint_stream_active
    assert all(sp[0] - marks["switch"] < 2.5 for sp in server.setpoints if sp[1] != 4)
    assert server.autopilot.px4_mode == "POSCTL"
    check_every_command_safe(recs, server)
