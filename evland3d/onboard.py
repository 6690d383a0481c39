"""``evland3d onboard``: the loop a companion computer runs beside the flight controller.

source -> :class:`~evland3d.execution.companion.CompanionStep` (SitePipeline,
LandingController, the link) once per frame. Every decision, state and
command goes to a crash-safe log: JSON lines, each flushed as it is written,
so a kill -9 loses nothing written before it. Who flies the search is
``search.pattern`` (``spiral``: the companion, in GUIDED only; ``hover``: the
pilot or the mission); from the commit on, the companion commands the vehicle
in GUIDED only, and any doubt (stale frames, lost track, link loss, leaving
GUIDED) holds or hands back. A live source is waited for at most 0.1 s at a
time (``execution.frame_wait``): between its frames the companion ticks
(``CompanionStep.idle``: the link polled, stale frames held), so a stalled
camera never silences the link; nor does a slow frame (on wall time the
pipeline runs on a worker thread while the link is ticked). However the run ends before a touchdown (the
source running out, ``max_frames`` read, source failure, the log not
writable, Ctrl-C or SIGTERM, a bug), the companion's last act is a hold while
it was commanding (``CompanionStep.failsafe``), then a summary record where
the log can still be written.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from evland3d.config import Config
from evland3d.errors import EvlandError, OutputError, SourceError
from evland3d.execution.companion import CompanionStep, JsonLinesLog, pose_from_link  # noqa: F401 (re-export)
from evland3d.execution.frame_wait import IDLE, frames_with_idle
from evland3d.execution.mavlink_link.connection import LinkError
from evland3d.geometry.frames import DEFAULT_MOUNT
from evland3d.inputs import counted
from evland3d.io.base import Reader
from evland3d.jit import warm_up
from evland3d.signals import (  # noqa: F401 (Terminated: re-export)
    EXIT_INTERRUPTED,
    Terminated,
    sigterm_as_interrupt,
    stop_name,
    stop_reason,
)

log = logging.getLogger(__name__)


def run_onboard(
    cfg: Config,
    reader: Reader,
    link,
    log_path: str | Path,
    max_frames: int | None = None,
    T_body_cam: np.ndarray = DEFAULT_MOUNT,
    clock=None,
    collector=None,
) -> dict:
    """Run until the source ends, touchdown, Ctrl-C, SIGTERM or SIGHUP. Returns a summary (also the log's last line).

    Every end but a confirmed touchdown (an offline dry run's too) goes through ``CompanionStep.failsafe``:
    a hold while the companion was commanding, and a record (``source_ended``, ``max_frames``,
    ``interrupted``, ``source_failed``, ``link_failed``, ``companion_failed``) saying why.

    A dry run without a flight controller (``link.connected`` false) assumes a healthy
    link in GUIDED, so the whole decision chain runs and every command it would send is
    logged; with a flight controller, a dry run uses the real link state. The summary has
    ``interrupted: true`` after Ctrl-C / SIGTERM. A failing source or log (EvlandError) and
    any other exception are re-raised after the failsafe; a failing source or link (not the log) first
    writes the summary record too, and the exception carries it as ``onboard_summary`` (the CLI prints
    the summary line before the error line).

    A log that takes no line (/dev/full, a full disk: ``LineFile.check_writable``) is refused at the start, an
    OutputError before any frame is waited for (a live source may send none for minutes).

    ``clock`` (seconds, monotonic): the loop's time base; default the source's own clock when it
    has one (``reader.clock``: a simulator's time, so a lockstep run is the same at any speed),
    else ``time.monotonic``.
    """
    if not reader.camera_images:  # it would search and commit, then never command: refused before the log
        raise SourceError(
            f"{reader.path}: point clouds have no camera image: onboard tracks the site in depth images with a "
            "camera model (a TUM recording, a bag, a RealSense, sitl://); clouds are for process and inspect"
        )
    if clock is None:
        clock = getattr(reader, "clock", None) or time.monotonic
    record_log = JsonLinesLog(log_path)
    try:  # a log that takes no line (/dev/full, a full disk): said at the start, not at the first frame's record
        record_log.check_writable()  # (a live source may send none for minutes: nothing was said meanwhile)
    except OutputError:
        record_log.close()
        reader.close()
        raise
    # on wall time the vehicle flies on while a frame is fused: the link is kept polled meanwhile
    companion = CompanionStep(
        cfg,
        link,
        record_log,
        T_body_cam,
        clock=clock,
        collector=collector,
        poll_while_computing=clock is time.monotonic,
        source=str(reader.path),
    )
    interrupted = False
    items = None
    with sigterm_as_interrupt():
        try:
            # every compiled stage loaded before anything is commanded (a cold cache: seconds), a stop
            # signal meanwhile raised when it is done: the interrupted path below, never a lost signal
            warm_up()
            items = frames_with_idle(reader, max_frames, companion.min_period_s)
            n_items = 0
            for item in items:
                if item is IDLE:  # a live source late or stalled: poll the link, hold on stale frames
                    companion.idle()
                else:
                    n_items += 1
                    companion.step(item)
                if companion.finished:
                    break
            _end_of_frames(companion, max_frames, n_items)
        except KeyboardInterrupt as exc:
            interrupted = True
            what = stop_name(exc)
            log.warning("interrupted (%s): holding and stopping", what)
            companion.failsafe(stop_reason(exc), event="interrupted")
        except EvlandError as exc:  # e.g. the live stream went stale (no frame for timeout_s)
            try:
                # (a failed log write took it already)
                companion.failsafe(str(exc), event="link_failed" if isinstance(exc, LinkError) else "source_failed")
                exc.onboard_summary = _final_summary(companion, record_log, write=not isinstance(exc, OutputError))
            finally:
                _close_log(record_log)
            raise
        except Exception as exc:  # a bug in a stage: hold first, then let it surface
            try:
                companion.failsafe(f"{type(exc).__name__}: {exc}", event="companion_failed")
            finally:
                _close_log(record_log)
            raise
        finally:
            if items is not None:
                items.close()  # no more reads are asked for (a live source's reader thread ends)
            companion.close()
            reader.close()
        summary = companion.summary()
        if interrupted:
            summary["interrupted"] = True
        try:
            try:
                record_log.write(summary)
            finally:
                record_log.close()
            if record_log.gone is not None:  # removed or moved meanwhile: "log: PATH" would not be true
                summary["log_gone"] = True
                raise record_log.gone
        except OutputError as exc:  # the log on a full disk, or gone: the summary line still printed, then this
            exc.onboard_summary = summary
            raise
    if not interrupted and summary["frames"] == 0 and companion.first_skip_error is not None:
        # every frame unusable: one error line, as `process` says it (the log holds every skip)
        more = summary["skipped"] - 1
        raise SourceError(
            companion.first_skip_error + (f" (and {counted(more, 'more unusable frame')})" if more else "")
        )
    return summary


def _close_log(record_log: JsonLinesLog) -> None:
    """Close the log on a failed run's way out: a log that went meanwhile (``gone``) is said (WARNING) beside the
    run's own error line, which stays the last."""
    record_log.close()
    if record_log.gone is not None:
        log.warning("%s", record_log.gone)


def _final_summary(companion: CompanionStep, record_log: JsonLinesLog, write: bool) -> dict:
    """The summary of a run a failing source, link or log ended; written to the log unless the log is what
    failed (``write`` false: nothing more is tried). The caller prints its line before the error's."""
    summary = companion.summary()
    if write:
        try:
            record_log.write(summary)
        except OutputError:
            log.warning("the onboard log cannot be written: its summary record is missing")
    return summary


def _end_of_frames(companion: CompanionStep, max_frames: int | None, n_items: int) -> None:
    """The frame loop ended by itself (``max_frames`` read, the source ran out): while the companion may
    be commanding, the same failsafe as any other end (a hold that outlives it, then a record saying
    why): without it ArduPilot flies the last setpoint on until GUID_TIMEOUT and PX4, whose stream just
    stops, takes its offboard-loss failsafe. Nothing after a confirmed touchdown (the run's own end);
    ``failsafe`` itself sends nothing in TOUCHDOWN, before anything was commanded, or in a mode the pilot
    chose. An offline dry run takes the same end (its link logs the hold it would send, ``hold_sent``
    true): a rehearsal that ends otherwise than the flight says nothing about the flight's end."""
    if companion.finished:
        return
    if max_frames is not None and n_items >= max_frames:
        why, event = f"{counted(max_frames, 'frame')} read (max_frames): stopped", "max_frames"
    else:
        why, event = "the source ended", "source_ended"
    if companion.failsafe(why, event=event):
        log.warning("%s while commanding: holding and stopping", why)


def exit_status(summary: dict) -> int:
    """The exit status of an onboard run (``onboard``, ``ros2``) that ended with ``summary``: 130
    (``EXIT_INTERRUPTED``) when a stop signal ended it (``interrupted``), else 0."""
    return EXIT_INTERRUPTED if summary.get("interrupted") else 0


def summary_line(command: str, summary: dict, dry_run: bool, log_path) -> str:
    """The one line ``onboard`` and ``ros2`` end with: frames used, skipped and thinned to rate_hz, the final
    state, the setpoints sent and refused, the log."""
    skipped = f", {counted(summary['skipped'], 'bad frame')} skipped" if summary.get("skipped") else ""
    if summary.get("thinned"):
        skipped += f", {counted(summary['thinned'], 'frame')} thinned to rate_hz"
    landed = " (landed)" if summary.get("landed") else ""
    return (
        f"{command}: {counted(summary['frames'], 'frame')}{skipped}, final state {summary['state']}{landed}, "
        f"{counted(summary['sent'], 'setpoint')} sent, {summary['refused']} refused{' (dry run)' if dry_run else ''}; "
        + ("log: not where it was written (below)" if summary.get("log_gone") else f"log: {log_path}")
    )
