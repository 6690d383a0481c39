"""The process's entry point: ``python -m evland3d`` and the ``evland3d`` console script (``main``).

The stop signals are held from the first line and handled next (``evland3d.signals`` needs the standard
library only), before the command line, numpy, Open3D and the rest are imported: a SIGINT, SIGTERM,
SIGHUP (or another of ``evland3d.signals.STOP_SIGNALS``) at any moment from here to the process's end
is exit 130 with one line, never a traceback or the signal's own 143 / 129. Before this line only the
interpreter's own start-up runs (RELIABILITY.md).
"""

# the interpreter's own signal module, loaded at its start (``signal`` itself takes ~1 ms to import)
import _signal

#: the signals held from here: SIGINT and ``evland3d.signals.STOP_SIGNALS`` (a test pins the two lists as one)
HELD_SIGNALS = (_signal.SIGINT, _signal.SIGTERM, _signal.SIGHUP, _signal.SIGQUIT, _signal.SIGUSR1, _signal.SIGUSR2)
#: a stop signal in the moments before ``evland3d.signals`` is imported is held (noted), then sent again
#: within its handlers; an ignored one (nohup) stays ignored
_held: list[int] = []
_before = {
    s: _signal.signal(s, lambda signum, frame: _held.append(signum))
    for s in HELD_SIGNALS
    if _signal.getsignal(s) is not _signal.SIG_IGN
}

# logging while the stop signals are only held: a KeyboardInterrupt inside its lastResort handler's construction
# (listed for shutdown, no lock yet) made logging's atexit callback print a traceback after "interrupted"
import logging  # noqa: E402, F401
import signal  # noqa: E402 - after the stop signals are held
from typing import NoReturn  # noqa: E402

from evland3d.signals import EXIT_INTERRUPTED, INTERRUPTED_LINE, run_stoppable  # noqa: E402


def _command() -> int:
    if _held:  # arrived before the handlers: raised here, within them
        signal.raise_signal(_held[0])
    import os
    import sys

    try:
        os.getcwd()
    except FileNotFoundError:  # Open3D's loader then died with only "Intel oneMKL FATAL ERROR: Cannot load ..."
        sys.stderr.write("evland3d: error: the current folder no longer exists (it was removed): cd to another one\n")
        return 2
    from evland3d.outputs import standard_streams

    standard_streams()  # fd 1 or 2 closed or full (nohup, a service manager) is no fault
    from evland3d.cli import run  # the heavy imports: within the handlers

    return run(None)


def main() -> NoReturn:
    """Run the command line of ``sys.argv``; never returns (exits with the command's status)."""
    import sys

    try:
        # SIGINT as it was: sigterm_as_interrupt takes it only where it is Python's own (a KeyboardInterrupt
        # until then, caught below). The other stop signals keep the holding handler until sigterm_as_interrupt
        # installs its own over it: put back to their default action here, one arriving before that ended
        # the process with 143 and no line (seen at 4 ms under load)
        if _signal.SIGINT in _before:
            signal.signal(signal.SIGINT, _before[_signal.SIGINT])
        code = run_stoppable(_command, until_exit=True)
    except KeyboardInterrupt:  # SIGINT in the few microseconds between the two
        sys.stderr.write(INTERRUPTED_LINE + "\n")
        code = EXIT_INTERRUPTED
    _end(code)


def _end(code: int) -> NoReturn:
    """Exit with ``code`` once the run's own clean-up is done (results written, vehicle held, files closed).

    What is left is the interpreter's finalisation: about 0.6-1 s of Open3D's and numba's native
    destructors, during which CPython has restored every signal's default action (``_PySignal_Fini``), so
    a SIGTERM there ended the process with 143 and no line although ``sigterm_as_interrupt(until_exit=True)``
    promises 130; and a library a signal interrupted mid-initialisation can fail in it (Open3D, stopped
    0.9 s into its import, ended the process with status 1). So the exit handlers run here, with the
    stop-signal handler still in place (a late signal: 130 at once), the streams are flushed, and the
    process ends without the native destructors."""
    import atexit
    import os
    import sys

    atexit._run_exitfuncs()  # logging's flush, multiprocessing's and the libraries' own exit handlers
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # a full, closed or missing stream: nothing to keep
            pass
    os._exit(code)


if __name__ == "__main__":
    main()
