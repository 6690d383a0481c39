"""Placing things on the ground: rectangles, rejection sampling of free spots, rough terrain heights."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy import ndimage

from evland3d.sim.scenes.mesh import footprint, merge_meshes
from evland3d.sim.scenes.scene import Obstacle, Rect


def extent_rect(extent_m: float) -> Rect:
    """The scene's square extent ``[-extent_m/2, extent_m/2]^2`` as a :data:`Rect`."""
    h = 0.5 * float(extent_m)
    return (-h, -h, h, h)


def rects_overlap(a: Rect, b: Rect, margin: float = 0.0) -> bool:
    """Whether rectangles ``a`` and ``b`` overlap once grown by ``margin`` (metres)."""
    return not (a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1])


def as_rect_list(keep_clear) -> list[Rect]:
    """None, one rectangle, or a sequence of rectangles -> list of rectangles."""
    if keep_clear is None:
        return []
    arr = np.asarray(keep_clear, dtype=np.float64)
    if arr.shape == (4,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"keep_clear must be (xmin, ymin, xmax, ymax) or a list of those, got {keep_clear!r}")
    return [tuple(float(v) for v in row) for row in arr]


def rough_heights(
    rng: np.random.Generator, extent_m: float, amplitude_m: float, feature_m: float, spacing_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(xs, z)``: (N,) node coordinates (x and y alike) and (N, N) heights of rough terrain.

    See :func:`rough_field` for the height model. Draws one (N, N) standard
    normal array from ``rng``.
    """
    half = 0.5 * extent_m
    n = int(round(extent_m / spacing_m)) + 1
    xs = np.linspace(-half, half, n)
    step = xs[1] - xs[0]
    noise = rng.standard_normal((n, n))
    smooth = ndimage.gaussian_filter(noise, sigma=0.5 * feature_m / step, mode="reflect")
    g = (smooth - smooth.mean()) / max(float(smooth.std()), 1e-12)
    return xs, amplitude_m * np.tanh(0.6 * g)


class Placer:
    """Rejection sampling of axis-aligned footprints that keep a gap to each other and avoid keep-out rects."""

    def __init__(self, rng: np.random.Generator, keep_out: Sequence[Rect] = (), gap_m: float = 0.15):
        self.rng = rng
        self.taken: list[Rect] = list(keep_out)
        self.gap = gap_m

    def free(self, rect: Rect) -> bool:
        return not any(rects_overlap(rect, t, margin=self.gap) for t in self.taken)

    def take(self, rect: Rect) -> None:
        self.taken.append(rect)

    def place(self, half_xy: tuple[float, float], areas: Sequence[Rect], tries: int = 200):
        """Centre (x, y) for a footprint of half-sizes ``half_xy`` inside one of ``areas`` (tried in order), or None."""
        hx, hy = half_xy
        for area in areas:
            x0, y0, x1, y1 = area
            if x1 - x0 < 2 * hx or y1 - y0 < 2 * hy:
                continue
            for _ in range(tries):
                cx = float(self.rng.uniform(x0 + hx, x1 - hx))
                cy = float(self.rng.uniform(y0 + hy, y1 - hy))
                rect = (cx - hx, cy - hy, cx + hx, cy + hy)
                if self.free(rect):
                    self.take(rect)
                    return cx, cy
        return None


def place_mesh(placer: Placer, parts: list[o3d.geometry.TriangleMesh], areas: Sequence[Rect]):
    """Place ``parts`` (built around (0, 0)) at a free spot in ``areas``; returns (merged mesh, Obstacle) or None."""
    mesh = merge_meshes(parts)
    fp = footprint(mesh)
    cx0, cy0 = fp.center
    spot = placer.place((0.5 * (fp.xmax - fp.xmin), 0.5 * (fp.ymax - fp.ymin)), areas)
    if spot is None:
        return None
    mesh.translate((spot[0] - cx0, spot[1] - cy0, 0.0))
    return mesh, footprint(mesh)


@dataclass
class SceneParts:
    """A scene under construction: its meshes, obstacle footprints and flat-topped decoys (world frame)."""

    parts: list[o3d.geometry.TriangleMesh]
    obstacles: list[Obstacle] = field(default_factory=list)
    flat_tops: list[Obstacle] = field(default_factory=list)

    def add(self, mesh: o3d.geometry.TriangleMesh, obstacle: Obstacle, flat: bool = False) -> None:
        """Add one object: its mesh, its footprint and, when ``flat``, list it as a flat top too."""
        self.parts.append(mesh)
        self.obstacles.append(obstacle)
        if flat:
            self.flat_tops.append(obstacle)
