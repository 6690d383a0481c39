"""Simulated ArduCopter: GUIDED/LAND/BRAKE semantics in-process, and MAVLink 2 over real UDP loopback."""

import logging
import math
import os
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.config import SimVehicleConfig
from evland3d.sim.autopilot import BRAKE, GUIDED, LAND, LOITER, SimAutopilot, UdpAutopilotServer
from evland3d.sim.vehicle import Vehicle

DT = 0.02
VEL_ONLY = 0b0000_1101_1100_0111  # ignore pos, acc, yaw, yaw rate (3527)
VEL_YAWRATE = 0b0000_0101_1100_0111  # ignore pos, acc, yaw; use yaw rate (1479)
POS_ONLY = 0b0000_1101_1111_1000  # ignore vel, acc, yaw, yaw rate
ACC_ONLY = 0b0000_1100_0011_1111


class Harness:
    """Step-driven GCS: packs messages as a real client (sysid 255) would and steps the sim clock."""

    def __init__(self, start=(0.0, 0.0, 0.0), yaw_rad=0.0, streams=True, **kw):
        self.ap = SimAutopilot(Vehicle(SimVehicleConfig(), list(start), yaw_rad=yaw_rad), **kw)
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = M.MAVLink(None)
        self.t = 0.0
        self.received = []
        if streams:  # as a ground station does: ArduCopter streams no telemetry unasked
            self.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))

    def send(self, msg):
        wire = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        (decoded,) = self.dec.parse_buffer(wire)
        self.ap.handle(decoded, self.t)

    def run(self, seconds, each=None):
        for _ in range(int(round(seconds / DT))):
            self.t += DT
            self.ap.step(DT, self.t)
            self.received += self.ap.outgoing(self.t)
            if each is not None:
                each(self)

    def acks(self, command=None):
        self.received += self.ap.outgoing(self.t)
        return [
            m.result
            for m in self.received
            if m.get_type() == "COMMAND_ACK" and (command is None or m.command == command)
        ]

    def command(self, cmd, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        self.received += self.ap.outgoing(self.t)
        acks = [m for m in self.received if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        return acks[-1].result if acks else None

    def set_mode(self, mode):
        self.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode))

    def velocity(self, vx, vy, vz, frame=M.MAV_FRAME_LOCAL_NED, mask=VEL_ONLY, yaw_rate=0.0):
        self.send(
            M.MAVLink_set_position_target_local_ned_message(
                int(self.t * 1000), 1, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, yaw_rate
            )
        )

    @property
    def s(self):
        return self.ap.vehicle.state

    def takeoff(self, alt=3.0):
        self.set_mode(GUIDED)
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == M.MAV_RESULT_ACCEPTED
        self.run(alt / 1.0 + 2.5)


def test_arm_guided_takeoff_to_3m():
    h = Harness()
    assert h.ap.land_complete and not h.ap.armed
    # takeoff refused while disarmed; arming refused in LAND
    h.set_mode(LAND)
    assert h.acks(M.MAVLINK_MSG_ID_SET_MODE)[-1] == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    h.set_mode(GUIDED)
    assert h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == M.MAV_RESULT_FAILED
    h.takeoff(3.0)
    s = h.s
    assert s.position_world[2] == pytest.approx(3.0, abs=0.1)
    assert np.linalg.norm(s.velocity_world) < 0.1
    assert h.ap.armed and not h.ap.land_complete
    hb = [m for m in h.received if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == GUIDED and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    lp = [m for m in h.received if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert lp.z == pytest.approx(-3.0, abs=0.1)  # NED: up is -z
    ds = [m for m in h.received if m.get_type() == "DISTANCE_SENSOR"][-1]
    assert ds.orientation == M.MAV_SENSOR_ROTATION_PITCH_270 and ds.current_distance == pytest.approx(300, abs=10)
    # rates: ~10 Hz attitude, ~1 Hz heartbeat over the 5.5 s flight
    n_att = sum(m.get_type() == "ATTITUDE" for m in h.received)
    n_hb = sum(m.get_type() == "HEARTBEAT" for m in h.received)
    assert 50 <= n_att <= 58 and 5 <= n_hb <= 7
    # disarm refused in the air; takeoff refused in the air
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED
    assert h.ap.armed


def test_body_frame_velocity_with_yaw_90_moves_along_world_minus_y():
    # MAVLink heading 90 deg = nose east = world -y (NWU); world yaw_rad = -pi/2
    h = Harness(yaw_rad=-math.pi / 2)
    h.takeoff()
    att = [m for m in h.received if m.get_type() == "ATTITUDE"][-1]
    assert att.yaw == pytest.approx(math.pi / 2, abs=1e-6)
    for frame in (M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_NED):
        p0 = h.s.position_world
        for _ in range(20):
            h.velocity(0.5, 0.0, 0.0, frame=frame)
            h.run(0.1)
        s = h.s
        np.testing.assert_allclose(s.velocity_world, [0.0, -0.5, 0.0], atol=0.01)
        assert s.position_world[1] - p0[1] < -0.6 and abs(s.position_world[0] - p0[0]) < 1e-6
        lp = [m for m in h.received if m.get_type() == "LOCAL_POSITION_NED"][-1]
        assert lp.vy == pytest.approx(0.5, abs=0.02)  # east in NED
        h.velocity(0, 0, 0)
        h.run(1.5)
    # body vy (right) with heading east = south = world -x
    for _ in range(20):
        h.velocity(0.0, 0.5, 0.0, frame=M.MAV_FRAME_BODY_NED)
        h.run(0.1)
    np.testing.assert_allclose(h.s.velocity_world, [-0.5, 0.0, 0.0], atol=0.01)
    # LOCAL_NED: vx north = +x, vy east = -y, vz down = -z
    for _ in range(20):
        h.velocity(0.3, 0.2, -0.1)
        h.run(0.1)
    np.testing.assert_allclose(h.s.velocity_world, [0.3, -0.2, 0.1], atol=0.01)


def test_yaw_rate_setpoint_turns_clockwise_in_ned():
    h = Harness()
    h.takeoff()
    for _ in range(20):
        h.velocity(0, 0, 0, mask=VEL_YAWRATE, yaw_rate=0.5)  # 0.5 rad/s clockwise from above
        h.run(0.1)
    att = [m for m in h.received if m.get_type() == "ATTITUDE"][-1]
    assert att.yaw == pytest.approx(0.5 * 2.0, abs=0.08)
    assert att.yawspeed == pytest.approx(0.5, abs=0.01)
    assert h.s.yaw_rad == pytest.approx(-1.0, abs=0.08)  # world yaw turns the other way
    h.run(4.0)  # GUID_TIMEOUT also stops the rotation
    assert abs(h.s.yaw_rate_rps) < 1e-3


def test_guid_timeout_stops_3s_after_last_setpoint():
    h = Harness()
    h.takeoff()
    h.velocity(0.5, 0.0, 0.0)  # a single setpoint
    t_sp = h.t
    h.run(2.9)
    assert h.s.velocity_world[0] == pytest.approx(0.5, abs=0.01)  # still flying it
    h.run(3.0 + 1.0 - 2.9)
    assert h.t - t_sp == pytest.approx(4.0)
    assert np.linalg.norm(h.s.velocity_world) < 0.05  # stopped ~1 s after the timeout
    # a stream of setpoints keeps it going far past 3 s
    for _ in range(50):
        h.velocity(0.0, -0.4, 0.0)
        h.run(0.1)
    assert h.s.velocity_world[1] == pytest.approx(0.4, abs=0.01)


def test_land_descends_and_disarms_on_touchdown():
    h = Harness()
    h.takeoff()
    h.set_mode(LAND)
    h.run(2.0)
    assert h.s.velocity_world[2] == pytest.approx(-0.5, abs=0.01)
    xy0 = h.s.position_world[:2]
    h.run(6.0)
    assert h.s.landed and h.s.position_world[2] == 0.0
    assert not h.ap.armed and h.ap.land_complete
    np.testing.assert_allclose(h.s.position_world[:2], xy0, atol=0.02)
    hb = [m for m in h.received if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == LAND and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    es = [m for m in h.received if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert es.landed_state == M.MAV_LANDED_STATE_ON_GROUND


def _landing_target_msg(h, target_world, position_valid=False):
    """LANDING_TARGET as a downward camera (image top = nose) would report it."""
    v = h.ap.vehicle
    rel_world = np.asarray(target_world) - v.position_world
    rel_body = v.R_world_body().T @ rel_world  # FRD
    dist = float(np.linalg.norm(rel_body))
    if position_valid:
        return M.MAVLink_landing_target_message(
            0, 0, M.MAV_FRAME_BODY_FRD, 0, 0, dist, 0, 0, *map(float, rel_body), position_valid=1
        )
    # camera axes: x_C = right = y_B, y_C = -x_B, z_C = z_B
    angle_x = math.atan2(rel_body[1], rel_body[2])
    angle_y = math.atan2(-rel_body[0], rel_body[2])
    return M.MAVLink_landing_target_message(0, 0, M.MAV_FRAME_BODY_FRD, angle_x, angle_y, dist, 0, 0)


@pytest.mark.parametrize("position_valid", [False, True])
def test_landing_target_steers_precision_landing(position_valid):
    h = Harness()
    h.takeoff()
    target = np.array([1.2, -0.6, 0.0])
    # ignored outside LAND
    h.send(_landing_target_msg(h, target, position_valid))
    h.run(1.0)
    assert np.linalg.norm(h.s.position_world[:2]) < 0.01
    h.set_mode(LAND)
    speeds = []

    def camera(hh):
        if round(hh.t / DT) % 5 == 0 and not hh.s.landed:  # 10 Hz detections
            hh.send(_landing_target_msg(hh, target, position_valid))
        speeds.append(np.linalg.norm(hh.s.velocity_world[:2]))

    h.run(9.0, each=camera)
    assert h.s.landed and not h.ap.armed
    assert np.linalg.norm(h.s.position_world[:2] - target[:2]) < 0.05
    assert max(speeds) <= 0.5 + 0.02


def test_setpoints_ignored_outside_guided_and_brake_holds():
    h = Harness()
    h.takeoff()
    h.set_mode(LOITER)
    p0 = h.s.position_world
    for _ in range(10):
        h.velocity(1.0, 0, 0)
        h.run(0.1)
    np.testing.assert_allclose(h.s.position_world[:2], p0[:2], atol=1e-3)
    assert h.s.position_world[2] == pytest.approx(p0[2], abs=0.03)  # settling after the takeoff
    h.set_mode(GUIDED)
    for _ in range(10):
        h.velocity(1.0, 0, 0)
        h.run(0.1)
    assert h.s.velocity_world[0] > 0.9
    h.set_mode(BRAKE)
    h.run(3.0)
    p1 = h.s.position_world
    h.run(2.0)
    assert np.linalg.norm(h.s.velocity_world) < 0.01
    np.testing.assert_allclose(h.s.position_world, p1, atol=0.02)
    hb = [m for m in h.received if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == BRAKE


def test_nan_setpoint_never_applied(caplog):
    h = Harness()
    h.takeoff()
    for _ in range(10):
        h.velocity(0.5, 0, 0)
        h.run(0.1)
    with caplog.at_level(logging.WARNING, logger="evland3d.sim.autopilot"):
        h.velocity(math.nan, 0.0, 0.0)
        h.velocity(0.0, math.inf, 0.0)
    assert "non-finite" in caplog.text
    h.run(1.5)
    s = h.s
    assert np.all(np.isfinite(s.position_world)) and np.all(np.isfinite(s.velocity_world))
    assert np.linalg.norm(s.velocity_world) < 0.05  # ArduPilot: invalid input -> stop
    # NaN in an ignored field is fine (MAVLink convention)
    h.send(
        M.MAVLink_set_position_target_local_ned_message(
            0,
            1,
            1,
            M.MAV_FRAME_LOCAL_NED,
            VEL_ONLY,
            math.nan,
            math.nan,
            math.nan,
            0.3,
            0,
            0,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
        )
    )
    h.run(1.5)
    assert h.s.velocity_world[0] == pytest.approx(0.3, abs=0.01)


def test_position_target_and_rejected_masks(caplog):
    h = Harness()
    h.takeoff()
    h.send(
        M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_ONLY, 2.0, 1.0, -4.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    h.run(8.0)
    np.testing.assert_allclose(h.s.position_world, [2.0, -1.0, 4.0], atol=0.05)  # NED (2, 1, -4)
    h.velocity(0.5, 0, 0)
    h.run(0.5)
    with caplog.at_level(logging.WARNING, logger="evland3d.sim.autopilot"):
        h.send(
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, ACC_ONLY, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0
            )
        )
        h.send(
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_GLOBAL, VEL_ONLY, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0
            )
        )
    assert "acceleration-only" in caplog.text and "frame" in caplog.text
    h.run(1.5)
    assert np.linalg.norm(h.s.velocity_world) < 0.05  # rejected input stops GUIDED


def test_routing_and_other_senders():
    h = Harness()
    h.set_mode(GUIDED)
    # addressed to another vehicle: ignored, no ACK
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7) is None
    assert not h.ap.armed
    # broadcast target accepted; any sender system id may command
    h.enc = M.MAVLink(None, srcSystem=42, srcComponent=191)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0) == M.MAV_RESULT_ACCEPTED
    ack = [m for m in h.received if m.get_type() == "COMMAND_ACK"][-1]
    assert (ack.target_system, ack.target_component) == (42, 191)
    assert h.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 123) == M.MAV_RESULT_FAILED
    assert h.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER) == M.MAV_RESULT_ACCEPTED
    assert h.ap.mode == LOITER
    assert h.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1) == M.MAV_RESULT_UNSUPPORTED
    # armed on the ground without a takeoff: auto-disarm after DISARM_DELAY (10 s)
    h.run(10.5)
    assert not h.ap.armed


# ---------------------------------------------------------------------------
# real UDP loopback


@pytest.fixture
def mavutil2():
    """pymavlink's mavutil in MAVLink 2 mode for this test only (it reads MAVLINK20 in set_dialect)."""
    from pymavlink import mavutil

    old_env, old_dialect = os.environ.get("MAVLINK20"), mavutil.current_dialect
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
    yield mavutil
    if old_env is None:
        os.environ.pop("MAVLINK20", None)
    else:
        os.environ["MAVLINK20"] = old_env
    mavutil.set_dialect(old_dialect)


def test_udp_loopback_with_pymavlink_client(mavutil2):
    ap = SimAutopilot(Vehicle(SimVehicleConfig(), [0.0, 0.0, 0.0]))
    with pytest.raises(ValueError):
        UdpAutopilotServer(ap, bind="0.0.0.0")
    server = UdpAutopilotServer(ap)
    client = None
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        server.start(step_hz=50)
        client = mavutil2.mavlink_connection(f"udpout:127.0.0.1:{server.port}", source_system=255, source_component=190)
        # garbage first: random bytes, a truncated v2 frame, an unknown message id (foreign dialect)
        junk.sendto(os.urandom(300), ("127.0.0.1", server.port))
        junk.sendto(bytes([0xFD, 9, 0, 0, 0, 1, 1]), ("127.0.0.1", server.port))
        junk.sendto(
            bytes([0xFD, 4, 0, 0, 7, 3, 1, 0x39, 0x30, 0xFF, 1, 2, 3, 4, 0xAA, 0xBB]), ("127.0.0.1", server.port)
        )
        client.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and hb.get_srcSystem() == 1
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire
        client.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack is not None and ack.command == M.MAVLINK_MSG_ID_SET_MODE and ack.result == M.MAV_RESULT_ACCEPTED
        client.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)  # as ground stations ask
        seen = {}
        deadline = time.monotonic() + 3.0
        while (
            time.monotonic() < deadline
            and not {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR"} <= seen.keys()
        ):
            m = client.recv_match(blocking=True, timeout=0.5)
            if m is not None:
                seen[m.get_type()] = m
        assert seen["HEARTBEAT"].custom_mode == GUIDED
        assert seen["LOCAL_POSITION_NED"].z == pytest.approx(0.0, abs=1e-6)
        assert seen["DISTANCE_SENSOR"].orientation == M.MAV_SENSOR_ROTATION_PITCH_270
        assert "ATTITUDE" in seen
        # more garbage mid-session: the server keeps serving
        for _ in range(5):
            junk.sendto(os.urandom(64), ("127.0.0.1", server.port))
        client.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack is not None and ack.command == M.MAV_CMD_COMPONENT_ARM_DISARM
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert server.bad_packets >= 3 and server._thread.is_alive()
        assert server.peer[1] != server.port
    finally:
        junk.close()
        if client is not None:
            client.close()
        server.close()


def test_telemetry_streams_only_once_asked_as_arducopter_does():
    """ArduCopter's SRn_POSITION / SRn_EXTRA1 / SRn_EXTRA3 default to 0 Hz (GCS_MAVLink_Parameters.cpp): no
    ATTITUDE, LOCAL_POSITION_NED or DISTANCE_SENSOR until a client asks, by REQUEST_DATA_STREAM (a ground
    station) or SET_MESSAGE_INTERVAL (the companion); start_stop 0 stops a stream, interval 0 restores the
    default (off), and the HEARTBEAT comes regardless."""
    h = Harness(start=(0.0, 0.0, 3.0), streams=False)

    def kinds(seconds):
        h.received.clear()
        h.run(seconds)
        return {m.get_type() for m in h.received}

    telemetry = {"ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR"}
    assert not kinds(2.0) & telemetry and "HEARTBEAT" in kinds(1.1)
    h.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_EXTRA1, 10, 1))
    assert kinds(1.0) & telemetry == {"ATTITUDE"}
    h.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))
    h.received.clear()
    h.run(1.0)
    assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in h.received) == pytest.approx(10, abs=1)
    h.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 0, 0))
    assert kinds(1.0) & telemetry == {"ATTITUDE", "DISTANCE_SENSOR"}
    h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000)
    assert "LOCAL_POSITION_NED" in kinds(1.0)
    h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)  # the default rate: off
    assert "ATTITUDE" not in kinds(1.0)
