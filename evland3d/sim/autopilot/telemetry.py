"""What the simulated ArduCopter sends: periodic telemetry (HEARTBEAT, EXTENDED_SYS_STATE, ATTITUDE,
LOCAL_POSITION_NED, DISTANCE_SENSOR) and the queued ACKs and STATUSTEXTs.

Mixed into :class:`~evland3d.sim.autopilot.copter.SimAutopilot`; :class:`~evland3d.sim.autopilot.px4.SimPX4`
overrides ``base_mode`` and ``_build``.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.geometry.frames import mavlink_yaw_from_world, ned_from_world
from evland3d.sim.autopilot.params import GUIDED, GUIDED_FLAG_MODES, LAND


class CopterTelemetry:
    """SimAutopilot's outgoing side (see the module docstring)."""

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
        if self.mode in GUIDED_FLAG_MODES:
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
