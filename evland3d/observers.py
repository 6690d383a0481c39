"""Observers of a run: the hooks the search and landing loops call, and a fan-out to several.

An observer has ``on_skip(frame_index, error)``, ``on_frame(pipeline, frame,
result, committed_now)`` and ``on_landing(now_s, state, controller, info,
color)`` (``diagnostics.collect.RunCollector`` and ``live.LiveView`` are two).
The loops take one observer (their ``collector`` argument); ``combine`` makes
one of several. Observers only read what they are given.
"""

from __future__ import annotations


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
