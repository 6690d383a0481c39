"""Plausibility of geometry before it touches any state: poses and point magnitudes.

One definition used by the pipeline (a frame's pose and points, the cached static pose)
and by the readers (poses in groundtruth.txt / poses.txt).
"""

from __future__ import annotations

import numpy as np

#: no coordinate a multirotor's depth camera can produce is this far from the world origin (metres);
#: it also keeps every grid index far inside int32 (2e4 m / 0.01 m per cell = 2e6)
MAX_COORD_M = 1.0e4
#: |R^T R - I| and |det R - 1| allowed for a rotation read from a file (float32 round-trips pass)
ORTHONORMAL_TOL = 1e-3


def pose_problem(T) -> str | None:
    """Why ``T`` (4, 4) camera-to-world is not a usable rigid pose, or None when it is."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return "pose is not a 4x4 matrix of numbers"
    if T.shape != (4, 4):
        return f"pose has shape {T.shape}, expected (4, 4)"
    if not np.all(np.isfinite(T)):
        return "pose holds NaN or inf"
    t = T[:3, 3]
    if np.max(np.abs(t)) >= MAX_COORD_M:
        return f"pose translation {np.round(t, 3).tolist()} is beyond {MAX_COORD_M:g} m"
    R = T[:3, :3]
    if (
        np.max(np.abs(R)) > 1.0 + ORTHONORMAL_TOL
        or np.max(np.abs(R.T @ R - np.eye(3))) > ORTHONORMAL_TOL
        or abs(np.linalg.det(R) - 1.0) > ORTHONORMAL_TOL
    ):
        return "pose rotation is not orthonormal (not a rotation matrix)"
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        return f"pose last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    return None


def points_beyond(points: np.ndarray) -> int:
    """How many of the (N, 3) points have a coordinate at or beyond ``MAX_COORD_M``."""
    return int(np.count_nonzero(np.max(np.abs(points), axis=1) >= MAX_COORD_M)) if len(points) else 0
