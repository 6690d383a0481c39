"""The :class:`MavlinkLink` class (see the package docstring)."""

from __future__ import annotations

import logging
import math
import os
from collections import deque

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.config import MIN_TELEMETRY_HZ
from evland3d.execution.link import ModeRole
from evland3d.execution.mavlink_link.connection import LinkError, library_output_to_debug, open_connection
from evland3d.execution.mavlink_link.options import check_link_arguments
from evland3d.execution.mavlink_link.px4 import PX4_ROLE_OF, Px4Dialect
from evland3d.execution.mavlink_link.receive import TelemetryReceiver
from evland3d.execution.mavlink_link.signing import enable_signing, load_signing_key
from evland3d.execution.mavlink_link.telemetry import (
    Ack,
    Attitude,
    LocalPosition,
    RangeReading,
    Refusal,
    SentCommand,
    command_name,
)
from evland3d.execution.mavlink_messages import COPTER_MODES, CompanionEncoder, CopterMode, Px4Mode, px4_mode_name
from evland3d.inputs import one_line

logger = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1

#: streams asked for by :meth:`MavlinkLink.request_streams`
STREAM_MESSAGES = {
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "DISTANCE_SENSOR": mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR,
}

#: the link's per-message log lines (MavlinkLink._warn): after the first of a kind, at most one per this
#: many seconds (link clock), with the count of those not shown
_WARN_EVERY_S = 5.0
#: a telemetry stream the companion places frames with (ATTITUDE, LOCAL_POSITION_NED) silent this long (s, link
#: clock) is asked for again, at most this often (``MavlinkLink._keep_telemetry``)
TELEMETRY_SILENT_S = 1.0
#: still silent (or slower than half the rate asked for) this long: said once (WARNING), with the parameters to set
TELEMETRY_WARN_S = 5.0
_TOL = 1e-9  # a value saturated exactly at a limit passes despite rounding


def _kind_of(reason: str) -> str:
    """The kind of a refusal (its first two words: "over limit", "autopilot in", ...): a bounded
    ``_warn`` key, whatever values (a mode number the autopilot sent) the reason holds."""
    return " ".join(reason.split(":")[0].split()[:2])


def _identity_name(identity: tuple[int, int]) -> str:
    """``(MAV_TYPE, MAV_AUTOPILOT)`` as "type QUADROTOR, autopilot ARDUPILOTMEGA"."""
    names = []
    for enum, prefix, value in (("MAV_TYPE", "type", identity[0]), ("MAV_AUTOPILOT", "autopilot", identity[1])):
        entry = mavlink2.enums[enum].get(value)
        names.append(f"{prefix} {entry.name.removeprefix(enum + '_') if entry is not None else value}")
    return ", ".join(names)


_DIALECT_OF = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", mavlink2.MAV_AUTOPILOT_PX4: "px4"}


class MavlinkLink(TelemetryReceiver, Px4Dialect):
    """Companion-computer side of the MAVLink link to ArduPilot (stateful; one thread).

    url:              pymavlink connection string: ``udpout:127.0.0.1:14550`` (send to an address,
                      e.g. SITL or mavlink-router), ``udpin:127.0.0.1:14551`` (listen; the
                      wildcard ``0.0.0.0`` needs ``allow_any_bind=True``, port 0 (the system picks one,
                      read back as ``local_port``) ``allow_any_port=True``), ``tcp:127.0.0.1:5760``,
                      ``tcpin:HOST:PORT``, or a serial device ``/dev/ttyTHS1,921600``. None only
                      with ``dry_run`` (offline).
    system_id, component_id: our MAVLink ids (the vehicle's system id and ONBOARD_COMPUTER, 191,
                      as ArduPilot expects of a companion).
    target_system, target_component: the autopilot's ids; telemetry from anyone else is ignored.
    signing_key_file: MAVLink 2 signing key (32 raw bytes or 64 hex characters); None = unsigned.
    heartbeat_hz:     rate of our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER), sent from ``poll``.
    link_timeout_s:   ``link_ok`` needs an autopilot HEARTBEAT at most this old.
    dry_run:          log commands instead of sending them (see the module docstring).
    v_xy_max_mps, v_z_max_mps, yaw_rate_max_rps: setpoints beyond these are refused, not clipped.
    search_v_xy_max_mps: the horizontal bound of a search setpoint (``send_velocity_body(searching=True)``,
                      the spiral's), None: ``v_xy_max_mps``; every other setpoint keeps the landing's bound.
    attitude_buffer_s: how much ATTITUDE history ``attitude_at`` can look back on.
    telemetry_hz:     the rate ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR are asked for (SET_MESSAGE_INTERVAL)
                      once the autopilot's first HEARTBEAT came (``_keep_telemetry``).
    sent_maxlen:      bound of the ``sent`` and ``refused`` logs.
    """

    def __init__(
        self,
        url: str | None,
        system_id: int = 1,
        component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        signing_key_file: str | os.PathLike | None = None,
        heartbeat_hz: float = 1.0,
        link_timeout_s: float = 1.5,
        dry_run: bool = False,
        *,
        target_component: int = MAV_COMP_ID_AUTOPILOT1,
        v_xy_max_mps: float = 0.25,
        v_z_max_mps: float = 0.30,
        yaw_rate_max_rps: float = 0.5,
        search_v_xy_max_mps: float | None = None,
        allow_any_bind: bool = False,
        allow_any_port: bool = False,
        attitude_buffer_s: float = 2.0,
        sent_maxlen: int = 10000,
        autopilot: str = "ardupilot",
        precision_landing: bool = False,
        keepalive_s: float = 0.15,
        setpoint_repeat_s: float = 0.5,
        offboard_warmup_s: float = 1.2,
        telemetry_hz: float = 20.0,
    ):
        check_link_arguments(
            positive=dict(
                heartbeat_hz=heartbeat_hz,
                link_timeout_s=link_timeout_s,
                v_xy_max_mps=v_xy_max_mps,
                v_z_max_mps=v_z_max_mps,
                yaw_rate_max_rps=yaw_rate_max_rps,
                search_v_xy_max_mps=v_xy_max_mps if search_v_xy_max_mps is None else search_v_xy_max_mps,
                attitude_buffer_s=attitude_buffer_s,
                telemetry_hz=telemetry_hz,
            ),
            ids=dict(
                system_id=system_id,
                component_id=component_id,
                target_system=target_system,
                target_component=target_component,
            ),
            px4_periods=dict(
                keepalive_s=(keepalive_s, 0.45),
                setpoint_repeat_s=(setpoint_repeat_s, 0.9),
                offboard_warmup_s=(offboard_warmup_s, 10.0),
            ),
            url=url,
            dry_run=dry_run,
            autopilot=autopilot,
        )

        self.url = url
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_period_s = 1.0 / float(heartbeat_hz)
        self.link_timeout_s = float(link_timeout_s)
        self.dry_run = bool(dry_run)
        self.v_xy_max_mps = float(v_xy_max_mps)
        self.search_v_xy_max_mps = float(v_xy_max_mps if search_v_xy_max_mps is None else search_v_xy_max_mps)
        self.v_z_max_mps = float(v_z_max_mps)
        self.yaw_rate_max_rps = float(yaw_rate_max_rps)
        self.attitude_buffer_s = float(attitude_buffer_s)
        self.telemetry_hz = float(telemetry_hz)
        self.autopilot = autopilot
        self.precision_landing = bool(precision_landing)
        self.keepalive_s = float(keepalive_s)
        self.setpoint_repeat_s = float(setpoint_repeat_s)
        self.offboard_warmup_s = float(offboard_warmup_s)
        #: the dialect spoken: "ardupilot" / "px4"; None while ``autopilot="auto"`` waits for a HEARTBEAT
        self.dialect: str | None = None if autopilot == "auto" else autopilot
        if autopilot == "auto" and url is None:
            self.dialect = "ardupilot"  # offline dry run: no HEARTBEAT will come
        self.reported_autopilot: int | None = None  # MAV_AUTOPILOT of the last flight-controller HEARTBEAT
        self._dialect_problem: str | None = None
        self._init_px4_stream()
        self.encoder = CompanionEncoder(system_id, component_id, target_system, target_component)
        self._init_logs(sent_maxlen)
        self._init_autopilot_state()
        self._conn = None
        self._peer_close_reported = False
        self._datagrams = False
        self._open(signing_key_file, allow_any_bind, allow_any_port)

    @classmethod
    def for_config(
        cls, cfg, url: str | None, *, dry_run: bool = False, signing_key_file: str | os.PathLike | None = None
    ) -> MavlinkLink:
        """The companion's link as a :class:`~evland3d.config.Config` says: its dialect, precision landing and
        setpoint limits (:func:`~evland3d.execution.mavlink_link.options.link_options`). The one way
        ``onboard``, ``simulate`` and the ROS 2 node build it (the node built its own, without the dialect:
        ``execution.autopilot: px4`` under ROS 2 spoke ArduPilot's)."""
        from evland3d.execution.mavlink_link.options import link_options

        return cls(url, dry_run=dry_run, signing_key_file=signing_key_file, **link_options(cfg))

    def _init_px4_stream(self) -> None:
        """The PX4 setpoint stream's state (see the module docstring): off, nothing sent yet."""
        self._stream_on = False
        self._stream_since_s: float | None = None
        self._stream_count = 0  # setpoints written since the stream (re)started
        self._last_setpoint_s: float | None = None
        self._last_caller_setpoint: tuple[float, np.ndarray, float] | None = None  # (t, v_ned, yaw_rate)
        self._offboard_pending = False
        #: the vehicle has been in OFFBOARD under this link since its first HEARTBEAT or the last hand-back
        #: (a mode change then hands back; until then the zero stream is only offered, ``_offer_stream``)
        self._had_offboard = False
        self._handed_back = False  # control was handed back at least once (the offer's log line says "again")
        self._stopped_for_good = False  # ``final_hold`` ran: the companion commands nothing more

    def _init_logs(self, sent_maxlen: int) -> None:
        """The records of what was sent, refused and received, and the traffic counters: empty."""
        #: commands written (or, in dry run, that would have been): (time_s, name, fields)
        self.sent: deque[SentCommand] = deque(maxlen=sent_maxlen)
        #: commands refused by the safety checks: (time_s, name, reason)
        self.refused: deque[Refusal] = deque(maxlen=sent_maxlen)
        #: autopilot STATUSTEXTs: (time_s, severity, text)
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=200)
        self.acks: dict[int, Ack] = {}
        self.stats = {
            "rx": 0,
            "bad": 0,
            "bad_signature": 0,
            "unknown": 0,
            "foreign": 0,
            "other_component": 0,
            "identity_mismatch": 0,  # HEARTBEATs from the autopilot's ids with another type or autopilot
            "tx_heartbeats": 0,
            "tx_errors": 0,
            "rx_errors": 0,
            "tx_keepalive": 0,
            "tx_telemetry_requests": 0,  # SET_MESSAGE_INTERVAL rounds for the telemetry (``_keep_telemetry``)
            "refused": 0,  # every refusal (``refused`` keeps the last ``sent_maxlen``): the one count
        }
        self._loss_refusals: int | None = None  # refusals of the current link-loss episode (None: link ok)

    def _init_autopilot_state(self) -> None:
        """What the link knows of the autopilot and its clock: nothing before the first message."""
        self.last_heartbeat_s: float | None = None
        self.custom_mode: int | None = None
        self.base_mode: int = 0
        self.mav_type: int | None = None
        self._mode: str | None = None
        self._native_mode: str | None = None
        self._requested_native: str | None = None
        self.attitude: Attitude | None = None
        self.local_position: LocalPosition | None = None
        self.rangefinder: RangeReading | None = None
        self._attitudes: deque[Attitude] = deque(maxlen=5000)
        #: each telemetry message's last arrivals (link clock, s), by name (``telemetry_rx_s``, ``telemetry_rate_hz``)
        self._telemetry_arrivals: dict[str, deque[float]] = {}
        #: when the telemetry was last asked for (``_keep_telemetry``), None before; since when it is silent
        self._telemetry_asked_s: float | None = None
        self._telemetry_silent_since_s: float | None = None
        self._telemetry_warned = False
        self._now = 0.0
        self._t0: float | None = None
        self._next_heartbeat_s: float | None = None
        self._offsets: deque[tuple[float, float]] = deque()  # (rx time, now - boot), increasing offsets
        self._last_boot_s: float | None = None
        #: MavlinkLink._warn's state per kind: [time of the last line shown, lines not shown since, level]
        self._warned: dict[str, list] = {}
        self._identity: tuple[int, int] | None = None  # (MAV_TYPE, MAV_AUTOPILOT) of the autopilot's HEARTBEATs
        self._closed = False
        self._signing = False

    def _open(self, signing_key_file: str | os.PathLike | None, allow_any_bind: bool, allow_any_port: bool) -> None:
        """Open the connection to ``self.url`` (none offline) and set up signing; raises LinkError."""
        url = self.url
        if url is not None:
            key = load_signing_key(signing_key_file) if signing_key_file is not None else None
            self._conn = open_connection(url, self.system_id, self.component_id, allow_any_bind, allow_any_port)
            self._datagrams = isinstance(self._conn, mavutil.mavudp)
            if key is not None:
                enable_signing(self._conn, key)
                self._signing = True
            logger.info(
                "MAVLink link %s open (MAVLink 2%s%s), we are %d/%d, autopilot %d/%d",
                url,
                ", signed" if self._signing else "",
                ", DRY RUN" if self.dry_run else "",
                self.system_id,
                self.component_id,
                self.target_system,
                self.target_component,
            )
        elif signing_key_file is not None:
            load_signing_key(signing_key_file)  # still report a bad key file offline
        if url is None:
            logger.info("MAVLink link offline (dry run, no url)")

    # ------------------------------------------------------------------
    # state

    @property
    def connected(self) -> bool:
        return self._conn is not None and not self._closed

    @property
    def signing(self) -> bool:
        return self._signing

    @property
    def local_port(self) -> int | None:
        """The local UDP/TCP port (for udpin with port 0, or to aim test traffic at us); None for serial."""
        port = getattr(self._conn, "port", None)
        try:
            return port.getsockname()[1]
        except Exception:  # noqa: BLE001 - serial ports have no sockname
            return None

    @property
    def wire_protocol(self) -> str | None:
        """ "2.0" once connected (MAVLink 2 is enforced); None offline."""
        return getattr(self._conn, "WIRE_PROTOCOL_VERSION", None)

    @property
    def attitudes(self) -> tuple[Attitude, ...]:
        """The ATTITUDE history ``attitude_at`` interpolates in (oldest first, ``attitude_buffer_s`` long)."""
        return tuple(self._attitudes)

    @property
    def mode(self) -> str | None:
        """Flight mode from the autopilot's last HEARTBEAT, None before one: the role name ("GUIDED",
        "LAND") when the mode serves a role of the companion (ArduPilot GUIDED/LAND, PX4 OFFBOARD,
        AUTO.LAND/AUTO.PRECLAND), else the autopilot's own name (ArduCopter or PX4 names); under a
        ``dialect_problem`` never a role: the autopilot's name and " (wrong dialect)"."""
        return self._mode

    @property
    def autopilot_mode(self) -> str | None:
        """The autopilot's own name of its mode ("GUIDED", "OFFBOARD", "AUTO.LAND", ...), None before a HEARTBEAT."""
        return self._native_mode

    @property
    def setpoint_stream_active(self) -> bool:
        """PX4: the link keeps the setpoint stream alive (see the module docstring); never once closed."""
        return self._stream_on and not self._closed

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def in_guided(self) -> bool:
        """The autopilot is in the companion's mode (ArduPilot GUIDED, PX4 OFFBOARD) and speaks the link's
        dialect: never under a ``dialect_problem`` (its setpoints would be refused, or read otherwise)."""
        return self._mode == ModeRole.GUIDED and self._dialect_problem is None

    @property
    def dialect_problem(self) -> str | None:
        """Why the autopilot cannot be commanded at all, whatever its mode: its HEARTBEAT says another
        autopilot than the one configured (``execution.autopilot``), or neither ArduPilot nor PX4 under
        ``auto``; None when it speaks the link's dialect (or before its first HEARTBEAT)."""
        return self._dialect_problem

    @property
    def distance_m(self) -> float | None:
        """Latest valid downward range (metres), None when out of range or never received."""
        return self.rangefinder.distance_m if self.rangefinder is not None else None

    @property
    def peer_closed(self) -> bool:
        """The autopilot closed the (``tcp:``) connection: nothing sent can reach it any more."""
        return bool(getattr(self._conn, "peer_closed", False))

    def link_ok(self, now_s: float | None = None) -> bool:
        """True when an autopilot HEARTBEAT arrived within ``link_timeout_s`` of ``now_s`` (and the
        autopilot has not closed the connection)."""
        if self._closed or self.last_heartbeat_s is None or self.peer_closed:
            return False
        return self._clock(now_s) - self.last_heartbeat_s <= self.link_timeout_s

    def ack(self, command: int | str) -> Ack | None:
        """Latest COMMAND_ACK for ``command`` (MAV_CMD number / name, or a message id such as SET_MODE's 11)
        since that command was last sent; None while pending."""
        if isinstance(command, str):
            name = command if command.startswith("MAV_CMD_") else "MAV_CMD_" + command
            command = getattr(mavlink2, name)
        return self.acks.get(int(command))

    # ------------------------------------------------------------------
    # receive

    def poll(self, now_s: float) -> int:
        """Read everything pending (never blocks), update the state, send our HEARTBEAT when due.

        Returns the number of messages accepted from the autopilot.
        """
        if self._closed:
            return 0
        now_s = float(now_s)
        if self._t0 is None:
            self._t0 = now_s
        if now_s < self._now - 1.0 and self._next_heartbeat_s is not None:
            self._next_heartbeat_s = now_s  # the caller's clock went back: restart the schedule
        self._now = now_s
        accepted = 0
        if self._conn is not None:
            for msg in self._receive():
                accepted += self._handle(msg, now_s)
            if self.peer_closed:
                self._on_peer_closed(now_s)
                return accepted
            if self._next_heartbeat_s is None or now_s >= self._next_heartbeat_s:
                self._send_heartbeat()
                nxt = (self._next_heartbeat_s or now_s) + self.heartbeat_period_s
                self._next_heartbeat_s = nxt if nxt > now_s else now_s + self.heartbeat_period_s
            self._keep_telemetry(now_s)
            if self.dialect == "px4":
                self._keep_stream_alive(now_s)
        return accepted

    def _keep_telemetry(self, now_s: float) -> None:
        """Ask for ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR at ``telemetry_hz`` (SET_MESSAGE_INTERVAL,
        ``request_streams``) once the autopilot's first HEARTBEAT came, and again, at most once per
        ``TELEMETRY_SILENT_S``, while ATTITUDE or LOCAL_POSITION_NED has been silent that long (an autopilot that
        rebooted forgets the request). ArduCopter streams neither unless asked: its SRn_EXTRA1 and SRn_POSITION
        default to 0 Hz (``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``), and a frame without a pose of its
        own (a RealSense camera) is placed with them. Written in a dry run too, as the HEARTBEAT is: it moves
        nothing, and the dry run's frames need the poses as the flight's do."""
        if self.last_heartbeat_s is None:
            return
        rates = {name: self.telemetry_rate_hz(name, now_s) for name in ("ATTITUDE", "LOCAL_POSITION_NED")}
        # short: silent, or at less than half the rate asked for (a ground station sharing the port asked for 4 Hz,
        # h16: frames went unplaced, no ATTITUDE within 0.1 s of them, and a 4 Hz stream is never silent 1 s)
        # and below the rate a frame needs to be placed (an ATTITUDE within 0.1 s of it), less 10 % for jitter: with
        # telemetry_hz 10, a 6 Hz stream was above half of it and left 40 % of the frames unplaced, unnoticed (h17)
        floor_hz = max(self.telemetry_hz / 2, 0.9 * MIN_TELEMETRY_HZ)
        short = [name for name, hz in rates.items() if hz < floor_hz]
        if not short:
            self._telemetry_silent_since_s, self._telemetry_warned = None, False
        elif self._telemetry_silent_since_s is None:
            self._telemetry_silent_since_s = now_s
        last = self._telemetry_asked_s
        if last is None or (short and now_s - last >= TELEMETRY_SILENT_S):
            self._ask_for_telemetry(now_s, short, first=last is None)
        since = self._telemetry_silent_since_s
        if short and since is not None and not self._telemetry_warned and now_s - since >= TELEMETRY_WARN_S:
            self._telemetry_warned = True
            got = " and ".join(f"{n} at {rates[n]:.1f} Hz" if rates[n] > 0 else f"no {n}" for n in short)
            logger.warning(
                "the autopilot sends %s although asked for %g Hz (SET_MESSAGE_INTERVAL) for %.0f s: frames "
                "without a pose of their own cannot be placed (ArduPilot: set SRn_EXTRA1 and SRn_POSITION of "
                "this port; PX4: MAV_n_MODE onboard)",
                got.replace(" and no ", " and "),
                self.telemetry_hz,
                now_s - since,
            )

    @property
    def telemetry_rx_s(self) -> dict[str, float]:
        """When each telemetry message (ATTITUDE, LOCAL_POSITION_NED) last arrived (link clock, s), by name."""
        return {name: times[-1] for name, times in self._telemetry_arrivals.items() if times}

    def telemetry_rate_hz(self, name: str, now_s: float) -> float:
        """The rate ``name`` (ATTITUDE, LOCAL_POSITION_NED) arrives at (Hz, from its last ``TELEMETRY_RATE_SAMPLES``
        arrivals): 0 when it has been silent for ``TELEMETRY_SILENT_S`` or came fewer than twice."""
        times = self._telemetry_arrivals.get(name)
        if not times or len(times) < 2 or now_s - times[-1] > TELEMETRY_SILENT_S:
            return 0.0
        span = max(times[-1] - times[0], now_s - times[-1])
        return (len(times) - 1) / span if span > 0 else math.inf

    def _ask_for_telemetry(self, now_s: float, silent: list[str], first: bool) -> None:
        """One round of SET_MESSAGE_INTERVAL for ``STREAM_MESSAGES`` at ``telemetry_hz`` (see ``_keep_telemetry``)."""
        self._telemetry_asked_s = now_s
        for msg in self._interval_requests(self.telemetry_hz):
            try:
                self._write(msg)
            except Exception as exc:  # noqa: BLE001
                self.stats["tx_errors"] += 1
                self._warn("send error", "MAVLink send error on %s: %s", self.url, exc)
                return
        self.stats["tx_telemetry_requests"] += 1
        if first:
            logger.info(
                "asked the autopilot for %s at %g Hz (SET_MESSAGE_INTERVAL)",
                ", ".join(STREAM_MESSAGES),
                self.telemetry_hz,
            )
        else:  # once a second while silent: a bounded log (``_warn``)
            self._warn(
                "telemetry request",
                "asked the autopilot for %s again: %s silent",
                ", ".join(STREAM_MESSAGES),
                " and ".join(silent),
                level=logging.DEBUG,
            )

    def _on_peer_closed(self, now_s: float) -> None:
        """The autopilot closed the connection. Before any HEARTBEAT: it never came up, ``LinkError``
        (one line at the CLI, exit 2). After: reported once; the link is not ok from now on, every command
        refused (the supervisor holds, as on link loss)."""
        why = f"MAVLink {self.url}: the autopilot closed the connection"
        if self.last_heartbeat_s is None:
            raise LinkError(why)
        if not self._peer_close_reported:
            self._peer_close_reported = True
            logger.error("%s at t=%.2f s: the link is lost, no command can reach the autopilot", why, now_s)

    def _on_heartbeat(self, msg, now_s: float) -> bool:
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return True  # not a flight controller
        identity = (int(msg.type), int(msg.autopilot))
        if self._identity is None:
            self._identity = identity
        elif identity != self._identity:
            # a vehicle never changes its type or its autopilot in flight: a forged (or misrouted)
            # HEARTBEAT from the autopilot's ids. One FIXED_WING heartbeat was read as Plane ACRO (the
            # companion handed back); one ArduPilot heartbeat on a PX4 link refused every command for the
            # rest of the run. Counted and ignored; a signed link (--signing-key) keeps such packets out.
            self.stats["identity_mismatch"] += 1
            self._warn(
                "identity mismatch",
                "MAVLink: ignored a HEARTBEAT from %d/%d claiming %s: the autopilot's heartbeats say %s "
                "(counted in stats['identity_mismatch']; sign the link to keep forged packets out)",
                self.target_system,
                self.target_component,
                _identity_name(identity),
                _identity_name(self._identity),
                every_s=None,
            )
            return False
        self.last_heartbeat_s = now_s
        if self._loss_refusals is not None and not self.peer_closed:
            n = self._loss_refusals
            self._warn("link back", "MAVLink: the link is back at t=%.2f s (%d commands refused while lost)", now_s, n)
            self._loss_refusals = None
        self.custom_mode = int(msg.custom_mode)
        self.mav_type = int(msg.type)
        was_armed = self.armed
        self.base_mode = int(msg.base_mode)
        self._check_dialect(int(msg.autopilot))
        if was_armed and not self.armed and self._stream_on:
            self._stop_stream("the autopilot disarmed", expected=True)  # after touchdown: the normal end
        px4_names = msg.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        # PX4's stream and hand-back rules only for a PX4 the link speaks to: under a dialect problem (PX4
        # HEARTBEATs on an ArduPilot link) nothing is streamed, offered or handed back (nothing is commanded)
        px4 = px4_names and self._dialect_problem is None
        if not self.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            native = "UNKNOWN"
        elif px4_names:
            native = px4_mode_name(self.custom_mode)
        else:
            mapping = None
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
                mapping = mavutil.mode_mapping_bynumber(self.mav_type)
            if mapping is None:
                mapping = {v: k for k, v in COPTER_MODES.items()}
            native = mapping.get(self.custom_mode, f"MODE{self.custom_mode}")
        name = PX4_ROLE_OF.get(native, native) if px4 else native
        if self._dialect_problem is not None:
            # never a role (ArduPilot's own GUIDED / LAND are role names): the companion has no mode to fly in
            name = f"{native} (wrong dialect)"
        if native != self._native_mode:
            self._warn("mode change", "autopilot mode %s -> %s", self._native_mode, native, level=logging.INFO)
            if px4 and self._native_mode is not None:
                self._on_px4_mode_change(native)
        self._native_mode = native
        self._mode = name
        if px4 and native == Px4Mode.OFFBOARD:
            self._had_offboard = True
            if not self._stream_on and self.armed and not self._stopped_for_good:
                # in OFFBOARD the companion has control: keep PX4's stream alive (not for a disarmed vehicle,
                # which is not flying: a stream kept for it would be obeyed if it were armed again; nor after
                # ``final_hold``: the stream cannot outlive the companion, a Hold PX4 refused is COM_OBL_RC_ACT's)
                self._start_stream(now_s)
        elif px4 and self.armed and not self._had_offboard and not self._stream_on and not self._closed:
            if not self._stopped_for_good:
                self._offer_stream(now_s)
        return True

    def _check_dialect(self, autopilot: int) -> None:
        reported = _DIALECT_OF.get(autopilot)
        if self.reported_autopilot != autopilot:
            self.reported_autopilot = autopilot
            if self.autopilot == "auto":
                if reported is None:
                    self._dialect_problem = f"autopilot type {autopilot} is neither ArduPilot nor PX4"
                    logger.error("MAVLink: %s: refusing every command", self._dialect_problem)
                else:
                    self._dialect_problem = None
                    if reported != self.dialect:
                        logger.info("autopilot dialect from HEARTBEAT: %s", reported)
                    self.dialect = reported
            elif reported != self.autopilot:
                self._dialect_problem = (
                    f"the autopilot reports {reported or f'type {autopilot}'} but the link "
                    f"was configured for {self.autopilot} (execution.autopilot)"
                )
                logger.error("MAVLink: %s: refusing every command", self._dialect_problem)
            else:
                self._dialect_problem = None

    # ------------------------------------------------------------------
    # send

    def _clock(self, now_s: float | None) -> float:
        return self._now if now_s is None else float(now_s)

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - (self._t0 if self._t0 is not None else now)) * 1000.0)

    def _warn(self, key: str, fmt: str, *args, level: int = logging.WARNING, every_s: float | None = _WARN_EVERY_S):
        """The one path of the link's per-message log lines (what arrives or is refused at a message rate).

        The first line of a kind (``key``, a bounded name: never a value the autopilot sent) is logged at
        once, then at most one per ``every_s`` of the link clock (None: only the first), telling how many
        were not shown; :meth:`close` reports those still untold. The line is made one line by
        :func:`evland3d.inputs.one_line`: a STATUSTEXT's newline, carriage return or terminal escape is
        shown escaped, never forges a line of ours (300 ACK refusals in 8 s were 300 stderr lines)."""
        state = self._warned.get(key)
        now = self._now
        if state is not None and (every_s is None or 0.0 <= now - state[0] < every_s):
            state[1] += 1
            return
        text = one_line(fmt % args if args else fmt)
        if state is not None and state[1]:
            text += f" ({state[1]} more like it not shown since t={state[0]:.1f} s)"
        self._warned[key] = [now, 0, level]
        logger.log(level, "%s", text)

    def _report_untold(self) -> None:
        """At close: one line per kind of :meth:`_warn` line that was not shown since its last one."""
        for key, (since, n, level) in self._warned.items():
            if n:
                logger.log(level, "MAVLink: %d more %r line%s not shown since t=%.1f s", n, key, "s"[: n != 1], since)
        self._warned.clear()

    def _refuse(self, now: float, name: str, reason: str) -> bool:
        """Record a refused command (``refused``, ``stats["refused"]``: the count every summary reports).

        Refusals because the link is lost (or closed) are warned of once per link-loss episode (4 s of a
        SIGSTOPped simulator gave a stderr line a second); the episode ends at the next HEARTBEAT. Like
        every line of the link, through :meth:`_warn`."""
        self.refused.append(Refusal(now, name, reason))
        self.stats["refused"] += 1
        if reason.startswith(("link not ok", "link closed")):
            if self._loss_refusals is None:
                self._loss_refusals = 0
                why = "MAVLink: refused %s: %s (every command refused until the link is back)"
                self._warn("link lost", why, name, reason)
            self._loss_refusals += 1
            return False
        self._warn("refused " + _kind_of(reason), "MAVLink: refused %s: %s", name, reason)
        return False

    def _write(self, msg) -> None:
        """Write one message (pymavlink's own prints, a dead serial port's, to the debug log)."""
        with library_output_to_debug():
            self._conn.mav.send(msg)

    def _send_heartbeat(self) -> None:
        try:
            self._write(self.encoder.heartbeat())
            self.stats["tx_heartbeats"] += 1
        except Exception as exc:  # noqa: BLE001
            self.stats["tx_errors"] += 1
            self._warn("send error", "MAVLink send error on %s: %s", self.url, exc)

    def _emit(self, msg, now: float) -> bool:
        """Write one command (or log it in dry run) and record it in ``sent``."""
        if self._closed:
            return self._refuse(now, msg.get_type(), "link closed")
        fields = msg.to_dict()
        fields.pop("mavpackettype", None)
        if msg.get_type() == "COMMAND_LONG":
            fields["command_name"] = command_name(msg.command)
        entry = SentCommand(now, msg.get_type(), fields)
        if self.dry_run:
            logger.info("dry-run: would send %s %s", entry.name, fields)
            self.sent.append(entry)
            return True
        try:
            self._write(msg)
        except Exception as exc:  # noqa: BLE001
            self.stats["tx_errors"] += 1
            self._warn("send error", "MAVLink send error on %s: %s", self.url, exc)
            return False
        self.sent.append(entry)
        return True

    def _setpoint_blocked(self, now: float, need_mode: bool = True) -> str | None:
        """Why a setpoint may not be sent now (None = it may)."""
        if self._closed:
            return "link closed"
        if self._conn is None:
            return None  # offline dry run: there is no autopilot to check
        if self.peer_closed:
            return "link not ok: the autopilot closed the connection"
        if not self.link_ok(now):
            if self.last_heartbeat_s is None:
                return "link not ok: no autopilot heartbeat yet"
            return f"link not ok: last autopilot heartbeat {now - self.last_heartbeat_s:.2f} s ago"
        if self._dialect_problem is not None:
            return self._dialect_problem
        if need_mode and not self.armed:
            return f"autopilot disarmed (in {self._native_mode}): the vehicle is not flying"
        if need_mode and not self.in_guided:
            wanted = Px4Mode.OFFBOARD if self.dialect == "px4" else CopterMode.GUIDED
            return f"autopilot in {self._native_mode}, not {wanted}"
        return None

    def request_mode(self, name: str, now_s: float | None = None) -> bool:
        """Ask for flight mode ``name``: a role ("GUIDED", "LAND") or the dialect's own mode name.

        ArduPilot (GUIDED, LAND, BRAKE, LOITER, STABILIZE): COMMAND_LONG MAV_CMD_DO_SET_MODE and
        SET_MODE (for older firmware); True when both were written. PX4 (see :meth:`px4_mode_for`):
        COMMAND_LONG MAV_CMD_DO_SET_MODE with the main/sub mode; OFFBOARD starts the setpoint stream
        and is queued until it has run ``offboard_warmup_s`` (True: written or queued). Refused
        (False) while the dialect is unknown or contradicted by the HEARTBEAT. Watch ``mode`` (next
        HEARTBEAT) and ``ack(MAV_CMD_DO_SET_MODE)`` / ``ack(11)`` for the outcome."""
        now = self._clock(now_s)
        if self.dialect is None:
            return self._refuse(now, "COMMAND_LONG", "autopilot dialect unknown: no autopilot HEARTBEAT yet")
        if self._dialect_problem is not None:
            return self._refuse(now, "COMMAND_LONG", self._dialect_problem)
        if self.dialect == "px4":
            return self._request_px4_mode(self.px4_mode_for(name), now)
        key = str(name).upper()
        if key not in COPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {name!r} (one of {', '.join(COPTER_MODES)})")
        self._requested_native = key
        self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
        self.acks.pop(mavlink2.MAVLINK_MSG_ID_SET_MODE, None)
        ok = self._emit(self.encoder.set_mode(key), now)
        return self._emit(self.encoder.set_mode_legacy(key), now) and ok

    def arm(self, now_s: float | None = None) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM (arm). ArduPilot refuses unless landed and in an armable mode."""
        self.acks.pop(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, None)
        return self._emit(self.encoder.arm(True), self._clock(now_s))

    def request_streams(self, rate_hz: float, now_s: float | None = None) -> bool:
        """SET_MESSAGE_INTERVAL for ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR at ``rate_hz``."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"stream rate must be a finite number > 0 Hz, got {rate_hz!r}")
        now = self._clock(now_s)
        self.acks.pop(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, None)
        ok = True
        for msg in self._interval_requests(rate_hz):
            ok = self._emit(msg, now) and ok
        return ok

    def _interval_requests(self, rate_hz: float) -> list:
        """SET_MESSAGE_INTERVAL (COMMAND_LONG) for each of ``STREAM_MESSAGES`` at ``rate_hz``: what ``request_streams``
        emits as a command and ``_ask_for_telemetry`` writes as link housekeeping."""
        return [self.encoder.message_interval(msg_id, 1e6 / rate_hz) for msg_id in STREAM_MESSAGES.values()]

    def send_velocity_body(
        self, v_body_frd, yaw_rate: float = 0.0, now_s: float | None = None, searching: bool = False
    ) -> bool:
        """Velocity setpoint ``v_body_frd`` (3,) m/s (forward, right, down; heading frame) and yaw rate
        (rad/s, clockwise seen from above; 0 holds the heading), MAV_FRAME_BODY_OFFSET_NED.

        Refused (False, logged, nothing sent) when a value is non-finite or beyond the limits (the
        horizontal one ``search_v_xy_max_mps`` for a search setpoint, ``searching``, else
        ``v_xy_max_mps``: a landing never flies at the search's speed), when the autopilot is not in
        GUIDED or when the link is not ok. True when written (dry run: logged).
        """
        now = self._clock(now_s)
        name = "SET_POSITION_TARGET_LOCAL_NED"
        try:
            v = np.asarray(v_body_frd, dtype=np.float64).reshape(-1)
            r = float(yaw_rate)
        except (TypeError, ValueError):
            return self._refuse(now, name, f"not numbers: {v_body_frd!r}, yaw_rate {yaw_rate!r}")
        if v.shape != (3,):
            return self._refuse(now, name, f"velocity must have 3 components, got shape {v.shape}")
        if not (np.all(np.isfinite(v)) and math.isfinite(r)):
            return self._refuse(now, name, f"non-finite setpoint v={v.tolist()} yaw_rate={r}")
        v_xy = math.hypot(v[0], v[1])
        v_xy_max, which = (self.search_v_xy_max_mps, "search") if searching else (self.v_xy_max_mps, "landing")
        if v_xy > v_xy_max * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |v_xy| {v_xy:.3f} > {v_xy_max} m/s (the {which}'s)")
        if abs(v[2]) > self.v_z_max_mps * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |v_z| {abs(v[2]):.3f} > {self.v_z_max_mps} m/s")
        if abs(r) > self.yaw_rate_max_rps * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |yaw_rate| {abs(r):.3f} > {self.yaw_rate_max_rps} rad/s")
        blocked = self._setpoint_blocked(now)
        if blocked is not None:
            return self._refuse(now, name, blocked)
        if self.dialect == "px4":
            return self._send_velocity_px4(v, r, now)
        return self._emit(self.encoder.velocity_body(self._boot_ms(now), v, r), now)

    def hold(self, now_s: float | None = None) -> bool:
        """Zero velocity setpoint (GUIDED holds position and heading); same checks as send_velocity_body."""
        return self.send_velocity_body(np.zeros(3), 0.0, now_s=now_s)

    def final_hold(self, now_s: float | None = None) -> bool:
        """The companion's last act before it stops commanding for good (``CompanionStep.failsafe``): a
        hold that outlives the companion. True when a setpoint or a mode request was written.

        ArduPilot: in LAND (precision landing) GUIDED is asked for (entering GUIDED holds position), then
        a zero-velocity setpoint (sent in GUIDED: the vehicle stops and holds; GUID_TIMEOUT changes
        nothing). PX4: the zero-velocity setpoint (in OFFBOARD), then Hold (AUTO.LOITER) and the setpoint
        stream stopped: the stream cannot outlive the companion, and without it PX4 would take its
        offboard-loss failsafe (COM_OBL_RC_ACT, Position mode by default) after COM_OF_LOSS_T. A
        multicopter's Hold needs a global position (``mode_requirements.cpp``): without one PX4 refuses
        it and COM_OBL_RC_ACT decides (set it to Land on a vehicle flown without GPS or pilot).

        Nothing (False) unless the companion has the vehicle: armed, in GUIDED / OFFBOARD or in the LAND
        it asked for; a mode the pilot or the autopilot chose is left alone, and so is a disarmed vehicle
        (not flying: a Hold or a setpoint kept for it would fly it off the ground if it were armed again).
        On PX4 the zero stream offered to a vehicle the companion does not have (``_offer_stream``) stops
        too, and is offered no more: the pilot cannot hand OFFBOARD to a companion that has stopped.
        """
        now = self._clock(now_s)
        own_land = self.mode == ModeRole.LAND and self._native_mode == self._requested_native
        self._stopped_for_good = True  # PX4: no zero stream is offered any more (``_offer_stream``)
        if self._conn is not None and not self.armed:
            logger.info("final hold: the autopilot is disarmed (in %s): left alone", self._native_mode)
            return False
        ours = self._conn is None or self.in_guided or own_land
        if not ours:
            logger.info("final hold: the autopilot is in %s, not the companion's mode: left alone", self._native_mode)
            if self._stream_on:  # the offered stream: the pilot must not hand OFFBOARD to a companion that stopped
                self._stop_stream("the companion stopped: no setpoints offered any more", expected=True)
            return False
        if self.dialect == "px4":
            sent = self.hold(now)
            asked = self.request_mode(Px4Mode.AUTO_LOITER, now)
            self._stop_stream("the companion stopped: Hold (AUTO.LOITER) requested", expected=True)
            return sent or asked
        asked = self.request_mode(ModeRole.GUIDED, now) if self.mode == ModeRole.LAND else False
        return self.hold(now) or asked

    def send_landing_target(self, angle_x: float, angle_y: float, distance_m: float, now_s: float) -> bool:
        """LANDING_TARGET, MAV_FRAME_BODY_FRD, line-of-sight angles (rad): ``angle_x`` towards the body
        right, ``angle_y`` towards the tail (downward camera, image top at the nose), ``distance_m``
        along the line of sight (0 = use the autopilot's rangefinder). ``now_s`` (the image time)
        goes out as time_usec. ArduPilot uses it in LAND with PLND_TYPE=1. Refused (False) when a
        value is non-finite, an angle is not within (-pi/2, pi/2) or the distance is negative."""
        now = float(now_s)
        name = "LANDING_TARGET"
        try:
            ax, ay, d = float(angle_x), float(angle_y), float(distance_m)
        except (TypeError, ValueError):
            return self._refuse(now, name, "not numbers")
        if not all(math.isfinite(x) for x in (ax, ay, d, now)):
            return self._refuse(
                now if math.isfinite(now) else self._now,
                name,
                f"non-finite value angle_x={ax} angle_y={ay} distance={d} t={now}",
            )
        if abs(ax) >= math.pi / 2 or abs(ay) >= math.pi / 2 or d < 0:
            return self._refuse(now, name, f"out of range: angle_x={ax} angle_y={ay} distance={d}")
        if self.dialect is None or self._dialect_problem is not None:
            return self._refuse(now, name, self._dialect_problem or "autopilot dialect unknown: no HEARTBEAT yet")
        if self.dialect == "px4":
            target = self._landing_target_ned(ax, ay, d, now)
            if isinstance(target, str):
                return self._refuse(now, name, target)
            return self._emit(self.encoder.landing_target_position(int(max(now, 0.0) * 1e6), target, ax, ay, d), now)
        return self._emit(self.encoder.landing_target(int(max(now, 0.0) * 1e6), ax, ay, d), now)

    # ------------------------------------------------------------------

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._report_untold()
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001
                pass
            logger.info("MAVLink link %s closed", self.url)

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
