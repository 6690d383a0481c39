#!/usr/bin/env python3
"""Fly every built-in scene over several seeds and print the landing statistics (issue 5 targets).

    .venv/bin/python scripts/evaluate_landings.py [--seeds 10] [--scenes warehouse,rubble,...]
        [--small-camera] [--jobs 2] [--out runs/evaluation]

--small-camera uses a 424x240 camera (fx = fy = 212) at full pixel use: the same
ground sampling as the default 848x480 at pixel_stride 2, four times fewer rays.
Prints one row per scene and a JSON summary (runs/evaluation/summary.json).
"""

import argparse
import csv
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from evland3d.evaluation.suite import SMALL_CAMERA as SMALL  # the 424x240 camera

SCENES = ["warehouse", "rubble", "ramp", "crates", "open_clutter"]


def fly(scene, seed, out, small, overrides=()):
    run = out / f"{scene}_{seed}"
    cmd = [sys.executable, "-m", "evland3d", "simulate", scene, "--seed", str(seed), "--out", str(run)]
    for s in (SMALL if small else []) + list(overrides):
        cmd += ["--set", s]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        return {"scene": scene, "seed": seed, "outcome": "error", "reason": p.stderr.strip().splitlines()[-1:]}
    d = json.loads((run / "landing.json").read_text())
    with open(run / "trajectory.csv") as f:
        errs = [float(r["image_error_norm"]) for r in csv.DictReader(f) if r["image_error_norm"]]
    d["image_error_first_last"] = [errs[0], errs[-1]] if errs else None
    return d


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--small-camera", action="store_true")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="runs/evaluation")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra config override for every flight (repeatable)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(sc, seed) for sc in args.scenes.split(",") for seed in range(args.seeds)]
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda j: fly(j[0], j[1], out, args.small_camera, args.overrides), jobs))
    print(
        f"{'scene':14s} {'landed':>7s} {'crashed':>8s} {'no_site':>8s} {'other':>6s} {'min clear':>10s} "
        f"{'med err':>8s} {'max lat':>8s} {'max desc':>9s} {'img err first->last (median)':>30s} {'RTF':>5s} "
        f"{'landing RTF':>11s}"
    )
    summary = {}
    for sc in args.scenes.split(","):
        rs = [r for r in results if r.get("scene") == sc or (r.get("outcome") == "error" and r["scene"] == sc)]
        landed = [r for r in rs if r["outcome"] == "landed"]
        row = {
            "runs": len(rs),
            "landed": len(landed),
            "crashed": sum(r["outcome"] == "crashed" for r in rs),
            "no_site": sum(r["outcome"] == "no_site" for r in rs),
            "other": sum(r["outcome"] not in ("landed", "crashed", "no_site") for r in rs),
            "min_site_clearance_m": min((r["site_true_clearance_m"] for r in landed), default=None),
            "median_touchdown_error_m": statistics.median([r["touchdown_error_m"] for r in landed]) if landed else None,
            "max_lateral_mps": max((r["max_lateral_speed_mps"] for r in landed), default=None),
            "max_descent_mps": max((r["max_descent_speed_mps"] for r in landed), default=None),
            "image_error": [
                statistics.median([r["image_error_first_last"][i] for r in landed if r["image_error_first_last"]])
                for i in (0, 1)
            ]
            if landed
            else None,
            "median_rtf": statistics.median([r["real_time_factor"] for r in rs if "real_time_factor" in r])
            if rs
            else None,
            "median_landing_rtf": statistics.median(lr)
            if (lr := [r["landing_real_time_factor"] for r in rs if r.get("landing_real_time_factor")])
            else None,
        }
        summary[sc] = row
        f = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
        ie = "-" if not row["image_error"] else f"{row['image_error'][0]:.3f} -> {row['image_error'][1]:.3f}"
        print(
            f"{sc:14s} {row['landed']:7d} {row['crashed']:8d} {row['no_site']:8d} {row['other']:6d} "
            f"{f(row['min_site_clearance_m']):>10s} {f(row['median_touchdown_error_m']):>8s} "
            f"{f(row['max_lateral_mps']):>8s} {f(row['max_descent_mps']):>9s} {ie:>30s} {f(row['median_rtf'], 2):>5s} "
            f"{f(row['median_landing_rtf'], 2):>11s}"
        )
    (out / "summary.json").write_text(json.dumps({"results": results, "summary": summary}, indent=1, default=str))


if __name__ == "__main__":
    main()
