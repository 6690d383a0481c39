"""Shared pytest setup: a deterministic, database-less hypothesis profile for the property and fuzz tests;
every test leaves the process's SIGINT and SIGTERM handlers as it found them."""

import signal
import warnings

import pytest

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # hypothesis is in the test extra; without it only the property tests are skipped
    pass
else:
    # derandomize: the same examples on every run and machine; no example database on disk;
    # deadline None: the 2-core CI machine is shared, so per-example timing would be flaky
    settings.register_profile(
        "evland3d",
        derandomize=True,
        database=None,
        deadline=None,
        print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    settings.load_profile("evland3d")


def pytest_unconfigure(config):
    """End the test process as soon as pytest has finished, keeping its exit status.

    With every optional extra installed (rclpy with Fast DDS, MAVSDK's core, the Foxglove SDK, numba,
    Open3D), the interpreter's own finalisation after the whole suite has run and reported can end in a
    segmentation fault inside a native library (seen twice on the 2-core machine, never mid-test). Skipping
    that finalisation keeps the reported result as the process's exit status; nothing of the tests' own
    teardown is skipped (fixtures and plugins have finished by now).
    """
    import os
    import sys

    if os.environ.get("EVLAND3D_TEST_FULL_FINALIZE"):  # set it to reproduce the crash
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(getattr(config, "_evland3d_exitstatus", 0)))


def pytest_sessionfinish(session, exitstatus):
    session.config._evland3d_exitstatus = int(exitstatus)


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@pytest.fixture(autouse=True)
def _stop_signal_handlers_restored(request):
    """Re-install the SIGINT and SIGTERM handlers each test found, and warn when a test had changed them.

    The signal tests of ``process``, ``inspect`` and ``onboard`` rely on Python's own handlers; a handler
    left behind by an earlier test or by a native library it loaded (installed with ``sigaction``, which
    ``signal.getsignal`` does not see) would make them pass or fail by test order. Re-installing with
    ``signal.signal`` also replaces a handler set at the C level.
    """
    before = {s: signal.getsignal(s) for s in _STOP_SIGNALS}
    yield
    changed = [s.name for s, h in before.items() if signal.getsignal(s) is not h]
    for s, h in before.items():
        if h is not None:  # None: installed outside Python; nothing Python could put back
            signal.signal(s, h)
    if changed:
        warnings.warn(f"{request.node.nodeid} left the {'/'.join(changed)} handler changed; restored", stacklevel=1)
