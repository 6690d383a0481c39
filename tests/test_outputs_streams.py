"""The standard streams closed or full (RELIABILITY.md, fourth pass): a run started with fd 1 or 2 closed
(``>&-``, ``2>&-``, a service manager, nohup) or with stderr on a full device runs as usual, writes nothing
to the missing stream, and exits as it would with open streams (``outputs.standard_streams``).

Real processes: what Python does with a closed descriptor happens only at interpreter start-up.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

#: how each stream is missing: closed (Python sets sys.stdout / sys.stderr to None) or full
STREAMS = {"stdout-closed": (1, None), "stderr-closed": (2, None), "stderr-full": (2, "/dev/full")}


def _run(argv: list[str], fd: int, target: str | None, cwd: Path) -> subprocess.CompletedProcess:
    def missing_stream() -> None:  # in the child, before exec: the stream as a service manager leaves it
        if target is None:
            os.close(fd)
        else:
            full = os.open(target, os.O_WRONLY)
            os.dup2(full, fd)
            os.close(full)

    return subprocess.run(
        [sys.executable, "-m", "evland3d", *argv],
        cwd=cwd,
        env=ENV,
        capture_output=True,
        preexec_fn=missing_stream,
        timeout=120,
    )


def _json_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]  # every line whole JSON


@pytest.mark.parametrize("stream", list(STREAMS))
def test_process_with_a_missing_standard_stream_writes_its_results_and_exits_0(tmp_path, stream):
    """`process base --out X 2>&-` exited 1 with no decision (native_stderr_to_log flushed a None stderr);
    `>&-` gave a traceback from the last stdout flush."""
    out = tmp_path / "o"
    r = _run(["process", str(SAMPLE), "--out", str(out), "--no-progress"], *STREAMS[stream], tmp_path)
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    assert b"Traceback" not in r.stderr + r.stdout
    decision = json.loads((out / "decision.json").read_text())
    frames = _json_lines(out / "frames.jsonl")
    assert decision["status"] == "selected" and len(frames) == decision["frames_processed"]
    assert (out / "config.yaml").is_file() and (out / "belief.npz").is_file()


@pytest.mark.parametrize("stream", list(STREAMS))
def test_onboard_dry_run_with_a_missing_standard_stream_flies_as_usual(tmp_path, stream):
    """`onboard --dry-run 2>&-` died at its first frame: companion_failed, AttributeError 'NoneType' ... 'flush'."""
    log = tmp_path / "ob.jsonl"
    r = _run(["onboard", "--source", str(SAMPLE), "--dry-run", "--log", str(log)], *STREAMS[stream], tmp_path)
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    records = _json_lines(log)
    assert not [rec for rec in records if rec.get("event") == "companion_failed"], records
    summary = records[-1]
    assert summary["event"] == "summary" and summary["frames"] == 10 and summary["skipped"] == 0


@pytest.mark.parametrize("stream", list(STREAMS))
def test_a_users_mistake_with_a_missing_standard_stream_still_exits_2(tmp_path, stream):
    """`process nosuch 2>/dev/full` exited 1: writing the error line raised."""
    r = _run(["process", str(tmp_path / "nosuch")], *STREAMS[stream], tmp_path)
    assert r.returncode == 2, r.stderr.decode()[-2000:]
    assert b"Traceback" not in r.stderr + r.stdout
    if stream == "stdout-closed":  # the line goes where it always goes
        assert r.stderr.decode().strip() == f"evland3d: error: {tmp_path / 'nosuch'}: no such file or folder"


def test_a_closed_stderr_is_never_the_number_of_a_result_file(tmp_path):
    """With fd 2 closed the next file opened got 2: a decoder's complaint (libpng on fd 2) would have been
    written into it. The descriptor is /dev/null from the start."""
    probe = (
        "import os, sys; from evland3d.outputs import standard_streams; standard_streams(); "
        "f = open(sys.argv[1], 'w'); print(f.fileno(), os.readlink('/proc/self/fd/2'), sys.stderr is not None)"
    )
    r = subprocess.run(
        [sys.executable, "-c", probe, str(tmp_path / "f")],
        env=ENV,
        capture_output=True,
        preexec_fn=lambda: os.close(2),
        timeout=60,
    )
    fd, target, has_stderr = r.stdout.decode().split()
    assert int(fd) > 2 and target == os.devnull and has_stderr == "True"


def test_a_path_the_streams_encoding_cannot_write_is_printed_escaped(tmp_path):
    """Fourth pass: `PYTHONIOENCODING=ascii evland3d process base --out é_out` wrote its results, then died
    in a 23-line UnicodeEncodeError traceback at the "results in" line (exit 1). The streams write what
    their encoding cannot as escapes (``outputs.standard_streams``), as the error lines already did."""
    run = subprocess.run(
        [sys.executable, "-m", "evland3d", "process", str(SAMPLE), "--out", "é_out", "--no-progress"]
        + ["--max-frames", "3"],
        capture_output=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONIOENCODING": "ascii"},
        timeout=300,
    )
    assert run.returncode == 0, run.stderr.decode(errors="replace")
    assert b"results in \\xe9_out/" in run.stdout and b"Traceback" not in run.stderr
    assert (tmp_path / "é_out" / "decision.json").is_file()


def test_a_run_from_a_folder_that_was_removed_is_one_line(tmp_path):
    """Fourth pass: from a removed working folder every command that loads Open3D printed only "Intel oneMKL
    FATAL ERROR: Cannot load .../libOpen3D.so.0.20." and exited 2, with nothing of ours."""
    gone = tmp_path / "gone"
    gone.mkdir()
    script = (
        "import os, subprocess, sys\n"
        f"os.chdir({str(gone)!r}); os.rmdir({str(gone)!r})\n"
        "r = subprocess.run([sys.executable, '-m', 'evland3d', 'process', sys.argv[1], '--out', sys.argv[2]],"
        " capture_output=True, text=True)\n"
        "print(r.returncode); print(r.stderr, end='')\n"
    )
    # no empty PYTHONPATH entry: in a removed folder CPython's own start-up dies on it ("failed to make path
    # absolute"), before any code of ours runs
    paths = [str(ROOT), *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    run = subprocess.run(
        [sys.executable, "-c", script, str(SAMPLE), str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    code, *err = run.stdout.splitlines()
    said = "evland3d: error: the current folder no longer exists (it was removed): cd to another one"
    assert code == "2" and err == [said], run.stdout
    assert not (tmp_path / "o").exists()
