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

MAVLink 2: this package never goes through ``pymavlink.mavutil`` (whose
v1/v2 choice depends on the ``MAVLINK20`` environment variable at import
time); it uses ``pymavlink.dialects.v20.ardupilotmega`` directly, which
packs MAVLink 2 frames and parses both v1 and v2.

Modules: :mod:`.params` (ArduCopter's mode numbers, defaults and message
bits), :mod:`.copter` (:class:`SimAutopilot`: commands, modes, control),
:mod:`.setpoints` (SET_POSITION_TARGET_LOCAL_NED and LANDING_TARGET),
:mod:`.telemetry` (what it sends), :mod:`.udp` (:class:`UdpAutopilotServer`), :mod:`.px4` (:class:`SimPX4`,
the simulated PX4 on the same core); :func:`make_sim_autopilot` picks one by ``execution.autopilot``.
"""

from __future__ import annotations

from evland3d.sim.autopilot.copter import SimAutopilot
from evland3d.sim.autopilot.params import (
    ALT_HOLD,
    BRAKE,
    COMPONENT_ID,
    FORCE_ARM_MAGIC,
    FORCE_DISARM_MAGIC,
    GUIDED,
    LAND,
    LOITER,
    MODE_NAMES,
    POS_P,
    PRECLAND_SPEED_MPS,
    SPEED_XY_MPS,
    STABILIZE,
    YAW_SLEW_RPS,
    mav,
)
from evland3d.sim.autopilot.px4 import SimPX4
from evland3d.sim.autopilot.udp import UdpAutopilotServer
from evland3d.sim.vehicle import Vehicle

SIM_AUTOPILOTS = ("ardupilot", "px4")


def make_sim_autopilot(kind: str, vehicle: Vehicle, **kwargs) -> SimAutopilot:
    """The simulated autopilot of ``kind`` (``execution.autopilot``): "ardupilot" -> :class:`SimAutopilot`
    (ArduCopter), "px4" -> :class:`~evland3d.sim.autopilot.px4.SimPX4`; "auto" means ardupilot here (a simulator
    has to be one of them). ``kwargs`` go to the constructor (``range_fn``, ``system_id``,
    ``land_speed_mps``, ...; ArduCopter-only ``guid_timeout_s``, PX4-only ``initial_mode``,
    ``com_of_loss_t_s``, ``offboard_loss_action``, ``pld_*``). Both serve the same
    ``handle`` / ``step`` / ``outgoing`` interface, so :class:`UdpAutopilotServer` serves either."""
    if kind in ("ardupilot", "auto"):
        return SimAutopilot(vehicle, **kwargs)
    if kind == "px4":
        return SimPX4(vehicle, **kwargs)
    raise ValueError(f"unknown simulated autopilot {kind!r} (one of {', '.join(SIM_AUTOPILOTS)})")


__all__ = [
    "SimPX4",
    "ALT_HOLD",
    "BRAKE",
    "COMPONENT_ID",
    "FORCE_ARM_MAGIC",
    "FORCE_DISARM_MAGIC",
    "GUIDED",
    "LAND",
    "LOITER",
    "MODE_NAMES",
    "POS_P",
    "PRECLAND_SPEED_MPS",
    "SIM_AUTOPILOTS",
    "SPEED_XY_MPS",
    "STABILIZE",
    "YAW_SLEW_RPS",
    "SimAutopilot",
    "UdpAutopilotServer",
    "make_sim_autopilot",
    "mav",
]
