"""Typed exceptions. The CLI turns every one of these into one line and exit 2."""


class EvlandError(Exception):
    """Base class for errors caused by the user's input or options (never a bug)."""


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
