#!/usr/bin/env python
"""Depth frames per second read from librealsense bags, single thread.

Opens each bag once, then reads every frame (``RealSenseBagReader.read``:
depth decode to float32 metres, nearest colour, accel) ``--repeats`` times and
prints the median rate over the repeats, per bag. "cold" empties the reader's
cache of decompressed chunks before each pass, as in one pass over a long
recording (each chunk decompressed once); "warm" keeps it, so small
compressed bags are decompressed only once in all.

    .venv/bin/python scripts/bench_bag_read.py [--repeats 200] [BAG ...]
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
    return {"frames": n, "open_s": open_s, "median": statistics.median(rates),
            "min": min(rates), "max": max(rates)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="*", default=[str(p) for p in DEFAULT_BAGS])
    parser.add_argument("--repeats", type=int, default=200, help="passes over each bag (default 200)")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_getaffinity"):
        print(f"# cpus visible: {len(os.sched_getaffinity(0))}; reading on one thread")
    for path in args.bags:
        for cold in (True, False):
            r = bench(path, args.repeats, cold)
            label = "cold (chunk cache emptied before each pass)" if cold else "warm (chunk cache kept)"
            print(f"{Path(path).name}: {r['frames']} frames x {args.repeats} repeats, {label}: "
                  f"{r['median']:.0f} depth frames/s median (min {r['min']:.0f}, max {r['max']:.0f}); "
                  f"open {r['open_s'] * 1000:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
