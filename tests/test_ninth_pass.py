"""Issue 14, ninth pass: the leftovers of the eighth pass (h11) and what a further hostile pass found.

Each test names the case it pins; RELIABILITY.md ("ninth pass") has the class beside it."""

from __future__ import annotations

import json
import os
import re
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


# --- h13 F4: the live view's sizes ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "too_big"),
    [("live.backlog_messages", 2_000_000_000), ("live.queue_frames", 2_000_000_000), ("live.cloud_max_points", 2e9)],
)
def test_the_live_views_sizes_are_bounded(key, too_big):
    """h13 F4: only >= 1 was checked; a stalled viewer with backlog_messages=2e9 grew the run's memory
    (503 -> 652 MB in 12 s, cloud_max_points=2e9: 769 MB): on a long flight, an OOM kill and no hold."""
    from evland3d.config import load_config
    from evland3d.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"^config key '{key}' must be in 1\.\."):
        load_config(None, [f"{key}={too_big:.0f}"])
    load_config(None, [f"{key}=64"])  # within the bound


# --- h13 F3: a recording frozen to its end ---------------------------------------------------------------------


def test_a_recording_frozen_to_its_end_is_not_read_past_the_bound(tmp_path, monkeypatch, caplog):
    """h13 F3: 20,000 depth.txt lines naming one image took 101 s (each decoded to be found a repeat).
    After ``FROZEN_RUN_FRAMES`` repeats in a row the rest is not read, said once, the results written."""
    from scenario_helpers import sample_copy

    import evland3d.process as process
    from evland3d.cli import main

    monkeypatch.setattr(process, "FROZEN_RUN_FRAMES", 20)
    rec = sample_copy(tmp_path)
    first = next(ln for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#"))
    t0, name = first.split()
    (rec / "depth.txt").write_text("".join(f"{float(t0) + 0.1 * i:.6f} {name}\n" for i in range(500)))
    for other in ("groundtruth.txt", "rgb.txt", "accelerometer.txt"):  # a static camera: its poses end at frame 9
        (rec / other).unlink(missing_ok=True)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert (d["frames_processed"], d["frames_skipped"], d["frozen_from_frame"]) == (1, 20, 1)
    said = [r.getMessage() for r in caplog.records if "the recording is frozen" in r.getMessage()]
    assert said == [
        f"{rec}: 20 frames in a row (from frame 1) repeat earlier ones (their images or timestamps): the recording "
        "is frozen; the rest of it is not read"
    ]
    assert len((tmp_path / "o" / "frames.jsonl").read_text().splitlines()) == 21


def _bench_replay_to_no_autopilot(tmp_path) -> tuple[int, dict]:
    """`onboard --bench-replay` of the sample to a UDP port nothing listens on: (exit status, summary record)."""
    import socket

    from scenario_helpers import SAMPLE_TUM

    from evland3d.cli import main

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free UDP port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "ob.jsonl"
    argv = ["onboard", "--source", str(SAMPLE_TUM), "--bench-replay", "--mavlink", f"udpout:127.0.0.1:{port}"]
    rc = main([*argv, "--log", str(log)])
    return rc, json.loads(log.read_text().splitlines()[-1])


def test_a_short_bench_replay_no_autopilot_answered_says_so(tmp_path, caplog):
    """h13 F5: `onboard --bench-replay --mavlink udpout:...` with nothing listening and a recording shorter than the
    5 s HEARTBEAT wait printed "0 setpoints sent" and exited 0 with nothing on stderr."""
    rc, summary = _bench_replay_to_no_autopilot(tmp_path)
    assert rc == 0
    assert summary["no_heartbeat"] is True and summary["sent"] == 0
    said = [r.getMessage() for r in caplog.records if "no HEARTBEAT from the autopilot" in r.getMessage()]
    assert len(said) == 1 and "in the whole run" in said[0] and "nothing was commanded" in said[0]


def test_utm_sized_positions_are_one_line_with_the_hint(tmp_path, capsys, caplog):
    """h13 F6: x + 500000, y + 5000000 printed a warning "in millimetres?" and then the refusal: two lines that
    disagree. Now the refusal alone, with both readings of it."""
    from scenario_helpers import one_error_line, sample_copy

    from evland3d.cli import main

    rec = sample_copy(tmp_path)
    lines = []
    for ln in (rec / "groundtruth.txt").read_text().splitlines():
        if ln.strip() and not ln.startswith("#"):
            v = ln.split()
            v[1], v[2] = f"{float(v[1]) + 500000:.4f}", f"{float(v[2]) + 5000000:.4f}"
            ln = " ".join(v)
        lines.append(ln)
    (rec / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    assert main(["process", str(rec), "--out", str(tmp_path / "o")]) == 2
    line = one_error_line(capsys)  # the only line on stderr
    assert "is beyond 10000 m (in millimetres, or a map frame's far origin such as UTM?" in line
    assert not [r for r in caplog.records if r.levelname == "WARNING"]  # no "in millimetres?" warning before it


# --- h13 F2: a frozen pose under a moving camera -------------------------------------------------------------


def test_a_pose_frozen_while_the_depth_says_the_camera_descends_is_not_fresh():
    """h13 F2 (its vertical part): a pose repeated bit for bit from frame 40 on while the camera descended placed
    every image at the old pose (the mapped ground rose 1.66 m, nothing said). A new image under the frozen pose
    whose median depth moved more than 0.1 m (or 5 %) is not fresh; a tripod's constant pose stays fresh."""
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[2, 3] = 4.0
    fr = FrameFreshness()

    def frame(k, range_m, pose=T):
        depth = (range_m + 0.01 * rng.standard_normal((48, 64))).astype(np.float32)
        return Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth, T_world_cam=pose.copy())

    assert [fr.check(frame(k, 4.0)) for k in range(5)] == [None] * 5  # a tripod: one pose, the same ranges
    assert fr.check(frame(5, 3.85)) is None  # 0.15 m: within 5 % of 4 m
    why = fr.check(frame(6, 3.7))
    assert why == (
        "frame 6: its position is frame 0's bit for bit while its depth says the camera moved (median depth 4.00 "
        "-> 3.70 m): a frozen pose source (stuck odometry or motion capture)?"
    )
    moved = T.copy()
    moved[2, 3] = 3.7
    assert fr.check(frame(7, 3.7, moved)) is None  # the pose moves again: a new run of it


# --- h13 smaller points --------------------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["--log", "--config", "source"])
def test_a_dash_for_a_path_is_refused_not_taken_as_a_file_named_dash(tmp_path, capsys, monkeypatch, option):
    """h13: `onboard --log -` wrote a file named "-" (many tools read "-" as stdout)."""
    from scenario_helpers import SAMPLE_TUM, one_error_line

    from evland3d.cli import main

    monkeypatch.chdir(tmp_path)
    source = "-" if option == "source" else str(SAMPLE_TUM)
    argv = ["onboard", "--source", source, "--dry-run"] + ([option, "-"] if option != "source" else [])
    assert main(argv) == 2
    named = "the source" if option == "source" else f"argument {option}"
    assert one_error_line(capsys) == (
        f"evland3d: error: {named} is '-': evland3d reads and writes files, not stdin or stdout (give ./- for a "
        "file named -)"
    )
    assert not (tmp_path / "-").exists()


@pytest.mark.parametrize("key", [".a", "grid.", "grid..resolution_m"])
def test_a_set_key_with_an_empty_part_says_so(key):
    """h13: `--set .a=1` said "unknown config key ''"."""
    from evland3d.config import load_config
    from evland3d.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"^--set {re.escape(key)}: the key has an empty part"):
        load_config(None, [f"{key}=1"])


def test_a_depth_png_with_a_text_chunk_bomb_is_named_as_one(tmp_path):
    """h13: a 16-bit PNG carrying a zTXt chunk that inflates past Pillow's bound was refused as "not a depth
    image whose size can be read"; it is refused as what it is."""
    import struct
    import zlib

    from scenario_helpers import sample_copy

    from evland3d.errors import FrameError
    from evland3d.io.registry import open_source

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    rec = sample_copy(tmp_path)
    first = sorted((rec / "depth").iterdir())[0]
    data = first.read_bytes()
    bomb = chunk(b"zTXt", b"Comment\x00\x00" + zlib.compress(b"A" * (8 << 20), 9))  # 8 MB of text in ~8 kB
    first.write_bytes(data[:33] + bomb + data[33:])  # after the IHDR chunk
    reader = open_source(str(rec))
    try:
        item = next(iter(reader.frames(None)))
    finally:
        reader.close()
    assert isinstance(item, FrameError)
    assert "header holds a compressed text chunk larger than Pillow's bound (a decompression bomb?)" in str(item)


# --- a stop signal a library swallowed -----------------------------------------------------------------------


@pytest.mark.parametrize("command", ["process", "onboard"])
def test_a_stop_signal_a_library_swallowed_still_stops_the_run_at_the_next_frame(
    tmp_path, monkeypatch, capsys, command
):
    """A start-up test once saw a SIGHUP 0.17 s into `process` end the run with exit 0 and nothing said, as if a
    library caught the KeyboardInterrupt (an optional import whose extension failed "initialization" under the
    signal, taken as the module being absent). The frame loops raise a stop signal of the run that nothing acted
    on: exit 130, one line, onboard's failsafe."""
    import os
    import time

    from scenario_helpers import SAMPLE_TUM

    import evland3d.io.registry as registry
    from evland3d.cli import main
    from evland3d.signals import run_stoppable

    real_open = registry.open_source

    def open_and_swallow(*a, **kw):
        try:  # a library's `try: import optional except ImportError: optional = None` under a signal
            try:
                os.kill(os.getpid(), signal.SIGHUP)
                time.sleep(5)
            except KeyboardInterrupt:
                raise ImportError("initialization failed") from None
        except ImportError:
            pass
        return real_open(*a, **kw)

    monkeypatch.setattr(registry, "open_source", open_and_swallow)
    argv = {
        "process": ["process", str(SAMPLE_TUM), "--out", str(tmp_path / "o"), "--no-progress"],
        "onboard": ["onboard", "--source", str(SAMPLE_TUM), "--dry-run", "--log", str(tmp_path / "ob.jsonl")],
    }[command]
    assert run_stoppable(lambda: main(argv)) == 130
    if command == "process":
        assert capsys.readouterr().err.strip().splitlines() == ["evland3d: interrupted after 0 frames"]
    if command == "onboard":
        recs = [json.loads(ln) for ln in (tmp_path / "ob.jsonl").read_text().splitlines()]
        assert recs[-1]["event"] == "summary" and recs[-1]["interrupted"] is True and recs[-1]["frames"] == 0


def test_the_frozen_pose_check_compares_the_position_takes_a_first_valid_image_and_spares_a_tripod():
    """h14 F2-F4b: a frozen x, y, z under a live attitude was never a frozen pose; a run of one pose that began on
    an image without valid depth was never compared; an object walking in under a tripod (a constant pose) made
    its frames "a frozen pose source", hiding the obstacle."""
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(6)

    def frame(k, depth, yaw_rad=0.0):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw_rad), -np.sin(yaw_rad)], [np.sin(yaw_rad), np.cos(yaw_rad)]]
        T[:3, 3] = (1.0, 2.0, 4.0)
        noisy = (depth + 0.01 * rng.standard_normal(depth.shape)).astype(np.float32)
        return Frame(index=k, timestamp=0.1 * k, source="s", depth_m=np.where(depth > 0, noisy, 0), T_world_cam=T)

    ground = np.full((48, 64), 4.0)
    fr = FrameFreshness()
    assert fr.check(frame(0, np.zeros((48, 64)))) is None  # nothing in range yet
    assert fr.check(frame(1, ground, 0.01)) is None  # the first valid image: the reference
    assert "frozen pose source" in fr.check(frame(2, ground * 0.9, 0.02))  # the attitude moves, x, y, z frozen
    tripod = FrameFreshness()
    assert tripod.check(frame(0, ground)) is None
    walked_in = ground.copy()
    walked_in[:, :40] = 2.5  # a 1.5 m object over 62 % of the view: the median moves, most pixels do not
    assert tripod.check(frame(1, walked_in)) is None


def test_a_constant_region_repeats_in_every_real_frame_and_makes_none_a_repeat():
    """h14 F4: 60 % of each image at a clamped 6 m (a driver's far value instead of 0) made every real frame after
    the first a near-repeat. A block of one value throughout cannot tell a repeat: it is not counted."""
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(7)
    fr = FrameFreshness()
    for k in range(5):
        depth = rng.uniform(1.0, 3.0, (480, 640)).astype(np.float32)
        depth[:, : int(0.6 * 640)] = 6.0
        assert fr.check(Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth)) is None


def test_a_counter_drawn_on_a_frozen_colour_stream_does_not_refresh_the_colour():
    """h14 F1: a frame counter drawn on a frozen colour image made each one differ by a few pixels: fresh colour,
    the same setpoint sent 250 times. The block rule holds for colour images too."""
    from evland3d.io.freshness import FrameFreshness
    from evland3d.types import Frame

    rng = np.random.default_rng(8)
    colour = rng.integers(1, 255, (480, 640, 3), dtype=np.uint8)
    fr = FrameFreshness()
    for k in range(6):
        img = colour.copy()
        img[5:25, 5:60] = 10 * k  # the counter
        depth = rng.uniform(1.0, 3.0, (480, 640)).astype(np.float32)
        assert fr.check(Frame(index=k, timestamp=0.1 * k, source="s", depth_m=depth, color=img)) is None
    assert fr.colour_age_s(0.5) == pytest.approx(0.5)


def test_a_sighup_nohup_ignores_stays_ignored():
    """h14 F5: under `nohup` (SIGHUP ignored) the run installed its handler all the same: a dropped SSH session
    ended `onboard` with exit 130 after the hold."""
    from evland3d.signals import sigterm_as_interrupt

    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with sigterm_as_interrupt():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)  # ignored: nothing raised
    finally:
        signal.signal(signal.SIGHUP, before)


def test_one_line_copied_to_the_end_of_a_recording_is_not_read_past_the_bound(tmp_path, monkeypatch):
    """h14: frames stale by a repeated timestamp did not count towards the bound: one line copied 3,000 times was
    read to its end (16.7 s)."""
    from scenario_helpers import sample_copy

    import evland3d.process as process
    from evland3d.cli import main

    monkeypatch.setattr(process, "FROZEN_RUN_FRAMES", 20)
    rec = sample_copy(tmp_path)
    first = next(ln for ln in (rec / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#"))
    (rec / "depth.txt").write_text((first + "\n") * 500)
    for other in ("groundtruth.txt", "rgb.txt", "accelerometer.txt"):
        (rec / other).unlink(missing_ok=True)
    assert main(["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "o" / "decision.json").read_text())
    assert (d["frames_processed"], d["frames_skipped"], d["frozen_from_frame"]) == (1, 20, 1)


def test_a_run_stopped_before_any_heartbeat_says_only_that_it_was_stopped(tmp_path, caplog, monkeypatch):
    """h14 F6: `simulate` stopped at t=0 also warned "no HEARTBEAT ... wrong port?" about its own simulated
    autopilot: a run a stop signal ended has its own line."""
    from evland3d.execution.companion import CompanionStep

    real_step = CompanionStep.step

    def step_then_stop(self, item):
        os.kill(os.getpid(), signal.SIGTERM)
        return real_step(self, item)

    monkeypatch.setattr(CompanionStep, "step", step_then_stop)
    rc, summary = _bench_replay_to_no_autopilot(tmp_path)
    assert rc == 130
    assert summary["interrupted"] is True and summary["no_heartbeat"] is True
    assert not [r for r in caplog.records if "no HEARTBEAT" in r.getMessage()]
