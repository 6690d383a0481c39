#!/usr/bin/env python3
"""Regenerate the sample recordings in sample_clouds/ (seeded, so the output is reproducible).

floor_boxes_tum/: 10 frames of a downward D435-like camera (640x480) hovering
4 m over a floor with scattered boxes, TUM RGB-D layout with groundtruth.txt,
accelerometer.txt and camera.json. Ray-cast with evland3d.sim and its depth
noise model.
"""

import shutil
from pathlib import Path

import cv2

from evland3d.sim import scenes
from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel
from evland3d.sim.recording import hover_poses, record_sequence

ROOT = Path(__file__).resolve().parent.parent / "sample_clouds"


def main():
    out = ROOT / "floor_boxes_tum"
    if out.exists():
        shutil.rmtree(out)
    scene = scenes.flat_floor_with_boxes(seed=7, n_boxes=12)
    cam = DepthCamera(D435_640, NoiseModel())
    record_sequence(scene, cam, hover_poses(0.0, 0.0, 4.0, 10, drift_m=0.1, seed=7), out, seed=7, write_accel=True)
    # colour as JPEG: a fifth of the PNG size, and ORB does not need lossless colour
    lines = []
    for line in (out / "rgb.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            lines.append(line)
            continue
        stamp, rel = line.split()
        png = out / rel
        jpg = png.with_suffix(".jpg")
        cv2.imwrite(str(jpg), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 85])
        png.unlink()
        lines.append(f"{stamp} {jpg.relative_to(out)}")
    (out / "rgb.txt").write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
