"""``--source sitl://127.0.0.1:PORT``: the camera of ``evland3d sitl`` (the simulated vehicle), over loopback TCP.

One definition of the wire format, used by both ends (:class:`SitlReader`
here, :class:`evland3d.sim.sitl.Sitl` there); all integers little-endian:

- server -> client, once: ``HELLO``, ``u32 n`` + ``n`` bytes of UTF-8 JSON:
  ``{"protocol": 1, "intrinsics": [w, h, fx, fy, cx, cy], "lockstep": bool,
  "speedup": float, "rate_hz": float, "time_s": float, "scene": str}``.
- server -> client, per frame: ``u32 n`` + JSON header ``{"index", "timestamp"
  (simulated seconds), "T_world_cam" (16 floats, row-major, camera -> world
  NWU), "has_color"}``, then the depth image (``H*W`` float32 metres, 0 =
  no return) and, when ``has_color``, the colour image (``H*W*3`` uint8 RGB).
- server -> a client that connects while another is served: ``u32 n`` + ``{"protocol": 1, "busy": true}``,
  then the connection is closed (one companion per simulated vehicle).
- client -> server, after each frame is handled: one byte ``b"n"`` (the
  lockstep answer: the companion's MAVLink for that frame has been sent).

The reader's :attr:`SitlReader.clock` is the simulator's time (the newest
frame's timestamp, plus the wall time since it came times the speed-up when
free-running), so every timer of the companion (stale frames, link
timeout, abort climb) runs on simulated time, whatever the machine's speed:
in lockstep a seed gives the same flight. Frames carry the camera pose (as a
VIO or motion-capture source would).

The clock never goes back, and a frame's ``host_time_s`` is its capture time on that clock (its
timestamp), not the moment it was read: a frame that waited in the socket while the companion was
frozen (SIGSTOP, a swap storm) comes with its true age (the loop's clock went back from 13.1 s to
7.2 s, the 6 s old frame looked new and a command computed from it was sent), so the supervisor's
stale-frame rule (``supervisor.stale_frame_s``) holds on it.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.camera import intrinsics_problem
from evland3d.inputs import loads_json, port_number
from evland3d.io.base import RateThinning, Reader, Thinned
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

PROTOCOL = 1
ANSWER = b"n"
CONNECT_TIMEOUT_S = 5.0
#: no frame within this (wall) time: the simulator is gone or stuck. Generous: a lockstep
#: simulator renders the next frame only after our answer, at any speed the machine allows
FRAME_TIMEOUT_S = 20.0
_MAX_HEADER = 1 << 16
#: deepest nesting of a header (the hello's and a frame's are 2 deep: an object holding a list)
MAX_HEADER_DEPTH = 4
#: free-running pace, simulated seconds per wall second (``sitl --speedup``; the hello's ``speedup``)
SPEEDUP_RANGE = (0.01, 100.0)
#: the camera's frame rate (the hello's ``rate_hz``): the physics rate's bound (``sim.step_hz``)
RATE_RANGE_HZ = (1e-3, 10_000.0)
#: simulated seconds a run can reach (the hello's ``time_s`` and a frame's ``timestamp``)
MAX_SIM_TIME_S = 1e7


def parse_sitl_url(url: str) -> tuple[str, int]:
    """``sitl://HOST:PORT`` -> (host, port); SourceError unless HOST is a loopback address."""
    rest = url[len("sitl://") :] if url.startswith("sitl://") else None
    host, sep, port = (rest or "").rpartition(":")
    host = host.strip("[]")
    if rest is None or not sep or not host:
        raise SourceError(f"{url}: expected sitl://HOST:PORT (e.g. sitl://127.0.0.1:5599)")
    try:
        port_n = port_number(port)
    except ValueError:
        port_n = -1
    if not 1 <= port_n <= 65535:
        raise SourceError(f"{url}: bad port {port!r} (expected 1..65535)")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise SourceError(f"{url}: the sitl camera socket is loopback only (127.0.0.1, ::1 or localhost)")
    return host, port_n


def pack_message(obj: dict) -> bytes:
    data = json.dumps(obj).encode()
    return struct.pack("<I", len(data)) + data


def busy_message() -> dict:
    """What the server says to a camera client while it serves another (the module docstring)."""
    return {"protocol": PROTOCOL, "busy": True}


def pack_frame(
    index: int, timestamp: float, T_world_cam: np.ndarray, depth_m: np.ndarray, color_rgb: np.ndarray | None
) -> bytes:
    """One frame on the wire (see the module docstring)."""
    header = {
        "index": int(index),
        "timestamp": float(timestamp),
        "T_world_cam": [float(v) for v in np.asarray(T_world_cam, float).ravel()],
        "has_color": color_rgb is not None,
    }
    parts = [pack_message(header), np.ascontiguousarray(depth_m, dtype="<f4").tobytes()]
    if color_rgb is not None:
        parts.append(np.ascontiguousarray(color_rgb, dtype=np.uint8).tobytes())
    return b"".join(parts)


def _recv_exact(sock: socket.socket, n: int, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise EOFError(what)
        buf += chunk
    return bytes(buf)


def recv_message(sock: socket.socket, what: str) -> dict:
    (n,) = struct.unpack("<I", _recv_exact(sock, 4, what))
    if not 0 < n <= _MAX_HEADER:
        raise ValueError(f"{what}: header of {n} bytes")
    # a key twice, nesting beyond MAX_HEADER_DEPTH, bytes that are no UTF-8: ValueError, as any bad header
    obj = loads_json(_recv_exact(sock, n, what).decode(), max_depth=MAX_HEADER_DEPTH)
    if not isinstance(obj, dict):
        raise ValueError(f"{what}: header is not an object")
    return obj


# -- the one check of every field of every message ---------------------------------------------


def _number(obj: dict, key: str, default: float | None = None) -> float:
    """``obj[key]`` as a finite float (a JSON number, not a bool); ValueError naming the key otherwise."""
    value = obj.get(key, default) if default is not None else obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key} is {value!r}, not a number")
    try:
        out = float(value)
    except OverflowError:  # an integer of 5000 digits
        raise ValueError(f"{key} is out of range") from None
    if not math.isfinite(out):
        raise ValueError(f"{key} is {out}, not a finite number")
    return out


def _in_range(value: float, key: str, low: float, high: float) -> float:
    if not low <= value <= high:
        raise ValueError(f"{key} = {value:g} is outside [{low:g}, {high:g}]")
    return value


def _integer(obj: dict, key: str, low: int, high: int) -> int:
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{key} is {value!r}, not an integer")
    if not low <= value <= high:
        raise ValueError(f"{key} = {value} is outside [{low}, {high}]")
    return value


def _flag(obj: dict, key: str, default: bool | None = None) -> bool:
    value = obj.get(key, default) if default is not None else obj[key]
    if not isinstance(value, bool):
        raise ValueError(f"{key} is {value!r}, not true or false")
    return value


@dataclass(frozen=True)
class Hello:
    """The server's first message, checked (:func:`parse_hello`)."""

    intrinsics: CameraIntrinsics
    lockstep: bool
    speedup: float
    rate_hz: float
    time_s: float
    scene: str


def parse_hello(hello: dict) -> Hello:
    """The hello's every field checked (types, ranges, finite; the camera model by
    ``geometry.camera.intrinsics_problem``, the one check of every camera model); ValueError naming the field."""
    if hello.get("protocol") != PROTOCOL:
        raise ValueError(f"protocol {hello.get('protocol')!r} (expected {PROTOCOL})")
    intr = hello["intrinsics"]
    if not isinstance(intr, list) or len(intr) != 6:
        raise ValueError(f"intrinsics is {intr!r:.60}, not [w, h, fx, fy, cx, cy]")
    box = dict(zip(("width", "height", "fx", "fy", "cx", "cy"), intr, strict=True))
    w, h = (_integer(box, k, 1, 1 << 16) for k in ("width", "height"))
    fx, fy, cx, cy = (_number(box, k) for k in ("fx", "fy", "cx", "cy"))
    K = CameraIntrinsics(w, h, fx, fy, cx, cy)
    problem = intrinsics_problem(K)
    if problem is not None:
        raise ValueError(f"camera model: {problem}")
    speedup = _in_range(_number(hello, "speedup", 1.0), "speedup", *SPEEDUP_RANGE)
    rate_hz = _in_range(_number(hello, "rate_hz", 10.0), "rate_hz", *RATE_RANGE_HZ)
    time_s = _in_range(_number(hello, "time_s", 0.0), "time_s", 0.0, MAX_SIM_TIME_S)
    scene = hello.get("scene", "sim")
    if not isinstance(scene, str) or len(scene) > 256:
        raise ValueError(f"scene is {scene!r:.60}, not a name")
    return Hello(K, _flag(hello, "lockstep"), speedup, rate_hz, time_s, scene)


@dataclass(frozen=True)
class FrameHeader:
    """A frame's header, checked (:func:`parse_frame_header`)."""

    index: int
    timestamp: float
    T_world_cam: np.ndarray
    has_color: bool


def parse_frame_header(head: dict) -> FrameHeader:
    """A frame header's every field checked (an index >= 0, a finite timestamp in range, 16 finite numbers
    of a rigid pose, a boolean ``has_color``); ValueError naming the field."""
    index = _integer(head, "index", 0, 1 << 53)
    t = _in_range(_number(head, "timestamp"), "timestamp", 0.0, MAX_SIM_TIME_S)
    values = head["T_world_cam"]
    if not isinstance(values, list) or len(values) != 16:
        raise ValueError("T_world_cam is not a list of 16 numbers")
    T = np.array([_number({"T_world_cam": v}, "T_world_cam") for v in values], dtype=np.float64).reshape(4, 4)
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.allclose(T[3], [0, 0, 0, 1])):
        raise ValueError("T_world_cam is not a rigid transform")
    return FrameHeader(index, t, T, _flag(head, "has_color", False))


def _why(exc: Exception) -> str:
    return f"{exc.args[0]} is missing" if isinstance(exc, KeyError) else str(exc)


class SitlReader(Reader):
    """Frames from ``evland3d sitl``'s camera socket (an endless stream; see the module docstring)."""

    def __init__(self, url: str, frame_timeout_s: float = FRAME_TIMEOUT_S):
        self.path = url
        host, port = parse_sitl_url(url)
        self.frame_timeout_s = float(frame_timeout_s)
        try:
            self._sock = socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S)
        except OSError as exc:
            raise SourceError(
                f"{url}: cannot connect to the simulator's camera ({exc.strerror or exc}; is `evland3d sitl` running?)"
            ) from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            message = recv_message(self._sock, "hello")
        except (OSError, EOFError, ValueError) as exc:
            self._sock.close()
            raise SourceError(f"{url}: not an evland3d sitl camera ({exc})") from None
        if message.get("busy") is True:
            self._sock.close()
            raise SourceError(f"the sitl camera at {host}:{port} already serves a companion") from None
        try:
            hello = parse_hello(message)
        except (ValueError, KeyError) as exc:
            self._sock.close()
            raise SourceError(f"{url}: malformed hello from the simulator: {_why(exc)}") from None
        self.intrinsics, self.lockstep, self.speedup = hello.intrinsics, hello.lockstep, hello.speedup
        self.rate_hz, self.scene, sim_t = hello.rate_hz, hello.scene, hello.time_s
        self._sim_t, self._wall_t = sim_t, time.monotonic()
        self._latest = sim_t  # the highest time the clock has told: it never goes back
        self._clock_lock = threading.Lock()
        self._closed = False
        self._pending_answer = False

    # -- the simulator's clock ---------------------------------------------

    def clock(self) -> float:
        """Simulated seconds now: the newest frame's time (lockstep: time stands still while we work),
        free-running: plus the wall time since it came times the speed-up. Monotonic: an old frame
        (one that waited in the socket) does not set it back; it stands still until the newest frame's
        time passes what it has told (a simulator slower than its speed-up)."""
        with self._clock_lock:  # the loop's thread and the frames' (frame_wait) both read it
            now = self._sim_t if self.lockstep else self._sim_t + (time.monotonic() - self._wall_t) * self.speedup
            self._latest = max(self._latest, now)
            return self._latest

    # -- Reader ------------------------------------------------------------

    @property
    def n_frames(self) -> int | None:
        return None

    @property
    def live(self) -> bool:
        return not self.lockstep  # lockstep: the simulator waits for us, it never stalls on us

    def __len__(self) -> int:
        raise TypeError(f"{self.path}: a sitl stream has no length (n_frames is None); iterate frames()")

    def read(self, index: int) -> Frame:
        raise TypeError(f"{self.path}: a sitl stream has no random access; iterate reader.frames()")

    def describe(self) -> dict:
        K = self.intrinsics
        return {
            "path": self.path,
            "frames": None,
            "scene": self.scene,
            "lockstep": self.lockstep,
            "intrinsics": [K.width, K.height, K.fx, K.fy, K.cx, K.cy],
        }

    def _answer(self) -> None:
        if self._pending_answer:
            self._pending_answer = False
            try:
                self._sock.sendall(ANSWER)
            except OSError as exc:
                raise SourceError(
                    f"{self.path}: the simulator closed the camera stream ({exc.strerror or exc})"
                ) from None

    def _receive(self) -> Frame:
        K = self.intrinsics
        self._sock.settimeout(self.frame_timeout_s)
        try:
            head = parse_frame_header(recv_message(self._sock, "frame"))
            n = K.width * K.height
            depth = np.frombuffer(_recv_exact(self._sock, 4 * n, "depth"), dtype="<f4").reshape(K.height, K.width)
            color = None
            if head.has_color:
                color = np.frombuffer(_recv_exact(self._sock, 3 * n, "colour"), dtype=np.uint8).reshape(
                    K.height, K.width, 3
                )
            T, t = head.T_world_cam, head.timestamp
        except EOFError:
            raise SourceError(f"{self.path}: the simulator closed the camera stream") from None
        except TimeoutError:
            raise SourceError(f"{self.path}: no frame for {self.frame_timeout_s:.0f} s (simulator stuck?)") from None
        except OSError as exc:
            raise SourceError(f"{self.path}: camera stream failed ({exc.strerror or exc})") from None
        except (ValueError, KeyError) as exc:
            raise SourceError(f"{self.path}: malformed frame from the simulator: {_why(exc)}") from None
        with self._clock_lock:
            self._sim_t, self._wall_t = t, time.monotonic()
        self._pending_answer = True
        return Frame(
            index=head.index,
            timestamp=t,
            source=self.path,
            depth_m=depth.astype(np.float32),
            intrinsics=K,
            T_world_cam=T,
            color=None if color is None else color.copy(),
            host_time_s=min(t, self.clock()),  # captured then, on the loop's clock: its age is clock() - t
        )

    def frames(
        self, max_frames: int | None = None, min_period_s: float = 0.0
    ) -> Iterator[Frame | FrameError | Thinned]:
        """Frames as the simulator serves them; each is answered when the next one is asked for
        (so the answer follows the companion's work on it). Ends after ``max_frames``; raises
        SourceError when the simulator goes away or sends nothing for ``frame_timeout_s``."""
        k = 0
        thinning = RateThinning(min_period_s)
        while max_frames is None or k < max_frames:
            self._answer()
            frame = self._receive()
            k += 1
            if thinning.thinned(frame.timestamp):
                yield Thinned(frame.index, frame.timestamp)
                continue
            yield frame
        self._answer()

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            self._sock.close()
        except OSError:
            pass
