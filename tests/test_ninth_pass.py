"""Issue 14, ninth pass: the leftovers of the eighth pass (h11) and what a further hostile pass found.

Each test names the case it pins; RELIABILITY.md ("ninth pass") has the class beside it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest


def test_the_entry_point_holds_every_stop_signal_the_run_then_handles():
    """h11 (8): SIGQUIT and SIGUSR1 ended a run with their default action (exit 131 / 138, the vehicle on its
    last setpoint). They are stop signals now; the entry point holds the same list from its first line."""
    from evland3d.signals import STOP_SIGNALS

    code = "import evland3d.__main__ as entry; print(sorted(int(s) for s in entry.HELD_SIGNALS))"  # it holds them
    held = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(held.stdout) == sorted(int(s) for s in (signal.SIGINT, *STOP_SIGNALS))
    assert {signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2} <= set(STOP_SIGNALS)


@pytest.mark.parametrize("signum", [signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2], ids=lambda s: s.name)
def test_a_stop_signal_is_named_in_the_records(signum):
    from evland3d.signals import Terminated, stop_reason

    reason = stop_reason(Terminated(signal.Signals(signum).name))
    assert reason.startswith(signal.Signals(signum).name + ": ") and "stopped" not in reason.split(": ", 1)[1]
