"""Lock onto the committed landing region in the image and track it (docs/design.md step 7).

Pipeline per frame (all coordinates are pixels of the image given, (u, v) =
(column, row), the pixel centre of column u is at u, as in
:mod:`evland3d.sim.depth_camera` and :func:`evland3d.geometry.camera.project`):

1. :func:`evland3d.execution.region_image.project_region` splats the
   committed region's world cells into the image: a boolean region mask.
2. :meth:`RegionTracker.lock_on` detects ORB keypoints
   (:class:`evland3d.execution.features.GridOrbDetector`) (FAST corners with the
   Harris score, ``cv2.ORB_create``; descriptors are not needed because the
   features are tracked by optical flow) inside the mask, bucketed on a grid
   over the region (best per cell) so that they spread over it. Too few
   (low texture): the FAST threshold is lowered, then the mask is grown
   (dilated); both are logged at INFO.
3. :meth:`RegionTracker.update` tracks the features with pyramidal
   Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``), drops those failing a
   forward-backward check, fits a homography (RANSAC) between the previous
   and current positions and drops its outliers. The landing region is flat,
   so one homography explains the motion of all its features; features off
   the plane (an obstacle edge next to a grown mask) are rejected as
   outliers.
4. The same frame-to-frame homography carries the region's outline and its
   centre (the *anchor*) forward. When features leave the view or fail, new
   ones are detected inside the carried outline (or inside a reprojected mask
   given to :meth:`RegionTracker.reacquire`).

The centroid (``TrackResult.centroid``) is the carried region centre, not
the plain mean of the surviving features (that mean is also reported, as
``feature_centroid``): the paper's feature centroid (Sec. II-E, eq. s_t =
mean s_tj) jumps whenever features leave the view or new ones are
detected, and is offset from the site's centre whenever the texture is
unevenly spread over the region. The carried centre is the image of the
committed site's centre under the tracked motion, so the servo brings the
site centre, not the texture's centre of mass, under the camera. Both agree
at lock time for evenly textured regions.

The tracker holds state (the previous image, points, outline) per instance;
the module has no global state.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from evland3d.execution.features import GridOrbDetector
from evland3d.execution.params import TrackerParams
from evland3d.execution.region_image import (
    check_gray,
    fill_polygons,
    mask_polygons,
    region_depth,
)

logger = logging.getLogger(__name__)


@dataclass
class LockResult:
    """Outcome of :meth:`RegionTracker.lock_on` / :meth:`RegionTracker.reacquire`.

    ok:             at least ``min_features`` features were found (tracking can start).
    points:         (N, 2) float32 feature pixels.
    center_px:      (2,) float64 region centre (the anchor the centroid follows).
    fast_threshold: the FAST threshold that produced ``points``.
    grown_px:       dilation applied to the region mask (0 = not grown).
    spread:         fraction of the region's grid cells holding a feature.
    depth_m:        median valid depth over the region (metres), None without depth.
    reason:         empty when the first try succeeded, else what was done / why it failed.
    """

    ok: bool
    points: np.ndarray
    center_px: np.ndarray | None
    fast_threshold: int
    grown_px: int
    spread: float
    depth_m: float | None = None
    reason: str = ""

    @property
    def n_features(self) -> int:
        return int(self.points.shape[0])


@dataclass
class TrackResult:
    """Outcome of one :meth:`RegionTracker.update`.

    points:           (N, 2) float32 tracked feature pixels (inliers) in this image.
    centroid:         (2,) float64 pixel of the region centre (the anchor carried by the
                      tracked motion, see the module docstring); None when lost.
    n_tracked:        N.
    lost:             fewer than ``min_features`` features remain.
    redetected:       new features were detected this frame.
    feature_centroid: (2,) float64 mean of ``points`` (the paper's centroid), None if N = 0.
    homography:       (3, 3) float64 previous-to-current image homography, None if unknown.
    """

    points: np.ndarray
    centroid: np.ndarray | None
    n_tracked: int
    lost: bool
    redetected: bool
    feature_centroid: np.ndarray | None = None
    homography: np.ndarray | None = None


class _Detection(NamedTuple):
    """One detection try of :meth:`RegionTracker.lock_on`."""

    points: np.ndarray  # (N, 2) float32 pixels
    spread: float  # fraction of the region's grid cells holding a feature
    fast_threshold: int
    grown_px: int  # dilation of the mask (0 = not grown)
    mask_u8: np.ndarray  # (H, W) uint8 mask the outline is taken from (255 inside)


# ---------------------------------------------------------------------------
# tracker


class RegionTracker:
    """Detect ORB features in a region and track them with KLT + homography RANSAC.

    Typical use::

        tracker = RegionTracker()
        mask = project_region(cells_world, T_world_cam, intr)
        lock = tracker.lock_on(gray, mask, depth_m)
        while ...:
            res = tracker.update(gray)              # res.centroid: pixels, or None when lost
            if res.lost:
                tracker.reacquire(gray, project_region(cells_world, T_world_cam_now, intr))

    params: :class:`TrackerParams` (defaults when None).
    """

    def __init__(self, params: TrackerParams | None = None):
        self.params = params if params is not None else TrackerParams()
        self._detector = GridOrbDetector(self.params)
        self._prev: np.ndarray | None = None
        self._points = np.zeros((0, 2), np.float32)
        self._anchor: np.ndarray | None = None
        self._polys: list[np.ndarray] = []
        self._n_lock = 0
        self._fast_threshold = self.params.fast_thresholds[0]
        self._since_detect = 0

    # -- state -----------------------------------------------------------------

    @property
    def locked(self) -> bool:
        """True when there are features to track (after a successful lock and until all are gone)."""
        return self._prev is not None and self._points.shape[0] > 0

    @property
    def points(self) -> np.ndarray:
        """(N, 2) float32 current feature pixels (a copy)."""
        return self._points.copy()

    @property
    def center_px(self) -> np.ndarray | None:
        """(2,) float64 current estimate of the region centre in the last image, or None."""
        return None if self._anchor is None else self._anchor.copy()

    def region_mask(self, shape: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) bool mask of the region's outline carried to the last image (the lock mask, grown if it was)."""
        if shape is None:
            if self._prev is None:
                raise ValueError("no image yet: pass shape")
            shape = self._prev.shape
        return fill_polygons(self._polys, tuple(shape)) > 0

    def reset(self) -> None:
        """Forget everything (the next call must be :meth:`lock_on`)."""
        self.__init__(self.params)

    # -- lock ----------------------------------------------------------------

    def lock_on(
        self, gray: np.ndarray, region_mask: np.ndarray, depth_m: np.ndarray | None = None, center_px=None
    ) -> LockResult:
        """Detect features in the region and start tracking it.

        gray:        (H, W) uint8 image.
        region_mask: (H, W) bool, the region's pixels (:func:`~evland3d.execution.region_image.project_region`).
        depth_m:     (H, W) float depth registered to ``gray`` (metres, 0 = none), or None;
                     gives ``LockResult.depth_m`` (:func:`region_depth`).
        center_px:   (2,) pixel of the region centre to follow (e.g. the projection of
                     the committed site's ``center_world``); default the mask's centroid.
        Low texture: the FAST thresholds of ``params.fast_thresholds`` are tried in
        turn, then the mask is dilated by ``params.grow_fractions`` of the region's
        equivalent radius (at the lowest threshold), until ``lock_min_features``
        features spread over ``min_spread`` of the grid cells. Each fallback is
        logged at INFO. ``ok`` is False (and the tracker is not locked) when fewer
        than ``min_features`` are found in the end; ``reason`` says why.
        """
        g = check_gray(gray)
        rm = np.asarray(region_mask, dtype=bool)
        if rm.shape != g.shape:
            raise ValueError(f"region_mask {rm.shape} and gray {g.shape} differ in shape")
        p = self.params
        self._prev, self._points, self._polys, self._anchor = None, np.zeros((0, 2), np.float32), [], None
        self._n_lock = 0
        area = int(rm.sum())
        depth = region_depth(depth_m, rm) if depth_m is not None else None
        if area == 0:
            logger.info("lock_on: the region mask is empty (region not in view)")
            return LockResult(
                False,
                np.zeros((0, 2), np.float32),
                None,
                p.fast_thresholds[0],
                0,
                0.0,
                depth,
                "region mask is empty (region not in the image)",
            )
        if center_px is None:
            m = cv2.moments(rm.astype(np.uint8), binaryImage=True)
            center = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        else:
            center = np.asarray(center_px, dtype=np.float64).reshape(2)
        outline_mask = rm.astype(np.uint8) * 255
        steps: list[str] = []
        best, enough = self._detect_lowering_threshold(g, outline_mask, steps)
        if not enough:
            best = self._detect_growing_mask(g, outline_mask, area, best, steps)
        pts, spread, th, grow, used_mask = best
        reason = "; ".join(steps)
        if pts.shape[0] < p.min_features:
            reason = (
                f"low texture: only {pts.shape[0]} features (< min_features {p.min_features}) "
                f"after lowering the FAST threshold to {p.fast_thresholds[-1]} and growing the mask; " + reason
            )
            logger.info("lock_on failed: %s", reason)
            return LockResult(False, pts, center, th, grow, spread, depth, reason)
        if steps:
            logger.info(
                "lock_on: %d features (spread %.2f) at FAST threshold %d, mask grown by %d px",
                pts.shape[0],
                spread,
                th,
                grow,
            )
        self._prev = g.copy()
        self._points = pts
        self._anchor = center
        self._polys = mask_polygons(used_mask)
        self._n_lock = pts.shape[0]
        self._fast_threshold = th
        self._since_detect = 0
        return LockResult(True, pts.copy(), center.copy(), th, grow, spread, depth, reason)

    def _enough(self, pts: np.ndarray, spread: float) -> bool:
        """Enough features for a lock at the first try: ``lock_min_features``, spread over ``min_spread``."""
        return pts.shape[0] >= self.params.lock_min_features and spread >= self.params.min_spread

    def _detect_lowering_threshold(
        self, g: np.ndarray, outline_mask: np.ndarray, steps: list[str]
    ) -> tuple[_Detection, bool]:
        """Detect in the region mask (inset by ``inset_px``) at each FAST threshold in turn until enough.

        Returns the best try (most features, the later threshold on a tie) and whether a try had enough;
        appends what fell short to ``steps``.
        """
        p = self.params
        mask_u8 = outline_mask
        if p.inset_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * p.inset_px + 1, 2 * p.inset_px + 1))
            inset = cv2.erode(outline_mask, k)
            if inset.any():
                mask_u8 = inset
        best = _Detection(np.zeros((0, 2), np.float32), 0.0, p.fast_thresholds[0], 0, outline_mask)
        for k, th in enumerate(p.fast_thresholds):
            pts, spread = self._detector.detect(g, mask_u8, th, p.max_features)
            if pts.shape[0] >= best.points.shape[0]:
                best = _Detection(pts, spread, th, 0, outline_mask)
            if self._enough(pts, spread):
                return best, True
            steps.append(f"{pts.shape[0]} features (spread {spread:.2f}) at FAST threshold {th}")
            if k + 1 < len(p.fast_thresholds):
                logger.info(
                    "lock_on: low texture, %d features (spread %.2f) at FAST threshold %d; lowering to %d",
                    pts.shape[0],
                    spread,
                    th,
                    p.fast_thresholds[k + 1],
                )
        return best, False

    def _detect_growing_mask(
        self, g: np.ndarray, outline_mask: np.ndarray, area: int, best: _Detection, steps: list[str]
    ) -> _Detection:
        """At the lowest FAST threshold, dilate the mask by each of ``grow_fractions`` of the region's
        equivalent radius until enough features; returns the best try (``best`` if none has more)."""
        p = self.params
        th = p.fast_thresholds[-1]
        r_eq = math.sqrt(area / math.pi)
        # dilation by a disk of radius `grow`, via the distance transform (O(pixels) for any radius)
        dist = cv2.distanceTransform(255 - outline_mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        covered = area
        for frac in p.grow_fractions:
            grow = max(2, int(round(frac * r_eq)))
            grown = np.where(dist <= grow, 255, 0).astype(np.uint8)
            n_grown = cv2.countNonZero(grown)
            if n_grown <= covered:
                steps.append("the mask cannot grow (it covers the image)")
                logger.info("lock_on: low texture, and the region mask covers the image: cannot grow it")
                break
            covered = n_grown
            logger.info("lock_on: low texture, growing the region mask by %d px (FAST threshold %d)", grow, th)
            pts, spread = self._detector.detect(g, grown, th, p.max_features)
            if pts.shape[0] > best.points.shape[0]:
                best = _Detection(pts, spread, th, grow, grown)
            if self._enough(pts, spread):
                break
            steps.append(f"{pts.shape[0]} features after growing by {grow} px")
        return best

    def reacquire(
        self, gray: np.ndarray, region_mask: np.ndarray, depth_m: np.ndarray | None = None, center_px=None
    ) -> LockResult:
        """Re-lock on a freshly reprojected region mask (same arguments as :meth:`lock_on`).

        For when :meth:`update` reports ``lost`` (or drift is suspected): the
        supervisor reprojects the committed cells with the current pose
        (:func:`~evland3d.execution.region_image.project_region`) and hands the mask in; the features, the
        outline and the anchor restart from it.
        """
        return self.lock_on(gray, region_mask, depth_m, center_px)

    # -- tracking --------------------------------------------------------------

    def update(self, gray: np.ndarray) -> TrackResult:
        """Track the features into ``gray`` ((H, W) uint8, same size as the lock image).

        Returns a :class:`TrackResult`; ``lost`` when fewer than ``min_features``
        features remain after re-detection (the tracker keeps going with what is
        left; with none left it needs :meth:`reacquire`).
        """
        g = check_gray(gray)
        p = self.params
        empty = np.zeros((0, 2), np.float32)
        if self._prev is None:
            return TrackResult(empty, None, 0, True, False)
        if g.shape != self._prev.shape:
            raise ValueError(f"image size changed from {self._prev.shape} to {g.shape}")
        H, W = g.shape
        prev_pts = self._points
        if prev_pts.shape[0] == 0:
            self._prev = g.copy()
            return TrackResult(empty, None, 0, True, False)

        # 1. pyramidal KLT forward and backward, on a crop around the points
        x0 = max(0, int(np.floor(prev_pts[:, 0].min())) - p.klt_margin_px)
        y0 = max(0, int(np.floor(prev_pts[:, 1].min())) - p.klt_margin_px)
        x1 = min(W, int(np.ceil(prev_pts[:, 0].max())) + p.klt_margin_px + 1)
        y1 = min(H, int(np.ceil(prev_pts[:, 1].max())) + p.klt_margin_px + 1)
        off = np.array([x0, y0], np.float32)
        a = np.ascontiguousarray(self._prev[y0:y1, x0:x1])
        b = np.ascontiguousarray(g[y0:y1, x0:x1])
        p0 = np.ascontiguousarray(prev_pts - off)
        win = (p.klt_win_px, p.klt_win_px)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=win, maxLevel=p.klt_levels, criteria=crit)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=win, maxLevel=p.klt_levels, criteria=crit)
        fb = np.linalg.norm(p0r - p0, axis=1)
        cur = p1 + off
        good = (
            (st1.ravel() == 1)
            & (st2.ravel() == 1)
            & (fb < p.fb_max_px)
            & np.all(np.isfinite(cur), axis=1)
            & (cur[:, 0] >= 0)
            & (cur[:, 0] <= W - 1)
            & (cur[:, 1] >= 0)
            & (cur[:, 1] <= H - 1)
        )
        src, dst = prev_pts[good], cur[good]

        # 2. geometric verification: one homography for the (planar) region
        Hm, inl = self._fit_motion(src, dst)
        if Hm is None:
            # no motion model: nothing can be carried forward; the region is lost
            self._prev = g.copy()
            self._points = empty
            logger.info("tracker: no motion model (%d tracks survived): lost", int(src.shape[0]))
            return TrackResult(empty, None, 0, True, False)
        dst = dst[inl]
        self._anchor = cv2.perspectiveTransform(self._anchor.reshape(1, 1, 2), Hm).reshape(2)
        self._polys = [
            cv2.perspectiveTransform(q.reshape(-1, 1, 2).astype(np.float64), Hm).reshape(-1, 2).astype(np.float32)
            for q in self._polys
        ]
        dst = dst[self._inside_outline(dst, p.ransac_px)]

        # 3. re-detect inside the carried outline when too few remain
        dst, redetected = self._redetect(g, dst)
        self._prev = g.copy()
        self._points = np.ascontiguousarray(dst, dtype=np.float32)
        n = int(dst.shape[0])
        lost = n < p.min_features
        fc = dst.mean(axis=0).astype(np.float64) if n else None
        return TrackResult(self._points.copy(), None if lost else self._anchor.copy(), n, lost, redetected, fc, Hm)

    def _redetect(self, g: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, bool]:
        """Add features detected inside the carried outline when fewer than wanted remain (step 3 of
        :meth:`update`); lowers the FAST threshold when that falls short. Returns (points, redetected)."""
        p = self.params
        redetected = False
        self._since_detect += 1
        n = dst.shape[0]
        want = max(2 * p.min_features, int(p.redetect_fraction * self._n_lock))
        if n < want and (self._since_detect >= p.redetect_interval or n < 2 * p.min_features):
            self._since_detect = 0
            region = fill_polygons(self._polys, g.shape)
            if region.any():
                new, _ = self._detector.detect(g, region, self._fast_threshold, p.max_features - n, existing=dst)
                if new.shape[0]:
                    redetected = True
                    logger.debug("tracker: re-detected %d features (%d tracked)", new.shape[0], n)
                    dst = np.vstack([dst, new]).astype(np.float32)
                if n + new.shape[0] < want:
                    # the texture looks different now (closer, other lighting): lower the
                    # FAST threshold for the next re-detections
                    lower = [t for t in p.fast_thresholds if t < self._fast_threshold]
                    if lower:
                        logger.info(
                            "tracker: re-detection found %d features (%d wanted); FAST threshold %d -> %d",
                            new.shape[0],
                            want - n,
                            self._fast_threshold,
                            lower[0],
                        )
                        self._fast_threshold = lower[0]
        return dst, redetected

    def _fit_motion(self, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """Previous -> current (3, 3) homography and inlier mask; partial affine / translation fallbacks."""
        n = src.shape[0]
        p = self.params
        if n >= 12 and self._well_spread(src):
            Hm, inl = cv2.findHomography(src, dst, cv2.RANSAC, p.ransac_px, maxIters=500, confidence=0.995)
            if Hm is not None and self._plausible(Hm, src):
                inl = inl.ravel().astype(bool)
                if inl.sum() >= 4:
                    return Hm, inl
        if n >= 3:
            A, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=p.ransac_px)
            if A is not None and np.all(np.isfinite(A)):
                Hm = np.vstack([A, [0.0, 0.0, 1.0]])
                if self._plausible(Hm, src):
                    return Hm, inl.ravel().astype(bool)
        if n >= 1:
            d = np.median(dst - src, axis=0)
            res = np.linalg.norm(dst - src - d, axis=1)
            Hm = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]], [0.0, 0.0, 1.0]])
            return Hm, res <= p.ransac_px
        return None, np.zeros(0, bool)

    def _well_spread(self, pts: np.ndarray) -> bool:
        """Points spread enough (minor-axis std) for an 8-dof homography to be well conditioned."""
        H, W = self._prev.shape
        ev = np.linalg.eigvalsh(np.cov(pts.T.astype(np.float64)))
        return bool(math.sqrt(max(ev[0], 0.0)) >= self.params.homography_min_spread * math.hypot(H, W))

    @staticmethod
    def _plausible(Hm: np.ndarray, src: np.ndarray) -> bool:
        """A frame-to-frame homography: finite, orientation kept, scale within [0.5, 2], no fold over the points."""
        if not np.all(np.isfinite(Hm)) or abs(Hm[2, 2]) < 1e-12:
            return False
        Hn = Hm / Hm[2, 2]
        det = float(np.linalg.det(Hn[:2, :2]))
        if not 0.25 <= det <= 4.0:
            return False
        lo, hi = src.min(axis=0), src.max(axis=0)
        corners = np.array([[lo[0], lo[1], 1], [hi[0], lo[1], 1], [hi[0], hi[1], 1], [lo[0], hi[1], 1]])
        w = corners @ Hn[2]
        return bool(np.all(w > 0.5) and np.all(w < 2.0))

    def _inside_outline(self, pts: np.ndarray, tol_px: float) -> np.ndarray:
        """(N,) bool: points inside (or within ``tol_px`` of) the carried outline."""
        polys = [q.reshape(-1, 1, 2).astype(np.float32) for q in self._polys if q.shape[0] >= 3]
        if not polys or pts.shape[0] == 0:
            return np.ones(pts.shape[0], bool)
        keep = np.zeros(pts.shape[0], bool)
        for c in polys:
            for i in np.nonzero(~keep)[0]:
                if cv2.pointPolygonTest(c, (float(pts[i, 0]), float(pts[i, 1])), True) >= -tol_px:
                    keep[i] = True
        return keep
