"""One definition of a fresh frame, for every command (``process``, ``inspect``, the companion step).

A frame carries new evidence only when its timestamp is finite and later than the last
fresh frame's, and its depth image (or cloud) is not bit-identical to the last fresh
frame's (a frozen stream repeats the same image under advancing timestamps; a recording
whose lines all point to one file does the same). Fusing such a frame again would count
one observation twice.
"""

from __future__ import annotations

import math

import numpy as np

from evland3d.types import Frame


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-for-bit equal arrays (NaN equals NaN). Against a kept copy of the last frame (a source
    may reuse its buffer) this costs ~0.2 ms at 848x480, where hashing each frame cost 2.5 ms."""
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and np.array_equal(np.ascontiguousarray(a).view(np.uint8), np.ascontiguousarray(b).view(np.uint8))
    )


class FrameFreshness:
    """Remembers the last fresh frame; ``check(frame)`` says why a frame is not fresh.

    ``check`` returns None for a fresh frame and then takes it as the new last one (its
    data copied), or a reason string (naming the frame) for a stale one, which changes
    nothing.
    """

    def __init__(self) -> None:
        self.last_time_s = -math.inf
        self._last_data: np.ndarray | None = None

    def check(self, frame: Frame) -> str | None:
        t = frame.timestamp
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > self.last_time_s):
            return (
                f"frame {frame.index}: timestamp {t} is not later than the last fresh frame's "
                f"{self.last_time_s} (duplicate or out of order)"
            )
        data = frame.depth_m if frame.depth_m is not None else frame.points
        if data is not None and self._last_data is not None and same_bits(np.asarray(data), self._last_data):
            if frame.depth_m is not None and not np.any(np.asarray(data) > 0):  # NaN > 0 is False too
                # every image of a camera that sees nothing is the same: no sign of a frozen stream
                return (
                    f"frame {frame.index}: no valid depth (nothing within the camera's range: too high above "
                    "the ground or too close to it, or the lens covered?)"
                )
            what = "depth image" if frame.depth_m is not None else "point cloud"
            return f"frame {frame.index}: {what} identical to the last fresh frame's (frozen stream)"
        self.last_time_s = float(t)
        self._last_data = None if data is None else np.array(data, copy=True)
        return None
