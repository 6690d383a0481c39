"""The companion's view of the flight controller: what the companion step needs from a link.

:class:`Link` is the interface the companion step (``onboard``, ``simulate``,
the ROS 2 node) talks to. :class:`~evland3d.execution.mavlink_link.MavlinkLink`
serves it over any pymavlink URL; other transports (e.g. mavros setpoint
topics) implement the same methods. A link is stateful and driven by one
thread: ``poll`` once per loop, then the queries and commands.

Mode vocabulary (autopilot-neutral roles, mapped to each autopilot's own
modes by the link's dialect):

- ``ModeRole.GUIDED`` (``"GUIDED"``): the mode in which the autopilot obeys the companion's
  velocity setpoints (ArduPilot GUIDED, PX4 OFFBOARD).
- ``ModeRole.LAND`` (``"LAND"``): the autopilot's own landing mode (ArduPilot LAND, PX4 AUTO.LAND).

``in_guided`` / ``mode == ModeRole.LAND`` report those roles from the autopilot's
HEARTBEAT. Clock: every ``now_s`` is seconds on the caller's clock, the
same clock as frame timestamps given to ``attitude_at``.

Safety contract of every implementation: a command that is non-finite, over
the configured limits, sent while the link is down, while the autopilot is
not in the companion's mode or while it reports itself disarmed is refused
(returns False, logged), never clipped or sent.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from evland3d.types import StrEnum


class ModeRole(StrEnum):
    """The autopilot-neutral mode roles of the module docstring (what ``Link.mode`` reports and
    ``Link.request_mode`` takes); each link maps them to its autopilot's own modes."""

    GUIDED = "GUIDED"  # the autopilot obeys the companion's setpoints (ArduPilot GUIDED, PX4 OFFBOARD)
    LAND = "LAND"  # the autopilot's own landing (ArduPilot LAND, PX4 AUTO.LAND / AUTO.PRECLAND)


@runtime_checkable
class Link(Protocol):
    """What the companion step uses of a flight-controller link (see the module docstring)."""

    dry_run: bool

    @property
    def connected(self) -> bool:
        """True when a transport to an autopilot is open (False offline)."""

    @property
    def mode(self) -> str | None:
        """Flight mode name from the last HEARTBEAT, None before one."""

    @property
    def in_guided(self) -> bool:
        """The autopilot obeys the companion's setpoints (ArduPilot GUIDED, PX4 OFFBOARD)."""

    @property
    def armed(self) -> bool:
        """The autopilot reports itself armed."""

    def poll(self, now_s: float) -> int:
        """Read everything pending (never blocks), keep our heartbeat/stream alive."""

    def link_ok(self, now_s: float | None = None) -> bool:
        """An autopilot HEARTBEAT arrived recently enough."""

    def request_mode(self, name: str, now_s: float | None = None) -> bool:
        """Ask for the mode role ``name`` ("GUIDED", "LAND", ...)."""

    def send_velocity_body(
        self, v_body_frd: np.ndarray, yaw_rate: float = 0.0, now_s: float | None = None, searching: bool = False
    ) -> bool:
        """(3,) body FRD m/s velocity setpoint (heading frame) and yaw rate rad/s; False when refused.
        ``searching``: a search setpoint (the spiral's), bounded by the search's speed, not the landing's."""

    def hold(self, now_s: float | None = None) -> bool:
        """Zero-velocity setpoint; False when refused."""

    def final_hold(self, now_s: float | None = None) -> bool:
        """The companion's last act before it stops for good: a hold that outlives it (ArduPilot: GUIDED
        and a zero-velocity setpoint; PX4: the setpoint, then Hold mode). True when something was written."""

    def send_landing_target(self, angle_x: float, angle_y: float, distance_m: float, now_s: float) -> bool:
        """Precision-landing line of sight (rad, MAV_FRAME_BODY_FRD) and distance (m); False when refused."""

    def attitude_at(self, t_s: float, max_extrapolation_s: float = 0.1):
        """Attitude at ``t_s`` (roll_rad, pitch_rad, yaw_rad attributes, MAVLink NED yaw), or None."""

    def close(self) -> None:
        """Release the transport. Safe to call twice."""
