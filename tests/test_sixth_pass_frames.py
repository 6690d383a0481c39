"""Sixth pass (h9 findings 1, 2, 13, 14): one definition of a fresh frame and of thinning to rate_hz.

- 1: a repeated timestamp is the freshness rule's "duplicate or out of order" at every rate_hz (it was
  "frames come faster than rate_hz: thinned" at the default rate).
- 13: thinning keeps the rate it names: a source at or below rate_hz (jitter included) loses nothing, a faster
  one is kept at about rate_hz (a period measured from the last frame kept fused 12 Hz at 6 Hz).
- 2: onboard announces and counts its thinned frames as process does.
- 14: a repeat of any recent fresh image is not fresh (A, B, A, B passed belief.min_frames on two images).
"""

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from evland3d.cli import main
from evland3d.io.base import RateThinning, Thinned
from evland3d.io.freshness import HISTORY, FrameFreshness
from evland3d.types import Frame

SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def _kept(times, rate_hz=10.0):
    thin = RateThinning(1.0 / rate_hz if rate_hz > 0 else 0.0)
    return [i for i, t in enumerate(times) if not thin.thinned(t)]


# -- finding 13: the rate thinning keeps ----------------------------------------------------------------


@pytest.mark.parametrize("t0", [0.0, 1000.0, 1.7e9])  # a recording's, the simulator's, an epoch clock
def test_a_source_at_or_below_rate_hz_loses_nothing_jitter_included(t0):
    rng = np.random.default_rng(1)
    n = 200
    assert len(_kept([t0 + k / 10 for k in range(n)])) == n  # 10 Hz exactly
    assert len(_kept([t0 + k / 7 for k in range(n)])) == n  # 7 Hz
    # 10 Hz, every other frame 1 ms early (the report's t/jit), and +-10 ms of random jitter
    assert len(_kept([t0 + k / 10 - 0.001 * (k % 2 == 0) for k in range(n)])) == n
    assert len(_kept([t0 + k / 10 + rng.uniform(-0.01, 0.01) for k in range(n)])) == n
    # rounded to microseconds, as depth.txt holds them
    assert len(_kept([round(t0 + k / 10, 6) for k in range(n)])) == n


@pytest.mark.parametrize("source_hz", [12.0, 14.0, 15.0, 18.0, 20.0, 25.0, 30.0, 60.0])
def test_a_faster_source_is_thinned_to_about_rate_hz_not_half_of_it(source_hz):
    times = [1000.0 + k / source_hz for k in range(int(20 * source_hz))]  # 20 s
    kept = _kept(times)
    rate = (len(kept) - 1) / (times[kept[-1]] - times[kept[0]])
    assert 9.5 <= rate <= 10.05, (source_hz, rate)  # a period from the last frame kept: 6 Hz from 12 Hz
    gaps = np.diff([times[i] for i in kept])
    assert gaps.min() >= 1 / source_hz - 1e-9  # never two frames closer than the source sends them


def test_thirty_hz_rounded_to_microseconds_keeps_every_third_frame():
    times = [round(1000.0 + k / 30, 6) for k in range(30)]
    assert _kept(times) == list(range(0, 30, 3))


def test_a_gap_in_the_source_gives_no_burst_of_frames_catching_up():
    times = [0.0, 0.1, 0.2] + [2.0 + k / 30 for k in range(30)]  # 1.8 s of nothing, then 30 Hz
    kept = _kept(times)
    after = np.diff([times[i] for i in kept if times[i] >= 2.0])
    assert after.min() > 0.09 and len(after) == 9


def test_a_repeated_or_backward_timestamp_is_never_thinned_it_is_the_freshness_rules():
    # finding 1: thinning sees only advancing time; what it passes on the freshness rule calls duplicate
    assert _kept([5.0] * 10) == list(range(10))
    assert _kept([5.0, 5.05, 4.0, float("nan"), 5.0, 5.1]) == [0, 2, 3, 4, 5]
    assert _kept([5.0, 5.01, 5.02], rate_hz=0) == [0, 1, 2]


def test_a_live_reader_thins_by_the_same_rule():
    from evland3d.ros2.frames import TopicReader

    reader = TopicReader(timeout_s=0.05, maxsize=64)
    times = [1000.0 + k / 12 for k in range(24)]
    for k, t in enumerate(times):
        reader.put(Frame(index=k, timestamp=t, source="ros2", depth_m=np.full((2, 2), float(k + 1), np.float32)))
    reader.end()
    items = list(reader.frames(None, 0.1))
    kept = [x.index for x in items if not isinstance(x, Thinned)]
    assert kept == _kept(times) and len(kept) == 20


def _retimed(tmp_path, name, stamp):
    """The sample recording with every timestamp t of its lists replaced by ``stamp(t)``."""
    rec = tmp_path / name
    shutil.copytree(SAMPLE, rec)
    for f in ("depth", "rgb", "groundtruth", "accelerometer"):
        p = rec / f"{f}.txt"
        out = []
        for line in p.read_text().splitlines():
            if line.startswith("#") or not line.strip():
                out.append(line)
                continue
            t, rest = line.split(maxsplit=1)
            out.append(f"{stamp(float(t)):.6f} {rest}")
        p.write_text("\n".join(out) + "\n")
    return rec


def _frames(out):
    return [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]


def test_process_of_a_12hz_recording_uses_about_10hz_and_a_jittered_10hz_one_everything(tmp_path, capsys):
    hz12 = _retimed(tmp_path, "hz12", lambda t: 1000 + (t - 1000) * 10 / 12)
    assert main(["process", str(hz12), "--out", str(tmp_path / "o12"), "--no-progress"]) == 0
    frames = _frames(tmp_path / "o12")
    assert [f["frame_index"] for f in frames if f.get("thinned")] == [2, 8]  # was 1, 3, 5, 7, 9 (6 Hz)
    first = 1000.0
    jit = _retimed(tmp_path, "jit", lambda t: t - 0.001 * (round((t - first) * 10) % 2 == 0))
    assert main(["process", str(jit), "--out", str(tmp_path / "oj"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "oj" / "decision.json").read_text())
    assert d["frames_thinned"] == 0 and not any(f.get("thinned") for f in _frames(tmp_path / "oj"))
    assert "thinned" not in capsys.readouterr().err


# -- finding 1: a repeated timestamp at the default rate ------------------------------------------------


@pytest.mark.parametrize("rate", [None, "0"])
def test_one_timestamp_for_every_frame_is_duplicate_at_any_rate_never_thinned(tmp_path, capsys, rate):
    rec = tmp_path / "same"
    shutil.copytree(SAMPLE, rec)
    for f in ("groundtruth", "accelerometer", "rgb"):
        (rec / f"{f}.txt").unlink()
    lines = [l for l in (rec / "depth.txt").read_text().splitlines() if l and not l.startswith("#")]
    (rec / "depth.txt").write_text("".join(f"1000.000000 {l.split()[1]}\n" for l in lines))
    args = ["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(args + (["--set", f"rate_hz={rate}"] if rate else [])) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert d["frames_thinned"] == 0 and d["frames_processed"] == 1 and d["frames_skipped"] == len(lines) - 1
    assert all("duplicate or out of order" in f["error"] for f in _frames(tmp_path / "o")[1:])
    io = capsys.readouterr()
    assert "faster than rate_hz" not in io.err + io.out and "thinned" not in io.out


# -- finding 2: onboard announces and counts what it thins ----------------------------------------------


def test_onboard_announces_its_thinned_frames_once_and_counts_them(tmp_path, capsys, caplog):
    hz30 = _retimed(tmp_path, "hz30", lambda t: 1000 + (t - 1000) / 3)
    log_path = tmp_path / "onb.jsonl"
    with caplog.at_level(logging.WARNING):
        assert main(["onboard", "--source", str(hz30), "--dry-run", "--log", str(log_path)]) == 0
    warned = [r.getMessage() for r in caplog.records if "faster than rate_hz" in r.getMessage()]
    assert len(warned) == 1 and str(hz30) in warned[0] and "frame 1," in warned[0]
    out = capsys.readouterr().out
    assert "onboard: 4 frames, 6 frames thinned to rate_hz," in out
    records = [json.loads(l) for l in log_path.read_text().splitlines()]
    thinned = [r for r in records if r.get("event") == "frames_thinned"]
    assert len(thinned) == 1 and thinned[0]["frame_index"] == 1 and thinned[0]["rate_hz"] == 10.0
    summary = records[-1]
    assert summary["event"] == "summary" and summary["frames"] == 4 and summary["thinned"] == 6


def test_max_frames_says_thinned_frames_count_among_them_for_every_command(capsys):
    for cmd in ("process", "onboard", "ros2"):
        main([cmd, "--help"])
        help_text = " ".join(capsys.readouterr().out.split())
        assert "--max-frames N read at most N frames of the source (frames thinned to rate_hz count among them)" in (
            help_text
        ), cmd


# -- finding 14: a repeat of an older fresh image --------------------------------------------------------


def _f(i, t, depth=None, points=None):
    return Frame(index=i, timestamp=t, source="s", depth_m=depth, points=points)


def test_an_alternating_double_buffer_is_two_fresh_frames_not_ten():
    fr = FrameFreshness()
    a, b = np.full((4, 5), 1.0, np.float32), np.full((4, 5), 2.0, np.float32)
    assert fr.check(_f(0, 0.0, a.copy())) is None
    assert fr.check(_f(1, 0.1, b.copy())) is None
    for k in range(2, 10):
        why = fr.check(_f(k, 0.1 * k, (a if k % 2 == 0 else b).copy()))
        assert why is not None and "identical to" in why
    why = fr.check(_f(2, 0.2, a.copy()))
    assert "frame 0's" in why and "repeated image" in why  # names the earlier frame
    why = fr.check(_f(3, 0.3, b.copy()))
    assert "frame 1" in why and "frozen stream" in why  # the last fresh one: the frozen-stream words
    pts = np.random.default_rng(0).normal(size=(50, 3))
    assert fr.check(_f(10, 1.0, points=pts)) is None
    assert fr.check(_f(11, 1.1, points=pts + 1)) is None
    assert "point cloud identical to frame 10's" in fr.check(_f(12, 1.2, points=pts.copy()))


def test_the_history_is_bounded_and_an_all_invalid_repeat_is_no_valid_depth():
    fr = FrameFreshness()
    first = np.full((3, 3), 0.5, np.float32)
    assert fr.check(_f(0, 0.0, first.copy())) is None
    for k in range(1, HISTORY + 1):  # HISTORY distinct images push the first out
        assert fr.check(_f(k, 0.1 * k, np.full((3, 3), 1.0 + k, np.float32))) is None
    assert fr.check(_f(HISTORY + 1, 100.0, first.copy())) is None
    empty = np.zeros((3, 3), np.float32)
    nothing = np.full((3, 3), np.nan, np.float32)
    fr = FrameFreshness()
    assert fr.check(_f(0, 0.0, empty.copy())) is None
    assert fr.check(_f(1, 0.1, np.ones((3, 3), np.float32))) is None
    why = fr.check(_f(2, 0.2, empty.copy()))
    assert "no valid depth" in why and "identical" not in why
    assert fr.check(_f(3, 0.3, nothing.copy())) is None
    assert fr.check(_f(4, 0.4, np.full((3, 3), 2.0, np.float32))) is None
    assert "no valid depth" in fr.check(_f(5, 0.5, nothing.copy()))


def test_process_skips_a_replayed_older_image_naming_the_frame_it_repeats(tmp_path, caplog):
    rec = tmp_path / "replay2"
    shutil.copytree(SAMPLE, rec)
    names = [l.split()[1] for l in (rec / "depth.txt").read_text().splitlines() if l and not l.startswith("#")]
    for k in range(2, 10):  # images A, B, A, B, ... under a moving groundtruth
        shutil.copy(rec / names[k % 2], rec / names[k])
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert d["status"] == "no_site" and d["frames_processed"] == 2  # was selected at frame 2 on A, B, A
    frames = _frames(tmp_path / "o")
    assert "identical to frame 0's" in frames[2]["error"] and "frame 1" in frames[3]["error"]
    assert any("identical to frame 0's" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
