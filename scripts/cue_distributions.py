#!/usr/bin/env python3
"""How the frame-wise cues read on ground the mesh's truth calls clear, and near real steps.

The likelihood scales (``likelihood.*_scale_m``, ``slope_scale_deg``) put each
cue's curve midpoint somewhere; this script shows where the cues of clear ground
and of hazards actually fall, so the choice can be checked rather than trusted.

For every observed cell of every frame of the evaluation's scripted search
(the suite's 424x240 camera and noise, every third frame) it takes the cell's
cues and classes the cell by the ground truth (2 cm height map, ray cast from
the mesh) over the 0.5 m square that the cues reach (the cell and its 0.2 m
obstacle radius):

* ``clear``: truth height range < 1 cm there (flat, step-free floor);
* ``3-5 cm``: range 3-5 cm (below the truth's 5 cm step tolerance);
* ``5-8 cm``: range 5-8 cm (a step the truth calls a hazard, but a small one:
  the hardest case; larger steps read far above any scale).

Prints percentiles of each cue per class. Usage::

    .venv/bin/python scripts/cue_distributions.py [--seeds 2] [--frames 60] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy import ndimage

from evland3d.config import load_config
from evland3d.evaluation.suite import SMALL_CAMERA, search_poses
from evland3d.pipeline import SitePipeline
from evland3d.sim.depth_camera import DepthCamera
from evland3d.sim.ground_truth import scene_ground_truth
from evland3d.sim.runner import camera_intrinsics, noise_model
from evland3d.sim.scenes import build_scene
from evland3d.types import Frame

SCENES = ("warehouse", "rubble", "crates", "open_clutter", "rough_field")
CLASSES = (("clear", 0.0, 0.01), ("3-5 cm", 0.03, 0.05), ("5-8 cm", 0.05, 0.08))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60, help="search frames per run (every third is used)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    cfg = load_config(None, SMALL_CAMERA + args.set)
    intr = camera_intrinsics(cfg)
    camera = DepthCamera(intr, noise_model(cfg))
    c = cfg.cues
    reach = int(round((2 * c.obstacle_radius_m + cfg.grid.resolution_m) / 0.02)) | 1  # odd, in 2 cm cells
    values = {name: {"flatness (cm)": [], "slope (deg)": [], "obstacle (cm)": []} for name, _, _ in CLASSES}
    for scene_name in SCENES:
        for seed in range(args.seeds):
            scene = build_scene(scene_name, seed=seed)
            heights, _ = scene_ground_truth(scene)
            z = np.where(np.isfinite(heights.z), heights.z, -10.0)  # no surface: a deep hole
            truth_range = ndimage.maximum_filter(z, reach) - ndimage.minimum_filter(z, reach)
            ground = heights.at(0.0, 0.0)
            poses = search_poses(cfg, ground if math.isfinite(ground) else 0.0, args.frames)
            rng = np.random.default_rng([seed, 0xC0E])
            pipe = SitePipeline(cfg)
            grid = pipe.grid
            for k, T in enumerate(poses[::3]):
                depth = camera.render(scene, T, rng, with_color=False).depth_m
                res = pipe.step(
                    Frame(index=k, timestamp=0.3 * k, source=scene_name, depth_m=depth, intrinsics=intr, T_world_cam=T)
                )
                cues = res.cues  # this frame's cue maps, on the grid window res.window
                ys, xs = np.nonzero(cues.valid)
                wy, wx = res.window
                x = grid.origin_xy[0] + (xs + wx.start + 0.5) * grid.resolution_m
                y = grid.origin_xy[1] + (ys + wy.start + 0.5) * grid.resolution_m
                iy, ix, inside = heights.index(x, y)
                rng_m = truth_range[iy, ix]
                for name, lo, hi in CLASSES:
                    sel = inside & (rng_m >= lo) & (rng_m < hi)
                    v = values[name]
                    v["flatness (cm)"].append(100 * cues.flatness_m[ys[sel], xs[sel]])
                    v["slope (deg)"].append(cues.slope_deg[ys[sel], xs[sel]])
                    v["obstacle (cm)"].append(100 * cues.obstacle_m[ys[sel], xs[sel]])
    lk = cfg.likelihood
    print(f"scenes {', '.join(SCENES)} x seeds 0-{args.seeds - 1}, every third of {args.frames} search frames")
    print(
        f"curve midpoints: flatness {100 * lk.flatness_scale_m:g} cm, slope {lk.slope_scale_deg:g} deg, "
        f"obstacle {100 * lk.obstacle_scale_m:g} cm"
    )
    print(f"{'truth class':10s} {'cue':14s} {'cells':>8s}   p10    p50    p90    p99")
    for name, _, _ in CLASSES:
        for cue, parts in values[name].items():
            v = np.concatenate(parts)
            p = np.percentile(v, [10, 50, 90, 99]) if len(v) else [math.nan] * 4
            print(f"{name:10s} {cue:14s} {len(v):8d} " + " ".join(f"{q:6.2f}" for q in p))


if __name__ == "__main__":
    main()
