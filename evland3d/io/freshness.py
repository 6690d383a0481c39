"""One definition of a fresh frame, for every command (``process``, ``inspect``, the companion step).

A frame carries new evidence only when its timestamp is finite and later than the last
fresh frame's, and its depth image (or cloud) is not bit-identical to the last fresh
frame's (a frozen stream repeats the same image under advancing timestamps; a recording
whose lines all point to one file does the same) nor to any of the ``HISTORY`` fresh frames
before it (a stuck double buffer alternating A, B, A, B, a frame replayed two frames later:
a real camera's noise never repeats an image bit for bit), nor, for a depth image, bit-identical to
one of them in most of its blocks of ``BLOCK_PX`` x ``BLOCK_PX`` pixels (``NEAR_SAME_BLOCK_FRACTION``
of the valid ones: a frozen stream or a stuck buffer under a frame counter, a burnt-in timestamp or
another overlay, which changes only the blocks it is written into; a real sensor's noise reaches
every block: consecutive real frames share at most 0.09 % of theirs, ``tests/data/real``). Fusing such
a frame again would count one observation twice (and one real image would pass ``belief.min_frames`` = 3).
An image with no valid depth at all repeats without any fault (every image of a camera that
sees nothing is the same): "no valid depth", not a frozen stream.

A frame whose position (``T_world_cam`` from the recording) is one of the last ``POSE_HISTORY`` positions
(within ``POSE_REPEAT_TOL_M``), first seen at frame j, while its depth image says the camera moved (the median
valid depth more than ``FROZEN_POSE_DEPTH_M`` or ``FROZEN_POSE_DEPTH_FRACTION`` from frame j's) is not fresh
either: a frozen pose source (stuck odometry, a motion-capture stream that stopped) would place every new
image at one old pose and smear the map (the ground "rose" 1.66 m, h13 F2). A tripod's constant pose file
keeps its depth: its frames stay fresh.

A frame's colour image is the tracker's, not the map's: one that repeats one of the last ``HISTORY``
fresh colour images, bit for bit or in most of its blocks as above (a frozen colour stream under a live
depth stream, a stuck colour buffer, a counter drawn on one), leaves the frame fresh for the map but its
colour not: ``colour_age_s`` is the data time since the last fresh colour
image, which the landing controller takes as the age of what it servoes on (``supervisor.stale_frame_s``
holds). Was: a frozen colour stream was tracked "on" for 24 s, the same setpoint sent 245 times.
"""

from __future__ import annotations

import math
import zlib
from collections import deque

import numpy as np

from evland3d.inputs import counted
from evland3d.types import Frame

#: fresh frames whose images a new one must not repeat (3.2 s at 10 Hz; the cross-check keeps 5, a commit
#: rests on at least belief.min_frames = 3): a digest of each and its block digests, a few kB a frame
HISTORY = 32


def digest(a: np.ndarray) -> tuple:
    """The bits of ``a`` in a few bytes: dtype, shape and CRC-32 of its buffer (0.2-0.7 ms at 640x480 float32;
    two different images share one with odds of 1 in 4e9)."""
    c = np.ascontiguousarray(a)
    return (c.dtype.str, c.shape, zlib.crc32(c.reshape(-1).view(np.uint8)))


#: the side of the square blocks a depth image is cut into for the near-repeat test (pixels)
BLOCK_PX = 16
#: the share of the valid blocks (a valid pixel, depth > 0, in either image) bit-identical to an earlier fresh
#: image's that makes a depth image a repeat of it under an overlay (a frame counter, a burnt-in timestamp).
#: Consecutive real frames have at most 1 of about 1,100 blocks bit-identical (0.09 %: the PCL grabber
#: sequence; the D435 bag and the sample recording none): a sensor's noise reaches every block of 256 pixels,
#: an overlay on a frozen stream only the few it is written into.
NEAR_SAME_BLOCK_FRACTION = 0.5
#: fewer valid blocks than this (an image smaller than about 56 x 56 pixels, or nearly all invalid): only a
#: bit-exact repeat is a repeat
MIN_NEAR_BLOCKS = 12

_BLOCK_WEIGHTS = (np.random.default_rng(20261225).integers(0, 2**63, (BLOCK_PX, BLOCK_PX), dtype=np.uint64) << 1) | 1
_BLOCK_WEIGHT_SUM = _BLOCK_WEIGHTS.sum(dtype=np.uint64)


def block_digests(image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """An (H, W) depth image (m, 0 or NaN where invalid), or an (H, W, 3) colour image (its rows of bytes), cut
    into ``BLOCK_PX`` blocks (the last partial row and column of blocks left out): ``(digests, telling)``, both
    (H // BLOCK_PX, W' // BLOCK_PX): each block's bits hashed (a weighted sum modulo 2**64: two different
    blocks share one with odds of about 1 in 2e19) and whether it can tell a repeat from a new image: it holds a
    valid pixel (> 0) and is not one value throughout (a clamped far range, a saturated or blank region repeats
    in any real stream: 60 % of an image at a clamped 6 m made every real frame a repeat, h14). None for another
    shape or a dtype of another size. ~1 ms at 640x480."""
    if image.ndim == 3:
        image = np.ascontiguousarray(image).reshape(image.shape[0], -1)
    if image.ndim != 2 or image.dtype.itemsize not in (1, 2, 4, 8):
        return None
    rows, cols = image.shape[0] // BLOCK_PX, image.shape[1] // BLOCK_PX
    crop = image[: rows * BLOCK_PX, : cols * BLOCK_PX]
    bits = np.ascontiguousarray(crop).view(f"u{image.dtype.itemsize}").astype(np.uint64)
    first = bits[::BLOCK_PX, ::BLOCK_PX].copy()  # each block's first pixel (before the weights)
    bits = bits.reshape(rows, BLOCK_PX, cols, BLOCK_PX)
    bits *= _BLOCK_WEIGHTS[None, :, None, :]  # modulo 2**64
    digests = bits.sum(axis=(1, 3), dtype=np.uint64)
    constant = digests == first * _BLOCK_WEIGHT_SUM  # one value throughout (modulo 2**64, as the digest)
    valid = (crop > 0).reshape(rows, BLOCK_PX, cols, BLOCK_PX).any(axis=(1, 3))  # NaN > 0 is False
    return digests, valid & ~constant


def nearly_same_blocks(
    new: tuple[np.ndarray, np.ndarray], old: tuple[np.ndarray, np.ndarray], fraction: float = NEAR_SAME_BLOCK_FRACTION
) -> tuple[int, int] | None:
    """Two images' :func:`block_digests`: (blocks that differ, telling blocks) when at least ``fraction`` of the
    blocks that can tell (in either image) are bit-identical and there are ``MIN_NEAR_BLOCKS`` of them, else
    None."""
    (h_new, v_new), (h_old, v_old) = new, old
    if h_new.shape != h_old.shape:
        return None
    valid = v_new | v_old
    n_valid = int(np.count_nonzero(valid))
    n_same = int(np.count_nonzero((h_new == h_old) & valid))
    if n_valid < MIN_NEAR_BLOCKS or n_same < fraction * n_valid:
        return None
    return n_valid - n_same, n_valid


#: the change of the median valid depth (m, or share of it, whichever is larger) that, under a pose repeated
#: bit for bit, says the camera moved while its pose did not: a frozen pose source
FROZEN_POSE_DEPTH_M = 0.1
FROZEN_POSE_DEPTH_FRACTION = 0.05
#: the share of the pixels (valid in both images) that must move with the median for the camera to have moved
FROZEN_POSE_COHERENT = 0.8
#: the stride of the depth sample kept for that comparison and its medians (pixels)
COHERENT_STRIDE_PX = 4
#: a position within this of an earlier one is a repeat of it (m): a frozen pose source whose last digit
#: flickers (1 nm jitter on x) is still frozen; a moving camera moves centimetres a frame
POSE_REPEAT_TOL_M = 1e-3
#: how many positions a frame's is compared with (the first frame of each, with its depth sample): a pose
#: source stuck in a buffer alternating A, B, A, B repeats one of them every other frame
POSE_HISTORY = 8


def median_depth_m(depth: np.ndarray) -> float | None:
    """The median of the valid (> 0, finite) depths of an (H, W) image (m), None when none is valid."""
    d = np.asarray(depth)
    valid = d[np.isfinite(d) & (d > 0)]
    return float(np.median(valid)) if valid.size else None


class FrameFreshness:
    """Remembers the last ``HISTORY`` fresh frames (a digest of each one's data and, for a depth image, of each
    of its blocks); ``check(frame)`` says why a frame is not fresh.

    ``check`` returns None for a fresh frame and then takes it as the new last one, or a reason string
    (naming the frame, and the earlier frame it repeats) for a stale one, which changes nothing. No frame's
    data is kept (a source may reuse its buffer): a few kB a frame.
    """

    def __init__(self, history: int = HISTORY) -> None:
        self.last_time_s = -math.inf
        #: (digest, block digests or None, frame index) of the last fresh frames with data, oldest first
        self._seen: deque[tuple[tuple, tuple[np.ndarray, np.ndarray] | None, int]] = deque(maxlen=history)
        #: (digest, block digests) of the last fresh colour images, oldest first
        self._colours: deque[tuple[tuple, tuple[np.ndarray, np.ndarray] | None]] = deque(maxlen=history)
        #: the last frame checked repeated an earlier fresh one: its image (bit for bit, or in most blocks) or
        #: its timestamp (a duplicate or an earlier one)
        self.repeated = False
        #: (position (3,) m, frame index, depth sample (H/4, W/4) m) of the first fresh frame at each of the last
        #: ``POSE_HISTORY`` positions, oldest first
        self._poses: deque[list] = deque(maxlen=POSE_HISTORY)
        self._last_fresh_colour_s: float | None = None

    def _repeats(self, key: tuple, blocks: tuple[np.ndarray, np.ndarray] | None) -> str | None:
        """What data of digest ``key`` (its :func:`block_digests`: ``blocks``) repeats (the message's
        "identical to ..."), or None: new."""
        last_index = self._seen[-1][2] if self._seen else None
        earlier = next((i for k, _, i in reversed(self._seen) if k == key), None)
        if earlier is not None and earlier == last_index:
            return f"the last fresh frame's, frame {earlier} (frozen stream)"
        if earlier is not None:
            return (
                f"frame {earlier}'s, an earlier fresh frame (a repeated image: a stuck buffer or a "
                "replayed frame; a camera's noise never repeats one)"
            )
        if blocks is None:
            return None
        for _, old, index in reversed(self._seen):
            near = None if old is None else nearly_same_blocks(blocks, old)
            if near is None:
                continue
            but = f"in all but {near[0]:,} of its {counted(near[1], 'valid block')} of {BLOCK_PX}x{BLOCK_PX} pixels"
            if index == last_index:
                return f"the last fresh frame's, frame {index}, {but} (frozen stream: a frame counter or an overlay?)"
            return (
                f"frame {index}'s, an earlier fresh frame, {but} (a repeated image under a frame counter or an "
                "overlay: a stuck buffer or a replayed frame)"
            )
        return None

    def check(self, frame: Frame) -> str | None:
        self.repeated = False
        t = frame.timestamp
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > self.last_time_s):
            # a duplicate or earlier timestamp repeats the stream's past as a repeated image does (one line
            # copied 3,000 times was read to its end, h14)
            self.repeated = isinstance(t, (int, float)) and math.isfinite(t)
            return (
                f"frame {frame.index}: timestamp {t} is not later than the last fresh frame's "
                f"{self.last_time_s} (duplicate or out of order)"
            )
        data = frame.depth_m if frame.depth_m is not None else frame.points
        if data is not None:
            data = np.asarray(data)
            what = "depth image" if frame.depth_m is not None else "point cloud"
            key = digest(data)
            blocks = block_digests(data) if frame.depth_m is not None else None
            repeats = self._repeats(key, blocks)
            if repeats is not None:
                if frame.depth_m is not None and not np.any(data > 0):  # NaN > 0 is False too
                    # every image of a camera that sees nothing is the same: no sign of a frozen stream
                    return (
                        f"frame {frame.index}: no valid depth (nothing within the camera's range: too high above "
                        "the ground or too close to it, or the lens covered?)"
                    )
                self.repeated = True
                return f"frame {frame.index}: {what} identical to {repeats}"
            frozen_pose = self.frozen_pose(frame)
            if frozen_pose is not None:
                return frozen_pose
            self._seen.append((key, blocks, frame.index))
        self.last_time_s = float(t)
        self._note_colour(frame)
        return None

    def frozen_pose(self, frame: Frame, source: str = "stuck odometry or motion capture") -> str | None:
        """Why a new depth image under a position already seen is not fresh (the camera moved, its position did
        not), else None. ``check`` asks it of a frame with its own pose; the companion asks it again of a frame
        it gave the autopilot's pose after ``check`` (``source``: what the message names; the link's
        LOCAL_POSITION_NED frozen under a live ATTITUDE, h14, tenth pass "not covered").

        A position repeats an earlier one when it lies within ``POSE_REPEAT_TOL_M`` of one of the last
        ``POSE_HISTORY`` positions (h15: a pose stuck in a two-deep buffer, A, B, A, B, and a frozen pose whose
        x flickered by 1 nm were each "a new position" under a bit-for-bit comparison with the last one alone,
        and the mapped ground rose 1.4 m in the descent). The position alone is compared (a stuck
        LOCAL_POSITION_NED under a live ATTITUDE froze x, y, z while the quaternion moved on, h14), and a move is
        a coherent one: the median valid depth (of a sample of one pixel in ``COHERENT_STRIDE_PX`` squared)
        moved more than ``FROZEN_POSE_DEPTH_M`` (or ``FROZEN_POSE_DEPTH_FRACTION``) from the first frame at that
        position, and at least ``FROZEN_POSE_COHERENT`` of the pixels valid in both moved with it. An object
        walking in under a tripod moves only its own pixels: the tripod's frames stay fresh (its obstacle is
        evidence). A position first seen on an image without valid depth takes its next valid one as the
        reference."""
        T = frame.T_world_cam
        if frame.depth_m is None:
            self._poses.clear()
            return None
        if T is None:  # its pose, if any, comes later (the companion's, from the link): asked again then
            return None
        position = np.array(np.asarray(T)[:3, 3], dtype=np.float64)
        sample = np.asarray(frame.depth_m)[::COHERENT_STRIDE_PX, ::COHERENT_STRIDE_PX]
        seen = next(
            (ref for ref in reversed(self._poses) if np.max(np.abs(position - ref[0])) <= POSE_REPEAT_TOL_M), None
        )
        # the medians are taken only when the position repeats, of the samples (the whole image's took 3.3 ms a
        # frame, in every frame of a flight)
        then = None if seen is None else median_depth_m(seen[2])
        if seen is None:
            self._poses.append([position, frame.index, np.array(sample, copy=True)])
            return None
        if then is None:  # first seen without valid depth: this image is the reference
            seen[2] = np.array(sample, copy=True)
            return None
        now = median_depth_m(sample)
        if now is None or abs(now - then) <= max(FROZEN_POSE_DEPTH_M, FROZEN_POSE_DEPTH_FRACTION * then):
            return None
        old = seen[2]
        both = np.isfinite(old) & (old > 0) & np.isfinite(sample) & (sample > 0)
        if not both.any():
            return None
        step = (sample[both] - old[both]) * np.sign(now - then)  # > 0: moved as the median did
        if np.count_nonzero(step > FROZEN_POSE_DEPTH_FRACTION / 2 * old[both]) < FROZEN_POSE_COHERENT * both.sum():
            return None  # part of the scene changed, not the camera's place
        same = "bit for bit" if np.array_equal(position, seen[0]) else f"within {POSE_REPEAT_TOL_M * 1e3:g} mm"
        return (
            f"frame {frame.index}: its position is frame {seen[1]}'s {same} while its depth says the camera "
            f"moved (median depth {then:.2f} -> {now:.2f} m): a frozen pose source ({source})?"
        )

    def _note_colour(self, frame: Frame) -> None:
        """A fresh frame's colour image: new (its time kept) unless it repeats a recent fresh one, bit for bit or
        in most of its blocks (a frame counter drawn on a frozen colour stream, h14), as a depth image would."""
        if frame.color is None:
            return
        colour = np.asarray(frame.color)
        key, blocks = digest(colour), block_digests(colour)
        for old_key, old_blocks in self._colours:
            if old_key == key or (
                blocks is not None and old_blocks is not None and nearly_same_blocks(blocks, old_blocks)
            ):
                return
        self._colours.append((key, blocks))
        self._last_fresh_colour_s = float(frame.timestamp)

    def colour_age_s(self, t_s: float) -> float:
        """Data time (s) from the last fresh colour image to ``t_s`` (a fresh frame's timestamp): 0 for a frame
        whose colour image is new, growing while the colour stream repeats itself; inf before any."""
        return math.inf if self._last_fresh_colour_s is None else max(0.0, t_s - self._last_fresh_colour_s)
