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
package's interface. Every problem with the container is a ``SourceError`` naming
the file; a single unreadable message raises in ``message()`` and is the
caller's to skip and count.

Modules: :mod:`.bag` (the ``RosBag`` interface and ``BagEntry``), :mod:`.ros1`
and :mod:`.ros2` (the two containers) and :mod:`.streams` (topics' time lines and
matching one stream to another). The messages themselves are decoded by
:mod:`evland3d.io.ros_messages`.
"""

from __future__ import annotations

import os
from pathlib import Path

from evland3d.io.rosbag.bag import BagEntry, RosBag, one_line
from evland3d.io.rosbag.ros1 import MAX_CHUNK_BYTES, Ros1Bag
from evland3d.io.rosbag.ros2 import Ros2Bag
from evland3d.io.rosbag.streams import SAME_CLOCK_TOLERANCE_S, StreamTimes, Sync, associate

__all__ = [
    "MAX_CHUNK_BYTES",
    "SAME_CLOCK_TOLERANCE_S",
    "BagEntry",
    "Ros1Bag",
    "Ros2Bag",
    "RosBag",
    "StreamTimes",
    "Sync",
    "associate",
    "is_ros2_bag",
    "one_line",
    "open_bag",
]


def open_bag(path: str) -> RosBag:
    """``Ros1Bag`` for a ``.bag`` file, ``Ros2Bag`` for a bag folder or a ``.db3``/``.mcap`` file."""
    p = Path(path)
    if p.is_dir() or p.suffix.lower() in (".db3", ".mcap"):
        return Ros2Bag(str(path))
    return Ros1Bag(str(path))


def is_ros2_bag(p: Path) -> bool:
    """A ROS 2 bag folder (``metadata.yaml`` inside, whatever it is: ``Ros2Bag`` says what is wrong with it)
    or a ``.db3`` / ``.mcap`` file."""
    return (p.is_dir() and os.path.lexists(p / "metadata.yaml")) or (
        p.is_file() and p.suffix.lower() in (".db3", ".mcap")
    )
