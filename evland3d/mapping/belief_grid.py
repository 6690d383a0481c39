"""The persistent 2-D world grid: named layers fused cell by cell.

The grid is a fixed-size window (``size_m`` square) that follows the camera:
when the view centre moves more than ``recenter_m`` from the window centre,
the window shifts by a whole number of cells, cells that leave are forgotten
and cells that enter start at the prior b0. Memory is therefore constant
however long the flight. Only this class holds state in the search phase.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

#: layers and their value for a cell that has never been observed
LAYER_FILL = {
    "belief": None,  # posterior p(safe), filled with b0
    "n_obs": 0,  # frames in which the cell was observed (saturates at 65535)
    "n_support": 0,  # ... of which the evidence favoured safe (L1 > L0)
    "height": np.nan,  # last observed mean surface height, metres (world z)
    "flatness": np.nan,  # last frame-wise plane-fit RMS residual, metres
    "slope": np.nan,  # last frame-wise slope, degrees
    "obstacle": np.nan,  # last frame-wise height step within the obstacle radius, metres
    "likelihood": np.nan,  # last frame-wise L1 / (L1 + L0)
    "veto": 0,  # frames left during which the cell may not be part of a candidate
    # (set where the commit cross-check refused a site; see ``veto``)
}


class BeliefGrid:
    """Rolling window of per-cell layers with the paper's Bayes filter.

    Arrays are (n, n), row = y index, column = x index; cell (0, 0) has its
    lower-left corner at ``origin_xy`` (world frame, metres).
    """

    def __init__(self, resolution_m: float, size_m: float, recenter_m: float, alpha: float, b0: float):
        self.resolution_m = float(resolution_m)
        self.n = int(round(size_m / resolution_m))
        self.recenter_m = float(recenter_m)
        self.alpha = float(alpha)
        self.b0 = float(b0)
        self.origin_xy: np.ndarray | None = None
        self.layers: dict[str, np.ndarray] = {}
        for name, fill in LAYER_FILL.items():
            dtype = (
                np.uint16
                if name in ("n_obs", "n_support", "veto")
                else (np.float64 if name == "belief" else np.float32)
            )
            self.layers[name] = np.full((self.n, self.n), b0 if fill is None else fill, dtype=dtype)

    # -- geometry -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    def _placement(self, view_center_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(origin_xy the window would have around ``view_center_xy``, shift in cells (dx, dy) or None)."""
        half = self.n * self.resolution_m / 2.0
        if self.origin_xy is None:
            return np.round((np.asarray(view_center_xy, float) - half) / self.resolution_m) * self.resolution_m, None
        offset = np.asarray(view_center_xy, float) - (self.origin_xy + half)
        if np.max(np.abs(offset)) <= self.recenter_m:
            return self.origin_xy, None
        shift = np.round(offset / self.resolution_m).astype(int)  # cells, (dx, dy)
        return self.origin_xy + shift * self.resolution_m, shift

    def origin_for(self, view_center_xy: np.ndarray) -> np.ndarray:
        """The origin ``follow(view_center_xy)`` would give, without moving anything."""
        return self._placement(view_center_xy)[0]

    def follow(self, view_center_xy: np.ndarray) -> None:
        """Place (first call) or shift the window so it stays around ``view_center_xy``."""
        origin, shift = self._placement(view_center_xy)
        if shift is not None:
            log.debug("grid window shifts by %s cells", shift.tolist())
            for name, fill in LAYER_FILL.items():
                arr = self.layers[name]
                self.layers[name] = shifted(arr, shift[1], shift[0], self.b0 if fill is None else fill)
        self.origin_xy = origin

    # -- the filter -------------------------------------------------------------
    def predict(self) -> None:
        """Markov persistence on every cell: b_bar = alpha b + (1 - alpha)(1 - b)."""
        b = self.layers["belief"]
        b *= 2.0 * self.alpha - 1.0
        b += 1.0 - self.alpha

    def update(self, window: tuple[slice, slice], observed: np.ndarray, L1: np.ndarray, L0: np.ndarray) -> None:
        """Bayes update of the observed cells (call after ``predict``).

        window: (row slice, column slice) of the grid that the arrays cover;
        observed: bool; L1, L0: likelihoods p(y | safe), p(y | unsafe), > 0.
        b = L1 b_bar / (L1 b_bar + L0 (1 - b_bar)).
        A cell whose numerator and denominator are both 0 (a belief already at 0 or 1
        meeting evidence that rules it out completely, in double precision) keeps its
        belief rather than becoming NaN.
        """
        b = self.layers["belief"][window]
        with np.errstate(invalid="ignore", divide="ignore"):
            num = L1 * b
            den = num + L0 * (1.0 - b)
            b_new = np.where(den > 0, num / np.where(den > 0, den, 1.0), b)
        np.copyto(b, b_new, where=observed)
        n_obs = self.layers["n_obs"][window]
        np.copyto(n_obs, np.minimum(n_obs, 65534) + 1, where=observed)
        n_support = self.layers["n_support"][window]
        np.copyto(n_support, np.minimum(n_support, 65534) + 1, where=observed & (L1 > L0))

    def veto(self, rows: np.ndarray, cols: np.ndarray, frames: int) -> None:
        """Bar the cells (rows, cols) from candidates for the next ``frames`` frames (1..65535).

        The cells' belief and evidence are left as they are: the veto is a separate,
        expiring mask, so its effect is bounded in time and space.
        """
        v = self.layers["veto"]
        v[rows, cols] = np.maximum(v[rows, cols], min(int(frames), 65535))

    def tick_veto(self) -> None:
        """One frame passes: every vetoed cell's count drops by one."""
        v = self.layers["veto"]
        np.subtract(v, 1, out=v, where=v > 0)

    def reset_belief(self) -> None:
        """Back to the prior everywhere (the frame-wise ablation does this every frame)."""
        self.layers["belief"].fill(self.b0)

    def store(self, name: str, window: tuple[slice, slice], observed: np.ndarray, values: np.ndarray) -> None:
        """Write a frame's layer (covering ``window``) into its observed cells."""
        np.copyto(self.layers[name][window], values, where=observed, casting="unsafe")


def shifted(arr: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """Content of ``arr`` seen from a window moved by (dy, dx) cells; new cells get ``fill``."""
    out = np.full_like(arr, fill)
    n_y, n_x = arr.shape
    if abs(dy) >= n_y or abs(dx) >= n_x:
        return out
    src_y = slice(max(dy, 0), n_y + min(dy, 0))
    dst_y = slice(max(-dy, 0), n_y + min(-dy, 0))
    src_x = slice(max(dx, 0), n_x + min(dx, 0))
    dst_x = slice(max(-dx, 0), n_x + min(-dx, 0))
    out[dst_y, dst_x] = arr[src_y, src_x]
    return out
