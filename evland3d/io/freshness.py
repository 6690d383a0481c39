"""One definition of a fresh frame, for every command (``process``, ``inspect``, the companion step).

A frame carries new evidence only when its timestamp is finite and later than the last
fresh frame's, and its depth image (or cloud) is not bit-identical to the last fresh
frame's (a frozen stream repeats the same image under advancing timestamps; a recording
whose lines all point to one file does the same) nor to any of the ``HISTORY`` fresh frames
before it (a stuck double buffer alternating A, B, A, B, a frame replayed two frames later:
a real camera's noise never repeats an image bit for bit). Fusing such a frame again would
count one observation twice (and two images would pass ``belief.min_frames`` = 3).
An image with no valid depth at all repeats without any fault (every image of a camera that
sees nothing is the same): "no valid depth", not a frozen stream.
"""

from __future__ import annotations

import math
import zlib
from collections import deque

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


#: fresh frames whose images a new one must not repeat (3.2 s at 10 Hz; the cross-check keeps 5, a commit
#: rests on at least belief.min_frames = 3): a digest of each, some bytes a frame
HISTORY = 32


def digest(a: np.ndarray) -> tuple:
    """The bits of ``a`` in a few bytes: dtype, shape and CRC-32 of its buffer (0.7 ms at 848x480 float32;
    two different images share one with odds of 1 in 4e9)."""
    c = np.ascontiguousarray(a)
    return (c.dtype.str, c.shape, zlib.crc32(c.reshape(-1).view(np.uint8)))


class FrameFreshness:
    """Remembers the last fresh frame (its data) and the ``HISTORY`` before it (their digests);
    ``check(frame)`` says why a frame is not fresh.

    ``check`` returns None for a fresh frame and then takes it as the new last one (its
    data copied), or a reason string (naming the frame, and the earlier frame it repeats) for
    a stale one, which changes nothing.
    """

    def __init__(self, history: int = HISTORY) -> None:
        self.last_time_s = -math.inf
        self._last_data: np.ndarray | None = None
        self._last_index: int | None = None
        self._seen: deque[tuple[tuple, int]] = deque(maxlen=history)  # (digest, frame index), oldest first

    def check(self, frame: Frame) -> str | None:
        t = frame.timestamp
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > self.last_time_s):
            return (
                f"frame {frame.index}: timestamp {t} is not later than the last fresh frame's "
                f"{self.last_time_s} (duplicate or out of order)"
            )
        data = frame.depth_m if frame.depth_m is not None else frame.points
        if data is not None:
            data = np.asarray(data)
            what = "depth image" if frame.depth_m is not None else "point cloud"
            key, repeats = digest(data), None
            if self._last_data is not None and same_bits(data, self._last_data):
                repeats = f"the last fresh frame's, frame {self._last_index} (frozen stream)"
            else:
                earlier = next((i for k, i in reversed(self._seen) if k == key), None)
                if earlier is not None:
                    repeats = (
                        f"frame {earlier}'s, an earlier fresh frame (a repeated image: a stuck buffer or a "
                        "replayed frame; a camera's noise never repeats one)"
                    )
            if repeats is not None:
                if frame.depth_m is not None and not np.any(data > 0):  # NaN > 0 is False too
                    # every image of a camera that sees nothing is the same: no sign of a frozen stream
                    return (
                        f"frame {frame.index}: no valid depth (nothing within the camera's range: too high above "
                        "the ground or too close to it, or the lens covered?)"
                    )
                return f"frame {frame.index}: {what} identical to {repeats}"
            self._seen.append((key, frame.index))
        self.last_time_s = float(t)
        self._last_data = None if data is None else np.array(data, copy=True)
        self._last_index = frame.index
        return None
