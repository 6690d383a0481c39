"""Command line: ``evland3d process | simulate | sitl | inspect | onboard | evaluate`` (docs/design.md)."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from evland3d.errors import EvlandError

log = logging.getLogger("evland3d")


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad options as one ``evland3d: error: ...`` line, exit 2."""

    def error(self, message):  # noqa: D401
        sys.stderr.write(f"evland3d: error: {message}\n")
        sys.exit(2)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got '{text}'")
    return value


def _count(text: str) -> int:
    """A count where 0 means off: a whole number in [0, 10000]."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 10_000:
        raise argparse.ArgumentTypeError(f"expected a whole number in [0, 10000], got '{text}'")
    return value


def _at_most(limit: int):
    """``_positive_int`` with an upper bound: a size that sets memory or run time (a typo of 10^9 is one line)."""

    def parse(text: str) -> int:
        value = _positive_int(text)
        if value > limit:
            raise argparse.ArgumentTypeError(f"expected a whole number in [1, {limit}], got '{text}'")
        return value

    return parse


def _add_config_options(parser) -> None:
    """--config FILE and --set KEY=VALUE, the same on every subcommand that runs the pipeline."""
    parser.add_argument("--config", default=None, help="YAML config file (default: built-in paper values)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, dotted (repeatable), e.g. belief.tau=0.8",
    )


def _add_live_options(parser) -> None:
    parser.add_argument(
        "--live",
        default=None,
        metavar="[HOST:]PORT",
        help="serve the live view (Foxglove WebSocket) on PORT, loopback unless HOST is given (needs evland3d[live])",
    )
    parser.add_argument(
        "--live-record",
        default=None,
        metavar="FILE.mcap",
        help="write the live view's channels to an MCAP file (needs evland3d[live])",
    )


def _live_view(args, cfg):
    """The LiveView that --live / --live-record ask for, else None."""
    if args.live is None and args.live_record is None:
        return None
    from evland3d.live import LiveView, parse_listen

    view = LiveView(cfg, parse_listen(args.live) if args.live is not None else None, args.live_record)
    if view.port is not None:
        host = parse_listen(args.live)[0]
        print(f"live view: ws://{host}:{view.port} (Foxglove: Open connection > Foxglove WebSocket)", flush=True)
    return view


def _seed(text: str) -> int:
    """A seed as numpy, Open3D and the config take it: a whole number in [0, 2^31 - 1]."""
    from evland3d.config import MAX_INT

    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_INT:
        raise argparse.ArgumentTypeError(f"expected a whole number in [0, {MAX_INT}], got '{text}'")
    return value


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p = _Parser(
        prog="evland3d", parents=[common], description="Evidence-based landing-site selection from depth cameras."
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_process_parser(sub, common)
    _add_simulate_parser(sub, common)
    _add_inspect_parser(sub, common)
    _add_sitl_parser(sub, common)
    _add_onboard_parser(sub, common)
    _add_ros2_parser(sub, common)
    _add_evaluate_parser(sub, common)
    return p


def _add_process_parser(sub, common) -> None:
    """process SOURCE: site selection over a recording."""
    pr = sub.add_parser(
        "process", parents=[common], help="run site selection over a recording (TUM folder, PLY/PCD, .bag)"
    )
    pr.add_argument(
        "source",
        help="a TUM RGB-D folder, a .ply/.pcd file or folder, a RealSense .bag, or realsense (the live camera)",
    )
    pr.add_argument("--out", default=None, help="output folder (default: runs/<source name>)")
    _add_config_options(pr)
    pr.add_argument("--max-frames", type=_positive_int, default=None, metavar="N", help="process at most N frames")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")
    pr.add_argument(
        "--report",
        action="store_true",
        help="also write report.html: panels at the commit, belief evolution, decision, config, timing",
    )
    _add_live_options(pr)


def _add_simulate_parser(sub, common) -> None:
    """simulate [SCENE]: a closed-loop simulated landing."""
    sm = sub.add_parser(
        "simulate",
        parents=[common],
        help="fly a closed-loop simulated landing (ray-cast depth camera, simulated ArduPilot)",
    )
    sm.add_argument(
        "scene",
        nargs="?",
        default="warehouse",
        help="a built-in scene name (see --list-scenes) or a mesh file (PLY/OBJ/STL/GLB, +z up, "
        "metres); default: warehouse",
    )
    sm.add_argument(
        "--start",
        default=None,
        metavar="X,Y,Z",
        help="start position in the scene's world frame, metres (default: 0,0,sim.search.altitude_m)",
    )
    sm.add_argument("--seed", type=_seed, default=0, help="seed of the scene, sensor noise and wind")
    sm.add_argument("--out", default=None, help="output folder (default: runs/sim_<scene>_<seed>)")
    sm.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="also write the camera stream as a TUM folder (+ ground_truth.npz) for `process`",
    )
    _add_config_options(sm)
    sm.add_argument("--list-scenes", action="store_true", help="list the built-in scenes and exit")
    sm.add_argument(
        "--report",
        action="store_true",
        help="also write report.html: panels at the commit, tracking, velocity, belief evolution",
    )
    _add_live_options(sm)


def _add_inspect_parser(sub, common) -> None:
    """inspect SOURCE: what a recording holds, and the panels at frame K."""
    ins = sub.add_parser(
        "inspect", parents=[common], help="what a recording holds, and the panels and candidate regions at frame K"
    )
    ins.add_argument("source", help="a TUM RGB-D folder, a .ply/.pcd file or folder, or a RealSense .bag")
    ins.add_argument(
        "--frame",
        type=int,
        default=None,
        metavar="K",
        help="frame index (0-based) to inspect; the search runs over frames 0..K "
        "(default: the commit frame, else the last)",
    )
    ins.add_argument("--out", default=None, help="output folder (default: runs/inspect_<source name>)")
    _add_config_options(ins)


def _add_sitl_parser(sub, common) -> None:
    """sitl [SCENE]: the simulated vehicle served over MAVLink and a camera socket."""
    st = sub.add_parser(
        "sitl",
        parents=[common],
        help="serve the simulated vehicle (camera, IMU, ArduCopter) to a companion and a GCS: "
        "MAVLink 2 on UDP, camera on a loopback socket",
    )
    st.add_argument("scene", nargs="?", default="warehouse", help="a built-in scene name or a mesh file")
    st.add_argument("--seed", type=_seed, default=0, help="seed of the scene, sensor noise and wind")
    st.add_argument("--start", default=None, metavar="X,Y,Z", help="start position, metres")
    pace = st.add_mutually_exclusive_group()
    pace.add_argument(
        "--lockstep",
        action="store_true",
        help="advance frame k+1 only after the companion answered frame k (deterministic per seed)",
    )
    pace.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        metavar="X",
        help="free-running: simulated time at X times the wall clock (default 1)",
    )
    st.add_argument(
        "--lockstep-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="lockstep: a companion silent this long (wall s) is taken as hung; the simulation "
        "then runs on at wall-clock rate (default 10)",
    )
    st.add_argument("--address", default="127.0.0.1", help="interface address of the MAVLink ports (default loopback)")
    st.add_argument(
        "--companion-port",
        type=int,
        default=14551,
        metavar="PORT",
        help="MAVLink UDP port of the companion (default 14551; 0 = any free port)",
    )
    st.add_argument(
        "--gcs-port",
        type=int,
        default=14550,
        metavar="PORT",
        help="MAVLink UDP port for a ground station that connects (default 14550; 0 = any free port)",
    )
    st.add_argument(
        "--gcs-out",
        default=None,
        metavar="HOST:PORT",
        help="instead, stream the GCS link to a listening ground station (e.g. QGroundControl)",
    )
    st.add_argument(
        "--camera-port",
        type=int,
        default=5599,
        metavar="PORT",
        help="camera socket on 127.0.0.1 (default 5599; 0 = any free port)",
    )
    st.add_argument("--out", default=None, help="write the verdict to OUT/sitl.json, the flight to OUT/trajectory.csv")
    _add_config_options(st)


def _add_onboard_parser(sub, common) -> None:
    """onboard: the companion-computer loop."""
    ob = sub.add_parser(
        "onboard",
        parents=[common],
        help="the companion-computer loop: camera -> site selection -> visual servo -> MAVLink",
    )
    ob.add_argument(
        "--source",
        required=True,
        help="realsense (the live camera), sitl://127.0.0.1:PORT (evland3d sitl) or a recording PATH",
    )
    ob.add_argument(
        "--mavlink",
        default=None,
        metavar="URL",
        help="flight controller, e.g. udpout:127.0.0.1:14550, tcp:127.0.0.1:5760, /dev/ttyTHS1,921600",
    )
    ob.add_argument("--dry-run", action="store_true", help="compute and log commands, send none")
    ob.add_argument("--log", default="runs/onboard/onboard.jsonl", help="crash-safe JSON-lines log")
    ob.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (32 bytes or 64 hex)")
    ob.add_argument("--max-frames", type=_positive_int, default=None, metavar="N")
    _add_config_options(ob)
    _add_live_options(ob)


def _add_ros2_parser(sub, common) -> None:
    """ros2: the onboard loop as a ROS 2 node."""
    r2 = sub.add_parser(
        "ros2",
        parents=[common],
        help="the onboard loop as a ROS 2 node: depth + CameraInfo (+ IMU, odometry) topics in, "
        "site / candidates / belief grid / state out (extra [ros2])",
    )
    r2.add_argument("--mavlink", default=None, metavar="URL", help="flight controller (as for onboard)")
    r2.add_argument("--dry-run", action="store_true", help="compute and log commands, send none")
    r2.add_argument(
        "--pose-type",
        choices=("odometry", "pose"),
        default="odometry",
        help="io.pose_topic carries nav_msgs/Odometry of base_link (default) or "
        "geometry_msgs/PoseStamped of the camera optical frame",
    )
    r2.add_argument("--localhost", action="store_true", help="ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
    r2.add_argument("--log", default="runs/ros2/onboard.jsonl", help="crash-safe JSON-lines log")
    r2.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (32 bytes or 64 hex)")
    r2.add_argument("--max-frames", type=_positive_int, default=None, metavar="N")
    _add_config_options(r2)
    r2.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=[],
        help="the rest goes to ROS (e.g. --ros-args -p io.depth_topic:=/d --params-file p.yaml)",
    )


def _add_evaluate_parser(sub, common) -> None:
    """evaluate: the scored scene suite."""
    ev = sub.add_parser(
        "evaluate",
        parents=[common],
        help="score the full method, its ablations and the PX4 baseline on a simulated scene suite",
    )
    ev.add_argument("--out", default="runs/evaluate", help="output folder (default: runs/evaluate)")
    ev.add_argument("--cases", default=None, help="comma-separated cases (default: all; see --list-cases)")
    ev.add_argument("--seeds", type=_at_most(10_000), default=10, help="seeds 0..N-1 per case (default 10)")
    ev.add_argument(
        "--frames", type=_at_most(1_000_000), default=150, help="search frames per run (10 Hz; default 150)"
    )
    ev.add_argument(
        "--sensitivity-seeds",
        type=_count,
        default=3,
        metavar="N",
        help="run the alpha / tau / weight / obstacle-midpoint sweep on the first N seeds of each case "
        "(default 3; 0 = off)",
    )
    ev.add_argument(
        "--land-seeds",
        type=_count,
        default=0,
        metavar="N",
        help="also fly closed-loop landings of the full method on the first N seeds (default 0)",
    )
    ev.add_argument("--quick", action="store_true", help="2 cases (warehouse, transient) x 2 seeds, 60 frames")
    ev.add_argument(
        "--engine", choices=["local", "dask"], default="local", help="local process pool (default) or a Dask cluster"
    )
    ev.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler address (default with --engine dask: a LocalCluster on 127.0.0.1)",
    )
    ev.add_argument("--jobs", type=_at_most(256), default=2, help="worker processes (default 2)")
    ev.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key for every method (repeatable)",
    )
    ev.add_argument("--list-cases", action="store_true", help="list the cases and exit")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")


def _cmd_evaluate(args) -> int:
    from evland3d.evaluation import QUICK_CASES, run_evaluation
    from evland3d.evaluation.report import METHOD_LABEL, fmt_number
    from evland3d.evaluation.suite import CASES

    if args.list_cases:
        for name, case in CASES.items():
            print(f"{name:14s} {case.what}")
        return 0
    cases = args.cases.split(",") if args.cases else (QUICK_CASES if args.quick else list(CASES))
    seeds = list(range(2 if args.quick else args.seeds))
    frames = min(args.frames, 60) if args.quick else args.frames
    if args.scheduler is not None and args.engine != "dask":
        raise EvlandError("--scheduler needs --engine dask")
    summary = run_evaluation(
        args.out,
        cases,
        seeds,
        frames,
        args.engine,
        args.jobs,
        args.scheduler,
        args.sensitivity_seeds,
        args.land_seeds,
        args.overrides,
        not args.no_progress,
    )
    for s in summary:
        if s["case"] == "all":
            print(
                f"{METHOD_LABEL[s['method']]:42s} runs {s['runs']:3d}  unsafe commits {s['unsafe_commits']:3d}  "
                f"commit rate (site) {fmt_number(s['commit_rate_where_site'])}  "
                f"correct no-site {fmt_number(s['correct_no_site_rate'])}  "
                f"median decision {fmt_number(s['median_decision_time_s'], 1)} s"
            )
    print(f"results in {args.out}/ (results.csv, summary.md, summary.csv, summary.png, sensitivity.png)")
    return 0


def _cmd_process(args) -> int:
    from evland3d.config import load_config
    from evland3d.io.registry import open_source
    from evland3d.process import run_process

    cfg = load_config(args.config, args.overrides)
    wants_color = args.report or args.live is not None or args.live_record is not None
    reader = open_source(args.source, rate_hz=cfg.rate_hz, rs_cfg=cfg.realsense, load_color=wants_color, io_cfg=cfg.io)
    out = Path(args.out) if args.out else Path("runs") / (Path(args.source).resolve().name or "run")
    collector = None
    if args.report:
        from evland3d.diagnostics.collect import RunCollector

        collector = RunCollector.from_config(cfg)
    from evland3d.observers import combine

    live = _live_view(args, cfg)
    t0 = time.perf_counter()
    try:
        decision = run_process(
            reader, cfg, out, args.max_frames, progress=not args.no_progress, collector=combine(collector, live)
        )
    finally:
        if live is not None:
            live.close()
    report = None
    if collector is not None:
        from evland3d.diagnostics.inspection import candidate_lines, decision_lines
        from evland3d.diagnostics.report import write_report

        snap = collector.focus_snapshot()
        text = decision_lines(decision) + (candidate_lines(snap, decision, cfg) if snap is not None else [])
        report = write_report(
            out,
            f"evland3d process {args.source}",
            text[0],
            decision.to_json(),
            collector,
            cfg,
            text,
            wall_time_s=time.perf_counter() - t0,
        )
    if decision.extra.get("interrupted"):
        print(f"interrupted: results so far in {out}/")
        sys.stderr.write(f"evland3d: interrupted after {decision.frames_processed} frames\n")
        return 130
    if decision.status == "selected":
        c = decision.site.center_world
        print(
            f"site selected at frame {decision.frame_index} (t={decision.timestamp:.2f} s): "
            f"centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) m, radius {decision.site.radius_m:.2f} m, "
            f"belief {decision.site.belief:.3f}"
        )
    else:
        print(f"no site committed in {decision.frames_processed} frames")
    if decision.frames_skipped:
        print(f"{decision.frames_skipped} bad frame(s) skipped (see frames.jsonl)")
    print(f"results in {out}/ (decision.json, frames.jsonl, config.yaml, belief.npz)")
    if report is not None:
        print(f"report: {report} (panels in {out / 'panels'}/)")
    return 0


def _parse_start(text: str | None, default_z: float):
    import numpy as np

    if text is None:
        return np.array([0.0, 0.0, default_z])
    try:
        xyz = np.array([float(v) for v in text.split(",")])
    except ValueError:
        xyz = np.array([])
    from evland3d.geometry.checks import MAX_COORD_M

    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise EvlandError(f"--start expects X,Y,Z in metres, got '{text}'")
    if np.max(np.abs(xyz)) >= MAX_COORD_M:
        raise EvlandError(f"--start: {text} is beyond {MAX_COORD_M:g} m (the scene's world frame, metres)")
    return xyz


def _scene(name: str, seed: int):
    from evland3d.sim import scenes

    if name in scenes.SCENE_BUILDERS:
        return scenes.build_scene(name, seed=seed)
    if Path(name).suffix or Path(name).exists():
        return scenes.mesh_file_scene(name)
    raise EvlandError(
        f"unknown scene '{name}' (built-in: {', '.join(sorted(scenes.SCENE_BUILDERS))}; or give a mesh file)"
    )


def _port(value: int, option: str) -> int:
    if not 0 <= value <= 65535:
        raise EvlandError(f"{option} expects a port 0..65535, got {value}")
    return value


def _cmd_sitl(args) -> int:
    from evland3d.config import load_config
    from evland3d.sim.sitl import Sitl

    cfg = load_config(args.config, args.overrides)
    start = _parse_start(args.start, cfg.sim.search.altitude_m)
    gcs_out = None
    if args.gcs_out is not None:
        host, _, port = args.gcs_out.rpartition(":")
        try:
            gcs_out = (host, _port(int(port), "--gcs-out"))
        except ValueError:
            raise EvlandError(f"--gcs-out expects HOST:PORT, got '{args.gcs_out}'") from None
        if not host:
            raise EvlandError(f"--gcs-out expects HOST:PORT, got '{args.gcs_out}'")
    sitl = Sitl(
        _scene(args.scene, args.seed),
        cfg,
        start,
        args.seed,
        address=args.address,
        companion_port=_port(args.companion_port, "--companion-port"),
        gcs_port=_port(args.gcs_port, "--gcs-port"),
        gcs_out=gcs_out,
        camera_port=_port(args.camera_port, "--camera-port"),
        lockstep=args.lockstep,
        speedup=args.speedup,
        lockstep_timeout_s=args.lockstep_timeout,
        out_dir=args.out,
    )
    print(sitl.describe(), flush=True)
    summary = sitl.run()
    print(
        f"sitl: {summary['outcome']}: {summary['reason']} ({summary['duration_s']:.1f} s simulated, "
        f"{summary['frames']} frames served)"
    )
    return 0


def _cmd_simulate(args) -> int:
    from evland3d.config import load_config
    from evland3d.sim import scenes

    if args.list_scenes:
        for name in sorted(scenes.SCENE_BUILDERS):
            doc = (scenes.SCENE_BUILDERS[name].__doc__ or "").strip().splitlines()
            print(f"{name:24s} {doc[0] if doc else ''}")
        return 0
    cfg = load_config(args.config, args.overrides)
    start = _parse_start(args.start, cfg.sim.search.altitude_m)
    scene = _scene(args.scene, args.seed)
    import numpy as np

    from evland3d.sim.runner import simulate_flight

    out = Path(args.out) if args.out else Path("runs") / f"sim_{Path(args.scene).stem}_{args.seed}"
    collector = None
    if args.report:
        from evland3d.diagnostics.collect import RunCollector

        collector = RunCollector.from_config(cfg)
    from evland3d.observers import combine

    live = _live_view(args, cfg)
    try:
        r = simulate_flight(
            scene,
            cfg,
            start,
            args.seed,
            out,
            record_dir=args.record,
            progress=args.verbose > 0,
            collector=combine(collector, live),
        )
    finally:
        if live is not None:
            live.close()
    line = f"{r.outcome}: {r.reason}"
    if r.selected_site is not None:
        c = r.selected_site.center_world
        line += (
            f"; site ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) m, radius {r.selected_site.radius_m:.2f} m, "
            f"committed at t={r.decision_time_s:.1f} s"
        )
    if r.touchdown_world is not None and r.selected_site is not None:
        err = float(np.hypot(*(r.touchdown_world[:2] - r.selected_site.center_world[:2])))
        line += f"; touchdown error {err:.3f} m"
    print(line)
    print(
        f"{r.duration_s:.1f} s simulated in {r.wall_time_s:.1f} s wall time: real-time factor "
        f"{r.real_time_factor:.2f} ({r.frames} frames)"
    )
    print(
        f"results in {out}/ (landing.json, trajectory.csv, config.yaml, onboard.jsonl)"
        + (f"; recording in {args.record}/" if args.record else "")
    )
    if collector is not None:
        _simulate_report(args, cfg, out, r, collector)
    return 0


def _simulate_report(args, cfg, out: Path, r, collector) -> None:
    import json

    from evland3d.diagnostics.inspection import candidate_lines
    from evland3d.diagnostics.panels import read_velocity_log
    from evland3d.diagnostics.report import write_report
    from evland3d.types import Decision

    snap = collector.focus_snapshot()
    d = Decision(
        status="selected" if collector.commit_snapshot is not None else "no_site",
        frame_index=collector.commit_frame,
        site=None if collector.commit_snapshot is None else collector.commit_snapshot.best,
    )
    text = [f"{r.outcome}: {r.reason}"] + (candidate_lines(snap, d, cfg) if snap is not None else [])
    landing = json.loads((out / "landing.json").read_text())
    path = write_report(
        out,
        f"evland3d simulate {args.scene} --seed {args.seed}",
        text[0],
        landing,
        collector,
        cfg,
        text,
        velocity=read_velocity_log(out / "trajectory.csv"),
        wall_time_s=r.wall_time_s,
        extra_timing=[["simulated time (s)", f"{r.duration_s:.2f}"], ["real-time factor", f"{r.real_time_factor:.2f}"]],
    )
    print(f"report: {path} (panels in {out / 'panels'}/)")


def _cmd_inspect(args) -> int:
    from evland3d.config import load_config
    from evland3d.diagnostics.inspection import run_inspect

    if args.frame is not None and args.frame < 0:
        raise EvlandError(f"--frame expects a frame index >= 0, got {args.frame}")
    cfg = load_config(args.config, args.overrides)
    out = Path(args.out) if args.out else Path("runs") / f"inspect_{Path(args.source).resolve().name or 'run'}"
    lines, _ = run_inspect(args.source, cfg, args.frame, out)
    print("\n".join(lines))
    return 0


def _cmd_onboard(args) -> int:
    from evland3d.config import load_config
    from evland3d.execution.mavlink_link import MavlinkLink, link_options
    from evland3d.io.registry import open_source
    from evland3d.onboard import run_onboard

    cfg = load_config(args.config, args.overrides)
    if args.mavlink is None and not args.dry_run:
        raise EvlandError("--mavlink URL is required (or --dry-run to run without a flight controller)")
    reader = open_source(args.source, rate_hz=cfg.rate_hz, load_color=True, rs_cfg=cfg.realsense, io_cfg=cfg.io)
    link = MavlinkLink(args.mavlink, dry_run=args.dry_run, signing_key_file=args.signing_key, **link_options(cfg))
    live = None
    try:
        live = _live_view(args, cfg)
        summary = run_onboard(cfg, reader, link, args.log, args.max_frames, collector=live)
    finally:
        link.close()
        if live is not None:
            live.close()
    print(
        f"onboard: {summary['frames']} frames, final state {summary['state']}, {summary['sent']} setpoints sent, "
        f"{summary['refused']} refused{' (dry run)' if args.dry_run else ''}; log: {args.log}"
    )
    return 130 if summary.get("interrupted") else 0


def _cmd_ros2(args) -> int:
    from evland3d.ros2.node import main as ros2_main

    return ros2_main(args)


def main(argv: list[str] | None = None) -> int:
    from evland3d.signals import sigterm_as_interrupt

    with sigterm_as_interrupt():  # SIGTERM / SIGHUP stop every command like Ctrl-C: what was computed is kept
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a bad option already reported in one line
        return int(exc.code or 0)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # numpy/Open3D RuntimeWarnings (overflow in a bad frame's arithmetic) say less than the frame's own
    # error line: shown with -v only
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.WARNING if args.verbose else logging.ERROR)
    # the Foxglove SDK logs one WARNING per message it could not write (a full disk): the run's own
    # error line says it once; the SDK's are shown with -vv
    logging.getLogger("foxglove").setLevel(logging.DEBUG if args.verbose > 1 else logging.ERROR)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return {
            "process": _cmd_process,
            "simulate": _cmd_simulate,
            "inspect": _cmd_inspect,
            "onboard": _cmd_onboard,
            "evaluate": _cmd_evaluate,
            "sitl": _cmd_sitl,
            "ros2": _cmd_ros2,
        }[args.command](args)
    except EvlandError as exc:
        sys.stderr.write(f"evland3d: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("evland3d: interrupted\n")
        return 130
    except Exception:
        from evland3d.signals import interrupted_by

        if interrupted_by() is None:
            raise
        # a library turned the interrupt into another error (Open3D's import: "initialization failed")
        sys.stderr.write("evland3d: interrupted\n")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
