"""The one piece of code that talks to a flight controller (ArduPilot or PX4, real or simulated) over MAVLink 2.

:class:`MavlinkLink` owns a pymavlink connection and is driven by its caller's
loop: :meth:`MavlinkLink.poll` (non-blocking) reads everything pending, updates
the autopilot state it tracks and sends the companion's HEARTBEAT; the command
methods build messages with :class:`~evland3d.execution.mavlink_messages.CompanionEncoder`
and write them. It is stateful and not thread-safe: one thread calls it.

Clock: every ``now_s`` is seconds on the caller's clock (``time.monotonic()``
onboard, simulated time in tests), the same clock as the image timestamps
given to :meth:`MavlinkLink.attitude_at`. Command methods take ``now_s`` as an
optional keyword; without it they use the time of the last ``poll``.

Frames (docs/design.md): velocity setpoints are body FRD (forward, right, down) in
MAV_FRAME_BODY_OFFSET_NED, which ArduPilot rotates by the heading only. The
telemetry kept here is MAVLink's own: ATTITUDE roll/pitch/yaw (yaw clockwise
from north, NED) and LOCAL_POSITION_NED (``LocalPosition.position_world`` gives
the NWU world frame, ``(x, -y, -z)``).

Safety (this is the last check before a setpoint reaches the vehicle):

- :meth:`send_velocity_body` refuses (returns False, logs, sends nothing) a
  non-finite component and any component beyond the limits given at
  construction (horizontal norm ``v_xy_max_mps``, ``|v_z| <= v_z_max_mps``,
  ``|yaw_rate| <= yaw_rate_max_rps``). It never clips: the caller saturates.
- It also refuses while the autopilot is not in GUIDED (from its last
  HEARTBEAT) or the link is not ok (no autopilot HEARTBEAT within
  ``link_timeout_s``). ArduPilot's GUID_TIMEOUT stops the vehicle when
  setpoints stop coming.
- Incoming traffic is filtered: garbage, truncated frames, unknown message ids,
  messages from other systems and from components other than the autopilot
  are counted in :attr:`MavlinkLink.stats` and skipped; nothing received can
  raise out of :meth:`poll`. The first autopilot HEARTBEAT fixes its identity
  (MAV_TYPE, MAV_AUTOPILOT): a later one from the autopilot's ids claiming
  another is counted (``stats["identity_mismatch"]``) and ignored, never a mode
  change or another dialect (signing, below, is what keeps forgers out).
- What arrives is logged through one rate limit (``MavlinkLink._warn``: the
  first of a kind, then one per 5 s with a count of those not shown), each line
  escaped to one line (:func:`evland3d.inputs.one_line`): a STATUSTEXT cannot
  forge a line of ours or send a terminal escape. pymavlink's own prints go to
  the debug log.
- Optional MAVLink 2 signing (``signing_key_file``): outgoing messages are
  signed; incoming unsigned or wrongly signed ones are rejected (only
  RADIO_STATUS may come unsigned). The signature is checked before the replay
  timestamp is recorded, so a forged packet cannot block the genuine stream
  (pymavlink's own check records it first).

Dialects (``autopilot``): ``"ardupilot"`` (default), ``"px4"`` or ``"auto"`` (from the
``autopilot`` field of the first flight-controller HEARTBEAT: MAV_AUTOPILOT_PX4 or
MAV_AUTOPILOT_ARDUPILOTMEGA; until then every command is refused). A configured dialect
that the HEARTBEAT contradicts refuses every command and reports no mode role
(:attr:`MavlinkLink.dialect_problem` says why; ``in_guided`` is false, so the companion
commands nothing, as in a mode the pilot chose). The mode roles of
:mod:`evland3d.execution.link` map to GUIDED / LAND on ArduPilot and to OFFBOARD /
AUTO.LAND (AUTO.PRECLAND with ``precision_landing``) on PX4; :attr:`MavlinkLink.mode`
reports the role name ("GUIDED", "LAND") for those and the autopilot's own name
otherwise, :attr:`MavlinkLink.autopilot_mode` always the autopilot's own name.

PX4 (docs/execution.md has the table of PX4 behaviour and its sources):

- PX4 leaves OFFBOARD when setpoints stop for COM_OF_LOSS_T (1 s) and refuses
  to enter it without a recent one. So from ``request_mode("GUIDED")`` until the
  vehicle leaves OFFBOARD for a mode the link did not ask for (the pilot took
  over, a failsafe), :meth:`poll` keeps a setpoint stream alive: when no setpoint
  went out for ``keepalive_s`` it re-sends the caller's last one (if younger than
  ``setpoint_repeat_s`` and the vehicle is in OFFBOARD) or a zero velocity (hold).
  The OFFBOARD request itself goes out only once that stream has run for
  ``offboard_warmup_s``; until then ``request_mode`` queues it. The stream also
  starts whenever the HEARTBEAT reports OFFBOARD, and is offered (zero velocity)
  to an armed vehicle until it has first been in OFFBOARD, so that the pilot can
  switch to OFFBOARD at all (PX4 uses no setpoint outside OFFBOARD). It pauses
  while the link is down (then PX4's own offboard-loss failsafe, COM_OBL_RC_ACT,
  has the vehicle). The caller must ``poll`` at least every ``keepalive_s`` (the onboard
  loop does, a stalled camera included: ``execution.frame_wait``).
- Velocity setpoints go out in MAV_FRAME_LOCAL_NED, rotated from the body
  heading frame by the last ATTITUDE yaw (every PX4 version takes LOCAL_NED the
  same way; BODY_NED means different rotations across versions and
  BODY_OFFSET_NED is refused). A non-zero setpoint before any ATTITUDE is refused.
- LANDING_TARGET goes out with position_valid = 1 in MAV_FRAME_LOCAL_NED (the
  target's position: the line of sight rotated by the attitude at the image time,
  times the distance, plus LOCAL_POSITION_NED), the only form PX4 turns into a
  landing target pose; refused without attitude or position.

Dry run (``dry_run=True``): commands are checked, logged ("dry-run: would
send ...") and appended to :attr:`MavlinkLink.sent`, but never written. With a
url the link still connects, reads telemetry and sends its HEARTBEAT (needed
for ``udpout`` peers to start streaming, and harmless: it commands nothing);
with ``url=None`` it works offline, and the GUIDED / link checks, which need
an autopilot, are skipped.

Modules: :mod:`.link` (the class), :mod:`.options` (its arguments' checks and its arguments from
a Config), :mod:`.px4` (its PX4 dialect), :mod:`.connection` (url handling), :mod:`.signing`
(MAVLink 2 signing), :mod:`.telemetry` (the records it keeps).
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before mavutil is imported: it picks v1/v2 from this at import time

from evland3d.execution.mavlink_link.connection import LinkError  # noqa: E402
from evland3d.execution.mavlink_link.link import (  # noqa: E402
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    STREAM_MESSAGES,
    MavlinkLink,
)
from evland3d.execution.mavlink_link.options import link_options  # noqa: E402
from evland3d.execution.mavlink_link.signing import UNSIGNED_ALLOWED, load_signing_key  # noqa: E402
from evland3d.execution.mavlink_link.telemetry import (  # noqa: E402
    Ack,
    Attitude,
    LocalPosition,
    RangeReading,
    Refusal,
    SentCommand,
)

__all__ = [
    "MAV_COMP_ID_AUTOPILOT1",
    "MAV_COMP_ID_ONBOARD_COMPUTER",
    "STREAM_MESSAGES",
    "UNSIGNED_ALLOWED",
    "Ack",
    "Attitude",
    "LinkError",
    "LocalPosition",
    "MavlinkLink",
    "RangeReading",
    "Refusal",
    "SentCommand",
    "link_options",
    "load_signing_key",
]
