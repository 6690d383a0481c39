"""Flight modes and supervisor states are StrEnums whose values are the names on the wire and in the logs."""

from __future__ import annotations

import json

from pymavlink import mavutil

from evland3d.execution.link import ModeRole
from evland3d.execution.mavlink_messages import (
    COPTER_MODES,
    PX4_MODES,
    CopterMode,
    Px4Mode,
    px4_custom_mode,
    px4_mode_name,
)
from evland3d.execution.supervisor import SupervisorState


def test_copter_modes_are_the_names_the_link_decodes_from_a_heartbeat():
    # the link names an ArduCopter HEARTBEAT's custom_mode with pymavlink's table (ArduCopter/mode.h)
    by_number = mavutil.mode_mapping_bynumber(mavutil.mavlink.MAV_TYPE_QUADROTOR)
    assert set(COPTER_MODES) == set(CopterMode)
    assert all(by_number[number] == mode for mode, number in COPTER_MODES.items())


def test_px4_modes_round_trip_through_the_heartbeat_custom_mode():
    assert set(PX4_MODES) == set(Px4Mode)
    for mode, (main, sub) in PX4_MODES.items():
        name = px4_mode_name(px4_custom_mode(main, sub))
        assert name is mode and name == mode.value
    assert Px4Mode.AUTO_PRECLAND == "AUTO.PRECLAND" and "AUTO.LAND" in PX4_MODES


def test_modes_and_states_read_as_their_names_in_logs_and_json():
    record = {"state": SupervisorState.DESCEND, "mode": ModeRole.LAND, "px4": Px4Mode.AUTO_LAND}
    assert json.dumps(record) == '{"state": "DESCEND", "mode": "LAND", "px4": "AUTO.LAND"}'
    assert f"{SupervisorState.HOLD} {CopterMode.GUIDED} {Px4Mode.OFFBOARD}" == "HOLD GUIDED OFFBOARD"
    assert "%s -> %s" % (ModeRole.GUIDED, Px4Mode.AUTO_LOITER) == "GUIDED -> AUTO.LOITER"  # noqa: UP031 (as logging formats)
    assert {ModeRole.GUIDED: 1}["GUIDED"] == 1 and {"AUTO.RTL": 2}[Px4Mode.AUTO_RTL] == 2
