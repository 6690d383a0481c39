"""ArduCopter's flight-mode numbers, the defaults the simulated ArduCopter flies with, and MAVLink bits it reads."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.mavlink_messages import COPTER_MODES, CopterMode

mav = mavlink2  # the dialect module, for callers building messages

COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1

STABILIZE = COPTER_MODES[CopterMode.STABILIZE]  # 0
ALT_HOLD = COPTER_MODES[CopterMode.ALT_HOLD]  # 2
GUIDED = COPTER_MODES[CopterMode.GUIDED]  # 4
LOITER = COPTER_MODES[CopterMode.LOITER]  # 5
LAND = COPTER_MODES[CopterMode.LAND]  # 9
BRAKE = COPTER_MODES[CopterMode.BRAKE]  # 17
MODE_NAMES = {number: name for name, number in COPTER_MODES.items()}
"""custom_mode number -> name of every simulated mode (the inverse of COPTER_MODES)."""
ARMABLE_MODES = (STABILIZE, ALT_HOLD, GUIDED, LOITER)
GUIDED_FLAG_MODES = (GUIDED, LOITER, BRAKE)  # modes ArduCopter reports with MAV_MODE_FLAG_GUIDED_ENABLED

FORCE_ARM_MAGIC = 2989.0
FORCE_DISARM_MAGIC = 21196.0

# type_mask bits (POSITION_TARGET_TYPEMASK)
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11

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

#: what the simulated PX4 streams unasked (s between messages): PX4's "onboard" MAVLink mode, the one of a
#: companion's port, streams ATTITUDE at 100 Hz, LOCAL_POSITION_NED at 30 Hz and DISTANCE_SENSOR at 10 Hz
#: (``src/modules/mavlink/mavlink_main.cpp``, ``streams_mode_onboard``); simulated at 10 Hz each
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 0.1,
    "LOCAL_POSITION_NED": 0.1,
    "DISTANCE_SENSOR": 0.1,
}
#: what the simulated ArduCopter streams unasked: none of the three until a client asks (SET_MESSAGE_INTERVAL,
#: or REQUEST_DATA_STREAM as ground stations do): ArduCopter's SRn_POSITION, SRn_EXTRA1 and SRn_EXTRA3 default
#: to 0 Hz (``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``, ``APM_BUILD_COPTER_OR_HELI``)
ARDUCOPTER_INTERVALS_S = {**DEFAULT_INTERVALS_S, "ATTITUDE": math.inf, "LOCAL_POSITION_NED": math.inf}
ARDUCOPTER_INTERVALS_S["DISTANCE_SENSOR"] = math.inf
#: REQUEST_DATA_STREAM's stream ids (MAV_DATA_STREAM) -> the simulated messages in them, as ArduPilot groups them
#: (``GCS_MAVLink_Parameters.cpp``: POSITION holds LOCAL_POSITION_NED, EXTRA1 ATTITUDE, EXTRA3 DISTANCE_SENSOR)
DATA_STREAMS = {
    mavlink2.MAV_DATA_STREAM_POSITION: ("LOCAL_POSITION_NED",),
    mavlink2.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink2.MAV_DATA_STREAM_EXTRA3: ("DISTANCE_SENSOR",),
}
DATA_STREAMS[mavlink2.MAV_DATA_STREAM_ALL] = tuple(n for names in DATA_STREAMS.values() for n in names)
MSG_IDS = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT",
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: "DISTANCE_SENSOR",
}


def finite(*values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v
