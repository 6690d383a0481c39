#!/usr/bin/env python3
"""Search-phase benchmarks, one thread: per-stage latency, memory over a long flight, scaling.

    .venv/bin/python scripts/bench.py [--frames 200] [--long-frames 10000] [--sections 0,1,2,3,4] [--tiny]

Prints, with the machine, its load (``os.getloadavg``, as ``uptime``) at every
section, and the settings:
0. (only when asked: ``--sections 0``) search-phase latency at the D435's
   640x480 and 848x480 at the configured stride: median total, p95 and
   per-stage medians of ``SitePipeline.step`` on the same rendered frames, on
   the wall clock (so only meaningful on an idle machine); the figure the
   latency target (<= 11 ms at 848x480) is checked against;
1. per-stage latency at 848x480 and 1280x720, ``cloud.pixel_stride`` 1 and 2:
   median and p95 per stage of ``SitePipeline.step`` on rendered frames (a noisy
   ray-cast floor with boxes, camera 4 m up), the per-frame CPU time of the thread
   (not inflated by other processes on a loaded machine), and the ratio to the
   reference per-point stages (tests/reference_stages.py: the plain numpy
   formulation) run on the same frames, interleaved frame by frame;
2. resident memory (RSS) over a ``--long-frames`` flight: pre-rendered 640x480
   frames streamed through ``SitePipeline.step`` at the configured stride while the
   camera flies a straight line 5 cm per frame (the belief grid window keeps
   shifting); RSS at start / middle / end and its slope over the second half;
3. cost against image size: median total per frame at several resolutions
   (same field of view), a least-squares line through (pixels, ms), its
   per-megapixel cost and R^2;
4. cost against flight length: median per-frame total in the first and the last
   1,000 frames of the long flight.
Every per-stage and per-frame figure is the thread's CPU time.
``--tiny`` runs a few frames of each, only to check that the script works.
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402
from unittest import mock  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

SIZES = [(320, 180), (424, 240), (640, 360), (848, 480), (1280, 720)]
#: the sizes of the per-stage comparison (section 1)
STAGE_SIZES = [(848, 480), (1280, 720)]


def _frames(intr, n_distinct, height_m, seed):
    from evland3d.sim.depth_camera import DepthCamera, NoiseModel, look_down_pose
    from evland3d.sim.scenes import flat_floor_with_boxes

    scene = flat_floor_with_boxes(seed=seed)
    cam = DepthCamera(intr, NoiseModel())
    rng = np.random.default_rng(seed)
    poses = [look_down_pose(0.02 * k, 0.01 * k, height_m) for k in range(n_distinct)]
    return [cam.render(scene, T, rng).depth_m for T in poses], poses


def load_str() -> str:
    """The machine's load averages (1, 5, 15 min), as ``uptime`` prints them."""
    try:
        return "load average {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())
    except OSError:  # pragma: no cover
        return "load average unknown"


def stage_bench(intr, n_frames, height_m, seed, n_distinct=20):
    """Per-stage latency (ms, the pipeline's stage clock) of ``n_frames`` steps of one SitePipeline on
    ``n_distinct`` rendered views, cycled (the first 5 are warm-up). Returns ({stage: [ms]}, last result)."""
    from evland3d.config import load_config
    from evland3d.pipeline import SitePipeline
    from evland3d.types import Frame

    depths, poses = _frames(intr, n_distinct, height_m, seed)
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


def print_d435_latency(n_frames, height_m, seed, n_distinct):
    from evland3d.sim.depth_camera import D435_640, D435_848

    print(f"\n0. search-phase latency at the D435 sizes, {n_frames} frames each, wall-clock ms [{load_str()}]")
    for name, intr in (("640x480", D435_640), ("848x480", D435_848)):
        stages, last = stage_bench(intr, n_frames, height_m, seed, n_distinct)
        cols = "  ".join(f"{k} {np.median(v):6.2f}" for k, v in stages.items() if k != "total")
        tot = np.asarray(stages["total"])
        print(
            f"   {name}: median total {np.median(tot):6.2f} ms (p95 {np.percentile(tot, 95):6.2f}, "
            f"{last.n_points} points/frame) | per stage (median ms): {cols}"
        )


@contextlib.contextmanager
def cpu_stage_clock():
    """Time SitePipeline's stages in the thread's CPU time (its stage clock swapped for time.thread_time).

    On a loaded machine the wall clock mostly measures the other processes.
    """
    with mock.patch("evland3d.pipeline.time", types.SimpleNamespace(perf_counter=time.thread_time)):
        yield


def stages_against_reference(intr, stride, n_frames, height_m, seed, n_distinct):
    """Per-stage latency (ms) of SitePipeline.step and of the reference stages on the same frames.

    Both pipelines see every frame, in alternating order. The stage times are the
    thread's CPU time (the pipeline's stage clock is swapped for ``time.thread_time``),
    which other processes on a loaded machine do not inflate; "wall" is the wall-clock
    time of the whole step. Returns ({"new"|"reference": {stage: (n,) ms, "wall": (n,)
    ms}}, points per frame).
    """
    from reference_stages import ReferencePipeline

    from evland3d.config import load_config
    from evland3d.pipeline import SitePipeline
    from evland3d.types import Frame

    depths, poses = _frames(intr, n_distinct, height_m, seed)
    cfg = load_config()
    cfg.cloud.pixel_stride = stride
    pipes = {"new": SitePipeline(cfg), "reference": ReferencePipeline(cfg)}
    out = {name: {} for name in pipes}
    warm = min(3, n_frames - 1)
    for k in range(n_frames):
        j = k % len(depths)
        frame = Frame(
            index=k, timestamp=0.1 * k, source="bench", depth_m=depths[j], intrinsics=intr, T_world_cam=poses[j]
        )
        for name in ("new", "reference") if k % 2 == 0 else ("reference", "new"):
            t0 = time.perf_counter()
            with cpu_stage_clock():
                res = pipes[name].step(frame)
            wall_ms = 1000.0 * (time.perf_counter() - t0)
            if k >= warm:
                for stage, v in {**res.latency_ms, "wall": wall_ms}.items():
                    out[name].setdefault(stage, []).append(v)
    return {n: {k: np.asarray(v) for k, v in d.items()} for n, d in out.items()}, res.n_points


def print_stages_against_reference(sizes, strides, n_frames, height_m, seed, n_distinct):
    from evland3d.types import CameraIntrinsics

    print(
        f"\n1. per-stage latency, {n_frames} frames each, against the reference stages on the same frames "
        f"(thread CPU ms: median (p95); ratio = reference median / median; wall = wall-clock step)"
    )
    for w, h in sizes:
        f = 0.5 * w  # 90 deg horizontal field of view, as the D435 at 848x480
        intr = CameraIntrinsics(w, h, f, f, w / 2.0, h / 2.0)
        for stride in strides:
            res, n_pts = stages_against_reference(intr, stride, n_frames, height_m, seed, n_distinct)
            new, ref = res["new"], res["reference"]
            stages = [k for k in new if k not in ("total", "wall")]
            cols = "  ".join(
                f"{k} {np.median(new[k]):.2f} ({np.percentile(new[k], 95):.2f}, "
                f"x{np.median(ref[k]) / max(np.median(new[k]), 1e-6):.1f})"
                for k in stages
            )
            print(
                f"   {w}x{h} stride {stride}, {n_pts} points/frame [{load_str()}]\n"
                f"      total {np.median(new['total']):.2f} ms (p95 {np.percentile(new['total'], 95):.2f}), "
                f"wall {np.median(new['wall']):.2f} (p95 {np.percentile(new['wall'], 95):.2f}); "
                f"reference total {np.median(ref['total']):.2f} ms, wall {np.median(ref['wall']):.2f}: "
                f"x{np.median(ref['total']) / np.median(new['total']):.2f} (wall "
                f"x{np.median(ref['wall']) / np.median(new['wall']):.2f})\n"
                f"      per stage (median (p95, ratio)): {cols}"
            )


def long_flight(intr, n_frames, height_m, seed, step_m=0.05, sample_every=100, n_distinct=20):
    """Stream ``n_frames`` through one pipeline while the camera moves ``step_m`` per frame along +x.

    Returns (per-frame total ms (n,), RSS samples [(frame, bytes)]).
    """
    import psutil

    from evland3d.config import load_config
    from evland3d.pipeline import SitePipeline
    from evland3d.types import Frame

    depths, poses = _frames(intr, n_distinct, height_m, seed)
    pipe = SitePipeline(load_config())
    proc = psutil.Process()
    totals, rss = np.zeros(n_frames), []
    for k in range(n_frames):
        j = k % len(depths)
        T = poses[j].copy()
        T[0, 3] += step_m * k  # the same view, further along: a long periodic world
        res = pipe.step(
            Frame(index=k, timestamp=0.1 * k, source="bench", depth_m=depths[j], intrinsics=intr, T_world_cam=T)
        )
        totals[k] = res.latency_ms["total"]
        if k % sample_every == 0 or k == n_frames - 1:
            rss.append((k, proc.memory_info().rss))
    return totals, rss


def size_scaling(sizes, n_frames, height_m, seed, n_distinct=20):
    from evland3d.types import CameraIntrinsics

    out = []
    for w, h in sizes:
        f = 0.5 * w  # 90 deg horizontal field of view at every size
        intr = CameraIntrinsics(w, h, f, f, w / 2.0, h / 2.0)
        stages, last = stage_bench(intr, n_frames, height_m, seed, n_distinct)
        out.append((w, h, float(np.median(stages["total"])), last.n_points))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="frames per latency measurement")
    ap.add_argument("--long-frames", type=int, default=10000, help="frames of the memory / flight-length run")
    ap.add_argument("--height", type=float, default=4.0, help="camera height above the floor, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="a few frames of each (a smoke test)")
    ap.add_argument(
        "--sections",
        default="1,2,3,4",
        help="comma-separated sections to run (default 1,2,3,4; 0: the D435-size latency on the wall clock)",
    )
    args = ap.parse_args()
    sections = {int(x) for x in args.sections.split(",") if x.strip()}
    if args.tiny:
        args.frames, args.long_frames = 4, min(args.long_frames, 200)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = "pinned to one core"
    except (AttributeError, OSError):
        pinned = "not pinned"
    from evland3d.config import load_config
    from evland3d.sim.depth_camera import D435_640

    distinct = 2 if args.tiny else 20  # distinct rendered views, cycled
    print(
        f"evland3d search-phase benchmarks: 1 thread, {pinned}, {os.cpu_count()} CPUs, "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; "
        f"camera {args.height} m above a floor with boxes; {load_str()}"
    )

    if 0 in sections:
        print_d435_latency(args.frames, args.height, args.seed, distinct)
    if 1 in sections:
        print_stages_against_reference(
            STAGE_SIZES[:1] if args.tiny else STAGE_SIZES, (1, 2), args.frames, args.height, args.seed, distinct
        )
    if not sections & {2, 3, 4}:
        return

    n = args.long_frames
    print(
        f"\n2. resident memory over a {n}-frame flight at 640x480, stride {load_config().cloud.pixel_stride} "
        f"(5 cm per frame, {0.05 * n:.0f} m) [{load_str()}]"
    )
    t0 = time.perf_counter()
    with cpu_stage_clock():
        totals, rss = long_flight(D435_640, n, args.height, args.seed, n_distinct=distinct)
    wall = time.perf_counter() - t0
    mib = np.array([b for _, b in rss]) / 2**20
    ks = np.array([k for k, _ in rss])
    half = ks >= ks[-1] / 2
    slope = np.polyfit(ks[half], mib[half], 1)[0] * 1000 if half.sum() >= 2 else float("nan")
    mid = len(mib) // 2
    print(
        f"   RSS start {mib[1 if len(mib) > 2 else 0]:.1f} MiB (frame {ks[1 if len(ks) > 2 else 0]}), "
        f"middle {mib[mid]:.1f} MiB (frame {ks[mid]}), end {mib[-1]:.1f} MiB (frame {ks[-1]}); "
        f"slope over the second half {slope:+.3f} MiB per 1000 frames; {wall:.0f} s wall"
    )

    print(f"\n3. cost against image size (90 deg field of view, {args.frames} frames each, ms CPU) [{load_str()}]")
    sizes = SIZES[:2] if args.tiny else SIZES
    with cpu_stage_clock():
        res = size_scaling(sizes, args.frames, args.height, args.seed, distinct)
    px = np.array([w * h for w, h, _, _ in res], float)
    ms = np.array([m for _, _, m, _ in res])
    for w, h, m, pts in res:
        print(f"   {w}x{h}: {m:.2f} ms median total, {pts} points/frame, {1e3 * m / (w * h):.3f} us per pixel")
    a, b = np.polyfit(px, ms, 1)
    pred = a * px + b
    r2 = 1 - np.sum((ms - pred) ** 2) / max(np.sum((ms - ms.mean()) ** 2), 1e-12)
    print(f"   linear fit: {a * 1e6:.2f} ms per megapixel + {b:.2f} ms fixed, R^2 = {r2:.4f}")

    k = min(1000, n // 3)
    first, last = np.median(totals[5 : k + 5]), np.median(totals[-k:])
    print(
        f"\n4. cost against flight length: median per-frame total {first:.2f} ms in frames 5-{k + 4}, "
        f"{last:.2f} ms in the last {k} frames (ratio {last / first:.3f}) [{load_str()}]"
    )


if __name__ == "__main__":
    main()
