"""Write rendered sequences as recordings the readers understand (docs/design.md "Contract: inputs").

fmt="tum": a TUM RGB-D folder::

    depth/<timestamp>.png   uint16, value = round(depth_m * depth_scale), 0 = no return
    rgb/<timestamp>.png     8-bit RGB
    depth.txt, rgb.txt      "timestamp path" lines after "# " header comments
    camera.json             Open3D PinholeCameraIntrinsic JSON + "depth_scale"
    groundtruth.txt         "timestamp tx ty tz qx qy qz qw", T_world_cam (reported poses)
    accelerometer.txt       "timestamp ax ay az", camera frame, m/s^2 (optional)

fmt="ply": ``000000.ply``, ``000001.ply``, ... point clouds (float64 xyz,
camera frame, back-projected from the same quantised depth the TUM writer
stores) plus ``poses.txt`` (TUM trajectory lines, one per cloud, no header)
and the same ``camera.json``.

Timestamps start at 1000.0 s and step 1 / rate_hz.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from evland3d.errors import OutputError
from evland3d.geometry.camera import backproject
from evland3d.geometry.frames import GRAVITY_MPS2
from evland3d.io.common import quantise_depth
from evland3d.outputs import make_folder, output_error, refuse_record_path, refuse_unless_still_ours, write_atomic
from evland3d.signals import deferred
from evland3d.sim.depth_camera import DepthCamera, look_down_pose
from evland3d.sim.scenes import Scene
from evland3d.types import CameraIntrinsics

logger = logging.getLogger(__name__)

T0_S = 1000.0
"""Timestamp of the first frame, seconds."""
ACCEL_NOISE_MPS2 = 0.02
"""Std of the white noise added to each accelerometer axis, m/s^2."""

DepthHook = Callable[[int, np.ndarray, np.ndarray], "np.ndarray | None"]


class TumRecorder:
    """Streams frames into a TUM RGB-D folder (layout in the module docstring).

    ``add`` writes each frame's images at once; ``close`` writes the text files
    and camera.json, so an interrupted recording keeps its images. A frame is one unit: its images
    and its line in every list (depth.txt, rgb.txt, groundtruth.txt, accelerometer.txt), so the
    lists always end on the same frame, the last one written whole.
    """

    def __init__(self, out_dir: str | Path, intrinsics: CameraIntrinsics, depth_scale: float = 1000.0):
        self.out = Path(out_dir)
        for folder in (self.out, self.out / "depth", self.out / "rgb"):
            make_folder(folder, "cannot write the recording")
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self._depth, self._rgb, self._poses, self._accel = [], [], [], []
        self._error: OutputError | None = None  # the first image that could not be written

    def add(
        self,
        timestamp: float,
        depth_m: np.ndarray,
        color_rgb: np.ndarray | None = None,
        T_world_cam: np.ndarray | None = None,
        accel_cam: np.ndarray | None = None,
    ) -> None:
        """depth_m (H, W) metres; color_rgb (H, W, 3) uint8; T_world_cam the reported pose;
        accel_cam (3,) specific force in the camera frame, m/s^2.

        The frame is written whole or not at all: a stop signal (Ctrl-C, SIGTERM) arriving meanwhile is
        raised once its images and lines are (``signals.deferred``, as ``RosBagRecorder.add``); an image
        the disk refuses is one ``OutputError`` naming it, and the frame's other image is removed
        (no list names either)."""
        name = f"{timestamp:.6f}.png"
        images = [(self.out / "depth" / name, quantise_depth(depth_m, self.depth_scale))]
        if color_rgb is not None:
            images.append((self.out / "rgb" / name, cv2.cvtColor(color_rgb, cv2.COLOR_RGB2BGR)))
        with deferred():
            written: list[Path] = []
            try:
                for path, image in images:
                    _imwrite(path, image)
                    written.append(path)
            except OutputError as exc:
                for path in written:  # the frame's depth image without its colour image: no frame
                    with contextlib.suppress(OSError):
                        path.unlink()
                self._error = self._error or exc
                raise
            self._depth.append(f"{timestamp:.6f} depth/{name}")
            if color_rgb is not None:
                self._rgb.append(f"{timestamp:.6f} rgb/{name}")
            if T_world_cam is not None:
                self._poses.append(tum_pose_line(timestamp, T_world_cam))
            if accel_cam is not None:
                a = np.asarray(accel_cam, float)
                self._accel.append(f"{timestamp:.6f} {a[0]:.6f} {a[1]:.6f} {a[2]:.6f}")

    def close(self) -> Path:
        """Write the lists of the frames written whole (not cut by a stop signal: it is raised once they
        are written); after an image that could not be written, raise that first error (the recording
        is incomplete), whatever happened to the lists."""
        try:
            with deferred():
                self._close()
        except OutputError:
            if self._error is None:
                raise
        if self._error is not None:
            raise self._error
        return self.out

    def _close(self) -> Path:
        write_camera_json(self.out / "camera.json", self.intrinsics, self.depth_scale)
        _write_lines(
            self.out / "depth.txt", ["# depth maps", "# file: 'evland3d sim'", "# timestamp filename"], self._depth
        )
        if self._rgb:
            _write_lines(
                self.out / "rgb.txt", ["# color images", "# file: 'evland3d sim'", "# timestamp filename"], self._rgb
            )
        if self._poses:
            _write_lines(
                self.out / "groundtruth.txt",
                ["# ground truth trajectory", "# file: 'evland3d sim'", "# timestamp tx ty tz qx qy qz qw"],
                self._poses,
            )
        if self._accel:
            _write_lines(
                self.out / "accelerometer.txt",
                ["# accelerometer data", "# file: 'evland3d sim'", "# timestamp ax ay az"],
                self._accel,
            )
        return self.out


def record_sequence(
    scene: Scene,
    camera: DepthCamera,
    poses: Sequence[np.ndarray],
    out_dir: str | Path,
    *,
    seed: int,
    rate_hz: float = 10.0,
    fmt: str = "tum",
    depth_scale: float = 1000.0,
    write_groundtruth: bool = True,
    write_accel: bool = False,
    depth_hook: DepthHook | None = None,
) -> Path:
    """Render ``scene`` at each reported pose and write a recording to ``out_dir``.

    poses:       (4, 4) T_world_cam per frame, the REPORTED poses (the camera
                 adds its attitude jitter on top when rendering).
    seed:        seeds the rendering noise (``np.random.default_rng(seed)``,
                 frames drawn in order) and, separately, the accelerometer
                 noise; same arguments -> identical files.
    fmt:         "tum" or "ply" (see the module docstring).
    depth_scale: PNG value / depth_scale = metres; also used to quantise the
                 PLY clouds.
    write_groundtruth: write groundtruth.txt (tum) / poses.txt (ply). For
                 "ply" without it the clouds are written in the world frame
                 (transformed by the reported pose), as the contract reads a
                 PLY folder without poses.txt.
    write_accel: write accelerometer.txt (tum only): a static camera's
                 specific force, R_world_cam^T (0, 0, +g), + N(0, 0.02^2).
    depth_hook:  ``hook(frame_index, depth_m, T_world_cam_true)`` called with
                 each rendered (H, W) float32 depth before it is stored; it may
                 return a modified depth (or None to keep ``depth_m``, which it
                 may have edited in place).
    Returns ``Path(out_dir)``. Existing files of the same names are
    overwritten; nothing else in ``out_dir`` is removed.
    """
    if fmt not in ("tum", "ply"):
        raise ValueError(f"fmt must be 'tum' or 'ply', got {fmt!r}")
    if rate_hz <= 0 or depth_scale <= 0:
        raise ValueError("rate_hz and depth_scale must be positive")
    out = Path(out_dir)
    make_folder(out, "cannot write the recording")
    K = camera.intrinsics
    rng = np.random.default_rng(seed)
    accel_rng = np.random.default_rng([seed, 1])
    stamps = [T0_S + i / rate_hz for i in range(len(poses))]
    recorder = TumRecorder(out, K, depth_scale) if fmt == "tum" else None
    if fmt == "ply" and write_accel:
        logger.warning("record_sequence: write_accel is ignored for fmt='ply'")

    for i, (T, ts) in enumerate(zip(poses, stamps)):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pose {i} has shape {T.shape}, expected (4, 4)")
        frame = camera.render(scene, T, rng)
        depth = _hooked_depth(depth_hook, i, frame.depth_m, frame.T_world_cam_true, K)
        q = quantise_depth(depth, depth_scale)
        if recorder is not None:
            accel = None
            if write_accel:
                accel = T[:3, :3].T @ np.array([0.0, 0.0, GRAVITY_MPS2]) + accel_rng.normal(0.0, ACCEL_NOISE_MPS2, 3)
            recorder.add(ts, depth, frame.color, T if write_groundtruth else None, accel)
        else:
            _write_ply_frame(
                out / f"{i:06d}.ply", q, frame.color, K, depth_scale, T_world_cam=None if write_groundtruth else T
            )
        logger.debug("frame %d: %d valid pixels", i, int(np.count_nonzero(q)))

    if recorder is not None:
        recorder.close()
    else:
        write_camera_json(out / "camera.json", K, depth_scale)
        if write_groundtruth:
            _write_lines(out / "poses.txt", [], [tum_pose_line(ts, T) for ts, T in zip(stamps, poses)])
    logger.info("recorded %d frames of %s to %s (%s)", len(poses), scene.name, out, fmt)
    return out


def _hooked_depth(
    depth_hook: DepthHook | None, index: int, depth_m: np.ndarray, T_world_cam_true: np.ndarray, K: CameraIntrinsics
) -> np.ndarray:
    """The (H, W) depth after ``depth_hook`` (see :func:`record_sequence`); ValueError on a wrong shape."""
    if depth_hook is None:
        return depth_m
    hooked = depth_hook(index, depth_m, T_world_cam_true)
    depth = depth_m if hooked is None else np.asarray(hooked, dtype=np.float32)
    if depth.shape != (K.height, K.width):
        raise ValueError(f"depth_hook returned shape {depth.shape}, expected {(K.height, K.width)}")
    return depth


def _write_ply_frame(
    path: Path,
    q: np.ndarray,
    color: np.ndarray,
    K: CameraIntrinsics,
    depth_scale: float,
    T_world_cam: np.ndarray | None,
) -> None:
    """One PLY cloud of the quantised (H, W) uint16 depth ``q`` with its (H, W, 3) uint8 colours.

    Camera frame, or the world frame when ``T_world_cam`` (4, 4) is given.
    """
    pts = backproject(q.astype(np.float32) / np.float32(depth_scale), K).astype(np.float64)
    valid = q > 0
    if T_world_cam is not None:
        pts = pts @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.colors = o3d.utility.Vector3dVector(color.reshape(-1, 3)[valid.ravel()] / 255.0)
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise OutputError(f"{path}: cannot write the cloud")


def tum_pose_line(timestamp: float, T_world_cam: np.ndarray) -> str:
    """One TUM trajectory line ``timestamp tx ty tz qx qy qz qw`` of a (4, 4) pose."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    tx, ty, tz = T[:3, 3]
    return f"{timestamp:.6f} " + " ".join(f"{v:.9f}" for v in (tx, ty, tz, qx, qy, qz, qw))


def write_camera_json(path: str | Path, K: CameraIntrinsics, depth_scale: float) -> None:
    """Open3D PinholeCameraIntrinsic JSON (column-major ``intrinsic_matrix``) plus ``depth_scale``."""
    data = {
        "width": int(K.width),
        "height": int(K.height),
        "intrinsic_matrix": [K.fx, 0.0, 0.0, 0.0, K.fy, 0.0, K.cx, K.cy, 1.0],
        "depth_scale": float(depth_scale),
    }
    write_atomic(path, json.dumps(data, indent=2) + "\n")


def _imwrite(path: Path, image: np.ndarray) -> None:
    """``image`` as a PNG at ``path``: encoded in memory, written by Python.

    ``cv2.imwrite`` let libpng print its own "libpng error: Write Error" on a full disk before
    our line, and said only False; a write of the encoded bytes gives the one line with the cause.
    """
    refuse_unless_still_ours(path)  # depth/ or the recording's folder replaced beside the run (h23)
    try:
        ok, png = cv2.imencode(".png", image)
    except cv2.error:
        ok = False
    if not ok:
        raise OutputError(f"{path}: cannot encode the image")
    try:
        with open(path, "wb") as f:
            f.write(png.tobytes())
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink()  # no cut image left for a reader
        raise output_error(path, exc) from None


def _write_lines(path: Path, header: list[str], lines: list[str]) -> None:
    write_atomic(path, "".join(f"{ln}\n" for ln in [*header, *lines]))


def hover_poses(
    x: float, y: float, z: float, n: int, *, drift_m: float = 0.0, seed: int = 0, yaw_rad: float = 0.0
) -> list[np.ndarray]:
    """``n`` look-down T_world_cam poses (4, 4) at (x, y, z), world frame, metres.

    drift_m: total horizontal drift over the sequence: the camera moves
    steadily along a seeded random direction, by ``drift_m * i / (n - 1)`` at
    frame i, with a gentle seeded sideways wobble of up to 10 % of drift_m.
    """
    if n <= 0:
        return []
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0.0, 2.0 * math.pi)
    phase = rng.uniform(0.0, 2.0 * math.pi)
    along = np.array([math.cos(heading), math.sin(heading)])
    side = np.array([-along[1], along[0]])
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    wobble = 0.05 * drift_m * (np.sin(2.0 * math.pi * s + phase) - math.sin(phase))
    offsets = drift_m * s[:, None] * along + wobble[:, None] * side
    return [look_down_pose(x + dx, y + dy, z, yaw_rad) for dx, dy in offsets]


def recorder_for(out: str | Path, intrinsics: CameraIntrinsics, fmt: str = "tum"):
    """A recorder of ``fmt`` (``outputs.RECORD_FORMATS``) with the ``add(timestamp, depth_m, color_rgb,
    T_world_cam, accel_cam)`` / ``close()`` interface: "tum" -> :class:`TumRecorder` (a TUM folder), "ros1" /
    "sqlite3" / "mcap" -> :class:`evland3d.io.rosbag_writer.RosBagRecorder` (16UC1 depth, Odometry + tf_static;
    "mcap" opens in Foxglove and ``ros2 bag play``). A bag's path is checked first
    (``outputs.refuse_record_path``: new, "ros1" a ``.bag``). The one definition ``simulate --record`` uses."""
    refuse_record_path(out, fmt)
    if fmt == "tum":
        return TumRecorder(out, intrinsics)
    from evland3d.io.rosbag_writer import RosBagRecorder

    return RosBagRecorder(out, intrinsics, fmt=fmt)


def ground_truth_path(out: str | Path, fmt: str) -> Path | None:
    """Where a recording of ``fmt`` at ``out`` keeps its scene's ``ground_truth.npz``: in the TUM folder, in
    the ROS 2 bag's folder beside metadata.yaml (readers and ``ros2 bag play`` read only the files
    metadata.yaml lists); a ROS 1 ``.bag`` is one file and gets none (None)."""
    return None if fmt == "ros1" else Path(out) / "ground_truth.npz"
