"""Typed configuration: one frozen-ish dataclass per stage, loaded from YAML.

``load_config(path, overrides)`` starts from the defaults below (the paper's
Table I values for the contract keys), merges a YAML file, then ``--set``
overrides (``"belief.tau=0.8"``). Unknown keys and wrong types raise
``ConfigError`` naming the dotted key. ``to_dict`` gives the resolved config
that every run writes as ``config.yaml``.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from evland3d.errors import ConfigError


@dataclass
class LikelihoodConfig:
    """Cue weights (paper Table I) and the scales of the bounded cue likelihoods.

    Each cue c maps to a safe-probability p(c) = p_min + (p_max - p_min) / (1 + (c / c0)^k),
    decreasing from p_max (c = 0) through the midpoint at c = c0 to p_min.
    """

    w_f: float = 0.4
    w_s: float = 0.2
    w_o: float = 0.4
    flatness_scale_m: float = 0.02    # plane-fit RMS residual at the curve's midpoint
    slope_scale_deg: float = 8.0      # slope at the curve's midpoint
    obstacle_scale_m: float = 0.04    # height step at the curve's midpoint: between floor noise
                                      # (median 1.8 cm) and what a 5-8 cm step reads (median 4.3 cm);
                                      # scripts/cue_distributions.py
    sharpness: float = 4.0            # exponent k of the likelihood curves
    p_max: float = 0.8                # safe-probability of an ideal cue: L1/L0 <= 4 per frame
    p_min: float = 0.02               # safe-probability of a clearly violated cue


@dataclass
class BeliefConfig:
    """Per-cell Bayes filter with Markov persistence (paper Sec. II-D)."""

    alpha: float = 0.95
    b0: float = 0.5
    tau: float = 0.75
    temporal: bool = True   # false = frame-wise ablation: no memory, each frame decides alone
    min_frames: int = 3     # a cell counts as safe only after this many frames of evidence for safe (temporal mode);
                            # with min_frames 1, one perfect frame (b = 0.8) could commit


@dataclass
class FeasibilityConfig:
    rho_min_m: float = 0.55
    enforce: bool = True    # false = no footprint constraint (ablation)


@dataclass
class IbvsConfig:
    gain: float = 0.8
    v_xy_max_mps: float = 0.25
    v_z_max_mps: float = 0.30


@dataclass
class ExecutionConfig:
    mode: str = "ibvs"   # ibvs: velocity setpoints in GUIDED, LAND at the last 0.6 m;
    #                      landing_target: align in GUIDED, then LAND with LANDING_TARGET (ArduPilot PLND_TYPE=1)


@dataclass
class GridConfig:
    """Rolling 2-D world grid: a fixed-size window that follows the camera."""

    resolution_m: float = 0.10
    size_m: float = 20.0
    recenter_m: float = 2.0   # shift the window when the camera is this far from its centre


@dataclass
class CloudConfig:
    pixel_stride: int = 2     # use every n-th pixel in u and v (like a decimation filter)
    min_range_m: float = 0.2
    max_range_m: float = 10.0


@dataclass
class CuesConfig:
    """Neighbourhood sizes of the geometric cues on the height field."""

    flatness_window_m: float = 0.5   # side of the square patch for the local plane fit
    slope_window_m: float = 0.5      # side of the square patch for the slope plane fit
    obstacle_radius_m: float = 0.2   # height steps within this radius count against a cell
    min_points_per_cell: int = 3     # cells with fewer points are unobserved this frame


@dataclass
class GravityConfig:
    """Dominant-plane gravity (used when the recording has no pose and no IMU)."""

    voxel_m: float = 0.05
    ransac_distance_m: float = 0.03
    ransac_iterations: int = 200
    accel_min_mps2: float = 5.0      # accelerometer norms below this are rejected


@dataclass
class RealSenseConfig:
    """Live camera (``--source realsense``): stream profile and post-processing."""

    width: int = 848            # the D435's best depth resolution
    height: int = 480
    fps: int = 30
    decimation: int = 1         # RealSense decimation filter magnitude (1 = off; cloud.pixel_stride thins already)
    spatial: bool = True        # edge-preserving spatial smoothing
    temporal: bool = False      # off: the belief filter does the temporal fusion, and this filter smears movers
    hole_filling: bool = False  # off: unknown must stay unknown
    imu: bool = True            # use the accelerometer when the camera has one (D435i, D455)
    color: bool = True
    timeout_s: float = 2.0      # a frame not arriving within this is a stale stream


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
    exposure_s: float = 0.008       # image exposure for the motion blur


@dataclass
class SimVehicleConfig:
    footprint_diameter_m: float = 0.95
    velocity_time_constant_s: float = 0.4
    accel_max_mps2: float = 2.5
    tilt_max_deg: float = 25.0
    wind_mps: float = 0.0        # mean wind speed (world x)
    gust_mps: float = 0.0        # gust standard deviation


@dataclass
class SimSearchConfig:
    altitude_m: float = 4.0          # the simulated flight starts (and so searches) this high above the ground


SEARCH_PATTERNS = ("spiral", "hover")


@dataclass
class SearchConfig:
    """Who flies the search (before a commit and after an abort): the companion or the pilot/mission.

    ``spiral``: in GUIDED the companion flies an outward square spiral centred on, and at the
    altitude of, the pose of the first frame of the search, at ``speed_mps``, for at most
    ``time_limit_s`` from the start of the run, then holds. ``hover``: the companion sends nothing
    while it searches; the pilot or the autopilot's mission moves the vehicle.
    """

    pattern: str = "spiral"
    speed_mps: float = 0.5           # horizontal speed of the spiral (the link's limit covers it)
    spiral_step_m: float = 2.0       # leg growth of the outward square spiral
    time_limit_s: float = 90.0


@dataclass
class SimConfig:
    step_hz: float = 50.0            # physics rate; the camera runs at rate_hz
    duration_limit_s: float = 180.0
    intruder_after_commit_s: float = -1.0   # >= 0: a box drops onto the committed site this long after the commit
    intruder_size_m: float = 0.6
    intruder_height_m: float = 0.5
    camera: SimCameraConfig = field(default_factory=SimCameraConfig)
    vehicle: SimVehicleConfig = field(default_factory=SimVehicleConfig)
    search: SimSearchConfig = field(default_factory=SimSearchConfig)


@dataclass
class Config:
    rate_hz: float = 10.0            # belief update rate; faster recordings are thinned to it (0 = every frame)
    seed: int = 0
    likelihood: LikelihoodConfig = field(default_factory=LikelihoodConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    feasibility: FeasibilityConfig = field(default_factory=FeasibilityConfig)
    ibvs: IbvsConfig = field(default_factory=IbvsConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)
    cues: CuesConfig = field(default_factory=CuesConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    search: SearchConfig = field(default_factory=SearchConfig)


EXECUTION_MODES = ("ibvs", "landing_target")


def _check_value(key: str, value, typ):
    """Return ``value`` converted to ``typ`` or raise ConfigError naming ``key``."""
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' must be true or false, got {value!r}")
    if typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' must be an integer, got {value!r}")
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(float(value)):
                raise ConfigError(f"config key '{key}' must be finite, got {value!r}")
            return float(value)
        raise ConfigError(f"config key '{key}' must be a number, got {value!r}")
    if typ is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key '{key}' must be a string, got {value!r}")
    raise ConfigError(f"config key '{key}' has an unsupported type")  # pragma: no cover


def _merge(obj, data: dict, prefix: str = "") -> None:
    """Merge a nested dict into dataclass ``obj`` in place, validating keys and types."""
    if not isinstance(data, dict):
        raise ConfigError(f"config section '{prefix.rstrip('.') or '<root>'}' must be a mapping")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"unknown config key '{dotted}'")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            _merge(getattr(obj, key), value, dotted + ".")
        else:
            setattr(obj, key, _check_value(dotted, value, typ))


def _validate(cfg: Config) -> None:
    """Range checks that types alone cannot express."""
    def need(ok: bool, key: str, what: str):
        if not ok:
            raise ConfigError(f"config key '{key}' {what}")

    lk, b = cfg.likelihood, cfg.belief
    for name in ("w_f", "w_s", "w_o"):
        need(getattr(lk, name) >= 0, f"likelihood.{name}", "must be >= 0")
    need(lk.w_f + lk.w_s + lk.w_o > 0, "likelihood.w_f", "and w_s, w_o must not all be 0")
    need(0 < lk.p_min < 0.5 < lk.p_max < 1, "likelihood.p_min", "and p_max need 0 < p_min < 0.5 < p_max < 1")
    for name in ("flatness_scale_m", "slope_scale_deg", "obstacle_scale_m", "sharpness"):
        need(getattr(lk, name) > 0, f"likelihood.{name}", "must be > 0")
    need(0.5 < b.alpha <= 1.0, "belief.alpha", "must be in (0.5, 1]")
    need(0.0 < b.b0 < 1.0, "belief.b0", "must be in (0, 1)")
    need(0.5 < b.tau < 1.0, "belief.tau", "must be in (0.5, 1)")
    need(b.min_frames >= 1, "belief.min_frames", "must be >= 1")
    need(cfg.feasibility.rho_min_m >= 0, "feasibility.rho_min_m", "must be >= 0")
    need(cfg.ibvs.gain > 0, "ibvs.gain", "must be > 0")
    need(cfg.ibvs.v_xy_max_mps > 0, "ibvs.v_xy_max_mps", "must be > 0")
    need(cfg.ibvs.v_z_max_mps > 0, "ibvs.v_z_max_mps", "must be > 0")
    need(cfg.execution.mode in EXECUTION_MODES, "execution.mode", f"must be one of {', '.join(EXECUTION_MODES)}")
    need(cfg.rate_hz >= 0, "rate_hz", "must be >= 0")
    g = cfg.grid
    need(0.01 <= g.resolution_m <= 1.0, "grid.resolution_m", "must be in [0.01, 1] m")
    need(g.size_m >= 10 * g.resolution_m, "grid.size_m", "must be at least 10 cells")
    need(g.size_m / g.resolution_m <= 4000, "grid.size_m", "gives more than 4000 cells per side")
    need(0 < g.recenter_m < g.size_m / 2, "grid.recenter_m", "must be in (0, size_m / 2)")
    need(cfg.cloud.pixel_stride >= 1, "cloud.pixel_stride", "must be >= 1")
    need(0 <= cfg.cloud.min_range_m < cfg.cloud.max_range_m, "cloud.min_range_m", "must be >= 0 and < max_range_m")
    c = cfg.cues
    for name in ("flatness_window_m", "slope_window_m"):
        need(getattr(c, name) >= 2 * g.resolution_m, f"cues.{name}", "must span at least 2 grid cells")
    need(c.obstacle_radius_m >= 0, "cues.obstacle_radius_m", "must be >= 0")
    need(c.min_points_per_cell >= 1, "cues.min_points_per_cell", "must be >= 1")
    rs = cfg.realsense
    need(rs.width > 0 and rs.height > 0 and rs.fps > 0, "realsense.width", "height and fps must be > 0")
    need(rs.decimation in (1, 2, 3, 4, 5, 6, 7, 8), "realsense.decimation", "must be 1..8")
    need(rs.timeout_s > 0, "realsense.timeout_s", "must be > 0")
    sc = cfg.sim.camera
    need(sc.width > 0 and sc.height > 0 and sc.fx > 0 and sc.fy > 0, "sim.camera.fx",
         "and fy, width, height must be > 0")
    need(0 <= sc.min_range_m < sc.max_range_m, "sim.camera.min_range_m", "must be >= 0 and < max_range_m")
    for name in ("dropout_prob", "edge_dropout_prob", "flying_pixel_prob"):
        need(0 <= getattr(sc, name) <= 1, f"sim.camera.{name}", "must be in [0, 1]")
    need(sc.exposure_s >= 0, "sim.camera.exposure_s", "must be >= 0")
    need(cfg.sim.intruder_size_m > 0 and cfg.sim.intruder_height_m > 0, "sim.intruder_size_m",
         "and intruder_height_m must be > 0")
    sv = cfg.sim.vehicle
    need(sv.footprint_diameter_m > 0, "sim.vehicle.footprint_diameter_m", "must be > 0")
    need(sv.velocity_time_constant_s > 0 and sv.accel_max_mps2 > 0, "sim.vehicle.accel_max_mps2",
         "and velocity_time_constant_s must be > 0")
    need(0 < sv.tilt_max_deg < 60, "sim.vehicle.tilt_max_deg", "must be in (0, 60)")
    need(cfg.sim.search.altitude_m > 0, "sim.search.altitude_m", "must be > 0")
    se = cfg.search
    need(se.pattern in SEARCH_PATTERNS, "search.pattern", f"must be one of {', '.join(SEARCH_PATTERNS)}")
    need(0 < se.speed_mps <= 5.0, "search.speed_mps", "must be in (0, 5] m/s")
    need(0 < se.spiral_step_m <= 50.0, "search.spiral_step_m", "must be in (0, 50] m")
    need(se.time_limit_s > 0, "search.time_limit_s", "must be > 0")
    need(cfg.sim.step_hz >= cfg.rate_hz > 0 or cfg.rate_hz == 0, "sim.step_hz", "must be >= rate_hz")
    gr = cfg.gravity
    need(gr.voxel_m > 0 and gr.ransac_distance_m > 0, "gravity.voxel_m", "and ransac_distance_m must be > 0")
    need(gr.ransac_iterations >= 10, "gravity.ransac_iterations", "must be >= 10")


def parse_override(text: str) -> tuple[list[str], object]:
    """``"belief.tau=0.8"`` -> (["belief", "tau"], 0.8). Values are parsed as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"--set expects KEY=VALUE, got '{text}'")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set expects KEY=VALUE, got '{text}'")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def load_config(path: str | Path | None = None, overrides: typing.Iterable[str] = ()) -> Config:
    """Defaults, then the YAML file ``path`` (if given), then ``overrides`` in order."""
    cfg = Config()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"{p}: not valid YAML ({first})") from None
        try:
            _merge(cfg, data)
        except ConfigError as exc:
            raise ConfigError(f"{p}: {exc}") from None
    for text in overrides:
        keys, value = parse_override(text)
        nested: object = value
        for k in reversed(keys):
            nested = {k: nested}
        try:
            _merge(cfg, nested)
        except ConfigError as exc:
            raise ConfigError(f"{exc} (from --set {text})") from None
    _validate(cfg)
    return cfg


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def dump_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
