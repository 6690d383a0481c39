"""A simulated PX4 multicopter: the simulated vehicle and MAVLink core of :mod:`evland3d.sim.autopilot`
with PX4's dialect instead of ArduCopter's.

:class:`SimPX4` subclasses :class:`~evland3d.sim.autopilot.SimAutopilot` (same vehicle, control loops,
telemetry streams, land detector, ``handle`` / ``step`` / ``outgoing`` interface, so
``UdpAutopilotServer`` serves it unchanged) and replaces what PX4 does differently. Every behaviour
is taken from PX4-Autopilot's source; docs/execution.md has the table (behaviour, source file, how
this simulator matches or differs, test).

- HEARTBEAT: autopilot MAV_AUTOPILOT_PX4, custom_mode = main_mode << 16 | sub_mode << 24
  (px4_custom_mode.h), base_mode with CUSTOM_MODE_ENABLED, SAFETY_ARMED and the guided/auto flags.
- Modes: MAV_CMD_DO_SET_MODE param2 = main mode, param3 = sub mode (Commander.cpp), SET_MODE with the
  packed custom_mode. Simulated: OFFBOARD, AUTO.LAND, AUTO.PRECLAND, AUTO.LOITER; POSCTL, ALTCTL,
  MANUAL and STABILIZED hold position (no pilot: centred sticks). A denied change answers
  TEMPORARILY_REJECTED; an unknown main mode is ACCEPTED and changes nothing (as Commander.cpp).
- OFFBOARD: entry is refused unless an offboard signal (a valid SET_POSITION_TARGET_LOCAL_NED, in
  any mode) arrived within ``com_of_loss_t_s`` (COM_OF_LOSS_T, offboardCheck.cpp); in OFFBOARD, a
  signal older than that triggers the offboard-loss failsafe ``offboard_loss_action``
  (COM_OBL_RC_ACT: "position" = POSCTL, the default, "hold" = AUTO.LOITER, "land" = AUTO.LAND). Setpoints
  are used only in OFFBOARD (mavlink_receiver.cpp); frames MAV_FRAME_LOCAL_NED and MAV_FRAME_BODY_NED
  (velocity rotated by the heading, position ignored: PX4 main's offboard docs), others are dropped with a STATUSTEXT
  ("coordinate frame N unsupported"), as are force setpoints. No GUID_TIMEOUT: PX4 holds the last
  setpoint while the stream lives.
- AUTO.LAND descends at ``land_speed_mps`` (MPC_LAND_SPEED) holding position; LANDING_TARGET is not
  used there. AUTO.PRECLAND uses LANDING_TARGET with position_valid = 1 in MAV_FRAME_LOCAL_NED (the
  only form PX4's receiver turns into a landing_target_pose): horizontal approach at the current
  height until within ``pld_hacc_rad_m`` (PLD_HACC_RAD), then descent over the target; a target older
  than ``pld_btout_s`` (PLD_BTOUT) is lost.
- Arming: MAV_CMD_COMPONENT_ARM_DISARM, param2 = 21196 forces arming and disarming; denied = TEMPORARILY_REJECTED.

Deviations from real PX4 (besides the vehicle model): no RC and no manual-control requirement (POSCTL
is accepted without a pilot); after an offboard-loss failsafe the vehicle stays in the fallback mode
(PX4's failsafe state machine may return to OFFBOARD when the signal resumes and the user intention
was OFFBOARD); a lost target in AUTO.PRECLAND above PLD_FAPPR_ALT hovers instead of climbing to
PLD_SRCH_ALT to search; LANDING_TARGET angles (position_valid = 0, PX4's IRLock path through the
landing_target_estimator) are ignored with a STATUSTEXT; time_usec of LANDING_TARGET is not
time-synced (PX4 uses TIMESYNC); no MAV_CMD_NAV_TAKEOFF / AUTO.TAKEOFF, no CONDITION_YAW (PX4 has
none either); land detection is the shared 1 s detector followed by an immediate disarm (PX4:
COM_DISARM_LAND, 2 s); HEARTBEAT base_mode flags other than CUSTOM_MODE_ENABLED and SAFETY_ARMED
approximate PX4's; the STATUSTEXT wording of refusals is not PX4's (which sends some only to QGC).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.mavlink_messages import (
    PX4_MODES,
    Px4Mode,
    px4_custom_mode,
    px4_mode_name,
)
from evland3d.geometry.frames import (
    mavlink_yaw_from_world,
    world_from_ned,
    world_yaw_from_mavlink,
)
from evland3d.sim.autopilot.copter import SimAutopilot
from evland3d.sim.autopilot.params import (
    ACC_IGNORE,
    DEFAULT_INTERVALS_S,
    FORCE_SET,
    GUIDED,
    LAND,
    LOITER,
    POS_IGNORE,
    POS_P,
    PRECLAND_SPEED_MPS,
    SPEED_XY_MPS,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    YAW_SLEW_RPS,
    clip_norm,
    finite,
)
from evland3d.sim.vehicle import Vehicle

logger = logging.getLogger(__name__)

FORCE_MAGIC = 21196.0  # Commander.cpp: param2 == 21196 forces arming / disarming
COM_OF_LOSS_T_S = 1.0  # commander_params.c default
PLD_BTOUT_S = 5.0  # precland_params.c defaults
PLD_HACC_RAD_M = 0.2
PLD_FAPPR_ALT_M = 0.1
OFFBOARD_LOSS_ACTIONS = {"position": Px4Mode.POSCTL, "hold": Px4Mode.AUTO_LOITER, "land": Px4Mode.AUTO_LAND}

#: internal behaviour (the shared core's ArduCopter-numbered control modes) of each simulated PX4 mode
_BEHAVIOUR = {
    Px4Mode.OFFBOARD: GUIDED,
    Px4Mode.AUTO_LAND: LAND,
    Px4Mode.AUTO_PRECLAND: LAND,
    Px4Mode.AUTO_LOITER: LOITER,
    Px4Mode.POSCTL: LOITER,
    Px4Mode.ALTCTL: LOITER,
    Px4Mode.MANUAL: LOITER,
    Px4Mode.STABILIZED: LOITER,
}
_AUTO = (Px4Mode.AUTO_LAND, Px4Mode.AUTO_PRECLAND, Px4Mode.AUTO_LOITER)


class SimPX4(SimAutopilot):
    """Simulated PX4 around a :class:`Vehicle` (see the module docstring).

    initial_mode:          mode of a vehicle that starts in the air (armed): "AUTO.LOITER" (default,
                           as a real vehicle hovering under the autopilot) or "OFFBOARD" (a simulation
                           convenience: the loss timer starts at the first ``step``/``handle``).
    com_of_loss_t_s:       COM_OF_LOSS_T.
    offboard_loss_action:  COM_OBL_RC_ACT as "position" (0), "hold" (5) or "land" (4).
    pld_btout_s, pld_hacc_rad_m, pld_fappr_alt_m: PLD_BTOUT, PLD_HACC_RAD, PLD_FAPPR_ALT.
    Other arguments as :class:`~evland3d.sim.autopilot.SimAutopilot` (``land_speed_mps`` = MPC_LAND_SPEED).
    """

    #: PX4's onboard mode streams ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR unasked (``params``)
    DEFAULT_INTERVALS_S = DEFAULT_INTERVALS_S

    def __init__(
        self,
        vehicle: Vehicle,
        range_fn=None,
        system_id: int = 1,
        land_speed_mps: float = 0.5,
        *,
        initial_mode: str = Px4Mode.AUTO_LOITER,
        com_of_loss_t_s: float = COM_OF_LOSS_T_S,
        offboard_loss_action: str = "position",
        pld_btout_s: float = PLD_BTOUT_S,
        pld_hacc_rad_m: float = PLD_HACC_RAD_M,
        pld_fappr_alt_m: float = PLD_FAPPR_ALT_M,
        **kwargs,
    ):
        if initial_mode not in _BEHAVIOUR:
            raise ValueError(f"SimPX4: initial_mode must be one of {', '.join(_BEHAVIOUR)}, got {initial_mode!r}")
        if offboard_loss_action not in OFFBOARD_LOSS_ACTIONS:
            raise ValueError(f"SimPX4: offboard_loss_action must be one of {', '.join(OFFBOARD_LOSS_ACTIONS)}")
        super().__init__(vehicle, range_fn, system_id, guid_timeout_s=math.inf, land_speed_mps=land_speed_mps, **kwargs)
        self.com_of_loss_t_s = float(com_of_loss_t_s)
        self.offboard_loss_action = offboard_loss_action
        self.pld_btout_s = float(pld_btout_s)
        self.pld_hacc_rad_m = float(pld_hacc_rad_m)
        self.pld_fappr_alt_m = float(pld_fappr_alt_m)
        self.last_offboard_signal_s = -math.inf
        self._offboard_signal_since_s = -math.inf  # start of the current unbroken signal (no gap > COM_OF_LOSS_T)
        self._precland_descending = False
        self.px4_mode = Px4Mode.AUTO_LOITER if vehicle.landed else initial_mode
        self._start_in_offboard = not vehicle.landed and initial_mode == Px4Mode.OFFBOARD
        self._apply_mode(self.px4_mode)

    # -- modes -----------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(*PX4_MODES[self.px4_mode])

    def _apply_mode(self, name: str) -> None:
        behaviour = _BEHAVIOUR[name]
        self.px4_mode = name
        if behaviour != self.mode or name == Px4Mode.AUTO_PRECLAND:
            self.mode = behaviour
            self._enter_mode(behaviour)
        self._precland_descending = False

    def _offboard_signal_ok(self, now_s: float) -> bool:
        return now_s - self.last_offboard_signal_s <= self.com_of_loss_t_s

    def offboard_signal_for_s(self, now_s: float) -> float:
        """How long the offboard signal has run unbroken (never older than COM_OF_LOSS_T, offboardCheck.cpp's
        loss rule) at ``now_s``; 0 without one. What a pilot waits for before switching to OFFBOARD (PX4's
        offboard docs: "enables offboard control only after receiving the signal for more than a second")."""
        if not self._offboard_signal_ok(now_s):
            return 0.0
        return max(0.0, now_s - self._offboard_signal_since_s)

    def pilot_set_mode(self, name: str) -> int:
        """A mode switch by the pilot (RC) or a ground station: PX4 mode ``name`` ("OFFBOARD", "AUTO.LOITER", ...)
        through the checks of a MAVLink request (OFFBOARD refused without the offboard signal); the MAV_RESULT."""
        return self._set_px4_mode(*PX4_MODES[name])

    def _set_px4_mode(self, main: int, sub: int) -> int:
        R = mavlink2
        name = px4_mode_name(px4_custom_mode(main, sub))
        if main == 4 and name not in PX4_MODES:
            self._text(R.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return R.MAV_RESULT_TEMPORARILY_REJECTED
        if name not in PX4_MODES:
            return R.MAV_RESULT_ACCEPTED  # Commander.cpp: no desired state -> ACCEPTED, unchanged
        if name not in _BEHAVIOUR:
            self._text(R.MAV_SEVERITY_WARNING, f"Mode {name} not simulated")
            return R.MAV_RESULT_TEMPORARILY_REJECTED
        if name == Px4Mode.OFFBOARD and not self._offboard_signal_ok(self._now):
            self._text(R.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return R.MAV_RESULT_TEMPORARILY_REJECTED
        if name != self.px4_mode:
            logger.info("autopilot (PX4): %s -> %s", self.px4_mode, name)
            self._apply_mode(name)
        return R.MAV_RESULT_ACCEPTED

    def _failsafe_offboard_loss(self) -> None:
        fallback = OFFBOARD_LOSS_ACTIONS[self.offboard_loss_action]
        self._text(mavlink2.MAV_SEVERITY_CRITICAL, f"Failsafe: offboard signal lost, {fallback}")
        self._apply_mode(fallback)

    # -- incoming --------------------------------------------------------

    def handle(self, msg, now_s: float) -> None:
        self._touch(now_s)
        if self._start_in_offboard:
            self._start_in_offboard = False
            self.last_offboard_signal_s = now_s  # the companion gets COM_OF_LOSS_T to start streaming
        kind = msg.get_type()
        if kind == "SET_MODE" and self._addressed_to_me(msg):
            if not msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink2.MAV_RESULT_ACCEPTED
            else:
                cm = int(msg.custom_mode)
                result = self._set_px4_mode((cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
            self._ack(msg, mavlink2.MAVLINK_MSG_ID_SET_MODE, result)
            return
        super().handle(msg, now_s)

    def _command(self, command: int, p: tuple, now_s: float, is_int: bool) -> int:
        R = mavlink2
        if command == R.MAV_CMD_DO_SET_MODE:
            if not finite(p[0], p[1], p[2]):
                return R.MAV_RESULT_DENIED
            if not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_ACCEPTED  # base-mode-only requests are not simulated
            return self._set_px4_mode(int(p[1]) & 0xFF, int(p[2]) & 0xFF)
        if command == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if not finite(p[0], p[1]) or round(p[0]) not in (0, 1):
                return R.MAV_RESULT_DENIED
            forced = round(p[1]) == FORCE_MAGIC
            result = self._arm(forced) if round(p[0]) == 1 else self._disarm(forced)
            return R.MAV_RESULT_TEMPORARILY_REJECTED if result == R.MAV_RESULT_FAILED else result
        if command in (R.MAV_CMD_NAV_TAKEOFF, R.MAV_CMD_CONDITION_YAW):
            return R.MAV_RESULT_UNSUPPORTED
        return super()._command(command, p, now_s, is_int)

    def _set_position_target(self, msg, now_s: float) -> None:
        """PX4's MavlinkReceiver::handle_message_set_position_target_local_ned."""
        R = mavlink2
        frame = int(msg.coordinate_frame)
        mask = int(msg.type_mask)
        if frame == R.MAV_FRAME_LOCAL_NED:
            pos = None if mask & POS_IGNORE else np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            vel = None if mask & VEL_IGNORE else np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        elif frame == R.MAV_FRAME_BODY_NED:
            pos = None  # position is not taken in BODY_NED
            vel = None
            if not mask & VEL_IGNORE:  # rotated by the heading (PX4 main; v1.12 used the attitude)
                psi = mavlink_yaw_from_world(self.vehicle.yaw_rad)
                c, s_ = math.cos(psi), math.sin(psi)
                vel = np.array([msg.vx * c - msg.vy * s_, msg.vx * s_ + msg.vy * c, msg.vz], dtype=np.float64)
        else:
            self._text(
                R.MAV_SEVERITY_CRITICAL,
                f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported",
                once_key=f"frame{frame}",
            )
            return
        acc = (mask & ACC_IGNORE) != ACC_IGNORE
        if acc and mask & FORCE_SET:
            self._text(R.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported", once_key="force")
            return
        pos_ok = pos is not None and bool(np.all(np.isfinite(pos)))
        vel_ok = vel is not None and bool(np.all(np.isfinite(vel)))
        if not (pos_ok or vel_ok):
            if not acc:
                self._text(R.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid", once_key="invalid")
            return  # acceleration-only setpoints are not simulated
        if not self._offboard_signal_ok(now_s):
            self._offboard_signal_since_s = now_s  # a new signal: the last one was lost (offboardCheck.cpp)
        self.last_offboard_signal_s = now_s  # offboard_control_mode published in any mode
        if self.px4_mode != Px4Mode.OFFBOARD:
            return  # trajectory_setpoint only once in OFFBOARD
        if pos_ok and vel_ok:
            self._guided_sub = "posvel"
        elif vel_ok:
            self._guided_sub = "vel"
        else:
            self._guided_sub = "pos"
        if pos_ok:
            self._pos_target = world_from_ned(pos)
        self._vel_target = world_from_ned(vel) if vel_ok else np.zeros(3)
        self._last_setpoint_s = now_s
        if not mask & YAW_IGNORE and math.isfinite(msg.yaw):
            self._yaw_mode = "angle"
            self._yaw_target = world_yaw_from_mavlink(float(msg.yaw))
            self._yaw_slew = YAW_SLEW_RPS
        elif not mask & YAW_RATE_IGNORE and math.isfinite(msg.yaw_rate):
            self._yaw_mode = "rate"
            self._yaw_rate_target = -float(msg.yaw_rate)  # NED (clockwise) -> world (CCW)
        else:
            self._yaw_mode = "hold"

    def _landing_target(self, msg, now_s: float) -> None:
        """PX4's MavlinkReceiver::handle_message_landing_target: an absolute LOCAL_NED position only."""
        R = mavlink2
        valid = int(getattr(msg, "position_valid", 0) or 0) != 0
        if not valid:
            self._text(R.MAV_SEVERITY_INFO, "LANDING_TARGET angles (IRLock path) not simulated", once_key="irlock")
            return
        if int(msg.frame) != R.MAV_FRAME_LOCAL_NED:
            self._text(
                R.MAV_SEVERITY_CRITICAL,
                f"landing target: coordinate frame {int(msg.frame)} unsupported",
                once_key=f"ltframe{int(msg.frame)}",
            )
            return
        if not finite(msg.x, msg.y, msg.z):
            return
        self._precland_target_xy = world_from_ned([msg.x, msg.y, msg.z])[:2]
        self._precland_last_s = now_s
        self._precland_lost_handled = False

    # -- control ---------------------------------------------------------

    def _control(self, dt: float, now_s: float):
        if not (self.armed and self.px4_mode in (Px4Mode.AUTO_LAND, Px4Mode.AUTO_PRECLAND)) or self.land_complete:
            return super()._control(dt, now_s)
        p = self.vehicle.position_world
        cmd = np.zeros(3)
        if self.px4_mode == Px4Mode.AUTO_LAND:
            cmd[:2] = clip_norm(POS_P * (self._hold_pos[:2] - p[:2]), SPEED_XY_MPS)
            cmd[2] = -self.land_speed_mps
            return cmd, 0.0
        fresh = self._precland_target_xy is not None and now_s - self._precland_last_s <= self.pld_btout_s
        height = self._range_m()
        if fresh:
            err = self._precland_target_xy - p[:2]
            cmd[:2] = clip_norm(POS_P * err, PRECLAND_SPEED_MPS)
            if float(np.hypot(*err)) <= self.pld_hacc_rad_m:
                self._precland_descending = True
            self._hold_pos = p
            cmd[2] = -self.land_speed_mps if self._precland_descending else POS_P * (self._hold_pos[2] - p[2])
            return cmd, 0.0
        if height is not None and height < self.pld_fappr_alt_m:
            cmd[2] = -self.land_speed_mps  # final approach: land without horizontal positioning
            return cmd, 0.0
        if not self._precland_lost_handled:
            self._hold_pos = p  # lost target (or none yet): hover (see the deviations)
            self._precland_lost_handled = True
        return self._pos_to_vel(self._hold_pos, p), 0.0

    def step(self, dt: float, now_s: float) -> None:
        self._touch(now_s)
        if self._start_in_offboard:
            self._start_in_offboard = False
            self.last_offboard_signal_s = now_s
        if self.px4_mode == Px4Mode.OFFBOARD and self.armed and not self._offboard_signal_ok(now_s):
            self._failsafe_offboard_loss()
        super().step(dt, now_s)

    # -- outgoing ----------------------------------------------------------

    @property
    def base_mode(self) -> int:
        R = mavlink2
        f = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.px4_mode in (Px4Mode.MANUAL, Px4Mode.ALTCTL, Px4Mode.POSCTL, Px4Mode.STABILIZED):
            f |= R.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.px4_mode in (Px4Mode.POSCTL, Px4Mode.OFFBOARD) or self.px4_mode in _AUTO:
            f |= R.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.px4_mode in _AUTO or self.px4_mode == Px4Mode.OFFBOARD:
            f |= R.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            f |= R.MAV_MODE_FLAG_SAFETY_ARMED
        return f

    def _build(self, name: str, now_s: float):
        if name == "HEARTBEAT":
            R = mavlink2
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            return R.MAVLink_heartbeat_message(
                R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_PX4, self.base_mode, self.custom_mode, status, 3
            )
        return super()._build(name, now_s)
