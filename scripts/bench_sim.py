#!/usr/bin/env python3
"""Simulator speed: real-time factor of one whole simulated flight and where its time goes.

    .venv/bin/python scripts/bench_sim.py [--scene warehouse] [--seed 0] [--renderer raster|raycast|both]
                                          [--reference]

Flies ``simulate_flight`` (search, commit, landing, colour rendered for the tracker
from the frame after the commit) at the configured 848x480 with the configured
``sim.camera.renderer`` (``both``: once with each), one thread pinned to one core,
and prints:
- the real-time factor: simulated seconds per wall second (the runner's own
  figure, and the landing phase's from landing.json), and per CPU second of the
  process (not inflated by other processes on a loaded machine);
- the CPU time per stage (``time.thread_time``): the depth geometry (ray casting,
  Open3D's ``cast_rays``, or rasterising, ``rasterise_depth``), hit points and
  texture planes and shades (the rest of ``DepthCamera.nearest_hits``), texture
  (``textured``: texture coordinates, lookup, shading),
  sensor noise, the rest of ``DepthCamera.render``, the companion
  (``SitePipeline.step`` and ``LandingController.step``), and everything else
  (vehicle, autopilot, MAVLink encoding, motion blur, logs);
- the machine's load (as ``uptime``).
``--reference`` flies the same flight again with the reference renderer
(tests/reference_render.py, the numpy formulation of ``raycast``: the same images)
for the ratio.
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import functools  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from unittest import mock  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from bench import load_str  # noqa: E402


class StageClock:
    """Thread CPU seconds spent inside wrapped callables, per stage (nested stages subtract)."""

    def __init__(self):
        self.cpu = {}
        self.calls = {}
        self._stack = []

    def wrap(self, stage, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            t0 = time.thread_time()
            self._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                inner = self._stack.pop()
                dt = time.thread_time() - t0
                self.cpu[stage] = self.cpu.get(stage, 0.0) + dt - inner
                self.calls[stage] = self.calls.get(stage, 0) + 1
                if self._stack:
                    self._stack[-1] += dt

        return timed


class _TimedScene:
    """A RaycastingScene whose cast_rays is timed."""

    def __init__(self, rcs, clock):
        self._rcs, self.cast_rays = rcs, clock.wrap("ray casting (Open3D)", rcs.cast_rays)


@contextlib.contextmanager
def instrumented(clock, reference):
    from evland3d.execution.controller import LandingController
    from evland3d.pipeline import SitePipeline
    from evland3d.sim import depth_camera as dc

    render = dc.DepthCamera.render
    texture_target = "evland3d.sim.depth_camera.textured"
    if reference:
        import reference_render

        render = reference_render.ReferenceDepthCamera.render
        texture_target = "reference_render.solid_texture"
        texture_fn = reference_render.solid_texture
    else:
        texture_fn = dc.textured
    rcs_of = dc.DepthCamera.raycasting_scene
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(dc.DepthCamera, "render", clock.wrap("render, other", render)))
        stack.enter_context(
            mock.patch.object(
                dc.DepthCamera, "nearest_hits", clock.wrap("hit points, planes, shades", dc.DepthCamera.nearest_hits)
            )
        )
        stack.enter_context(mock.patch.object(dc, "rasterise_depth", clock.wrap("rasterising", dc.rasterise_depth)))
        stack.enter_context(
            mock.patch.object(
                dc.DepthCamera, "raycasting_scene", lambda self, scene: _TimedScene(rcs_of(self, scene), clock)
            )
        )
        stack.enter_context(mock.patch(texture_target, clock.wrap("texture", texture_fn)))
        stack.enter_context(
            mock.patch.object(dc.DepthCamera, "_apply_noise", clock.wrap("noise", dc.DepthCamera._apply_noise))
        )
        stack.enter_context(mock.patch.object(SitePipeline, "step", clock.wrap("companion", SitePipeline.step)))
        stack.enter_context(
            mock.patch.object(LandingController, "step", clock.wrap("companion", LandingController.step))
        )
        yield


def fly(scene_name, seed, reference, renderer):
    import json

    from evland3d.config import load_config
    from evland3d.sim.runner import simulate_flight
    from evland3d.sim.scenes import build_scene

    cfg = load_config()
    if renderer is not None:
        cfg.sim.camera.renderer = renderer
    scene = build_scene(scene_name, seed=seed)
    start = np.array([0.0, 0.0, cfg.sim.search.altitude_m])
    clock = StageClock()
    with tempfile.TemporaryDirectory() as out, instrumented(clock, reference):
        c0 = time.process_time()
        r = simulate_flight(scene, cfg, start, seed, out)
        cpu_s = time.process_time() - c0
        landing_rtf = json.loads((Path(out) / "landing.json").read_text()).get("landing_real_time_factor")
    return r, cpu_s, landing_rtf, clock, cfg


def report(label, r, cpu_s, landing_rtf, clock, cfg):
    cam = cfg.sim.camera
    print(
        f"\n{label}: {r.outcome} ({r.reason}), {r.duration_s:.1f} s simulated, {r.frames} frames at "
        f"{cam.width}x{cam.height}, renderer {cam.renderer} [{load_str()}]"
    )
    print(
        f"   real-time factor: wall {r.real_time_factor:.2f} (landing phase {landing_rtf}), "
        f"CPU {r.duration_s / cpu_s:.2f} ({cpu_s:.1f} s CPU)"
    )
    staged = sum(clock.cpu.values())
    rows = [*clock.cpu.items(), ("other (vehicle, autopilot, link, blur, logs)", max(cpu_s - staged, 0.0))]
    for stage, s in sorted(rows, key=lambda kv: -kv[1]):
        n = clock.calls.get(stage)
        per = f", {1000.0 * s / n:.1f} ms per call ({n} calls)" if n else ""
        print(f"   {stage:46s} {s:7.2f} s CPU  {100.0 * s / cpu_s:5.1f} %{per}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="warehouse")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--renderer", choices=("raster", "raycast", "both"), help="sim.camera.renderer (default: the configured one)"
    )
    ap.add_argument("--reference", action="store_true", help="also fly with the numpy reference of raycast")
    args = ap.parse_args()
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        pinned = "pinned to one core"
    except (AttributeError, OSError):
        pinned = "not pinned"
    print(f"evland3d simulator speed: scene {args.scene}, seed {args.seed}, 1 thread, {pinned}; {load_str()}")
    renderers = ["raster", "raycast"] if args.renderer == "both" else [args.renderer]
    runs = [(f"compiled render ({r or 'configured'})", False, r) for r in renderers]
    runs += [("reference render (raycast)", True, "raycast")] if args.reference else []
    cpu = {}
    for label, ref, renderer in runs:
        r, cpu_s, landing_rtf, clock, cfg = fly(args.scene, args.seed, ref, renderer)
        report(label, r, cpu_s, landing_rtf, clock, cfg)
        cpu[label] = (cpu_s, sum(v for k, v in clock.cpu.items() if k not in ("companion",)))
    base = next(iter(cpu))
    for label in list(cpu)[1:]:
        (a, ra), (b, rb) = cpu[base], cpu[label]
        print(f"\nratio {label} / {base}: whole flight CPU x{b / a:.2f}, rendering CPU x{rb / ra:.2f}")


if __name__ == "__main__":
    main()
