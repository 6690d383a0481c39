"""Fuzzing the standard-message bag reader: a mutated ROS 1 .bag, ROS 2 .db3 or .mcap ends in one
SourceError line or in skipped frames (FrameError), never in another exception, a hang or a bad frame."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_fuzz_readers import mutate, mutations, read_everything

from evland3d.io.rosbag_writer import RosBagRecorder
from evland3d.sim.depth_camera import look_down_pose
from evland3d.types import CameraIntrinsics

K = CameraIntrinsics(16, 12, 20.0, 20.0, 8.0, 6.0)


def _seeds() -> dict[str, bytes]:
    rng = np.random.default_rng(3)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for fmt, enc, name in (
            ("ros1", "16UC1", "std.bag"),
            ("sqlite3", "32FC1", "std.db3"),
            ("mcap", "compressedDepth", "std.mcap"),
        ):
            path = Path(d) / (name if fmt == "ros1" else fmt)
            with RosBagRecorder(path, K, fmt=fmt, depth_encoding=enc) as rec:
                for i in range(3):
                    depth = (2.0 + rng.random((12, 16)) * 0.05).astype(np.float32)
                    rec.add(
                        1.0 + 0.1 * i,
                        depth,
                        np.full((12, 16, 3), 90, np.uint8),
                        look_down_pose(0.0, 0.0, 2.0),
                        np.array([0.0, 0.0, -9.81]),
                    )
            storage = path if fmt == "ros1" else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
            out[name] = storage.read_bytes()
    return out


SEEDS = _seeds()


def test_the_seeds_read_cleanly(tmp_path):
    for name, data in SEEDS.items():
        (tmp_path / name).write_bytes(data)
        assert read_everything(tmp_path / name) == {"source_error": 0, "frames": 3, "skipped": 0}, name


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), name=st.sampled_from(sorted(SEEDS)))
def test_fuzzed_ros_bag_ends_in_the_documented_error_or_skipped_frames(data, name):
    edits = data.draw(mutations(len(SEEDS[name])))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(mutate(SEEDS[name], edits))
        got = read_everything(path)
    assert got["frames"] + got["skipped"] <= 3
