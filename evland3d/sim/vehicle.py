"""Velocity-tracking multirotor model for the closed-loop simulation.

Frames (docs/design.md "Contract: frames and units"; the maps are in :mod:`evland3d.geometry.frames`):

- World W: **NWU**, x = north, y = west, z = up, metres. MAVLink's local NED
  frame is ``(x, -y, -z)`` of it (:func:`evland3d.geometry.frames.ned_from_world`), with the same
  origin.
- Body B: FRD (x forward/nose, y right, z down), as MAVLink.
- ``yaw_rad`` of this module is a **world-frame** angle: rotation of the nose
  about world +z (up), counter-clockwise seen from above, 0 = nose along
  world +x (north), +pi/2 = nose along world +y (west). MAVLink's yaw
  (ATTITUDE.yaw, NED heading, clockwise from north) is its negative:
  ``yaw_ned = -yaw_rad`` (:func:`evland3d.geometry.frames.mavlink_yaw_from_world`).
- ``roll_rad`` / ``pitch_rad`` are the usual aerospace (and MAVLink ATTITUDE)
  angles of the FRD body: roll > 0 = right side down, pitch > 0 = nose up.

So ``R_world_body = Rz(yaw) @ Ry(-pitch) @ Rx(roll) @ diag(1, -1, -1)``
(elementary rotations about the world axes), which equals
``diag(1, -1, -1) @ R_ned_body`` with the ZYX Euler rotation
``R_ned_body = Rz(-yaw) Ry(pitch) Rx(roll)``. Level with yaw 0 it is
``diag(1, -1, -1)``.

Dynamics (:meth:`Vehicle.step`): the vehicle's velocity controller tracks the
commanded world velocity as a first-order lag with
``velocity_time_constant_s`` (discretised exactly, so any ``dt`` gives the
same step response); the *thrust* acceleration it asks for is limited to
``accel_max_mps2`` in magnitude and, horizontally, to
``(g + a_z) tan(tilt_max_deg)`` so that the tilt never exceeds
``tilt_max_deg``. Roll and pitch are the attitude that points the thrust
along that acceleration plus gravity (no attitude lag): a forward
acceleration pitches the nose down, so a downward camera looks slightly
backwards. Yaw rate follows the yaw-rate command with a 0.1 s lag.

Wind (optional): mean ``wind_mps`` along world +x plus horizontal
Ornstein-Uhlenbeck gusts (std ``gust_mps`` per axis, 2 s correlation, seeded)
push the vehicle with a linear-drag acceleration ``WIND_DRAG_PER_S * wind``.
The controller does not know the wind: it estimates the disturbance from the
acceleration it observes, with the same time constant, and leans against
it. A wind change therefore makes the vehicle drift (its velocity departs
from the command) until the estimate catches up; in a steady wind it holds
its velocity while tilted into the wind, as a real multirotor does.

Ground contact: ``ground_height_fn(x, y) -> z`` (world, metres; default 0).
The vehicle's position is its bottom (landing gear). When it reaches the
ground while not climbing it is ``landed``: velocity zeroed, position held,
level, until a climb command (v_z > 0) lifts it again. It never goes below
the ground.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evland3d.config import SimVehicleConfig
from evland3d.geometry.frames import (
    DEFAULT_MOUNT,
    GRAVITY_MPS2,
    rotation_world_body,
    wrap_pi,
)

WIND_DRAG_PER_S = 0.3  # linear drag per unit mass: wind of 1 m/s pushes with 0.3 m/s^2
GUST_CORRELATION_S = 2.0  # Ornstein-Uhlenbeck correlation time of the gusts
YAW_RATE_TIME_CONSTANT_S = 0.1

# ---------------------------------------------------------------------------


@dataclass
class VehicleState:
    """Snapshot of the vehicle.

    position_world: (3,) float64, world NWU, metres (the vehicle's bottom).
    velocity_world: (3,) float64, world NWU, m/s.
    yaw_rad:        world-frame yaw, CCW about up, 0 = nose north (world +x);
                    MAVLink yaw = -yaw_rad.
    roll_rad, pitch_rad: aerospace convention (roll > 0 right down, pitch > 0 nose up).
    yaw_rate_rps:   d(yaw_rad)/dt, world frame (CCW positive), rad/s.
    landed:         resting on the ground.
    time_s:         simulated time since construction, seconds.
    """

    position_world: np.ndarray
    velocity_world: np.ndarray
    yaw_rad: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    landed: bool = False
    time_s: float = 0.0

    def copy(self) -> VehicleState:
        return VehicleState(
            self.position_world.copy(),
            self.velocity_world.copy(),
            self.yaw_rad,
            self.roll_rad,
            self.pitch_rad,
            self.yaw_rate_rps,
            self.landed,
            self.time_s,
        )


def _flat_ground(x: float, y: float) -> float:
    return 0.0


class Vehicle:
    """Velocity-tracking multirotor (see the module docstring for the model).

    params:           SimVehicleConfig (time constant, acceleration and tilt
                      limits, wind).
    start_world:      (3,) initial position, world NWU, metres. At or below
                      the ground under it, the vehicle starts landed on it.
    yaw_rad:          initial world-frame yaw (CCW about up, 0 = north).
    seed:             seeds the gust process (the only randomness).
    ground_height_fn: ``f(x, y) -> z`` ground height under a world point (m).
    """

    def __init__(
        self,
        params: SimVehicleConfig,
        start_world,
        yaw_rad: float = 0.0,
        seed: int = 0,
        ground_height_fn: Callable[[float, float], float] | None = None,
    ):
        p = np.array(start_world, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"start_world must be 3 finite numbers, got {start_world!r}")
        if not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
        self.params = params
        self.ground_height_fn = ground_height_fn if ground_height_fn is not None else _flat_ground
        self._rng = np.random.default_rng(seed)
        ground = self.ground_height(p[0], p[1])
        landed = bool(p[2] <= ground + 1e-6)
        if landed:
            p[2] = ground
        self._s = VehicleState(position_world=p, velocity_world=np.zeros(3), yaw_rad=wrap_pi(yaw_rad), landed=landed)
        gust = float(params.gust_mps)
        self._gust = self._rng.normal(0.0, gust, 2) if gust > 0 else np.zeros(2)
        # The controller starts in equilibrium with the initial wind.
        self._wind_comp = WIND_DRAG_PER_S * self.wind_world[:2]
        self._body_rates = np.zeros(3)  # p, q, r (FRD body, rad/s)

    # -- read-only views ----------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """A copy of the current state."""
        return self._s.copy()

    @property
    def position_world(self) -> np.ndarray:
        return self._s.position_world.copy()

    @property
    def velocity_world(self) -> np.ndarray:
        return self._s.velocity_world.copy()

    @property
    def yaw_rad(self) -> float:
        return self._s.yaw_rad

    @property
    def landed(self) -> bool:
        return self._s.landed

    @property
    def time_s(self) -> float:
        return self._s.time_s

    @property
    def body_rates_rps(self) -> np.ndarray:
        """(3,) body angular rates (p, q, r) about FRD x, y, z, rad/s (as MAVLink ATTITUDE)."""
        return self._body_rates.copy()

    @property
    def wind_world(self) -> np.ndarray:
        """(3,) current wind velocity (mean + gust), world NWU, m/s (horizontal)."""
        return np.array([self.params.wind_mps + self._gust[0], self._gust[1], 0.0])

    def ground_height(self, x: float, y: float) -> float:
        return float(self.ground_height_fn(float(x), float(y)))

    def height_above_ground(self) -> float:
        p = self._s.position_world
        return float(p[2] - self.ground_height(p[0], p[1]))

    # -- poses --------------------------------------------------------------

    def R_world_body(self) -> np.ndarray:
        s = self._s
        return rotation_world_body(s.roll_rad, s.pitch_rad, s.yaw_rad)

    def T_world_body(self) -> np.ndarray:
        """(4, 4) body (FRD) -> world (NWU) transform."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_body()
        T[:3, 3] = self._s.position_world
        return T

    def T_world_cam(self, T_body_cam: np.ndarray = DEFAULT_MOUNT) -> np.ndarray:
        """(4, 4) camera (optical) -> world transform for a camera mounted with ``T_body_cam``."""
        T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
        if T_body_cam.shape != (4, 4):
            raise ValueError(f"T_body_cam must be (4, 4), got {T_body_cam.shape}")
        return self.T_world_body() @ T_body_cam

    # -- dynamics -----------------------------------------------------------

    def _step_gusts(self, dt: float) -> None:
        sigma = float(self.params.gust_mps)
        if sigma <= 0:
            return
        phi = math.exp(-dt / GUST_CORRELATION_S)
        self._gust = self._gust * phi + sigma * math.sqrt(1.0 - phi * phi) * self._rng.standard_normal(2)

    def step(self, dt: float, v_cmd_world, yaw_rate_cmd: float = 0.0) -> VehicleState:
        """Advance by ``dt`` seconds towards the commanded velocity.

        v_cmd_world:  (3,) commanded velocity, world NWU, m/s.
        yaw_rate_cmd: commanded world-frame yaw rate (CCW about up), rad/s;
                      the MAVLink (NED) yaw rate is its negative.
        Returns a copy of the new state. Raises ValueError on a non-finite
        or non-positive ``dt`` or a non-finite command (the autopilot filters
        bad setpoints before they reach the vehicle).
        """
        dt = float(dt)
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        v_cmd = np.asarray(v_cmd_world, dtype=np.float64).reshape(-1)
        yaw_rate_cmd = float(yaw_rate_cmd)
        if v_cmd.shape != (3,) or not np.all(np.isfinite(v_cmd)) or not math.isfinite(yaw_rate_cmd):
            raise ValueError(f"commands must be finite: v_cmd_world={v_cmd_world!r}, yaw_rate_cmd={yaw_rate_cmd!r}")
        s, prm = self._s, self.params
        s.time_s += dt
        self._step_gusts(dt)  # always, so the random stream does not depend on the flight
        roll0, pitch0 = s.roll_rad, s.pitch_rad

        if s.landed and v_cmd[2] > 0.0:
            s.landed = False  # lift-off from rest
        if s.landed:
            s.velocity_world[:] = 0.0
            s.roll_rad = s.pitch_rad = 0.0
            s.yaw_rate_rps = 0.0
            self._body_rates[:] = 0.0
            self._wind_comp = WIND_DRAG_PER_S * self.wind_world[:2]
            return self.state

        # yaw: first-order lag of the rate, integrated exactly
        e_y = math.exp(-dt / YAW_RATE_TIME_CONSTANT_S)
        r0 = s.yaw_rate_rps
        s.yaw_rad = wrap_pi(s.yaw_rad + yaw_rate_cmd * dt + (r0 - yaw_rate_cmd) * YAW_RATE_TIME_CONSTANT_S * (1 - e_y))
        s.yaw_rate_rps = yaw_rate_cmd + (r0 - yaw_rate_cmd) * e_y

        # velocity controller: exact first-order lag, minus the wind estimate, limited
        tau = float(prm.velocity_time_constant_s)
        k = (1.0 - math.exp(-dt / tau)) / dt
        a_th = (v_cmd - s.velocity_world) * k
        a_th[:2] -= self._wind_comp
        a_th = self._limit(a_th)
        drag = np.zeros(3)
        drag[:2] = WIND_DRAG_PER_S * self.wind_world[:2]
        a = a_th + drag
        # disturbance observer: the controller sees a - a_th and learns it with the same lag
        self._wind_comp = self._wind_comp + (drag[:2] - self._wind_comp) * (1.0 - math.exp(-dt / tau))

        v0 = s.velocity_world.copy()
        v1 = v0 + a * dt
        s.position_world += 0.5 * (v0 + v1) * dt
        s.velocity_world[:] = v1
        s.roll_rad, s.pitch_rad = self._attitude_for(a_th, s.yaw_rad)

        ground = self.ground_height(s.position_world[0], s.position_world[1])
        if s.position_world[2] <= ground:
            s.position_world[2] = ground
            if s.velocity_world[2] <= 0.0:  # touchdown (or pushed onto rising ground while not climbing)
                s.landed = True
                s.velocity_world[:] = 0.0
                s.roll_rad = s.pitch_rad = 0.0
                s.yaw_rate_rps = 0.0

        # body rates from the Euler-angle rates (NED yaw rate = -world yaw rate)
        droll = (s.roll_rad - roll0) / dt
        dpitch = (s.pitch_rad - pitch0) / dt
        dyaw_ned = -s.yaw_rate_rps
        sr, cr = math.sin(s.roll_rad), math.cos(s.roll_rad)
        sp, cp = math.sin(s.pitch_rad), math.cos(s.pitch_rad)
        self._body_rates = np.array(
            [droll - dyaw_ned * sp, dpitch * cr + dyaw_ned * cp * sr, -dpitch * sr + dyaw_ned * cp * cr]
        )
        return self.state

    def _limit(self, a: np.ndarray) -> np.ndarray:
        """Limit a thrust acceleration (world): |a| <= accel_max, tilt <= tilt_max."""
        prm = self.params
        a = a.copy()
        n = float(np.linalg.norm(a))
        if n > prm.accel_max_mps2:
            a *= prm.accel_max_mps2 / n
        h = float(np.hypot(a[0], a[1]))
        h_max = (GRAVITY_MPS2 + a[2]) * math.tan(math.radians(prm.tilt_max_deg))
        if h > h_max > 0:
            a[:2] *= h_max / h
        return a

    @staticmethod
    def _attitude_for(a_thrust_world: np.ndarray, yaw_rad: float) -> tuple[float, float]:
        """Roll and pitch (rad) that point the thrust along ``a_thrust - g``.

        In the heading frame (forward f, right r): tan(pitch) = -a_f / (g + a_up),
        sin(roll) = a_r / |thrust|.
        """
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        a_f = a_thrust_world[0] * c + a_thrust_world[1] * s
        a_r = a_thrust_world[0] * s - a_thrust_world[1] * c
        up = GRAVITY_MPS2 + a_thrust_world[2]
        thrust = math.sqrt(a_f * a_f + a_r * a_r + up * up)
        pitch = math.atan2(-a_f, up)
        roll = math.asin(max(-1.0, min(1.0, a_r / thrust)))
        return roll, pitch
