"""What every reader provides. Readers are chosen from the source by ``io.registry``."""
from __future__ import annotations

import abc

from collections.abc import Iterator

from evland3d.errors import FrameError
from evland3d.types import Frame


class Reader(abc.ABC):
    """A recording: a fixed number of frames, each read on demand.

    The constructor validates everything that is shared by all frames (paths,
    metadata files, intrinsics) and raises ``SourceError`` on a problem.
    ``read(i)`` raises ``FrameError`` for a single unusable frame; the caller
    skips and counts it.
    """

    path: str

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

    def frames(self, max_frames: int | None = None) -> Iterator[Frame | FrameError]:
        """Frames in time order; an unusable frame comes as its FrameError, in its place."""
        n = len(self) if max_frames is None else min(len(self), max_frames)
        for i in range(n):
            try:
                yield self.read(i)
            except FrameError as exc:
                exc.frame_index = i
                yield exc

    def close(self) -> None:
        """Release files or devices (no-op for most readers)."""
