"""execution.frame_wait: a live source is waited for with idle ticks, read one frame at a time on request
(no read-ahead), its errors raised in the loop's thread; a recording is read as before."""

import threading
import time

import pytest

from evland3d.errors import FrameError, SourceError
from evland3d.execution.frame_wait import IDLE, SlowCallGuard, frames_with_idle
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


# --------------------------------------------------------------------------- #
# SlowCallGuard: a slow call with ticks in the caller's thread
# --------------------------------------------------------------------------- #


def test_a_slow_call_ticks_the_caller_until_it_returns():
    """The call returns only once the caller was ticked three times: the ticks run while it computes,
    in the caller's thread."""
    guard = SlowCallGuard(idle_s=0.01)
    ticked, tick_threads = threading.Event(), set()
    n = {"ticks": 0}

    def tick():
        n["ticks"] += 1
        tick_threads.add(threading.get_ident())
        if n["ticks"] == 3:
            ticked.set()

    def work(x):
        assert ticked.wait(30)  # hang guard
        return x * 2, threading.get_ident()

    value, worker = guard.call(tick, work, 21)
    assert value == 42 and n["ticks"] >= 3 and guard.ticks == n["ticks"]
    assert tick_threads == {threading.get_ident()} and worker != threading.get_ident()
    assert guard.call(tick, lambda: "again") == "again"  # the worker is reused
    guard.close()


def test_a_slow_calls_exception_is_raised_in_the_caller_with_its_type():
    guard = SlowCallGuard(idle_s=0.01)

    def fails():
        raise FrameError("frame 3: no valid depth")

    with pytest.raises(FrameError, match="frame 3"):
        guard.call(lambda: None, fails)
    assert guard.call(lambda: None, lambda: 1) == 1  # and the next call works
    guard.close()


def test_an_abandoned_slow_call_never_answers_a_later_one():
    """Ctrl-C (KeyboardInterrupt) while the caller waits: raised at once; the abandoned call finishes on
    its own worker, and the next call gets a new worker: its answer is its own, never the old one's."""
    guard = SlowCallGuard(idle_s=0.01)
    release = threading.Event()

    def interrupt():
        raise KeyboardInterrupt

    def old():
        assert release.wait(30)
        return "old"

    with pytest.raises(KeyboardInterrupt):
        guard.call(interrupt, old)
    n = {"ticks": 0}

    def tick():  # the old call finishes while the new one runs
        n["ticks"] += 1
        release.set()

    def new():
        assert release.wait(30)
        time.sleep(0.05)  # the old one has answered by now
        return "new"

    assert guard.call(tick, new) == "new"
    guard.close()


def test_the_slow_call_guard_needs_a_positive_tick():
    for bad in (0, -1, float("nan")):
        with pytest.raises(ValueError, match="idle_s"):
            SlowCallGuard(idle_s=bad)
