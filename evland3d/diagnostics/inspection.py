"""``evland3d inspect``: what a source holds, and why each region at frame K was or was not chosen."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from evland3d.config import Config
from evland3d.diagnostics.collect import RunCollector, Snapshot
from evland3d.errors import EvlandError, OutputError
from evland3d.inputs import counted, printable
from evland3d.types import Candidate, Decision

log = logging.getLogger(__name__)

#: candidates described per frame
TOP_CANDIDATES = 5


def _num(v) -> str:
    """A number as decision.json writes it (json.dumps of the rounded value)."""
    return json.dumps(v)


def describe_source(info: dict) -> list[str]:
    """Lines for what a reader's ``describe()`` says: streams, intrinsics, frames, IMU, poses."""
    lines = [f"source: {info.get('path')}"]
    for k, v in info.items():
        if k == "path":
            continue
        if isinstance(v, dict):
            v = ", ".join(f"{a}={b:.6g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
        elif isinstance(v, float):
            v = f"{v:.6g}"
        lines.append(f"  {k}: {v}")
    return lines


def candidate_reason(
    c: Candidate, snap: Snapshot, decision: Decision, tau: float, rho_min_m: float, enforce: bool
) -> str:
    """Why ``c`` was or was not feasible, the MAP, committed, at ``snap``'s frame."""
    best = snap.best
    is_best = best is not None and c.region_id == best.region_id
    committed_here = decision.status == "selected" and decision.frame_index == snap.frame_index
    if is_best and committed_here:
        return (
            f"selected: the MAP among feasible regions, belief {c.belief:.3f} >= tau {tau:g}, committed at this frame"
        )
    if not c.feasible:
        why = f"infeasible: inscribed radius {c.radius_m:.2f} m < rho_min {rho_min_m:.2f} m"
        if enforce:
            return why
        why += " (feasibility.enforce is false: still admissible); "
    else:
        why = ""
    check = getattr(snap, "crosscheck", None)
    if is_best and c.belief >= tau and check is not None and not check.ok:
        return why + (
            f"the MAP, belief {c.belief:.3f} >= tau {tau:g}, but the commit cross-check refused it: "
            f"{check.reason} (its cells are vetoed for a while)"
        )
    if is_best:
        if c.belief >= tau:
            why += f"the MAP, belief {c.belief:.3f} >= tau {tau:g}"
            if decision.status == "selected":
                why += f" (the site was committed at frame {decision.frame_index})"
            return why
        return why + f"the MAP, but belief {c.belief:.3f} < tau {tau:g}: not committed"
    if best is None:
        return why + "no admissible region at this frame"
    return why + (
        f"not the MAP among feasible: belief {c.belief:.3f} < {best.belief:.3f} of region #{best.region_id}"
        if c.belief < best.belief
        else f"not the MAP among feasible: same belief as region #{best.region_id}, smaller inscribed radius"
    )


def candidate_lines(snap: Snapshot, decision: Decision, cfg: Config, top: int = TOP_CANDIDATES) -> list[str]:
    """The top candidates at ``snap``'s frame, numbered 1, 2, ... in the order shown.

    The order is the selection's ranking (feasible regions first, then by belief, then by
    inscribed radius); ``region #id`` is the persistent region id of frames.jsonl / decision.json.
    """
    lines = [
        f"frame {snap.frame_index} (t = {snap.timestamp:.3f} s): {len(snap.candidates)} candidate region(s)"
        + (f", top {top}" if len(snap.candidates) > top else "")
        + (", ranked: feasible first, then by belief, then by inscribed radius" if snap.candidates else "")
    ]
    if not snap.candidates:
        lines.append(
            "  none: no connected cells with belief > 0.5 and evidence for safe in >= "
            + counted(cfg.belief.min_frames, "frame")
        )
    for rank, c in enumerate(snap.candidates[:top], start=1):
        j = c.to_json()
        lines.append(
            f"  {rank}. region #{j['region_id']}: belief {_num(j['belief'])}, "
            f"inscribed radius {_num(j['radius_m'])} m, "
            f"area {_num(j['area_m2'])} m^2, centre {_num(j['center_world'])} m, "
            f"mean flatness {_num(j['mean_flatness_m'])} m, slope {_num(j['mean_slope_deg'])} deg, "
            f"obstacle {_num(j['mean_obstacle_m'])} m"
        )
        lines.append(
            "      "
            + candidate_reason(c, snap, decision, cfg.belief.tau, cfg.feasibility.rho_min_m, cfg.feasibility.enforce)
        )
    return lines


def crosscheck_text(x: dict) -> str:
    """One cross-check record (CrossCheck.to_json) as a line of figures."""
    return (
        f"tilt {_num(x['tilt_deg'])} deg, inlier ratio {_num(x['inlier_ratio'])}, "
        f"inlier RMS {_num(x['rms_m'])} m, highest point {_num(x['max_height_m'])} m above the plane, "
        f"normal spread {_num(x['normal_spread_deg'])} deg, coverage {_num(x['coverage'])}, "
        f"{counted(x['n_points'], 'point')}"
    )


def frozen_line(decision: Decision) -> str | None:
    """The line saying where a run stopped reading a frozen recording (``process.FROZEN_RUN_FRAMES``), else None."""
    from evland3d.process import FROZEN_RUN_FRAMES

    first = decision.extra.get("frozen_from_frame")
    if first is None:
        return None
    last = decision.extra.get("frozen_read_to_frame")
    return (
        f"the recording is frozen from frame {first} ({counted(FROZEN_RUN_FRAMES, 'frame')} in a row repeat earlier "
        "ones): " + ("the rest was not read" if last is None else f"reading stopped after frame {last}")
    )


def decision_lines(decision: Decision) -> list[str]:
    d = decision.to_json()
    frozen = frozen_line(decision)
    lines = [] if frozen is None else [frozen]
    n_refused = d.get("crosscheck_refusals", 0)
    if n_refused:
        lines.append(f"commit cross-check refused {n_refused} commit(s) before the decision:")
        for x in d.get("crosscheck_refused", []):
            lines.append(f"  frame {x['frame_index']}, site {_num(x['center_world'])} m: {x['reason']}")
            lines.append(f"      {crosscheck_text(x)}")
    if d["status"] != "selected":
        return [f"decision: no_site in {d['frames_processed']} frame(s)"] + lines
    s = d["site"]
    lines = [
        f"decision: selected at frame {d['frame_index']} (t = {d['timestamp']})",
        f"selected site: center_world {_num(s['center_world'])} m, radius_m {_num(s['radius_m'])}, "
        f"belief {_num(s['belief'])}, center_pixel {_num(s['center_pixel'])}",
    ] + lines
    if d.get("crosscheck") is not None:
        lines.append(f"commit cross-check passed: {crosscheck_text(d['crosscheck'])}")
    return lines


def run_inspect(source: str, cfg: Config, frame_k: int | None, out_dir: str | Path) -> tuple[list[str], dict]:
    """Run the search over frames 0..K of ``source``, write the panels of frame K; returns (text lines, paths).

    K None: the commit frame, else the last frame. The run's decision.json,
    frames.jsonl, config.yaml and belief.npz (over frames 0..K) go to ``out_dir``
    too, the panels to ``out_dir/panels``. Stopped by a signal (KeyboardInterrupt raised on) while
    the frames run or the panels are drawn, decision.json says ``"interrupted": true`` and what was
    written is kept; a panel the disk refuses is named in decision.json (``"failed"``).
    """
    from evland3d.io.registry import open_source
    from evland3d.process import mark_failed, run_process, write_decision

    if source == "realsense":
        raise EvlandError("inspect needs a recording (a live camera has no frame K)")
    reader = open_source(source, rate_hz=cfg.rate_hz, load_color=True, rs_cfg=cfg.realsense, io_cfg=cfg.io)
    info = reader.describe()
    n = reader.n_frames
    if frame_k is not None and n is not None and frame_k >= n:
        reader.close()
        raise EvlandError(f"--frame {frame_k}: {source} has {counted(n, 'frame')} (0..{n - 1})")
    collector = RunCollector.from_config(cfg)
    out = Path(out_dir)
    decision = run_process(
        reader, cfg, out, None if frame_k is None else frame_k + 1, progress=False, collector=collector
    )
    if decision.extra.get("interrupted"):  # the results so far are in out_dir; no report as if complete
        raise KeyboardInterrupt
    try:
        return _report(info, collector, decision, cfg, frame_k, out, source)
    except KeyboardInterrupt:  # the panels drawn so far are kept; decision.json no longer reads as complete
        decision.extra["interrupted"] = True
        write_decision(decision, out)  # a second stop signal is only noted (signals.py): not cut
        raise
    except OutputError as exc:  # a panel on a full disk: decision.json names it ("failed")
        raise mark_failed(decision, out, exc) from None


def _report(info: dict, collector: RunCollector, decision: Decision, cfg: Config, frame_k, out: Path, source: str):
    """inspect's text lines and panels of frame K (or the commit frame), once the frames have run."""
    from evland3d.diagnostics.evolution import write_evolution
    from evland3d.diagnostics.panels import write_panels

    lines = describe_source(info)
    if frame_k is None:
        snap = collector.focus_snapshot()
        lines.append(
            f"frame: {snap.frame_index} ("
            + ("the commit frame" if collector.commit_snapshot is not None else "no commit: the last frame")
            + ")"
        )
    else:
        snap = collector.last_snapshot
        first = decision.extra.get("frozen_from_frame")
        if snap.frame_index != frame_k and first is not None and frame_k >= first:
            lines.append(
                f"frame {frame_k} is in the frozen end of the recording (frozen from frame {first}): showing "
                f"frame {snap.frame_index}, the last one processed before it"
            )
        elif snap.frame_index != frame_k:
            if collector.last_thinned == frame_k:
                why = f"was thinned by rate_hz = {cfg.rate_hz:g} Hz (--set rate_hz=0 uses every frame)"
            elif collector.skipped and collector.skipped[-1][0] == frame_k:
                why = f"was skipped ({collector.skipped[-1][1]})"
            else:
                why = "was skipped or thinned"
            lines.append(f"frame {frame_k} {why}: showing frame {snap.frame_index}, the last one processed before it")
    lines += decision_lines(decision)
    lines += candidate_lines(snap, decision, cfg)
    sel_id = snap.best.region_id if snap.best is not None and snap.commit else None
    panel_dir = out / "panels"
    paths = write_panels(
        panel_dir,
        snap,
        None,
        None,
        rho_min_m=cfg.feasibility.rho_min_m,
        selected_id=sel_id if sel_id is not None else (snap.best.region_id if snap.best else None),
        v_xy_max=cfg.ibvs.v_xy_max_mps,
        v_z_max=cfg.ibvs.v_z_max_mps,
        t_commit=None,
        title=f"{printable(Path(source).name)}: frame {snap.frame_index} (t = {snap.timestamp:.2f} s)",
    )
    paths.update(write_evolution(panel_dir, collector))
    lines.append(f"panels in {panel_dir}/ ({len(paths)} PNGs: {', '.join(sorted(paths))})")
    lines.append(f"run results in {out}/ (decision.json, frames.jsonl, config.yaml, belief.npz)")
    return lines, paths
