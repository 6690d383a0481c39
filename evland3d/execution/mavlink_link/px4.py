"""The PX4 dialect of :class:`~evland3d.execution.mavlink_link.MavlinkLink`: the OFFBOARD setpoint stream,
mode roles, LOCAL_NED setpoints and LANDING_TARGET positions (see the package docstring and
docs/execution.md for PX4's behaviour and its sources)."""

from __future__ import annotations

import logging
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.link import ModeRole
from evland3d.execution.mavlink_messages import PX4_MODES, CopterMode, Px4Mode
from evland3d.geometry.frames import rotation_ned_body

logger = logging.getLogger(__name__)

#: PX4 modes serving the Link roles (evland3d.execution.link)
PX4_ROLE_OF = {
    Px4Mode.OFFBOARD: ModeRole.GUIDED,
    Px4Mode.AUTO_LAND: ModeRole.LAND,
    Px4Mode.AUTO_PRECLAND: ModeRole.LAND,
}
#: other names a request may use for a PX4 mode (ArduCopter's holding modes, PX4's "Hold")
PX4_ALIASES = {
    CopterMode.LOITER: Px4Mode.AUTO_LOITER,
    CopterMode.BRAKE: Px4Mode.AUTO_LOITER,
    "HOLD": Px4Mode.AUTO_LOITER,
}
PX4_MIN_STREAM_HZ = 2.0  # PX4: "the vehicle must be receiving setpoints at > 2 Hz" (offboard docs)


class Px4Dialect:
    """PX4 methods of :class:`~evland3d.execution.mavlink_link.MavlinkLink` (a mixin: they use the link's
    state: ``_stream_on``, ``_offboard_pending``, ``attitude``, ``_emit``, ...)."""

    def _start_stream(self, now: float) -> None:
        if not self._stream_on:
            self._stream_on = True
            self._stream_since_s = None  # set by the first setpoint written
            self._stream_count = 0
            self._warn(
                "PX4 stream started",
                "PX4: setpoint stream started (zero velocity until the companion commands)",
                level=logging.INFO,
            )

    def _offer_stream(self, now: float) -> None:
        """An armed vehicle the companion has no control of (not in OFFBOARD under this link since its first
        HEARTBEAT or since the last hand-back) gets the zero-velocity stream. PX4 uses no setpoint outside
        OFFBOARD (``src/modules/mavlink/mavlink_receiver.cpp``, ``handle_message_set_position_target_local_ned``:
        "only publish setpoint once in OFFBOARD"; outside it a setpoint only publishes the offboard signal),
        but without that signal, younger than COM_OF_LOSS_T, it refuses a switch to OFFBOARD
        (``src/modules/commander/HealthAndArmingChecks/checks/offboardCheck.cpp``). So the pilot can hand the
        vehicle to the companion, as GUIDED on ArduPilot, and after taking it back hand it over again.

        After PX4's own offboard-loss failsafe (the link was down: ``src/modules/commander/failsafe/failsafe.cpp``,
        ``checkModeFallback``, COM_OBL_RC_ACT) the user's intended mode is still OFFBOARD and the fallback
        clears when its condition does (``framework.h``: ``ClearCondition::WhenConditionClears``, the default):
        a real PX4 goes back to OFFBOARD by itself once the offered stream is its signal again, and the
        companion has the vehicle back, as ArduPilot's GUIDED after GUID_TIMEOUT (the simulated PX4 waits for
        the pilot). Zero velocity only: the caller's last setpoint was forgotten when the stream stopped
        (``_stop_stream``), so OFFBOARD given back starts with a hold. Never after ``final_hold``."""
        self._start_stream(now)
        if self._handed_back:
            self._warn(
                "PX4 stream offered again",
                "PX4: control handed back (the vehicle is in %s): zero-velocity setpoints offered again, so the "
                "pilot can give OFFBOARD back",
                self._native_mode,
                level=logging.INFO,
            )
            return
        self._warn(
            "PX4 stream offered",
            "PX4: the vehicle is in %s: zero-velocity setpoints offered, so the pilot can switch to OFFBOARD",
            self._native_mode,
            level=logging.INFO,
            every_s=None,
        )

    def _stop_stream(self, why: str, expected: bool = False) -> None:
        if self._stream_on or self._offboard_pending:
            level, key = (logging.INFO, "PX4 stream ended") if expected else (logging.WARNING, "PX4 stream stopped")
            self._warn(key, "PX4: setpoint stream stopped: %s", why, level=level)
        self._stream_on = False
        self._offboard_pending = False
        self._stream_since_s = None
        self._last_caller_setpoint = None

    def _stream_warm(self, now: float) -> bool:
        """The stream has run for ``offboard_warmup_s`` at more than PX4's 2 Hz."""
        if not self._stream_on or self._stream_since_s is None:
            return False
        ran = now - self._stream_since_s
        return ran >= self.offboard_warmup_s - 1e-9 and self._stream_count >= PX4_MIN_STREAM_HZ * ran

    def _keep_stream_alive(self, now: float) -> None:
        if not self._stream_on or self._closed:
            return
        if self._setpoint_blocked(now, need_mode=False) is not None:
            return  # link down / dialect problem: PX4's offboard-loss failsafe takes over
        if (
            self._last_setpoint_s is None
            or now - self._last_setpoint_s >= self.keepalive_s - 1e-9
            or now < self._last_setpoint_s
        ):
            last = self._last_caller_setpoint
            if last is not None and self.in_guided and 0.0 <= now - last[0] <= self.setpoint_repeat_s:
                v_ned, yaw_rate = last[1], last[2]
            else:
                v_ned, yaw_rate = np.zeros(3), 0.0
            if self._emit(self.encoder.velocity_local_ned(self._boot_ms(now), v_ned, yaw_rate), now):
                self._note_setpoint(now)
                self.stats["tx_keepalive"] += 1
        if self._offboard_pending and self._stream_warm(now):
            self._offboard_pending = False
            logger.info(
                "PX4: setpoint stream running for %.2f s: requesting OFFBOARD", now - (self._stream_since_s or now)
            )
            self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
            self._emit(self.encoder.set_mode_px4(Px4Mode.OFFBOARD), now)

    def _note_setpoint(self, now: float) -> None:
        self._last_setpoint_s = now
        if self._stream_on:
            if self._stream_since_s is None:
                self._stream_since_s = now
            self._stream_count += 1

    def _on_px4_mode_change(self, native: str) -> None:
        """The pilot or a failsafe took PX4 out of OFFBOARD to a mode the link did not ask for: hand back (the
        stream stops, the caller's last setpoint is forgotten); the vehicle, no longer the companion's, is
        offered the zero stream again at its next HEARTBEAT (``_offer_stream``) so that OFFBOARD can be given
        back. Was: never offered again, so PX4 refused OFFBOARD for the rest of the flight."""
        if native == Px4Mode.OFFBOARD:
            self._offboard_pending = False
            return
        if not self._had_offboard and not self._offboard_pending:
            return  # the offered stream (``_offer_stream``): no control yet, nothing to hand back
        if native != self._requested_native and (self._stream_on or self._offboard_pending):
            self._stop_stream(f"autopilot switched to {native} (not requested): control handed back")
            # no control now: the next HEARTBEAT of the armed vehicle offers the zero stream again
            self._had_offboard = False
            self._handed_back = True

    def px4_mode_for(self, name: str) -> str:
        """The PX4 mode that serves ``name``: a role ("GUIDED" -> OFFBOARD, "LAND" -> AUTO.LAND, or
        AUTO.PRECLAND with ``precision_landing``), an ArduCopter holding mode (LOITER/BRAKE -> AUTO.LOITER)
        or a PX4 mode name itself. Raises ValueError for anything else."""
        key = str(name).upper()
        if key == ModeRole.GUIDED:
            return Px4Mode.OFFBOARD
        if key == ModeRole.LAND:
            return Px4Mode.AUTO_PRECLAND if self.precision_landing else Px4Mode.AUTO_LAND
        key = PX4_ALIASES.get(key, key)
        if key not in PX4_MODES:
            raise ValueError(f"unknown PX4 mode {name!r} (GUIDED, LAND or one of {', '.join(PX4_MODES)})")
        return Px4Mode(key)

    def _request_px4_mode(self, native: str, now: float) -> bool:
        self._requested_native = native
        if native == Px4Mode.OFFBOARD:
            if self._closed:
                return self._refuse(now, "COMMAND_LONG", "link closed")
            self._start_stream(now)
            if self._native_mode != Px4Mode.OFFBOARD and not self._stream_warm(now):
                if not self._offboard_pending:
                    logger.info("PX4: OFFBOARD queued until the setpoint stream has run %.1f s", self.offboard_warmup_s)
                self._offboard_pending = True
                if self._conn is None:  # offline dry run: nothing streams, nothing to wait for
                    self._offboard_pending = False
                    return self._emit(self.encoder.set_mode_px4(native), now)
                return True
            self._offboard_pending = False
        self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
        return self._emit(self.encoder.set_mode_px4(native), now)

    def _landing_target_ned(self, ax: float, ay: float, d: float, t_s: float):
        """(3,) target position in local NED from line-of-sight angles at image time ``t_s``, or a reason."""
        att = self.attitude_at(t_s)
        if att is None:
            return f"no ATTITUDE at the image time {t_s:.3f} s"
        if self.local_position is None:
            return "no LOCAL_POSITION_NED yet"
        los = np.array([-math.tan(ay), math.tan(ax), 1.0])
        los_ned = rotation_ned_body(att.roll_rad, att.pitch_rad, att.yaw_rad) @ (los / np.linalg.norm(los))
        if d <= 0.0:  # distance 0: along the ray down to the rangefinder's height
            rng = self.distance_m
            if rng is None or los_ned[2] < 0.1:
                return "distance 0 and no usable rangefinder reading"
            d = rng * math.cos(att.roll_rad) * math.cos(att.pitch_rad) / los_ned[2]
        target = self.local_position.position_ned + los_ned * d
        if not np.all(np.isfinite(target)):
            return "non-finite target position"
        return target

    def _send_velocity_px4(self, v: np.ndarray, r: float, now: float) -> bool:
        """A checked body-heading-frame setpoint ``v`` (3,) m/s, yaw rate ``r``, as MAV_FRAME_LOCAL_NED: rotated
        by the last ATTITUDE yaw (a non-zero horizontal one is refused before any ATTITUDE).

        An offline dry run (no flight controller: no ATTITUDE will ever come) logs it in MAV_FRAME_BODY_NED,
        the heading frame it was given in, as the ArduPilot dry run logs its BODY_OFFSET_NED setpoints: it
        refused every horizontal one ("no ATTITUDE yet"), so its log showed none of the landing."""
        name = "SET_POSITION_TARGET_LOCAL_NED"
        if self.attitude is None and self._conn is None:
            self._warn(
                "PX4 offline setpoints",
                "PX4 dry run without a flight controller: setpoints logged in MAV_FRAME_BODY_NED (the heading "
                "frame); a vehicle gets them in MAV_FRAME_LOCAL_NED, rotated by its ATTITUDE yaw",
                level=logging.INFO,
                every_s=None,
            )
            if not self._emit(self.encoder.velocity_body_ned(self._boot_ms(now), v, r), now):
                return False
            self._note_setpoint(now)
            return True
        if self.attitude is None:
            if math.hypot(v[0], v[1]) > 0.0:
                return self._refuse(now, name, "no ATTITUDE yet: cannot rotate the body velocity to NED")
            psi = 0.0
        else:
            psi = self.attitude.yaw_rad
        c, s = math.cos(psi), math.sin(psi)
        v_ned = np.array([v[0] * c - v[1] * s, v[0] * s + v[1] * c, v[2]])
        if not self._emit(self.encoder.velocity_local_ned(self._boot_ms(now), v_ned, r), now):
            return False
        self._note_setpoint(now)
        self._last_caller_setpoint = (now, v_ned, r)
        return True
