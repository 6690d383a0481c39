"""MAVLink 2 messages the companion computer sends to ArduPilot or PX4 (encode only, no I/O).

World frame W is NWU (x north, y west, z up); MAVLink's local frame is NED:
(x, -y, -z). Velocity setpoints use the real SET_POSITION_TARGET_LOCAL_NED
type_mask semantics: a set bit means "ignore this field".
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from evland3d.types import StrEnum  # noqa: E402


class CopterMode(StrEnum):
    """ArduCopter flight modes the companion commands and the simulated ArduCopter (evland3d.sim.autopilot)
    flies, by their names (as pymavlink's mode mapping and the logs spell them)."""

    STABILIZE = "STABILIZE"
    ALT_HOLD = "ALT_HOLD"
    GUIDED = "GUIDED"
    LOITER = "LOITER"
    LAND = "LAND"
    BRAKE = "BRAKE"


#: ArduCopter custom_mode numbers (pymavlink's COPTER_MODE enum, ArduCopter's mode.h) of each
#: ``CopterMode``: the one ArduPilot table
COPTER_MODES = {mode: int(getattr(mavlink2, f"COPTER_MODE_{mode}")) for mode in CopterMode}


class Px4Mode(StrEnum):
    """PX4 flight modes by the names PX4's commander gives them (as the logs spell them)."""

    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    AUTO_READY = "AUTO.READY"
    AUTO_TAKEOFF = "AUTO.TAKEOFF"
    AUTO_LOITER = "AUTO.LOITER"
    AUTO_MISSION = "AUTO.MISSION"
    AUTO_RTL = "AUTO.RTL"
    AUTO_LAND = "AUTO.LAND"
    AUTO_PRECLAND = "AUTO.PRECLAND"
    ACRO = "ACRO"
    OFFBOARD = "OFFBOARD"
    STABILIZED = "STABILIZED"


#: PX4 flight modes as (main_mode, sub_mode) (src/modules/commander/px4_custom_mode.h): the one PX4 table,
#: used by the link and the simulated PX4 (evland3d.sim.autopilot.px4)
PX4_MODES = {
    Px4Mode.MANUAL: (1, 0),
    Px4Mode.ALTCTL: (2, 0),
    Px4Mode.POSCTL: (3, 0),
    Px4Mode.AUTO_READY: (4, 1),
    Px4Mode.AUTO_TAKEOFF: (4, 2),
    Px4Mode.AUTO_LOITER: (4, 3),
    Px4Mode.AUTO_MISSION: (4, 4),
    Px4Mode.AUTO_RTL: (4, 5),
    Px4Mode.AUTO_LAND: (4, 6),
    Px4Mode.AUTO_PRECLAND: (4, 9),
    Px4Mode.ACRO: (5, 0),
    Px4Mode.OFFBOARD: (6, 0),
    Px4Mode.STABILIZED: (7, 0),
}
_PX4_NAMES = {v: k for k, v in PX4_MODES.items()}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT custom_mode of a PX4 mode: union px4_custom_mode {uint16 reserved; uint8 main; uint8 sub}."""
    return ((int(sub_mode) & 0xFF) << 24) | ((int(main_mode) & 0xFF) << 16)


def px4_mode_name(custom_mode: int) -> str:
    """PX4 mode of a HEARTBEAT custom_mode (a ``Px4Mode``: "OFFBOARD", "AUTO.LAND", ...; "PX4:main.sub" if unknown).

    A main mode other than AUTO ignores the sub mode (POSCTL's sub modes are variants of POSCTL).
    """
    main, sub = (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF
    name = _PX4_NAMES.get((main, sub if main == 4 else 0))
    return name if name is not None else f"PX4:{main}.{sub}"


_IGNORE_POS = 0b0000_0000_0111
_IGNORE_ACC = 0b0001_1100_0000
_IGNORE_YAW = 0b0100_0000_0000
#: velocity + yaw-rate setpoint (position, acceleration and yaw ignored)
VELOCITY_YAWRATE_MASK = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW
ONBOARD_COMPONENT = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


def nwu_to_ned(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(-v[1]), float(-v[2])


class CompanionEncoder:
    """Builds the companion's messages with its own system/component ids and sequence."""

    def __init__(
        self,
        system_id: int = 1,
        component_id: int = ONBOARD_COMPONENT,
        target_system: int = 1,
        target_component: int = 1,
    ):
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.target = (target_system, target_component)

    def heartbeat(self):
        return self.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
        )

    def set_mode(self, mode: str):
        return self.mav.command_long_encode(
            *self.target,
            mavlink2.MAV_CMD_DO_SET_MODE,
            0,
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            COPTER_MODES[mode],
            0,
            0,
            0,
            0,
            0,
        )

    def set_mode_px4(self, mode: str):
        """MAV_CMD_DO_SET_MODE for PX4: param1 base mode (custom mode enabled), param2 main mode, param3 sub
        mode, as Commander.cpp reads them (not the packed HEARTBEAT custom_mode)."""
        main, sub = PX4_MODES[mode]
        return self.mav.command_long_encode(
            *self.target,
            mavlink2.MAV_CMD_DO_SET_MODE,
            0,
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            float(main),
            float(sub),
            0,
            0,
            0,
            0,
        )

    def arm(self, arm: bool = True):
        return self.mav.command_long_encode(
            *self.target, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0
        )

    def _velocity(self, time_boot_ms: int, frame: int, v_mps, yaw_rate_rps: float):
        """SET_POSITION_TARGET_LOCAL_NED with the velocity + yaw-rate type_mask in ``frame`` (3 components)."""
        vx, vy, vz = (float(c) for c in v_mps)
        return self.mav.set_position_target_local_ned_encode(
            int(time_boot_ms) & 0xFFFFFFFF,
            *self.target,
            frame,
            VELOCITY_YAWRATE_MASK,
            0,
            0,
            0,
            vx,
            vy,
            vz,
            0,
            0,
            0,
            0,
            float(yaw_rate_rps),
        )

    def velocity_world(self, time_boot_ms: int, v_world_mps: np.ndarray, yaw_rate_rps: float = 0.0):
        """Velocity setpoint in the local (world) frame, NWU in, NED on the wire."""
        return self._velocity(time_boot_ms, mavlink2.MAV_FRAME_LOCAL_NED, nwu_to_ned(v_world_mps), yaw_rate_rps)

    def velocity_local_ned(self, time_boot_ms: int, v_ned_mps, yaw_rate_rps: float = 0.0):
        """Velocity setpoint in MAV_FRAME_LOCAL_NED (north, east, down, m/s) and yaw rate (rad/s, clockwise).

        The frame every PX4 version takes without rotating by an attitude of its own (older PX4 rotates
        MAV_FRAME_BODY_NED by the full attitude, newer by the heading; BODY_OFFSET_NED is refused there).
        """
        return self._velocity(time_boot_ms, mavlink2.MAV_FRAME_LOCAL_NED, v_ned_mps, yaw_rate_rps)

    def velocity_body_ned(self, time_boot_ms: int, v_body_frd_mps, yaw_rate_rps: float = 0.0):
        """Velocity setpoint in MAV_FRAME_BODY_NED: forward, right, down (the heading frame, as PX4's receiver
        on main rotates it). Only the log of an offline PX4 dry run uses it (no ATTITUDE to rotate by): a
        vehicle gets ``velocity_local_ned``."""
        return self._velocity(time_boot_ms, mavlink2.MAV_FRAME_BODY_NED, v_body_frd_mps, yaw_rate_rps)

    def velocity_body(self, time_boot_ms: int, v_body_frd_mps: np.ndarray, yaw_rate_rps: float = 0.0):
        """Velocity setpoint in MAV_FRAME_BODY_OFFSET_NED: forward, right, down (heading frame)."""
        return self._velocity(time_boot_ms, mavlink2.MAV_FRAME_BODY_OFFSET_NED, v_body_frd_mps, yaw_rate_rps)

    # -- added for the MAVLink link (evland3d.execution.mavlink_link) ------------

    def set_mode_legacy(self, mode: str):
        """SET_MODE (deprecated message, still honoured by ArduPilot; older firmware needs it)."""
        return self.mav.set_mode_encode(self.target[0], mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES[mode])

    def message_interval(self, message_id: int, interval_us: float):
        """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: ``interval_us`` > 0, -1 = stop, 0 = default rate."""
        return self.mav.command_long_encode(
            *self.target, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id), float(interval_us), 0, 0, 0, 0, 0
        )

    def landing_target_position(
        self, time_usec: int, target_ned_m, angle_x_rad: float = 0.0, angle_y_rad: float = 0.0, distance_m: float = 0.0
    ):
        """LANDING_TARGET with position_valid = 1 in MAV_FRAME_LOCAL_NED: the target's position (3,) m in
        the autopilot's local NED frame, the only form PX4's mavlink receiver turns into a
        landing_target_pose (angles are informational here)."""
        x, y, z = (float(c) for c in target_ned_m)
        return self.mav.landing_target_encode(
            int(time_usec) & 0xFFFFFFFFFFFFFFFF,
            0,
            mavlink2.MAV_FRAME_LOCAL_NED,
            float(angle_x_rad),
            float(angle_y_rad),
            float(distance_m),
            0.0,
            0.0,
            x,
            y,
            z,
            [1.0, 0.0, 0.0, 0.0],
            mavlink2.LANDING_TARGET_TYPE_VISION_OTHER,
            1,
        )

    def landing_target(
        self,
        time_usec: int,
        angle_x_rad: float,
        angle_y_rad: float,
        distance_m: float,
        frame: int = mavlink2.MAV_FRAME_BODY_FRD,
    ):
        """LANDING_TARGET with line-of-sight angles (position_valid = 0), as ArduPilot's PLND_TYPE=1 reads it.

        angle_x_rad: towards the body right (+y_B); angle_y_rad: towards the tail (-x_B),
        i.e. a downward camera with image top at the nose; distance_m: metres along the line of
        sight, 0 = let the autopilot use its rangefinder.
        """
        return self.mav.landing_target_encode(
            int(time_usec) & 0xFFFFFFFFFFFFFFFF,
            0,
            int(frame),
            float(angle_x_rad),
            float(angle_y_rad),
            float(distance_m),
            0.0,
            0.0,
        )
