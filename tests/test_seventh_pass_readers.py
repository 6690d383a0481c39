"""The readers' resource-bomb findings of the seventh hostile pass (hostile pass h12 2, 6, 7, 10).

- a colour image's header size is read before it is decoded (``io.tum._header_size``, the depth image's
  check): one of another size than the depth refuses its frame without decoding it;
"""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import pytest

from evland3d.errors import FrameError
from evland3d.io import tum

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _rec(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    return rec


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
