#!/usr/bin/env python
"""Depth frames per second read from librealsense bags, single thread.

Opens each bag once, then reads every frame (``RealSenseBagReader.read``:
depth decode to float32 metres, nearest colour, accel) ``--repeats`` times and
prints the median rate over the repeats, per bag. "cold" empties the reader's
cache of decompressed chunks before each pass, as in one pass over a long
recording (each chunk decompressed once); "warm" keeps it, so small
compressed bags are decompressed only once in all.

    .venv/bin/python scripts/bench_bag_read.py [--repeats 200] [BAG ...]

``--ros N`` instead writes N synthetic 848x480 16UC1 depth frames (+ CameraInfo,
odometry) as a ROS 1 bag, a ROS 2 sqlite3 bag and a ROS 2 MCAP bag, and reads
each in frame order with ``RosBagReader`` (depth decoded to metres, pose matched)
``--repeats`` times, printing the median rate.

    .venv/bin/python scripts/bench_bag_read.py --ros 300 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evland3d.io.realsense_bag import RealSenseBagReader  # noqa: E402

DEFAULT_BAGS = [
    ROOT / "tests/data/real/librealsense/single_depth_color_640x480.bag",
    ROOT / "tests/data/real/pcl_grabber_sequence/grabber_sequence_repacked_rs.bag",
]


def bench(path: str, repeats: int, cold: bool) -> dict:
    t0 = time.perf_counter()
    reader = RealSenseBagReader(path)
    open_s = time.perf_counter() - t0
    n = len(reader)
    rates = []
    reader.read(0)  # first use of each message type generates its deserializer
    for _ in range(repeats):
        if cold:
            reader.clear_cache()
        t0 = time.perf_counter()
        for i in range(n):
            reader.read(i)
        rates.append(n / (time.perf_counter() - t0))
    reader.close()
    return {"frames": n, "open_s": open_s, "median": statistics.median(rates), "min": min(rates), "max": max(rates)}


def bench_ros(n_frames: int, repeats: int) -> None:
    """Depth frames/s of RosBagReader on 848x480 ROS 1 / ROS 2 sqlite3 / ROS 2 MCAP bags."""
    import tempfile

    import numpy as np

    from evland3d.io.ros_bag_reader import RosBagReader
    from evland3d.io.rosbag_writer import RosBagRecorder
    from evland3d.sim.depth_camera import D435_848 as K
    from evland3d.sim.depth_camera import look_down_pose

    rng = np.random.default_rng(0)
    depth = (4.0 + rng.normal(0, 0.01, (K.height, K.width))).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("ros1", "sqlite3", "mcap"):
            out = Path(tmp) / (f"b_{fmt}.bag" if fmt == "ros1" else f"b_{fmt}")
            with RosBagRecorder(out, K, fmt=fmt) as rec:
                for i in range(n_frames):
                    rec.add(1000.0 + i / 30, depth, T_world_cam=look_down_pose(0.01 * i, 0.0, 4.0))
            t0 = time.perf_counter()
            reader = RosBagReader(str(out))
            open_s = time.perf_counter() - t0
            rates = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                for i in range(len(reader)):
                    reader.read(i)
                rates.append(len(reader) / (time.perf_counter() - t0))
            reader.close()
            print(
                f"{fmt}: {n_frames} frames {K.width}x{K.height} 16UC1 x {repeats} repeats: "
                f"{statistics.median(rates):.0f} depth frames/s median (min {min(rates):.0f}, "
                f"max {max(rates):.0f}); open {open_s * 1000:.0f} ms"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="*", default=[str(p) for p in DEFAULT_BAGS])
    parser.add_argument("--repeats", type=int, default=200, help="passes over each bag (default 200)")
    parser.add_argument(
        "--ros",
        type=int,
        metavar="N",
        default=0,
        help="benchmark RosBagReader on N synthetic 848x480 frames per container instead",
    )
    args = parser.parse_args(argv)
    if hasattr(os, "sched_getaffinity"):
        print(f"# cpus visible: {len(os.sched_getaffinity(0))}; reading on one thread")
    if args.ros:
        bench_ros(args.ros, args.repeats)
        return 0
    for path in args.bags:
        for cold in (True, False):
            r = bench(path, args.repeats, cold)
            label = "cold (chunk cache emptied before each pass)" if cold else "warm (chunk cache kept)"
            print(
                f"{Path(path).name}: {r['frames']} frames x {args.repeats} repeats, {label}: "
                f"{r['median']:.0f} depth frames/s median (min {r['min']:.0f}, max {r['max']:.0f}); "
                f"open {r['open_s'] * 1000:.1f} ms"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
