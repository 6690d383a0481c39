"""What every reader provides. Readers are chosen from the source by ``io.registry``."""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass

from evland3d.errors import FrameError, memory_error_text, process_fault
from evland3d.types import Frame


@dataclass(frozen=True)
class Thinned:
    """A frame passed over unread: ``RateThinning`` found its slot of the ``rate_hz`` schedule taken."""

    index: int
    timestamp: float


class RateThinning:
    """The one rule of thinning a source to ``rate_hz`` (every reader's ``frames``).

    Time is cut into slots of one period (1 / rate_hz) from the first frame kept; a frame is kept
    when it is the first to reach a slot not yet taken, and a slot opens a quarter period early
    (``JITTER``), so a source at or below ``rate_hz`` loses nothing to timestamp jitter, and a
    faster one is kept at about ``rate_hz`` (12 Hz gives 10 Hz, 30 Hz every third frame): never
    more than one frame per slot, never half the rate as a period measured from the last frame
    kept gave (a 12 Hz source fused at 6 Hz). A slot skipped by a gap in the source stays empty (no
    burst of frames catching up).

    Only frames whose time advances are thinned: a timestamp that is not finite or not later
    than the last kept frame's is passed on, for the freshness rule (``io.freshness``) to call it
    duplicate or out of order, as it does at ``rate_hz`` = 0; a repeated timestamp is no sign
    of a fast source.
    """

    #: how early (fraction of a period) a slot opens: a 10 Hz camera's frames may come 25 ms early
    JITTER = 0.25

    def __init__(self, min_period_s: float) -> None:
        self.period_s = float(min_period_s)
        self._anchor = math.nan  # time of the first frame kept: slot k starts at anchor + k * period
        self._next_slot = 0
        self._last_kept = -math.inf

    def thinned(self, t: float) -> bool:
        """True for a frame at ``t`` to pass over; False for one to read (then counted as kept)."""
        if not (self.period_s > 0 and isinstance(t, (int, float)) and math.isfinite(t) and t > self._last_kept):
            return False  # every frame at rate 0; a repeated or backward time: the freshness rule's
        if math.isnan(self._anchor):
            self._anchor = float(t)
        slot = math.floor((t - self._anchor) / self.period_s + self.JITTER)
        if slot < self._next_slot:
            return True
        self._next_slot = slot + 1
        self._last_kept = float(t)
        return False


class Reader(abc.ABC):
    """A recording: a fixed number of frames, each read on demand.

    The constructor validates everything that is shared by all frames (paths,
    metadata files, intrinsics) and raises ``SourceError`` on a problem.
    ``read(i)`` raises ``FrameError`` for a single unusable frame; the caller
    skips and counts it.
    """

    path: str
    #: frames are depth images with a camera model, as the execution phase needs (the tracker follows the
    #: site in the image and the servo descends on it); False for point clouds (``io.cloud``)
    camera_images: bool = True

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of depth frames in the recording."""

    @abc.abstractmethod
    def read(self, index: int) -> Frame:
        """Frame ``index`` (0-based, in time order)."""

    def describe(self) -> dict:
        """What the source holds (streams, intrinsics, frame count, IMU, poses)."""
        return {"path": self.path, "frames": len(self)}

    @property
    def n_frames(self) -> int | None:
        """Frames in the source, None for an endless stream (a live camera)."""
        return len(self)

    @property
    def live(self) -> bool:
        """Frames come in real time from a device or another process and may stop coming (a camera,
        a topic, a free-running simulator), so a loop must not block on them past its own deadlines
        (``execution.frame_wait``). False for recordings and lockstep simulators."""
        return False

    def timestamp(self, index: int) -> float:
        """Time of frame ``index`` in seconds, without decoding it (override where cheaper)."""
        return self.read(index).timestamp

    def frames(
        self, max_frames: int | None = None, min_period_s: float = 0.0
    ) -> Iterator[Frame | FrameError | Thinned]:
        """Frames in time order, each index once.

        An unusable frame comes as its FrameError (with ``frame_index`` set), a
        frame ``RateThinning(min_period_s)`` thins comes as ``Thinned`` and is never decoded. A read that
        failed for the process's want of file descriptors or memory (``errors.PROCESS_ERRNOS``) is no frame's
        fault: ``errors.ProcessFault`` is raised, the run stops.
        """
        n = len(self) if max_frames is None else min(len(self), max_frames)
        thinning = RateThinning(min_period_s)
        for i in range(n):
            t = self.timestamp(i)
            if thinning.thinned(t):
                yield Thinned(i, t)
                continue
            try:
                frame = self.read(i)
            except (FrameError, OSError) as exc:
                # out of file descriptors or memory: the run's fault, not this frame's (errors.process_fault)
                fault = process_fault(exc, f"{self.path}: frame {i}")
                if fault is not None:
                    raise fault from None
                if not isinstance(exc, FrameError):
                    raise
                exc.frame_index = i
                yield exc
                continue
            except MemoryError as exc:  # numpy's _ArrayMemoryError: a 31-line traceback at the CLI
                err = FrameError(f"{self.path}: frame {i}: out of memory reading it ({memory_error_text(exc)})")
                err.frame_index = i
                yield err
                continue
            yield frame

    #: the shared lock on a recording folder that ``io.registry.open_source`` holds while it is read
    _folder_lock = None

    def close(self) -> None:
        """Release files or devices, and the folder's read lock. Safe to call twice; a reader that holds
        more overrides it and calls ``super().close()``."""
        lock, self._folder_lock = self._folder_lock, None
        if lock is not None:
            lock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing left to report to
            pass
