"""One definition of a fresh frame, for every command (``process``, ``inspect``, the companion step).

A frame carries new evidence only when its timestamp is finite and later than the last
fresh frame's, and its depth image (or cloud) is not bit-identical to the last fresh
frame's (a frozen stream repeats the same image under advancing timestamps; a recording
whose lines all point to one file does the same) nor to any of the ``HISTORY`` fresh frames
before it (a stuck double buffer alternating A, B, A, B, a frame replayed two frames later:
a real camera's noise never repeats an image bit for bit), nor all but bit-identical to one of the
``NEAR_HISTORY`` last fresh frames' (more than ``NEAR_SAME_FRACTION`` of its valid depth pixels: a
frozen stream under a frame counter or an overlay written into the image; consecutive real frames
share at most 26 % of theirs, ``tests/data/real``). Fusing such a frame again would count one
observation twice (and one real image would pass ``belief.min_frames`` = 3).
An image with no valid depth at all repeats without any fault (every image of a camera that
sees nothing is the same): "no valid depth", not a frozen stream.
"""

from __future__ import annotations

import math
import zlib
from collections import deque

import numpy as np

from evland3d.inputs import counted
from evland3d.types import Frame


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-for-bit equal arrays (NaN equals NaN). Against a kept copy of the last frame (a source
    may reuse its buffer) this costs ~0.2 ms at 848x480, where hashing each frame cost 2.5 ms."""
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and np.array_equal(np.ascontiguousarray(a).view(np.uint8), np.ascontiguousarray(b).view(np.uint8))
    )


#: the share of the valid depth pixels (depth > 0 in either image) that, bit-identical to the last fresh
#: image's, makes a depth image a repeat of it (a frozen stream with a frame counter or an overlay in it):
#: 1 pixel in 1,000. Consecutive real frames share at most 26 % (the PCL grabber sequence; the D435 bag
#: 18 %, the sample recording 1.2 %). Smaller images than 1,000 valid pixels: only a bit-exact repeat.
NEAR_SAME_FRACTION = 0.999


def nearly_same_bits(a: np.ndarray, b: np.ndarray, fraction: float = NEAR_SAME_FRACTION) -> tuple[int, int] | None:
    """Two (H, W) depth images (m, 0 or NaN where invalid) whose valid pixels (depth > 0 in either) are
    bit-identical but for fewer than ``1 - fraction`` of them: (pixels that differ, valid pixels), else
    None (also for different dtypes or shapes, or no valid pixel). ~0.3 ms at 640x480 float32: one
    comparison of the bits decides most frames (a real frame differs in most of its pixels)."""
    if a.dtype != b.dtype or a.shape != b.shape or a.ndim != 2 or a.dtype.itemsize not in (1, 2, 4, 8):
        return None
    bits = f"u{a.dtype.itemsize}"
    differ = np.ascontiguousarray(a).view(bits) != np.ascontiguousarray(b).view(bits)
    allowed = (1.0 - fraction) * a.size  # at most this many of all pixels; of the valid ones, fewer still
    if np.count_nonzero(differ) >= allowed:
        return None
    valid = (a > 0) | (b > 0)  # NaN > 0 is False
    n_valid = int(np.count_nonzero(valid))
    n_differ = int(np.count_nonzero(differ & valid))
    return (n_differ, n_valid) if n_valid and n_differ < (1.0 - fraction) * n_valid else None


#: fresh frames whose images a new one must not repeat (3.2 s at 10 Hz; the cross-check keeps 5, a commit
#: rests on at least belief.min_frames = 3): a digest of each, some bytes a frame
HISTORY = 32


def digest(a: np.ndarray) -> tuple:
    """The bits of ``a`` in a few bytes: dtype, shape and CRC-32 of its buffer (0.7 ms at 848x480 float32;
    two different images share one with odds of 1 in 4e9)."""
    c = np.ascontiguousarray(a)
    return (c.dtype.str, c.shape, zlib.crc32(c.reshape(-1).view(np.uint8)))


#: the last fresh depth images kept whole, for ``nearly_same_bits`` (a stuck double or triple buffer under a
#: frame counter alternates 2 or 3 images): ~0.1 ms a fresh frame each, 1.2 MB each at 640x480
NEAR_HISTORY = 3


class FrameFreshness:
    """Remembers the last ``NEAR_HISTORY`` fresh frames (their data) and the ``HISTORY`` before the
    last (their digests); ``check(frame)`` says why a frame is not fresh.

    ``check`` returns None for a fresh frame and then takes it as the new last one (its
    data copied), or a reason string (naming the frame, and the earlier frame it repeats) for
    a stale one, which changes nothing.
    """

    def __init__(self, history: int = HISTORY) -> None:
        self.last_time_s = -math.inf
        #: (data, frame index) of the last fresh frames, newest last (data None: a frame without any)
        self._recent: deque[tuple[np.ndarray | None, int]] = deque(maxlen=NEAR_HISTORY)
        self._seen: deque[tuple[tuple, int]] = deque(maxlen=history)  # (digest, frame index), oldest first

    def _repeats(self, data: np.ndarray, key: tuple, is_depth: bool) -> str | None:
        """What ``data`` (its ``digest``: ``key``) repeats (the message's "identical to ..."), or None: new."""
        last, last_index = self._recent[-1] if self._recent else (None, None)
        if last is not None and same_bits(data, last):
            return f"the last fresh frame's, frame {last_index} (frozen stream)"
        earlier = next((i for k, i in reversed(self._seen) if k == key), None)
        if earlier is not None:
            return (
                f"frame {earlier}'s, an earlier fresh frame (a repeated image: a stuck buffer or a "
                "replayed frame; a camera's noise never repeats one)"
            )
        if not is_depth:
            return None
        for k, (old, index) in enumerate(reversed(self._recent)):
            near = None if old is None else nearly_same_bits(data, old)
            if near is None:
                continue
            but = f"but for {counted(near[0], 'pixel')} of its {counted(near[1], 'valid pixel')}"
            if k == 0:
                return f"the last fresh frame's, frame {index}, {but} (frozen stream: a frame counter or an overlay?)"
            return (
                f"frame {index}'s, an earlier fresh frame, {but} (a repeated image under a frame counter or an "
                "overlay: a stuck buffer or a replayed frame)"
            )
        return None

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
            key = digest(data)
            repeats = self._repeats(data, key, frame.depth_m is not None)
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
        self._recent.append((None if data is None else np.array(data, copy=True), frame.index))
        return None
