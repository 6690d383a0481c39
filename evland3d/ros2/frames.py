"""ROS 2 messages -> Frames, matched by time, handed to the onboard loop as a Reader.

``FrameAssembler`` gets the messages from the node's callbacks (any thread) and
``TopicReader`` hands the assembled frames to ``run_onboard`` (the loop's
thread) through a small queue. Nothing here imports rclpy: the messages only
need the standard field names (the bag reader's decoders are reused, so a
depth image means the same here as in a bag).

Time matching (message-filter style, on header stamps):
- CameraInfo: the latest received (a camera model does not change in flight).
- pose (nav_msgs/Odometry of the body, or geometry_msgs/PoseStamped of the
  camera optical frame): the nearest within 20 ms; a depth image waits up to
  ``match_wait_s`` for a pose stamped at or after it, so a pose that arrives
  just after its image is still used; none -> the frame is a FrameError
  (skipped and counted by the loop).
- IMU: the mean of the samples within +-50 ms (specific force, IMU axes taken
  as the camera's: realsense-ros publishes the IMU in an optical frame).
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.io.base import RateThinning, Reader, Thinned
from evland3d.io.common import IMU_WINDOW_S
from evland3d.io.ros_bag_reader import POSE_WINDOW_S
from evland3d.io.ros_messages import camera_intrinsics, decode_depth_message, transform_matrix
from evland3d.io.rosbag import one_line
from evland3d.types import Frame

log = logging.getLogger(__name__)

R_FLU_FRD = np.diag([1.0, -1.0, -1.0, 1.0])
"""(4, 4) body FRD (MAVLink, evland3d's mount) -> body FLU (ROS base_link, REP 103)."""

BUFFER_S = 2.0
"""Poses and IMU samples older than this (behind the newest) are dropped."""


def stamp_s(header) -> float:
    return int(header.stamp.sec) + int(header.stamp.nanosec) * 1e-9


class TopicReader(Reader):
    """An endless source: the frames ``FrameAssembler`` puts in, in arrival order.

    ``frames()`` ends when ``end()`` is called or after ``max_frames``; no frame for
    ``timeout_s`` after the first is a stale stream: SourceError (the loop holds and
    stops); before the first it waits. When the
    loop is slower than the camera, the oldest waiting frame is dropped (counted in
    ``dropped``): the loop always gets the newest images.
    """

    path = "ros2"

    def __init__(self, timeout_s: float = 2.0, maxsize: int = 2) -> None:
        self.timeout_s = float(timeout_s)
        self._q: queue.Queue = queue.Queue()  # bounded by put(), so that end() always has room
        self.maxsize = int(maxsize)
        self._lock = threading.Lock()
        self.dropped = 0
        self.delivered = 0
        self.clock = None  # frames carry host_time_s on time.monotonic, the loop's default clock

    @property
    def n_frames(self) -> int | None:
        return None

    @property
    def live(self) -> bool:
        return True

    def __len__(self) -> int:
        raise TypeError("ros2: a topic stream has no length (n_frames is None)")

    def read(self, index: int) -> Frame:
        raise TypeError("ros2: a topic stream cannot be read by index; iterate frames()")

    def put(self, item: Frame | FrameError) -> None:
        with self._lock:
            while self._q.qsize() >= self.maxsize:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    break
            self._q.put_nowait(item)

    def end(self) -> None:
        """Let ``frames()`` finish after the frames already queued."""
        self._q.put_nowait(None)

    def fail(self, error: SourceError) -> None:
        """Let ``frames()`` raise ``error`` after the frames already queued (the node takes no more messages)."""
        self._q.put_nowait(error)

    def frames(self, max_frames: int | None = None, min_period_s: float = 0.0):
        thinning, n = RateThinning(min_period_s), 0
        while max_frames is None or n < max_frames:
            try:
                item = self._q.get(timeout=self.timeout_s)
            except queue.Empty:
                if n == 0:  # not started yet: the camera may come up after the node
                    log.info("ros2: waiting for the first depth image")
                    continue
                raise SourceError(f"ros2: no depth frame for {self.timeout_s:g} s (stale stream)") from None
            if item is None:
                return
            if isinstance(item, SourceError):
                raise item
            n += 1
            self.delivered += 1
            if isinstance(item, FrameError):
                yield item
                continue
            if thinning.thinned(item.timestamp):
                yield Thinned(item.index, item.timestamp)
                continue
            yield item


class FrameAssembler:
    """Builds Frames from depth, CameraInfo, pose and IMU messages (module docstring).

    T_body_cam:  (4, 4) camera mount in body FRD (the loop's ``T_body_cam``); with
                 Odometry, T_world_cam = T_world_base(FLU) @ R_FLU_FRD @ T_body_cam.
    pose_type:   "odometry", "pose" or None (no pose topic: the loop takes the pose
                 from the autopilot over MAVLink).
    """

    def __init__(
        self,
        reader: TopicReader,
        T_body_cam: np.ndarray,
        pose_type: str | None = "odometry",
        use_imu: bool = True,
        match_wait_s: float = 0.1,
        clock=time.monotonic,
    ) -> None:
        if pose_type not in ("odometry", "pose", None):
            raise ValueError(f"pose_type must be 'odometry', 'pose' or None, got {pose_type!r}")
        self.reader, self.pose_type, self.use_imu = reader, pose_type, use_imu
        self.match_wait_s, self._clock = float(match_wait_s), clock
        self.T_base_cam = R_FLU_FRD @ np.asarray(T_body_cam, float)
        self._lock = threading.Lock()
        self.intrinsics = None
        self.world_frame: str | None = None
        self._poses: collections.deque = collections.deque()  # (t, T_world_cam)
        self._imu: collections.deque = collections.deque()  # (t, (3,) m/s^2)
        self._pending: collections.deque = collections.deque()  # (t, host_time, msg, compressed)
        self._index = 0

    # ---------------------------------------------------------------- callbacks

    def on_camera_info(self, msg) -> None:
        try:
            intr = camera_intrinsics(msg)
        except (ValueError, AttributeError) as exc:
            log.warning("ros2: CameraInfo unusable: %s", one_line(exc))
            return
        with self._lock:
            self.intrinsics = intr

    def on_imu(self, msg) -> None:
        a = msg.linear_acceleration
        with self._lock:
            self._imu.append((stamp_s(msg.header), np.array([a.x, a.y, a.z], float)))
            self._trim(self._imu)

    def on_pose(self, msg) -> None:
        try:
            if self.pose_type == "odometry":
                T = transform_matrix(msg.pose.pose) @ self.T_base_cam
            else:
                T = transform_matrix(msg.pose)
        except (AttributeError, ValueError) as exc:
            log.warning("ros2: pose unusable: %s", one_line(exc))
            return
        with self._lock:
            self.world_frame = str(msg.header.frame_id) or self.world_frame
            self._poses.append((stamp_s(msg.header), T))
            self._trim(self._poses)
        self.flush()

    def on_depth(self, msg, compressed: bool) -> None:
        with self._lock:
            self._pending.append((stamp_s(msg.header), self._clock(), msg, compressed))
        self.flush()

    def flush(self, force: bool = False) -> None:
        """Assemble the waiting depth images whose pose has come (or waited long enough)."""
        while True:
            with self._lock:
                if not self._pending:
                    return
                t, host, msg, compressed = self._pending[0]
                newest_pose = self._poses[-1][0] if self._poses else -math.inf
                ready = force or self.pose_type is None or newest_pose >= t or self._clock() - host >= self.match_wait_s
                if not ready:
                    return
                self._pending.popleft()
                index, self._index = self._index, self._index + 1
                item = self._assemble(index, t, host, msg, compressed)
            self.reader.put(item)

    # ---------------------------------------------------------------- assembly

    def _trim(self, buf: collections.deque) -> None:
        newest = buf[-1][0]
        while buf and buf[0][0] < newest - BUFFER_S:
            buf.popleft()

    def _assemble(self, index: int, t: float, host: float, msg, compressed: bool) -> Frame | FrameError:
        if self.intrinsics is None:
            return FrameError(f"ros2: depth frame {index}: no CameraInfo received yet")
        try:
            depth = decode_depth_message(msg, compressed, self.intrinsics)
        except (ValueError, AttributeError) as exc:
            return FrameError(f"ros2: depth frame {index}: cannot decode ({one_line(exc)})")
        T = None
        if self.pose_type is not None:
            best = min(self._poses, key=lambda p: abs(p[0] - t), default=None)
            if best is None or abs(best[0] - t) > POSE_WINDOW_S:
                return FrameError(f"ros2: depth frame {index}: no pose within {POSE_WINDOW_S * 1000:.0f} ms")
            T = best[1].copy()
        accel = None
        if self.use_imu:
            near = [a for ts, a in self._imu if abs(ts - t) <= IMU_WINDOW_S]
            accel = np.mean(near, axis=0) if near else None
        return Frame(
            index=index,
            timestamp=t,
            source="ros2",
            depth_m=depth,
            intrinsics=self.intrinsics,
            T_world_cam=T,
            accel_cam=accel,
            host_time_s=host,
        )
