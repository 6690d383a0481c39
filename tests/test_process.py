"""The run loop: rate thinning, --max-frames, the commit gate, interruption."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scenario_helpers import process

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.io.registry import open_source
from evland3d.process import run_process
from evland3d.sim import scenes
from evland3d.sim.depth_camera import D435_640, DepthCamera, NoiseModel
from evland3d.sim.recording import hover_poses, record_sequence


@pytest.fixture(scope="module")
def floor30(tmp_path_factory):
    """A 30 Hz recording of open floor with boxes, 15 frames."""
    cam = DepthCamera(D435_640, NoiseModel())
    out = tmp_path_factory.mktemp("rec30")
    return record_sequence(
        scenes.flat_floor_with_boxes(seed=5), cam, hover_poses(0, 0, 4.0, 15, seed=5), out, seed=5, rate_hz=30.0
    )


@pytest.mark.slow
def test_faster_recording_is_thinned_to_rate_hz_without_decoding(tmp_path, floor30):
    rec = Path(shutil.copytree(floor30, tmp_path / "rec"))
    for k, png in enumerate(sorted((rec / "depth").iterdir())):  # frames the 10 Hz loop must pass over
        if k % 3:
            png.write_bytes(b"undecodable")
    d, frames = process(rec, tmp_path / "o")
    assert len(frames) == 15
    used = [f["frame_index"] for f in frames if not f["skipped"] and not f.get("thinned")]
    assert used == [0, 3, 6, 9, 12]
    assert d["frames_processed"] == 5 and d["frames_thinned"] == 10 and d["frames_skipped"] == 0
    # the fusion ran at 10 Hz: the commit still needs three fused frames
    assert d["status"] == "selected" and d["frame_index"] == 6


@pytest.mark.slow
def test_every_frame_with_rate_zero_and_max_frames(tmp_path, floor30):
    d, frames = process(floor30, tmp_path / "o", "rate_hz=0")
    assert d["frames_processed"] == 15 and d["frame_index"] == 2
    assert (
        main(
            [
                "process",
                str(floor30),
                "--out",
                str(tmp_path / "m"),
                "--max-frames",
                "4",
                "--no-progress",
                "--set",
                "rate_hz=0",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "m" / "decision.json").read_text())["frames_processed"] == 4


@pytest.mark.slow
def test_no_commit_before_min_frames_even_when_the_posterior_says_so(tmp_path, floor30):
    """Frame 0's posterior already exceeds tau on open floor: the gate, not luck, stops it."""
    _, frames_fw = process(floor30, tmp_path / "fw", "rate_hz=0", "belief.temporal=false")
    assert frames_fw[0]["commit"] and frames_fw[0]["best"]["belief"] >= 0.75
    for k in (1, 2, 5):
        d, frames = process(floor30, tmp_path / f"g{k}", "rate_hz=0", f"belief.min_frames={k}")
        assert d["frame_index"] == k - 1
        assert not any(f["commit"] for f in frames[: k - 1])


def test_interrupt_keeps_what_was_computed(tmp_path, floor30):
    reader = open_source(str(floor30), rate_hz=0)
    real_read = reader.read

    def read(i):
        if i == 5:
            raise KeyboardInterrupt
        return real_read(i)

    reader.read = read
    d = run_process(reader, load_config(overrides=["rate_hz=0"]), tmp_path / "o", progress=False)
    assert d.extra["interrupted"] and d.frames_processed == 5 and d.status == "selected"
    saved = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert saved["frames_processed"] == 5 and saved["interrupted"] is True
    assert (tmp_path / "o" / "belief.npz").is_file()
    assert len((tmp_path / "o" / "frames.jsonl").read_text().splitlines()) == 5


def test_site_belief_and_region_cells_describe_the_committed_site(floor30):
    from evland3d.pipeline import SitePipeline

    pipe = SitePipeline(load_config(overrides=["rate_hz=0"]))
    reader = open_source(str(floor30), rate_hz=0)
    for i in range(4):
        result = pipe.step(reader.read(i))
    site = result.best
    assert result.commit
    assert pipe.site_belief(site.center_world, 0.55) == pytest.approx(site.belief, abs=1e-9)
    assert pipe.site_belief(site.center_world + [100.0, 0, 0], 0.55) == 0.5  # off the grid: prior
    cells = pipe.region_cells(result.labels, site.region_id)
    assert len(cells) * 0.01 == pytest.approx(site.area_m2, rel=0.05)
    assert np.percentile(np.abs(cells[:, 2]), 99) < 0.05  # on the floor (edge cells see flying pixels)
    d = np.hypot(cells[:, 0] - site.center_world[0], cells[:, 1] - site.center_world[1])
    assert d.min() < 0.08
