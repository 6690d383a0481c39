"""Execution phase (docs/design.md step 7): track the committed site and servo down onto it.

``LandingController.step`` runs once per camera frame: it locks ORB features
on the committed region projected into the image, tracks them, turns the
tracked centroid into a saturated body-frame velocity by IBVS, and lets the
``LandingSupervisor`` decide what may actually be sent. The caller owns the
transport (a ``MavlinkLink`` on a vehicle, the same link to the simulated
autopilot in ``evland3d simulate``).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from evland3d.config import Config
from evland3d.execution.ibvs import ServoCommand, VisualServo, saturate
from evland3d.execution.params import SupervisorLimits, TrackerParams
from evland3d.execution.region_image import project_region, region_depth
from evland3d.execution.supervisor import TOUCHDOWN, Directive, LandingSupervisor, Observation
from evland3d.execution.tracker import RegionTracker
from evland3d.geometry.camera import project
from evland3d.types import CameraIntrinsics, Candidate

log = logging.getLogger(__name__)


def world_to_body_frd(v_world: np.ndarray, yaw_rad: float) -> np.ndarray:
    """(3,) NWU world velocity -> body FRD heading frame (yaw only, as ArduPilot's BODY_OFFSET_NED)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    vx, vy, vz = (float(v) for v in v_world)
    return np.array([c * vx + s * vy, s * vx - c * vy, -vz])


def landing_target_angles(
    centroid_px, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray, depth_m: float | None
) -> tuple[float, float, float] | None:
    """LANDING_TARGET line of sight (MAV_FRAME_BODY_FRD) to the pixel ``centroid_px`` (u, v).

    The pixel's ray in the camera frame goes through the mount rotation into body FRD,
    then ``angle_x = atan(right / down)`` and ``angle_y = atan(aft / down)`` (radians), the
    inverse of ArduPilot's line of sight ``(-tan(angle_y), tan(angle_x), 1)``. For the
    default mount (looking down, image top at the nose) that is ``atan((u - cx) / fx)`` and
    ``atan((v - cy) / fy)``. ``distance_m`` is along the ray to the plane at ``depth_m``
    (camera z), 0 when the depth is unknown (ArduPilot then ranges with its rangefinder).
    None when the pixel or the mount give no ray below the horizon.
    """
    u, v = (float(c) for c in centroid_px)
    ray_cam = np.array([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, 1.0])
    fwd, right, down = np.asarray(T_body_cam, float)[:3, :3] @ ray_cam
    if not (np.isfinite([fwd, right, down]).all() and down > 1e-6):
        return None
    distance = (
        float(depth_m) * float(np.linalg.norm(ray_cam))
        if depth_m is not None and np.isfinite(depth_m) and depth_m > 0
        else 0.0
    )
    return float(np.arctan2(right, down)), float(np.arctan2(-fwd, down)), distance


@dataclass
class StepInfo:
    """What one execution step saw (for the logs and the diagnostics)."""

    n_tracked: int = 0
    centroid_px: list[float] | None = None
    image_error: float | None = None  # |s - s*|, normalised image coordinates
    region_depth_m: float | None = None
    lock_reason: str = ""
    landing_target: tuple[float, float, float] | None = None  # angle_x, angle_y (rad), distance (m)


class LandingController:
    """Tracker + visual servo + supervisor. Holds the committed site while it lasts."""

    def __init__(
        self, cfg: Config, intrinsics: CameraIntrinsics, T_body_cam: np.ndarray, search_speed_mps: float | None = None
    ):
        self.intrinsics = intrinsics
        self.tracker = RegionTracker(TrackerParams.from_config(cfg.tracker))
        self.servo = VisualServo.from_config(cfg.ibvs, intrinsics, T_body_cam=T_body_cam)
        self.precision_landing = cfg.execution.mode == "landing_target"
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.supervisor = LandingSupervisor(
            limits=SupervisorLimits.from_config(cfg.supervisor),
            v_z_max_mps=cfg.ibvs.v_z_max_mps,
            precision_landing=self.precision_landing,
        )
        self.v_xy_max = cfg.ibvs.v_xy_max_mps
        self.v_z_max = cfg.ibvs.v_z_max_mps
        self.search_speed = search_speed_mps if search_speed_mps is not None else cfg.ibvs.v_xy_max_mps
        self.site: Candidate | None = None
        self.site_cells: np.ndarray | None = None

    def commit(self, site: Candidate, cells_world: np.ndarray) -> None:
        self.site, self.site_cells = site, np.asarray(cells_world, float)
        self.tracker.reset()

    def release(self) -> None:
        log.info("committed site released")
        self.site = self.site_cells = None
        self.tracker.reset()

    def step(
        self,
        now_s: float,
        frame_age_s: float,
        color_rgb: np.ndarray | None,
        depth_m: np.ndarray | None,
        T_world_cam: np.ndarray,
        link_ok: bool,
        in_guided: bool,
        site_belief: float | None,
        search_velocity_body: np.ndarray | None = None,
        in_land: bool = False,
        armed: bool = True,
        colour_age_s: float = 0.0,
    ) -> tuple[Directive, StepInfo]:
        """One control step at a camera frame.

        ``depth_m`` (H, W) metres and ``color_rgb`` (H, W, 3) uint8 of this frame,
        ``T_world_cam`` (4, 4) its pose, ``frame_age_s`` how old it is; ``link_ok``,
        ``in_guided``, ``in_land`` and ``armed`` the link's view of the autopilot; ``site_belief`` the
        committed site's current footprint belief. The directive's velocity is body FRD
        m/s; with ``directive.landing_target`` the caller sends ``info.landing_target``.
        ``colour_age_s``: data time since the last fresh colour image (``io.freshness``): once a site is
        committed the servo runs on the colour image, so its age is the frame's when older (a frozen colour
        stream under a live depth stream holds as stale frames do).
        """
        info = StepInfo()
        stale_what = "depth frames"
        if self.site is not None and color_rgb is not None and not colour_age_s <= frame_age_s:
            frame_age_s, stale_what = colour_age_s, "colour images"
        # what the link says this step, in every observation
        observe = functools.partial(
            Observation,
            now_s=now_s,
            frame_age_s=frame_age_s,
            stale_what=stale_what,
            link_ok=link_ok,
            in_guided=in_guided,
            in_land=in_land,
            armed=armed,
        )
        if self.supervisor.state == TOUCHDOWN:  # LAND mode has the vehicle: nothing to track
            return self.supervisor.step(observe()), info
        committed = self.site is not None
        locked = lost = aligned = False
        servo_v = height = None
        if committed and color_rgb is not None:
            gray = cv2.cvtColor(color_rgb, cv2.COLOR_RGB2GRAY)
            centroid, lost = self._track(gray, depth_m, T_world_cam, info, colour_age_s)
            locked = self.tracker.locked and not lost and centroid is not None
            if locked:
                servo_v, aligned, height = self._servo(centroid, gray, depth_m, info)
        ob = observe(
            committed=committed,
            locked=locked,
            track_lost=committed and lost,
            no_lock_why=self._no_lock_why(info, color_rgb) if committed and not locked and not lost else "",
            aligned=aligned,
            servo_velocity=servo_v,
            site_belief=site_belief if committed else None,
            height_m=height,
            search_velocity=self._search_velocity(search_velocity_body),
        )
        d = self.supervisor.step(ob)
        self._follow(d, info, committed=committed, tracked=committed and color_rgb is not None)
        return d, info

    def _track(self, gray, depth_m, T_world_cam, info: StepInfo, colour_age_s: float = 0.0):
        """Lock on to the committed region, or track it once locked: (centroid (u, v) px or None, lost).

        The lock projects the region with this frame's pose into the colour image, so it waits for a colour
        image of this frame (``colour_age_s`` 0): one the colour stream repeats from an earlier frame (a colour
        stream slower than the depth stream) was seen from where the camera was then, and the features seeded
        in the projected mask would sit off the site by the motion since (0.21 m at touchdown in the simulated
        warehouse with a colour image every 5 depth frames, ``sim.camera.color_every_frames``)."""
        if not self.tracker.locked:
            if colour_age_s > 0:
                info.lock_reason = f"the colour image is {colour_age_s:.2f} s old: waiting for one of this frame"
                return None, False
            lock = self._lock(gray, depth_m, T_world_cam)
            info.lock_reason = lock.reason
            return (lock.center_px if lock.ok else None), False
        tr = self.tracker.update(gray)
        info.n_tracked = tr.n_tracked
        return tr.centroid, tr.lost

    @staticmethod
    def _no_lock_why(info: StepInfo, color_rgb) -> str:
        """Why a committed site has no lock (for the supervisor's log line): its first clause."""
        if color_rgb is None:
            return "no colour image"
        return info.lock_reason.split(";")[0] or "the lock-on found no features"

    def _servo(self, centroid, gray, depth_m, info: StepInfo):
        """IBVS on the tracked ``centroid``: (body FRD velocity m/s or None, aligned, region depth m or None)."""
        Z = region_depth(depth_m, self.tracker.region_mask(gray.shape), stride=2)
        info.region_depth_m = Z
        cmd: ServoCommand = self.servo.step(centroid, Z if Z else np.nan, Z if Z else np.nan)
        info.centroid_px = [float(c) for c in centroid]
        servo_v, aligned = None, False
        if cmd.valid:
            servo_v, aligned = cmd.v_body_frd, cmd.aligned
            info.image_error = cmd.error
        if self.precision_landing:
            info.landing_target = landing_target_angles(centroid, self.intrinsics, self.T_body_cam, Z)
        return servo_v, aligned, Z

    def _search_velocity(self, search_velocity_body: np.ndarray | None) -> np.ndarray | None:
        """The search pattern's body FRD velocity, saturated (it may fly faster than the landing limits)."""
        if search_velocity_body is None:
            return None
        search_v, _ = saturate(search_velocity_body, self.search_speed, self.v_z_max)
        return search_v

    def _follow(self, d: Directive, info: StepInfo, *, committed: bool, tracked: bool) -> None:
        """The directive's side for the controller: no target without a ray, reacquire, release."""
        if d.landing_target and info.landing_target is None:
            d.landing_target = False  # no ray to the target this frame: send nothing
        if d.reacquire and tracked:
            self.tracker.reset()
        if d.release_site and committed:
            self.release()

    def _lock(self, gray, depth_m, T_world_cam):
        mask = project_region(self.site_cells, T_world_cam, self.intrinsics, gray.shape)
        center = self._project_center(T_world_cam)
        lock = self.tracker.lock_on(gray, mask, depth_m, center_px=center)
        if not lock.ok:
            log.info("lock-on failed: %s", lock.reason)
        return lock

    def _project_center(self, T_world_cam):
        uv = project(self.site.center_world, T_world_cam, self.intrinsics)
        return None if uv is None else np.array(uv)
