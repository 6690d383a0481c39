"""The ROS-bag layer every bag reader stands on: ROS 1 ``.bag`` files and ROS 2 bags.

A bag here is a set of topics, each a time-ordered list of messages that can be
fetched one by one (``RosBag.message(entry)``), plus the header stamps of a
topic's messages read without decoding them whole (``RosBag.header_stamps``).
Two containers serve that interface, both through the pure-Python ``rosbags``
package (nothing from ROS has to be installed):

- ``Ros1Bag``: a ROS 1 bag (format 2.0). rosbags reads its index (for every
  message: bag time, chunk, offset); payloads are then fetched by position
  (``os.pread`` for uncompressed chunks, whole-chunk LZ4/BZ2 decompression with a
  small cache otherwise). Message types are registered from the definitions
  stored in the bag itself.
- ``Ros2Bag``: a ROS 2 bag folder (``metadata.yaml`` + ``.db3`` sqlite3 or
  ``.mcap`` files) or a single ``.db3`` / ``.mcap`` file. Messages are read
  through rosbags' reader: in order through a cursor per topic (the way the
  pipeline reads), and by seeking on the bag time otherwise. Types come from
  the definitions in the bag where it has them, else from rosbags' standard
  ROS 2 message set.

The readers on top (``ros_bag_reader.RosBagReader`` for standard messages,
``realsense_bag.RealSenseBagReader`` for the librealsense layout) only see this
module's interface. Every problem with the container is a ``SourceError`` naming
the file; a single unreadable message raises in ``message()`` and is the
caller's to skip and count.
"""

from __future__ import annotations

import bz2
import logging
import os
import re
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from evland3d.errors import SourceError

log = logging.getLogger(__name__)

SAME_CLOCK_TOLERANCE_S = 1.0
"""Two streams' header stamps are taken to be on one clock when their offsets to
bag time agree within this (latency differences are milliseconds; different
clocks differ by seconds to years)."""

_U32 = struct.Struct("<I")
_OP_MSG_DATA = b"\x02"
_OP_CHUNK = b"\x05"
_OP_CONNECTION = b"\x07"
_ROS1_STAMP = struct.Struct("<III")  # std_msgs/Header: seq, stamp.sec, stamp.nsec
_CDR_STAMP_LE = struct.Struct("<iI")  # after the 4-byte CDR encapsulation header: sec, nanosec
_CDR_STAMP_BE = struct.Struct(">iI")


def one_line(exc: BaseException) -> str:
    """An exception as one short line (rosbags nests argument tuples in its messages)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    text = re.sub(r"\('(.*)',\)", r"\1", text)
    return text[:200]


def _rosbags():
    """The ``rosbags`` package (imported on first use, with an install hint)."""
    try:
        import rosbags.rosbag1
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError as exc:
        raise ImportError("reading ROS bags needs the pure-Python 'rosbags' package: pip install rosbags") from exc
    return rosbags


class BagEntry(NamedTuple):
    """Where one message lies.

    time_ns: bag (receive/record) time, ns. conn_id: its connection.
    ROS 1: ``chunk_pos`` is the chunk record's byte position and ``offset`` the
    message's offset in the chunk data. ROS 2: ``chunk_pos`` is the message's
    ordinal on its connection and ``offset`` is 0.
    """

    time_ns: int
    chunk_pos: int
    offset: int
    conn_id: int


class RosBag:
    """Common interface of ``Ros1Bag`` and ``Ros2Bag`` (see the module docstring).

    topics:    {topic: message type ("sensor_msgs/msg/Image"), "" when mixed}
    entries:   {topic: [BagEntry] in bag-time order, each message once}
    """

    path: str
    ros_version: int
    storage: str  # "rosbag1" | "sqlite3" | "mcap"
    topics: dict[str, str]
    entries: dict[str, list[BagEntry]]

    def message(self, entry: BagEntry):
        """The decoded message at ``entry``; raises on an unreadable message."""
        raise NotImplementedError

    def header_stamps(self, topic: str) -> np.ndarray:
        """(N,) float64 s, the std_msgs/Header stamp of each message on ``topic`` (a
        stamped message type), NaN where unreadable or zero."""
        raise NotImplementedError

    def first(self, topic: str):
        """First decodable message on ``topic``, else None."""
        for entry in self.entries.get(topic, [])[:5]:
            try:
                return self.message(entry)
            except Exception as exc:
                log.debug("%s: message on %s unreadable: %s", self.path, topic, one_line(exc))
        return None

    def messages(self, topic: str) -> tuple[list[BagEntry], list]:
        """All decodable messages on ``topic``: (their entries, the messages); the
        unreadable ones are counted in a warning."""
        kept, msgs, bad = [], [], 0
        for entry in self.entries.get(topic, []):
            try:
                msgs.append(self.message(entry))
                kept.append(entry)
            except Exception as exc:
                bad += 1
                log.debug("%s: message on %s unreadable: %s", self.path, topic, one_line(exc))
        if bad:
            log.warning(
                "%s: %d of %d messages on %s unreadable, skipped",
                self.path,
                bad,
                len(self.entries.get(topic, [])),
                topic,
            )
        return kept, msgs

    def clear_cache(self) -> None:
        """Drop cached decompressed data."""

    def close(self) -> None:
        """Release the files. Safe to call twice."""


def open_bag(path: str) -> RosBag:
    """``Ros1Bag`` for a ``.bag`` file, ``Ros2Bag`` for a bag folder or a ``.db3``/``.mcap`` file."""
    p = Path(path)
    if p.is_dir() or p.suffix.lower() in (".db3", ".mcap"):
        return Ros2Bag(str(path))
    return Ros1Bag(str(path))


def is_ros2_bag(p: Path) -> bool:
    """A ROS 2 bag folder (``metadata.yaml`` inside) or a ``.db3`` / ``.mcap`` file."""
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix.lower() in (".db3", ".mcap"))


# --------------------------------------------------------------------------- #
# Stream time lines
# --------------------------------------------------------------------------- #


@dataclass
class StreamTimes:
    """The time line of one topic's messages.

    bag_time_s: (N,) float64, bag (record) time of each message, seconds.
    stamp_s:    (N,) float64, header stamps, seconds; NaN where unreadable or 0.
    times_s:    (N,) float64, the stream's time line: the stamps where valid,
                else bag time shifted by the stream's median stamp-bag offset.
    clock:      "header" when times_s are header stamps, else "bag".
    """

    bag_time_s: np.ndarray
    stamp_s: np.ndarray = field(default=None)
    times_s: np.ndarray = field(init=False)
    clock: str = field(init=False, default="bag")
    offset_s: float = field(init=False, default=0.0)  # median(stamp - bag time)

    def __post_init__(self) -> None:
        self.bag_time_s = np.asarray(self.bag_time_s, dtype=np.float64)
        stamps = np.full(len(self.bag_time_s), np.nan) if self.stamp_s is None else self.stamp_s
        self.set_stamps(np.asarray(stamps, dtype=np.float64))

    @classmethod
    def of(cls, entries: list[BagEntry], stamp_s: np.ndarray | None = None) -> StreamTimes:
        return cls(np.array([e.time_ns for e in entries], dtype=np.int64) / 1e9, stamp_s)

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
class Sync:
    """Another stream put on the reference (depth) stream's clock.

    ref_t:  (N,) float64 s, time of each reference (depth) message.
    t:      (M,) float64 s, times of the other stream's messages, ascending.
    order:  (M,) int, index into the other stream's messages of each ``t``.
    clock:  "header" or "bag", the clock both are on.
    """

    ref_t: np.ndarray
    t: np.ndarray
    order: np.ndarray
    clock: str

    def window(self, index: int, half_width_s: float) -> np.ndarray:
        """Indices (into the other stream) of its messages within +-half_width_s of reference message ``index``."""
        t = self.ref_t[index]
        lo = np.searchsorted(self.t, t - half_width_s, side="left")
        hi = np.searchsorted(self.t, t + half_width_s, side="right")
        return self.order[lo:hi]

    def nearest(self, index: int, max_dt_s: float) -> int | None:
        """Index (into the other stream) of its message nearest to reference message ``index``, within max_dt_s."""
        if len(self.t) == 0:
            return None
        t = self.ref_t[index]
        i = int(np.searchsorted(self.t, t))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self.t) and abs(self.t[j] - t) <= max_dt_s:
                if best is None or abs(self.t[j] - t) < abs(self.t[best] - t):
                    best = j
        return None if best is None else int(self.order[best])


def associate(ref: StreamTimes, other: StreamTimes, what: str = "", path: str = "") -> Sync:
    """Put ``other`` on a clock shared with ``ref``: header stamps when both have them
    and they are on one clock (offsets to bag time within ``SAME_CLOCK_TOLERANCE_S``),
    else bag time."""
    same_clock = (
        ref.clock == "header"
        and other.clock == "header"
        and abs(ref.offset_s - other.offset_s) <= SAME_CLOCK_TOLERANCE_S
    )
    ref_t, other_t = (ref.times_s, other.times_s) if same_clock else (ref.bag_time_s, other.bag_time_s)
    if not same_clock:
        log.info("%s: matching %s to depth on bag time", path, what or "a stream")
    order = np.argsort(other_t, kind="stable")
    return Sync(ref_t=ref_t, t=other_t[order], order=order, clock="header" if same_clock else "bag")


def quat_to_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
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


def to_rgb(msg) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of a sensor_msgs/Image colour message."""
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    encoding = str(msg.encoding).lower()
    channels = {
        "rgb8": 3,
        "bgr8": 3,
        "rgba8": 4,
        "bgra8": 4,
        "mono8": 1,
        "8uc1": 1,
        "yuv422": 2,
        "uyvy": 2,
        "yuyv": 2,
    }.get(encoding)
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


COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "yuv422", "uyvy", "yuyv")


def image_pixels(msg, dtype: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) view of the pixels of a one-channel sensor_msgs/Image.

    dtype: "u2" (16UC1 / mono16) or "f4" (32FC1), byte order from ``is_bigendian``.
    size:  (width, height) the image must have (from CameraInfo), checked first.
    Raises ValueError naming what does not fit.
    """
    itemsize = np.dtype(dtype).itemsize
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    if size is not None and (width, height) != tuple(size):
        raise ValueError(f"image is {width}x{height}, camera_info says {size[0]}x{size[1]}")
    if step < itemsize * width or step % itemsize:
        raise ValueError(f"row step {step} does not fit {width} {itemsize}-byte pixels")
    data = msg.data
    if len(data) < step * height:
        raise ValueError(f"{len(data)} bytes of pixels, expected {step * height}")
    dt = np.dtype((">" if msg.is_bigendian else "<") + dtype)
    rows = np.frombuffer(data, dtype=dt, count=height * step // itemsize).reshape(height, step // itemsize)
    return rows[:, :width]


# --------------------------------------------------------------------------- #
# ROS 1: random access to message payloads
# --------------------------------------------------------------------------- #


class _BagFormatError(Exception):
    """A record of the bag cannot be parsed (internal; turned into SourceError/FrameError)."""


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
            raise _BagFormatError(
                f"chunk at byte {chunk_pos} declares {limit} bytes uncompressed (more than {MAX_CHUNK_BYTES})"
            )
        if chunk.compression == "lz4":
            import lz4.frame  # a dependency of rosbags

            dec = lz4.frame.LZ4FrameDecompressor()
        else:
            dec = bz2.BZ2Decompressor()
        data = dec.decompress(raw, max_length=limit + 1)
        if len(data) != limit:
            raise _BagFormatError(
                f"chunk at byte {chunk_pos} unpacks to {'more' if len(data) > limit else len(data)} "
                f"bytes, its header says {limit}"
            )
        with self._lock:
            self._cache[chunk_pos] = data
            while len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        return data

    def payload(self, entry: BagEntry, max_bytes: int | None = None) -> bytes | memoryview:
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


class Ros1Bag(RosBag):
    """A ROS 1 bag (format 2.0), messages fetched by position (module docstring).

    Raises ``SourceError`` (one line naming the file) when the file is missing,
    a directory, not a ROS bag, unindexed, truncated or damaged.
    """

    ros_version = 1
    storage = "rosbag1"

    def __init__(self, path: str) -> None:
        self.path = str(path)
        self._store: _MessageStore | None = None
        self._typestores: dict[int, object] = {}
        self._shared_typestore = None
        connections, entries = self._open_index()
        self.connections = {c.id: c for c in connections}
        self.entries: dict[str, list[BagEntry]] = {}
        for conn in connections:
            self.entries.setdefault(conn.topic, []).extend(entries[conn.id])
        for topic, topic_entries in self.entries.items():
            # several connections may share a topic; an entry must appear once
            self.entries[topic] = sorted(set(topic_entries))
        self.topics = {}
        for conn in connections:
            prev = self.topics.setdefault(conn.topic, conn.msgtype)
            if prev != conn.msgtype:
                self.topics[conn.topic] = ""
        chunk_positions = sorted({e.chunk_pos for es in self.entries.values() for e in es})
        try:
            self._store = _MessageStore(self.path, chunk_positions)
        except (OSError, _BagFormatError, struct.error) as exc:
            raise SourceError(f"{self.path}: truncated or damaged ROS bag ({one_line(exc)})") from None

    def _open_index(self):
        """Connections and per-connection index entries, via rosbags."""
        BagReader, ReaderError = _rosbags().rosbag1.Reader, _rosbags().rosbag1.ReaderError

        if not os.path.exists(self.path):
            raise SourceError(f"{self.path}: does not exist")
        if os.path.isdir(self.path):
            raise SourceError(f"{self.path}: is a directory, not a ROS 1 .bag file (nor a ROS 2 bag: no metadata.yaml)")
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
        index_pos = _bag_index_pos(head[len(magic) :]) if head.startswith(magic) else None
        if index_pos is not None and index_pos > size:
            raise SourceError(
                f"{self.path}: truncated ROS bag ({size} bytes, its index should start at byte {index_pos})"
            )

        bag = BagReader(self.path)
        try:
            bag.open()
        except ReaderError as exc:
            text = one_line(exc)
            if "not indexed" in text:
                problem = "bag has no index (recording interrupted?); run `rosbag reindex` on it"
            elif "version" in text and "not supported" in text:
                problem = f"unsupported ROS bag ({text})"
            else:
                problem = f"truncated or damaged ROS bag ({text})"
            raise SourceError(f"{self.path}: {problem}") from None
        except Exception as exc:  # rosbags lets struct/assert/decode errors through
            raise SourceError(
                f"{self.path}: truncated or damaged ROS bag ({type(exc).__name__}: {one_line(exc)})"
            ) from None
        try:
            connections = list(bag.connections)
            entries = {
                c.id: [BagEntry(e.time, e.chunk_pos, e.offset, c.id) for e in bag.indexes.get(c.id, [])]
                for c in connections
            }
        finally:
            bag.close()
        return connections, entries

    def _deserialize(self, entry: BagEntry, payload: bytes | memoryview):
        """Message object of ``payload``, with the type registered from the bag's definition."""
        store = self._typestores.get(entry.conn_id)
        conn = self.connections[entry.conn_id]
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

    def payload(self, entry: BagEntry, max_bytes: int | None = None) -> bytes | memoryview:
        """Serialized message at ``entry`` (its first ``max_bytes`` if given)."""
        if self._store is None:
            raise ValueError("the bag is closed")
        return self._store.payload(entry, max_bytes)

    def message(self, entry: BagEntry):
        return self._deserialize(entry, self.payload(entry))

    def header_stamps(self, topic: str) -> np.ndarray:
        """Header stamps read from the first 12 bytes of each payload (in file order, so
        uncompressed chunks cost a small read per message and compressed ones are
        decompressed once each)."""
        entries = self.entries.get(topic, [])
        stamps = np.full(len(entries), np.nan)
        failures = 0
        for i in sorted(range(len(entries)), key=lambda k: (entries[k].chunk_pos, entries[k].offset)):
            try:
                _, sec, nsec = _ROS1_STAMP.unpack_from(self.payload(entries[i], 12))
                stamps[i] = (sec * 1_000_000_000 + nsec) / 1e9
            except Exception as exc:  # counted; the message fails again, whole, when it is read
                failures += 1
                log.debug("%s: %s message %d unreadable: %s", self.path, topic, i, one_line(exc))
        if failures:
            log.warning("%s: %d messages on %s unreadable while indexing", self.path, failures, topic)
        return stamps

    def clear_cache(self) -> None:
        if self._store is not None:
            self._store.clear_cache()

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None


# --------------------------------------------------------------------------- #
# ROS 2
# --------------------------------------------------------------------------- #


#: characters of a path that sqlite's URI syntax reads as a query, a fragment or an escape
_URI_SPECIAL = re.compile(r"[?#%]")


class Ros2Bag(RosBag):
    """A ROS 2 bag folder or a single ``.db3`` / ``.mcap`` file (module docstring).

    Raises ``SourceError`` (one line naming the path) when it is missing, its
    metadata is unreadable, its storage is truncated or damaged, or it holds no
    messages.
    """

    ros_version = 2

    def __init__(self, path: str) -> None:
        self.path = str(path)
        rosbags = _rosbags()
        p = Path(path)
        if not p.exists():
            raise SourceError(f"{self.path}: does not exist")
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            raise SourceError(f"{self.path}: a folder without metadata.yaml is not a ROS 2 bag")
        self._lock = threading.Lock()
        self._cursors: dict[int, tuple[int, object]] = {}
        files = sorted(p.iterdir()) if p.is_dir() else [p]
        self.storage = "mcap" if any(f.suffix.lower() == ".mcap" for f in files) else "sqlite3"
        self._typestore = rosbags.typesys.get_typestore(rosbags.typesys.Stores.LATEST)
        self._reader = None
        self._open(p)
        storage_files = [f for f in files if f.suffix.lower() in (".db3", ".mcap")]
        declared = self._declared_count()
        indexed = sum(len(e) for e in self.entries.values())
        if p.is_dir() and len(storage_files) == 1 and declared and indexed < declared:
            # rosbags matches the folder's topics to the storage's on type and QoS: when
            # metadata.yaml and the storage disagree on QoS it finds no messages; the file alone has them
            log.info(
                "%s: metadata.yaml lists %d messages, its topics match %d; reading %s directly",
                self.path,
                declared,
                indexed,
                storage_files[0].name,
            )
            self.close()
            self._open(storage_files[0])

    def _uri_safe(self, p: Path) -> Path:
        """``p``, or a symbolic link to it in a private temporary folder when its path holds ``?``, ``#``
        or ``%``: rosbags opens sqlite3 storage as the URI ``file:PATH?immutable=1``, where those would
        start a query, a fragment or an escape, open another file (or none) and drop ``immutable=1``,
        the flag that keeps sqlite from writing ``-shm`` / ``-wal`` files beside the user's bag."""
        if not _URI_SPECIAL.search(str(p)):
            return p
        import tempfile

        self._drop_alias()
        self._alias_dir = tempfile.mkdtemp(prefix="evland3d-bag-")
        alias = Path(self._alias_dir) / ("bag" + (p.suffix if p.is_file() else ""))
        os.symlink(p.resolve(), alias)
        return alias

    def _drop_alias(self) -> None:
        folder, self._alias_dir = getattr(self, "_alias_dir", None), None
        if folder is not None:
            for name in os.listdir(folder):
                os.unlink(os.path.join(folder, name))
            os.rmdir(folder)

    def _declared_count(self) -> int:
        try:
            return int(self._reader.message_count)
        except Exception:  # no count in the metadata
            return 0

    def _open(self, p: Path) -> None:
        self._cursors = {}
        self._reader = _rosbags().rosbag2.Reader(self._uri_safe(p))
        try:
            self._reader.open()
        except Exception as exc:  # ReaderError, sqlite/apsw errors, yaml errors, struct errors
            raise SourceError(
                f"{self.path}: unreadable or damaged ROS 2 bag ({type(exc).__name__}: {one_line(exc)})"
            ) from None
        self.connections = {c.id: c for c in self._reader.connections}
        self.topics, by_topic = {}, {}
        for conn in self._reader.connections:
            prev = self.topics.setdefault(conn.topic, conn.msgtype)
            if prev != conn.msgtype:
                self.topics[conn.topic] = ""
            by_topic.setdefault(conn.topic, []).append(conn)
        self._conns_of = by_topic
        self._msgtype_ok: dict[int, bool] = {}
        self.entries = {}
        self._times: dict[int, np.ndarray] = {}
        self._stamps: dict[str, np.ndarray] = {}
        self._small: dict[BagEntry, bytes] = {}
        try:
            self._index()
        except Exception as exc:
            self.close()
            raise SourceError(
                f"{self.path}: truncated or damaged ROS 2 bag ({type(exc).__name__}: {one_line(exc)})"
            ) from None

    #: messages up to this size are kept from the indexing pass (CameraInfo, Imu, poses, tf)
    SMALL_MESSAGE_BYTES = 4096

    def _index(self) -> None:
        """One pass over every message: bag times, header stamps, and small payloads kept."""
        per_conn: dict[int, list[int]] = {c: [] for c in self.connections}
        stamps: dict[int, list[float]] = {c: [] for c in self.connections}
        small: dict[tuple[int, int], bytes] = {}
        for conn, time_ns, data in self._reader.messages(list(self.connections.values())):
            k = len(per_conn[conn.id])
            per_conn[conn.id].append(time_ns)
            stamps[conn.id].append(_cdr_stamp(data))
            if len(data) <= self.SMALL_MESSAGE_BYTES:
                small[conn.id, k] = bytes(data)
        for conn_id, times in per_conn.items():
            self._times[conn_id] = np.asarray(times, dtype=np.int64)
        for topic, conns in self._conns_of.items():
            entries, st = [], []
            for c in conns:
                entries += [BagEntry(t, k, 0, c.id) for k, t in enumerate(per_conn[c.id])]
                st += stamps[c.id]
            order = sorted(
                range(len(entries)), key=lambda i: (entries[i].time_ns, entries[i].conn_id, entries[i].chunk_pos)
            )
            self.entries[topic] = [entries[i] for i in order]
            self._stamps[topic] = np.asarray([st[i] for i in order], dtype=np.float64).reshape(-1)
        self._small = {
            e: small[e.conn_id, e.chunk_pos]
            for es in self.entries.values()
            for e in es
            if (e.conn_id, e.chunk_pos) in small
        }

    def _raw(self, entry: BagEntry) -> bytes:
        data = self._small.get(entry)
        if data is not None:
            return data
        with self._lock:
            cursor = self._cursors.get(entry.conn_id)
            if cursor is None or cursor[0] != entry.chunk_pos:
                # seek: the first message of this connection at the entry's bag time
                times = self._times[entry.conn_id]
                first = int(np.searchsorted(times, entry.time_ns, side="left"))
                gen = self._reader.messages([self.connections[entry.conn_id]], start=entry.time_ns)
                for _ in range(entry.chunk_pos - first):  # same-time messages before it
                    next(gen)
                cursor = (entry.chunk_pos, gen)
            ordinal, gen = cursor
            try:
                _, time_ns, data = next(gen)
            except StopIteration:
                self._cursors.pop(entry.conn_id, None)
                raise ValueError("message missing from the bag") from None
            self._cursors[entry.conn_id] = (ordinal + 1, gen)
        if time_ns != entry.time_ns:
            raise ValueError(f"message at {entry.time_ns} ns not found (storage gave {time_ns} ns)")
        return data

    def _ensure_type(self, conn) -> None:
        ok = self._msgtype_ok.get(conn.id)
        if ok is None:
            ok = conn.msgtype in self._typestore.fielddefs
            if not ok:
                msgdef = getattr(conn, "msgdef", None)
                text = getattr(msgdef, "data", "") if msgdef is not None else ""
                fmt = str(getattr(getattr(msgdef, "format", None), "name", "")).lower()
                if text:
                    typesys = _rosbags().typesys
                    try:
                        if fmt == "idl":
                            types = typesys.get_types_from_idl(text)
                        else:
                            types = typesys.get_types_from_msg(text, conn.msgtype)
                        self._typestore.register(types)
                        ok = True
                    except Exception as exc:
                        log.warning("%s: cannot register type %s: %s", self.path, conn.msgtype, one_line(exc))
            self._msgtype_ok[conn.id] = ok
        if not ok:
            raise ValueError(f"type {conn.msgtype} is not a known message type and the bag has no definition of it")

    def message(self, entry: BagEntry):
        conn = self.connections[entry.conn_id]
        self._ensure_type(conn)
        return self._typestore.deserialize_cdr(self._raw(entry), conn.msgtype)

    def header_stamps(self, topic: str) -> np.ndarray:
        return self._stamps.get(topic, np.zeros(0)).copy()

    def close(self) -> None:
        reader, self._reader = getattr(self, "_reader", None), None
        self._cursors = {}
        if reader is not None and getattr(reader, "is_open", False):
            try:
                reader.close()
            except Exception:  # already half-closed by a failed open
                pass
        self._drop_alias()


def _cdr_stamp(data: bytes | memoryview) -> float:
    """Header stamp (s) at the start of a CDR-serialized stamped message, NaN if it has none."""
    if len(data) < 12:
        return float("nan")
    little = data[1] & 1
    sec, nsec = (_CDR_STAMP_LE if little else _CDR_STAMP_BE).unpack_from(data, 4)
    if sec <= 0 or nsec >= 1_000_000_000:
        return float("nan")
    return (sec * 1_000_000_000 + nsec) / 1e9
