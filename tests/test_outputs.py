"""Results on disk: atomic files, one run per folder, file-system faults, signals (RELIABILITY.md).

Fault classes, each member run through the same path:
- file-system faults: the disk refuses a write (ENOSPC, EIO, EFBIG from a file-size limit), an unwritable
  or non-directory --out; one error line, exit 2, no cut line, no earlier run's decision beside new files;
- signals: SIGTERM and SIGINT stop `process` and `inspect` alike: exit 130, what was computed is kept,
  `inspect` prints no report;
- concurrent runs: a second run into a locked folder is refused (exit 2) and leaves the first intact.
"""

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from evland3d import outputs
from evland3d.cli import main
from evland3d.errors import OutputError
from evland3d.outputs import JsonLines, RunFolder, write_atomic

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def _run(argv, capsys):
    code = main(argv)
    return code, capsys.readouterr().err.strip().splitlines()


def _one_line(err):
    assert len(err) == 1, err
    assert err[0].startswith("evland3d: error: ") and "Traceback" not in err[0], err
    return err[0]


def _lines(path: Path):
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "a cut last line"
    return [json.loads(line) for line in text.splitlines()]


# -- the writer itself ------------------------------------------------------------------------------


def test_write_atomic_replaces_whole_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.json"
    write_atomic(p, "old\n")
    write_atomic(p, b"new\n")
    assert p.read_text() == "new\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO, errno.EDQUOT])
def test_a_write_the_disk_refuses_keeps_the_old_file_and_whole_lines(tmp_path, monkeypatch, code):
    p = tmp_path / "a.json"
    write_atomic(p, "old\n")
    lines = JsonLines(tmp_path / "f.jsonl")
    lines.write({"i": 0})
    real_write = os.write
    budget = {"n": 7}  # the disk fills 7 bytes into the next write

    def filling(fd, data):
        if budget["n"] <= 0:
            raise OSError(code, os.strerror(code))
        k = min(len(data), budget["n"])
        budget["n"] -= k
        return real_write(fd, bytes(data[:k]))

    monkeypatch.setattr(os, "write", filling)
    with pytest.raises(OutputError, match=os.strerror(code)):
        lines.write({"i": 1, "pad": "x" * 100})
    monkeypatch.setattr(os, "write", real_write)
    lines.close()
    assert _lines(tmp_path / "f.jsonl") == [{"i": 0}]  # the cut line was taken back

    def no_space(*a, **k):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OutputError, match="a.json"):
        write_atomic(p, "new\n")
    assert p.read_text() == "old\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json", "f.jsonl"]


def test_a_second_run_folder_on_a_locked_folder_is_refused(tmp_path):
    with RunFolder(tmp_path / "o"):
        with pytest.raises(OutputError, match="another evland3d run"):
            RunFolder(tmp_path / "o")
    RunFolder(tmp_path / "o").close()  # released with the first


# -- process / inspect --------------------------------------------------------------------------------


def test_a_failing_run_into_an_earlier_runs_folder_leaves_no_stale_decision(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress"]) == 0
    assert json.loads((out / "decision.json").read_text())["status"] == "selected"
    (out / "notes.txt").write_text("mine")  # not a result file: left alone
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "depth.txt").write_text("1.0 missing.png\n")
    (bad / "missing.png").write_bytes(b"not an image")  # a frame that fails (one not there: refused at open)
    code, err = _run(["process", str(bad), "--out", str(out), "--no-progress"], capsys)
    assert code == 2 and "missing.png" in _one_line(err)
    assert not (out / "decision.json").exists() and not (out / "belief.npz").exists()
    assert [f["skipped"] for f in _lines(out / "frames.jsonl")] == [True]
    assert (out / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("refused", ["a missing source", "an implausible camera.json", "a bad --set"])
def test_a_run_refused_before_it_begins_leaves_the_earlier_runs_results_whole(tmp_path, capsys, refused):
    """The other half of one rule (README "A run owns its output folder"): a run refused before it begins
    (its options, its config, a source that cannot be opened) exits 2 without touching the folder, so
    the earlier run's results stay whole; a run that fails once begun clears them (the test above)."""
    out = tmp_path / "o"
    assert main(["process", str(SAMPLE), "--out", str(out), "--no-progress"]) == 0
    before = {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()}
    argv = ["process", str(SAMPLE), "--out", str(out), "--no-progress"]
    if refused == "a missing source":
        argv[1] = str(tmp_path / "nosuch")
    elif refused == "an implausible camera.json":
        bad = tmp_path / "bad"
        shutil.copytree(SAMPLE, bad)
        cam = json.loads((bad / "camera.json").read_text())
        (bad / "camera.json").write_text(json.dumps({**cam, "depth_scale": -1}))
        argv[1] = str(bad)
    else:
        argv += ["--set", "grid.resolution_m=-1"]
    code, err = _run(argv, capsys)
    assert code == 2 and _one_line(err).startswith("evland3d: error: ")
    assert {f.name: f.read_bytes() for f in out.iterdir() if f.is_file()} == before
    assert json.loads((out / "decision.json").read_text())["status"] == "selected"


def test_a_second_process_into_a_folder_in_use_is_refused_and_the_first_untouched(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "decision.json").write_text('{"status": "selected"}\n')
    with open(out / outputs.LOCK_NAME, "a+b") as held:  # another process's run holds the folder
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        code, err = _run(["process", str(SAMPLE), "--out", str(out), "--no-progress"], capsys)
    assert code == 2 and "another evland3d run" in _one_line(err)
    assert (out / "decision.json").read_text() == '{"status": "selected"}\n'


@pytest.mark.slow
def test_two_concurrent_processes_never_mix_one_folder(tmp_path):
    out = tmp_path / "o"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    cmd = [
        sys.executable,
        "-m",
        "evland3d",
        "process",
        str(SAMPLE),
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "rate_hz=0",
    ]
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)
    ]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    assert any(c == 0 for c, _ in results), results
    for c, err in results:
        assert c in (0, 2), err
        if c == 2:
            assert err.strip().splitlines() == [l for l in err.strip().splitlines() if "another evland3d run" in l]
    frames = _lines(out / "frames.jsonl")
    assert [f["frame_index"] for f in frames] == list(range(len(frames)))  # one run's lines, in order
    assert b"\x00" not in (out / "frames.jsonl").read_bytes()
    assert json.loads((out / "decision.json").read_text())["frames_processed"] == len(frames)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_process_on_a_full_disk_is_one_line_and_no_cut_line(tmp_path, capsys, monkeypatch, code):
    out = tmp_path / "o"
    real_write = os.write
    budget = {"n": 3000}

    def filling(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(out)):
            if budget["n"] <= 0:
                raise OSError(code, os.strerror(code))
            k = min(len(data), budget["n"])
            budget["n"] -= k
            return real_write(fd, bytes(data[:k]))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", filling)
    rc, err = _run(["process", str(SAMPLE), "--out", str(out), "--no-progress"], capsys)
    monkeypatch.setattr(os, "write", real_write)
    assert rc == 2
    line = _one_line(err)
    assert "frames.jsonl" in line and os.strerror(code) in line
    _lines(out / "frames.jsonl")
    # the run stopped part-way: its decision is kept, and says so (process.mark_failed)
    failed = json.loads((out / "decision.json").read_text())["failed"]
    assert failed.startswith(f"{out / 'frames.jsonl'}: cannot write") and os.strerror(code) in failed


def test_an_output_path_that_is_not_a_writable_folder_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "sub", Path("/proc/evland3d_nope")):
        rc, err = _run(["process", str(SAMPLE), "--out", str(out), "--no-progress"], capsys)
        assert rc == 2 and str(out) in _one_line(err)


@pytest.mark.slow
def test_file_size_limit_in_a_real_process_is_one_line(tmp_path):
    """A genuine kernel refusal (RLIMIT_FSIZE -> EFBIG), no simulation in the process under test."""
    import yaml

    from evland3d.config import load_config, to_dict

    out = tmp_path / "o"
    # room for config.yaml (written first), not for the whole frames.jsonl: the limit strikes mid-run
    limit = len(yaml.safe_dump(to_dict(load_config()), sort_keys=False).encode()) + 2000
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); from evland3d.cli import main; "
        f"sys.exit(main(['process', {str(SAMPLE)!r}, '--out', {str(out)!r}, '--no-progress']))"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: ") and "File too large" in err[0], err
    _lines(out / "frames.jsonl")
    decision = json.loads((out / "decision.json").read_text())  # the decision kept, saying the run stopped
    assert (
        decision["failed"].startswith(f"{out / 'frames.jsonl'}: cannot write")
        and "File too large" in decision["failed"]
    )
    assert p.stdout.startswith("site selected at frame ") == (decision["status"] == "selected")


class _SignalAfter:
    """Wraps a reader: sends ``signum`` to this process when frame ``k`` is read."""

    def __init__(self, reader, k, signum):
        self._r, self._k, self._sig = reader, k, signum

    def __getattr__(self, name):
        return getattr(self._r, name)

    def frames(self, *a, **kw):
        for item in self._r.frames(*a, **kw):
            if getattr(item, "index", None) == self._k:
                os.kill(os.getpid(), self._sig)
            yield item


@pytest.fixture
def signal_at_frame(monkeypatch):
    import evland3d.io.registry as registry

    real = registry.open_source

    def arm(k, signum):
        monkeypatch.setattr(registry, "open_source", lambda *a, **kw: _SignalAfter(real(*a, **kw), k, signum))

    yield arm
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_process_like_ctrl_c_and_keeps_the_commit(tmp_path, capsys, signal_at_frame, signum):
    signal_at_frame(6, signum)
    out = tmp_path / "o"
    rc = main(["process", str(SAMPLE), "--out", str(out), "--no-progress", "--set", "rate_hz=0"])
    assert rc == 130
    d = json.loads((out / "decision.json").read_text())
    assert d["interrupted"] is True and d["status"] == "selected" and d["frames_processed"] < 13
    assert (out / "belief.npz").exists()
    assert len(_lines(out / "frames.jsonl")) == d["frames_processed"] + d["frames_skipped"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_inspect_with_130_and_no_report(tmp_path, capsys, signal_at_frame, signum):
    signal_at_frame(4, signum)
    rc = main(["inspect", str(SAMPLE), "--out", str(tmp_path / "o"), "--set", "rate_hz=0"])
    captured = capsys.readouterr()
    assert rc == 130
    assert captured.out == "" and captured.err.strip() == "evland3d: interrupted"
    assert json.loads((tmp_path / "o" / "decision.json").read_text())["interrupted"] is True


@pytest.mark.slow
def test_sigterm_to_a_real_process_run(tmp_path):
    """The same through the real entry point and a real kill, as systemd or a container stop sends it."""
    rec = tmp_path / "rec"
    rec.mkdir()
    lines = [l for l in (SAMPLE / "depth.txt").read_text().splitlines() if l and not l.startswith("#")]
    for name in ("camera.json", "depth"):  # no poses: a static camera, every frame usable
        os.symlink(SAMPLE / name, rec / name)
    # a long recording: the 13 frames repeated, timestamps advancing (freshness: different images only)
    t0 = float(lines[0].split()[0])
    body = [f"{t0 + 0.1 * i:.3f} {lines[i % len(lines)].split()[1]}" for i in range(4000)]
    (rec / "depth.txt").write_text("\n".join(body) + "\n")
    out = tmp_path / "o"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    p = subprocess.Popen(
        [sys.executable, "-m", "evland3d", "process", str(rec), "--out", str(out), "--no-progress"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    import time

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        f = out / "frames.jsonl"
        if f.exists() and f.read_text().count("\n") >= 5:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout=60)
    assert rc == 130, p.stderr.read()
    d = json.loads((out / "decision.json").read_text())
    assert d["interrupted"] is True and d["frames_processed"] >= 5
    assert len(_lines(out / "frames.jsonl")) == d["frames_processed"] + d["frames_skipped"] + d["frames_thinned"]
