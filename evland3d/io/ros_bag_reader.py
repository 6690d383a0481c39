"""Reader for ROS bags with standard messages: ROS 1 ``.bag`` files and ROS 2 bags.

The bag is opened by the ROS-bag layer (``evland3d.io.rosbag``: ROS 1, ROS 2
sqlite3 or MCAP); this module knows the standard messages a depth camera
driver (realsense-ros, the Orbbec, ZED or OAK drivers, Gazebo's depth camera
plugin) and a flight stack publish:

- depth: ``sensor_msgs/Image`` with encoding ``16UC1`` / ``mono16`` (millimetres)
  or ``32FC1`` (metres; NaN / inf = no return), or ``sensor_msgs/CompressedImage``
  from ``compressed_depth_image_transport`` (format ``...; compressedDepth png``:
  a 12-byte header, then a 16-bit PNG of millimetres, or of quantised inverse
  depth for 32FC1). Lossy formats (JPEG) and RVL are refused.
- ``sensor_msgs/CameraInfo``: K of the depth image (the distortion model and
  coefficients are reported; non-zero coefficients are not undone, as for the
  librealsense reader: depth drivers publish rectified depth).
- ``sensor_msgs/Image`` colour (rgb8, bgr8, ...), when present and asked for.
- ``sensor_msgs/Imu``: ``linear_acceleration`` (specific force, REP 145: +9.81
  along up when still), rotated into the depth image's frame by ``/tf_static``
  when the bag links the two frames, else taken in the camera's axes.
- poses: ``nav_msgs/Odometry`` (the pose of ``child_frame_id`` in
  ``header.frame_id``, composed with the ``/tf`` chain from ``child_frame_id``
  to the depth image's frame), ``geometry_msgs/PoseStamped`` (taken as the pose
  of the depth image's frame in ``header.frame_id``), or the ``/tf`` chain from
  the root of the tree to the depth image's frame (when that chain has a
  moving link). The world frame is the ROS world frame (REP 103/105: ENU,
  +z up), as evland3d's world.

Topics are found from their types (``find_topics``); ``io.depth_topic``,
``io.info_topic``, ``io.imu_topic`` and ``io.pose_topic`` name them explicitly
(``io.pose_topic: /tf`` selects the tf chain). More than one candidate for a
topic that is needed (depth, CameraInfo, IMU, pose) is one error line listing
them.

Time: each frame's timestamp is the depth image's header stamp (bag time when
the stamps are missing). CameraInfo, IMU, colour and poses are matched to it on
the header stamps when both streams carry them on one clock, else on bag time
(``rosbag.associate``): CameraInfo the nearest, IMU the mean within +-50 ms,
colour the nearest within 50 ms, poses the nearest within 20 ms (the TUM
association window; a frame without a pose then is a FrameError, skipped and
counted).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.camera import intrinsics_problem
from evland3d.io.base import Reader
from evland3d.io.common import ASSOCIATION_WINDOW_S
from evland3d.io.rosbag import (
    COLOR_ENCODINGS,
    RosBag,
    StreamTimes,
    associate,
    image_pixels,
    one_line,
    open_bag,
    quat_to_rot,
    to_rgb,
)
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"

DEPTH_ENCODINGS = {"16uc1": "u2", "mono16": "u2", "32fc1": "f4"}
"""Image encodings read as depth, and their pixel type (u2: millimetres, f4: metres)."""

COLOR_MAX_DT_S = 0.05
"""A colour image is attached to a depth frame only if it is at most this far in time."""

IMU_WINDOW_S = 0.05
"""IMU samples within +- this of a depth frame are averaged into ``Frame.accel_cam``."""

POSE_WINDOW_S = ASSOCIATION_WINDOW_S
"""A pose is matched to a depth frame only within this (the TUM association window)."""

MM_PER_M = np.float32(1000.0)
"""16UC1 depth is millimetres (REP 118); metres = value / 1000, as the TUM reader divides by its depth scale."""

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
COMPRESSED_DEPTH_HEADER_BYTES = 12
"""compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]."""


@dataclass
class TopicChoice:
    """The topics a RosBagReader reads (None: the bag has none / not used)."""

    depth: str
    info: str
    imu: str | None
    pose: str | None  # an Odometry or PoseStamped topic, or "/tf"
    color: str | None


def _list(topics) -> str:
    topics = sorted(topics)
    return ", ".join(topics[:8]) + (f" (+{len(topics) - 8} more)" if len(topics) > 8 else "") if topics else "none"


def _depth_kind(bag: RosBag, topic: str) -> str | None:
    """ "u2" / "f4" for a raw depth Image topic, "png" for a lossless compressedDepth topic, else None."""
    msgtype = bag.topics.get(topic)
    if msgtype not in (IMAGE, COMPRESSED):
        return None
    msg = bag.first(topic)
    if msg is None:
        return None
    if msgtype == IMAGE:
        return DEPTH_ENCODINGS.get(str(msg.encoding).lower())
    return "png" if _compressed_depth_ok(str(msg.format)) is None else None


def _compressed_depth_ok(fmt: str) -> str | None:
    """None when a CompressedImage ``format`` is lossless depth we read, else why not."""
    f = fmt.lower()
    if "compresseddepth" not in f and not (("16uc1" in f or "mono16" in f) and "png" in f):
        return f"format {fmt!r} is not lossless depth (compressedDepth png)"
    if "rvl" in f:
        return f"format {fmt!r}: the RVL codec is not supported (record with png)"
    if "16uc1" not in f and "32fc1" not in f and "mono16" not in f and "compresseddepth" not in f:
        return f"format {fmt!r} names no depth encoding"
    return None


def _pick_one(what: str, key: str, candidates: list[str], path: str, required: bool) -> str | None:
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        return None
    raise SourceError(f"{path}: several {what} topics ({_list(candidates)}); choose one with --set {key}=TOPIC")


def find_topics(
    bag: RosBag,
    depth_topic: str | None = None,
    info_topic: str | None = None,
    imu_topic: str | None = None,
    pose_topic: str | None = None,
) -> TopicChoice:
    """Choose the topics (module docstring); raises SourceError when a needed one is
    missing, of the wrong type, unreadable or ambiguous."""
    path, types = bag.path, bag.topics

    def check(topic: str, key: str, wanted: tuple[str, ...]) -> str:
        if topic not in types:
            raise SourceError(f"{path}: {key}={topic} is not in the bag (its topics: {_list(types)})")
        if types[topic] not in wanted:
            raise SourceError(
                f"{path}: {key}={topic} is a {types[topic] or 'mixed-type topic'}, expected {' or '.join(wanted)}"
            )
        return topic

    # depth
    if depth_topic:
        check(depth_topic, "io.depth_topic", (IMAGE, COMPRESSED))
        if _depth_kind(bag, depth_topic) is None:
            msg = bag.first(depth_topic)
            why = (
                "no decodable message"
                if msg is None
                else f"encoding {msg.encoding!r} is not depth (16UC1, mono16, 32FC1)"
                if types[depth_topic] == IMAGE
                else _compressed_depth_ok(str(msg.format))
            )
            raise SourceError(f"{path}: io.depth_topic={depth_topic}: {why}")
        depth = depth_topic
    else:
        found = [t for t in sorted(types) if _depth_kind(bag, t) is not None]
        found = [t for t in found if not (t.endswith("/compressedDepth") and t.rsplit("/", 1)[0] in found)]
        if not found:
            images = [t for t, m in types.items() if m in (IMAGE, COMPRESSED)]
            raise SourceError(
                f"{path}: no depth image topic (sensor_msgs/Image 16UC1 or 32FC1, or a "
                f"compressedDepth png CompressedImage); "
                + (f"its image topics: {_list(images)}" if images else f"its topics: {_list(types)}")
            )
        depth = _pick_one("depth image", "io.depth_topic", found, path, True)

    # camera info: the image_transport sibling, else the only one
    base = depth[: -len("/compressedDepth")] if depth.endswith("/compressedDepth") else depth
    sibling = base.rsplit("/", 1)[0] + "/camera_info"
    infos = sorted(t for t, m in types.items() if m == CAMERA_INFO)
    if info_topic:
        info = check(info_topic, "io.info_topic", (CAMERA_INFO,))
    elif sibling in infos:
        info = sibling
    elif not infos:
        raise SourceError(
            f"{path}: no sensor_msgs/CameraInfo topic for the depth image {depth} "
            "(the camera model is needed; set io.info_topic if it has another type name)"
        )
    else:
        info = _pick_one("CameraInfo", "io.info_topic", infos, path, True)

    # IMU: a gyro-only topic carries no gravity
    imus = sorted(t for t, m in types.items() if m == IMU and "gyro" not in t.lower())
    imu = check(imu_topic, "io.imu_topic", (IMU,)) if imu_topic else _pick_one("IMU", "io.imu_topic", imus, path, False)

    # poses
    if pose_topic:
        pose = pose_topic if pose_topic == "/tf" else check(pose_topic, "io.pose_topic", (ODOMETRY, POSE_STAMPED))
        if pose == "/tf" and types.get("/tf") != TF:
            raise SourceError(f"{path}: io.pose_topic=/tf but the bag has no tf2_msgs/TFMessage /tf topic")
    else:
        poses = sorted(t for t, m in types.items() if m in (ODOMETRY, POSE_STAMPED))
        pose = _pick_one("pose (Odometry / PoseStamped)", "io.pose_topic", poses, path, False)
        if pose is None and types.get("/tf") == TF:
            pose = "/tf"  # used if the tree links a moving world frame to the camera (checked by the reader)

    # colour: optional, never an error; the one colour Image topic, preferring names with "color"
    colours = []
    for t, m in sorted(types.items()):
        if m == IMAGE and t != depth:
            msg = bag.first(t)
            if msg is not None and str(msg.encoding).lower() in COLOR_ENCODINGS and "depth" not in t.lower():
                colours.append(t)
    named = [t for t in colours if "color" in t.lower() or "rgb" in t.lower()]
    color = (named or colours)[0] if len(named or colours) == 1 else None
    if color is None and colours:
        log.info("%s: several colour image topics (%s), none used", path, _list(colours))
    return TopicChoice(depth, info, imu, pose, color)


# --------------------------------------------------------------------------- #
# Transforms
# --------------------------------------------------------------------------- #


def transform_matrix(tr) -> np.ndarray:
    """(4, 4) of a geometry_msgs/Transform or Pose (translation/position + rotation/orientation)."""
    t = getattr(tr, "translation", None) or tr.position
    q = getattr(tr, "rotation", None) or tr.orientation
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q.x, q.y, q.z, q.w)
    T[:3, 3] = (t.x, t.y, t.z)
    if not np.all(np.isfinite(T)):
        raise ValueError("non-finite transform")
    return T


def _stamp_s(stamp) -> float:
    return (int(stamp.sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))) / 1e9


class TfTree:
    """The ``/tf`` and ``/tf_static`` transforms of a bag.

    Every edge is ``parent -> child`` with T_parent_child (4, 4) (maps child
    coordinates to parent coordinates). Static edges are constant; dynamic
    ones are looked up at the nearest stamp within ``window_s``.
    """

    def __init__(self, bag: RosBag, clock: str) -> None:
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        dynamic: dict[str, tuple[str, list[float], list[np.ndarray]]] = {}
        bad = 0
        for topic, is_static in (("/tf_static", True), ("/tf", False)):
            if bag.topics.get(topic) != TF:
                continue
            entries, msgs = bag.messages(topic)
            for entry, msg in zip(entries, msgs):
                for ts in msg.transforms:
                    try:
                        parent, child = str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/")
                        T = transform_matrix(ts.transform)
                    except (AttributeError, ValueError):
                        bad += 1
                        continue
                    if is_static:
                        self.static[child] = (parent, T)
                    else:
                        t = _stamp_s(ts.header.stamp) if clock == "header" else entry.time_ns / 1e9
                        d = dynamic.setdefault(child, (parent, [], []))
                        d[1].append(t)
                        d[2].append(T)
        if bad:
            log.warning("%s: %d tf transforms unreadable, skipped", bag.path, bad)
        self.dynamic: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for child, (parent, ts, Ts) in dynamic.items():
            order = np.argsort(ts, kind="stable")
            self.dynamic[child] = (parent, np.asarray(ts)[order], np.asarray(Ts)[order])

    def parent(self, frame: str) -> str | None:
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        if frame in self.static:
            return self.static[frame][0]
        return None

    def chain(self, frame: str) -> list[str]:
        """[frame, its parent, ..., root]."""
        out = [frame]
        while (p := self.parent(out[-1])) is not None and p not in out:
            out.append(p)
        return out

    def moving(self, frames: list[str]) -> bool:
        return any(f in self.dynamic for f in frames[:-1])

    def lookup(self, target: str, source: str, t: float, window_s: float) -> np.ndarray | None:
        """T_target_source at time t (source coordinates -> target coordinates), None if
        the tree does not link them or a moving link has no transform within window_s."""
        up = self.chain(source)
        if target not in up:
            down = self.chain(target)
            common = next((f for f in up if f in down), None)
            if common is None:
                return None
            a = self._to_ancestor(source, common, t, window_s)
            b = self._to_ancestor(target, common, t, window_s)
            return None if a is None or b is None else np.linalg.inv(b) @ a
        return self._to_ancestor(source, target, t, window_s)

    def _to_ancestor(self, frame: str, ancestor: str, t: float, window_s: float) -> np.ndarray | None:
        T = np.eye(4)
        while frame != ancestor:
            if frame in self.dynamic:
                parent, ts, Ts = self.dynamic[frame]
                i = int(np.searchsorted(ts, t))
                best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t), default=None)
                if best is None or abs(ts[best] - t) > window_s:
                    return None
                edge = Ts[best]
            else:
                parent, edge = self.static[frame]
            T = edge @ T
            frame = parent
        return T


# --------------------------------------------------------------------------- #
# The reader
# --------------------------------------------------------------------------- #


class RosBagReader(Reader):
    """Depth frames of a ROS 1 or ROS 2 bag of standard messages (module docstring).

    ``read(i)`` gives ``depth_m`` (H, W) float32 metres along the optical axis
    (0 = no return), ``intrinsics`` from the matching CameraInfo,
    ``T_world_cam`` (4, 4) from the pose source when the bag has one,
    ``accel_cam`` (3,) m/s^2 in the depth image's frame when it has an IMU, and
    ``color`` (H, W, 3) uint8 RGB when ``load_color`` and a colour topic exist.

    Raises ``SourceError`` (one line naming the bag) when the bag cannot be
    opened or has no usable depth / CameraInfo topic, or a topic is ambiguous,
    of the wrong type or unreadable; ``read(i)`` raises ``FrameError`` for one
    depth message that cannot be decoded or has no pose within 20 ms.
    """

    def __init__(
        self,
        path: str,
        load_color: bool = False,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        imu_topic: str | None = None,
        pose_topic: str | None = None,
        bag: RosBag | None = None,
    ) -> None:
        self.path = str(path)
        self.load_color = load_color
        self._bag: RosBag | None = bag if bag is not None else open_bag(self.path)
        try:
            self._setup(depth_topic, info_topic, imu_topic, pose_topic)
        except BaseException:
            self.close()
            raise

    def _setup(self, depth_topic, info_topic, imu_topic, pose_topic) -> None:
        bag = self._bag
        self.topics = find_topics(bag, depth_topic, info_topic, imu_topic, pose_topic)
        self._depth_entries = bag.entries[self.topics.depth]
        if not self._depth_entries:
            raise SourceError(f"{self.path}: the depth topic {self.topics.depth} has no messages")
        self._depth_is_compressed = bag.topics[self.topics.depth] == COMPRESSED
        self._depth_kind = _depth_kind(bag, self.topics.depth)
        self._depth_times = StreamTimes.of(self._depth_entries, bag.header_stamps(self.topics.depth))
        first = bag.first(self.topics.depth)
        self.camera_frame = str(first.header.frame_id).lstrip("/") if first is not None else ""

        # camera info
        entries, infos = bag.messages(self.topics.info)
        self._intrinsics, self._distortion, keep = [], [], []
        for entry, msg in zip(entries, infos):
            try:
                self._intrinsics.append(camera_intrinsics(msg))
                self._distortion.append(_distortion(msg))
                keep.append(entry)
            except ValueError as exc:
                log.warning("%s: CameraInfo on %s unusable: %s", self.path, self.topics.info, one_line(exc))
        if not keep:
            raise SourceError(
                f"{self.path}: no usable CameraInfo on {self.topics.info} (no message with a valid K, width and height)"
            )
        self._info_sync = associate(
            self._depth_times, StreamTimes.of(keep, _stamps_of(infos, entries, keep)), "CameraInfo", self.path
        )
        self.intrinsics = self._intrinsics[0]
        if len(set(self._intrinsics)) > 1:
            log.warning(
                "%s: the camera model changes during the bag (%d distinct); each frame takes the nearest",
                self.path,
                len(set(self._intrinsics)),
            )
        model, coeffs = self._distortion[0]
        if any(abs(c) > 1e-9 for c in coeffs):
            log.warning(
                "%s: depth CameraInfo has %s distortion %s, not undone (depth is expected rectified)",
                self.path,
                model,
                coeffs,
            )

        tf = (
            TfTree(bag, self._depth_times.clock)
            if bag.topics.get("/tf_static") == TF or bag.topics.get("/tf") == TF
            else None
        )
        self._tf = tf

        # IMU
        self._imu_sync, self._imu_values, self._R_cam_imu = None, None, np.eye(3)
        if self.topics.imu:
            entries, msgs = bag.messages(self.topics.imu)
            values = np.full((len(msgs), 3), np.nan)
            for k, m in enumerate(msgs):
                a = m.linear_acceleration
                values[k] = a.x, a.y, a.z
            if len(msgs):
                self._imu_values = values
                self._imu_sync = associate(
                    self._depth_times, StreamTimes.of(entries, _stamps_of(msgs, entries, entries)), "IMU", self.path
                )
                imu_frame = str(msgs[0].header.frame_id).lstrip("/")
                T = (
                    tf.lookup(self.camera_frame, imu_frame, 0.0, np.inf)
                    if tf and imu_frame != self.camera_frame
                    else (np.eye(4) if imu_frame == self.camera_frame else None)
                )
                if T is None:
                    log.info(
                        "%s: no tf from the IMU frame %r to the camera frame %r; IMU axes taken as the camera's",
                        self.path,
                        imu_frame,
                        self.camera_frame,
                    )
                else:
                    self._R_cam_imu = T[:3, :3]

        # poses
        self._pose_kind, self._pose_sync, self._poses = None, None, None
        if self.topics.pose == "/tf":
            chain = tf.chain(self.camera_frame) if tf else [self.camera_frame]
            if tf is not None and tf.moving(chain):
                self._pose_kind, self.world_frame = "tf", chain[-1]
            elif pose_topic:
                raise SourceError(
                    f"{self.path}: /tf has no moving chain from a world frame to the camera frame "
                    f"{self.camera_frame!r} (its chain: {' <- '.join(chain)})"
                )
            else:
                log.info("%s: /tf does not move the camera frame %r; no poses", self.path, self.camera_frame)
        elif self.topics.pose:
            self._setup_pose_topic(self.topics.pose)

        # colour
        self._color_sync = None
        if self.load_color and self.topics.color:
            centries = bag.entries[self.topics.color]
            self._color_entries = centries
            self._color_sync = associate(
                self._depth_times, StreamTimes.of(centries, bag.header_stamps(self.topics.color)), "colour", self.path
            )
        log.info(
            "%s: %d depth frames on %s (%s), CameraInfo %s, IMU %s, poses %s, colour %s",
            self.path,
            len(self),
            self.topics.depth,
            self._depth_kind,
            self.topics.info,
            self.topics.imu or "none",
            self._pose_kind or "none",
            self.topics.color if self._color_sync else "none",
        )

    def _setup_pose_topic(self, topic: str) -> None:
        bag = self._bag
        entries, msgs = bag.messages(topic)
        if not msgs:
            raise SourceError(f"{self.path}: the pose topic {topic} has no decodable message")
        poses, keep = [], []
        for entry, msg in zip(entries, msgs):
            try:
                poses.append(transform_matrix(msg.pose.pose if bag.topics[topic] == ODOMETRY else msg.pose))
                keep.append(entry)
            except (AttributeError, ValueError):
                pass
        if not keep:
            raise SourceError(f"{self.path}: no usable pose on {topic}")
        self.world_frame = str(msgs[0].header.frame_id).lstrip("/")
        self._poses = np.asarray(poses)
        self._pose_sync = associate(
            self._depth_times, StreamTimes.of(keep, _stamps_of(msgs, entries, keep)), "poses", self.path
        )
        body = str(msgs[0].child_frame_id).lstrip("/") if bag.topics[topic] == ODOMETRY else self.camera_frame
        self._pose_body = body
        if body and body != self.camera_frame:
            if (
                self._tf is None
                or self._tf.lookup(body, self.camera_frame, self._depth_times.times_s[0], np.inf) is None
            ):
                raise SourceError(
                    f"{self.path}: {topic} gives the pose of {body!r}, but no /tf links it to the "
                    f"depth camera frame {self.camera_frame!r}"
                )
        self._pose_kind = bag.topics[topic].rsplit("/", 1)[-1]

    # ------------------------------------------------------------------ API

    def __len__(self) -> int:
        return len(self._depth_entries)

    def _check_index(self, index: int) -> int:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: frame {index} out of range (0..{len(self) - 1})")
        return int(index)

    def timestamp(self, index: int) -> float:
        return float(self._depth_times.times_s[self._check_index(index)])

    def read(self, index: int) -> Frame:
        index = self._check_index(index)
        if self._bag is None:
            raise ValueError("the reader is closed")
        j = self._info_sync.nearest(index, np.inf)
        intr = self._intrinsics[j]
        try:
            depth_m = decode_depth_message(
                self._bag.message(self._depth_entries[index]), self._depth_is_compressed, intr
            )
        except Exception as exc:
            raise FrameError(f"{self.path}: depth frame {index}: cannot decode ({one_line(exc)})") from None
        return Frame(
            index=index,
            timestamp=float(self._depth_times.times_s[index]),
            source=self.path,
            depth_m=depth_m,
            intrinsics=intr,
            T_world_cam=self._pose_at(index),
            accel_cam=self._accel_at(index),
            color=self._color_at(index),
        )

    def _pose_at(self, index: int) -> np.ndarray | None:
        if self._pose_kind is None:
            return None
        t = self._depth_times.times_s[index]
        if self._pose_kind == "tf":
            T = self._tf.lookup(self.world_frame, self.camera_frame, t, POSE_WINDOW_S)
        else:
            j = self._pose_sync.nearest(index, POSE_WINDOW_S)
            T = None
            if j is not None:
                T = self._poses[j]
                if self._pose_body != self.camera_frame:
                    T_body_cam = self._tf.lookup(self._pose_body, self.camera_frame, t, POSE_WINDOW_S)
                    T = None if T_body_cam is None else T @ T_body_cam
        if T is None:
            raise FrameError(
                f"{self.path}: depth frame {index}: no pose within {POSE_WINDOW_S * 1000:.0f} ms ({self.topics.pose})"
            )
        return T

    def _accel_at(self, index: int) -> np.ndarray | None:
        if self._imu_sync is None:
            return None
        samples = self._imu_values[self._imu_sync.window(index, IMU_WINDOW_S)]
        samples = samples[np.isfinite(samples).all(axis=1)]
        if len(samples) == 0:
            return None
        return self._R_cam_imu @ samples.mean(axis=0)

    def _color_at(self, index: int) -> np.ndarray | None:
        if self._color_sync is None:
            return None
        j = self._color_sync.nearest(index, COLOR_MAX_DT_S)
        if j is None:
            return None
        try:
            return to_rgb(self._bag.message(self._color_entries[j]))
        except Exception as exc:  # colour is optional: the depth frame stays usable
            log.warning("%s: frame %d: colour image unusable: %s", self.path, index, one_line(exc))
            return None

    def describe(self) -> dict:
        t, intr = self._depth_times.times_s, self.intrinsics
        model, coeffs = self._distortion[0]
        return {
            "path": self.path,
            "format": f"ROS {self._bag.ros_version} bag ({self._bag.storage})",
            "frames": len(self),
            "depth_topic": self.topics.depth,
            "depth_encoding": {"u2": "16UC1 (mm)", "f4": "32FC1 (m)", "png": "compressedDepth png"}[self._depth_kind],
            "info_topic": self.topics.info,
            "imu_topic": self.topics.imu,
            "pose_topic": self.topics.pose if self._pose_kind else None,
            "color_topic": self.topics.color,
            "camera_frame": self.camera_frame,
            "intrinsics": {
                "width": intr.width,
                "height": intr.height,
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.cx,
                "cy": intr.cy,
            },
            "distortion": {"model": model, "coeffs": coeffs},
            "has_color": self.topics.color is not None,
            "has_imu": self._imu_sync is not None,
            "has_poses": self._pose_kind is not None,
            "time_base": "header stamp" if self._depth_times.clock == "header" else "bag time",
            "start_time_s": float(t[0]),
            "duration_s": float(t[-1] - t[0]),
        }

    def clear_cache(self) -> None:
        if self._bag is not None:
            self._bag.clear_cache()

    def close(self) -> None:
        bag, self._bag = getattr(self, "_bag", None), None
        if bag is not None:
            bag.close()


def _stamps_of(msgs, entries, keep) -> np.ndarray:
    """Header stamps (s) of the messages whose entries are in ``keep``, NaN where absent."""
    kept = set(keep)
    out = []
    for entry, msg in zip(entries, msgs):
        if entry in kept:
            try:
                out.append(_stamp_s(msg.header.stamp))
            except AttributeError:
                out.append(np.nan)
    return np.asarray(out, dtype=np.float64)


def camera_intrinsics(msg) -> CameraIntrinsics:
    k = np.asarray(msg.K if hasattr(msg, "K") else msg.k, dtype=np.float64)  # ROS 1 / ROS 2 field names
    if k.size != 9 or not np.all(np.isfinite(k)):
        raise ValueError("K is not 9 finite numbers")
    intr = CameraIntrinsics(
        width=int(msg.width), height=int(msg.height), fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5])
    )
    problem = intrinsics_problem(intr)
    if problem is not None:
        raise ValueError(f"no valid intrinsics: {problem}")
    return intr


def _distortion(msg) -> tuple[str, list[float]]:
    coeffs = [float(v) for v in (msg.D if hasattr(msg, "D") else msg.d)]
    return str(msg.distortion_model), coeffs


def decode_depth_message(msg, compressed: bool, intr: CameraIntrinsics) -> np.ndarray:
    """(H, W) float32 metres (0 = no return) of a depth sensor_msgs/Image (16UC1 / mono16 mm, 32FC1 m)
    or, when ``compressed``, a compressedDepth CompressedImage; its size must be ``intr``'s.
    Raises ValueError naming what is wrong."""
    size = (intr.width, intr.height)
    if compressed:
        return decode_compressed_depth(str(msg.format), bytes(msg.data), size)
    kind = DEPTH_ENCODINGS.get(str(msg.encoding).lower())
    if kind is None:
        raise ValueError(f"encoding {msg.encoding!r} is not depth (16UC1, mono16, 32FC1)")
    px = image_pixels(msg, kind, size)
    depth = px.astype(np.float32)
    if kind == "u2":
        depth /= MM_PER_M  # in place: = float32(px) / 1000, as the TUM reader
    else:
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def decode_compressed_depth(fmt: str, data: bytes, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres of a compressedDepth PNG CompressedImage (0 = no return).

    ``data``: compressed_depth_image_transport's 12-byte ConfigHeader (int32
    format, float32 depthQuantA, depthQuantB) then the PNG (a plain 16-bit PNG
    is also taken). 16UC1: PNG values are millimetres. 32FC1: PNG values v are
    quantised inverse depth, depth = depthQuantA / (v - depthQuantB), v = 0 no
    return. ``size`` (width, height) is checked from the PNG header before
    decoding.
    """
    import cv2

    why = _compressed_depth_ok(fmt)
    if why is not None:
        raise ValueError(why)
    if data[:8] == _PNG_MAGIC:
        header, png = None, data
    elif data[COMPRESSED_DEPTH_HEADER_BYTES : COMPRESSED_DEPTH_HEADER_BYTES + 8] == _PNG_MAGIC:
        header, png = data[:COMPRESSED_DEPTH_HEADER_BYTES], data[COMPRESSED_DEPTH_HEADER_BYTES:]
    else:
        raise ValueError("compressedDepth data holds no PNG")
    if len(png) < 24 or png[12:16] != b"IHDR":
        raise ValueError("PNG header is cut short")
    w, h = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    if (w, h) != tuple(size):
        raise ValueError(f"image is {w}x{h}, camera_info says {size[0]}x{size[1]}")
    raw = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError("PNG is not one 16-bit channel")
    if "32fc1" in fmt.lower():
        if header is None:
            raise ValueError("32FC1 compressedDepth without its quantisation header")
        quant_a, quant_b = np.frombuffer(header, dtype="<f4", count=2, offset=4)
        v = raw.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(v > 0, quant_a / (v - quant_b), 0.0).astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    depth = raw.astype(np.float32)
    depth /= MM_PER_M
    return depth
