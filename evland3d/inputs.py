"""The one way an input file is checked and read: what it is, said in one line, and a read that is bounded.

- ``file_problem(path)`` says why ``path`` is not a regular file that can be read: "not found",
  "broken symbolic link", "is a folder", "is a FIFO (named pipe)", "cannot be accessed
  (Permission denied)" (a folder on the way that cannot be searched), "symbolic link loop" (a link
  that leads back to itself: ELOOP; "runs through a symbolic link loop (DIR)" for one on the way), "is not
  a valid path" (a NUL character in it); None for a regular file.
  ``pathlib``'s ``is_file``/``exists`` raise ``PermissionError`` in the last case instead.
- ``read_bounded(path, limit)`` reads at most ``limit + 1`` bytes. A FIFO or a socket is refused
  before it is opened (opening a FIFO blocks until something writes to it: a hang); a character
  device is read like a file (``/dev/null`` is empty, ``/dev/zero`` is cut at the limit).

Both raise or return plain text; each caller wraps it in its own typed error (``SourceError``,
``ConfigError``, ``LinkError``) naming the file.

- ``decode_text(raw)``: every text input is decoded by it (UTF-8, or one line saying what it is instead).
- ``loads_json(text)``: every JSON input is parsed by it, refusing a key given twice (``DuplicateKey``).
- ``FolderLock(path, exclusive)``: an ``flock`` on a folder's own descriptor (no file is created in it:
  an input is never modified). Every reader of a recording folder holds it shared while it reads
  (``io/registry.open_source``); a run folder (``outputs.RunFolder``: ``simulate --record``) holds it
  exclusive, so a recording is never rewritten under a running reader, nor read while it is written.
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
from pathlib import Path
from typing import Any


class InputProblem(Exception):
    """Why a file cannot be read (one line, without the path).

    ``cause``: the system's reason when opening or reading failed ("Permission denied"), None when the
    path is not a regular file (the message then says what it is).
    """

    def __init__(self, message: str, cause: str | None = None):
        super().__init__(message)
        self.cause = cause


NUL_IN_PATH = "is not a valid path (it holds a NUL character)"
#: a symbolic link that leads back to itself (``ln -s loop loop``): the system's ELOOP, "Too many levels of
#: symbolic links", said as what it is (neither "not found" nor "dangling": the link's target is no file)
SYMLINK_LOOP = "symbolic link loop (it leads back to itself)"


def symlink_loop(path: str | os.PathLike) -> str | None:
    """``SYMLINK_LOOP`` when ``path`` itself is a link that leads back to itself, "runs through a symbolic link
    loop (DIR)" when a folder on the way is, else None (also when the path is fine or fails otherwise)."""
    p = Path(path)
    try:
        os.stat(p)
        return None
    except OSError as exc:
        if exc.errno != errno.ELOOP:
            return None
    except ValueError:
        return None
    for q in reversed(p.parents):
        try:
            os.stat(q)
        except OSError as exc:
            if exc.errno == errno.ELOOP and q != Path("."):
                return f"runs through a symbolic link loop ({q})"
            return None
    return SYMLINK_LOOP


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def kind_problem(mode: int) -> str | None:
    """What is wrong with a file of ``st_mode`` ``mode`` as an input, else None (regular file)."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "is a folder"
    if stat.S_ISFIFO(mode):
        return "is a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "is a socket"
    return "is a device"


def file_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` is not a readable regular file (module docstring), or None."""
    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        try:
            if os.path.islink(p):
                return f"broken symbolic link (points to {os.readlink(p)})"
        except OSError:
            pass
        return "not found"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return symlink_loop(p) or f"cannot be accessed ({_why(exc)})"
        return f"cannot be accessed ({_why(exc)})"
    except ValueError:  # the system cannot even be asked: a NUL byte in the path
        return NUL_IN_PATH
    return kind_problem(mode)


def present(path: str | os.PathLike) -> bool:
    """Whether an optional input is there: False when nothing is, True for a regular file.

    Anything else (a folder, a dangling link, a FIFO, a device, a path that cannot be searched)
    raises ``InputProblem``: something that is there but unreadable must not be taken for absent.
    """
    why = file_problem(path)
    if why is None:
        return True
    if why == "not found":
        return False
    raise InputProblem(why)


def read_bounded(path: str | os.PathLike, limit: int) -> bytes:
    """At most ``limit + 1`` bytes of ``path`` (the caller refuses more); ``InputProblem`` if it cannot be read.

    Opened non-blocking and checked on the open descriptor, so a FIFO is refused without waiting
    for a writer, whatever the path pointed to when it was looked at.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except ValueError:
        raise InputProblem(NUL_IN_PATH) from None
    except OSError as exc:
        why = file_problem(path)
        if why is not None and (why.startswith(("is a", "broken")) or why == SYMLINK_LOOP):
            raise InputProblem(why) from None  # e.g. a socket, which cannot be opened at all (ENXIO)
        raise InputProblem(why or f"cannot read ({_why(exc)})", _why(exc)) from None
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode) or stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
            raise InputProblem(kind_problem(mode) or "not a file")
        os.set_blocking(fd, True)
        chunks, n = [], 0
        while n <= limit:
            chunk = os.read(fd, min(limit + 1 - n, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            n += len(chunk)
        return b"".join(chunks)
    except OSError as exc:
        raise InputProblem(f"cannot read ({_why(exc)})", _why(exc)) from None
    finally:
        os.close(fd)


#: byte-order marks of UTF-16 text (Windows editors' "Unicode"); UTF-32's begin with the same two bytes
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")


def decode_text(raw: bytes) -> str:
    """The text of the bytes of a text input file: UTF-8 (a leading UTF-8 byte-order mark dropped), or
    ``InputProblem`` saying what it is: "UTF-16 text; save it as UTF-8", or "not UTF-8 text (byte 0xe9 at
    line 1); save it as UTF-8" (the first byte that is not UTF-8, and its line).

    The one decoding of every text file a reader or the config reads (``io.common.read_text_bounded``,
    ``config``): a Latin-1 or UTF-16 ``depth.txt`` said "cannot read (UnicodeDecodeError)", which reads
    like an I/O failure, and the config reader gave Python's codec words.
    """
    if raw.startswith(_UTF16_BOMS):
        raise InputProblem("UTF-16 text; save it as UTF-8")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        before = raw[: exc.start]
        line = before.count(b"\n") + before.count(b"\r") - before.count(b"\r\n") + 1  # \n, \r\n or \r
        raise InputProblem(f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at line {line}); save it as UTF-8") from None


def printable(text: str) -> str:
    """``text`` (a path or a name made from one) with bytes that are not UTF-8 shown as ``\\xff``.

    A path read from the command line or a folder may hold such bytes (Python holds them as lone
    surrogates, which cannot be encoded: a plot title, an HTML report or a UTF-8 file refuses them).
    """
    return os.fsencode(text).decode("utf-8", "backslashreplace")


def one_line(text: str) -> str:
    """``text`` (an error message) on one line: control characters (a newline or a carriage return in a
    path the user gave) shown escaped (``\\n``, ``\\r``, ``\\x1b``), so an error is always one line.

    :func:`evland3d.cli.main` and the parser's error print every message through it: the one place."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() or c == " " else c.encode("unicode_escape").decode("ascii") for c in text)


#: a number as a user types one: ASCII digits (grouped by "_" as Python and a config file's YAML read them:
#: "1_000" is 1000), an optional sign, point and exponent. Python's float() and int() also take other
#: scripts' digits ("١" is 1, "１" full-width), which a --set value or a config file does not
_DIGITS = r"[0-9](?:_?[0-9])*"
_PLAIN_INT = re.compile(rf"\s*[+-]?{_DIGITS}\s*")
_PLAIN_NUMBER = re.compile(rf"\s*[+-]?(?:{_DIGITS}(?:\.(?:{_DIGITS})?)?|\.{_DIGITS})(?:[eE][+-]?{_DIGITS})?\s*")
_NOT_FINITE = re.compile(r"\s*[+-]?(?:inf|infinity|nan)\s*", re.IGNORECASE)


def plain_number(text: str) -> float | None:
    """``text`` as a float when it is written as a plain decimal number (``4e-2``, ``-1.5``, ``.5``) or
    as inf / nan (which the caller's range check then names), else None."""
    if _PLAIN_NUMBER.fullmatch(text) or _NOT_FINITE.fullmatch(text):
        return float(text)
    return None


def plain_int(text: str) -> int | None:
    """``text`` as an int when written in ASCII digits (an optional sign, "_" grouping), else None."""
    return int(text) if _PLAIN_INT.fullmatch(text) else None


def port_number(text: str) -> int:
    """The port of a ``HOST:PORT`` (``--live``, ``--mavlink``, ``sitl://``, ``--gcs-out``) written in ASCII digits
    (stricter than ``plain_int``: no sign, no "_"), the one rule of every port; ValueError otherwise (the caller
    says its own line and range). ``int()`` also took other scripts' digits: ``--live '٨٠٨٠'`` served on
    port 8080, ``sitl://127.0.0.1:٥٧٦٠`` dialled 5760."""
    digits = text.strip()
    if not (digits.isascii() and digits.isdigit() and len(digits) <= 5):
        raise ValueError(f"not a port number: {text!r}")
    return int(digits)


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``1 frame``, ``3 frames``, ``0 setpoints``: a count and its noun for a line a user reads.

    The one definition of every summary and message that counts (``onboard: 1 frames`` was printed);
    a noun of several words takes its plural on the first (``1 bad frame``, ``2 bad frames`` is the
    caller's: give the noun whose last word is counted). Thousands are grouped (``1,000,001 lines``)."""
    return f"{n:,} {noun}" if n == 1 else f"{n:,} {plural or noun + 's'}"


class FolderInUse(Exception):
    """``FolderLock`` could not be taken: another process holds a conflicting lock on the folder."""


class FolderLock:
    """An ``flock`` on ``path``'s own descriptor (a folder): shared (readers) or exclusive (a run writing it).

    Raises ``FolderInUse`` when another process holds a conflicting one; where the file system cannot
    lock (``ENOLCK``, ``EINVAL``, ...) nothing is held and nothing refused. Released by ``close`` or
    when the object is collected (the descriptor closes). The one definition: ``open_source`` and
    ``outputs.RunFolder`` use it; ``folder=False`` locks a recording that is one file (a ROS 1 ``.bag``
    another library writes) the same way."""

    def __init__(self, path: str | os.PathLike, exclusive: bool = False, folder: bool = True):
        import fcntl

        self.fd: int | None = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if folder else 0))
        try:
            fcntl.flock(self.fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            self.close()
            raise FolderInUse(os.fspath(path)) from None
        except OSError:  # no locking here (a network file system): read or write as before
            self.close()

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


class DuplicateKey(ValueError):
    """A JSON object names one key twice (``key``): which value was meant cannot be known."""

    def __init__(self, key: str):
        super().__init__(f"key {key!r} is given twice")
        self.key = key


def _no_repeated_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise DuplicateKey(key)
        obj[key] = value
    return obj


class TooDeep(ValueError):
    """A JSON text nests arrays / objects deeper than its reader allows."""


def json_depth(text: str) -> int:
    """The deepest nesting of ``[`` / ``{`` in JSON ``text`` (brackets inside strings not counted); linear."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
    return deepest


def json_problem(exc: BaseException) -> str:
    """What is wrong with a JSON text whose ``loads_json`` raised ``exc``, for a one-line error: json's own
    words with the line and column (``Expecting ',' delimiter at line 3 column 5``), "nested too deeply", or
    the integer too long to read (was only "JSONDecodeError")."""
    import sys

    if isinstance(exc, json.JSONDecodeError):
        return f"{exc.msg} at line {exc.lineno} column {exc.colno}"
    if isinstance(exc, (RecursionError, TooDeep)):
        return "nested too deeply"
    if "integer string conversion" in str(exc):
        return f"an integer of more than {sys.get_int_max_str_digits()} digits"
    return one_line(str(exc))[:120] or type(exc).__name__


def loads_json(text: str | bytes, max_depth: int | None = None) -> Any:
    """``json.loads`` for every JSON input: an object naming a key twice raises ``DuplicateKey``.

    The standard parser keeps the last value silently (a second ``intrinsic_matrix`` moved the
    landing site; a second ``depth_scale`` showed as "no valid depth"). ``max_depth``: a text nesting
    deeper raises ``TooDeep`` before it is parsed (60,000 ``[`` made ``json.loads`` raise
    ``RecursionError``). Other errors are ``json.JSONDecodeError`` (a ``ValueError``) or
    ``RecursionError`` as from ``json.loads``.
    """
    if max_depth is not None:
        as_text = text.decode("utf-8", "replace") if isinstance(text, bytes) else text
        deepest = json_depth(as_text)
        if deepest > max_depth:
            raise TooDeep(f"nested {deepest} deep (at most {max_depth})")
    return json.loads(text, object_pairs_hook=_no_repeated_keys)
