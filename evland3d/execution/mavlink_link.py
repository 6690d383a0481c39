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

Frames (DESIGN.md): velocity setpoints are body FRD (forward, right, down) in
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
  raise out of :meth:`poll`.
- Optional MAVLink 2 signing (``signing_key_file``): outgoing messages are
  signed; incoming unsigned or wrongly signed ones are rejected (only
  RADIO_STATUS may come unsigned). The signature is checked before the replay
  timestamp is recorded, so a forged packet cannot block the genuine stream
  (pymavlink's own check records it first).

Dialects (``autopilot``): ``"ardupilot"`` (default), ``"px4"`` or ``"auto"`` (from the
``autopilot`` field of the first flight-controller HEARTBEAT: MAV_AUTOPILOT_PX4 or
MAV_AUTOPILOT_ARDUPILOTMEGA; until then every command is refused). A configured dialect
that the HEARTBEAT contradicts refuses every command. The mode roles of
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
  starts whenever the HEARTBEAT reports OFFBOARD. It pauses
  while the link is down (then PX4's own offboard-loss failsafe, COM_OBL_RC_ACT,
  has the vehicle). The caller must ``poll`` at least every ``keepalive_s``.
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
"""
from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import math
import os
import socket
import stat
import struct
import sys
import types
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

os.environ["MAVLINK20"] = "1"   # before mavutil is imported: it picks v1/v2 from this at import time

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from evland3d.config import AUTOPILOTS  # noqa: E402  (ardupilot | px4 | auto)
from evland3d.errors import EvlandError  # noqa: E402
from evland3d.execution.mavlink_messages import (  # noqa: E402
    COPTER_MODES,
    PX4_MODES,
    CompanionEncoder,
    px4_mode_name,
)
from evland3d.geometry.frames import rotation_ned_body, wrap_pi  # noqa: E402

logger = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1

#: messages accepted unsigned on a signed link (ArduPilot's list also has the legacy RADIO, 166)
UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})

#: streams asked for by :meth:`MavlinkLink.request_streams`
STREAM_MESSAGES = {
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "DISTANCE_SENSOR": mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR,
}

_BIND_SCHEMES = ("udpin:", "udp:", "tcpin:")     # the link listens
_OUT_SCHEMES = ("udpout:", "tcp:")               # the link connects to an address
_REFUSED_SCHEMES = ("udpbcast:", "mcast:", "ws:", "wss:", "wsserver:", "uds:", "unix:", "csv:")
_LOG_SUFFIXES = (".tlog", ".bin", ".log", ".px4log", ".mavlink", ".raw")
_REBOOT_JUMP_S = 1.0          # time_boot_ms going back by more than this = the autopilot rebooted
_CLOCK_WINDOW_S = 5.0         # window of the boot-time -> local-clock offset estimate
_WARN_EVERY_S = 1.0           # rate limit of repeated warnings (link clock)
_MAX_MESSAGES_PER_POLL = 2000
_TOL = 1e-9                   # a value saturated exactly at a limit passes despite rounding

_DIALECT_OF = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", mavlink2.MAV_AUTOPILOT_PX4: "px4"}
#: PX4 modes serving the Link roles (evland3d.execution.link)
_PX4_ROLE_OF = {"OFFBOARD": "GUIDED", "AUTO.LAND": "LAND", "AUTO.PRECLAND": "LAND"}
_PX4_ALIASES = {"LOITER": "AUTO.LOITER", "BRAKE": "AUTO.LOITER", "HOLD": "AUTO.LOITER"}
_PX4_MIN_STREAM_HZ = 2.0      # PX4: "the vehicle must be receiving setpoints at > 2 Hz" (offboard docs)


class LinkError(EvlandError):
    """The MAVLink link cannot be set up: bad url, refused bind address, bad signing key, port error."""


class SentCommand(NamedTuple):
    """One command written (or, in dry run, that would have been written): for the onboard log."""
    time_s: float
    name: str          # MAVLink message name, e.g. "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"
    fields: dict       # the message fields (COMMAND_LONG also gets "command_name")


class Refusal(NamedTuple):
    time_s: float
    name: str
    reason: str


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE as MAVLink reports it: FRD body in NED, radians; yaw clockwise from north (world yaw = -yaw)."""
    time_s: float      # caller's clock
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position (m) and velocity (m/s) in the local NED frame (EKF origin)."""
    time_s: float
    position_ned: np.ndarray      # (3,) float64
    velocity_ned: np.ndarray      # (3,) float64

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


def _command_name(command: int) -> str:
    """MAV_CMD name; SET_MODE's ACK carries the message id (11), as ArduPilot sends it."""
    if int(command) == mavlink2.MAVLINK_MSG_ID_SET_MODE:
        return "SET_MODE"
    e = mavlink2.enums["MAV_CMD"].get(int(command))
    return e.name if e is not None else str(command)


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a MAVLink 2 signing key: a file of 32 raw bytes, or of 64 hex characters (whitespace ignored).

    Raises LinkError (one line, naming the file) when it is unreadable, of another size or all zeros.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as exc:
        raise LinkError(f"signing key file {p}: cannot read it ({exc.strerror or exc})") from None
    if len(data) == 32:
        key = data
    else:
        text = data.strip()
        try:
            key = bytes.fromhex(text.decode("ascii")) if len(text) == 64 else None
        except (UnicodeDecodeError, ValueError):
            key = None
        if key is None:
            raise LinkError(f"signing key file {p}: expected 32 raw bytes or 64 hex characters, "
                            f"got {len(data)} bytes")
    if key == bytes(32):
        raise LinkError(f"signing key file {p}: the key is all zeros (ArduPilot takes that as signing disabled)")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        logger.warning("signing key file %s is accessible by other users (mode %o)", p, mode & 0o777)
    return key


def _strict_check_signature(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check in the C library's order: signature first, then the replay timestamp.

    Bound to a connection's ``MAVLink`` object in place of pymavlink's ``check_signature``, which records
    a packet's timestamp before verifying its signature (so one forged packet with a large timestamp
    would make every genuine packet of that stream "old").
    """
    signing = mav.signing
    link_id = msgbuf[-13]
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False            # replayed or reordered
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False                # a new stream more than a minute behind our clock
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


def _ensure_mavlink2() -> None:
    """mavutil reads MAVLINK20 when it selects a dialect; re-select it if someone imported it as v1 first."""
    os.environ["MAVLINK20"] = "1"
    if mavutil.mavlink is None or mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        mavutil.set_dialect(mavutil.current_dialect or "ardupilotmega")


def _split_host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise LinkError(f"MAVLink url {url!r}: expected HOST:PORT after the scheme")
    try:
        port_n = int(port)
    except ValueError:
        port_n = -1
    if not 0 <= port_n <= 65535:
        raise LinkError(f"MAVLink url {url!r}: bad port {port!r}")
    return host, port_n


def _is_wildcard(host: str) -> bool:
    h = host.strip("[]")
    if h in ("", "*"):
        return True
    try:
        return ipaddress.ip_address(h).is_unspecified
    except ValueError:
        return False


def _source_address_towards(host: str, port: int) -> str:
    """The local IPv4 address the kernel would send from to (host, port); no packet is sent."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((host, port or 9))
        return probe.getsockname()[0]
    finally:
        probe.close()


def _open_connection(url: str, system_id: int, component_id: int, allow_any_bind: bool):
    """Validate ``url`` and open it with pymavlink; raises LinkError."""
    u = url.strip()
    low = u.lower()
    kwargs = dict(source_system=system_id, source_component=component_id)
    if low.startswith(_REFUSED_SCHEMES):
        raise LinkError(f"MAVLink url {url!r}: scheme not supported (use udpin:, udpout:, tcp:, tcpin: "
                        "or a serial device DEVICE[,BAUD])")
    if low.startswith(_BIND_SCHEMES):
        scheme, _, rest = u.partition(":")
        host, port = _split_host_port(rest, url)
        if _is_wildcard(host) and not allow_any_bind:
            raise LinkError(f"MAVLink url {url!r}: refusing to listen on all interfaces; give the loopback or "
                            f"an explicit address (e.g. {scheme}:127.0.0.1:{port}), or pass allow_any_bind=True")
        device = f"{scheme.lower()}:{host}:{port}"
    elif low.startswith(_OUT_SCHEMES):
        scheme, _, rest = u.partition(":")
        host, port = _split_host_port(rest, url)
        if _is_wildcard(host):
            raise LinkError(f"MAVLink url {url!r}: no destination address")
        device = f"{scheme.lower()}:{host}:{port}"
    else:
        # serial: DEVICE[,BAUD] (pymavlink itself takes the baud rate as an argument)
        device, _, baud = u.partition(",")
        if ":" in device and not device.startswith(("/", "\\\\.\\")):
            raise LinkError(f"MAVLink url {url!r}: unknown scheme (use udpin:, udpout:, tcp:, tcpin: "
                            "or a serial device DEVICE[,BAUD])")
        if device.lower().endswith(_LOG_SUFFIXES) or os.path.isfile(device):
            raise LinkError(f"MAVLink url {url!r}: {device} is a file, not a serial device")
        if baud:
            try:
                kwargs["baud"] = int(baud)
            except ValueError:
                raise LinkError(f"MAVLink url {url!r}: bad baud rate {baud!r}") from None
            if kwargs["baud"] <= 0:
                raise LinkError(f"MAVLink url {url!r}: bad baud rate {baud!r}")
    serial = "baud" in kwargs or not low.startswith(_BIND_SCHEMES + _OUT_SCHEMES)
    if serial:
        try:
            import serial as _pyserial  # noqa: F401 - pymavlink imports it lazily
        except ImportError:
            raise LinkError(f"MAVLink url {url!r}: serial links need pyserial (pip install pyserial)") from None
    _ensure_mavlink2()
    try:
        if serial:
            # straight to mavserial: mavlink_connection would take a path with ':' for a UDP address
            conn = mavutil.mavserial(device, **kwargs)
        else:
            conn = mavutil.mavlink_connection(device, **kwargs)
    except Exception as exc:  # noqa: BLE001 - serial/socket libraries raise many types
        raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from None
    if not serial and low.startswith("udpout:") and isinstance(conn, mavutil.mavudp):
        # pymavlink's udpout socket would be bound implicitly, on the first send, to 0.0.0.0: the
        # companion would then accept datagrams on every interface. Bind it to the one address the
        # route to the autopilot leaves from (127.0.0.1 for a loopback destination).
        try:
            conn.port.bind((_source_address_towards(host, port), 0))
        except OSError as exc:
            conn.close()
            raise LinkError(f"MAVLink url {url!r}: cannot bind the local end ({exc.strerror or exc})") from None
    wire = getattr(conn, "WIRE_PROTOCOL_VERSION", None)
    mav_wire = getattr(sys.modules.get(type(conn.mav).__module__), "WIRE_PROTOCOL_VERSION", None)
    if wire != "2.0" or mav_wire != "2.0":
        conn.close()
        raise LinkError(f"MAVLink connection {url!r} is not MAVLink 2 (wire {wire}, encoder {mav_wire})")
    return conn


def link_options(cfg) -> dict:
    """MavlinkLink keyword arguments from a :class:`~evland3d.config.Config`: the dialect
    (``execution.autopilot``), precision landing (``execution.mode == "landing_target"``, PX4: LAND
    role = AUTO.PRECLAND) and the setpoint limits (``ibvs.v_xy_max_mps`` / ``v_z_max_mps``)."""
    return dict(autopilot=cfg.execution.autopilot, precision_landing=cfg.execution.mode == "landing_target",
                v_xy_max_mps=cfg.ibvs.v_xy_max_mps, v_z_max_mps=cfg.ibvs.v_z_max_mps)


class MavlinkLink:
    """Companion-computer side of the MAVLink link to ArduPilot (stateful; one thread).

    url:              pymavlink connection string: ``udpout:127.0.0.1:14550`` (send to an address,
                      e.g. SITL or mavlink-router), ``udpin:127.0.0.1:14551`` (listen; the
                      wildcard ``0.0.0.0`` needs ``allow_any_bind=True``), ``tcp:127.0.0.1:5760``,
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
    attitude_buffer_s: how much ATTITUDE history ``attitude_at`` can look back on.
    sent_maxlen:      bound of the ``sent`` and ``refused`` logs.
    """

    def __init__(self, url: str | None, system_id: int = 1, component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 target_system: int = 1, signing_key_file: str | os.PathLike | None = None,
                 heartbeat_hz: float = 1.0, link_timeout_s: float = 1.5, dry_run: bool = False, *,
                 target_component: int = MAV_COMP_ID_AUTOPILOT1, v_xy_max_mps: float = 0.25,
                 v_z_max_mps: float = 0.30, yaw_rate_max_rps: float = 0.5, allow_any_bind: bool = False,
                 attitude_buffer_s: float = 2.0, sent_maxlen: int = 10000, autopilot: str = "ardupilot",
                 precision_landing: bool = False, keepalive_s: float = 0.15, setpoint_repeat_s: float = 0.5,
                 offboard_warmup_s: float = 1.2):
        for name, value in (("heartbeat_hz", heartbeat_hz), ("link_timeout_s", link_timeout_s),
                            ("v_xy_max_mps", v_xy_max_mps), ("v_z_max_mps", v_z_max_mps),
                            ("yaw_rate_max_rps", yaw_rate_max_rps), ("attitude_buffer_s", attitude_buffer_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MavlinkLink: {name} must be a finite number > 0, got {value!r}")
        for name, value in (("system_id", system_id), ("component_id", component_id),
                            ("target_system", target_system), ("target_component", target_component)):
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise ValueError(f"MavlinkLink: {name} must be an integer 1..255, got {value!r}")
        if url is None and not dry_run:
            raise LinkError("MAVLink url is required (url=None only with dry_run)")
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"MavlinkLink: autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
        for name, value, hi in (("keepalive_s", keepalive_s, 0.45), ("setpoint_repeat_s", setpoint_repeat_s, 0.9),
                                ("offboard_warmup_s", offboard_warmup_s, 10.0)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 < value <= hi):
                # PX4's loss timeout COM_OF_LOSS_T is 1 s: the stream must be refreshed well within it
                raise ValueError(f"MavlinkLink: {name} must be in (0, {hi}] s, got {value!r}")

        self.url = url
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_period_s = 1.0 / float(heartbeat_hz)
        self.link_timeout_s = float(link_timeout_s)
        self.dry_run = bool(dry_run)
        self.v_xy_max_mps = float(v_xy_max_mps)
        self.v_z_max_mps = float(v_z_max_mps)
        self.yaw_rate_max_rps = float(yaw_rate_max_rps)
        self.attitude_buffer_s = float(attitude_buffer_s)
        self.autopilot = autopilot
        self.precision_landing = bool(precision_landing)
        self.keepalive_s = float(keepalive_s)
        self.setpoint_repeat_s = float(setpoint_repeat_s)
        self.offboard_warmup_s = float(offboard_warmup_s)
        #: the dialect spoken: "ardupilot" / "px4"; None while ``autopilot="auto"`` waits for a HEARTBEAT
        self.dialect: str | None = None if autopilot == "auto" else autopilot
        if autopilot == "auto" and url is None:
            self.dialect = "ardupilot"      # offline dry run: no HEARTBEAT will come
        self.reported_autopilot: int | None = None    # MAV_AUTOPILOT of the last flight-controller HEARTBEAT
        self._dialect_problem: str | None = None
        # PX4 setpoint stream (see the module docstring)
        self._stream_on = False
        self._stream_since_s: float | None = None
        self._stream_count = 0                # setpoints written since the stream (re)started
        self._last_setpoint_s: float | None = None
        self._last_caller_setpoint: tuple[float, np.ndarray, float] | None = None   # (t, v_ned, yaw_rate)
        self._offboard_pending = False
        self._requested_native: str | None = None
        self._native_mode: str | None = None

        self.encoder = CompanionEncoder(system_id, component_id, target_system, target_component)
        #: commands written (or, in dry run, that would have been): (time_s, name, fields)
        self.sent: deque[SentCommand] = deque(maxlen=sent_maxlen)
        #: commands refused by the safety checks: (time_s, name, reason)
        self.refused: deque[Refusal] = deque(maxlen=sent_maxlen)
        #: autopilot STATUSTEXTs: (time_s, severity, text)
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=200)
        self.acks: dict[int, Ack] = {}
        self.stats = {"rx": 0, "bad": 0, "bad_signature": 0, "unknown": 0, "foreign": 0,
                      "other_component": 0, "tx_heartbeats": 0, "tx_errors": 0, "rx_errors": 0,
                      "tx_keepalive": 0}

        # autopilot state
        self.last_heartbeat_s: float | None = None
        self.custom_mode: int | None = None
        self.base_mode: int = 0
        self.mav_type: int | None = None
        self._mode: str | None = None
        self.attitude: Attitude | None = None
        self.local_position: LocalPosition | None = None
        self.rangefinder: RangeReading | None = None
        self._attitudes: deque[Attitude] = deque(maxlen=5000)

        self._now = 0.0
        self._t0: float | None = None
        self._next_heartbeat_s: float | None = None
        self._offsets: deque[tuple[float, float]] = deque()   # (rx time, now - boot), increasing offsets
        self._last_boot_s: float | None = None
        self._last_warn: dict[str, float] = {}
        self._closed = False
        self._signing = False

        self._conn = None
        self._datagrams = False
        if url is not None:
            key = load_signing_key(signing_key_file) if signing_key_file is not None else None
            self._conn = _open_connection(url, system_id, component_id, allow_any_bind)
            self._datagrams = isinstance(self._conn, mavutil.mavudp)
            if key is not None:
                self._conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=_allow_unsigned)
                self._conn.mav.check_signature = types.MethodType(_strict_check_signature, self._conn.mav)
                self._signing = True
            logger.info("MAVLink link %s open (MAVLink 2%s%s), we are %d/%d, autopilot %d/%d", url,
                        ", signed" if self._signing else "", ", DRY RUN" if self.dry_run else "",
                        system_id, component_id, target_system, target_component)
        elif signing_key_file is not None:
            load_signing_key(signing_key_file)   # still report a bad key file offline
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
        """"2.0" once connected (MAVLink 2 is enforced); None offline."""
        return getattr(self._conn, "WIRE_PROTOCOL_VERSION", None)

    @property
    def attitudes(self) -> tuple[Attitude, ...]:
        """The ATTITUDE history ``attitude_at`` interpolates in (oldest first, ``attitude_buffer_s`` long)."""
        return tuple(self._attitudes)

    @property
    def mode(self) -> str | None:
        """Flight mode from the autopilot's last HEARTBEAT, None before one: the role name ("GUIDED",
        "LAND") when the mode serves a role of the companion (ArduPilot GUIDED/LAND, PX4 OFFBOARD,
        AUTO.LAND/AUTO.PRECLAND), else the autopilot's own name (ArduCopter or PX4 names)."""
        return self._mode

    @property
    def autopilot_mode(self) -> str | None:
        """The autopilot's own name of its mode ("GUIDED", "OFFBOARD", "AUTO.LAND", ...), None before a HEARTBEAT."""
        return self._native_mode

    @property
    def setpoint_stream_active(self) -> bool:
        """PX4: the link keeps the setpoint stream alive (see the module docstring)."""
        return self._stream_on

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def in_guided(self) -> bool:
        return self._mode == "GUIDED"

    @property
    def distance_m(self) -> float | None:
        """Latest valid downward range (metres), None when out of range or never received."""
        return self.rangefinder.distance_m if self.rangefinder is not None else None

    def link_ok(self, now_s: float | None = None) -> bool:
        """True when an autopilot HEARTBEAT arrived within ``link_timeout_s`` of ``now_s``."""
        if self._closed or self.last_heartbeat_s is None:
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
            self._next_heartbeat_s = now_s           # the caller's clock went back: restart the schedule
        self._now = now_s
        accepted = 0
        if self._conn is not None:
            for msg in self._receive():
                accepted += self._handle(msg, now_s)
            if self._next_heartbeat_s is None or now_s >= self._next_heartbeat_s:
                self._send_heartbeat()
                nxt = (self._next_heartbeat_s or now_s) + self.heartbeat_period_s
                self._next_heartbeat_s = nxt if nxt > now_s else now_s + self.heartbeat_period_s
            if self.dialect == "px4":
                self._keep_stream_alive(now_s)
        return accepted

    # -- PX4 setpoint stream ---------------------------------------------

    def _start_stream(self, now: float) -> None:
        if not self._stream_on:
            self._stream_on = True
            self._stream_since_s = None          # set by the first setpoint written
            self._stream_count = 0
            logger.info("PX4: setpoint stream started (zero velocity until the companion commands)")

    def _stop_stream(self, why: str) -> None:
        if self._stream_on or self._offboard_pending:
            logger.warning("PX4: setpoint stream stopped: %s", why)
        self._stream_on = False
        self._offboard_pending = False
        self._stream_since_s = None
        self._last_caller_setpoint = None

    def _stream_warm(self, now: float) -> bool:
        """The stream has run for ``offboard_warmup_s`` at more than PX4's 2 Hz."""
        if not self._stream_on or self._stream_since_s is None:
            return False
        ran = now - self._stream_since_s
        return ran >= self.offboard_warmup_s - 1e-9 and self._stream_count >= _PX4_MIN_STREAM_HZ * ran

    def _keep_stream_alive(self, now: float) -> None:
        if not self._stream_on or self._closed:
            return
        if self._setpoint_blocked(now, need_mode=False) is not None:
            return      # link down / dialect problem: PX4's offboard-loss failsafe takes over
        if self._last_setpoint_s is None or now - self._last_setpoint_s >= self.keepalive_s - 1e-9 \
                or now < self._last_setpoint_s:
            last = self._last_caller_setpoint
            if last is not None and self.in_guided and 0.0 <= now - last[0] <= self.setpoint_repeat_s:
                v_ned, yaw_rate = last[1], last[2]
            else:
                v_ned, yaw_rate = np.zeros(3), 0.0
            if self._emit(self.encoder.velocity_local_ned(self._boot_ms(now), v_ned, yaw_rate), now):
                self._note_setpoint(now)
                self.stats["tx_keepalive"] += 1
        if self._offboard_pending and self._stream_warm(now):
            self._offboard_pending = False
            logger.info("PX4: setpoint stream running for %.2f s: requesting OFFBOARD",
                        now - (self._stream_since_s or now))
            self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
            self._emit(self.encoder.set_mode_px4("OFFBOARD"), now)

    def _note_setpoint(self, now: float) -> None:
        self._last_setpoint_s = now
        if self._stream_on:
            if self._stream_since_s is None:
                self._stream_since_s = now
            self._stream_count += 1

    def _receive(self):
        """Yield the decoded messages pending on the connection (bounded per call)."""
        conn = self._conn
        n = 0
        while n < _MAX_MESSAGES_PER_POLL:
            try:
                if self._datagrams:
                    data = conn.recv()
                    if not data:
                        return
                    msgs = self._parse_datagram(data)
                else:
                    m = conn.recv_msg()
                    if m is None:
                        return
                    msgs = [m]
            except Exception as exc:  # noqa: BLE001 - a dead port must not kill the control loop
                self.stats["rx_errors"] += 1
                self._warn("rx", "MAVLink receive error on %s: %s", self.url, exc)
                return
            for m in msgs:
                n += 1
                yield m

    def _parse_datagram(self, data: bytes) -> list:
        """Parse one UDP datagram on its own, so a truncated frame cannot swallow the next datagram."""
        mav = self._conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        out = []
        try:
            m = mav.parse_char(data)
            while m is not None:
                out.append(m)
                m = mav.parse_char(b"")
        except Exception:  # noqa: BLE001 - robust parsing should not raise; be sure
            out.append(mavlink2.MAVLink_bad_data(bytearray(data), "unparseable"))
        if mav.buf_len() > 0:
            out.append(mavlink2.MAVLink_bad_data(mav.buf[mav.buf_index:], "truncated frame"))
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        return out

    def _handle(self, msg, now_s: float) -> int:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats["bad"] += 1
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats["bad_signature"] += 1
                self._warn("sig", "MAVLink: rejected a message with a missing or bad signature")
            return 0
        if kind.startswith("UNKNOWN") or msg.get_msgId() < 0:
            self.stats["unknown"] += 1
            return 0
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        if src_system != self.target_system:
            self.stats["foreign"] += 1
            return 0
        if src_component != self.target_component:
            self.stats["other_component"] += 1
            if kind == "STATUSTEXT":
                logger.debug("MAVLink %d/%d: %s", src_system, src_component, getattr(msg, "text", ""))
            return 0
        try:
            handler = getattr(self, "_on_" + kind.lower(), None)
            if handler is not None:
                handler(msg, now_s)
        except Exception:  # noqa: BLE001 - a malformed field must not kill the control loop
            self.stats["bad"] += 1
            logger.exception("MAVLink: error handling %s", kind)
            return 0
        self.stats["rx"] += 1
        return 1

    def _on_heartbeat(self, msg, now_s: float) -> None:
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return   # not a flight controller
        self.last_heartbeat_s = now_s
        self.custom_mode = int(msg.custom_mode)
        self.mav_type = int(msg.type)
        was_armed = self.armed
        self.base_mode = int(msg.base_mode)
        self._check_dialect(int(msg.autopilot))
        if was_armed and not self.armed and self._stream_on:
            self._stop_stream("the autopilot disarmed")
        px4 = msg.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        if not self.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            native = "UNKNOWN"
        elif px4:
            native = px4_mode_name(self.custom_mode)
        else:
            mapping = None
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
                mapping = mavutil.mode_mapping_bynumber(self.mav_type)
            if mapping is None:
                mapping = {v: k for k, v in COPTER_MODES.items()}
            native = mapping.get(self.custom_mode, f"MODE{self.custom_mode}")
        name = _PX4_ROLE_OF.get(native, native) if px4 else native
        if native != self._native_mode:
            logger.info("autopilot mode %s -> %s", self._native_mode, native)
            if px4 and self._native_mode is not None:
                self._on_px4_mode_change(native)
        self._native_mode = native
        self._mode = name
        if px4 and native == "OFFBOARD" and not self._stream_on:
            self._start_stream(now_s)       # in OFFBOARD the companion has control: keep PX4's stream alive

    def _check_dialect(self, autopilot: int) -> None:
        reported = _DIALECT_OF.get(autopilot)
        if self.reported_autopilot != autopilot:
            self.reported_autopilot = autopilot
            if self.autopilot == "auto":
                if reported is None:
                    self._dialect_problem = f"autopilot type {autopilot} is neither ArduPilot nor PX4"
                else:
                    self._dialect_problem = None
                    if reported != self.dialect:
                        logger.info("autopilot dialect from HEARTBEAT: %s", reported)
                    self.dialect = reported
            elif reported != self.autopilot:
                self._dialect_problem = (f"the autopilot reports {reported or f'type {autopilot}'} but the link "
                                         f"was configured for {self.autopilot} (execution.autopilot)")
                logger.error("MAVLink: %s: refusing every command", self._dialect_problem)
            else:
                self._dialect_problem = None

    def _on_px4_mode_change(self, native: str) -> None:
        """The pilot or a failsafe took PX4 out of OFFBOARD to a mode the link did not ask for: hand back."""
        if native == "OFFBOARD":
            self._offboard_pending = False
            return
        if native != self._requested_native and (self._stream_on or self._offboard_pending):
            self._stop_stream(f"autopilot switched to {native} (not requested): control handed back")

    def _local_time(self, time_boot_ms: int, now_s: float) -> float:
        """Autopilot boot time -> caller's clock: ``boot + min(rx - boot)`` over a sliding window.

        The minimum over recent messages is the least-delayed arrival, so the mapping does not carry
        the jitter of when ``poll`` happened to run.
        """
        boot_s = float(time_boot_ms) * 1e-3
        if self._last_boot_s is not None and boot_s < self._last_boot_s - _REBOOT_JUMP_S:
            logger.warning("autopilot time_boot_ms went back %.1f s: reboot? attitude history cleared",
                           self._last_boot_s - boot_s)
            self._offsets.clear()
            self._attitudes.clear()
        self._last_boot_s = boot_s
        cand = now_s - boot_s
        while self._offsets and self._offsets[-1][1] >= cand:
            self._offsets.pop()
        self._offsets.append((now_s, cand))
        while self._offsets[0][0] < now_s - _CLOCK_WINDOW_S:
            self._offsets.popleft()
        return boot_s + self._offsets[0][1]

    def _on_attitude(self, msg, now_s: float) -> None:
        t = self._local_time(msg.time_boot_ms, now_s)
        a = Attitude(t, float(msg.roll), float(msg.pitch), float(msg.yaw))
        if not all(math.isfinite(v) for v in (a.roll_rad, a.pitch_rad, a.yaw_rad)):
            return
        self.attitude = a
        if self._attitudes and t <= self._attitudes[-1].time_s:
            return   # out of order (UDP): keep the buffer sorted
        self._attitudes.append(a)
        while self._attitudes and self._attitudes[0].time_s < t - self.attitude_buffer_s:
            self._attitudes.popleft()

    def _on_local_position_ned(self, msg, now_s: float) -> None:
        t = self._local_time(msg.time_boot_ms, now_s)
        self.local_position = LocalPosition(t, np.array([msg.x, msg.y, msg.z], dtype=np.float64),
                                            np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64))

    def _on_distance_sensor(self, msg, now_s: float) -> None:
        if msg.orientation != mavlink2.MAV_SENSOR_ROTATION_PITCH_270:
            return
        t = self._local_time(msg.time_boot_ms, now_s)
        cur, lo, hi = int(msg.current_distance), int(msg.min_distance), int(msg.max_distance)
        quality = int(getattr(msg, "signal_quality", 0) or 0)
        valid = lo <= cur <= hi and quality != 1     # MAVLink: signal_quality 1 = invalid signal
        self.rangefinder = RangeReading(t, cur / 100.0 if valid else None)

    def _on_command_ack(self, msg, now_s: float) -> None:
        ts = getattr(msg, "target_system", 0) or 0
        tc = getattr(msg, "target_component", 0) or 0
        if ts not in (0, self.system_id) or tc not in (0, self.component_id):
            return   # an ACK for another client
        ack = Ack(now_s, int(msg.command), int(msg.result))
        self.acks[ack.command] = ack
        level = logging.INFO if ack.accepted or ack.result == mavlink2.MAV_RESULT_IN_PROGRESS else logging.WARNING
        logger.log(level, "autopilot ACK %s: %s", _command_name(ack.command), ack.result_name)

    def _on_statustext(self, msg, now_s: float) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        text = text.rstrip("\x00")
        sev = int(msg.severity)
        self.statustexts.append((now_s, sev, text))
        level = (logging.ERROR if sev <= mavlink2.MAV_SEVERITY_ERROR
                 else logging.WARNING if sev <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO)
        logger.log(level, "autopilot: %s", text)

    def attitude_at(self, t_s: float, max_extrapolation_s: float = 0.1) -> Attitude | None:
        """ATTITUDE at time ``t_s`` (caller's clock, e.g. an image timestamp), interpolated linearly
        between the two samples around it (yaw along the shorter arc).

        Past the newest sample by at most ``max_extrapolation_s`` the newest is held; before the
        oldest kept sample (``attitude_buffer_s``) or further ahead: None.
        """
        buf = self._attitudes
        if not buf or not math.isfinite(t_s):
            return None
        last = buf[-1]
        if t_s >= last.time_s:
            if t_s - last.time_s <= max_extrapolation_s:
                return Attitude(float(t_s), last.roll_rad, last.pitch_rad, last.yaw_rad)
            return None
        times = [a.time_s for a in buf]
        i = bisect_left(times, t_s)
        if i == 0:
            if t_s < times[0]:
                return None
            a = buf[0]
            return Attitude(float(t_s), a.roll_rad, a.pitch_rad, a.yaw_rad)
        a0, a1 = buf[i - 1], buf[i]
        f = (t_s - a0.time_s) / (a1.time_s - a0.time_s)
        return Attitude(float(t_s), a0.roll_rad + f * (a1.roll_rad - a0.roll_rad),
                        a0.pitch_rad + f * (a1.pitch_rad - a0.pitch_rad),
                        wrap_pi(a0.yaw_rad + f * wrap_pi(a1.yaw_rad - a0.yaw_rad)))

    # ------------------------------------------------------------------
    # send

    def _clock(self, now_s: float | None) -> float:
        return self._now if now_s is None else float(now_s)

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - (self._t0 if self._t0 is not None else now)) * 1000.0)

    def _warn(self, key: str, fmt: str, *args) -> None:
        """logger.warning at most once per _WARN_EVERY_S per key (link clock)."""
        last = self._last_warn.get(key)
        if last is None or self._now - last >= _WARN_EVERY_S or self._now < last:
            self._last_warn[key] = self._now
            logger.warning(fmt, *args)

    def _refuse(self, now: float, name: str, reason: str) -> bool:
        self.refused.append(Refusal(now, name, reason))
        self._warn("refuse:" + reason.split(":")[0], "MAVLink: refused %s: %s", name, reason)
        return False

    def _send_heartbeat(self) -> None:
        try:
            self._conn.mav.send(self.encoder.heartbeat())
            self.stats["tx_heartbeats"] += 1
        except Exception as exc:  # noqa: BLE001
            self.stats["tx_errors"] += 1
            self._warn("tx", "MAVLink send error on %s: %s", self.url, exc)

    def _emit(self, msg, now: float) -> bool:
        """Write one command (or log it in dry run) and record it in ``sent``."""
        if self._closed:
            return self._refuse(now, msg.get_type(), "link closed")
        fields = msg.to_dict()
        fields.pop("mavpackettype", None)
        if msg.get_type() == "COMMAND_LONG":
            fields["command_name"] = _command_name(msg.command)
        entry = SentCommand(now, msg.get_type(), fields)
        if self.dry_run:
            logger.info("dry-run: would send %s %s", entry.name, fields)
            self.sent.append(entry)
            return True
        try:
            self._conn.mav.send(msg)
        except Exception as exc:  # noqa: BLE001
            self.stats["tx_errors"] += 1
            self._warn("tx", "MAVLink send error on %s: %s", self.url, exc)
            return False
        self.sent.append(entry)
        return True

    def _setpoint_blocked(self, now: float, need_mode: bool = True) -> str | None:
        """Why a setpoint may not be sent now (None = it may)."""
        if self._closed:
            return "link closed"
        if self._conn is None:
            return None   # offline dry run: there is no autopilot to check
        if not self.link_ok(now):
            if self.last_heartbeat_s is None:
                return "link not ok: no autopilot heartbeat yet"
            return f"link not ok: last autopilot heartbeat {now - self.last_heartbeat_s:.2f} s ago"
        if self._dialect_problem is not None:
            return self._dialect_problem
        if need_mode and not self.in_guided:
            return f"autopilot in {self._native_mode}, not {'OFFBOARD' if self.dialect == 'px4' else 'GUIDED'}"
        return None

    def px4_mode_for(self, name: str) -> str:
        """The PX4 mode that serves ``name``: a role ("GUIDED" -> OFFBOARD, "LAND" -> AUTO.LAND, or
        AUTO.PRECLAND with ``precision_landing``), an ArduCopter holding mode (LOITER/BRAKE -> AUTO.LOITER)
        or a PX4 mode name itself. Raises ValueError for anything else."""
        key = str(name).upper()
        if key == "GUIDED":
            return "OFFBOARD"
        if key == "LAND":
            return "AUTO.PRECLAND" if self.precision_landing else "AUTO.LAND"
        key = _PX4_ALIASES.get(key, key)
        if key not in PX4_MODES:
            raise ValueError(f"unknown PX4 mode {name!r} (GUIDED, LAND or one of {', '.join(PX4_MODES)})")
        return key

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
        self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
        self.acks.pop(mavlink2.MAVLINK_MSG_ID_SET_MODE, None)
        ok = self._emit(self.encoder.set_mode(key), now)
        return self._emit(self.encoder.set_mode_legacy(key), now) and ok

    def _request_px4_mode(self, native: str, now: float) -> bool:
        self._requested_native = native
        if native == "OFFBOARD":
            if self._closed:
                return self._refuse(now, "COMMAND_LONG", "link closed")
            self._start_stream(now)
            if self._native_mode != "OFFBOARD" and not self._stream_warm(now):
                if not self._offboard_pending:
                    logger.info("PX4: OFFBOARD queued until the setpoint stream has run %.1f s",
                                self.offboard_warmup_s)
                self._offboard_pending = True
                if self._conn is None:        # offline dry run: nothing streams, nothing to wait for
                    self._offboard_pending = False
                    return self._emit(self.encoder.set_mode_px4(native), now)
                return True
            self._offboard_pending = False
        self.acks.pop(mavlink2.MAV_CMD_DO_SET_MODE, None)
        return self._emit(self.encoder.set_mode_px4(native), now)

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
        for msg_id in STREAM_MESSAGES.values():
            ok = self._emit(self.encoder.message_interval(msg_id, 1e6 / rate_hz), now) and ok
        return ok

    def send_velocity_body(self, v_body_frd, yaw_rate: float = 0.0, now_s: float | None = None) -> bool:
        """Velocity setpoint ``v_body_frd`` (3,) m/s (forward, right, down; heading frame) and yaw rate
        (rad/s, clockwise seen from above; 0 holds the heading), MAV_FRAME_BODY_OFFSET_NED.

        Refused (False, logged, nothing sent) when a value is non-finite or beyond the limits, when
        the autopilot is not in GUIDED or when the link is not ok. True when written (dry run: logged).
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
        if v_xy > self.v_xy_max_mps * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |v_xy| {v_xy:.3f} > {self.v_xy_max_mps} m/s")
        if abs(v[2]) > self.v_z_max_mps * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |v_z| {abs(v[2]):.3f} > {self.v_z_max_mps} m/s")
        if abs(r) > self.yaw_rate_max_rps * (1 + 1e-6) + _TOL:
            return self._refuse(now, name, f"over limit: |yaw_rate| {abs(r):.3f} > {self.yaw_rate_max_rps} rad/s")
        blocked = self._setpoint_blocked(now)
        if blocked is not None:
            return self._refuse(now, name, blocked)
        if self.dialect == "px4":
            if self.attitude is None:
                if v_xy > 0.0:
                    return self._refuse(now, name, "no ATTITUDE yet: cannot rotate the body velocity to NED")
                psi = 0.0
            else:
                psi = self.attitude.yaw_rad
            c, s = math.cos(psi), math.sin(psi)
            v_ned = np.array([v[0] * c - v[1] * s, v[0] * s + v[1] * c, v[2]])
            if not self._emit(self.encoder.velocity_local_ned(self._boot_ms(now), v_ned, r), now):
                return False
            self._note_setpoint(now)
            self._last_caller_setpoint = (now, v_ned, r)
            return True
        return self._emit(self.encoder.velocity_body(self._boot_ms(now), v, r), now)

    def hold(self, now_s: float | None = None) -> bool:
        """Zero velocity setpoint (GUIDED holds position and heading); same checks as send_velocity_body."""
        return self.send_velocity_body(np.zeros(3), 0.0, now_s=now_s)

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
            return self._refuse(now if math.isfinite(now) else self._now, name,
                                f"non-finite value angle_x={ax} angle_y={ay} distance={d} t={now}")
        if abs(ax) >= math.pi / 2 or abs(ay) >= math.pi / 2 or d < 0:
            return self._refuse(now, name, f"out of range: angle_x={ax} angle_y={ay} distance={d}")
        if self.dialect is None or self._dialect_problem is not None:
            return self._refuse(now, name, self._dialect_problem or "autopilot dialect unknown: no HEARTBEAT yet")
        if self.dialect == "px4":
            target = self._landing_target_ned(ax, ay, d, now)
            if isinstance(target, str):
                return self._refuse(now, name, target)
            return self._emit(self.encoder.landing_target_position(int(max(now, 0.0) * 1e6), target, ax, ay, d),
                              now)
        return self._emit(self.encoder.landing_target(int(max(now, 0.0) * 1e6), ax, ay, d), now)

    def _landing_target_ned(self, ax: float, ay: float, d: float, t_s: float):
        """(3,) target position in local NED from line-of-sight angles at image time ``t_s``, or a reason."""
        att = self.attitude_at(t_s)
        if att is None:
            return f"no ATTITUDE at the image time {t_s:.3f} s"
        if self.local_position is None:
            return "no LOCAL_POSITION_NED yet"
        los = np.array([-math.tan(ay), math.tan(ax), 1.0])
        los_ned = rotation_ned_body(att.roll_rad, att.pitch_rad, att.yaw_rad) @ (los / np.linalg.norm(los))
        if d <= 0.0:        # distance 0: along the ray down to the rangefinder's height
            rng = self.distance_m
            if rng is None or los_ned[2] < 0.1:
                return "distance 0 and no usable rangefinder reading"
            d = rng * math.cos(att.roll_rad) * math.cos(att.pitch_rad) / los_ned[2]
        target = self.local_position.position_ned + los_ned * d
        if not np.all(np.isfinite(target)):
            return "non-finite target position"
        return target

    # ------------------------------------------------------------------

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001
                pass
            logger.info("MAVLink link %s closed", self.url)

    def __enter__(self) -> "MavlinkLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
