"""Shared pytest setup: a deterministic, database-less hypothesis profile for the property and fuzz tests,
the load order of the two Fast DDS copies the optional extras bring (``load_ros_dds_before_pyrealsense2``);
every test leaves the process's SIGINT and stop-signal handlers as it found them."""

import importlib.util
import signal
import sys
import warnings

import pytest

from evland3d.signals import STOP_SIGNALS


def load_ros_dds_before_pyrealsense2() -> None:
    """Load rclpy's Fast DDS (libfastdds 3.2) into this process before anything imports pyrealsense2.

    pyrealsense2 (the 2.59 wheels) carries its own Fast DDS 2.x and exports that copy's singletons as
    unique symbols (STB_GNU_UNIQUE: one address per process, the first library loaded defines it). Loaded
    first, its 8-byte ``eprosima::Host::instance()::singleton`` is where libfastdds 3.2 later builds its
    272-byte Host (id, MAC and the /etc/machine-id string): the 264 bytes past it overwrite pyrealsense2's
    own static std::strings, and their destructors free() pieces of the machine id when the process
    exits: a segmentation fault after every test has passed. With libfastdds loaded first the singletons
    are its own, and pyrealsense2's (smaller, same-prefix) Host fits in them. ``import rclpy`` loads the
    rmw implementation and its DDS library. Minimal reproducer (the Host is built with a node's DDS
    participant): ``import pyrealsense2, rclpy; rclpy.init(); rclpy.create_node("n");
    rclpy.try_shutdown()`` exits with SIGSEGV; ``tests/test_ros2_node.py`` pins this order.
    """
    if "pyrealsense2" in sys.modules or importlib.util.find_spec("pyrealsense2") is None:
        return
    if importlib.util.find_spec("rclpy") is None:
        return
    try:
        import rclpy  # noqa: F401
    except ImportError:  # a broken install: the ROS tests report it (or skip), as without this
        pass


load_ros_dds_before_pyrealsense2()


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


_STOP_SIGNALS = (signal.SIGINT, *STOP_SIGNALS)


@pytest.fixture(autouse=True)
def _stop_signal_handlers_restored(request):
    """Re-install the SIGINT and stop-signal (SIGTERM, SIGHUP, ...) handlers each test found, and warn when a
    test had changed them.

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


@pytest.fixture
def rig():
    """Make lockstep MAVLink rigs (``tests/lockstep_rig.py``: a simulated autopilot, its UDP server and a
    :class:`MavlinkLink`, on one simulated clock): ``rig(kind="px4", start=..., **link_kwargs)``; all
    are closed after the test. The default ``kind`` is "ardupilot"."""
    from lockstep_rig import LockstepRig

    made = []

    def make(**kw):
        made.append(LockstepRig(**kw))
        return made[-1]

    yield make
    for r in made:
        r.close()
