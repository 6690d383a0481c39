"""Typed configuration: one frozen-ish dataclass per stage, loaded from YAML.

``load_config(path, overrides)`` starts from the defaults below (the paper's
Table I values for the contract keys), merges a YAML file, then ``--set``
overrides (``"belief.tau=0.8"``). Unknown keys and wrong types raise
``ConfigError`` naming the dotted key. ``to_dict`` gives the resolved config
that every run writes as ``config.yaml``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import yaml

from evland3d.assessment.baseline_params import ElevationMapParams, Px4DescriptionParams, Px4SlpParams
from evland3d.errors import ConfigError
from evland3d.execution.params import SupervisorLimits, TrackerParams
from evland3d.geometry.camera import MAX_IMAGE_SIDE_PX
from evland3d.geometry.checks import DEFAULT_MAX_POSE_RATE_DPS, DEFAULT_MAX_POSE_SPEED_MPS
from evland3d.param_checks import MIN_POSITIVE, in_range

#: largest config file read (the full default config is ~3 KB)
MAX_CONFIG_BYTES = 1 << 20


class _ConfigLoader(yaml.SafeLoader):
    """SafeLoader that refuses aliases (a "billion laughs" alias bomb expands exponentially when
    walked) and a key given twice in one mapping (PyYAML keeps the last silently: which one the user
    meant is unknown), and reads ``4e-2`` / ``1e5`` as floats like YAML 1.2 (YAML 1.1 wants a dot)."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                    seen.add(key)
                except TypeError:  # an unhashable key: the base class reports it
                    break
                if duplicate:
                    raise yaml.constructor.ConstructorError(
                        None,
                        None,
                        f"key '{key}' is given twice (line {key_node.start_mark.line + 1})",
                        key_node.start_mark,
                    )
        return super().construct_mapping(node, deep=deep)

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, "aliases (*name) are not allowed in a config", event.start_mark
            )
        return super().compose_node(parent, index)


_ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),  # YAML 1.2's 1e5, .8e0
    list("-+.0123456789"),
)


class AmbiguousNumber(str):
    """A scalar YAML 1.1 and YAML 1.2 read as different values: an integer with a leading zero (``010``:
    octal 8 in 1.1, 10 in 1.2) or a base-60 number (``2:0``: 120 in 1.1, a string in 1.2). Kept as the text
    it was; a number key refuses it naming both readings (``_check_value``), whatever the file's ``%YAML``
    directive says (PyYAML reads every document as 1.1)."""

    def base60_value(self) -> int | float:
        """The number a base-60 text means (``1:30`` 90, ``-0:30.5`` -30.5), as YAML 1.1 would read it."""
        text = self.replace("_", "")
        sign = -1 if text.startswith("-") else 1
        value: int | float = 0
        for part in text.lstrip("+-").split(":"):
            value = value * 60 + (float(part) if "." in part else int(part))
        return sign * value

    def problem(self) -> str:
        """What the two YAML versions make of it, for an error message."""
        digits = self.replace("_", "").lstrip("+-")
        if digits[:2] in ("0o", "0b"):  # one version's own prefix: the other reads a string
            base, form = (8, "YAML 1.2's octal") if digits[1] == "o" else (2, "YAML 1.1's binary")
            value = (-1 if self.startswith("-") else 1) * int(digits[2:] or "0", base)
            if len(str(value)) > 40:
                return f"{form} form, too large to be any setting's value"
            as11, as12 = (f"reads as {value!r}", "as a string") if base == 2 else ("reads as a string", f"as {value!r}")
            return f"{form} form, which YAML 1.1 {as11} and YAML 1.2 {as12}: write {value!r}"
        try:
            yaml11 = yaml.safe_load(str(self))
            meant = self.base60_value() if ":" in self else int(self.replace("_", ""))
            if isinstance(meant, float) and not math.isfinite(meant) or len(repr(meant)) > 40 or len(repr(yaml11)) > 40:
                raise OverflowError
        except (OverflowError, ValueError):  # 200 parts of ":59", 5,000 digits (h17): no number a key takes
            kind = "a base-60 number" if ":" in self else "an integer with a leading zero"
            return f"{kind} too large to be any setting's value"
        if ":" in self:
            if isinstance(yaml11, str):  # a first part of 0 (``0:30``): no number to YAML 1.1's int either
                return f"a base-60 number, which YAML 1.1 and 1.2 both read as a string: write {meant!r}"
            return f"a base-60 number, which YAML 1.1 reads as {yaml11!r} and YAML 1.2 as a string: write {meant!r}"
        yaml12 = meant
        as11 = f"as octal ({yaml11!r})" if isinstance(yaml11, int) else "as a string"
        return (
            f"an integer with a leading zero, which YAML 1.1 reads {as11} and YAML 1.2 as decimal ({yaml12}): "
            "write it without the leading zero"
        )


#: integers with a leading zero and base-60 numbers (YAML 1.1's octal and sexagesimal forms, and ``09``,
#: which is neither), YAML 1.1's binary ``0b1010`` and YAML 1.2's octal ``0o12``; checked before PyYAML's own
#: int and float resolvers
_AMBIGUOUS_TAG = "tag:evland3d,2026:ambiguous-number"
_AMBIGUOUS_NUMBER = re.compile(r"^(?:[-+]?(?:0[0-9_]+|[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?|0b[01_]+)|0o[0-7]+)$")
for _first in "-+0123456789":
    _ConfigLoader.yaml_implicit_resolvers.setdefault(_first, []).insert(0, (_AMBIGUOUS_TAG, _AMBIGUOUS_NUMBER))
_ConfigLoader.add_constructor(_AMBIGUOUS_TAG, lambda loader, node: AmbiguousNumber(loader.construct_scalar(node)))


#: deepest flow nesting ([ or {) parsed; the config's own nesting is 3 deep, and PyYAML takes
#: seconds over a few thousand unclosed brackets
MAX_FLOW_DEPTH = 32


def _yaml_value(text: str):
    """``text`` parsed as one YAML document with ``_ConfigLoader``; YAMLError or RecursionError on failure."""
    depth = deepest = 0
    for ch in text:  # linear pre-scan: a bracket bomb is refused before the parser sees it
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
    if deepest > MAX_FLOW_DEPTH:
        raise RecursionError("nested too deeply")
    loader = _ConfigLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _yaml_problem(exc: Exception) -> str:
    """The first line of a YAML parse error, for a config error message (at most 120 characters)."""
    first = getattr(exc, "problem", None) or (str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    if "tag:yaml.org,2002:merge" in str(exc):  # PyYAML's words for a << key the safe loader cannot build
        first = "merge keys (<<) are not allowed in a config: write the keys out"
    return first[:120]


class YamlProblem(ValueError):
    """A text that is no one YAML document, said as the phrase after its file's name: "not valid YAML (...)",
    "not valid YAML (nested too deeply)", "holds more than one YAML document (a second one at line 2)"."""


def parse_yaml_text(text: str):
    """``text`` parsed as one YAML document by the config's loader (no aliases, no key given twice, an
    integer with a leading zero or a base-60 number kept as ``AmbiguousNumber``, flow nesting bounded by
    ``MAX_FLOW_DEPTH``): the config file's and a ROS 2 bag's metadata.yaml's one parse. None for an empty
    text; ``YamlProblem`` when it is no one YAML document."""
    try:
        return _yaml_value(text)
    except RecursionError:
        raise YamlProblem("not valid YAML (nested too deeply)") from None
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: a 4300+ digit integer
        context = getattr(exc, "context", None) or ""
        mark = getattr(exc, "problem_mark", None)
        if context.startswith("expected a single document") and mark is not None:  # was "(but found another ...)"
            raise YamlProblem(f"holds more than one YAML document (a second one at line {mark.line + 1})") from None
        raise YamlProblem(f"not valid YAML ({_yaml_problem(exc)})") from None


def _short(value) -> str:
    """``repr(value)`` cut to 60 characters for an error message."""
    if isinstance(value, (list, tuple, dict)):
        n, noun = len(value), "key" if isinstance(value, dict) else "value"
        return f"a {'mapping' if isinstance(value, dict) else 'list'} of {n} {noun}{'' if n == 1 else 's'}"
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


@dataclass
class LikelihoodConfig:
    """Cue weights (paper Table I) and the scales of the bounded cue likelihoods.

    Each cue c maps to a safe-probability p(c) = p_min + (p_max - p_min) / (1 + (c / c0)^k),
    decreasing from p_max (c = 0) through the midpoint at c = c0 to p_min.
    """

    w_f: float = 0.4
    w_s: float = 0.2
    w_o: float = 0.4
    flatness_scale_m: float = 0.02  # plane-fit RMS residual at the curve's midpoint
    slope_scale_deg: float = 8.0  # slope at the curve's midpoint
    obstacle_scale_m: float = 0.04  # height step at the curve's midpoint: between floor noise
    # (median 1.8 cm) and what a 5-8 cm step reads (median 4.3 cm);
    # scripts/cue_distributions.py
    sharpness: float = 4.0  # exponent k of the likelihood curves
    p_max: float = 0.8  # safe-probability of an ideal cue: L1/L0 <= 4 per frame
    p_min: float = 0.02  # safe-probability of a clearly violated cue


@dataclass
class BeliefConfig:
    """Per-cell Bayes filter with Markov persistence (paper Sec. II-D)."""

    alpha: float = 0.95
    b0: float = 0.5
    tau: float = 0.75
    temporal: bool = True  # false = frame-wise ablation: no memory, each frame decides alone
    min_frames: int = 3  # a cell counts as safe only after this many frames of evidence for safe (temporal mode);
    # with min_frames 1, one perfect frame (b = 0.8) could commit


@dataclass
class FeasibilityConfig:
    rho_min_m: float = 0.55
    enforce: bool = True  # false = no footprint constraint (ablation)


@dataclass
class IbvsConfig:
    gain: float = 0.8
    v_xy_max_mps: float = 0.25
    v_z_max_mps: float = 0.30


@dataclass
class ExecutionConfig:
    mode: str = "ibvs"  # ibvs: velocity setpoints in GUIDED, LAND at the last 0.6 m;
    #                      landing_target: align in GUIDED, then LAND with LANDING_TARGET (ArduPilot PLND_TYPE=1)
    autopilot: str = "ardupilot"  # the flight controller's dialect: ardupilot | px4 | auto (from its HEARTBEAT)
    # the rate ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR are asked for (SET_MESSAGE_INTERVAL) once the
    # autopilot answers: ArduCopter sends neither pose message unless asked (SRn_* default 0 Hz)
    telemetry_hz: float = 20.0


@dataclass
class GridConfig:
    """Rolling 2-D world grid: a fixed-size window that follows the camera."""

    resolution_m: float = 0.10
    size_m: float = 20.0
    recenter_m: float = 2.0  # shift the window when the camera is this far from its centre


@dataclass
class CloudConfig:
    pixel_stride: int = 1  # use every n-th pixel in u and v (like a decimation filter; 1 = every pixel)
    min_range_m: float = 0.2
    max_range_m: float = 10.0


@dataclass
class CuesConfig:
    """Neighbourhood sizes of the geometric cues on the height field."""

    flatness_window_m: float = 0.5  # side of the square patch for the local plane fit
    slope_window_m: float = 0.5  # side of the square patch for the slope plane fit
    obstacle_radius_m: float = 0.2  # height steps within this radius count against a cell
    min_points_per_cell: int = 3  # cells with fewer points are unobserved this frame


@dataclass
class CrossCheckConfig:
    """The commit cross-check (evland3d/assessment/crosscheck.py): RANSAC plane and normals on the site's points.

    Runs once per committed site on the points of the last ``frames_kept`` frames inside the
    footprint disk plus ``margin_m``, binned into ``cell_m`` cells. The thresholds come from the
    same hazard definitions as the cues and the ground truth (sim/ground_truth.py): the 5 cm step
    tolerance, the 10 deg slope limit, the slope curve's 8 deg midpoint. A refused site's cells
    are vetoed (grid layer "veto") for ``veto_frames`` frames, so the search moves on.
    """

    enable: bool = True
    frames_kept: int = 5  # recent frames whose world points the check uses
    margin_m: float = 0.10  # the plane is fitted on the footprint disk plus this margin
    cell_m: float = 0.04  # binning of the points: a stone twice this wide fills a cell
    min_points_per_cell: int = 3  # fewer points: the cell is unobserved
    min_coverage: float = 0.8  # share of the footprint's cells that must be observed
    ransac_distance_m: float = 0.02  # plane inlier distance: below half the 5 cm step tolerance, so no plane
    # bridges a 5 cm step with all cells inliers; 4x the cell noise at 4 m
    ransac_iterations: int = 200
    normal_radius_m: float = 0.10  # neighbourhood of Open3D's estimate_normals
    tilt_max_deg: float = 8.0  # plane tilt from gravity: the slope curve's midpoint
    inlier_ratio_min: float = 0.8  # share of the footprint's cells within ransac_distance_m of the plane
    rms_max_m: float = 0.012  # RMS distance of the footprint's inlier cells: a uniform spread over the
    # +-2 cm inlier band has RMS 1.15 cm (a rough surface fills the band)
    step_max_m: float = 0.05  # highest cell above (or deepest below) the plane in the footprint:
    # the ground truth's 5 cm step tolerance
    normal_spread_max_deg: float = 10.0  # 90th percentile of the local normals' angle to the plane normal:
    # the ground truth's 10 deg slope limit at the same 0.1-0.2 m scale
    veto_frames: int = 100  # a refused site's cells are not candidates for this many frames


@dataclass
class GravityConfig:
    """Dominant-plane gravity (used when the recording has no pose and no IMU)."""

    voxel_m: float = 0.05
    ransac_distance_m: float = 0.03
    ransac_iterations: int = 200
    accel_min_mps2: float = 5.0  # accelerometer norms below this are rejected


@dataclass
class RealSenseConfig:
    """Live camera (``--source realsense``): stream profile and post-processing."""

    width: int = 848  # the D435's best depth resolution
    height: int = 480
    fps: int = 30
    decimation: int = 1  # RealSense decimation filter magnitude (1 = off; cloud.pixel_stride thins already)
    spatial: bool = True  # edge-preserving spatial smoothing
    temporal: bool = False  # off: the belief filter does the temporal fusion, and this filter smears movers
    hole_filling: bool = False  # off: unknown must stay unknown
    imu: bool = True  # use the accelerometer when the camera has one (D435i, D455)
    color: bool = True
    timeout_s: float = 2.0  # a frame not arriving within this is a stale stream


@dataclass
class IoConfig:
    """The readers. ROS bags (standard messages): the topics to read; null = found from the message types.
    Pose files (TUM groundtruth.txt, a cloud folder's poses.txt) and poses that come with the frames: the speed
    and turn-rate bounds of their poses."""

    depth_topic: str | None = None  # sensor_msgs/Image 16UC1 / 32FC1, or a compressedDepth CompressedImage
    info_topic: str | None = None  # sensor_msgs/CameraInfo of the depth image
    imu_topic: str | None = None  # sensor_msgs/Imu (gravity)
    pose_topic: str | None = None  # nav_msgs/Odometry, geometry_msgs/PoseStamped, or /tf
    # a pose file's samples may not imply a faster motion (m/s); a jump out and back is a glitch whose
    # samples are not used, a jump that stays is refused (geometry.checks.pose_jumps); the same for poses
    # that come with the frames (SitePipeline._check_pose_step); at most MAX_POSE_SPEED_MPS
    max_pose_speed_mps: float = DEFAULT_MAX_POSE_SPEED_MPS
    # nor a faster turn (deg/s, the rotation between two samples over their time apart; 2 deg of noise
    # allowed): a 90 deg yaw or a 25 deg tilt for one sample and back is a glitch, as a position's jump is
    # (the same one check); at most MAX_POSE_RATE_DPS
    max_pose_rate_dps: float = DEFAULT_MAX_POSE_RATE_DPS


@dataclass
class SimCameraConfig:
    width: int = 848
    height: int = 480
    fx: float = 424.0
    fy: float = 424.0
    cx: float = 424.0
    cy: float = 240.0
    range_sigma_per_m2: float = 0.0015
    dropout_prob: float = 0.01
    edge_dropout_prob: float = 0.3
    flying_pixel_prob: float = 0.3
    min_range_m: float = 0.2
    max_range_m: float = 10.0
    attitude_jitter_deg: float = 0.3
    motion_blur: bool = True
    exposure_s: float = 0.008  # image exposure for the motion blur
    renderer: str = "raster"  # nearest surface per pixel: raster (z-buffer) or raycast (Open3D); SIM_RENDERERS
    # the colour stream's rate as a fraction of the depth stream's: a fresh colour image every N depth frames,
    # the last one again in between (a RealSense's colour at 15 Hz beside depth at 30 Hz is 2, at 6 Hz is 5)
    color_every_frames: int = 1


@dataclass
class SimVehicleConfig:
    footprint_diameter_m: float = 0.95
    velocity_time_constant_s: float = 0.4
    accel_max_mps2: float = 2.5
    tilt_max_deg: float = 25.0
    wind_mps: float = 0.0  # mean wind speed (world x)
    gust_mps: float = 0.0  # gust standard deviation


@dataclass
class SimSearchConfig:
    altitude_m: float = 4.0  # the simulated flight starts (and so searches) this high above the ground


SEARCH_PATTERNS = ("spiral", "hover")
#: how the simulated camera finds each pixel's surface (evland3d/sim/depth_camera.py, docs/simulator.md)
SIM_RENDERERS = ("raster", "raycast")


@dataclass
class SearchConfig:
    """Who flies the search (before a commit and after an abort): the companion or the pilot/mission.

    ``spiral``: in GUIDED the companion flies an outward square spiral centred on, and at the
    altitude of, the pose of the first frame of the search at which the companion may command (the
    link up, the vehicle armed and in GUIDED), at ``speed_mps``, for at most ``time_limit_s`` from
    then, then holds; never lower than ``min_altitude_m`` (it climbs first). ``hover``: the companion sends nothing
    while it searches; the pilot or the autopilot's mission moves the vehicle.
    """

    pattern: str = "spiral"
    speed_mps: float = 0.5  # horizontal speed of the spiral (the link's limit covers it)
    spiral_step_m: float = 2.0  # leg growth of the outward square spiral
    time_limit_s: float = 90.0
    #: the spiral is flown at least this high (world z of the pose: for an autopilot's local position, above
    #: its origin, usually the take-off point); handed GUIDED lower, it climbs straight up first, as
    #: ArduCopter's RTL climbs to RTL_ALT: a camera that looks down cannot see what stands taller than the
    #: vehicle ahead of it (from 1.2 m the spiral flew into a 2.44 m box)
    min_altitude_m: float = 3.0


@dataclass
class SimConfig:
    step_hz: float = 50.0  # physics rate; the camera runs at rate_hz
    duration_limit_s: float = 180.0
    intruder_after_commit_s: float = -1.0  # >= 0: a box drops onto the committed site this long after the commit
    intruder_size_m: float = 0.6
    intruder_height_m: float = 0.5
    camera: SimCameraConfig = field(default_factory=SimCameraConfig)
    vehicle: SimVehicleConfig = field(default_factory=SimVehicleConfig)
    search: SimSearchConfig = field(default_factory=SimSearchConfig)


@dataclass
class LiveConfig:
    """The live view (``--live`` / ``--live-record``, evland3d/live): what is sent and how often.

    Rates are per second of data time (the camera's clock; in flight that is wall time);
    0 turns a channel off. The defaults keep a typical flight under 2 Mbit/s
    (scripts/bench_live.py measures it).
    """

    color_hz: float = 2.0  # colour image, JPEG
    depth_hz: float = 1.0  # depth image, 16-bit millimetres
    cloud_hz: float = 1.0  # decimated world cloud
    grid_hz: float = 1.0  # belief grid
    cues_hz: float = 0.2  # height and cue layers (and the frame-wise likelihood)
    regions_hz: float = 5.0  # candidate regions, the committed site
    landing_hz: float = 5.0  # tracked features, IBVS, velocity command, supervisor, pose
    image_decimation: int = 2  # pixel stride of the colour image
    depth_decimation: int = 4  # pixel stride of the depth image
    jpeg_quality: int = 60
    cloud_max_points: int = 4000
    grid_decimation: int = 2  # cell stride of the published grids
    queue_frames: int = 8  # loop -> publisher hand-over; a full queue drops, never blocks
    backlog_messages: int = 256  # per viewer; the oldest is dropped for a slow viewer


@dataclass
class BaselinesConfig:
    """The evaluation's peer baselines; evland3d/assessment/baseline_params.py documents each key.

    Their point cloud is ``cloud.*`` and their footprint the vehicle's (each baseline's ``from_config``).
    """

    px4_description: Px4DescriptionParams = field(default_factory=Px4DescriptionParams)  # px4_rule_description
    px4_slp: Px4SlpParams = field(default_factory=Px4SlpParams)
    elevation_map: ElevationMapParams = field(default_factory=ElevationMapParams)  # elevmap


@dataclass
class Config:
    rate_hz: float = 10.0  # belief update rate; faster recordings are thinned to it (0 = every frame)
    seed: int = 0
    likelihood: LikelihoodConfig = field(default_factory=LikelihoodConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    feasibility: FeasibilityConfig = field(default_factory=FeasibilityConfig)
    ibvs: IbvsConfig = field(default_factory=IbvsConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    supervisor: SupervisorLimits = field(default_factory=SupervisorLimits)  # execution/params.py documents each
    tracker: TrackerParams = field(default_factory=TrackerParams)  # execution/params.py documents each
    grid: GridConfig = field(default_factory=GridConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)
    cues: CuesConfig = field(default_factory=CuesConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    crosscheck: CrossCheckConfig = field(default_factory=CrossCheckConfig)
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    io: IoConfig = field(default_factory=IoConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)


EXECUTION_MODES = ("ibvs", "landing_target")
AUTOPILOTS = ("ardupilot", "px4", "auto")
#: no integer key means anything beyond this (seeds are further limited to what Open3D and numpy take)
MAX_INT = 2**31 - 1
#: no number key means anything beyond this in magnitude (metres, seconds, Hz, degrees, scales)
MAX_FLOAT = 1e6


def _check_value(key: str, value, typ):
    """Return ``value`` converted to ``typ`` or raise ConfigError naming ``key``."""
    if typing.get_origin(typ) in (typing.Union, types.UnionType) and type(None) in typing.get_args(
        typ
    ):  # Optional[X]: null allowed
        if value is None:
            return None
        typ = next(a for a in typing.get_args(typ) if a is not type(None))
    if isinstance(value, AmbiguousNumber) and typ in (int, float):
        shown = str(value) if len(value) <= 40 else f"{value[:27]}... ({len(value)} characters)"
        raise ConfigError(f"config key '{key}' is {shown!r}, {value.problem()}")
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' must be true or false, got {_short(value)}")
    if typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > MAX_INT:
                raise ConfigError(f"config key '{key}' is out of range, got {_short(value)}")
            return value
        raise ConfigError(f"config key '{key}' must be an integer, got {_short(value)}")
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise ConfigError(f"config key '{key}' must be finite, got {_short(value)}")
            if abs(number) > MAX_FLOAT:
                raise ConfigError(f"config key '{key}' is out of range (|value| <= {MAX_FLOAT:g}), got {_short(value)}")
            if 0 < abs(number) < MIN_POSITIVE:  # a subnormal or an underflow: 0 or a usable number, every key
                raise ConfigError(
                    f"config key '{key}' is too small to be a setting (0 or |value| >= {MIN_POSITIVE:g}), "
                    f"got {_short(value)}"
                )
            return number
        raise ConfigError(f"config key '{key}' must be a number, got {_short(value)}")
    if typ is str:
        if isinstance(value, str):
            return str(value)  # an AmbiguousNumber is its text
        raise ConfigError(f"config key '{key}' must be a string, got {_short(value)}")
    if typing.get_origin(typ) is tuple:  # tuple[int, int] (fixed length) or tuple[float, ...]
        args = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}' must be a list, got {_short(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        elif len(value) != len(args):
            raise ConfigError(f"config key '{key}' must be a list of {len(args)} values, got {_short(value)}")
        else:
            item_types = list(args)
        if len(value) > 64:
            raise ConfigError(f"config key '{key}' must be a list of at most 64 values")
        return tuple(_check_value(f"{key}[{i}]", v, t) for i, (v, t) in enumerate(zip(value, item_types)))
    raise ConfigError(f"config key '{key}' has an unsupported type")  # pragma: no cover


@functools.cache
def _hints(cls: type) -> dict[str, typing.Any]:
    """The field types of a config section's class (``typing.get_type_hints`` compiles each one anew)."""
    return typing.get_type_hints(cls)


def _merge(obj, data: dict, prefix: str = "", set_keys: list[str] | None = None) -> None:
    """Merge a nested dict into dataclass ``obj`` in place, validating keys and types; the dotted keys set
    are appended to ``set_keys`` when given."""
    if not isinstance(data, dict):
        raise ConfigError(f"config section '{prefix.rstrip('.') or '<root>'}' must be a mapping")
    hints = _hints(type(obj))  # type: ignore[arg-type]
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"unknown config key '{dotted}'")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            # a section whose keys are all commented out (``belief:`` alone) is YAML null: nothing set
            _merge(getattr(obj, key), {} if value is None else value, dotted + ".", set_keys)
        else:
            setattr(obj, key, _check_value(dotted, value, typ))
            if set_keys is not None:
                set_keys.append(dotted)


class RangeError(ConfigError):
    """A value out of range (``_validate``); ``key`` is the dotted key the message names first.

    A rule between two keys (a bound of ``key`` set by another key's value) is reported naming the key the
    user set, with both values (``_attributed``): in the rule's own words when it gives ``other``, else
    ``config key 'tracker.max_features' 1024 conflicts with 'tracker.orb_nfeatures' (300, its default):
    ...``, the other key found by putting each key the user set back at its default (``_pair_culprit``)."""

    def __init__(self, message: str, key: str, other: tuple[str, str] | None = None):
        super().__init__(message)
        self.key = key
        #: a rule between two keys: (the other key, the message naming it first), said instead when the
        #: user set that key and not ``key`` (``rate_hz=60`` is not an error of ``sim.step_hz``)
        self.other = other


def _need(ok: bool, key: str, what: str) -> None:
    if not ok:
        raise RangeError(f"config key '{key}' {what}", key)


def _need_in(
    value, key: str, low, high, why: str, unit: str = "", low_open: bool = False, high_open: bool = False
) -> None:
    """``_need`` of ``low <= value <= high`` (an open end where asked), naming the range, why and the value."""
    found = in_range(SimpleNamespace(v=value), "v", low, high, why, unit, low_open, high_open)
    if found:
        _need(False, key, found[0][1])


class Uses(typing.NamedTuple):
    """What the command that loads a config uses, so that a rule between two keys applies only where both
    keys are used (``_validate``)."""

    #: it flies the simulator (simulate, sitl, evaluate): the rules between the simulated camera and
    #: ``rate_hz`` apply; a command that reads a recording or a camera (process, inspect, onboard, ros2)
    #: checks each simulator key on its own range only (``rate_hz=60`` is a recording's rate)
    simulating: bool = True
    #: it lands a vehicle (onboard, ros2 and the simulator's commands): the rules between the landing's keys
    #: (``supervisor.*``) and the camera's apply; ``process`` and ``inspect`` only choose a site
    landing: bool = True


#: a command that flies the simulator and lands: every rule applies
EVERY_RULE = Uses()


def _validate(cfg: Config, uses: Uses = EVERY_RULE) -> None:
    """Range checks that types alone cannot express, section by section; the first failing one is the error.
    A rule between two keys applies only to a command that uses both (``Uses``)."""
    _check_parameter_sections(cfg)
    _check_method(cfg, uses.landing)
    _check_inputs(cfg)
    _check_simulator(cfg, uses.simulating)
    _check_live_and_gravity(cfg)
    _check_sizes(cfg)
    _check_crosscheck(cfg)


def _check_parameter_sections(cfg: Config) -> None:
    """The sections that check themselves (``problems()``): supervisor, tracker, the baselines."""
    if 0.5 < cfg.belief.tau < 1:  # first: the tightest range of release_belief (the dataclass knows no tau)
        _need_in(
            cfg.supervisor.release_belief,
            "supervisor.release_belief",
            round(1 - cfg.belief.tau, 9),  # 1 - 0.7 is 0.30000000000000004: 0.3 was refused (h18)
            cfg.belief.tau,
            "from 1 - belief.tau to belief.tau: below 1 - tau the site is as surely unsafe as tau made it surely "
            "safe, and a vehicle kept on it lands on what moved in; at tau a site is released as it commits",
            high_open=True,
        )
    for section in ("supervisor", "tracker"):
        for name, what in getattr(cfg, section).problems():
            _need(False, f"{section}.{name}", what)
    for section in ("px4_description", "px4_slp", "elevation_map"):
        for name, what in getattr(cfg.baselines, section).problems():
            _need(False, f"baselines.{section}.{name}", what)


#: the handover to LAND comes at least this many times the camera's minimum range above the site: the
#: height is the region's depth, and near the minimum range the site's depth and texture go before the
#: height does (in the simulator the track was lost at 0.27 m with a 0.2 m range; the handover never came)
HANDOVER_OVER_MIN_RANGE = 1.5
# why (in full): the height above the site is the region's depth, and near the camera's minimum range the track
# is lost before the handover to LAND comes (at 0.25 m over a 0.2 m range the simulated vehicle aborted low and
# flew into a box); the message says it short, so that a rule between two keys stays one readable line
HANDOVER_WHY = "near the camera's minimum range the track is lost before the handover to LAND"


def _check_method(cfg: Config, landing: bool = True) -> None:
    """The method: likelihood, belief, footprint, servo and execution, grid, cloud and cues (the handover's
    rule with the camera's range only for a command that lands, ``landing``)."""
    lk, b = cfg.likelihood, cfg.belief
    for name in ("w_f", "w_s", "w_o"):
        _need(getattr(lk, name) >= 0, f"likelihood.{name}", "must be >= 0")
    _need(lk.w_f + lk.w_s + lk.w_o > 0, "likelihood.w_f", "and w_s, w_o must not all be 0")
    _need_in(lk.p_min, "likelihood.p_min", 0, 0.5, "a clearly violated cue's safe-probability", "", True, True)
    _need_in(lk.p_max, "likelihood.p_max", 0.5, 1, "an ideal cue's safe-probability", "", True, True)
    for name in ("flatness_scale_m", "slope_scale_deg", "obstacle_scale_m", "sharpness"):
        _need(getattr(lk, name) > 0, f"likelihood.{name}", "must be > 0")
    _need(0.5 < b.alpha <= 1.0, "belief.alpha", "must be in (0.5, 1]")
    _need(0.0 < b.b0 < 1.0, "belief.b0", "must be in (0, 1)")
    _need(0.5 < b.tau < 1.0, "belief.tau", "must be in (0.5, 1)")
    _need(b.min_frames >= 1, "belief.min_frames", "must be >= 1")
    _need(cfg.feasibility.rho_min_m >= 0, "feasibility.rho_min_m", "must be >= 0")
    _need(
        not landing or cfg.supervisor.land_handover_m >= round(HANDOVER_OVER_MIN_RANGE * cfg.cloud.min_range_m, 9),
        "supervisor.land_handover_m",
        f"must be >= {HANDOVER_OVER_MIN_RANGE:g} x cloud.min_range_m "
        f"({HANDOVER_OVER_MIN_RANGE * cfg.cloud.min_range_m:g} m): {HANDOVER_WHY}, "
        f"got {cfg.supervisor.land_handover_m:g}",
    )
    # the servo's limits bound every command sent to the vehicle: a typo (1e6 m/s) must not lift them
    _need(0.01 <= cfg.ibvs.gain <= 10, "ibvs.gain", "must be in [0.01, 10]")
    # the tracker must follow the site from frame to frame: at 1.5 m/s the first alignment slid the tracked
    # point 0.65 m off a warehouse site and the vehicle landed beside it on a 0.51 m box (1 m/s: 0.075 m)
    _need_in(
        cfg.ibvs.v_xy_max_mps,
        "ibvs.v_xy_max_mps",
        0,
        1.0,
        "faster, the tracked point slides off the committed site during the alignment",
        " m/s",
        low_open=True,
    )
    _need(0 < cfg.ibvs.v_z_max_mps <= 5.0, "ibvs.v_z_max_mps", "must be in (0, 5] m/s")
    _need(cfg.execution.mode in EXECUTION_MODES, "execution.mode", f"must be one of {', '.join(EXECUTION_MODES)}")
    _need(cfg.execution.autopilot in AUTOPILOTS, "execution.autopilot", f"must be one of {', '.join(AUTOPILOTS)}")
    _need_in(cfg.execution.telemetry_hz, "execution.telemetry_hz", MIN_TELEMETRY_HZ, 400, TELEMETRY_WHY, " Hz")
    _need(cfg.rate_hz >= 0, "rate_hz", "must be >= 0")
    g = cfg.grid
    _need(0.01 <= g.resolution_m <= 1.0, "grid.resolution_m", "must be in [0.01, 1] m")
    _need(g.size_m >= 10 * g.resolution_m, "grid.size_m", "must be at least 10 cells")
    _need(g.size_m / g.resolution_m <= 4000, "grid.size_m", "gives more than 4000 cells per side")
    _need(0 < g.recenter_m < g.size_m / 2, "grid.recenter_m", "must be in (0, size_m / 2)")
    _need(cfg.cloud.pixel_stride >= 1, "cloud.pixel_stride", "must be >= 1")
    _need(0 <= cfg.cloud.min_range_m < cfg.cloud.max_range_m, "cloud.min_range_m", "must be >= 0 and < max_range_m")
    c = cfg.cues
    for name in ("flatness_window_m", "slope_window_m"):
        _need(getattr(c, name) >= 2 * g.resolution_m, f"cues.{name}", "must span at least 2 grid cells")
    _need(c.obstacle_radius_m >= 0, "cues.obstacle_radius_m", "must be >= 0")
    _need(c.min_points_per_cell >= 1, "cues.min_points_per_cell", "must be >= 1")


#: largest io.max_pose_speed_mps: beyond the fastest multirotors, so a larger value would switch the check off
MAX_POSE_SPEED_MPS = 150.0
#: largest io.max_pose_rate_dps: a MEMS gyro's full scale (2000 deg/s); a larger value would switch the check off
MAX_POSE_RATE_DPS = 2000.0


def _check_inputs(cfg: Config) -> None:
    """The readers: ROS topic names, the RealSense camera."""
    for name in ("depth_topic", "info_topic", "imu_topic", "pose_topic"):
        topic = getattr(cfg.io, name)
        _need(
            topic is None or (topic.startswith("/") and len(topic) > 1 and not any(c.isspace() for c in topic)),
            f"io.{name}",
            "must be null or a ROS topic name starting with '/'",
        )
    _need(
        0 < cfg.io.max_pose_speed_mps <= MAX_POSE_SPEED_MPS,
        "io.max_pose_speed_mps",
        f"must be in (0, {MAX_POSE_SPEED_MPS:g}] m/s",
    )
    _need(
        0 < cfg.io.max_pose_rate_dps <= MAX_POSE_RATE_DPS,
        "io.max_pose_rate_dps",
        f"must be in (0, {MAX_POSE_RATE_DPS:g}] deg/s",
    )
    rs = cfg.realsense
    for name in ("width", "height"):
        _need_in(getattr(rs, name), f"realsense.{name}", 1, 4096, "a stream profile's pixels", " px")
    _need_in(rs.fps, "realsense.fps", 1, 1000, "a stream profile's frame rate", " Hz")
    _need(rs.decimation in (1, 2, 3, 4, 5, 6, 7, 8), "realsense.decimation", "must be 1..8")
    _need(rs.timeout_s > 0, "realsense.timeout_s", "must be > 0")


SIGMA_WHY = "depth noise std = k z^2: a D435's k is ~0.0015 (2.4 cm at 4 m); at 0.02 the 10 m range is +-2 m"
#: a frame is placed with the ATTITUDE sample at most 0.1 s before it (``attitude_at``): a slower stream leaves
#: frames unplaced
MIN_TELEMETRY_HZ = 10.0
TELEMETRY_WHY = "a frame takes the attitude of at most 0.1 s before it, so at least 10 Hz; 400 Hz is ArduCopter's loop"
#: the slowest colour stream simulated, in depth frames per colour image: a RealSense's slowest colour (6 Hz)
#: beside its fastest depth (90 Hz) is 15; 30 leaves room, and beyond it the servo runs on a still picture
MAX_COLOR_EVERY_FRAMES = 30
COLOR_EVERY_WHY = "depth frames per fresh colour image: 1 when both run at one rate, 2 for colour at half of it"
JITTER_WHY = "the reported attitude's error: an autopilot's estimate is within a degree, 10 is a broken IMU"
FOOTPRINT_WHY = "a multirotor's footprint: the largest carrying a depth camera are ~3 m across"
TAU_WHY = "the vehicle's velocity response: multirotors follow in 0.1-1 s; beyond 2 s it ignores the servo"

#: largest |sim.vehicle.wind_mps| and sim.vehicle.gust_mps (a standard deviation) the simulator accepts (m/s)
MAX_WIND_MPS = 30.0


def _check_simulator(cfg: Config, simulating: bool = True) -> None:
    """The simulator and the search it flies (the rules with ``rate_hz`` only when ``simulating``)."""
    sim, sc, sv = cfg.sim, cfg.sim.camera, cfg.sim.vehicle
    _need_in(sim.step_hz, "sim.step_hz", 0, 10_000, "the physics rate", " Hz", low_open=True)
    if simulating and not (cfg.sim.step_hz >= cfg.rate_hz or cfg.rate_hz == 0):
        why = "the simulated camera takes at most one frame per physics step"
        raise RangeError(
            f"config key 'sim.step_hz' {sim.step_hz:g} must be >= rate_hz {cfg.rate_hz:g} ({why})",
            "sim.step_hz",
            other=(
                "rate_hz",
                f"config key 'rate_hz' {cfg.rate_hz:g} must be <= sim.step_hz {sim.step_hz:g} when simulating "
                f"({why}; raise sim.step_hz too)",
            ),
        )
    _need_in(sim.duration_limit_s, "sim.duration_limit_s", 0, 86_400, "a flight of at most a day", " s", low_open=True)
    _need(
        sim.intruder_after_commit_s == -1 or 0 <= sim.intruder_after_commit_s <= sim.duration_limit_s,
        "sim.intruder_after_commit_s",
        f"must be -1 (no intruder) or in [0, sim.duration_limit_s = {sim.duration_limit_s:g}] s, "
        f"got {sim.intruder_after_commit_s:g}",
    )
    for name in ("intruder_size_m", "intruder_height_m"):
        _need_in(getattr(sim, name), f"sim.{name}", 0, 10, "a box dropped onto the site", " m", low_open=True)
    for name in ("width", "height"):
        _need_in(getattr(sc, name), f"sim.camera.{name}", 1, MAX_IMAGE_SIDE_PX, "image pixels", " px")
    for name in ("fx", "fy"):
        _need_in(getattr(sc, name), f"sim.camera.{name}", 1, MAX_FLOAT, "a focal length in pixels", " px")
    _need_in(sc.min_range_m, "sim.camera.min_range_m", 0, 10, "a depth camera's nearest range", " m")
    _need_in(sc.max_range_m, "sim.camera.max_range_m", sc.min_range_m, 1000, "beyond min_range_m", " m", low_open=True)
    # std = k z^2: the D435's is ~0.0015 /m (2.4 cm at 4 m); at 0.02 /m the 10 m range is +-2 m, no camera
    _need_in(sc.range_sigma_per_m2, "sim.camera.range_sigma_per_m2", 0, 0.02, SIGMA_WHY, " 1/m")
    for name in ("dropout_prob", "edge_dropout_prob", "flying_pixel_prob"):
        _need_in(getattr(sc, name), f"sim.camera.{name}", 0, 1, "a probability")
    _need_in(sc.attitude_jitter_deg, "sim.camera.attitude_jitter_deg", 0, 10, JITTER_WHY, " deg")
    # a camera exposes within one frame period (the simulated camera runs at rate_hz, or at step_hz
    # with rate_hz 0): a longer one is a typo (1e3 s), not a camera
    frame_period_s = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 and simulating else 1.0 / cfg.sim.step_hz
    _need(
        0 <= sc.exposure_s <= frame_period_s,
        "sim.camera.exposure_s",
        f"must be in [0, {frame_period_s:g}] s (at most one frame period, 1 / rate_hz)",
    )
    _need_in(sc.color_every_frames, "sim.camera.color_every_frames", 1, MAX_COLOR_EVERY_FRAMES, COLOR_EVERY_WHY)
    _need(sc.renderer in SIM_RENDERERS, "sim.camera.renderer", f"must be one of {', '.join(SIM_RENDERERS)}")
    _need_in(sv.footprint_diameter_m, "sim.vehicle.footprint_diameter_m", 0.1, 5, FOOTPRINT_WHY, " m")
    _need_in(sv.velocity_time_constant_s, "sim.vehicle.velocity_time_constant_s", 0.01, 2, TAU_WHY, " s")
    _need_in(sv.accel_max_mps2, "sim.vehicle.accel_max_mps2", 0, 20, "at most 2 g", " m/s^2", low_open=True)
    _need_in(sv.tilt_max_deg, "sim.vehicle.tilt_max_deg", 0, 60, "a multirotor's tilt limit", " deg", True, True)
    # 30 m/s is a storm (Beaufort 11); a multirotor of this size cannot hold position in half of it, so a
    # larger value is a typo (1e3), not a scenario to simulate
    _need(abs(sv.wind_mps) <= MAX_WIND_MPS, "sim.vehicle.wind_mps", f"must be within +-{MAX_WIND_MPS:g} m/s")
    _need(0 <= sv.gust_mps <= MAX_WIND_MPS, "sim.vehicle.gust_mps", f"must be in [0, {MAX_WIND_MPS:g}] m/s")
    _need_in(
        sim.search.altitude_m,
        "sim.search.altitude_m",
        sc.min_range_m,
        sc.max_range_m,
        "within the simulated camera's range (sim.camera.min_range_m, max_range_m): the search must see the ground",
        " m",
        low_open=True,
        high_open=True,
    )
    # the supervisor's limits against the simulated camera: only where that camera flies (on a real vehicle
    # the same rules hold against cloud.min_range_m, above)
    _need(
        not simulating or cfg.supervisor.land_handover_m >= round(HANDOVER_OVER_MIN_RANGE * sc.min_range_m, 9),
        "supervisor.land_handover_m",
        f"must be >= {HANDOVER_OVER_MIN_RANGE:g} x sim.camera.min_range_m "
        f"({HANDOVER_OVER_MIN_RANGE * sc.min_range_m:g} m): {HANDOVER_WHY}, "
        f"got {cfg.supervisor.land_handover_m:g}",
    )
    if simulating and cfg.sim.search.altitude_m < sc.max_range_m:
        _need_in(
            cfg.supervisor.abort_climb_m,
            "supervisor.abort_climb_m",
            0,
            sc.max_range_m - cfg.sim.search.altitude_m,
            "sim.camera.max_range_m - sim.search.altitude_m: after an abort climb from the search altitude the "
            "simulated camera must still see the ground",
            " m",
            low_open=True,
        )
    se = cfg.search
    _need(se.pattern in SEARCH_PATTERNS, "search.pattern", f"must be one of {', '.join(SEARCH_PATTERNS)}")
    _need(0 < se.speed_mps <= 5.0, "search.speed_mps", "must be in (0, 5] m/s")
    _need(0 < se.spiral_step_m <= 50.0, "search.spiral_step_m", "must be in (0, 50] m")
    _need_in(se.time_limit_s, "search.time_limit_s", 0, 86_400, "a search of at most a day", " s", low_open=True)
    _need_in(se.min_altitude_m, "search.min_altitude_m", 0, 100, "the lowest spiral, above the pose's origin", " m")


#: the live view's size bounds (``_check_live_and_gravity``): points a cloud message, frames queued for the
#: publisher, messages a viewer's backlog holds
MAX_LIVE_CLOUD_POINTS = 1_000_000
MAX_LIVE_QUEUE_FRAMES = 64
MAX_LIVE_BACKLOG_MESSAGES = 1024
#: what one viewer's backlog may hold at most (bytes): ``live.backlog_messages`` times the largest message
#: (``live_message_bytes``). Each bound above held alone, their product did not: a stalled viewer took 1.6 GB,
#: three took 2.9 GB of a companion computer's 4-8 (h15 P2)
MAX_LIVE_BACKLOG_BYTES = 256 * 2**20
#: the largest image the live view is sized for (px): a RealSense D4xx's largest depth and colour profiles
LIVE_SIZING_IMAGE_PX = 1280 * 720


def live_image_stride(shape: tuple[int, ...], configured: int) -> int:
    """The pixel stride an image of ``shape`` (H, W, ...) is sent at: ``configured`` (``live.depth_decimation`` or
    ``image_decimation``), raised for an image larger than ``LIVE_SIZING_IMAGE_PX`` so that its message is no
    larger than that of a ``LIVE_SIZING_IMAGE_PX`` one (the backlog bound holds: 4096x4096 depth images were 33.5
    MB a message, +1.08 GB for one stalled viewer, h16 P12)."""
    h, w = int(shape[0]), int(shape[1])
    return max(configured, math.ceil(configured * math.sqrt(h * w / LIVE_SIZING_IMAGE_PX)))


def live_message_bytes(lv: LiveConfig) -> int:
    """The largest live message ``lv`` allows, at most (bytes): the cloud (12 bytes a point), the depth image
    (16-bit, ``depth_decimation``) or the colour image (a JPEG, at most its 3 bytes a pixel raw, ``image_decimation``)
    of a ``LIVE_SIZING_IMAGE_PX`` camera; a larger camera's images are sent decimated to that size
    (``live_image_stride``)."""
    return max(
        12 * lv.cloud_max_points,
        2 * LIVE_SIZING_IMAGE_PX // lv.depth_decimation**2,
        3 * LIVE_SIZING_IMAGE_PX // lv.image_decimation**2,
    )


def _check_live_and_gravity(cfg: Config) -> None:
    """The live view and the gravity estimate."""
    lv = cfg.live
    for name in ("color_hz", "depth_hz", "cloud_hz", "grid_hz", "cues_hz", "regions_hz", "landing_hz"):
        _need(0 <= getattr(lv, name) <= 100, f"live.{name}", "must be in [0, 100] (0 = off)")
    for name in ("image_decimation", "depth_decimation", "grid_decimation"):
        _need(1 <= getattr(lv, name) <= 16, f"live.{name}", "must be in 1..16")
    _need(1 <= lv.jpeg_quality <= 100, "live.jpeg_quality", "must be in 1..100")
    # sizes that set the live view's memory: bounded like every per-frame cost (a stalled viewer holds its whole
    # backlog; 2e9 grew a run's memory without limit, h13 F4)
    _need(
        1 <= lv.cloud_max_points <= MAX_LIVE_CLOUD_POINTS,
        "live.cloud_max_points",
        f"must be in 1..{MAX_LIVE_CLOUD_POINTS:,} (a 640x480 frame has 307,200 points; 16 MB a message)",
    )
    _need(1 <= lv.queue_frames <= MAX_LIVE_QUEUE_FRAMES, "live.queue_frames", f"must be in 1..{MAX_LIVE_QUEUE_FRAMES}")
    _need(
        1 <= lv.backlog_messages <= MAX_LIVE_BACKLOG_MESSAGES,
        "live.backlog_messages",
        f"must be in 1..{MAX_LIVE_BACKLOG_MESSAGES:,} (per viewer; a depth image is up to ~600 kB a message)",
    )
    largest = live_message_bytes(lv)
    _need(
        lv.backlog_messages * largest <= MAX_LIVE_BACKLOG_BYTES,
        "live.backlog_messages",
        f"times the largest live message (up to {largest / 2**20:.1f} MB: live.cloud_max_points, depth_decimation, "
        f"image_decimation) must be at most {MAX_LIVE_BACKLOG_BYTES // 2**20} MB a viewer, got {lv.backlog_messages}: "
        f"at most {MAX_LIVE_BACKLOG_BYTES // largest} here",
    )
    gr = cfg.gravity
    _need_in(gr.voxel_m, "gravity.voxel_m", 1e-3, 10, "the plane fit's voxel", " m")
    _need_in(gr.ransac_distance_m, "gravity.ransac_distance_m", 0, 10, "the plane's inlier distance", " m", True)
    _need(10 <= gr.ransac_iterations <= 100_000, "gravity.ransac_iterations", "must be in [10, 100000]")


def _check_sizes(cfg: Config) -> None:
    """Sizes that set memory or run time, bounded so a typo (1e6 m) is one error line, not a hang."""
    g, c, b = cfg.grid, cfg.cues, cfg.belief
    sc = cfg.sim.camera
    # sizes that set memory or run time: bounded so a typo (1e6 m) is one error line, not a hang
    _need(0 <= cfg.seed <= MAX_INT, "seed", f"must be in [0, {MAX_INT}]")
    _need(cfg.rate_hz <= 1000, "rate_hz", "must be <= 1000")
    _need(cfg.cloud.max_range_m <= 1000, "cloud.max_range_m", "must be <= 1000 m")
    _need(cfg.cloud.pixel_stride <= 64, "cloud.pixel_stride", "must be <= 64")
    for name in ("flatness_window_m", "slope_window_m"):
        _need(getattr(c, name) <= min(10.0, g.size_m / 2), f"cues.{name}", "must be <= 10 m and <= grid.size_m / 2")
    _need(
        c.obstacle_radius_m <= min(5.0, g.size_m / 4), "cues.obstacle_radius_m", "must be <= 5 m and <= grid.size_m / 4"
    )
    _need(cfg.feasibility.rho_min_m <= g.size_m / 2, "feasibility.rho_min_m", "must be <= grid.size_m / 2")
    _need(b.min_frames <= 65535, "belief.min_frames", "must be <= 65535 (the support count saturates there)")
    _need(c.min_points_per_cell <= 1_000_000, "cues.min_points_per_cell", "must be <= 1000000")
    from evland3d.geometry.camera import intrinsics_problem
    from evland3d.types import CameraIntrinsics

    camera_problem = intrinsics_problem(CameraIntrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy))
    _need(
        camera_problem is None, "sim.camera", f"is no plausible camera: {camera_problem} (set cx, cy, fx, fy with it)"
    )


#: the smallest ``crosscheck.ransac_distance_m``: the cross-check's cells are means of a few points whose depth
#: noise at the 4 m search height is ~2 cm (sim.camera.range_sigma_per_m2 0.0015 x 4^2), ~5 mm for a cell (the
#: default 0.02 m is 4x that); on the sample recording 2 mm refuses every commit, 5 mm commits as the default does
CROSSCHECK_MIN_INLIER_DISTANCE_M = 0.005


def _check_crosscheck(cfg: Config) -> None:
    """The commit cross-check."""
    g = cfg.grid
    x = cfg.crosscheck
    _need(1 <= x.frames_kept <= 30, "crosscheck.frames_kept", "must be in [1, 30]")
    _need(0 <= x.margin_m <= 1.0, "crosscheck.margin_m", "must be in [0, 1] m")
    _need(0.005 <= x.cell_m <= g.resolution_m, "crosscheck.cell_m", "must be in [0.005 m, grid.resolution_m]")
    _need(x.min_points_per_cell >= 1, "crosscheck.min_points_per_cell", "must be >= 1")
    _need(0 < x.min_coverage <= 1, "crosscheck.min_coverage", "must be in (0, 1]")
    _need(
        x.ransac_distance_m >= CROSSCHECK_MIN_INLIER_DISTANCE_M,
        "crosscheck.ransac_distance_m",
        f"must be >= {CROSSCHECK_MIN_INLIER_DISTANCE_M:g} m (the plane's inlier distance: below the cell means' "
        f"depth noise at the search height no surface has its cells within it, and every commit would be "
        f"refused), got {x.ransac_distance_m:g}",
    )
    _need(x.ransac_iterations >= 10, "crosscheck.ransac_iterations", "must be >= 10")
    _need(x.normal_radius_m >= 2 * x.cell_m, "crosscheck.normal_radius_m", "must span at least 2 cells (2 * cell_m)")
    _need(0 < x.tilt_max_deg < 90, "crosscheck.tilt_max_deg", "must be in (0, 90)")
    _need(0 < x.inlier_ratio_min <= 1, "crosscheck.inlier_ratio_min", "must be in (0, 1]")
    _need(x.rms_max_m > 0, "crosscheck.rms_max_m", "must be > 0")
    _need(x.step_max_m > 0, "crosscheck.step_max_m", "must be > 0")
    _need(0 < x.normal_spread_max_deg < 90, "crosscheck.normal_spread_max_deg", "must be in (0, 90)")
    _need(1 <= x.veto_frames <= 65535, "crosscheck.veto_frames", "must be in [1, 65535]")
    rho = cfg.feasibility.rho_min_m
    if x.enable and rho < 3 * x.cell_m:  # from 3 cells on the disk holds 28 or more: no count needed
        from evland3d.assessment.crosscheck import MIN_CELLS, footprint_cell_count  # loads Open3D: only here

        held = footprint_cell_count(rho, x)
        _need(
            held >= MIN_CELLS,
            "feasibility.rho_min_m",
            f"must hold at least {MIN_CELLS} of the cross-check's {x.cell_m:g} m cells "
            f"(crosscheck.cell_m), the fewest it fits a plane to; it holds {held}, so every commit would be "
            f"refused: make it {2.1 * x.cell_m:.3g} m or more, or crosscheck.cell_m smaller",
        )


def parse_override(text: str) -> tuple[list[str], object]:
    """``"belief.tau=0.8"`` -> (["belief", "tau"], 0.8). Values are parsed as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"--set expects KEY=VALUE, got '{text}'")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set expects KEY=VALUE, got '{text}'")
    if "" in key.split("."):  # `.a`, `a..b`, `grid.`: was "unknown config key ''"
        raise ConfigError(f"--set {key}: the key has an empty part (keys are dotted names: grid.resolution_m)")
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"--set {key}: value longer than {MAX_CONFIG_BYTES >> 20} MiB")
    try:
        value = _yaml_value(raw) if raw.strip() else ""
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: an integer over Python's 4300-digit limit
        if raw.lstrip()[:1] in ("{", "["):  # meant as a mapping or list: say why it is none
            raise ConfigError(f"--set {key}: not valid YAML ({_yaml_problem(exc)})") from None
        value = raw  # a plain string (a path, a name)
    except RecursionError:
        raise ConfigError(f"--set {key}: value nested too deeply") from None
    return key.split("."), value


def refuse_no_config_file(path: str | Path) -> None:
    """ConfigError naming ``path`` when it is no file a config could be read from (not found, a broken
    link, a folder). The config loader's first check; also run before a run's outputs are checked
    (``cli``), so ``--config DIR --log DIR/l.jsonl`` says DIR is a folder, not that the log lies in it."""
    from evland3d.inputs import file_problem

    p = Path(path)
    why = file_problem(p)
    if why == "not found" or (why or "").startswith("broken symbolic link"):
        raise ConfigError(f"{p}: config file not found" + (" (broken symbolic link)" if p.is_symlink() else ""))
    if why == "is a folder":
        raise ConfigError(f"{p}: is a folder, not a config file")


def _read_config_file(path: str | Path) -> dict:
    """The YAML mapping of the config file ``path``; ConfigError naming the file when it cannot be one."""
    from evland3d.inputs import InputProblem, decode_text, read_bounded

    p = Path(path)
    refuse_no_config_file(p)
    try:  # bounded: /dev/zero or a huge file is refused, not read whole; a FIFO is refused, not waited on
        raw = read_bounded(p, MAX_CONFIG_BYTES)
    except InputProblem as exc:
        what = f"cannot read the config file ({exc.cause})" if exc.cause else f"{exc}, not a config file"
        raise ConfigError(f"{p}: {what}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: larger than {MAX_CONFIG_BYTES >> 20} MiB, not a config file")
    try:
        text = decode_text(raw)
    except InputProblem as exc:
        raise ConfigError(f"{p}: {exc}") from None
    try:
        return parse_yaml_text(text) or {}
    except YamlProblem as exc:
        raise ConfigError(f"{p}: {exc}") from None


def load_config(
    path: str | Path | None = None,
    overrides: typing.Iterable[str] = (),
    override_label: str = "--set",
    simulating: bool = True,
    landing: bool = True,
) -> Config:
    """Defaults, then the YAML file ``path`` (if given), then ``overrides`` in order.

    ``simulating`` (default): the config will fly the simulator, so the rules between the simulated camera
    and ``rate_hz`` apply too; ``False`` for a command that reads a recording or a camera. ``landing``
    (default): the command lands a vehicle, so the rules between the landing's keys and the camera's apply;
    ``False`` for ``process`` and ``inspect`` (``Uses``).

    Every ConfigError names its source: one from the file starts with the file's path, one from an
    override ends with ``(from --set KEY=VALUE)`` (``override_label`` instead of ``--set`` where the
    overrides come from elsewhere, e.g. ROS parameters).
    """
    cfg = Config()
    data = None
    set_by: dict[str, str] = {}  # dotted key -> who set it last: "file" or the --set text
    if path is not None:
        data = _read_config_file(path)
        file_keys: list[str] = []
        try:
            _merge(cfg, data, set_keys=file_keys)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        set_by.update(dict.fromkeys(file_keys, "file"))
    for text in overrides:
        keys, value = parse_override(text)
        nested: typing.Any = value
        for k in reversed(keys):
            nested = {k: nested}
        set_keys: list[str] = []
        try:
            _merge(cfg, nested, set_keys=set_keys)
        except ConfigError as exc:
            raise ConfigError(f"{exc} (from {_set_text(text, override_label)})") from None
        if not set_keys:  # grid=null, grid={}: a section given nothing, which a file may do but a --set means
            raise ConfigError(  # to change something (it kept an earlier grid.resolution_m=0.2 silently)
                f"{_set_text(text, override_label)} sets nothing: '{'.'.join(keys)}' is a section; "
                f"set its keys ({'.'.join(keys)}.KEY=VALUE)"
            )
        set_by.update(dict.fromkeys(set_keys, text))
    uses = Uses(simulating, landing)
    try:
        _validate(cfg, uses)
    except RangeError as exc:
        exc = _of_the_key_set(exc, cfg, path, set_by, uses)
        raise _attributed(_with_value(exc, cfg), path, data, set_by, override_label, uses) from None
    return cfg


def _value_at(cfg: typing.Any, dotted: str) -> typing.Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _source_of(key: str, set_by: dict[str, str]) -> str | None:
    """Who set ``key`` (a section: the last of its keys that was set), None for its default."""
    if key in set_by:
        return set_by[key]
    inside = [k for k in set_by if k.startswith(key + ".")]
    return set_by[inside[-1]] if inside else None


def _pair_culprit(exc: RangeError, cfg: Config, set_by: dict[str, str], uses: Uses) -> str | None:
    """The key set elsewhere than ``exc.key`` whose value breaks the rule ``exc`` reports, or None.

    A key is tried by putting it back at its default: if the config then holds, or fails another rule, the
    rule ``exc`` reports is one between the two. The keys set last are tried first. Only asked when the
    user did not set ``exc.key`` on the command line (its default, or the file's value against a --set)."""
    own = _source_of(exc.key, set_by)
    default = Config()
    for key in reversed(list(set_by)):
        if set_by[key] == own or key == exc.key or key.startswith(exc.key + ".") or exc.key.startswith(key + "."):
            continue
        trial = copy.deepcopy(cfg)
        parent, _, name = key.rpartition(".")
        setattr(_value_at(trial, parent) if parent else trial, name, copy.deepcopy(_value_at(default, key)))
        try:
            _validate(trial, uses)
        except RangeError as again:
            if again.key == exc.key and str(again) == str(exc):
                continue  # the same error without it: not this key
        return key
    return None


def _of_the_key_set(exc: RangeError, cfg: Config, path, set_by: dict[str, str], uses: Uses) -> RangeError:
    """``exc`` naming the key the user set when its rule is one between two keys and the user set the other:
    the rule's own words (``RangeError.other``), else both keys and both values before ``exc``'s message."""
    own = _source_of(exc.key, set_by)
    if own is not None and own != "file":
        return exc  # the user set this key on the command line: the message names it already
    if exc.other is not None and exc.other[0] in set_by and set_by[exc.other[0]] != own:
        return RangeError(exc.other[1], exc.other[0], other=(exc.key, str(exc)))  # its words name both values
    culprit = _pair_culprit(exc, cfg, set_by, uses)
    if culprit is None:
        return exc
    whose = "its default" if own is None else f"from {path}"
    value = _value_at(cfg, exc.key)
    held = f"{_plain(value)!r}, {whose}" if not dataclasses.is_dataclass(value) else whose
    message = f"config key '{culprit}' {_plain(_value_at(cfg, culprit))!r} conflicts with '{exc.key}' ({held}): "
    return RangeError(message + str(_with_value(exc, cfg)), culprit, other=(exc.key, str(exc)))


def _plain(value: typing.Any) -> typing.Any:
    """A config value as the user wrote it: a tuple as a list."""
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def _with_value(exc: RangeError, cfg: Config) -> RangeError:
    """``exc`` ending with the value its key holds (``..., got -0.0``), if its message does not say it already.

    The one place every range error gets its value: a check written as ``_need(cond, key, "must be in ...")``
    names the range only (``belief.tau=-0.0`` said "must be in (0.5, 1)" and not what it got)."""
    if " got " in str(exc) or exc.other is not None:  # said already (a rule between keys names both values)
        return exc
    value: typing.Any = cfg
    for part in exc.key.split("."):
        if not hasattr(value, part):
            return exc  # the key names no value (a rule between keys names its first one)
        value = getattr(value, part)
    if dataclasses.is_dataclass(value):
        return exc
    return RangeError(f"{exc}, got {value!r}", exc.key)


def _set_text(text: str, label: str = "--set") -> str:
    return f"{label} {text if len(text) <= 80 else text[:77] + '...'}"


def _attributed(
    exc: RangeError, path, data, set_by: dict[str, str], label: str = "--set", uses: Uses = EVERY_RULE
) -> ConfigError:
    """``exc`` saying where its value came from: ``PATH: ...`` when the config file set the key (or, for a
    key left at its default, when the file alone is out of range), ``... (from --set K=V)`` for an override.
    A rule between two keys names the one the user set (``_of_the_key_set``, before)."""
    source = set_by.get(exc.key)
    if source is None:  # "sim.camera" names a section: the last of its keys that was set
        inside = [k for k in set_by if k.startswith(exc.key + ".")]
        source = set_by[inside[-1]] if inside else None
    if source is None and data is not None:  # a default out of range with another key: is it the file's?
        alone = Config()
        _merge(alone, data)
        try:
            _validate(alone, uses)
        except RangeError:
            source = "file"
    if source == "file":
        return ConfigError(f"{path}: {exc}")
    if source is not None:
        return ConfigError(f"{exc} (from {_set_text(source, label)})")
    return ConfigError(str(exc))


def to_dict(cfg: Config) -> dict:
    """The resolved config as plain YAML-able data (tuples as lists)."""

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


def dump_config(cfg: Config, path: str | Path) -> None:
    """The resolved config as YAML, written atomically (``OutputError`` if it cannot be)."""
    from evland3d.outputs import write_atomic

    write_atomic(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
