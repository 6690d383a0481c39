"""A ROS 1 bag (format 2.0): rosbags reads the index, payloads are fetched by position (package docstring)."""

from __future__ import annotations

import bz2
import logging
import os
import struct
import threading
from collections import OrderedDict
from typing import NamedTuple

import numpy as np

from evland3d.errors import SourceError
from evland3d.inputs import counted
from evland3d.io.rosbag.bag import BagEntry, RosBag, import_rosbags, one_line

log = logging.getLogger(__name__)

_U32 = struct.Struct("<I")
_OP_MSG_DATA = b"\x02"
_OP_CHUNK = b"\x05"
_OP_CONNECTION = b"\x07"
_ROS1_STAMP = struct.Struct("<III")  # std_msgs/Header: seq, stamp.sec, stamp.nsec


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
    """A ROS 1 bag (format 2.0), messages fetched by position (package docstring).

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
        BagReader, ReaderError = import_rosbags().rosbag1.Reader, import_rosbags().rosbag1.ReaderError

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
        if not head.startswith(magic):  # rosbags: "Bag version 102 is not supported." for V1.2
            written = one_line(head.split(b"\n", 1)[0][len(b"#ROSBAG ") :].decode("utf-8", "backslashreplace"))[:20]
            raise SourceError(
                f"{self.path}: unsupported ROS bag version {written!r} (its header); evland3d reads version 2.0 "
                "(#ROSBAG V2.0, what ROS 1's rosbag writes)"
            )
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
            typesys = import_rosbags().typesys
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
            log.warning("%s: %s on %s unreadable while indexing", self.path, counted(failures, "message"), topic)
        return stamps

    def clear_cache(self) -> None:
        if self._store is not None:
            self._store.clear_cache()

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None
