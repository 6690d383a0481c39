"""Lock onto the committed landing region in the image and track it (DESIGN.md step 7).

Pipeline per frame (all coordinates are pixels of the image given, (u, v) =
(column, row), the pixel centre of column u is at u, as in
:mod:`evland3d.sim.depth_camera` and :func:`evland3d.geometry.camera.project`):

1. :func:`project_region` splats the committed region's world cells into the
   image: a boolean region mask.
2. :meth:`RegionTracker.lock_on` detects ORB keypoints (FAST corners with the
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

import cv2
import numpy as np

from evland3d.execution.params import TrackerParams
from evland3d.types import CameraIntrinsics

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


# ---------------------------------------------------------------------------
# region masks


def project_region(cells_world: np.ndarray, T_world_cam: np.ndarray, intrinsics: CameraIntrinsics,
                   shape: tuple[int, int] | None = None, cell_size_m: float | None = None) -> np.ndarray:
    """Mask of the image pixels covered by a region's grid cells.

    cells_world: (N, 3) cell centres, world frame (+z up), metres, z = surface height.
    T_world_cam: (4, 4) camera-to-world pose of the image.
    intrinsics:  the image's pinhole model (pixels).
    shape:       (H, W) of the mask; default (intrinsics.height, intrinsics.width).
    cell_size_m: side of a square cell; default the median nearest-neighbour
                 spacing of the cells (the grid resolution).
    Returns (H, W) bool. Each cell's square footprint (at its height) is
    projected and filled, so neighbouring cells tile without gaps; cells with
    a corner behind (or within 5 cm of) the camera are left out.
    """
    H, W = (intrinsics.height, intrinsics.width) if shape is None else (int(shape[0]), int(shape[1]))
    mask = np.zeros((H, W), dtype=np.uint8)
    cells = np.asarray(cells_world, dtype=np.float64).reshape(-1, 3)
    cells = cells[np.all(np.isfinite(cells), axis=1)]
    if cells.shape[0] == 0:
        return mask.astype(bool)
    if cell_size_m is None:
        cell_size_m = _cell_spacing(cells[:, :2])
    h = 0.5 * float(cell_size_m)
    offs = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    corners = (cells[:, None, :] + offs[None]).reshape(-1, 3)            # (4N, 3) world
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    pc = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2].reshape(-1, 4)
    keep = np.all(z > 0.05, axis=1)
    z = np.where(z > 0.05, z, 1.0).reshape(-1)
    uv = np.stack([intrinsics.fx * pc[:, 0] / z + intrinsics.cx, intrinsics.fy * pc[:, 1] / z + intrinsics.cy], 1)
    uv = uv.reshape(-1, 4, 2)[keep]
    # cull squares entirely outside the image, then fill the rest (sub-pixel: shift 4)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    vis = (hi[:, 0] >= -1) & (lo[:, 0] <= W) & (hi[:, 1] >= -1) & (lo[:, 1] <= H)
    shift = 4
    polys = np.round(np.clip(uv[vis], -1e5, 1e5) * (1 << shift)).astype(np.int32)
    for poly in polys:   # one call per cell: fillPoly of all at once would XOR overlaps
        cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _cell_spacing(xy: np.ndarray) -> float:
    """Median nearest-neighbour distance of (N, 2) points (metres); 0.1 for a single cell."""
    if xy.shape[0] < 2:
        return 0.1
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xy).query(xy, k=2)
    d = d[:, 1]
    d = d[d > 1e-9]
    return float(np.median(d)) if d.size else 0.1


def region_depth(depth_m: np.ndarray | None, region_mask: np.ndarray, stride: int = 1) -> float | None:
    """Median valid depth (metres, > 0 and finite) of ``depth_m`` (H, W) over ``region_mask`` (H, W) bool.

    stride: use every ``stride``-th pixel in u and v (2 is 4x cheaper and, for a
    region of thousands of pixels, as good).

    This is Z of the interaction matrix (the paper averages depth over the
    region; the median ignores dropouts and flying pixels). None when there
    is no depth or no valid pixel in the region. The depth image must be
    registered to the tracked image (same pixel grid).
    """
    if depth_m is None:
        return None
    d = np.asarray(depth_m)
    if d.shape != region_mask.shape:
        raise ValueError(f"depth {d.shape} and mask {region_mask.shape} differ in shape")
    st = max(1, int(stride))
    z = d[::st, ::st][np.asarray(region_mask, dtype=bool)[::st, ::st]]
    z = z[np.isfinite(z) & (z > 0)]
    if z.size == 0:
        return None
    k = z.size // 2
    part = np.partition(z, k)               # one partition: several times faster than np.median here
    if z.size % 2:
        return float(part[k])
    return 0.5 * (float(part[:k].max()) + float(part[k]))


def _mask_polygons(mask_u8: np.ndarray) -> list[np.ndarray]:
    """Outer outlines of a uint8 mask's connected parts: list of (K, 2) float32 pixels."""
    contours, _ = cv2.findContours(mask_u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in contours:
        if c.shape[0] >= 3:
            c = cv2.approxPolyDP(c, 1.0, True)
        polys.append(c.reshape(-1, 2).astype(np.float32))
    return polys


def _fill_polygons(polys: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 mask (255 inside) of outlines (K, 2) float pixels."""
    mask = np.zeros(shape, dtype=np.uint8)
    shift = 4
    for p in polys:
        q = np.round(np.clip(p, -1e5, 1e5) * (1 << shift)).astype(np.int32)
        if q.shape[0] >= 3:
            cv2.fillPoly(mask, [q], 255, lineType=cv2.LINE_8, shift=shift)
        # the outline itself counts (pixels on the boundary, thin parts)
        cv2.polylines(mask, [q], True, 255, 1, lineType=cv2.LINE_8, shift=shift)
    return mask


def _check_gray(gray: np.ndarray) -> np.ndarray:
    g = np.asarray(gray)
    if g.ndim != 2 or g.dtype != np.uint8:
        raise ValueError(f"gray must be an (H, W) uint8 image, got {g.shape} {g.dtype}")
    return np.ascontiguousarray(g)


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
        self._orb: dict[int, cv2.ORB] = {}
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
        return _fill_polygons(self._polys, tuple(shape)) > 0

    def reset(self) -> None:
        """Forget everything (the next call must be :meth:`lock_on`)."""
        self.__init__(self.params)

    # -- detection ---------------------------------------------------------------

    def _orb_for(self, threshold: int) -> cv2.ORB:
        orb = self._orb.get(threshold)
        if orb is None:
            p = self.params
            orb = cv2.ORB_create(nfeatures=p.orb_nfeatures, scaleFactor=p.orb_scale,
                                 nlevels=p.orb_levels, edgeThreshold=p.orb_edge_px, patchSize=p.orb_edge_px,
                                 fastThreshold=int(threshold), scoreType=cv2.ORB_HARRIS_SCORE)
            self._orb[threshold] = orb
        return orb

    def _detect(self, gray: np.ndarray, mask_u8: np.ndarray, threshold: int, n_wanted: int,
                existing: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Up to ``n_wanted`` grid-bucketed ORB keypoints inside ``mask_u8`` (255 = allowed).

        Returns ((M, 2) float32 pixels, spread = fraction of the mask's grid
        cells holding a keypoint, counting ``existing`` points too).
        """
        p = self.params
        H, W = gray.shape
        bx, by, bw, bh = cv2.boundingRect(mask_u8)      # of the non-zero pixels
        if bw == 0 or bh == 0 or n_wanted <= 0:
            return np.zeros((0, 2), np.float32), 0.0
        x0, x1, y0, y1 = bx, bx + bw, by, by + bh
        # a large region is detected on a reduced image (at most detect_max_px across):
        # bounded cost, and corners at the region's scale (close to the ground the
        # texture is coarse in pixels)
        f = float(max(1, math.ceil(max(bw, bh) / float(p.detect_max_px))))   # integer: fast INTER_AREA
        min_dist = p.min_distance_px * f
        m = mask_u8
        if existing is not None and existing.shape[0]:
            m = m.copy()
            r = max(1, int(round(min_dist)))
            for (u, v) in existing:
                if 0 <= u < W and 0 <= v < H:
                    cv2.circle(m, (int(round(u)), int(round(v))), r, 0, -1)
        # detect on a crop around the mask (ORB's pyramid costs per pixel); keep
        # a border so that ORB's edge exclusion only bites at the real image edge
        b = int(math.ceil((p.orb_edge_px + 2) * f))
        cx0, cy0, cx1, cy1 = max(0, x0 - b), max(0, y0 - b), min(W, x1 + b), min(H, y1 + b)
        if f > 1.0:   # crop sides a multiple of f: INTER_AREA's exact-ratio path is several times faster
            fi = int(f)
            cx1 = cx0 + max(fi, (cx1 - cx0) // fi * fi)
            cy1 = cy0 + max(fi, (cy1 - cy0) // fi * fi)
            if cx1 > W:
                cx0, cx1 = max(0, cx0 - (cx1 - W)), W
            if cy1 > H:
                cy0, cy1 = max(0, cy0 - (cy1 - H)), H
        crop, mcrop = gray[cy0:cy1, cx0:cx1], m[cy0:cy1, cx0:cx1]
        if f > 1.0:
            size = ((cx1 - cx0) // fi, (cy1 - cy0) // fi)
            crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
            mcrop = cv2.resize(mcrop, size, interpolation=cv2.INTER_NEAREST)
        kps = self._orb_for(threshold).detect(crop, mcrop)
        if not kps:
            return np.zeros((0, 2), np.float32), self._spread(np.zeros((0, 2)), mask_u8, existing, (x0, y0, x1, y1))
        pts = np.array([k.pt for k in kps], dtype=np.float64)
        # reduced pixel i covers [i f, (i + 1) f) of the crop: its centre is at (i + 0.5) f - 0.5
        pts = (pts + 0.5) * f - 0.5 + (cx0, cy0)
        if f > 1.0:   # the nearest-neighbour mask may leak a pixel: keep only points on the mask
            ui = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, W - 1)
            vi = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, H - 1)
            on = m[vi, ui] > 0
            kps = [k for k, o in zip(kps, on) if o]
            pts = pts[on]
            if not kps:
                return np.zeros((0, 2), np.float32), self._spread(np.zeros((0, 2)), mask_u8, existing,
                                                                  (x0, y0, x1, y1))
        resp = np.array([k.response for k in kps], dtype=np.float64)
        # strongest first; one keypoint per min-distance bin (ORB's levels repeat corners)
        order = np.argsort(-resp, kind="stable")
        pts, resp = pts[order], resp[order]
        keys = np.floor(pts / max(min_dist, 1.0)).astype(np.int64)
        _, first = np.unique(keys[:, 0] * 1_000_003 + keys[:, 1], return_index=True)
        first.sort()
        pts, resp = pts[first], resp[first]
        # grid buckets over the mask's bounding box: the best `quota` of each cell, then
        # the strongest of the rest until n_wanted
        gr, gc = p.grid_cells
        cell = self._cell_index(pts, (x0, y0, x1, y1))
        quota = max(1, math.ceil(n_wanted / (gr * gc)))
        by_cell = np.argsort(cell, kind="stable")          # keeps the response order within a cell
        cs = cell[by_cell]
        rank = np.empty(pts.shape[0], dtype=np.int64)
        rank[by_cell] = np.arange(cs.size) - np.searchsorted(cs, cs, side="left")
        first_pass = np.nonzero(rank < quota)[0]
        rest = np.nonzero(rank >= quota)[0]
        chosen = np.concatenate([first_pass[:n_wanted], rest[: max(0, n_wanted - first_pass.size)]])
        out = pts[np.sort(chosen)].astype(np.float32)
        return out, self._spread(out, mask_u8, existing, (x0, y0, x1, y1))

    def _cell_index(self, pts: np.ndarray, box) -> np.ndarray:
        gr, gc = self.params.grid_cells
        x0, y0, x1, y1 = box
        ci = np.clip(((pts[:, 0] - x0) * gc / max(x1 - x0, 1)).astype(np.int64), 0, gc - 1)
        ri = np.clip(((pts[:, 1] - y0) * gr / max(y1 - y0, 1)).astype(np.int64), 0, gr - 1)
        return ri * gc + ci

    def _spread(self, pts: np.ndarray, mask_u8: np.ndarray, existing, box) -> float:
        """Fraction of grid cells that overlap the mask (>= 10 % of the cell) holding a point."""
        gr, gc = self.params.grid_cells
        x0, y0, x1, y1 = box
        sub = mask_u8[y0:y1:2, x0:x1:2]                   # every 2nd pixel is plenty for a 10 % test
        h, w = sub.shape
        re, ce = (np.arange(gr) * h) // gr, (np.arange(gc) * w) // gc
        sums = np.add.reduceat(np.add.reduceat(sub, re, axis=0, dtype=np.int64), ce, axis=1) / 255.0
        n_px = np.diff(np.append(re, h))[:, None] * np.diff(np.append(ce, w))[None, :]
        live = (sums >= 0.1 * np.maximum(n_px, 1)).ravel()    # cells overlapping the mask
        allp = pts if existing is None or not len(existing) else np.vstack([pts, existing])
        if not live.any():
            return 0.0
        occ = np.zeros(gr * gc, bool)
        if len(allp):
            inside = (allp[:, 0] >= x0) & (allp[:, 0] < x1) & (allp[:, 1] >= y0) & (allp[:, 1] < y1)
            occ[self._cell_index(np.asarray(allp, np.float64)[inside], box)] = True
        return float((occ & live).sum() / live.sum())

    # -- lock ----------------------------------------------------------------

    def lock_on(self, gray: np.ndarray, region_mask: np.ndarray, depth_m: np.ndarray | None = None,
                center_px=None) -> LockResult:
        """Detect features in the region and start tracking it.

        gray:        (H, W) uint8 image.
        region_mask: (H, W) bool, the region's pixels (:func:`project_region`).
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
        g = _check_gray(gray)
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
            return LockResult(False, np.zeros((0, 2), np.float32), None, p.fast_thresholds[0], 0, 0.0, depth,
                              "region mask is empty (region not in the image)")
        if center_px is None:
            m = cv2.moments(rm.astype(np.uint8), binaryImage=True)
            center = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        else:
            center = np.asarray(center_px, dtype=np.float64).reshape(2)
        outline_mask = rm.astype(np.uint8) * 255
        mask_u8 = outline_mask
        if p.inset_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * p.inset_px + 1, 2 * p.inset_px + 1))
            inset = cv2.erode(outline_mask, k)
            if inset.any():
                mask_u8 = inset

        def enough(pts, spread):
            return pts.shape[0] >= p.lock_min_features and spread >= p.min_spread

        steps = []
        best = (np.zeros((0, 2), np.float32), 0.0, p.fast_thresholds[0], 0, outline_mask)
        for k, th in enumerate(p.fast_thresholds):
            pts, spread = self._detect(g, mask_u8, th, p.max_features)
            if pts.shape[0] >= best[0].shape[0]:
                best = (pts, spread, th, 0, outline_mask)
            if enough(pts, spread):
                break
            steps.append(f"{pts.shape[0]} features (spread {spread:.2f}) at FAST threshold {th}")
            if k + 1 < len(p.fast_thresholds):
                logger.info("lock_on: low texture, %d features (spread %.2f) at FAST threshold %d; lowering to %d",
                            pts.shape[0], spread, th, p.fast_thresholds[k + 1])
        else:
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
                pts, spread = self._detect(g, grown, th, p.max_features)
                if pts.shape[0] > best[0].shape[0]:
                    best = (pts, spread, th, grow, grown)
                if enough(pts, spread):
                    break
                steps.append(f"{pts.shape[0]} features after growing by {grow} px")
        pts, spread, th, grow, used_mask = best
        reason = "; ".join(steps)
        if pts.shape[0] < p.min_features:
            reason = (f"low texture: only {pts.shape[0]} features (< min_features {p.min_features}) "
                      f"after lowering the FAST threshold to {p.fast_thresholds[-1]} and growing the mask; "
                      + reason)
            logger.info("lock_on failed: %s", reason)
            return LockResult(False, pts, center, th, grow, spread, depth, reason)
        if steps:
            logger.info("lock_on: %d features (spread %.2f) at FAST threshold %d, mask grown by %d px",
                        pts.shape[0], spread, th, grow)
        self._prev = g.copy()
        self._points = pts
        self._anchor = center
        self._polys = _mask_polygons(used_mask)
        self._n_lock = pts.shape[0]
        self._fast_threshold = th
        self._since_detect = 0
        return LockResult(True, pts.copy(), center.copy(), th, grow, spread, depth, reason)

    def reacquire(self, gray: np.ndarray, region_mask: np.ndarray, depth_m: np.ndarray | None = None,
                  center_px=None) -> LockResult:
        """Re-lock on a freshly reprojected region mask (same arguments as :meth:`lock_on`).

        For when :meth:`update` reports ``lost`` (or drift is suspected): the
        supervisor reprojects the committed cells with the current pose
        (:func:`project_region`) and hands the mask in; the features, the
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
        g = _check_gray(gray)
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
        good = ((st1.ravel() == 1) & (st2.ravel() == 1) & (fb < p.fb_max_px) & np.all(np.isfinite(cur), axis=1)
                & (cur[:, 0] >= 0) & (cur[:, 0] <= W - 1) & (cur[:, 1] >= 0) & (cur[:, 1] <= H - 1))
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
        self._polys = [cv2.perspectiveTransform(q.reshape(-1, 1, 2).astype(np.float64), Hm).reshape(-1, 2)
                       .astype(np.float32) for q in self._polys]
        dst = dst[self._inside_outline(dst, p.ransac_px)]

        # 3. re-detect inside the carried outline when too few remain
        redetected = False
        self._since_detect += 1
        n = dst.shape[0]
        want = max(2 * p.min_features, int(p.redetect_fraction * self._n_lock))
        if n < want and (self._since_detect >= p.redetect_interval or n < 2 * p.min_features):
            self._since_detect = 0
            region = _fill_polygons(self._polys, (H, W))
            if region.any():
                new, _ = self._detect(g, region, self._fast_threshold, p.max_features - n, existing=dst)
                if new.shape[0]:
                    redetected = True
                    logger.debug("tracker: re-detected %d features (%d tracked)", new.shape[0], n)
                    dst = np.vstack([dst, new]).astype(np.float32)
                if n + new.shape[0] < want:
                    # the texture looks different now (closer, other lighting): lower the
                    # FAST threshold for the next re-detections
                    lower = [t for t in p.fast_thresholds if t < self._fast_threshold]
                    if lower:
                        logger.info("tracker: re-detection found %d features (%d wanted); FAST threshold %d -> %d",
                                    new.shape[0], want - n, self._fast_threshold, lower[0])
                        self._fast_threshold = lower[0]
        self._prev = g.copy()
        self._points = np.ascontiguousarray(dst, dtype=np.float32)
        n = int(dst.shape[0])
        lost = n < p.min_features
        fc = dst.mean(axis=0).astype(np.float64) if n else None
        return TrackResult(self._points.copy(), None if lost else self._anchor.copy(), n, lost, redetected, fc, Hm)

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
