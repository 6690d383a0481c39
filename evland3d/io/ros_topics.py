"""Which topics of a bag of standard messages a ``RosBagReader`` reads (``find_topics``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from evland3d.errors import SourceError
from evland3d.io.ros_messages import (
    CAMERA_INFO,
    COLOR_ENCODINGS,
    COMPRESSED,
    DEPTH_ENCODINGS,
    IMAGE,
    IMU,
    ODOMETRY,
    POSE_STAMPED,
    TF,
    compressed_depth_problem,
    header_frame,
)
from evland3d.io.rosbag import RosBag

log = logging.getLogger(__name__)


@dataclass
class TopicChoice:
    """The topics a RosBagReader reads (None: the bag has none / not used)."""

    depth: str
    info: str
    imu: str | None
    pose: str | None  # an Odometry or PoseStamped topic, or "/tf"
    color: str | None


def _list(topics) -> str:
    topics = sorted(topics)
    return ", ".join(topics[:8]) + (f" (+{len(topics) - 8} more)" if len(topics) > 8 else "") if topics else "none"


def depth_kind(bag: RosBag, topic: str) -> str | None:
    """ "u2" / "f4" for a raw depth Image topic, "png" for a lossless compressedDepth topic, else None."""
    msgtype = bag.topics.get(topic)
    if msgtype not in (IMAGE, COMPRESSED):
        return None
    msg = bag.first(topic)
    if msg is None:
        return None
    if msgtype == IMAGE:
        return DEPTH_ENCODINGS.get(str(msg.encoding).lower())
    return "png" if compressed_depth_problem(str(msg.format)) is None else None


def _pick_one(what: str, key: str, candidates: list[str], path: str, required: bool) -> str | None:
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        return None
    raise SourceError(f"{path}: several {what} topics ({_list(candidates)}); choose one with --set {key}=TOPIC")


def find_topics(
    bag: RosBag,
    depth_topic: str | None = None,
    info_topic: str | None = None,
    imu_topic: str | None = None,
    pose_topic: str | None = None,
) -> TopicChoice:
    """Choose the topics (as the ros_bag_reader module docstring says); raises SourceError when a needed one is
    missing, of the wrong type, unreadable or ambiguous."""
    depth = _depth_topic(bag, depth_topic)
    info = _info_topic(bag, depth, info_topic)
    # IMU: a gyro-only topic carries no gravity
    imus = sorted(t for t, m in bag.topics.items() if m == IMU and "gyro" not in t.lower())
    imu = (
        _checked(bag, imu_topic, "io.imu_topic", (IMU,))
        if imu_topic
        else _pick_one("IMU", "io.imu_topic", imus, bag.path, False)
    )
    return TopicChoice(depth, info, imu, _pose_topic(bag, pose_topic), _color_topic(bag, depth))


def _checked(bag: RosBag, topic: str, key: str, wanted: tuple[str, ...]) -> str:
    """``topic`` (given as config ``key``) when the bag has it with one of the ``wanted`` types; else SourceError."""
    path, types = bag.path, bag.topics
    if topic not in types:
        raise SourceError(f"{path}: {key}={topic} is not in the bag (its topics: {_list(types)})")
    if types[topic] not in wanted:
        raise SourceError(
            f"{path}: {key}={topic} is a {types[topic] or 'mixed-type topic'}, expected {' or '.join(wanted)}"
        )
    return topic


def _depth_topic(bag: RosBag, depth_topic: str | None) -> str:
    """The depth image topic: the one given, checked to hold depth, else the only depth topic in the bag."""
    path, types = bag.path, bag.topics
    if depth_topic:
        _checked(bag, depth_topic, "io.depth_topic", (IMAGE, COMPRESSED))
        if depth_kind(bag, depth_topic) is None:
            msg = bag.first(depth_topic)
            why = (
                "no decodable message"
                if msg is None
                else f"encoding {msg.encoding!r} is not depth (16UC1, mono16, 32FC1)"
                if types[depth_topic] == IMAGE
                else compressed_depth_problem(str(msg.format))
            )
            raise SourceError(f"{path}: io.depth_topic={depth_topic}: {why}")
        depth = depth_topic
    else:
        found = [t for t in sorted(types) if depth_kind(bag, t) is not None]
        found = [t for t in found if not (t.endswith("/compressedDepth") and t.rsplit("/", 1)[0] in found)]
        if not found:
            images = [t for t, m in types.items() if m in (IMAGE, COMPRESSED)]
            raise SourceError(
                f"{path}: no depth image topic (sensor_msgs/Image 16UC1 or 32FC1, or a "
                f"compressedDepth png CompressedImage); "
                + (f"its image topics: {_list(images)}" if images else f"its topics: {_list(types)}")
            )
        depth = _pick_one("depth image", "io.depth_topic", found, path, True)
    return depth


def _info_topic(bag: RosBag, depth: str, info_topic: str | None) -> str:
    """The CameraInfo topic: the one given, else the depth image's image_transport sibling
    (``.../depth/camera_info`` beside ``.../depth/image_rect_raw``), else the only one, else the only one
    in the depth image's frame. Whether its frame is the depth image's is the reader's check
    (``RosBagReader._setup_camera_info``)."""
    path, types = bag.path, bag.topics
    base = depth[: -len("/compressedDepth")] if depth.endswith("/compressedDepth") else depth
    sibling = base.rsplit("/", 1)[0] + "/camera_info"
    infos = sorted(t for t, m in types.items() if m == CAMERA_INFO)
    if info_topic:
        info = _checked(bag, info_topic, "io.info_topic", (CAMERA_INFO,))
    elif sibling in infos:
        info = sibling
    elif not infos:
        raise SourceError(
            f"{path}: no sensor_msgs/CameraInfo topic for the depth image {depth} "
            "(the camera model is needed; set io.info_topic if it has another type name)"
        )
    else:
        frame = header_frame(bag.first(depth))
        same = [t for t in infos if frame and header_frame(bag.first(t)) == frame] if len(infos) > 1 else []
        info = same[0] if len(same) == 1 else _pick_one("CameraInfo", "io.info_topic", infos, path, True)
    return info


def _pose_topic(bag: RosBag, pose_topic: str | None) -> str | None:
    """The pose topic: the one given, else the only Odometry / PoseStamped topic, else /tf when the bag has it."""
    path, types = bag.path, bag.topics
    if pose_topic:
        pose = (
            pose_topic if pose_topic == "/tf" else _checked(bag, pose_topic, "io.pose_topic", (ODOMETRY, POSE_STAMPED))
        )
        if pose == "/tf" and types.get("/tf") != TF:
            raise SourceError(f"{path}: io.pose_topic=/tf but the bag has no tf2_msgs/TFMessage /tf topic")
    else:
        poses = sorted(t for t, m in types.items() if m in (ODOMETRY, POSE_STAMPED))
        pose = _pick_one("pose (Odometry / PoseStamped)", "io.pose_topic", poses, path, False)
        if pose is None and types.get("/tf") == TF:
            pose = "/tf"  # used if the tree links a moving world frame to the camera (checked by the reader)
    return pose


def _color_topic(bag: RosBag, depth: str) -> str | None:
    """Colour: optional, never an error; the one colour Image topic, preferring names with "color"."""
    path, types = bag.path, bag.topics
    colours = []
    for t, m in sorted(types.items()):
        if m == IMAGE and t != depth:
            msg = bag.first(t)
            if msg is not None and str(msg.encoding).lower() in COLOR_ENCODINGS and "depth" not in t.lower():
                colours.append(t)
    named = [t for t in colours if "color" in t.lower() or "rgb" in t.lower()]
    color = (named or colours)[0] if len(named or colours) == 1 else None
    if color is None and colours:
        log.info("%s: several colour image topics (%s), none used", path, _list(colours))
    return color
