"""The one way results are written: a locked run folder, atomic files, crash-safe JSON lines.

- ``RunFolder(path)`` creates the folder, takes an exclusive ``fcntl.flock`` on
  ``path/.evland3d.lock`` (a second run into the same folder is refused with an
  ``OutputError`` instead of interleaving with the first) and removes the result
  files an earlier run left there (``RESULT_NAMES``), so a folder never holds
  files of two runs: a run that fails leaves no earlier ``decision.json`` beside
  its own ``frames.jsonl``. Only what a run of ours could have written is removed
  (``clearable``: a result file that is a regular file, a result folder holding
  only PNG images); anything else under a result name (a folder ``decision.json/``,
  a file ``panels``, a ``panels/`` holding the user's files) is refused in one line
  naming it, before anything is removed; the removal is all or nothing (``RunFolder._remove_all``: an
  immutable file leaves the earlier run whole). Other files in the folder are left alone. Only a run folder is
  cleared: one holding ``.evland3d.lock`` (``is_run_folder``, the one definition of "evland3d made this
  folder"); result-named files in a folder without it are the user's (``users_results``: a hand-written
  ``config.yaml``, a TUM recording given to ``--record``), refused in one line, nothing written. A recording's
  folder (``simulate --record``) follows the same rule with ``RECORDING_NAMES``: a
  new recording never lists an earlier one's images or lines; ``evaluate --out`` with
  ``EVALUATION_NAMES``, ``sitl --out`` with ``SITL_NAMES``. A folder holding another kind's files (another
  kind's names, a ROS 2 bag) is refused, never mixed (``another_kind``). The folder itself is also locked exclusive
  (``inputs.FolderLock``, before anything is created in it): a recording that a running command reads
  (``open_source`` holds it shared) is refused, not rewritten under the reader.
- ``write_atomic(path, data)`` writes a temporary file in the same folder, fsyncs
  it and renames it over ``path`` (``os.replace``): a reader sees the old file or
  the whole new one, never a part. Every whole-file result goes through it (JSON,
  YAML, NPZ, CSV tables, Markdown, HTML, figures: ``save_figure``), so a fault
  (a full disk) is reported naming the file.
- ``LineFile(path)`` / ``JsonLines(path)`` append one line (CSV row, JSON object) at a
  time; a write that fails (a full disk) is cut back to the last whole line before the
  error is raised. A regular file is locked (``flock``) while it is open, so a second
  writer (two ``onboard`` runs given one ``--log``) is refused instead of interleaving;
  a FIFO nothing reads is refused instead of blocking the run. A file opened to be written anew
  (``mode="w"``, the onboard log) is emptied once locked, and only if it is empty or one of its kind
  (``Overwritable``: told by its first line); a user's file there is refused in one line.
- Files are created with the permissions the umask gives (0644 usually), like any other
  file the user writes, not the 0600 of a temporary file.
- An output path that is, or runs through, a dangling symbolic link is refused
  (``refuse_dangling_link``, called by every writer and by ``make_folder``): writing through it
  would create a file or folder wherever the link points, and ``mkdir`` only said "File exists".

- An output at or inside a result name of another run folder (``--live-record cx/decision.json``,
  ``--log cx/frames.jsonl``) is refused (``in_a_run_folder``, through ``refuse_outputs_over_inputs``), and
  so is one at a file of a recording evland3d did not make (``in_a_recording``: ``--log other/depth.txt``).
- ``say(*lines)``: every result line a command prints on stdout, each on one line (``inputs.one_line``).
- ``standard_streams()`` (the command line's entry point): fd 0-2 closed or full is no fault of the run.

Every ``OSError`` becomes one ``OutputError`` line naming the file and the cause
(``No space left on device``, ``Permission denied``).
"""

from __future__ import annotations

import errno
import io
import json
import logging
import math
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from evland3d.errors import OutputError, OutputGone, process_fault
from evland3d.inputs import SYMLINK_LOOP, counted, one_line, symlink_loop

log = logging.getLogger(__name__)

#: what a run writes into its folder (process, inspect, simulate, onboard's default log folder)
RESULT_NAMES = (
    "decision.json",
    "frames.jsonl",
    "config.yaml",
    "belief.npz",
    "report.html",
    "panels",
    "landing.json",
    "trajectory.csv",
    "onboard.jsonl",
)
#: what ``simulate --record`` writes into its folder (a TUM recording, sim/recording.py, and its ground truth)
RECORDING_NAMES = (
    "depth",
    "rgb",
    "depth.txt",
    "rgb.txt",
    "groundtruth.txt",
    "accelerometer.txt",
    "camera.json",
    "ground_truth.npz",
)
#: what ``simulate --record-format`` writes: a TUM folder (``RECORDING_NAMES``, a run folder), or a ROS bag
#: (``io.rosbag_writer``): "mcap" / "sqlite3" a ROS 2 bag folder, "ros1" a ``.bag`` file
RECORD_FORMATS = ("tum", "mcap", "sqlite3", "ros1")


def refuse_record_path(path: str | Path, fmt: str) -> None:
    """``OutputError`` (one line) when a recording of ``fmt`` cannot be written at ``path``, before anything runs.

    "tum": nothing here (its folder is a ``RunFolder`` with ``RECORDING_NAMES``: an earlier recording there
    is replaced). A ROS bag is only ever written new (rosbags' writers refuse an existing output): an
    existing path (file, folder, link) is refused, so is a dangling link on the way and a parent that is
    no folder; "ros1" also needs a ``.bag`` suffix (what ``process`` reads as a ROS 1 bag).
    """
    if fmt not in RECORD_FORMATS:
        raise ValueError(f"fmt must be one of {RECORD_FORMATS}, got {fmt!r}")
    if fmt == "tum":
        return
    p = Path(path)
    if fmt == "ros1" and p.suffix.lower() != ".bag":
        raise OutputError(
            f"{p}: a ROS 1 bag (--record-format ros1) is a .bag file; give a --record path ending in .bag"
        )
    refuse_dangling_link(p)
    if os.path.lexists(p):
        raise OutputError(
            f"{p}: exists already, and a ROS bag (--record-format {fmt}) is only ever written new (rosbags' "
            "writers refuse an existing output); remove it or give another --record"
        )
    why = not_a_folder(p)  # "P: runs through Q, which is a file, not a folder"
    if why is not None:
        raise OutputError(why)


#: what ``evaluate`` writes into its ``--out`` besides results.csv and run.json: the whole suite's summary
EVALUATION_SUMMARY_NAMES = (
    "summary.csv",
    "summary.md",
    "summary.png",
    "cost.csv",
    "sensitivity.csv",
    "sensitivity.png",
)
#: what ``evaluate`` writes into its ``--out`` (evaluation/report.py)
EVALUATION_NAMES = ("results.csv", "run.json", *EVALUATION_SUMMARY_NAMES)
#: what ``sitl --out`` writes (sim/sitl.py)
SITL_NAMES = ("sitl.json", "trajectory.csv")
#: the lock file of a run folder, and its mark: a folder holding it was made (or first written) by an
#: evland3d run (``RunFolder`` creates it; nothing else in evland3d does), so the result-named files in it
#: are an earlier run's, to be cleared; result-named files in a folder without it are the user's
LOCK_NAME = ".evland3d.lock"
#: the folder (in the run folder) an earlier run's files are moved into while they are cleared
#: (``RunFolder._remove_all``); one left by a run killed then is removed by the next run
CLEARING_PREFIX = ".evland3d-clearing."
#: the result names that are folders, and what a run writes into them: PNG images only (panels, a
#: recording's depth/ and rgb/), plus the temporary file of one being written
FOLDER_NAMES = ("panels", "depth", "rgb")
#: every name a run of any command writes into its folder, and the lock that marks the folder as a run's
RUN_FOLDER_NAMES = tuple(dict.fromkeys((*RESULT_NAMES, *RECORDING_NAMES, *EVALUATION_NAMES, *SITL_NAMES, LOCK_NAME)))


def is_run_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder an evland3d run made: it holds ``LOCK_NAME`` (the one definition)."""
    try:
        return os.path.isdir(path) and os.path.lexists(Path(path) / LOCK_NAME)
    except (OSError, ValueError):
        return False


def users_results(folder: str | Path, names: Sequence[str], option: str) -> str | None:
    """Why ``folder`` cannot take a run's ``names``: it is no run folder (``is_run_folder``) and holds one of
    them, the user's (a hand-written ``config.yaml``, a TUM recording given to ``--record``), never cleared
    nor overwritten. One line naming the folder and the file; None when the folder is free or absent."""
    if not os.path.isdir(folder) or is_run_folder(folder):
        return None
    for name in names:
        p = Path(folder) / name
        if os.path.lexists(p):
            return (
                f"{p}: not written by evland3d ({folder} holds no {LOCK_NAME}: no evland3d run made this "
                f"folder); move it or give another {option}"
            )
    return None


#: the kinds of run folder, by the names each writes, and what a folder holding them holds (for the error line)
RUN_KINDS: tuple[tuple[tuple[str, ...], str], ...] = (
    (RESULT_NAMES, "the results of an earlier evland3d run"),
    (RECORDING_NAMES, "a recording"),
    (EVALUATION_NAMES, "the results of an earlier evland3d evaluate"),
    (SITL_NAMES, "the results of an earlier evland3d sitl run"),
)
#: a recording of another format than the TUM folder ``simulate --record`` writes: a ROS 2 bag's folder
#: (``metadata.yaml``, its storage files), a ROS bag or MCAP file
BAG_SUFFIXES = (".db3", ".mcap", ".bag")
#: a recording of point clouds (``io.cloud``: a folder of them, one frame each, in any letter case)
CLOUD_SUFFIXES = (".ply", ".pcd")
#: the files of a cloud folder besides its clouds: camera-frame clouds' poses, the camera model
CLOUD_SIDE_NAMES = ("poses.txt", "camera.json")


def cloud_files(entries: Sequence[str]) -> list[str]:
    """The names among a folder's ``entries`` that make it a recording of point clouds (what ``process``
    reads: ``io.registry``), with its ``CLOUD_SIDE_NAMES`` when it has any cloud; [] when it has none."""
    clouds = [n for n in entries if Path(n).suffix.lower() in CLOUD_SUFFIXES]
    return clouds + [n for n in CLOUD_SIDE_NAMES if n in entries] if clouds else []


def another_kind(folder: str | Path, names: Sequence[str], option: str) -> str | None:
    """Why ``folder`` cannot take a run that writes ``names``: it holds files of another kind of run or
    recording, which a run of this kind would neither clear nor replace (they would stay beside its own):
    another kind's result names (``RUN_KINDS``; ``decision.json`` in a ``--record`` folder, ``depth.txt`` in
    an ``--out`` folder), or a recording of another format (a ROS 2 bag's ``metadata.yaml``, ``*.db3``;
    ``*.mcap`` / ``*.bag`` in a folder no evland3d run made: one a run made may hold its ``--live-record``,
    and so may the folder this run is making, whose ``--live-record`` the live view created first
    (``this_runs_file``: ``process --out cy --live-record cy/view.mcap`` was refused for its own MCAP);
    point clouds, ``*.ply`` / ``*.pcd``: ``cloud_files``, a folder ``process`` reads as a recording, also
    the folder of a ``process FOLDER/000.ply`` source).
    A folder no evland3d run made holding one of ``names`` is the user's (``users_results``).
    One line naming the folder, what it holds and the option; None when the folder is free or absent."""
    opt = option.rsplit(" ", 1)[-1]
    try:
        if not os.path.isdir(folder):
            return None
        entries = sorted(os.listdir(folder))
    except (OSError, ValueError):
        return None
    own = set(names)
    recording = own & set(RECORDING_NAMES) == own
    bag = [n for n in entries if n == "metadata.yaml" or n.endswith(".db3")]
    if not is_run_folder(folder):
        bag += [n for n in entries if n.endswith((".mcap", ".bag")) and n not in bag]
    bag = [n for n in bag if not this_runs_file(Path(folder) / n)]  # its own --live-record, made just before
    if bag:
        what = "a ROS 2 bag" if "metadata.yaml" in bag or any(n.endswith(".db3") for n in bag) else "a ROS bag"
        return f"{option} {folder}: holds {what} ({', '.join(bag[:3])}); give another {opt}"
    clouds = cloud_files(entries)  # what process would read from it: a recording, whoever made it
    if clouds:
        shown = ", ".join(clouds[:3]) + (", ..." if len(clouds) > 3 else "")
        never = "" if recording else "; results never go into a recording"
        return f"{option} {folder}: holds a recording of point clouds ({shown}){never}; give another {opt}"
    users = users_results(folder, names, opt)  # the user's files under our names: said as such
    if users is not None:
        return users
    for kind, what in RUN_KINDS:
        found = [n for n in kind if n not in own and n in entries]
        if found:
            shown = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "")
            never = "" if recording or kind is not RECORDING_NAMES else "; results never go into a recording"
            return f"{option} {folder}: holds {what} ({shown}){never}; give another {opt}"
    return None


def in_a_run_folder(path: str | os.PathLike) -> tuple[Path, str] | None:
    """(run folder, result name) when ``path`` is, or lies inside, one of the results (``RUN_FOLDER_NAMES``) of
    an evland3d run folder (``is_run_folder``) that contains it; else None.

    Links are followed both ways: a parent that is a link into a run folder, and a final link to one of its
    files. ``cx/decision.json`` and ``cx/panels/a.png`` are a run's; ``cx/notes.txt`` and ``cx`` itself are not.
    """
    for p in dict.fromkeys((Path(os.path.abspath(path)), Path(_real(path)))):
        for folder in p.parents:
            if is_run_folder(folder):
                name = p.relative_to(folder).parts[0]
                if name in RUN_FOLDER_NAMES:
                    return folder, name
    return None


def a_recordings_file(folder: Path, name: str) -> str | None:
    """What recording ``folder`` is ("a TUM recording", "a ROS 2 bag", "a recording of point clouds") when
    ``name`` in it is one of that recording's files (anything already in a bag's folder), or a file a reader
    of it would read (``accelerometer.txt`` beside ``depth.txt``, another ``.ply`` in a cloud folder), else None.

    Whoever made the folder: a TUM, SUN or NYU download holds no ``LOCK_NAME``. A file of another name in the
    folder (``rec/notes.txt``) is none."""
    try:
        if name in RECORDING_NAMES and os.path.lexists(folder / "depth.txt"):
            return "a TUM recording"
        if os.path.lexists(folder / "metadata.yaml") and os.path.lexists(folder / name):  # its storage files
            return "a ROS 2 bag"
        if (Path(name).suffix.lower() in CLOUD_SUFFIXES or name in CLOUD_SIDE_NAMES) and cloud_files(
            os.listdir(folder)
        ):
            return "a recording of point clouds"
    except (OSError, ValueError):
        pass
    return None


def in_a_recording(path: str | os.PathLike) -> tuple[Path, str, str] | None:
    """(recording folder, name, what it is) when ``path`` is, or lies inside, a file of a recording
    (``a_recordings_file``) that contains it; else None. Links are followed as by ``in_a_run_folder``:
    ``other/groundtruth.txt``, ``other/depth/x.png``, ``bag/metadata.yaml``, ``clouds/003.ply`` are a
    recording's; ``other/notes.txt`` and ``other`` itself are not."""
    for p in dict.fromkeys((Path(os.path.abspath(path)), Path(_real(path)))):
        for folder in p.parents:
            name = p.relative_to(folder).parts[0]
            what = a_recordings_file(folder, name)
            if what is not None:
                return folder, name, what
    return None


def _ours_in_a_folder(name: str) -> bool:
    return name.endswith(".png") or (name.startswith(".") and name.endswith(".tmp"))


def clearable(path: Path, name: str) -> str | None:
    """Why ``path`` (result name ``name``) is not something a run of ours wrote, else None (absent too).

    A result file must be a regular file; a result folder (``FOLDER_NAMES``) a folder holding only
    regular PNG files. Anything else there is the user's: "is a folder, not a result file ...",
    "holds sub/, which no evland3d run writes there", and is never removed.
    """
    import stat

    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if name in FOLDER_NAMES:
        if not stat.S_ISDIR(mode):
            kind = "a symbolic link" if stat.S_ISLNK(mode) else "a file" if stat.S_ISREG(mode) else "not a folder"
            return f"is {kind}, not the folder of images an evland3d run writes there"
        for entry in os.scandir(path):
            if not (entry.is_file(follow_symlinks=False) and _ours_in_a_folder(entry.name)):
                shown = entry.name + ("/" if entry.is_dir(follow_symlinks=False) else "")
                return f"holds {shown}, which no evland3d run writes there"
        return None
    if stat.S_ISREG(mode):
        return None
    kind = (
        "a folder"
        if stat.S_ISDIR(mode)
        else "a symbolic link"
        if stat.S_ISLNK(mode)
        else "a FIFO (named pipe)"
        if stat.S_ISFIFO(mode)
        else "not a regular file"
    )
    return f"is {kind}, not a result file an evland3d run writes"


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` sets it, racing other threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permissions of a result file: what ``open(path, "w")`` would give (0o666 less the umask)."""
    return 0o666 & ~_umask()


def _why(exc: OSError) -> str:
    return exc.strerror or errno.errorcode.get(exc.errno or 0, exc.__class__.__name__)


def output_error(path: str | Path, exc: OSError, what: str = "cannot write") -> OutputError:
    """The one-line error for an OSError while writing ``path``; one the process ran out of file descriptors
    or memory for is said as that (``errors.process_fault``), never as the file's fault."""
    fault = process_fault(exc)
    if fault is not None:
        return OutputError(str(fault))
    return OutputError(f"{path}: {what} ({_why(exc)})")


def dangling_link(path: str | Path) -> Path | None:
    """The first component of ``path`` (itself included) that is a link to nothing (or a link loop), else None."""
    p = Path(path)
    for q in (*reversed(p.parents), p):
        try:
            if os.path.islink(q) and not os.path.exists(q):
                return q
        except (OSError, ValueError):  # a component too long (ENAMETOOLONG) or a NUL: the writer says so
            return None
    return None


def refuse_dangling_link(path: str | Path) -> None:
    """``OutputError`` (one line) when ``path`` is, or runs through, a dangling symbolic link.

    Such a link is never followed: the output would appear wherever it points (or fail as "File exists").
    A link to an existing file or folder is an ordinary output path.
    """
    q = dangling_link(path)
    if q is None:
        return
    try:
        target = os.readlink(q)
    except OSError:
        target = "?"
    where = "is" if q == Path(path) else f"runs through {q}, which is"
    # a link that leads back to itself is no link to a missing file: named as the inputs name it (inputs.SYMLINK_LOOP)
    what = "a symbolic link loop" if symlink_loop(q) == SYMLINK_LOOP else "a dangling symbolic link"
    raise OutputError(f"{path}: {where} {what} (to {target}); remove the link or give another path")


def _kind(path: str | Path) -> str | None:
    """What ``path`` is when it is there and no folder ("a file", "a FIFO (named pipe)", ...), else None."""
    import stat

    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    if stat.S_ISDIR(mode):
        return None
    if stat.S_ISREG(mode):
        return "a file"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    return "a socket" if stat.S_ISSOCK(mode) else "a device"


def not_a_folder(path: str | Path) -> str | None:
    """Why ``path`` cannot be a folder: "P: is a file, not a folder", "P: runs through Q, which is a file, ..."."""
    p = Path(path)
    for q in (*reversed(p.parents), p):
        kind = _kind(q)
        if kind is not None:
            where = "is" if q == p else f"runs through {q}, which is"
            return f"{p}: {where} {kind}, not a folder"
    return None


def make_folder(path: str | Path, what: str = "cannot write the results") -> Path:
    """Create the output folder ``path`` (and its parents); one ``OutputError`` line naming it otherwise.

    A path that is (or runs through) a file, a FIFO, a socket or a device: "P: is a file, not a folder"
    (mkdir said "File exists"). Any other refusal: "P: WHAT (the system's reason)", e.g. "File name too long".
    """
    p = Path(path)
    refuse_dangling_link(p)
    why = not_a_folder(p)
    if why is not None:
        raise OutputError(why)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = not_a_folder(p)
        raise (OutputError(why) if why else output_error(p, exc, what)) from None
    _note_made(p)
    return p


#: the run folders this process holds locked (``RunFolder``): real path -> (st_dev, st_ino) of the lock file it
#: holds there, so a result written into one is written only while the folder at that path is still this run's
#: (``refuse_unless_still_ours``)
_LOCKED_FOLDERS: dict[str, tuple[int, int]] = {}
#: the folders this process made inside those (``make_folder``: panels/, a recording's depth/ and rgb/): real path
#: -> (st_dev, st_ino), checked likewise (h23: panels/ replaced mid-run, 20 PNGs said over 3)
_MADE_FOLDERS: dict[str, tuple[int, int]] = {}


def _real_or_none(path: str | os.PathLike) -> str | None:
    """The real path of ``path`` (links and ``..`` resolved by the file system, as the folder itself is), None
    when it cannot be had (the working folder removed, and ``path`` relative to it)."""
    try:
        return os.path.realpath(path)
    except OSError:
        return None


def file_identity(path: str | os.PathLike) -> tuple[int, int] | None:
    """(st_dev, st_ino) of what ``path`` names (links followed), None when nothing can be had."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _where_now(fd: int) -> str | None:
    """Where the file open at ``fd`` is now (Linux ``/proc/self/fd``), None when removed or unknown."""
    try:
        now = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return None
    return None if now.endswith(" (deleted)") else now


def refuse_unless_still_ours(path: str | Path) -> None:
    """``OutputGone`` when ``path`` lies in a run folder this process locked (``RunFolder``), or in a folder it
    made there (``make_folder``), that is no longer there: removed, moved away or replaced while the run wrote into
    it (the run folder's ``LOCK_NAME`` gone or another run's; a subfolder of another identity). A result written by
    its path would then go into another run's folder beside that run's files (h20 F1: two runs' results in one
    folder, both exit 0) or into a folder nobody locks. Paths are compared as the file system resolves them
    (``--out LINK/..``); a working folder removed under a relative path is left to the write to say."""
    real = _real_or_none(path)
    if real is None:
        return
    here = Path(real)
    for folder in here.parents:
        made = _MADE_FOLDERS.get(str(folder))
        if made is not None and file_identity(folder) != made:
            raise OutputGone(
                f"{folder}: removed, moved or replaced while this run wrote into it; {here.relative_to(folder)} not "
                "written there"
            )
        held = _LOCKED_FOLDERS.get(str(folder))
        if held is None:
            continue
        if file_identity(folder / LOCK_NAME) == held:
            return
        raise OutputGone(
            f"{folder}: removed, moved or replaced while this run wrote into it (it no longer holds this run's "
            f"{LOCK_NAME}); {here.relative_to(folder)} not written there, so as not to mix two runs' files"
        )


def _note_made(folder: Path) -> None:
    """Keep ``folder``'s identity when it lies in a run folder this process locked (``_MADE_FOLDERS``)."""
    real = _real_or_none(folder)
    if real is None or real in _LOCKED_FOLDERS or not any(str(p) in _LOCKED_FOLDERS for p in Path(real).parents):
        return
    ident = file_identity(real)
    if ident is not None:
        _MADE_FOLDERS[real] = ident


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Replace ``path`` by ``data`` atomically (temp file in the same folder + fsync + rename); in a run folder,
    only while it is still this run's (``refuse_unless_still_ours``)."""
    p = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    refuse_unless_still_ours(p)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
        with os.fdopen(fd, "wb") as f:
            os.fchmod(fd, file_mode())
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
        tmp = None
        _fsync_dir(p.parent)
    except OSError as exc:
        raise output_error(p, exc) from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def write_json_atomic(path: str | Path, obj) -> None:
    """``obj`` as indented JSON, atomically."""
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def keep_marked_failed(failed: OutputError, path: str | Path, record: dict, what: str) -> str:
    """A run's result file could not be written (``failed``: a full disk, its folder removed): ``record``, what
    was computed (the decision, the flight so far), written to ``path`` with ``"failed": "<failed's line>"`` so
    nothing claims a complete run. Returns the line to raise, saying whether ``what`` was kept. The one rule of
    every command (``process``'s decision.json, ``simulate``'s landing.json, ``sitl``'s sitl.json)."""
    try:
        write_json_atomic(path, {**record, "failed": str(failed)})
    except OutputError as again:
        return f"{failed}; {Path(path).name} not written either ({again})"
    return f'{failed}; {what} is kept in {path}, marked "failed"'


def write_npz_atomic(path: str | Path, **arrays) -> None:
    """``np.savez_compressed`` into a buffer, then written atomically."""
    import numpy as np

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_atomic(path, buf.getvalue())


def save_figure(fig, path: str | Path, **savefig_kwargs) -> Path:
    """A matplotlib figure rendered in memory, then written atomically: an error names ``path``.

    (``fig.savefig(path)`` writes through Pillow, whose ``OSError`` on a full disk names no file.)
    """
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **savefig_kwargs)
    write_atomic(path, buf.getvalue())
    return Path(path)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a directory: the rename is still atomic
        pass
    finally:
        os.close(fd)


def _is_regular(fd: int) -> bool:
    import stat

    return stat.S_ISREG(os.fstat(fd).st_mode)


#: (st_dev, st_ino) of every output file this process holds open and locked (``_open_locked``, until
#: ``_close_locked``): this run's own, e.g. the ``--live-record`` the live view created in ``--out`` before
#: the run folder was made (``this_runs_file``)
_HELD: set[tuple[int, int]] = set()


def this_runs_file(path: str | Path) -> bool:
    """Whether ``path`` (not followed, when a link) is an output file this process holds open (``_HELD``)."""
    try:
        st = os.lstat(path)
    except (OSError, ValueError):
        return False
    return (st.st_dev, st.st_ino) in _HELD


def _close_locked(fd: int) -> None:
    """Close a descriptor of ``_open_locked`` (which releases its lock), and forget it as this run's."""
    try:
        st = os.fstat(fd)
        _HELD.discard((st.st_dev, st.st_ino))
    except OSError:
        pass
    os.close(fd)


def _open_locked(path: Path, flags: int, what: str, busy: Path | None = None) -> int:
    """Open ``path`` for writing (created, not truncated) and, if it is a regular file, ``flock`` it.

    The one lock of an output file: a second writer (another run given the same path) is refused with
    ``OutputError`` instead of interleaving with the first, naming ``busy`` (the path the user gave, when
    ``path`` is a file written for it) or ``path``; a FIFO nothing reads is refused at once
    instead of blocking the run. The lock lasts until the descriptor is closed.
    """
    import fcntl

    refuse_dangling_link(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_NONBLOCK | flags, 0o644)
    except OSError as exc:
        if exc.errno == errno.ENXIO:  # a FIFO nothing reads: writing would block the run
            raise OutputError(f"{path}: {what} (a FIFO that no process reads)") from None
        raise output_error(path, exc, what) from None
    try:
        os.set_blocking(fd, True)
        if _is_regular(fd):
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            st = os.fstat(fd)
            _HELD.add((st.st_dev, st.st_ino))
    except OSError as exc:
        _close_locked(fd)
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise OutputError(
                f"{busy or path}: another evland3d run is writing this file (give another path)"
            ) from None
        raise output_error(path, exc, what) from None
    return fd


class FileLock:
    """Holds the output lock of ``path`` (``_open_locked``) for a file another library writes by name.

    The Foxglove SDK opens ``--live-record`` itself: taking this lock first refuses a second run's
    recording into the same file. The file is created if missing, never truncated here. ``close``
    releases it. ``ours`` (``Overwritable``): the library will write the file anew, so a regular file that is
    not empty and not of that kind (the user's notes given as ``--live-record``) is refused in one line,
    untouched, as ``LineFile`` refuses it. ``for_path``: the path the user gave, when ``path`` is a file written
    for it (``RECORD.partial``): a second run is refused naming it.
    """

    def __init__(
        self, path: str | Path, what: str = "", ours: Overwritable | None = None, for_path: Path | None = None
    ):
        self.path = Path(path)
        self._fd: int | None = _open_locked(self.path, 0, f"cannot write{what}", for_path)
        self._real = _real_or_none(self.path)
        if ours is not None and _is_regular(self._fd):
            try:
                why = _not_ours(self.path, self._fd, ours)
            except OutputError:
                self.close()
                raise
            if why is not None:
                self.close()
                raise OutputError(f"{self.path}: {why}")

    def gone(self) -> str | None:
        """How the file is no longer at ``path`` (``not_at_its_path``: the SDK writes it by its descriptor), None
        while it is."""
        return None if self._fd is None else not_at_its_path(self._real, self._fd)

    def close(self) -> None:
        if self._fd is not None:
            _close_locked(self._fd)
            self._fd = None


def refuse_if_written(path: str | Path, for_path: str | Path | None = None) -> None:
    """``OutputError`` (one line, naming ``for_path`` or ``path``) when another process holds the output lock of the
    regular file ``path`` (``_open_locked``): a run is writing it. Nothing is created or locked here."""
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return
    try:
        if _is_regular(fd):
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise OutputError(
                f"{for_path or path}: another evland3d run is writing this file (give another path)"
            ) from None
    finally:
        os.close(fd)


def refuse_unless_ours(path: str | Path, ours: Overwritable) -> None:
    """``OutputError`` (one line) when ``path`` is a regular file that is not empty and not of ``ours``'s kind,
    as ``FileLock(ours=...)`` refuses it, for a file that is only replaced at the end (renamed over): nothing is
    created, opened for writing or locked here. A missing path or one that is no regular file passes."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise output_error(path, exc, f"cannot read it to see what it holds; give another {ours.option}") from None
    try:
        why = _not_ours(Path(path), fd, ours) if _is_regular(fd) else None
    finally:
        os.close(fd)
    if why is not None:
        raise OutputError(f"{path}: {why}")


class Overwritable:
    """What a line file of one kind is, for ``LineFile(mode="w", ours=...)``: ``kind`` names it ("an evland3d
    onboard log"), ``is_one(first_line)`` tells one by its first line (bytes, without the newline), ``option``
    is the option that names the file ("--log"), ``told`` how one is told ("its first line is no record of
    one", for the error line). An empty file is always taken: nothing in it is lost."""

    #: how much of a file is read for its first line
    FIRST_LINE_BYTES = 1 << 20

    def __init__(self, kind: str, is_one, option: str, told: str = "its first line is no record of one"):
        self.kind = kind
        self.is_one = is_one
        self.option = option
        self.told = told


def _not_ours(path: Path, fd: int, ours: Overwritable) -> str | None:
    """Why the regular file ``path`` (open as ``fd``, locked) is not to be emptied: it is not empty and its
    first line is not one of ``ours``; None when it may be. Raises ``OutputError`` when the process ran out of
    file descriptors or memory to read it (``errors.process_fault``)."""
    try:
        if os.fstat(fd).st_size == 0:
            return None
        with open(path, "rb") as f:  # the descriptor is write-only: read the file it locks, by its name
            if (os.fstat(f.fileno()).st_dev, os.fstat(f.fileno()).st_ino) != (
                os.fstat(fd).st_dev,
                os.fstat(fd).st_ino,
            ):
                return f"was replaced while it was opened; give another {ours.option}"
            first = f.readline(Overwritable.FIRST_LINE_BYTES)
    except OSError as exc:
        fault = process_fault(exc)
        if fault is not None:  # out of file descriptors: the run's fault, not the file's
            raise OutputError(str(fault)) from None
        return f"cannot read it to see what it holds ({_why(exc)}); give another {ours.option}"
    if ours.is_one(first.rstrip(b"\r\n")):
        return None
    return (
        f"not {ours.kind} ({ours.told}), and {ours.option} writes the file anew; move it or give another {ours.option}"
    )


def not_at_its_path(real: str | None, fd: int) -> str | None:
    """How the regular file open at ``fd``, opened at the real path ``real``, is no longer there ("removed",
    "moved to X", "replaced by another file"), None while it is (a device or a pipe, or ``real`` unknown: None)."""
    if real is None:
        return None
    try:
        held = os.fstat(fd)
        if not stat.S_ISREG(held.st_mode):
            return None
        st = os.stat(real)
        if (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino):
            return None
    except FileNotFoundError:
        pass
    except OSError:
        return None  # cannot tell (a folder on the way unreadable): not said
    now = _where_now(fd)
    if now is not None and now != real:
        return f"moved to {now}"
    return "removed" if not os.path.lexists(real) else "replaced by another file"


class LineFile:
    """Append-only text file (CSV, JSON lines): each line written whole or not at all, fsynced on close.

    A failed write (ENOSPC, EIO) truncates the file back to the end of the last whole
    line and raises ``OutputError``; lines written before stay intact. A regular file is
    locked for the writer's lifetime (a second ``LineFile`` on it raises ``OutputError``);
    a FIFO with no reader raises ``OutputError`` at once instead of waiting for one.
    ``what``: how the error names the file ("cannot write" + what).

    ``mode="w"`` empties a regular file once it is locked. ``ours`` (with "w"): what a file of this kind
    is, ``(first_line) -> why not``, None when it is one (``Overwritable``): a regular file that is not
    empty and not one (a user's notes given as ``--log``) is refused in one line, left as it was, as
    ``clearable`` leaves what no run of ours wrote.
    """

    def __init__(self, path: str | Path, mode: str = "w", what: str = "", ours: Overwritable | None = None):
        self.path = Path(path)
        self._what = f"cannot write{what}"
        self._fd: int | None = None
        fd = _open_locked(self.path, os.O_APPEND if mode == "a" else 0, self._what)
        try:
            if mode == "w" and _is_regular(fd):  # truncated only once it is ours
                if ours is not None:
                    why = _not_ours(self.path, fd, ours)
                    if why is not None:
                        raise OutputError(f"{self.path}: {why}")
                os.ftruncate(fd, 0)
            self._can_seek = self._seekable(fd)  # a pipe or a terminal cannot be cut back: lines go as they are
            self._end = os.lseek(fd, 0, os.SEEK_END) if self._can_seek else 0
        except OSError as exc:
            _close_locked(fd)
            raise output_error(self.path, exc, self._what) from None
        except BaseException:
            _close_locked(fd)
            raise
        self._fd = fd
        self._real = _real_or_none(self.path)  # where it is: checked at close (the working folder may go)

    @staticmethod
    def _seekable(fd: int) -> bool:
        try:
            os.lseek(fd, 0, os.SEEK_CUR)
            return True
        except OSError:
            return False

    def write_line(self, text: str) -> None:
        """Append ``text`` and a newline."""
        if self._fd is None:
            raise OutputError(f"{self.path}: written after close")
        data = memoryview((text + "\n").encode())
        try:
            while data:
                n = os.write(self._fd, data)
                data = data[n:]
        except BaseException as exc:  # a full disk, or an interrupt between two partial writes
            if self._can_seek:
                try:
                    os.ftruncate(self._fd, self._end)
                    os.lseek(self._fd, self._end, os.SEEK_SET)
                except OSError:
                    pass
            if isinstance(exc, OSError):
                raise output_error(self.path, exc, self._what) from None
            raise
        if self._can_seek:
            self._end = os.lseek(self._fd, 0, os.SEEK_CUR)

    def check_writable(self) -> None:
        """The ``OutputError`` the next line would raise (``write_line``), before any is written, nothing
        left in the file: an empty write (a device that refuses every write, /dev/full, says ENOSPC to it)
        and, in a regular file, one byte written at its end then cut back (a full disk, a quota)."""
        if self._fd is None:
            raise OutputError(f"{self.path}: written after close")
        try:
            os.write(self._fd, b"")
            if self._can_seek and _is_regular(self._fd):
                try:
                    os.write(self._fd, b"\n")
                finally:
                    os.ftruncate(self._fd, self._end)
                    os.lseek(self._fd, self._end, os.SEEK_SET)
        except OSError as exc:
            raise output_error(self.path, exc, self._what) from None

    def close(self) -> None:
        """fsync and close; ``OutputError`` when that fails, or when the file is no longer at its path (removed,
        moved or replaced while the run wrote it: its lines went into a file nobody will find, h20 F1)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.fsync(fd)
        except OSError as exc:
            if exc.errno not in (errno.EINVAL, errno.EROFS):  # a pipe or /dev/null cannot be synced
                _close_locked(fd)
                raise output_error(self.path, exc, self._what) from None
        gone = not_at_its_path(self._real, fd)
        _close_locked(fd)
        if gone is not None:
            raise OutputGone(f"{self.path}: {gone} while this run wrote it; its lines are not there")

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _StreamThatNeverFails:
    """A standard stream (stderr) whose writes never fail the run: at the first that does (``2>/dev/full``,
    a disk that filled, a pipe whose reader left) its descriptor is pointed at /dev/null and the rest is
    dropped, what is pending too. Everything else is the wrapped stream's."""

    def __init__(self, stream):
        self._stream = stream

    def _drop(self) -> None:
        try:
            _null_onto(self._stream.fileno())
            self._stream.flush()  # what was pending goes to /dev/null: not written again at exit
        except (OSError, ValueError, AttributeError):
            pass

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except OSError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError:
            self._drop()

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _null_onto(fd: int) -> None:
    """Point descriptor ``fd`` at /dev/null (opened on it when it was closed)."""
    null = os.open(os.devnull, os.O_RDWR)
    if null != fd:
        os.dup2(null, fd)
        os.close(null)


def standard_streams() -> None:
    """Make the standard streams of the process safe to write, whatever it was started with.

    Called once, first, by the command line's entry point. A descriptor 0, 1 or 2 that is closed
    (``2>&-``, ``>&-``, a service manager) is opened on /dev/null: the next file the run opens would
    otherwise get that number, and a decoder's complaint on fd 2 (libpng) or ``native_stderr_to_log``
    would land in it. ``sys.stdout`` / ``sys.stderr`` that Python left ``None`` for a closed descriptor
    write to /dev/null, and stderr never fails a write (``_StreamThatNeverFails``: a full one is a missing
    one). A full stdout is still reported (``cli``: "<stdout>: No space left on device", exit 2): it carries
    the results' summary. The run itself goes on as usual, its exit code unchanged.
    """
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            try:
                _null_onto(fd)
            except OSError:
                pass
    for name, fd in (("stdout", 1), ("stderr", 2)):
        if getattr(sys, name) is None:
            try:
                setattr(sys, name, open(fd, "w", buffering=1, errors="backslashreplace", closefd=False))
            except OSError:
                continue
    # a path the stream's encoding cannot write (`é_out` under PYTHONIOENCODING=ascii or the C locale) is
    # written escaped (`\xe9_out`), as the error lines already are: it was a UnicodeEncodeError traceback at
    # the last print, after the results were written
    for stream in (sys.stdout, sys.stderr):
        reconfigure = getattr(stream, "reconfigure", None)
        if reconfigure is not None and getattr(stream, "errors", None) == "strict":
            try:
                reconfigure(errors="backslashreplace")
            except (OSError, ValueError):
                pass
    if sys.stderr is not None and not isinstance(sys.stderr, _StreamThatNeverFails):
        sys.stderr = _StreamThatNeverFails(sys.stderr)


def say(*lines: str, flush: bool = False) -> None:
    """Print each of ``lines`` to stdout on one line: control characters in a path it names (a newline or an
    ESC in a folder's name) shown escaped (``inputs.one_line``), as the error lines on stderr show them. The
    one way a command's result lines are printed (``cli``, ``ros2``): ``--out $'a\nb'`` printed "results in a"
    and "b/ (...)" on two lines, an ESC went to the terminal raw."""
    for line in lines:
        print(one_line(line), flush=flush)


def as_folder(path: str | Path) -> str:
    """``path`` as a result line names a folder: with one trailing "/" (``--record rec/`` printed "rec//")."""
    text = str(path)
    return text if text.endswith("/") else text + "/"


def finite_or_null(value):
    """``value`` with every non-finite float (NaN, +-inf) in it, at any depth, made None (JSON ``null``)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value


class JsonLines(LineFile):
    """``LineFile`` of one JSON object per line; ``default`` as for ``json.dumps`` (values JSON cannot hold).

    Every line is valid JSON: a non-finite number is written ``null`` (``json.dumps`` wrote ``NaN``,
    which no JSON reader takes: a clock made NaN by a bad ``sitl://`` speed-up made every line of the
    onboard log unreadable).
    """

    def __init__(
        self, path: str | Path, mode: str = "w", what: str = "", default=None, ours: Overwritable | None = None
    ):
        super().__init__(path, mode, what, ours)
        self._default = default

    def _default_finite(self, value):
        if self._default is None:
            raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")
        return finite_or_null(self._default(value))

    def write(self, obj: dict) -> None:
        try:
            line = json.dumps(obj, default=self._default, allow_nan=False)
        except ValueError:  # a NaN or an infinity somewhere in it
            line = json.dumps(finite_or_null(obj), default=self._default_finite, allow_nan=False)
        self.write_line(line)


def _lock_the_folder(path: Path, option: str, folder: bool = True):
    """``inputs.FolderLock`` exclusive on a run folder (or a recording file, ``folder=False``): refused in one
    line while a reader holds it shared (``open_source``) or another run holds it; taken before anything is
    created in the folder."""
    import fcntl

    from evland3d.inputs import FolderInUse, FolderLock

    try:
        return FolderLock(path, exclusive=True, folder=folder)
    except FolderInUse:
        if not folder:
            raise OutputError(f"{path}: a running evland3d command is reading it (give another {option})") from None
    except OSError as exc:
        raise output_error(path, exc, "cannot lock the output folder") from None
    try:  # a writer holds its lock file too; a reader holds none (non-blocking: a FIFO there is never waited on)
        lock = os.open(path / LOCK_NAME, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(lock)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise OutputError(
                f"{path}: another evland3d run is writing into this folder (give another {option})"
            ) from None
    kind = "recording" if option == "--record" else "folder"
    raise OutputError(
        f"{path}: a running evland3d command is reading this {kind} (give another {option}, or wait for it to end)"
    )


def lock_written_folder(path: str | Path, option: str = "--record", folder: bool = True):
    """The exclusive ``inputs.FolderLock`` of a folder another library writes (a ROS 2 bag's, which rosbags
    creates itself, so no ``RunFolder``), or of such a file (``folder=False``: a ROS 1 ``.bag``):
    ``open_source`` refuses to read it until ``close()``. One line (``OutputError``) if a run or a reader
    holds it."""
    return _lock_the_folder(Path(path), option, folder)


class RunFolder:
    """A run's output folder, locked for the run's lifetime and cleared of an earlier run's results.

    Use as a context manager (or call ``close``); ``path / name`` gives a file in it. ``names``: the
    files and folders a run writes there (``RESULT_NAMES``; ``RECORDING_NAMES`` for a recording);
    ``option``: the command-line option that names the folder, for the error lines.
    """

    def __init__(
        self, path: str | Path, clear: bool = True, names: tuple[str, ...] = RESULT_NAMES, option: str = "--out"
    ):
        import fcntl

        what = "cannot write the recording" if option == "--record" else "cannot write the results"
        self.path = make_folder(path, what)
        self._names = names
        self._option = option
        self._lock = None
        self._folder_lock = _lock_the_folder(self.path, option)  # before anything is created in it
        try:
            self._refuse_the_users_files()  # before the lock file marks the folder as a run's
        except BaseException:
            self.close()
            raise
        try:
            self._lock = self._open_lock_file()
        except BaseException:
            self.close()
            raise
        try:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            self.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputError(
                    f"{self.path}: another evland3d run is writing into this folder (give another {option})"
                ) from None
            raise output_error(self.path, exc, "cannot lock the output folder") from None
        st = os.fstat(self._lock.fileno())
        self._held = (st.st_dev, st.st_ino)
        self._real = _real_or_none(self.path)  # the key of this folder's entry, kept: the cwd may go
        if self._real is not None:
            _LOCKED_FOLDERS[self._real] = self._held
        if clear:
            try:
                self._clear()
            except BaseException:
                self.close()
                raise

    def _open_lock_file(self):
        """The folder's ``LOCK_NAME``, created if missing, opened to be locked. One that is there and no regular
        file (a FIFO, a folder, a dangling link) is refused in one line saying what it is (``inputs.file_problem``'s
        words): opening a FIFO said "cannot write the results (UnsupportedOperation)"."""
        import stat

        from evland3d.inputs import file_problem

        lock = self.path / LOCK_NAME
        why = file_problem(lock)
        if why is not None and why != "not found":
            raise OutputError(
                f"{lock}: {why}, not the lock file an evland3d run writes; remove it or give another {self._option}"
            )
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NONBLOCK | os.O_CLOEXEC, file_mode())
        except OSError as exc:
            raise output_error(self.path, exc, "cannot write the results") from None
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):  # replaced between the look and the open
            os.close(fd)
            from evland3d.inputs import kind_problem

            raise OutputError(
                f"{lock}: {kind_problem(mode)}, not the lock file an evland3d run writes; remove it or give another "
                f"{self._option}"
            )
        return open(fd, "r+b", buffering=0)

    def _refuse_the_users_files(self) -> None:
        """``OutputError`` (one line naming the folder and a file) when the folder is no run folder
        (``is_run_folder``: no ``LOCK_NAME``) and holds something under a result name: the user's, never
        cleared nor overwritten (a hand-written ``config.yaml``, a TUM recording given to ``--record``)."""
        why = another_kind(self.path, self._names, self._option)
        if why is not None:
            raise OutputError(why)

    def _clear(self) -> None:
        """Remove what an earlier run of ours wrote, and only that (``clearable``); refuse anything else.

        Everything is checked before anything is removed: a refused folder is left as it was. The removal
        is all or nothing too (``_remove_all``): a file that cannot be removed (an immutable one, a result
        folder that is not writable) leaves the earlier run whole, not without its ``decision.json``.
        """
        found = []
        for name in self._names:
            p = self.path / name
            try:
                why = clearable(p, name)
            except OSError as exc:
                raise output_error(p, exc, "cannot read the earlier run's file") from None
            if why is not None:
                raise OutputError(f"{p}: {why}; move it or give another {self._option}")
            if os.path.lexists(p):
                found.append(p)
        if found:
            self._remove_all(found)
        for stale in self.path.glob(".*.tmp"):  # temporary files of a run that was killed
            try:
                if not self._a_killed_runs_temporary(stale):
                    continue  # the user's (".notes.tmp", a run folder so named): never removed
                if stale.name.startswith(CLEARING_PREFIX):
                    shutil.rmtree(stale)  # an earlier run's files, being cleared when that run was killed
                else:
                    stale.unlink()
            except OSError:
                pass

    def _a_killed_runs_temporary(self, p: Path) -> bool:
        """``p`` is what only an evland3d run leaves in this folder when killed: ``write_atomic``'s temporary
        file of one of this folder's names (``.decision.json.ab12cd34.tmp``: ``tempfile.mkstemp``'s 8
        characters), a regular file, or ``_remove_all``'s clearing folder (``mkdtemp``'s name) that is no run
        folder itself. Any other hidden ``.tmp`` is the user's: ``.notes.tmp``, a ``--live-record .view.tmp``."""
        if p.is_symlink():
            return False
        rand = r"\.[a-z0-9_]{8}\.tmp"
        if re.fullmatch(re.escape(CLEARING_PREFIX[:-1]) + rand, p.name):
            return p.is_dir() and not os.path.lexists(p / LOCK_NAME)
        names = "|".join(re.escape(n) for n in self._names)
        return bool(re.fullmatch(rf"\.(?:{names}){rand}", p.name)) and p.is_file()

    def _remove_all(self, found: list[Path]) -> None:
        """Remove ``found`` (files and result folders of PNG images) all, or none of them.

        Each is first moved aside into a new folder in this one (a rename needs what a removal needs: the
        folder's write permission, no immutable or append-only flag), a result folder's images one by one
        and then the folder; only once all are moved is that folder deleted. A move that fails puts back
        every one moved before it, and the error line says nothing was removed.
        """
        try:
            aside = Path(tempfile.mkdtemp(prefix=CLEARING_PREFIX, suffix=".tmp", dir=self.path))
        except OSError as exc:
            raise output_error(self.path, exc, "cannot remove the earlier run's files") from None
        moved: list[tuple[Path, Path]] = []  # (where it was, where it is), in the order moved

        def move(src: Path, dst: Path) -> None:
            try:
                os.rename(src, dst)
            except OSError as exc:
                raise output_error(src, exc, "cannot remove the earlier run's file") from None
            moved.append((src, dst))

        try:
            for p in found:
                if p.is_dir() and not p.is_symlink():
                    entries = aside / f"{p.name}.entries"
                    entries.mkdir()
                    for entry in sorted(os.listdir(p)):
                        move(p / entry, entries / entry)
                move(p, aside / p.name)
        except BaseException as exc:
            lost = []
            for src, dst in reversed(moved):
                try:
                    os.rename(dst, src)
                except OSError:
                    lost.append(src)
            if lost:
                log.error("%s: could not put back %s; it is in %s", self.path, counted(len(lost), "file"), aside)
            else:
                shutil.rmtree(aside, ignore_errors=True)  # empty folders only
            if isinstance(exc, OutputError):
                if lost:
                    raise OutputError(
                        f"{exc}; {counted(len(lost), 'file')} of the earlier run could not be put back: in {aside}"
                    ) from None
                raise OutputError(f"{exc}; nothing of the earlier run was removed") from None
            raise
        try:
            shutil.rmtree(aside)
        except OSError as exc:  # each was removable where it was: not expected; the next run removes it
            log.warning("%s: could not delete the earlier run's files moved there (%s)", aside, _why(exc))

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def close(self) -> None:
        if getattr(self, "_folder_lock", None) is not None:
            self._folder_lock.close()  # type: ignore[union-attr]
            self._folder_lock = None
        if getattr(self, "_lock", None) is not None:
            real = getattr(self, "_real", None)
            if real is not None and _LOCKED_FOLDERS.get(real) == getattr(self, "_held", None):
                del _LOCKED_FOLDERS[real]
                for made in [m for m in _MADE_FOLDERS if Path(real) in Path(m).parents]:
                    del _MADE_FOLDERS[made]
            self._lock.close()  # releases the flock
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def standard_stream_file(path: str | os.PathLike) -> str | None:
    """The stream ("stdout" or "stderr") when ``path`` is the regular file the process's fd 1 or fd 2 writes to
    (``--log /dev/stdout > so.txt``, ``--log so.txt > so.txt``: the same st_dev and st_ino), else None.

    Only a regular file: its writers each keep an offset, so the log's lines and the printed ones
    overwrite each other (the first record was lost, two lines cut). A pipe or a terminal has no offset:
    ``--log /dev/stdout | jq`` gets every line whole."""
    import stat

    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    if not stat.S_ISREG(st.st_mode):
        return None
    for fd, name in ((1, "stdout"), (2, "stderr")):
        try:
            stream = os.fstat(fd)
        except OSError:  # closed
            continue
        if (stream.st_dev, stream.st_ino) == (st.st_dev, st.st_ino):
            return name
    return None


def _real(path: str | os.PathLike) -> str:
    return os.path.realpath(os.fspath(path))


def _same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    try:
        return os.path.samefile(a, b)  # a hard link or a bind mount too
    except (OSError, ValueError):
        return _real(a) == _real(b)


def _inside(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    p, f = _real(path), _real(folder)
    return p != f and os.path.commonpath([p, f]) == f


def _linked_into(path: str | os.PathLike, folder: Path) -> bool:
    """Whether ``path`` is a file of ``folder``'s tree under another name (a hard link)."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return False
    for root, _, names in os.walk(folder):
        for name in names:
            try:
                other = os.stat(os.path.join(root, name))
            except OSError:
                continue
            if (other.st_dev, other.st_ino) == (st.st_dev, st.st_ino):
                return True
    return False


def _at_a_result_name(path, folder, names: Sequence[str]) -> str | None:
    """The name of ``folder``'s results that ``path`` is, or lies inside (``folder/panels/x``), else None."""
    for name in names:
        target = Path(folder) / name
        if _same_file(path, target) or _inside(path, target):
            return name
    return None


def a_folders_name(path: str | os.PathLike) -> str | None:
    """Why ``path``, as the user wrote it, names a folder and so cannot be an output file: "is a folder's name
    (it ends in /)" (``newdir/``, ``out/.``, ``..``); None otherwise. ``Path`` drops a trailing slash: the
    live view made a file ``newdir`` and then failed ("Is a directory"), ``--log newdir2/`` wrote the log
    into a file ``newdir2``. The one rule of every output file (``refuse_outputs_over_inputs``)."""
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if text.endswith(("/", os.sep)):
        return "is a folder's name (it ends in /)"
    last = os.path.basename(text)
    if last in (".", ".."):
        return f"is a folder's name (it ends in {last})"
    return None


def refuse_outputs_over_inputs(
    inputs: Sequence[str | os.PathLike | None],
    files: Sequence[tuple[str, str | os.PathLike | None]] = (),
    folders: Sequence[tuple] = (),
) -> None:
    """Refuse (``OutputError``, one line) a run one of whose outputs would overwrite or append to one of
    its inputs, or to another of its outputs: every pair is checked, before anything is written.

    ``inputs``: every path the run reads (the config, the source file or recording folder, a scene
    mesh, a signing key); one that is no file or folder is skipped (a built-in name, ``realsense``,
    ``/dev/null``). A
    folder among them is a recording: each file already in it is an input.
    ``files``: (option, path) of output files (``--log``, ``--live-record``), as the user wrote them: one
    that names a folder (``a_folders_name``: ``newdir/``) is refused first.
    ``folders``: (option, path, names[, whole]) of output folders and the names the run writes there
    (``RESULT_NAMES``, ``RECORDING_NAMES``, ...); ``whole`` (``--record``: a new recording fills the
    folder) also refuses a folder that holds an input anywhere in it.

    Refused: an output file that is an input (same file, links resolved, a hard link too) or lies
    inside a source folder (links resolved; a hard link of one of its files too); an output folder that
    is a source folder or lies inside one (``--out REC/depth``: inputs are never modified), or one of whose result
    names is (or holds) an input; two outputs that are one file or folder, or an output at (or inside)
    a result name of an output folder (``--live-record OUT/frames.jsonl``), or inside an output file
    (``--record-format mcap --record B --out B/o``: a ROS bag's folder is its writer's), or an output file
    that is the regular file the run's stdout or stderr goes to (``standard_stream_file``); an output at (or
    inside) a result name of another evland3d run folder (``in_a_run_folder``: ``--live-record cx/decision.json``,
    ``--log cx/frames.jsonl``, ``--out cx/panels``), which would replace or append to that run's results; an
    output at (or inside) a file of a recording that is not the source (``in_a_recording``: a TUM folder's
    ``groundtruth.txt``, a bag's folder, a cloud folder's clouds), whoever made it.
    A path not given (None or "") is skipped.
    """
    # a file or a folder (a device such as /dev/null is no content an output could overwrite)
    ins = [Path(p) for p in inputs if p and (os.path.isfile(p) or os.path.isdir(p))]
    src_dirs = [p for p in ins if os.path.isdir(p)]
    outs_files = [(o, p) for o, p in files if p]
    outs_folders = [(f[0], f[1], tuple(f[2] or ()), bool(f[3]) if len(f) > 3 else f[2] is None) for f in folders]
    outs_folders = [f for f in outs_folders if f[1]]

    def refuse(option: str, path, why: str):
        raise OutputError(f"{option} {path}: {why}; give another path (an output never overwrites an input)")

    for option, path in outs_files:  # before anything: a file's writer made a file of the folder's name
        why = a_folders_name(path)
        if why is not None:
            raise OutputError(f"{option} {path}: {why}; give a file's path")

    # outputs against inputs
    for option, path in outs_files:
        for inp in ins:
            if _same_file(path, inp):
                refuse(option, path, f"is an input of this run ({inp})")
        for src in src_dirs:
            if _inside(path, src) or (os.path.lexists(path) and _linked_into(path, src)):
                refuse(option, path, f"lies inside the source recording {src}")
    for option, folder, names, whole in outs_folders:
        for inp in ins:
            if inp in src_dirs and _real(folder) == _real(inp):
                refuse(option, folder, "is the source recording's folder")
            if inp in src_dirs and _inside(folder, inp):  # results mixed into the recording's folders
                refuse(option, folder, f"lies inside the source recording {inp}")
            if whole and (_same_file(inp, folder) or _inside(inp, folder)):
                refuse(option, folder, f"holds an input of this run ({inp})")
            name = _at_a_result_name(inp, folder, names)
            if name is not None:
                refuse(option, folder, f"would overwrite an input of this run ({inp}) with its {name}")
    # outputs against each other
    for i, (option, folder, _, _) in enumerate(outs_folders):
        for other, other_folder, _, _ in outs_folders[:i]:
            if _real(folder) == _real(other_folder):  # two runs' files in one folder, one lock taken twice
                raise OutputError(f"{option} {folder}: is also the {other} folder; give two different folders")
    for i, (option, path) in enumerate(outs_files):
        for other, other_path in outs_files[:i]:
            if _same_file(path, other_path):
                raise OutputError(f"{option} {path}: is also the {other} file; give two different files")
        stream = standard_stream_file(path)  # the run's own stdout or stderr is an output too
        if stream is not None:
            raise OutputError(
                f"{option} {path}: is the file this run's {stream} goes to, and two writers of one file (each at its "
                "own offset) write over each other's lines; give another path"
                + (" (or pipe stdout: | cat > FILE)" if stream == "stdout" else "")
            )
    outputs = [*outs_files, *((o, f) for o, f, _, _ in outs_folders)]
    for option, path in outputs:
        for other, other_path in outs_files:  # a file (or a ROS bag) is one output its writer owns whole
            if _inside(path, other_path):
                raise OutputError(
                    f"{option} {path}: lies inside {other_path}, the {other} output of this run; give another path"
                )
        for other, folder, names, _ in outs_folders:
            if other == option and _real(path) == _real(folder):
                continue
            name = _at_a_result_name(path, folder, (*names, LOCK_NAME))  # its lock is the run's too (h18 P6)
            if name is not None:
                raise OutputError(
                    f"{option} {path}: is the {other} folder's {name}, another output of this run; give another path"
                )
            if _real(path) == _real(folder):
                raise OutputError(f"{option} {path}: is the {other} folder; give another path")
    # an output folder holding the user's files under its result names: refused before anything is written
    for option, folder, names, _ in outs_folders:
        why = another_kind(folder, names, option)
        if why is not None:
            raise OutputError(why)
    # outputs against another run's results (``process --out cy --live-record cx/decision.json``)
    for option, path in [*outs_files, *((o, f) for o, f, _, _ in outs_folders)]:
        found = in_a_run_folder(path)
        if found is not None:
            folder, name = found
            if not os.path.isabs(path) and not os.path.relpath(folder).startswith(".."):
                folder = Path(os.path.relpath(folder))  # as the user gave it
            raise OutputError(
                f"{option} {path}: would write over {folder / name}, a file of another evland3d run, "
                f"written or being written (its results or its recording, in {folder}); give another path"
            )
    # outputs into a recording no run of ours made (``--live-record other/groundtruth.txt``, ``--log other/depth.txt``)
    for option, path in [*outs_files, *((o, f) for o, f, _, _ in outs_folders)]:
        found_in = in_a_recording(path)
        if found_in is not None:
            folder, name, what = found_in
            if not os.path.isabs(path) and not os.path.relpath(folder).startswith(".."):
                folder = Path(os.path.relpath(folder))  # as the user gave it
            shown = name + ("/" if os.path.isdir(folder / name) else "")
            if os.path.lexists(folder / name):
                why = f"would write over a file of the recording {folder} ({shown}, of {what})"
            else:
                why = f"would add a file to the recording {folder} ({shown}, which a reader of {what} reads with it)"
            raise OutputError(f"{option} {path}: {why}; give another path")
