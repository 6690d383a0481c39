"""Grid-bucketed ORB corner detection inside a region mask (the tracker's feature detector)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from evland3d.execution.params import TrackerParams


class GridOrbDetector:
    """ORB keypoints (FAST corners, Harris score) in a mask, bucketed on a grid so they spread over it.

    params: the :class:`TrackerParams` (``orb_*``, ``grid_cells``, ``min_distance_px``, ``detect_max_px``).
    One ``cv2.ORB`` is kept per FAST threshold.
    """

    def __init__(self, params: TrackerParams):
        self.params = params
        self._orb: dict[int, cv2.ORB] = {}

    def orb_for(self, threshold: int) -> cv2.ORB:
        orb = self._orb.get(threshold)
        if orb is None:
            p = self.params
            orb = cv2.ORB_create(
                nfeatures=p.orb_nfeatures,
                scaleFactor=p.orb_scale,
                nlevels=p.orb_levels,
                edgeThreshold=p.orb_edge_px,
                patchSize=p.orb_edge_px,
                fastThreshold=int(threshold),
                scoreType=cv2.ORB_HARRIS_SCORE,
            )
            self._orb[threshold] = orb
        return orb

    def detect(
        self, gray: np.ndarray, mask_u8: np.ndarray, threshold: int, n_wanted: int, existing: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """Up to ``n_wanted`` grid-bucketed ORB keypoints inside ``mask_u8`` (255 = allowed).

        Returns ((M, 2) float32 pixels, spread = fraction of the mask's grid
        cells holding a keypoint, counting ``existing`` points too).
        """
        p = self.params
        bx, by, bw, bh = cv2.boundingRect(mask_u8)  # of the non-zero pixels
        if bw == 0 or bh == 0 or n_wanted <= 0:
            return np.zeros((0, 2), np.float32), 0.0
        box = (bx, by, bx + bw, by + bh)
        # a large region is detected on a reduced image (at most detect_max_px across):
        # bounded cost, and corners at the region's scale (close to the ground the
        # texture is coarse in pixels)
        f = float(max(1, math.ceil(max(bw, bh) / float(p.detect_max_px))))  # integer: fast INTER_AREA
        min_dist = p.min_distance_px * f
        m = _without_existing(mask_u8, existing, min_dist, gray.shape)
        pts, resp = self._keypoints(gray, m, box, f, threshold)
        if pts.shape[0] == 0:
            return np.zeros((0, 2), np.float32), self.spread(np.zeros((0, 2)), mask_u8, existing, box)
        pts = _one_per_bin(pts, resp, min_dist)
        out = self._bucketed(pts, box, n_wanted)
        return out, self.spread(out, mask_u8, existing, box)

    def _keypoints(self, gray: np.ndarray, m: np.ndarray, box, f: float, threshold: int):
        """ORB keypoints of ``gray`` on the mask ``m`` near ``box`` (x0, y0, x1, y1), detected at
        1 / ``f`` scale: ((N, 2) float64 full-resolution pixels, (N,) responses)."""
        p = self.params
        H, W = gray.shape
        x0, y0, x1, y1 = box
        # detect on a crop around the mask (ORB's pyramid costs per pixel); keep
        # a border so that ORB's edge exclusion only bites at the real image edge
        b = int(math.ceil((p.orb_edge_px + 2) * f))
        cx0, cy0, cx1, cy1 = max(0, x0 - b), max(0, y0 - b), min(W, x1 + b), min(H, y1 + b)
        # a small region at the image's corner gives a small crop: at least 2 px must reach ORB's smallest
        # pyramid level (OpenCV's resize asserts on a level of 0 px)
        need = int(math.ceil(2 * p.orb_scale ** (p.orb_levels - 1) * f))
        if cx1 - cx0 < need:
            cx0 = max(0, min(cx0, W - need))
            cx1 = min(W, cx0 + need)
        if cy1 - cy0 < need:
            cy0 = max(0, min(cy0, H - need))
            cy1 = min(H, cy0 + need)
        if f > 1.0:  # crop sides a multiple of f: INTER_AREA's exact-ratio path is several times faster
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
        kps = self.orb_for(threshold).detect(crop, mcrop)
        if not kps:
            return np.zeros((0, 2)), np.zeros(0)
        pts = np.array([k.pt for k in kps], dtype=np.float64)
        # reduced pixel i covers [i f, (i + 1) f) of the crop: its centre is at (i + 0.5) f - 0.5
        pts = (pts + 0.5) * f - 0.5 + (cx0, cy0)
        if f > 1.0:  # the nearest-neighbour mask may leak a pixel: keep only points on the mask
            ui = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, W - 1)
            vi = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, H - 1)
            on = m[vi, ui] > 0
            kps = [k for k, o in zip(kps, on) if o]
            pts = pts[on]
        return pts, np.array([k.response for k in kps], dtype=np.float64)

    def _bucketed(self, pts: np.ndarray, box, n_wanted: int) -> np.ndarray:
        """(M, 2) float32: grid buckets over ``box``, the best ``quota`` of each cell, then the
        strongest of the rest until ``n_wanted`` (``pts`` strongest first), in that order."""
        gr, gc = self.params.grid_cells
        cell = self.cell_index(pts, box)
        quota = max(1, math.ceil(n_wanted / (gr * gc)))
        by_cell = np.argsort(cell, kind="stable")  # keeps the response order within a cell
        cs = cell[by_cell]
        rank = np.empty(pts.shape[0], dtype=np.int64)
        rank[by_cell] = np.arange(cs.size) - np.searchsorted(cs, cs, side="left")
        first_pass = np.nonzero(rank < quota)[0]
        rest = np.nonzero(rank >= quota)[0]
        chosen = np.concatenate([first_pass[:n_wanted], rest[: max(0, n_wanted - first_pass.size)]])
        return pts[np.sort(chosen)].astype(np.float32)

    def cell_index(self, pts: np.ndarray, box) -> np.ndarray:
        gr, gc = self.params.grid_cells
        x0, y0, x1, y1 = box
        ci = np.clip(((pts[:, 0] - x0) * gc / max(x1 - x0, 1)).astype(np.int64), 0, gc - 1)
        ri = np.clip(((pts[:, 1] - y0) * gr / max(y1 - y0, 1)).astype(np.int64), 0, gr - 1)
        return ri * gc + ci

    def spread(self, pts: np.ndarray, mask_u8: np.ndarray, existing, box) -> float:
        """Fraction of grid cells that overlap the mask (>= 10 % of the cell) holding a point."""
        gr, gc = self.params.grid_cells
        x0, y0, x1, y1 = box
        sub = mask_u8[y0:y1:2, x0:x1:2]  # every 2nd pixel is plenty for a 10 % test
        h, w = sub.shape
        re, ce = (np.arange(gr) * h) // gr, (np.arange(gc) * w) // gc
        sums = np.add.reduceat(np.add.reduceat(sub, re, axis=0, dtype=np.int64), ce, axis=1) / 255.0
        n_px = np.diff(np.append(re, h))[:, None] * np.diff(np.append(ce, w))[None, :]
        live = (sums >= 0.1 * np.maximum(n_px, 1)).ravel()  # cells overlapping the mask
        allp = pts if existing is None or not len(existing) else np.vstack([pts, existing])
        if not live.any():
            return 0.0
        occ = np.zeros(gr * gc, bool)
        if len(allp):
            inside = (allp[:, 0] >= x0) & (allp[:, 0] < x1) & (allp[:, 1] >= y0) & (allp[:, 1] < y1)
            occ[self.cell_index(np.asarray(allp, np.float64)[inside], box)] = True
        return float((occ & live).sum() / live.sum())


def _without_existing(mask_u8: np.ndarray, existing: np.ndarray | None, min_dist: float, shape) -> np.ndarray:
    """``mask_u8`` with a disk of radius ``min_dist`` cleared around each ``existing`` (K, 2) pixel inside ``shape``."""
    if existing is None or not existing.shape[0]:
        return mask_u8
    H, W = shape
    m = mask_u8.copy()
    r = max(1, int(round(min_dist)))
    for u, v in existing:
        if 0 <= u < W and 0 <= v < H:
            cv2.circle(m, (int(round(u)), int(round(v))), r, 0, -1)
    return m


def _one_per_bin(pts: np.ndarray, resp: np.ndarray, min_dist: float) -> np.ndarray:
    """The strongest point of each ``min_dist`` bin (ORB's levels repeat corners), strongest first."""
    order = np.argsort(-resp, kind="stable")
    pts = pts[order]
    keys = np.floor(pts / max(min_dist, 1.0)).astype(np.int64)
    _, first = np.unique(keys[:, 0] * 1_000_003 + keys[:, 1], return_index=True)
    first.sort()
    return pts[first]
