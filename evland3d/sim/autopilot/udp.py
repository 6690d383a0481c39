"""The simulated autopilot over UDP, like ArduPilot SITL's ``udpin`` ports (:class:`UdpAutopilotServer`)."""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.sim.autopilot.copter import SimAutopilot

logger = logging.getLogger(__name__)

#: a port's new peers said at most this many times (any local script could send from many ports)
MAX_PEERS_SAID = 8
#: a port's peer heard within this (s) still speaks (HEARTBEATs at 1 Hz, one lost): a new address then is a
#: second client (or one restarted at once), not a restart after a silence
PEER_ALIVE_S = 2.5


def _shown_address(addr: tuple | None) -> str:
    """``(host, port, ...)`` as ``host:port`` (``[host]:port`` for IPv6)."""
    if addr is None:
        return "nobody"
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


class _Sink:
    """File-like object for pymavlink's MAVLink encoder: collects the packed bytes."""

    def __init__(self):
        self.chunks: list[bytes] = []

    def write(self, data) -> None:
        self.chunks.append(bytes(data))


class UdpAutopilotServer:
    """Serves a :class:`SimAutopilot` over UDP, on the loopback interface unless told otherwise.

    Like ArduPilot SITL's ``udpin`` ports: it waits for a client to send
    first and replies (telemetry and ACKs) to the address of the last valid
    MAVLink packet. ``port`` is the bound port (``port=0`` picks a free one).
    ``extra_ports`` opens more ports (e.g. a GCS port beside the companion's),
    each with its own client; every client gets all the telemetry and ACKs
    (an ACK names its target, other clients ignore it). :meth:`send_to`
    gives a port a fixed peer (``udpout`` towards a listening GCS).
    Garbage, truncated, bad-CRC and foreign-dialect packets are counted in
    ``bad_packets`` and skipped. ``poll`` does I/O only; ``run_realtime`` /
    ``start`` also step the autopilot on the wall clock. While the
    background thread runs, do not call ``poll`` / ``step`` yourself.
    ``allow_non_loopback`` permits binding to a given interface address
    (never the wildcard).
    """

    def __init__(
        self,
        autopilot: SimAutopilot,
        bind: str = "127.0.0.1",
        port: int = 0,
        *,
        extra_ports: tuple[int, ...] = (),
        allow_non_loopback: bool = False,
    ):
        try:
            addr = ipaddress.ip_address(bind)
        except ValueError:
            raise ValueError(
                f"bind must be an IP address, by default a loopback one (a host name is resolved by the caller), "
                f"got {bind!r}"
            ) from None
        if not (addr.is_loopback or (allow_non_loopback and not addr.is_unspecified)):
            raise ValueError(
                f"bind must be a loopback address, got {bind!r}"
                if not allow_non_loopback
                else f"bind must be one interface's address, not the wildcard {bind!r}"
            )
        self.autopilot = autopilot
        self._socks: list[socket.socket] = []
        try:
            for p in (port, *extra_ports):
                sock = socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_DGRAM)
                self._socks.append(sock)
                try:
                    sock.bind((bind, int(p)))
                except OSError as exc:
                    exc.port = int(p)  # type: ignore[attr-defined]  # which of the ports, for the caller's message
                    raise
                sock.setblocking(False)
        except OSError:
            for sock in self._socks:
                sock.close()
            raise
        self._sock = self._socks[0]
        self.bind = bind
        self.ports: list[int] = [sk.getsockname()[1] for sk in self._socks]
        self.port: int = self.ports[0]
        self._peers: list[tuple | None] = [None] * len(self._socks)
        self._peers_seen: list[set] = [set() for _ in self._socks]  # the addresses said (``_another_peer``)
        self._heard_s: list[float] = [-math.inf] * len(self._socks)  # when each port's peer last spoke (poll's s)
        self._sink = _Sink()
        self._encoder = mavlink2.MAVLink(self._sink, srcSystem=autopilot.system_id, srcComponent=autopilot.component_id)
        self.packets_received = 0
        self.bad_packets = 0
        self.packets_sent = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._clock_offset = 0.0

    @property
    def peer(self) -> tuple | None:
        """The client of the first port (the address of its last valid packet), None before one."""
        return self._peers[0]

    @property
    def peers(self) -> list[tuple | None]:
        return list(self._peers)

    def send_to(self, index: int, addr: tuple) -> None:
        """Send port ``index``'s telemetry to ``addr`` from now on (until a packet comes from elsewhere)."""
        self._peers[index] = addr

    def _another_peer(self, index: int, addr: tuple, now_s: float) -> None:
        """A MAVLink packet from ``addr`` on a port whose replies went to another address: replies go to the new
        one (the last sender, as ArduPilot SITL's UDP port does). While the other one still speaks (heard within
        ``PEER_ALIVE_S``) two clients share the port: one WARNING an address (h20 F3: a second companion on the
        port commanded the vehicle, the first saw only a link loss, nothing was said); after a silence, a client
        restarted on a new port: INFO (h23)."""
        silent_s = now_s - self._heard_s[index]
        if silent_s > PEER_ALIVE_S:
            logger.info(
                "autopilot: MAVLink from %s on port %d (%s silent for %.1f s): replies go to it",
                _shown_address(addr),
                self.ports[index],
                _shown_address(self._peers[index]),
                silent_s,
            )
            return
        if addr in self._peers_seen[index] or len(self._peers_seen[index]) >= MAX_PEERS_SAID:
            return
        self._peers_seen[index].add(addr)
        logger.warning(
            "autopilot: MAVLink from %s on port %d, which served %s until now: replies go to %s from now on "
            "(two clients on one port both command the vehicle: give each its own port; or one restarted at once)",
            _shown_address(addr),
            self.ports[index],
            _shown_address(self._peers[index]),
            _shown_address(addr),
        )

    # -- I/O ---------------------------------------------------------------

    def _parse(self, data: bytes) -> list:
        """Decode one datagram with a fresh parser, so that junk cannot leak into the next one."""
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        try:
            return parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - malformed input must never kill the server
            return [mavlink2.MAVLink_bad_data(bytearray(data), "unparseable")]

    def poll(self, now_s: float) -> int:
        """Read every pending datagram, handle its messages, send what is due. Returns messages handled."""
        handled = 0
        for i, sock in enumerate(self._socks):
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP port unreachable reported on Windows
                    break
                for msg in self._parse(data):
                    if msg.get_type() == "BAD_DATA":
                        self.bad_packets += 1
                        continue
                    self.packets_received += 1
                    if self._peers[i] not in (None, addr):
                        self._another_peer(i, addr, now_s)
                    self._peers[i] = addr
                    self._heard_s[i] = now_s
                    try:
                        self.autopilot.handle(msg, now_s)
                        handled += 1
                    except Exception:  # noqa: BLE001
                        logger.exception("autopilot: error handling %s", msg.get_type())
        if any(p is not None for p in self._peers):  # until a client speaks, telemetry stays due
            for msg in self.autopilot.outgoing(now_s):
                self.send(msg)
        return handled

    def send(self, msg) -> None:
        if all(p is None for p in self._peers):
            return
        self._encoder.send(msg)
        data = b"".join(self._sink.chunks)
        self._sink.chunks.clear()
        for sock, peer in zip(self._socks, self._peers):
            if peer is None:
                continue
            try:
                sock.sendto(data, peer)
                self.packets_sent += 1
            except OSError as exc:
                logger.debug("autopilot: send failed: %s", exc)

    # -- loops ---------------------------------------------------------------

    def run_realtime(self, duration_s: float | None, step_hz: float = 50.0) -> None:
        """Step the autopilot at ``step_hz`` on the wall clock and poll, for ``duration_s`` (None = until stop())."""
        if step_hz <= 0:
            raise ValueError("step_hz must be > 0")
        period = 1.0 / step_hz
        wall0 = time.monotonic()
        sim0 = self._clock_offset
        last = 0.0
        next_tick = wall0
        while not self._stop.is_set():
            elapsed = time.monotonic() - wall0
            if duration_s is not None and elapsed >= duration_s:
                break
            dt = min(max(elapsed - last, 1e-4), 0.1)
            last = elapsed
            now = sim0 + elapsed
            self.autopilot.step(dt, now)
            self.poll(now)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_tick = time.monotonic()
        self._clock_offset = sim0 + (time.monotonic() - wall0)

    def start(self, step_hz: float = 50.0, duration_s: float | None = None) -> UdpAutopilotServer:
        """Run :meth:`run_realtime` in a daemon thread."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run_realtime, args=(duration_s, step_hz), name="evland3d-sim-autopilot", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for sock in self._socks:
            sock.close()

    def __enter__(self) -> UdpAutopilotServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
