"""MAVSDK (an independent MAVLink implementation, C++ core) as a ground station against the simulated autopilots.

MAVSDK connects with ``udpout://`` to a UdpAutopilotServer (it sends first, the server replies to the
last sender, as ArduPilot SITL's udpin ports) and must see the heartbeat, the autopilot type, the
flight mode names (PX4's from the packed custom_mode, ArduCopter's from its numbers), armed state,
local position and attitude (from ArduCopter once asked for them by rate, as its SRn_* streams default
off). Skipped when the ``mavsdk`` package is missing, except under CI.
"""

import math
import os
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.config import SimVehicleConfig
from evland3d.sim.autopilot import UdpAutopilotServer, make_sim_autopilot
from evland3d.sim.vehicle import Vehicle

if not os.environ.get("CI"):
    pytest.importorskip("mavsdk")
import mavsdk  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

pytestmark = pytest.mark.slow  # each test runs MAVSDK against a simulated autopilot in real time

START_NWU = (1.0, 2.0, 3.0)
YAW_RAD = 0.5
STEP_S = 0.02


class GroundStationRig:
    """Simulated autopilot served over UDP, stepped in this thread on the wall clock; MAVSDK attached."""

    def __init__(self, kind):
        self.ap = make_sim_autopilot(kind, Vehicle(SimVehicleConfig(), list(START_NWU), yaw_rad=YAW_RAD))
        self.server = UdpAutopilotServer(self.ap)
        self.t0 = time.monotonic()
        self.t = 0.0
        self.gcs = M.MAVLink(None, srcSystem=1, srcComponent=191)  # a companion's setpoints, injected in-process
        self.mavsdk = mavsdk.Mavsdk(
            mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        )
        assert (
            self.mavsdk.add_any_connection(f"udpout://127.0.0.1:{self.server.port}") == mavsdk.ConnectionResult.SUCCESS
        )
        self.system = None
        self.run_until(lambda: self._discover(), 10.0)
        assert self.system is not None, "MAVSDK found no autopilot"
        self.telemetry = Telemetry(self.system)

    def _discover(self):
        systems = self.mavsdk.get_systems()
        if systems and systems[0].has_autopilot():
            self.system = systems[0]
        return self.system is not None

    def step(self, each=None):
        now = time.monotonic() - self.t0
        dt = min(max(now - self.t, 1e-3), 0.1)
        self.t = now
        self.ap.step(dt, now)
        if each is not None:
            each(self)
        self.server.poll(now)
        time.sleep(STEP_S)

    def run_until(self, cond, max_s, each=None):
        end = time.monotonic() + max_s
        while time.monotonic() < end:
            self.step(each)
            if cond():
                return True
        return cond()

    def inject(self, msg):
        (decoded,) = M.MAVLink(None).parse_buffer(msg.pack(self.gcs))
        self.ap.handle(decoded, self.t)

    def set_mode_px4(self, main, sub=0):
        self.inject(
            M.MAVLink_command_long_message(
                1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0
            )
        )

    def set_mode_copter(self, number):
        self.inject(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number))

    def zero_setpoint(self, _rig=None):
        self.inject(
            M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_0101_1100_0111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )

    def mode_becomes(self, mode, each=None, max_s=5.0):
        return self.run_until(lambda: self.telemetry.flight_mode() == mode, max_s, each)

    def close(self):
        self.mavsdk.destroy()
        self.server.close()


@pytest.fixture
def station():
    made = []

    def make(kind):
        r = GroundStationRig(kind)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def check_state(r):
    """Armed, position (LOCAL_POSITION_NED) and attitude (ATTITUDE) as MAVSDK decodes them."""
    assert r.run_until(lambda: r.telemetry.armed(), 5.0)
    assert r.run_until(lambda: abs(r.telemetry.position_velocity_ned().position.down_m + START_NWU[2]) < 0.05, 5.0)
    pos = r.telemetry.position_velocity_ned().position
    assert (pos.north_m, pos.east_m, pos.down_m) == pytest.approx(
        (START_NWU[0], -START_NWU[1], -START_NWU[2]), abs=0.05
    )
    att = r.telemetry.attitude_euler()
    assert att.yaw_deg == pytest.approx(-math.degrees(YAW_RAD), abs=0.5)  # NED yaw = -world yaw
    assert abs(att.roll_deg) < 1.0 and abs(att.pitch_deg) < 1.0


def test_mavsdk_reads_the_simulated_px4(station):
    r = station("px4")
    assert r.system.is_connected()
    assert r.system.autopilot_type() == mavsdk.Autopilot.PX4
    assert r.mode_becomes(FlightMode.HOLD)  # AUTO.LOITER
    check_state(r)
    r.set_mode_px4(3)
    assert r.mode_becomes(FlightMode.POSCTL)
    r.zero_setpoint()  # the offboard signal must exist before OFFBOARD
    r.set_mode_px4(6)
    assert r.mode_becomes(FlightMode.OFFBOARD, each=GroundStationRig.zero_setpoint)
    r.set_mode_px4(4, 6)
    assert r.mode_becomes(FlightMode.LAND)


def test_mavsdk_reads_the_simulated_ardupilot(station):
    r = station("ardupilot")
    assert r.system.is_connected()
    assert r.system.autopilot_type() == mavsdk.Autopilot.ARDUPILOT
    assert r.mode_becomes(FlightMode.OFFBOARD)  # ArduCopter GUIDED, as MAVSDK names it
    # ArduCopter streams no position or attitude until asked (SRn_* default 0 Hz): a MAVSDK user asks by rate
    assert not r.run_until(lambda: math.isfinite(r.telemetry.position_velocity_ned().position.down_m), 1.0)
    answers = []
    r.telemetry.set_rate_position_velocity_ned_async(10.0, lambda result, _: answers.append(result))
    r.telemetry.set_rate_attitude_euler_async(10.0, lambda result, _: answers.append(result))
    assert r.run_until(lambda: len(answers) == 2, 5.0), answers
    check_state(r)
    r.set_mode_copter(M.COPTER_MODE_LOITER)
    assert r.mode_becomes(FlightMode.HOLD)
    r.set_mode_copter(M.COPTER_MODE_LAND)
    assert r.mode_becomes(FlightMode.LAND)
