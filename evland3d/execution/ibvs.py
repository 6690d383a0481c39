"""Image-based visual servoing of the landing-region centroid (docs/design.md step 7, paper Sec. II-E).

Notation (paper Sec. II-E, Chaumette & Hutchinson 2006):

- feature ``s = (x, y)``: the region centroid in *normalised* image
  coordinates, ``x = (u - cx) / fx``, ``y = (v - cy) / fy`` (camera frame C:
  x right, y down, z forward = optical axis, docs/design.md);
- desired feature ``s* = (0, 0)``: the principal point, i.e. the optical axis
  through the site;
- error ``e = s - s*``;
- interaction matrix of a point at depth Z under camera translation
  ``v_c = (v_x, v_y, v_z)`` (rotation neglected, as in the paper)::

      s_dot = L(s, Z) v_c,     L = [[-1/Z,    0, x/Z],
                                    [   0, -1/Z, y/Z]]

- control law ``v_c = -lambda L^+ e`` (``L^+`` the Moore-Penrose
  pseudo-inverse), giving ``e_dot = -lambda e`` (exponential decrease of the
  error) when L is exact.

:class:`VisualServo` turns this into vehicle commands: camera -> body (FRD)
through the mount, a gated descent instead of the law's own z component, and
saturation to the paper's limits. Its ``step()`` is one control update (no
I/O, no clock); ``run()`` loops it against callables, as machinevision-
toolbox's visual servo classes do, and both append to ``history``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from evland3d.config import IbvsConfig
from evland3d.geometry.frames import DEFAULT_MOUNT
from evland3d.param_checks import MIN_POSITIVE, is_positive
from evland3d.types import CameraIntrinsics

#: ``VisualServo.history`` keeps the newest this many commands (a long flight must not grow memory)
HISTORY_MAX = 5000


def normalise(pixel, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(2,) normalised image coordinates ((u - cx) / fx, (v - cy) / fy) of pixel (u, v)."""
    u, v = np.asarray(pixel, dtype=np.float64).reshape(2)
    return np.array([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy])


def interaction_matrix(s_norm, Z: float) -> np.ndarray:
    """(2, 3) interaction matrix of a point feature for camera translation.

    L(s, Z) = [[-1/Z, 0, x/Z], [0, -1/Z, y/Z]]   (paper eq. for L; docs/design.md step 7)

    s_norm: (2,) normalised image coordinates (x, y) of the feature.
    Z:      depth of the feature along the optical axis, metres, > 0.
    Maps the camera-frame translational velocity (m/s) to s_dot (1/s).
    Raises ValueError for non-finite input or Z <= 0.
    """
    x, y = np.asarray(s_norm, dtype=np.float64).reshape(2)
    Z = float(Z)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(Z)) or Z <= 0.0:
        raise ValueError(f"interaction_matrix needs finite s and Z > 0, got s=({x}, {y}), Z={Z}")
    return np.array([[-1.0 / Z, 0.0, x / Z], [0.0, -1.0 / Z, y / Z]])


def ibvs_velocity(
    centroid_px, intrinsics: CameraIntrinsics, Z_m: float, gain: float, s_star_norm=(0.0, 0.0)
) -> np.ndarray:
    """Camera-frame translational velocity of the IBVS law, (3,) m/s.

    v_c = -lambda L(s, Z)^+ e,   e = s - s*   (paper Sec. II-E, control law)

    centroid_px: (2,) pixel (u, v) of the tracked centroid.
    intrinsics:  pinhole model of the tracked image.
    Z_m:         depth of the region (metres, > 0; the paper averages the
                 depth over the region, :func:`evland3d.execution.region_image.region_depth`).
    gain:        lambda > 0 (1/s).
    s_star_norm: (2,) desired feature, normalised; default the principal point.

    Evaluated in closed form (equal to ``-gain * np.linalg.pinv(L) @ e``, and
    finite for any finite input): with L = (1/Z) [-I | s],
    L^+ = Z [-I ; s^T] (I + s s^T)^-1 and (I + s s^T)^-1 = I - s s^T / (1 + |s|^2).
    For s* = 0 this is v_c = lambda Z / (1 + |s|^2) (x, y, -|s|^2): lateral
    towards the feature, and a *climb* (v_z < 0, backwards along the optical
    axis) growing with |e|^2 -- see :class:`VisualServo` for why that z
    component is not flown.
    Raises ValueError for non-finite input, Z_m <= 0 or gain <= 0; the result
    can only be non-finite (inf) when Z * |e| itself overflows.
    """
    s = normalise(centroid_px, intrinsics)
    s_star = np.asarray(s_star_norm, dtype=np.float64).reshape(2)
    Z = float(Z_m)
    lam = float(gain)
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(s_star)) and math.isfinite(Z) and math.isfinite(lam)):
        raise ValueError(f"ibvs_velocity needs finite input, got s={s}, s*={s_star}, Z={Z}, gain={lam}")
    if Z <= 0.0 or lam <= 0.0:
        raise ValueError(f"ibvs_velocity needs Z_m > 0 and gain > 0, got Z={Z}, gain={lam}")
    e = s - s_star
    # w = (I + s s^T)^-1 e = e - s (s.e) / (1 + |s|^2), written with the unit vector
    # u = s / |s| so that no intermediate overflows for huge (off-image) s
    n = math.hypot(s[0], s[1])
    if n > 0.0:
        u = s / n
        r = 1.0 / (1.0 + (1.0 / n) ** 2)  # |s|^2 / (1 + |s|^2)
        w = e - u * (float(u @ e) * r)
        sw = n * float(u @ w)  # s . w
    else:
        w, sw = e, 0.0
    with np.errstate(over="ignore"):  # absurd Z * |e| may give inf: saturate() refuses it
        pinv_e = Z * np.array([-w[0], -w[1], sw])  # L^+ e
        return -lam * pinv_e


def camera_to_body(v_cam, T_body_cam: np.ndarray = DEFAULT_MOUNT) -> np.ndarray:
    """Rotate a camera-frame (optical) vector into the body frame (FRD).

    v_cam:      (3,) camera frame (x right, y down, z forward/optical axis).
    T_body_cam: (4, 4) mount (camera -> body) or its (3, 3) rotation; default
                the contract's downward mount, image top towards the nose
                (x_C = +y_B, y_C = -x_B, z_C = +z_B): v_B = (-v_y, v_x, v_z).
    Returns (3,) float64 body frame (forward, right, down). Translation of the
    mount is irrelevant for velocities of a rigid body without rotation.
    """
    T = np.asarray(T_body_cam, dtype=np.float64)
    R = T[:3, :3] if T.shape == (4, 4) else T
    if R.shape != (3, 3):
        raise ValueError(f"T_body_cam must be (4, 4) or (3, 3), got {T.shape}")
    return R @ np.asarray(v_cam, dtype=np.float64).reshape(3)


def saturate(v_body, v_xy_max: float, v_z_max: float) -> tuple[np.ndarray, bool]:
    """Clamp a body-frame (FRD) velocity to the limits, refusing non-finite values.

    v_body:   (3,) m/s, (forward, right, down).
    v_xy_max: limit of the lateral speed |(v_x, v_y)| (m/s); the lateral vector is
              scaled down, keeping its direction.
    v_z_max:  limit of |v_z| (m/s), clipped.
    Returns ``(v, ok)``: ``v`` (3,) float64 within the limits; ``ok`` False (and
    ``v`` zeros: hold position) when the input or a limit is NaN/inf, so that
    nothing non-finite ever reaches the flight controller.
    """
    v = np.asarray(v_body, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(v)) and math.isfinite(v_xy_max) and math.isfinite(v_z_max)):
        return np.zeros(3), False
    vxy_max, vz_max = max(float(v_xy_max), 0.0), max(float(v_z_max), 0.0)
    out = v.copy()
    n = math.hypot(v[0], v[1])
    if n > vxy_max:
        # unit vector first: vxy_max / n can be subnormal and lose precision (found by
        # tests/test_properties.py); then make sure rounding never lands above the limit
        out[:2] = (v[:2] / n) * vxy_max
        m = math.hypot(out[0], out[1])
        if m > vxy_max:
            out[:2] *= (vxy_max / m) * (1.0 - 4 * np.finfo(float).eps)
    out[2] = min(max(v[2], -vz_max), vz_max)
    return out, True


@dataclass
class ServoCommand:
    """One visual-servo update.

    v_body_frd: (3,) float64 m/s body frame (forward, right, down), saturated, always finite.
    e_norm:     (2,) normalised image error s - s* (NaN when the input was invalid).
    aligned:    |e| < align_tol.
    descend:    a descent was commanded (v_z > 0).
    valid:      the input was usable (finite centroid, Z > 0); False -> v_body_frd is zeros.
    saturated:  a limit was active.
    v_cam:      (3,) camera-frame velocity before saturation (lateral law + gated descent).
    """

    v_body_frd: np.ndarray
    e_norm: np.ndarray
    aligned: bool
    descend: bool
    valid: bool = True
    saturated: bool = False
    v_cam: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def error(self) -> float:
        """|e| (normalised), NaN when invalid."""
        return float(np.hypot(*self.e_norm))


class VisualServo:
    """Centroid IBVS with gated descent, in body-frame velocity setpoints.

    intrinsics:      pinhole model of the tracked image.
    gain:            lambda (1/s), paper 0.8.
    v_xy_max_mps, v_z_max_mps: saturation (paper 0.25, 0.30).
    align_tol:       descend only while |e| (normalised) < this; 0.05 is ~3 deg off-axis,
                     5 cm lateral error at 1 m.
    slow_height_m:   below this height above the ground descend at ``slow_fraction``.
    slow_fraction:   fraction of v_z_max near the ground.
    T_body_cam:      (4, 4) mount, default the contract's downward mount.
    s_star_px:       desired pixel, default the principal point (cx, cy).
    descent_feedforward: add the lateral velocity that cancels the image motion the
                     descent itself causes (see below); False = paper-literal lateral.

    Why the z component of -lambda L^+ e is replaced: the only feature is the
    centroid (two equations, three unknowns), so there is no depth error to
    regulate and the pseudo-inverse picks the minimum-norm solution, whose z
    part is lambda Z |s|^2 / (1 + |s|^2) *backwards* (a climb that shrinks the
    offset by zooming out). It never descends, and it is zero for a centred
    feature. So the vertical command is a separate, gated one: hold altitude
    (v_z = 0) while |e| >= align_tol, descend at v_z_max once aligned, at
    ``slow_fraction * v_z_max`` below ``slow_height_m``. The lateral command
    keeps the IBVS law's (v_x, v_y). Descending moves the feature outwards,
    s_dot = L[:, 2] v_z = s v_z / Z, which near the ground (v_z / Z comparable
    to lambda) would outrun the lateral correction; with
    ``descent_feedforward`` the lateral command adds s * v_z, for which
    L[:, :2] (s v_z) = -s v_z / Z cancels that term exactly (partitioned
    IBVS, Corke & Hutchinson 2001), so e still decreases as under the pure law.

    ``step()`` is one update; ``history`` holds the ServoCommands (the newest
    ``HISTORY_MAX`` to ``2 * HISTORY_MAX`` of them: bounded on long flights); the
    properties ``error_history`` (N,) and ``velocity_history`` (N, 3) give
    arrays for plots.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        *,
        gain: float = 0.8,
        v_xy_max_mps: float = 0.25,
        v_z_max_mps: float = 0.30,
        align_tol: float = 0.05,
        slow_height_m: float = 1.5,
        slow_fraction: float = 0.5,
        T_body_cam: np.ndarray = DEFAULT_MOUNT,
        s_star_px=None,
        descent_feedforward: bool = True,
    ):
        for name, val in (
            ("gain", gain),
            ("v_xy_max_mps", v_xy_max_mps),
            ("v_z_max_mps", v_z_max_mps),
            ("align_tol", align_tol),
        ):
            if not is_positive(val):
                raise ValueError(f"{name} must be finite and >= {MIN_POSITIVE:g}, got {val}")
        if not 0.0 < slow_fraction <= 1.0:
            raise ValueError(f"slow_fraction must be in (0, 1], got {slow_fraction}")
        self.intrinsics = intrinsics
        self.gain = float(gain)
        self.v_xy_max_mps = float(v_xy_max_mps)
        self.v_z_max_mps = float(v_z_max_mps)
        self.align_tol = float(align_tol)
        self.slow_height_m = float(slow_height_m)
        self.slow_fraction = float(slow_fraction)
        T = np.asarray(T_body_cam, dtype=np.float64)
        self.R_body_cam = T[:3, :3] if T.shape == (4, 4) else T
        if s_star_px is None:
            self.s_star = np.zeros(2)
        else:
            self.s_star = normalise(s_star_px, intrinsics)
        self.descent_feedforward = bool(descent_feedforward)
        self.history: list[ServoCommand] = []
        self.history_max = int(HISTORY_MAX)

    @classmethod
    def from_config(cls, cfg: IbvsConfig, intrinsics: CameraIntrinsics, **kwargs) -> VisualServo:
        """Build from the ``ibvs`` config section (gain and limits); other arguments as keywords."""
        return cls(intrinsics, gain=cfg.gain, v_xy_max_mps=cfg.v_xy_max_mps, v_z_max_mps=cfg.v_z_max_mps, **kwargs)

    def descent_speed(self, height_m: float) -> float:
        """Commanded descent speed (m/s, >= 0) once aligned, at ``height_m`` above the ground."""
        if not math.isfinite(height_m) or height_m < self.slow_height_m:
            return self.slow_fraction * self.v_z_max_mps  # unknown height: the cautious speed
        return self.v_z_max_mps

    def step(self, centroid_px, Z_m: float, height_m: float) -> ServoCommand:
        """One control update.

        centroid_px: (2,) pixel of the tracked centroid, or None / NaN when there is none.
        Z_m:         depth of the region along the optical axis (metres).
        height_m:    height above the ground (metres; NaN = unknown, treated as low).
        Returns a :class:`ServoCommand`; invalid input (no centroid, non-finite
        values, Z <= 0) gives zeros with ``valid`` False, so the vehicle holds.
        """
        cmd = self._compute(centroid_px, Z_m, height_m)
        self.history.append(cmd)
        if len(self.history) > 2 * self.history_max:  # trimmed in batches: amortised O(1)
            del self.history[: -self.history_max]
        return cmd

    def _compute(self, centroid_px, Z_m, height_m) -> ServoCommand:
        bad = ServoCommand(np.zeros(3), np.full(2, np.nan), False, False, valid=False)
        if centroid_px is None:
            return bad
        try:
            c = np.asarray(centroid_px, dtype=np.float64).reshape(2)
            Z = float(Z_m)
            h = float(height_m) if height_m is not None else math.nan
        except (TypeError, ValueError):
            return bad
        if not (np.all(np.isfinite(c)) and math.isfinite(Z) and Z > 0.0):
            return bad
        s = normalise(c, self.intrinsics)
        e = s - self.s_star
        if not np.all(np.isfinite(e)):
            return bad
        v_cam = ibvs_velocity(c, self.intrinsics, Z, self.gain, self.s_star)
        err = float(np.hypot(e[0], e[1]))
        aligned = err < self.align_tol
        vz = self.descent_speed(h) if aligned else 0.0
        v_cam[2] = vz  # gated descent replaces the law's z (docstring)
        if self.descent_feedforward:
            v_cam[:2] += s * vz  # cancel the descent's own image motion
        if not np.all(np.isfinite(v_cam)):  # Z * |e| overflowed
            return ServoCommand(np.zeros(3), e, False, False, valid=False)
        raw = camera_to_body(v_cam, self.R_body_cam)
        v_body, ok = saturate(raw, self.v_xy_max_mps, self.v_z_max_mps)
        if not ok:
            return ServoCommand(np.zeros(3), e, False, False, valid=False)
        saturated = bool(np.any(np.abs(raw - v_body) > 1e-12))
        return ServoCommand(v_body, e, aligned, bool(v_body[2] > 0.0), valid=True, saturated=saturated, v_cam=v_cam)

    def run(
        self,
        observe: Callable[[], tuple | None],
        actuate: Callable[[ServoCommand], None],
        max_steps: int,
        stop: Callable[[ServoCommand], bool] | None = None,
    ) -> list[ServoCommand]:
        """Loop ``step()``: ``observe() -> (centroid_px, Z_m, height_m)`` (None ends the run),
        ``actuate(cmd)`` applies the command; stops after ``max_steps`` or when
        ``stop(cmd)`` is True. Returns the commands of this run (also in ``history``).
        """
        out = []
        for _ in range(int(max_steps)):
            obs = observe()
            if obs is None:
                break
            cmd = self.step(*obs)
            actuate(cmd)
            out.append(cmd)
            if stop is not None and stop(cmd):
                break
        return out

    def reset(self) -> None:
        """Clear the history."""
        self.history.clear()

    @property
    def error_history(self) -> np.ndarray:
        """(N,) |e| per step (normalised; NaN for invalid steps)."""
        return np.array([c.error for c in self.history], dtype=np.float64)

    @property
    def velocity_history(self) -> np.ndarray:
        """(N, 3) commanded body-frame (FRD) velocities, m/s."""
        return np.array([c.v_body_frd for c in self.history], dtype=np.float64).reshape(-1, 3)
