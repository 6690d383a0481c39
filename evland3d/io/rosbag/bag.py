"""The interface every bag container serves (``RosBag``) and where one message lies (``BagEntry``)."""

from __future__ import annotations

import logging
import re
from typing import NamedTuple

import numpy as np

log = logging.getLogger(__name__)


def one_line(exc: BaseException) -> str:
    """An exception as one short line (rosbags nests argument tuples in its messages)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    text = re.sub(r"\('(.*)',\)", r"\1", text)
    return text[:200]


def import_rosbags():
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

    def messages(self, topic: str, warn: bool = True) -> tuple[list[BagEntry], list]:
        """All decodable messages on ``topic``: (their entries, the messages); the
        unreadable ones are counted in a warning (unless ``warn`` is False: the caller says it)."""
        kept, msgs, bad = [], [], 0
        for entry in self.entries.get(topic, []):
            try:
                msgs.append(self.message(entry))
                kept.append(entry)
            except Exception as exc:
                bad += 1
                log.debug("%s: message on %s unreadable: %s", self.path, topic, one_line(exc))
        if bad and warn:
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
