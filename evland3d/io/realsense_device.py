"""librealsense (``pyrealsense2``) pieces of the live RealSense reader: the module, stream profiles, filters."""

from __future__ import annotations

import numpy as np

from evland3d.config import RealSenseConfig
from evland3d.errors import SourceError
from evland3d.types import CameraIntrinsics

INSTALL_HINT = (
    "realsense: pyrealsense2 is not installed (pip install 'evland3d[realsense]'; "
    "on Jetson build librealsense with its Python bindings)"
)

COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8")
"""librealsense colour formats the reader takes (others: colour off)."""


def import_rs():
    """The ``pyrealsense2`` module, else SourceError with the install hint."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise SourceError(INSTALL_HINT) from None
    if not hasattr(rs, "pipeline"):  # a namespace package left by a broken install
        raise SourceError(INSTALL_HINT)
    return rs


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def rotation_from_extrinsics(extrinsics) -> np.ndarray:
    """(3, 3) rotation R of librealsense extrinsics (column-major ``rotation``): p_to = R p_from + t."""
    return np.asarray(extrinsics.rotation, dtype=np.float64).reshape(3, 3).T


def profile_intrinsics(profile) -> CameraIntrinsics:
    k = profile.as_video_stream_profile().get_intrinsics()
    return CameraIntrinsics(
        width=int(k.width), height=int(k.height), fx=float(k.fx), fy=float(k.fy), cx=float(k.ppx), cy=float(k.ppy)
    )


def profile_text(p) -> str:
    name = str(p.stream_type()).split(".")[-1]
    fmt = str(p.format()).split(".")[-1]
    if p.is_video_stream_profile():
        v = p.as_video_stream_profile()
        return f"{name} {v.width()}x{v.height()}@{p.fps()} {fmt}"
    return f"{name}@{p.fps()} {fmt}"


def make_filters(rs, c: RealSenseConfig) -> list[tuple[str, object]]:
    """The enabled post-processing filters of ``c``, as (name, librealsense filter), in
    librealsense's recommended order (the package docstring gives the settings)."""
    filters: list[tuple[str, object]] = []
    if c.decimation > 1:
        f = rs.decimation_filter()
        f.set_option(rs.option.filter_magnitude, float(c.decimation))
        filters.append((f"decimation({c.decimation})", f))
    if c.spatial or c.temporal:
        filters.append(("depth_to_disparity", rs.disparity_transform(True)))
    if c.spatial:
        f = rs.spatial_filter()
        f.set_option(rs.option.holes_fill, 0.0)  # unknown stays unknown
        filters.append(("spatial", f))
    if c.temporal:
        f = rs.temporal_filter()
        f.set_option(rs.option.holes_fill, 0.0)  # persistence off: no filling from earlier frames
        filters.append(("temporal", f))
    if c.spatial or c.temporal:
        filters.append(("disparity_to_depth", rs.disparity_transform(False)))
    if c.hole_filling:
        f = rs.hole_filling_filter()
        f.set_option(rs.option.holes_fill, 2.0)  # nearest from around: conservative near obstacles
        filters.append(("hole_filling(nearest)", f))
    return filters
