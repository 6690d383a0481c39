"""Write depth recordings as ROS bags of standard messages (ROS 1 .bag, ROS 2 sqlite3 or MCAP).

``RosBagRecorder`` has the interface of ``sim.recording.TumRecorder``
(``add(timestamp, depth_m, color_rgb, T_world_cam, accel_cam)``, ``close()``),
so a simulated flight can be written as a bag that ``RosBagReader``, Foxglove
or ``ros2 bag play`` open. Topics (realsense-ros names)::

    /camera/depth/image_rect_raw    sensor_msgs/Image 16UC1 (mm) or 32FC1 (m),
                                    or .../compressedDepth: CompressedImage "16UC1; compressedDepth png"
    /camera/depth/camera_info       sensor_msgs/CameraInfo, plumb_bob, zero distortion
    /camera/color/image_raw         sensor_msgs/Image rgb8 (when colour is given)
    /camera/imu                     sensor_msgs/Imu, linear_acceleration in frame camera_imu_optical_frame
    /odom                           nav_msgs/Odometry odom -> base_link   (pose="odometry")
    /pose                           geometry_msgs/PoseStamped of the camera frame in odom   (pose="pose")
    /tf                             odom -> base_link   (pose="tf")
    /tf_static                      base_link -> camera_depth_optical_frame, camera_depth_optical_frame ->
                                    camera_imu_optical_frame

The mount ``T_BASE_CAM`` (camera optical frame in base_link, FLU) and the IMU
frame rotation ``R_CAM_IMU`` are fixed, so a reader that gets them wrong gets
the poses and gravity wrong. Bag time = header stamp.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from evland3d.errors import OutputError, OutputGone
from evland3d.io.common import quantise_depth
from evland3d.outputs import file_identity, lock_written_folder, output_error, refuse_dangling_link
from evland3d.signals import deferred
from evland3d.types import CameraIntrinsics

DEPTH_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/depth/camera_info"
COLOR_TOPIC = "/camera/color/image_raw"
IMU_TOPIC = "/camera/imu"
CAMERA_FRAME = "camera_depth_optical_frame"
IMU_FRAME = "camera_imu_optical_frame"
WORLD_FRAME = "odom"
BODY_FRAME = "base_link"

T_BASE_CAM = np.eye(4)
"""(4, 4) camera optical frame in base_link (FLU): looking down, image top towards the nose."""
T_BASE_CAM[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # x_C=-y_B, y_C=-x_B, z_C=-z_B
T_BASE_CAM[:3, 3] = (0.08, 0.0, -0.05)

R_CAM_IMU = Rotation.from_euler("xyz", [0.0, 0.0, 90.0], degrees=True).as_matrix()
"""(3, 3) IMU frame axes in the camera optical frame (v_cam = R_CAM_IMU v_imu)."""

FORMATS = ("ros1", "sqlite3", "mcap")
POSE_SOURCES = ("odometry", "pose", "tf")
DEPTH_ENCODINGS = ("16UC1", "32FC1", "compressedDepth")


class RosBagRecorder:
    """Streams frames into a ROS bag (module docstring).

    out:    the ``.bag`` file (fmt "ros1") or the ROS 2 bag folder (fmt "sqlite3" / "mcap"); must not exist
            (``OutputError`` otherwise, as for a write the system refuses: one line naming the file).
    depth_encoding: "16UC1" (uint16 mm, as realsense-ros), "32FC1" (float32 m) or
            "compressedDepth" (16UC1 PNG with the 12-byte compressed_depth_image_transport header).
    pose:   how T_world_cam is stored: "odometry", "pose" (PoseStamped) or "tf".
    """

    def __init__(
        self,
        out: str | Path,
        intrinsics: CameraIntrinsics,
        fmt: str = "mcap",
        depth_encoding: str = "16UC1",
        pose: str = "odometry",
    ) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"fmt must be one of {FORMATS}, got {fmt!r}")
        if pose not in POSE_SOURCES:
            raise ValueError(f"pose must be one of {POSE_SOURCES}, got {pose!r}")
        if depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding must be one of {DEPTH_ENCODINGS}, got {depth_encoding!r}")
        from rosbags.typesys import Stores, get_typestore

        self.out, self.fmt, self.pose, self.depth_encoding = Path(out), fmt, pose, depth_encoding
        self.intrinsics = intrinsics
        #: the file the messages go to (what a write error names): the .bag, or the ROS 2 bag's storage file
        self.file = self.out if fmt == "ros1" else self.out / f"{self.out.name}.{'mcap' if fmt == 'mcap' else 'db3'}"
        self._error: OutputError | None = None  # the first write that failed: the bag is incomplete
        self._writer = None
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer, WriterError
            from rosbags.typesys import get_types_from_msg

            self._ts = get_typestore(Stores.ROS1_NOETIC)  # has no tf2_msgs: register TFMessage as in ROS 1
            self._ts.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
            self._serialize = self._ts.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer, WriterError  # type: ignore[assignment]

            self._ts = get_typestore(Stores.ROS2_HUMBLE)
            self._serialize = self._ts.serialize_cdr
        refuse_dangling_link(self.out)
        try:
            if fmt == "ros1":
                writer = Writer(self.out)
            else:
                plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
                writer = Writer(self.out, version=9, storage_plugin=plugin)  # type: ignore[call-arg]
            writer.open()
        except WriterError:  # the only refusal of rosbags' constructors and open: the path exists
            raise OutputError(
                f"{self.out}: exists already, and a ROS bag is only ever written new (rosbags' writers refuse "
                "an existing output); remove it or give another path"
            ) from None
        except (OSError, sqlite3.Error) as exc:
            raise self._fault(exc, self.out) from None
        self._writer = writer
        #: (st_dev, st_ino) of the bag's folder (a ROS 2 bag) and its storage file, as opened: compared at close
        self._identities = [(p, file_identity(p)) for p in dict.fromkeys((self.out, self.file))]
        self._folder_lock = None
        # a ROS 2 bag's folder held as RunFolder holds a recording's, a ROS 1 bag file the same way: readers are
        # refused until it is closed (a ROS 1 bag being written was "no index (recording interrupted?)", h15 P5)
        try:
            self._folder_lock = lock_written_folder(self.out, "path", folder=fmt != "ros1")
        except OutputError:  # a reader looked in the instant since the folder was made: it found no bag
            pass
        self._file_lock = None
        if fmt != "ros1":  # its storage file too: a hard link to it has no folder of the bag's (h17)
            try:
                self._file_lock = lock_written_folder(self.file, "path", folder=False)
            except (OutputError, OSError):
                pass
        self._conns: dict[str, object] = {}
        self._seq = 0
        self._wrote_static = False

    def _fault(self, exc: BaseException, path: Path | None = None) -> OutputError:
        """The one line of a write the system refused (a full disk: ENOSPC, EFBIG; sqlite's "disk is full")."""
        path = self.file if path is None else path
        if isinstance(exc, OSError):
            return output_error(path, exc, "cannot write the recording")
        return OutputError(f"{path}: cannot write the recording ({exc})")

    # ------------------------------------------------------------------ messages

    def _T(self, name: str):
        return self._ts.types[name]

    def _put(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self._ts)
        self._writer.write(self._conns[topic], t_ns, self._serialize(msg, msgtype))

    def _header(self, t_ns: int, frame_id: str):
        sec, nsec = divmod(t_ns, 1_000_000_000)
        stamp = self._T("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)
        kw = {"seq": self._seq} if self.fmt == "ros1" else {}
        return self._T("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id, **kw)

    def _pose_msg(self, T: np.ndarray):
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        return self._T("geometry_msgs/msg/Pose")(
            position=self._T("geometry_msgs/msg/Point")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self._T("geometry_msgs/msg/Quaternion")(x=float(x), y=float(y), z=float(z), w=float(w)),
        )

    def _transform_stamped(self, t_ns: int, parent: str, child: str, T: np.ndarray):
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        v3, q = self._T("geometry_msgs/msg/Vector3"), self._T("geometry_msgs/msg/Quaternion")
        tr = self._T("geometry_msgs/msg/Transform")(
            translation=v3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=q(x=float(x), y=float(y), z=float(z), w=float(w)),
        )
        return self._T("geometry_msgs/msg/TransformStamped")(
            header=self._header(t_ns, parent), child_frame_id=child, transform=tr
        )

    def _camera_info(self, t_ns: int):
        K = self.intrinsics
        names = ("D", "K", "R", "P") if self.fmt == "ros1" else ("d", "k", "r", "p")
        arrays = (
            np.zeros(5),
            np.array([K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1], float),
            np.eye(3).ravel(),
            np.array([K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1, 0], float),
        )
        roi = self._T("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self._T("sensor_msgs/msg/CameraInfo")(
            header=self._header(t_ns, CAMERA_FRAME),
            height=K.height,
            width=K.width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **dict(zip(names, arrays)),
        )

    def _image(self, t_ns: int, frame: str, pixels: np.ndarray, encoding: str):
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        h, w = pixels.shape[:2]
        return self._T("sensor_msgs/msg/Image")(
            header=self._header(t_ns, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.size // h,
            data=data,
        )

    def _write_static(self, t_ns: int) -> None:
        T_cam_imu = np.eye(4)
        T_cam_imu[:3, :3] = R_CAM_IMU
        tfs = [
            self._transform_stamped(t_ns, BODY_FRAME, CAMERA_FRAME, T_BASE_CAM),
            self._transform_stamped(t_ns, CAMERA_FRAME, IMU_FRAME, T_cam_imu),
        ]
        self._put("/tf_static", "tf2_msgs/msg/TFMessage", t_ns, self._T("tf2_msgs/msg/TFMessage")(transforms=tfs))
        self._wrote_static = True

    # ------------------------------------------------------------------ API

    def add(
        self,
        timestamp: float,
        depth_m: np.ndarray,
        color_rgb: np.ndarray | None = None,
        T_world_cam: np.ndarray | None = None,
        accel_cam: np.ndarray | None = None,
    ) -> None:
        """depth_m (H, W) float32 metres (0 = no return); color_rgb (H, W, 3) uint8;
        T_world_cam (4, 4) camera-to-world (ENU, +z up); accel_cam (3,) specific force in the camera frame.

        A frame's messages are written whole: a stop signal (Ctrl-C, SIGTERM) arriving meanwhile is raised
        once they are (``signals.deferred``), so ``close`` can finalise a readable bag. A write the system
        refuses is one ``OutputError`` naming the bag's file; the bag takes nothing more after it."""
        if self._error is not None:
            raise self._error
        if self._writer is None:
            raise OutputError(f"{self.out}: written after close")
        with deferred():
            try:
                self._add(timestamp, depth_m, color_rgb, T_world_cam, accel_cam)
            except (OSError, sqlite3.Error) as exc:
                self._error = self._fault(exc)
                raise self._error from None

    def _add(self, timestamp, depth_m, color_rgb, T_world_cam, accel_cam) -> None:
        t_ns = int(round(timestamp * 1e9))
        if not self._wrote_static:
            self._write_static(t_ns)
        self._put(INFO_TOPIC, "sensor_msgs/msg/CameraInfo", t_ns, self._camera_info(t_ns))
        self._write_depth(t_ns, depth_m)
        if color_rgb is not None:
            self._put(
                COLOR_TOPIC,
                "sensor_msgs/msg/Image",
                t_ns,
                self._image(t_ns, "camera_color_optical_frame", np.asarray(color_rgb, np.uint8), "rgb8"),
            )
        if accel_cam is not None:
            self._write_imu(t_ns, accel_cam)
        if T_world_cam is not None:
            self._write_pose(t_ns, T_world_cam)
        self._seq += 1

    def _write_depth(self, t_ns: int, depth_m: np.ndarray) -> None:
        """The (H, W) depth image in metres as ``depth_encoding`` says: 32FC1, 16UC1 (mm) or compressedDepth PNG."""
        if self.depth_encoding == "32FC1":
            depth = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, np.nan).astype(np.float32)
            self._put(DEPTH_TOPIC, "sensor_msgs/msg/Image", t_ns, self._image(t_ns, CAMERA_FRAME, depth, "32FC1"))
        elif self.depth_encoding == "16UC1":
            self._put(
                DEPTH_TOPIC,
                "sensor_msgs/msg/Image",
                t_ns,
                self._image(t_ns, CAMERA_FRAME, quantise_depth(depth_m, 1000.0), "16UC1"),
            )
        else:
            import cv2

            ok, png = cv2.imencode(".png", quantise_depth(depth_m, 1000.0))
            if not ok:
                raise OSError("could not encode the depth PNG")
            header = np.array([0], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()  # format, depthParam[2]
            data = np.frombuffer(header + png.tobytes(), np.uint8)
            msg = self._T("sensor_msgs/msg/CompressedImage")(
                header=self._header(t_ns, CAMERA_FRAME), format="16UC1; compressedDepth png", data=data
            )
            self._put(DEPTH_TOPIC + "/compressedDepth", "sensor_msgs/msg/CompressedImage", t_ns, msg)

    def _write_imu(self, t_ns: int, accel_cam: np.ndarray) -> None:
        """An Imu message with the (3,) camera-frame specific force rotated into the IMU frame (no orientation)."""
        a = R_CAM_IMU.T @ np.asarray(accel_cam, float)  # into the IMU frame
        v3, q = self._T("geometry_msgs/msg/Vector3"), self._T("geometry_msgs/msg/Quaternion")
        cov = np.zeros(9)
        msg = self._T("sensor_msgs/msg/Imu")(
            header=self._header(t_ns, IMU_FRAME),
            orientation=q(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=v3(x=0.0, y=0.0, z=0.0),
            angular_velocity_covariance=cov,
            linear_acceleration=v3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
            linear_acceleration_covariance=cov,
        )
        self._put(IMU_TOPIC, "sensor_msgs/msg/Imu", t_ns, msg)

    def _write_pose(self, t_ns: int, T_world_cam: np.ndarray) -> None:
        """The (4, 4) camera-to-world pose as ``pose`` says: the camera PoseStamped, or the body /tf or Odometry."""
        T_world_cam = np.asarray(T_world_cam, float)
        if self.pose == "pose":
            msg = self._T("geometry_msgs/msg/PoseStamped")(
                header=self._header(t_ns, WORLD_FRAME), pose=self._pose_msg(T_world_cam)
            )
            self._put("/pose", "geometry_msgs/msg/PoseStamped", t_ns, msg)
        else:
            T_world_base = T_world_cam @ np.linalg.inv(T_BASE_CAM)
            if self.pose == "tf":
                tf = self._T("tf2_msgs/msg/TFMessage")(
                    transforms=[self._transform_stamped(t_ns, WORLD_FRAME, BODY_FRAME, T_world_base)]
                )
                self._put("/tf", "tf2_msgs/msg/TFMessage", t_ns, tf)
            else:
                cov = np.zeros(36)
                v3 = self._T("geometry_msgs/msg/Vector3")
                msg = self._T("nav_msgs/msg/Odometry")(
                    header=self._header(t_ns, WORLD_FRAME),
                    child_frame_id=BODY_FRAME,
                    pose=self._T("geometry_msgs/msg/PoseWithCovariance")(
                        pose=self._pose_msg(T_world_base), covariance=cov
                    ),
                    twist=self._T("geometry_msgs/msg/TwistWithCovariance")(
                        twist=self._T("geometry_msgs/msg/Twist")(
                            linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)
                        ),
                        covariance=cov,
                    ),
                )
                self._put("/odom", "nav_msgs/msg/Odometry", t_ns, msg)

    def close(self) -> Path:
        """Finalise the bag (its index, metadata.yaml for a ROS 2 bag): after a stop or a failure mid-flight too,
        so what was written reads. Not cut by a stop signal (raised once it is done). After a write that
        failed, that first error is raised again once the bag is closed (it is incomplete). Idempotent."""
        writer, self._writer = self._writer, None
        if writer is not None:
            with deferred():
                gone = next((p for p, ident in self._identities if file_identity(p) != ident), None)
                if gone is not None:  # moved or replaced beside the run (h23): what close writes by path misses
                    self._error = self._error or OutputGone(
                        f"{gone}: removed, moved or replaced while this run recorded into it; the bag is not whole "
                        f"at {self.out}"
                    )
                try:
                    writer.close()
                except (OSError, sqlite3.Error) as exc:
                    self._error = self._error or self._fault(exc)
                finally:
                    if self._folder_lock is not None:
                        self._folder_lock.close()
                        self._folder_lock = None
                    if self._file_lock is not None:
                        self._file_lock.close()
                        self._file_lock = None
        if self._error is not None:
            raise self._error
        return self.out

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_rosbag_from_reader(
    reader,
    out: str | Path,
    fmt: str = "mcap",
    depth_encoding: str = "16UC1",
    pose: str = "odometry",
    max_frames: int | None = None,
) -> Path:
    """Copy the depth frames of any ``Reader`` with a camera model (e.g. a TUM folder) into a ROS bag.

    Each frame's depth, colour, T_world_cam and accel_cam are written as they are
    read; frames that fail to read (FrameError) are left out.
    """
    from evland3d.errors import FrameError

    rec = None
    n = len(reader) if max_frames is None else min(len(reader), max_frames)
    try:
        for i in range(n):
            try:
                f = reader.read(i)
            except FrameError:
                continue
            if f.depth_m is None or f.intrinsics is None:
                raise ValueError(f"{reader.path}: frame {i} has no depth image and camera model")
            if rec is None:
                rec = RosBagRecorder(out, f.intrinsics, fmt=fmt, depth_encoding=depth_encoding, pose=pose)
            rec.add(f.timestamp, f.depth_m, f.color, f.T_world_cam, f.accel_cam)
    finally:
        if rec is not None:
            rec.close()
    if rec is None:
        raise ValueError(f"{reader.path}: no readable frame to write")
    return Path(out)
