"""One definition of a fresh frame (io/freshness.py), used by `process` as by the companion step."""

import json
import shutil
from pathlib import Path

import numpy as np

from evland3d.cli import main
from evland3d.io.freshness import FrameFreshness
from evland3d.types import Frame

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def _f(i, t, depth=None, points=None):
    return Frame(index=i, timestamp=t, source="s", depth_m=depth, points=points)


def test_duplicate_reordered_non_finite_and_frozen_frames_are_not_fresh():
    fr = FrameFreshness()
    a, b = np.ones((4, 5), np.float32), np.full((4, 5), 2.0, np.float32)
    assert fr.check(_f(0, 1.0, a)) is None
    assert "duplicate or out of order" in fr.check(_f(1, 1.0, b))
    assert "duplicate or out of order" in fr.check(_f(2, 0.5, b))
    for t in (float("nan"), float("inf")):
        assert "duplicate or out of order" in fr.check(_f(3, t, b))
    assert "frozen stream" in fr.check(_f(4, 2.0, a.copy()))
    assert fr.check(_f(5, 2.0, b)) is None  # the frozen one changed nothing
    pts = np.random.default_rng(0).normal(size=(50, 3))
    assert fr.check(_f(6, 3.0, points=pts)) is None
    assert "point cloud identical" in fr.check(_f(7, 4.0, points=pts.copy()))
    c = np.full((4, 5), 3.0, np.float32)  # (b again would repeat frame 5: not fresh, test_sixth_pass_frames)
    assert fr.check(_f(8, 5.0, c)) is None
    c[:] = 9.0  # a source reusing its buffer: the kept copy is not the caller's array
    assert fr.check(_f(9, 6.0, c)) is None


def _one_image_recording(tmp_path, n=10):
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    lines = [l for l in (rec / "depth.txt").read_text().splitlines() if l and not l.startswith("#")]
    t0, name = lines[0].split()
    (rec / "depth.txt").write_text("".join(f"{float(t0) + 0.1 * i:.3f} {name}\n" for i in range(n)))
    return rec


def test_process_does_not_count_a_repeated_image_as_new_evidence(tmp_path, capsys):
    rec = _one_image_recording(tmp_path)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert d["status"] == "no_site" and d["frames_processed"] == 1 and d["frames_skipped"] == 9
    frames = [json.loads(l) for l in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    assert all("frozen stream" in f["error"] for f in frames[1:])
    # the same recording with its 13 different images commits
    assert main(["process", str(SAMPLE), "--out", str(tmp_path / "ok"), "--no-progress"]) == 0
    assert json.loads((tmp_path / "ok" / "decision.json").read_text())["status"] == "selected"


def test_process_skips_a_duplicated_timestamp_at_any_rate(tmp_path, capsys):
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    lines = [l for l in (rec / "depth.txt").read_text().splitlines() if l and not l.startswith("#")]
    dup = lines[:3] + [f"{lines[2].split()[0]} {lines[5].split()[1]}"] + lines[3:]
    (rec / "depth.txt").write_text("\n".join(dup) + "\n")
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress", "--set", "rate_hz=0"]) == 0
    frames = [json.loads(l) for l in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    assert sum("duplicate or out of order" in f.get("error", "") for f in frames) == 1
