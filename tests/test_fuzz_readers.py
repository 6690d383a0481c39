"""Fuzzing the readers (hypothesis): truncated, bit-flipped and byte-overwritten TUM folders (PNGs and
text files), PLY/PCD files (ascii, binary, binary_compressed) and librealsense bags.

Every mutant must end in the documented outcome: ``SourceError`` when the recording cannot be opened,
else frames that are either decoded (finite, in range) or skipped as ``FrameError``. Any other
exception, a hang (``signal.alarm``) or a crash of the interpreter fails the run. Headers that claim
absurd sizes are refused before anything is allocated for them.
"""

from __future__ import annotations

import contextlib
import json
import resource
import signal
import tempfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evland3d.errors import FrameError, SourceError
from evland3d.io.base import Thinned
from evland3d.io.registry import open_source
from evland3d.types import Frame

HANG_S = 10  # one mutant read must finish within this (they take milliseconds)
W, H = 16, 12


@contextlib.contextmanager
def time_limit(seconds: int):
    def on_alarm(signum, frame):
        raise TimeoutError(f"reader hung for {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def read_everything(source: Path, load_color: bool = True) -> dict:
    """Open and read a source the way the pipeline does; only the documented outcomes may come out."""
    out = {"source_error": 0, "frames": 0, "skipped": 0}
    with time_limit(HANG_S):
        try:
            reader = open_source(str(source), load_color=load_color)
        except SourceError as exc:
            assert str(exc) and "\n" not in str(exc)  # one line, as the CLI prints it
            out["source_error"] = 1
            return out
        with reader:
            for item in reader.frames():
                if isinstance(item, FrameError):
                    assert str(item) and "\n" not in str(item)
                    out["skipped"] += 1
                elif isinstance(item, Thinned):
                    continue
                else:
                    assert isinstance(item, Frame)
                    if item.depth_m is not None:
                        assert np.all(np.isfinite(item.depth_m)) and np.all(item.depth_m >= 0)
                    if item.points is not None:
                        assert np.all(np.isfinite(item.points))
                    out["frames"] += 1
    return out


@st.composite
def mutations(draw, data_len: int):
    """A list of edits of a byte string: truncate at an offset, flip bits, overwrite bytes."""
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "flip+truncate"]))
    edits = []
    if "flip" in kind:
        for _ in range(draw(st.integers(1, 8))):
            edits.append(("flip", draw(st.integers(0, data_len - 1)), draw(st.integers(0, 7))))
    if kind == "overwrite":
        for _ in range(draw(st.integers(1, 4))):
            edits.append(("set", draw(st.integers(0, data_len - 1)), draw(st.integers(0, 255))))
    if "truncate" in kind:
        edits.append(("truncate", draw(st.integers(0, data_len - 1)), 0))
    return edits


def mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for op, i, v in edits:
        if op == "truncate":
            del b[i:]
        elif i < len(b):
            b[i] = b[i] ^ (1 << v) if op == "flip" else v
    return bytes(b)


# --------------------------------------------------------------------------- #
# seeds
# --------------------------------------------------------------------------- #


def _tum_files() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    files = {
        "camera.json": json.dumps(
            {"width": W, "height": H, "depth_scale": 1000.0, "intrinsic_matrix": [20.0, 0, 0, 0, 20.0, 0, 8.0, 6.0, 1]}
        ).encode()
    }
    lines, gt = [], []
    for i in range(3):
        depth = (2000 + rng.integers(0, 50, (H, W))).astype(np.uint16)
        files[f"depth/{i}.png"] = cv2.imencode(".png", depth)[1].tobytes()
        t = 1.0 + 0.1 * i
        lines.append(f"{t:.3f} depth/{i}.png")
        gt.append(f"{t:.3f} 0 0 2 1 0 0 0")
    files["depth.txt"] = ("# timestamp filename\n" + "\n".join(lines) + "\n").encode()
    files["groundtruth.txt"] = ("\n".join(gt) + "\n").encode()
    files["accelerometer.txt"] = b"1.000 0 0 9.81\n1.100 0 0 9.81\n"
    return files


TUM = _tum_files()


def _cloud_seeds() -> dict[str, bytes]:
    rng = np.random.default_rng(1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((30, 3))))
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, kw in (
            ("ascii.ply", dict(write_ascii=True)),
            ("binary.ply", dict(write_ascii=False)),
            ("ascii.pcd", dict(write_ascii=True)),
            ("binary.pcd", dict(write_ascii=False)),
            ("compressed.pcd", dict(write_ascii=False, compressed=True)),
        ):
            o3d.io.write_point_cloud(str(Path(d) / name), pc, **kw)
            out[name] = (Path(d) / name).read_bytes()
    return out


CLOUDS = _cloud_seeds()


def _bag_seeds() -> dict[str, bytes]:
    from rosbags.rosbag1 import Writer
    from test_realsense_bag import ACCEL, DEPTH, write_rs_bag

    colour = [(t, np.full((6, 8, 3), 100, np.uint8), "rgb8") for t, _ in DEPTH]
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, comp in (
            ("plain.bag", None),
            ("lz4.bag", Writer.CompressionFormat.LZ4),
            ("bz2.bag", Writer.CompressionFormat.BZ2),
        ):
            write_rs_bag(Path(d) / name, DEPTH, color=colour, accel=ACCEL[:10], compression=comp)
            out[name] = (Path(d) / name).read_bytes()
    return out


BAGS = _bag_seeds()


def test_the_seeds_themselves_read_cleanly(tmp_path):
    """The fuzzers start from valid files: check they are (so a mutant's failure is the mutation's)."""
    root = tmp_path / "tum"
    for name, data in TUM.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)
    assert read_everything(root) == {"source_error": 0, "frames": 3, "skipped": 0}
    for name, data in {**CLOUDS, **BAGS}.items():
        (tmp_path / name).write_bytes(data)
        got = read_everything(tmp_path / name)
        assert got["source_error"] == 0 and got["skipped"] == 0 and got["frames"] >= 1, name


# --------------------------------------------------------------------------- #
# the fuzzers
# --------------------------------------------------------------------------- #


@pytest.mark.slow
@settings(max_examples=300)
@given(data=st.data(), name=st.sampled_from(sorted(TUM)))
def test_fuzzed_tum_folder_ends_in_the_documented_error_or_skipped_frames(data, name):
    edits = data.draw(mutations(len(TUM[name])))
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        for n, content in TUM.items():
            (root / n).parent.mkdir(parents=True, exist_ok=True)
            (root / n).write_bytes(mutate(content, edits) if n == name else content)
        got = read_everything(root)
    if name.endswith(".png"):
        # one bad depth image is one skipped frame, never the end of the run
        assert got["source_error"] == 0 and got["frames"] + got["skipped"] == 3


@pytest.mark.slow
@settings(max_examples=500)
@given(data=st.data(), name=st.sampled_from(sorted(CLOUDS)))
def test_fuzzed_ply_pcd_ends_in_the_documented_error(data, name):
    edits = data.draw(mutations(len(CLOUDS[name])))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(mutate(CLOUDS[name], edits))
        got = read_everything(path)
    assert got["source_error"] == 0 and got["frames"] + got["skipped"] == 1


@pytest.mark.slow
@settings(max_examples=300)
@given(data=st.data(), name=st.sampled_from(sorted(BAGS)))
def test_fuzzed_bag_ends_in_the_documented_error_or_skipped_frames(data, name):
    edits = data.draw(mutations(len(BAGS[name])))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(mutate(BAGS[name], edits))
        read_everything(path)


# -- extreme values in the metadata (not byte mutations): the class "extreme numbers and wrong types" ------

#: JSON values a hostile camera.json can hold: huge and negative integers, non-finite and huge floats
#: (Python's json reads NaN / Infinity), strings of numbers, bools, null, nesting
EXTREME_JSON = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.sampled_from([0, -1, 1, 2**31, 2**63, 10**30, 10**400]),
        st.sampled_from([0.0, -0.0, 1e-300, 1e308, float("nan"), float("inf"), -float("inf"), 20.0, 8.0]),
        st.floats(),  # any double: a focal length of 1e300 or 0.39, a depth_scale of 1e-5
        st.integers(-(2**70), 2**70),
        st.sampled_from(["20", "1e400", "", "nan"]),
    ),
    lambda kids: st.lists(kids, max_size=10) | st.dictionaries(st.text(max_size=3), kids, max_size=3),
    max_leaves=12,
)


def _plausible(reader):
    """A camera a depth sensor can have: what a taken camera.json must describe, else SourceError.

    A field of view of 1-170 degrees on both axes (fx = 1e300 sees nothing, fx = 1e-300 everything),
    pixels no further from square than 4:1, the principal point within one image size of the image,
    and 1 to 1e5 depth units per metre (a depth_scale of 1e-5 puts every pixel 6 km away).
    """
    K = reader.intrinsics
    vals = np.array([K.width, K.height, K.fx, K.fy, K.cx, K.cy], float)
    assert np.all(np.isfinite(vals)) and K.width > 0 and K.height > 0 and K.fx > 0 and K.fy > 0
    for side, f in ((K.width, K.fx), (K.height, K.fy)):
        assert 1.0 <= np.degrees(2 * np.arctan(side / (2 * f))) <= 170.0, K
    assert 0.25 <= K.fx / K.fy <= 4.0, K
    assert -K.width <= K.cx <= 2 * K.width and -K.height <= K.cy <= 2 * K.height, K
    assert np.isfinite(reader.depth_scale) and 1.0 <= reader.depth_scale <= 1e5, reader.depth_scale


@pytest.mark.slow
@settings(max_examples=200)
@given(
    key=st.sampled_from(["width", "height", "intrinsic_matrix", "depth_scale", "matrix element"]),
    value=EXTREME_JSON,
    where=st.integers(0, 8),
)
def test_extreme_camera_json_values_end_in_source_error_or_a_plausible_camera(key, value, where):
    cam = json.loads(TUM["camera.json"])
    if key == "matrix element":
        cam["intrinsic_matrix"][where] = value
    else:
        cam[key] = value
    files = dict(TUM, **{"camera.json": json.dumps(cam).encode()})
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "depth").mkdir()
        for name, blob in files.items():
            (root / name).write_bytes(blob)
        out = read_everything(root)
        if not out["source_error"]:
            with open_source(str(root)) as reader:
                _plausible(reader)


@settings(max_examples=200)
@given(
    col=st.integers(1, 7),
    value=st.sampled_from(["1e25", "-1e300", "1e400", "nan", "1e200", "10000", "9999.9", "0", "1e-320", "-0"]),
)
def test_extreme_pose_numbers_end_in_source_error_or_rigid_bounded_poses(col, value):
    from evland3d.geometry.checks import pose_problem

    fields = "1.000 0 0 2 1 0 0 0".split()
    fields[col] = value
    files = dict(TUM, **{"groundtruth.txt": (" ".join(fields) + "\n").encode()})
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "depth").mkdir()
        for name, blob in files.items():
            (root / name).write_bytes(blob)
        out = read_everything(root)
        if not out["source_error"]:
            with open_source(str(root)) as reader:
                assert all(pose_problem(T) is None for T in reader.poses)


def test_memory_stayed_bounded_over_the_fuzzing():
    """Peak RSS of this process after all the fuzzers (which run before this test in file order)
    stays far below what any of the absurd headers claimed."""
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert peak_mib < 3000


# --------------------------------------------------------------------------- #
# headers that claim absurd sizes: refused before allocating
# --------------------------------------------------------------------------- #

HUGE = 10**12


def _with_count(name: str, count: int) -> bytes:
    data = CLOUDS[name]
    if name.endswith(".ply"):
        return data.replace(b"element vertex 30", b"element vertex %d" % count)
    return data.replace(b"WIDTH 30", b"WIDTH %d" % count).replace(b"POINTS 30", b"POINTS %d" % count)


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_header_claiming_10_to_the_12_points_is_refused_before_open3d_sees_it(tmp_path, name, monkeypatch):
    path = tmp_path / name
    path.write_bytes(_with_count(name, HUGE))

    def never(*a, **k):
        raise AssertionError("Open3D was handed a file whose header cannot be true")

    monkeypatch.setattr(o3d.io, "read_point_cloud", never)
    reader = open_source(str(path))
    with pytest.raises(FrameError, match=f"{HUGE:,}|unpacks"):
        reader.read(0)


def test_regression_compressed_pcd_with_a_wrong_count_crashed_open3d(tmp_path):
    """Found by fuzzing (in a subprocess, as it killed the interpreter): Open3D 0.18/0.19 segfaults on a
    binary_compressed PCD whose WIDTH/POINTS do not match its data. The header check refuses it."""
    path = tmp_path / "c.pcd"
    path.write_bytes(_with_count("compressed.pcd", 99999999))
    with pytest.raises(FrameError, match="unpacks to"):
        open_source(str(path)).read(0)


def test_png_header_claiming_a_huge_image_is_refused_before_decoding(tmp_path, monkeypatch):
    root = tmp_path / "tum"
    for n, content in TUM.items():
        (root / n).parent.mkdir(parents=True, exist_ok=True)
        (root / n).write_bytes(content)
    png = bytearray(TUM["depth/0.png"])
    png[16:24] = (30000).to_bytes(4, "big") * 2  # IHDR: 30000 x 30000 (1.8 GB of uint16)
    png[29:33] = zlib.crc32(bytes(png[12:29])).to_bytes(4, "big")  # a valid IHDR: only its size lies
    (root / "depth/0.png").write_bytes(bytes(png))
    from evland3d.io import common

    real_decode = common.decode_image
    calls = []
    monkeypatch.setattr(common, "decode_image", lambda data, *a: calls.append(len(data)) or real_decode(data, *a))
    reader = open_source(str(root))
    with pytest.raises(FrameError, match="depth image header claims more than .* pixels, camera model says"):
        reader.read(0)
    assert not calls  # never handed to the decoder


def test_bag_chunk_declaring_a_huge_size_is_a_documented_error(tmp_path):
    import struct

    data = bytearray(BAGS["lz4.bag"])
    key = b"compression=lz4"
    i = data.find(key)
    j = data.find(b"size=", i - 40, i + 40)
    assert i > 0 and j > 0
    data[j + 5 : j + 9] = struct.pack("<I", 0xFFFFFFF0)  # claims 4 GiB uncompressed
    (tmp_path / "b.bag").write_bytes(bytes(data))
    with pytest.raises(SourceError, match="declares 4294967280 bytes uncompressed"):
        open_source(str(tmp_path / "b.bag"))
