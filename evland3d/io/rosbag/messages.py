"""Fields of standard messages as arrays: orientation quaternions, colour and one-channel images."""

from __future__ import annotations

import numpy as np


def quat_to_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (normalised here)."""
    q = np.array([x, y, z, w], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("degenerate quaternion")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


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
