#!/usr/bin/env python3
"""Long-flight soak: the onboard loop on a simulated 30-minute flight at 10 Hz, memory and latency.

A small simulated depth + colour camera (default 160x120) flies a 12 m square loop at 4 m over the
``open_clutter`` scene (its ground truth pose given, as a recording would), and every frame goes through
``run_onboard`` (search pipeline, tracker, IBVS, supervisor, crash-safe log) with an offline dry-run
link. The vehicle does not follow the commands, so the site leaves the view again and again: commit,
ALIGN, track lost, HOLD, ABORT, SEARCH, commit ... over the whole flight. Printed: RSS every
``--report-every`` frames and, per block of ``--block-min`` simulated minutes, the median and p95 of
the per-frame loop latency (the loop's own work on one frame, rendering excluded) and the RSS at
the block's end; at the end the RSS slope over the second half of the flight.

    nice python scripts/soak.py                        # 18,000 frames (30 min at 10 Hz)
    python scripts/soak.py --frames 2000 --block-min 1
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evland3d.config import load_config  # noqa: E402
from evland3d.execution.mavlink_link import MavlinkLink  # noqa: E402
from evland3d.io.base import Reader  # noqa: E402
from evland3d.onboard import run_onboard  # noqa: E402
from evland3d.sim.depth_camera import DepthCamera, look_down_pose  # noqa: E402
from evland3d.sim.scenes import build_scene  # noqa: E402
from evland3d.types import CameraIntrinsics, Frame  # noqa: E402


class SoakReader(Reader):
    """Frames rendered on demand along a square loop; records the loop's time spent on each frame."""

    def __init__(
        self,
        n_frames: int,
        width: int = 160,
        height: int = 120,
        rate_hz: float = 10.0,
        seed: int = 0,
        side_m: float = 12.0,
        speed_mps: float = 0.5,
        altitude_m: float = 4.0,
    ):
        self.path = "soak"
        self.n, self.rate_hz = int(n_frames), float(rate_hz)
        f = width / 2.0
        self.K = CameraIntrinsics(width, height, f, f, width / 2.0, height / 2.0)
        self.camera = DepthCamera(self.K)
        self.scene = build_scene("open_clutter", seed=seed, extent_m=side_m + 8.0)
        self.side, self.speed, self.alt = side_m, speed_mps, altitude_m
        self.rng = np.random.default_rng(seed)
        self.latency_s = np.full(self.n, np.nan)  # the loop's work on frame i (from yield to next request)
        self.rss_mib: list[tuple[int, float]] = []
        self.report_every = 1000
        self.on_report = None
        self._proc = psutil.Process()

    def __len__(self):
        return self.n

    def timestamp(self, index: int) -> float:
        return index / self.rate_hz

    def _xy(self, t: float) -> tuple[float, float]:
        """Position on the square loop (side ``side_m``, centred on the origin) at time t."""
        s = (t * self.speed) % (4 * self.side)
        h = self.side / 2
        leg, d = divmod(s, self.side)
        return [(-h + d, -h), (h, -h + d), (h - d, h), (-h, h - d)][int(leg)]

    def read(self, index: int) -> Frame:
        t = self.timestamp(index)
        x, y = self._xy(t)
        pose = look_down_pose(x, y, self.alt, yaw_rad=0.0)
        r = self.camera.render(self.scene, pose, self.rng)
        return Frame(
            index=index,
            timestamp=t,
            source=f"soak:{index}",
            depth_m=r.depth_m,
            color=r.color,
            intrinsics=self.K,
            T_world_cam=pose,
        )

    def frames(self, max_frames=None, min_period_s=0.0):
        for item in super().frames(max_frames, min_period_s):
            i = getattr(item, "index", None)
            t = time.perf_counter()
            yield item
            if i is not None:
                self.latency_s[i] = time.perf_counter() - t
                if i % self.report_every == 0 or i == self.n - 1:
                    rss = self._proc.memory_info().rss / 2**20
                    self.rss_mib.append((i, rss))
                    if self.on_report:
                        self.on_report(i, rss)


def rss_slope_mib_per_kframe(rss: list[tuple[int, float]], from_frame: int) -> float:
    """Least-squares slope of RSS (MiB) against frame index, per 1000 frames, from ``from_frame`` on."""
    pts = np.array([(i, m) for i, m in rss if i >= from_frame], float)
    if len(pts) < 2:
        return math.nan
    return float(np.polyfit(pts[:, 0], pts[:, 1], 1)[0] * 1000)


def run_soak(
    n_frames: int,
    width: int = 160,
    height: int = 120,
    rate_hz: float = 10.0,
    seed: int = 0,
    log_dir: str | None = None,
    report_every: int = 1000,
    on_report=None,
    sent_maxlen: int = 10000,
    altitude_m: float = 4.0,
) -> dict:
    # scripted frames cannot follow a search the companion would fly: the pilot's pattern (hover)
    # crosscheck off: its 4 cm cells need denser points than these 96x72 soak frames give (coverage ~0.6)
    cfg = load_config(
        overrides=["cloud.pixel_stride=1", f"rate_hz={rate_hz}", "search.pattern=hover", "crosscheck.enable=false"]
    )
    reader = SoakReader(n_frames, width, height, rate_hz, seed, altitude_m=altitude_m)
    reader.report_every, reader.on_report = report_every, on_report
    link = MavlinkLink(
        None,
        dry_run=True,
        v_xy_max_mps=cfg.ibvs.v_xy_max_mps,
        v_z_max_mps=cfg.ibvs.v_z_max_mps,
        sent_maxlen=sent_maxlen,
    )
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(log_dir or tmp) / "soak.jsonl"
        t0 = time.monotonic()
        summary = run_onboard(cfg, reader, link, log_path)
        wall = time.monotonic() - t0
        log_lines = sum(1 for _ in open(log_path))
    return {
        "summary": summary,
        "latency_s": reader.latency_s,
        "rss_mib": reader.rss_mib,
        "wall_s": wall,
        "log_lines": log_lines,
        "rate_hz": rate_hz,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=18000, help="frames (default 18000 = 30 min at 10 Hz)")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--block-min", type=float, default=5.0, help="latency block length, simulated minutes")
    ap.add_argument("--report-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    t_start = time.monotonic()

    def report(i, rss):
        print(
            f"frame {i:6d}  sim {i / args.rate_hz / 60:5.1f} min  wall {time.monotonic() - t_start:7.1f} s  "
            f"RSS {rss:7.1f} MiB",
            flush=True,
        )

    print(
        f"soak: {args.frames} frames at {args.rate_hz:g} Hz ({args.frames / args.rate_hz / 60:.1f} simulated min), "
        f"camera {args.width}x{args.height}",
        flush=True,
    )
    res = run_soak(
        args.frames, args.width, args.height, args.rate_hz, args.seed, report_every=args.report_every, on_report=report
    )
    lat = res["latency_s"] * 1000
    block = max(int(round(args.block_min * 60 * args.rate_hz)), 1)
    print(
        f"\n{'block (sim min)':>16} {'frames':>7} {'median ms':>10} {'p95 ms':>8} {'RSS MiB':>8} "
        "(last report in the block)"
    )
    rss = dict(res["rss_mib"])
    for b0 in range(0, args.frames, block):
        seg = lat[b0 : b0 + block]
        seg = seg[np.isfinite(seg)]
        end = max((i for i in rss if i < b0 + block), default=None)
        print(
            f"{b0 / args.rate_hz / 60:7.1f}-{min(b0 + block, args.frames) / args.rate_hz / 60:<8.1f} {len(seg):7d} "
            f"{np.median(seg):10.1f} {np.percentile(seg, 95):8.1f} {rss.get(end, float('nan')):8.1f}"
        )
    s = res["summary"]
    slope = rss_slope_mib_per_kframe(res["rss_mib"], args.frames // 2)
    print(
        f"\nRSS slope over the second half: {slope:+.3f} MiB per 1000 frames; "
        f"RSS first report {res['rss_mib'][0][1]:.1f} MiB, last {res['rss_mib'][-1][1]:.1f} MiB"
    )
    print(
        f"loop: {s['frames']} frames, {s['skipped']} skipped, {s['sent']} setpoints (dry run), "
        f"{len(s['transitions'])} transitions, final state {s['state']}; {res['log_lines']} log lines; "
        f"wall {res['wall_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
