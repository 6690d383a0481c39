"""What the link keeps of the autopilot and of its own commands: telemetry records, ACKs, the send log."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2


class SentCommand(NamedTuple):
    """One command written (or, in dry run, that would have been written): for the onboard log."""

    time_s: float
    name: str  # MAVLink message name, e.g. "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"
    fields: dict  # the message fields (COMMAND_LONG also gets "command_name")


class Refusal(NamedTuple):
    time_s: float
    name: str
    reason: str


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE as MAVLink reports it: FRD body in NED, radians; yaw clockwise from north (world yaw = -yaw)."""

    time_s: float  # caller's clock
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in the local NED frame (EKF origin)."""

    time_s: float
    position_ned: np.ndarray  # (3,) float64
    velocity_ned: np.ndarray  # (3,) float64

    @property
    def position_world(self) -> np.ndarray:
        """(3,) world NWU, metres."""
        return self.position_ned * np.array([1.0, -1.0, -1.0])

    @property
    def velocity_world(self) -> np.ndarray:
        """(3,) world NWU, m/s."""
        return self.velocity_ned * np.array([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class RangeReading:
    """Downward DISTANCE_SENSOR (orientation PITCH_270); ``distance_m`` None when out of range / invalid."""

    time_s: float
    distance_m: float | None


@dataclass(frozen=True)
class Ack:
    time_s: float
    command: int
    result: int

    @property
    def accepted(self) -> bool:
        return self.result == mavlink2.MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        e = mavlink2.enums["MAV_RESULT"].get(self.result)
        return e.name if e is not None else str(self.result)


def command_name(command: int) -> str:
    """MAV_CMD name; SET_MODE's ACK carries the message id (11), as ArduPilot sends it."""
    if int(command) == mavlink2.MAVLINK_MSG_ID_SET_MODE:
        return "SET_MODE"
    e = mavlink2.enums["MAV_CMD"].get(int(command))
    return e.name if e is not None else str(command)
