"""Plain data passed between the stages. No behaviour beyond small helpers."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

if sys.version_info >= (3, 11):
    from enum import StrEnum
else:  # Python 3.10 (ROS 2 Humble's): the same behaviour, written out

    class StrEnum(str, Enum):
        """An Enum whose members are their values as strings: ``str()``, f-strings, ``%s`` and JSON
        give the bare value, and a member equals (and hashes as) its value."""

        def __str__(self) -> str:
            return str(self.value)

        def __format__(self, format_spec: str) -> str:
            return format(str(self.value), format_spec)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole model of a depth image (OpenCV/Open3D convention, pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class Frame:
    """One depth observation, as a reader delivers it.

    Exactly one of ``depth_m`` / ``points`` is set.

    depth_m:      (H, W) float32, metres along the optical axis; 0 = no return.
    points:       (N, 3) float64, metres, in the camera frame when ``points_frame``
                  is "camera", in the world frame when it is "world".
    intrinsics:   camera model of ``depth_m`` (or of the cloud, if known), else None.
    T_world_cam:  (4, 4) float64 camera-to-world pose from the recording, else None.
    accel_cam:    (3,) float64 specific force in the camera frame, m/s^2 (reads
                  +9.81 along up when still), else None.
    color:        (H, W, 3) uint8 RGB image when the source has one, else None.
    host_time_s:  when the frame reached the host, on the consumer's clock
                  (``time.monotonic()`` onboard), for a source that can queue frames;
                  None for recordings. The onboard loop measures frame age from it.
    """

    index: int
    timestamp: float
    source: str
    depth_m: np.ndarray | None = None
    points: np.ndarray | None = None
    points_frame: str = "camera"
    intrinsics: CameraIntrinsics | None = None
    T_world_cam: np.ndarray | None = None
    accel_cam: np.ndarray | None = None
    color: np.ndarray | None = None
    host_time_s: float | None = None


@dataclass
class Candidate:
    """A connected region of cells whose belief says safe.

    region_id:    the region's persistent identity: kept from frame to frame while
                  the region overlaps its previous extent on the world grid
                  (assessment/region_tracking.py); never reused.
    center_world: (3,) metres, world frame, the centre of the largest inscribed
                  disk, z = surface height there.
    radius_m:     inscribed radius of the region on the ground plane.
    belief:       mean posterior safety belief of the region's cells under the
                  vehicle footprint (radius rho_min) at ``center_world``.
    """

    region_id: int
    center_world: np.ndarray
    radius_m: float
    belief: float
    area_m2: float
    feasible: bool
    mean_flatness_m: float
    mean_slope_deg: float
    mean_obstacle_m: float

    def to_json(self) -> dict:
        return {
            "region_id": self.region_id,
            "center_world": [round(float(v), 4) for v in self.center_world],
            "radius_m": round(float(self.radius_m), 4),
            "belief": round(float(self.belief), 5),
            "area_m2": round(float(self.area_m2), 4),
            "feasible": bool(self.feasible),
            "mean_flatness_m": round(float(self.mean_flatness_m), 5),
            "mean_slope_deg": round(float(self.mean_slope_deg), 3),
            "mean_obstacle_m": round(float(self.mean_obstacle_m), 4),
        }


@dataclass
class Decision:
    """The outcome of the search phase (decision.json)."""

    status: str  # "selected" | "no_site"
    frame_index: int | None = None
    timestamp: float | None = None
    site: Candidate | None = None
    center_pixel: list[float] | None = None
    frames_processed: int = 0
    frames_skipped: int = 0
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        site = None
        if self.site is not None:
            c = self.site.to_json()
            site = {k: c[k] for k in ("region_id", "center_world", "radius_m", "belief")}
            site["center_pixel"] = self.center_pixel
        out = {
            "status": self.status,
            "frame_index": self.frame_index,
            "timestamp": self.timestamp,
            "site": site,
            "frames_processed": self.frames_processed,
            "frames_skipped": self.frames_skipped,
        }
        out.update(self.extra)
        return out
