"""The command line's parser: ``evland3d process | simulate | inspect | sitl | onboard | ros2 | evaluate``
and their options (docs/design.md "Contract: command line"). :mod:`evland3d.cli` runs them."""

from __future__ import annotations

import argparse
import sys

from evland3d.inputs import plain_int, plain_number
from evland3d.outputs import RECORD_FORMATS

#: the namespace attribute where ``_Once`` keeps the options given in this parse (removed after it)
_GIVEN = "_evland3d_options_given"


class _Once(argparse._StoreAction):
    """The default action of every option that takes one value: given twice, one line, exit 2.

    argparse keeps the last of two values without a word: ``--config A --config B`` ran with B alone,
    ``onboard --source A --source B`` flew B. Options meant to be given more than once say so with their
    own action (``--set``: append, ``-v``: count); a flag (``--dry-run``) given twice means the same as once.
    ``twice_hint`` is said after the error (``--config``: use --set to override single keys)."""

    def __init__(self, *args, twice_hint: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.twice_hint = twice_hint

    def __call__(self, parser, namespace, values, option_string=None):
        given = namespace.__dict__.setdefault(_GIVEN, set())
        if self.option_strings and self.dest in given:
            name = max(self.option_strings, key=len)  # the long name, whatever abbreviation was typed
            hint = f" ({self.twice_hint})" if self.twice_hint else ""
            parser.error(f"{name} given twice; give it once{hint}")
        given.add(self.dest)
        setattr(namespace, self.dest, values)


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad options as one ``evland3d: error: ...`` line, exit 2, and refuses an
    option that takes one value given twice (``_Once``, the default action of every such option)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("action", None, _Once)  # shared with the argument groups (--lockstep | --speedup)
        self.register("action", "store", _Once)

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        namespace.__dict__.pop(_GIVEN, None)  # a subcommand's own parse hands its namespace up whole
        return namespace, extras

    def error(self, message):  # noqa: D401
        from evland3d.inputs import one_line

        sys.stderr.write(f"evland3d: error: {one_line(message)}\n")
        sys.exit(2)


def _decimal(text: str) -> float:
    """The parser of every option that takes a real number (its range is the command's check)."""
    value = plain_number(text)
    if value is None:
        shown = text if len(text) <= 40 else f"{text[:37]}... ({len(text)} characters)"
        raise argparse.ArgumentTypeError(f"expected a number, got '{shown}'")
    return value


def _whole_number(low: int, high: int | None = None):
    """The one parser of every whole-number option: a whole number in [low, high], else one line saying
    the range and what was given (cut to 40 characters: a pasted megabyte stays one short line).

    ``high`` defaults to the config's integer bound, ``config.MAX_INT`` (2^31 - 1: what numpy, Open3D and
    the seeds take; 2^31 frames are two years of a 30 Hz camera). ``--max-frames 10^30`` was accepted."""

    def parse(text: str) -> int:
        if high is None:
            from evland3d.config import MAX_INT as top  # not imported to build the parser: numpy, yaml
        else:
            top = high
        try:
            value = plain_int(text)
        except ValueError:  # int()'s 4300-digit limit
            value = None
        if value is None or not low <= value <= top:
            shown = text if len(text) <= 40 else f"{text[:37]}... ({len(text)} characters)"
            raise argparse.ArgumentTypeError(f"expected a whole number in [{low}, {top}], got '{shown}'")
        return value

    return parse


_positive_int = _whole_number(1)

#: ``--max-frames`` of every command that reads a source (process, onboard, ros2): one text
MAX_FRAMES_HELP = "read at most N frames of the source (frames thinned to rate_hz count among them)"

#: a count where 0 means off
_count = _whole_number(0, 10_000)


def _comma_list():
    """A comma-separated list of names (``--cases a,b``): an empty list or an empty item is refused.

    The one parser of every comma-list option: ``--cases ''`` ran the whole suite and ``--cases a,``
    named an empty case."""

    def parse(text: str) -> list[str]:
        items = [item.strip() for item in text.split(",")]
        if not text.strip():
            raise argparse.ArgumentTypeError("the list is empty (give one or more names, comma-separated)")
        if "" in items:
            raise argparse.ArgumentTypeError(f"an empty item in '{text}' (a comma too many?)")
        return items

    return parse


def _at_most(limit: int):
    """``_positive_int`` with a lower upper bound: a size that sets memory or run time (a typo of 10^9 is one line)."""
    return _whole_number(1, limit)


def _add_config_options(parser) -> None:
    """--config FILE and --set KEY=VALUE, the same on every subcommand that runs the pipeline."""
    parser.add_argument(
        "--config",
        default=None,
        twice_hint="use --set to override single keys",
        help="YAML config file (default: built-in paper values)",
    )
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


#: a seed as numpy, Open3D and the config take it (``config.MAX_INT``)
_seed = _whole_number(0)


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
    pr.add_argument(
        "--max-frames",
        type=_positive_int,
        default=None,
        metavar="N",
        help=MAX_FRAMES_HELP,
    )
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
        default=None,  # warehouse, set by the command: --list-scenes refuses a scene given to it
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
        metavar="PATH",
        help="also write the camera stream (depth, colour, pose, accelerometer) for `process`: a TUM folder "
        "(+ ground_truth.npz), or a ROS bag (--record-format)",
    )
    sm.add_argument(
        "--record-format",
        choices=RECORD_FORMATS,
        default="tum",
        help="what --record writes: tum (a TUM RGB-D folder, the default), mcap or sqlite3 (a ROS 2 bag folder, "
        "+ ground_truth.npz beside metadata.yaml; mcap opens in Foxglove and `ros2 bag play`), ros1 (a ROS 1 "
        "PATH.bag, no ground truth). A bag is only written new: an existing --record path is refused",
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
        type=_whole_number(0),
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
        type=_decimal,
        default=1.0,
        metavar="X",
        help="free-running: simulated time at X times the wall clock (default 1)",
    )
    st.add_argument(
        "--lockstep-timeout",
        type=_decimal,
        default=10.0,
        metavar="S",
        help="lockstep: a companion silent this long (wall s) is taken as hung; the simulation "
        "then runs on at wall-clock rate (default 10)",
    )
    st.add_argument(
        "--address",
        default="127.0.0.1",
        help="IPv4 interface address or host name of the MAVLink ports (default loopback)",
    )
    st.add_argument(
        "--companion-port",
        type=_whole_number(0, 65535),
        default=14551,
        metavar="PORT",
        help="MAVLink UDP port of the companion (default 14551; 0 = any free port)",
    )
    st.add_argument(
        "--gcs-port",
        type=_whole_number(0, 65535),
        default=14550,
        metavar="PORT",
        help="MAVLink UDP port for a ground station that connects (default 14550; 0 = any free port)",
    )
    st.add_argument(
        "--gcs-out",
        default=None,
        metavar="HOST:PORT",
        help="instead, stream the GCS link to a listening ground station (e.g. QGroundControl; IPv4 or a host name)",
    )
    st.add_argument(
        "--camera-port",
        type=_whole_number(0, 65535),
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
    ob.add_argument(
        "--bench-replay",
        action="store_true",
        help="let a recording command the vehicle over --mavlink (a bench test, propellers off); without it a "
        "recording needs --dry-run",
    )
    ob.add_argument("--log", default="runs/onboard/onboard.jsonl", help="crash-safe JSON-lines log")
    ob.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (64 hex or 32 bytes)")
    ob.add_argument("--max-frames", type=_positive_int, default=None, metavar="N", help=MAX_FRAMES_HELP)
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
    r2.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (64 hex or 32 bytes)")
    r2.add_argument("--max-frames", type=_positive_int, default=None, metavar="N", help=MAX_FRAMES_HELP)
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
    ev.add_argument(
        "--cases", type=_comma_list(), default=None, help="comma-separated cases (default: all; see --list-cases)"
    )
    ev.add_argument(
        "--seeds", type=_at_most(10_000), default=None, help="seeds 0..N-1 per case (default 10; --quick: 2)"
    )
    ev.add_argument(
        "--frames",
        type=_at_most(1_000_000),
        default=None,
        help="search frames per run (10 Hz; default 150; --quick: 60)",
    )
    ev.add_argument(
        "--sensitivity-seeds",
        type=_count,
        default=None,
        metavar="N",
        help="run the alpha / tau / weight / obstacle-midpoint sweep on the first N seeds of each case "
        "(default 3; 0 = off)",
    )
    ev.add_argument(
        "--land-seeds",
        type=_count,
        default=None,
        metavar="N",
        help="also fly closed-loop landings of the full method on the first N seeds (default 0)",
    )
    ev.add_argument(
        "--quick",
        action="store_true",
        help="2 cases (warehouse, transient) x 2 seeds, 60 frames; --cases, --seeds, --frames given win",
    )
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
