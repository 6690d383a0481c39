"""Gather what the diagnostics draw, frame by frame, without changing what the pipeline computes.

A :class:`RunCollector` is handed to ``run_process`` / ``simulate_flight`` only
when a report or ``inspect`` asks for it (otherwise nothing here runs, so the
per-frame latency figures are unaffected). After each ``SitePipeline.step`` it
keeps:

- a :class:`FrameSummary` per frame (candidates' beliefs and centres, the
  frame-wise likelihood under each candidate's footprint, latency): a few
  hundred bytes;
- a bounded set of :class:`EvolutionSnapshot` (belief and frame-wise
  likelihood grids) spread over the run, thinned by half whenever full;
- a full :class:`Snapshot` (every grid layer, the frame's cue maps, depth,
  colour, pose) at the commit frame and at the last frame;
- in a simulated flight, a :class:`LandingView` (tracked features, region
  outline, IBVS target and centroid) at the first locked frame after the commit.

Grid arrays are (ny, nx), row = y index, column = x index, cell (0, 0) with its
lower-left corner at ``origin_xy`` (world NWU, metres), as in ``BeliefGrid``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from evland3d.assessment.regions import footprint_cells
from evland3d.types import CameraIntrinsics, Candidate

log = logging.getLogger(__name__)

#: evolution snapshots kept at most (each two float32 grids); thinned by half when full
MAX_EVOLUTION_SNAPSHOTS = 64
#: candidates summarised per frame
CANDIDATES_PER_FRAME = 10


@dataclass
class Snapshot:
    """Everything drawn for one frame.

    layers:     copies of the grid layers (belief, n_obs, height, flatness, slope, obstacle, likelihood).
    framewise:  this frame's cue maps and likelihood as full grids, NaN where this frame did not observe.
    labels:     (ny, nx) int32 candidate region labels of this frame (0 = none).
    depth_m:    (H, W) float32 metres or None; color: (H, W, 3) uint8 RGB or None.
    T_world_cam: (4, 4) camera-to-world pose; intrinsics: the depth image's model or None.
    """

    frame_index: int
    timestamp: float
    gravity_source: str
    n_points: int
    candidates: list[Candidate]
    best: Candidate | None
    commit: bool
    origin_xy: np.ndarray
    resolution_m: float
    layers: dict[str, np.ndarray]
    framewise: dict[str, np.ndarray]
    labels: np.ndarray
    T_world_cam: np.ndarray
    intrinsics: CameraIntrinsics | None
    depth_m: np.ndarray | None
    color: np.ndarray | None
    latency_ms: dict[str, float]
    #: the commit cross-check of this frame's site (pipeline.FrameResult.crosscheck), if any
    crosscheck: object | None = None


@dataclass
class EvolutionSnapshot:
    frame_index: int
    timestamp: float
    origin_xy: np.ndarray
    belief: np.ndarray  # (ny, nx) float32 accumulated belief
    likelihood: np.ndarray  # (ny, nx) float32 frame-wise L1 / (L1 + L0), NaN where unobserved this frame
    observed: np.ndarray  # (ny, nx) bool, cells observed in any frame so far


@dataclass
class FrameSummary:
    frame_index: int
    timestamp: float
    commit: bool
    latency_ms: dict[str, float]
    #: per candidate: (center x, center y, belief, radius_m, feasible, frame-wise likelihood under its
    #: footprint, persistent region id)
    candidates: list[tuple[float, float, float, float, bool, float, int]]


@dataclass
class LandingView:
    """The tracker and servo at one frame of the landing (pixels of the colour image)."""

    time_s: float
    state: str
    color: np.ndarray  # (H, W, 3) uint8 RGB
    features_px: np.ndarray  # (N, 2) tracked feature pixels (u, v)
    outline_px: list[np.ndarray]  # region outline polygons, each (M, 2) pixels
    centroid_px: np.ndarray | None  # the controlled point (carried region centre)
    feature_centroid_px: np.ndarray | None  # plain mean of the features
    target_px: np.ndarray  # IBVS target s* (principal point), pixels
    image_error: float | None


@dataclass
class RunCollector:
    """Per-frame diagnostics of one run (see the module docstring)."""

    rho_min_m: float
    tau: float
    enforce_feasibility: bool = True
    summaries: list[FrameSummary] = field(default_factory=list)
    evolution: list[EvolutionSnapshot] = field(default_factory=list)
    commit_snapshot: Snapshot | None = None
    last_snapshot: Snapshot | None = None
    landing_view: LandingView | None = None
    skipped: list[tuple[int, str]] = field(default_factory=list)
    #: the index of the last frame thinned to rate_hz (None: none was)
    last_thinned: int | None = None
    _evolution_stride: int = 1
    _n_frames: int = 0
    _want_landing_view: bool = False

    @classmethod
    def from_config(cls, cfg) -> RunCollector:
        return cls(cfg.feasibility.rho_min_m, cfg.belief.tau, cfg.feasibility.enforce)

    # -- hooks -------------------------------------------------------------------
    def on_skip(self, frame_index: int, error: str) -> None:
        self.skipped.append((frame_index, error))

    def on_thinned(self, frame_index: int) -> None:
        """Frame ``frame_index`` was thinned to rate_hz (not used)."""
        self.last_thinned = frame_index

    def on_frame(self, pipeline, frame, result, committed_now: bool = False) -> None:
        """After ``pipeline.step(frame)`` returned ``result``; ``committed_now``: the run commits here."""
        g = pipeline.grid
        framewise = self._framewise(g, result)
        lk = framewise["likelihood"]
        cands = []
        for c in result.candidates[:CANDIDATES_PER_FRAME]:
            cx, cy = np.floor((c.center_world[:2] - g.origin_xy) / g.resolution_m).astype(int)
            yy, xx = footprint_cells(int(cy), int(cx), self.rho_min_m, g.resolution_m, g.shape)
            v = lk[yy, xx] if len(yy) else np.array([np.nan])
            lk_mean = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
            cands.append(
                (
                    float(c.center_world[0]),
                    float(c.center_world[1]),
                    float(c.belief),
                    float(c.radius_m),
                    bool(c.feasible),
                    lk_mean,
                    int(c.region_id),
                )
            )
        self.summaries.append(
            FrameSummary(result.frame_index, result.timestamp, bool(result.commit), dict(result.latency_ms), cands)
        )
        if self._n_frames % self._evolution_stride == 0 or committed_now:
            self.evolution.append(
                EvolutionSnapshot(
                    result.frame_index,
                    result.timestamp,
                    g.origin_xy.copy(),
                    g.layers["belief"].astype(np.float32),
                    lk.astype(np.float32),
                    g.layers["n_obs"] > 0,
                )
            )
            self._thin_evolution()
        self._n_frames += 1
        snap = self._snapshot(pipeline, frame, result, framewise)
        self.last_snapshot = snap
        if committed_now:
            self.commit_snapshot = snap
            self.landing_view = None
            self._want_landing_view = True

    def on_landing(self, now_s: float, state: str, controller, info, color: np.ndarray | None) -> None:
        """After ``LandingController.step``: keep the first frame with a locked tracker after the commit."""
        if not self._want_landing_view or color is None or info.centroid_px is None:
            return
        tr = controller.tracker
        if not tr.locked:
            return
        pts = tr.points.astype(float)
        mask = tr.region_mask(color.shape[:2]).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        intr = controller.intrinsics
        self.landing_view = LandingView(
            now_s,
            state,
            color.copy(),
            pts,
            [c.reshape(-1, 2).astype(float) for c in contours],
            np.asarray(info.centroid_px, float),
            pts.mean(axis=0) if len(pts) else None,
            np.array([intr.cx, intr.cy]),
            info.image_error,
        )
        self._want_landing_view = False

    # -- helpers -------------------------------------------------------------------
    def _thin_evolution(self) -> None:
        if len(self.evolution) <= MAX_EVOLUTION_SNAPSHOTS:
            return
        keep_commit = {
            s.frame_index
            for s in self.evolution
            if self.commit_snapshot is not None and s.frame_index == self.commit_snapshot.frame_index
        }
        self.evolution = [
            s
            for i, s in enumerate(self.evolution)
            if i % 2 == 0 or s.frame_index in keep_commit or i == len(self.evolution) - 1
        ]
        self._evolution_stride *= 2

    @staticmethod
    def _framewise(grid, result) -> dict[str, np.ndarray]:
        """This frame's cue maps and likelihood as full grids, NaN where not observed this frame."""
        out = {}
        valid = np.zeros(grid.shape, bool)
        if result.window is not None and result.cues is not None:
            valid[result.window] = result.cues.valid
        for name, src in (("flatness", "flatness_m"), ("slope", "slope_deg"), ("obstacle", "obstacle_m")):
            arr = np.full(grid.shape, np.nan, np.float32)
            if result.window is not None and result.cues is not None:
                arr[result.window] = getattr(result.cues, src)
            out[name] = arr
        out["likelihood"] = np.where(valid, grid.layers["likelihood"], np.nan).astype(np.float32)
        out["valid"] = valid
        return out

    @staticmethod
    def _snapshot(pipeline, frame, result, framewise) -> Snapshot:
        g = pipeline.grid
        labels = result.labels if result.labels is not None else np.zeros(g.shape, np.int32)
        return Snapshot(
            result.frame_index,
            result.timestamp,
            result.gravity_source,
            result.n_points,
            list(result.candidates),
            result.best,
            bool(result.commit),
            g.origin_xy.copy(),
            g.resolution_m,
            {k: v.copy() for k, v in g.layers.items()},
            framewise,
            labels.copy(),
            np.asarray(result.T_world_cam, float).copy(),
            None if frame.points_frame == "world" else frame.intrinsics,
            frame.depth_m,
            frame.color,
            dict(result.latency_ms),
            getattr(result, "crosscheck", None),
        )

    # -- queries -------------------------------------------------------------------
    @property
    def commit_frame(self) -> int | None:
        return None if self.commit_snapshot is None else self.commit_snapshot.frame_index

    def focus_snapshot(self) -> Snapshot | None:
        """The commit frame's snapshot, else the last frame's."""
        return self.commit_snapshot if self.commit_snapshot is not None else self.last_snapshot

    def latency_table(self) -> dict[str, tuple[float, float]]:
        """Per stage: (median, p95) milliseconds over the processed frames."""
        stages: dict[str, list[float]] = {}
        for s in self.summaries:
            for k, v in s.latency_ms.items():
                if v is not None:
                    stages.setdefault(k, []).append(float(v))
        return {k: (float(np.median(v)), float(np.percentile(v, 95))) for k, v in stages.items()}
