"""``evland3d process``: run the search phase over a whole recording and write the results.

Outputs (docs/design.md "Contract: outputs"): decision.json, frames.jsonl,
config.yaml, belief.npz in the output folder.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from evland3d.config import Config, dump_config
from evland3d.errors import FrameError, OutputError, SourceError
from evland3d.inputs import counted
from evland3d.io.base import Reader, Thinned
from evland3d.io.freshness import FrameFreshness
from evland3d.observers import SkipWarnings, ThinNotes
from evland3d.outputs import JsonLines, RunFolder, keep_marked_failed, write_json_atomic, write_npz_atomic
from evland3d.pipeline import FrameResult, SitePipeline
from evland3d.signals import deferred, raise_if_swallowed
from evland3d.types import Decision

log = logging.getLogger(__name__)

#: candidates written per line of frames.jsonl (ranked; the rest are counted)
MAX_CANDIDATES_LOGGED = 10
#: skipped frames announced on the log (WARNING); every skip is in frames.jsonl


def _progress(total: int, enabled: bool):
    """A tqdm bar on a terminal, nothing otherwise."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, unit="frame", disable=None if enabled else True, leave=False)


def run_process(
    reader: Reader,
    cfg: Config,
    out_dir: str | Path,
    max_frames: int | None = None,
    progress: bool = True,
    collector=None,
) -> Decision:
    """Process ``reader`` frame by frame; returns the decision (also written to ``out_dir``).

    A frame that cannot be read or used, or that is not fresh (``FrameFreshness``: a
    duplicate, out-of-order, bit-identical or all but bit-identical repeat), is counted, recorded in frames.jsonl and
    skipped (announced by ``SkipWarnings``); the run goes on. If no frame at all could be used,
    the first frame error is raised as one SourceError line (the recording is unusable). Frames that come faster than
    ``rate_hz`` are thinned to that rate. ``collector`` (a
    ``diagnostics.collect.RunCollector``, only for reports and ``inspect``) sees
    every frame and its result.
    """
    folder = RunFolder(out_dir)  # locked for this run; an earlier run's results removed
    out = folder.path
    try:
        dump_config(cfg, out / "config.yaml")
        lines = JsonLines(out / "frames.jsonl")
    except OutputError:
        folder.close()
        raise
    loop = _FrameLoop(SitePipeline(cfg), lines, collector, str(reader.path))
    n_total = reader.n_frames
    if n_total is not None and max_frames is not None:
        n_total = min(n_total, max_frames)
    min_period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0
    bar = _progress(n_total, progress)

    interrupted = False
    failed: OutputError | None = None
    try:
        with lines:
            for i, frame in enumerate(reader.frames(max_frames, min_period)):
                if bar is not None:
                    bar.update(1)
                loop.take(i, frame)
                if loop.repeats_in_a_row >= FROZEN_RUN_FRAMES:
                    log.warning(
                        "%s: %s in a row (from frame %d) repeat earlier ones (their images or timestamps): the "
                        "recording is frozen; the rest of it is not read",
                        reader.path,
                        counted(loop.repeats_in_a_row, "frame"),
                        loop.repeats_since,
                    )
                    loop.decision.extra["frozen_from_frame"] = loop.repeats_since
                    loop.decision.extra["frozen_read_to_frame"] = i
                    break
    except KeyboardInterrupt:
        interrupted = True
        log.info("interrupted after %s: writing what was computed", counted(loop.decision.frames_processed, "frame"))
    except OutputError as exc:  # frames.jsonl on a full disk: the run stops there, what was computed is kept
        if loop.decision.frames_processed == 0:
            folder.close()
            raise
        failed = exc
        # a stop signal whose unwinding closed a frames.jsonl gone meanwhile (h23 F8): the run was stopped too
        interrupted = isinstance(exc.__context__, KeyboardInterrupt)
    except BaseException:
        folder.close()
        raise
    finally:
        if bar is not None:
            bar.close()
        reader.close()

    with folder:
        if loop.decision.frames_processed == 0 and not interrupted:
            if loop.first_error is None:
                raise SourceError(f"{reader.path}: no frames to process")
            more = loop.decision.frames_skipped - 1
            raise SourceError(loop.first_error + (f" (and {counted(more, 'more unusable frame')})" if more else ""))
        loop.skips.frame_used()  # interrupted before a frame was used: the skips so far are announced
        try:
            _write_results(loop, cfg, out, interrupted, failed)
        except KeyboardInterrupt:  # a stop signal while they were written: written again, saying so
            log.info("interrupted while writing the results: writing them again, marked interrupted")
            _write_results(loop, cfg, out, True, failed)  # later signals are only noted (signals.py)
    return loop.decision


class ResultsIncomplete(OutputError):
    """A result file could not be written (a full disk) once frames were processed: the run stopped
    there. ``decision`` is what was decided, also in decision.json with ``"failed"`` naming the file
    (``mark_failed``) when that small file could still be written; the message says which."""

    def __init__(self, message: str, decision: Decision):
        super().__init__(message)
        self.decision = decision


def mark_failed(decision: Decision, out: Path, exc: OutputError) -> ResultsIncomplete:
    """The run's result file ``exc`` names could not be written: decision.json rewritten with
    ``"failed": "<exc's line>"`` (nothing claims a complete run), and the error to raise, saying
    whether the decision was kept. The one definition for ``process`` (belief.npz, frames.jsonl,
    ``--report``) and ``inspect`` (its panels)."""
    decision.extra["failed"] = str(exc)
    line = keep_marked_failed(exc, Path(out) / "decision.json", decision.to_json(), "the decision")
    return ResultsIncomplete(line, decision)


#: frames in a row that repeat an earlier fresh frame (its image or its timestamp) after which the rest of a
#: recording is not read:
#: a recording whose every depth.txt line names one image took 101 s for 20,000 lines (each decoded to be
#: found a repeat; up to 1,000,000 lines are read), for nothing (h13 F3). 100 s at 10 Hz, ~5 s to read.
FROZEN_RUN_FRAMES = 1000


class _FrameLoop:
    """One run's frames through the pipeline: each frame's line in frames.jsonl, the decision
    (committed at the first commit) and the run's tallies."""

    def __init__(self, pipeline: SitePipeline, lines: JsonLines, collector, source: str = "") -> None:
        self.pipeline = pipeline
        self.source = source
        self.lines = lines
        self.collector = collector
        self.freshness = FrameFreshness()  # a repeated or reordered frame is no new evidence
        self.decision = Decision(status="no_site")
        self.first_error: str | None = None
        self.thin_notes = ThinNotes(log, source, pipeline.cfg.rate_hz)
        self.last_labels: np.ndarray | None = None
        self.skips = SkipWarnings(log, "frames.jsonl")
        self.repeats_in_a_row = 0  # frames that repeated an earlier fresh one's image, since the last fresh one
        self.repeats_since = 0  # the reader's index of the first of them

    def take(self, i: int, frame) -> None:
        """Frame ``i`` of the reader: a Frame, a FrameError (skipped) or a Thinned marker."""
        raise_if_swallowed()  # a stop signal a library caught (an optional import): the run stops here all the same
        decision, lines = self.decision, self.lines
        try:
            if isinstance(frame, FrameError):
                raise frame
            if isinstance(frame, Thinned):
                self.thin_notes.thinned(i, frame.timestamp)  # a default that changes the answer: said once
                if self.collector is not None:
                    self.collector.on_thinned(i)
                lines.write(
                    {
                        "frame_index": i,
                        "timestamp": frame.timestamp,
                        "skipped": False,
                        "thinned": True,
                        "latency_ms": {"total": None},
                    }
                )
                return
            stale = self.freshness.check(frame)
            if not self.freshness.repeated:
                self.repeats_in_a_row = 0
            elif self.repeats_in_a_row == 0:  # the first of a run: where it began (frames thinned between count not)
                self.repeats_in_a_row, self.repeats_since = 1, i
            else:
                self.repeats_in_a_row += 1
            if stale:
                raise FrameError(f"{frame.source}: {stale}")
            result = self.pipeline.step(frame)
        except FrameError as exc:
            self._skip(i, exc)
            return
        # the frame's tallies, its commit and its line: whole or not at all (a SIGTERM between the count and the
        # line left decision.json counting a frame frames.jsonl did not have)
        with deferred():
            self.last_labels = result.labels
            decision.frames_processed += 1
            self.skips.frame_used()
            if self.collector is not None:
                self.collector.on_frame(self.pipeline, frame, result, result.commit and decision.status != "selected")
            if result.commit and decision.status != "selected":
                _commit(decision, result, self.pipeline.site_pixel(result.best, frame, result.T_world_cam))
            elif result.crosscheck is not None and not result.crosscheck.ok and decision.status != "selected":
                _refused(decision, result)
            lines.write(_frame_line(result, decision))

    def _skip(self, i: int, exc: FrameError) -> None:
        with deferred():  # the count and the line, whole (see take)
            self._skip_now(i, exc)

    def _skip_now(self, i: int, exc: FrameError) -> None:
        self.decision.frames_skipped += 1
        self.first_error = self.first_error or str(exc)
        self.skips.skipped(i, str(exc))
        if self.collector is not None:
            self.collector.on_skip(i, str(exc))
        self.lines.write(
            {
                "frame_index": i,
                "timestamp": None,
                "skipped": True,
                "error": str(exc),
                "latency_ms": {"total": None},
            }
        )


def _write_results(
    loop: _FrameLoop, cfg: Config, out: Path, interrupted: bool, failed: OutputError | None = None
) -> None:
    """belief.npz, then decision.json (the file that says how the run ended) last, and always: a file
    that could not be written (``failed``: frames.jsonl during the run; belief.npz here) is named in
    it (``mark_failed``) and raised as ``ResultsIncomplete``. A full disk never loses the decision to
    a larger file written before it (its temporary file is removed: the small decision.json fits)."""
    decision = loop.decision
    loop.pipeline.warn_refusals()  # no site after refusals: said once on stderr (decision.json lists them)
    decision.extra["frames_thinned"] = loop.thin_notes.count
    if cfg.crosscheck.enable:
        decision.extra.setdefault("crosscheck_refusals", 0)
    decision.extra["interrupted"] = interrupted
    if loop.pipeline.grid.origin_xy is not None:
        try:
            _write_grid(loop.pipeline, loop.last_labels, out / "belief.npz")
        except OutputError as exc:
            failed = failed or exc
    if failed is not None:
        raise mark_failed(decision, out, failed)
    write_decision(decision, out)


def write_decision(decision: Decision, out: Path) -> None:
    """``out``/decision.json, atomically (also rewritten when a stop signal cuts the ``--report`` short:
    ``"interrupted": true``)."""
    write_json_atomic(Path(out) / "decision.json", decision.to_json())


def _commit(decision: Decision, result: FrameResult, center_pixel) -> None:
    decision.status = "selected"
    decision.frame_index = result.frame_index
    decision.timestamp = result.timestamp
    decision.site = result.best
    decision.center_pixel = center_pixel
    if result.crosscheck is not None:
        decision.extra["crosscheck"] = result.crosscheck.to_json()
    c = result.best.center_world
    log.info(
        "frame %d: committed site at (%.2f, %.2f, %.2f) m, radius %.2f m, belief %.3f",
        result.frame_index,
        c[0],
        c[1],
        c[2],
        result.best.radius_m,
        result.best.belief,
    )


#: cross-check refusals listed in decision.json (all are counted)
MAX_REFUSALS_LISTED = 20


def _refused(decision: Decision, result: FrameResult) -> None:
    """A commit the cross-check refused before the decision: counted and listed in decision.json."""
    n = decision.extra.get("crosscheck_refusals", 0) + 1
    decision.extra["crosscheck_refusals"] = n
    if n <= MAX_REFUSALS_LISTED:
        decision.extra.setdefault("crosscheck_refused", []).append(result.crosscheck.to_json())


def _frame_line(r: FrameResult, d: Decision) -> dict:
    line = {
        "frame_index": r.frame_index,
        "timestamp": r.timestamp,
        "skipped": False,
        "gravity_source": r.gravity_source,
        "n_points": r.n_points,
        "n_candidates": len(r.candidates),
        "candidates": [c.to_json() for c in r.candidates[:MAX_CANDIDATES_LOGGED]],
        "best": r.best.to_json() if r.best is not None else None,
        "region_events": r.region_events.to_json() if r.region_events is not None else None,
        "commit": bool(r.commit),
        "committed": d.status == "selected",
        "latency_ms": r.latency_ms,
    }
    if r.crosscheck is not None:
        line["crosscheck"] = r.crosscheck.to_json()
    return line


def _write_grid(pipeline: SitePipeline, labels: np.ndarray | None, path: Path) -> None:
    """The final grid layers, the last frame's region labels, origin and resolution."""
    g = pipeline.grid
    write_npz_atomic(
        path,
        origin_xy=g.origin_xy,
        resolution_m=np.float64(g.resolution_m),
        regions=labels if labels is not None else np.zeros(g.shape, np.int32),
        **g.layers,
    )
