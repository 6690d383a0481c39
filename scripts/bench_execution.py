#!/usr/bin/env python3
"""Latency of one execution step (docs/design.md step 7) on one core, one thread.

One step = ``RegionTracker.update`` on an 848x480 rendered frame (KLT
forward-backward, homography RANSAC, re-detection when needed) +
``VisualServo.step`` (IBVS law, gated descent, mount rotation, saturation).
Frames are rendered beforehand with the ray-cast camera (default noise
model) along a descending (3.0 m to 0.6 m), drifting, yawing path over a textured floor; the
tracker locks on frame 0 of each pass (not timed) and then steps through the
sequence. Also reported: the steps that re-detected features, and the step
including a per-frame depth Z over the carried region mask
(``region_mask`` + ``region_depth`` with stride 2). Usage:

    .venv/bin/python scripts/bench_execution.py [--frames 30] [--passes 20] [--cpu N]
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402


def pin_to_one_cpu(cpu):
    """Pin this process to one CPU (the first allowed one unless ``cpu`` is given); returns it."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if cpu is None else cpu
    os.sched_setaffinity(0, {cpu})
    return cpu


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40, help="frames per pass (rendered once)")
    ap.add_argument("--passes", type=int, default=20, help="passes over the sequence")
    ap.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the first allowed)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cpu = pin_to_one_cpu(args.cpu)
    import cv2
    import numpy as np

    cv2.setNumThreads(1)
    from evland3d.config import IbvsConfig
    from evland3d.execution.ibvs import VisualServo
    from evland3d.execution.region_image import project_region, region_depth
    from evland3d.execution.tracker import RegionTracker
    from evland3d.sim.depth_camera import D435_848, DepthCamera, NoiseModel, look_down_pose
    from evland3d.sim.scenes import flat_floor_with_boxes

    intr = D435_848
    scene = flat_floor_with_boxes(seed=args.seed, keep_clear=(-2.0, -2.0, 2.0, 2.0))
    cam = DepthCamera(intr, NoiseModel())
    rng = np.random.default_rng(args.seed)
    center = np.array([0.3, -0.2, 0.0])
    res_m, side_m = 0.10, 1.6
    n = int(round(side_m / res_m))
    g = (np.arange(n) + 0.5) * res_m - 0.5 * side_m
    cells = np.array([[center[0] + a, center[1] + b, 0.0] for a in g for b in g])
    frames = []
    t0 = time.perf_counter()
    for k in range(args.frames):
        T = look_down_pose(0.3 - 0.01 * k, -0.2 + 0.006 * k, 3.0 - 2.4 * k / args.frames, yaw_rad=0.005 * k)
        f = cam.render(scene, T, rng)
        frames.append((cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY), f.depth_m, f.T_world_cam_true))
    render_s = time.perf_counter() - t0

    servo = VisualServo.from_config(IbvsConfig(), intr)
    tracker = RegionTracker()
    core, with_z, redetect, lock_small, lock_large = [], [], [], [], []
    n_lost = 0
    mask_first = project_region(cells, frames[0][2], intr)
    mask_last = project_region(cells, frames[-1][2], intr)
    for rep in range(args.passes + 1):  # pass 0 is warm-up
        # lock-on (ORB detection) cost: on the last frame's large region (an upper bound on a
        # re-detection), then on frame 0, where tracking starts
        t = time.perf_counter()
        tracker.lock_on(frames[-1][0], mask_last)
        lock_large.append(time.perf_counter() - t)
        gray0, depth0, T0 = frames[0]
        t = time.perf_counter()
        lock = tracker.lock_on(gray0, mask_first, depth0)
        lock_small.append(time.perf_counter() - t)
        if not lock.ok:
            raise SystemExit(f"lock failed: {lock.reason}")
        Z = lock.depth_m
        for gray, depth, _T in frames[1:]:
            t = time.perf_counter()
            tr = tracker.update(gray)
            cmd = servo.step(tr.centroid, Z, Z)  # downward camera at the body origin: height = depth
            t_core = time.perf_counter()
            z_now = region_depth(depth, tracker.region_mask(), stride=2)
            t_z = time.perf_counter()
            if z_now is not None:
                Z = z_now
            if rep == 0:
                continue
            core.append(t_core - t)
            with_z.append(t_z - t)
            if tr.redetected:
                redetect.append(t_core - t)
            n_lost += tr.lost
            assert np.all(np.isfinite(cmd.v_body_frd))
    ms = lambda a, q: 1e3 * float(np.percentile(a, q))  # noqa: E731
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, pinned to CPU {cpu}, "
        f"cv2 {cv2.__version__} threads {cv2.getNumThreads()}"
    )
    print(
        f"{args.frames} frames {intr.width}x{intr.height} rendered in {render_s:.1f} s; "
        f"{len(core)} timed steps, {lock.n_features} features at lock, {n_lost} lost"
    )
    print(
        f"execution step (update + IBVS + saturation): median {ms(core, 50):.2f} ms, p95 {ms(core, 95):.2f} ms"
        f"  (target <= 5 ms)"
    )
    print(f"  + per-frame Z (region mask + median depth): median {ms(with_z, 50):.2f} ms, p95 {ms(with_z, 95):.2f} ms")
    if redetect:
        print(
            f"  steps that re-detected ({len(redetect)}): median {ms(redetect, 50):.2f} ms, "
            f"max {1e3 * max(redetect):.2f} ms"
        )
    else:
        print("  no step re-detected")
    print(
        f"lock_on (ORB detection, grid buckets): region of {int(mask_first.sum())} px: median "
        f"{ms(lock_small[1:], 50):.2f} ms; region of {int(mask_last.sum())} px: "
        f"median {ms(lock_large[1:], 50):.2f} ms"
    )


if __name__ == "__main__":
    main()
