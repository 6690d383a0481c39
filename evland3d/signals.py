"""SIGTERM handled like Ctrl-C: the one definition every command and the companion loop use.

systemd, a container stop or ``kill`` send SIGTERM; within :func:`sigterm_as_interrupt` it raises
:class:`Terminated`, a ``KeyboardInterrupt``, so whatever handles Ctrl-C (hold the vehicle, write what
was computed, exit 130) handles it too.
"""

from __future__ import annotations

import contextlib
import signal
import threading


class Terminated(KeyboardInterrupt):
    """SIGTERM (systemd, a container stop): handled exactly like Ctrl-C."""


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises :class:`Terminated` (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated("SIGTERM")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
