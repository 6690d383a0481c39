"""MAVLink 2 signing: the key file, and a signature check in the C library's order."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import string
import struct
import types
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from evland3d.execution.mavlink_link.connection import LinkError

logger = logging.getLogger(__name__)

#: messages accepted unsigned on a signed link (ArduPilot's list also has the legacy RADIO, 166)
UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})


_HEX_TEXT = frozenset(string.hexdigits.encode() + string.whitespace.encode())
_BOM = b"\xef\xbb\xbf"


def _as_text(data: bytes) -> bytes:
    """``data`` without a leading UTF-8 byte order mark (an editor's; every text input of the project
    reads ``utf-8-sig``)."""
    return data[len(_BOM) :] if data.startswith(_BOM) else data


def _is_hex_text(data: bytes) -> bool:
    """Only hex digits and whitespace (after a BOM): the file is the key written in hex, whatever its size."""
    return all(c in _HEX_TEXT for c in _as_text(data))


def _hex_key(data: bytes) -> bytes | None:
    """The key written as 64 hex digits (any whitespace, a leading BOM ignored), else None."""
    digits = b"".join(_as_text(data).split())
    if len(digits) != 64 or not _is_hex_text(data):
        return None
    return bytes.fromhex(digits.decode("ascii"))


def _what_it_holds(data: bytes) -> str:
    """What a key file that is not a key holds, for the error line."""
    if len(data) > 4096:
        return "more than 4096 bytes"
    text_bytes = _as_text(data)
    if not text_bytes.strip():
        return "nothing" if not text_bytes else "only whitespace"
    try:
        text = "".join(text_bytes.decode("ascii").split())
    except UnicodeDecodeError:
        return f"{len(data)} bytes, not text"
    if not text.isprintable():
        return f"{len(data)} bytes, not text"
    bad = next((c for c in text if c not in string.hexdigits), None)
    if bad is not None:
        return f"{len(text)} characters (whitespace ignored), and {bad!r} is not a hex digit"
    return f"{len(text)} hex digits, not 64"


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a MAVLink 2 signing key: a file of 64 hex digits (whitespace and a leading UTF-8 BOM ignored),
    or of exactly 32 raw bytes.

    A file of hex digits and whitespace only is always read as hex, whatever its size: 32 hex digits
    (without a newline, 32 bytes) are half a key, not a raw key of their ASCII codes, and 32 spaces are
    no key at all (a raw key that is all hex digits or all whitespace would be ambiguous: refused).
    Raises LinkError (one line, naming the file) when it is unreadable, of another size or all zeros.
    """
    from evland3d.inputs import InputProblem, read_bounded

    p = Path(path)
    try:  # bounded: a key file is 32 or 64-odd bytes (/dev/zero never ends); a FIFO is refused, not waited on
        data = read_bounded(p, 4096)
        mode = p.stat().st_mode
    except InputProblem as exc:
        raise LinkError(f"signing key file {p}: {f'cannot read it ({exc.cause})' if exc.cause else exc}") from None
    except OSError as exc:
        raise LinkError(f"signing key file {p}: cannot read it ({exc.strerror or exc})") from None
    key = _hex_key(data) if _is_hex_text(data) else data if len(data) == 32 else None
    if key is None:
        raise LinkError(
            f"signing key file {p}: must hold the 32-byte key as 64 hex digits (0-9, a-f; e.g. from "
            f"`openssl rand -hex 32`) or as exactly 32 raw bytes; it holds {_what_it_holds(data)}"
        )
    if key == bytes(32):
        raise LinkError(f"signing key file {p}: the key is all zeros (ArduPilot takes that as signing disabled)")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        logger.warning("signing key file %s is accessible by other users (mode %o)", p, mode & 0o777)
    return key


def strict_check_signature(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check in the C library's order: signature first, then the replay timestamp.

    Bound to a connection's ``MAVLink`` object in place of pymavlink's ``check_signature``, which records
    a packet's timestamp before verifying its signature (so one forged packet with a large timestamp
    would make every genuine packet of that stream "old").
    """
    signing = mav.signing
    link_id = msgbuf[-13]
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False  # replayed or reordered
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False  # a new stream more than a minute behind our clock
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


def enable_signing(conn, key: bytes) -> None:
    """Sign everything ``conn`` (a pymavlink connection) sends with ``key``; reject unsigned or wrongly
    signed incoming messages (but :data:`UNSIGNED_ALLOWED`), checking the signature before the timestamp."""
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=allow_unsigned)
    conn.mav.check_signature = types.MethodType(strict_check_signature, conn.mav)
