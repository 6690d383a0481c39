"""RealSenseLiveReader, tested without a camera: librealsense plays recordings back through it.

Real recordings (tests/data/real): the D435 bag (2 depth frames, 1 colour
frame) and the repacked PCL grabber bag (3 frames; real pixels in a
librealsense-format bag written by a script, not by librealsense: see
tests/data/real/README.md). Both are compared with the pure-Python
RealSenseBagReader on the same file.

Neither bag has an IMU or more than three frames, so a longer recording
with colour and a 200 Hz accelerometer is made here with librealsense's own
recorder from a software device (librealsense 2.59 records ROS2 ``.db3``
only; the pure-Python reader does not read those). librealsense's recorder
does not store the accel-to-depth extrinsics of a software device, so the
rotation into the depth frame is tested on the helper and by substitution.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

rs = pytest.importorskip("pyrealsense2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from evland3d.config import RealSenseConfig, load_config  # noqa: E402
from evland3d.errors import FrameError, SourceError  # noqa: E402
from evland3d.io.base import Thinned  # noqa: E402
from evland3d.io.realsense_bag import RealSenseBagReader  # noqa: E402
from evland3d.io.realsense_device import INSTALL_HINT, rotation_from_extrinsics  # noqa: E402
from evland3d.io.realsense_live import RealSenseLiveReader  # noqa: E402
from evland3d.io.registry import open_source  # noqa: E402
from evland3d.process import run_process  # noqa: E402

DATA = Path(__file__).parent / "data" / "real"
D435_BAG = DATA / "librealsense" / "single_depth_color_640x480.bag"
REPACKED_BAG = DATA / "pcl_grabber_sequence" / "grabber_sequence_repacked_rs.bag"
REPACKED_PNGS = [DATA / "pcl_grabber_sequence" / f"{i:04d}_depth_mm.png" for i in range(3)]
BAGS = [pytest.param(D435_BAG, id="d435"), pytest.param(REPACKED_BAG, id="repacked")]

RAW = RealSenseConfig(spatial=False)  # every post-processing filter off


def _play(path, cfg=RAW, **kwargs) -> list:
    with RealSenseLiveReader(cfg, str(path)) as reader:
        return list(reader.frames(**kwargs))


def _depth_frames(path, cfg=RAW) -> list:
    items = _play(path, cfg)
    assert all(not isinstance(f, (FrameError, Thinned)) for f in items)
    return items


# --------------------------------------------------------------------------- #
# Real bags: playback equals the pure-Python reader
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("path", BAGS)
def test_playback_gives_the_same_frames_as_the_pure_python_reader(path):
    frames = _depth_frames(path)
    with RealSenseBagReader(str(path)) as bag:
        assert len(frames) == len(bag)  # 2 and 3: none dropped, none repeated
        for i, f in enumerate(frames):
            ref = bag.read(i)
            assert f.index == i
            assert f.source == str(path)
            assert f.depth_m.dtype == np.float32 and f.depth_m.shape == ref.depth_m.shape
            assert np.array_equal(f.depth_m, ref.depth_m)
            assert f.intrinsics == ref.intrinsics
            assert f.timestamp == pytest.approx(ref.timestamp, abs=1e-9)
            assert f.T_world_cam is None and f.accel_cam is None and ref.accel_cam is None
            # colour association (nearest within 50 ms) agrees too: the D435 bag's only
            # colour image is 101.6 ms before its first depth frame, so neither attaches one
            assert (f.color is None) == (ref.color is None)
            if f.color is not None:
                assert f.color.dtype == np.uint8 and np.array_equal(f.color, ref.color)
    if path == D435_BAG:
        assert [f.timestamp for f in frames] == pytest.approx([360.815089, 360.981765], abs=1e-9)
        assert all(f.color is None for f in frames)
    else:
        assert [f.timestamp for f in frames] == pytest.approx([0.000001, 0.250001, 0.500001], abs=1e-9)
        assert all(f.color is not None and f.color.shape == (480, 640, 3) for f in frames)


def test_repacked_playback_equals_the_source_pngs():
    frames = _depth_frames(REPACKED_BAG)
    assert len(frames) == len(REPACKED_PNGS)
    for f, png in zip(frames, REPACKED_PNGS):
        mm = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16
        assert np.array_equal(np.rint(f.depth_m / 0.001).astype(np.uint16), mm)
        assert np.array_equal(f.depth_m > 0, mm > 0)


def test_d435_intrinsics_depth_unit_and_describe():
    with RealSenseLiveReader(RAW, str(D435_BAG)) as reader:
        d = reader.describe()
        assert reader.n_frames is None
        assert reader.depth_unit == pytest.approx(0.001)
        k = reader.intrinsics
        assert (k.width, k.height) == (640, 480)
        assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((390.431, 390.431, 331.388, 242.187), abs=1e-3)
        assert d["device"]["name"] == "Intel RealSense D435"
        assert d["device"]["serial"] and d["device"]["firmware"]
        assert d["frames"] is None
        assert d["streams"] == ["depth 640x480@6 z16", "color 640x480@6 rgb8"]
        assert d["filters"] == []
        assert d["has_imu"] is False and d["has_accel"] is False and d["has_color"] is True
        assert d["output_intrinsics"] is None  # nothing streamed yet
        list(reader.frames())
        assert reader.describe()["output_intrinsics"]["fx"] == pytest.approx(390.431, abs=1e-3)
        assert reader.describe()["frames_delivered"] == 2


def test_a_stream_has_no_length():
    with RealSenseLiveReader(RAW, str(REPACKED_BAG)) as reader:
        assert reader.n_frames is None
        with pytest.raises(TypeError, match="no length"):
            len(reader)
        with pytest.raises(TypeError, match="no random access"):
            reader.read(0)


# --------------------------------------------------------------------------- #
# Post-processing on the real bags
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("path", BAGS)
def test_spatial_filter_smooths_without_filling(path):
    raw = _depth_frames(path)
    smooth = _depth_frames(path, RealSenseConfig(spatial=True))
    assert len(smooth) == len(raw)
    for a, b in zip(raw, smooth):
        assert not np.array_equal(a.depth_m, b.depth_m)  # it does something
        assert np.count_nonzero(b.depth_m) <= np.count_nonzero(a.depth_m)
        assert not np.any((a.depth_m == 0) & (b.depth_m > 0))  # unknown stays unknown
        assert b.intrinsics == a.intrinsics


@pytest.mark.parametrize("path", BAGS)
def test_hole_filling_fills(path):
    raw = _depth_frames(path)
    filled = _depth_frames(path, RealSenseConfig(spatial=False, hole_filling=True))
    for a, b in zip(raw, filled):
        assert np.count_nonzero(b.depth_m) > np.count_nonzero(a.depth_m)


def test_temporal_filter_does_not_fill_from_history():
    raw = _depth_frames(REPACKED_BAG)
    temporal = _depth_frames(REPACKED_BAG, RealSenseConfig(spatial=False, temporal=True))
    assert np.array_equal(temporal[0].depth_m, raw[0].depth_m)  # no history yet
    for a, b in zip(raw[1:], temporal[1:]):
        assert not np.array_equal(a.depth_m, b.depth_m)
        assert not np.any((a.depth_m == 0) & (b.depth_m > 0))  # persistence is off


@pytest.mark.parametrize("path", BAGS)
def test_decimation_halves_the_image_and_scales_the_intrinsics(path):
    raw = _depth_frames(path)
    dec = _depth_frames(path, RealSenseConfig(spatial=False, decimation=2))
    assert len(dec) == len(raw)
    for a, b in zip(raw, dec):
        k, k2 = a.intrinsics, b.intrinsics
        assert b.depth_m.shape == (a.depth_m.shape[0] // 2, a.depth_m.shape[1] // 2)
        assert (k2.width, k2.height) == (k.width // 2, k.height // 2)
        assert (k2.fx, k2.fy, k2.cx, k2.cy) == pytest.approx((k.fx / 2, k.fy / 2, k.cx / 2, k.cy / 2), rel=1e-6)
        valid = b.depth_m[b.depth_m > 0]
        assert valid.min() >= a.depth_m[a.depth_m > 0].min() - 1e-3  # median of real returns
        assert valid.max() <= a.depth_m.max() + 1e-3


def test_all_filters_in_order():
    cfg = RealSenseConfig(decimation=3, spatial=True, temporal=True, hole_filling=True)
    with RealSenseLiveReader(cfg, str(D435_BAG)) as reader:
        assert reader.filter_names == [
            "decimation(3)",
            "depth_to_disparity",
            "spatial",
            "temporal",
            "disparity_to_depth",
            "hole_filling(nearest)",
        ]
        frames = list(reader.frames())
    assert len(frames) == 2
    for f in frames:
        # librealsense pads a decimated width to a multiple of 4: 640 / 3 -> 216
        assert f.depth_m.shape == (f.intrinsics.height, f.intrinsics.width) == (160, 216)


# --------------------------------------------------------------------------- #
# The stream contract: thinning, max_frames, errors
# --------------------------------------------------------------------------- #


def test_thinning_and_max_frames():
    # stamps 0, 0.25, 0.5 s; slots of 0.4 s open a quarter period early (io.base.RateThinning): 0.25 s is
    # before the second slot opens (0.3 s), 0.5 s takes it
    items = _play(REPACKED_BAG, min_period_s=0.4)
    assert [type(x).__name__ for x in items] == ["Frame", "Thinned", "Frame"]
    assert items[1] == Thinned(1, pytest.approx(0.250001, abs=1e-9))
    assert [x.index for x in items] == [0, 1, 2]
    assert len(_play(REPACKED_BAG, max_frames=2)) == 2
    assert len(_play(REPACKED_BAG, max_frames=10)) == 3


def test_a_stale_live_stream_raises(monkeypatch):
    # no camera here: a reader on a bag that is never started, made to look live
    reader = RealSenseLiveReader(RealSenseConfig(timeout_s=0.2), str(REPACKED_BAG))
    try:
        monkeypatch.setattr(reader, "_start", lambda: None)
        reader.bag_path, reader.path, reader._buffer.live, reader._next_index = None, "realsense", True, 1
        t0 = time.monotonic()
        with pytest.raises(SourceError, match=r"^realsense: no frame for 0\.2 s \(stale stream\)$"):
            next(reader.frames())
        assert time.monotonic() - t0 < 10.0  # a hang guard: the 0.2 s timeout, not realsense's default wait
    finally:
        reader.close()


def test_live_frames_carry_their_arrival_time_and_recordings_none():
    """Frame.host_time_s: live frames are stamped on time.monotonic() (the onboard loop's clock)
    when the camera hands them over, so a frame that waited in the queue is seen as old;
    played-back frames have no host time."""
    assert all(f.host_time_s is None for f in _depth_frames(REPACKED_BAG))
    arrivals = []
    with RealSenseLiveReader(RAW, str(REPACKED_BAG)) as reader:
        reader._buffer.live = True  # the bag's playback, handled as a live camera
        t_before = time.monotonic()
        frames = []
        for f in reader.frames():
            frames.append(f)
            arrivals.append(time.monotonic())
            time.sleep(0.05)  # a slow consumer: stamps stay the arrival times
    assert len(frames) >= 2 and not any(isinstance(f, (FrameError, Thinned)) for f in frames)
    stamps = [f.host_time_s for f in frames]
    assert all(s is not None and t_before <= s <= a for s, a in zip(stamps, arrivals))
    assert stamps == sorted(stamps)


def test_bad_playback_paths(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        RealSenseLiveReader(RAW, str(tmp_path / "missing.bag"))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all" * 100)
    with pytest.raises(SourceError, match="librealsense cannot play it"):
        RealSenseLiveReader(RAW, str(junk))


def test_no_camera_connected():
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(SourceError, match=r"^realsense: no RealSense device connected$"):
        RealSenseLiveReader(RealSenseConfig())
    with pytest.raises(SourceError, match="no RealSense device connected"):
        open_source("realsense")


def test_missing_pyrealsense2_gives_one_line_with_the_install_hint(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails
    with pytest.raises(SourceError) as info:
        RealSenseLiveReader(RealSenseConfig())
    msg = str(info.value)
    assert msg == INSTALL_HINT and "\n" not in msg
    assert msg.startswith("realsense: pyrealsense2 is not installed")
    assert "pip install 'evland3d[realsense]'" in msg and "Jetson" in msg
    with pytest.raises(SourceError, match="pyrealsense2 is not installed"):
        open_source(str(REPACKED_BAG), via_librealsense=True)
    with open_source(str(REPACKED_BAG)) as pure:  # the pure-Python reader needs none
        assert pure.n_frames == 3

    from evland3d.cli import main

    assert main(["process", "realsense", "--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err
    assert err == f"evland3d: error: {INSTALL_HINT}\n"


# --------------------------------------------------------------------------- #
# `process` through librealsense playback
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("path", BAGS)
def test_process_via_librealsense_matches_the_pure_python_reader(path, tmp_path):
    cfg = load_config(None, ["realsense.spatial=false"])
    results = {}
    for via in (False, True):
        out = tmp_path / ("librealsense" if via else "pure")
        reader = open_source(str(path), rate_hz=cfg.rate_hz, rs_cfg=cfg.realsense, via_librealsense=via)
        assert isinstance(reader, RealSenseLiveReader) == via
        run_process(reader, cfg, out, progress=False)
        decision = json.loads((out / "decision.json").read_text())
        lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
        for line in lines + [decision]:
            line.pop("latency_ms", None)
            if line.get("timestamp") is not None:  # librealsense: ms / 1000, last-bit differences
                line["timestamp"] = round(line["timestamp"], 9)
        results[via] = decision, lines
    decision, lines = results[True]
    assert decision["status"] in ("selected", "no_site")
    assert decision["frames_processed"] == (2 if path == D435_BAG else 3)
    assert results[True] == results[False]


def test_process_via_librealsense_with_default_filters(tmp_path):
    cfg = load_config(None, [])  # spatial filter on, as on the camera
    decision = run_process(
        open_source(str(REPACKED_BAG), rs_cfg=cfg.realsense, via_librealsense=True), cfg, tmp_path, progress=False
    )
    assert decision.frames_processed == 3 and decision.frames_skipped == 0
    assert json.loads((tmp_path / "decision.json").read_text())["frames_processed"] == 3


# --------------------------------------------------------------------------- #
# A longer recording with colour and an accelerometer, written by librealsense
# --------------------------------------------------------------------------- #

N_SYN, W_SYN, H_SYN = 40, 64, 48


def _synthetic_depth(i: int) -> np.ndarray:
    d = (np.arange(W_SYN * H_SYN, dtype=np.uint16).reshape(H_SYN, W_SYN) % 3000 + 500 + i).astype(np.uint16)
    d[::7, ::5] = 0
    return d


@pytest.fixture(scope="module")
def synthetic_recording(tmp_path_factory):
    """40 depth frames at 30 fps (t = 1.0 + i/30 s), colour (value i) 1 ms after each, and
    7 accel samples per frame at 5 ms spacing ending 3 ms before it: (9.81, 0, 0.1 k), k = 0..6."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Synthetic D435i")
    depth_s, color_s, motion_s = (
        dev.add_sensor("Stereo Module"),
        dev.add_sensor("RGB Camera"),
        dev.add_sensor("Motion Module"),
    )
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W_SYN, H_SYN, 50.0, 50.0, 32.0, 24.0
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5

    def video(kind, uid, fmt, bpp):
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt, v.intrinsics = (
            kind,
            0,
            uid,
            W_SYN,
            H_SYN,
            30,
            bpp,
            fmt,
            intr,
        )
        return v

    dprof = depth_s.add_video_stream(video(rs.stream.depth, 0, rs.format.z16, 2))
    depth_s.add_read_only_option(rs.option.depth_units, 0.001)
    cprof = color_s.add_video_stream(video(rs.stream.color, 1, rs.format.rgb8, 3))
    m = rs.motion_stream()
    m.type, m.index, m.uid, m.fps, m.fmt = rs.stream.accel, 0, 2, 200, rs.format.motion_xyz32f
    aprof = motion_s.add_motion_stream(m)

    folder = tmp_path_factory.mktemp("syn")
    rec = None
    for name in ("syn.db3", "syn.bag"):  # librealsense >= 2.57 records ROS2 .db3 only
        try:
            rec = rs.recorder(str(folder / name), dev)
            path = folder / name
            break
        except RuntimeError:
            continue
    if rec is None:
        pytest.skip("this librealsense cannot record a software device")
    sensors = {s.get_info(rs.camera_info.name): s for s in rec.query_sensors()}
    for name, prof in (("Stereo Module", dprof), ("RGB Camera", cprof), ("Motion Module", aprof)):
        sensors[name].open(prof)
        sensors[name].start(lambda f: None)
    keep = []  # the software frames' pixels must outlive the recording
    gt = rs.timestamp_domain.global_time
    for i in range(N_SYN):
        t_ms = 1000.0 + i * 1000.0 / 30.0
        for k in range(7):
            mf = rs.software_motion_frame()
            v = rs.vector()
            v.x, v.y, v.z = 9.81, 0.0, 0.1 * k
            mf.profile, mf.data, mf.timestamp, mf.domain, mf.frame_number = (
                aprof.as_motion_stream_profile(),
                v,
                t_ms - 33.0 + 5.0 * k,
                gt,
                7 * i + k,
            )
            motion_s.on_motion_frame(mf)
        d = _synthetic_depth(i)
        c = np.full((H_SYN, W_SYN, 3), i, np.uint8)
        keep += [d, c]
        for sensor, prof, pixels, bpp, t in ((depth_s, dprof, d, 2, t_ms), (color_s, cprof, c, 3, t_ms + 1.0)):
            vf = rs.software_video_frame()
            vf.pixels, vf.bpp, vf.stride, vf.timestamp, vf.domain, vf.frame_number = pixels, bpp, bpp * W_SYN, t, gt, i
            vf.profile = prof.as_video_stream_profile()
            if sensor is depth_s:
                vf.depth_units = 0.001
            sensor.on_video_frame(vf)
        time.sleep(0.002)
    for s in sensors.values():
        s.stop()
        s.close()
    del rec, sensors
    return path


def _expected_accel_z(i: int) -> float:
    # mean over [t - 50 ms, t]: frame 0 sees its own 7 samples (k = 0..6, z 0..0.6); later
    # frames also the previous frame's last three (k = 4, 5, 6: 46.3, 41.3, 36.3 ms before)
    return 0.3 if i == 0 else (2.1 + 1.5) / 10


@pytest.mark.parametrize("slow_consumer", [False, True], ids=["fast", "slow"])
def test_synthetic_recording_every_frame_with_its_colour_and_accel(synthetic_recording, slow_consumer):
    with RealSenseLiveReader(RAW, str(synthetic_recording)) as reader:
        d = reader.describe()
        assert d["has_imu"] and d["has_accel"] and d["has_color"]
        frames = []
        for f in reader.frames():
            frames.append(f)
            if slow_consumer:
                time.sleep(0.01)  # playback waits for the consumer: nothing is dropped
        assert reader.describe()["dropped_frames"] == 0
    assert len(frames) == N_SYN
    for i, f in enumerate(frames):
        assert f.index == i
        assert f.timestamp == pytest.approx(1.0 + i / 30.0, abs=1e-6)
        assert np.array_equal(np.rint(f.depth_m / 0.001).astype(np.uint16), _synthetic_depth(i))
        assert f.color is not None and f.color.shape == (H_SYN, W_SYN, 3) and np.all(f.color == i)
        assert f.accel_cam == pytest.approx([9.81, 0.0, _expected_accel_z(i)], abs=1e-5)


def test_synthetic_recording_thinned_to_10_hz(synthetic_recording):
    items = _play(synthetic_recording, min_period_s=0.1)
    used = [x for x in items if not isinstance(x, Thinned)]
    assert len(items) == N_SYN
    assert [f.index for f in used] == list(range(0, N_SYN, 3))
    assert all(f.color is not None and np.all(f.color == f.index) for f in used)


def test_accel_is_rotated_into_the_depth_frame(synthetic_recording):
    with RealSenseLiveReader(RAW, str(synthetic_recording)) as reader:
        # the recording has no accel-to-depth extrinsics: identity; substitute a rotation
        assert np.array_equal(reader._R_depth_accel, np.eye(3))
        R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        reader._R_depth_accel = R
        f = next(reader.frames())
    assert f.accel_cam == pytest.approx(R @ [9.81, 0.0, 0.3], abs=1e-5)


def test_rotation_from_extrinsics_follows_librealsense():
    ext = rs.extrinsics()
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    ext.rotation = list(R.T.reshape(-1))  # librealsense stores it column-major
    ext.translation = [0.01, -0.02, 0.03]
    p = [0.4, -1.1, 2.5]
    np.testing.assert_allclose(rotation_from_extrinsics(ext), R, atol=1e-7)
    np.testing.assert_allclose(
        rotation_from_extrinsics(ext) @ p + ext.translation, rs.rs2_transform_point_to_point(ext, p), atol=1e-6
    )
