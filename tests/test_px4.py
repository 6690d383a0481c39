"""PX4 dialect: MavlinkLink against the simulated PX4 (and ArduCopter for `auto`), lockstep over UDP loopback.

Pins the PX4 rules of docs/execution.md: no OFFBOARD request before the setpoint stream runs, the
stream never pauses longer than COM_OF_LOSS_T while the companion is in control (HOLD included), a
pilot switch out of OFFBOARD hands back (and the zero stream is offered again, so OFFBOARD can be given
back; never after the companion's final hold), `auto` picks the dialect from the HEARTBEAT, an autopilot of
the other dialect is never commanded, an offline dry run logs its setpoints, and the simulated PX4 refuses
OFFBOARD without a stream and fails safe when it stops.
"""

import functools
import logging
import math

import numpy as np
import pytest
from lockstep_rig import DT_S
from pymavlink.dialects.v20 import ardupilotmega as M

from evland3d.config import SimVehicleConfig
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.execution.mavlink_messages import px4_custom_mode, px4_mode_name
from evland3d.sim.autopilot import UdpAutopilotServer, make_sim_autopilot
from evland3d.sim.autopilot.px4 import COM_OF_LOSS_T_S, SimPX4
from evland3d.sim.vehicle import Vehicle


def gcs_set_mode(r, name):
    """A ground station / RC switch (system 255) changing the PX4 mode."""
    main, sub = {"POSCTL": (3, 0), "AUTO.LOITER": (4, 3), "OFFBOARD": (6, 0)}[name]
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0
    )
    (decoded,) = M.MAVLink(None).parse_buffer(msg.pack(gcs))
    r.ap.handle(decoded, r.t)


@pytest.fixture
def rig(rig):
    """The shared lockstep rig (tests/conftest.py), PX4 unless a test names another ``kind``."""
    return functools.partial(rig, kind="px4")


def enter_offboard(r):
    r.run(0.5)  # heartbeats both ways
    assert r.link.request_mode("GUIDED", r.t)
    assert r.run_until(lambda: r.link.in_guided, 3.0), r.link.autopilot_mode
    assert r.ap.px4_mode == "OFFBOARD"


def max_gap(times):
    return max(np.diff(times)) if len(times) > 1 else math.inf


def test_px4_custom_mode_packing():
    assert px4_custom_mode(6) == 6 << 16
    assert px4_custom_mode(4, 6) == (6 << 24) | (4 << 16)
    assert px4_mode_name(px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(3, 1)) == "POSCTL"  # POSCTL sub modes are POSCTL variants
    assert px4_mode_name(px4_custom_mode(4, 42)) == "PX4:4.42"


def test_heartbeat_reports_px4_mode_names_and_roles(rig):
    r = rig()
    r.run(0.5)
    assert r.link.reported_autopilot == M.MAV_AUTOPILOT_PX4
    assert r.link.autopilot_mode == "AUTO.LOITER" and r.link.mode == "AUTO.LOITER"
    assert not r.link.in_guided and r.link.armed
    enter_offboard(r)
    assert r.link.autopilot_mode == "OFFBOARD" and r.link.mode == "GUIDED"
    assert r.link.request_mode("LAND", r.t)
    assert r.run_until(lambda: r.link.mode == "LAND", 2.0)
    assert r.link.autopilot_mode == "AUTO.LAND" and r.ap.px4_mode == "AUTO.LAND"


def test_no_offboard_request_before_the_stream_runs(rig):
    r = rig()
    r.run(0.5)
    t_req = r.t
    assert r.link.request_mode("GUIDED", r.t)  # queued, not sent
    r.run(0.02)
    assert r.set_mode_cmds() == []
    assert r.run_until(lambda: r.link.in_guided, 3.0)
    ((t_cmd, cmd),) = r.set_mode_cmds()
    assert (cmd.param2, cmd.param3) == (6, 0)  # OFFBOARD as main/sub mode (Commander.cpp)
    # the zero-velocity stream is offered from the first HEARTBEAT of the armed vehicle (``_offer_stream``)
    stream = r.times("SET_POSITION_TARGET_LOCAL_NED")
    before = [t for t in stream if t < t_cmd]
    assert before[0] < t_req
    assert before and t_cmd - before[0] >= r.link.offboard_warmup_s - 1e-9
    assert len(before) / (t_cmd - before[0]) > 2.0  # PX4 wants > 2 Hz before the switch
    assert max_gap(before) < 0.5
    assert r.link.ack("DO_SET_MODE").accepted


def test_sim_px4_refuses_offboard_without_a_stream(rig):
    r = rig()
    r.link_polled = False  # no companion: nothing feeds the offboard signal
    r.run(0.5)
    gcs_set_mode(r, "OFFBOARD")
    out = r.ap.outgoing(r.t)
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert any(
        b"Offboard" in bytes(m.text, "ascii") if isinstance(m.text, str) else b"Offboard" in m.text
        for m in out
        if m.get_type() == "STATUSTEXT"
    )
    r.run(0.1)
    assert r.ap.px4_mode == "AUTO.LOITER"


def test_stream_never_pauses_while_in_control_including_hold(rig):
    r = rig()
    enter_offboard(r)
    t_in = r.t

    def commanding(rr):  # the companion at 10 Hz, then frames stall (HOLD)
        if round(rr.t / DT_S) % 5 == 0:
            assert rr.link.send_velocity_body([0.2, 0.0, 0.0], 0.0, rr.t)

    r.run(2.0, commanding)
    r.run(3.0)  # no command at all: only poll() runs
    r.run(1.0, lambda rr: rr.link.hold(rr.t) if round(rr.t / DT_S) % 25 == 0 else None)  # sparse holds
    stream = r.times("SET_POSITION_TARGET_LOCAL_NED", since=t_in)
    assert max_gap(stream) <= r.link.keepalive_s + DT_S + 1e-9 < COM_OF_LOSS_T_S
    assert r.ap.px4_mode == "OFFBOARD" and r.link.in_guided  # no offboard-loss failsafe
    assert r.link.stats["tx_keepalive"] > 0
    assert np.linalg.norm(r.ap.vehicle.velocity_world[:2]) < 0.02  # the keepalive is a hold, not the old command


def test_sim_px4_fails_safe_when_the_stream_stops(rig):
    r = rig()
    enter_offboard(r)
    r.link_polled = False  # the companion dies: nothing more is sent
    assert r.run_until(lambda: r.ap.px4_mode != "OFFBOARD", 3.0)
    assert r.ap.px4_mode == "POSCTL"  # COM_OBL_RC_ACT default: Position mode
    t_last = r.times("SET_POSITION_TARGET_LOCAL_NED")[-1]
    assert COM_OF_LOSS_T_S <= r.t - t_last <= COM_OF_LOSS_T_S + 2 * DT_S
    r.run(1.0)
    assert np.linalg.norm(r.ap.vehicle.velocity_world) < 0.05


def _offered_after(r, t_s):
    """The SET_POSITION_TARGET_LOCAL_NED messages the autopilot handled after ``t_s``: (times, messages)."""
    got = [(t, m) for t, m in r.got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t > t_s]
    return [t for t, _ in got], [m for _, m in got]


def _check_offered_zero_stream(r, t_s):
    """From ``t_s`` on: a zero-velocity stream (a hold, never the caller's last setpoint) at PX4's rate."""
    times, msgs = _offered_after(r, t_s)
    assert times and max_gap(times) <= r.link.keepalive_s + DT_S + 1e-9 < COM_OF_LOSS_T_S
    assert all((m.vx, m.vy, m.vz, m.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for m in msgs)


def test_pilot_switch_out_of_offboard_hands_back_and_the_pilot_can_give_offboard_back(rig):
    """The pilot takes POSCTL while the companion flies: the link hands back (the caller's setpoints are
    refused, its last one forgotten) and offers the zero-velocity stream again, so the pilot's switch back
    to OFFBOARD is accepted and starts with a hold. Was: after a hand-back the stream stayed off, PX4
    refused OFFBOARD ("Switching to Offboard is currently not available": offboardCheck.cpp wants a
    setpoint within COM_OF_LOSS_T) and the companion could never be given the vehicle again, while it
    asked the pilot for OFFBOARD. The offered setpoints move nothing in POSCTL (PX4 publishes a setpoint
    only in OFFBOARD, mavlink_receiver.cpp)."""
    r = rig()
    enter_offboard(r)

    def commanding(rr):  # until the link hears the pilot's mode: refused from then on
        rr.link.send_velocity_body([0.1, 0, 0], 0.0, rr.t)

    r.run(0.5, commanding)
    gcs_set_mode(r, "POSCTL")
    assert r.run_until(lambda: not r.link.in_guided, 2.0, commanding)
    t_seen = r.t
    assert not r.link.send_velocity_body([0.1, 0, 0], 0.0, r.t)
    assert "not OFFBOARD" in r.link.refused[-1].reason
    r.run(0.1)  # the caller's last setpoint is 0.1 s old: the keep-alive would still repeat it in OFFBOARD
    assert r.link.setpoint_stream_active and r.ap.px4_mode == "POSCTL"
    n_acks = len(r.link.acks)
    gcs_set_mode(r, "OFFBOARD")
    assert r.ap.px4_mode == "OFFBOARD", r.ap.px4_mode  # the offboard signal is there: accepted
    assert r.run_until(lambda: r.link.in_guided, 1.5)
    r.run(1.0)  # OFFBOARD given back, nothing commanded yet: the stream is a hold
    _check_offered_zero_stream(r, t_seen + DT_S)
    assert np.linalg.norm(r.ap.vehicle.velocity_world[:2]) < 0.03
    assert len(r.link.acks) == n_acks  # the link asked for nothing: OFFBOARD was the pilot's
    assert r.link.send_velocity_body([0.1, 0, 0], 0.0, r.t)  # the companion commands again


def test_after_a_link_blip_and_px4s_failsafe_the_pilot_can_give_offboard_back(rig):
    """The link is cut for 2 s in OFFBOARD: the stream stops reaching PX4, its offboard-loss failsafe takes
    POSCTL (COM_OBL_RC_ACT); the link back, the link hands back and offers the zero stream again, so the
    pilot's OFFBOARD is accepted. Was: one blip ended the companion's part in the flight (OFFBOARD refused
    for good). A real PX4 returns to OFFBOARD by itself once the signal is back, its user intended mode
    being still OFFBOARD (failsafe.cpp: the mode fallback clears when its condition does); the simulated
    one waits for the pilot."""
    r = rig()
    enter_offboard(r)
    port = r.port
    r.server.close()
    r.server = None
    assert r.run_until(lambda: r.ap.px4_mode == "POSCTL", 2.0)  # PX4's failsafe after COM_OF_LOSS_T
    r.run(0.5)
    r.server = UdpAutopilotServer(r.ap, port=port)
    assert r.run_until(lambda: r.link.link_ok(r.t) and r.link.autopilot_mode == "POSCTL", 2.0)
    t_back = r.t
    r.run(0.5)
    _check_offered_zero_stream(r, t_back)
    gcs_set_mode(r, "OFFBOARD")
    assert r.ap.px4_mode == "OFFBOARD"
    assert r.run_until(lambda: r.link.in_guided, 1.5)


def test_after_the_final_hold_nothing_restarts_the_stream_not_even_offboard_given_back(rig):
    """``final_hold`` (the companion stops for good: the zero setpoint, Hold, the stream stopped), then a GCS
    switches back to OFFBOARD at once (PX4 still has the offboard signal: accepted; the same HEARTBEAT as a
    Hold PX4 refused): the link streams nothing more, so PX4's offboard-loss failsafe (COM_OBL_RC_ACT) has
    the vehicle after COM_OF_LOSS_T. Was: a HEARTBEAT in OFFBOARD restarted the stream, and a companion
    that had stopped kept PX4 in OFFBOARD on zero setpoints for as long as its link was polled."""
    r = rig()
    enter_offboard(r)
    assert r.link.final_hold(r.t)
    t_end = r.t
    assert r.run_until(lambda: r.ap.px4_mode == "AUTO.LOITER", 0.5)
    gcs_set_mode(r, "OFFBOARD")
    assert r.ap.px4_mode == "OFFBOARD"  # the signal is younger than COM_OF_LOSS_T
    assert r.run_until(lambda: r.ap.px4_mode != "OFFBOARD", 2.5)
    r.run(1.5)
    assert r.ap.px4_mode == "POSCTL"  # PX4's failsafe, not a companion that has stopped
    assert not r.link.setpoint_stream_active
    assert r.times("SET_POSITION_TARGET_LOCAL_NED", since=t_end + 2 * DT_S + 1e-9) == []  # the hold: a tick late


def test_no_stream_is_offered_to_a_disarmed_vehicle_after_a_hand_back(rig):
    """The offer again after a hand-back keeps the rule of the first one: only to an armed vehicle."""
    r = rig()
    enter_offboard(r)
    gcs_set_mode(r, "POSCTL")
    assert r.run_until(lambda: not r.link.in_guided, 2.0)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    kill = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    (decoded,) = M.MAVLink(None).parse_buffer(kill.pack(gcs))
    r.ap.handle(decoded, r.t)
    assert r.run_until(lambda: not r.link.armed, 1.5)
    t_heard = r.t
    r.run(1.5)
    assert not r.link.setpoint_stream_active
    assert _offered_after(r, t_heard + DT_S) == ([], [])


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_auto_picks_the_dialect_from_the_heartbeat(rig, kind):
    r = rig(kind=kind, autopilot="auto")
    assert r.link.dialect is None
    assert not r.link.request_mode("GUIDED", r.t)  # no HEARTBEAT yet: refused
    r.run(0.5)
    assert r.link.dialect == kind
    if kind == "ardupilot":
        r.link.request_mode("LOITER", r.t)
        assert r.run_until(lambda: r.link.mode == "LOITER", 2.0)
    assert r.link.request_mode("GUIDED", r.t)
    assert r.run_until(lambda: r.link.in_guided, 3.0)
    (_, cmd), *_ = [c for c in r.set_mode_cmds() if c[1].param2 in (4, 6)]
    assert cmd.param2 == (6 if kind == "px4" else 4)


@pytest.mark.parametrize(("kind", "configured"), [("px4", "ardupilot"), ("ardupilot", "px4")])
def test_dialect_contradicting_the_heartbeat_refuses_everything(rig, kind, configured, caplog):
    """An autopilot of the other dialect than configured, in what is its companion mode (PX4 OFFBOARD,
    ArduPilot GUIDED): the link refuses every command, reports no mode role (``in_guided`` false, so the
    companion commands nothing, as in a mode the pilot chose: tests/test_onboard_faults.py), streams and
    offers nothing, and says why once (ERROR). Was: ``in_guided`` was true (PX4's OFFBOARD read by its
    role on an ArduPilot link, ArduPilot's GUIDED on a PX4 link), so the companion committed and flew on
    to ALIGN, every setpoint refused; and PX4 HEARTBEATs on an ArduPilot link ran the PX4 stream rules
    ("setpoints offered", a hand-back) for a stream that never went out."""
    caplog.set_level(logging.INFO, logger="evland3d.execution.mavlink_link")
    r = rig(kind=kind, autopilot=configured, ap_kw={"initial_mode": "OFFBOARD"} if kind == "px4" else None)
    r.run(0.3)

    def said():  # the link's own lines about it (not the refusals of the commands tried below)
        lines = [(rec.levelno, rec.getMessage()) for rec in caplog.records]
        return [(level, text) for level, text in lines if "refusing every command" in text]

    assert [level for level, _ in said()] == [logging.ERROR] and f"configured for {configured}" in said()[0][1]
    own = "OFFBOARD" if kind == "px4" else "GUIDED"
    assert r.link.link_ok(r.t) and r.link.armed and r.link.autopilot_mode == own
    assert not r.link.in_guided and r.link.mode == f"{own} (wrong dialect)"
    assert f"configured for {configured}" in r.link.dialect_problem
    assert not r.link.setpoint_stream_active
    assert not r.link.request_mode("GUIDED", r.t)
    assert not r.link.send_velocity_body([0.0, 0.0, 0.0], 0.0, r.t)
    assert "configured for" in r.link.refused[-1].reason
    assert not r.link.send_landing_target(0.0, 0.0, 1.0, r.t)
    assert r.link.final_hold(r.t) is False  # not the companion's mode: left alone
    r.run(1.5)
    assert not r.link.setpoint_stream_active
    assert [m for _, m in r.got if m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "LANDING_TARGET")] == []
    assert r.set_mode_cmds() == []
    assert len(said()) == 1  # once, for every HEARTBEAT since
    assert not [rec.getMessage() for rec in caplog.records if "PX4:" in rec.getMessage()]


def test_auto_refuses_an_autopilot_that_is_neither_ardupilot_nor_px4(rig, caplog):
    """``auto`` and a HEARTBEAT of another autopilot (here: MAV_AUTOPILOT_GENERIC in ArduCopter's GUIDED
    numbering): no dialect, no role, every command refused, said once. Was: said nothing, and its mode
    read with ArduCopter's names made ``in_guided`` true."""
    caplog.set_level(logging.ERROR, logger="evland3d.execution.mavlink_link")
    r = rig(kind="ardupilot", autopilot="auto")
    build = r.ap._build

    def generic(name, now_s):
        msg = build(name, now_s)
        if name == "HEARTBEAT":
            msg.autopilot = M.MAV_AUTOPILOT_GENERIC
        return msg

    r.ap._build = generic
    r.run(0.5)
    assert r.link.dialect is None and "neither ArduPilot nor PX4" in r.link.dialect_problem
    assert r.link.armed and not r.link.in_guided and r.link.mode == "GUIDED (wrong dialect)"
    assert not r.link.send_velocity_body([0.0, 0.0, 0.0], 0.0, r.t)
    assert len([rec for rec in caplog.records if "neither ArduPilot nor PX4" in rec.getMessage()]) == 1


def test_an_offline_px4_dry_run_logs_the_setpoints_it_would_send():
    """``onboard --dry-run`` without a flight controller, ``execution.autopilot: px4``: every setpoint is
    logged (would send), as the ArduPilot dry run logs its own: in MAV_FRAME_BODY_NED, the heading frame it
    was given in (no ATTITUDE will come to rotate it to LOCAL_NED). Was: every horizontal one refused
    ("no ATTITUDE yet"), so the dry run's log showed no landing at all."""
    link = MavlinkLink(None, dry_run=True, autopilot="px4")
    try:
        assert link.request_mode("GUIDED", 0.0)
        assert link.send_velocity_body([0.2, -0.1, 0.3], 0.1, 0.1)
        assert link.hold(0.2)
        assert not link.send_velocity_body([0.3, 0.0, 0.0], 0.0, 0.3)  # the limits hold offline too
        sps = [c.fields for c in link.sent if c.name == "SET_POSITION_TARGET_LOCAL_NED"]
        assert [f["coordinate_frame"] for f in sps] == [M.MAV_FRAME_BODY_NED] * 2
        assert np.array([(f["vx"], f["vy"], f["vz"], f["yaw_rate"]) for f in sps]) == pytest.approx(
            np.array([(0.2, -0.1, 0.3, 0.1), (0.0, 0.0, 0.0, 0.0)])
        )
        assert link.stats["refused"] == 1 and "over limit" in link.refused[-1].reason
    finally:
        link.close()


@pytest.mark.parametrize("yaw_rad", [0.0, math.pi / 2])
def test_body_velocity_moves_the_px4_vehicle_along_its_heading(rig, yaw_rad):
    r = rig(yaw_rad=yaw_rad)
    enter_offboard(r)
    p0 = r.ap.vehicle.position_world
    r.run(
        3.0, lambda rr: rr.link.send_velocity_body([0.25, 0.0, 0.0], 0.0, rr.t) if round(rr.t / DT_S) % 5 == 0 else None
    )
    d = r.ap.vehicle.position_world - p0
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])  # world NWU, yaw CCW
    assert float(d[:2] @ heading) > 0.5 and abs(float(d[:2] @ [-heading[1], heading[0]])) < 0.05
    sp = [m for t, m in r.got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1]
    assert sp.coordinate_frame == M.MAV_FRAME_LOCAL_NED and sp.type_mask == 0b0000_0101_1100_0111


def test_sim_px4_drops_frames_it_does_not_take(rig):
    r = rig()
    r.link_polled = False  # no offered stream: the only setpoint PX4 sees is the one below
    r.run(0.5)
    enc = M.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_BODY_OFFSET_NED, 0b0000_0101_1100_0111, 0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0
    )
    (decoded,) = M.MAVLink(None).parse_buffer(msg.pack(enc))
    r.ap.handle(decoded, r.t)
    assert r.ap.last_offboard_signal_s == -math.inf  # not an offboard signal
    r.link_polled = True
    r.run(0.1)
    assert any("coordinate frame 9" in s[2] for s in r.link.statustexts)


def test_precision_landing_on_px4_lands_on_the_target(rig):
    r = rig(precision_landing=True)
    enter_offboard(r)
    target = np.array([0.6, -0.3, 0.0])  # world NWU, flat ground at z = 0

    def each(rr):
        if round(rr.t / DT_S) % 5:
            return
        v = rr.ap.vehicle
        p, s = v.position_world, v.state
        from evland3d.geometry.frames import rotation_world_body

        rel_body = rotation_world_body(s.roll_rad, s.pitch_rad, s.yaw_rad).T @ (target - p)  # FRD
        ax = math.atan2(rel_body[1], rel_body[2])
        ay = math.atan2(-rel_body[0], rel_body[2])
        rr.link.send_landing_target(ax, ay, float(np.linalg.norm(rel_body)), rr.t)

    r.run(0.2, each)
    assert r.link.request_mode("LAND", r.t)
    assert r.run_until(lambda: r.ap.px4_mode == "AUTO.PRECLAND", 1.0, each)
    assert r.run_until(lambda: r.ap.land_complete, 20.0, each)
    lt = [m for t, m in r.got if m.get_type() == "LANDING_TARGET"][-1]
    assert lt.position_valid == 1 and lt.frame == M.MAV_FRAME_LOCAL_NED
    assert np.linalg.norm(r.ap.vehicle.position_world[:2] - target[:2]) < 0.1


def test_factory_and_px4_sim_arming():
    v = Vehicle(SimVehicleConfig(), [0.0, 0.0, 0.0])
    ap = make_sim_autopilot("px4", v)
    assert isinstance(ap, SimPX4) and not ap.armed and ap.px4_mode == "AUTO.LOITER"
    hb = ap._build("HEARTBEAT", 0.0)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.custom_mode == px4_custom_mode(4, 3)
    with pytest.raises(ValueError):
        make_sim_autopilot("betaflight", v)


def test_dry_run_against_px4_shows_the_stream_and_the_offboard_request_but_sends_nothing(rig):
    r = rig(dry_run=True)
    r.run(0.5)
    assert r.link.request_mode("GUIDED", r.t)
    r.run(2.0)
    names = [(c.name, c.fields.get("command_name")) for c in r.link.sent]
    assert ("SET_POSITION_TARGET_LOCAL_NED", None) in names
    assert ("COMMAND_LONG", "MAV_CMD_DO_SET_MODE") in names
    first_sp = next(c.time_s for c in r.link.sent if c.name == "SET_POSITION_TARGET_LOCAL_NED")
    t_mode = next(c.time_s for c in r.link.sent if c.name == "COMMAND_LONG")
    assert t_mode - first_sp >= r.link.offboard_warmup_s - 1e-9
    assert r.times("SET_POSITION_TARGET_LOCAL_NED") == [] and r.set_mode_cmds() == []  # nothing written
    assert r.ap.px4_mode == "AUTO.LOITER"


def test_pymavlink_decodes_the_px4_heartbeat_modes_as_we_pack_them():
    """An independent decoder (pymavlink's interpret_px4_mode) reads the packed custom_mode the same way."""
    from pymavlink import mavutil

    from evland3d.execution.mavlink_messages import PX4_MODES

    theirs = {
        "AUTO.TAKEOFF": "TAKEOFF",
        "AUTO.LOITER": "LOITER",
        "AUTO.MISSION": "MISSION",
        "AUTO.RTL": "RTL",
        "AUTO.LAND": "LAND",
    }
    for name, (main, sub) in PX4_MODES.items():
        if name in ("AUTO.READY", "AUTO.PRECLAND"):
            continue  # pymavlink has no name for these
        decoded = mavutil.interpret_px4_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(main, sub))
        assert decoded == theirs.get(name, name)


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_a_precision_descent_taken_back_holds_in_the_companions_mode(rig, kind):
    """Precision landing, the supervisor's reaction to a lost track, stale frames or a falling belief in
    LAND (tests/test_precision_landing.py): GUIDED asked back, then hold setpoints. ArduPilot: LAND ->
    GUIDED. PX4: AUTO.PRECLAND -> OFFBOARD at once (the link's stream ran on through AUTO.PRECLAND, so
    PX4's offboard signal is there and no warm-up is waited for); the descent stops."""
    r = rig(kind=kind, precision_landing=True, start=(0.0, 0.0, 4.0))
    r.run(0.5)
    assert r.link.request_mode("GUIDED", r.t)
    assert r.run_until(lambda: r.link.in_guided, 3.0)

    def target_below(rr):  # the target straight below, at the camera's 10 Hz
        if round(rr.t / DT_S) % 5 == 0:
            rr.link.send_landing_target(0.0, 0.0, 0.0, rr.t)

    r.run(0.3, target_below)
    assert r.link.request_mode("LAND", r.t)
    assert r.run_until(lambda: r.link.mode == "LAND", 2.0, target_below)
    z_land = r.ap.vehicle.position_world[2]
    r.run(1.5, target_below)
    assert r.ap.vehicle.position_world[2] < z_land - 0.2  # descending in LAND
    t_back = r.t
    assert r.link.request_mode("GUIDED", r.t)  # the track is lost: take it back ...
    assert r.run_until(lambda: r.link.in_guided, 2.0)
    t_cmd, cmd = next((t, m) for t, m in r.set_mode_cmds() if t >= t_back)
    assert t_cmd <= t_back + 2 * DT_S and cmd.param2 == (6 if kind == "px4" else 4)  # sent at once
    r.run(1.5, lambda rr: rr.link.hold(rr.t) if round(rr.t / DT_S) % 5 == 0 else None)  # ... and hold
    assert abs(r.ap.vehicle.velocity_world[2]) < 0.03 and r.link.in_guided
    if kind == "px4":
        assert r.ap.px4_mode == "OFFBOARD"


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_the_final_hold_leaves_a_mode_the_pilot_chose_alone(rig, kind):
    """The companion stops (CompanionStep.failsafe -> final_hold) after the pilot took over: nothing is sent,
    no mode asked for (ArduPilot LOITER / PX4 POSCTL stays); in the companion's mode it holds."""
    r = rig(kind=kind)
    r.run(0.5)
    assert r.link.request_mode("GUIDED", r.t)
    assert r.run_until(lambda: r.link.in_guided, 3.0)
    if kind == "px4":
        gcs_set_mode(r, "POSCTL")
    else:
        r.ap.handle(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_LOITER), r.t)
    assert r.run_until(lambda: not r.link.in_guided, 2.0)
    n_cmds, n_sp = len(r.set_mode_cmds()), len(r.times("SET_POSITION_TARGET_LOCAL_NED"))
    assert r.link.final_hold(r.t) is False
    r.run(0.5)
    assert len(r.set_mode_cmds()) == n_cmds and len(r.times("SET_POSITION_TARGET_LOCAL_NED")) == n_sp
    assert r.link.autopilot_mode == ("POSCTL" if kind == "px4" else "LOITER")
