"""Standard ROS messages as arrays, for bag readers and the ROS 2 node alike.

Message type names; depth images (``sensor_msgs/Image`` 16UC1 / mono16 / 32FC1
and compressedDepth PNG ``CompressedImage``) as float32 metres; colour images
as RGB; ``CameraInfo`` as ``CameraIntrinsics``; ``geometry_msgs/Transform`` /
``Pose`` as (4, 4) matrices (quaternions by ``geometry.frames.rotation_from_quaternion``).
Fields are read by name, so ROS 1 and ROS 2 message objects (rosbags or rclpy)
are both taken. Every problem with a message is a ValueError naming it.
"""

from __future__ import annotations

import numpy as np

from evland3d.geometry.camera import intrinsics_problem
from evland3d.geometry.frames import rotation_from_quaternion
from evland3d.io.common import decode_image
from evland3d.types import CameraIntrinsics

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"

DEPTH_ENCODINGS = {"16uc1": "u2", "mono16": "u2", "32fc1": "f4"}
"""Image encodings read as depth, and their pixel type (u2: millimetres, f4: metres)."""

MM_PER_M = np.float32(1000.0)
"""16UC1 depth is millimetres (REP 118); metres = value / 1000, as the TUM reader divides by its depth scale."""

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
COMPRESSED_DEPTH_HEADER_BYTES = 12
"""compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]."""


def to_rgb(msg) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of a sensor_msgs/Image colour message."""
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    encoding = str(msg.encoding).lower()
    channels = {
        "rgb8": 3,
        "bgr8": 3,
        "rgba8": 4,
        "bgra8": 4,
        "mono8": 1,
        "8uc1": 1,
        "yuv422": 2,
        "uyvy": 2,
        "yuyv": 2,
    }.get(encoding)
    if channels is None:
        raise ValueError(f"colour encoding {msg.encoding!r} is not supported")
    if step < width * channels or len(msg.data) < step * height:
        raise ValueError(f"{len(msg.data)} bytes do not hold a {width}x{height} {encoding} image")
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=step * height).reshape(height, step)
    img = rows[:, : width * channels].reshape(height, width, channels)
    if encoding == "rgb8":
        return img.copy()
    if encoding == "bgr8":
        return img[:, :, ::-1].copy()
    if encoding == "rgba8":
        return img[:, :, :3].copy()
    if encoding == "bgra8":
        return img[:, :, 2::-1].copy()
    if channels == 1:
        return np.repeat(img, 3, axis=2)
    import cv2

    code = cv2.COLOR_YUV2RGB_YUYV if encoding == "yuyv" else cv2.COLOR_YUV2RGB_UYVY
    return cv2.cvtColor(np.ascontiguousarray(img), code)


COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "yuv422", "uyvy", "yuyv")


def image_pixels(msg, dtype: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) view of the pixels of a one-channel sensor_msgs/Image.

    dtype: "u2" (16UC1 / mono16) or "f4" (32FC1), byte order from ``is_bigendian``.
    size:  (width, height) the image must have (from CameraInfo), checked first.
    Raises ValueError naming what does not fit.
    """
    itemsize = np.dtype(dtype).itemsize
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    if size is not None and (width, height) != tuple(size):
        raise ValueError(f"image is {width}x{height}, camera_info says {size[0]}x{size[1]}")
    if step < itemsize * width or step % itemsize:
        raise ValueError(f"row step {step} does not fit {width} {itemsize}-byte pixels")
    data = msg.data
    if len(data) < step * height:
        raise ValueError(f"{len(data)} bytes of pixels, expected {step * height}")
    dt = np.dtype((">" if msg.is_bigendian else "<") + dtype)
    rows = np.frombuffer(data, dtype=dt, count=height * step // itemsize).reshape(height, step // itemsize)
    return rows[:, :width]


def transform_matrix(tr) -> np.ndarray:
    """(4, 4) of a geometry_msgs/Transform or Pose (translation/position + rotation/orientation)."""
    t = getattr(tr, "translation", None) or tr.position
    q = getattr(tr, "rotation", None) or tr.orientation
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(q.x, q.y, q.z, q.w)
    T[:3, 3] = (t.x, t.y, t.z)
    if not np.all(np.isfinite(T)):
        raise ValueError("non-finite transform")
    return T


def header_frame(msg) -> str:
    """The ``header.frame_id`` of a stamped message, without ROS 1's leading '/'; "" when it has none."""
    header = getattr(msg, "header", None)
    return str(getattr(header, "frame_id", "") or "").lstrip("/")


def stamp_seconds(stamp) -> float:
    return (int(stamp.sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))) / 1e9


def compressed_depth_problem(fmt: str) -> str | None:
    """None when a CompressedImage ``format`` is lossless depth we read, else why not."""
    f = fmt.lower()
    if "compresseddepth" not in f and not (("16uc1" in f or "mono16" in f) and "png" in f):
        return f"format {fmt!r} is not lossless depth (compressedDepth png)"
    if "rvl" in f:
        return f"format {fmt!r}: the RVL codec is not supported (record with png)"
    if "16uc1" not in f and "32fc1" not in f and "mono16" not in f and "compresseddepth" not in f:
        return f"format {fmt!r} names no depth encoding"
    return None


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
    problem = binning_or_roi_problem(msg)
    if problem is not None:
        raise ValueError(problem)
    return intr


def binning_or_roi_problem(msg) -> str | None:
    """Why a CameraInfo's binning or region of interest makes its K unusable as it is, or None.

    K is the full sensor's; a binned image (``binning_x``/``binning_y`` > 1) or a cropped one (a
    ``roi`` other than the whole image) needs K scaled or shifted. Refused rather than applied:
    no depth camera driver we read sets them, and a guess would move every point.
    """
    bx, by = int(getattr(msg, "binning_x", 0) or 0), int(getattr(msg, "binning_y", 0) or 0)
    if bx > 1 or by > 1:
        return f"binning_x={bx}, binning_y={by}: K is the unbinned sensor's (binned depth is not supported)"
    roi = getattr(msg, "roi", None)
    if roi is not None:
        x, y, w, h = (int(getattr(roi, f, 0) or 0) for f in ("x_offset", "y_offset", "width", "height"))
        whole = (w, h) in ((0, 0), (int(msg.width), int(msg.height)))
        if x or y or not whole:
            return f"a region of interest (x_offset={x}, y_offset={y}, {w}x{h}): a cropped image is not supported"
    return None


def projection_problem(msg) -> str | None:
    """What a CameraInfo's P and R say that K, which is read, does not (one phrase), or None.

    A rectified stream's camera is P (and R the rotation that rectified it): a P whose focal lengths
    or principal point differ from K's, or an R that is no identity, means the depth image is not
    the one K describes. An unset P or R (all zeros, an uncalibrated driver) says nothing.
    """
    P = np.asarray(msg.P if hasattr(msg, "P") else getattr(msg, "p", []), dtype=np.float64).ravel()
    K = np.asarray(msg.K if hasattr(msg, "K") else msg.k, dtype=np.float64).ravel()
    R = np.asarray(msg.R if hasattr(msg, "R") else getattr(msg, "r", []), dtype=np.float64).ravel()
    said = []
    if P.size == 12 and np.any(P != 0):
        p_intr, k_intr = P[[0, 5, 2, 6]], K[[0, 4, 2, 5]]
        if not np.all(np.isfinite(P)) or not np.allclose(p_intr, k_intr, rtol=1e-3, atol=0.5):
            said.append(
                f"P's fx, fy, cx, cy = {np.round(p_intr, 3).tolist()} are not K's {np.round(k_intr, 3).tolist()}"
            )
    if R.size == 9 and np.any(R != 0) and not np.allclose(R, np.eye(3).ravel(), atol=1e-6):
        angle = np.degrees(np.arccos(np.clip((R[0] + R[4] + R[8] - 1) / 2, -1.0, 1.0)))
        said.append(f"R rotates {angle:.3g} deg (not the identity)")
    if not said:
        return None
    return "; ".join(said) + ": the depth image is read with K (a rectified stream's camera is P)"


def distortion_of(msg) -> tuple[str, list[float]]:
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

    why = compressed_depth_problem(fmt)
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
    raw = decode_image(png, cv2.IMREAD_UNCHANGED)  # libpng's complaint goes to the debug log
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
