"""SIGTERM and SIGHUP handled like Ctrl-C: the one definition every command and the companion loop use.

systemd, a container stop or ``kill`` send SIGTERM; a closed terminal or a dropped SSH session sends
SIGHUP. Within :func:`sigterm_as_interrupt` either raises :class:`Terminated`, a ``KeyboardInterrupt``,
so whatever handles Ctrl-C (hold the vehicle, write what was computed, exit 130) handles it too.

A library can turn the ``KeyboardInterrupt`` into another exception (a C extension being imported
reports "ImportError: initialization failed"); :func:`interrupted_by` says which signal arrived in
the block, so the CLI still ends such a run as interrupted (exit 130), not with a traceback.
"""

from __future__ import annotations

import contextlib
import signal
import threading

#: the signals that stop a run like Ctrl-C (SIGINT keeps Python's own KeyboardInterrupt)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)

_received: list[str] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (systemd, a container stop, a closed terminal): handled exactly like Ctrl-C.

    ``str(exc)`` is the signal's name ("SIGTERM", "SIGHUP").
    """


def stop_name(exc: KeyboardInterrupt) -> str:
    """What an interrupt stands for, for a log line: "SIGTERM" or "SIGHUP" (:class:`Terminated`), else "Ctrl-C"."""
    return str(exc) if isinstance(exc, Terminated) else "Ctrl-C"


def interrupted_outcome(stopped_by: str, t_s: float) -> tuple[str, str]:
    """``(outcome, reason)`` of a simulated run a stop signal ended at simulated time ``t_s``:
    ``("interrupted", "SIGTERM at t=3.2 s")``. Its result file (``simulate``'s landing.json,
    ``sitl``'s sitl.json) also says ``"interrupted": true`` (false when the run ended by itself)."""
    return "interrupted", f"{stopped_by} at t={t_s:.1f} s"


def interrupted_by() -> str | None:
    """The name of the first stop signal (SIGINT included) received inside the current block, else None."""
    return _received[0] if _received else None


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM and SIGHUP raise :class:`Terminated` and SIGINT ``KeyboardInterrupt``,
    each noted for :func:`interrupted_by` (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        name = signal.Signals(signum).name
        _received.append(name)
        raise Terminated(name)

    def interrupt(signum, frame):
        _received.append("SIGINT")
        raise KeyboardInterrupt

    outer = list(_received)
    _received.clear()
    previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:  # only where Ctrl-C would raise KeyboardInterrupt anyway
        signal.signal(signal.SIGINT, interrupt)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if previous_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, previous_int)
        _received[:] = outer + _received
