"""``evland3d onboard``: the loop a companion computer runs beside the flight controller.

source -> SitePipeline (search) -> LandingController (track, IBVS, supervisor)
-> MavlinkLink. Every decision, state and command goes to a crash-safe log:
JSON lines, each flushed as it is written, so a kill -9 loses nothing written
before it. In SEARCH the companion sends nothing (the autopilot's mission or
the pilot flies the search); from the commit on, it commands the vehicle in
GUIDED only, and any doubt (stale frames, lost track, link loss, leaving
GUIDED) holds or hands back.
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from evland3d.config import Config
from evland3d.errors import EvlandError, FrameError, OutputError
from evland3d.execution.controller import LandingController
from evland3d.geometry.frames import DEFAULT_MOUNT, rotation_world_body, world_yaw_from_mavlink
from evland3d.io.base import Reader, Thinned
from evland3d.pipeline import SitePipeline

log = logging.getLogger(__name__)


class JsonLinesLog:
    """Append-only JSON-lines log, flushed line by line (crash-safe)."""

    def __init__(self, path: str | Path):
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._f = open(path, "a", buffering=1)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write the onboard log ({exc.strerror})") from None

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record, default=_jsonable) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [round(float(x), 5) for x in v.ravel()]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


def pose_from_link(link, t_s: float, T_body_cam: np.ndarray) -> np.ndarray | None:
    """T_world_cam from the autopilot's ATTITUDE (matched by time) and LOCAL_POSITION_NED, else None."""
    att = link.attitude_at(t_s)
    pos = link.local_position
    if att is None or pos is None:
        return None
    T_world_body = np.eye(4)
    T_world_body[:3, :3] = rotation_world_body(att.roll_rad, att.pitch_rad, world_yaw_from_mavlink(att.yaw_rad))
    T_world_body[:3, 3] = pos.position_world
    return T_world_body @ T_body_cam


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-for-bit equal arrays (NaN equals NaN). Against a kept copy of the last frame (a source
    may reuse its buffer) this costs ~0.2 ms at 848x480, where hashing each frame cost 2.5 ms."""
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(
        np.ascontiguousarray(a).view(np.uint8), np.ascontiguousarray(b).view(np.uint8))


def run_onboard(cfg: Config, reader: Reader, link, log_path: str | Path, max_frames: int | None = None,
                T_body_cam: np.ndarray = DEFAULT_MOUNT, clock=time.monotonic) -> dict:
    """Run until the source ends, touchdown, or Ctrl-C. Returns a summary (also the log's last line).

    A dry run without a flight controller (``link.connected`` false) assumes a healthy
    link in GUIDED, so the whole decision chain runs and every command it would send is
    logged; with a flight controller, a dry run uses the real link state.
    """
    offline = getattr(link, "dry_run", False) and not link.connected
    record_log = JsonLinesLog(log_path)
    pipeline = SitePipeline(cfg)
    controller = None
    t0 = clock()
    counts = {"frames": 0, "skipped": 0, "sent": 0, "refused": 0}
    state = "SEARCH"
    offline_mode = "GUIDED"     # a dry run without a flight controller: the modes it asked for
    min_period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0
    last_frame_time = -math.inf      # newest frame timestamp accepted
    last_depth = None                # copy of the last accepted depth image: a frozen stream repeats it
    last_fresh = 0.0                 # loop time of the last accepted frame

    def skip(now: float, error: str) -> None:
        """Skip and log an unusable frame; hold once no fresh frame came for stale_frame_s while commanding."""
        counts["skipped"] += 1
        record_log.write({"t": now, "event": "frame_skipped", "error": error})
        if controller is not None and state not in ("SEARCH", "TOUCHDOWN") \
                and now - last_fresh > controller.supervisor.limits.stale_frame_s:
            if controller.precision_landing and link.mode == "LAND":
                link.request_mode("GUIDED", now)    # LAND would go on towards a target nobody sees
            ok = link.hold(now)
            record_log.write({"t": now, "event": "hold", "state": state, "sent": bool(ok),
                              "reason": f"no fresh frame for {now - last_fresh:.2f} s"})

    try:
        for item in reader.frames(max_frames, min_period):
            now = clock() - t0
            link.poll(now)
            if isinstance(item, Thinned):
                continue
            if isinstance(item, FrameError):
                skip(now, str(item))
                continue
            frame = item
            # a duplicated, reordered or frozen frame carries no new evidence: fusing it again would
            # count the same observation twice (and servo on an old image)
            if not (math.isfinite(frame.timestamp) and frame.timestamp > last_frame_time):
                skip(now, f"frame {frame.index}: timestamp {frame.timestamp} is not later than the last "
                          f"frame's {last_frame_time} (duplicate or out of order)")
                continue
            if frame.depth_m is not None and last_depth is not None and _same_bits(frame.depth_m, last_depth):
                skip(now, f"frame {frame.index}: depth image identical to the last one (frozen stream)")
                continue
            last_frame_time = frame.timestamp
            last_depth = None if frame.depth_m is None else frame.depth_m.copy()
            # frame age: from when the frame reached the host (a source that queues frames stamps that
            # on this loop's clock as host_time_s), else from now
            host_time = getattr(frame, "host_time_s", None)
            received = host_time - t0 if host_time is not None and math.isfinite(host_time) else clock() - t0
            if frame.T_world_cam is None and frame.depth_m is not None:
                frame.T_world_cam = pose_from_link(link, now, T_body_cam)
            try:
                result = pipeline.step(frame)
            except FrameError as exc:
                skip(now, str(exc))
                continue
            last_fresh = now
            counts["frames"] += 1
            if controller is None and frame.intrinsics is not None:
                controller = LandingController(cfg, frame.intrinsics, T_body_cam)
            link_ok = True if offline else link.link_ok(now)
            in_guided = offline_mode == "GUIDED" if offline else link.in_guided
            in_land = offline_mode == "LAND" if offline else link.mode == "LAND"
            rec = {"t": now, "frame_index": frame.index, "frame_time": frame.timestamp,
                   "link_ok": link_ok, "mode": link.mode, "best": None, "commit": result.commit}
            if result.best is not None:
                rec["best"] = result.best.to_json()
            if controller is None:
                record_log.write(rec)
                continue
            if controller.site is None and controller.supervisor.state == "SEARCH" and result.commit:
                controller.commit(result.best, pipeline.region_cells(result.labels, result.best.region_id))
                rec["event"] = "site_committed"
            belief = None if controller.site is None else pipeline.site_belief(
                controller.site.center_world, cfg.feasibility.rho_min_m)
            # frame age: time since this frame reached us; a stream that stops is caught by the
            # reader's timeout (realsense.timeout_s), which ends the loop with a hold
            directive, info = controller.step(now, (clock() - t0) - received, frame.color, frame.depth_m,
                                              result.T_world_cam, link_ok, in_guided, belief,
                                              in_land=in_land)
            state = directive.state
            rec.update(state=state, reason=directive.reason, site_belief=belief, n_tracked=info.n_tracked,
                       image_error=info.image_error, centroid_px=info.centroid_px)
            if directive.request_mode is not None:
                rec["request_mode"] = directive.request_mode
                link.request_mode(directive.request_mode, now)
                offline_mode = directive.request_mode
            if directive.velocity is not None and state != "SEARCH":
                ok = link.send_velocity_body(directive.velocity, 0.0, now)
                counts["sent" if ok else "refused"] += 1
                rec["command_body_frd"] = directive.velocity
                rec["sent"] = bool(ok)
            if directive.landing_target:
                ok = link.send_landing_target(*info.landing_target, now)
                counts["sent" if ok else "refused"] += 1
                rec["landing_target"] = info.landing_target
                rec["sent"] = bool(ok)
            record_log.write(rec)
            if state == "TOUCHDOWN" and not offline and not link.armed and link_ok:
                record_log.write({"t": now, "event": "landed_and_disarmed"})
                break
    except KeyboardInterrupt:
        log.warning("interrupted: holding and stopping")
        if state not in ("SEARCH", "TOUCHDOWN"):
            link.hold()
        record_log.write({"t": clock() - t0, "event": "interrupted"})
    except EvlandError as exc:          # e.g. the live stream went stale (no frame for timeout_s)
        if state not in ("SEARCH", "TOUCHDOWN"):
            link.hold()
        record_log.write({"t": clock() - t0, "event": "source_failed", "error": str(exc), "state": state})
        record_log.close()
        raise
    finally:
        reader.close()
    summary = {"event": "summary", "state": state, **counts,
               "transitions": [] if controller is None else
               [[round(t.time_s, 3), t.from_state, t.to_state, t.reason] for t in controller.supervisor.transitions]}
    record_log.write(summary)
    record_log.close()
    return summary
