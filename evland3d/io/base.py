"""What every reader provides. Readers are chosen from the source by ``io.registry``."""
from __future__ import annotations

import abc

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

    def __iter__(self):
        for i in range(len(self)):
            yield i
