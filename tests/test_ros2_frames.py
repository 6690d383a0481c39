"""Frame assembly of the ROS 2 node from messages (no rclpy needed: plain stand-in messages)."""

from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.frames import DEFAULT_MOUNT
from evland3d.ros2.frames import R_FLU_FRD, FrameAssembler, TopicReader


def _header(t):
    sec, nsec = divmod(int(round(t * 1e9)), 10**9)
    return NS(stamp=NS(sec=sec, nanosec=nsec), frame_id="odom")


def _depth(t, mm):
    return NS(
        header=_header(t),
        width=mm.shape[1],
        height=mm.shape[0],
        encoding="16UC1",
        is_bigendian=0,
        step=2 * mm.shape[1],
        data=mm.astype("<u2").tobytes(),
    )


INFO = NS(
    header=_header(0.0),
    width=4,
    height=3,
    k=[10.0, 0, 2, 0, 10.0, 1.5, 0, 0, 1],
    d=[0.0] * 5,
    distortion_model="plumb_bob",
)
MM = np.full((3, 4), 2000, np.uint16)


def _odom(t, x):
    q = NS(x=0.0, y=0.0, z=0.0, w=1.0)
    return NS(
        header=_header(t), child_frame_id="base_link", pose=NS(pose=NS(position=NS(x=x, y=0.0, z=4.0), orientation=q))
    )


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_depth_waits_for_its_pose_then_takes_the_nearest_within_20ms():
    clock = Clock()
    reader = TopicReader(timeout_s=0.05, maxsize=8)
    asm = FrameAssembler(reader, DEFAULT_MOUNT, "odometry", use_imu=False, clock=clock)
    asm.on_camera_info(INFO)
    asm.on_pose(_odom(0.99, 1.0))
    asm.on_depth(_depth(1.0, MM), False)
    assert reader._q.empty()  # no pose at/after 1.0 s yet: waits
    asm.on_pose(_odom(1.005, 2.0))  # arrives just after its image: used
    asm.on_depth(_depth(1.1, MM), False)
    clock.t = 0.2  # no pose comes for the second: released, none near
    asm.flush()
    reader.end()
    items = list(reader.frames())
    f, err = items
    T_expected = np.eye(4)
    T_expected[:3, 3] = (2.0, 0.0, 4.0)
    np.testing.assert_allclose(f.T_world_cam, T_expected @ R_FLU_FRD @ DEFAULT_MOUNT, atol=1e-12)
    np.testing.assert_array_equal(f.depth_m, MM / np.float32(1000))
    assert f.intrinsics.fx == 10.0 and f.timestamp == pytest.approx(1.0)
    assert isinstance(err, FrameError) and "no pose within 20 ms" in str(err)


def test_no_camera_info_and_bad_images_are_frame_errors():
    reader = TopicReader(timeout_s=0.05, maxsize=8)
    asm = FrameAssembler(reader, DEFAULT_MOUNT, None, use_imu=True)
    asm.on_depth(_depth(1.0, MM), False)
    asm.on_camera_info(INFO)
    asm.on_imu(NS(header=_header(1.19), linear_acceleration=NS(x=0.0, y=0.0, z=-9.8)))
    asm.on_imu(NS(header=_header(1.21), linear_acceleration=NS(x=0.0, y=0.2, z=-9.6)))
    asm.on_depth(_depth(1.2, MM), False)
    asm.on_depth(_depth(1.3, np.zeros((3, 5), np.uint16)), False)
    reader.end()
    a, b, c = reader.frames()
    assert isinstance(a, FrameError) and "no CameraInfo" in str(a)
    np.testing.assert_allclose(b.accel_cam, [0.0, 0.1, -9.7])
    assert b.T_world_cam is None  # no pose topic: the loop asks the autopilot
    assert isinstance(c, FrameError) and "5x3, camera_info says 4x3" in str(c)


def test_stream_waits_for_its_first_frame_then_a_gap_is_stale():
    reader = TopicReader(timeout_s=0.05)
    asm = FrameAssembler(reader, DEFAULT_MOUNT, None, use_imu=False)
    asm.on_camera_info(INFO)
    frames = reader.frames()
    import threading

    threading.Timer(0.2, lambda: asm.on_depth(_depth(1.0, MM), False)).start()  # comes after 4 timeouts
    assert next(frames).timestamp == pytest.approx(1.0)
    with pytest.raises(SourceError, match="no depth frame for 0.05 s"):
        next(frames)


def test_a_slow_loop_gets_the_newest_frames():
    reader = TopicReader(timeout_s=0.05, maxsize=2)
    asm = FrameAssembler(reader, DEFAULT_MOUNT, None, use_imu=False)
    asm.on_camera_info(INFO)
    for k in range(5):
        asm.on_depth(_depth(1.0 + 0.1 * k, MM), False)
    reader.end()
    assert [round(f.timestamp, 3) for f in reader.frames()] == [1.3, 1.4]
    assert reader.dropped == 3
