"""A ROS 2 bag folder or a single ``.db3`` / ``.mcap`` file, read through rosbags (package docstring)."""

from __future__ import annotations

import logging
import os
import re
import struct
import threading
from pathlib import Path

import numpy as np

from evland3d.errors import SourceError
from evland3d.inputs import file_problem
from evland3d.io.common import MAX_METADATA_BYTES, read_text_bounded
from evland3d.io.rosbag.bag import BagEntry, RosBag, import_rosbags, one_line

log = logging.getLogger(__name__)

_CDR_STAMP_LE = struct.Struct("<iI")  # after the 4-byte CDR encapsulation header: sec, nanosec
_CDR_STAMP_BE = struct.Struct(">iI")


#: characters of a path that sqlite's URI syntax reads as a query, a fragment or an escape
_URI_SPECIAL = re.compile(r"[?#%]")


def _holds(value) -> str:
    """What a YAML value is, in a user's words (not Python's type names)."""
    if isinstance(value, bool):
        return f"{str(value).lower()}"
    if isinstance(value, (int, float)):
        return f"the number {value!r:.40}"
    if isinstance(value, str):
        return f"the text {value!r:.40}"
    return "a list" if isinstance(value, list) else "a mapping" if isinstance(value, dict) else "nothing (null)"


def _check_metadata(path: Path, text: str) -> None:
    """SourceError naming the bag's ``metadata.yaml`` (``path``, of text ``text``) when it is no YAML mapping a
    ROS 2 bag's metadata could be: empty, no one YAML document (the config's parse, ``config.parse_yaml_text``:
    nested too deeply, two documents), not a mapping, no ``rosbag2_bagfile_information`` mapping, a
    ``relative_file_paths`` that is no list of names, or one that names a storage file twice (every message
    was read twice). Was rosbags' "Invalid bag metadata: 'NoneType' object is not subscriptable"."""
    from evland3d.config import YamlProblem, parse_yaml_text

    try:
        meta = parse_yaml_text(text)
    except YamlProblem as exc:
        raise SourceError(f"{path}: {exc}") from None
    if meta is None:
        raise SourceError(f"{path}: is empty (a ROS 2 bag's metadata is a rosbag2_bagfile_information mapping)")
    if not isinstance(meta, dict):
        raise SourceError(f"{path}: is not a mapping (it holds {_holds(meta)}), not a ROS 2 bag's metadata")
    info = meta.get("rosbag2_bagfile_information")
    if not isinstance(info, dict):
        got = "has none" if "rosbag2_bagfile_information" not in meta else f"holds {_holds(info)}"
        raise SourceError(f"{path}: rosbag2_bagfile_information is no mapping ({got}), not a ROS 2 bag's metadata")
    if "relative_file_paths" not in info:
        return  # rosbags names a missing key
    names = info["relative_file_paths"]
    if not isinstance(names, list):
        raise SourceError(f"{path}: relative_file_paths is no list of file names (it holds {_holds(names)})")
    odd = next((n for n in names if not isinstance(n, str)), None)
    if odd is not None or any(n is None for n in names):  # h24: [5] was "no list (it holds a list)"
        raise SourceError(f"{path}: relative_file_paths lists {_holds(odd)}, not a file name")
    seen: set[str] = set()
    for name in names:
        base = Path(name).name  # rosbags opens each entry's name in the bag's folder
        if base in seen:
            raise SourceError(
                f"{path}: relative_file_paths lists the storage file {base} twice (its messages would be read "
                "twice); list each file once"
            )
        seen.add(base)


class Ros2Bag(RosBag):
    """A ROS 2 bag folder or a single ``.db3`` / ``.mcap`` file (package docstring).

    Raises ``SourceError`` (one line naming the path) when it is missing, its
    metadata is unreadable, its storage is truncated or damaged, or it holds no
    messages.
    """

    ros_version = 2

    def __init__(self, path: str) -> None:
        self.path = str(path)
        rosbags = import_rosbags()
        p = Path(path)
        if not p.exists():
            raise SourceError(f"{self.path}: does not exist")
        files = sorted(p.iterdir()) if p.is_dir() else [p]
        if p.is_dir():
            if not os.path.lexists(p / "metadata.yaml"):
                raise SourceError(f"{self.path}: a folder without metadata.yaml is not a ROS 2 bag")
            for f in [p / "metadata.yaml"] + [f for f in files if f.suffix.lower() in (".db3", ".mcap")]:
                self._check_file(f)  # rosbags would read a folder's error, or block on a FIFO for ever
            # rosbags reads and parses metadata.yaml whole, with no bound (200 MB: minutes): bounded first,
            # SourceError "BAG/metadata.yaml: larger than 1 MiB, not a metadata file"
            _check_metadata(p / "metadata.yaml", read_text_bounded(p / "metadata.yaml", MAX_METADATA_BYTES))
        self._lock = threading.Lock()
        self._cursors: dict[int, tuple[int, object]] = {}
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

    def _check_file(self, f: Path) -> None:
        """SourceError naming the bag when its metadata or storage file ``f`` is no regular file."""
        why = file_problem(f)
        if why is not None:
            why = "is a " + why if why.startswith("broken") else why
            raise SourceError(f"{self.path}: {f.name} {why}" + (", not a file" if why.startswith("is a") else ""))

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
        self._reader = import_rosbags().rosbag2.Reader(self._uri_safe(p))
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
                    typesys = import_rosbags().typesys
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
