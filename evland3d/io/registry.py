"""Pick the reader from the source (docs/design.md "Contract: inputs")."""

from __future__ import annotations

import os
import re
from pathlib import Path

from evland3d.config import IoConfig, RealSenseConfig
from evland3d.errors import SourceError
from evland3d.inputs import file_problem
from evland3d.io.base import Reader

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
# the files inside a recording folder a user may give in place of the folder, and what each is
_RECORDING_INDEXES = {
    "depth.txt": "index of a TUM RGB-D folder's depth images",
    "rgb.txt": "index of a TUM RGB-D folder's colour images",
    "groundtruth.txt": "pose file of a TUM RGB-D folder",
    "accelerometer.txt": "accelerometer file of a TUM RGB-D folder",
    "camera.json": "camera file of a recording folder",
    "metadata.yaml": "metadata of a ROS 2 bag",
}


def open_source(
    source: str,
    rate_hz: float = 10.0,
    load_color: bool = False,
    rs_cfg: RealSenseConfig | None = None,
    via_librealsense: bool = False,
    io_cfg: IoConfig | None = None,
) -> Reader:
    """A reader for ``source``: ``sitl://127.0.0.1:PORT`` (the camera of ``evland3d sitl``),
    ``realsense`` (the live camera), a ``.bag``, a ROS 2 bag, a TUM folder,
    a PLY/PCD file or folder.

    A ROS 1 ``.bag`` with the librealsense layout (``/device_N/...`` topics) is read by
    ``RealSenseBagReader``; any other ``.bag``, a folder with ``metadata.yaml`` and a
    ``.db3`` / ``.mcap`` file by ``RosBagReader`` from standard messages, with the topics
    of ``io_cfg`` (default ``IoConfig()``: all found from the message types).

    ``rs_cfg`` (default ``RealSenseConfig()``) sets the stream and post-processing of the
    live camera, and of a ``.bag`` when ``via_librealsense`` is set: then the bag is
    played back by librealsense through the live reader instead of being read by the
    pure-Python reader (for tests and comparison; needs pyrealsense2). For these two,
    colour follows ``rs_cfg.color``, not ``load_color``.
    An empty ``source`` is a ``SourceError`` (``Path("")`` would be the current folder).
    """
    if not source.strip():
        raise SourceError("the source is an empty path (give a recording, realsense or sitl://HOST:PORT)")
    if source.lower().startswith("sitl:"):  # the two named sources (``is_a_named_source``)
        from evland3d.io.sitl import SitlReader

        return SitlReader(source)
    if source == "realsense":
        from evland3d.io.realsense_live import RealSenseLiveReader

        return RealSenseLiveReader(rs_cfg if rs_cfg is not None else RealSenseConfig())
    p = Path(source)
    why = file_problem(p)
    if why == "not found" and _URL.match(source):  # Path("http://x") is "http:/x": say what was given
        raise SourceError(
            f"{source}: is a URL; evland3d reads recordings from local files and folders "
            "(sitl://HOST:PORT for the simulator's camera)"
        )
    if why == "is a folder":  # a recording folder: held shared while it is read (no recorder rewrites it)
        lock = _read_lock(p)
        try:
            reader = _open_path(p, why, rate_hz, load_color, rs_cfg, via_librealsense, io_cfg)
        except BaseException:
            if lock is not None:
                lock.close()
            raise
        reader._folder_lock = lock  # released by reader.close() (Reader.close)
        return reader
    if why is None:  # a file: one a run is writing (a ROS 1 .bag), or one in a folder a run is writing (a ROS 2
        # bag's .mcap / .db3 while simulate --record writes it) was "damaged" or "interrupted" (h15 P5)
        locks = [_read_lock(p, folder=False)]
        if _in_a_ros2_bag_folder(p):
            locks.append(_read_lock(Path(os.path.realpath(p)).parent, shown=p))  # through a link too (h16 P11)
        for lock in locks:
            if lock is not None:
                lock.close()
    return _open_path(p, why, rate_hz, load_color, rs_cfg, via_librealsense, io_cfg)


def _in_a_ros2_bag_folder(p: Path) -> bool:
    """Whether the file ``p`` (a link followed) is a ROS 2 bag's storage file in a folder no evland3d run made: the
    folder a recorder holds while it writes the bag (a run folder's lock says nothing of a complete bag in it,
    h16 P10)."""
    from evland3d.outputs import LOCK_NAME

    real = Path(os.path.realpath(p))
    return real.suffix.lower() in (".mcap", ".db3") and not (real.parent / LOCK_NAME).exists()


def _read_lock(p: Path, folder: bool = True, shown: Path | None = None):
    """The shared lock every reader of a recording folder holds (``inputs.FolderLock``); one line, naming
    ``shown`` (default ``p``), if a run is writing it (``simulate --record``)."""
    from evland3d.inputs import FolderInUse, FolderLock

    try:
        return FolderLock(p, folder=folder)
    except FolderInUse:
        raise SourceError(
            f"{shown or p}: an evland3d run is writing this recording (wait for it to end, or read a copy)"
        ) from None
    except OSError:  # cannot be opened as a folder: the checks below name why
        return None


def _open_path(
    p: Path,
    why: str | None,
    rate_hz: float,
    load_color: bool,
    rs_cfg: RealSenseConfig | None,
    via_librealsense: bool,
    io_cfg: IoConfig | None,
) -> Reader:
    if why == "not found":
        raise SourceError(f"{p}: no such file or folder")
    if why is not None and not why.startswith("is a"):  # a broken link, a link loop, a folder on the way not
        raise SourceError(f"{p}: {why}")  # searchable
    if why is not None and why != "is a folder":  # a FIFO, a socket, a device: no recording, whatever its name
        raise SourceError(f"{p}: {why}, not a recording")
    if why == "is a folder":  # one that cannot be searched: its files cannot even be looked at
        inside = file_problem(p / "depth.txt")
        if inside is not None and inside.startswith("cannot be accessed"):
            raise SourceError(f"{p}: {inside}")
    if p.is_file() and p.suffix.lower() == ".bag":
        if via_librealsense:
            from evland3d.io.realsense_live import RealSenseLiveReader

            return RealSenseLiveReader(rs_cfg if rs_cfg is not None else RealSenseConfig(), bag_path=str(p))
        from evland3d.io.realsense_bag import RealSenseBagReader, is_librealsense
        from evland3d.io.rosbag import Ros1Bag

        bag = Ros1Bag(str(p))
        if is_librealsense(bag):
            return RealSenseBagReader(str(p), load_color=load_color, bag=bag)
        return _ros_bag_reader(str(p), load_color, io_cfg, bag)
    from evland3d.io.rosbag import is_ros2_bag

    if is_ros2_bag(p):
        from evland3d.io.rosbag import Ros2Bag

        return _ros_bag_reader(str(p), load_color, io_cfg, Ros2Bag(str(p)))
    if p.is_dir() and os.path.lexists(p / "depth.txt"):  # also one that is no file: the TUM reader names it
        from evland3d.io.tum import TumReader

        return TumReader(
            p,
            load_color=load_color,
            max_pose_speed_mps=_io(io_cfg).max_pose_speed_mps,
            max_pose_rate_dps=_io(io_cfg).max_pose_rate_dps,
        )
    refuse_a_folder_that_is_no_source(p)
    if p.suffix.lower() in (".bag", ".db3", ".mcap"):  # a device so named is no recording
        raise SourceError(f"{p}: is not a regular file, not a {p.suffix} file")
    if p.suffix.lower() in (".ply", ".pcd") or p.is_dir():
        from evland3d.io.cloud import CloudReader

        return CloudReader(
            p,
            rate_hz=rate_hz,
            max_pose_speed_mps=_io(io_cfg).max_pose_speed_mps,
            max_pose_rate_dps=_io(io_cfg).max_pose_rate_dps,
        )
    if p.name.lower() in _RECORDING_INDEXES and p.parent.is_dir():  # a recording's index, not the recording
        raise SourceError(f"{p}: is the {_RECORDING_INDEXES[p.name.lower()]}; give its folder {p.parent} as the source")
    _refuse_a_part_of_a_recording(p)
    raise SourceError(
        f"{p}: unknown source type (expected a .bag, a ROS 2 bag folder with metadata.yaml, "
        "a .db3/.mcap file, a TUM folder with depth.txt, or .ply/.pcd files)"
    )


def is_a_named_source(source: str) -> bool:
    """Whether ``source`` names a live source, not a path: ``realsense`` (the camera), ``sitl://HOST:PORT``; a
    folder of that name in the working folder is not read (h24: a ``~/realsense`` folder kept the camera from
    opening)."""
    return source == "realsense" or source.lower().startswith("sitl:")


def refuse_a_folder_that_is_no_source(path: str | os.PathLike) -> None:
    """The SourceError ``open_source`` gives for the folder ``path`` that no reader reads (no ROS 2 bag, no TUM
    folder, no cloud folder: ``/``, a folder named ``x.bag``, a TUM folder without depth.txt); nothing for a
    folder a reader takes, or for no folder. Also run before a run's outputs are checked (``cli``): ``process /
    --out o1`` says / is no recording, not that o1 "lies inside the source recording /"."""
    from evland3d.io.rosbag import is_ros2_bag

    if is_a_named_source(os.fspath(path)):
        return
    p = Path(path)
    if not p.is_dir() or os.path.lexists(p / "depth.txt") or is_ros2_bag(p):
        return
    if p.suffix.lower() in (".bag", ".db3", ".mcap"):  # a folder so named is no recording (no "PLY folder")
        raise SourceError(f"{p}: is a folder, not a {p.suffix} file")
    _refuse_a_folder_that_is_no_recording(p)


def _refuse_a_part_of_a_recording(p: Path) -> None:
    """``p`` inside a TUM folder or a ROS 2 bag (its ``depth/`` folder, one of its PNGs): a SourceError naming
    the recording to give. Was: "folder holds no .ply or .pcd files" / "unknown source type"."""
    for up in (p.parent, p.parent.parent):
        if up == p:
            return
        kind = "TUM recording" if os.path.isfile(up / "depth.txt") else None
        if kind is None and os.path.isfile(up / "metadata.yaml"):
            kind = "ROS 2 bag"
        if kind is not None:
            raise SourceError(f"{p}: is a part of the {kind} {up}; give {up} as the source")


def _refuse_a_folder_that_is_no_recording(p: Path) -> None:
    """A folder with no cloud file, no depth.txt and no metadata.yaml: a SourceError saying what it
    looks like and lacks (a TUM folder without its index, a ROS 2 bag without its metadata), not only
    "no .ply or .pcd files"."""
    from evland3d.outputs import CLOUD_SUFFIXES

    try:
        names = {f.name.lower(): f for f in p.iterdir()}
    except OSError:
        return  # the cloud reader names the listing error
    if any(Path(n).suffix in CLOUD_SUFFIXES for n in names):
        return
    _refuse_a_part_of_a_recording(p)
    tum = [n for n in ("rgb.txt", "groundtruth.txt", "accelerometer.txt", "camera.json", "depth") if n in names]
    storage = sorted(n for n in names if Path(n).suffix in (".db3", ".mcap"))
    if storage:
        raise SourceError(
            f"{p}: holds {storage[0]} but no metadata.yaml, so it is no complete ROS 2 bag (rosbag2 writes "
            "metadata.yaml when the recording ends; `ros2 bag reindex` rebuilds it), nor a .ply/.pcd folder"
        )
    if tum:
        raise SourceError(
            f"{p}: holds {', '.join(tum)} but no depth.txt, the index of a TUM RGB-D folder's depth images"
        )
    raise SourceError(f"{p}: folder holds no .ply or .pcd files, no depth.txt (TUM) and no metadata.yaml (ROS 2 bag)")


def _io(io_cfg: IoConfig | None) -> IoConfig:
    return io_cfg if io_cfg is not None else IoConfig()


def _ros_bag_reader(path: str, load_color: bool, io_cfg: IoConfig | None, bag) -> Reader:
    from evland3d.io.ros_bag_reader import RosBagReader

    io_cfg = _io(io_cfg)
    return RosBagReader(
        path,
        load_color=load_color,
        depth_topic=io_cfg.depth_topic,
        info_topic=io_cfg.info_topic,
        imu_topic=io_cfg.imu_topic,
        pose_topic=io_cfg.pose_topic,
        bag=bag,
    )
