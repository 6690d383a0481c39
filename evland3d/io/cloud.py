"""PLY / PCD reader: one file, or a folder of them sorted by name, one frame each."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import open3d as o3d

from evland3d.errors import FrameError, SourceError
from evland3d.io.base import Reader
from evland3d.io.common import read_camera_json, read_tum_trajectory
from evland3d.types import Frame

log = logging.getLogger(__name__)

CLOUD_SUFFIXES = (".ply", ".pcd")


class CloudReader(Reader):
    """Point clouds in the world frame, or in the camera frame when ``poses.txt`` gives T_world_cam."""

    def __init__(self, path: str | Path, rate_hz: float = 10.0):
        p = Path(path)
        self.path = str(p)
        if p.is_dir():
            self.files = sorted(f for f in p.iterdir() if f.suffix.lower() in CLOUD_SUFFIXES)
            folder = p
            if not self.files:
                raise SourceError(f"{p}: folder holds no .ply or .pcd files")
        elif p.is_file():
            self.files, folder = [p], p.parent
        else:
            raise SourceError(f"{p}: no such file or folder")
        self.poses = None
        self.stamps = np.arange(len(self.files), dtype=float) / (rate_hz if rate_hz > 0 else 10.0)
        if (folder / "poses.txt").is_file():
            stamps, poses = read_tum_trajectory(folder / "poses.txt")
            if len(poses) != len(self.files):
                raise SourceError(f"{folder / 'poses.txt'}: {len(poses)} poses for {len(self.files)} cloud files")
            back = [k for k in range(1, len(stamps)) if stamps[k] <= stamps[k - 1]]
            if back:
                raise SourceError(f"{folder / 'poses.txt'}: timestamps must increase (pose {back[0] + 1} "
                                  f"is not later than pose {back[0]})")
            self.poses, self.stamps = poses, stamps
        self.intrinsics = None
        if self.poses is not None and (folder / "camera.json").is_file():
            self.intrinsics, _ = read_camera_json(folder / "camera.json")

    def __len__(self) -> int:
        return len(self.files)

    def timestamp(self, index: int) -> float:
        return float(self.stamps[index])

    def describe(self) -> dict:
        return {"path": self.path, "layout": "clouds", "frames": len(self),
                "frame": "camera (poses.txt)" if self.poses is not None else "world",
                "poses": self.poses is not None, "intrinsics": self.intrinsics is not None}

    def read(self, index: int) -> Frame:
        f = self.files[index]
        points = read_cloud_points(f)
        frame = Frame(index=index, timestamp=float(self.stamps[index]), source=str(f), points=points,
                      points_frame="camera" if self.poses is not None else "world",
                      intrinsics=self.intrinsics)
        if self.poses is not None:
            frame.T_world_cam = self.poses[index]
        return frame


def read_cloud_points(path: Path) -> np.ndarray:
    """(N, 3) float64 finite points of a PLY/PCD file; NaN points (organised clouds) are dropped."""
    if not path.is_file():
        raise FrameError(f"{path}: cloud file not found")
    prev = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    finally:
        o3d.utility.set_verbosity_level(prev)
    pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        raise FrameError(f"{path}: cloud is empty or cannot be decoded")
    return pts
