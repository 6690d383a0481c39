"""Waiting for the next frame without going deaf: the onboard loop's frame source with idle ticks.

A live camera can stall (a USB hiccup, the RealSense driver waiting up to
``realsense.timeout_s`` = 2 s before it gives up). While the loop blocks in
the reader nothing polls the link: no HEARTBEAT, and on PX4 no setpoint
stream, so PX4's own offboard-loss failsafe (COM_OF_LOSS_T, 1 s; then
COM_OBL_RC_ACT) would take the vehicle, and ArduPilot in GUIDED would fly the
last velocity on until GUID_TIMEOUT (3 s). Neither is a hold.

:func:`frames_with_idle` is the one place that solves it: for a live source
(``Reader.live``) the reader's ``frames()`` runs on its own thread, one item
at a time and only when the loop asks for it (no read-ahead: a frame is as
fresh as without the thread); when no item came within ``idle_s`` the loop
gets :data:`IDLE` and calls :meth:`~evland3d.execution.companion.CompanionStep.idle`
(poll the link, apply the stale-frame hold), then waits again. Recordings and
lockstep simulators (``live`` False) never stall on the loop and are iterated
directly, so their runs are unchanged.

The same holds for a slow step: on a companion computer one frame through the
pipeline can take longer than PX4's COM_OF_LOSS_T (a large cloud, a loaded
Jetson). :class:`SlowCallGuard` runs such a call on a worker thread and ticks
the caller every ``idle_s`` while it runs (the companion: poll the link, apply
the stale-frame hold), so the link is never silent for longer than a tick,
however long the computation. It is used when the loop runs on wall time
(``CompanionStep(poll_while_computing=True)``); on a lockstep simulator's clock
time stands still while the companion computes and the call runs inline.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Generator

from evland3d.errors import FrameError
from evland3d.io.base import Reader, Thinned
from evland3d.types import Frame

log = logging.getLogger(__name__)

IDLE_TICK_S = 0.1
"""Longest wait for a frame before an idle tick (s): under the PX4 keep-alive period (``keepalive_s``,
0.15 s) and a fifth of ``supervisor.stale_frame_s`` (0.5 s)."""


class Idle:
    """No frame within the idle period: the loop ticks the companion and waits again."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "IDLE"


IDLE = Idle()

_ITEM, _END, _ERROR = "item", "end", "error"


class _OnDemandReader:
    """``reader.frames()`` driven from a worker thread, one item per request (see the module docstring)."""

    def __init__(self, reader: Reader, max_frames: int | None, min_period_s: float):
        self._gen = reader.frames(max_frames, min_period_s)
        self._requests: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()
        self._pending = False
        self._thread = threading.Thread(target=self._run, name="evland3d-frames", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._requests.get():
            try:
                item = next(self._gen)
            except StopIteration:
                self._results.put((_END, None))
                return
            except BaseException as exc:  # noqa: BLE001 - handed to the loop's thread, raised there
                self._results.put((_ERROR, exc))
                return
            self._results.put((_ITEM, item))

    def next(self, timeout_s: float):
        """The next item, :data:`IDLE` after ``timeout_s`` without one; StopIteration at the end."""
        if not self._pending:
            self._requests.put(True)
            self._pending = True
        try:
            kind, value = self._results.get(timeout=timeout_s)
        except queue.Empty:
            return IDLE
        self._pending = False
        if kind == _END:
            raise StopIteration
        if kind == _ERROR:
            raise value
        return value

    def close(self) -> None:
        """No more requests: the worker ends after a read in progress (``reader.close()`` unblocks a live one)."""
        self._requests.put(False)


def frames_with_idle(
    reader: Reader, max_frames: int | None, min_period_s: float, idle_s: float = IDLE_TICK_S
) -> Generator[Frame | FrameError | Thinned | Idle, None, None]:
    """The items of ``reader.frames(max_frames, min_period_s)``, with :data:`IDLE` whenever a live
    source gave nothing for ``idle_s`` seconds (a source that is not ``live``: its items only).
    Exceptions of the reader (e.g. ``SourceError`` for a stale stream) are raised here, in the
    caller's thread."""
    if not (idle_s > 0):
        raise ValueError(f"idle_s must be > 0, got {idle_s!r}")
    if not getattr(reader, "live", False):
        yield from reader.frames(max_frames, min_period_s)
        return
    feed = _OnDemandReader(reader, max_frames, min_period_s)
    try:
        while True:
            try:
                item = feed.next(idle_s)
            except StopIteration:
                return
            yield item
    finally:
        feed.close()


class SlowCallGuard:
    """Run ``fn(*args)`` on one long-lived worker thread and call ``on_tick()`` every ``idle_s`` seconds
    until it returns (see the module docstring). The result, or the exception (BaseException
    included), comes back in the caller's thread; anything raised in the caller while it waits (Ctrl-C,
    SIGTERM as KeyboardInterrupt, an error in ``on_tick``) is raised at once, and the call is abandoned:
    its worker (a daemon thread) finishes it alone and ends, and the next call gets a new worker, so an
    abandoned result is never taken for a later call's. One call at a time; not re-entrant. ``on_tick``
    runs in the caller's thread: the call must not touch what ``on_tick`` touches (the companion: the
    pipeline on the worker, the link on the caller).
    """

    def __init__(self, idle_s: float = IDLE_TICK_S, name: str = "evland3d-step"):
        if not (idle_s > 0):
            raise ValueError(f"idle_s must be > 0, got {idle_s!r}")
        self.idle_s = float(idle_s)
        self._name = name
        self._worker: tuple[queue.Queue, queue.Queue] | None = None  # (requests, results) of the live worker
        self.ticks = 0  # ticks given so far (diagnostics, tests)

    @staticmethod
    def _run(requests: queue.Queue, results: queue.Queue) -> None:
        while True:
            job = requests.get()
            if job is None:
                return
            fn, args = job
            try:
                results.put((_ITEM, fn(*args)))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread, raised there
                results.put((_ERROR, exc))

    def call(self, on_tick, fn, *args):
        """``fn(*args)``, with ``on_tick()`` every ``idle_s`` while it runs."""
        if self._worker is None:
            self._worker = (queue.Queue(), queue.Queue())
            threading.Thread(target=self._run, args=self._worker, name=self._name, daemon=True).start()
        requests, results = self._worker
        requests.put((fn, args))
        done = False
        try:
            while True:
                try:
                    kind, value = results.get(timeout=self.idle_s)
                except queue.Empty:
                    self.ticks += 1
                    on_tick()
                    continue
                done = True
                if kind == _ERROR:
                    raise value
                return value
        finally:
            if not done:  # abandoned: this worker ends after its call, the next call gets a new one
                self.close()

    def close(self) -> None:
        """The worker ends after a call in progress."""
        if self._worker is not None:
            self._worker[0].put(None)
            self._worker = None
