"""Synthetic recordings for the pipeline tests: ray-cast, noisy, seeded."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from evland3d.cli import main
from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel
from evland3d.sim.recording import hover_poses, record_sequence

#: a 212 x 120 px simulated camera (fx 106 px, the D435 at a quarter of 848 x 480): fast closed-loop flights
CAMERA_212X120 = [
    "sim.camera.width=212",
    "sim.camera.height=120",
    "sim.camera.fx=106.0",
    "sim.camera.fy=106.0",
    "sim.camera.cx=106.0",
    "sim.camera.cy=60.0",
]


ROOT = Path(__file__).resolve().parent.parent
#: the TUM RGB-D recording the README runs on (10 frames over a floor with boxes)
SAMPLE_TUM = ROOT / "sample_clouds" / "floor_boxes_tum"


def sample_copy(tmp_path: Path) -> Path:
    """A copy of ``SAMPLE_TUM`` at ``tmp_path / "rec"`` to alter, without the lock a reader leaves."""
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE_TUM, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    return rec


def one_error_line(capsys) -> str:
    """The one ``evland3d: error:`` line a refused command wrote on stderr (asserted to be the only line)."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: "), err
    return err[0]


def step_each(pipeline, frames) -> list[str]:
    """Each frame through ``pipeline.step``: "ok", or the message of the FrameError that refused it."""
    from evland3d.errors import FrameError

    out = []
    for f in frames:
        try:
            pipeline.step(f)
            out.append("ok")
        except FrameError as exc:
            out.append(str(exc))
    return out


def record(scene, out: Path, height_m=4.0, n=10, seed=0, fmt="tum", depth_hook=None, x=0.0, y=0.0):
    """A hovering downward camera (slow drift, attitude jitter not in the pose) over ``scene``."""
    cam = DepthCamera(D435_640, NoiseModel())
    poses = hover_poses(x, y, height_m, n, drift_m=0.05, seed=seed)
    return record_sequence(scene, cam, poses, out, seed=seed, fmt=fmt, depth_hook=depth_hook)


def record_simulated_flight(root: Path, duration_s: float, camera_overrides=()) -> Path:
    """``evland3d simulate open_clutter --seed 3`` for ``duration_s`` with ``--record``: the flight (commit at
    0.2 s, then alignment and descent) as a TUM folder ``root / "rec"``, for replays through ``onboard``."""
    argv = ["simulate", "open_clutter", "--seed", "3", "--out", str(root / "sim"), "--record", str(root / "rec")]
    for s in (f"sim.duration_limit_s={duration_s}", *camera_overrides):
        argv += ["--set", s]
    assert main(argv) == 0
    return root / "rec"


def process(rec: Path, out: Path, *overrides: str) -> tuple[dict, list[dict]]:
    """Run ``evland3d process`` in-process; returns (decision.json, frames.jsonl lines)."""
    argv = ["process", str(rec), "--out", str(out), "--no-progress"]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 0
    decision = json.loads((out / "decision.json").read_text())
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    return decision, frames


def flat_patch_hook(rect, z, frames, intr=D435_640):
    """Depth hook: inside ``rect`` (world xy) the depth reads as the plane z = ``z`` in ``frames``.

    Models a specular / reflective patch that returns a perfectly flat surface.
    """
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = np.stack(((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)), axis=-1)

    def hook(i, depth, T_world_cam):
        if i not in frames:
            return depth
        d_world = rays @ T_world_cam[:3, :3].T
        o = T_world_cam[:3, 3]
        t = (z - o[2]) / d_world[..., 2]  # optical-axis depth of the plane, since rays have z = 1
        p = o + d_world * t[..., None]
        inside = (p[..., 0] > rect[0]) & (p[..., 0] < rect[2]) & (p[..., 1] > rect[1]) & (p[..., 1] < rect[3])
        out = depth.copy()
        out[inside] = t[inside].astype(depth.dtype)
        return out

    return hook


def committed_controller():
    """A landing controller with a site (a 0.8 m disk) committed under a camera 4 m over a textured floor, looking
    straight down, and ``step(now_s, colour_age_s, colour=...) -> StepInfo`` at that pose."""
    from evland3d.config import load_config
    from evland3d.execution.controller import LandingController
    from evland3d.sim.sitl import camera_mount
    from evland3d.types import CameraIntrinsics, Candidate

    K = CameraIntrinsics(320, 240, 160.0, 160.0, 160.0, 120.0)
    controller = LandingController(load_config(None), K, camera_mount())
    g = np.linspace(-0.8, 0.8, 17)
    cells = np.array([(x, y, 0.0) for x in g for y in g if x * x + y * y <= 0.64])
    controller.commit(Candidate(1, np.zeros(3), 0.8, 0.95, 2.0, True, 0.0, 0.0, 0.0), cells)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T_world_cam[2, 3] = 4.0
    rgb = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    depth = np.full((240, 320), 4.0, np.float32)

    def step(now_s: float, colour_age_s: float, colour=rgb):
        return controller.step(now_s, 0.0, colour, depth, T_world_cam, True, True, 0.95, colour_age_s=colour_age_s)[1]

    return controller, step
