"""Opening the MAVLink connection: url validation (which schemes, no wildcard bind, no log files) and pymavlink."""

from __future__ import annotations

import contextlib
import io
import ipaddress
import logging
import os
import socket
import sys

from pymavlink import mavutil

from evland3d.errors import EvlandError
from evland3d.inputs import one_line, port_number

_BIND_SCHEMES = ("udpin:", "udp:", "tcpin:")  # the link listens
_OUT_SCHEMES = ("udpout:", "tcp:")  # the link connects to an address
_REFUSED_SCHEMES = ("udpbcast:", "mcast:", "ws:", "wss:", "wsserver:", "uds:", "unix:", "csv:")
_LOG_SUFFIXES = (".tlog", ".bin", ".log", ".px4log", ".mavlink", ".raw")


logger = logging.getLogger(__name__)


class LinkError(EvlandError):
    """The MAVLink link cannot be set up: bad url, refused bind address, bad signing key, port error."""


class _DebugLog(io.TextIOBase):
    """A text stream whose lines go to the debug log (escaped to one line each)."""

    def __init__(self) -> None:
        self._pending = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self._pending += text
        *lines, self._pending = self._pending.split("\n")
        for line in lines:
            if line.strip():
                logger.debug("pymavlink: %s", one_line(line))
        return len(text)

    def flush(self) -> None:
        if self._pending.strip():
            self.write("\n")


_LIBRARY_OUTPUT = _DebugLog()


def library_output_to_debug() -> contextlib.redirect_stdout:
    """Around every call into pymavlink (open, receive, send): what it prints on stdout goes to the debug log.

    pymavlink reports with ``print``: "[Errno 111] Connection refused sleeping" at each retry of a
    ``tcp:`` connect, "Device ... is dead" on a failed serial write, "EOF on TCP socket" (replaced
    outright, :func:`_watch_peer_close`). Nothing a library says reaches stdout (a result) or stderr:
    the link reports what matters itself, in its own words (a few microseconds a call)."""
    return contextlib.redirect_stdout(_LIBRARY_OUTPUT)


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
        port_n = port_number(port)
    except ValueError:
        port_n = -1
    if not 0 <= port_n <= 65535:
        raise LinkError(f"MAVLink url {url!r}: bad port {port!r}")
    return host, port_n


def _refuse_ipv6(host: str, port: int, url: str) -> None:
    """A host with a colon: pymavlink's UDP and TCP links are IPv4 (``AF_INET``), and an IPv6 address ended in
    its "UDP ports must be specified as host:port". A host that is no IPv6 address is a HOST:PORT with an extra
    field (``udpout:127.0.0.1:14550:5``), said so with the form to give (was: "an IPv6 address")."""
    if ":" not in host and "[" not in host:
        return
    scheme = url.strip().partition(":")[0].lower()
    first, _, extra = host.partition(":")
    try:
        ipv6 = "[" in host or ipaddress.ip_address(host).version == 6
    except ValueError:
        ipv6 = False
    if ipv6:  # udpout:::1:14550, udpout:[::1]:14550
        raise LinkError(
            f"MAVLink url {url!r}: an IPv6 address; pymavlink's UDP and TCP links are IPv4 only "
            f"(give an IPv4 address or a host name, e.g. {scheme}:127.0.0.1:{port})"
        )
    fields = [*extra.split(":"), str(port)]
    try:
        kind = "an IPv4 address" if ipaddress.ip_address(first).version == 4 else "a host"
    except ValueError:
        kind = "a host"
    extras = "an extra field" if len(fields) == 2 else f"{len(fields) - 1} extra fields"
    given_port = fields[0] if fields[0].isdigit() else "PORT"
    raise LinkError(
        f"MAVLink url {url!r}: {kind} and a port with {extras} ({':'.join(fields[1:])}); give "
        f"{scheme}:HOST:PORT, e.g. {scheme}:{first or '127.0.0.1'}:{given_port}"
    )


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


def _refuse_port_zero(url: str, port: int, listening: str | None, allow_any_port: bool) -> None:
    """Port 0 in a MAVLink url: to send to, it goes nowhere; to listen on, the system picks a port no
    autopilot knows (a run "flew" the whole recording, 0 setpoints sent, exit 0). ``allow_any_port``:
    a listening port the caller reads back (``MavlinkLink.local_port``, tests). ``listening``: the
    url with the port left out (``udpin:127.0.0.1``), None for a destination."""
    if port != 0:
        return
    if listening is None:  # a datagram to port 0 goes nowhere: the run would "fly" with nothing ever sent
        raise LinkError(f"MAVLink url {url!r}: destination port 0 (give the autopilot's port)")
    if not allow_any_port:
        raise LinkError(
            f"MAVLink url {url!r}: listening port 0 (the system would pick one no autopilot knows; "
            f"give the port the autopilot sends to, e.g. {listening}:14551)"
        )


def _watch_peer_close(conn) -> None:
    """A ``tcp:`` connection the autopilot closes sets ``conn.peer_closed`` (``MavlinkLink.peer_closed``).

    pymavlink's ``mavtcp.recv`` calls ``handle_eof`` on a read of 0 bytes (``handle_disconnect`` on
    ECONNRESET / EPIPE), which print "EOF on TCP socket" on stdout, at every poll, and reconnect only
    when ``autoreconnect`` is set (it is not: a closed link is reported, never retried silently).
    Replaced here: no library output, the closed connection recorded for the link to see.
    """
    conn.peer_closed = False

    def closed() -> None:
        conn.peer_closed = True

    conn.handle_eof = closed
    conn.handle_disconnect = closed


def open_connection(url: str, system_id: int, component_id: int, allow_any_bind: bool, allow_any_port: bool = False):
    """Validate ``url`` and open it with pymavlink; raises LinkError."""
    u = url.strip()
    low = u.lower()
    kwargs = dict(source_system=system_id, source_component=component_id)
    if low.startswith(_REFUSED_SCHEMES):
        raise LinkError(
            f"MAVLink url {url!r}: scheme not supported (use udpin:, udpout:, tcp:, tcpin: "
            "or a serial device DEVICE[,BAUD])"
        )
    if low.startswith(_BIND_SCHEMES):
        scheme, _, rest = u.partition(":")
        host, port = _split_host_port(rest, url)
        if _is_wildcard(host) and not allow_any_bind:
            raise LinkError(
                f"MAVLink url {url!r}: refusing to listen on all interfaces; give the address of the "
                f"interface the autopilot sends to (e.g. {scheme}:127.0.0.1:{port} on this computer, "
                f"or this computer's address on the autopilot's network)"
            )
        _refuse_ipv6(host, port, url)
        _refuse_port_zero(url, port, f"{scheme}:{host}", allow_any_port)
        device = f"{scheme.lower()}:{host}:{port}"
    elif low.startswith(_OUT_SCHEMES):
        scheme, _, rest = u.partition(":")
        host, port = _split_host_port(rest, url)
        if _is_wildcard(host):
            raise LinkError(f"MAVLink url {url!r}: no destination address")
        _refuse_ipv6(host, port, url)
        _refuse_port_zero(url, port, None, allow_any_port)
        device = f"{scheme.lower()}:{host}:{port}"
    else:
        # serial: DEVICE[,BAUD] (pymavlink itself takes the baud rate as an argument)
        device, _, baud = u.partition(",")
        if ":" in device and not device.startswith(("/", "\\\\.\\")):
            raise LinkError(
                f"MAVLink url {url!r}: unknown scheme (use udpin:, udpout:, tcp:, tcpin: "
                "or a serial device DEVICE[,BAUD])"
            )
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
        with library_output_to_debug():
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
    if isinstance(conn, mavutil.mavtcp):
        _watch_peer_close(conn)
    wire = getattr(conn, "WIRE_PROTOCOL_VERSION", None)
    mav_wire = getattr(sys.modules.get(type(conn.mav).__module__), "WIRE_PROTOCOL_VERSION", None)
    if wire != "2.0" or mav_wire != "2.0":
        conn.close()
        raise LinkError(f"MAVLink connection {url!r} is not MAVLink 2 (wire {wire}, encoder {mav_wire})")
    return conn
