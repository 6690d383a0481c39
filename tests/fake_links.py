"""A flight-controller link whose state a test sets: the companion step's Link (``execution/link.py``)
without a flight controller, for tests that drive ``CompanionStep`` frame by frame."""

from __future__ import annotations

import numpy as np


class StateLink:
    """A flight-controller link whose state the test sets (``mode``, ``armed``, ``up``, ``last_heartbeat_s``);
    what the companion asks of it is kept: ``sent`` (t, v), ``modes`` (t, role), ``final_holds`` (t)."""

    dry_run = False
    connected = True
    local_position = None
    url = "udpout:127.0.0.1:14550"
    dialect = "ardupilot"

    def __init__(self):
        self.mode, self.armed, self.up, self.now = "GUIDED", True, True, 0.0
        self.last_heartbeat_s: float | None = 0.0
        self.sent, self.modes, self.final_holds, self.stats = [], [], [], {}

    in_guided = property(lambda self: self.mode == "GUIDED")

    def poll(self, now_s):
        self.now = now_s
        if self.up:
            self.last_heartbeat_s = now_s
        return 0

    def link_ok(self, now_s=None):
        return self.up and self.last_heartbeat_s is not None

    def request_mode(self, name, now_s=None):
        self.modes.append((now_s, str(name)))
        return True

    def send_velocity_body(self, v, yaw_rate=0.0, now_s=None, searching=False):
        if not (self.link_ok() and self.armed and self.in_guided):
            return False
        self.sent.append((self.now, np.array(v, float)))
        return True

    def hold(self, now_s=None):
        return self.send_velocity_body(np.zeros(3), 0.0, now_s)

    def final_hold(self, now_s=None):
        self.final_holds.append(now_s)
        return self.hold(now_s)

    def send_landing_target(self, *a, **k):
        return False

    def attitude_at(self, t_s, max_extrapolation_s=0.1):
        return None

    def close(self):
        pass
