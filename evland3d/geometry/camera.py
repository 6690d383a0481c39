"""Pinhole back-projection and projection (camera frame: x right, y down, z forward)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from evland3d.jit import kernel, warm_up_by
from evland3d.types import CameraIntrinsics

#: widest image side of a camera model (pixels), and its most pixels: depth cameras are at most 1280 x 720
#: (RealSense D4xx, Azure Kinect's 1024 x 1024, a ToF's 640 x 480); a frame of 16 MP already costs
#: ~64 MB as float32 and its cloud ~200 MB, a 12000 x 12000 "depth image" peaked at 5.7 GB
MAX_IMAGE_SIDE_PX = 4096
MAX_IMAGE_PIXELS = 4096 * 4096
#: field of view of a depth camera along either image axis (degrees): outside it the model is no camera's
FOV_RANGE_DEG = (1.0, 170.0)
#: fx / fy of a camera model: pixels further from square than this are no camera's
MAX_PIXEL_ASPECT = 4.0
#: the principal point may be at most this fraction of the width (cx) / height (cy) from the image centre: the
#: middle half of the image. A depth camera's optical axis meets its sensor within a few per cent of the centre
#: (a RealSense D435's cx 331.4 on 640 px: 1.8 %); one at a corner or an edge is a principal point written as an
#: offset from the centre, or of another image size: read as given it moved the site 4-7 m. Refused, not warned:
#: the wrong answer is metres, and no real camera is near the bound
PRINCIPAL_POINT_MAX_OFFSET = 0.25
#: depth_scale (depth-image units per metre): 1 (metres) to 1e5 (10 micrometre units)
DEPTH_SCALE_RANGE = (1.0, 1e5)


def image_size_problem(width: int, height: int) -> str | None:
    """What makes a ``width`` x ``height`` image no depth camera's (``MAX_IMAGE_SIDE_PX``, ``MAX_IMAGE_PIXELS``)."""
    if 0 < width <= MAX_IMAGE_SIDE_PX and 0 < height <= MAX_IMAGE_SIDE_PX and width * height <= MAX_IMAGE_PIXELS:
        return None
    return (
        f"image size {width}x{height} is not plausible for a depth camera (at most {MAX_IMAGE_SIDE_PX} px a side, "
        f"{MAX_IMAGE_PIXELS / 1e6:.1f} MP)"
    )


def intrinsics_problem(intr: CameraIntrinsics) -> str | None:
    """What makes ``intr`` no plausible depth camera (one phrase), or None.

    The one check every reader (camera.json, ROS CameraInfo, a RealSense bag) and the simulated
    camera's config use: an image of 1..4096 pixels a side and at most 16.8 MP (``image_size_problem``),
    finite positive focal lengths giving a field of view in ``FOV_RANGE_DEG`` on both axes with pixels
    no further from square than ``MAX_PIXEL_ASPECT``, and the principal point on the image
    (cx in [0, width], cy in [0, height]: one that is not moved the site 4-6 m) and in its middle half
    (``PRINCIPAL_POINT_MAX_OFFSET``: cx = cy = 0, a principal point written as an offset from the centre,
    moved the site 7 m).
    """
    w, h, fx, fy, cx, cy = intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy
    size = image_size_problem(w, h)
    if size is not None:
        return size
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)):
        return f"the camera model holds a non-finite number (fx={fx}, fy={fy}, cx={cx}, cy={cy})"
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be > 0 (fx={fx}, fy={fy})"
    fov_x, fov_y = (float(np.degrees(2 * np.arctan(side / (2 * f)))) for side, f in ((w, fx), (h, fy)))
    lo, hi = FOV_RANGE_DEG
    if not (lo <= fov_x <= hi and lo <= fov_y <= hi):
        return (
            f"focal lengths fx={fx:.6g}, fy={fy:.6g} give a {fov_x:.3g} x {fov_y:.3g} deg field of view "
            f"on a {w}x{h} image (a depth camera's is {lo:g}-{hi:g} deg)"
        )
    if not 1 / MAX_PIXEL_ASPECT <= fx / fy <= MAX_PIXEL_ASPECT:
        return f"fx / fy = {fx / fy:.3g} (fx={fx:.6g}, fy={fy:.6g}): pixels that far from square are no camera's"
    if not (0 <= cx <= w and 0 <= cy <= h):
        return (
            f"principal point ({cx:.6g}, {cy:.6g}) is outside the {w}x{h} image (a camera's optical axis "
            "meets its own sensor: cx in [0, width], cy in [0, height])"
        )
    off = PRINCIPAL_POINT_MAX_OFFSET
    if abs(cx - w / 2) > off * w or abs(cy - h / 2) > off * h:
        return (
            f"principal point ({cx:.6g}, {cy:.6g}) is far from the centre of the {w}x{h} image (a depth "
            f"camera's is within a few per cent of it; refused beyond {off:.0%} of the width/height off: "
            f"cx in [{w / 2 - off * w:g}, {w / 2 + off * w:g}], cy in [{h / 2 - off * h:g}, {h / 2 + off * h:g}])"
            + ("; given as an offset from the centre?" if abs(cx) < off * w and abs(cy) < off * h else "")
        )
    return None


def depth_scale_problem(scale: float) -> str | None:
    """What makes ``scale`` (depth-image units per metre) implausible, or None (``DEPTH_SCALE_RANGE``)."""
    lo, hi = DEPTH_SCALE_RANGE
    if not (np.isfinite(scale) and lo <= scale <= hi):
        return f"'depth_scale' must be in [{lo:g}, {hi:g}] units per metre, got {scale}"
    return None


@lru_cache(maxsize=8)
def _pixel_rays(intr: CameraIntrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the strided pixel grid, one table per axis.

    Returns (x_over_z (W//stride,), y_over_z (H//stride,)), float32: a pixel of
    column u and row v at depth Z back-projects to (x_over_z[u] * Z, y_over_z[v] * Z, Z).
    """
    xs = (np.arange(0, intr.width, stride, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    ys = (np.arange(0, intr.height, stride, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys


@kernel
def _count_in_range(depth, stride, lo, hi):  # pragma: no cover - compiled
    n = 0
    for r in range(0, depth.shape[0], stride):
        row = depth[r]
        for c in range(0, depth.shape[1], stride):
            z = row[c]
            n += (z > lo) & (z <= hi)
    return n


@kernel
def _backproject_into(depth, stride, lo, hi, xs, ys, rotate, R, t, out):  # pragma: no cover - compiled
    """Fill ``out`` (N, 3) with the in-range pixels, row-major; rotate: R @ p + t in float64."""
    n = 0
    for rr in range(ys.shape[0]):
        row = depth[rr * stride]
        y_over_z = ys[rr]
        for cc in range(xs.shape[0]):
            d = row[cc * stride]
            if d > lo and d <= hi:
                z = np.float32(d)
                x = xs[cc] * z  # float32, as the camera-frame cloud
                y = y_over_z * z
                if rotate:
                    xd, yd, zd = np.float64(x), np.float64(y), np.float64(z)
                    out[n, 0] = R[0, 0] * xd + R[0, 1] * yd + R[0, 2] * zd + t[0]
                    out[n, 1] = R[1, 0] * xd + R[1, 1] * yd + R[1, 2] * zd + t[1]
                    out[n, 2] = R[2, 0] * xd + R[2, 1] * yd + R[2, 2] * zd + t[2]
                else:
                    out[n, 0] = x
                    out[n, 1] = y
                    out[n, 2] = z
                n += 1
    return n


def backproject(
    depth_m: np.ndarray,
    intr: CameraIntrinsics,
    stride: int = 1,
    min_range_m: float = 0.0,
    max_range_m: float = np.inf,
    T_world_cam: np.ndarray | None = None,
) -> np.ndarray:
    """Back-project valid pixels of a depth image, in one pass over the pixels.

    depth_m: (H, W) float, metres along the optical axis, 0 = no return; every
    ``stride``-th row and column is used. Pixels outside (max(min_range_m, 0),
    max_range_m] are dropped; points come in row-major pixel order.
    Returns (N, 3) float32 points in the camera frame, metres; with ``T_world_cam``
    ((4, 4) rigid), (N, 3) float64 points in that world frame instead (the
    camera-frame float32 point rotated and translated in float64), stored
    column-major so that each coordinate is one contiguous array.
    """
    depth = np.asarray(depth_m)
    if depth.dtype not in (np.float32, np.float64):
        depth = depth.astype(np.float32)
    if depth.ndim != 2 or depth.shape != (intr.height, intr.width):
        raise ValueError(
            f"depth image of shape {depth.shape} does not match the intrinsics' {intr.width}x{intr.height}"
        )
    xs, ys = _pixel_rays(intr, stride)
    # compare in the image's own precision (a Python float against a float32 array, as numpy does)
    lo, hi = depth.dtype.type(max(min_range_m, 0.0)), depth.dtype.type(max_range_m)
    n = _count_in_range(depth, stride, lo, hi)
    if T_world_cam is None:
        out = np.empty((n, 3), np.float32)
        _backproject_into(depth, stride, lo, hi, xs, ys, False, _EYE3, _ZERO3, out)
    else:
        T = np.asarray(T_world_cam, np.float64)
        out = np.empty((3, n), np.float64).T  # column-major: each coordinate contiguous
        _backproject_into(
            depth, stride, lo, hi, xs, ys, True, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), out
        )
    return out


_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)


@warm_up_by
def _warm_up() -> None:
    """Both kernels for a float32 and a float64 image, into the camera frame and into the world."""
    intr = CameraIntrinsics(2, 2, 1.0, 1.0, 1.0, 1.0)
    for dtype in (np.float32, np.float64):
        depth = np.ones((2, 2), dtype)
        backproject(depth, intr)
        backproject(depth, intr, T_world_cam=np.eye(4))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points; returns float64 (N, 3)."""
    R = T[:3, :3]
    return points @ R.T.astype(points.dtype, copy=False) + T[:3, 3]


def project(point_world: np.ndarray, T_world_cam: np.ndarray, intr: CameraIntrinsics) -> list[float] | None:
    """Pixel (u, v) of a world point in the image, or None if it is behind the camera."""
    T_cam_world = np.linalg.inv(T_world_cam)
    p = T_cam_world[:3, :3] @ np.asarray(point_world, float) + T_cam_world[:3, 3]
    if p[2] <= 1e-6:
        return None
    return [float(intr.fx * p[0] / p[2] + intr.cx), float(intr.fy * p[1] / p[2] + intr.cy)]
