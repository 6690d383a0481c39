"""Typed exceptions. The CLI turns every one of these into one line and exit 2."""

import errno
import os
import re
import resource  # here, not where it is used: importing it needs a file descriptor (process_fault)

#: the longest message an error carries: a path of 50 MB named in a depth.txt made a 52 MB error line
#: (and log record); a longer one keeps its head and tail around a note of what was cut
MAX_MESSAGE_CHARS = 2000


def bounded_message(text: str) -> str:
    """``text`` cut to at most about ``MAX_MESSAGE_CHARS``: its start and end kept, the middle counted."""
    if len(text) <= MAX_MESSAGE_CHARS:
        return text
    head, tail = MAX_MESSAGE_CHARS * 2 // 3, MAX_MESSAGE_CHARS // 4
    return f"{text[:head]}... [{len(text) - head - tail} characters cut] ...{text[-tail:]}"


class EvlandError(Exception):
    """Base class for errors caused by the user's input or options (never a bug).

    Its message is bounded (``bounded_message``), whatever user data it quotes. ``onboard_summary``: the
    summary of the onboard run it ended (``onboard.run_onboard``), for the line printed before it;
    ``flight_result``: the ``FlightOutcome`` of the simulated flight whose landing.json it kept from being written
    whole (``sim.runner.simulate_flight``), for the same."""

    onboard_summary: dict | None = None
    flight_result: object | None = None

    def __init__(self, *args):
        if args and isinstance(args[0], str):
            args = (bounded_message(args[0]), *args[1:])
        super().__init__(*args)


class ConfigError(EvlandError):
    """A configuration key is unknown, has the wrong type or an invalid value."""


class SourceError(EvlandError):
    """A recording cannot be opened at all: missing path, unknown layout, bad metadata.

    Raised before any frame is processed; the run cannot start.
    """


class FrameError(EvlandError):
    """One frame of a recording is unusable (undecodable file, wrong size, bad values).

    Raised by a reader's ``read(i)``; the pipeline skips the frame, logs it and
    counts it, and the run goes on.
    """


class OutputError(EvlandError):
    """The output folder or one of its files cannot be written."""


class OutputGone(OutputError):
    """An output file or run folder was removed, moved or replaced while the run wrote it (``outputs``): what
    was written there is not where the run said it would be."""


class ProcessFault(EvlandError):
    """The process ran out of something every read needs (file descriptors, the system's open files,
    memory): a fault of the run, never of the file it was reading (``process_fault``)."""


#: the errors of a read that are the process's, never the file's: said as what ran out, and how to give more
PROCESS_ERRNOS = {
    errno.EMFILE: "this process ran out of file descriptors",
    errno.ENFILE: "the system ran out of open files",
    errno.ENOMEM: "the system ran out of memory",
}


def process_fault(exc: BaseException, where: str = "") -> ProcessFault | None:
    """The ``ProcessFault`` when ``exc`` is, or was raised while handling (its ``__cause__`` / ``__context__``:
    a reader's ``raise FrameError(...) from None`` keeps the ``OSError`` there), an ``OSError`` of
    ``PROCESS_ERRNOS``; else None. ``where``: the file or frame being read, for the line ("": none, the
    command line's last resort for one raised anywhere else, an import too).

    A frame's read that ran out of file descriptors (``ulimit -n 12``) was "cannot read the depth image (Too
    many open files) (and 9 more unusable frames)": the recording blamed for the process's limit."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        number = os_error_number(cur)
        if number in PROCESS_ERRNOS:
            what = f"{PROCESS_ERRNOS[number]} ({os.strerror(number)}"
            if number == errno.EMFILE:
                soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
                what += f"; ulimit -n is {soft}): raise it (ulimit -n 4096)"
            else:
                what += ")"
            if not where:
                return ProcessFault(f"{what}; the run stops")
            return ProcessFault(f"{where}: cannot be read: {what}; no fault of the recording, the run stops")
        cur = cur.__cause__ or cur.__context__
    return None


_RUST_OS_ERROR = re.compile(r"\(os error (\d+)\)")


def os_error_number(exc: BaseException) -> int | None:
    """The errno of an ``OSError``: its ``errno``, or, from a Rust library (the Foxglove SDK's "Too many open
    files (os error 24)", no errno set), the number its message ends with; else None."""
    if not isinstance(exc, OSError):
        return None
    if exc.errno is not None:
        return exc.errno
    found = _RUST_OS_ERROR.search(str(exc))
    return int(found[1]) if found else None


def memory_error_text(exc: MemoryError) -> str:
    """A MemoryError in one line: numpy's "Unable to allocate 1.07 GiB for an array with shape ..." cut short."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else "MemoryError"
    return text.split(" for an array")[0]
