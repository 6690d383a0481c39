"""Findings of the eighth hostile pass (h11) over the seventh pass's code.

- a run clears only what a killed evland3d run leaves in its folder (``write_atomic``'s temporary files of the
  folder's names, ``_remove_all``'s clearing folder that is no run folder); the user's hidden ``.tmp`` files, a
  ``--live-record .view.tmp`` and a run folder named like a clearing folder stay (they were removed silently);
- the line bound of the timed lists counts lines as their reader does (a CR-only file, one long line of '#'s
  passed it).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from scenario_helpers import SAMPLE_TUM

from evland3d.cli import main
from evland3d.errors import SourceError
from evland3d.io import common


def _process(out: Path, *extra: str) -> int:
    return main(["process", str(SAMPLE_TUM), "--out", str(out), "--no-progress", "--max-frames", "2", *extra])


def test_a_rerun_removes_a_killed_runs_temporaries_and_nothing_of_the_users(tmp_path):
    out = tmp_path / "o"
    assert _process(out) == 0
    (out / ".notes.tmp").write_text("mine\n")
    (out / ".evland3d-clearing.user.tmp").mkdir()
    (out / ".evland3d-clearing.user.tmp" / "x").write_text("precious\n")
    (out / ".decision.json.ab12cd34.tmp").write_text("{")  # a killed run's write_atomic
    killed = out / ".evland3d-clearing.ab12cd34.tmp"  # a killed run's clearing folder
    killed.mkdir()
    (killed / "frames.jsonl").write_text("{}\n")
    assert _process(out) == 0
    assert (out / ".notes.tmp").read_text() == "mine\n"
    assert (out / ".evland3d-clearing.user.tmp" / "x").read_text() == "precious\n"
    assert not (out / ".decision.json.ab12cd34.tmp").exists() and not killed.exists()


def test_a_run_folder_named_like_a_clearing_folder_is_never_cleared_away(tmp_path):
    out = tmp_path / "o"
    inner = out / ".evland3d-clearing.res12345.tmp"
    assert _process(out) == 0 and _process(inner) == 0
    assert _process(out) == 0
    assert (inner / "decision.json").is_file()


def test_a_live_recording_named_like_a_temporary_file_is_kept(tmp_path):
    out = tmp_path / "cz"
    assert _process(out, "--live-record", str(out / ".view.tmp")) == 0
    assert (out / ".view.tmp").stat().st_size > 0
    assert _process(out) == 0
    assert (out / ".view.tmp").stat().st_size > 0


@pytest.mark.parametrize(
    "text",
    [
        "%d.0 rgb/1.jpg\r" * 12,  # CR-only line ends, as _data_lines reads them
        "#" * 100 + "\n" + "%d.0 rgb/1.jpg\n" * 12,  # one long comment line took one line off per '#'
        "%d.0 rgb/1.jpg\r\n" * 12,
    ],
)
def test_a_timed_list_is_bounded_however_its_lines_end(text):
    with pytest.raises(SourceError, match="about 12 lines, more than 10 images"):
        common._refuse_too_many_lines(Path("rgb.txt"), text.replace("%d", "1"), 10, "images")


@pytest.mark.parametrize("text", ["a\n# c\n\n  \t\nb\n" * 5, "a\rb\r" * 5, "a\n" * 10])
def test_comments_and_blank_lines_are_not_counted_against_the_bound(text):
    common._refuse_too_many_lines(Path("rgb.txt"), text, 10, "images")


def test_a_cloud_whose_data_takes_more_than_the_byte_bound_is_refused_from_its_header(tmp_path, monkeypatch):
    """3,000,000 points of x, y, z and 997 floats more (12 GB laid out in a 20 KB sparse file): the point bound
    let it through and it was read for 76 s. Open3D must not see it."""
    import open3d as o3d

    from evland3d.errors import FrameError
    from evland3d.io.cloud import read_cloud_points

    extra = "".join(f"property float p{k}\n" for k in range(997))
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 3000000\nproperty float x\nproperty float y\n"
    head += f"property float z\n{extra}end_header\n"
    path = tmp_path / "wide.ply"
    with open(path, "wb") as f:
        f.write(head.encode())
        f.truncate(len(head) + 3_000_000 * 1000 * 4)

    def never(*a, **k):
        raise AssertionError("Open3D was handed a cloud past the byte bound")

    monkeypatch.setattr(o3d.io, "read_point_cloud", never)
    with pytest.raises(FrameError, match=r"lays out 12,000,000,000 bytes of data, more than 2,147,483,648"):
        read_cloud_points(path)


@pytest.mark.parametrize("port", ["٨٠٨٠", "５７６０", "1_0", "+80", "123456", ""])
def test_a_port_is_ascii_digits_in_every_host_port(port):
    """``int()`` read '٨٠٨٠' as 8080: ``--live`` served there, ``sitl://`` and ``--mavlink`` dialled it."""
    from evland3d.errors import ConfigError
    from evland3d.execution.mavlink_link.connection import LinkError, _split_host_port
    from evland3d.inputs import port_number
    from evland3d.io.sitl import SitlReader
    from evland3d.live.publisher import parse_listen

    with pytest.raises(ValueError):
        port_number(port)
    with pytest.raises(ConfigError):
        parse_listen(f"127.0.0.1:{port}")
    with pytest.raises(LinkError):
        _split_host_port(f"127.0.0.1:{port}", f"udpout:127.0.0.1:{port}")
    with pytest.raises(SourceError):
        SitlReader(f"sitl://127.0.0.1:{port}")


def test_plain_ports_are_read():
    from evland3d.inputs import port_number
    from evland3d.live.publisher import parse_listen

    assert [port_number(p) for p in ("0", "5760", "65535", " 80 ")] == [0, 5760, 65535, 80]
    assert parse_listen("8080") == ("127.0.0.1", 8080) and parse_listen("[::1]:9") == ("::1", 9)


def test_sitl_gcs_out_in_another_scripts_digits_is_one_line_exit_2(capsys):
    assert main(["sitl", "--gcs-out", "127.0.0.1:١٤٥٥٠"]) == 2
    assert "--gcs-out expects HOST:PORT" in capsys.readouterr().err


def test_a_stop_signal_inside_the_log_handlers_construction_leaves_it_whole(monkeypatch, capsys):
    """SIGHUP at 0.05 s of a start-up (a fresh clone's CI): it arrived inside the log handler's construction, after
    logging listed the handler for its shutdown and before its lock, and logging's atexit callback printed
    "AttributeError: 'StreamHandler' object has no attribute 'lock'" after "evland3d: interrupted"."""
    import logging
    import os
    import signal

    real = logging.Handler.createLock
    sent: list[int] = []

    def signalled_first(self):
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGHUP)  # the handler runs at the next bytecode: here, without the fix
        real(self)

    monkeypatch.setattr(logging.Handler, "createLock", signalled_first)
    monkeypatch.setattr(logging.root, "handlers", [])  # so basicConfig makes its handler (pytest's are there)
    assert main(["process", str(SAMPLE_TUM)]) == 130
    assert sent and capsys.readouterr().err == "evland3d: interrupted\n"
    listed = [ref() for ref in logging._handlerList]
    assert all(hasattr(h, "lock") for h in listed if h is not None)
