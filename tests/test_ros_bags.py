"""ROS bags of standard messages (ROS 1 .bag, ROS 2 sqlite3 and MCAP): known truth, real containers, bad input.

The three bags are written (by ``RosBagRecorder``) from the frames of one simulated
TUM recording, each with another depth encoding and pose source, so every frame's
truth is the TUM frame: depth, pose, gravity, colour, and the site ``process`` picks.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scenario_helpers import process

from evland3d.errors import FrameError, SourceError
from evland3d.io.registry import open_source
from evland3d.io.ros_bag_reader import RosBagReader
from evland3d.io.ros_messages import decode_compressed_depth
from evland3d.io.rosbag import Ros2Bag
from evland3d.io.rosbag_writer import RosBagRecorder, write_rosbag_from_reader
from evland3d.sim import scenes
from evland3d.sim.depth_camera import DepthCamera, NoiseModel
from evland3d.sim.recording import hover_poses, record_sequence
from evland3d.types import CameraIntrinsics

CONTAINERS = Path(__file__).parent / "data" / "ros2_bag_containers"
K_SMALL = CameraIntrinsics(320, 240, 195.0, 195.0, 160.0, 120.0)
N_FRAMES = 8
# (file name, container, depth encoding, pose source): each bag differs in all three
BAGS = [
    ("flight.bag", "ros1", "16UC1", "odometry"),
    ("flight_sqlite3", "sqlite3", "32FC1", "tf"),
    ("flight_mcap", "mcap", "compressedDepth", "pose"),
]
TS2 = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A TUM recording of a hover over boxes (with accelerometer) and its three bag copies."""
    root = tmp_path_factory.mktemp("ros_flight")
    scene = scenes.flat_floor_with_boxes(seed=0, n_boxes=10)
    tum = record_sequence(
        scene,
        DepthCamera(K_SMALL, NoiseModel()),
        hover_poses(0.0, 0.0, 4.0, N_FRAMES, drift_m=0.05, seed=0),
        root / "tum",
        seed=0,
        write_accel=True,
    )
    bags = {}
    for name, fmt, enc, pose in BAGS:
        with open_source(str(tum), load_color=True) as reader:
            bags[name] = write_rosbag_from_reader(reader, root / name, fmt=fmt, depth_encoding=enc, pose=pose)
    return tum, bags


@pytest.mark.parametrize("name", [b[0] for b in BAGS])
def test_every_frame_reads_as_its_tum_copy(flight, name):
    tum, bags = flight
    with open_source(str(tum), load_color=True) as ref, open_source(str(bags[name]), load_color=True) as bag:
        assert isinstance(bag, RosBagReader) and len(bag) == len(ref) == N_FRAMES
        for i in range(N_FRAMES):
            f, g = bag.read(i), ref.read(i)
            assert f.timestamp == pytest.approx(g.timestamp, abs=1e-9)
            assert f.intrinsics == g.intrinsics == K_SMALL
            np.testing.assert_array_equal(f.depth_m, g.depth_m)  # no return stays 0
            np.testing.assert_allclose(f.T_world_cam, g.T_world_cam, atol=1e-9)  # through odometry+tf / tf / pose
            np.testing.assert_allclose(f.accel_cam, g.accel_cam, atol=1e-9)  # IMU frame rotated back by tf_static
            np.testing.assert_array_equal(f.color, g.color)


@pytest.mark.slow
@pytest.mark.parametrize("name", [b[0] for b in BAGS])
def test_each_bag_processes_to_the_same_site_as_the_tum_copy(flight, tmp_path, name):
    tum, bags = flight
    d_tum, frames_tum = process(tum, tmp_path / "tum")
    d_bag, frames_bag = process(bags[name], tmp_path / "bag")
    assert d_tum["status"] == "selected"
    for key in ("status", "frame_index", "timestamp", "site", "frames_processed"):
        assert d_bag[key] == d_tum[key]
    assert [f["best"] for f in frames_bag] == [f["best"] for f in frames_tum]


def test_topics_found_and_described(flight):
    _, bags = flight
    want = {
        "flight.bag": ("ROS 1 bag (rosbag1)", "/camera/depth/image_rect_raw", "16UC1 (mm)", "/odom"),
        "flight_sqlite3": ("ROS 2 bag (sqlite3)", "/camera/depth/image_rect_raw", "32FC1 (m)", "/tf"),
        "flight_mcap": (
            "ROS 2 bag (mcap)",
            "/camera/depth/image_rect_raw/compressedDepth",
            "compressedDepth png",
            "/pose",
        ),
    }
    for name, (fmt, depth, enc, pose) in want.items():
        with open_source(str(bags[name])) as r:
            info = r.describe()
        assert (info["format"], info["depth_topic"], info["depth_encoding"], info["pose_topic"]) == (
            fmt,
            depth,
            enc,
            pose,
        )
        assert info["info_topic"] == "/camera/depth/camera_info" and info["imu_topic"] == "/camera/imu"
        assert info["distortion"]["model"] == "plumb_bob" and info["frames"] == N_FRAMES
        assert info["has_poses"] and info["has_imu"] and info["time_base"] == "header stamp"


def test_a_single_db3_or_mcap_file_opens_too(flight):
    _, bags = flight
    for name in ("flight_sqlite3", "flight_mcap"):
        (storage,) = [p for p in bags[name].iterdir() if p.suffix in (".db3", ".mcap")]
        with open_source(str(storage)) as r:
            assert len(r) == N_FRAMES and r.read(3).T_world_cam is not None


def test_topic_overrides_come_from_the_io_config(flight, tmp_path):
    from evland3d.config import load_config

    _, bags = flight
    cfg = load_config(overrides=["io.pose_topic=/tf"])  # the ROS 1 bag has /odom but no /tf: refused, named
    with pytest.raises(SourceError, match="io.pose_topic=/tf but the bag has no"):
        open_source(str(bags["flight.bag"]), io_cfg=cfg.io)
    cfg = load_config(overrides=["io.imu_topic=/camera/depth/camera_info"])
    with pytest.raises(SourceError, match="is a sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Imu"):
        open_source(str(bags["flight_mcap"]), io_cfg=cfg.io)
    cfg = load_config(overrides=["io.depth_topic=/camera/color/image_raw"])
    with pytest.raises(SourceError, match="encoding 'rgb8' is not depth"):
        open_source(str(bags["flight_sqlite3"]), io_cfg=cfg.io)


# --------------------------------------------------------------------------- #
# Real containers from ros2/rosbag2 (Apache-2.0, see tests/data/ros2_bag_containers)
# --------------------------------------------------------------------------- #


@pytest.fixture()
def containers(tmp_path):
    """A copy (sqlite3 writes -shm/-wal files beside a bag it opens)."""
    shutil.copytree(CONTAINERS, tmp_path / "c")
    return tmp_path / "c"


@pytest.mark.parametrize("name", ["mcap_talker", "sqlite3_talker"])
def test_real_talker_bags_open_and_their_messages_decode(containers, name):
    bag = Ros2Bag(str(containers / name))
    try:
        entries, msgs = bag.messages("/topic")
        assert [m.data for m in msgs] == [f"Hello, world! {k}" for k in range(10)]
        assert len(bag.entries["/rosout"]) == 10
        assert bag.storage == name.split("_")[0]
    finally:
        bag.close()


@pytest.mark.parametrize(
    "name, listed",
    [
        ("mcap_talker", "/topic"),
        ("sqlite3_talker", "/topic"),
        ("mcap_cdr_test", "/array_topic"),
        ("empty_bag", "/rosout"),
    ],
)
def test_real_bags_without_depth_end_in_one_line_naming_the_bag(containers, name, listed):
    path = containers / name
    with pytest.raises(SourceError) as err:
        open_source(str(path))
    text = str(err.value)
    assert text.startswith(f"{path}: no depth image topic") and listed in text and "\n" not in text
    assert err.value.__cause__ is None


def test_real_bag_with_a_string_topic_as_depth_names_its_type(containers):
    from evland3d.config import load_config

    cfg = load_config(overrides=["io.depth_topic=/topic"])
    with pytest.raises(SourceError, match="io.depth_topic=/topic is a std_msgs/msg/String"):
        open_source(str(containers / "mcap_talker"), io_cfg=cfg.io)


# --------------------------------------------------------------------------- #
# Bad input and encodings
# --------------------------------------------------------------------------- #


def _ros2_bag(path: Path, topics: dict, storage=StoragePlugin.SQLITE3) -> Path:
    """topics: {topic: (msgtype, [(stamp_s, msg)])}, written as a ROS 2 bag (bag time = stamp)."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        for topic, (msgtype, msgs) in topics.items():
            conn = w.add_connection(topic, msgtype, typestore=TS2)
            for t, msg in msgs:
                w.write(conn, int(round(t * 1e9)), TS2.serialize_cdr(msg, msgtype))
    return path


def _header(t, frame="cam"):
    sec, nsec = divmod(int(round(t * 1e9)), 10**9)
    return TS2.types["std_msgs/msg/Header"](
        stamp=TS2.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )


def _depth_image(t, px: np.ndarray, encoding="16UC1", frame="cam"):
    data = np.ascontiguousarray(px).view(np.uint8).reshape(-1)
    return TS2.types["sensor_msgs/msg/Image"](
        header=_header(t, frame),
        height=px.shape[0],
        width=px.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=data.size // px.shape[0],
        data=data,
    )


def _info(t, w=8, h=6, frame="cam", fx=10.0):
    roi = TS2.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return TS2.types["sensor_msgs/msg/CameraInfo"](
        header=_header(t, frame),
        height=h,
        width=w,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0, 4, 0, fx, 3, 0, 0, 1]),
        r=np.eye(3).ravel(),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


PX = np.arange(48, dtype=np.uint16).reshape(6, 8) + 1000
IMG, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"


def test_two_depth_topics_are_one_error_line_listing_both_until_one_is_chosen(tmp_path):
    path = _ros2_bag(
        tmp_path / "two",
        {
            "/a/depth/image_raw": (IMG, [(1.0, _depth_image(1.0, PX))]),
            "/b/depth/image_raw": (IMG, [(1.0, _depth_image(1.0, PX))]),
            "/a/depth/camera_info": (INFO, [(1.0, _info(1.0))]),
        },
    )
    with pytest.raises(SourceError) as err:
        open_source(str(path))
    assert "several depth image topics (/a/depth/image_raw, /b/depth/image_raw)" in str(err.value)
    assert "io.depth_topic" in str(err.value) and "\n" not in str(err.value)
    r = RosBagReader(str(path), depth_topic="/b/depth/image_raw")
    assert r.topics.info == "/a/depth/camera_info"  # the only CameraInfo
    np.testing.assert_array_equal(r.read(0).depth_m, PX / np.float32(1000))


def test_missing_camera_info_is_one_error_line(tmp_path):
    path = _ros2_bag(tmp_path / "noinfo", {"/d/image_raw": (IMG, [(1.0, _depth_image(1.0, PX))])})
    with pytest.raises(SourceError, match=r"no sensor_msgs/CameraInfo topic for the depth image /d/image_raw"):
        open_source(str(path))


def test_32fc1_no_return_is_zero_and_a_bad_frame_is_skipped_and_counted(tmp_path):
    good = np.full((6, 8), 2.5, np.float32)
    good[0, :3] = (np.nan, np.inf, -1.0)
    wrong_size = np.ones((6, 9), np.float32)
    msgs = [
        (1.0, _depth_image(1.0, good, "32FC1")),
        (1.1, _depth_image(1.1, wrong_size, "32FC1")),
        (1.2, _depth_image(1.2, good, "32FC1")),
    ]
    path = _ros2_bag(
        tmp_path / "f",
        {"/d/image_raw": (IMG, msgs), "/d/camera_info": (INFO, [(1.0, _info(1.0))])},
        storage=StoragePlugin.MCAP,
    )
    with open_source(str(path)) as r:
        items = list(r.frames())
    assert [type(x).__name__ for x in items] == ["Frame", "FrameError", "Frame"]
    assert "frame 1" in str(items[1]) and "9x6, camera_info says 8x6" in str(items[1])
    d = items[0].depth_m
    assert d.dtype == np.float32 and (d[0, :3] == 0).all() and (d[1:] == 2.5).all()


def test_compressed_depth_header_and_inverse_depth_decoding():
    # 16UC1: the 12-byte ConfigHeader, then a PNG of millimetres
    png = cv2.imencode(".png", PX)[1].tobytes()
    header = np.array([0], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()
    np.testing.assert_array_equal(
        decode_compressed_depth("16UC1; compressedDepth png", header + png, (8, 6)), PX / np.float32(1000)
    )
    # 32FC1: PNG of quantised inverse depth v = A / d + B (compressed_depth_image_transport's codec)
    a, b = 100.0, 10.0
    depth = np.full((6, 8), 4.0, np.float32)
    v = np.round(a / depth + b).astype(np.uint16)
    v[0, 0] = 0  # no return
    header = np.array([0], "<i4").tobytes() + np.array([a, b], "<f4").tobytes()
    out = decode_compressed_depth("32FC1; compressedDepth", header + cv2.imencode(".png", v)[1].tobytes(), (8, 6))
    assert out[0, 0] == 0 and np.allclose(out.ravel()[1:], a / (35 - b))
    with pytest.raises(ValueError, match="RVL"):
        decode_compressed_depth("16UC1; compressedDepth rvl", header, (8, 6))
    with pytest.raises(ValueError, match="camera_info says 9x6"):
        decode_compressed_depth("16UC1; compressedDepth png", header + png, (9, 6))


def test_jpeg_compressed_image_is_not_taken_for_depth(tmp_path):
    jpeg = cv2.imencode(".jpg", np.zeros((6, 8), np.uint8))[1]
    msg = TS2.types["sensor_msgs/msg/CompressedImage"](header=_header(1.0), format="jpeg", data=jpeg.reshape(-1))
    path = _ros2_bag(tmp_path / "j", {"/c/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", [(1.0, msg)])})
    with pytest.raises(SourceError, match="no depth image topic.*image topics: /c/image_raw/compressed"):
        open_source(str(path))


@pytest.mark.parametrize("name", [b[0] for b in BAGS])
def test_truncated_bags_end_in_one_line_or_skipped_frames(flight, tmp_path, name):
    _, bags = flight
    src = bags[name]
    files = [src] if src.is_file() else [p for p in src.iterdir() if p.suffix in (".db3", ".mcap")]
    target = tmp_path / name
    if src.is_dir():
        shutil.copytree(src, target)
    data = files[0].read_bytes()
    cut = target if src.is_file() else target / files[0].name
    cut.write_bytes(data[: len(data) * 2 // 3])
    try:
        reader = open_source(str(target))
    except SourceError as exc:
        assert str(exc).startswith(str(target)) and "\n" not in str(exc) and exc.__cause__ is None
        return
    with reader:
        items = list(reader.frames())
    frames = [x for x in items if not isinstance(x, FrameError)]
    assert len(items) <= N_FRAMES and all(x.depth_m is not None for x in frames)
    assert all("\n" not in str(x) for x in items if isinstance(x, FrameError))


def test_the_writer_refuses_unknown_options(tmp_path):
    with pytest.raises(ValueError, match="fmt"):
        RosBagRecorder(tmp_path / "x", K_SMALL, fmt="ros3")
    with pytest.raises(ValueError, match="pose"):
        RosBagRecorder(tmp_path / "x", K_SMALL, pose="gps")


def test_recorder_for_writes_a_flight_that_process_reads(tmp_path):
    """What simulate --record uses: the TUM recorder's interface, here writing an MCAP bag."""
    from evland3d.sim.depth_camera import look_down_pose
    from evland3d.sim.recording import recorder_for

    rec = recorder_for(tmp_path / "rec", K_SMALL, fmt="mcap")
    depth = np.full((K_SMALL.height, K_SMALL.width), 3.0, np.float32)
    for i in range(3):
        rec.add(1000.0 + 0.1 * i, depth, None, look_down_pose(0.1 * i, 0.0, 3.0), np.array([0.0, 0.0, -9.81]))
    rec.close()
    with open_source(str(tmp_path / "rec")) as r:
        assert r.describe()["format"] == "ROS 2 bag (mcap)" and len(r) == 3
        f = r.read(2)
    np.testing.assert_allclose(f.T_world_cam, look_down_pose(0.2, 0.0, 3.0), atol=1e-9)
    assert (f.depth_m == 3.0).all()


def test_cli_process_of_a_bag_without_depth_exits_2_with_one_line(containers, capsys):
    from evland3d.cli import main

    assert main(["process", str(containers / "sqlite3_talker"), "--out", str(containers / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"evland3d: error: {containers / 'sqlite3_talker'}: no depth image topic (sensor_msgs/Image "
        "16UC1 or 32FC1, or a compressedDepth png CompressedImage); its topics: /parameter_events, "
        "/rosout, /topic"
    ]


# --------------------------------------------------------------------------- #
# Frames that must be linked: another camera's CameraInfo, a pose source or an
# IMU that no tf links to the depth camera; a metadata.yaml too large to parse
# --------------------------------------------------------------------------- #

DEPTH_T, INFO_T, COLOR_INFO_T = "/camera/depth/image_rect_raw", "/camera/depth/camera_info", "/camera/color/camera_info"
ALIGNED_T = "/camera/aligned_depth_to_color/image_raw"
D_FRAME, C_FRAME = "camera_depth_optical_frame", "camera_color_optical_frame"
K_TINY = CameraIntrinsics(16, 12, 20.0, 20.0, 8.0, 6.0)


def _camera_bag(path: Path, depth_topic: str, depth_frame: str, infos: dict[str, str]) -> Path:
    """One depth image in ``depth_frame``; ``infos``: {CameraInfo topic: its frame_id}, fx 12 (the default 10)."""
    topics = {depth_topic: (IMG, [(1.0, _depth_image(1.0, PX, frame=depth_frame))])}
    topics.update({t: (INFO, [(1.0, _info(1.0, frame=f, fx=12.0))]) for t, f in infos.items()})
    return _ros2_bag(path, topics)


@pytest.mark.parametrize(
    "depth_topic, infos",
    [
        (DEPTH_T, {COLOR_INFO_T: C_FRAME}),  # the only CameraInfo is the colour camera's (was used, the site moved)
        (DEPTH_T, {INFO_T: C_FRAME}),  # the depth image's sibling topic holds the colour camera's model
        (DEPTH_T, {INFO_T: C_FRAME, COLOR_INFO_T: C_FRAME}),
        ("/cam/depth", {"/cam/info": "/" + C_FRAME}),  # a ROS 1 frame_id with its leading '/'
    ],
)
def test_a_camera_info_of_another_frame_is_refused_naming_both_frames(tmp_path, depth_topic, infos):
    path = _camera_bag(tmp_path / "b", depth_topic, D_FRAME, infos)
    with pytest.raises(SourceError) as err:
        open_source(str(path))
    text = str(err.value)
    assert text.startswith(f"{path}: the CameraInfo on /") and "\n" not in text, text
    assert f"of frame '{C_FRAME}', the depth image on {depth_topic} of frame '{D_FRAME}'" in text
    assert "io.info_topic" in text


@pytest.mark.parametrize(
    "depth_topic, depth_frame, infos, chosen",
    [
        (DEPTH_T, D_FRAME, {INFO_T: D_FRAME, COLOR_INFO_T: C_FRAME}, INFO_T),  # realsense-ros: the sibling
        (ALIGNED_T, C_FRAME, {INFO_T: D_FRAME, COLOR_INFO_T: C_FRAME}, COLOR_INFO_T),  # aligned: its frame's
        ("/cam/depth", "/" + D_FRAME, {"/cam/info": D_FRAME}, "/cam/info"),  # the leading '/' is the same frame
        (DEPTH_T, "", {COLOR_INFO_T: C_FRAME}, COLOR_INFO_T),  # nothing to compare: the only one, as before
        (DEPTH_T, D_FRAME, {COLOR_INFO_T: ""}, COLOR_INFO_T),
    ],
)
def test_the_camera_info_of_the_depth_images_frame_is_taken(tmp_path, depth_topic, depth_frame, infos, chosen):
    path = _camera_bag(tmp_path / "b", depth_topic, depth_frame, infos)
    with open_source(str(path)) as r:
        assert r.topics.info == chosen and r.read(0).intrinsics.fx == 12.0


def test_a_camera_info_of_another_frame_named_by_io_info_topic_is_used_with_one_warning(tmp_path, caplog):
    path = _camera_bag(tmp_path / "b", DEPTH_T, D_FRAME, {COLOR_INFO_T: C_FRAME})
    with caplog.at_level("WARNING"), RosBagReader(str(path), info_topic=COLOR_INFO_T) as r:
        assert r.read(0).intrinsics.fx == 12.0
    warned = [rec.getMessage() for rec in caplog.records if rec.levelname == "WARNING"]
    assert len(warned) == 1 and C_FRAME in warned[0] and D_FRAME in warned[0], warned


def _no_static(self, t_ns):
    self._wrote_static = True  # the recorder writes no /tf_static


def _recorded(tmp_path: Path, fmt: str = "mcap", pose: str = "odometry") -> Path:
    """Three frames written by the repo's recorder (realsense-ros names, IMU, poses as ``pose``)."""
    from evland3d.sim.depth_camera import look_down_pose

    path = tmp_path / ("rec.bag" if fmt == "ros1" else f"rec_{fmt}")
    with RosBagRecorder(path, K_TINY, fmt=fmt, pose=pose) as rec:
        for i in range(3):
            depth = np.full((12, 16), 2.0, np.float32)
            rec.add(1.0 + 0.1 * i, depth, None, look_down_pose(0.1 * i, 0.0, 2.0), np.array([0.0, 0.0, -9.81]))
    return path


@pytest.mark.parametrize(
    "fmt, pose, source, named",
    [
        ("mcap", "tf", "/tf", False),
        ("ros1", "tf", "/tf", False),
        ("mcap", "tf", "/tf", True),  # io.pose_topic=/tf
        ("sqlite3", "odometry", "/odom", False),
    ],
)
def test_a_pose_source_that_no_tf_links_to_the_camera_is_one_refusal_naming_the_link(
    tmp_path, monkeypatch, fmt, pose, source, named
):
    """/tf odom -> base_link without /tf_static to the camera: the poses were dropped without a word (**fixed**);
    /odom in the same state was refused already: one rule, one message, for both."""
    monkeypatch.setattr(RosBagRecorder, "_write_static", _no_static)
    path = _recorded(tmp_path, fmt, pose)
    with pytest.raises(SourceError) as err:
        RosBagReader(str(path), pose_topic=source if named else None)
    assert str(err.value) == (
        f"{path}: {source} gives the pose of 'base_link' in 'odom', but no tf links 'base_link' to the depth "
        f"camera frame '{D_FRAME}': its poses cannot be used (/tf_static not recorded?)"
    )


def _tf(t: float, parent: str, child: str, x: float):
    T = TS2.types
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0),
        rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    stamped = T["geometry_msgs/msg/TransformStamped"](header=_header(t, parent), child_frame_id=child, transform=tr)
    return T["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def test_pose_sources_that_need_no_link_or_move_no_ancestor_of_the_camera_are_not_refused(tmp_path, monkeypatch):
    # a PoseStamped is the camera frame's own pose: no tf needed
    monkeypatch.setattr(RosBagRecorder, "_write_static", _no_static)
    with open_source(str(_recorded(tmp_path, "mcap", "pose"))) as r:
        assert r.describe()["has_poses"] and r.read(2).T_world_cam is not None
    # /tf moves a wheel of the camera's own tree, off the camera's chain: no pose source, no poses, as before
    tf_t = "tf2_msgs/msg/TFMessage"
    path = _ros2_bag(
        tmp_path / "wheel",
        {
            "/d/image_raw": (IMG, [(1.0, _depth_image(1.0, PX))]),
            "/d/camera_info": (INFO, [(1.0, _info(1.0))]),
            "/tf_static": (tf_t, [(1.0, _tf(1.0, "base_link", "cam", 0.1))]),
            "/tf": (tf_t, [(1.0 + 0.1 * k, _tf(1.0 + 0.1 * k, "base_link", "wheel", 0.1 * k)) for k in range(3)]),
        },
    )
    with open_source(str(path)) as r:
        assert not r.describe()["has_poses"] and r.read(0).T_world_cam is None


@pytest.mark.parametrize(
    "static, imu_frame, warned", [(False, "imu", True), (True, "imu", False), (False, "cam", False)]
)
def test_an_imu_that_no_tf_links_to_the_camera_is_one_warning_naming_both_frames(
    tmp_path, monkeypatch, caplog, static, imu_frame, warned
):
    """The IMU's axes taken as the camera's (a tilted IMU: gravity wrong) was said at INFO only (**fixed**)."""
    from evland3d.io import rosbag_writer

    if not static:
        monkeypatch.setattr(RosBagRecorder, "_write_static", _no_static)
    frame = rosbag_writer.IMU_FRAME if imu_frame == "imu" else rosbag_writer.CAMERA_FRAME
    monkeypatch.setattr(rosbag_writer, "IMU_FRAME", frame)
    path = _recorded(tmp_path, "mcap", "pose")
    with caplog.at_level("WARNING"), open_source(str(path)) as r:
        for i in range(len(r)):
            assert r.read(i).accel_cam is not None
    got = [rec.getMessage() for rec in caplog.records if rec.levelname == "WARNING"]
    if warned:
        assert len(got) == 1 and f"'{frame}' (/camera/imu)" in got[0] and f"'{D_FRAME}'" in got[0], got
        assert "assumed to be the camera's" in got[0]
    else:
        assert got == []


def test_a_metadata_yaml_over_the_metadata_bound_is_refused_in_one_line_before_it_is_parsed(tmp_path):
    """A 20 MB comment took 31 s to parse, 200 MB over 40 s (**fixed**): the bound of camera.json and configs."""
    from evland3d.io.common import MAX_METADATA_BYTES

    path = _recorded(tmp_path)
    with open(path / "metadata.yaml", "a") as f:
        f.write("#" + "a" * MAX_METADATA_BYTES + "\n")
    with pytest.raises(SourceError) as err:
        open_source(str(path))
    assert str(err.value) == f"{path / 'metadata.yaml'}: larger than 1 MiB, not a metadata file"
