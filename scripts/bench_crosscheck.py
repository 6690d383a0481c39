#!/usr/bin/env python3
"""Cost of the commit cross-check: per commit, and the per-frame latency with and without it.

Renders a noisy flat-floor-with-boxes recording with the ray-cast camera (as
scripts/bench.py does) and steps two pipelines on the very same frames, one
with ``crosscheck.enable`` true and one with it false, alternating frame by
frame so that machine load hits both alike. Prints the median / p95 per-frame
total of each, how many frames ran the check, and the cost of one check on the
committed site (``SitePipeline.cross_check_site``, repeated on the same state).
One thread, pinned to one core. Usage:

    .venv/bin/python scripts/bench_crosscheck.py [--frames 200] [--checks 100]
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402

import numpy as np  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--checks", type=int, default=100, help="repetitions of the per-commit check")
    ap.add_argument("--height", type=float, default=4.0, help="camera height above the floor, m")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = "pinned to one core"
    except (AttributeError, OSError):
        pinned = "not pinned"

    from evland3d.config import load_config
    from evland3d.pipeline import SitePipeline
    from evland3d.sim.depth_camera import (
        D435_640,
        D435_848,
        DepthCamera,
        NoiseModel,
        look_down_pose,
    )
    from evland3d.sim.scenes import flat_floor_with_boxes
    from evland3d.types import Frame

    print(
        f"evland3d commit cross-check cost, {args.frames} frames, camera {args.height} m above the floor, "
        f"1 thread, {pinned}, {platform.processor() or platform.machine()}, load {os.getloadavg()[0]:.1f}"
    )
    scene = flat_floor_with_boxes(seed=args.seed)
    for name, intr in (("640x480", D435_640), ("848x480", D435_848)):
        cam = DepthCamera(intr, NoiseModel())
        rng = np.random.default_rng(args.seed)
        poses = [look_down_pose(0.02 * k, 0.01 * k, args.height) for k in range(20)]
        depths = [cam.render(scene, T, rng).depth_m for T in poses]
        pipes = {"on": SitePipeline(load_config()), "off": SitePipeline(load_config(None, ["crosscheck.enable=false"]))}
        totals = {k: [] for k in pipes}
        ran, last = 0, None
        for k in range(args.frames):
            j = k % len(poses)
            frame = Frame(
                index=k, timestamp=0.1 * k, source="bench", depth_m=depths[j], intrinsics=intr, T_world_cam=poses[j]
            )
            for key in ("on", "off") if k % 2 == 0 else ("off", "on"):
                res = pipes[key].step(frame)
                if k >= 5:  # warm-up
                    totals[key].append(res.latency_ms["total"])
                if key == "on":
                    ran += "crosscheck" in res.latency_ms
                    last = res
        line = "  ".join(
            f"crosscheck {key}: median total {np.median(v):6.2f} ms (p95 {np.percentile(v, 95):6.2f})"
            for key, v in totals.items()
        )
        print(f"{name}: {line}; the check ran on {ran} of {args.frames} frames")
        if last is not None and last.best is not None:
            pipe = pipes["on"]
            costs = [pipe.cross_check_site(last.best).elapsed_ms for _ in range(args.checks)]
            c = pipe.cross_check_site(last.best)
            print(
                f"{name}: one check of the committed site: median {np.median(costs):6.2f} ms "
                f"(p95 {np.percentile(costs, 95):6.2f}) on {c.n_points} points from "
                f"{len(pipe.recent)} frames, {c.n_cells} cells; verdict ok={c.ok}"
            )


if __name__ == "__main__":
    main()
