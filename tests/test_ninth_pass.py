"""Issue 14, ninth pass: the leftovers of the eighth pass (h11) and what a further hostile pass found.

Each test names the case it pins; RELIABILITY.md ("ninth pass") has the class beside it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest


def test_the_entry_point_holds_every_stop_signal_the_run_then_handles():
    """h11 (8): SIGQUIT and SIGUSR1 ended a run with their default action (exit 131 / 138, the vehicle on its
    last setpoint). They are stop signals now; the entry point holds the same list from its first line."""
    from evland3d.signals import STOP_SIGNALS

    code = "import evland3d.__main__ as entry; print(sorted(int(s) for s in entry.HELD_SIGNALS))"  # it holds them
    held = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(held.stdout) == sorted(int(s) for s in (signal.SIGINT, *STOP_SIGNALS))
    assert {signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2} <= set(STOP_SIGNALS)


@pytest.mark.parametrize("signum", [signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2], ids=lambda s: s.name)
def test_a_stop_signal_is_named_in_the_records(signum):
    from evland3d.signals import Terminated, stop_reason

    reason = stop_reason(Terminated(signal.Signals(signum).name))
    assert reason.startswith(signal.Signals(signum).name + ": ") and "stopped" not in reason.split(": ", 1)[1]


# --- h11 (3), (4): a frozen stream under an overlay, a stuck buffer more than 3 deep ------------------------


def _overlaid(tmp_path, deep: int = 1):
    """The sample recording with every depth image one of its first ``deep`` images under a burnt-in
    timestamp at font scale 2 (OpenCV's putText, 1,500 mm where the text is): a frozen stream (``deep`` 1)
    or a stuck buffer ``deep`` frames deep under an overlay."""
    import cv2
    import imageio.v3 as iio
    from scenario_helpers import sample_copy

    rec = sample_copy(tmp_path)
    lines = [ln.split() for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    first = [iio.imread(rec / name) for _, name in lines[:deep]]
    changed = []
    for k, (t, name) in enumerate(lines):
        img, text = first[k % deep].copy(), np.zeros(first[0].shape[:2], np.uint8)
        cv2.putText(text, f"t={float(t):.3f} #{k}", (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 2.0, 255, 3)  # 8-bit only
        img[text > 0] = 1500
        changed.append(np.count_nonzero(img != first[k % deep]) / img.size)
        iio.imwrite(rec / name, img)
    return rec, changed


def test_a_frozen_stream_under_a_burnt_in_timestamp_is_not_fresh(tmp_path):
    """h11 (3): a timestamp written into a frozen stream's image changed more than 0.1 % of its pixels (the
    old rule's bound) and every frame fused as new evidence. Most 16 x 16 blocks stay bit-identical: stale."""
    from evland3d.cli import main

    rec, changed = _overlaid(tmp_path)
    assert min(changed) > 0.01  # > 1 % of the pixels rewritten, ten times the old rule's bound
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert d["status"] == "no_site" and d["frames_processed"] == 1 and d["frames_skipped"] == 9
    frames = [json.loads(ln) for ln in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    assert all("identical to the last fresh frame's, frame 0, in all but" in f["error"] for f in frames[1:])


def test_a_stuck_buffer_five_deep_under_an_overlay_is_a_repeated_image(tmp_path):
    """h11 (4): a stuck buffer of 4 or more images under a counter was fresh (the near-repeat test looked back
    3 frames). Every one of the last ``HISTORY`` (32) fresh images is compared now."""
    from evland3d.config import load_config
    from evland3d.io.freshness import HISTORY, FrameFreshness
    from evland3d.io.registry import open_source

    assert HISTORY >= 5
    rec, _ = _overlaid(tmp_path, deep=5)
    reader = open_source(str(rec), io_cfg=load_config(None).io)
    try:
        frames = list(reader.frames(None))
    finally:
        reader.close()
    fr = FrameFreshness()
    verdicts = [fr.check(f) for f in frames]
    assert verdicts[:5] == [None] * 5  # the five images of the buffer, each new once
    for k, why in enumerate(verdicts[5:], start=5):  # frame k: frame k - 5's image (frame 4 the last fresh one)
        repeated = "the last fresh frame's, frame 4," if k == 9 else f"frame {k - 5}'s, an earlier fresh frame,"
        assert why is not None and f"identical to {repeated} in all but" in why, why


# --- h11 (9): out of file descriptors at the start; an empty live recording --------------------------------


def test_an_os_error_from_a_rust_library_is_told_by_its_number():
    """The Foxglove SDK raises OSError("Too many open files (os error 24)") without an errno."""
    from evland3d.errors import os_error_number, process_fault
    from evland3d.outputs import output_error

    rust = OSError("Too many open files (os error 24)")
    assert os_error_number(rust) == 24 and os_error_number(ValueError("(os error 24)")) is None
    assert str(process_fault(rust)).startswith("this process ran out of file descriptors (Too many open files; ")
    line = str(output_error("/x/view.mcap", rust, "cannot write the live recording"))
    assert line.startswith("this process ran out of file descriptors") and "/x/view.mcap" not in line
    assert (
        str(output_error("/x/log", OSError(28, "No space left on device")))
        == "/x/log: cannot write (No space left on device)"
    )


def _limit_fds(n: int):
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))


@pytest.mark.parametrize("fds", [5, 6, 7, 8])
def test_out_of_file_descriptors_at_the_start_is_the_process_fault_and_leaves_no_recording(tmp_path, fds):
    """h11 (9): at ``ulimit -n`` 6-7 the fault was blamed on the log or the live recording ("cannot write the live
    recording (Too many open files (os error 24))") and a 0- or 199-byte MCAP was left after exit 2. Whichever
    file the limit is met at, the line is the process's, and a live recording no frame reached is removed."""
    from scenario_helpers import SAMPLE_TUM

    pytest.importorskip("foxglove")
    log, view = tmp_path / "ob.jsonl", tmp_path / "view.mcap"
    argv = ["onboard", "--source", str(SAMPLE_TUM), "--dry-run", "--log", str(log), "--live-record", str(view)]
    proc = subprocess.run(
        [sys.executable, "-m", "evland3d", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        preexec_fn=_limit_fds(fds),
    )
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, proc.stderr
    assert "ran out of file descriptors" in err[0] and f"ulimit -n is {fds}" in err[0], err[0]
    assert "cannot write" not in err[0]
    assert not view.exists()


def test_a_live_recording_no_frame_reached_is_removed_at_close(tmp_path):
    pytest.importorskip("foxglove")
    from evland3d.config import load_config
    from evland3d.live import LiveView

    view = tmp_path / "view.mcap"
    LiveView(load_config(None), None, view).close()
    assert not view.exists()


# --- h11 (10), (11): messages; rgb.txt listing depth images ------------------------------------------------


@pytest.mark.parametrize("part", ["depth", "rgb", "depth/first"])
def test_a_part_of_a_tum_recording_as_the_source_names_the_recording(tmp_path, capsys, part):
    """h11 (10): `process REC/depth` said "folder holds no .ply or .pcd files", a depth PNG "unknown source type"."""
    from scenario_helpers import one_error_line, sample_copy

    from evland3d.cli import main

    rec = sample_copy(tmp_path)
    source = rec / part if part != "depth/first" else sorted((rec / "depth").iterdir())[0]
    assert main(["process", str(source), "--out", str(tmp_path / "o")]) == 2
    assert (
        one_error_line(capsys)
        == f"evland3d: error: {source}: is a part of the TUM recording {rec}; give {rec} as the source"
    )
    assert not (tmp_path / "o").exists()


def test_a_non_integer_size_in_camera_json_is_shown_with_all_its_digits(tmp_path, capsys):
    """h11 (10): ``"width": 640.0000000001`` was refused as "'width' is 640, not an integer"."""
    from scenario_helpers import one_error_line, sample_copy

    from evland3d.cli import main

    rec = sample_copy(tmp_path)
    cam = json.loads((rec / "camera.json").read_text())
    cam["width"] = 640.0000000001
    (rec / "camera.json").write_text(json.dumps(cam))
    assert main(["process", str(rec), "--out", str(tmp_path / "o")]) == 2
    assert "'width' is 640.0000000001, not an integer" in one_error_line(capsys)


def test_a_folder_named_with_a_trailing_slash_is_printed_with_one(tmp_path, capsys):
    """h11 (10): `simulate --record x.mcap/` printed "recording in x.mcap//"."""
    from evland3d.outputs import as_folder

    assert as_folder("x.mcap/") == "x.mcap/" and as_folder("rec") == "rec/" and as_folder(tmp_path) == f"{tmp_path}/"


def test_rgb_txt_listing_the_depth_images_gives_no_colour_said_so(tmp_path, caplog):
    """h11 (11): an rgb.txt that lists the depth PNGs was read as colour (a grey picture of the depth, for the
    tracker). The header's mode says a 16-bit one-channel image: the frame is fused without colour, announced."""
    from scenario_helpers import sample_copy

    from evland3d.config import load_config
    from evland3d.io.registry import open_source

    rec = sample_copy(tmp_path)
    (rec / "rgb.txt").write_text((rec / "depth.txt").read_text())
    reader = open_source(str(rec), load_color=True, io_cfg=load_config(None).io)
    try:
        frames = list(reader.frames(None))
    finally:
        reader.close()
    assert len(frames) == 10 and all(f.color is None and f.depth_m is not None for f in frames)
    said = [r.getMessage() for r in caplog.records if "no colour (rgb.txt lists depth images?)" in r.getMessage()]
    assert said and "colour image is a 16-bit one-channel image" in said[0]


# --- h13 F1: a frozen colour stream under a live depth stream ----------------------------------------------


def _frozen_colour(tmp_path, from_line: int, double_buffer: bool = False):
    """The sample recording whose rgb.txt names line ``from_line``'s image from there on (a frozen colour
    stream), or lines ``from_line`` and ``from_line + 1`` in turn (a stuck double buffer); depth stays live."""
    from scenario_helpers import sample_copy

    rec = sample_copy(tmp_path)
    lines = (rec / "rgb.txt").read_text().splitlines()
    data = [k for k, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    keep = [lines[data[from_line]].split()[1], lines[data[from_line + 1]].split()[1]]
    for n, k in enumerate(data[from_line:]):
        t = lines[k].split()[0]
        lines[k] = f"{t} {keep[n % 2] if double_buffer else keep[0]}"
    (rec / "rgb.txt").write_text("\n".join(lines) + "\n")
    return rec


def test_colour_age_grows_while_the_colour_images_repeat():
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(3)
    depth = [rng.uniform(1, 3, (48, 64)).astype(np.float32) for _ in range(6)]
    colour = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(2)]
    fr = FrameFreshness()
    ages = []
    for k, c in enumerate([colour[0], colour[1], colour[0], colour[1], colour[1].copy()]):  # a stuck A, B buffer
        f = Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth[k], color=c)
        assert fr.check(f) is None  # the depth is new: the frame is fresh for the map
        ages.append(round(fr.colour_age_s(f.timestamp), 6))
    assert ages == [0.0, 0.0, 0.1, 0.2, 0.3]


@pytest.mark.parametrize("double_buffer", [False, True], ids=["frozen", "double_buffer"])
def test_onboard_holds_when_the_colour_stream_freezes_under_a_live_depth_stream(tmp_path, double_buffer):
    """h13 F1: the tracker followed a frozen colour image's pixels: ALIGN for 24 s, the same setpoint sent 245
    times (a real flight: ~6 m of drift); frozen in the descent, it descended blind to the handover. Now the
    colour images' age is the frame's once a site is committed: stale for stale_frame_s (0.5 s) holds."""
    from evland3d.cli import main

    rec = _frozen_colour(tmp_path, 2 if double_buffer else 3, double_buffer)  # new colour last at frame 3
    log = tmp_path / "ob.jsonl"
    assert main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)]) == 0
    summary = json.loads(log.read_text().splitlines()[-1])
    assert summary["transitions"][-1][1:] == ["ALIGN", "HOLD", "colour images stale (0.60 s)"], summary
    steps = [json.loads(ln) for ln in log.read_text().splitlines() if '"frame_index"' in ln]
    held = [r for r in steps if r.get("state") == "HOLD"]
    assert held and all(r["command_body_frd"] == [0.0, 0.0, 0.0] for r in held)
