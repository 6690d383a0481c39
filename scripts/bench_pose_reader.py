"""Time and peak memory of reading a long TUM pose file: ``python scripts/bench_pose_reader.py [LINES]``."""

from __future__ import annotations

import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from evland3d.io.common import read_tum_trajectory


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2_000_000
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "groundtruth.txt"
        t = 1000.0 + np.arange(n) * 1e-5  # poses 10 us apart
        path.write_text("".join(f"{x:.6f} 0 0 4 1 0 0 0\n" for x in t))
        t0 = time.perf_counter()
        stamps, _poses, _glitch = read_tum_trajectory(path)
        dt = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{n} lines: {dt:.2f} s, peak RSS {rss:.0f} MB, {len(stamps)} poses")


if __name__ == "__main__":
    main()
