"""What a :class:`~evland3d.execution.mavlink_link.MavlinkLink` is built with: its arguments' checks
and the keyword arguments a :class:`~evland3d.config.Config` gives it."""

from __future__ import annotations

import math

from evland3d.config import AUTOPILOTS  # ardupilot | px4 | auto
from evland3d.execution.mavlink_link.connection import LinkError


def check_link_arguments(*, positive: dict, ids: dict, px4_periods: dict, url, dry_run: bool, autopilot: str) -> None:
    """MavlinkLink's argument checks, in its order: ValueError (LinkError for a missing url) naming the argument."""
    for name, value in positive.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"MavlinkLink: {name} must be a finite number > 0, got {value!r}")
    for name, value in ids.items():
        if not (isinstance(value, int) and 1 <= value <= 255):
            raise ValueError(f"MavlinkLink: {name} must be an integer 1..255, got {value!r}")
    if url is None and not dry_run:
        raise LinkError("MAVLink url is required (url=None only with dry_run)")
    if autopilot not in AUTOPILOTS:
        raise ValueError(f"MavlinkLink: autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
    # PX4's loss timeout COM_OF_LOSS_T is 1 s: the stream must be refreshed well within it
    for name, (value, hi) in px4_periods.items():  # name -> (value, upper bound in s)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 < value <= hi):
            raise ValueError(f"MavlinkLink: {name} must be in (0, {hi}] s, got {value!r}")


def link_options(cfg) -> dict:
    """MavlinkLink keyword arguments from a :class:`~evland3d.config.Config`: the dialect
    (``execution.autopilot``), precision landing (``execution.mode == "landing_target"``, PX4: LAND
    role = AUTO.PRECLAND), the telemetry rate it asks for (``execution.telemetry_hz``) and the setpoint
    limits: every setpoint the companion may send, no more.

    The landing commands are saturated at ``ibvs.v_xy_max_mps`` / ``ibvs.v_z_max_mps``; the spiral
    search (``search.pattern: spiral``) at ``search.speed_mps`` horizontally and ``ibvs.v_z_max_mps``
    vertically. The link refuses (never clips) anything above: a search setpoint above the larger of the
    two horizontal speeds, any other above the landing's.
    """
    v_xy = cfg.ibvs.v_xy_max_mps
    return dict(
        autopilot=cfg.execution.autopilot,
        precision_landing=cfg.execution.mode == "landing_target",
        v_xy_max_mps=v_xy,
        search_v_xy_max_mps=max(v_xy, cfg.search.speed_mps) if cfg.search.pattern == "spiral" else v_xy,
        v_z_max_mps=cfg.ibvs.v_z_max_mps,
        telemetry_hz=cfg.execution.telemetry_hz,
    )
