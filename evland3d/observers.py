"""Observers of a run: the hooks the search and landing loops call, and a fan-out to several.

An observer has ``on_skip(frame_index, error)``, ``on_frame(pipeline, frame,
result, committed_now)`` and ``on_landing(now_s, state, controller, info,
color)`` (``diagnostics.collect.RunCollector`` and ``live.LiveView`` are two).
The loops take one observer (their ``collector`` argument); ``combine`` makes
one of several. Observers only read what they are given.
"""

from __future__ import annotations

import logging


class Observers:
    """Calls every observer's hook in turn, in the order given."""

    def __init__(self, observers: list):
        self.observers = list(observers)

    def on_skip(self, frame_index: int, error: str) -> None:
        for o in self.observers:
            o.on_skip(frame_index, error)

    def on_frame(self, pipeline, frame, result, committed_now: bool = False) -> None:
        for o in self.observers:
            o.on_frame(pipeline, frame, result, committed_now)

    def on_landing(self, now_s: float, state: str, controller, info, color) -> None:
        for o in self.observers:
            o.on_landing(now_s, state, controller, info, color)


def combine(*observers):
    """None when all are None, the one observer when only one is given, else an ``Observers``."""
    present = [o for o in observers if o is not None]
    if not present:
        return None
    return present[0] if len(present) == 1 else Observers(present)


#: skipped frames announced one WARNING each, at most this many; the rest only in the run's record
MAX_SKIP_WARNINGS = 10


class SkipWarnings:
    """The WARNING lines of skipped frames: held until a frame is used, and bounded (``process`` and the
    companion step, ``onboard``: one definition).

    A recording whose every frame is unusable ends in one error line (``SourceError``), not in one warning
    per frame before it; once a frame has been used, the held and the later skips are announced, at most
    ``MAX_SKIP_WARNINGS`` of them, then one line saying the rest are in ``record`` only (frames.jsonl, the
    onboard log). ``log``: the logger of the command's loop.
    """

    def __init__(self, log: logging.Logger, record: str) -> None:
        self.log, self.record = log, record
        self.held: list[tuple[int | None, str]] = []
        self.used = False
        self.shown = 0

    def skipped(self, i: int | None, why: str) -> None:
        """Frame ``i`` (None: its index is in ``why``, or unknown) was skipped for ``why``."""
        if self.used:
            self._show(i, why)
        elif len(self.held) < MAX_SKIP_WARNINGS + 1:
            self.held.append((i, why))

    def frame_used(self) -> None:
        """A frame was used: the held skips are announced now."""
        if not self.used:
            self.used = True
            for i, why in self.held:
                self._show(i, why)
            self.held = []

    def _show(self, i: int | None, why: str) -> None:
        self.shown += 1
        if self.shown <= MAX_SKIP_WARNINGS:
            if i is None:
                self.log.warning("skipping a frame: %s", why)
            else:
                self.log.warning("skipping frame %d: %s", i, why)
        elif self.shown == MAX_SKIP_WARNINGS + 1:
            self.log.warning("more frames skipped: each is recorded in %s", self.record)


class ThinNotes:
    """Frames thinned to ``rate_hz`` (``io.base.RateThinning``): said once, with a WARNING at the first (a
    default that changes the answer), and counted (the summary's "N frames thinned to rate_hz").
    ``process`` and the companion step (``onboard``, ``ros2``, ``simulate``): one definition.
    ``log``: the logger of the command's loop; ``source``: the source as the message names it."""

    def __init__(self, log: logging.Logger, source: str, rate_hz: float) -> None:
        self.log, self.source, self.rate_hz = log, source, rate_hz
        self.count = 0

    def thinned(self, i: int, t: float) -> bool:
        """Frame ``i`` at ``t`` s was thinned; True for the first (announced now)."""
        self.count += 1
        if self.count == 1:
            self.log.warning(
                "%s: frames come faster than rate_hz = %g Hz: thinned to that rate (frame %d, t=%.3f s, "
                "is the first not used); --set rate_hz=0 uses every frame",
                self.source,
                self.rate_hz,
                i,
                t,
            )
        return self.count == 1
