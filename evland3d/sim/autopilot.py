"""A simulated ArduPilot Copter that speaks MAVLink 2 (``ardupilotmega`` dialect).

:class:`SimAutopilot` is the transport-independent core: it flies a
:class:`~evland3d.sim.vehicle.Vehicle` the way ArduCopter's flight modes do,
so the onboard module can be tested against it exactly as against a real
flight controller, in-process (``handle`` / ``step`` / ``outgoing``) or over
UDP (:class:`UdpAutopilotServer`).

Frames: the vehicle's world is NWU (x north, y west, z up); MAVLink's local
NED frame (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED) is
``(x, -y, -z)`` of it with the same origin (the EKF origin), and MAVLink yaw
(clockwise from north) is minus the vehicle's world yaw. See
:mod:`evland3d.sim.vehicle`.

What is simulated, following ArduCopter 4.x (GCS_MAVLink_Copter.cpp,
mode_guided.cpp, mode_land.cpp, AC_PrecLand):

- Modes (custom_mode numbers as ArduCopter): STABILIZE 0, ALT_HOLD 2,
  GUIDED 4, LOITER 5, LAND 9, BRAKE 17; others are refused (ACK FAILED).
  Mode change via SET_MODE (COMMAND_ACK with command = 11, as ArduPilot
  sends) or COMMAND_LONG/COMMAND_INT MAV_CMD_DO_SET_MODE; the base mode must
  have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED. Changing mode is allowed disarmed.
- Arming: MAV_CMD_COMPONENT_ARM_DISARM. Arming is refused (FAILED, with a
  STATUSTEXT) unless landed and in STABILIZE/ALT_HOLD/GUIDED/LOITER
  (param2 = 2989 forces it). Disarming is refused in the air unless
  param2 = 21196 (force). Armed on the ground without taking off, the
  vehicle disarms itself after ``disarm_delay_s`` (DISARM_DELAY, 10 s).
- GUIDED: MAV_CMD_NAV_TAKEOFF (armed, landed) climbs to param7 metres above
  home (the arming position) at ``takeoff_speed_mps`` and then holds.
  SET_POSITION_TARGET_LOCAL_NED is honoured in GUIDED only, with ArduPilot's
  type_mask logic: position-only, velocity(+accel ignored), position+velocity
  masks; yaw (bit 10 clear) and yaw rate (bit 11 clear) optional. Frames
  MAV_FRAME_LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED; in the
  body frames velocities (and position offsets) are rotated by the current
  yaw only (vx forward, vy right, vz down), and a yaw target is relative.
  As in ArduPilot, invalid input (unsupported frame, force bit with
  acceleration, all of pos/vel/acc ignored, a non-finite used field) makes
  GUIDED "stop": velocity target zero. Acceleration-only targets (which
  ArduPilot supports) are not simulated: they also stop the vehicle, with a
  warning in the log. GUID_TIMEOUT: ``guid_timeout_s`` after the last
  velocity (or position+velocity) setpoint, the velocity target becomes zero
  and a yaw rate stops. Setpoints do not lift a landed vehicle (ArduPilot
  needs NAV_TAKEOFF). MAV_CMD_CONDITION_YAW turns to a heading.
- LAND: descends at ``land_speed_mps`` holding the horizontal position it had
  on entry; touchdown is detected after 1 s on the ground (land detector) and
  the vehicle disarms. LANDING_TARGET (precision landing, PLND_TYPE=1
  MAVLink) is used in LAND only: frame MAV_FRAME_BODY_FRD (attitude-rotated)
  or MAV_FRAME_LOCAL_FRD (yaw-rotated) with angle_x/angle_y (ArduPilot's
  line of sight (-tan(angle_y), tan(angle_x), 1): angle_x to the right,
  angle_y towards the tail, i.e. a camera with image top at the nose) and
  ``distance`` (or the rangefinder when distance is 0), or x/y/z when
  position_valid = 1 (distance must be > 0). The vehicle steers horizontally
  towards the target at up to 0.5 m/s while it descends; without a
  measurement for 1 s it holds where it is.
- BRAKE: stops, then holds position. LOITER: holds position. STABILIZE and
  ALT_HOLD: no pilot is simulated, sticks are taken as centred (zero
  velocity).
- Routing: messages with a target_system other than ``system_id`` (0 is
  broadcast and accepted, as ArduPilot does) or a target_component other
  than 0/1 are ignored; any sender system id may command the vehicle.
- Telemetry (``outgoing``): HEARTBEAT 1 Hz, EXTENDED_SYS_STATE 1 Hz,
  ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR 10 Hz (rates changeable
  with MAV_CMD_SET_MESSAGE_INTERVAL, one-shot with MAV_CMD_REQUEST_MESSAGE),
  plus COMMAND_ACKs and STATUSTEXTs.

MAVLink 2: this module never goes through ``pymavlink.mavutil`` (whose
v1/v2 choice depends on the ``MAVLINK20`` environment variable at import
time); it uses ``pymavlink.dialects.v20.ardupilotmega`` directly, which
packs MAVLink 2 frames and parses both v1 and v2.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.mavlink_messages import COPTER_MODES
from evland3d.geometry.frames import (
    mavlink_yaw_from_world,
    ned_from_world,
    rotation_world_body,
    world_from_ned,
    world_yaw_from_mavlink,
    wrap_pi,
)
from evland3d.sim.vehicle import Vehicle

logger = logging.getLogger(__name__)

mav = mavlink2  # the dialect module, for callers building messages

COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1

STABILIZE = COPTER_MODES["STABILIZE"]  # 0
ALT_HOLD = COPTER_MODES["ALT_HOLD"]  # 2
GUIDED = COPTER_MODES["GUIDED"]  # 4
LOITER = COPTER_MODES["LOITER"]  # 5
LAND = COPTER_MODES["LAND"]  # 9
BRAKE = COPTER_MODES["BRAKE"]  # 17
MODE_NAMES = {number: name for name, number in COPTER_MODES.items()}
"""custom_mode number -> name of every simulated mode (the inverse of COPTER_MODES)."""
_ARMABLE_MODES = (STABILIZE, ALT_HOLD, GUIDED, LOITER)
_GUIDED_FLAG_MODES = (GUIDED, LOITER, BRAKE)  # modes ArduCopter reports with MAV_MODE_FLAG_GUIDED_ENABLED

FORCE_ARM_MAGIC = 2989.0
FORCE_DISARM_MAGIC = 21196.0

# type_mask bits (POSITION_TARGET_TYPEMASK)
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_ACC_IGNORE = 0b111 << 6
_FORCE_SET = 1 << 9
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11

# ArduCopter defaults (converted to SI)
POS_P = 1.0  # PSC_POSXY_P / PSC_POSZ_P, 1/s
SPEED_XY_MPS = 10.0  # WPNAV_SPEED
SPEED_UP_MPS = 2.5  # WPNAV_SPEED_UP
SPEED_DN_MPS = 1.5  # WPNAV_SPEED_DN
YAW_SLEW_RPS = math.radians(60.0)  # ATC_SLEW_YAW
YAW_P = 2.0  # heading -> yaw-rate gain, 1/s
PRECLAND_SPEED_MPS = 0.5  # lateral speed limit while steering to a landing target
PRECLAND_TIMEOUT_S = 1.0  # a LANDING_TARGET older than this is lost (AC_PrecLand_Companion)
LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC
TAKEOFF_DONE_M = 0.1  # takeoff complete within this of the target altitude
BRAKE_STOPPED_MPS = 0.1
FALL_MPS = 20.0  # a vehicle disarmed in the air "falls" (accel-limited descent)

_DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 0.1,
    "LOCAL_POSITION_NED": 0.1,
    "DISTANCE_SENSOR": 0.1,
}
_MSG_IDS = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT",
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: "DISTANCE_SENSOR",
}


def _finite(*values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


class SimAutopilot:
    """Simulated ArduCopter flight controller around a :class:`Vehicle`.

    vehicle:         the vehicle it flies (world NWU).
    range_fn:        ``f(position_world (3,)) -> metres or None`` for the
                     downward rangefinder (DISTANCE_SENSOR); default: the
                     height above ``vehicle.ground_height`` divided by
                     cos(roll) cos(pitch) (flat ground under the vehicle).
    system_id:       MAVLink system id of the vehicle (component 1).
    guid_timeout_s:  GUID_TIMEOUT.
    land_speed_mps:  LAND_SPEED.
    takeoff_speed_mps, disarm_delay_s (0 = never), rangefinder_min_m,
    rangefinder_max_m: further parameters.

    Not thread-safe: one thread calls ``handle`` / ``step`` / ``outgoing``.
    Times ``now_s`` are seconds on any monotonic clock (simulated time in
    the step-driven tests); ``time_boot_ms`` counts from the first call.
    A vehicle that starts in the air starts armed in GUIDED, holding (a
    simulation convenience: a real vehicle boots on the ground).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        range_fn: Callable[[np.ndarray], float | None] | None = None,
        system_id: int = 1,
        guid_timeout_s: float = 3.0,
        land_speed_mps: float = 0.5,
        *,
        takeoff_speed_mps: float = 1.0,
        disarm_delay_s: float = 10.0,
        rangefinder_min_m: float = 0.2,
        rangefinder_max_m: float = 40.0,
    ):
        self.vehicle = vehicle
        self.range_fn = range_fn
        self.system_id = int(system_id)
        self.component_id = COMPONENT_ID
        self.guid_timeout_s = float(guid_timeout_s)
        self.land_speed_mps = float(land_speed_mps)
        self.takeoff_speed_mps = float(takeoff_speed_mps)
        self.disarm_delay_s = float(disarm_delay_s)
        self.rangefinder_min_m = float(rangefinder_min_m)
        self.rangefinder_max_m = float(rangefinder_max_m)

        self.mode = STABILIZE
        self.armed = False
        self.home_world = vehicle.position_world
        self.land_complete = vehicle.landed
        self._landed_since: float | None = None  # when the vehicle last touched down (sim time)
        self._armed_idle_since: float | None = None
        self._t0: float | None = None
        self._now = 0.0
        self._queue: list = []
        self._intervals = dict(_DEFAULT_INTERVALS_S)
        self._next_due: dict[str, float] = {}
        self._one_shot: set[str] = set()
        self._statustext_once: set[str] = set()
        self.last_gcs_heartbeat_s: float | None = None
        self.gcs_system_id: int | None = None

        # guided state
        self._guided_sub = "vel"  # "takeoff" | "pos" | "vel" | "posvel"
        self._vel_target = np.zeros(3)  # world
        self._pos_target = vehicle.position_world
        self._last_setpoint_s = -math.inf
        self._takeoff_target = vehicle.position_world
        self._yaw_mode = "hold"  # "hold" | "rate" | "angle"
        self._yaw_rate_target = 0.0  # world (CCW) rad/s
        self._yaw_target = vehicle.yaw_rad
        self._yaw_slew = YAW_SLEW_RPS
        # other modes
        self._hold_pos = vehicle.position_world
        self._brake_latched = False
        self._precland_target_xy: np.ndarray | None = None
        self._precland_last_s = -math.inf
        self._precland_lost_handled = True

        if not vehicle.landed:
            self.armed = True
            self.mode = GUIDED
            self._enter_mode(GUIDED)

    # ------------------------------------------------------------------
    # clock helpers

    def _touch(self, now_s: float) -> None:
        if self._t0 is None:
            self._t0 = float(now_s)
        self._now = float(now_s)

    def _boot_ms(self, now_s: float) -> int:
        return int(max(0.0, now_s - (self._t0 or 0.0)) * 1000.0) & 0xFFFFFFFF

    def _text(self, severity: int, text: str, once_key: str | None = None) -> None:
        if once_key is not None:
            if once_key in self._statustext_once:
                return
            self._statustext_once.add(once_key)
        logger.info("autopilot: %s", text)
        self._queue.append(mavlink2.MAVLink_statustext_message(severity, text[:50].encode()))

    # ------------------------------------------------------------------
    # incoming

    def _addressed_to_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.system_id):
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.component_id):
            return False
        return True

    def handle(self, msg, now_s: float) -> None:
        """Handle one decoded pymavlink message received at ``now_s``."""
        self._touch(now_s)
        kind = msg.get_type()
        if kind == "BAD_DATA" or not self._addressed_to_me(msg):
            return
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.system_id:
                self.last_gcs_heartbeat_s = now_s
                self.gcs_system_id = msg.get_srcSystem()
        elif kind == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            result = self._command(msg.command, params, now_s, is_int=False)
            self._ack(msg, msg.command, result)
        elif kind == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            result = self._command(msg.command, params, now_s, is_int=True)
            self._ack(msg, msg.command, result)
        elif kind == "SET_MODE":
            if not msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink2.MAV_RESULT_FAILED
            else:
                result = self._set_mode(int(msg.custom_mode))
            self._ack(msg, mavlink2.MAVLINK_MSG_ID_SET_MODE, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._set_position_target(msg, now_s)
        elif kind == "LANDING_TARGET":
            self._landing_target(msg, now_s)

    def _ack(self, msg, command: int, result: int) -> None:
        self._queue.append(
            mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    # -- commands --------------------------------------------------------

    def _command(self, command: int, p: tuple, now_s: float, is_int: bool) -> int:
        R = mavlink2
        if command == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if not _finite(p[0], p[1]):
                return R.MAV_RESULT_FAILED
            if p[0] == 1.0:
                return self._arm(force=p[1] == FORCE_ARM_MAGIC)
            if p[0] == 0.0:
                return self._disarm(force=p[1] == FORCE_DISARM_MAGIC)
            return R.MAV_RESULT_FAILED
        if command == R.MAV_CMD_DO_SET_MODE:
            if not _finite(p[0], p[1]) or not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_FAILED
            return self._set_mode(int(p[1]))
        if command == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if command == R.MAV_CMD_REQUEST_MESSAGE:
            name = _MSG_IDS.get(int(p[0])) if _finite(p[0]) else None
            if name is None:
                return R.MAV_RESULT_DENIED
            self._one_shot.add(name)  # sent with the next outgoing()
            return R.MAV_RESULT_ACCEPTED
        if is_int:
            return R.MAV_RESULT_UNSUPPORTED
        if command == R.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], now_s)
        if command == R.MAV_CMD_CONDITION_YAW:
            return self._condition_yaw(p)
        return R.MAV_RESULT_UNSUPPORTED

    def _arm(self, force: bool) -> int:
        if self.armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        if not force:
            if self.mode not in _ARMABLE_MODES:
                self._text(mavlink2.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return mavlink2.MAV_RESULT_FAILED
            if not self.vehicle.landed:
                self._text(mavlink2.MAV_SEVERITY_CRITICAL, "Arm: Vehicle not landed")
                return mavlink2.MAV_RESULT_FAILED
        self.armed = True
        self.home_world = self.vehicle.position_world
        self._armed_idle_since = self._now
        self._enter_mode(self.mode)
        self._text(mavlink2.MAV_SEVERITY_INFO, "Arming motors")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _disarm(self, force: bool) -> int:
        if not self.armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        if not self.land_complete and not force:
            self._text(mavlink2.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
            return mavlink2.MAV_RESULT_FAILED
        self._do_disarm("Disarming motors")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _do_disarm(self, why: str) -> None:
        self.armed = False
        self._armed_idle_since = None
        self._text(mavlink2.MAV_SEVERITY_INFO, why)

    def _set_mode(self, mode: int) -> int:
        if mode not in MODE_NAMES:
            self._text(mavlink2.MAV_SEVERITY_WARNING, f"Flight mode {mode} not simulated")
            return mavlink2.MAV_RESULT_FAILED
        if mode != self.mode:
            self.mode = mode
            self._enter_mode(mode)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode: int) -> None:
        p = self.vehicle.position_world
        self._hold_pos = p
        if mode == GUIDED:
            self._guided_init()
        elif mode == LAND:
            self._precland_target_xy = None
            self._precland_last_s = -math.inf
            self._precland_lost_handled = True
        elif mode == BRAKE:
            self._brake_latched = False
        self._yaw_mode = "hold"

    def _guided_init(self) -> None:
        """ArduPilot ModeGuided::init: velocity control with a zero target (stop)."""
        self._guided_sub = "vel"
        self._vel_target = np.zeros(3)
        self._last_setpoint_s = -math.inf
        self._yaw_mode = "hold"

    def _takeoff(self, alt_m: float, now_s: float) -> int:
        if self.mode != GUIDED or not self.armed or not self.land_complete or not _finite(alt_m) or alt_m <= 0:
            return mavlink2.MAV_RESULT_FAILED
        target = self.vehicle.position_world
        target[2] = self.home_world[2] + float(alt_m)
        if target[2] <= self.vehicle.position_world[2]:
            return mavlink2.MAV_RESULT_FAILED
        self._takeoff_target = target
        self._guided_sub = "takeoff"
        self._yaw_mode = "hold"
        self._text(mavlink2.MAV_SEVERITY_INFO, f"Takeoff to {alt_m:.1f} m")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _condition_yaw(self, p: tuple) -> int:
        angle_deg, rate_dps, direction, relative = p[0], p[1], p[2], p[3]
        if self.mode != GUIDED or not _finite(angle_deg, rate_dps, direction, relative):
            return mavlink2.MAV_RESULT_FAILED
        angle = math.radians(angle_deg)
        if relative:
            # direction -1 = counter-clockwise (seen from above), else clockwise, in NED heading terms
            sign = -1.0 if direction < 0 else 1.0
            target_ned = mavlink_yaw_from_world(self.vehicle.yaw_rad) + sign * angle
        else:
            target_ned = angle
        self._yaw_mode = "angle"
        self._yaw_target = world_yaw_from_mavlink(target_ned)
        self._yaw_slew = math.radians(rate_dps) if rate_dps > 0 else YAW_SLEW_RPS
        return mavlink2.MAV_RESULT_ACCEPTED

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        if not _finite(msg_id, interval_us):
            return mavlink2.MAV_RESULT_FAILED
        name = _MSG_IDS.get(int(msg_id))
        if name is None:
            return mavlink2.MAV_RESULT_DENIED
        if interval_us < 0:
            self._intervals[name] = math.inf
        elif interval_us == 0:
            self._intervals[name] = _DEFAULT_INTERVALS_S[name]
        else:
            self._intervals[name] = interval_us * 1e-6
        self._next_due[name] = self._now  # (re)start the stream now
        return mavlink2.MAV_RESULT_ACCEPTED

    # -- setpoints -------------------------------------------------------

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
        pos_ignore = bool(mask & _POS_IGNORE)
        vel_ignore = bool(mask & _VEL_IGNORE)
        acc_ignore = bool(mask & _ACC_IGNORE)
        yaw_ignore = bool(mask & _YAW_IGNORE)
        yaw_rate_ignore = bool(mask & _YAW_RATE_IGNORE)
        if mask & _FORCE_SET and not acc_ignore:
            self._reject_setpoint("force setpoints are not supported")
            return
        used = []
        if not pos_ignore:
            used += [msg.x, msg.y, msg.z]
        if not vel_ignore:
            used += [msg.vx, msg.vy, msg.vz]
        if not yaw_ignore:
            used.append(msg.yaw)
        if not yaw_rate_ignore:
            used.append(msg.yaw_rate)
        if not _finite(*used):
            self._reject_setpoint("non-finite setpoint")
            return
        # ArduPilot's dispatch (GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned)
        if not pos_ignore and not vel_ignore:
            sub = "posvel"
        elif pos_ignore and not vel_ignore:
            sub = "vel"
        elif pos_ignore and vel_ignore and not acc_ignore:
            self._reject_setpoint("acceleration-only setpoints are not simulated")
            return
        elif not pos_ignore and vel_ignore and acc_ignore:
            sub = "pos"
        else:
            self._reject_setpoint(f"type_mask 0x{mask:x} has no valid position/velocity combination")
            return

        pos_world = None
        if not pos_ignore:
            n, e, d = float(msg.x), float(msg.y), float(msg.z)
            if body:
                n, e = self._body_yaw_rotate(n, e)
            offset = frame != R.MAV_FRAME_LOCAL_NED
            pos_world = world_from_ned([n, e, d])
            if offset:
                pos_world = pos_world + self.vehicle.position_world
        vel_world = np.zeros(3)
        if not vel_ignore:
            n, e, d = float(msg.vx), float(msg.vy), float(msg.vz)
            if body:
                n, e = self._body_yaw_rotate(n, e)
            vel_world = world_from_ned([n, e, d])

        self._guided_sub = sub
        if pos_world is not None:
            self._pos_target = pos_world
        self._vel_target = vel_world
        self._last_setpoint_s = now_s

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
            if not _finite(msg.x, msg.y, msg.z, msg.distance) or msg.distance <= 0:
                return
            rel_frd = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            los_frd = None
        else:
            if not _finite(msg.angle_x, msg.angle_y, msg.distance):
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
    # control

    def _pos_to_vel(self, target: np.ndarray, p: np.ndarray, speed_xy: float = SPEED_XY_MPS) -> np.ndarray:
        v = POS_P * (target - p)
        v[:2] = _clip_norm(v[:2], speed_xy)
        v[2] = min(max(v[2], -SPEED_DN_MPS), SPEED_UP_MPS)
        return v

    def _yaw_rate_cmd(self) -> float:
        if self._yaw_mode == "rate":
            return self._yaw_rate_target
        if self._yaw_mode == "angle":
            err = wrap_pi(self._yaw_target - self.vehicle.yaw_rad)
            return max(-self._yaw_slew, min(self._yaw_slew, YAW_P * err))
        return 0.0

    def _control(self, dt: float, now_s: float) -> tuple[np.ndarray, float]:
        v = self.vehicle
        p = v.position_world
        if not self.armed:
            if v.landed:
                return np.zeros(3), 0.0
            return np.array([0.0, 0.0, -FALL_MPS]), 0.0
        if self.land_complete and not (self.mode == GUIDED and self._guided_sub == "takeoff"):
            return np.zeros(3), 0.0  # ground idle (make_safe_ground_handling)

        if self.mode == GUIDED:
            sub = self._guided_sub
            if sub in ("vel", "posvel") and now_s - self._last_setpoint_s > self.guid_timeout_s:
                self._vel_target = np.zeros(3)
                if self._yaw_mode == "rate":
                    self._yaw_mode = "hold"
            if sub == "takeoff":
                t = self._takeoff_target
                cmd = self._pos_to_vel(t, p)
                cmd[2] = min(max(POS_P * (t[2] - p[2]), 0.2), self.takeoff_speed_mps)
                return cmd, self._yaw_rate_cmd()
            if sub == "pos":
                return self._pos_to_vel(self._pos_target, p), self._yaw_rate_cmd()
            if sub == "posvel":
                self._pos_target = self._pos_target + self._vel_target * dt  # the target moves on
                return self._vel_target + self._pos_to_vel(self._pos_target, p), self._yaw_rate_cmd()
            return self._vel_target.copy(), self._yaw_rate_cmd()

        if self.mode == LOITER:
            return self._pos_to_vel(self._hold_pos, p), 0.0
        if self.mode == BRAKE:
            if not self._brake_latched:
                if float(np.hypot(*v.velocity_world[:2])) < BRAKE_STOPPED_MPS:
                    self._brake_latched = True
                    self._hold_pos = p
                else:
                    return np.zeros(3), 0.0
            return self._pos_to_vel(self._hold_pos, p), 0.0
        if self.mode == LAND:
            fresh = now_s - self._precland_last_s <= PRECLAND_TIMEOUT_S
            if self._precland_target_xy is not None and fresh:
                target_xy = self._precland_target_xy
            else:
                if not self._precland_lost_handled:
                    self._hold_pos = p  # target lost: stop where we are
                    self._precland_lost_handled = True
                target_xy = self._hold_pos[:2]
            cmd = np.zeros(3)
            limit = PRECLAND_SPEED_MPS if fresh and self._precland_target_xy is not None else SPEED_XY_MPS
            cmd[:2] = _clip_norm(POS_P * (target_xy - p[:2]), limit)
            cmd[2] = -self.land_speed_mps
            return cmd, 0.0
        # STABILIZE / ALT_HOLD without a pilot: sticks centred
        return np.zeros(3), 0.0

    def step(self, dt: float, now_s: float) -> None:
        """Advance the vehicle by ``dt`` seconds under the current mode; ``now_s`` is the time after the step."""
        self._touch(now_s)
        cmd, yaw_rate = self._control(dt, now_s)
        was_landed = self.vehicle.landed
        self.vehicle.step(dt, cmd, yaw_rate)
        v = self.vehicle

        # land detector
        if v.landed:
            if not was_landed or self._landed_since is None:
                self._landed_since = now_s
            if not self.land_complete and now_s - self._landed_since >= LAND_DETECT_S - 1e-9:
                self.land_complete = True
                if self.armed:
                    self._armed_idle_since = now_s
                    self._text(mavlink2.MAV_SEVERITY_INFO, "Landed")
        else:
            self._landed_since = None
            if self.land_complete:
                self.land_complete = False
                self._armed_idle_since = None

        # takeoff completion
        if self.mode == GUIDED and self._guided_sub == "takeoff" and not v.landed:
            if abs(self._takeoff_target[2] - v.position_world[2]) <= TAKEOFF_DONE_M:
                self._guided_sub = "pos"
                self._pos_target = self._takeoff_target.copy()

        # disarm on the ground
        if self.armed and self.land_complete:
            if self.mode == LAND:
                self._do_disarm("Disarming motors (landed)")
            elif self.disarm_delay_s > 0 and not (self.mode == GUIDED and self._guided_sub == "takeoff"):
                if self._armed_idle_since is None:
                    self._armed_idle_since = now_s
                elif now_s - self._armed_idle_since >= self.disarm_delay_s:
                    self._do_disarm("Auto disarmed")

    # ------------------------------------------------------------------
    # outgoing

    def _range_m(self) -> float | None:
        v = self.vehicle
        if self.range_fn is not None:
            r = self.range_fn(v.position_world)
        else:
            s = v.state
            c = math.cos(s.roll_rad) * math.cos(s.pitch_rad)
            r = v.height_above_ground() / max(c, 0.1)
        if r is None or not math.isfinite(r):
            return None
        return float(r)

    @property
    def landed_state(self) -> int:
        if self.land_complete:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.mode == LAND:
            return mavlink2.MAV_LANDED_STATE_LANDING
        if self.mode == GUIDED and self._guided_sub == "takeoff":
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    @property
    def base_mode(self) -> int:
        f = (
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.mode in _GUIDED_FLAG_MODES:
            f |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            f |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return f

    def _build(self, name: str, now_s: float):
        R = mavlink2
        v = self.vehicle
        t_ms = self._boot_ms(now_s)
        if name == "HEARTBEAT":
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            return R.MAVLink_heartbeat_message(
                R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_ARDUPILOTMEGA, self.base_mode, self.mode, status, 3
            )
        if name == "EXTENDED_SYS_STATE":
            return R.MAVLink_extended_sys_state_message(R.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if name == "ATTITUDE":
            s = v.state
            p, q, r = v.body_rates_rps
            return R.MAVLink_attitude_message(
                t_ms, s.roll_rad, s.pitch_rad, mavlink_yaw_from_world(s.yaw_rad), float(p), float(q), float(r)
            )
        if name == "LOCAL_POSITION_NED":
            pos = ned_from_world(v.position_world)
            vel = ned_from_world(v.velocity_world)
            return R.MAVLink_local_position_ned_message(t_ms, *map(float, pos), *map(float, vel))
        if name == "DISTANCE_SENSOR":
            rng = self._range_m()
            min_cm = int(round(self.rangefinder_min_m * 100))
            max_cm = int(round(self.rangefinder_max_m * 100))
            if rng is None or rng < self.rangefinder_min_m or rng > self.rangefinder_max_m:
                cur_cm, quality = min(max_cm + 1, 65535), 1  # out of range: "invalid signal"
            else:
                cur_cm, quality = int(round(rng * 100)), 100
            return R.MAVLink_distance_sensor_message(
                t_ms,
                min_cm,
                max_cm,
                min(cur_cm, 65535),
                R.MAV_DISTANCE_SENSOR_LASER,
                0,
                R.MAV_SENSOR_ROTATION_PITCH_270,
                0,
                signal_quality=quality,
            )
        raise KeyError(name)  # pragma: no cover

    def outgoing(self, now_s: float) -> list:
        """Messages due at ``now_s`` (pymavlink ``MAVLink_message`` objects, not yet packed):
        queued COMMAND_ACK / STATUSTEXT first, then the periodic telemetry."""
        self._touch(now_s)
        out, self._queue = self._queue, []
        for name, interval in self._intervals.items():
            due = self._next_due.get(name, -math.inf)
            one_shot = name in self._one_shot
            if now_s + 1e-9 >= due and math.isfinite(interval):
                out.append(self._build(name, now_s))
                nxt = (due if math.isfinite(due) else now_s) + interval
                self._next_due[name] = nxt if nxt > now_s else now_s + interval
            elif one_shot:
                out.append(self._build(name, now_s))
        self._one_shot.clear()
        return out


SIM_AUTOPILOTS = ("ardupilot", "px4")


def make_sim_autopilot(kind: str, vehicle: Vehicle, **kwargs) -> SimAutopilot:
    """The simulated autopilot of ``kind`` (``execution.autopilot``): "ardupilot" -> :class:`SimAutopilot`
    (ArduCopter), "px4" -> :class:`evland3d.sim.px4.SimPX4`; "auto" means ardupilot here (a simulator
    has to be one of them). ``kwargs`` go to the constructor (``range_fn``, ``system_id``,
    ``land_speed_mps``, ...; ArduCopter-only ``guid_timeout_s``, PX4-only ``initial_mode``,
    ``com_of_loss_t_s``, ``offboard_loss_action``, ``pld_*``). Both serve the same
    ``handle`` / ``step`` / ``outgoing`` interface, so :class:`UdpAutopilotServer` serves either."""
    if kind in ("ardupilot", "auto"):
        return SimAutopilot(vehicle, **kwargs)
    if kind == "px4":
        from evland3d.sim.px4 import SimPX4

        return SimPX4(vehicle, **kwargs)
    raise ValueError(f"unknown simulated autopilot {kind!r} (one of {', '.join(SIM_AUTOPILOTS)})")


# ---------------------------------------------------------------------------
# UDP transport


class _Sink:
    """File-like object for pymavlink's MAVLink encoder: collects the packed bytes."""

    def __init__(self):
        self.chunks: list[bytes] = []

    def write(self, data) -> None:
        self.chunks.append(bytes(data))


class UdpAutopilotServer:
    """Serves a :class:`SimAutopilot` over UDP, on the loopback interface unless told otherwise.

    Like ArduPilot SITL's ``udpin`` ports: it waits for a client to send
    first and replies (telemetry and ACKs) to the address of the last valid
    MAVLink packet. ``port`` is the bound port (``port=0`` picks a free one).
    ``extra_ports`` opens more ports (e.g. a GCS port beside the companion's),
    each with its own client; every client gets all the telemetry and ACKs
    (an ACK names its target, other clients ignore it). :meth:`send_to`
    gives a port a fixed peer (``udpout`` towards a listening GCS).
    Garbage, truncated, bad-CRC and foreign-dialect packets are counted in
    ``bad_packets`` and skipped. ``poll`` does I/O only; ``run_realtime`` /
    ``start`` also step the autopilot on the wall clock. While the
    background thread runs, do not call ``poll`` / ``step`` yourself.
    ``allow_non_loopback`` permits binding to a given interface address
    (never the wildcard).
    """

    def __init__(
        self,
        autopilot: SimAutopilot,
        bind: str = "127.0.0.1",
        port: int = 0,
        *,
        extra_ports: tuple[int, ...] = (),
        allow_non_loopback: bool = False,
    ):
        try:
            addr = ipaddress.ip_address(bind)
            ok = addr.is_loopback or (allow_non_loopback and not addr.is_unspecified)
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(
                f"UdpAutopilotServer binds to a loopback address only, got {bind!r}"
                if not allow_non_loopback
                else f"UdpAutopilotServer needs one interface address (not the wildcard), got {bind!r}"
            )
        self.autopilot = autopilot
        self._socks: list[socket.socket] = []
        try:
            for p in (port, *extra_ports):
                sock = socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_DGRAM)
                self._socks.append(sock)
                sock.bind((bind, int(p)))
                sock.setblocking(False)
        except OSError:
            for sock in self._socks:
                sock.close()
            raise
        self._sock = self._socks[0]
        self.bind = bind
        self.ports: list[int] = [sk.getsockname()[1] for sk in self._socks]
        self.port: int = self.ports[0]
        self._peers: list[tuple | None] = [None] * len(self._socks)
        self._sink = _Sink()
        self._encoder = mavlink2.MAVLink(self._sink, srcSystem=autopilot.system_id, srcComponent=autopilot.component_id)
        self.packets_received = 0
        self.bad_packets = 0
        self.packets_sent = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._clock_offset = 0.0

    @property
    def peer(self) -> tuple | None:
        """The client of the first port (the address of its last valid packet), None before one."""
        return self._peers[0]

    @property
    def peers(self) -> list[tuple | None]:
        return list(self._peers)

    def send_to(self, index: int, addr: tuple) -> None:
        """Send port ``index``'s telemetry to ``addr`` from now on (until a packet comes from elsewhere)."""
        self._peers[index] = addr

    # -- I/O ---------------------------------------------------------------

    def _parse(self, data: bytes) -> list:
        """Decode one datagram with a fresh parser, so that junk cannot leak into the next one."""
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        try:
            return parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - malformed input must never kill the server
            return [mavlink2.MAVLink_bad_data(bytearray(data), "unparseable")]

    def poll(self, now_s: float) -> int:
        """Read every pending datagram, handle its messages, send what is due. Returns messages handled."""
        handled = 0
        for i, sock in enumerate(self._socks):
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP port unreachable reported on Windows
                    break
                for msg in self._parse(data):
                    if msg.get_type() == "BAD_DATA":
                        self.bad_packets += 1
                        continue
                    self.packets_received += 1
                    self._peers[i] = addr
                    try:
                        self.autopilot.handle(msg, now_s)
                        handled += 1
                    except Exception:  # noqa: BLE001
                        logger.exception("autopilot: error handling %s", msg.get_type())
        if any(p is not None for p in self._peers):  # until a client speaks, telemetry stays due
            for msg in self.autopilot.outgoing(now_s):
                self.send(msg)
        return handled

    def send(self, msg) -> None:
        if all(p is None for p in self._peers):
            return
        self._encoder.send(msg)
        data = b"".join(self._sink.chunks)
        self._sink.chunks.clear()
        for sock, peer in zip(self._socks, self._peers):
            if peer is None:
                continue
            try:
                sock.sendto(data, peer)
                self.packets_sent += 1
            except OSError as exc:
                logger.debug("autopilot: send failed: %s", exc)

    # -- loops ---------------------------------------------------------------

    def run_realtime(self, duration_s: float | None, step_hz: float = 50.0) -> None:
        """Step the autopilot at ``step_hz`` on the wall clock and poll, for ``duration_s`` (None = until stop())."""
        if step_hz <= 0:
            raise ValueError("step_hz must be > 0")
        period = 1.0 / step_hz
        wall0 = time.monotonic()
        sim0 = self._clock_offset
        last = 0.0
        next_tick = wall0
        while not self._stop.is_set():
            elapsed = time.monotonic() - wall0
            if duration_s is not None and elapsed >= duration_s:
                break
            dt = min(max(elapsed - last, 1e-4), 0.1)
            last = elapsed
            now = sim0 + elapsed
            self.autopilot.step(dt, now)
            self.poll(now)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_tick = time.monotonic()
        self._clock_offset = sim0 + (time.monotonic() - wall0)

    def start(self, step_hz: float = 50.0, duration_s: float | None = None) -> UdpAutopilotServer:
        """Run :meth:`run_realtime` in a daemon thread."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run_realtime, args=(duration_s, step_hz), name="evland3d-sim-autopilot", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for sock in self._socks:
            sock.close()

    def __enter__(self) -> UdpAutopilotServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
