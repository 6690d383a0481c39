"""Parsing helpers shared by the readers: timestamped lists, TUM poses, camera.json."""

from __future__ import annotations

import array
import contextlib
import io
import itertools
import json
import logging
import os
import re
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evland3d import inputs
from evland3d.errors import FrameError, SourceError, bounded_message
from evland3d.geometry.camera import depth_scale_problem, image_size_problem, intrinsics_problem
from evland3d.geometry.checks import (
    DEFAULT_MAX_POSE_RATE_DPS,
    DEFAULT_MAX_POSE_SPEED_MPS,
    first_pose_problem,
    pose_jumps,
    pose_step_limit_m,
    rotation_angles_deg,
)
from evland3d.geometry.frames import rotation_from_quaternion, rotations_from_quaternions
from evland3d.geometry.gravity import POSE_ACCEL_TILT_DEG, pose_tilts_deg, specific_force_problem
from evland3d.types import CameraIntrinsics

log = logging.getLogger(__name__)

#: frames associate by nearest timestamp within this window (docs/design.md)
ASSOCIATION_WINDOW_S = 0.020
#: every reader attaches a colour image to a depth frame only if it is at most this far in time
COLOR_MAX_DT_S = 0.05
#: every reader averages the accelerometer samples within this of a depth frame into ``Frame.accel_cam``
#: (one sample is noisy; on a multirotor, vibration): +- this in recordings, the last this up to the
#: frame's time from a live camera
IMU_WINDOW_S = 0.05
#: largest metadata file read (a timed list has its own smaller bound, below; camera.json a few hundred bytes)
MAX_TEXT_BYTES = 256 << 20
#: most poses a pose file (groundtruth.txt, poses.txt) may hold: 2.8 h at 100 Hz (a motion-capture or TUM
#: groundtruth rate), 17 min at 1 kHz; a landing's recording holds minutes. Each pose costs ~0.3 KB while
#: it is read (the 4x4 matrix, the sorted copies of the glitch check): 9.5 M poses (a 247 MB file under
#: MAX_TEXT_BYTES) took 4.2 GB and 54 s, an OOM kill on a 4 GB companion computer
MAX_POSES = 1_000_000
#: largest pose file read: MAX_POSES lines of ~128 bytes (a TUM groundtruth line is ~70), so that a larger file
#: is refused before it is decoded and parsed (the text alone is held twice while it is decoded)
MAX_POSE_FILE_BYTES = 128 << 20
#: most images an image list (depth.txt, rgb.txt) may name: 9.2 h at 30 Hz, 3 h at 90 Hz (a depth camera's
#: fastest); a landing's recording holds minutes. 3,000,000 lines appended to rgb.txt (89 MB) took
#: ``process --report`` 15.8 s and 1.67 GB without a word
MAX_LISTED_IMAGES = 1_000_000
#: largest image list read: MAX_LISTED_IMAGES lines of ~128 bytes (a TUM line "1305031102.160407
#: depth/1305031102.160407.png" is 46), refused before it is parsed
MAX_IMAGE_LIST_BYTES = 128 << 20
#: most samples accelerometer.txt may hold: 1.4 h at 400 Hz (an IMU's accelerometer runs at up to a few hundred
#: Hz: an honest hour at 400 Hz is 1,440,000 lines and passes), 2.8 h at 200 Hz. 3,000,000 lines (116 MB)
#: took 5.3 s and 743 MB without a word
MAX_ACCEL_SAMPLES = 2_000_000
#: largest accelerometer.txt read: MAX_ACCEL_SAMPLES lines of ~64 bytes (a line "1305031102.160407 -0.123456
#: 9.812345 0.123456" is 46; an hour at 400 Hz fits with 90 bytes a line), refused before it is parsed
MAX_ACCEL_FILE_BYTES = 128 << 20
#: largest small metadata file read (camera.json, a ROS 2 bag's metadata.yaml: a few KiB; a config file has
#: the same bound, ``config.MAX_CONFIG_BYTES``); parsing megabytes of JSON or YAML would take seconds to minutes
MAX_METADATA_BYTES = 1 << 20
#: largest image file read (a 16-bit 4096 x 4096 PNG stored uncompressed is 32 MiB)
MAX_IMAGE_BYTES = 128 << 20
#: the latest timestamp read as seconds (Unix time in the year 2286): TUM lists give seconds, and a larger stamp
#: is in nanoseconds (ROS), microseconds or milliseconds, which the 20 ms association would read 1e9 times apart
MAX_TIMESTAMP_S = 1e10
#: a pose file's quaternions are normalised; one whose norm is outside this range is said once (not unit at all)
QUATERNION_NORM_RANGE = (0.9, 1.1)
#: a pose further than this from the origin (m), or a cloud wider, is said once: millimetres read as metres?
MAX_PLAUSIBLE_METRES = 1000.0
#: fx / fy outside this range is said once: a depth camera's pixels are square to within a few per cent
PIXEL_ASPECT_RANGE = (0.8, 1.25)


def present(path: Path) -> bool:
    """Whether an optional metadata file is there: False when nothing is, True for a regular file.

    Something that is there but is not a readable file (a folder, a dangling link, a FIFO, a
    device, a path that cannot be searched) raises SourceError naming it: it must not be ignored
    in favour of defaults (``evland3d.inputs.present``).
    """
    try:
        return inputs.present(path)
    except inputs.InputProblem as exc:
        raise SourceError(f"{path}: {exc}") from None


def read_text_bounded(path: Path, limit: int = MAX_TEXT_BYTES, what: str = "not a metadata file") -> str:
    """The text of a metadata file, at most ``limit`` bytes (SourceError beyond, saying ``what``, or if unreadable)."""
    try:
        raw = inputs.read_bounded(path, limit)
    except inputs.InputProblem as exc:
        raise SourceError(f"{path}: {exc}") from None
    if len(raw) > limit:
        raise SourceError(f"{path}: larger than {limit >> 20} MiB, {what}")
    try:
        return inputs.decode_text(raw)  # a UTF-8 byte-order mark (Windows editors write one) is no text
    except inputs.InputProblem as exc:
        raise SourceError(f"{path}: {exc}") from None


def _data_lines(path: Path, text: str | None = None):
    """(line_number, fields) of the non-comment, non-empty lines of a text file (its ``text`` when read already).

    One line at a time (line ends \\n, \\r\\n or \\r), not a list of every line: an index of millions of
    lines holds only what its reader keeps.
    """
    if text is None:
        text = read_text_bounded(path)
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    pos, no, end = 0, 0, len(text)
    while pos < end:
        nl = text.find("\n", pos)
        if nl < 0:
            nl = end
        line = text[pos:nl].strip()
        pos, no = nl + 1, no + 1
        if line and not line.startswith("#"):
            yield no, line.split()


#: a number as the TUM lists write it: ASCII digits, no "_" (``float`` also took other scripts' digits, ``१०००.०``
#: was 1000.0, and ``1_000``, h16 P14), an optional exponent; nan and inf are numbers, refused as not finite
_PLAIN_NUMBER = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[-+]?(?:nan|inf|infinity)", re.I)


def _shown(text: str, at_most: int = 40) -> str:
    """``text`` for a message: at most ``at_most`` characters (309 digits were echoed whole, h16 P13)."""
    return text if len(text) <= at_most else f"{text[: at_most - 13]}... ({len(text)} characters)"


def _number(path: Path, no: int, text: str) -> float:
    if not text.isascii() or _PLAIN_NUMBER.fullmatch(text) is None:
        raise SourceError(
            f"{path}:{no}: '{_shown(inputs.printable(text))}' is not a number (ASCII digits, as 1000.25 or 1e3)"
        )
    v = float(text)
    if not np.isfinite(v):
        raise SourceError(f"{path}:{no}: '{_shown(text)}' is not a finite number")
    return v


def timestamp_unit_problem(text: str, value: float) -> str | None:
    """Why a timestamp read from a TUM list (depth.txt, rgb.txt, groundtruth.txt, accelerometer.txt, poses.txt)
    is no time in seconds, or None: the one rule of every timed list.

    A stamp beyond ``MAX_TIMESTAMP_S`` is in nanoseconds (ROS), microseconds or milliseconds. Read as seconds,
    two files 1 ms apart in ns were "timestamps of another clock", and one whose stamps matched exactly ran
    at "t=1000200000000.00 s". Not converted: the unit is a guess (1e12 is 1000 s in ns or 2001 in ms), and
    the TUM tools (associate.py, evaluate_ate.py) read seconds.
    """
    if abs(value) <= MAX_TIMESTAMP_S:
        return None
    shown = text if len(text) <= 24 else f"{value:.6g}"  # 1.7e308 written out is 309 digits
    if value < 0:  # before 1970 by as much as 2286 is after it
        return f"timestamp {shown} is no time in seconds (earlier than the year 1654 as Unix time)"
    if value / 1e9 > MAX_TIMESTAMP_S:
        return f"timestamp {shown} is no time in seconds, nor in nanoseconds (later than the year 2286 as Unix time)"
    return (
        f"timestamp {shown} is no time in seconds (later than the year 2286 as Unix time): nanoseconds, as ROS "
        f"stamps are? TUM lists give seconds ({value / 1e9:.9f} if it is ns)"
    )


def _refuse_timestamps_not_in_seconds(path: Path, stamps: np.ndarray, line_of: Callable[[int], int]) -> None:
    """SourceError naming the first line of a timed list whose timestamp is no time in seconds."""
    far = np.abs(stamps) > MAX_TIMESTAMP_S
    if far.any():
        k = int(np.argmax(far))
        no = line_of(k)
        raise SourceError(f"{path}:{no}: {timestamp_unit_problem(_field(path, no, 0), float(stamps[k]))}")


def read_timestamped_files(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM ``depth.txt``/``rgb.txt``: (timestamps (N,) float64 s, relative paths (N,) object array of str).

    The paths are held as the strings themselves (an object array: 8 bytes a line besides each string,
    not a fixed-width copy of the longest). A file of more than ``MAX_LISTED_IMAGES`` lines, or
    ``MAX_IMAGE_LIST_BYTES``, is refused before it is parsed (``_refuse_too_many_lines``, a pose file's bound).
    """
    text = read_text_bounded(path, MAX_IMAGE_LIST_BYTES, _too_large(MAX_LISTED_IMAGES, "images"))
    _refuse_too_many_lines(path, text, MAX_LISTED_IMAGES, "images")
    stamps, files = array.array("d"), []
    for no, fields in _data_lines(path, text):
        if len(fields) != 2:
            raise SourceError(f"{path}:{no}: expected 'timestamp path', got {len(fields)} fields")
        stamps.append(_number(path, no, fields[0]))
        files.append(fields[1])
    stamps_a = np.frombuffer(stamps, dtype=np.float64).copy()
    _refuse_timestamps_not_in_seconds(path, stamps_a, lambda k: next(itertools.islice(_data_lines(path), k, None))[0])
    files_a = np.empty(len(files), dtype=object)
    files_a[:] = files
    return stamps_a, files_a


#: the first frames (with a pose and an accelerometer sample) whose two ups a reader compares at open
POSE_ACCEL_CHECK_FRAMES = 100


def warn_poses_tilted_from_gravity(poses: str, accelerometer: str, pairs) -> None:
    """One warning when the poses tilt the camera from the accelerometer's gravity.

    Where a recording has both, gravity comes from the poses (docs/design.md: the pose is preferred), so
    poses whose world frame is not gravity-aligned tilt the whole map. ``pairs`` yields, frame by frame in
    time order, (R_world_cam (3, 3) or None, the frame's accel_cam (3,) m/s^2 or None) as the reader's ``read``
    gives them (the TUM reader's spread over the recording); the first ``POSE_ACCEL_CHECK_FRAMES`` with both (a
    sample of an implausible magnitude left out) are compared (``gravity.pose_tilts_deg``), and a median beyond
    ``gravity.POSE_ACCEL_TILT_DEG`` is said, naming ``poses`` and ``accelerometer`` (the files or topics). Was:
    poses 6 deg off committed a site 0.5 m away and 0.24 m above the floor, 12 deg no site, without a word (h19).
    """
    rotations, accels = [], []
    for R, a in pairs:
        if R is None or a is None or specific_force_problem(a) is not None:
            continue
        rotations.append(R)
        accels.append(a)
        if len(accels) == POSE_ACCEL_CHECK_FRAMES:
            break
    if not accels:
        return
    tilts = pose_tilts_deg(np.array(rotations), np.array(accels))
    median = float(np.median(tilts))
    if median > POSE_ACCEL_TILT_DEG:
        # what can tilt the two apart, the likelier first: beyond 90 deg a sign (h24: a negated accelerometer was
        # "is the world frame gravity-aligned?"); a few degrees, a world frame off vertical or a camera leaning into
        # a steady acceleration (a multirotor holding in wind leans 3-7 deg and its accelerometer with it, h24)
        ask = (
            "the accelerometer's sign or axes wrong?"
            if median > 90.0
            else "is their world frame gravity-aligned (+z up), or did the camera lean into a steady acceleration "
            "(wind)?"
        )
        log.warning(
            "%s: its poses tilt the camera %.1f deg from the accelerometer's gravity in %s (median of %s, "
            "%.1f-%.1f deg; more than %g deg): the poses are used; %s",
            poses,
            median,
            accelerometer,
            inputs.counted(len(tilts), "frame"),
            float(tilts.min()),
            float(tilts.max()),
            POSE_ACCEL_TILT_DEG,
            ask,
        )


#: the side files a recording folder may hold, by their names in any case (the names of TUM, of the tools that write
#: trajectories, of IMU logs) and what each gives: a reader names those of them it does not read
#: (``warn_unread_side_files``)
SIDE_FILE_ROLES = {
    "groundtruth.txt": "poses",
    "poses.txt": "poses",
    "trajectory.txt": "poses",
    "traj.txt": "poses",
    "odometry.txt": "poses",
    "accelerometer.txt": "accelerometer",
    "imu.txt": "accelerometer",
    "camera.json": "camera",
}
#: a role's unread side files named in its warning (the rest counted)
SIDE_FILES_SHOWN = 5
_ROLE_NOUNS = {"poses": "poses are", "accelerometer": "accelerometer samples are", "camera": "camera model is"}


def warn_unread_side_files(
    folder: Path, layout: str, read: dict[str, str | None], then: dict[str, str] | None = None
) -> None:
    """One warning naming the files of ``folder`` that are side files (``SIDE_FILE_ROLES``, any case) but that the
    reader of ``layout`` ("a TUM folder") does not read.

    ``read``: the name of each role's file this reader reads (exactly so), None when it reads none; ``then``: what
    a role's file not read means (the clouds are read as world-frame), or, for a role this reader reads no file
    of, why. Was: a cloud folder's groundtruth.txt (TUM's name), poses.TXT or trajectory.txt, and a TUM folder's
    poses.txt, were ignored without a word, the frames read unposed (h19).
    """
    try:
        names = sorted(e.name for e in os.scandir(folder) if e.name.lower() in SIDE_FILE_ROLES and not e.is_dir())
    except OSError:  # a folder that cannot be listed: its reader says so
        return
    unread: dict[str, list[str]] = {}
    for name in names:
        role = SIDE_FILE_ROLES[name.lower()]
        if name != read.get(role) and not _same_file(folder, name, read.get(role)):
            unread.setdefault(role, []).append(inputs.printable(name))
    said = []
    for role in _ROLE_NOUNS:  # poses first: what moves the site most
        if role not in unread:
            continue
        files = unread[role]
        shown = ", ".join(files[:SIDE_FILES_SHOWN]) + (
            f" and {len(files) - SIDE_FILES_SHOWN} more" if len(files) > SIDE_FILES_SHOWN else ""
        )  # bounded: 512 case variants of one name made one 8.8 KB line (h24)
        which = f"{shown} {'is' if len(files) == 1 else 'are'} not read"
        effect = (then or {}).get(role)
        source = read.get(role)
        if source is None:
            said.append(f"{which} ({effect or f'{layout} reads no {role} file'})")
            continue
        line = f"{layout}'s {_ROLE_NOUNS[role]} read from {source}; {which}"
        said.append(f"{line}: {effect}" if effect else line)
    if said:
        log.warning("%s: %s", folder, "; ".join(said))


def _same_file(folder: Path, name: str, other: str | None) -> bool:
    """Whether ``name`` in ``folder`` is the file ``other`` is (a case-insensitive file system: poses.TXT is the
    poses.txt that is read)."""
    try:
        return other is not None and name.lower() == other.lower() and os.path.samefile(folder / name, folder / other)
    except OSError:
        return False


def warn_repeated_listings(path: Path, files: np.ndarray, consequence: str) -> None:
    """One warning when the image list ``path`` (``read_timestamped_files``'s paths, in file order) names one image
    more than once: the first repeated line, the line that first named it and how many images are listed again.

    A recording that loops (its lines copied under later timestamps) lists each image again under a new time;
    the freshness rule (``io.freshness``) tells a repeat only from the last ``HISTORY`` fresh frames, so a loop
    longer than that was fused twice as new evidence without a word (h19: 40 images listed twice, 80 frames
    fused). The paths are compared as written. ``consequence``: what becomes of each listing.
    """
    if len(set(files)) == len(files):
        return
    first: dict[str, int] = {}
    again: dict[str, None] = {}
    repeat = None
    for k, f in enumerate(files):
        j = first.setdefault(f, k)
        if j != k:
            again[f] = None
            if repeat is None:
                repeat = (k, j)
    assert repeat is not None
    lines = {}
    for i, (no, _) in enumerate(_data_lines(path)):  # only when a repeat is found: the line numbers said
        if i in repeat:
            lines[i] = no
        if i >= repeat[0]:
            break
    k, j = repeat
    log.warning(
        "%s: line %d names %s again (first at line %d): %s listed more than once; %s",
        path,
        lines[k],
        _shown(inputs.printable(str(files[k])), 100),
        lines[j],
        f"{inputs.counted(len(again), 'image')} {'is' if len(again) == 1 else 'are'}",
        consequence,
    )


def read_tum_trajectory(
    path: Path, max_speed_mps: float = DEFAULT_MAX_POSE_SPEED_MPS, max_rate_dps: float = DEFAULT_MAX_POSE_RATE_DPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM trajectory lines ``timestamp tx ty tz qx qy qz qw`` (``groundtruth.txt``, ``poses.txt``).

    Returns (timestamps (N,), T (N, 4, 4) float64, glitch (N,) bool), in file order. Quaternions
    are normalised; a malformed line, or a timestamp repeated with another pose, raises
    SourceError naming the file and line. ``glitch`` marks the samples that a jump faster than
    ``max_speed_mps`` (``io.max_pose_speed_mps``), or a turn faster than ``max_rate_dps``
    (``io.max_pose_rate_dps``), leads off to and back from (``geometry.checks.pose_jumps``): they are
    announced in one warning and not to be used; a jump that never comes back is a SourceError naming
    its line. A file of more than ``MAX_POSES`` lines is refused before it is parsed.
    """
    values, line_of = numeric_table(
        path, 8, "8 numbers 'timestamp tx ty tz qx qy qz qw'", MAX_POSE_FILE_BYTES, MAX_POSES, "poses"
    )
    stamps_a, q = values[:, 0].copy(), values[:, 4:8]
    _refuse_timestamps_not_in_seconds(path, stamps_a, line_of)
    big = np.max(np.abs(q), axis=1) > 1e6 if len(q) else np.zeros(0, bool)
    if big.any():  # a unit quaternion written out; its squared norm would overflow
        k = int(np.argmax(big))
        raise SourceError(f"{path}:{line_of(k)}: quaternion {q[k].tolist()} is not a unit quaternion")
    norms = np.linalg.norm(q, axis=1)
    zero = norms < 1e-6
    if zero.any():
        raise SourceError(f"{path}:{line_of(int(np.argmax(zero)))}: quaternion has zero length")
    poses_a = np.zeros((len(values), 4, 4))
    poses_a[:, :3, :3] = rotations_from_quaternions(q)
    poses_a[:, :3, 3] = values[:, 1:4]
    poses_a[:, 3, 3] = 1.0
    bad = first_pose_problem(poses_a)
    if bad is not None:  # refused before any warning: UTM-sized positions were warned "in millimetres?", then refused
        far = " (in millimetres, or a map frame's far origin such as UTM? give poses from a local origin)"
        raise SourceError(f"{path}:{line_of(bad[0])}: {bad[1]}{far if 'beyond' in bad[1] else ''}")
    _warn_implausible_poses(path, norms, values[:, 1:4], line_of)
    order = np.argsort(stamps_a, kind="stable")
    _refuse_repeated_stamps(path, stamps_a, poses_a, order, line_of)
    jumps, stays = pose_jumps(
        stamps_a[order], poses_a[order, :3, 3], max_speed_mps, poses_a[order, :3, :3], max_rate_dps
    )

    def too_fast(a: int, b: int) -> tuple[str, str, str]:
        """(the bound's key, the step from line a to b, the bound) said, for an implausible step."""
        dist, dt = float(np.linalg.norm(poses_a[b, :3, 3] - poses_a[a, :3, 3])), stamps_a[b] - stamps_a[a]
        if dist > pose_step_limit_m(dt, max_speed_mps):
            return "io.max_pose_speed_mps", f"{dist:.2f} m in {dt:.3f} s", f"{max_speed_mps:g} m/s"
        turn = float(rotation_angles_deg(poses_a[a, :3, :3], poses_a[b, :3, :3]))
        return "io.max_pose_rate_dps", f"a {turn:.1f} deg turn in {dt:.3f} s", f"{max_rate_dps:g} deg/s"

    def step(k: int) -> str:
        a, b = order[k - 1], order[k]
        key, moved, bound = too_fast(a, b)
        return f"line {line_of(b)}: {moved} from line {line_of(a)}, more than {key} = {bound}"

    if stays is not None:
        key = too_fast(order[stays - 1], order[stays])[0]
        raise SourceError(
            f"{path}: the pose jumps and does not come back ({step(stays)}): not one trajectory; "
            f"raise {key} if the camera really moved so fast"
        )
    glitch = np.zeros(len(stamps_a), dtype=bool)
    glitch[order] = jumps
    if glitch.any():
        k = int(np.argmax(jumps))
        log.warning(
            "%s: %d pose(s) off the trajectory and back (a motion-capture glitch? first: %s); not used",
            path,
            int(glitch.sum()),
            step(k),
        )
    return stamps_a, poses_a, glitch


def _warn_implausible_poses(path: Path, norms: np.ndarray, positions: np.ndarray, line_of) -> None:
    """One warning each, naming the first line, for quaternions far from unit length (normalised: still usable,
    but written in other units or another order?) and for positions further from the origin than
    ``MAX_PLAUSIBLE_METRES`` (millimetres read as metres: every pose 1000x too far)."""
    lo, hi = QUATERNION_NORM_RANGE
    off = (norms < lo) | (norms > hi)
    if off.any():
        k = int(np.argmax(off))
        log.warning(
            "%s:%d: quaternion of norm %.4g, not 1 (%d of %d lines outside %g-%g); normalised",
            path,
            line_of(k),
            norms[k],
            int(off.sum()),
            len(norms),
            lo,
            hi,
        )
    far = np.max(np.abs(positions), axis=1) > MAX_PLAUSIBLE_METRES if len(positions) else np.zeros(0, bool)
    if far.any():
        k = int(np.argmax(far))
        log.warning(
            "%s:%d: position (%.6g, %.6g, %.6g) is more than %g m from the origin (%d of %d lines): poses are "
            "read in metres; in millimetres?",
            path,
            line_of(k),
            *positions[k],
            MAX_PLAUSIBLE_METRES,
            int(far.sum()),
            len(positions),
        )


def _refuse_repeated_stamps(path: Path, stamps, poses, order, line_of) -> None:
    """SourceError for the first line (in file order) whose timestamp repeats an earlier line with another pose."""
    st = stamps[order]
    same = np.flatnonzero(st[1:] == st[:-1]) + 1  # sorted positions equal to the one before
    if len(same) == 0:
        return
    group_start = np.arange(len(st))
    starts = np.ones(len(st), bool)
    starts[same] = False
    group_start = np.maximum.accumulate(np.where(starts, group_start, 0))
    first = order[group_start[same]]  # a stable sort: the first of a group is its first line in the file
    later = order[same]
    differ = np.max(np.abs(poses[later] - poses[first]), axis=(1, 2)) > 1e-6
    if differ.any():
        k = int(np.argmin(np.where(differ, later, len(stamps))))
        raise SourceError(
            f"{path}:{line_of(int(later[k]))}: timestamp {_field(path, line_of(int(later[k])), 0)} repeats line "
            f"{line_of(int(first[k]))} with another pose (which one is the camera's?)"
        )


def numeric_table(
    path: Path, n_fields: int, usage: str, limit: int = MAX_TEXT_BYTES, max_rows: int | None = None, what: str = ""
) -> tuple[np.ndarray, Callable[[int], int]]:
    """The data lines of a text file of ``n_fields`` finite numbers each: (values (N, n_fields), line_of).

    Parsed at once (numpy's C reader: 2,000,000 lines in about a second); only when that fails
    are the lines read one by one, to name the first bad one as ``path:line: ...`` (SourceError).
    ``line_of(k)`` is the file's line number of row k, found only when a message needs one.
    A file larger than ``limit`` bytes, or of more than ``max_rows`` data lines (counted before
    they are parsed), is a SourceError saying ``what`` its rows are (a pose file: ``MAX_POSES``).
    """
    text = read_text_bounded(path, limit, _too_large(max_rows, what) if max_rows else "not a metadata file")
    if max_rows is not None:
        _refuse_too_many_lines(path, text, max_rows, what)
    rows = (
        [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        if "#" in text
        else io.StringIO(text)
    )
    values = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": an empty file is 0 rows
            values = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        pass
    del text, rows
    if values is not None and len(values) == 0:
        values = np.zeros((0, n_fields))
    if values is None or values.shape[1] != n_fields or not np.all(np.isfinite(values)):
        values = _numeric_lines(path, n_fields, usage)  # raises, naming the line; or reads what numpy could not
    numbers: list[int] = []

    def line_of(k: int) -> int:
        if not numbers:
            numbers.extend(no for no, _fields in _data_lines(path))
        return numbers[k]

    return values, line_of


def _too_large(max_rows: int, what: str) -> str:
    """What a timed list larger than its byte bound is, after "larger than N MiB, "."""
    return f"more than a file of {max_rows:,} {what} (at most that many are read)"


#: a line _data_lines skips: blank, or its first non-blank character '#' (re.M: ^ and $ at every "\n")
_NOT_DATA_LINE = re.compile(r"^[^\S\n]*(?:#|$)", re.M)


def _refuse_too_many_lines(path: Path, text: str, max_rows: int, what: str) -> None:
    """SourceError when the text of a timed list holds more than ``max_rows`` data lines, counted before they are
    parsed: the one bound of every timed list (a pose file's ``MAX_POSES``, ``MAX_LISTED_IMAGES``,
    ``MAX_ACCEL_SAMPLES``), ``what`` its rows are. The memory said is ~0.3 KB a line (a pose's, the most of them).
    """
    # the data lines as _data_lines reads them (line ends \n, \r\n or \r), less comment and blank lines:
    # counting only "\n" and one line less per '#' let a CR-only file or one long line of '#'s through
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    lines = text.count("\n") + (not text.endswith("\n"))
    rows_at_least = lines - sum(1 for _ in _NOT_DATA_LINE.finditer(text)) + text.endswith("\n")
    if rows_at_least > max_rows:
        raise SourceError(
            f"{path}: about {inputs.counted(rows_at_least, 'line')}, more than {max_rows:,} {what}: no "
            f"recording of a landing holds as many (read, they would take ~{rows_at_least * 300 >> 20:,} MiB "
            "of memory)"
        )


def _numeric_lines(path: Path, n_fields: int, usage: str) -> np.ndarray:
    """``numeric_table``'s line-by-line path: the first malformed line is a SourceError naming it."""
    rows = []
    for no, fields in _data_lines(path):
        if len(fields) != n_fields:
            raise SourceError(f"{path}:{no}: expected {usage}, got {len(fields)}")
        rows.append([_number(path, no, f) for f in fields])
    return np.asarray(rows, dtype=np.float64).reshape(-1, n_fields)


def _field(path: Path, no: int, k: int) -> str:
    """Field ``k`` of line ``no`` of a text file, as written (for a message)."""
    return read_text_bounded(path).splitlines()[no - 1].split()[k]


def pose_matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from translation and quaternion (x, y, z, w) (normalised)."""
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(*q_xyzw)
    T[:3, 3] = t
    return T


def read_accelerometer(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``timestamp ax ay az`` lines: (timestamps (N,), specific force (N, 3) m/s^2, camera frame).

    A file of more than ``MAX_ACCEL_SAMPLES`` lines, or ``MAX_ACCEL_FILE_BYTES``, is refused before it is parsed.

    A file whose median magnitude is no gravity reading (``gravity.specific_force_problem``: 0.5-2 g)
    is a SourceError naming the first line out of range (single samples may spike with vibration).
    """
    values, line_of = numeric_table(
        path, 4, "4 numbers 'timestamp ax ay az'", MAX_ACCEL_FILE_BYTES, MAX_ACCEL_SAMPLES, "accelerometer samples"
    )
    _refuse_timestamps_not_in_seconds(path, values[:, 0], line_of)
    acc_a = values[:, 1:4]
    if len(acc_a):
        norms = np.linalg.norm(acc_a, axis=1)
        if specific_force_problem(np.array([0.0, 0.0, np.median(norms)])) is not None:
            k = next(i for i, a in enumerate(acc_a) if specific_force_problem(a) is not None)
            median = f"median of the file {np.median(norms):.4g} m/s^2"
            raise SourceError(f"{path}:{line_of(k)}: {specific_force_problem(acc_a[k])} ({median})")
    return values[:, 0].copy(), acc_a.copy()


def _held(value: object) -> str:
    """What a JSON value a key needed as an integer or a list is, for the line that refuses it."""
    if value is None:
        return "is missing (or null)"
    if isinstance(value, float):
        return f"is {value!r}, not an integer"  # all its digits: 640.0000000001 was shown as 640
    kind = {bool: "a JSON boolean", str: "a string", dict: "a JSON object", list: "a JSON list"}
    return f"is {kind.get(type(value), type(value).__name__)} ({json.dumps(value)[:40]})"


def _whole(value: object) -> object:
    """A finite float with no fraction part as the int it is (``640.0``); anything else as it was."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def read_camera_json(path: Path) -> tuple[CameraIntrinsics, float | None]:
    """Open3D PinholeCameraIntrinsic JSON (+ optional ``depth_scale``).

    ``intrinsic_matrix`` is Open3D's column-major 3x3: [fx, 0, 0, 0, fy, 0, cx, cy, 1].
    A row-major matrix ([fx, 0, cx, 0, fy, cy, 0, 0, 1]), strings or other numbers where
    the zeros and the one belong raise SourceError naming the file.
    """
    text = read_text_bounded(path, MAX_METADATA_BYTES)
    if not text.strip():
        raise SourceError(f"{path}: is empty (it should hold Open3D's camera JSON: width, height, intrinsic_matrix)")
    try:
        data = inputs.loads_json(text)
    except inputs.DuplicateKey as exc:
        raise SourceError(f"{path}: {exc} (which one is the camera's?)") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, an integer over 4300 digits, deep nesting
        raise SourceError(f"{path}: not valid JSON ({inputs.json_problem(exc)})") from None
    if not isinstance(data, dict):
        raise SourceError(f"{path}: must hold a JSON object with 'width', 'height', 'intrinsic_matrix'")
    w, h, K = data.get("width"), data.get("height"), data.get("intrinsic_matrix")
    w, h = _whole(w), _whole(h)  # 640.0 is 640, as Open3D reads it (jsoncpp asInt)
    number = (int, float)
    for key, value in (("width", w), ("height", h)):
        if not isinstance(value, int) or isinstance(value, bool):
            raise SourceError(
                f"{path}: needs integer 'width', 'height' and a list of 9 numbers 'intrinsic_matrix'; "
                f"'{key}' {_held(value)}"
            )
    if not (isinstance(K, list) and all(isinstance(v, number) and not isinstance(v, bool) for v in K)):
        raise SourceError(
            f"{path}: needs integer 'width', 'height' and a list of 9 numbers 'intrinsic_matrix'; "
            f"'intrinsic_matrix' {_held(K) if not isinstance(K, list) else 'holds something that is no number'}"
        )
    size = image_size_problem(w, h)
    if size is not None:
        raise SourceError(f"{path}: {size}")
    try:
        K = [float(v) for v in K]
    except OverflowError:
        raise SourceError(f"{path}: 'intrinsic_matrix' holds a number too large for a float") from None
    if len(K) != 9 or not np.all(np.isfinite(K)):
        raise SourceError(f"{path}: 'intrinsic_matrix' must hold 9 finite numbers (column-major)")
    if K[2] != 0 or K[5] != 0 or K[8] != 1 or K[1] != 0 or K[3] != 0:
        layout = (
            ("looks row-major (cx, cy at [2], [5]); Open3D's layout is column-major [fx, 0, 0, 0, fy, 0, cx, cy, 1]")
            if K[6] == 0 and K[7] == 0 and K[8] == 1
            else "must be column-major [fx, 0, 0, 0, fy, 0, cx, cy, 1]"
        )
        raise SourceError(f"{path}: 'intrinsic_matrix' {layout}")
    _warn_ignored_camera_keys(path, data)
    intr = CameraIntrinsics(w, h, K[0], K[4], K[6], K[7])  # column-major 3x3
    problem = intrinsics_problem(intr)
    if problem is not None:
        raise SourceError(f"{path}: {problem}")
    _warn_pixel_aspect(path, intr)
    scale = data.get("depth_scale")
    if scale is not None:
        if not isinstance(scale, number) or isinstance(scale, bool):
            raise SourceError(f"{path}: 'depth_scale' must be a number") from None
        try:
            scale = float(scale)
        except OverflowError:
            scale = float("inf")
        if not np.isfinite(scale) or scale <= 0:
            raise SourceError(f"{path}: 'depth_scale' must be a finite number > 0, got {scale}")
        problem = depth_scale_problem(scale)
        if problem is not None:
            raise SourceError(f"{path}: {problem}")
    return intr, scale


def _warn_pixel_aspect(path: Path, intr: CameraIntrinsics) -> None:
    """One warning when fx / fy is outside ``PIXEL_ASPECT_RANGE``: read as given, but fy = 2 fx (a typing or
    copy error) moved the site 1 m without a word."""
    lo, hi = PIXEL_ASPECT_RANGE
    ratio = intr.fx / intr.fy
    if not lo <= ratio <= hi:
        log.warning(
            "%s: fx %g and fy %g differ by a factor %.3g (a depth camera's pixels are square to within a few %%): "
            "a typing error, or fx and fy of different resolutions? Read as given",
            path,
            intr.fx,
            intr.fy,
            max(ratio, 1 / ratio),
        )


#: the keys of camera.json that are read, and those of Open3D's own file that say nothing of the camera
CAMERA_JSON_KEYS = ("width", "height", "intrinsic_matrix", "depth_scale")
_OPEN3D_JSON_KEYS = ("class_name", "version_major", "version_minor")
#: of more unknown camera.json keys than this, this many are named and the others counted (one bounded line)
KEYS_NAMED = 3


def _warn_ignored_camera_keys(path: Path, data: dict) -> None:
    """One warning for what camera.json holds but nothing reads: distortion (not undone) and unknown keys.

    Of more than ``KEYS_NAMED`` of either, that many are named and the others counted; the line is bounded
    (``errors.bounded_message``). A distortion holding NaN or inf is no camera's calibration: SourceError.
    """
    ignored = [k for k in data if k not in CAMERA_JSON_KEYS and k not in _OPEN3D_JSON_KEYS]
    distortion = [k for k in ignored if "dist" in k.lower() or k in ("D", "d", "coeffs", "k1", "k2", "p1", "p2")]
    said = []
    for k in distortion:
        v = data[k]
        values = v if isinstance(v, list) else [v]
        if any(isinstance(x, float) and not np.isfinite(x) for x in values):
            raise SourceError(f"{path}: distortion {k!r} = {json.dumps(v)[:80]} holds NaN or inf: no camera's")
        if all(isinstance(x, (int, float)) and x == 0 for x in values):
            continue  # zero distortion: nothing to undo
        said.append(f"distortion {k!r} = {json.dumps(v)[:80]} is not undone (the depth image is taken as rectified)")
    if len(said) > KEYS_NAMED:  # as many distortion keys: the first named, the others counted
        said[KEYS_NAMED:] = [f"{inputs.counted(len(said) - KEYS_NAMED, 'more distortion key')} not undone"]
    unknown = [k for k in ignored if k not in distortion]
    if unknown:
        named = ", ".join(repr(k) for k in unknown[:KEYS_NAMED])
        if len(unknown) > KEYS_NAMED:  # 60,000 unknown keys made one warning line of 600,119 bytes
            named = f"{inputs.counted(len(unknown), 'unknown key')}, e.g. {named},"
        else:
            named = f"unknown key(s) {named}"
        said.append(f"{named} ignored (read: {', '.join(CAMERA_JSON_KEYS)})")
    if said:
        log.warning("%s: %s", path, bounded_message("; ".join(said)))  # a key of a megabyte, quoted


def nearest_index(stamps: np.ndarray, t: float, window_s: float = ASSOCIATION_WINDOW_S) -> int | None:
    """Index of the timestamp nearest to ``t`` within ``window_s``, else None. ``stamps`` sorted."""
    j = int(nearest_indices(stamps, np.array([t], dtype=np.float64), window_s)[0])
    return None if j < 0 else j


def nearest_indices(stamps: np.ndarray, ts: np.ndarray, window_s: float = ASSOCIATION_WINDOW_S) -> np.ndarray:
    """``nearest_index`` of every time in ``ts`` at once: (len(ts),) int64, -1 where none is within ``window_s``.

    ``stamps`` sorted; of two equally near, the earlier.
    """
    ts = np.asarray(ts, dtype=np.float64)
    if len(stamps) == 0:
        return np.full(len(ts), -1, dtype=np.int64)
    i = np.searchsorted(stamps, ts)
    lo, hi = np.clip(i - 1, 0, len(stamps) - 1), np.clip(i, 0, len(stamps) - 1)
    d_lo, d_hi = np.abs(stamps[lo] - ts), np.abs(stamps[hi] - ts)
    best = np.where(d_hi < d_lo, hi, lo)
    return np.where(np.minimum(d_lo, d_hi) <= window_s, best, -1).astype(np.int64)


def sort_by_time(stamps: np.ndarray, *arrays):
    order = np.argsort(stamps, kind="stable")
    return (stamps[order],) + tuple(np.asarray(a)[order] for a in arrays)


_native_lock = threading.Lock()
_native_log = logging.getLogger("evland3d.io.native")


@contextlib.contextmanager
def native_stderr_to_log():
    """Route what C libraries print on stderr (libpng, RPly, OpenCV) inside the block to the debug log.

    A decoder's own complaint ("libpng error: bad adaptive filter value", "RPly: Error reading")
    says no more than the FrameError that follows it; on the terminal it only buried the one
    error line. Shown with ``-vv``. Python output from other threads inside the block goes the
    same way (blocks last one decode). Yields a list that holds the captured lines once the block
    ends, so a caller can tell a decoder that complained from one that did not.
    """
    with _native_lock:
        stream = sys.stderr
        if stream is None:  # fd 2 closed at start-up: the number may be a file opened since, never redirected
            yield []
            return
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # a full or closed stderr: what was pending is lost anyway
            pass
        try:
            saved = os.dup(2)
        except OSError:  # no fd 2 (embedded interpreter): nothing to route
            yield []
            return
        captured: list[str] = []
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield captured
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                sink.seek(0)
                # a decoder may echo a file's bytes (RPly: "Unexpected token 'W\xffq=...'"): escaped, never raw
                text = sink.read(1 << 16).decode(errors="backslashreplace")
                for line in text.splitlines():
                    if line.strip():
                        captured.append(inputs.one_line(line.strip()))
                        _native_log.debug("%s", line)


def decode_image(data: bytes, flags: int) -> np.ndarray | None:
    """``cv2.imdecode`` of ``data`` (None if OpenCV cannot decode it); the decoder's stderr goes to the debug log.

    OpenCV is never given a path: ``cv2.imread`` of a path holding bytes that are not UTF-8 (a
    lone surrogate in Python's str) crashes the process (SIGSEGV, nothing printed), so every image
    is read by Python (``read_image``) and decoded from memory. A ``cv2.error`` is raised as
    ``ValueError`` with OpenCV's last line.
    """
    import cv2

    try:
        with native_stderr_to_log():
            return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise ValueError(msg) from None


def read_image(path: Path, flags: int, what: str = "image") -> np.ndarray | None:
    """The one way a reader reads an image file: bounded by ``MAX_IMAGE_BYTES``, decoded by ``decode_image``.

    Returns None when OpenCV cannot decode the bytes; a file that cannot be read, is too large or
    that the decoder refuses raises FrameError naming ``path`` (``what`` says which image).
    """
    try:
        raw = inputs.read_bounded(path, MAX_IMAGE_BYTES)
    except inputs.InputProblem as exc:
        raise FrameError(f"{path}: {what} {exc}") from None
    if len(raw) > MAX_IMAGE_BYTES:
        raise FrameError(f"{path}: {what} is larger than {MAX_IMAGE_BYTES >> 20} MiB")
    try:
        return decode_image(raw, flags)
    except ValueError as exc:
        raise FrameError(f"{path}: cannot decode the {what} ({exc})") from None


class UnusableColour:
    """The one announcer of a colour image that comes with a depth frame but cannot be used: the file
    ``rgb.txt`` lists missing or undecodable, a bag's colour message that does not decode.

    Colour is for the panels and the tracker, never the map: the depth frame is fused without it, in every
    command, so ``process``, ``process --report`` and ``inspect`` commit the same site (a missing colour
    image skipped the whole frame in the commands that read colour). Each is one WARNING naming it, at
    most ``observers.MAX_SKIP_WARNINGS`` a source (an image read twice said once), then one line that the
    rest are not announced. A colour image of another size than the depth is no such image: the frame is
    refused (``pipeline``'s colour check; the TUM reader's from the image's header, before decoding it). ``log``:
    the reader's logger.
    """

    def __init__(self, source: str, log: logging.Logger) -> None:
        self.source, self.log = source, log
        self.count = 0
        self._said: set[str] = set()

    def unusable(self, index: int, why: str) -> None:
        """The colour image of frame ``index`` cannot be used, for ``why`` (a message naming the image)."""
        from evland3d.observers import MAX_SKIP_WARNINGS

        if why in self._said:
            return
        self.count += 1
        if self.count <= MAX_SKIP_WARNINGS:
            self._said.add(why)
            self.log.warning("%s: frame %d is fused without colour", why, index)
        elif self.count == MAX_SKIP_WARNINGS + 1:
            self.log.warning(
                "%s: more colour images cannot be used: their frames are fused without colour (not announced)",
                self.source,
            )


def quantise_depth(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) uint16 = round(depth_m * depth_scale); 0 for no return, non-finite or out of range."""
    scaled = np.asarray(depth_m, dtype=np.float64) * depth_scale
    ok = np.isfinite(scaled) & (scaled > 0) & (scaled < 65535.5)
    q = np.zeros(scaled.shape, dtype=np.uint16)
    q[ok] = np.round(scaled[ok]).astype(np.uint16)
    if np.count_nonzero(np.isfinite(scaled) & (scaled >= 65535.5)):
        log.warning(
            "depth beyond %.1f m does not fit uint16 at depth_scale %g; stored as 0", 65535 / depth_scale, depth_scale
        )
    return q
