"""Seventh hostile-user pass: the onboard loop's end in a dry run, and a near-frozen stream.

- 3: an offline dry run whose frames run out (a recording's end, ``--max-frames``) while the companion
  commands takes the real run's failsafe (``onboard._end_of_frames`` -> ``CompanionStep.failsafe`` ->
  ``link.final_hold``): the dry link logs the hold, the log has ``source_ended`` / ``max_frames`` with
  ``hold_sent: true``. Was: nothing, the last record a moving setpoint (a rehearsal that ended otherwise
  than the flight would).
- 8: a frozen stream with a frame counter or an overlay (the last fresh image's in most of its blocks, bit
  for bit) is not fresh (``io.freshness.nearly_same_blocks``), for every command. Was: fused as new evidence
  (one real image committed a site at frame 2).
"""

import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.execution.mavlink_link import MavlinkLink
from evland3d.io.freshness import BLOCK_PX, NEAR_SAME_BLOCK_FRACTION, FrameFreshness, block_digests, nearly_same_blocks
from evland3d.io.registry import open_source
from evland3d.onboard import run_onboard
from evland3d.types import Frame

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
REAL = ROOT / "tests" / "data" / "real"


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _copy(tmp_path: Path, name: str = "rec") -> Path:
    rec = tmp_path / name
    shutil.copytree(SAMPLE, rec)
    (rec / ".evland3d.lock").unlink(missing_ok=True)
    return rec


# --- finding 3: the end of an offline dry run ------------------------------------------------------------


@pytest.mark.parametrize(("max_frames", "event"), [(None, "source_ended"), (5, "max_frames")])
def test_an_offline_dry_run_whose_frames_run_out_logs_the_real_runs_hold(tmp_path, caplog, max_frames, event):
    cfg = load_config(None)
    link = MavlinkLink.for_config(cfg, None, dry_run=True)  # as `onboard --dry-run` makes it
    log = tmp_path / "ob.jsonl"
    reader = open_source(str(_copy(tmp_path)), rate_hz=cfg.rate_hz, load_color=True, io_cfg=cfg.io)
    summary = run_onboard(cfg, reader, link, log, max_frames=max_frames)
    recs = _records(log)
    assert summary["state"] == "ALIGN" and summary["dry_run"] is True  # commanding when the frames ran out
    end = recs[-2]
    assert end["event"] == event and end["hold_sent"] is True and end["state"] == "ALIGN", end
    assert recs[-1] == summary and summary["ended_by"] == end["error"]
    # the dry link "sent" the hold, the companion's last act (ArduPilot: zero velocity in GUIDED)
    last = link.sent[-1]
    assert last.name == "SET_POSITION_TARGET_LOCAL_NED" and (
        last.fields["vx"],
        last.fields["vy"],
        last.fields["vz"],
    ) == (0, 0, 0)
    assert any("while commanding: holding and stopping" in r.getMessage() for r in caplog.records)


def test_onboard_dry_run_cli_ends_a_recording_with_source_ended_and_the_hold(tmp_path, capsys):
    log = tmp_path / "ob.jsonl"
    assert main(["onboard", "--source", str(_copy(tmp_path)), "--dry-run", "--log", str(log)]) == 0
    recs = _records(log)
    assert [r.get("event") for r in recs[-2:]] == ["source_ended", "summary"]
    assert recs[-2]["hold_sent"] is True and recs[-1]["ended_by"] == "the source ended"
    assert "final state ALIGN" in capsys.readouterr().out


# --- finding 8: a near-frozen stream ---------------------------------------------------------------------


def _f(i: int, t: float, depth: np.ndarray) -> Frame:
    return Frame(index=i, timestamp=t, source="s", depth_m=depth)


def test_an_image_all_but_one_pixel_the_last_fresh_one_is_a_frozen_stream():
    rng = np.random.default_rng(0)
    a = rng.uniform(1.0, 3.0, (48, 64)).astype(np.float32)  # 12 blocks of 16 x 16 pixels
    fr = FrameFreshness()
    assert fr.check(_f(0, 1.0, a)) is None
    b = a.copy()
    b[0, 0] = 0.0002  # a frame counter in the corner
    why = fr.check(_f(1, 2.0, b))
    assert why == (
        "frame 1: depth image identical to the last fresh frame's, frame 0, in all but 1 of its "
        "12 valid blocks of 16x16 pixels (frozen stream: a frame counter or an overlay?)"
    )
    b[:16, :] = rng.uniform(0.5, 0.6, (16, 64))  # an overlay over 4 of 12 blocks: still a repeat
    assert "in all but 4 of its 12" in fr.check(_f(2, 3.0, b))
    b[16:32, :32] = rng.uniform(0.5, 0.6, (16, 32))  # 6 of 12 (half the image rewritten): still a repeat
    assert "in all but 6 of its 12" in fr.check(_f(3, 4.0, b))
    b[16:32, 32:48] = rng.uniform(0.5, 0.6, (16, 16))  # 7 of 12: new evidence
    assert fr.check(_f(4, 5.0, b)) is None
    c = b.copy()
    c[40, 5] = np.nan  # a dropout against the last fresh frame (now frame 4): 1 of its blocks
    assert "frame 4, in all but 1 of its 12" in fr.check(_f(5, 6.0, c))


def test_a_stuck_double_buffer_under_a_frame_counter_is_a_repeated_image():
    rng = np.random.default_rng(1)
    a, b = (rng.uniform(1.0, 3.0, (48, 64)).astype(np.float32) for _ in range(2))
    fr = FrameFreshness()
    for k, img in enumerate((a, b)):
        img = img.copy()
        img[0, 0] = 0.0001 * (k + 1)
        assert fr.check(_f(k, 1.0 + k, img)) is None
    c = a.copy()
    c[0, 0] = 0.0003  # A again, counter 3
    assert fr.check(_f(2, 3.0, c)) == (
        "frame 2: depth image identical to frame 0's, an earlier fresh frame, in all but 1 of its 12 valid "
        "blocks of 16x16 pixels (a repeated image under a frame counter or an overlay: a stuck buffer or a "
        "replayed frame)"
    )


def test_a_small_image_is_stale_only_when_repeated_bit_for_bit():
    a = np.ones((4, 5), np.float32)
    fr = FrameFreshness()
    assert fr.check(_f(0, 1.0, a)) is None
    b = a.copy()
    b[0, 0] = 2.0  # 1 of 20 valid pixels: too small an image for blocks, a real change
    assert fr.check(_f(1, 2.0, b)) is None
    assert "identical to the last fresh frame's" in fr.check(_f(2, 3.0, b.copy()))
    big = np.ones((48, 64), np.float32)
    assert block_digests(big) is not None and block_digests(big.astype(np.complex128)) is None  # 16-byte pixels
    assert nearly_same_blocks(block_digests(big), block_digests(big[:, :32])) is None  # other shape: not compared


def _near_frozen(tmp_path: Path) -> Path:
    """The sample recording with every depth PNG frame 0's, but pixel (0, 0) = k + 1 (a frame counter)."""
    rec = _copy(tmp_path, "nearfz")
    lines = [ln.split() for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    first = iio.imread(rec / lines[0][1])
    for k, (_, name) in enumerate(lines):
        img = first.copy()
        img[0, 0] = k + 1
        iio.imwrite(rec / name, img)
    return rec


def test_process_skips_a_near_frozen_recording(tmp_path, capsys):
    rec = _near_frozen(tmp_path)
    assert main(["process", str(rec), "--out", str(tmp_path / "o1"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o1" / "decision.json").read_text())
    assert d["status"] == "no_site" and d["frames_processed"] == 1 and d["frames_skipped"] == 9
    frames = [json.loads(ln) for ln in (tmp_path / "o1" / "frames.jsonl").read_text().splitlines()]
    assert all("frozen stream" in f["error"] and "in all but 1 of its" in f["error"] for f in frames[1:])


def test_onboard_skips_a_near_frozen_recording(tmp_path, capsys):
    rec = _near_frozen(tmp_path)
    log = tmp_path / "ob.jsonl"
    assert main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)]) == 0
    recs = _records(log)
    skipped = [r for r in recs if r.get("event") == "frame_skipped"]
    assert len(skipped) == 9 and all("frozen stream" in r["error"] for r in skipped)
    assert recs[-1]["frames"] == 1 and recs[-1]["skipped"] == 9 and recs[-1]["state"] == "SEARCH"
    assert "1 frame, 9 bad frames skipped" in capsys.readouterr().out


@pytest.mark.parametrize(
    "source",
    [
        SAMPLE,
        REAL / "librealsense" / "single_depth_color_640x480.bag",
        REAL / "pcl_grabber_sequence" / "grabber_sequence_repacked_rs.bag",
    ],
    ids=["sample", "d435_bag", "grabber_bag"],
)
def test_real_recordings_read_every_frame_as_fresh(source):
    reader = open_source(str(source))
    try:
        frames = list(reader.frames(None))
    finally:
        reader.close()
    assert len(frames) >= 2 and all(isinstance(f, Frame) for f in frames)
    fr = FrameFreshness()
    assert [fr.check(f) for f in frames] == [None] * len(frames)
    # far from the bound: consecutive real frames share at most 1 of about 1,100 blocks bit for bit (0.09 %)
    for a, b in zip(frames, frames[1:]):
        same = nearly_same_blocks(block_digests(b.depth_m), block_digests(a.depth_m), fraction=0.0)
        assert same is not None and (same[1] - same[0]) <= 1 and same[1] > 1000, same
        assert (same[1] - same[0]) / same[1] < 0.001 < NEAR_SAME_BLOCK_FRACTION and BLOCK_PX == 16
