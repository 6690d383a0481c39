"""Typed exceptions. The CLI turns every one of these into one line and exit 2."""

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
    summary of the onboard run it ended (``onboard.run_onboard``), for the line printed before it."""

    onboard_summary: dict | None = None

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


def memory_error_text(exc: MemoryError) -> str:
    """A MemoryError in one line: numpy's "Unable to allocate 1.07 GiB for an array with shape ..." cut short."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else "MemoryError"
    return text.split(" for an array")[0]
