"""execution.frame_wait: a live source is waited for with idle ticks, read one frame at a time on request
(no read-ahead), its errors raised in the loop's thread; a recording is read as before."""

import threading
import time

import pytest

from evland3d.errors import SourceError
from evland3d.execution.frame_wait import IDLE, frames_with_idle
from evland3d.io.base import Reader


class Stream(Reader):
    """A scripted source: ``script`` is a list of (delay_s before the item, item or an exception)."""

    path = "stream"

    def __init__(self, script, live=True):
        self.script, self._live = script, live
        self.produced = 0  # items the generator has been advanced to
        self.threads = set()

    @property
    def live(self):
        return self._live

    def __len__(self):
        return len(self.script)

    def read(self, index):
        raise TypeError

    def frames(self, max_frames=None, min_period_s=0.0):
        for delay_s, item in self.script:
            self.threads.add(threading.current_thread().name)
            time.sleep(delay_s)
            self.produced += 1
            if isinstance(item, Exception):
                raise item
            yield item


def test_a_stalling_live_source_gives_idle_ticks_and_then_its_frames():
    src = Stream([(0.0, "a"), (0.55, "b"), (0.0, "c")])
    t0 = time.monotonic()
    items = [(item, time.monotonic() - t0) for item in frames_with_idle(src, None, 0.0, idle_s=0.1)]
    names = [i for i, _ in items]
    assert names[0] == "a" and names[-2:] == ["b", "c"]
    idle = [t for i, t in items if i is IDLE]
    assert 2 <= len(idle) <= 6  # 0.55 s at 0.1 s ticks (fewer on a loaded machine, never none)
    assert all(b - a >= 0.09 for a, b in zip(idle, idle[1:]))
    assert src.threads == {"evland3d-frames"}  # read on the worker thread


def test_no_read_ahead_the_source_advances_only_when_the_loop_asks():
    src = Stream([(0.0, "a"), (0.0, "b"), (0.0, "c")])
    it = frames_with_idle(src, None, 0.0, idle_s=0.1)
    assert next(it) == "a"
    time.sleep(0.2)  # the loop works on "a": nothing more is read meanwhile
    assert src.produced == 1
    assert next(it) == "b" and src.produced == 2
    it.close()


def test_the_sources_error_is_raised_in_the_loops_thread():
    src = Stream([(0.0, "a"), (0.2, SourceError("realsense: no frame for 2.0 s (stale stream)"))])
    got = []
    with pytest.raises(SourceError, match="stale stream"):
        for item in frames_with_idle(src, None, 0.0, idle_s=0.05):
            got.append(item)
    assert got[0] == "a" and IDLE in got


def test_a_recording_is_read_directly_without_idle_ticks():
    src = Stream([(0.0, "a"), (0.3, "b")], live=False)
    assert list(frames_with_idle(src, None, 0.0, idle_s=0.05)) == ["a", "b"]
    assert src.threads == {threading.current_thread().name}
