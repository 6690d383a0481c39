"""How the simulated ArduCopter takes SET_POSITION_TARGET_LOCAL_NED (GUIDED) and LANDING_TARGET (LAND).

Mixed into :class:`~evland3d.sim.autopilot.copter.SimAutopilot` (whose state it sets;
:class:`~evland3d.sim.autopilot.px4.SimPX4` overrides both handlers). Behaviour and sources:
the package docstring.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.geometry.frames import mavlink_yaw_from_world, rotation_world_body, world_from_ned, world_yaw_from_mavlink
from evland3d.sim.autopilot.params import (
    ACC_IGNORE,
    FORCE_SET,
    GUIDED,
    LAND,
    POS_IGNORE,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    YAW_SLEW_RPS,
    finite,
)

logger = logging.getLogger(__name__)


def _ignored(mask: int) -> tuple[bool, bool, bool, bool, bool]:
    """The ignore bits of a SET_POSITION_TARGET type_mask: (position, velocity, acceleration, yaw, yaw rate)."""
    pos, vel, acc, yaw, yaw_rate = (
        bool(mask & bit) for bit in (POS_IGNORE, VEL_IGNORE, ACC_IGNORE, YAW_IGNORE, YAW_RATE_IGNORE)
    )
    return pos, vel, acc, yaw, yaw_rate


class SetpointHandling:
    """SimAutopilot's setpoint handlers (see the module docstring)."""

    def _body_yaw_rotate(self, fwd: float, right: float) -> tuple[float, float]:
        """Body (forward, right) -> NED (north, east), by the current yaw only."""
        psi = mavlink_yaw_from_world(self.vehicle.yaw_rad)
        c, s = math.cos(psi), math.sin(psi)
        return fwd * c - right * s, fwd * s + right * c

    def _set_position_target(self, msg, now_s: float) -> None:
        if self.mode != GUIDED:
            return
        R = mavlink2
        frame = msg.coordinate_frame
        body = frame in (R.MAV_FRAME_BODY_NED, R.MAV_FRAME_BODY_OFFSET_NED)
        if frame not in (
            R.MAV_FRAME_LOCAL_NED,
            R.MAV_FRAME_LOCAL_OFFSET_NED,
            R.MAV_FRAME_BODY_NED,
            R.MAV_FRAME_BODY_OFFSET_NED,
        ):
            self._reject_setpoint(f"frame {frame} not supported")
            return
        mask = int(msg.type_mask)
        pos_ignore, vel_ignore, _, yaw_ignore, yaw_rate_ignore = _ignored(mask)
        sub = self._guided_submode(msg, mask)
        if sub is None:
            return
        pos_world = None if pos_ignore else self._setpoint_position(msg, frame, body)
        vel_world = np.zeros(3) if vel_ignore else self._setpoint_velocity(msg, body)

        self._guided_sub = sub
        if pos_world is not None:
            self._pos_target = pos_world
        self._vel_target = vel_world
        self._last_setpoint_s = now_s
        self._set_yaw_target(msg, body, yaw_ignore, yaw_rate_ignore)

    def _guided_submode(self, msg, mask: int) -> str | None:
        """The GUIDED sub-mode a valid setpoint selects ("posvel", "vel", "pos"); None once one is rejected."""
        pos_ignore, vel_ignore, acc_ignore, yaw_ignore, yaw_rate_ignore = _ignored(mask)
        if mask & FORCE_SET and not acc_ignore:
            self._reject_setpoint("force setpoints are not supported")
            return None
        used = []
        if not pos_ignore:
            used += [msg.x, msg.y, msg.z]
        if not vel_ignore:
            used += [msg.vx, msg.vy, msg.vz]
        if not yaw_ignore:
            used.append(msg.yaw)
        if not yaw_rate_ignore:
            used.append(msg.yaw_rate)
        if not finite(*used):
            self._reject_setpoint("non-finite setpoint")
            return None
        # ArduPilot's dispatch (GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned)
        if not pos_ignore and not vel_ignore:
            return "posvel"
        if pos_ignore and not vel_ignore:
            return "vel"
        if pos_ignore and vel_ignore and not acc_ignore:
            self._reject_setpoint("acceleration-only setpoints are not simulated")
            return None
        if not pos_ignore and vel_ignore and acc_ignore:
            return "pos"
        self._reject_setpoint(f"type_mask 0x{mask:x} has no valid position/velocity combination")
        return None

    def _setpoint_position(self, msg, frame: int, body: bool) -> np.ndarray:
        """(3,) NWU world position (m) of the setpoint's x, y, z in ``frame`` (offset frames from the vehicle)."""
        n, e, d = float(msg.x), float(msg.y), float(msg.z)
        if body:
            n, e = self._body_yaw_rotate(n, e)
        offset = frame != mavlink2.MAV_FRAME_LOCAL_NED
        pos_world = world_from_ned([n, e, d])
        if offset:
            pos_world = pos_world + self.vehicle.position_world
        return pos_world

    def _setpoint_velocity(self, msg, body: bool) -> np.ndarray:
        """(3,) NWU world velocity (m/s) of the setpoint's vx, vy, vz (body frames rotated by the yaw)."""
        n, e, d = float(msg.vx), float(msg.vy), float(msg.vz)
        if body:
            n, e = self._body_yaw_rotate(n, e)
        return world_from_ned([n, e, d])

    def _set_yaw_target(self, msg, body: bool, yaw_ignore: bool, yaw_rate_ignore: bool) -> None:
        """The yaw behaviour the setpoint asks for: an angle (slewed), a rate, or hold the heading."""
        if not yaw_ignore:
            yaw_ned = float(msg.yaw)
            if body:
                yaw_ned += mavlink_yaw_from_world(self.vehicle.yaw_rad)
            self._yaw_mode = "angle"
            self._yaw_target = world_yaw_from_mavlink(yaw_ned)
            self._yaw_slew = abs(float(msg.yaw_rate)) if not yaw_rate_ignore and msg.yaw_rate != 0 else YAW_SLEW_RPS
        elif not yaw_rate_ignore:
            self._yaw_mode = "rate"
            self._yaw_rate_target = -float(msg.yaw_rate)  # NED (clockwise) -> world (CCW)
        else:
            self._yaw_mode = "hold"

    def _reject_setpoint(self, why: str) -> None:
        """ArduPilot answers invalid guided input with ``mode_guided.init(true)``: stop."""
        logger.warning("autopilot: SET_POSITION_TARGET_LOCAL_NED rejected (%s); GUIDED stops", why)
        self._guided_init()

    def _landing_target(self, msg, now_s: float) -> None:
        if self.mode != LAND:
            return
        R = mavlink2
        if msg.frame not in (R.MAV_FRAME_BODY_FRD, R.MAV_FRAME_LOCAL_FRD):
            self._text(R.MAV_SEVERITY_INFO, "Plnd: Frame not supported", once_key="plnd_frame")
            return
        position_valid = int(getattr(msg, "position_valid", 0) or 0) == 1
        if position_valid:
            if not finite(msg.x, msg.y, msg.z, msg.distance) or msg.distance <= 0:
                return
            rel_frd = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            los_frd = None
        else:
            if not finite(msg.angle_x, msg.angle_y, msg.distance):
                return
            los = np.array([-math.tan(msg.angle_y), math.tan(msg.angle_x), 1.0])
            los_frd = los / np.linalg.norm(los)
            rel_frd = None
        v = self.vehicle
        if msg.frame == R.MAV_FRAME_BODY_FRD:
            s = v.state
            R_wb = rotation_world_body(s.roll_rad, s.pitch_rad, s.yaw_rad)
        else:
            R_wb = rotation_world_body(0.0, 0.0, v.yaw_rad)
        if rel_frd is not None:
            rel_world = R_wb @ rel_frd
        else:
            los_world = R_wb @ los_frd
            if msg.distance > 0:
                rel_world = los_world * float(msg.distance)
            else:
                height = self._range_m()
                down = -los_world[2]
                if height is None or down < 0.1:
                    return
                rel_world = los_world * (height / down)
        if not np.all(np.isfinite(rel_world)):
            return
        self._precland_target_xy = v.position_world[:2] + rel_world[:2]
        self._precland_last_s = now_s
        self._precland_lost_handled = False

    # ------------------------------------------------------------------
