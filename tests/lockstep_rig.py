"""One lockstep test rig for the MAVLink link: a simulated autopilot (ArduCopter or PX4) behind a real
UDP loopback server, and :class:`MavlinkLink` talking to it, stepped together on one simulated clock.

Used by ``tests/test_mavlink_link.py`` (ArduCopter) and ``tests/test_px4.py`` through the ``rig`` fixture
of ``tests/conftest.py``. Every loop is bounded twice: in simulated seconds, and by a wall-clock guard so
a link that stops answering fails the test instead of hanging it. Nothing leaves 127.0.0.1.
"""

import math
import time

from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.config import SimVehicleConfig
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.sim.autopilot import UdpAutopilotServer, make_sim_autopilot
from evland3d.sim.vehicle import Vehicle

DT_S = 0.02  # one lockstep tick, simulated seconds
WALL_GUARD_S = 10.0  # a run of the rig may take at most this long on the wall clock


class LockstepRig:
    """Simulated autopilot ``kind`` ("ardupilot" or "px4") + UDP server + link on one simulated clock.

    ``got`` records every message the autopilot handled as ``(t_s, message)``; ``link_polled = False``
    stops polling the link (the companion died: nothing more is sent); ``server`` may be closed and set
    to None to cut the link, and a new :class:`UdpAutopilotServer` on ``port`` brings it back.
    """

    def __init__(self, kind="ardupilot", start=(0.0, 0.0, 3.0), yaw_rad=0.0, ap_kw=None, **link_kw):
        vehicle = Vehicle(SimVehicleConfig(), list(start), yaw_rad=yaw_rad)
        self.ap = make_sim_autopilot(kind, vehicle, **(ap_kw or {}))
        self.got = []
        handle = self.ap.handle

        def recording_handle(msg, now_s):
            self.got.append((now_s, msg))
            handle(msg, now_s)

        self.ap.handle = recording_handle
        self.server = UdpAutopilotServer(self.ap)
        self.port = self.server.port
        link_kw.setdefault("autopilot", kind)
        self.link = MavlinkLink(f"udpout:127.0.0.1:{self.port}", **link_kw)
        self.t = 0.0
        self.link_polled = True

    @property
    def handled(self):
        """The types of the messages the autopilot handled, in order."""
        return [m.get_type() for _, m in self.got]

    def step(self):
        self.t += DT_S
        self.ap.step(DT_S, self.t)
        if self.server is not None:
            self.server.poll(self.t)
        if self.link_polled:
            self.link.poll(self.t)

    def run(self, seconds, each=None):
        """Step for ``seconds`` simulated seconds, calling ``each(rig)`` after every tick."""
        wall0 = time.monotonic()
        for _ in range(int(round(seconds / DT_S))):
            self.step()
            if each is not None:
                each(self)
            assert time.monotonic() - wall0 < WALL_GUARD_S

    def run_until(self, cond, max_s, each=None):
        """Step until ``cond()`` holds or ``max_s`` simulated seconds pass; returns ``cond()``."""
        wall0 = time.monotonic()
        t_end = self.t + max_s
        while self.t < t_end - 1e-9:
            self.step()
            if each is not None:
                each(self)
            if cond():
                return True
            assert time.monotonic() - wall0 < WALL_GUARD_S
        return cond()

    def times(self, kind, since=-math.inf):
        """Simulated times at which the autopilot handled a message of type ``kind``."""
        return [t for t, m in self.got if m.get_type() == kind and t >= since]

    def set_mode_cmds(self):
        """``(t_s, COMMAND_LONG)`` of every MAV_CMD_DO_SET_MODE the autopilot handled."""
        return [(t, m) for t, m in self.got if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE]

    def setpoints(self, v, seconds, yaw_rate=0.0):
        """Stream a body velocity setpoint at 10 Hz for ``seconds``; returns the send results."""
        results = []

        def each(r):
            if round(r.t / DT_S) % 5 == 0:
                results.append(r.link.send_velocity_body(v, yaw_rate))

        self.run(seconds, each)
        return results

    def n_setpoints(self):
        return self.handled.count("SET_POSITION_TARGET_LOCAL_NED")

    def close(self):
        self.link.close()
        if self.server is not None:
            self.server.close()
