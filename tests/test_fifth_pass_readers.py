"""The readers' findings of the fifth hostile pass (RELIABILITY.md "Hostile input and faults, by class: the
fifth pass (issue 14)", hostile pass h7 2, 3, 17, 18).

- every text file a reader or the config reads is decoded one way (``inputs.decode_text``): a file that is
  not UTF-8 says so, with its first bad byte and line, or that it is UTF-16;
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from evland3d.cli import main
from evland3d.errors import SourceError
from evland3d.io.registry import open_source

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"


def _rec(tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    return rec


# ------------------------------------------------------------------------------ text that is not UTF-8

#: how a text file gets to be not UTF-8: (bytes of it from its UTF-8 text, the message's words)
_ENCODINGS = {
    "latin-1 comment": (lambda text: b"# caf\xe9 recording\n" + text, "not UTF-8 text (byte 0xe9 at line 1)"),
    "latin-1 at line 3": (lambda text: b"\n\r\n# \xe9\n" + text, "not UTF-8 text (byte 0xe9 at line 3)"),
    "UTF-16 LE": (lambda text: text.decode().encode("utf-16"), "UTF-16 text"),  # BOM FF FE, as Notepad writes
    "UTF-16 BE": (lambda text: b"\xfe\xff" + text.decode().encode("utf-16-be"), "UTF-16 text"),
}


@pytest.mark.parametrize("encoding", list(_ENCODINGS))
@pytest.mark.parametrize("name", ["depth.txt", "rgb.txt", "groundtruth.txt", "accelerometer.txt", "camera.json"])
def test_a_recordings_text_that_is_not_utf8_says_so_naming_the_file(tmp_path, name, encoding):
    """A Latin-1 or UTF-16 depth.txt said "cannot read (UnicodeDecodeError)", which reads like an I/O failure."""
    rec = _rec(tmp_path)
    encode, words = _ENCODINGS[encoding]
    path = rec / name
    if name == "camera.json" and encoding.startswith("latin"):  # a JSON file holds no comment: in a string
        path.write_bytes(path.read_bytes().replace(b'"width"', b'"\xe9": 1, "width"', 1))
        words = "not UTF-8 text (byte 0xe9 at line 2)"
    else:
        path.write_bytes(encode(path.read_bytes()))
    with pytest.raises(SourceError) as exc:
        open_source(str(rec), load_color=True)
    assert str(exc.value) == f"{path}: {words}; save it as UTF-8"


@pytest.mark.parametrize("encoding", ["latin-1 comment", "UTF-16 LE"])
def test_a_cloud_folders_poses_and_a_config_not_utf8_say_so_at_the_command_line(tmp_path, capsys, encoding):
    encode, words = _ENCODINGS[encoding]
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (clouds / "0.ply").write_text(ply + "0 0 2\n1 0 2\n0 1 2\n")
    (clouds / "poses.txt").write_bytes(encode(b"1000.0 0 0 4 1 0 0 0\n"))
    assert main(["process", str(clouds), "--out", str(tmp_path / "o1"), "--no-progress"]) == 2
    assert f"{clouds / 'poses.txt'}: {words}; save it as UTF-8" in capsys.readouterr().err
    config = tmp_path / "c.yaml"
    config.write_bytes(encode(b"belief:\n  tau: 0.8\n"))
    assert main(["process", str(_rec(tmp_path)), "--out", str(tmp_path / "o2"), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"{config}: {words}; save it as UTF-8" in err and "codec" not in err, err
