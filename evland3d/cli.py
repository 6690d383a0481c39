"""Command line: ``evland3d process | simulate | sitl | inspect | onboard | ros2 | evaluate`` (docs/design.md).

The parser and its options: :mod:`evland3d.cli_parser` (``build_parser`` is importable from here too).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import sys
import time
from pathlib import Path

from evland3d.cli_parser import build_parser
from evland3d.errors import ConfigError, EvlandError
from evland3d.inputs import counted, one_line, port_number
from evland3d.outputs import EVALUATION_NAMES, RECORDING_NAMES, RESULT_NAMES, SITL_NAMES, as_folder, say
from evland3d.signals import EXIT_INTERRUPTED, INTERRUPTED_LINE

log = logging.getLogger("evland3d")


#: what a path option is: read by the run, or written (a file, or a folder and the names written there)
INPUT, OUTPUT_FILE = "input", "output file"


def _folder(names: tuple[str, ...], whole: bool = False) -> tuple[tuple[str, ...], bool]:
    """An output folder the run writes ``names`` into (``whole``: it fills the folder, a recording)."""
    return names, whole


#: every option of every command that names a path, and what it is. The one list: ``refuse_outputs_over_inputs``
#: checks every pair of it before a run writes anything, and a test checks that every option of the
#: parser is here or in ``OTHER_OPTIONS`` (a new path option cannot be missed).
PATH_OPTIONS: dict[str, dict[str, object]] = {
    "process": {"source": INPUT, "config": INPUT, "out": _folder(RESULT_NAMES), "live_record": OUTPUT_FILE},
    "simulate": {
        "scene": INPUT,  # a mesh file (a built-in scene's name is no path)
        "config": INPUT,
        "out": _folder(RESULT_NAMES),
        "record": _folder(RECORDING_NAMES, whole=True),
        "live_record": OUTPUT_FILE,
    },
    "inspect": {"source": INPUT, "config": INPUT, "out": _folder(RESULT_NAMES)},
    "sitl": {"scene": INPUT, "config": INPUT, "out": _folder(SITL_NAMES)},
    "onboard": {
        "source": INPUT,
        "config": INPUT,
        "signing_key": INPUT,
        "log": OUTPUT_FILE,
        "live_record": OUTPUT_FILE,
    },
    "ros2": {"config": INPUT, "signing_key": INPUT, "log": OUTPUT_FILE},
    "evaluate": {"out": _folder(EVALUATION_NAMES)},
}
#: the options that take a value that is no path (a URL, a number, a name, a port, KEY=VALUE)
OTHER_OPTIONS: dict[str, tuple[str, ...]] = {
    "process": ("overrides", "max_frames", "live"),
    "simulate": ("start", "seed", "overrides", "live", "record_format"),
    "inspect": ("frame", "overrides"),
    "sitl": (
        "seed",
        "start",
        "speedup",
        "lockstep_timeout",
        "address",
        "companion_port",
        "gcs_port",
        "gcs_out",
        "camera_port",
        "overrides",
    ),
    "onboard": ("mavlink", "max_frames", "overrides", "live"),
    "ros2": ("mavlink", "pose_type", "max_frames", "overrides", "ros_args"),
    "evaluate": (
        "cases",
        "seeds",
        "frames",
        "sensitivity_seeds",
        "land_seeds",
        "engine",
        "scheduler",
        "jobs",
        "overrides",
    ),
}


def run_paths(args, **resolved) -> tuple[list, list, list]:
    """(inputs, output files, output folders) of the run ``args`` asks for, from ``PATH_OPTIONS``.

    ``resolved``: a path the command computed (``out`` when ``--out`` was not given).
    """
    inputs: list = []
    files: list = []
    folders: list = []
    for dest, role in PATH_OPTIONS[args.command].items():
        path = resolved.get(dest, getattr(args, dest, None))
        if not path:
            continue
        if dest == "scene" and not _is_mesh_file(path):
            continue
        option = "--" + dest.replace("_", "-")
        if dest in resolved and not getattr(args, dest, None):
            option = "the default " + option  # the user gave none: say so, the line is about our choice
        if dest == "record" and getattr(args, "record_format", "tum") != "tum":
            role = OUTPUT_FILE  # a ROS bag (a .bag, or a ROS 2 bag's folder): one new output its writer owns whole
            if args.record_format != "ros1":
                path = os.path.normpath(path)  # a ROS 2 bag is a folder: `--record bag/` names it well
        if role == INPUT:
            inputs.append(path)
        elif role == OUTPUT_FILE:
            files.append((option, path))
            if dest == "live_record":  # written as PATH.partial until the run ends: an output of this run too
                files.append((f"{option} (its .partial)", path + ".partial"))
        else:
            names, whole = role  # type: ignore[misc]
            folders.append((option, path, names, whole))
    return inputs, files, folders


class OncePerKind(logging.Filter):
    """On a handler: of the records of logger ``name`` (and its children), passes the first of each kind
    (its message with numbers and addresses taken out) and drops the rest (DEBUG records all pass): any
    local client could flood the run's stderr with the Foxglove SDK's "Dropping client 127.0.0.1:PORT:
    handshake failed" (210 lines from one hostile script)."""

    def __init__(self, name: str = "") -> None:
        super().__init__(name)  # only records of the logger ``name`` and its children are limited
        self.seen: dict[str, int] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        import re

        if not super().filter(record):
            return True
        kind = re.sub(r"[0-9a-fA-F:.\[\]]{2,}", "#", record.getMessage())
        if kind not in self.seen:
            if len(self.seen) < 1000:  # bounded, whatever a peer makes the SDK say
                self.seen[kind] = 1
            return True
        return record.levelno < logging.INFO


class OneLineFormatter(logging.Formatter):
    """Log records on one line each: control characters in the message (a newline in a folder's name, an
    escape sequence in an autopilot's STATUSTEXT) escaped by ``inputs.one_line``; a traceback (-v) stays."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        return one_line(super().formatMessage(record))


def refuse_empty_paths(args) -> None:
    """An empty string or "-" given for any path of ``PATH_OPTIONS`` is one ConfigError naming the option.

    ``--out ""`` fell back to the default, ``evaluate --out ""`` wrote into the current folder,
    ``simulate --record ""`` recorded nothing, ``--config ""`` said ".: is a folder".
    """
    for dest in PATH_OPTIONS.get(args.command or "", {}):
        option = "the source" if dest == "source" else "argument --" + dest.replace("_", "-")
        if getattr(args, dest, None) == "-":  # `--log -` wrote a file named "-" (many tools read it as stdout)
            raise ConfigError(
                f"{option} is '-': evland3d reads and writes files, not stdin or stdout (give ./- for a file named -)"
            )
        if dest == "source" or getattr(args, dest, None) != "":
            continue  # an empty source: io.registry.open_source's own line, which lists what a source can be
        if dest == "scene":
            raise ConfigError("the scene is an empty path (give a built-in scene's name or a mesh file)")
        raise ConfigError(f"{option} is an empty path (give a path, or leave the option out)")


def _source_name(source: str) -> str:
    """The name of the default output folder of ``source`` (the resolved path's last part). A source that is
    a symbolic link loop cannot be resolved (``RuntimeError: Symlink loop``): SourceError, said as every
    reader says it (``inputs.file_problem``)."""
    from evland3d.errors import SourceError
    from evland3d.inputs import file_problem

    try:
        return Path(source).resolve().name
    except (RuntimeError, OSError):
        raise SourceError(f"{source}: {file_problem(source) or 'cannot be resolved'}") from None


def _refuse_outputs_over_inputs(args, **resolved) -> None:
    """Refuse a run whose outputs would overwrite its inputs or each other: ``outputs.refuse_outputs_over_inputs``
    over every path of ``run_paths``."""
    from evland3d.outputs import refuse_outputs_over_inputs

    _refuse_inputs_of_the_wrong_kind(args)
    refuse_outputs_over_inputs(*run_paths(args, **resolved))


def _refuse_inputs_of_the_wrong_kind(args) -> None:
    """An input folder that no reader of its option takes is refused by that reader's own line, before the
    outputs are checked against the inputs (which take every input folder for a recording): ``--config DIR
    --log DIR/l.jsonl`` said "lies inside the source recording DIR", ``process / --out o1`` "lies inside the
    source recording /"."""
    from evland3d.config import refuse_no_config_file

    paths = PATH_OPTIONS.get(args.command or "", {})
    source = getattr(args, "source", None) if "source" in paths else None
    if source and os.path.isdir(source):
        from evland3d.io.registry import refuse_a_folder_that_is_no_source

        refuse_a_folder_that_is_no_source(source)
    config = getattr(args, "config", None) if "config" in paths else None
    if config and os.path.isdir(config):
        refuse_no_config_file(config)
    key = getattr(args, "signing_key", None) if "signing_key" in paths else None
    if key and os.path.isdir(key):
        from evland3d.execution.mavlink_link import load_signing_key

        load_signing_key(key)  # a folder: its line, before anything is read


def _live_view(args, cfg):
    """The LiveView that --live / --live-record ask for, else None."""
    if args.live is None and args.live_record is None:
        return None
    from evland3d.live import LiveView, parse_listen
    from evland3d.live.publisher import listen_url

    view = LiveView(cfg, parse_listen(args.live) if args.live is not None else None, args.live_record)
    if view.port is not None:
        host = parse_listen(args.live)[0]
        say(f"live view: {listen_url(host, view.port)} (Foxglove: Open connection > Foxglove WebSocket)", flush=True)
    return view


def _cmd_evaluate(args) -> int:
    from evland3d.evaluation import QUICK_CASES, run_evaluation
    from evland3d.evaluation.report import METHOD_LABEL, fmt_number
    from evland3d.evaluation.suite import CASES

    if args.list_cases:
        for name, case in CASES.items():
            say(f"{name:14s} {case.what}")
        return 0
    cases = args.cases if args.cases is not None else (QUICK_CASES if args.quick else list(CASES))
    # --quick sets the defaults; an option given with it wins (`--quick --seeds 1` ran 2 seeds silently)
    seeds = list(range(args.seeds if args.seeds is not None else (2 if args.quick else 10)))
    frames = args.frames if args.frames is not None else (60 if args.quick else 150)
    given = f"the {len(seeds)} of --seeds {args.seeds}" if args.seeds is not None else f"the default {len(seeds)}"
    subsets = {}
    for option, value, default in (
        ("--sensitivity-seeds", args.sensitivity_seeds, 3),
        ("--land-seeds", args.land_seeds, 0),
    ):
        if value is not None and value > len(seeds):  # run.json would record seeds that never ran
            raise ConfigError(f"{option} {value} is more than the seeds run ({given}); it counts the first N of them")
        subsets[option] = min(default, len(seeds)) if value is None else value
    if args.scheduler is not None and args.engine != "dask":
        raise EvlandError("--scheduler needs --engine dask")
    _refuse_outputs_over_inputs(args)
    from evland3d.evaluation.engines import EvaluationInterrupted

    try:
        summary = run_evaluation(
            args.out,
            cases,
            seeds,
            frames,
            args.engine,
            args.jobs,
            args.scheduler,
            subsets["--sensitivity-seeds"],
            subsets["--land-seeds"],
            args.overrides,
            not args.no_progress,
        )
    except EvaluationInterrupted as exc:  # what had finished is in results.csv; run.json says interrupted
        kept = f"their results in {args.out}/results.csv" if exc.done else "no results"
        say(
            f"interrupted: {exc.done} of {counted(exc.total, 'job')} had finished, {kept}; no summary "
            "(run.json: interrupted)"
        )
        sys.stderr.write(f"evland3d: interrupted after {exc.done} of {counted(exc.total, 'job')}\n")
        return 130
    label_width = max(len(label) for label in METHOD_LABEL.values())
    for s in summary:
        if s["case"] == "all":
            say(
                f"{METHOD_LABEL[s['method']]:{label_width}s} runs {s['runs']:3d}  "
                f"unsafe commits {s['unsafe_commits']:3d}  "
                f"commit rate (site) {fmt_number(s['commit_rate_where_site'])}  "
                f"correct no-site {fmt_number(s['correct_no_site_rate'])}  "
                + (
                    "no decision"
                    if s["median_decision_time_s"] is None
                    else f"median decision {fmt_number(s['median_decision_time_s'], 1)} s"
                )
            )
    from evland3d.outputs import EVALUATION_NAMES

    # the folder was cleared of an earlier run's files when this run started: what is there, it wrote
    written = [name for name in EVALUATION_NAMES if (Path(args.out) / name).is_file()]
    say(f"results in {as_folder(args.out)} ({', '.join(written)})")
    return 0


def _cmd_process(args) -> int:
    from evland3d.config import load_config
    from evland3d.io.registry import open_source
    from evland3d.process import run_process

    out = Path(args.out) if args.out else Path("runs") / (_source_name(args.source) or "run")
    _refuse_outputs_over_inputs(args, out=out)
    cfg = load_config(args.config, args.overrides, simulating=False, landing=False)  # it chooses, lands nothing
    wants_color = args.report or args.live is not None or args.live_record is not None
    reader = open_source(args.source, rate_hz=cfg.rate_hz, rs_cfg=cfg.realsense, load_color=wants_color, io_cfg=cfg.io)
    collector = None
    if args.report:
        from evland3d.diagnostics.collect import RunCollector

        collector = RunCollector.from_config(cfg)
    from evland3d.observers import combine

    live = _live_view(args, cfg)
    t0 = time.perf_counter()
    from evland3d.process import ResultsIncomplete, mark_failed

    try:
        decision = run_process(
            reader, cfg, out, args.max_frames, progress=not args.no_progress, collector=combine(collector, live)
        )
    except ResultsIncomplete as exc:  # a full disk: the decision is still said, then the error line (exit 2)
        _print_decision(exc.decision)
        raise
    finally:
        if live is not None:
            live.close()
    report = None
    if collector is not None:
        from evland3d.diagnostics.inspection import candidate_lines, decision_lines
        from evland3d.diagnostics.report import write_report
        from evland3d.errors import OutputError
        from evland3d.process import write_decision

        def process_report() -> Path:
            snap = collector.focus_snapshot()
            text = decision_lines(decision) + (candidate_lines(snap, decision, cfg) if snap is not None else [])
            return write_report(
                out,
                f"evland3d process {args.source}",
                text[0],
                decision.to_json(),
                collector,
                cfg,
                text,
                wall_time_s=time.perf_counter() - t0,
            )

        def mark_interrupted() -> None:
            decision.extra["interrupted"] = True
            write_decision(decision, out)

        try:
            report = _report_despite_a_stop(process_report, mark_interrupted)
        except OutputError as exc:  # report.html or a panel on a full disk: decision.json says so
            _print_decision(decision)
            raise mark_failed(decision, out, exc) from None
    if decision.extra.get("interrupted"):
        _print_decision(decision)  # a site committed before the stop is said, as decision.json says it
        if report is not None:
            say(f"report: {report} (panels in {out / 'panels'}/)")
        say(f"interrupted: results so far in {out}/")
        sys.stderr.write(f"evland3d: interrupted after {counted(decision.frames_processed, 'frame')}\n")
        return 130
    _print_decision(decision)
    say(f"results in {out}/ (decision.json, frames.jsonl, config.yaml, belief.npz)")
    if report is not None:
        say(f"report: {report} (panels in {out / 'panels'}/)")
    return 0


def _print_decision(decision) -> None:
    """``process``'s summary of its decision on stdout; also when a result file could not be written
    (``process.ResultsIncomplete``): a committed site is never lost to a full disk."""
    if decision.status == "selected":
        c = decision.site.center_world
        say(
            f"site selected at frame {decision.frame_index} (t={decision.timestamp:.2f} s): "
            f"centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) m, radius {decision.site.radius_m:.2f} m, "
            f"belief {decision.site.belief:.3f}"
        )
    else:
        say(f"no site committed in {counted(decision.frames_processed, 'frame')}")
    if decision.frames_skipped:
        say(f"{counted(decision.frames_skipped, 'bad frame')} skipped (see frames.jsonl)")
    if decision.extra.get("frames_thinned"):
        say(f"{counted(decision.extra['frames_thinned'], 'frame')} thinned to rate_hz (see frames.jsonl)")


def _parse_start(text: str | None, default_z: float):
    import numpy as np

    if text is None:
        return np.array([0.0, 0.0, default_z])
    from evland3d.inputs import plain_number

    values = [plain_number(v) for v in text.split(",")]
    xyz = np.array([] if None in values else values, dtype=float)
    from evland3d.geometry.checks import MAX_COORD_M

    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise EvlandError(f"--start expects X,Y,Z in metres, got '{text}'")
    if np.max(np.abs(xyz)) >= MAX_COORD_M:
        raise EvlandError(f"--start: {text} is beyond {MAX_COORD_M:g} m (the scene's world frame, metres)")
    return xyz


def _is_mesh_file(name: str) -> bool:
    """Whether a scene argument names a mesh file rather than a built-in scene."""
    from evland3d.sim import scenes

    return name not in scenes.SCENE_BUILDERS and bool(Path(name).suffix or os.path.lexists(name))


def _scene(name: str, seed: int):
    from evland3d.sim import scenes

    if name in scenes.SCENE_BUILDERS:
        return scenes.build_scene(name, seed=seed)
    if _is_mesh_file(name):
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
    from evland3d.sim.sitl import Sitl, sitl_host

    _refuse_outputs_over_inputs(args)
    # a server's events (a client connecting or leaving, an obstacle dropped, touchdown) are its output
    sitl_log = logging.getLogger("evland3d.sim.sitl")
    sitl_log.setLevel(min(sitl_log.getEffectiveLevel(), logging.INFO))
    cfg = load_config(args.config, args.overrides)
    if cfg.sim.intruder_after_commit_s >= 0:  # a key with no effect here: refused, not ignored
        raise EvlandError(
            f"config key 'sim.intruder_after_commit_s' {cfg.sim.intruder_after_commit_s:g}: sitl cannot drop an "
            "obstacle after the commit (the companion that commits is another process); use simulate for it"
        )
    start = _parse_start(args.start, cfg.sim.search.altitude_m)
    gcs_out = None
    if args.gcs_out is not None:
        host, _, port = args.gcs_out.rpartition(":")
        try:
            gcs_out = (host, _port(port_number(port), "--gcs-out"))
        except ValueError:
            raise EvlandError(f"--gcs-out expects HOST:PORT, got '{args.gcs_out}'") from None
        if not host:
            raise EvlandError(f"--gcs-out expects HOST:PORT, got '{args.gcs_out}'")
        if gcs_out[1] == 0:  # as a MAVLink url's destination (mavlink_link.connection): port 0 goes nowhere
            raise EvlandError(f"--gcs-out {args.gcs_out}: destination port 0 (give the ground station's port)")
    # every address option checked before the scene is built (Sitl checks them again: the library's one rule)
    sitl_host(f"--address {args.address}", args.address, bind=True)
    if gcs_out is not None:
        sitl_host(f"--gcs-out {args.gcs_out}", gcs_out[0], bind=False)
    sitl = Sitl(
        _scene(args.scene, args.seed),
        cfg,
        start,
        args.seed,
        address=args.address,
        companion_port=args.companion_port,
        gcs_port=args.gcs_port,
        gcs_out=gcs_out,
        camera_port=args.camera_port,
        lockstep=args.lockstep,
        speedup=args.speedup,
        lockstep_timeout_s=args.lockstep_timeout,
        out_dir=args.out,
    )
    say(sitl.describe(), flush=True)
    summary = sitl.run()
    say(
        f"sitl: {summary['outcome']}: {summary['reason']} ({summary['duration_s']:.1f} s simulated, "
        f"{counted(summary['frames'], 'frame')} served)"
    )
    return 0


def _cmd_simulate(args) -> int:
    from evland3d.config import load_config
    from evland3d.sim import scenes

    if args.list_scenes:
        if args.scene is not None:
            raise EvlandError(f"--list-scenes lists the scenes and takes no scene (got '{args.scene}')")
        for name in sorted(scenes.SCENE_BUILDERS):
            doc = (scenes.SCENE_BUILDERS[name].__doc__ or "").strip().splitlines()
            say(f"{name:24s} {doc[0] if doc else ''}")
        return 0
    if args.scene is None:
        args.scene = "warehouse"
    out = Path(args.out) if args.out else Path("runs") / f"sim_{Path(args.scene).stem}_{args.seed}"
    if args.record is None and args.record_format != "tum":
        raise EvlandError(f"--record-format {args.record_format}: what --record writes; give --record PATH too")
    if args.record is not None:
        from evland3d.outputs import refuse_record_path

        refuse_record_path(args.record, args.record_format)  # a bag's path: new, "ros1" a .bag (recorder_for too)
    _refuse_outputs_over_inputs(args, out=out)
    cfg = load_config(args.config, args.overrides)
    start = _parse_start(args.start, cfg.sim.search.altitude_m)
    scene = _scene(args.scene, args.seed)

    from evland3d.sim.runner import FlightInterrupted, simulate_flight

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
            record_format=args.record_format,
            progress=args.verbose > 0,
            collector=combine(collector, live),
        )
    except EvlandError as exc:  # landing.json not written whole: what was flown is said first
        if exc.flight_result is not None:
            say(_flight_line(exc.flight_result), flush=True)
        raise
    except FlightInterrupted as exc:  # held; landing.json says what was known
        say(f"interrupted: results so far in {out}/ (landing.json, trajectory.csv, onboard.jsonl)")
        if collector is not None:  # --report: the report of what was flown, as process writes its results
            _simulate_report(args, cfg, out, exc.result, collector)
        sys.stderr.write(f"evland3d: interrupted after {exc.result.duration_s:.1f} s simulated\n")
        return 130
    finally:
        if live is not None:
            live.close()
    say(_flight_line(r))
    say(
        f"{r.duration_s:.1f} s simulated in {r.wall_time_s:.1f} s wall time: real-time factor "
        f"{r.real_time_factor:.2f} ({counted(r.frames, 'frame')})"
    )
    say(
        f"results in {out}/ (landing.json, trajectory.csv, config.yaml, onboard.jsonl)"
        + (_recording_line(args.record, args.record_format) if args.record else "")
    )
    if collector is not None:

        def mark_interrupted() -> None:  # the flight ended by itself: its outcome stays, the run was stopped
            from evland3d.outputs import write_json_atomic

            landing = json.loads((out / "landing.json").read_text())
            write_json_atomic(out / "landing.json", {**landing, "interrupted": True})
            stopped.append(True)

        stopped: list[bool] = []
        _report_despite_a_stop(lambda: _simulate_report(args, cfg, out, r, collector), mark_interrupted)
        if stopped:
            sys.stderr.write("evland3d: interrupted while writing the report (written)\n")
            return 130
    return 0


def _recording_line(record: str, fmt: str) -> str:
    """The summary's words for ``--record``: "; recording in REC/" (a TUM folder), "; ROS 2 bag (mcap) in REC/"."""
    if fmt == "tum":
        return f"; recording in {as_folder(record)}"
    return f"; ROS 1 bag {record}" if fmt == "ros1" else f"; ROS 2 bag ({fmt}) in {as_folder(record)}"


def _report_despite_a_stop(write, mark_interrupted):
    """``--report``: ``write()`` the report of what was computed, also when a stop signal arrives meanwhile.

    The signal cuts the report short: ``mark_interrupted()`` makes the result file (decision.json,
    landing.json) say ``"interrupted": true``, and the report is written again, of what was computed and
    saying so (later signals are only noted: signals.py), before the run ends with exit 130. Returns
    what ``write`` returned. The one definition for ``process`` and ``simulate``; an interrupted flight's
    report (``simulate``'s FlightInterrupted) is written the same way, once."""
    try:
        return write()
    except KeyboardInterrupt:
        log.info("interrupted while writing the report: writing it again, of what was computed")
        mark_interrupted()
        return write()


def _simulate_report(args, cfg, out: Path, r, collector) -> Path:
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
    say(f"report: {path} (panels in {out / 'panels'}/)")
    return path


def _cmd_inspect(args) -> int:
    from evland3d.config import load_config
    from evland3d.diagnostics.inspection import run_inspect

    out = Path(args.out) if args.out else Path("runs") / f"inspect_{_source_name(args.source) or 'run'}"
    _refuse_outputs_over_inputs(args, out=out)
    cfg = load_config(args.config, args.overrides, simulating=False, landing=False)  # it chooses, lands nothing
    lines, _ = run_inspect(args.source, cfg, args.frame, out)
    say(*lines)
    return 0


def _flight_line(r) -> str:
    """The line a simulated flight (a ``FlightOutcome``) ends with: its outcome, the site, the touchdown error."""
    import numpy as np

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
    return line


def _cmd_onboard(args) -> int:
    from evland3d.config import load_config
    from evland3d.execution.mavlink_link import MavlinkLink
    from evland3d.io.registry import open_source
    from evland3d.onboard import exit_status, run_onboard, summary_line

    _refuse_outputs_over_inputs(args)
    cfg = load_config(args.config, args.overrides, simulating=False)
    if args.mavlink is None and not args.dry_run:
        raise EvlandError("--mavlink URL is required (or --dry-run to run without a flight controller)")
    reader = open_source(args.source, rate_hz=cfg.rate_hz, load_color=True, rs_cfg=cfg.realsense, io_cfg=cfg.io)
    link = MavlinkLink.for_config(cfg, args.mavlink, dry_run=args.dry_run, signing_key_file=args.signing_key)
    live = summary = None
    try:
        if reader.n_frames is not None and not args.dry_run and not args.bench_replay:
            reader.close()  # a recording: another flight's frames would command this vehicle
            raise EvlandError(
                f"{args.source}: a recording is not this vehicle's camera: its frames would command the vehicle "
                "on --mavlink from another flight's images; replay it with --dry-run (commands logged, none "
                "sent), or --bench-replay for a bench test with the propellers off"
            )
        live = _live_view(args, cfg)
        summary = run_onboard(cfg, reader, link, args.log, args.max_frames, collector=live)
    except EvlandError as exc:  # the source or link failed: the run's summary line, then the error line
        if exc.onboard_summary is not None:
            say(summary_line("onboard", exc.onboard_summary, args.dry_run, args.log), flush=True)
        raise
    finally:
        link.close()
        if live is not None:
            try:
                live.close()
            except EvlandError:  # the live recording failed at its end (a full disk): the run's line first
                if summary is not None:
                    say(summary_line("onboard", summary, args.dry_run, args.log), flush=True)
                raise
    say(summary_line("onboard", summary, args.dry_run, args.log))
    return exit_status(summary)


def _cmd_ros2(args) -> int:
    from evland3d.ros2.node import main as ros2_main

    _refuse_outputs_over_inputs(args)
    return ros2_main(args)


def main(argv: list[str] | None = None) -> int:
    """The command line ``argv`` (the process's arguments when None), stop signals handled.

    SIGTERM / SIGHUP stop every command like Ctrl-C: what was computed is kept, exit 130, one line, at
    any moment (``signals.run_stoppable``). Called as the process's entry point (no argv), a stop signal
    after the command, until the process exits, is 130 too. The process's entry point itself is
    ``evland3d/__main__.py``, which handles the signals before this module (and numpy, Open3D) is imported."""
    from evland3d.signals import run_stoppable

    if argv is None:  # the process's entry point: fd 1 or 2 closed or full (nohup, a service manager) is no fault
        from evland3d.outputs import standard_streams

        standard_streams()
    return run_stoppable(lambda: run(argv), until_exit=argv is None)


def run(argv: list[str] | None) -> int:
    """The command line ``argv`` within the caller's stop-signal handling (``main``, ``__main__``)."""
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, or a bad option already reported in one line
            return int(exc.code or 0)
        _setup_logging(args.verbose)
        if args.command is None:
            parser.print_help()
            return 2
        refuse_empty_paths(args)
        code = {
            "process": _cmd_process,
            "simulate": _cmd_simulate,
            "inspect": _cmd_inspect,
            "onboard": _cmd_onboard,
            "evaluate": _cmd_evaluate,
            "sitl": _cmd_sitl,
            "ros2": _cmd_ros2,
        }[args.command](args)
        try:
            if sys.stdout is not None:  # a closed pipe or a full disk at the last print is reported here, not at exit
                sys.stdout.flush()
        except OSError as exc:
            exc.filename = exc.filename or "<stdout>"
            raise
        return code
    except EvlandError as exc:
        sys.stderr.write(f"evland3d: error: {one_line(str(exc))}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(INTERRUPTED_LINE + "\n")
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader of stdout left (`| head`): stop quietly, like a shell pipeline
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        from evland3d.errors import process_fault

        fault = process_fault(exc)  # out of file descriptors or memory anywhere (an import too): the run's fault
        if fault is not None:
            sys.stderr.write(f"evland3d: error: {one_line(str(fault))}\n")
            return 2
        if exc.errno not in OUTPUT_ERRNOS:
            return _unexpected()
        # last resort for a writer that did not report its own fault: one line, what was written kept
        name = exc.filename or ("<stdout>" if _raised_by_a_print(exc) else "an output file")
        sys.stderr.write(f"evland3d: error: {one_line(f'{name}: {exc.strerror}')}\n")
        _stdout_to_devnull()
        return 2
    except Exception:
        return _unexpected()


def _setup_logging(verbose: int) -> None:
    from evland3d.signals import deferred

    level = logging.WARNING - 10 * min(verbose, 2)
    # a stop signal inside a handler's construction (after logging listed it, before its lock) left a handler
    # without a lock, and logging.shutdown's atexit callback printed a traceback after "interrupted"
    with deferred():
        logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:  # every log line one line, like the error lines
        if type(handler.formatter) is logging.Formatter:
            handler.setFormatter(OneLineFormatter(handler.formatter._fmt))
        if not any(isinstance(f, OncePerKind) for f in handler.filters):
            handler.addFilter(OncePerKind("foxglove"))  # a client's failed handshake: said once
    # numpy/Open3D RuntimeWarnings (overflow in a bad frame's arithmetic) say less than the frame's own
    # error line: shown with -v only
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.WARNING if verbose else logging.ERROR)
    # the Foxglove SDK logs one WARNING per message it could not write (a full disk): the run's own
    # error line says it once; the SDK's are shown with -vv
    logging.getLogger("foxglove").setLevel(logging.DEBUG if verbose > 1 else logging.ERROR)


#: 128 + SIGPIPE, what a shell reports for a pipeline stage whose reader left (RELIABILITY.md)
EXIT_BROKEN_PIPE = 141
#: an OSError with one of these is a fault of the output (full disk, quota, permissions, read-only
#: file system, file too large) or a path the user gave that cannot be one (a component too long, too
#: many symbolic links, a file where a folder is needed or a folder where a file is), never a bug:
#: cli.main reports it in one line, exit 2
OUTPUT_ERRNOS = (
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.EFBIG,
    errno.ENAMETOOLONG,
    errno.ELOOP,
    errno.ENOTDIR,
    errno.EISDIR,
)


def _unexpected() -> int:
    """The exception being handled: a bug keeps its traceback, unless it stands for an interrupt."""
    from evland3d.signals import interrupted_by

    if interrupted_by() is None:
        raise  # noqa: PLE0704 (called from an except clause: re-raises the exception being handled)
    # a library turned the interrupt into another error (Open3D's import: "initialization failed")
    sys.stderr.write(INTERRUPTED_LINE + "\n")
    return EXIT_INTERRUPTED


def _raised_by_a_print(exc: BaseException) -> bool:
    """Whether ``exc`` came straight from this module's own code or from ``outputs.say`` (its result lines):
    they write no file, only print to stdout."""
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and (tb.tb_frame.f_code.co_filename == __file__ or tb.tb_frame.f_code is say.__code__)


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null, so its unwritable buffer is not flushed again (a second error) at exit.

    The recipe of the Python docs ("Note on SIGPIPE", library/signal.html)."""
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError, AttributeError):  # replaced by an object without a descriptor (a test)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
