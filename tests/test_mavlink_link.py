"""MavlinkLink against the simulated ArduCopter over real UDP loopback, step-driven on a simulated clock.

Every loop is bounded (simulated seconds, and a wall-clock guard); nothing leaves 127.0.0.1.
"""

import logging
import math
import os
import socket
import time

import numpy as np
import pytest
from lockstep_rig import DT_S
from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.errors import EvlandError
from evland3d.execution.mavlink_link import STREAM_MESSAGES, LinkError, MavlinkLink, load_signing_key
from evland3d.sim.autopilot import UdpAutopilotServer

KEY = bytes(range(1, 33))


@pytest.fixture
def udp():
    socks = []

    def make(bind=True):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if bind:
            s.bind(("127.0.0.1", 0))
        s.settimeout(1.0)
        socks.append(s)
        return s

    yield make
    for s in socks:
        s.close()


def encoder(src=(1, 1), key=None, link_id=0, timestamp=None):
    """A packing MAVLink 2 encoder as another party would use, optionally signing."""
    enc = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = int((time.time() - 1420070400) * 1e5) if timestamp is None else timestamp
    return enc


def pack(enc, msg, mavlink1=False):
    buf = msg.pack(enc, force_mavlink1=mavlink1)
    enc.seq = (enc.seq + 1) % 256
    return bytes(buf)


def ap_heartbeat(mode=M.COPTER_MODE_GUIDED, armed=True):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, M.MAV_STATE_ACTIVE, 3
    )


# ---------------------------------------------------------------------------
# against the simulated autopilot


def test_heartbeat_exchange_telemetry_and_streams(rig):
    r = rig()
    assert not r.link.link_ok(0.0) and r.link.mode is None and not r.link.armed
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)
    assert "HEARTBEAT" in r.handled  # ours reached the autopilot
    assert r.link.mode == "GUIDED" and r.link.in_guided and r.link.armed
    r.run(0.5)
    np.testing.assert_allclose(r.link.local_position.position_world, [0.0, 0.0, 3.0], atol=1e-6)
    assert r.link.local_position.position_ned[2] == pytest.approx(-3.0)
    assert r.link.distance_m == pytest.approx(3.0, abs=0.01)
    assert r.link.attitude is not None and abs(r.link.attitude.yaw_rad) < 1e-6
    assert r.link.attitude.time_s == pytest.approx(r.t, abs=0.15)  # boot time mapped to our clock

    assert r.link.request_streams(25.0)
    r.run(0.2)
    assert r.link.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL).accepted
    t0 = r.t
    r.run(1.0)
    n = sum(1 for a in r.link.attitudes if a.time_s > t0 + 1e-6)
    assert 23 <= n <= 26  # 25 Hz now (default 10 Hz)
    names = [c.name for c in r.link.sent]
    assert names.count("COMMAND_LONG") == 3
    assert {c.fields["param1"] for c in r.link.sent} == {
        float(M.MAVLINK_MSG_ID_ATTITUDE),
        float(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
        float(M.MAVLINK_MSG_ID_DISTANCE_SENSOR),
    }
    assert all(c.fields["param2"] == pytest.approx(40000.0) for c in r.link.sent)


def test_mode_change_to_guided_acknowledged_and_arm(rig):
    r = rig(start=(0.0, 0.0, 0.0))  # on the ground: STABILIZE, disarmed
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)
    assert r.link.mode == "STABILIZE" and not r.link.armed and not r.link.in_guided
    assert r.link.request_mode("GUIDED")
    assert r.link.ack(M.MAV_CMD_DO_SET_MODE) is None  # pending until the ACK comes
    assert r.run_until(lambda: r.link.mode == "GUIDED", 1.5)
    assert r.link.ack("DO_SET_MODE").accepted
    assert r.link.ack(M.MAVLINK_MSG_ID_SET_MODE).accepted  # SET_MODE (older firmware) sent too
    assert len(r.set_mode_cmds()) == 1 and r.handled.count("SET_MODE") == 1
    assert r.link.arm()
    assert r.run_until(lambda: r.link.armed, 1.5)
    assert r.link.ack(M.MAV_CMD_COMPONENT_ARM_DISARM).accepted and r.ap.armed
    with pytest.raises(ValueError):
        r.link.request_mode("ACRO_NOT_A_MODE")


@pytest.mark.parametrize("yaw_rad", [0.0, math.pi / 2])
def test_body_velocity_moves_vehicle_in_world_direction(rig, yaw_rad):
    r = rig(yaw_rad=yaw_rad)  # in the air: GUIDED, armed, holding
    assert r.run_until(lambda: r.link.link_ok(r.t) and r.link.in_guided, 1.5)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    forward_w = np.array([c, s, 0.0])  # nose direction, world NWU
    right_w = np.array([s, -c, 0.0])  # body +y (right) in NWU: -y at yaw 0
    p0 = r.ap.vehicle.position_world
    assert all(r.setpoints([0.2, 0.0, 0.0], 2.0))
    np.testing.assert_allclose(r.ap.vehicle.velocity_world, 0.2 * forward_w, atol=0.01)
    assert (r.ap.vehicle.position_world - p0) @ forward_w > 0.25
    assert all(r.setpoints([0.0, 0.2, 0.0], 2.0))
    np.testing.assert_allclose(r.ap.vehicle.velocity_world, 0.2 * right_w, atol=0.01)
    assert all(r.setpoints([0.0, 0.0, 0.1], 2.0))  # +z body = down
    np.testing.assert_allclose(r.ap.vehicle.velocity_world, [0.0, 0.0, -0.1], atol=0.01)
    assert all(r.setpoints([0.0, 0.0, 0.0], 1.5)) and r.link.hold()
    assert np.linalg.norm(r.ap.vehicle.velocity_world) < 0.01
    sp = [c for c in r.link.sent if c.name == "SET_POSITION_TARGET_LOCAL_NED"][0]
    assert sp.fields["coordinate_frame"] == M.MAV_FRAME_BODY_OFFSET_NED
    assert sp.fields["type_mask"] == 0b0000_0101_1100_0111  # velocity + yaw rate used
    assert (sp.fields["vx"], sp.fields["vy"], sp.fields["vz"]) == pytest.approx((0.2, 0.0, 0.0))
    assert r.link.attitude.yaw_rad == pytest.approx(-yaw_rad, abs=1e-6)  # MAVLink yaw = -world yaw


def test_refuses_nonfinite_overlimit_and_outside_guided(rig, caplog):
    r = rig()
    # before any autopilot heartbeat: link not ok
    assert not r.link.send_velocity_body([0.1, 0.0, 0.0], now_s=0.0)
    assert r.run_until(lambda: r.link.link_ok(r.t) and r.link.in_guided, 1.5)
    p0 = r.ap.vehicle.position_world
    bad = [
        ([math.nan, 0.0, 0.0], 0.0),
        ([0.0, math.inf, 0.0], 0.0),
        ([0.0, 0.0, -math.inf], 0.0),
        ([0.1, 0.0, 0.0], math.nan),
        ([0.26, 0.0, 0.0], 0.0),
        ([0.2, 0.2, 0.0], 0.0),
        ([0.0, 0.0, 0.31], 0.0),
        ([0.0, 0.0, -0.31], 0.0),
        ([0.0, 0.0, 0.0], 0.6),
        ([0.1, 0.0], 0.0),
        ("fast", 0.0),
        (None, 0.0),
    ]
    with caplog.at_level(logging.WARNING, logger="evland3d.execution.mavlink_link"):
        for _ in range(3):
            for v, yr in bad:
                assert r.link.send_velocity_body(v, yr) is False, (v, yr)
            r.run(0.1)
    assert "non-finite" in caplog.text and "over limit" in caplog.text
    r.run(1.0)
    assert r.n_setpoints() == 0  # nothing reached the autopilot
    assert not [c for c in r.link.sent if c.name == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(r.link.refused) >= 3 * len(bad)
    np.testing.assert_allclose(r.ap.vehicle.position_world, p0, atol=1e-9)  # the vehicle did not move
    # saturated exactly at the limits: accepted (the caller clips, the link only checks)
    v_edge = [0.25 * math.cos(0.3), 0.25 * math.sin(0.3), 0.30]
    assert r.link.send_velocity_body(v_edge, 0.5)
    r.run(0.1)
    assert r.n_setpoints() == 1
    # outside GUIDED: refused, nothing sent
    assert r.link.request_mode("BRAKE")
    assert r.run_until(lambda: r.link.mode == "BRAKE", 1.5)
    n = r.n_setpoints()
    assert r.link.send_velocity_body([0.1, 0.0, 0.0]) is False and r.link.hold() is False
    r.run(0.2)
    assert r.n_setpoints() == n
    assert "not GUIDED" in r.link.refused[-1].reason


def test_link_loss_detected_and_recovered_on_same_port(rig):
    r = rig()
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)
    r.run(0.3)
    port = r.port
    r.server.close()
    r.server = None
    t_stop = r.t
    assert r.run_until(lambda: not r.link.link_ok(r.t), 3.0)
    assert r.t - t_stop <= r.link.link_timeout_s + DT_S  # within link_timeout_s of the last traffic
    assert not r.link.send_velocity_body([0.1, 0.0, 0.0])
    assert "link not ok" in r.link.refused[-1].reason
    r.run(0.5)
    assert not r.link.link_ok(r.t)
    r.server = UdpAutopilotServer(r.ap, port=port)  # the autopilot is back on the same port
    t_back = r.t
    assert r.run_until(lambda: r.link.link_ok(r.t), 2.5)
    assert r.t - t_back <= 1.0 / 1.0 + 0.1  # our next heartbeat (1 Hz) reopens it
    assert r.link.in_guided and r.link.send_velocity_body([0.1, 0.0, 0.0])


def test_garbage_and_foreign_packets_are_ignored(rig, udp):
    r = rig()
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)
    junk = udp()
    dest = ("127.0.0.1", r.link.local_port)
    before = dict(r.link.stats)
    foreign = encoder(src=(42, 1))
    gimbal = encoder(src=(1, M.MAV_COMP_ID_GIMBAL))
    junk.sendto(os.urandom(300), dest)
    junk.sendto(b"\x00" * 50, dest)
    junk.sendto(bytes([0xFD, 4, 0, 0, 7, 3, 1, 0x39, 0x30, 0xFF, 1, 2, 3, 4, 0xAA, 0xBB]), dest)  # unknown id
    v1 = pack(foreign, ap_heartbeat(M.COPTER_MODE_LAND, armed=False), mavlink1=True)
    assert v1[0] == 0xFE  # a MAVLink 1 frame
    junk.sendto(v1, dest)
    junk.sendto(pack(foreign, M.MAVLink_attitude_message(1, 1.0, 1.0, 2.0, 0, 0, 0)), dest)
    junk.sendto(pack(gimbal, M.MAVLink_attitude_message(1, 1.0, 1.0, 2.0, 0, 0, 0)), dest)
    good = pack(encoder(), M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    junk.sendto(good[:-5], dest)  # truncated frame
    r.run(0.5)
    st = r.link.stats
    assert st["bad"] - before["bad"] >= 3 and st["unknown"] - before["unknown"] >= 1
    assert st["foreign"] - before["foreign"] >= 2 and st["other_component"] - before["other_component"] >= 1
    assert r.link.mode == "GUIDED" and r.link.armed and r.link.link_ok(r.t)
    assert abs(r.link.attitude.yaw_rad) < 1e-6 and abs(r.link.attitude.roll_rad) < 0.01
    # each datagram is parsed on its own: a truncated frame does not swallow the next datagram
    # (here a spoofed autopilot heartbeat, accepted because the link is unsigned: see the signing tests)
    junk.sendto(good[:-5], dest)
    junk.sendto(pack(encoder(), ap_heartbeat(M.COPTER_MODE_LOITER)), dest)
    r.link.poll(r.t)
    assert r.link.mode == "LOITER"
    assert r.run_until(lambda: r.link.mode == "GUIDED", 1.5)  # the real autopilot's next heartbeat


def test_landing_target_reaches_autopilot_in_land(rig):
    r = rig()
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)
    assert r.link.request_mode("LAND")
    assert r.run_until(lambda: r.link.mode == "LAND", 1.5)

    def camera(rr):
        if round(rr.t / DT_S) % 5 == 0:  # target ahead-right of the camera's view
            assert rr.link.send_landing_target(0.3, 0.0, 0.0, rr.t)

    r.run(1.5, camera)
    assert r.handled.count("LANDING_TARGET") >= 10
    assert r.ap.vehicle.velocity_world[1] < -0.2  # steers to the body right = world -y
    assert not r.link.send_landing_target(math.nan, 0.0, 3.0, r.t)
    assert not r.link.send_landing_target(0.1, 2.0, 3.0, r.t)
    lt = [c for c in r.link.sent if c.name == "LANDING_TARGET"][-1]
    assert lt.fields["frame"] == M.MAV_FRAME_BODY_FRD and lt.fields["position_valid"] == 0


def test_dry_run_sends_nothing_but_logs(rig, caplog):
    r = rig(dry_run=True)
    assert r.run_until(lambda: r.link.link_ok(r.t), 1.5)  # telemetry still read
    p0 = r.ap.vehicle.position_world
    with caplog.at_level(logging.INFO, logger="evland3d.execution.mavlink_link"):
        assert r.link.request_mode("LAND") and r.link.arm() and r.link.request_streams(5.0)
        assert all(r.setpoints([0.2, 0.0, 0.0], 2.0))
        assert r.link.send_landing_target(0.1, 0.0, 2.0, r.t)
        assert not r.link.send_velocity_body([0.5, 0.0, 0.0])  # limits still checked
    assert "dry-run: would send SET_POSITION_TARGET_LOCAL_NED" in caplog.text
    # only our heartbeat went out, and the telemetry request, which moves nothing (poses for the dry run's frames)
    assert set(r.handled) == {"HEARTBEAT", "COMMAND_LONG"}
    asked = [m for _, m in r.got if m.get_type() == "COMMAND_LONG"]
    assert {(m.command, int(m.param1)) for m in asked} == {
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, i) for i in STREAM_MESSAGES.values()
    }
    assert r.link.mode == "GUIDED" and r.ap.mode == 4
    np.testing.assert_allclose(r.ap.vehicle.position_world, p0, atol=1e-9)
    names = [c.name for c in r.link.sent]
    assert names.count("SET_POSITION_TARGET_LOCAL_NED") == 20 and "LANDING_TARGET" in names


def test_dry_run_offline_and_bounded_log():
    with pytest.raises(LinkError):
        MavlinkLink(None)
    link = MavlinkLink(None, dry_run=True, sent_maxlen=5)
    assert link.poll(0.0) == 0 and not link.link_ok(0.0) and not link.connected
    for i in range(12):
        assert link.send_velocity_body([0.1, 0.0, 0.0], now_s=0.1 * i)
    assert not link.send_velocity_body([0.0, 0.0, math.nan])
    assert len(link.sent) == 5 and link.sent[-1].time_s == pytest.approx(1.1)
    t, name, fields = link.sent[-1]
    assert name == "SET_POSITION_TARGET_LOCAL_NED" and fields["vx"] == pytest.approx(0.1)
    link.close()
    assert not link.send_velocity_body([0.1, 0.0, 0.0])


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_the_search_speed_bounds_search_setpoints_only(rig, kind):
    """The spiral's 0.75 m/s was the bound of every setpoint (max of the landing's 0.25 and the search's):
    a landing state's command at the search's speed reached the vehicle. Now a setpoint is bounded by the
    speed of what sends it (``searching``), on the wire of either autopilot."""
    from evland3d.config import load_config
    from evland3d.execution.mavlink_link.options import link_options

    kw = link_options(load_config(None, ["search.pattern=spiral", "search.speed_mps=0.75"]))
    assert (kw["v_xy_max_mps"], kw["search_v_xy_max_mps"]) == (0.25, 0.75)
    r = rig(kind=kind, v_xy_max_mps=kw["v_xy_max_mps"], search_v_xy_max_mps=kw["search_v_xy_max_mps"])
    r.run(0.5)
    assert r.link.request_mode("GUIDED", r.t)  # PX4: OFFBOARD once the stream runs
    assert r.run_until(lambda: r.link.link_ok(r.t) and r.link.in_guided, 3.0), r.link.mode
    assert r.link.send_velocity_body([0.5, 0.0, 0.0], 0.0, r.t) is False  # a landing command at 0.5 m/s
    assert r.link.send_velocity_body([0.8, 0.0, 0.0], 0.0, r.t, searching=True) is False
    assert [x.reason for x in r.link.refused][-2:] == [
        "over limit: |v_xy| 0.500 > 0.25 m/s (the landing's)",
        "over limit: |v_xy| 0.800 > 0.75 m/s (the search's)",
    ]
    n = r.n_setpoints()
    assert r.link.send_velocity_body([0.6, 0.4, 0.0], 0.0, r.t, searching=True)
    r.run(0.1)
    assert r.n_setpoints() > n  # on the wire


def test_a_link_without_a_search_bound_takes_the_landings_for_both():
    link = MavlinkLink(None, dry_run=True, v_xy_max_mps=0.5)
    assert link.search_v_xy_max_mps == 0.5
    assert link.send_velocity_body([0.5, 0.0, 0.0], now_s=0.0, searching=True)
    assert not link.send_velocity_body([0.6, 0.0, 0.0], now_s=0.1, searching=True)
    with pytest.raises(ValueError, match="search_v_xy_max_mps"):
        MavlinkLink(None, dry_run=True, search_v_xy_max_mps=math.inf)


# ---------------------------------------------------------------------------
# wire format, attitude buffer, url checks


def test_wire_is_mavlink2_onboard_heartbeat_at_rate(udp):
    peer = udp()
    link = MavlinkLink(f"udpout:127.0.0.1:{peer.getsockname()[1]}", heartbeat_hz=1.0)
    try:
        for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.0):
            link.poll(t)
        frames = []
        peer.settimeout(0.2)
        try:
            while True:
                frames.append(peer.recvfrom(4096)[0])
        except TimeoutError:
            pass
        assert len(frames) == 3  # t = 0, 1, 2 s
        assert all(f[0] == 0xFD and not f[2] & 0x01 for f in frames)  # MAVLink 2, unsigned
        (hb,) = M.MAVLink(None).parse_buffer(frames[0])
        assert hb.get_type() == "HEARTBEAT" and hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, M.MAV_COMP_ID_ONBOARD_COMPUTER)
        assert link.wire_protocol == "2.0"
    finally:
        link.close()


def test_attitude_at_interpolates_by_time(udp):
    link = MavlinkLink("udpin:127.0.0.1:0", allow_any_port=True)  # listens on loopback, a port read back
    src = udp()
    dest = ("127.0.0.1", link.local_port)
    enc = encoder()
    try:

        def att(boot_ms, roll, pitch, yaw, now):
            src.sendto(pack(enc, M.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, 0, 0, 0)), dest)
            for _ in range(100):  # bounded wait for loopback delivery
                if link.poll(now):
                    return
                time.sleep(0.001)
            raise AssertionError("attitude not received")

        att(1000, 0.0, 0.1, 3.0, now=10.0)
        att(1100, 0.2, 0.1, -3.0, now=10.1)
        att(1200, 0.4, 0.1, -2.9, now=10.35)  # arrives late: its time still maps to 10.2
        a = link.attitude_at(10.05)
        assert a.roll_rad == pytest.approx(0.1) and a.pitch_rad == pytest.approx(0.1)
        assert math.remainder(a.yaw_rad - math.pi, 2 * math.pi) == pytest.approx(0.0, abs=1e-3)  # across +-pi
        assert abs(a.yaw_rad) <= math.pi
        assert link.attitude_at(10.15).roll_rad == pytest.approx(0.3)
        assert link.attitude_at(10.2).roll_rad == pytest.approx(0.4)
        assert link.attitude_at(10.25).roll_rad == pytest.approx(0.4)  # held briefly past the newest
        assert link.attitude_at(10.5) is None and link.attitude_at(9.9) is None
        assert link.attitude.time_s == pytest.approx(10.2)
        att(50, 0.0, 0.0, 0.0, now=11.0)  # time_boot_ms went back: reboot
        assert link.attitude_at(10.05) is None
    finally:
        link.close()


@pytest.mark.parametrize(
    "url, words",
    [
        ("udpin:0.0.0.0:14550", "all interfaces"),
        ("udpin::14550", "all interfaces"),
        ("tcpin:0.0.0.0:5760", "all interfaces"),
        ("udp:0.0.0.0:14550", "all interfaces"),
        ("udpbcast:127.255.255.255:14550", "not supported"),
        ("udpout:127.0.0.1:99999", "bad port"),
        ("udpout:127.0.0.1", "HOST:PORT"),
        ("flight.tlog", "not a serial device"),
        ("mcast:", "not supported"),
        ("/dev/evland3d-no-such-tty,921600", "cannot open"),
        ("/dev/evland3d-no-such-tty,fast", "bad baud"),
    ],
)
def test_bad_urls_refused_with_one_line(url, words):
    if words == "cannot open":
        try:
            import serial  # noqa: F401
        except ImportError:
            words = "pip install pyserial"  # without pyserial: told so, in one line
    with pytest.raises(LinkError) as exc:
        MavlinkLink(url)
    msg = str(exc.value)
    assert words in msg and "\n" not in msg and isinstance(exc.value, EvlandError)
    if "all interfaces" in msg:  # what a command-line user can do, not a library argument
        assert "allow_any_bind" not in msg and ":127.0.0.1:" in msg


# ---------------------------------------------------------------------------
# signing


def test_signing_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex().upper() + "\n")
    assert load_signing_key(raw) == KEY == load_signing_key(hexf)
    for name, content in (("short.key", b"\x01" * 31), ("nothex.key", b"z" * 64), ("zero.key", bytes(32))):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(LinkError) as exc:
            MavlinkLink("udpout:127.0.0.1:9", signing_key_file=tmp_path / name)
        assert name in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(LinkError, match="missing.key"):
        MavlinkLink(None, dry_run=True, signing_key_file=tmp_path / "missing.key")


def test_signed_link_with_pymavlink_peer(tmp_path, udp):
    """UdpAutopilotServer has no signing option, so the signed peer here is a pymavlink connection."""
    from pymavlink import mavutil

    keyfile = tmp_path / "link.key"
    keyfile.write_bytes(KEY)
    peer = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    peer.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None, link_id=3)
    link = MavlinkLink(f"udpout:127.0.0.1:{peer.port.getsockname()[1]}", signing_key_file=keyfile)
    attacker = udp()
    try:
        assert link.signing
        link.poll(0.0)  # our signed heartbeat
        hb = peer.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        assert hb is not None and hb.get_signed() and peer.mav.signing.goodsig_count >= 1

        def wait_rx(now, key, n_before):
            for _ in range(200):
                link.poll(now)
                if link.stats[key] > n_before:
                    return True
                time.sleep(0.001)
            return False

        # a signed autopilot heartbeat is accepted
        n = link.stats["rx"]
        peer.mav.send(ap_heartbeat(M.COPTER_MODE_GUIDED))
        assert wait_rx(0.1, "rx", n)
        assert link.link_ok(0.1) and link.mode == "GUIDED" and link.last_heartbeat_s == 0.1
        dest = ("127.0.0.1", link.local_port)

        def rejected(now, data):
            n_bad, last_hb = link.stats["bad_signature"], link.last_heartbeat_s
            attacker.sendto(data, dest)
            assert wait_rx(now, "bad_signature", n_bad)
            assert link.mode == "GUIDED" and link.last_heartbeat_s == last_hb

        land = ap_heartbeat(M.COPTER_MODE_LAND)
        rejected(0.2, pack(encoder(), land))  # unsigned
        rejected(0.3, pack(encoder(), land, mavlink1=True))  # MAVLink 1 (cannot sign)
        rejected(0.4, pack(encoder(key=bytes(range(2, 34)), link_id=3), land))  # wrong key
        # a replayed genuine packet is rejected
        genuine = encoder(key=KEY, link_id=9)
        first = pack(genuine, ap_heartbeat(M.COPTER_MODE_GUIDED))
        n = link.stats["rx"]
        attacker.sendto(first, dest)
        assert wait_rx(0.5, "rx", n) and link.last_heartbeat_s == 0.5
        n_bad = link.stats["bad_signature"]
        attacker.sendto(first, dest)
        assert wait_rx(0.6, "bad_signature", n_bad) and link.last_heartbeat_s == 0.5
        # a forged packet with a far-future timestamp on that stream must not lock it out
        forged = encoder(key=bytes(32 * [7]), link_id=9, timestamp=2**47)
        rejected(0.7, pack(forged, land))
        n = link.stats["rx"]
        attacker.sendto(pack(genuine, ap_heartbeat(M.COPTER_MODE_GUIDED)), dest)
        assert wait_rx(0.8, "rx", n) and link.last_heartbeat_s == 0.8
        # RADIO_STATUS may come unsigned (as ArduPilot accepts it)
        n = link.stats["rx"]
        attacker.sendto(pack(encoder(), M.MAVLink_radio_status_message(200, 190, 90, 80, 70, 0, 0)), dest)
        assert wait_rx(0.9, "rx", n)
        # our commands go out signed and verify with the key
        link.poll(1.0)
        assert link.send_velocity_body([0.1, 0.0, 0.0], now_s=1.0)
        sp = peer.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=2)
        assert sp is not None and sp.get_signed() and sp.vx == pytest.approx(0.1)
    finally:
        link.close()
        peer.close()


def test_signed_link_ignores_the_unsigned_sim(rig, tmp_path):
    keyfile = tmp_path / "k.hex"
    keyfile.write_text(KEY.hex())
    r = rig(signing_key_file=keyfile)
    r.run(2.0)
    assert not r.link.link_ok(r.t) and r.link.mode is None  # all its telemetry is unsigned
    # its HEARTBEAT and EXTENDED_SYS_STATE at 1 Hz (it streams nothing else unasked, and no request is made to
    # an autopilot whose HEARTBEAT the link refused)
    assert r.link.stats["bad_signature"] >= 3 and r.link.stats["rx"] == 0
    assert r.link.stats["tx_telemetry_requests"] == 0
    assert not r.link.send_velocity_body([0.1, 0.0, 0.0])


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_a_disarmed_autopilot_gets_no_setpoint_and_no_final_hold(rig, kind):
    """The link's contract for a disarmed vehicle in the companion's own mode (force-disarmed in the air
    by a GCS, as the kill switch; ArduPilot stays in GUIDED, PX4 in OFFBOARD): a velocity setpoint and a
    hold are refused ("autopilot disarmed"), the final hold writes nothing (no setpoint, no Hold mode
    asked for), PX4's keep-alive stream stops; the same link commands as before while armed."""
    r = rig(kind=kind)
    r.run(0.5)
    if kind == "px4":
        assert r.link.request_mode("GUIDED", r.t)
    assert r.run_until(lambda: r.link.in_guided and r.link.link_ok(r.t), 3.0)
    assert r.link.hold(r.t)  # armed: a hold goes out
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    kill = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    (decoded,) = M.MAVLink(None).parse_buffer(kill.pack(gcs))
    r.ap.handle(decoded, r.t)
    assert not r.ap.armed
    assert r.run_until(lambda: not r.link.armed, 1.5)
    assert r.link.in_guided  # the mode did not change: only the armed flag says it
    n_got = len(r.got)
    assert not r.link.send_velocity_body(np.array([0.1, 0.0, 0.0]), 0.0, r.t)
    assert "autopilot disarmed" in r.link.refused[-1].reason
    assert not r.link.hold(r.t) and not r.link.final_hold(r.t)
    r.run(1.0)
    assert not r.link.setpoint_stream_active
    later = [m.get_type() for _, m in r.got[n_got:]]
    assert "SET_POSITION_TARGET_LOCAL_NED" not in later and "COMMAND_LONG" not in later and "SET_MODE" not in later
