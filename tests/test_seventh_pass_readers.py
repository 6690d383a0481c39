"""The readers' resource-bomb findings of the seventh hostile pass (hostile pass h12 2, 6, 7, 10).

- a colour image's header size is read before it is decoded (``io.tum._header_size``, the depth image's
  check): one of another size than the depth refuses its frame without decoding it;
- depth.txt, rgb.txt and accelerometer.txt have a pose file's kind of bound (lines counted, bytes) before
  they are parsed (``io.common._refuse_too_many_lines``);
- a cloud file's header may claim at most ``io.cloud.MAX_CLOUD_POINTS`` points, checked before Open3D sees it;
- camera.json's keys that nothing reads are one bounded warning: a few named, the others counted.
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from pathlib import Path

import pytest
from scenario_helpers import sample_copy as _rec

from evland3d.errors import FrameError, SourceError
from evland3d.io import common, tum


def _png_header(width: int, height: int) -> bytes:
    """A PNG of an RGB ``width`` x ``height`` header and one small IDAT: what a decoder allocates for, no image."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b"")
    )


def _not_decoded(monkeypatch, image: Path) -> None:
    """Make decoding ``image`` fail the test: a refusal must come from its header alone."""
    real = tum.read_image

    def read_image(path, flags, what="image"):
        assert Path(path) != image, f"{path} was decoded"
        return real(path, flags, what)

    monkeypatch.setattr(tum, "read_image", read_image)


# ------------------------------------------------------------------------ a colour image's header size


@pytest.mark.parametrize(
    ("size", "words"),
    [
        ((20000, 20000), "its colour image header claims more than 178,956,970 pixels, the depth 640x480"),
        ((12000, 12000), "its colour image is 12000x12000x3, the depth 640x480"),  # under Pillow's bomb error
        ((320, 240), "its colour image is 320x240x3, the depth 640x480"),  # a colour stream not registered
    ],
)
def test_a_colour_image_of_another_size_is_refused_from_its_header(tmp_path, monkeypatch, size, words):
    """A PNG of 1.1 MB whose header said 20000x20000 took 10 s and 1.2 GB a frame to decode before the
    pipeline's colour check refused it (peak 3.7 GB): now its header is read as the depth image's is."""
    rec = _rec(tmp_path)
    colour = rec / "rgb" / "1000.000000.jpg"
    colour.write_bytes(_png_header(*size))
    _not_decoded(monkeypatch, colour)
    reader = tum.TumReader(rec, load_color=True)
    with pytest.raises(FrameError) as exc:
        reader.read(0)
    assert str(exc.value).startswith(f"{colour}: frame 0: {words}: the colour must be 640x480x3"), exc.value
    assert reader.read(1).color.shape == (480, 640, 3)  # the others are read as before


def test_a_colour_image_whose_size_cannot_be_read_is_not_decoded_and_its_frame_is_fused_without_it(
    tmp_path, monkeypatch, caplog
):
    rec = _rec(tmp_path)
    colour = rec / "rgb" / "1000.000000.jpg"
    colour.write_bytes(b"not a jpeg" * 10)
    _not_decoded(monkeypatch, colour)
    frame = tum.TumReader(rec, load_color=True).read(0)
    assert frame.color is None and frame.depth_m is not None
    assert [r.getMessage() for r in caplog.records if "colour" in r.getMessage()] == [
        f"{colour}: colour image cannot be decoded: frame 0 is fused without colour"
    ]


def test_the_command_refuses_each_frame_of_an_oversized_colour_image_at_once(tmp_path, capsys):
    from evland3d.cli import main

    rec = _rec(tmp_path)
    for colour in (rec / "rgb").iterdir():
        colour.write_bytes(_png_header(20000, 20000))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--report", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(
        f"evland3d: error: {rec / 'rgb' / '1000.000000.jpg'}: frame 0: its colour image header"
    ), err


# ------------------------------------------------------------------- the bound of every timed list


def _no_parsing(monkeypatch) -> None:
    """Make parsing a timed list fail the test: a refusal must come from counting its lines."""

    def parsed(*args, **kwargs):
        raise AssertionError("the file was parsed")

    monkeypatch.setattr(common, "_data_lines", parsed)
    monkeypatch.setattr(common.np, "loadtxt", parsed)


def _read(path: Path) -> None:
    """Read the timed list ``path`` as TumReader reads it."""
    if path.name == "accelerometer.txt":
        common.read_accelerometer(path)
    else:
        common.read_timestamped_files(path)


@pytest.mark.parametrize(
    ("name", "bound", "line", "what"),
    [
        ("rgb.txt", "MAX_LISTED_IMAGES", "2000.{k:06d} rgb/x.jpg\n", "images"),
        ("depth.txt", "MAX_LISTED_IMAGES", "2000.{k:06d} depth/x.png\n", "images"),
        ("accelerometer.txt", "MAX_ACCEL_SAMPLES", "2000.{k:06d} 0 -9.81 0\n", "accelerometer samples"),
    ],
)
def test_a_timed_list_of_too_many_lines_is_refused_before_it_is_parsed(tmp_path, monkeypatch, name, bound, line, what):
    """3,000,000 lines appended to rgb.txt (89 MB) took 15.8 s and 1.67 GB, to accelerometer.txt (116 MB) 5.3 s
    and 743 MB, without a word: now a pose file's kind of bound, one line naming the file."""
    rec = _rec(tmp_path)
    path = rec / name
    monkeypatch.setattr(common, bound, 1000)
    listed = len([ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")])
    path.write_text(path.read_text() + "".join(line.format(k=k) for k in range(1001 - listed)))
    _no_parsing(monkeypatch)
    with pytest.raises(SourceError) as exc:
        _read(path)
    assert str(exc.value).startswith(f"{path}: about 1,0"), exc.value
    assert f"lines, more than 1,000 {what}: no recording of a landing holds as many" in str(exc.value)


@pytest.mark.parametrize("name", ["rgb.txt", "accelerometer.txt"])
def test_a_timed_list_at_its_bound_is_read(tmp_path, monkeypatch, name):
    rec = _rec(tmp_path)
    path = rec / name
    monkeypatch.setattr(common, "MAX_LISTED_IMAGES" if name == "rgb.txt" else "MAX_ACCEL_SAMPLES", 1000)
    listed = len([ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")])
    line = "2000.{k:06d} rgb/x.jpg\n" if name == "rgb.txt" else "2000.{k:06d} 0 -9.81 0\n"
    path.write_text(path.read_text() + "".join(line.format(k=k) for k in range(1000 - listed)))
    assert len(tum.TumReader(rec)) == 10


@pytest.mark.parametrize(
    ("name", "bound", "what"),
    [
        ("rgb.txt", "MAX_IMAGE_LIST_BYTES", "1,000,000 images"),
        ("accelerometer.txt", "MAX_ACCEL_FILE_BYTES", "2,000,000 accelerometer samples"),
    ],
)
def test_a_timed_list_larger_than_its_bytes_is_refused(tmp_path, monkeypatch, name, bound, what):
    rec = _rec(tmp_path)
    path = rec / name
    monkeypatch.setattr(common, bound, 1 << 20)
    path.write_text("#" + "x" * (1 << 20) + "\n" + path.read_text())
    _no_parsing(monkeypatch)
    with pytest.raises(SourceError) as exc:
        _read(path)
    assert str(exc.value) == f"{path}: larger than 1 MiB, more than a file of {what} (at most that many are read)"


def test_an_honest_hour_of_accelerometer_samples_at_400_hz_is_within_the_bound():
    """An IMU's accelerometer runs at up to a few hundred Hz: an hour at 400 Hz, of lines as long as a
    Unix time with 9 decimals and three numbers of 9 digits make them, passes both bounds."""
    line = "1305031102.160407000 -0.123456789 9.812345678 0.123456789\n"
    assert 3600 * 400 <= common.MAX_ACCEL_SAMPLES and 3600 * 400 * len(line) <= common.MAX_ACCEL_FILE_BYTES
    assert 3600 * 90 * 2 <= common.MAX_LISTED_IMAGES  # two hours of a depth camera's fastest rate


def test_the_command_refuses_an_rgb_txt_of_too_many_lines_in_one_line(tmp_path, monkeypatch, capsys):
    from evland3d.cli import main

    rec = _rec(tmp_path)
    monkeypatch.setattr(common, "MAX_LISTED_IMAGES", 100)
    with open(rec / "rgb.txt", "a") as f:
        f.write("".join(f"2000.{k:06d} rgb/x.jpg\n" for k in range(200)))
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--report", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"evland3d: error: {rec / 'rgb.txt'}: about 210 lines, more than 100 images: no recording of a landing "
        "holds as many (read, they would take ~0 MiB of memory)"
    ], err
    assert not (tmp_path / "o" / "decision.json").exists()


# ---------------------------------------------------------------------- a cloud's point count


def _sparse_cloud(path: Path, points: int, data: str = "binary") -> Path:
    """A PLY or PCD (by ``path``'s suffix) whose header claims ``points`` float xyz points, truncated up to the
    size its header lays out: a sparse file, which costs no disk."""
    if path.suffix == ".ply":
        fmt = "ascii" if data == "ascii" else "binary_little_endian"
        head = f"ply\nformat {fmt} 1.0\nelement vertex {points}\nproperty float x\nproperty float y\nproperty float z\n"
        head += "end_header\n"
    else:
        head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        head += f"WIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA {data}\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        f.truncate(len(head) + points * (12 if data == "binary" else 6))  # ascii: "0 0 0\n" a point at least
    return path


def _not_read(monkeypatch) -> None:
    """Make reading a cloud's points (Open3D, numpy, counting its rows) fail the test."""
    from evland3d.io import cloud

    def read(*args, **kwargs):
        raise AssertionError("the cloud was read")

    monkeypatch.setattr(cloud.o3d.io, "read_point_cloud", read)
    monkeypatch.setattr(cloud, "_read_ply_vertices", read)
    monkeypatch.setattr(cloud, "_read_pcd_binary", read)
    monkeypatch.setattr(cloud, "_count_rows", read)


@pytest.mark.parametrize(("name", "data"), [("c.ply", "binary"), ("c.pcd", "binary"), ("c.pcd", "ascii")])
def test_a_cloud_whose_header_claims_too_many_points_is_refused_before_it_is_read(tmp_path, monkeypatch, name, data):
    """A sparse 4 KB PLY whose header said 170,000,000 vertices (its size as the header lays out) cost 31 s and
    4.15 GB before Open3D's std::bad_alloc."""
    from evland3d.io.cloud import MAX_CLOUD_POINTS, check_cloud_header, read_cloud_points

    path = _sparse_cloud(tmp_path / name, 170_000_000, data)
    _not_read(monkeypatch)
    kind = "PLY" if name.endswith(".ply") else "PCD"
    said = (
        f"{path}: {kind} header claims 170,000,000 points, more than {MAX_CLOUD_POINTS:,}: no depth camera's frame "
        "(~1,000,000) or LiDAR scan (a few million) holds as many (read, they would take ~7 GiB of memory)"
    )
    for check in (read_cloud_points, check_cloud_header):
        with pytest.raises(FrameError) as exc:
            check(path)
        assert str(exc.value) == said


@pytest.mark.parametrize("name", ["c.ply", "c.pcd"])
def test_a_cloud_of_as_many_points_as_the_bound_is_read(tmp_path, monkeypatch, name):
    from evland3d.io import cloud

    monkeypatch.setattr(cloud, "MAX_CLOUD_POINTS", 3)
    path = _sparse_cloud(tmp_path / name, 3)
    assert cloud.read_cloud_points(path).shape == (3, 3)
    with pytest.raises(FrameError, match="header claims 4 points, more than 3: "):
        cloud.read_cloud_points(_sparse_cloud(tmp_path / name, 4))


def test_a_scene_mesh_is_not_bounded_as_a_cloud(tmp_path, monkeypatch):
    """The one PLY header check (``ply_element_counts``) is a scene mesh's too: its vertices are no cloud's."""
    from evland3d.io import cloud

    monkeypatch.setattr(cloud, "MAX_CLOUD_POINTS", 3)
    assert cloud.ply_element_counts(_sparse_cloud(tmp_path / "m.ply", 4)) == {"vertex": 4}


def test_the_command_refuses_a_cloud_of_too_many_points_in_one_line(tmp_path, capsys):
    from evland3d.cli import main

    path = _sparse_cloud(tmp_path / "sparse.ply", 170_000_000)
    assert main(["process", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"evland3d: error: {path}: PLY header claims 170,000,000 points, more than 50,000,000"), (
        err
    )


# ------------------------------------------------------------------ camera.json's keys nothing reads


def _camera_warning(rec: Path, extra: dict, caplog) -> str:
    """The one warning that opening ``rec`` with ``extra`` keys in its camera.json logs about camera.json."""
    cam = rec / "camera.json"
    cam.write_text(json.dumps({**json.loads(cam.read_text()), **extra}))
    with caplog.at_level(logging.WARNING):
        tum.TumReader(rec)
    said = [r.getMessage() for r in caplog.records if str(cam) in r.getMessage()]
    assert len(said) == 1, said
    return said[0]


def test_camera_json_of_many_unknown_keys_is_one_bounded_warning(tmp_path, caplog):
    """60,000 unknown keys (780 KB) made one WARNING line of 600,119 bytes listing every key."""
    rec = _rec(tmp_path)
    said = _camera_warning(rec, {f"k{i:05d}": 1 for i in range(60_000)}, caplog)
    assert said == (
        f"{rec / 'camera.json'}: 60,000 unknown keys, e.g. 'k00000', 'k00001', 'k00002', ignored "
        "(read: width, height, intrinsic_matrix, depth_scale)"
    )


def test_camera_json_of_a_few_unknown_keys_names_them_all(tmp_path, caplog):
    said = _camera_warning(_rec(tmp_path), {"a": 1, "b": 2, "c": 3}, caplog)
    assert said.endswith(": unknown key(s) 'a', 'b', 'c' ignored (read: width, height, intrinsic_matrix, depth_scale)")


def test_camera_json_of_many_distortion_keys_and_a_huge_key_is_bounded(tmp_path, caplog):
    from evland3d.errors import MAX_MESSAGE_CHARS

    extra = {f"dist{i}": [0.1] for i in range(1000)}
    said = _camera_warning(_rec(tmp_path), extra, caplog)
    assert "'dist2' = [0.1] is not undone" in said and "; 997 more distortion keys not undone" in said, said
    said = _camera_warning(_rec(tmp_path / "2"), {"x" * 500_000: 1}, caplog)
    assert len(said) < MAX_MESSAGE_CHARS + 100 and "characters cut" in said
