"""Reader for librealsense ``.bag`` recordings, in pure Python (no pyrealsense2).

A librealsense recording is a ROS bag (format 2.0) with one topic per stream
and per piece of device state. The topics this reader uses (``D`` device,
``S`` sensor, ``N`` stream index)::

    /device_D/sensor_S/Depth_N/image/data           sensor_msgs/Image, Z16 ("mono16")
    /device_D/sensor_S/Depth_N/info/camera_info     sensor_msgs/CameraInfo (K of the depth stream)
    /device_D/sensor_S/option/Depth Units/value     std_msgs/Float32, metres per depth count
    /device_D/sensor_S/Color_N/image/data           sensor_msgs/Image (rgb8, bgr8, ...)
    /device_D/sensor_S/Accel_N/imu/data             sensor_msgs/Imu (linear_acceleration)
    /device_D/sensor_S/Gyro_N/imu/data              sensor_msgs/Imu (angular_velocity)
    /device_D/sensor_S/<Stream>_N/tf/G              geometry_msgs/Transform: extrinsics from
                                                    the reference stream of group G to this
                                                    stream, p_stream = R p_ref + t

The bag is opened with ``rosbags`` (its index gives, for every message, the
bag time and where it lies in the file). The message types are registered
from the definitions stored in the bag itself, so nothing ROS-specific has to
be installed. Message payloads are fetched by position: depth pixels are only
decoded in :meth:`RealSenseBagReader.read`.

Two clocks exist in a bag: the *bag time* (when librealsense recorded the
message, nanoseconds since the recording started) and the *header stamp*
(the frame timestamp from the device, usually its hardware or global clock,
seconds). Frames carry the header stamp; streams are associated with each
other (colour to depth, accel to depth) on the header stamps when the two
streams' stamps are on one clock, else on bag time.
"""
from __future__ import annotations

import bz2
import logging
import math
import os
import re
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.io.base import Reader
from evland3d.io.common import nearest_index
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

DEFAULT_DEPTH_UNIT_M = 0.001
"""Metres per depth count when the bag has no ``Depth Units`` option (D400 default)."""

COLOR_MAX_DT_S = 0.05
"""A colour image is attached to a depth frame only if it is at most this far in time."""

ACCEL_WINDOW_S = 0.05
"""Accel samples within +- this of a depth frame are averaged into ``Frame.accel_cam``."""

SAME_CLOCK_TOLERANCE_S = 1.0
"""Two streams' header stamps are taken to be on one clock when their offsets to
bag time agree within this (latency differences are milliseconds; different
clocks differ by seconds to years)."""

_DATA_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/([A-Za-z]+)_(\d+)/(image|imu)/data$")
_DEPTH_ENCODINGS = {"mono16", "16uc1", "z16"}
_IMAGE_TYPE = "sensor_msgs/msg/Image"
_IMU_TYPE = "sensor_msgs/msg/Imu"

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<III")  # std_msgs/Header: seq, stamp.sec, stamp.nsec
_OP_MSG_DATA = b"\x02"
_OP_CHUNK = b"\x05"
_OP_CONNECTION = b"\x07"


class _BagFormatError(Exception):
    """A record of the bag cannot be parsed (internal; turned into SourceError/FrameError)."""


# --------------------------------------------------------------------------- #
# Random access to message payloads
# --------------------------------------------------------------------------- #


class _Entry(NamedTuple):
    """Where one message lies: bag time (ns), chunk record position, offset in the
    chunk's (decompressed) data, connection id."""

    time_ns: int
    chunk_pos: int
    offset: int
    conn_id: int


class _Chunk(NamedTuple):
    compression: str  # "none" | "lz4" | "bz2"
    data_pos: int  # file position of the chunk data
    data_size: int  # bytes of chunk data as stored in the file
    uncompressed_size: int = -1  # the chunk header's "size" field


#: largest chunk (uncompressed) accepted; librealsense writes chunks of about 1 MB
MAX_CHUNK_BYTES = 1 << 30


def _parse_header(buf: bytes | memoryview) -> dict[str, bytes]:
    """Fields of a rosbag record header (``len name=value`` repeated)."""
    fields: dict[str, bytes] = {}
    pos, end = 0, len(buf)
    while pos < end:
        if pos + 4 > end:
            raise _BagFormatError("record header field is cut short")
        (size,) = _U32.unpack_from(buf, pos)
        pos += 4
        if pos + size > end:
            raise _BagFormatError("record header field runs past the header")
        name, sep, value = bytes(buf[pos : pos + size]).partition(b"=")
        if not sep:
            raise _BagFormatError("record header field has no '='")
        fields[name.decode("ascii", "replace")] = value
        pos += size
    return fields


def _bag_index_pos(buf: bytes) -> int | None:
    """``index_pos`` of the bag header record at the start of ``buf``, None if unreadable."""
    try:
        (hlen,) = _U32.unpack_from(buf, 0)
        fields = _parse_header(buf[4 : 4 + hlen])
        if len(buf) < 4 + hlen or fields.get("op") != b"\x03":
            return None
        (pos,) = struct.unpack("<Q", fields["index_pos"])
        return pos
    except (struct.error, KeyError, _BagFormatError):
        return None


class _MessageStore:
    """Fetches message payloads by (chunk position, offset); safe to use from threads.

    Uncompressed chunks are read in place with ``os.pread``; compressed ones
    (librealsense writes LZ4 when "compress while recording" is on) are
    decompressed whole and kept in a small LRU cache.
    """

    def __init__(self, path: str, chunk_positions: list[int], cache_chunks: int = 4) -> None:
        self._fd = os.open(path, os.O_RDONLY)
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self._cache_chunks = cache_chunks
        self._lock = threading.Lock()
        try:
            self._file_size = os.fstat(self._fd).st_size
            self._chunks = {pos: self._read_chunk_header(pos) for pos in chunk_positions}
        except BaseException:
            self.close()
            raise

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self._cache.clear()

    def _pread(self, pos: int, size: int) -> bytes:
        if self._fd < 0:
            raise _BagFormatError("reader is closed")
        data = os.pread(self._fd, size, pos)
        if len(data) != size:
            raise _BagFormatError(f"record at byte {pos} runs past the end of the file")
        return data

    def _read_chunk_header(self, pos: int) -> _Chunk:
        (hlen,) = _U32.unpack(self._pread(pos, 4))
        if pos + 8 + hlen > self._file_size:
            raise _BagFormatError(f"chunk header at byte {pos} runs past the end of the file")
        header = self._pread(pos + 4, hlen + 4)
        fields = _parse_header(memoryview(header)[:hlen])
        if fields.get("op") != _OP_CHUNK:
            raise _BagFormatError(f"no chunk record at byte {pos}")
        compression = fields.get("compression", b"").decode("ascii", "replace")
        if compression not in ("none", "lz4", "bz2"):
            raise _BagFormatError(f"chunk compression {compression!r} is not supported")
        (size,) = _U32.unpack_from(header, hlen)
        data_pos = pos + 8 + hlen
        if data_pos + size > self._file_size:
            raise _BagFormatError(f"chunk at byte {pos} runs past the end of the file")
        raw_size = fields.get("size", b"")
        if len(raw_size) != 4:
            raise _BagFormatError(f"chunk at byte {pos} has no 4-byte 'size' field")
        (unpacked,) = _U32.unpack(raw_size)
        if compression == "none" and unpacked != size:
            raise _BagFormatError(f"uncompressed chunk at byte {pos} holds {size} bytes, its header says {unpacked}")
        return _Chunk(compression, data_pos, size, unpacked)

    def _chunk_data(self, chunk_pos: int, chunk: _Chunk) -> bytes:
        with self._lock:
            data = self._cache.get(chunk_pos)
            if data is not None:
                self._cache.move_to_end(chunk_pos)
                return data
        raw = self._pread(chunk.data_pos, chunk.data_size)
        # decompress no further than the size the chunk header declares (bounded allocation: a
        # corrupt or hostile chunk cannot expand without limit); a mismatch is a damaged chunk
        limit = chunk.uncompressed_size
        if limit > MAX_CHUNK_BYTES:
            raise _BagFormatError(f"chunk at byte {chunk_pos} declares {limit} bytes uncompressed "
                                  f"(more than {MAX_CHUNK_BYTES})")
        if chunk.compression == "lz4":
            import lz4.frame  # a dependency of rosbags

            dec = lz4.frame.LZ4FrameDecompressor()
        else:
            dec = bz2.BZ2Decompressor()
        data = dec.decompress(raw, max_length=limit + 1)
        if len(data) != limit:
            raise _BagFormatError(f"chunk at byte {chunk_pos} unpacks to {'more' if len(data) > limit else len(data)} "
                                  f"bytes, its header says {limit}")
        with self._lock:
            self._cache[chunk_pos] = data
            while len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        return data

    def payload(self, entry: _Entry, max_bytes: int | None = None) -> bytes | memoryview:
        """Serialized message at ``entry`` (the first ``max_bytes`` of it if given)."""
        chunk = self._chunks.get(entry.chunk_pos)
        if chunk is None:
            raise _BagFormatError(f"no chunk at byte {entry.chunk_pos}")
        if chunk.compression == "none":
            limit = chunk.data_size

            def read(pos: int, size: int) -> bytes | memoryview:
                if pos + size > limit:
                    raise _BagFormatError("message runs past the end of its chunk")
                return self._pread(chunk.data_pos + pos, size)

        else:
            view = memoryview(self._chunk_data(entry.chunk_pos, chunk))

            def read(pos: int, size: int) -> bytes | memoryview:
                if pos + size > len(view):
                    raise _BagFormatError("message runs past the end of its chunk")
                return view[pos : pos + size]

        pos = entry.offset
        while True:  # a connection record may precede the message record
            (hlen,) = _U32.unpack(read(pos, 4))
            head = read(pos + 4, hlen + 4)
            op = _parse_header(head[:hlen]).get("op")
            (size,) = _U32.unpack_from(head, hlen)
            pos += 8 + hlen
            if op == _OP_MSG_DATA:
                return read(pos, size if max_bytes is None else min(size, max_bytes))
            if op != _OP_CONNECTION:
                raise _BagFormatError(f"expected a message record at chunk offset {entry.offset}")
            pos += size


# --------------------------------------------------------------------------- #
# Streams
# --------------------------------------------------------------------------- #


@dataclass
class _Stream:
    """The messages of one librealsense stream, in bag-time order.

    bag_time_s: (N,) float64, seconds since the start of the bag's clock.
    stamp_s:    (N,) float64, header stamps, seconds; NaN where unreadable or 0.
    times_s:    (N,) float64, the stream's time line: the stamps where valid,
                else bag time shifted by the stream's median stamp-bag offset.
    """

    name: str  # e.g. "Depth_0"
    topic: str
    msgtype: str
    entries: list[_Entry]
    bag_time_s: np.ndarray = field(init=False)
    stamp_s: np.ndarray = field(init=False)
    times_s: np.ndarray = field(init=False)
    clock: str = "bag"  # "header" when times_s are header stamps
    offset_s: float = 0.0  # median(stamp - bag time)

    def __post_init__(self) -> None:
        self.bag_time_s = np.array([e.time_ns for e in self.entries], dtype=np.int64) / 1e9
        self.stamp_s = np.full(len(self.entries), np.nan)
        self.times_s = self.bag_time_s.copy()

    def set_stamps(self, stamp_s: np.ndarray) -> None:
        stamp_s = np.where(stamp_s > 0, stamp_s, np.nan)
        self.stamp_s = stamp_s
        valid = np.isfinite(stamp_s)
        if not valid.any():
            self.clock, self.offset_s, self.times_s = "bag", 0.0, self.bag_time_s.copy()
            return
        self.clock = "header"
        self.offset_s = float(np.median(stamp_s[valid] - self.bag_time_s[valid]))
        self.times_s = np.where(valid, stamp_s, self.bag_time_s + self.offset_s)


@dataclass
class _Sync:
    """Another stream on the depth stream's clock.

    depth_t: (N,) float64 s, time of each depth frame.
    t:       (M,) float64 s, times of the other stream's messages, ascending.
    order:   (M,) int, index into the other stream's entries of each ``t``.
    """

    depth_t: np.ndarray
    t: np.ndarray
    order: np.ndarray


def _quat_to_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (normalised here)."""
    q = np.array([x, y, z, w], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("degenerate quaternion")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rosbags():
    """The ``rosbags`` package (imported on first use, with an install hint)."""
    try:
        import rosbags.rosbag1
        import rosbags.typesys
    except ImportError as exc:
        raise ImportError(
            "reading librealsense .bag files needs the pure-Python 'rosbags' package: pip install rosbags"
        ) from exc
    return rosbags


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:200]


# --------------------------------------------------------------------------- #
# The reader
# --------------------------------------------------------------------------- #


class RealSenseBagReader(Reader):
    """Depth frames of a librealsense ``.bag`` recording, one per depth image message.

    Every depth image message in the bag is one frame (none dropped, none
    duplicated), in bag (recording) order. ``read(i)`` gives:

    - ``depth_m``: (H, W) float32, metres along the optical axis, the stored
      uint16 counts times the ``Depth Units`` option (0.001 m if absent);
      0 = no return. H, W, K from the depth stream's own camera_info (not the
      colour stream's: nothing is aligned or resampled).
    - ``timestamp``: seconds, the message header stamp (device clock), else
      bag time.
    - ``color``: (Hc, Wc, 3) uint8 RGB, the colour image nearest in time if
      within ``COLOR_MAX_DT_S`` (50 ms), else None. It is the colour camera's
      own image (own resolution and viewpoint), not registered to depth.
    - ``accel_cam``: (3,) float64, m/s^2, mean of the accel samples within
      +-``ACCEL_WINDOW_S`` (50 ms), rotated into the depth camera frame with
      the bag's extrinsics (``tf`` topics). librealsense reports specific
      force (about +9.81 along up when still), which is the Frame convention.
      Without an accel extrinsic in the bag the accel axes are taken to be
      the depth camera's axes: librealsense aligns D400 IMU axes with the
      depth frame, leaving only a small lever arm, irrelevant to gravity.
      None when the bag has no accel stream or no sample in the window.
    - ``T_world_cam``: None (librealsense bags from depth cameras hold no pose).

    Raises ``SourceError`` (one line naming the file) when the file is
    missing, not a ROS bag, truncated or damaged, not a librealsense
    recording, or has no usable depth stream; ``read(i)`` raises
    ``FrameError`` for a depth message that cannot be decoded.
    """

    def __init__(self, path: str, load_color: bool = True) -> None:
        self.path = str(path)
        self.load_color = load_color
        self._store: _MessageStore | None = None
        self._typestores: dict[int, object] = {}
        self._shared_typestore = None

        connections, entries = self._open_index()
        self._connections = {c.id: c for c in connections}
        self._topics: dict[str, list[_Entry]] = {}
        for conn in connections:
            self._topics.setdefault(conn.topic, []).extend(entries[conn.id])
        for topic, topic_entries in self._topics.items():
            # several connections may share a topic; an entry must appear once
            self._topics[topic] = sorted(set(topic_entries))

        streams = self._find_streams()
        self._depth = self._pick_depth_stream(streams)
        sensor_prefix = self._depth.topic.rsplit("/", 3)[0]  # /device_D/sensor_S
        device_prefix = sensor_prefix.rsplit("/", 1)[0]
        self._color = self._pick(streams, "Color", device_prefix)
        self._accel = self._pick(streams, "Accel", device_prefix)
        self._gyro = self._pick(streams, "Gyro", device_prefix)
        self._stream_counts = {s.name: len(s.entries) for s in streams}

        chunk_positions = sorted({e.chunk_pos for es in self._topics.values() for e in es})
        try:
            self._store = _MessageStore(self.path, chunk_positions)
        except (OSError, _BagFormatError, struct.error) as exc:
            raise SourceError(f"{self.path}: truncated or damaged ROS bag ({_one_line(exc)})") from None

        try:
            self.intrinsics, self._distortion = self._read_intrinsics()
            self.depth_unit, self._depth_unit_source = self._read_depth_unit(sensor_prefix)
            self._accel_values = self._scan([s for s in (self._depth, self._color, self._accel) if s])
            self._R_depth_accel = self._accel_extrinsic()
            self._color_sync = self._associate(self._color)
            self._accel_sync = self._associate(self._accel)
            self._device_name = self._device_info(device_prefix).get("Name")
        except BaseException:
            self.close()
            raise

        if np.any(np.diff(self._depth.times_s) < 0):
            log.warning("%s: depth timestamps are not monotonic in recording order", self.path)
        log.info(
            "%s: %d depth frames %dx%d, depth unit %g m, colour %s, accel %s, timestamps from %s",
            self.path, len(self), self.intrinsics.width, self.intrinsics.height, self.depth_unit,
            self._color.name if self._color else "none", self._accel.name if self._accel else "none",
            "header stamps" if self._depth.clock == "header" else "bag time",
        )

    # ------------------------------------------------------------------ open

    def _open_index(self):
        """Connections and per-connection index entries, via rosbags."""
        BagReader, ReaderError = _rosbags().rosbag1.Reader, _rosbags().rosbag1.ReaderError

        if not os.path.exists(self.path):
            raise SourceError(f"{self.path}: does not exist")
        if os.path.isdir(self.path):
            raise SourceError(f"{self.path}: is a directory, not a librealsense .bag file")
        try:
            with open(self.path, "rb") as fh:
                head = fh.read(4096)
            size = os.path.getsize(self.path)
        except OSError as exc:
            raise SourceError(f"{self.path}: cannot be read ({exc.strerror})") from None
        magic = b"#ROSBAG V2.0\n"
        if not head:
            raise SourceError(f"{self.path}: empty file, not a ROS bag")
        if len(head) < len(magic) and magic.startswith(head):
            raise SourceError(f"{self.path}: truncated ROS bag ({size} bytes)")
        if not head.startswith(b"#ROSBAG V"):
            raise SourceError(f"{self.path}: not a ROS bag (no '#ROSBAG V2.0' header)")
        index_pos = _bag_index_pos(head[len(magic):]) if head.startswith(magic) else None
        if index_pos is not None and index_pos > size:
            raise SourceError(
                f"{self.path}: truncated ROS bag ({size} bytes, its index should start at byte {index_pos})"
            )

        bag = BagReader(self.path)
        try:
            bag.open()
        except ReaderError as exc:
            text = re.sub(r"\('(.*)',\)", r"\1", _one_line(exc))  # rosbags nests args tuples
            if "not indexed" in text:
                problem = "bag has no index (recording interrupted?); run `rosbag reindex` on it"
            elif "version" in text and "not supported" in text:
                problem = f"unsupported ROS bag ({text})"
            else:
                problem = f"truncated or damaged ROS bag ({text})"
            raise SourceError(f"{self.path}: {problem}") from None
        except Exception as exc:  # rosbags lets struct/assert/decode errors through
            raise SourceError(
                f"{self.path}: truncated or damaged ROS bag ({type(exc).__name__}: {_one_line(exc)})"
            ) from None
        try:
            connections = list(bag.connections)
            entries = {
                c.id: [_Entry(e.time, e.chunk_pos, e.offset, c.id) for e in bag.indexes.get(c.id, [])]
                for c in connections
            }
        finally:
            bag.close()
        return connections, entries

    def _find_streams(self) -> list[_Stream]:
        streams = []
        for topic in sorted(self._topics):
            m = _DATA_TOPIC.match(topic)
            if not m:
                continue
            es = self._topics[topic]
            msgtypes = {self._connections[e.conn_id].msgtype for e in es}
            msgtype = msgtypes.pop() if len(msgtypes) == 1 else None
            streams.append(_Stream(f"{m.group(3)}_{m.group(4)}", topic, msgtype or "", es))
        return streams

    def _pick_depth_stream(self, streams: list[_Stream]) -> _Stream:
        depth = [s for s in streams if s.name.startswith("Depth_")]
        if not depth:
            if not any(t.startswith("/device_") for t in self._topics):
                images = sorted(
                    c.topic for c in self._connections.values() if c.msgtype == _IMAGE_TYPE
                )
                found = f"its image topics: {', '.join(images[:5])}" if images else (
                    f"its topics: {', '.join(sorted(self._topics)[:5]) or 'none'}"
                )
                raise SourceError(
                    f"{self.path}: not a librealsense recording "
                    f"(no /device_0/sensor_N/Depth_N/image/data depth stream; {found})"
                )
            others = ", ".join(s.name for s in streams) or "none"
            raise SourceError(f"{self.path}: librealsense recording without a depth stream (streams: {others})")

        def order(s: _Stream) -> tuple[int, int, int]:
            dev, sensor, _, idx, _ = _DATA_TOPIC.match(s.topic).groups()
            return int(dev), int(sensor), int(idx)

        depth.sort(key=order)
        chosen = depth[0]
        if len(depth) > 1:
            log.warning("%s: several depth streams, using %s", self.path, chosen.topic)
        if chosen.msgtype != _IMAGE_TYPE:
            raise SourceError(f"{self.path}: depth topic {chosen.topic} is not a sensor_msgs/Image")
        if not chosen.entries:
            raise SourceError(f"{self.path}: the depth stream {chosen.topic} has no frames")
        return chosen

    def _pick(self, streams: list[_Stream], kind: str, device_prefix: str) -> _Stream | None:
        wanted = _IMU_TYPE if kind in ("Accel", "Gyro") else _IMAGE_TYPE
        found = [
            s for s in streams
            if s.name.startswith(kind + "_") and s.topic.startswith(device_prefix + "/")
            and s.msgtype == wanted and s.entries
        ]
        return found[0] if found else None

    # ------------------------------------------------------------- messages

    def _deserialize(self, entry: _Entry, payload: bytes | memoryview):
        """Message object of ``payload``, with the type registered from the bag's definition."""
        store = self._typestores.get(entry.conn_id)
        conn = self._connections[entry.conn_id]
        if store is None:
            typesys = _rosbags().typesys
            msgdef = getattr(conn.msgdef, "data", conn.msgdef)  # MessageDefinition, or str before 0.10
            types = typesys.get_types_from_msg(msgdef, conn.msgtype)
            if self._shared_typestore is None:
                self._shared_typestore = typesys.get_typestore(typesys.Stores.EMPTY)
            store = self._shared_typestore
            try:
                store.register(types)
            except typesys.TypesysError:  # same type name, other definition: keep them apart
                store = typesys.get_typestore(typesys.Stores.EMPTY)
                store.register(types)
            self._typestores[entry.conn_id] = store
        return store.deserialize_ros1(payload, conn.msgtype)

    def _message(self, entry: _Entry):
        if self._store is None:
            raise ValueError("the reader is closed")
        return self._deserialize(entry, self._store.payload(entry))

    def _first(self, topic: str, what: str, required: bool = False):
        """First message on ``topic``, else None (or SourceError if ``required``)."""
        entries = self._topics.get(topic)
        if not entries:
            if required:
                raise SourceError(f"{self.path}: no {what} ({topic})")
            return None
        try:
            return self._message(entries[0])
        except Exception as exc:
            if required:
                raise SourceError(f"{self.path}: cannot decode {what} ({_one_line(exc)})") from None
            log.warning("%s: cannot decode %s on %s: %s", self.path, what, topic, _one_line(exc))
            return None

    def _read_intrinsics(self) -> tuple[CameraIntrinsics, dict]:
        prefix = self._depth.topic.rsplit("/", 2)[0]  # .../Depth_N
        info = self._first(prefix + "/info/camera_info", "depth camera_info", required=True)
        try:
            k = np.asarray(info.K if hasattr(info, "K") else info.k, dtype=np.float64)  # ROS1 / ROS2 names
            intr = CameraIntrinsics(
                width=int(info.width), height=int(info.height),
                fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
            )
            coeffs = [float(v) for v in (info.D if hasattr(info, "D") else info.d)]
            model = str(info.distortion_model)
        except (AttributeError, IndexError, TypeError, ValueError) as exc:
            raise SourceError(f"{self.path}: depth camera_info is malformed ({_one_line(exc)})") from None
        if intr.width <= 0 or intr.height <= 0 or not (intr.fx > 0 and intr.fy > 0):
            raise SourceError(
                f"{self.path}: depth camera_info has no valid intrinsics "
                f"({intr.width}x{intr.height}, fx={intr.fx}, fy={intr.fy})"
            )
        if any(abs(c) > 1e-9 for c in coeffs):
            log.warning("%s: depth stream has %s distortion %s, ignored", self.path, model, coeffs)
        return intr, {"model": model, "coeffs": coeffs}

    def _read_depth_unit(self, sensor_prefix: str) -> tuple[float, str]:
        topic = sensor_prefix + "/option/Depth Units/value"
        values = []
        for entry in self._topics.get(topic, []):
            try:
                values.append(float(self._message(entry).data))
            except Exception as exc:
                log.warning("%s: cannot decode Depth Units: %s", self.path, _one_line(exc))
        if not values:
            log.info("%s: no Depth Units option, assuming %g m", self.path, DEFAULT_DEPTH_UNIT_M)
            return DEFAULT_DEPTH_UNIT_M, "default"
        if len(set(values)) > 1:
            log.warning("%s: Depth Units changes during the recording %s, using the first", self.path, values)
        unit = float(str(np.float32(values[0])))  # 0.0010000000474974513 -> 0.001
        if not (np.isfinite(unit) and 0 < unit < 1):
            raise SourceError(f"{self.path}: invalid Depth Units option ({values[0]!r} m)")
        return unit, "option"

    def _scan(self, streams: list[_Stream]) -> np.ndarray:
        """One pass over the messages of ``streams`` in file order.

        Sets every stream's header stamps and returns the accel samples,
        (M, 3) float64 m/s^2 in the accel frame, one row per accel message
        (NaN where unreadable). Only the first 12 bytes (Header seq, sec,
        nsec) of image payloads are read, so uncompressed chunks cost a small
        read per message; compressed chunks are decompressed once each.
        """
        jobs = sorted(
            (e.chunk_pos, e.offset, k, i) for k, s in enumerate(streams) for i, e in enumerate(s.entries)
        )
        stamps = [np.full(len(s.entries), np.nan) for s in streams]
        accel = np.full((len(self._accel.entries) if self._accel else 0, 3), np.nan)
        failures = 0
        for _, _, k, i in jobs:
            stream, entry = streams[k], streams[k].entries[i]
            try:
                if stream is self._accel:
                    msg = self._message(entry)
                    stamp, a = msg.header.stamp, msg.linear_acceleration
                    stamps[k][i] = (stamp.sec * 1_000_000_000 + stamp.nanosec) / 1e9
                    accel[i] = a.x, a.y, a.z
                else:
                    _, sec, nsec = _STAMP.unpack_from(self._store.payload(entry, 12))
                    stamps[k][i] = (sec * 1_000_000_000 + nsec) / 1e9
            except Exception as exc:  # counted; a bad depth message fails again, as FrameError, in read()
                failures += 1
                log.debug("%s: %s message %d unreadable: %s", self.path, stream.name, i, _one_line(exc))
        if failures:
            log.warning("%s: %d messages unreadable while indexing", self.path, failures)
        for stream, st in zip(streams, stamps):
            stream.set_stamps(st)
        return accel

    def _extrinsic(self, stream_topic: str) -> tuple[str, np.ndarray] | None:
        """(group, R) of ``tf/G`` for the stream of ``stream_topic``: p_stream = R p_ref + t."""
        prefix = stream_topic.rsplit("/", 2)[0] + "/tf/"
        for topic in sorted(t for t in self._topics if t.startswith(prefix)):
            msg = self._first(topic, "stream extrinsics")
            if msg is None:
                continue
            try:
                q = msg.rotation
                return topic[len(prefix):], _quat_to_rot(q.x, q.y, q.z, q.w)
            except (AttributeError, ValueError) as exc:
                log.warning("%s: bad extrinsics on %s: %s", self.path, topic, _one_line(exc))
        return None

    def _accel_extrinsic(self) -> np.ndarray:
        """(3, 3) rotation taking accel-frame vectors to the depth camera frame."""
        if self._accel is None:
            return np.eye(3)
        accel = self._extrinsic(self._accel.topic)
        if accel is None:
            log.info("%s: no accel extrinsics in the bag; taking accel axes = depth camera axes", self.path)
            return np.eye(3)
        depth = self._extrinsic(self._depth.topic) or (accel[0], np.eye(3))  # depth is usually the reference
        if depth[0] != accel[0]:
            log.warning("%s: accel and depth extrinsics refer to different groups; taking identity", self.path)
            return np.eye(3)
        # v_ref = R_accel^T v_accel, v_depth = R_depth v_ref
        return depth[1] @ accel[1].T

    def _device_info(self, device_prefix: str) -> dict[str, str]:
        info = {}
        for entry in self._topics.get(device_prefix + "/info", []):
            try:
                msg = self._message(entry)
                info[str(msg.key)] = str(msg.value)
            except Exception:  # cosmetic only
                pass
        return info

    # ------------------------------------------------------------------ API

    def __len__(self) -> int:
        return len(self._depth.entries)

    def _check_index(self, index: int) -> int:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: frame {index} out of range (0..{len(self) - 1})")
        return int(index)

    def _depth_counts(self, index: int) -> np.ndarray:
        """(H, W) uint16 view of the stored depth counts of frame ``index``."""
        entry = self._depth.entries[index]
        intr = self.intrinsics
        try:
            msg = self._message(entry)
            encoding = str(msg.encoding).lower()
            if encoding not in _DEPTH_ENCODINGS:
                raise ValueError(f"encoding {msg.encoding!r} is not 16-bit depth")
            width, height, step = int(msg.width), int(msg.height), int(msg.step)
            if (width, height) != (intr.width, intr.height):
                raise ValueError(f"image is {width}x{height}, camera_info says {intr.width}x{intr.height}")
            if step < 2 * width or step % 2:
                raise ValueError(f"row step {step} does not fit {width} uint16 pixels")
            data = msg.data
            if len(data) < step * height:
                raise ValueError(f"{len(data)} bytes of pixels, expected {step * height}")
            dtype = np.dtype(">u2" if msg.is_bigendian else "<u2")
            counts = np.frombuffer(data, dtype=dtype, count=height * step // 2).reshape(height, step // 2)
            return counts[:, :width]
        except Exception as exc:
            raise FrameError(f"{self.path}: depth frame {index}: cannot decode ({_one_line(exc)})") from None

    def read_depth_counts(self, index: int) -> np.ndarray:
        """(H, W) uint16, the depth counts as stored (metres = counts * ``depth_unit``)."""
        return self._depth_counts(self._check_index(index)).astype(np.uint16, copy=True)

    def timestamp(self, index: int) -> float:
        return float(self._depth.times_s[self._check_index(index)])

    def read(self, index: int) -> Frame:
        """Frame ``index``: depth in metres, colour (if ``load_color``) and accel as described in the class."""
        index = self._check_index(index)
        counts = self._depth_counts(index)
        depth_m = np.multiply(counts, np.float32(self.depth_unit), dtype=np.float32)
        return Frame(
            index=index,
            timestamp=float(self._depth.times_s[index]),
            source=self.path,
            depth_m=depth_m,
            intrinsics=self.intrinsics,
            T_world_cam=None,
            accel_cam=self._accel_at(index),
            color=self._color_at(index) if self.load_color else None,
        )

    def _associate(self, other: _Stream | None) -> _Sync | None:
        """Put ``other`` on a clock shared with the depth stream.

        Header stamps when both streams have them and they are on one clock
        (their offsets to bag time agree within ``SAME_CLOCK_TOLERANCE_S``),
        else bag time.
        """
        if other is None:
            return None
        depth = self._depth
        same_clock = (
            depth.clock == "header" and other.clock == "header"
            and abs(depth.offset_s - other.offset_s) <= SAME_CLOCK_TOLERANCE_S
        )
        depth_t, other_t = (depth.times_s, other.times_s) if same_clock else (depth.bag_time_s, other.bag_time_s)
        if not same_clock:
            log.info("%s: matching %s to depth on bag time", self.path, other.name)
        order = np.argsort(other_t, kind="stable")
        return _Sync(depth_t=depth_t, t=other_t[order], order=order)

    def _color_at(self, index: int) -> np.ndarray | None:
        sync = self._color_sync
        if sync is None:
            return None
        t = sync.depth_t[index]
        j = nearest_index(sync.t, t, window_s=math.inf)
        if j is None or abs(sync.t[j] - t) > COLOR_MAX_DT_S:
            return None
        entry = self._color.entries[int(sync.order[j])]
        try:
            return _to_rgb(self._message(entry))
        except Exception as exc:  # colour is optional: the depth frame stays usable
            log.warning("%s: frame %d: colour image unusable: %s", self.path, index, _one_line(exc))
            return None

    def _accel_at(self, index: int) -> np.ndarray | None:
        sync = self._accel_sync
        if sync is None:
            return None
        t = sync.depth_t[index]
        lo = np.searchsorted(sync.t, t - ACCEL_WINDOW_S, side="left")
        hi = np.searchsorted(sync.t, t + ACCEL_WINDOW_S, side="right")
        samples = self._accel_values[sync.order[lo:hi]]
        samples = samples[np.isfinite(samples).all(axis=1)]
        if len(samples) == 0:
            return None
        return self._R_depth_accel @ samples.mean(axis=0)

    def describe(self) -> dict:
        """What the bag holds: frames, depth intrinsics and unit, streams, IMU, duration."""
        t = self._depth.times_s
        intr = self.intrinsics
        return {
            "path": self.path,
            "format": "librealsense bag",
            "device": self._device_name,
            "frames": len(self),
            "depth_topic": self._depth.topic,
            "intrinsics": {
                "width": intr.width, "height": intr.height,
                "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
            },
            "distortion": self._distortion,
            "depth_unit": self.depth_unit,
            "depth_unit_source": self._depth_unit_source,
            "streams": sorted(self._stream_counts),
            "stream_messages": dict(sorted(self._stream_counts.items())),
            "has_color": self._color is not None,
            "has_imu": self._accel is not None or self._gyro is not None,
            "has_accel": self._accel is not None,
            "has_poses": False,
            "time_base": "header stamp" if self._depth.clock == "header" else "bag time",
            "start_time_s": float(t[0]),
            "duration_s": float(t[-1] - t[0]),
        }

    def clear_cache(self) -> None:
        """Drop the decompressed chunks kept for reuse (a few MB at most)."""
        if self._store is not None:
            self._store.clear_cache()

    def close(self) -> None:
        """Release the file handle (also done on garbage collection)."""
        if self._store is not None:
            self._store.close()
            self._store = None



def _to_rgb(msg) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of a sensor_msgs/Image colour message."""
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    encoding = str(msg.encoding).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1,
                "yuv422": 2, "uyvy": 2, "yuyv": 2}.get(encoding)
    if channels is None:
        raise ValueError(f"colour encoding {msg.encoding!r} is not supported")
    if step < width * channels or len(msg.data) < step * height:
        raise ValueError(f"{len(msg.data)} bytes do not hold a {width}x{height} {encoding} image")
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=step * height).reshape(height, step)
    img = rows[:, : width * channels].reshape(height, width, channels)
    if encoding == "rgb8":
        return img.copy()
    if encoding == "bgr8":
        return img[:, :, ::-1].copy()
    if encoding == "rgba8":
        return img[:, :, :3].copy()
    if encoding == "bgra8":
        return img[:, :, 2::-1].copy()
    if channels == 1:
        return np.repeat(img, 3, axis=2)
    import cv2

    code = cv2.COLOR_YUV2RGB_YUYV if encoding == "yuyv" else cv2.COLOR_YUV2RGB_UYVY
    return cv2.cvtColor(np.ascontiguousarray(img), code)
