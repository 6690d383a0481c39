"""SIGTERM, SIGHUP and the other stop signals handled like Ctrl-C: the one definition every command and the
companion loop use.

systemd, a container stop or ``kill`` send SIGTERM; a closed terminal or a dropped SSH session sends
SIGHUP; Ctrl-\\ sends SIGQUIT; SIGUSR1 / SIGUSR2 mean nothing here, and their default action (like
SIGQUIT's) ended the process at once, the vehicle on its last setpoint. Within :func:`sigterm_as_interrupt`
each (:data:`STOP_SIGNALS`) raises :class:`Terminated`, a ``KeyboardInterrupt``, so whatever handles Ctrl-C
(hold the vehicle, write what was computed, exit 130) handles it too.

A library can turn the ``KeyboardInterrupt`` into another exception (a C extension being imported
reports "ImportError: initialization failed"); :func:`interrupted_by` says which signal arrived in
the block, so the CLI still ends such a run as interrupted (exit 130), not with a traceback.

Only the first stop signal raises; later ones find the run stopping and are noted only. Work an
exception must not cut in two (numba's compilation, the companion's final hold) runs in
:func:`deferred`: a signal arriving there is raised when it ends. After the command's work the
process entry point keeps a handler until it exits (``sigterm_as_interrupt(until_exit=True)``): a late signal
exits 130 too, never the signal's own 143.

:func:`run_stoppable` is the whole of that for a process: the entry point (``evland3d/__main__.py``) calls
it first, before the command line and its libraries are imported, so a stop signal from then to the
process's end is exit 130 with one line, never a traceback or the signal's default action.
"""

from __future__ import annotations

import _thread
import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

#: the signals that stop a run like Ctrl-C (SIGINT keeps Python's own KeyboardInterrupt): every signal a
#: person or a supervisor sends whose default action ends the process (``__main__`` holds the same ones)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2)

_received: list[str] = []


class Terminated(KeyboardInterrupt):
    """A stop signal other than SIGINT (systemd, a container stop, a closed terminal, Ctrl-\\, ``kill -USR1``):
    handled exactly like Ctrl-C.

    ``str(exc)`` is the signal's name ("SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2").
    """


def stop_name(exc: KeyboardInterrupt) -> str:
    """What an interrupt stands for, for a log line: the signal's name (:class:`Terminated`), else "Ctrl-C"."""
    return str(exc) if isinstance(exc, Terminated) else "Ctrl-C"


#: why a run stopped, by its stop signal, for the records' ``ended_by`` (a closed terminal is no operator's stop)
_STOP_REASONS = {
    "Ctrl-C": "stopped by the operator",
    "SIGTERM": "stopped by the system (systemd, a container stop, kill)",
    "SIGHUP": "the terminal closed (a dropped SSH session, a closed window)",
    "SIGQUIT": "quit from the keyboard (Ctrl-\\) or kill -QUIT",
    "SIGUSR1": "a user signal (kill -USR1), which means nothing to evland3d",
    "SIGUSR2": "a user signal (kill -USR2), which means nothing to evland3d",
}


def stop_reason(exc: KeyboardInterrupt) -> str:
    """The interrupt for a record: "Ctrl-C: stopped by the operator", "SIGHUP: the terminal closed (...)"."""
    name = stop_name(exc)
    return f"{name}: {_STOP_REASONS.get(name, 'stopped')}"


def interrupted_outcome(stopped_by: str, t_s: float) -> tuple[str, str]:
    """``(outcome, reason)`` of a simulated run a stop signal ended at simulated time ``t_s``:
    ``("interrupted", "SIGTERM at t=3.2 s")``. Its result file (``simulate``'s landing.json,
    ``sitl``'s sitl.json) also says ``"interrupted": true`` (false when the run ended by itself)."""
    return "interrupted", f"{stopped_by} at t={t_s:.1f} s"


def interrupted_by() -> str | None:
    """The name of the first stop signal (SIGINT included) received inside the current block, else None."""
    return _received[0] if _received else None


class _State:
    """The handlers' state in the current :func:`sigterm_as_interrupt` block."""

    raised = False  # a stop signal was raised in the block: the run is stopping, later ones are noted only
    deferring = 0  # depth of :func:`deferred` sections
    blocks = 0  # depth of :func:`sigterm_as_interrupt` blocks
    pending: str | None = None  # a stop signal that arrived in a deferred section, raised at its end
    last: KeyboardInterrupt | None = None  # the exception the handler raised last (see _unraisable)
    resend: int | None = None  # a stop signal Python ignored in a callback, to be sent again (_unraisable)
    outer: list[list[str]] = []  # the enclosing blocks' stop signals, innermost last (raise_if_swallowed)


def _stop_exception(name: str) -> KeyboardInterrupt:
    return KeyboardInterrupt() if name == "SIGINT" else Terminated(name)


def _on_signal(signum, frame):
    """SIGINT and the :data:`STOP_SIGNALS`: the first raises (at once, or at the end of a :func:`deferred` section);
    later ones, while the run stops (the hold, the results, the summary), are noted and never cut it short."""
    name = signal.Signals(signum).name
    _received.append(name)
    if _State.raised:
        return
    if _State.deferring:
        if _State.pending is None:
            _State.pending = name
        return
    _State.raised, _State.resend = True, None
    _State.last = _stop_exception(name)
    raise _State.last


def _unraisable(unraisable) -> None:
    """``sys.unraisablehook`` within :func:`sigterm_as_interrupt`: the handler's exception raised inside a
    callback whose exceptions Python ignores (a weakref callback, ``__del__``, numba's ctypes callbacks)
    printed "Exception ignored in: ..." and was lost (``inspect`` went on to exit 0). It is sent again
    instead, from a thread (raised here, in the hook, it would be ignored too), to be raised where the
    interrupted code runs once the callback is done; a block that ends before it is sent raises it at
    its end (:func:`sigterm_as_interrupt`: the run's last ``__del__``, then the process gone first, lost
    the signal and exited 0). Any other exception goes to the previous hook."""
    exc = unraisable.exc_value
    if exc is not None and exc is _State.last:
        _State.last, _State.raised = None, False
        signum = signal.SIGINT if type(exc) is KeyboardInterrupt else signal.Signals[str(exc)]
        _State.resend = signum
        threading.Thread(target=_send_again, args=(signum,), name="evland3d-signal", daemon=True).start()
        return
    _previous_unraisablehook(unraisable)


def _send_again(signum: int) -> None:
    time.sleep(RESEND_AFTER_S)  # the callback and the hook are done by then: raised in the code they interrupted
    if _State.resend == signum:  # not raised yet, not raised by the block's end
        _thread.interrupt_main(signum)


#: how long after an ignored stop signal it is sent again (s)
RESEND_AFTER_S = 0.02

_previous_unraisablehook = sys.unraisablehook


@contextlib.contextmanager
def deferred():
    """A section no stop signal interrupts: one arriving inside is recorded, the section finishes, then
    it is raised (:class:`Terminated` or ``KeyboardInterrupt``) as if it had arrived just after.

    For work an exception must not cut in two: numba's compilation (its ctypes callbacks would swallow
    the ``KeyboardInterrupt``, the signal lost or the kernel left half-compiled), the companion's final
    hold. Outside :func:`sigterm_as_interrupt` SIGINT is deferred too (SIGTERM keeps its own action).
    Main thread only; elsewhere (where no handler runs) a no-op. Nested sections raise at the outermost end.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    install = _State.deferring == 0 and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if install:
        signal.signal(signal.SIGINT, _on_signal)
    _State.deferring += 1
    try:
        yield
    finally:
        _State.deferring -= 1
        if install:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        if _State.deferring == 0 and _State.pending is not None:
            name, _State.pending = _State.pending, None
            _State.raised = _State.blocks > 0  # outside every block nothing is stopping afterwards
            raise _stop_exception(name)


@contextlib.contextmanager
def sigterm_as_interrupt(until_exit: bool = False):
    """Within the block, the :data:`STOP_SIGNALS` raise :class:`Terminated` and SIGINT ``KeyboardInterrupt``,
    each noted for :func:`interrupted_by` (main thread only; elsewhere a no-op).

    Only the first stop signal of the block raises: later ones arrive while the run is already stopping
    (holding the vehicle, writing what was computed) and are noted only, so a second Ctrl-C or a
    burst of SIGTERMs never cuts the hold or the results short.

    ``until_exit`` (the process's entry point): after the block a stop signal exits 130 at once, until
    the process ends, instead of the signal's default action (SIGTERM: 143, no message); ignored
    signals (nohup, a background job's SIGINT) stay ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    outer = list(_received)
    outer_raised = _State.raised
    # an enclosing block's signals are the run's; before the outermost block they are no run's (an earlier one's)
    _State.outer.append(outer if _State.blocks > 0 else [])
    _received.clear()
    _State.raised = False
    _State.blocks += 1
    global _previous_unraisablehook
    previous_hook = sys.unraisablehook
    if previous_hook is not _unraisable:
        _previous_unraisablehook = previous_hook
        sys.unraisablehook = _unraisable
    # an ignored one stays ignored: `nohup evland3d onboard ...` over SSH must outlive the dropped connection
    # (a SIGHUP ended the landing with exit 130 after the hold, h14)
    previous = {s: signal.signal(s, _on_signal) for s in STOP_SIGNALS if signal.getsignal(s) is not signal.SIG_IGN}
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:  # only where Ctrl-C would raise KeyboardInterrupt anyway
        signal.signal(signal.SIGINT, _on_signal)
    body_raised = False
    try:
        yield
    except BaseException:
        body_raised = True
        raise
    finally:
        resend, _State.resend = _State.resend, None  # a signal ignored in a callback, not sent again yet
        previous[signal.SIGINT] = previous_int
        for s, handler in previous.items():
            if until_exit and handler is not signal.SIG_IGN:
                handler = _exit_130  # one atomic swap: no moment with the default action
            if s != signal.SIGINT or until_exit or previous_int is signal.default_int_handler:
                signal.signal(s, handler)
        _State.blocks -= 1
        _State.outer.pop()
        # a nested block's stop is the enclosing run's too; after the outermost block nothing is stopping
        _State.raised = (outer_raised or _State.raised) if _State.blocks > 0 else False
        _received[:] = outer + _received
        sys.unraisablehook = previous_hook
        if resend is not None and not body_raised:  # the block's work ended first: the signal stops it here
            _State.raised = _State.blocks > 0  # the enclosing block is stopping now: later signals noted only
            raise _stop_exception(signal.Signals(resend).name)


def raise_if_swallowed() -> None:
    """Raise again the first stop signal of the current block when the run's work goes on after it: a library
    caught its ``KeyboardInterrupt`` (an optional import whose C extension reported "initialization failed",
    taken as the module being absent) and the run went on as if nothing came. Called where a run's work goes
    on, at each frame (``process``'s frame loop, the companion step), never while a run stops (its hold, its
    results: they run after the frame loop). Main thread only; a no-op outside a block, in a deferred section
    (its signal is raised at its end) and when no stop signal came."""
    came = _received or next((names for names in reversed(_State.outer) if names), None)
    if came and _State.blocks > 0 and not _State.deferring and threading.current_thread() is threading.main_thread():
        _State.raised = True
        raise _stop_exception(came[0])


#: what a stop signal leaves on stderr when the command said nothing more specific
INTERRUPTED_LINE = "evland3d: interrupted"
#: the exit status of a run a stop signal ended (128 + SIGINT, whichever signal it was)
EXIT_INTERRUPTED = 130


def run_stoppable(command: Callable[[], int], until_exit: bool = False) -> int:
    """``command()`` within :func:`sigterm_as_interrupt`, a stop signal at any moment of it ending the run
    as :data:`EXIT_INTERRUPTED` with one line on stderr, never a traceback.

    Any moment: inside ``command`` (its imports, the parser's build, before the command's own handling),
    while the handlers are installed or removed (``with`` itself, where no code of the command can catch
    it) and when a library turned the ``KeyboardInterrupt`` into another exception (:func:`interrupted_by`).
    The command's own line ("evland3d: interrupted after 12 frames") stays the only one: a signal after it
    is noted only. Any other exception is a bug and keeps its traceback. ``until_exit``: as for
    :func:`sigterm_as_interrupt` (the process's entry point)."""
    try:
        with sigterm_as_interrupt(until_exit=until_exit):
            try:
                return command()
            except KeyboardInterrupt:
                raise
            except Exception:
                if interrupted_by() is None:  # asked inside the block: this run's signals only
                    raise
    except KeyboardInterrupt:
        pass
    try:
        sys.stderr.write(INTERRUPTED_LINE + "\n")
        sys.stderr.flush()
    except Exception:  # noqa: BLE001, S110 - a closed stderr: the exit status says it all the same
        pass
    return EXIT_INTERRUPTED


def _exit_130(signum, frame):
    """A stop signal after the command's work (results written, vehicle held): exit 130 at once."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001, S110 - a closed pipe, a re-entrant flush: exit all the same
            pass
    os._exit(EXIT_INTERRUPTED)
