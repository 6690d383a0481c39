"""What every reader provides. Readers are chosen from the source by ``io.registry``."""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass

from evland3d.errors import FrameError, memory_error_text
from evland3d.types import Frame


@dataclass(frozen=True)
class Thinned:
    """A frame passed over unread: it came sooner than the processing period after the last one."""

    index: int
    timestamp: float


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
        frame less than ``min_period_s`` after the last one read comes as
        ``Thinned`` and is never decoded.
        """
        n = len(self) if max_frames is None else min(len(self), max_frames)
        last_t = -math.inf
        for i in range(n):
            t = self.timestamp(i)
            if t - last_t < min_period_s - 1e-3:
                yield Thinned(i, t)
                continue
            last_t = t
            try:
                frame = self.read(i)
            except FrameError as exc:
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
