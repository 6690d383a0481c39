"""The ROS 2 node: a simulated recording replayed as messages commits the same site as ``process``.

A publisher node in this test plays a TUM recording (depth 16UC1, CameraInfo, IMU,
odometry of base_link) in lockstep (the next frame only once the node took the last)
to the evland3d node, which runs the shipped onboard loop (dry run, no autopilot).
"""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest

try:
    import rclpy
except ImportError:  # CI installs the test extra, which has the wheels: there a missing rclpy is a failure
    if os.environ.get("CI"):
        raise
    pytest.skip("the [ros2] extra (ros-rclpy wheels) is not installed", allow_module_level=True)

from scenario_helpers import process  # noqa: E402

from evland3d.geometry.frames import DEFAULT_MOUNT  # noqa: E402
from evland3d.io.registry import open_source  # noqa: E402
from evland3d.ros2.frames import R_FLU_FRD  # noqa: E402
from evland3d.sim import scenes  # noqa: E402
from evland3d.sim.depth_camera import DepthCamera, NoiseModel  # noqa: E402
from evland3d.sim.recording import hover_poses, record_sequence  # noqa: E402
from evland3d.types import CameraIntrinsics  # noqa: E402

pytestmark = pytest.mark.slow  # each test starts ROS 2 nodes and replays a recording

K = CameraIntrinsics(320, 240, 195.0, 195.0, 160.0, 120.0)
TOPICS = [
    "io.depth_topic=/t/depth/image_rect_raw",
    "io.info_topic=/t/depth/camera_info",
    "io.imu_topic=/t/imu",
    "io.pose_topic=/t/odom",
]


@pytest.fixture()
def ros(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))  # apart from other test runs
    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()


def _messages(frame, T_base_cam):
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Pose, PoseWithCovariance, Quaternion, Vector3
    from nav_msgs.msg import Odometry
    from scipy.spatial.transform import Rotation
    from sensor_msgs.msg import CameraInfo, Image, Imu
    from std_msgs.msg import Header

    sec, nsec = divmod(int(round(frame.timestamp * 1e9)), 10**9)
    header = Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="camera_depth_optical_frame")
    k = frame.intrinsics
    info = CameraInfo(
        header=header,
        width=k.width,
        height=k.height,
        distortion_model="plumb_bob",
        d=[0.0] * 5,
        k=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
    )
    mm = np.round(frame.depth_m * 1000.0).astype(np.uint16)
    depth = Image(
        header=header,
        width=k.width,
        height=k.height,
        encoding="16UC1",
        is_bigendian=0,
        step=2 * k.width,
        data=mm.tobytes(),
    )
    a = frame.accel_cam
    imu = Imu(header=header, linear_acceleration=Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2])))
    T = frame.T_world_cam @ np.linalg.inv(T_base_cam)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    odom = Odometry(
        header=Header(stamp=header.stamp, frame_id="odom"),
        child_frame_id="base_link",
        pose=PoseWithCovariance(
            pose=Pose(position=Point(x=T[0, 3], y=T[1, 3], z=T[2, 3]), orientation=Quaternion(x=x, y=y, z=z, w=w))
        ),
    )
    return info, imu, odom, depth


def test_replayed_recording_commits_the_same_site_as_process(ros, tmp_path):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid, Odometry
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, Imu

    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.ros2.node import EvlandNode

    scene = scenes.flat_floor_with_boxes(seed=0, n_boxes=10)
    tum = record_sequence(
        scene,
        DepthCamera(K, NoiseModel()),
        hover_poses(0.0, 0.0, 4.0, 8, drift_m=0.05, seed=0),
        tmp_path / "tum",
        seed=0,
        write_accel=True,
    )
    decision, _ = process(tum, tmp_path / "process")
    assert decision["status"] == "selected"

    node = EvlandNode(overrides=TOPICS, pose_type="odometry", T_body_cam=DEFAULT_MOUNT)
    assert node.cfg.io.depth_topic == "/t/depth/image_rect_raw"
    node.start()
    player = rclpy.create_node("player")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [
        player.create_publisher(t, name, reliable)
        for t, name in (
            (CameraInfo, "/t/depth/camera_info"),
            (Imu, "/t/imu"),
            (Odometry, "/t/odom"),
            (Image, "/t/depth/image_rect_raw"),
        )
    ]
    got = {"site": [], "belief": []}
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    player.create_subscription(PoseStamped, "/evland3d/site", got["site"].append, latched)
    player.create_subscription(OccupancyGrid, "/evland3d/belief", got["belief"].append, 5)
    deadline = time.monotonic() + 10
    while any(p.get_subscription_count() == 0 for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(p.get_subscription_count() > 0 for p in pubs), "the node never subscribed"

    result = {}
    runner = threading.Thread(
        target=lambda: result.update(summary=node.run(MavlinkLink(None, dry_run=True), tmp_path / "ros2.jsonl"))
    )
    runner.start()
    T_base_cam = R_FLU_FRD @ DEFAULT_MOUNT
    with open_source(str(tum)) as reader:
        for i in range(len(reader)):
            info, imu, odom, depth = _messages(reader.read(i), T_base_cam)
            for pub, msg in zip(pubs, (info, imu, odom, depth)):
                pub.publish(msg)
            deadline = time.monotonic() + 10
            while node.reader.delivered <= i and time.monotonic() < deadline:
                rclpy.spin_once(player, timeout_sec=0.01)
            assert node.reader.delivered == i + 1, f"frame {i} never reached the loop"
    deadline = time.monotonic() + 5
    while runner.is_alive() and time.monotonic() < deadline:  # let the loop finish the last frame
        rclpy.spin_once(player, timeout_sec=0.01)
        if node.reader._q.empty():
            node.reader.end()
    runner.join(timeout=10)
    for _ in range(50):
        rclpy.spin_once(player, timeout_sec=0.01)
    node.close()
    player.destroy_node()

    summary = result["summary"]
    assert summary["frames"] == 8 and summary["skipped"] == 0 and node.reader.dropped == 0
    records = [json.loads(line) for line in (tmp_path / "ros2.jsonl").read_text().splitlines()]
    (commit,) = [r for r in records if r.get("event") == "site_committed"]
    assert commit["frame_index"] == decision["frame_index"]
    for key in ("center_world", "radius_m", "belief"):
        assert commit["best"][key] == decision["site"][key]
    # the loop publishes through its collector hooks
    (site,) = got["site"]
    c = decision["site"]["center_world"]
    assert (site.pose.position.x, site.pose.position.y) == pytest.approx(c[:2], abs=1e-4)
    assert site.header.frame_id == "odom"
    grid = got["belief"][-1]
    assert grid.info.width == grid.info.height == round(node.cfg.grid.size_m / node.cfg.grid.resolution_m)
    assert -1 in grid.data and max(grid.data) <= 100


def test_parameters_are_the_config_keys_with_the_same_checks(ros):
    from rclpy.parameter import Parameter

    from evland3d.errors import ConfigError
    from evland3d.ros2.node import EvlandNode

    node = EvlandNode(ros_args=["-p", "belief.tau:=0.8", "-p", "io.imu_topic:=/cam/imu"])
    try:
        assert node.cfg.belief.tau == 0.8 and node.cfg.io.imu_topic == "/cam/imu"
        assert node.cfg.io.depth_topic == "/camera/camera/depth/image_rect_raw"  # realsense-ros default
        assert node.node.get_parameter("rate_hz").value == 10.0
        (res,) = node.node.set_parameters([Parameter("belief.tau", value=1.5)])
        assert not res.successful and res.reason == (
            "config key 'belief.tau' must be in (0.5, 1), got 1.5 (from ROS parameter belief.tau=1.5)"
        )
        (res,) = node.node.set_parameters([Parameter("belief.tau", value=0.9)])
        assert res.successful
    finally:
        node.close()
    with pytest.raises(ConfigError, match="config key 'feasibility.rho_min_m' must be >= 0"):
        EvlandNode(ros_args=["-p", "feasibility.rho_min_m:=-1.0"])


def test_decision_publisher_sends_site_candidates_belief_grid_and_state(ros, tmp_path):
    """The loop's collector hooks, driven here by the pipeline directly (what each loop frame calls)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from visualization_msgs.msg import Marker, MarkerArray

    from evland3d.pipeline import SitePipeline
    from evland3d.ros2.node import EvlandNode

    scene = scenes.flat_floor_with_boxes(seed=0, n_boxes=10)
    tum = record_sequence(
        scene,
        DepthCamera(K, NoiseModel()),
        hover_poses(0.0, 0.0, 4.0, 4, drift_m=0.05, seed=0),
        tmp_path / "tum",
        seed=0,
    )
    node = EvlandNode()
    node.start()
    listener = rclpy.create_node("listener")
    got = {k: [] for k in ("site", "candidates", "belief", "state", "cues/obstacle")}
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    for name, typ, qos in (
        ("site", PoseStamped, latched),
        ("candidates", MarkerArray, 5),
        ("belief", OccupancyGrid, 5),
        ("state", String, latched),
        ("cues/obstacle", OccupancyGrid, 5),
    ):
        listener.create_subscription(typ, f"/evland3d/{name}", got[name].append, qos)
    deadline = time.monotonic() + 10
    while node.publisher.grid_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    pipe = SitePipeline(node.cfg)
    committed = None
    with open_source(str(tum)) as reader:
        for i in range(len(reader)):
            result = pipe.step(reader.read(i))
            now = result.commit and committed is None
            committed = result.best if now else committed
            node.publisher.on_frame(pipe, reader.read(i), result, now)
            node.publisher.on_landing(float(i), "SEARCH" if committed is None else "ALIGN", None, None, None)
    deadline = time.monotonic() + 5
    while (len(got["belief"]) < 4 or not got["site"] or len(got["cues/obstacle"]) < 4) and time.monotonic() < deadline:
        rclpy.spin_once(listener, timeout_sec=0.02)
    node.close()
    listener.destroy_node()
    assert committed is not None
    (site,) = got["site"]
    assert (site.pose.position.x, site.pose.position.y, site.pose.position.z) == pytest.approx(
        tuple(committed.center_world), abs=1e-9
    )
    markers = got["candidates"][-1].markers
    assert markers[0].action == Marker.DELETEALL and len(markers) == len(result.candidates) + 1
    best = next(m for m in markers[1:] if m.id == result.best.region_id)
    assert best.scale.x == pytest.approx(2 * result.best.radius_m)
    grid = got["belief"][-1]
    belief = pipe.grid.layers["belief"]
    seen = pipe.grid.layers["n_obs"] > 0
    data = np.array(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
    np.testing.assert_array_equal(data[seen], np.round(100 * (1 - belief[seen])).astype(np.int8))
    assert (data[~seen] == -1).all()
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == tuple(pipe.grid.origin_xy)
    assert [s.data for s in got["state"]][-1] == "ALIGN"
    obstacle = pipe.grid.layers["obstacle"].astype(np.float64)
    known = np.isfinite(obstacle)
    cue = np.array(got["cues/obstacle"][-1].data, np.int8).reshape(data.shape)
    c0 = node.cfg.likelihood.obstacle_scale_m
    np.testing.assert_array_equal(cue[known], np.round(100 * np.abs(obstacle[known]) / (np.abs(obstacle[known]) + c0)))
    assert (cue[~known] == -1).all() and known.any()


def test_a_process_with_pyrealsense2_and_rclpy_exits_cleanly_with_the_conftest_load_order():
    """pyrealsense2 carries its own Fast DDS 2.x whose singletons are process-wide unique symbols;
    imported before rclpy's Fast DDS 3.2 is loaded, the exit segfaults (``conftest.py``
    ``load_ros_dds_before_pyrealsense2``). A fresh process in the test session's order: conftest, then
    pyrealsense2, then a ROS context with a node, then a normal interpreter exit."""
    import subprocess
    import sys

    if not os.environ.get("CI"):
        pytest.importorskip("pyrealsense2")
    here = os.path.dirname(os.path.abspath(__file__))
    script = (
        f"import sys; sys.path.insert(0, {here!r}); import conftest; import pyrealsense2, rclpy; "
        "rclpy.init(); rclpy.create_node('evland3d_load_order').destroy_node(); rclpy.try_shutdown(); "
        "print('exiting')"
    )
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(os.getpid() % 100 + 100))
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert "exiting" in run.stdout, run.stderr
    assert run.returncode == 0, f"exit status {run.returncode} after a normal exit: {run.stderr[-2000:]}"


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_the_node_flies_with_the_link_its_config_says(monkeypatch, tmp_path, capsys, autopilot):
    """``evland3d ros2 --set execution.autopilot=px4`` built its MAVLink link by hand, without the dialect
    (ArduPilot's modes and messages to a PX4), precision landing or the spiral's speed (its 0.5 m/s
    setpoints refused at the landing's 0.25 m/s). The node's link is now the config's, built as
    ``onboard``'s and ``simulate``'s are (``MavlinkLink.for_config``)."""
    from evland3d.cli import main as cli_main
    from evland3d.ros2 import node as ros2_node

    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")  # what --localhost sets, restored after
    seen = {}

    def run(self, link, log_path, max_frames=None):  # the node's loop, replaced: what it was given
        seen.update(dialect=link.dialect, precision=link.precision_landing)
        seen.update(v_xy=link.v_xy_max_mps, search_v_xy=link.search_v_xy_max_mps)
        return {"frames": 0, "state": "SEARCH", "sent": 0, "refused": 0}

    monkeypatch.setattr(ros2_node.EvlandNode, "run", run)
    argv = ["ros2", "--dry-run", "--localhost", "--log", str(tmp_path / "onboard.jsonl")]
    for key in (f"execution.autopilot={autopilot}", "execution.mode=landing_target", "search.speed_mps=0.75"):
        argv += ["--set", key]
    assert cli_main(argv) == 0, capsys.readouterr().err
    assert seen == {"dialect": autopilot, "v_xy": 0.25, "search_v_xy": 0.75, "precision": True}


def test_a_stream_that_fails_ends_the_node_with_its_summary_line_then_the_error_line(monkeypatch, tmp_path, capsys):
    """The sixth pass, F13: a run the stream or the link ends (``run_onboard`` raises, its summary in the
    exception's ``onboard_summary``) printed only the error line; now ``ros2`` prints the summary line first,
    as ``onboard`` does, and exits 2."""
    from evland3d.cli import main as cli_main
    from evland3d.errors import SourceError
    from evland3d.ros2 import node as ros2_node

    monkeypatch.setenv("ROS_DOMAIN_ID", str(os.getpid() % 100 + 100))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    def run(self, link, log_path, max_frames=None):  # the node's loop, replaced: the stream fails after 3 frames
        exc = SourceError("the camera topic stopped: no frame for 2.0 s")
        exc.onboard_summary = {"frames": 3, "state": "ALIGN", "sent": 2, "refused": 0, "ended_by": str(exc)}
        raise exc

    monkeypatch.setattr(ros2_node.EvlandNode, "run", run)
    log_path = tmp_path / "onboard.jsonl"
    assert cli_main(["ros2", "--dry-run", "--localhost", "--log", str(log_path)]) == 2
    out, err = capsys.readouterr()
    assert out.strip() == f"ros2: 3 frames, final state ALIGN, 2 setpoints sent, 0 refused (dry run); log: {log_path}"
    assert err.strip().splitlines()[-1] == "evland3d: error: the camera topic stopped: no frame for 2.0 s"
