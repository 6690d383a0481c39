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
  librealsense reader: depth drivers publish rectified depth). One of another
  ``header.frame_id`` than the depth image's is another camera's model: refused
  (one warning when ``io.info_topic`` names it).
- ``sensor_msgs/Image`` colour (rgb8, bgr8, ...), when present and asked for.
- ``sensor_msgs/Imu``: ``linear_acceleration`` (specific force, REP 145: +9.81
  along up when still), rotated into the depth image's frame by ``/tf_static``
  when the bag links the two frames, else taken in the camera's axes (a WARNING
  naming both frames when they differ).
- poses: ``nav_msgs/Odometry`` (the pose of ``child_frame_id`` in
  ``header.frame_id``, composed with the ``/tf`` chain from ``child_frame_id``
  to the depth image's frame), ``geometry_msgs/PoseStamped`` (taken as the pose
  of the depth image's frame in ``header.frame_id``), or the ``/tf`` chain from
  the root of the tree to the depth image's frame (when that chain has a
  moving link). A pose source no tf links to the camera frame (Odometry's
  ``child_frame_id``, a moving /tf tree the camera is not in) is one
  SourceError naming the missing link. The world frame is the ROS world frame
  (REP 103/105: ENU, +z up), as evland3d's world.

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

Modules: :mod:`evland3d.io.ros_topics` (choosing the topics),
:mod:`evland3d.io.tf_tree` (the transform tree), :mod:`evland3d.io.ros_messages`
(decoding the messages); this one matches the streams to the depth frames.
"""

from __future__ import annotations

import logging

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.inputs import counted
from evland3d.io.base import Reader
from evland3d.io.common import (
    ASSOCIATION_WINDOW_S,
    COLOR_MAX_DT_S,
    IMU_WINDOW_S,
    POSE_ACCEL_CHECK_FRAMES,
    UnusableColour,
    warn_poses_tilted_from_gravity,
)
from evland3d.io.ros_messages import (
    COMPRESSED,
    ODOMETRY,
    TF,
    camera_intrinsics,
    decode_depth_message,
    distortion_of,
    header_frame,
    projection_problem,
    stamp_seconds,
    to_rgb,
    transform_matrix,
)
from evland3d.io.ros_topics import depth_kind, find_topics
from evland3d.io.rosbag import RosBag, StreamTimes, associate, one_line, open_bag
from evland3d.io.tf_tree import TfTree
from evland3d.types import Frame

log = logging.getLogger(__name__)

POSE_WINDOW_S = ASSOCIATION_WINDOW_S
"""A pose is matched to a depth frame only within this (the TUM association window)."""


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
        self._unusable_color = UnusableColour(str(path), log)
        self._bag: RosBag | None = bag if bag is not None else open_bag(self.path)
        try:
            self._setup(depth_topic, info_topic, imu_topic, pose_topic)
        except BaseException:
            self.close()
            raise

    def _setup(self, depth_topic, info_topic, imu_topic, pose_topic) -> None:
        bag = self._bag
        self.topics = find_topics(bag, depth_topic, info_topic, imu_topic, pose_topic)
        self._setup_depth()
        self._setup_camera_info(given=bool(info_topic))
        tf = (
            TfTree(bag, self._depth_times.clock)
            if bag.topics.get("/tf_static") == TF or bag.topics.get("/tf") == TF
            else None
        )
        self._tf = tf
        self._setup_imu(tf)
        self._setup_poses(tf, pose_topic)
        self._setup_color()
        if self._pose_kind is not None and self._imu_sync is not None:
            self._warn_poses_tilted_from_gravity()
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

    def _setup_depth(self) -> None:
        """The depth topic's messages, their encoding and times, and the camera frame; SourceError when empty."""
        bag = self._bag
        self._depth_entries = bag.entries[self.topics.depth]
        if not self._depth_entries:
            raise SourceError(f"{self.path}: the depth topic {self.topics.depth} has no messages")
        self._depth_is_compressed = bag.topics[self.topics.depth] == COMPRESSED
        self._depth_kind = depth_kind(bag, self.topics.depth)
        self._depth_times = StreamTimes.of(self._depth_entries, bag.header_stamps(self.topics.depth))
        first = bag.first(self.topics.depth)
        self.camera_frame = header_frame(first)

    def _setup_camera_info(self, given: bool) -> None:
        """The usable CameraInfo messages (intrinsics, distortion) and their association to the depth frames.

        A CameraInfo of another frame than the depth image's is another camera's model (the colour
        camera's, typically): a SourceError naming both frames, or (``given``: ``io.info_topic`` names
        the topic) one warning. An empty frame_id on either side cannot be compared and is accepted."""
        bag = self._bag
        entries, infos = bag.messages(self.topics.info, warn=False)
        total = len(bag.entries[self.topics.info])
        problems = ["undecodable"] * (total - len(entries))
        self._intrinsics, self._distortion, keep = [], [], []
        first_usable, frames = None, set()
        for entry, msg in zip(entries, infos):
            try:
                self._intrinsics.append(camera_intrinsics(msg))
                self._distortion.append(distortion_of(msg))
                keep.append(entry)
                frames.add(header_frame(msg))
                first_usable = msg if first_usable is None else first_usable
            except ValueError as exc:
                problems.append(one_line(exc))
        other = sorted(f for f in frames if f and self.camera_frame and f != self.camera_frame)
        if other:
            what = (
                f"{self.path}: the CameraInfo on {self.topics.info} is of frame {other[0]!r}, the depth image "
                f"on {self.topics.depth} of frame {self.camera_frame!r}: another camera's model"
            )
            if not given:
                raise SourceError(
                    what + " (record the depth image's CameraInfo, or name this topic with "
                    "--set io.info_topic=TOPIC to use it anyway)"
                )
            log.warning("%s; used, as io.info_topic names it", what)
        # one line for all of them: a bag holds a CameraInfo per frame, each as bad as the last
        why = next((p for p in problems if p != "undecodable"), "undecodable")
        if not keep:
            raise SourceError(
                f"{self.path}: no usable CameraInfo on {self.topics.info}: "
                + (f"{why} ({len(problems)} of {counted(total, 'message')})" if total else "the topic has no messages")
            )
        if problems:
            log.warning(
                "%s: %d of %d CameraInfo messages on %s unusable, skipped (%s)",
                self.path,
                len(problems),
                total,
                self.topics.info,
                why,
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
        projection = projection_problem(first_usable)
        if projection is not None:
            log.warning("%s: depth CameraInfo on %s: %s", self.path, self.topics.info, projection)
        model, coeffs = self._distortion[0]
        if any(abs(c) > 1e-9 for c in coeffs):
            log.warning(
                "%s: depth CameraInfo has %s distortion %s, not undone (depth is expected rectified)",
                self.path,
                model,
                coeffs,
            )

    def _warn_poses_tilted_from_gravity(self) -> None:
        """``warn_poses_tilted_from_gravity`` of the pose source against the IMU, each frame's pose and
        ``accel_cam`` as ``read`` gives them (no image decoded), over the first frames (at most ten times
        ``POSE_ACCEL_CHECK_FRAMES`` looked at)."""

        def pairs():
            for k in range(min(len(self), 10 * POSE_ACCEL_CHECK_FRAMES)):
                try:
                    T = self._pose_at(k)
                except FrameError:  # no pose near that frame: read says so
                    continue
                yield (None if T is None else T[:3, :3]), self._accel_at(k)

        warn_poses_tilted_from_gravity(f"{self.path} {self.topics.pose}", str(self.topics.imu), pairs())

    def _setup_imu(self, tf: TfTree | None) -> None:
        """The IMU's specific force, its association to the depth frames and its rotation into the camera frame."""
        bag = self._bag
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
                imu_frame = header_frame(msgs[0])
                T = (
                    tf.lookup(self.camera_frame, imu_frame, 0.0, np.inf)
                    if tf and imu_frame != self.camera_frame
                    else (np.eye(4) if imu_frame == self.camera_frame else None)
                )
                if T is None:  # another frame, nothing links it: an IMU mounted rotated gives a wrong gravity
                    log.warning(
                        "%s: no tf links the IMU frame %r (%s) to the depth camera frame %r; the IMU's axes are "
                        "assumed to be the camera's (a wrong gravity if it is mounted rotated: record /tf_static)",
                        self.path,
                        imu_frame,
                        self.topics.imu,
                        self.camera_frame,
                    )
                else:
                    self._R_cam_imu = T[:3, :3]

    def _setup_poses(self, tf: TfTree | None, pose_topic: str | None) -> None:
        """Where the camera poses come from: a moving /tf chain, a pose topic, or none."""
        self._pose_kind, self._pose_sync, self._poses = None, None, None
        if self.topics.pose == "/tf":
            chain = tf.chain(self.camera_frame) if tf else [self.camera_frame]
            if tf is not None and tf.moving(chain):
                self._pose_kind, self.world_frame = "tf", chain[-1]
            else:
                self._refuse_unlinked_tf(tf, chain)
                if pose_topic:
                    raise SourceError(
                        f"{self.path}: /tf has no moving chain from a world frame to the camera frame "
                        f"{self.camera_frame!r} (its chain: {' <- '.join(chain)})"
                    )
                log.info("%s: /tf does not move the camera frame %r; no poses", self.path, self.camera_frame)
        elif self.topics.pose:
            self._setup_pose_topic(self.topics.pose)

    def _refuse_unlinked_tf(self, tf: TfTree | None, chain: list[str]) -> None:
        """SourceError when /tf moves a frame in a tree the camera frame is not in (a pose source that
        cannot reach the camera: /tf_static not recorded), as for an Odometry topic's child frame.
        Moving links in the camera's own tree (wheels, joints) that are not on its chain give no pose."""
        if tf is None:
            return
        apart = sorted(f for f in tf.dynamic if tf.chain(f)[-1] != chain[-1])
        if apart:
            body = max(apart, key=lambda f: len(tf.chain(f)))  # the deepest moving frame: base_link
            raise self._unlinked("/tf", body, tf.chain(body)[-1])

    def _unlinked(self, source: str, body: str, world: str) -> SourceError:
        """The one refusal of a pose source whose frame no tf links to the camera frame (/tf, Odometry)."""
        return SourceError(
            f"{self.path}: {source} gives the pose of {body!r} in {world!r}, but no tf links {body!r} to the "
            f"depth camera frame {self.camera_frame!r}: its poses cannot be used (/tf_static not recorded?)"
        )

    def _setup_color(self) -> None:
        """The colour images' association to the depth frames (when ``load_color`` and the bag has them)."""
        bag = self._bag
        self._color_sync = None
        if self.load_color and self.topics.color:
            centries = bag.entries[self.topics.color]
            self._color_entries = centries
            self._color_sync = associate(
                self._depth_times, StreamTimes.of(centries, bag.header_stamps(self.topics.color)), "colour", self.path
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
        self.world_frame = header_frame(msgs[0])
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
                raise self._unlinked(topic, body, self.world_frame)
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
            why = f"{self.path}: colour message {j} of {self.topics.color} cannot be decoded ({one_line(exc)})"
            self._unusable_color.unusable(index, why)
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
        super().close()


def _stamps_of(msgs, entries, keep) -> np.ndarray:
    """Header stamps (s) of the messages whose entries are in ``keep``, NaN where absent."""
    kept = set(keep)
    out = []
    for entry, msg in zip(entries, msgs):
        if entry in kept:
            try:
                out.append(stamp_seconds(msg.header.stamp))
            except AttributeError:
                out.append(np.nan)
    return np.asarray(out, dtype=np.float64)
