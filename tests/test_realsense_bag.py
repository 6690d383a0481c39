"""RealSenseBagReader on real librealsense bags, on small synthetic ones, and on bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore

from evland3d.errors import FrameError, SourceError
from evland3d.io.realsense_bag import RealSenseBagReader

DATA = Path(__file__).parent / "data" / "real"
D435_BAG = DATA / "librealsense" / "single_depth_color_640x480.bag"
REPACKED_BAG = DATA / "pcl_grabber_sequence" / "grabber_sequence_repacked_rs.bag"
REPACKED_PNGS = [DATA / "pcl_grabber_sequence" / f"{i:04d}_depth_mm.png" for i in range(3)]

TS = get_typestore(Stores.ROS1_NOETIC)
T = TS.types


# --------------------------------------------------------------------------- #
# Real recordings
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def d435():
    with RealSenseBagReader(str(D435_BAG)) as reader:
        yield reader


@pytest.fixture(scope="module")
def repacked():
    with RealSenseBagReader(str(REPACKED_BAG)) as reader:
        yield reader


def test_d435_has_exactly_two_depth_frames_with_depth_intrinsics(d435):
    assert len(d435) == 2
    k = d435.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert k.fx == pytest.approx(390.431, abs=1e-3)
    assert k.fy == pytest.approx(390.431, abs=1e-3)
    assert k.cx == pytest.approx(331.388, abs=1e-3)
    assert k.cy == pytest.approx(242.187, abs=1e-3)
    assert d435.depth_unit == pytest.approx(0.001, rel=1e-6)


def test_d435_describe(d435):
    info = d435.describe()
    assert info["path"] == str(D435_BAG)
    assert info["frames"] == 2
    assert info["intrinsics"]["fx"] == pytest.approx(390.431, abs=1e-3)
    assert info["depth_unit"] == pytest.approx(0.001)
    assert info["depth_unit_source"] == "option"
    assert info["streams"] == ["Color_0", "Depth_0"]
    assert info["has_imu"] is False
    assert info["device"] == "Intel RealSense D435"
    assert info["duration_s"] == pytest.approx(0.166676, abs=1e-6)  # header stamps, 6 fps


def test_d435_frames(d435):
    stamps = [360.815089, 360.981765]  # device hardware clock, from the message headers
    for i in range(2):
        f = d435.read(i)
        assert (f.index, f.source) == (i, str(D435_BAG))
        assert f.timestamp == pytest.approx(stamps[i], abs=1e-6)
        assert f.depth_m.shape == (480, 640) and f.depth_m.dtype == np.float32
        valid = f.depth_m[f.depth_m > 0]
        assert 0.05 < (f.depth_m == 0).mean() < 0.10  # holes stay 0
        assert 0.33 < valid.min() < 0.35 and 3.0 < valid.max() < 3.2  # office corner, 0.34-3.2 m
        assert f.points is None and f.T_world_cam is None and f.accel_cam is None
        assert f.intrinsics == d435.intrinsics
        # the bag's only colour frame is 101.6 ms (header) / 54.4 ms (bag time) from depth frame 0
        assert f.color is None


def test_d435_depth_is_counts_times_unit(d435):
    counts = d435.read_depth_counts(1)
    assert counts.dtype == np.uint16
    np.testing.assert_array_equal(d435.read(1).depth_m, counts.astype(np.float32) * np.float32(0.001))


def test_repacked_bag_matches_png_frames_pixel_for_pixel(repacked):
    assert len(repacked) == 3
    k = repacked.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == (525.0, 525.0, 320.0, 240.0)
    for i in (2, 0, 1):  # any order
        png = cv2.imread(str(REPACKED_PNGS[i]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (480, 640)
        np.testing.assert_array_equal(repacked.read_depth_counts(i), png)
        frame = repacked.read(i)
        np.testing.assert_array_equal(frame.depth_m, png.astype(np.float32) * np.float32(0.001))
        assert frame.timestamp == pytest.approx(0.25 * i + 1e-6, abs=1e-9)
        assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8


def test_reads_are_repeatable(repacked):
    a = repacked.read(1)
    a.depth_m[:] = -1  # a caller scribbling on its frame changes nothing for the next read
    a.color[:] = 0
    b = repacked.read(1)
    np.testing.assert_array_equal(b.depth_m, repacked.read(1).depth_m)
    assert b.depth_m.min() >= 0 and b.color.any()


def test_index_out_of_range(d435):
    with pytest.raises(IndexError):
        d435.read(2)
    with pytest.raises(IndexError):
        d435.read(-1)


# --------------------------------------------------------------------------- #
# Synthetic librealsense-layout bags
# --------------------------------------------------------------------------- #

W, H = 8, 6
PREFIX = "/device_0/sensor_0"


def _header(stamp_s: float, seq: int = 0):
    sec, nsec = divmod(round(stamp_s * 1e9), 10**9)
    return T["std_msgs/msg/Header"](
        seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="0"
    )


def _image(stamp_s, pixels: np.ndarray, encoding: str):
    data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
    h, w = pixels.shape[:2]
    return T["sensor_msgs/msg/Image"](
        header=_header(stamp_s),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=data.size // h,
        data=data,
    )


def _camera_info(w, h, fx, fy, cx, cy):
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(0.0),
        height=h,
        width=w,
        distortion_model="Brown Conrady",
        D=np.zeros(5),
        K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
        R=np.eye(3).reshape(-1),
        P=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def _transform(quat_xyzw=(0.0, 0.0, 0.0, 1.0)):
    x, y, z, w = quat_xyzw
    return T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=0.01, y=0.0, z=0.0),
        rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


def _imu(stamp_s, accel):
    v3 = T["geometry_msgs/msg/Vector3"]
    return T["sensor_msgs/msg/Imu"](
        header=_header(stamp_s),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
        orientation_covariance=np.zeros(9),
        angular_velocity=v3(x=0, y=0, z=0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=v3(x=accel[0], y=accel[1], z=accel[2]),
        linear_acceleration_covariance=np.zeros(9),
    )


def write_rs_bag(
    path: Path,
    depth,
    color=(),
    accel=(),
    depth_unit=0.001,
    accel_quat=None,
    compression=None,
    bag_offset_s=-9.0,
    accel_clock_offset_s=0.0,
):
    """A minimal librealsense-layout bag.

    depth: [(stamp_s, (H, W) uint16)], color: [(stamp_s, (H, W, 3) uint8, encoding)],
    accel: [(stamp_s, (3,) m/s^2)]; bag time = stamp + bag_offset_s.
    """
    w = Writer(path)
    if compression:
        w.set_compression(compression)
    with w:

        def put(topic, msgtype, t_s, msg):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS)
            w.write(conns[topic], max(1, round(t_s * 1e9)), TS.serialize_ros1(msg, msgtype))

        conns = {}
        put("/file_version", "std_msgs/msg/UInt32", 1e-9, T["std_msgs/msg/UInt32"](data=3))
        put(
            f"{PREFIX}/Depth_0/info/camera_info",
            "sensor_msgs/msg/CameraInfo",
            1e-9,
            _camera_info(W, H, 100.0, 101.0, 3.5, 2.5),
        )
        if depth_unit is not None:
            put(
                f"{PREFIX}/option/Depth Units/value",
                "std_msgs/msg/Float32",
                1e-9,
                T["std_msgs/msg/Float32"](data=depth_unit),
            )
        put(f"{PREFIX}/Depth_0/tf/0", "geometry_msgs/msg/Transform", 1e-9, _transform())
        if accel_quat is not None:
            put("/device_0/sensor_2/Accel_0/tf/0", "geometry_msgs/msg/Transform", 1e-9, _transform(accel_quat))
        events = [(t, 0, "depth", (t, px)) for t, px in depth]
        events += [(t, 1, "color", (t, px, enc)) for t, px, enc in color]
        events += [(t, 2, "accel", (t, a)) for t, a in accel]
        for t, _, kind, item in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == "depth":
                put(
                    f"{PREFIX}/Depth_0/image/data",
                    "sensor_msgs/msg/Image",
                    t + bag_offset_s,
                    _image(t, item[1], "mono16"),
                )
            elif kind == "color":
                put(
                    "/device_0/sensor_1/Color_0/image/data",
                    "sensor_msgs/msg/Image",
                    t + bag_offset_s,
                    _image(t, item[1], item[2]),
                )
            else:
                put(
                    "/device_0/sensor_2/Accel_0/imu/data",
                    "sensor_msgs/msg/Imu",
                    t + bag_offset_s,
                    _imu(t + accel_clock_offset_s, item[1]),
                )
    return path


def _depth_px(i):
    return (np.arange(W * H, dtype=np.uint16).reshape(H, W) + 100 * i).astype(np.uint16)


DEPTH = [(10.0 + 0.1 * i, _depth_px(i)) for i in range(3)]
# 100 Hz accel, stamps offset 5 ms from the depth stamps: no sample on a window edge
ACCEL = [(9.905 + 0.01 * k, np.array([k, -2.0 * k, 9.81])) for k in range(41)]


def _expected_accel_mean(t):
    return np.mean([a for s, a in ACCEL if abs(s - t) <= 0.05], axis=0)


@pytest.mark.parametrize(
    "compression", [None, Writer.CompressionFormat.LZ4, Writer.CompressionFormat.BZ2], ids=["none", "lz4", "bz2"]
)
def test_synthetic_bag_depth_unit_timestamps_and_compression(tmp_path, compression):
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, depth_unit=0.0001, compression=compression)
    with RealSenseBagReader(str(path)) as r:
        assert len(r) == 3
        assert r.intrinsics.fx == 100.0 and r.intrinsics.fy == 101.0
        assert r.depth_unit == pytest.approx(1e-4)
        for i, (stamp, px) in enumerate(DEPTH):
            f = r.read(i)
            assert f.timestamp == pytest.approx(stamp, abs=1e-9)
            np.testing.assert_array_equal(f.depth_m, px.astype(np.float32) * np.float32(1e-4))
            assert f.color is None and f.accel_cam is None
        assert r.describe()["duration_s"] == pytest.approx(0.2)


def test_missing_depth_units_defaults_to_a_millimetre(tmp_path):
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, depth_unit=None)
    with RealSenseBagReader(str(path)) as r:
        assert r.depth_unit == 0.001
        assert r.describe()["depth_unit_source"] == "default"


def test_colour_nearest_within_50ms_converted_to_rgb(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 1, 2, 3  # B, G, R
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 7
    color = [(10.03, bgr, "bgr8"), (10.24, rgb, "rgb8")]  # 30 ms from frame 0, 40 ms from frame 2
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, color=color)
    with RealSenseBagReader(str(path)) as r:
        c0, c1, c2 = (r.read(i).color for i in range(3))
    assert c0.shape == (4, 5, 3) and c0.dtype == np.uint8
    assert tuple(c0[0, 0]) == (3, 2, 1)  # RGB order
    assert c1 is None  # nearest colour 70 ms away
    assert tuple(c2[0, 0]) == (7, 0, 0)


def test_accel_mean_in_window_rotated_into_depth_frame(tmp_path):
    # accel frame rotated +90 deg about z from the reference (depth) frame: p_accel = Rz p_depth
    q = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, accel=ACCEL, accel_quat=q)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    with RealSenseBagReader(str(path)) as r:
        assert r.describe()["has_imu"] is True
        for i, (t, _) in enumerate(DEPTH):
            a = r.read(i).accel_cam
            assert a.shape == (3,) and a.dtype == np.float64
            np.testing.assert_allclose(a, rz.T @ _expected_accel_mean(t), atol=1e-9)


def test_accel_without_extrinsics_is_taken_in_depth_axes(tmp_path):
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, accel=ACCEL)
    with RealSenseBagReader(str(path)) as r:
        np.testing.assert_allclose(r.read(1).accel_cam, _expected_accel_mean(DEPTH[1][0]), atol=1e-9)


def test_accel_on_another_clock_is_matched_on_bag_time(tmp_path):
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, accel=ACCEL, accel_clock_offset_s=5000.0)
    with RealSenseBagReader(str(path)) as r:
        np.testing.assert_allclose(r.read(2).accel_cam, _expected_accel_mean(DEPTH[2][0]), atol=1e-9)


def test_no_accel_sample_near_a_frame_gives_none(tmp_path):
    path = write_rs_bag(tmp_path / "s.bag", DEPTH, accel=[(9.0, np.array([0.0, -9.81, 0.0]))])
    with RealSenseBagReader(str(path)) as r:
        assert r.read(0).accel_cam is None


def test_undecodable_depth_message_is_a_frame_error_and_not_dropped(tmp_path):
    bad = np.zeros((H, W + 1), np.uint16)  # size disagrees with camera_info
    depth = [DEPTH[0], (DEPTH[1][0], bad), DEPTH[2]]
    path = write_rs_bag(tmp_path / "broken.bag", depth)
    with RealSenseBagReader(str(path)) as r:
        assert len(r) == 3
        r.read(0)
        with pytest.raises(FrameError) as err:
            r.read(1)
        assert "broken.bag" in str(err.value) and "frame 1" in str(err.value)
        np.testing.assert_array_equal(r.read_depth_counts(2), DEPTH[2][1])


def test_corrupt_compressed_chunk_is_a_frame_error(tmp_path):
    data = bytearray(D435_BAG.read_bytes())
    data[800_000:800_400] = bytes(400)  # inside the LZ4 chunk holding depth frame 1
    path = tmp_path / "corrupt.bag"
    path.write_bytes(bytes(data))
    with RealSenseBagReader(str(path)) as r:
        assert len(r) == 2
        r.read(0)
        with pytest.raises(FrameError, match="corrupt.bag.*frame 1"):
            r.read(1)


# --------------------------------------------------------------------------- #
# Bad input: one-line SourceError naming the file
# --------------------------------------------------------------------------- #


def _no_depth_bag(path):
    with Writer(path) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS)
        w.write(conn, 1, TS.serialize_ros1(T["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String"))


def _plain_ros_depth_bag(path):
    with Writer(path) as w:
        conn = w.add_connection("/camera/depth", "sensor_msgs/msg/Image", typestore=TS)
        msg = _image(1.0, np.ones((H, W), np.uint16), "16UC1")
        w.write(conn, 10**9, TS.serialize_ros1(msg, "sensor_msgs/msg/Image"))


def _colour_only_rs_bag(path):
    with Writer(path) as w:
        conn = w.add_connection("/device_0/sensor_1/Color_0/image/data", "sensor_msgs/msg/Image", typestore=TS)
        msg = _image(1.0, np.zeros((H, W, 3), np.uint8), "rgb8")
        w.write(conn, 10**9, TS.serialize_ros1(msg, "sensor_msgs/msg/Image"))


def _no_camera_info_bag(path):
    with Writer(path) as w:
        conn = w.add_connection(f"{PREFIX}/Depth_0/image/data", "sensor_msgs/msg/Image", typestore=TS)
        w.write(conn, 10**9, TS.serialize_ros1(_image(1.0, _depth_px(0), "mono16"), "sensor_msgs/msg/Image"))


def _truncated(fraction):
    def make(path):
        data = D435_BAG.read_bytes()
        path.write_bytes(data[: int(len(data) * fraction)])

    return make


BAD_INPUTS = {
    "missing": (lambda p: None, "does not exist"),
    "truncated_half": (_truncated(0.5), "truncated"),
    "truncated_tail": (lambda p: p.write_bytes(D435_BAG.read_bytes()[:-100]), "truncated"),
    "truncated_magic": (lambda p: p.write_bytes(b"#ROSBAG"), "truncated"),
    "no_depth_stream": (_no_depth_bag, "not a librealsense recording"),
    "plain_ros_image_bag": (_plain_ros_depth_bag, "not a librealsense recording"),
    "colour_only_rs_bag": (_colour_only_rs_bag, "without a depth stream"),
    "no_camera_info": (_no_camera_info_bag, "camera_info"),
    "text_file": (lambda p: p.write_text("this is not a bag\n" * 10), "not a ROS bag"),
    "empty_file": (lambda p: p.write_bytes(b""), "empty"),
    "directory": (lambda p: p.mkdir(), "directory"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_source_error_naming_the_file(tmp_path, case):
    make, problem = BAD_INPUTS[case]
    path = tmp_path / f"{case}.bag"
    make(path)
    with pytest.raises(SourceError) as err:
        RealSenseBagReader(str(path))
    text = str(err.value)
    assert text.startswith(str(path) + ": ")
    assert problem in text
    assert "\n" not in text
    assert err.value.__cause__ is None  # no rosbags/struct traceback chained to it


def test_plain_ros_bag_error_names_its_image_topic(tmp_path):
    path = tmp_path / "plain.bag"
    _plain_ros_depth_bag(path)
    with pytest.raises(SourceError, match="/camera/depth"):
        RealSenseBagReader(str(path))
