#!/usr/bin/env python3
"""Per-frame latency of the search phase (docs/design.md steps 1-6), one thread, one core.

Renders a noisy flat-floor-with-boxes recording with the ray-cast camera, then
times ``SitePipeline.step`` on it (reading from disk excluded, as in
frames.jsonl's ``latency_ms``). Prints per-stage and total medians for
640x480 and 848x480 depth. Usage:

    .venv/bin/python scripts/benchmark.py [--frames 300] [--height 4.0]
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402

import numpy as np  # noqa: E402


def bench(intr, n_frames, height_m, seed, n_distinct=20):
    from evland3d.config import load_config
    from evland3d.pipeline import SitePipeline
    from evland3d.sim.depth_camera import DepthCamera, NoiseModel, look_down_pose
    from evland3d.sim.scenes import flat_floor_with_boxes
    from evland3d.types import Frame

    scene = flat_floor_with_boxes(seed=seed)
    cam = DepthCamera(intr, NoiseModel())
    rng = np.random.default_rng(seed)
    poses = [look_down_pose(0.02 * k, 0.01 * k, height_m) for k in range(n_distinct)]
    depths = [cam.render(scene, T, rng).depth_m for T in poses]
    pipe = SitePipeline(load_config())
    per_stage = {}
    for k in range(n_frames):
        j = k % n_distinct
        frame = Frame(
            index=k, timestamp=0.1 * k, source="bench", depth_m=depths[j], intrinsics=intr, T_world_cam=poses[j]
        )
        res = pipe.step(frame)
        if k >= min(5, n_frames - 1):  # warm-up
            for name, v in res.latency_ms.items():
                per_stage.setdefault(name, []).append(v)
    return per_stage, res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--height", type=float, default=4.0, help="camera height above the floor, m")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = "pinned to one core"
    except (AttributeError, OSError):
        pinned = "not pinned"
    from evland3d.sim.depth_camera import D435_640, D435_848

    print(
        f"evland3d search-phase latency, {args.frames} frames, camera {args.height} m above the floor, "
        f"1 thread, {pinned}, {platform.processor() or platform.machine()}"
    )
    for name, intr in (("640x480", D435_640), ("848x480", D435_848)):
        stages, last = bench(intr, args.frames, args.height, args.seed)
        cols = "  ".join(f"{k} {np.median(v):6.2f}" for k, v in stages.items() if k != "total")
        tot = np.asarray(stages["total"])
        print(
            f"{name}: median total {np.median(tot):6.2f} ms (p95 {np.percentile(tot, 95):6.2f}, "
            f"{last.n_points} points/frame) | per stage (median ms): {cols}"
        )


if __name__ == "__main__":
    main()
