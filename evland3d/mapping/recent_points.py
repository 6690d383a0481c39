"""The world points of the last few frames, for the commit cross-check.

Search-phase state like the belief grid: a ring of the last ``n_frames``
frames' world-frame clouds. It holds references to the arrays the pipeline
already made for the frame (no copy, so adding a frame costs nothing), so its
memory is bounded by ``n_frames`` clouds: at 848x480 with ``cloud.pixel_stride``
2 that is about 100,000 points, 2.4 MB per frame. Only
:meth:`within` does work, and only when a site is about to be committed.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class RecentPoints:
    """Ring buffer of the last ``n_frames`` (N_i, 3) float64 world-frame clouds (metres)."""

    def __init__(self, n_frames: int):
        if n_frames < 1:
            raise ValueError(f"RecentPoints needs n_frames >= 1, got {n_frames}")
        self._clouds: deque[np.ndarray] = deque(maxlen=int(n_frames))

    def __len__(self) -> int:
        return len(self._clouds)

    def add(self, points_world: np.ndarray) -> None:
        """Keep this frame's (N, 3) world points; the oldest frame drops out when full.

        The array is kept by reference: the caller must not modify it afterwards.
        """
        self._clouds.append(points_world)

    def clear(self) -> None:
        self._clouds.clear()

    def within(self, center_xy, radius_m: float) -> np.ndarray:
        """(M, 3) float64: the kept points whose horizontal distance to ``center_xy`` is <= ``radius_m``."""
        cx, cy = float(center_xy[0]), float(center_xy[1])
        r2 = float(radius_m) ** 2
        parts = []
        for pts in self._clouds:
            x = pts[:, 0]
            near = pts[np.flatnonzero((x >= cx - radius_m) & (x <= cx + radius_m))]  # a strip first
            dx = near[:, 0] - cx
            dy = near[:, 1] - cy
            parts.append(near[dx * dx + dy * dy <= r2])
        if not parts:
            return np.empty((0, 3))
        return np.concatenate(parts).astype(np.float64, copy=False)
