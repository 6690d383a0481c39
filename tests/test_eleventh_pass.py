"""The eleventh hostile pass (RELIABILITY.md "the eleventh pass"): its findings and the tenth pass's leftovers, each
pinned by the behaviour a user sees (the exit code, the one stderr line, the files left, the log line)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evland3d.cli import main

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def _committed_controller():
    """A controller with a site committed under a camera 4 m over a textured floor, and one step function
    (now_s, colour_age_s) -> StepInfo at that pose."""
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


def test_a_lock_waiting_for_a_colour_image_of_its_frame_is_not_logged_as_a_lost_track():
    """Tenth pass, left open: a committed site whose lock waits for a colour image of its own frame (a colour
    stream slower than the depth one) held with "track lost: holding" although nothing was ever tracked. The
    hold now says why there is no lock; a track that was had and lost still says "track lost"."""
    controller, step = _committed_controller()
    for i in range(5):  # a colour image 0.1 s older at every 0.1 s: the lock waits past lost_hold_s (0.3 s)
        step(0.1 * i, 0.1 * (i + 1))
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons, [t.reason for t in controller.supervisor.transitions]
    assert reasons[0].startswith("no lock on the site (the colour image is 0.40 s old: waiting for one of this frame)")
    assert not any("track lost" in r for r in reasons)


def test_a_committed_site_without_colour_images_holds_saying_so():
    controller, step = _committed_controller()
    for i in range(5):
        step(0.1 * i, 0.0, colour=None)
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons and reasons[0].startswith("no lock on the site (no colour image)"), reasons


def test_a_track_that_was_had_and_lost_still_holds_as_a_lost_track():
    controller, step = _committed_controller()
    step(0.0, 0.0)
    assert controller.tracker.locked
    blank = np.zeros((240, 320, 3), np.uint8)  # every feature gone
    for i in range(1, 8):
        step(0.1 * i, 0.0, colour=blank)
    reasons = [t.reason for t in controller.supervisor.transitions if t.to_state == "HOLD"]
    assert reasons and reasons[0].startswith("track lost"), [t.reason for t in controller.supervisor.transitions]


@pytest.mark.parametrize("folder_option", ["--out", "--record"])
def test_an_output_file_over_the_run_folders_lock_is_refused(tmp_path, capsys, folder_option):
    """h18 P6: `--live-record OUT/.evland3d.lock` into a new --out was accepted and replaced the folder's lock
    file (the run's guard against a second run into OUT). The lock is one of the folder's own files: refused
    like its result names, before anything is written."""
    folder = tmp_path / "o"
    if folder_option == "--out":
        argv = ["process", str(SAMPLE), "--out", str(folder), "--no-progress", "--max-frames", "1"]
    else:
        argv = ["simulate", "flat", "--out", str(tmp_path / "s"), "--record", str(folder)]
    assert main([*argv, "--live-record", str(folder / ".evland3d.lock")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(
        f"error: --live-record {folder}/.evland3d.lock: is the {folder_option} folder's .evland3d.lock, another "
        "output of this run; give another path"
    ), err
    assert len(err.splitlines()) == 1
    assert not folder.exists()
