"""Long flights: memory stays flat (a short version of scripts/soak.py) and the bounded buffers stay bounded.

Only memory is asserted; per-frame latency is a timing figure and is printed by scripts/soak.py
(README / RELIABILITY.md), not asserted on a shared machine.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import soak  # noqa: E402

from evland3d.execution import ibvs, supervisor  # noqa: E402
from evland3d.execution.ibvs import VisualServo  # noqa: E402
from evland3d.execution.supervisor import LandingSupervisor, Observation  # noqa: E402
from evland3d.types import CameraIntrinsics  # noqa: E402


@pytest.mark.slow
def test_short_soak_memory_is_flat(monkeypatch):
    """400 frames of the soak flight through run_onboard (commit, ALIGN, HOLD, ABORT, SEARCH, ...):
    after the warm-up RSS grows by less than one frame's images per 20 frames (a loop that kept its
    frames would grow by ~20 MiB here). Small bounds make the bounded buffers saturate within the run."""
    monkeypatch.setattr(ibvs, "HISTORY_MAX", 20)
    monkeypatch.setattr(supervisor, "TRANSITIONS_MAX", 5)
    res = soak.run_soak(400, 96, 72, report_every=50, sent_maxlen=50, altitude_m=2.5)
    s = res["summary"]
    # one record a frame, the summary, and the failsafe's record when the frames ran out while commanding (a dry
    # run takes the real run's failsafe: seventh pass)
    assert s["frames"] == 400 and s["skipped"] == 0 and res["log_lines"] == 401 + ("ended_by" in s)
    assert s["sent"] > 100  # it really servoed, not just searched
    rss = dict(res["rss_mib"])
    assert rss[399] - rss[100] < 3.0, res["rss_mib"]
    assert np.all(np.isfinite(res["latency_s"]))  # every frame went through the loop


def test_servo_history_and_transitions_are_bounded(monkeypatch):
    monkeypatch.setattr(ibvs, "HISTORY_MAX", 100)
    monkeypatch.setattr(supervisor, "TRANSITIONS_MAX", 50)
    servo = VisualServo(CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0))
    for k in range(3 * ibvs.HISTORY_MAX):
        servo.step((40.0 + k % 7, 20.0), 2.0, 2.0)
    assert ibvs.HISTORY_MAX <= len(servo.history) <= 2 * ibvs.HISTORY_MAX
    assert servo.history[-1].valid and servo.velocity_history.shape[1] == 3
    sup = LandingSupervisor()
    for k in range(3 * supervisor.TRANSITIONS_MAX):  # link flaps: SEARCH <-> ... each step
        sup.step(
            Observation(
                now_s=float(k),
                frame_age_s=0.0,
                link_ok=bool(k % 2),
                in_guided=True,
                committed=True,
                locked=True,
                servo_velocity=np.zeros(3),
            )
        )
    assert supervisor.TRANSITIONS_MAX <= len(sup.transitions) <= 2 * supervisor.TRANSITIONS_MAX
