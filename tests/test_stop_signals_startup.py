"""A stop signal at any moment of a run's start-up is exit 130 with one line, never a traceback (issue 14,
fourth pass: SIGHUP while the parser was built gave a 31-40 line traceback ending ``Terminated: SIGHUP``,
exit 1; SIGINT while the libraries were imported, Python's own ``KeyboardInterrupt`` traceback; SIGTERM
there, 143 and no message)."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

#: ``python -m evland3d`` after one marker line: what runpy does (the package imported, ``__main__``'s code
#: read, then run as ``__main__``). The stop signals are blocked from before the marker to the entry point's
#: ``import signal`` (its third statement, once the signals are held): a signal sent while the interpreter or
#: this harness still runs (a loaded machine can leave the child there for milliseconds) arrives at the
#: entry point's start, so each delay counts from evland3d's first line, never from before it. The import hook
#: is removed once it has done its part: left in place it was Python code run by every import, C extensions'
#: too (numpy's import_array, which prints what it catches and fails "numpy.core.multiarray failed to import"),
#: so a signal raised in it printed a traceback no run without the harness can (found under load: 2 of 175)
HARNESS = """
import builtins, importlib.util, os, signal, sys
STOPS = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
stop_at, signum = os.environ.get("STOP_AT"), int(os.environ.get("STOP_SIGNUM", "0"))
real_import = builtins.__import__
def __import__(name, *args, **kwargs):
    global stop_at
    if name == "signal" and STOPS & signal.pthread_sigmask(signal.SIG_BLOCK, []):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOPS)
        if not stop_at:
            builtins.__import__ = real_import
    if stop_at and name == stop_at:  # the signal sent as the module STOP_AT is first imported, exactly
        stop_at = None
        builtins.__import__ = real_import
        os.kill(os.getpid(), signum)
    return real_import(name, *args, **kwargs)
builtins.__import__ = __import__
spec = importlib.util.find_spec("evland3d.__main__")
code = spec.loader.get_code(spec.name)
sys.argv[0] = spec.origin
run_globals = dict(__name__="__main__", __file__=spec.origin, __spec__=spec, __loader__=spec.loader,
                   __package__="evland3d", __builtins__=builtins)
signal.pthread_sigmask(signal.SIG_BLOCK, STOPS)
sys.stderr.write("READY\\n"); sys.stderr.flush()
exec(code, run_globals)
"""
#: seconds after the marker: the entry point and the handlers' install (0-10 ms), the imports of the
#: command line, numpy, Open3D (to ~0.5 s), the parser's build, the config's load, the first frames.
DELAYS_S = (0.0, 0.002, 0.004, 0.007, 0.01, 0.02, 0.035, 0.05, 0.08, 0.12, 0.17, 0.25, 0.35, 0.5, 0.7, 1.0, 1.5)
STOPS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: modules whose first import is a moment of the start-up: the entry point's own (the signals held, not yet
#: handled), the command line's, the libraries', the parser's, the config's, the reader's
MOMENTS = (
    "evland3d.signals",
    "evland3d.cli",
    "numpy",
    "evland3d.cli_parser",
    "evland3d.config",
    "evland3d.io.registry",
)


def _stopped_at(delay_s: float, signum: int, out: Path, stop_at: str = "") -> tuple[int | None, str]:
    """(exit status, stderr after the marker) of ``process SAMPLE`` sent ``signum`` ``delay_s`` after its start
    (or as ``stop_at`` is first imported); status None: it had ended before the signal was sent."""
    cmd = [sys.executable, "-c", HARNESS, "process", str(SAMPLE), "--out", str(out)]
    env = dict(ENV, STOP_AT=stop_at, STOP_SIGNUM=str(int(signum)))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    assert proc.stderr.readline() == "READY\n"
    if stop_at:
        err = proc.stderr.read()
        proc.wait(timeout=60)
        return proc.returncode, err
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        pass
    ended = proc.poll() is not None
    if not ended:
        proc.send_signal(signum)
    err = proc.stderr.read()
    proc.wait(timeout=60)
    return (None if ended else proc.returncode), err


def _check(runs) -> None:
    bad = []
    for (delay_s, signum), (code, err) in runs:
        lines = err.strip().splitlines()
        last = delay_s == max(DELAYS_S)  # about 0.3 s before the run's end (1.7 s here, unloaded)
        assert code is not None or last, (delay_s, err)  # ended first: nothing stopped
        if code is None or (last and code == 0 and not lines):
            # the run ended as the signal was sent: sent to a process in its last moment (os._exit), it
            # is exit 0, as test_a_stop_signal_as_the_run_ends_is_never_the_signals_default_exit pins
            continue
        if code != 130 or "Traceback" in err or len(lines) > 2 or not lines or "interrupted" not in lines[-1]:
            bad.append((signal.Signals(signum).name, delay_s, code, err[-4000:]))  # all of it: to see where
    assert not bad, bad


def test_a_stop_signal_at_any_moment_of_the_start_up_is_130_and_one_line(tmp_path):
    """Every other delay once, the signals in turn (about 3 s); every signal at every delay: the slow test."""
    runs = [
        ((d, s), _stopped_at(d, s, tmp_path / f"out{i}"))
        for i, (d, s) in enumerate(zip(DELAYS_S[::2], itertools.cycle(STOPS), strict=False))
    ]
    _check(runs)


def test_a_stop_signal_at_each_moment_of_the_start_up_is_130_and_one_line(tmp_path):
    """Exactly timed by the imports: as the entry point imports ``evland3d.signals`` (only held), as the command
    line, numpy, the parser, yaml (the config) and the readers are imported."""
    runs = [
        ((m, s), _stopped_at(0, s, tmp_path / f"out{i}", stop_at=m))
        for i, (m, s) in enumerate(zip(MOMENTS, itertools.cycle(STOPS), strict=False))
    ]
    _check(runs)


@pytest.mark.slow
def test_every_stop_signal_at_every_moment_of_the_start_up_is_130_and_one_line(tmp_path):
    runs = [
        ((d, s), _stopped_at(d, s, tmp_path / f"out{i}")) for i, (d, s) in enumerate(itertools.product(DELAYS_S, STOPS))
    ]
    runs += [
        ((m, s), _stopped_at(0, s, tmp_path / f"at{i}", stop_at=m))
        for i, (m, s) in enumerate(itertools.product(MOMENTS, STOPS))
    ]
    _check(runs)


def test_a_stop_signal_while_the_parser_is_built_is_130_and_one_line(monkeypatch, capsys):
    """In process, deterministic: the signal arrives inside ``build_parser`` (it was outside every handler)."""
    import evland3d.cli as cli

    real = cli.build_parser

    def stopped():
        parser = real()
        os.kill(os.getpid(), signal.SIGHUP)
        return parser

    monkeypatch.setattr(cli, "build_parser", stopped)
    assert cli.main(["process", str(SAMPLE)]) == 130
    assert capsys.readouterr().err == "evland3d: interrupted\n"


def test_a_stop_signal_as_the_handlers_are_removed_is_130_and_one_line(monkeypatch, capsys):
    """``run_stoppable`` catches what no code of the command can: a signal in the ``with`` block's own exit."""
    import contextlib

    import evland3d.signals as signals

    real = signals.sigterm_as_interrupt

    @contextlib.contextmanager
    def late(until_exit: bool = False):
        with real(until_exit=until_exit):
            yield
            os.kill(os.getpid(), signal.SIGTERM)  # the command returned; the handlers are still there

    monkeypatch.setattr(signals, "sigterm_as_interrupt", late)
    assert signals.run_stoppable(lambda: 0) == 130
    assert capsys.readouterr().err == "evland3d: interrupted\n"


def test_an_interrupt_a_library_turned_into_another_error_is_130_a_bug_keeps_its_traceback(capsys):
    import evland3d.signals as signals

    def import_interrupted() -> int:
        os.kill(os.getpid(), signal.SIGINT)
        raise AssertionError("not reached")

    def initialization_failed() -> int:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None
        return 0

    assert signals.run_stoppable(import_interrupted) == 130
    assert signals.run_stoppable(initialization_failed) == 130
    assert capsys.readouterr().err == "evland3d: interrupted\n" * 2
    with pytest.raises(ZeroDivisionError):
        signals.run_stoppable(lambda: 1 // 0)


def test_the_console_script_is_the_entry_point_that_handles_the_signals_first():
    """``evland3d`` (pyproject's console script) and ``python -m evland3d`` are the same entry point, whose
    first import is ``evland3d.signals`` (the standard library only): nothing heavy before the handlers."""
    import ast
    import re

    scripts = re.search(r"^\[project\.scripts\]\n(.*?)^\[", (ROOT / "pyproject.toml").read_text(), re.M | re.S)
    assert scripts is not None and re.search(r'^evland3d = "evland3d\.__main__:main"', scripts[1], re.M)
    tree = ast.parse((ROOT / "evland3d" / "__main__.py").read_text())
    imported = [n.module for n in tree.body if isinstance(n, ast.ImportFrom)]
    assert [m for m in imported if m.startswith("evland3d")] == ["evland3d.signals"]
    code = "import sys, evland3d.signals; print(sorted(m for m in sys.modules if m.split('.')[0] in HEAVY))"
    code = code.replace("HEAVY", repr(("numpy", "open3d", "yaml", "cv2", "numba")))
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60)
    assert p.stdout.strip() == "[]", p.stdout + p.stderr


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_as_the_run_ends_is_never_the_signals_default_exit(tmp_path, signum):
    """Issue 14, fourth pass: a SIGTERM 0.05-0.8 s after `process` printed its last line ended it with 143
    (SIGHUP 129) and no line: the run had finished, but CPython had restored the default actions for its
    finalisation (about 1 s of Open3D's and numba's native destructors). The entry point now runs the
    exit handlers with the stop handler in place and ends without the destructors (``__main__._end``):
    the signal either arrives while the handlers run (130) or after the process ended (0)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "evland3d", "process", str(SAMPLE), "--out", str(tmp_path / "o"), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    for line in proc.stdout:
        if line.startswith("results in"):
            break
    try:
        proc.send_signal(signum)
    except ProcessLookupError:
        pass
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()
    assert rc in (0, 130), (rc, err)
    assert "Traceback" not in err
    assert (tmp_path / "o" / "decision.json").is_file()


SIGNAL_BEFORE_THE_BLOCK = """
import os, signal, sys
import evland3d.__main__ as entry
real = entry.run_stoppable
def run_stoppable(command, until_exit=False):  # the signal arrives after main() began, before the block's handlers
    os.kill(os.getpid(), int(os.environ["STOP_SIGNUM"]))
    return real(command, until_exit=until_exit)
entry.run_stoppable = run_stoppable
sys.argv = ["evland3d", "--help"]
entry.main()
"""


@pytest.mark.parametrize(
    "signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGINT], ids=lambda s: s.name
)
def test_a_stop_signal_between_the_entry_points_handlers_and_the_runs_is_130_and_one_line(signum):
    """``main`` put SIGTERM and SIGHUP back to their default action before ``run_stoppable`` installed its
    handlers: a SIGTERM in between ended the process with -15 and no line (the start-up test, 4 ms after
    the marker, under two pytest workers). They keep the holding handler now; the held signal is raised
    within the block."""
    proc = subprocess.run(
        [sys.executable, "-c", SIGNAL_BEFORE_THE_BLOCK],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(ENV, STOP_SIGNUM=str(int(signum))),
    )
    assert (proc.returncode, proc.stderr.strip().splitlines()) == (130, ["evland3d: interrupted"]), proc
