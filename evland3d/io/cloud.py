"""PLY / PCD reader: one file, or a folder of them sorted by name, one frame each."""

from __future__ import annotations

import logging
import mmap
import re
import struct
import typing
from pathlib import Path

import numpy as np
import open3d as o3d

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.checks import DEFAULT_MAX_POSE_RATE_DPS, DEFAULT_MAX_POSE_SPEED_MPS
from evland3d.inputs import counted, file_problem, one_line
from evland3d.io.base import Reader
from evland3d.io.common import (
    MAX_PLAUSIBLE_METRES,
    native_stderr_to_log,
    present,
    read_camera_json,
    read_tum_trajectory,
    warn_unread_side_files,
)
from evland3d.outputs import CLOUD_SUFFIXES
from evland3d.types import Frame

log = logging.getLogger(__name__)

T = typing.TypeVar("T")


class CloudReader(Reader):
    """Point clouds in the world frame, or in the camera frame when ``poses.txt`` gives T_world_cam."""

    camera_images = False  # no image to track the site in: process and inspect only

    def __init__(
        self,
        path: str | Path,
        rate_hz: float = 10.0,
        max_pose_speed_mps: float = DEFAULT_MAX_POSE_SPEED_MPS,
        max_pose_rate_dps: float = DEFAULT_MAX_POSE_RATE_DPS,
    ):
        p = Path(path)
        self.path = str(p)
        if p.is_dir():
            self.files, folder = _clouds_in(p, say_folders=True), p
            if not self.files:
                raise SourceError(f"{p}: folder holds no .ply or .pcd files")
        elif p.is_file():
            self.files, folder = [p], p.parent
        else:
            raise SourceError(f"{p}: no such file or folder")
        self.poses = None
        self.pose_glitch = np.zeros(len(self.files), dtype=bool)
        self.stamps = np.arange(len(self.files), dtype=float) / (rate_hz if rate_hz > 0 else 10.0)
        # the clouds poses.txt gives a line each, in order: the folder's, also when one file of it is the source
        posed = self.files
        if present(folder / "poses.txt"):
            stamps, poses, glitch = read_tum_trajectory(folder / "poses.txt", max_pose_speed_mps, max_pose_rate_dps)
            k = None  # the source's line when it is one cloud of the folder
            if not p.is_dir():
                posed = _clouds_in(folder, say_folders=False)
                k = next((i for i, f in enumerate(posed) if f.name == p.name), None)
            if len(poses) != len(posed) or (k is None and not p.is_dir()):
                alone = (
                    ""
                    if p.is_dir()
                    else f" (one line a cloud, in the order of their names, so {p.name}'s is not known: "
                    "give each cloud its line)"
                )
                raise SourceError(
                    f"{folder / 'poses.txt'}: {counted(len(poses), 'pose')} for "
                    f"{counted(len(posed), 'cloud file')}{alone}"
                )
            back = [i for i in range(1, len(stamps)) if stamps[i] <= stamps[i - 1]]
            if back:
                raise SourceError(
                    f"{folder / 'poses.txt'}: timestamps must increase (pose {back[0] + 1} "
                    f"is not later than pose {back[0]})"
                )
            if k is not None:  # one cloud of a posed folder: its own line (one a cloud, in the folder's order)
                stamps, poses, glitch = stamps[k : k + 1], poses[k : k + 1], glitch[k : k + 1]
            self.poses, self.stamps, self.pose_glitch = poses, stamps, glitch
        if len(posed) > 1:
            _warn_names_out_of_number_order(folder, posed, self.poses is not None)
        posed_by_file = self.poses is not None
        warn_unread_side_files(
            folder,
            "a cloud folder",
            {"poses": "poses.txt", "accelerometer": None, "camera": "camera.json" if posed_by_file else None},
            {
                "accelerometer": "a cloud folder reads no accelerometer: its clouds are in the world frame, or "
                "placed by poses.txt",
                "camera": "a cloud folder reads camera.json only with poses.txt",
            }
            | ({} if posed_by_file else {"poses": "its clouds are read in the world frame, +z up"}),
        )
        self._said_extent = False
        self.intrinsics = None
        if self.poses is not None and present(folder / "camera.json"):
            self.intrinsics, _ = read_camera_json(folder / "camera.json")

    def __len__(self) -> int:
        return len(self.files)

    def timestamp(self, index: int) -> float:
        return float(self.stamps[index])

    def describe(self) -> dict:
        return {
            "path": self.path,
            "layout": "clouds",
            "frames": len(self),
            "frame": "camera (poses.txt)" if self.poses is not None else "world",
            "poses": self.poses is not None,
            "intrinsics": self.intrinsics is not None,
        }

    def read(self, index: int) -> Frame:
        f = self.files[index]
        if self.pose_glitch[index]:
            raise FrameError(f"{f}: its pose in poses.txt is off the trajectory and back (a glitch), not used")
        points = read_cloud_points(f)
        if not self._said_extent and len(points):
            self._said_extent = _warn_extent_beyond_metres(f, points)
        frame = Frame(
            index=index,
            timestamp=float(self.stamps[index]),
            source=str(f),
            points=points,
            points_frame="camera" if self.poses is not None else "world",
            intrinsics=self.intrinsics,
        )
        if self.poses is not None:
            frame.T_world_cam = self.poses[index]
        return frame


def _clouds_in(folder: Path, say_folders: bool) -> list[Path]:
    """The clouds of ``folder`` (its .ply / .pcd files, any case), sorted by name: the frames of a cloud folder,
    and the clouds its ``poses.txt`` gives a line each. A folder named like a cloud is left out (one warning
    when ``say_folders``)."""
    try:
        named = sorted(f for f in folder.iterdir() if f.suffix.lower() in CLOUD_SUFFIXES)
    except OSError as exc:  # a folder that can be searched but not listed
        raise SourceError(f"{folder}: cannot be listed ({exc.strerror or type(exc).__name__})") from None
    folders = [f for f in named if f.is_dir()]  # a folder named 13.ply is no cloud (nor a pose's owner)
    if folders and say_folders:
        log.warning("%s: %s is a folder, not a cloud: left out", folder, ", ".join(f.name for f in folders[:3]))
    return [f for f in named if not f.is_dir()]


def _number_order_key(name: str) -> tuple:
    """A file name's sort key by the numbers in it (decimals too: 1000.15 before 1000.2), its text between."""
    parts = re.split(r"(\d+(?:\.\d+)?)", name)
    return tuple(float(v) if k % 2 else v for k, v in enumerate(parts))


def _warn_names_out_of_number_order(folder: Path, files: list[Path], with_poses: bool) -> None:
    """One warning when the clouds' string order (documented: frames are taken sorted by name) is not the
    order of the numbers in their names, naming the first file out of place.

    Not sorted by the numbers: names of decimal times written with unequal fraction lengths
    (1000.15, 1000.2) sort right as strings, and a natural sort (15 after 2) would reorder them. f1 ...
    f12 with a poses.txt in time order gave f10.ply the pose of line 2 without a word.
    """
    by_number = sorted(files, key=lambda f: (_number_order_key(f.name), f.name))
    k = next((k for k in range(len(files)) if files[k] != by_number[k]), None)
    if k is None:
        return
    pose = f", and takes pose {k + 1} of poses.txt" if with_poses else ""
    width = max(len(m) for f in files for m in re.findall(r"\d+", f.name))
    padded = re.sub(r"\d+", lambda m: m.group().zfill(width), by_number[k].name, count=1)
    hint = f"zero-pad the numbers ({padded} ...)" if padded != by_number[k].name else "rename them"
    log.warning(
        "%s: the clouds are taken in string order of their names, which is not the order of the numbers in "
        "them: %s is cloud %d, before %s%s; if %s was taken first, %s",
        folder,
        files[k].name,
        k + 1,
        by_number[k].name,
        pose,
        by_number[k].name,
        hint,
    )


def _warn_extent_beyond_metres(path: Path, points: np.ndarray) -> bool:
    """One warning (True once said) when a cloud spans more than ``MAX_PLAUSIBLE_METRES``: in millimetres?

    Read in metres, a cloud in mm said only "frame 0 sees nothing inside the grid window".
    """
    lo, hi = np.nanmin(points, axis=0), np.nanmax(points, axis=0)
    span = float(np.max(hi - lo))
    if not span > MAX_PLAUSIBLE_METRES:
        return False
    log.warning(
        "%s: the cloud spans %.0f m (x %.6g..%.6g, y %.6g..%.6g, z %.6g..%.6g): clouds are read in metres; "
        "in millimetres?",
        path,
        span,
        lo[0],
        hi[0],
        lo[1],
        hi[1],
        lo[2],
        hi[2],
    )
    return True


#: a header must end within this many bytes (Open3D's own readers have no bound; 64 KiB refused valid files)
MAX_HEADER_BYTES = 1 << 20
#: largest decompressed size accepted from a binary_compressed PCD (LZF expands at most ~100x anyway)
MAX_PCD_DECOMPRESSED_BYTES = 1 << 31
#: most points a cloud file's header may claim: a depth camera's frame holds ~0.3-1 M, a LiDAR scan a few M, so
#: 50 M is an aggregated map of tens of scans (~2.4 GB read, at ~48 bytes a point: Open3D's and numpy's float64
#: copies). A sparse 4 KB PLY whose header said 170,000,000 vertices (truncated up to the size its header
#: lays out) cost 31 s and 4.15 GB before Open3D's std::bad_alloc
MAX_CLOUD_POINTS = 50_000_000
#: most bytes a cloud file's data may take (after its header): 50,000,000 points of x, y, z, colour and normal
#: (28 bytes) fit in 1.4 GB; a sparse 20 KB PLY of 3,000,000 points of 1,000 floats each (12 GB laid out) passed
#: the point bound and was read for 76 s until stopped
MAX_CLOUD_BYTES = 1 << 31
_PLY_TYPE_BYTES = {
    "char": 1,
    "int8": 1,
    "uchar": 1,
    "uint8": 1,
    "short": 2,
    "int16": 2,
    "ushort": 2,
    "uint16": 2,
    "int": 4,
    "int32": 4,
    "uint": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def check_cloud_header(path: Path) -> int:
    """Validate a PLY/PCD header against the file size before Open3D sees the file; returns the point count.

    Open3D trusts the header: a point count of 10^12 makes it allocate for it, and a
    binary_compressed PCD whose counts do not match its data crashes the interpreter
    (segfault, found by tests/test_fuzz_readers.py). So the counts, field sizes and
    data layout are checked here: a binary body must be exactly the size the header
    lays out, an ascii one must hold no fewer and no more rows than its counts, and
    every count is plain digits (what Open3D's atoi reads). Raises FrameError naming
    the file and the problem.
    """
    size, head = _head(path)
    if path.suffix.lower() == ".ply":
        return _check_ply_header(path, head, size, MAX_CLOUD_POINTS)[0].get("vertex", 0)
    return _check_pcd_header(path, head, size).points


def _head(path: Path) -> tuple[int, bytes]:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            return size, f.read(MAX_HEADER_BYTES)
    except OSError as exc:
        raise FrameError(f"{path}: cannot read the file ({exc.strerror})") from None


def ply_element_counts(path: Path) -> dict[str, int]:
    """``{'vertex': n, 'face': m, ...}``: the element counts of a PLY file whose header agrees with its size.

    The one PLY header check, for point clouds and scene meshes alike: a header that is
    malformed or that claims more elements than the file can hold raises FrameError
    naming the file, before Open3D (which trusts the header) sees it.
    """
    size, head = _head(path)
    return _check_ply_header(path, head, size)[0]


def _header_int(path: Path, text: str, what: str) -> int:
    """A header count: plain ASCII digits only, the one header number parser.

    Open3D reads counts with atoi / stoi, which stop at the first other character: Python's
    ``int`` takes ``40_000`` (and ``+4``, or Arabic digits) where RPly reads 40, so anything
    but digits 0-9 is refused rather than read one way here and another way there.
    """
    if text.isascii() and text.isdigit():
        return int(text)
    if text[:1] == "-" and text[1:].isascii() and text[1:].isdigit():
        raise FrameError(f"{path}: header {what} {text} is negative")
    raise FrameError(f"{path}: header {what} {text!r} is not an integer of plain digits 0-9")


def _require_xyz(path: Path, names: list[str], what: str) -> None:
    """A cloud needs scalar x, y and z: Open3D fills a missing one with uninitialised memory."""
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise FrameError(
            f"{path}: {what} has no {', '.join(missing)} property (it has {', '.join(names) or 'none'}; "
            "a point cloud needs x, y and z)"
        )


class _PlyLayout(typing.NamedTuple):
    """What reading a PLY's vertices without Open3D takes: its format, where the data starts, the vertex rows."""

    fmt: str
    data_offset: int
    vertices: int
    properties: list[tuple[str, str]]  # (name, type) of the vertex element's scalar properties, in order
    vertex_first: bool  # the vertex element comes first and holds no list: its rows can be read directly


_PLY_NUMPY = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2"}
_PLY_NUMPY.update({"ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4"})
_PLY_NUMPY.update({"float": "f4", "float32": "f4", "double": "f8", "float64": "f8"})

#: struct codes of the PLY types a list count may have (integers only; a float count is refused)
_PLY_STRUCT = {
    t: {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}.get(n) for t, n in _PLY_NUMPY.items()
}


#: the line that ends a PLY header: ``end_header`` as its one word (blanks around it read alike by RPly, which
#: reads the header word by word), then a newline; a comment that names end_header is no such line
_PLY_END_LINE = re.compile(rb"\n[ \t]*end_header([ \t\r]*)(\n|$)")


class _PlyEnd(typing.NamedTuple):
    """Where a PLY header ends: the ``end_header`` line's start and newline, and where RPly reads the data from."""

    line: int
    newline: int
    rply_data: int


def _ply_header_end(path: Path, head: bytes) -> _PlyEnd:
    """Where the header of the PLY file whose first bytes are ``head`` ends, as RPly reads it.

    The header ends at the first line that is ``end_header`` (\\r\\n too), not at the first
    ``end_header`` in the text: a comment before it may hold the word ("comment written before
    end_header" was refused, its counts read from half a header). RPly reads the data from the byte
    after the word and one delimiter, and one \\n more when the ``ply`` line ends in \\r\\n.
    """
    m = _PLY_END_LINE.search(head)
    if m is None:
        if len(head) >= MAX_HEADER_BYTES:
            raise FrameError(
                f"{path}: PLY header longer than {MAX_HEADER_BYTES >> 10} KiB "
                f"(no end_header line in its first {MAX_HEADER_BYTES} bytes)"
            )
        raise FrameError(f"{path}: not a PLY file (its header has no end_header line)")
    if not m.group(2):
        raise FrameError(f"{path}: PLY header is not terminated (no newline after end_header)")
    rply = m.start(1) + 1
    if head[3:5] == b"\r\n" and head[rply : rply + 1] == b"\n":
        rply += 1
    return _PlyEnd(m.start() + 1, m.end() - 1, rply)


def _check_ply_header(
    path: Path, head: bytes, size: int, max_points: int | None = None
) -> tuple[dict[str, int], _PlyLayout]:
    """The element counts and vertex layout of a PLY header that agrees with the file's size (FrameError if not);
    a cloud's (``max_points``: ``MAX_CLOUD_POINTS``) of no more vertices, checked before its rows are counted."""
    if not head.startswith(b"ply"):
        raise FrameError(f"{path}: not a PLY file (no 'ply' magic)")
    end, nl, rply_data = _ply_header_end(path, head)
    body = size - (nl + 1)
    fmt, elements = None, []  # [name, count, min bytes per row, values per row, properties]
    vertex_properties: list[str] = []  # the scalar properties of the vertex element
    vertex_types: list[str] = []
    vertex_lists = False  # a list property in the vertex element (no fixed row layout)
    for no, raw in enumerate(head[:end].decode("ascii", "replace").splitlines()[1:], start=2):
        if "\0" in raw:  # RPly reads a header line as a C string: the rest of it would be read as the next tokens
            shown = one_line(raw.strip())
            shown = shown if len(shown) <= 60 else shown[:57] + "..."
            raise FrameError(f"{path}: PLY header line {no} holds a NUL byte, which Open3D cannot read: '{shown}'")
        w = raw.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            elements.append([w[1], _header_int(path, w[2], f"element {w[1]} count"), 0, 0, []])
        elif w[0] == "property" and elements:
            if len(w) == 5 and w[1] == "list" and _PLY_STRUCT.get(w[2]) and w[3] in _PLY_TYPE_BYTES:
                elements[-1][2] += _PLY_TYPE_BYTES[w[2]]  # an empty list: its count only
                elements[-1][4].append((w[2], w[3]))
                vertex_lists = vertex_lists or elements[-1][0] == "vertex"
            elif len(w) == 3 and w[1] in _PLY_TYPE_BYTES:
                elements[-1][2] += _PLY_TYPE_BYTES[w[1]]
                elements[-1][4].append((w[1],))
                if elements[-1][0] == "vertex":
                    if w[2] in vertex_properties:
                        raise FrameError(
                            f"{path}: PLY vertex element declares {w[2]!r} twice (which one is the point's?)"
                        )
                    vertex_properties.append(w[2])
                    vertex_types.append(w[1])
            else:
                raise FrameError(f"{path}: bad PLY property line {raw.strip()!r}")
            elements[-1][3] += 1
        else:
            raise FrameError(f"{path}: bad PLY header line {raw.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FrameError(f"{path}: PLY format {fmt!r} is not ascii or binary")
    if fmt != "ascii" and rply_data != nl + 1:  # blanks after end_header, or \r\n after a \n header
        ply_end = "CRLF" if head[3:5] == b"\r\n" else "LF"
        raise FrameError(
            f"{path}: PLY header line {head[end : nl + 1].decode('ascii', 'replace')!r} does not end as its "
            f"'ply' line does ({ply_end}): Open3D would read the binary data "
            f"from byte {rply_data}, not {nl + 1} where the header ends (garbage points); write end_header alone "
            "on its line, ended as the ply line is"
        )
    # smallest body the header implies: binary rows of fixed size, ascii values of >= 2 bytes ("0 ")
    need = sum(n * (row if fmt != "ascii" else 2 * vals) for _, n, row, vals, _ in elements)
    if fmt == "ascii" and need:
        need -= 1
    if any(e[0] == "vertex" for e in elements):
        _require_xyz(path, vertex_properties, "PLY vertex element")
    claims = ", ".join(f"{n:,} {'vertices' if e == 'vertex' else e + ' elements'}" for e, n, *_ in elements)
    claims = claims or "no elements"
    if need > body:
        raise FrameError(
            f"{path}: PLY header claims {claims}, which need at least {need:,} bytes, "
            f"but the file holds {body:,} after the header (truncated or corrupt)"
        )
    if max_points is not None:
        _refuse_too_many_points(
            path, sum(n for e, n, *_ in elements if e == "vertex"), "PLY header", max_points, body_bytes=body
        )
    if fmt == "ascii":  # one row a line, as every writer puts it: rows past the counts would be dropped unseen
        rows, lines = sum(e[1] for e in elements), _count_rows(path, nl + 1)
        if lines > rows:
            raise FrameError(
                f"{path}: PLY header claims {claims} ({rows:,} rows) but the data holds {counted(lines, 'line')}: "
                "the header does not say what the file holds (its rows past the count would be dropped)"
            )
    else:  # a binary body is exactly its rows: anything else is another layout (ascii rows) or another file
        exact = _ply_binary_bytes(path, nl + 1, elements, fmt == "binary_big_endian", size)
        if exact != body:
            raise FrameError(
                f"{path}: PLY header claims {claims}, which take {exact:,} bytes, but the file holds {body:,} "
                f"after the header ({'truncated or corrupt' if exact > body else 'not what the header says'})"
            )
    counts = {e[0]: e[1] for e in elements}
    layout = _PlyLayout(
        fmt,
        nl + 1,
        counts.get("vertex", 0),
        list(zip(vertex_properties, vertex_types)),
        bool(elements) and elements[0][0] == "vertex" and not vertex_lists,
    )
    return counts, layout


def _ply_binary_bytes(path: Path, offset: int, elements: list, big_endian: bool, size: int) -> int:
    """The size of a binary PLY body as its header lays it out (more than ``size - offset`` when it does not fit).

    Rows of scalars have a fixed size; the rows of an element with a list property (faces)
    are walked by their list counts: all rows alike (triangles) is checked in one numpy pass,
    else row by row.
    """
    end = ">" if big_endian else "<"
    pos = offset
    for _, n, row, _, props in elements:
        if n == 0:
            continue
        if all(len(p) == 1 for p in props):
            pos += n * row
            continue
        if pos >= size:
            return pos + n * row - offset
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            first, where = _ply_row_end(mm, pos, props, end)
            width = first - pos
            if first <= size and pos + n * width <= size:  # all rows like the first? one pass
                dtype = np.dtype(
                    {
                        "names": [f"c{k}" for k in range(len(where))],
                        "formats": [end + _PLY_NUMPY[t] for _, t, _ in where],
                        "offsets": [o - pos for o, _, _ in where],
                        "itemsize": width,
                    }
                )
                rows = np.frombuffer(mm, dtype=dtype, count=n, offset=pos)
                alike = all(bool((rows[f"c{k}"] == c).all()) for k, (_, _, c) in enumerate(where))
                del rows  # the buffer is mm's: released before mm closes
                if alike:
                    pos += n * width
                    continue
            for _ in range(n):
                if pos > size:
                    break
                pos, _ = _ply_row_end(mm, pos, props, end)
        if pos > size:
            break
    return pos - offset


def _ply_row_end(mm: mmap.mmap, pos: int, props: list, end: str) -> tuple[int, list[tuple[int, str, int]]]:
    """Where the binary row at ``pos`` ends, and (offset, type, value) of its list counts; past ``mm`` if cut."""
    where = []
    for p in props:
        if len(p) == 1:
            pos += _PLY_TYPE_BYTES[p[0]]
            continue
        try:
            k = struct.unpack_from(end + _PLY_STRUCT[p[0]], mm, pos)[0]
        except struct.error:  # the count itself is past the end
            return len(mm) + 1, where
        if k < 0:
            k = len(mm)  # a negative count: no such row fits
        where.append((pos, p[0], k))
        pos += _PLY_TYPE_BYTES[p[0]] + k * _PLY_TYPE_BYTES[p[1]]
    return pos, where


def _open3d_cannot_read(layout: _PlyLayout) -> bool:
    """Open3D's PLY reader counts a vertex done at its z: a z before x or y aborts it ("RPly: Aborted by user")."""
    names = [n for n, _ in layout.properties]
    return names.index("z") < max(names.index("x"), names.index("y"))


def _read_ply_vertices(path: Path, layout: _PlyLayout) -> np.ndarray:
    """(N, 3) float64 x, y, z of a PLY whose vertex element comes first and holds scalars only, by numpy."""
    names = [n for n, _ in layout.properties]
    cols = [names.index(c) for c in ("x", "y", "z")]
    try:
        if layout.fmt == "ascii":
            with open(path, "rb") as f:
                f.seek(layout.data_offset)
                rows = np.loadtxt(f, dtype=np.float64, max_rows=layout.vertices, ndmin=2, comments=None)
            if rows.shape != (layout.vertices, len(names)):
                raise ValueError(f"{rows.shape[0]} rows of {rows.shape[1]} values")
            return np.ascontiguousarray(rows[:, cols])
        end = ">" if layout.fmt == "binary_big_endian" else "<"
        dtype = np.dtype([(f"p{i}", end + _PLY_NUMPY[t]) for i, (_, t) in enumerate(layout.properties)])
        rows = np.fromfile(path, dtype=dtype, count=layout.vertices, offset=layout.data_offset)
        if len(rows) != layout.vertices:
            raise ValueError(f"{len(rows)} rows")
        return np.stack([rows[f"p{c}"].astype(np.float64) for c in cols], axis=1)
    except (ValueError, OSError) as exc:
        raise FrameError(
            f"{path}: PLY vertex data does not match its header ({exc}, "
            f"{counted(layout.vertices, 'vertex', 'vertices')} of "
            f"{len(names)} values declared)"
        ) from None


class _PcdLayout(typing.NamedTuple):
    """What reading a PCD's points without Open3D takes: its DATA, where the data starts, its fields."""

    data: str
    data_offset: int
    points: int
    fields: list[tuple[str, str, int, int]]  # (name, TYPE, SIZE, COUNT), in order


def _check_pcd_header(path: Path, head: bytes, size: int) -> _PcdLayout:
    fields: dict[str, list[str]] = {}
    pos = 0
    data = None
    while data is None:
        nl = head.find(b"\n", pos)
        if nl < 0:
            if len(head) >= MAX_HEADER_BYTES:
                raise FrameError(
                    f"{path}: no DATA line in the first {MAX_HEADER_BYTES >> 10} KiB "
                    "(a PCD header longer than that, or not a PCD file)"
                )
            raise FrameError(f"{path}: no DATA line (not a PCD file?)")
        line = head[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        if key == "DATA":
            data = vals[0].lower() if vals else ""
        else:
            fields[key.upper()] = vals
    body = size - pos
    names = fields.get("FIELDS", [])
    if not names:
        raise FrameError(f"{path}: PCD header has no FIELDS")
    _require_xyz(path, names, "PCD header")
    twice = next((n for k, n in enumerate(names) if n in names[:k]), None)
    if twice is not None:
        raise FrameError(f"{path}: PCD header FIELDS declares {twice!r} twice (which one is the point's?)")
    sizes = [_header_int(path, v, "SIZE") for v in fields.get("SIZE", [])]
    counts = [_header_int(path, v, "COUNT") for v in fields.get("COUNT", ["1"] * len(names))]
    types = [t.upper() for t in fields.get("TYPE", [])]
    if not (len(sizes) == len(types) == len(counts) == len(names)):
        raise FrameError(f"{path}: PCD header FIELDS, SIZE, TYPE and COUNT differ in length")
    if any(s not in (1, 2, 4, 8) for s in sizes) or any(t not in ("F", "I", "U") for t in types):
        raise FrameError(f"{path}: PCD header SIZE must be 1, 2, 4 or 8 and TYPE F, I or U")
    layout = _PcdLayout(data, pos, 0, list(zip(names, types, sizes, counts)))
    bad = next(((n, t, s) for n, t, s, _ in layout.fields if t == "F" and s == 1), None)
    if bad is not None:
        raise FrameError(f"{path}: PCD field {bad[0]!r} is TYPE F SIZE 1: no such number (F is 2, 4 or 8 bytes)")
    _check_pcd_viewpoint(path, fields.get("VIEWPOINT"))
    width = _header_int(path, (fields.get("WIDTH") or ["?"])[0], "WIDTH")
    height = _header_int(path, (fields.get("HEIGHT") or ["1"])[0], "HEIGHT")
    points = _header_int(path, (fields.get("POINTS") or [str(width * height)])[0], "POINTS")
    if points != width * height:
        raise FrameError(f"{path}: PCD header POINTS {points} is not WIDTH x HEIGHT ({width} x {height})")
    row = sum(s * c for s, c in zip(sizes, counts))
    values = sum(counts)
    exact = None  # the body's size when the header fixes it
    if data == "ascii":
        need = max(points * 2 * values - 1, 0)
        if need <= body:
            _refuse_too_many_points(path, points, "PCD header", body_bytes=body)
            rows = _count_rows(path, pos)
            if rows < points:  # Open3D fills the missing points with (0, 0, 0): a false patch of ground
                raise FrameError(
                    f"{path}: PCD header claims {counted(points, 'point')} (POINTS, WIDTH x HEIGHT) but the data holds "
                    f"{rows} rows (truncated or corrupt)"
                )
            if rows > points:  # Open3D reads the first POINTS rows: the others (obstacles?) dropped unseen
                raise FrameError(
                    f"{path}: PCD header claims {counted(points, 'point')} (POINTS, WIDTH x HEIGHT) but the data holds "
                    f"{rows} rows: the header does not say what the file holds"
                )
    elif data == "binary":
        need = exact = points * row
    elif data == "binary_compressed":
        if body < 8:
            raise FrameError(f"{path}: binary_compressed PCD without its size words")
        with open(path, "rb") as f:
            f.seek(pos)
            packed, unpacked = struct.unpack("<II", f.read(8))
        if unpacked != points * row or unpacked > MAX_PCD_DECOMPRESSED_BYTES:
            raise FrameError(
                f"{path}: PCD header claims {counted(points, 'point')} ({points * row:,} bytes) but the "
                f"compressed data unpacks to {unpacked:,} bytes"
            )
        need = exact = 8 + packed
    else:
        raise FrameError(f"{path}: PCD DATA {data!r} is not ascii, binary or binary_compressed")
    if need > body:
        raise FrameError(
            f"{path}: PCD header claims {counted(points, 'point')}, which need at least {need:,} bytes, "
            f"but the file holds {body:,} after the header (truncated or corrupt)"
        )
    if exact is not None and exact != body and not _pcl_page_padding(path, size, pos, exact):
        # ascii rows under a binary header, or something appended
        raise FrameError(
            f"{path}: PCD header claims {counted(points, 'point')} of {row} bytes, which take {exact:,} bytes "
            f"({data}), but the file holds {body:,} after the header (not what the header says)"
        )
    _refuse_too_many_points(path, points, "PCD header", body_bytes=body)
    return layout._replace(points=points)


def _refuse_too_many_points(
    path: Path, points: int, what: str, max_points: int | None = None, body_bytes: int = 0
) -> None:
    """FrameError when a cloud's header (``what``) claims more than ``max_points`` (``MAX_CLOUD_POINTS``) points,
    or its data (``body_bytes``, the file after the header) takes more than ``MAX_CLOUD_BYTES``."""
    if body_bytes > MAX_CLOUD_BYTES:
        raise FrameError(
            f"{path}: {what} lays out {body_bytes:,} bytes of data, more than {MAX_CLOUD_BYTES:,} (2 GiB): no depth "
            "camera's frame or LiDAR scan takes as many (a point of many properties, or a sparse file?)"
        )
    bound = MAX_CLOUD_POINTS if max_points is None else max_points
    if points > bound:
        raise FrameError(
            f"{path}: {what} claims {counted(points, 'point')}, more than {bound:,}: no depth camera's frame "
            f"(~1,000,000) or LiDAR scan (a few million) holds as many (read, they would take ~{points * 48 >> 30:,} "
            "GiB of memory)"
        )


#: page sizes old PCL padded its binary PCD files with (file size = a page + the data)
_PCL_PAGES = (4096, 16384, 65536)


def _pcl_page_padding(path: Path, size: int, data_start: int, data_bytes: int) -> bool:
    """Whether the bytes after a binary PCD's data are old PCL's padding: zeros, to a file of a page + the data.

    PCL before 1.8 sized a binary / binary_compressed file as ``lseek(getpagesize() + data_size - 1)``
    (the real clouds in tests/data/real/pcl_test_clouds: 3,901 zeros after their 195 header bytes).
    """
    page = size - data_bytes
    if page not in _PCL_PAGES or data_start >= page:
        return False
    try:
        with open(path, "rb") as f:
            f.seek(data_start + data_bytes)
            tail = f.read(size - data_start - data_bytes)
    except OSError:
        return False
    return not tail.strip(b"\0")


def _open3d_misreads_pcd(layout: _PcdLayout) -> list[tuple[str, str, int, int]]:
    """The x, y, z fields Open3D decodes as 0 in binary data: 8-byte ones (F double, I / U 64-bit) and F half.

    Measured on Open3D 0.20 for every TYPE / SIZE / COUNT of x, y, z (tests/test_hostile_classes.py):
    ascii data is read right whatever the type (strtod / strtol), binary and binary_compressed
    only for F4 and I / U of 1, 2 or 4 bytes (of a COUNT > 1, its first value).
    """
    if layout.data == "ascii":
        return []
    return [f for f in layout.fields if f[0] in ("x", "y", "z") and (f[2] == 8 or f[1:3] == ("F", 2))]


def _read_pcd_binary(path: Path, layout: _PcdLayout) -> np.ndarray:
    """(N, 3) float64 x, y, z of a ``DATA binary`` PCD (packed records, little endian), by numpy.

    A field of COUNT > 1 gives its first value, as Open3D does.
    """
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(f"f{k}", f"<{kinds[t]}{s}", (c,)) for k, (_, t, s, c) in enumerate(layout.fields)])
    names = [n for n, *_ in layout.fields]
    try:
        rows = np.fromfile(path, dtype=dtype, count=layout.points, offset=layout.data_offset)
    except (ValueError, OSError) as exc:
        raise FrameError(f"{path}: PCD binary data cannot be read ({exc})") from None
    if len(rows) != layout.points:
        raise FrameError(f"{path}: PCD binary data holds {len(rows):,} of its {counted(layout.points, 'point')}")
    return np.stack([rows[f"f{names.index(c)}"][:, 0].astype(np.float64) for c in ("x", "y", "z")], axis=1)


#: a PCD VIEWPOINT (tx ty tz qw qx qy qz) that says nothing: the sensor at the cloud's origin, unrotated
PCD_DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
#: the folders whose clouds' VIEWPOINT has been announced (one warning a folder, not one a frame)
_VIEWPOINT_SAID: set[Path] = set()


def _check_pcd_viewpoint(path: Path, vals: list[str] | None) -> None:
    """A PCD VIEWPOINT: FrameError unless 7 finite numbers; one warning a folder unless the default.

    The viewpoint is the sensor's pose in the frame of the points (PCL's convention: the points are
    not moved by it), and Open3D ignores it. The points are read as they are, in the world frame
    (docs/design.md "Contract: inputs"); a sensor pose that says otherwise is announced, not applied.
    """
    if vals is None:
        return
    try:
        v = tuple(float(x) for x in vals)
    except ValueError:
        v = ()
    if len(v) != 7 or not all(np.isfinite(v)):
        raise FrameError(
            f"{path}: PCD header VIEWPOINT {' '.join(vals)!r} is not 7 finite numbers (tx ty tz qw qx qy qz)"
        )
    if np.allclose(v, PCD_DEFAULT_VIEWPOINT) or path.parent in _VIEWPOINT_SAID:
        return
    _VIEWPOINT_SAID.add(path.parent)
    log.warning(
        "%s: PCD VIEWPOINT %s (the sensor's pose) is not applied: the points are read as they are, in the "
        "world frame (as Open3D does); transform the cloud, or give poses.txt, if they are in the sensor's frame",
        path,
        " ".join(vals),
    )


def _count_rows(path: Path, offset: int) -> int:
    """Lines from ``offset`` to the end of ``path``, read in chunks: a last line without its newline counted,
    blank lines and whitespace at the end not."""
    rows, tail, content = 0, 0, False  # tail: newlines after the last byte that is not whitespace
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            while chunk := f.read(1 << 20):
                n = chunk.count(b"\n")
                rows += n
                kept = chunk.rstrip()
                if kept:
                    content, tail = True, n - kept.count(b"\n")
                else:
                    tail += n
    except OSError as exc:
        raise FrameError(f"{path}: cannot read the file ({exc.strerror})") from None
    return rows - tail + content


def read_cloud_points(path: Path) -> np.ndarray:
    """(N, 3) float64 finite points of a PLY/PCD file; NaN points (organised clouds) are dropped.

    The header is validated first (:func:`check_cloud_header`): Open3D trusts it. A file Open3D
    reads wrong (a PLY with z before x or y, a binary PCD with x, y or z as double) is read by
    numpy, or refused when it cannot be.
    """
    why = file_problem(path)
    if why is not None:
        raise FrameError(f"{path}: cloud file {why}")
    size, head = _head(path)
    pts = None
    if path.suffix.lower() == ".ply":
        counts, layout = _check_ply_header(path, head, size, MAX_CLOUD_POINTS)
        points = counts.get("vertex", 0)
        if points and _open3d_cannot_read(layout):  # valid, but Open3D aborts on it
            if not layout.vertex_first:
                order = " ".join(n for n, _ in layout.properties)
                raise FrameError(
                    f"{path}: PLY vertex properties in the order {order} (z before x or y) with the vertex element "
                    "not first or holding a list: Open3D cannot read it (RPly aborts); write x, y, z in that order"
                )
            pts = _read_ply_vertices(path, layout)
    else:
        pcd_layout = _check_pcd_header(path, head, size)
        points = pcd_layout.points
        misread = _open3d_misreads_pcd(pcd_layout)
        if points and misread:  # Open3D gives 0 for each: the obstacles flattened into the floor
            if pcd_layout.data != "binary":
                name, kind, nbytes, _ = misread[0]
                raise FrameError(
                    f"{path}: PCD field {name} is TYPE {kind} SIZE {nbytes} in {pcd_layout.data} data, which "
                    "Open3D decodes as 0 (and LZF is not decoded here): write it as DATA binary or ascii, "
                    "or x, y, z as float32 (TYPE F SIZE 4)"
                )
            pts = _read_pcd_binary(path, pcd_layout)
    if points == 0:
        raise FrameError(f"{path}: cloud is empty (the header declares 0 points)")
    if pts is not None:
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            raise FrameError(f"{path}: cloud holds no finite point")
        return pts
    pcd = read_with_open3d(
        path, "cloud", lambda: o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    )
    pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        raise FrameError(f"{path}: cloud is empty or cannot be decoded")
    return pts


def read_with_open3d(path: Path, what: str, read: typing.Callable[[], T]) -> T:
    """``read()`` (an Open3D reader of ``path``) with its warnings silenced and RPly's lines in the debug log.

    The one definition of a decoder complaint: RPly prints its own ("RPly: Unexpected end of
    file") on stderr before Open3D returns whatever it parsed, which can be uninitialised or a
    part of the file. Such a read raises FrameError "PATH: WHAT cannot be decoded (complaint)".
    """
    prev = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        with native_stderr_to_log() as native:  # RPly prints its own complaint before Open3D returns
            result = read()
    finally:
        o3d.utility.set_verbosity_level(prev)
    complaint = next((line for line in native if "rply" in line.lower() or "error" in line.lower()), None)
    if complaint is not None:  # a failed parse can leave uninitialised data behind: never use it
        shown = complaint if len(complaint) <= 120 else complaint[:117] + "..."
        raise FrameError(f"{path}: {what} cannot be decoded ({shown})")
    return result
