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

It is one specialisation of the ROS-bag layer (``evland3d.io.rosbag``: the
bag is opened as a ``Ros1Bag``, messages fetched by position, types from the
bag's own definitions); this module only knows the librealsense topic layout.
Depth pixels are only decoded in :meth:`RealSenseBagReader.read`. Bags with
standard ROS topics are read by ``evland3d.io.ros_bag_reader.RosBagReader``.

Two clocks exist in a bag: the *bag time* (when librealsense recorded the
message, nanoseconds since the recording started) and the *header stamp*
(the frame timestamp from the device, usually its hardware or global clock,
seconds). Frames carry the header stamp; streams are associated with each
other (colour to depth, accel to depth) on the header stamps when the two
streams' stamps are on one clock, else on bag time.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.camera import intrinsics_problem
from evland3d.geometry.frames import rotation_from_quaternion
from evland3d.io.base import Reader
from evland3d.io.common import COLOR_MAX_DT_S, IMU_WINDOW_S, UnusableColour
from evland3d.io.ros_messages import image_pixels, to_rgb
from evland3d.io.rosbag import BagEntry, Ros1Bag, StreamTimes, Sync, associate, one_line
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

DEFAULT_DEPTH_UNIT_M = 0.001
"""Metres per depth count when the bag has no ``Depth Units`` option (D400 default)."""

_DATA_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/([A-Za-z]+)_(\d+)/(image|imu)/data$")
_DEPTH_ENCODINGS = {"mono16", "16uc1", "z16"}
_IMAGE_TYPE = "sensor_msgs/msg/Image"
_IMU_TYPE = "sensor_msgs/msg/Imu"


def is_librealsense(bag: Ros1Bag) -> bool:
    """Whether a ROS 1 bag has the librealsense layout (``/device_N/...`` topics)."""
    return any(t.startswith("/device_") for t in bag.topics)


@dataclass
class _Stream:
    """The messages of one librealsense stream, in bag-time order (``times``: their time line)."""

    name: str  # e.g. "Depth_0"
    topic: str
    msgtype: str
    entries: list[BagEntry]

    def __post_init__(self) -> None:
        self.times = StreamTimes.of(self.entries)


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
      +-``IMU_WINDOW_S`` (50 ms), rotated into the depth camera frame with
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

    def __init__(self, path: str, load_color: bool = True, bag: Ros1Bag | None = None) -> None:
        self.path = str(path)
        self.load_color = load_color
        self._unusable_color = UnusableColour(str(path), log)
        self._bag: Ros1Bag | None = bag if bag is not None else Ros1Bag(self.path)
        self._topics = self._bag.entries

        try:
            streams = self._find_streams()
            self._depth = self._pick_depth_stream(streams)
            sensor_prefix = self._depth.topic.rsplit("/", 3)[0]  # /device_D/sensor_S
            device_prefix = sensor_prefix.rsplit("/", 1)[0]
            self._color = self._pick(streams, "Color", device_prefix)
            self._accel = self._pick(streams, "Accel", device_prefix)
            self._gyro = self._pick(streams, "Gyro", device_prefix)
            self._stream_counts = {s.name: len(s.entries) for s in streams}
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

        if np.any(np.diff(self._depth.times.times_s) < 0):
            log.warning("%s: depth timestamps are not monotonic in recording order", self.path)
        log.info(
            "%s: %d depth frames %dx%d, depth unit %g m, colour %s, accel %s, timestamps from %s",
            self.path,
            len(self),
            self.intrinsics.width,
            self.intrinsics.height,
            self.depth_unit,
            self._color.name if self._color else "none",
            self._accel.name if self._accel else "none",
            "header stamps" if self._depth.times.clock == "header" else "bag time",
        )

    def _find_streams(self) -> list[_Stream]:
        streams = []
        for topic in sorted(self._topics):
            m = _DATA_TOPIC.match(topic)
            if not m:
                continue
            es = self._topics[topic]
            msgtypes = {self._bag.connections[e.conn_id].msgtype for e in es}
            msgtype = msgtypes.pop() if len(msgtypes) == 1 else None
            streams.append(_Stream(f"{m.group(3)}_{m.group(4)}", topic, msgtype or "", es))
        return streams

    def _pick_depth_stream(self, streams: list[_Stream]) -> _Stream:
        depth = [s for s in streams if s.name.startswith("Depth_")]
        if not depth:
            if not any(t.startswith("/device_") for t in self._topics):
                images = sorted(c.topic for c in self._bag.connections.values() if c.msgtype == _IMAGE_TYPE)
                found = (
                    f"its image topics: {', '.join(images[:5])}"
                    if images
                    else (f"its topics: {', '.join(sorted(self._topics)[:5]) or 'none'}")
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
            s
            for s in streams
            if s.name.startswith(kind + "_")
            and s.topic.startswith(device_prefix + "/")
            and s.msgtype == wanted
            and s.entries
        ]
        return found[0] if found else None

    # ------------------------------------------------------------- messages

    def _message(self, entry: BagEntry):
        if self._bag is None:
            raise ValueError("the reader is closed")
        return self._bag.message(entry)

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
                raise SourceError(f"{self.path}: cannot decode {what} ({one_line(exc)})") from None
            log.warning("%s: cannot decode %s on %s: %s", self.path, what, topic, one_line(exc))
            return None

    def _read_intrinsics(self) -> tuple[CameraIntrinsics, dict]:
        prefix = self._depth.topic.rsplit("/", 2)[0]  # .../Depth_N
        info = self._first(prefix + "/info/camera_info", "depth camera_info", required=True)
        try:
            k = np.asarray(info.K if hasattr(info, "K") else info.k, dtype=np.float64)  # ROS1 / ROS2 names
            intr = CameraIntrinsics(
                width=int(info.width),
                height=int(info.height),
                fx=float(k[0]),
                fy=float(k[4]),
                cx=float(k[2]),
                cy=float(k[5]),
            )
            coeffs = [float(v) for v in (info.D if hasattr(info, "D") else info.d)]
            model = str(info.distortion_model)
        except (AttributeError, IndexError, TypeError, ValueError) as exc:
            raise SourceError(f"{self.path}: depth camera_info is malformed ({one_line(exc)})") from None
        problem = intrinsics_problem(intr)
        if problem is not None:
            raise SourceError(f"{self.path}: depth camera_info has no valid intrinsics: {problem}")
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
                log.warning("%s: cannot decode Depth Units: %s", self.path, one_line(exc))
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
        """Sets every stream's header stamps and returns the accel samples,
        (M, 3) float64 m/s^2 in the accel frame, one row per accel message
        (NaN where unreadable). Image stamps come from the first bytes of each
        payload (``RosBag.header_stamps``); accel messages are decoded whole.
        """
        accel = np.full((len(self._accel.entries) if self._accel else 0, 3), np.nan)
        for stream in streams:
            if stream is not self._accel:
                stream.times.set_stamps(self._bag.header_stamps(stream.topic))
                continue
            stamps, failures = np.full(len(stream.entries), np.nan), 0
            for i, entry in enumerate(stream.entries):
                try:
                    msg = self._message(entry)
                    stamp, a = msg.header.stamp, msg.linear_acceleration
                    stamps[i] = (stamp.sec * 1_000_000_000 + stamp.nanosec) / 1e9
                    accel[i] = a.x, a.y, a.z
                except Exception as exc:  # counted
                    failures += 1
                    log.debug("%s: %s message %d unreadable: %s", self.path, stream.name, i, one_line(exc))
            if failures:
                log.warning("%s: %d accel messages unreadable while indexing", self.path, failures)
            stream.times.set_stamps(stamps)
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
                return topic[len(prefix) :], rotation_from_quaternion(q.x, q.y, q.z, q.w)
            except (AttributeError, ValueError) as exc:
                log.warning("%s: bad extrinsics on %s: %s", self.path, topic, one_line(exc))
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
            return image_pixels(msg, "u2", (intr.width, intr.height))
        except Exception as exc:
            raise FrameError(f"{self.path}: depth frame {index}: cannot decode ({one_line(exc)})") from None

    def read_depth_counts(self, index: int) -> np.ndarray:
        """(H, W) uint16, the depth counts as stored (metres = counts * ``depth_unit``)."""
        return self._depth_counts(self._check_index(index)).astype(np.uint16, copy=True)

    def timestamp(self, index: int) -> float:
        return float(self._depth.times.times_s[self._check_index(index)])

    def read(self, index: int) -> Frame:
        """Frame ``index``: depth in metres, colour (if ``load_color``) and accel as described in the class."""
        index = self._check_index(index)
        counts = self._depth_counts(index)
        depth_m = np.multiply(counts, np.float32(self.depth_unit), dtype=np.float32)
        return Frame(
            index=index,
            timestamp=float(self._depth.times.times_s[index]),
            source=self.path,
            depth_m=depth_m,
            intrinsics=self.intrinsics,
            T_world_cam=None,
            accel_cam=self._accel_at(index),
            color=self._color_at(index) if self.load_color else None,
        )

    def _associate(self, other: _Stream | None) -> Sync | None:
        """Put ``other`` on a clock shared with the depth stream (``rosbag.associate``)."""
        return None if other is None else associate(self._depth.times, other.times, other.name, self.path)

    def _color_at(self, index: int) -> np.ndarray | None:
        sync = self._color_sync
        if sync is None:
            return None
        j = sync.nearest(index, COLOR_MAX_DT_S)
        if j is None:
            return None
        entry = self._color.entries[j]
        try:
            return to_rgb(self._message(entry))
        except Exception as exc:  # colour is optional: the depth frame stays usable
            why = f"{self.path}: colour message {j} of {self._color.topic} cannot be decoded ({one_line(exc)})"
            self._unusable_color.unusable(index, why)
            return None

    def _accel_at(self, index: int) -> np.ndarray | None:
        sync = self._accel_sync
        if sync is None:
            return None
        samples = self._accel_values[sync.window(index, IMU_WINDOW_S)]
        samples = samples[np.isfinite(samples).all(axis=1)]
        if len(samples) == 0:
            return None
        return self._R_depth_accel @ samples.mean(axis=0)

    def describe(self) -> dict:
        """What the bag holds: frames, depth intrinsics and unit, streams, IMU, duration."""
        t = self._depth.times.times_s
        intr = self.intrinsics
        return {
            "path": self.path,
            "format": "librealsense bag",
            "device": self._device_name,
            "frames": len(self),
            "depth_topic": self._depth.topic,
            "intrinsics": {
                "width": intr.width,
                "height": intr.height,
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.cx,
                "cy": intr.cy,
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
            "time_base": "header stamp" if self._depth.times.clock == "header" else "bag time",
            "start_time_s": float(t[0]),
            "duration_s": float(t[-1] - t[0]),
        }

    def clear_cache(self) -> None:
        """Drop the decompressed chunks kept for reuse (a few MB at most)."""
        if self._bag is not None:
            self._bag.clear_cache()

    def close(self) -> None:
        """Release the file handle (also done on garbage collection)."""
        if self._bag is not None:
            self._bag.close()
            self._bag = None
