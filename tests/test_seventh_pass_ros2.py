"""The seventh hostile pass, ``evland3d ros2``: stop signals end it as they end ``onboard`` (exit 130, the
interrupted record and the summary, no traceback from the executor's thread; a SIGINT the process was started
ignoring stays ignored), an executor that ends ends the run (the failsafe, exit 2), and a log that takes no
line is said at the start (one line, exit 2), as ``onboard`` says it.

The node runs in a child process (``-v``: its "waiting for the first depth image" line, every
``realsense.timeout_s``, says the loop is running) with no publisher: every run here is of zero frames.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

try:
    import rclpy
except ImportError:  # CI installs the test extra, which has the wheels: there a missing rclpy is a failure
    if os.environ.get("CI"):
        raise
    pytest.skip("the [ros2] extra (ros-rclpy wheels) is not installed", allow_module_level=True)

from evland3d.errors import OutputError  # noqa: E402
from evland3d.onboard import exit_status  # noqa: E402
from evland3d.outputs import LineFile  # noqa: E402
from evland3d.signals import EXIT_INTERRUPTED  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = str(os.getpid() % 100 + 100)  # apart from other test runs
ENV = dict(os.environ, PYTHONPATH=str(ROOT), ROS_DOMAIN_ID=DOMAIN, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
READY = "ros2: waiting for the first depth image"
DEPTH_TOPIC = "/camera/camera/depth/image_rect_raw"  # ros2.node.DEFAULT_TOPICS


class _Node:
    """``evland3d -v ros2 --dry-run`` in a child process; its stderr lines in a queue as they come."""

    def __init__(self, log: Path, ignore_sigint: bool = False) -> None:
        argv = [sys.executable, "-m", "evland3d", "ros2", "-v", "--dry-run", "--localhost", "--log", str(log)]
        argv += ["--set", "realsense.timeout_s=0.3"]  # the READY line every 0.3 s
        self.proc = subprocess.Popen(
            argv,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None,
        )
        self.lines: queue.Queue = queue.Queue()
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            self.lines.put(line)

    def wait_ready(self, n: int = 1, timeout_s: float = 60.0) -> None:
        """Until ``n`` more READY lines came (the loop runs, its stop-signal handlers in place)."""
        deadline = time.monotonic() + timeout_s
        while n > 0:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.proc.kill()
                pytest.fail(f"no {READY!r} line; stderr: {''.join(self.err)[-2000:]}")
            n -= READY in line

    def end(self, signum: int) -> tuple[int, str, str]:
        """Send ``signum``; (exit status, stdout, stderr)."""
        self.proc.send_signal(signum)
        try:
            out = self.proc.stdout.read() if self.proc.stdout else ""
            self.proc.wait(timeout=30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(timeout=5)
        return self.proc.returncode, out, "".join(self.err)


def _records(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_a_stop_signal_ends_ros2_as_it_ends_onboard_exit_130_and_no_traceback(tmp_path, signum):
    """Finding 1: ``ros2`` exited 0 after Ctrl-C / SIGTERM / SIGHUP although its summary said interrupted, and a
    SIGINT printed 19 lines of ExternalShutdownException from the executor's thread (rclpy's own SIGINT handler
    shut the ROS context down under it). Now rclpy installs no handler (``SignalHandlerOptions.NO``):
    evland3d's stop the loop, which holds, writes its interrupted record and summary, and exits 130
    (``onboard.exit_status``, ``onboard``'s)."""
    log = tmp_path / "onboard.jsonl"
    node = _Node(log)
    node.wait_ready()
    code, out, err = node.end(signum)
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "Exception in thread" not in err, err
    name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    assert f"WARNING evland3d.onboard: interrupted ({name}): holding and stopping" in err.splitlines()
    assert out.strip() == f"ros2: 0 frames, final state SEARCH, 0 setpoints sent, 0 refused (dry run); log: {log}"
    recs = _records(log)
    assert [r["event"] for r in recs] == ["interrupted", "summary"], recs
    assert recs[0]["error"].startswith(f"{name}: ") and recs[0]["hold_sent"] is False
    assert recs[-1]["interrupted"] is True and recs[-1]["ended_by"] == recs[0]["error"]


def test_a_sigint_the_node_was_started_ignoring_stays_ignored_and_the_node_keeps_its_subscriptions(
    monkeypatch, tmp_path
):
    """Finding 1: started with SIGINT ignored (nohup-like, a background job), rclpy's handler replaced the
    ignore: a SIGINT shut the ROS context down, the executor's thread died with a traceback and the process
    ran on with no subscriptions. Now the SIGINT does nothing: the node keeps subscribing (seen from another
    node), and a SIGTERM then stops it as ``onboard`` is stopped (130)."""
    log = tmp_path / "onboard.jsonl"
    node = _Node(log, ignore_sigint=True)
    try:
        node.wait_ready()
        node.proc.send_signal(signal.SIGINT)
        node.wait_ready(n=2)  # the loop ran on past it
        assert node.proc.poll() is None
        context = rclpy.Context()
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        rclpy.init(context=context, domain_id=int(DOMAIN))
        try:
            probe = rclpy.create_node("evland3d_seventh_pass_probe", context=context)
            deadline = time.monotonic() + 8
            while probe.count_subscribers(DEPTH_TOPIC) < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            subscribed = probe.count_subscribers(DEPTH_TOPIC)
            probe.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
        assert subscribed == 1, "the node took no more messages after the ignored SIGINT"
        assert node.proc.poll() is None
    finally:
        code, _, err = node.end(signal.SIGTERM)
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "Exception in thread" not in err, err
    recs = _records(log)
    assert recs[0]["event"] == "interrupted" and recs[0]["error"].startswith("SIGTERM: "), recs
    assert recs[-1]["interrupted"] is True


def test_an_executor_that_ends_under_the_node_ends_the_run_with_the_failsafe_exit_2(monkeypatch, tmp_path, capsys):
    """Finding 1: an executor thread that died (the ROS context shut down from outside) left a live process
    whose node took no message. Its end is now the stream's failure: the loop's failsafe (its record, the
    summary), the summary line, then one error line, exit 2."""
    from evland3d.cli import main as cli_main
    from evland3d.ros2 import node as ros2_node

    monkeypatch.setenv("ROS_DOMAIN_ID", DOMAIN)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    start = ros2_node.EvlandNode.start

    def start_then_shut_down(self):
        start(self)
        rclpy.shutdown()  # under the running executor, as rclpy's own SIGINT handler did

    monkeypatch.setattr(ros2_node.EvlandNode, "start", start_then_shut_down)
    log = tmp_path / "onboard.jsonl"
    assert cli_main(["ros2", "--dry-run", "--localhost", "--log", str(log)]) == 2
    out, err = capsys.readouterr()
    why = "ros2: the node stopped taking messages: its executor ended (the ROS 2 context was shut down)"
    assert err.strip().splitlines() == [f"evland3d: error: {why}"], err
    assert out.strip() == f"ros2: 0 frames, final state SEARCH, 0 setpoints sent, 0 refused (dry run); log: {log}"
    recs = _records(log)
    assert [(r["event"], r.get("error", r.get("ended_by"))) for r in recs] == [
        ("source_failed", why),
        ("summary", why),
    ], recs


def test_a_log_that_takes_no_line_is_one_error_line_exit_2_at_the_start():
    """Finding 11: ``ros2 --log /dev/full`` said nothing while no frame came (a minute, until SIGTERM, then
    "failsafe: the onboard log cannot be written either" and the error). ``run_onboard`` now checks the log
    at its start (``LineFile.check_writable``), for ``onboard`` and ``ros2`` alike: one line, exit 2."""
    argv = [sys.executable, "-m", "evland3d", "ros2", "--dry-run", "--localhost", "--log", "/dev/full"]
    run = subprocess.run(argv, env=ENV, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert run.stderr.splitlines() == [
        "evland3d: error: /dev/full: cannot write the onboard log (No space left on device)"
    ], run.stderr
    assert run.stdout == ""


def test_check_writable_refuses_a_device_that_takes_no_write_and_leaves_a_file_as_it_was(tmp_path):
    """The start-time check writes nothing that stays: a regular file keeps its bytes (and its end), a
    device that refuses every write (/dev/full) is the OutputError its first line would have raised."""
    path = tmp_path / "lines.txt"
    lines = LineFile(path, mode="a")
    lines.write_line("one")
    lines.check_writable()
    lines.write_line("two")
    lines.close()
    assert path.read_text() == "one\ntwo\n"
    with LineFile(os.devnull) as null:
        null.check_writable()
    full = LineFile("/dev/full")
    with pytest.raises(OutputError, match=r"^/dev/full: cannot write \(No space left on device\)"):
        full.check_writable()
    full.close()


def test_the_exit_status_of_an_onboard_run_is_one_definition():
    assert exit_status({"frames": 3, "interrupted": True}) == EXIT_INTERRUPTED == 130
    assert exit_status({"frames": 3}) == 0
