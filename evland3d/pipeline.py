"""Search phase, one frame at a time: frame -> world cloud -> cues -> belief -> site.

``SitePipeline.step(frame)`` runs docs/design.md steps 1-6 on one frame and returns
what it saw and decided. The state is the belief grid, the region identities carried
from frame to frame (``RegionIdentities``), the static camera pose of a recording
without poses and, for the commit cross-check, the last few frames' world points
(:class:`~evland3d.mapping.recent_points.RecentPoints`); everything else is a function.

The commit cross-check (``crosscheck.enable``): when the selection says commit,
the site is re-examined once from the recent frames' raw points
(:func:`~evland3d.assessment.crosscheck.cross_check`: RANSAC plane and
normals). A refusal turns this frame's commit off and vetoes the grid cells
within the footprint plus margin for ``crosscheck.veto_frames`` frames, so the
search moves on. A pass holds for the unbroken run of commits that follows it
while the committed region still holds the checked landing point (every caller
acts on the first commit of a run; the landing point may wander by a metre over
a uniform floor while the run goes on, and re-checking each would cost the
descent's frames): the check runs once per commit. A frame that does not
commit ends the run, so does a best region that no longer holds the checked
point (something landed on it), and so does :meth:`SitePipeline.release_site`,
which a caller that abandons its site while the selection keeps committing
(an abort for a lost track) calls so that its next commit is checked afresh.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from evland3d.assessment.crosscheck import CrossCheck, cross_check
from evland3d.assessment.cues import CueMaps, compute_cues
from evland3d.assessment.likelihood import likelihoods
from evland3d.assessment.region_tracking import RegionEvents, RegionIdentities
from evland3d.assessment.regions import find_candidates, footprint_cells
from evland3d.assessment.selection import rank_candidates, select_site
from evland3d.config import Config
from evland3d.errors import FrameError, SourceError, memory_error_text
from evland3d.geometry import gravity
from evland3d.geometry.camera import backproject, project, transform_points
from evland3d.geometry.checks import (
    POSE_RESET_S,
    points_beyond,
    pose_problem,
    pose_step_limit_m,
    pose_turn_limit_deg,
    rotation_angles_deg,
)
from evland3d.inputs import counted
from evland3d.mapping.belief_grid import BeliefGrid
from evland3d.mapping.height_field import HeightField, build_height_field
from evland3d.mapping.recent_points import RecentPoints
from evland3d.types import Candidate, Frame

log = logging.getLogger(__name__)

#: a cell is part of a candidate region when its belief says "more likely safe than not"
SAFE_CELL_BELIEF = 0.5


@dataclass
class FrameResult:
    """What one frame produced. ``candidates`` are ranked (feasible first, then belief)."""

    frame_index: int
    timestamp: float
    gravity_source: str
    n_points: int
    candidates: list[Candidate]
    best: Candidate | None
    commit: bool
    T_world_cam: np.ndarray
    latency_ms: dict[str, float]
    cues: CueMaps | None = None
    #: (ny, nx) int32 grid image of the candidates' persistent region ids (0 = none)
    labels: np.ndarray | None = None
    #: (row slice, column slice) of the grid that ``cues`` covers (for the diagnostics)
    window: tuple[slice, slice] | None = None
    #: what happened to the region identities at this frame (births, ends, splits, merges)
    region_events: RegionEvents | None = None
    #: the commit cross-check when the selection said commit (None otherwise or when disabled); ``commit``
    #: is False when it refused. A commit continuing an unbroken run carries the run's first check.
    crosscheck: CrossCheck | None = None


class SitePipeline:
    """The evidence-based landing-site search (paper Alg. 1, search loop)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        g, b = cfg.grid, cfg.belief
        self.grid = BeliefGrid(g.resolution_m, g.size_m, g.recenter_m, b.alpha, b.b0)
        self._static_pose: tuple[np.ndarray, str] | None = None
        #: how the fused frames were placed: "pose" (each its own), "static" (the first frame's static pose),
        #: None before the first frame is fused; a frame placed the other way is skipped (``camera_pose``)
        self._placed_by: str | None = None
        #: (timestamp, pose (4, 4), index) of the last fused frame whose pose came with it
        self._last_pose: tuple[float, np.ndarray, int] | None = None
        #: the pose jump frames are refused for: (time and index of its first frame, its size said, the time and
        #: pose (4, 4) of its latest frame); None while the poses follow on
        self._jump: tuple[float, int, str, float, np.ndarray] | None = None
        #: persistent candidate-region ids, associated frame to frame on the grid
        self.regions = RegionIdentities()
        c = cfg.cues
        #: cells around the frame's footprint that the cue windows reach into
        self._margin_cells = int(
            np.ceil(max(c.flatness_window_m, c.slope_window_m, 2 * c.obstacle_radius_m) / g.resolution_m)
        )
        x = cfg.crosscheck
        #: recent world points for the commit cross-check (None when it is disabled)
        self.recent = RecentPoints(x.frames_kept) if x.enable else None
        #: the check that passed the first commit of the current unbroken run of commits
        self._passed: CrossCheck | None = None
        #: commits the cross-check refused, the last one's reason, commits it let through, and whether the
        #: run's end said so (``warn_refusals``)
        self.refusals, self.last_refusal, self.commits, self._refusals_said = 0, "", 0, False
        #: frames that reached the height field, and the most points any of their cells held (a
        #: ``cues.min_points_per_cell`` no cell ever reaches leaves every frame unobserved: ``warn_refusals``)
        self._height_fields, self._most_points_in_a_cell = 0, 0

    # -- step 1: points in the gravity-aligned world frame ---------------------
    def world_points(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, str]:
        """(N, 3) world points (metres), T_world_cam (4, 4) and the gravity source."""
        c = self.cfg.cloud
        if frame.depth_m is not None:
            if frame.intrinsics is None:
                raise FrameError(f"{frame.source}: depth frame without intrinsics")
            _check_color(frame)
            if frame.T_world_cam is not None or self._static_pose is not None:
                # the pose is known before the points: pixels straight to world points, one pass
                T, source = self.camera_pose(frame, None)
                pts = backproject(
                    frame.depth_m, frame.intrinsics, c.pixel_stride, c.min_range_m, c.max_range_m, T_world_cam=T
                )
                if len(pts) == 0:
                    raise FrameError(_no_depth_in_range(frame, c.min_range_m, c.max_range_m))
                self._check_pose_looks_down(frame, T, pts, source)
                return pts, T, source
            pts_cam = backproject(frame.depth_m, frame.intrinsics, c.pixel_stride, c.min_range_m, c.max_range_m)
            in_world = False
        elif frame.points is not None:
            pts = np.asarray(frame.points)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            far = points_beyond(pts)
            if far:  # a corrupt cloud: refused before it reaches the grid (which would follow it)
                raise FrameError(f"{frame.source}: frame {frame.index} has {far} point(s) at 1e4 m or more")
            in_world = frame.points_frame == "world"
            if not in_world:
                rng = np.linalg.norm(pts, axis=1)
                pts = pts[(rng >= c.min_range_m) & (rng <= c.max_range_m)]
            pts_cam = pts
        else:
            raise FrameError(f"{frame.source}: frame {frame.index} holds neither depth nor points")
        if len(pts_cam) == 0:
            raise FrameError(_no_depth_in_range(frame, c.min_range_m, c.max_range_m))
        if in_world:
            return np.asarray(pts_cam, np.float64), np.eye(4), "world_cloud"
        T, source = self.camera_pose(frame, pts_cam)
        pts = transform_points(T, pts_cam)
        self._check_pose_looks_down(frame, T, pts, source)
        return pts, T, source

    @staticmethod
    def _check_pose_looks_down(frame: Frame, T_world_cam: np.ndarray, pts_world: np.ndarray, source: str) -> None:
        """A pose that came with the frame (a pose file, a bag's tf, the link's attitude) with most of the
        frame's points (N, 3 world metres) above the camera turns the camera to look up: the accelerometer's
        check (``gravity.up_problem``) for a pose, per frame (FrameError: that frame skipped). Fused, the
        ground would be mapped metres above the camera and a site chosen in the air."""
        if source != "pose":
            return  # a static pose from the accelerometer (checked where it is found) or the ground plane
        problem = gravity.up_problem(np.array([0.0, 0.0, 1.0]), pts_world - T_world_cam[:3, 3], "pose")
        if problem is not None:
            raise FrameError(f"{frame.source}: frame {frame.index}: {problem}")

    def camera_pose(self, frame: Frame, pts_cam: np.ndarray | None) -> tuple[np.ndarray, str]:
        """Pose from the recording, else a static pose from the IMU or dominant plane.

        ``pts_cam`` (N, 3) camera-frame points are needed only to find the first static pose. The frames of a
        run are placed one way, the first fused frame's: a frame without a pose after posed ones (a pose that
        went missing: the autopilot's telemetry late) is not placed at a made-up static pose, and a posed frame
        after static ones is not mixed onto their map (FrameError: that frame skipped).
        """
        if frame.T_world_cam is not None and self._placed_by == "static":
            raise FrameError(
                f"{frame.source}: frame {frame.index} has a pose, but the frames fused before it had none (placed "
                "at the static pose of the first): a pose cannot be mixed onto their map; skipped"
            )
        if frame.T_world_cam is None and self._placed_by == "pose":
            raise FrameError(
                f"{frame.source}: frame {frame.index} has no pose, and the frames fused before it had one: skipped, "
                "not placed at a made-up static pose"
            )
        if frame.T_world_cam is not None:
            problem = pose_problem(frame.T_world_cam)
            if problem:
                raise FrameError(f"{frame.source}: frame {frame.index}: {problem}")
            T = np.asarray(frame.T_world_cam, float)
            self._check_pose_step(frame, T)
            return T, "pose"
        if self._static_pose is None:
            gr = self.cfg.gravity
            if frame.accel_cam is not None:
                try:
                    up = gravity.up_from_accel(frame.accel_cam, gr.accel_min_mps2)
                except FrameError as exc:
                    raise FrameError(f"{frame.source}: frame {frame.index}: {exc}") from None
                upside_down = gravity.up_problem(up, pts_cam) if pts_cam is not None else None
                if upside_down is not None:  # the same on every frame: the recording's, not one frame's
                    raise SourceError(f"{frame.source}: {upside_down}")
                pose = (gravity.gravity_pose(up), "accelerometer")
            else:
                n, d, share = gravity.dominant_plane(
                    pts_cam, gr.voxel_m, gr.ransac_distance_m, gr.ransac_iterations, self.cfg.seed
                )
                log.info("gravity from the dominant plane (%.0f%% of points), camera %.2f m above it", 100 * share, d)
                pose = (gravity.gravity_pose(n, height_m=d), "ransac_plane")
            problem = pose_problem(pose[0])
            if problem:  # a degenerate frame (points on a line): not cached, the next frame tries again
                raise FrameError(f"{frame.source}: frame {frame.index}: no static pose from {pose[1]} ({problem})")
            self._static_pose = pose
            # a default that changes the answer (a moving camera is mapped wrongly): said once, as a warning
            log.warning(
                "%s: no camera pose with the frames: every frame is placed as if the camera had not moved since "
                "frame %d (gravity from %s); a moving camera needs its poses (a TUM folder's groundtruth.txt, a cloud "
                "folder's poses.txt, a bag's tf or odometry)",
                frame.source,
                frame.index,
                "the accelerometer" if pose[1] == "accelerometer" else "the ground plane",
            )
        return self._static_pose

    def _check_pose_step(self, frame: Frame, T: np.ndarray) -> None:
        """A pose that came with the frame (a live camera's, the link's, a ROS bag's tf) and moved from the
        last fused frame's faster than ``io.max_pose_speed_mps`` (``geometry.checks.pose_step_limit_m``),
        or turned faster than ``io.max_pose_rate_dps`` (``geometry.checks.pose_turn_limit_deg``): the
        bounds of the pose files' check (``pose_jumps``), is a glitch or a reset of the pose source: fused,
        it would put the frame's evidence metres off and move the committed site. Its frame is skipped
        (FrameError) until a frame jumps back to a pose plausible from the last fused one (out and back: a
        glitch); a jump that stays ``POSE_RESET_S`` is a reset: SourceError (the map before it cannot be
        placed in the new frame; the companion holds and stops). Duplicated and reordered timestamps are
        the freshness rule's (``io/freshness.py``)."""
        last = self._last_pose
        t = float(frame.timestamp)
        if last is None or not np.isfinite(t):
            return
        t0, T0, k0 = last
        speed, rate = self.cfg.io.max_pose_speed_mps, self.cfg.io.max_pose_rate_dps

        def moved(Ta: np.ndarray) -> tuple[str, str]:
            """The step from pose Ta to T said: (its distance "4.00 m", its turn "90.0 deg")."""
            off = float(np.linalg.norm(T[:3, 3] - Ta[:3, 3]))
            return f"{off:.2f} m", f"{float(rotation_angles_deg(Ta[:3, :3], T[:3, :3])):.1f} deg"

        def implausible(Ta: np.ndarray, dt: float) -> str | None:
            """How the step from pose Ta to T in dt seconds is too fast (said), or None."""
            off = float(np.linalg.norm(T[:3, 3] - Ta[:3, 3]))
            if off > pose_step_limit_m(dt, speed):
                return moved(Ta)[0]
            turn = float(rotation_angles_deg(Ta[:3, :3], T[:3, :3]))
            if turn > pose_turn_limit_deg(dt, rate):
                return moved(Ta)[1]
            return None

        jump = self._jump
        if jump is None:
            size = implausible(T0, t - t0) if t > t0 else None
            if size is None:
                return
            self._jump = (t, frame.index, size, t, T.copy())
            bound = (
                f"io.max_pose_rate_dps = {rate:g} deg/s"
                if size.endswith("deg")
                else f"io.max_pose_speed_mps = {speed:g} m/s"
            )
            raise FrameError(
                f"{frame.source}: frame {frame.index}: its pose is {size} from frame {k0}'s "
                f"{t - t0:.2f} s before, faster than {bound}: a glitch or a "
                "reset of the pose source; skipped until the poses come back"
            )
        t_first, k_first, size, t_prev, T_prev = jump
        fast_back = t > t_prev and implausible(T_prev, t - t_prev) is not None
        if fast_back and t > t0 and implausible(T0, t - t0) is None:
            self._jump = None  # back where the trajectory was: the frames between were a glitch
            return
        if t - t_first >= POSE_RESET_S:
            raise SourceError(
                f"{frame.source}: the pose jumped {size} at frame {k_first} and stayed off for "
                f"{t - t_first:.1f} s (up to frame {frame.index}): a reset of the pose source (an EKF origin or "
                "lane change, a motion-capture re-zero), not a glitch; what was mapped before it cannot be "
                "placed in the new frame"
            )
        self._jump = (t_first, k_first, size, t, T.copy())
        still = moved(T0)[size.endswith("deg")]  # said as the jump was: metres or degrees
        raise FrameError(
            f"{frame.source}: frame {frame.index}: its pose is still {still} off frame {k0}'s "
            f"(the jump at frame {k_first}); skipped"
        )

    # -- steps 2-6 ----------------------------------------------------------------
    def step(self, frame: Frame) -> FrameResult:
        """Steps 1-6 on one frame; a frame that runs out of memory is that frame's FrameError."""
        try:
            return self._step(frame)
        except MemoryError as exc:
            raise FrameError(
                f"{frame.source}: frame {frame.index}: out of memory processing it ({memory_error_text(exc)})"
            ) from None

    def _step(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        pts, T, source = self.world_points(frame)
        t_cloud = time.perf_counter()
        hf = self._height_field(frame, pts)
        t_hf = time.perf_counter()
        c = self.cfg.cues
        cues = compute_cues(hf, self.grid.resolution_m, c.flatness_window_m, c.slope_window_m, c.obstacle_radius_m)
        t_cues = time.perf_counter()
        self._update_belief(hf, cues)
        t_belief = time.perf_counter()
        cands, labels, events = self._candidates(self._safe_cells(hf.window, cues.valid))
        best, commit = select_site(cands, self.cfg.belief.tau, self.cfg.feasibility.enforce)
        t_end = time.perf_counter()
        check, ran, commit = self._check_commit(best, labels, commit, frame.index)
        t_check = time.perf_counter()
        if source == "pose" and np.isfinite(frame.timestamp):
            self._last_pose = (float(frame.timestamp), T.copy(), frame.index)
        if source != "world_cloud":
            self._placed_by = "pose" if source == "pose" else "static"
        latency = _latency_ms(t0, t_cloud, t_hf, t_cues, t_belief, t_end, t_check, crosscheck_ran=ran)
        return FrameResult(
            frame.index,
            frame.timestamp,
            source,
            len(pts),
            rank_candidates(cands),
            best,
            commit,
            T,
            latency,
            cues,
            labels,
            hf.window,
            events,
            check,
        )

    def _height_field(self, frame: Frame, pts: np.ndarray) -> HeightField:
        """Step 2: the height field of (N, 3) world points ``pts`` on the grid window around the view.

        Only a frame that sees something inside the window moves the grid to follow the view and is
        kept for the commit cross-check: a skipped frame changes nothing.
        """
        grid, c = self.grid, self.cfg.cues
        view_xy = pts[:, :2].mean(axis=0)
        hf = build_height_field(
            pts, grid.origin_for(view_xy), grid.resolution_m, grid.shape, c.min_points_per_cell, self._margin_cells
        )
        if hf is None:
            raise FrameError(f"{frame.source}: frame {frame.index} sees nothing inside the grid window")
        grid.follow(view_xy)
        if self.recent is not None:
            self.recent.add(pts)
        self._height_fields += 1
        self._most_points_in_a_cell = max(self._most_points_in_a_cell, int(hf.count.max(initial=0)))
        return hf

    def _update_belief(self, hf: HeightField, cues: CueMaps) -> None:
        """Steps 3-4: the cues' likelihoods fused into the belief grid; the cue layers stored beside it."""
        grid, lk = self.grid, self.cfg.likelihood
        L1, L0 = likelihoods(
            cues,
            lk.w_f,
            lk.w_s,
            lk.w_o,
            lk.flatness_scale_m,
            lk.slope_scale_deg,
            lk.obstacle_scale_m,
            lk.sharpness,
            lk.p_min,
            lk.p_max,
        )
        win, obs = hf.window, cues.valid
        if self.cfg.belief.temporal:
            grid.predict()
        else:
            grid.reset_belief()  # frame-wise ablation: prior b0 every frame, no memory
        grid.update(win, obs, L1, L0)
        grid.store("height", win, hf.observed, hf.mean_z)
        grid.store("flatness", win, obs, cues.flatness_m)
        grid.store("slope", win, obs, cues.slope_deg)
        grid.store("obstacle", win, obs, cues.obstacle_m)
        grid.store("likelihood", win, obs, L1 / (L1 + L0))

    def _safe_cells(self, win: tuple[slice, slice], obs: np.ndarray) -> np.ndarray:
        """Step 5: the (ny, nx) bool grid of cells that may belong to a candidate region.

        ``win``/``obs``: this frame's grid window and its observed cells. Ticks the cross-check's vetoes.
        """
        grid, b = self.grid, self.cfg.belief
        layers = grid.layers
        safe = layers["belief"] > SAFE_CELL_BELIEF
        if b.temporal:
            # frames that favoured safe, not mere observations: a short artefact over ground that
            # spoke against it (a reflective sheet for 2 frames) cannot make the cell safe on its own
            safe &= layers["n_support"] >= b.min_frames
        else:  # each frame decides alone: only what this frame saw
            seen = np.zeros(grid.shape, bool)
            seen[win] = obs
            safe &= seen
        if self.recent is not None:  # cells of a site the cross-check refused are out, for a while
            safe &= layers["veto"] == 0
            grid.tick_veto()
        return safe

    def _candidates(self, safe: np.ndarray) -> tuple[list[Candidate], np.ndarray, RegionEvents]:
        """Step 5: the candidate regions of the ``safe`` cells, with their persistent ids and labels image."""
        grid, layers = self.grid, self.grid.layers
        cands, labels = find_candidates(
            safe,
            layers["belief"],
            layers["height"],
            layers["flatness"],
            layers["slope"],
            layers["obstacle"],
            grid.origin_xy,
            grid.resolution_m,
            self.cfg.feasibility.rho_min_m,
        )
        return self.regions.associate(cands, labels, grid.origin_xy, grid.resolution_m)

    def _check_commit(
        self, best: Candidate | None, labels: np.ndarray, commit: bool, frame_index: int
    ) -> tuple[CrossCheck | None, bool, bool]:
        """Step 6, the commit cross-check: (the check, whether it ran now, the commit it leaves)."""
        if commit and self.recent is not None:
            check, ran = self._gate(best, labels, frame_index)
            self.commits += bool(check.ok)
            return check, ran, check.ok
        if not commit:
            self._passed = None  # the run of commits is broken: the next commit is checked again
        self.commits += bool(commit)
        return None, False, commit

    def warn_refusals(self) -> None:
        """At the run's end (``process``, and ``CompanionStep.summary`` for ``onboard``, ``ros2`` and
        ``simulate``): a run that committed no site although the cross-check refused commits says so, once, in
        one WARNING with their count and the last reason. Without it the run ended "no site committed" with
        nothing said (the refusals only in decision.json or the log: a footprint or a threshold the site can
        never pass looked like a search that found nothing). A run that committed after refusals is the
        cross-check doing its work: nothing is said.

        So is a run in which no grid cell of any frame held ``cues.min_points_per_cell`` points: every cell
        stayed unobserved, and the run ended "no site committed" as if the ground had been seen and refused."""
        need = self.cfg.cues.min_points_per_cell
        if self._height_fields and self._most_points_in_a_cell < need and not self.commits and not self._refusals_said:
            self._refusals_said = True
            log.warning(
                "no site committed: no grid cell held cues.min_points_per_cell (%s) points in any of %s (the most "
                "any held: %s), so none was observed; lower it or make grid.resolution_m larger",
                f"{need:,}",
                counted(self._height_fields, "frame"),
                f"{self._most_points_in_a_cell:,}",
            )
        if self.refusals and not self.commits and not self._refusals_said:
            self._refusals_said = True
            log.warning(
                "no site committed: the cross-check refused %s (the last: %s); crosscheck.* sets its thresholds",
                counted(self.refusals, "commit"),
                self.last_refusal,
            )

    # -- the commit cross-check ----------------------------------------------------
    def cross_check_site(self, site: Candidate, frame_index: int | None = None) -> CrossCheck:
        """Cross-check ``site`` now on the recent frames' points (also for a re-check at lock-on).

        Needs ``crosscheck.enable``; pure apart from reading the kept points, no state changes.
        """
        if self.recent is None:
            raise RuntimeError("cross_check_site needs crosscheck.enable = true")
        x = self.cfg.crosscheck
        t0 = time.perf_counter()
        pts = self.recent.within(site.center_world, self.cfg.feasibility.rho_min_m + x.margin_m)
        check = cross_check(pts, site.center_world, self.cfg.feasibility.rho_min_m, x, self.cfg.seed)
        check.frame_index = frame_index
        check.elapsed_ms = 1000.0 * (time.perf_counter() - t0)
        return check

    def release_site(self) -> None:
        """The caller abandoned the committed site: the next commit is cross-checked again."""
        self._passed = None

    def _cell(self, xy) -> tuple[int, int] | None:
        """(row, col) of the grid cell holding world ``xy``, None off the grid."""
        g = self.grid
        cx, cy = np.floor((np.asarray(xy[:2], float) - g.origin_xy) / g.resolution_m).astype(int)
        return (int(cy), int(cx)) if 0 <= cy < g.n and 0 <= cx < g.n else None

    def _gate(self, site: Candidate, labels: np.ndarray, frame_index: int) -> tuple[CrossCheck, bool]:
        """The verdict on a site about to be committed, and whether the check ran (False: the run's pass)."""
        if self._passed is not None:
            cell = self._cell(self._passed.center_world)
            if cell is not None and labels[cell] == site.region_id:
                return self._passed, False
        check = self.cross_check_site(site, frame_index)
        if check.ok:
            self._passed = check
            log.info(
                "frame %d: cross-check passed the site at (%.2f, %.2f) m in %.1f ms (tilt %.1f deg, "
                "highest point %.1f cm above the plane)",
                frame_index,
                *site.center_world[:2],
                check.elapsed_ms,
                check.tilt_deg,
                100 * check.max_height_m,
            )
        else:
            self._passed = None
            self.refusals, self.last_refusal = self.refusals + 1, check.reason
            g, x = self.grid, self.cfg.crosscheck
            cy, cx = self._cell(site.center_world)  # a candidate's centre is a grid cell
            yy, xx = footprint_cells(cy, cx, self.cfg.feasibility.rho_min_m + x.margin_m, g.resolution_m, g.shape)
            g.veto(yy, xx, x.veto_frames)
            log.info(
                "frame %d: commit refused by the cross-check at (%.2f, %.2f) m: %s; %d cells vetoed for %d frames",
                frame_index,
                *site.center_world[:2],
                check.reason,
                len(yy),
                x.veto_frames,
            )
        return check, True

    def site_belief(self, center_world: np.ndarray, radius_m: float) -> float:
        """Mean belief now of the cells under a footprint (the same disk as a candidate's belief).

        All cells count, in the region or not: something moving onto the site lowers
        them. Off the grid: the prior b0.
        """
        g = self.grid
        if g.origin_xy is None:
            return g.b0
        cx, cy = np.floor((np.asarray(center_world[:2], float) - g.origin_xy) / g.resolution_m).astype(int)
        yy, xx = footprint_cells(int(cy), int(cx), radius_m, g.resolution_m, g.shape)
        if len(yy) == 0:
            return g.b0
        return float(g.layers["belief"][yy, xx].mean())

    def region_cells(self, labels: np.ndarray, region_id: int) -> np.ndarray:
        """(N, 3) world-frame centres of a region's cells (z = surface height), metres.

        ``labels``: a frame's ``FrameResult.labels``; ``region_id``: a candidate's persistent id.
        """
        g = self.grid
        iy, ix = np.nonzero(labels == region_id)
        xy = g.origin_xy + (np.stack((ix, iy), axis=1) + 0.5) * g.resolution_m
        z = g.layers["height"][iy, ix].astype(float)
        ok = np.isfinite(z)
        return np.column_stack((xy[ok], z[ok]))

    def site_pixel(self, site: Candidate, frame: Frame, T_world_cam: np.ndarray) -> list[float] | None:
        """The site centre projected into the frame's depth image, None without a camera model."""
        if frame.intrinsics is None or frame.points_frame == "world" or not np.all(np.isfinite(site.center_world)):
            return None
        uv = project(site.center_world, T_world_cam, frame.intrinsics)
        return None if uv is None else [round(uv[0], 2), round(uv[1], 2)]


def _latency_ms(
    t0: float,
    t_cloud: float,
    t_hf: float,
    t_cues: float,
    t_belief: float,
    t_end: float,
    t_check: float,
    *,
    crosscheck_ran: bool,
) -> dict[str, float]:
    """Milliseconds per stage from the step's ``time.perf_counter()`` stamps (the cross-check's when it ran)."""
    ms = lambda a, b: round(1000.0 * (b - a), 3)  # noqa: E731
    latency = {
        "cloud": ms(t0, t_cloud),
        "height_field": ms(t_cloud, t_hf),
        "cues": ms(t_hf, t_cues),
        "belief": ms(t_cues, t_belief),
        "regions": ms(t_belief, t_end),
    }
    if crosscheck_ran:
        latency["crosscheck"] = ms(t_end, t_check)
    latency["total"] = ms(t0, t_check)
    return latency


#: a depth image whose median depth is this many times cloud.max_range_m or more is in other units than its
#: depth_scale says (millimetres read as metres: a floor 1.5 m away read 1500 m)
FAR_BEYOND_RANGE = 100.0


def _no_depth_in_range(frame: Frame, min_range_m: float, max_range_m: float) -> str:
    """The error of a frame none of whose depths lies in [min_range_m, max_range_m] m; for a depth image whose
    depths all lie far beyond the range (median over ``FAR_BEYOND_RANGE`` x max_range_m), with the likely
    cause: its depth_scale (``depth_scale: 1`` on millimetre PNGs said only "no valid depth in range")."""
    line = f"{frame.source}: frame {frame.index} has no valid depth in range"
    if frame.depth_m is None:
        return line
    depth = np.asarray(frame.depth_m)
    measured = depth[np.isfinite(depth) & (depth > 0)]
    median = float(np.median(measured)) if measured.size else 0.0
    if median > FAR_BEYOND_RANGE * max_range_m:
        return (
            f"{line} ({min_range_m:g}..{max_range_m:g} m): its median depth reads {median:.4g} m (depth_scale: "
            "a 16-bit PNG in millimetres needs depth_scale 1000, one in TUM's fifths of a millimetre 5000; the "
            "recording's maker says which)"
        )
    return line


def _check_color(frame: Frame) -> None:
    """A colour image that comes with a depth frame is (H, W, 3), the depth's size: the companion tracks the
    committed site in it at the depth's pixels (``execution.region_image``). Another size (a colour stream
    not registered to the depth) crashed ``onboard`` at the first lock-on after the commit ("depth (480,
    640) and mask (48, 64) differ in shape", exit 1); the frame is refused before it touches any state."""
    color = frame.color
    if color is None or frame.depth_m is None:
        return
    h, w = np.shape(frame.depth_m)[:2]
    shape = np.shape(color)
    if len(shape) != 3 or shape[2] != 3 or shape[:2] != (h, w):
        size = "x".join(str(n) for n in (shape[1::-1] + shape[2:]))  # width x height (x channels)
        raise FrameError(
            f"{frame.source}: frame {frame.index}: its colour image is {size}, the depth {w}x{h}: the colour "
            f"must be {w}x{h}x3, registered to the depth (aligned to its pixels), to track the site in it"
        )
