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
    if np.max(np.abs(R)) > 1.0 + ORTHONORMAL_TOL or np.max(np.abs(R.T @ R - np.eye(3))) > ORTHONORMAL_TOL:
        return "pose rotation is not orthonormal (not a rotation matrix)"
    if abs(np.linalg.det(R) - 1.0) > ORTHONORMAL_TOL:  # orthonormal, so det is +-1: -1 mirrors the camera
        return "pose rotation is a reflection (determinant -1), not a rotation"
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        return f"pose last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    return None


def first_pose_problem(Ts) -> tuple[int, str] | None:
    """(index, ``pose_problem``) of the first implausible pose of ``Ts`` (N, 4, 4), or None.

    The same tests as ``pose_problem``, made for all poses at once (a trajectory of 2,000,000
    poses in a second); ``pose_problem`` words the one found.
    """
    T = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    if len(T) == 0:
        return None
    finite = np.all(np.isfinite(T), axis=(1, 2))
    with np.errstate(invalid="ignore", over="ignore"):
        R = T[:, :3, :3]
        RtR = np.einsum("nji,njk->nik", R, R)
        ok = (
            finite
            & (np.max(np.abs(T[:, :3, 3]), axis=1) < MAX_COORD_M)
            & (np.max(np.abs(R), axis=(1, 2)) <= 1.0 + ORTHONORMAL_TOL)
            & (np.max(np.abs(RtR - np.eye(3)), axis=(1, 2)) <= ORTHONORMAL_TOL)
            & (np.abs(np.linalg.det(np.where(finite[:, None, None], R, 0.0)) - 1.0) <= ORTHONORMAL_TOL)
            & np.all(np.isclose(T[:, 3], (0.0, 0.0, 0.0, 1.0)), axis=1)
        )
    for k in np.flatnonzero(~ok):
        problem = pose_problem(T[k])
        if problem is not None:
            return int(k), problem
    return None


def points_beyond(points: np.ndarray) -> int:
    """How many of the (N, 3) points have a coordinate at or beyond ``MAX_COORD_M``."""
    return int(np.count_nonzero(np.max(np.abs(points), axis=1) >= MAX_COORD_M)) if len(points) else 0


#: default bound on the speed a pose file may imply between two samples (``io.max_pose_speed_mps``): twice a
#: fast multirotor's cruise; a 4 m step in 0.1 s (40 m/s) is a glitch of the pose source, not a flight
DEFAULT_MAX_POSE_SPEED_MPS = 20.0
#: a step may exceed speed x time by this much (the pose source's noise over a very short interval)
POSE_JUMP_TOLERANCE_M = 0.1


def pose_step_limit_m(dt_s, max_speed_mps: float):
    """The longest plausible step of a pose source in ``dt_s`` seconds (scalar or array): the one bound
    of :func:`pose_jumps` (pose files) and of the pipeline's check of poses that come with the frames
    (``SitePipeline._check_pose_step``: a live camera, the link, a ROS bag's tf)."""
    return max_speed_mps * dt_s + POSE_JUMP_TOLERANCE_M


#: default bound on the rotation rate a pose source may imply between two samples (``io.max_pose_rate_dps``):
#: the most rotation rate ArduCopter's angle controller requests in the modes a landing flies (stabilize,
#: loiter, RTL, auto: ArduPilot ArduCopter/config.h ANGLE_RATE_MAX 18000 cdeg/s; its auto yaw slews at
#: AUTO_YAW_SLEW_RATE 60 deg/s). A 90 deg yaw or a 25 deg tilt for one 0.1 s sample and back (900, 250 deg/s)
#: is a glitch of the pose source
DEFAULT_MAX_POSE_RATE_DPS = 180.0
#: a step may exceed rate x time by this much (the pose source's orientation noise over a very short interval)
POSE_ROTATION_TOLERANCE_DEG = 2.0


def pose_turn_limit_deg(dt_s, max_rate_dps: float):
    """The largest plausible rotation (degrees) of a pose source in ``dt_s`` seconds (scalar or array): the
    rotation bound of :func:`pose_jumps` and of ``SitePipeline._check_pose_step``, as ``pose_step_limit_m``
    is the position's."""
    return max_rate_dps * dt_s + POSE_ROTATION_TOLERANCE_DEG


def rotation_angles_deg(Ra, Rb) -> np.ndarray:
    """The angle (degrees) of the rotation from each (..., 3, 3) ``Ra`` to ``Rb`` (broadcast): the
    geodesic distance, ``arccos((trace(Ra^T Rb) - 1) / 2)``; 0 to 180."""
    tr = np.einsum("...ij,...ij->...", np.asarray(Ra, dtype=np.float64), np.asarray(Rb, dtype=np.float64))
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


#: a live pose that stays off its trajectory this long (s) has been reset (an EKF origin or lane change, a
#: motion-capture re-zero), not glitched: ten frames at 10 Hz; a marker swap or an occlusion lasts less
POSE_RESET_S = 1.0


def pose_jumps(
    stamps,
    positions,
    max_speed_mps: float,
    rotations=None,
    max_rate_dps: float = DEFAULT_MAX_POSE_RATE_DPS,
) -> tuple[np.ndarray, int | None]:
    """Glitches of a pose trajectory: samples a step faster than ``max_speed_mps`` (or, with ``rotations``,
    turning faster than ``max_rate_dps``) leads off to and back from.

    ``stamps`` (N,) ascending seconds, ``positions`` (N, 3) metres, ``rotations`` (N, 3, 3) or None. A step
    from sample a to b is implausible when it moves more than ``max_speed_mps * (t_b - t_a) +
    POSE_JUMP_TOLERANCE_M`` or turns more than ``pose_turn_limit_deg(t_b - t_a, max_rate_dps)`` (one check
    of the pose: a rotation out and back, a marker swap that flips the body, is a glitch as a position's is).
    After an implausible step into sample k, the samples up to the first one that an implausible
    step leaves again *to* a position plausible from k - 1 are a glitch (a motion-capture marker
    swap, an occlusion): out and back. Returns (mask (N,) of the glitch samples, None), or
    (mask so far, k) when the jump into sample k never comes back: then the file holds two
    trajectories, not one with a glitch.
    """
    t = np.asarray(stamps, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    glitch = np.zeros(len(t), dtype=bool)
    if len(t) < 2:
        return glitch, None
    R = None if rotations is None else np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    # the samples k whose step from k - 1 is too fast, found for all steps at once
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    too_fast = steps > pose_step_limit_m(np.diff(t), max_speed_mps)
    if R is not None:
        too_fast |= rotation_angles_deg(R[:-1], R[1:]) > pose_turn_limit_deg(np.diff(t), max_rate_dps)
    fast_into = np.flatnonzero(too_fast) + 1
    i = 0
    while i < len(fast_into):
        k = int(fast_into[i])
        back = None
        # a sample j (itself reached by a too-fast step) plausible again from k - 1: searched in growing chunks
        lo, chunk = i + 1, 64
        while lo < len(fast_into) and back is None:
            cand = fast_into[lo : lo + chunk]
            dist = np.linalg.norm(p[cand] - p[k - 1], axis=1)
            home = dist <= pose_step_limit_m(t[cand] - t[k - 1], max_speed_mps)
            if R is not None:
                home &= rotation_angles_deg(R[cand], R[k - 1]) <= pose_turn_limit_deg(t[cand] - t[k - 1], max_rate_dps)
            if home.any():
                back = int(cand[int(np.argmax(home))])
            lo, chunk = lo + chunk, chunk * 2
        if back is None:
            return glitch, k
        glitch[k:back] = True
        i = int(np.searchsorted(fast_into, back + 1))
    return glitch, None
