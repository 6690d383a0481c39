"""Parsing helpers shared by the readers: timestamped lists, TUM poses, camera.json."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from evland3d.errors import SourceError
from evland3d.types import CameraIntrinsics

#: frames associate by nearest timestamp within this window (DESIGN.md)
ASSOCIATION_WINDOW_S = 0.020


def _data_lines(path: Path):
    """(line_number, fields) of the non-comment, non-empty lines of a text file."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    for no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield no, line.split()


def _number(path: Path, no: int, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise SourceError(f"{path}:{no}: '{text}' is not a number") from None
    if not np.isfinite(v):
        raise SourceError(f"{path}:{no}: '{text}' is not a finite number")
    return v


def read_timestamped_files(path: Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``depth.txt``/``rgb.txt``: (timestamps (N,) float64 s, relative paths)."""
    stamps, files = [], []
    for no, fields in _data_lines(path):
        if len(fields) != 2:
            raise SourceError(f"{path}:{no}: expected 'timestamp path', got {len(fields)} fields")
        stamps.append(_number(path, no, fields[0]))
        files.append(fields[1])
    return np.asarray(stamps, float), files


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory lines ``timestamp tx ty tz qx qy qz qw``.

    Returns (timestamps (N,), T (N, 4, 4) float64). Quaternions are normalised;
    a malformed line raises SourceError naming the file and line.
    """
    stamps, poses = [], []
    for no, fields in _data_lines(path):
        if len(fields) != 8:
            raise SourceError(f"{path}:{no}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(fields)}")
        v = [_number(path, no, f) for f in fields]
        q = np.array(v[4:8])
        nq = np.linalg.norm(q)
        if nq < 1e-6:
            raise SourceError(f"{path}:{no}: quaternion has zero length")
        stamps.append(v[0])
        poses.append(pose_matrix(np.array(v[1:4]), q / nq))
    return np.asarray(stamps, float), np.asarray(poses, float).reshape(-1, 4, 4)


def pose_matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from translation and unit quaternion (x, y, z, w)."""
    x, y, z, w = q_xyzw
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def read_accelerometer(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``timestamp ax ay az`` lines: (timestamps (N,), specific force (N, 3) m/s^2, camera frame)."""
    stamps, acc = [], []
    for no, fields in _data_lines(path):
        if len(fields) != 4:
            raise SourceError(f"{path}:{no}: expected 'timestamp ax ay az', got {len(fields)} fields")
        v = [_number(path, no, f) for f in fields]
        stamps.append(v[0])
        acc.append(v[1:])
    return np.asarray(stamps, float), np.asarray(acc, float).reshape(-1, 3)


def read_camera_json(path: Path) -> tuple[CameraIntrinsics, float | None]:
    """Open3D PinholeCameraIntrinsic JSON (+ optional ``depth_scale``)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceError(f"{path}: not valid JSON ({exc.__class__.__name__})") from None
    try:
        w, h = int(data["width"]), int(data["height"])
        K = [float(v) for v in data["intrinsic_matrix"]]
    except (KeyError, TypeError, ValueError):
        raise SourceError(f"{path}: needs 'width', 'height' and a 9-number 'intrinsic_matrix'") from None
    if len(K) != 9 or not np.all(np.isfinite(K)):
        raise SourceError(f"{path}: 'intrinsic_matrix' must hold 9 finite numbers (column-major)")
    fx, fy, cx, cy = K[0], K[4], K[6], K[7]  # column-major 3x3
    if w <= 0 or h <= 0 or w > 20000 or h > 20000:
        raise SourceError(f"{path}: image size {w}x{h} is not plausible")
    if fx <= 0 or fy <= 0:
        raise SourceError(f"{path}: focal lengths must be > 0 (fx={fx}, fy={fy})")
    scale = data.get("depth_scale")
    if scale is not None:
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            raise SourceError(f"{path}: 'depth_scale' must be a number") from None
        if not np.isfinite(scale) or scale <= 0:
            raise SourceError(f"{path}: 'depth_scale' must be > 0, got {scale}")
    return CameraIntrinsics(w, h, fx, fy, cx, cy), scale


def nearest_index(stamps: np.ndarray, t: float, window_s: float = ASSOCIATION_WINDOW_S) -> int | None:
    """Index of the timestamp nearest to ``t`` within ``window_s``, else None. ``stamps`` sorted."""
    if len(stamps) == 0:
        return None
    i = int(np.searchsorted(stamps, t))
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(stamps) and abs(stamps[j] - t) <= window_s:
            if best is None or abs(stamps[j] - t) < abs(stamps[best] - t):
                best = j
    return best


def sort_by_time(stamps: np.ndarray, *arrays):
    order = np.argsort(stamps, kind="stable")
    return (stamps[order],) + tuple(np.asarray(a)[order] for a in arrays)
