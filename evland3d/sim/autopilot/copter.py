"""The simulated ArduCopter's core: incoming commands and mode changes, the flight modes' control and the
land detector (package docstring). Setpoints and telemetry: :mod:`.setpoints`, :mod:`.telemetry`."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.geometry.frames import mavlink_yaw_from_world, world_yaw_from_mavlink, wrap_pi
from evland3d.sim.autopilot.params import (
    ARDUCOPTER_INTERVALS_S,
    ARMABLE_MODES,
    BRAKE,
    BRAKE_STOPPED_MPS,
    COMPONENT_ID,
    DATA_STREAMS,
    FALL_MPS,
    FORCE_ARM_MAGIC,
    FORCE_DISARM_MAGIC,
    GUIDED,
    LAND,
    LAND_DETECT_S,
    LOITER,
    MODE_NAMES,
    MSG_IDS,
    POS_P,
    PRECLAND_SPEED_MPS,
    PRECLAND_TIMEOUT_S,
    SPEED_DN_MPS,
    SPEED_UP_MPS,
    SPEED_XY_MPS,
    STABILIZE,
    TAKEOFF_DONE_M,
    YAW_P,
    YAW_SLEW_RPS,
    clip_norm,
    finite,
)
from evland3d.sim.autopilot.setpoints import SetpointHandling
from evland3d.sim.autopilot.telemetry import CopterTelemetry
from evland3d.sim.vehicle import Vehicle

logger = logging.getLogger(__name__)


class SimAutopilot(SetpointHandling, CopterTelemetry):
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
    simulation convenience: a real vehicle boots on the ground). ATTITUDE, LOCAL_POSITION_NED and
    DISTANCE_SENSOR are sent only once a client asks for them, as ArduCopter's (``ARDUCOPTER_INTERVALS_S``).
    """

    #: the messages' intervals (s) before any client asks (SET_MESSAGE_INTERVAL 0 returns to them)
    DEFAULT_INTERVALS_S = ARDUCOPTER_INTERVALS_S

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
        self._intervals = dict(self.DEFAULT_INTERVALS_S)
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
        elif kind == "REQUEST_DATA_STREAM":
            self._request_data_stream(msg)

    def _request_data_stream(self, msg) -> None:
        """REQUEST_DATA_STREAM (what ground stations send): start (at ``req_message_rate`` Hz) or stop a stream's
        messages (``DATA_STREAMS``); as ArduPilot's ``handle_request_data_stream``, no ACK, any other
        ``start_stop`` ignored, a rate of 0 stops."""
        names = DATA_STREAMS.get(int(msg.req_stream_id))
        if names is None or msg.start_stop not in (0, 1):
            return
        rate_hz = float(msg.req_message_rate) if msg.start_stop == 1 else 0.0
        for name in names:
            self._intervals[name] = 1.0 / rate_hz if rate_hz > 0 else math.inf
            self._next_due[name] = self._now

    def _ack(self, msg, command: int, result: int) -> None:
        self._queue.append(
            mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    # -- commands --------------------------------------------------------

    def _command(self, command: int, p: tuple, now_s: float, is_int: bool) -> int:
        R = mavlink2
        if command == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if not finite(p[0], p[1]):
                return R.MAV_RESULT_FAILED
            if p[0] == 1.0:
                return self._arm(force=p[1] == FORCE_ARM_MAGIC)
            if p[0] == 0.0:
                return self._disarm(force=p[1] == FORCE_DISARM_MAGIC)
            return R.MAV_RESULT_FAILED
        if command == R.MAV_CMD_DO_SET_MODE:
            if not finite(p[0], p[1]) or not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_FAILED
            return self._set_mode(int(p[1]))
        if command == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if command == R.MAV_CMD_REQUEST_MESSAGE:
            name = MSG_IDS.get(int(p[0])) if finite(p[0]) else None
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
            if self.mode not in ARMABLE_MODES:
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
        if self.mode != GUIDED or not self.armed or not self.land_complete or not finite(alt_m) or alt_m <= 0:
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
        if self.mode != GUIDED or not finite(angle_deg, rate_dps, direction, relative):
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
        if not finite(msg_id, interval_us):
            return mavlink2.MAV_RESULT_FAILED
        name = MSG_IDS.get(int(msg_id))
        if name is None:
            return mavlink2.MAV_RESULT_DENIED
        if interval_us < 0:
            self._intervals[name] = math.inf
        elif interval_us == 0:
            self._intervals[name] = self.DEFAULT_INTERVALS_S[name]
        else:
            self._intervals[name] = interval_us * 1e-6
        self._next_due[name] = self._now  # (re)start the stream now
        return mavlink2.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------
    # control

    def _pos_to_vel(self, target: np.ndarray, p: np.ndarray, speed_xy: float = SPEED_XY_MPS) -> np.ndarray:
        v = POS_P * (target - p)
        v[:2] = clip_norm(v[:2], speed_xy)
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
            cmd[:2] = clip_norm(POS_P * (target_xy - p[:2]), limit)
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
