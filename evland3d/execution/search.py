"""Search flight (``search.pattern: spiral``): an outward square spiral of waypoints flown at the search altitude."""

from __future__ import annotations

import numpy as np


def square_spiral(center_xy: np.ndarray, step_m: float, n_legs: int = 40) -> np.ndarray:
    """(n_legs, 2) waypoints, world frame, metres, of an outward square spiral.

    Legs go +x, +y, -x, -y with lengths step, step, 2 step, 2 step, 3 step, ...
    so successive loops are ``step_m`` apart: with step_m below the camera's
    ground footprint, the views of neighbouring loops overlap.
    """
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    pts = [np.asarray(center_xy, float)]
    for k in range(n_legs):
        length = step_m * (k // 2 + 1)
        pts.append(pts[-1] + directions[k % 4] * length)
    return np.array(pts[1:])


class WaypointFollower:
    """Horizontal velocity towards the current waypoint, altitude held by a P-controller.

    Below the search altitude by more than ``climb_first_m`` (after an abort low in a descent, which
    climbs only ``supervisor.abort_climb_m``) it climbs straight up before it moves sideways, as
    ArduCopter's RTL climbs to RTL_ALT before it turns for home: the spiral's altitude is where the
    camera saw what lies along it, and a lower pass can meet an obstacle taller than the vehicle.
    Holds the waypoint list and its progress (the search's only state).
    """

    def __init__(
        self,
        waypoints_xy: np.ndarray,
        altitude_m: float,
        speed_mps: float,
        accept_m: float = 0.3,
        k_alt: float = 1.0,
        vz_max_mps: float = 0.5,
        climb_first_m: float = 0.3,
    ):
        self.waypoints = np.asarray(waypoints_xy, float)
        self.altitude_m = float(altitude_m)
        self.speed_mps = float(speed_mps)
        self.accept_m = float(accept_m)
        self.k_alt = float(k_alt)
        self.vz_max_mps = float(vz_max_mps)
        self.climb_first_m = float(climb_first_m)
        self.index = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def command(self, position_world: np.ndarray) -> np.ndarray:
        """(3,) world-frame velocity command, m/s."""
        p = np.asarray(position_world, float)
        vz = float(np.clip(self.k_alt * (self.altitude_m - p[2]), -self.vz_max_mps, self.vz_max_mps))
        if self.altitude_m - p[2] > self.climb_first_m:
            return np.array([0.0, 0.0, vz])  # low: straight up first
        while not self.done and np.linalg.norm(self.waypoints[self.index] - p[:2]) < self.accept_m:
            self.index += 1
        if self.done:
            return np.array([0.0, 0.0, vz])
        d = self.waypoints[self.index] - p[:2]
        dist = float(np.linalg.norm(d))
        speed = min(self.speed_mps, 0.8 * dist + 0.05)  # slow into the corner
        v = d / dist * speed
        return np.array([v[0], v[1], vz])
