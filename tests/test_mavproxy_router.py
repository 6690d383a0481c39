"""The link reaches the (simulated) autopilot through MAVProxy as a router, as beside a ground station."""

import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evland3d.config import SimVehicleConfig
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.sim.autopilot import SimAutopilot, UdpAutopilotServer
from evland3d.sim.vehicle import Vehicle

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy is not installed (scripts/test.sh installs it)")
def test_setpoints_through_mavproxy_move_the_vehicle(tmp_path):
    vehicle = Vehicle(SimVehicleConfig(), [0.0, 0.0, 4.0])  # airborne, armed, GUIDED
    server = UdpAutopilotServer(SimAutopilot(vehicle)).start(step_hz=50)
    port = _free_udp_port()
    router = subprocess.Popen(
        [
            sys.executable,
            MAVPROXY,
            f"--master=udpout:127.0.0.1:{server.port}",
            f"--out=udpin:127.0.0.1:{port}",
            "--daemon",
            "--non-interactive",
            "--default-modules=",
            f"--state-basedir={tmp_path}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            now = time.monotonic() - t0
            link.poll(now)
            if link.link_ok(now) and link.in_guided:
                break
            time.sleep(0.05)
        assert link.link_ok(time.monotonic() - t0) and link.mode == "GUIDED"
        sent = 0
        for _ in range(30):
            now = time.monotonic() - t0
            link.poll(now)
            sent += link.send_velocity_body(np.array([0.2, 0.0, 0.0]), 0.0, now)
            time.sleep(0.05)
        time.sleep(0.3)
        assert sent == 30
        v = vehicle.velocity_world
        assert v[0] == pytest.approx(0.2, abs=0.03) and abs(v[1]) < 0.02  # forward at yaw 0 = world +x
        assert not link.send_velocity_body(np.array([np.nan, 0.0, 0.0]), 0.0, time.monotonic() - t0)
    finally:
        link.close()
        router.terminate()
        router.wait(timeout=10)
        server.stop()
