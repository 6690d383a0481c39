"""The evaluation suite: scenes x seeds, every method on the same frames, scored against the mesh's truth.

A *job* is one (case, seed): a plain, picklable dict (see :func:`make_jobs`).
:func:`run_job` builds the scene, renders one scripted search flight with the
ray-cast camera and its noise (an outward square spiral at search altitude, the
same path as ``simulate``'s search phase, flown kinematically), and feeds every
frame to every method in lockstep, so all methods see the very same frames.
Each method's first commit is scored with the ground truth of
:mod:`evland3d.sim.ground_truth`: the true clearance of the committed site
against the vehicle radius (an *unsafe* commit has clearance below it), and,
on scenes where no site exists, whether the method correctly committed none.
Optionally (``land``) the full method also flies a closed-loop landing
(:func:`evland3d.sim.runner.simulate_flight`) for the landing success,
crash and touchdown-error columns. Returns plain dicts, one per method.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from evland3d.assessment.baselines import Px4DescriptionRule
from evland3d.assessment.elevation_map import ElevationMapBaseline
from evland3d.assessment.px4_slp import Px4SafeLandingPlanner
from evland3d.config import BaselinesConfig, BeliefConfig, LikelihoodConfig, load_config
from evland3d.errors import ConfigError, FrameError
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

#: 424x240 camera at fx = fy = 212, every pixel: the ground sampling of 848x480 at stride 2, a quarter of the rays
SMALL_CAMERA = [
    "sim.camera.width=424",
    "sim.camera.height=240",
    "sim.camera.fx=212.0",
    "sim.camera.fy=212.0",
    "sim.camera.cx=212.0",
    "sim.camera.cy=120.0",
    "cloud.pixel_stride=1",
]


@dataclass(frozen=True)
class PhantomPatch:
    """A transient sensor artefact: inside ``rect`` (world xy, metres) the depth reads as the plane z = ``z_m``.

    Models a specular or reflective sheet that returns a perfectly flat surface
    in ``frames`` (frame indices) only; the geometry (and the truth) is unchanged.
    """

    rect: tuple[float, float, float, float]
    z_m: float
    frames: tuple[int, ...]


@dataclass(frozen=True)
class Case:
    """One evaluation case: a built-in scene, optionally with a transient artefact."""

    scene: str
    what: str
    artefact: PhantomPatch | None = None


CASES: dict[str, Case] = {
    "warehouse": Case("warehouse", "rack rows, pallets, cartons: sites on the open floor"),
    "rubble": Case("rubble", "rough rubble, one cleared 2 m patch 3-4.5 m away"),
    "crates": Case("crates", "small crates on rough ground, one 1.7 m pallet 2-3 m away"),
    "open_clutter": Case("open_clutter", "open floor with small clutter"),
    "ramp": Case("ramp", "smooth 20 deg ramp: no site"),
    "undersized": Case("undersized", "flat patches all smaller than the footprint on rough ground: no site"),
    "transient": Case(
        "rough_field",
        "rough ground (no site); a 2.2 m patch reads perfectly flat in frames 4-5",
        PhantomPatch((0.2, -1.1, 2.4, 1.1), 0.0, (4, 5)),
    ),
}

#: the compared methods: name -> (kind, config overrides). Kinds: "pipeline" (SitePipeline),
#: "px4_desc" (:mod:`evland3d.assessment.baselines`), "px4_slp" (:mod:`evland3d.assessment.px4_slp`),
#: "elevmap" (:mod:`evland3d.assessment.elevation_map`). The grid's ablations (framewise, no_footprint)
#: run without the commit cross-check, so each differs from ``no_crosscheck`` in one grid component only
#: (the cross-check tests the footprint itself, which would undo the no-footprint ablation).
METHODS: dict[str, tuple[str, list[str]]] = {
    "full": ("pipeline", []),
    "no_crosscheck": ("pipeline", ["crosscheck.enable=false"]),
    "framewise": ("pipeline", ["belief.temporal=false", "crosscheck.enable=false"]),
    "no_footprint": ("pipeline", ["feasibility.enforce=false", "crosscheck.enable=false"]),
    "px4_rule_description": ("px4_desc", []),
    "px4_slp": ("px4_slp", []),
    "elevmap": ("elevmap", []),
}

#: sensitivity sweep around the defaults (the defaults themselves are the "full" method):
#: (parameter, value label, overrides)
SENSITIVITY: list[tuple[str, str, list[str]]] = [
    ("alpha", "0.9", ["belief.alpha=0.9"]),
    ("alpha", "0.98", ["belief.alpha=0.98"]),
    ("tau", "0.65", ["belief.tau=0.65"]),
    ("tau", "0.85", ["belief.tau=0.85"]),
    ("weights", "f0.6 s0.2 o0.2", ["likelihood.w_f=0.6", "likelihood.w_s=0.2", "likelihood.w_o=0.2"]),
    ("weights", "f0.2 s0.2 o0.6", ["likelihood.w_f=0.2", "likelihood.w_s=0.2", "likelihood.w_o=0.6"]),
    ("obstacle midpoint (m)", "0.03", ["likelihood.obstacle_scale_m=0.03"]),
    ("obstacle midpoint (m)", "0.06", ["likelihood.obstacle_scale_m=0.06"]),
]
#: the default of each swept parameter, read from the config's defaults and labelled like the sweep's values
_LIK, _BEL = LikelihoodConfig(), BeliefConfig()
DEFAULT_VALUE = {
    "alpha": f"{_BEL.alpha:g}",
    "tau": f"{_BEL.tau:g}",
    "weights": f"f{_LIK.w_f:g} s{_LIK.w_s:g} o{_LIK.w_o:g}",
    "obstacle midpoint (m)": f"{_LIK.obstacle_scale_m:g}",
}

#: the config section of each baseline's own parameters (``baselines.<section>.<field>``)
BASELINE_SECTION = {"px4_rule_description": "px4_description", "px4_slp": "px4_slp", "elevmap": "elevation_map"}

#: the baselines' own main thresholds, swept the same way: (method, parameter, value label, field of the method's
#: ``baselines.<section>``, value); each variant is the config override ``baselines.<section>.<field>=<value>``
BASELINE_SENSITIVITY: list[tuple[str, str, str, str, float]] = [
    ("px4_rule_description", "std_dev_max (m)", "0.05", "std_dev_max_m", 0.05),
    ("px4_rule_description", "std_dev_max (m)", "0.2", "std_dev_max_m", 0.2),
    ("px4_rule_description", "vote_share", "0.7", "vote_share", 0.7),
    ("px4_rule_description", "vote_share", "1.0", "vote_share", 1.0),
    ("px4_slp", "std_dev_threshold (m)", "0.1", "std_dev_threshold_m", 0.1),
    ("px4_slp", "std_dev_threshold (m)", "0.3", "std_dev_threshold_m", 0.3),
    ("px4_slp", "mean_diff_thr (m)", "0.05", "mean_diff_thr_m", 0.05),
    ("px4_slp", "mean_diff_thr (m)", "0.2", "mean_diff_thr_m", 0.2),
    ("px4_slp", "max_n_mean_diff_cells", "30", "max_n_mean_diff_cells", 30),
    ("px4_slp", "max_n_mean_diff_cells", "50", "max_n_mean_diff_cells", 50),
    ("px4_slp", "smoothing_land_cell", "2", "smoothing_land_cell", 2),
    ("px4_slp", "smoothing_land_cell", "4", "smoothing_land_cell", 4),
    ("px4_slp", "can_land_thr", "0.2", "can_land_thr", 0.2),
    ("px4_slp", "can_land_thr", "0.7", "can_land_thr", 0.7),
    ("elevmap", "slope critical (deg)", "6", "slope_critical_deg", 6.0),
    ("elevmap", "slope critical (deg)", "15", "slope_critical_deg", 15.0),
    ("elevmap", "step critical (m)", "0.03", "step_critical_m", 0.03),
    ("elevmap", "step critical (m)", "0.08", "step_critical_m", 0.08),
    ("elevmap", "roughness critical (m)", "0.01", "roughness_critical_m", 0.01),
    ("elevmap", "roughness critical (m)", "0.04", "roughness_critical_m", 0.04),
]
#: the default of each swept baseline parameter, labelled like the sweep's values
BASELINE_DEFAULT_VALUE = {
    (m, p): f"{getattr(getattr(BaselinesConfig(), BASELINE_SECTION[m]), field):g}"
    for m, p, _, field, _ in BASELINE_SENSITIVITY
}


def make_jobs(
    cases: list[str],
    seeds: list[int],
    n_frames: int = 150,
    small_camera: bool = True,
    sensitivity_seeds: int = 3,
    land_seeds: int = 0,
    overrides: list[str] | tuple[str, ...] = (),
) -> list[dict]:
    """Plain job specs, one per (case, seed).

    The sensitivity variants run on the first ``sensitivity_seeds`` seeds of every
    case, the closed-loop landing on the first ``land_seeds`` seeds.
    """
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise ConfigError(f"unknown evaluation case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    # a case or seed given twice would count its runs twice in every rate of the summary
    for what, values in (("case", list(cases)), ("seed", [int(s) for s in seeds])):
        repeated = sorted({v for v in values if values.count(v) > 1}, key=values.index)
        if repeated:
            raise ConfigError(
                f"evaluation {what}(s) {', '.join(map(str, repeated))} given more than once "
                f"(each {what} is run once; its runs would count twice in the summary)"
            )
    methods = [
        {"name": n, "kind": k, "overrides": list(o), "param": None, "value": None, "sweep_of": None}
        for n, (k, o) in METHODS.items()
    ]
    sens = [
        {"name": f"sens:{p}={v}", "kind": "pipeline", "overrides": list(o), "param": p, "value": v, "sweep_of": "full"}
        for p, v, o in SENSITIVITY
    ]
    sens += [
        {
            "name": f"sens:{m}:{p}={v}",
            "kind": METHODS[m][0],
            "overrides": [f"baselines.{BASELINE_SECTION[m]}.{field}={x}"],
            "param": p,
            "value": v,
            "sweep_of": m,
        }
        for m, p, v, field, x in BASELINE_SENSITIVITY
    ]
    base = (SMALL_CAMERA if small_camera else []) + list(overrides)
    load_config(None, base)  # bad overrides fail here, before any job runs
    return [
        {
            "case": c,
            "seed": int(s),
            "n_frames": int(n_frames),
            "base_overrides": list(base),
            "methods": methods + (sens if i < sensitivity_seeds else []),
            "land": i < land_seeds,
        }
        for c in cases
        for i, s in enumerate(seeds)
    ]


def phantom_depth(
    depth_m: np.ndarray, T_world_cam: np.ndarray, intr: CameraIntrinsics, patch: PhantomPatch
) -> np.ndarray:
    """Depth image (H, W) float32 metres with the pixels whose ray hits ``patch``'s plane inside its rect replaced."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = np.stack(((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)), axis=-1)
    d_world = rays @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (patch.z_m - o[2]) / d_world[..., 2]  # optical-axis depth: the rays have z = 1
    p = o + d_world * t[..., None]
    r = patch.rect
    inside = (t > 0) & (p[..., 0] > r[0]) & (p[..., 0] < r[2]) & (p[..., 1] > r[1]) & (p[..., 1] < r[3])
    out = depth_m.copy()
    out[inside] = t[inside].astype(depth_m.dtype)
    return out


def search_poses(cfg, ground_z_m: float, n_frames: int):
    """(n_frames,) T_world_cam of the scripted search: the square spiral of ``simulate``, flown kinematically."""
    from evland3d.execution.search import WaypointFollower, square_spiral
    from evland3d.sim.depth_camera import look_down_pose

    s = cfg.search
    alt = ground_z_m + cfg.sim.search.altitude_m
    follower = WaypointFollower(square_spiral(np.zeros(2), s.spiral_step_m), alt, s.speed_mps)
    dt = 1.0 / (cfg.rate_hz or 10.0)
    p = np.array([0.0, 0.0, alt])
    poses = []
    for _ in range(n_frames):
        poses.append(look_down_pose(p[0], p[1], p[2]))
        p = p + follower.command(p) * dt
    return poses


def make_method(kind: str, cfg):
    """One compared method built from the resolved config: its own parameters from ``baselines.*``,
    the point cloud and the vehicle from the sections the main method uses."""
    from evland3d.pipeline import SitePipeline

    if kind == "pipeline":
        return SitePipeline(cfg)
    if kind == "px4_desc":
        return Px4DescriptionRule.from_config(cfg)
    if kind == "px4_slp":
        return Px4SafeLandingPlanner.from_config(cfg)
    if kind == "elevmap":
        return ElevationMapBaseline.from_config(cfg)
    raise ConfigError(f"unknown method kind {kind!r}")


def _score(row: dict, site, clearance, radius_m: float) -> None:
    c = site.center_world
    true = float(clearance.at(c[0], c[1]))
    row.update(
        site_x_m=round(float(c[0]), 3),
        site_y_m=round(float(c[1]), 3),
        site_radius_m=round(float(site.radius_m), 3),
        true_clearance_m=None if not math.isfinite(true) else round(true, 3),
        unsafe=bool(not math.isfinite(true) or true < radius_m),
    )


def run_job(spec: dict) -> list[dict]:
    """Run one (case, seed) job; returns one plain row per method (and one for the closed-loop landing)."""
    from evland3d.sim.depth_camera import DepthCamera
    from evland3d.sim.ground_truth import scene_ground_truth
    from evland3d.sim.runner import camera_intrinsics, noise_model
    from evland3d.sim.scenes import build_scene

    t0 = time.perf_counter()
    case = CASES[spec["case"]]
    seed = spec["seed"]
    base = load_config(None, spec["base_overrides"])
    scene = build_scene(case.scene, seed=seed)
    heights, clearance = scene_ground_truth(scene)
    radius = base.sim.vehicle.footprint_diameter_m / 2.0
    has_site = bool(np.nanmax(clearance.clearance_m) >= radius)
    ground0 = float(heights.at(0.0, 0.0))
    poses = search_poses(base, ground0 if math.isfinite(ground0) else 0.0, spec["n_frames"])
    intr = camera_intrinsics(base)
    camera = DepthCamera(intr, noise_model(base))
    rng = np.random.default_rng([seed, 0xE7A1])

    runners, rows, step_s = [], [], []
    for m in spec["methods"]:
        runners.append(make_method(m["kind"], load_config(None, spec["base_overrides"] + m["overrides"])))
        rows.append(_method_row(spec, case, m, has_site))
        step_s.append([])
    open_ = set(range(len(runners)))
    rate = base.rate_hz or 10.0
    for k, T in enumerate(poses):
        if not open_:
            break
        depth = camera.render(scene, T, rng, with_color=False).depth_m
        if case.artefact is not None and k in case.artefact.frames:
            depth = phantom_depth(depth, T, intr, case.artefact)
        frame = Frame(
            index=k, timestamp=k / rate, source=f"eval:{spec['case']}", depth_m=depth, intrinsics=intr, T_world_cam=T
        )
        for i in sorted(open_):
            rows[i]["frames"] = k + 1
            try:
                t_step = time.perf_counter()
                res = runners[i].step(frame)
                step_s[i].append(time.perf_counter() - t_step)
            except FrameError as exc:
                log.debug("%s seed %d %s: frame %d skipped: %s", spec["case"], seed, rows[i]["method"], k, exc)
                continue
            if _take_result(rows[i], res, k, rate, clearance, radius):
                open_.discard(i)
    for r, ts in zip(rows, step_s):
        if not has_site:
            r["correct_no_site"] = not r["committed"]
        r["step_ms_median"] = round(1e3 * float(np.median(ts)), 3) if ts else None
    if spec.get("land"):
        rows.append(_closed_loop(spec, case, scene, radius, has_site))
    wall = round(time.perf_counter() - t0, 2)
    for r in rows:
        r["job_wall_s"] = wall
    return rows


def _method_row(spec: dict, case: Case, m: dict, has_site: bool) -> dict:
    """The result row of one method on one (case, seed), before any frame: nothing committed."""
    return {
        "case": spec["case"],
        "scene": case.scene,
        "seed": spec["seed"],
        "method": m["name"],
        "param": m["param"],
        "value": m["value"],
        "sweep_of": m.get("sweep_of"),
        "source": "search frames",
        "has_site": has_site,
        "committed": False,
        "decision_time_s": None,
        "decision_frame": None,
        "site_x_m": None,
        "site_y_m": None,
        "site_radius_m": None,
        "true_clearance_m": None,
        "unsafe": False,
        "correct_no_site": None,
        "frames": 0,
        "landed": None,
        "crashed": None,
        "touchdown_error_m": None,
        "outcome": None,
        "crosscheck_runs": 0,
        "crosscheck_refusals": 0,
        "crosscheck_failed": None,
        "crosscheck_ms": None,
    }


def _take_result(row: dict, res, k: int, rate_hz: float, clearance, radius_m: float) -> bool:
    """Note a method's result at frame ``k`` in its ``row`` (cross-check runs and refusals, the commit,
    scored against the truth); True when it committed (the method is done with this job)."""
    check = getattr(res, "crosscheck", None)
    if check is not None and "crosscheck" in res.latency_ms:  # the check ran at this frame
        row["crosscheck_runs"] += 1
        if not check.ok:
            row["crosscheck_refusals"] += 1
            failed = (row["crosscheck_failed"] or "").split() + check.failed
            row["crosscheck_failed"] = " ".join(dict.fromkeys(failed))  # the failed tests, in order
    if not res.commit:
        return False
    if check is not None:
        row["crosscheck_ms"] = res.latency_ms.get("crosscheck")
    row.update(committed=True, decision_time_s=round(k / rate_hz, 2), decision_frame=k)
    _score(row, res.best, clearance, radius_m)
    return True


def _closed_loop(spec: dict, case: Case, scene, radius: float, has_site: bool) -> dict:
    """The full method flown closed loop (``simulate``): landing success, crash, touchdown error."""
    from evland3d.sim.runner import simulate_flight

    cfg = load_config(None, spec["base_overrides"])
    start = np.array([0.0, 0.0, cfg.sim.search.altitude_m])
    with tempfile.TemporaryDirectory(prefix="evland3d_eval_") as tmp:
        r = simulate_flight(scene, cfg, start, spec["seed"], tmp)
    row = {
        "case": spec["case"],
        "scene": case.scene,
        "seed": spec["seed"],
        "method": "full_closed_loop",
        "param": None,
        "value": None,
        "sweep_of": None,
        "source": "closed-loop flight",
        "has_site": has_site,
        "committed": r.selected_site is not None,
        "decision_time_s": None if r.decision_time_s is None else round(r.decision_time_s, 2),
        "decision_frame": None,
        "site_x_m": None,
        "site_y_m": None,
        "site_radius_m": None,
        "true_clearance_m": None if r.site_true_clearance_m is None else round(r.site_true_clearance_m, 3),
        "unsafe": bool(r.site_true_clearance_m is not None and r.site_true_clearance_m < radius),
        "correct_no_site": None,
        "frames": r.frames,
        "landed": r.outcome == "landed",
        "crashed": r.outcome == "crashed",
        "touchdown_error_m": None,
        "outcome": r.outcome,
    }
    if r.selected_site is not None:
        c = r.selected_site.center_world
        row.update(
            site_x_m=round(float(c[0]), 3),
            site_y_m=round(float(c[1]), 3),
            site_radius_m=round(float(r.selected_site.radius_m), 3),
        )
        if r.touchdown_world is not None:
            row["touchdown_error_m"] = round(float(np.hypot(*(r.touchdown_world[:2] - c[:2]))), 4)
    return row
