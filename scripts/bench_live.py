#!/usr/bin/env python3
"""Live view benchmark: bandwidth a viewer receives, and what publishing costs the loop.

    .venv/bin/python scripts/bench_live.py [--scene open_clutter] [--seed 3] [--duration 20] [--set KEY=VALUE ...]

Flies the same seeded closed-loop simulated flight (default sim camera, 848x480)
twice: once with the live view off, once with it on (``LiveView`` on a loopback
port with a ``LiveClient`` viewer, in its own process, subscribed to every channel). Prints

1. per channel: messages and bytes the viewer received, and the rate in kbit/s
   per second of flight (data time: in a real flight, wall time); the total in
   Mbit/s against the 2 Mbit/s budget (WebSocket framing included);
2. the loop's per-frame cost in both runs: ``SitePipeline.step`` (its
   ``latency_ms.total``) plus the time spent in the observer hooks, median and
   p95, and the ratio on/off (the budget: within 10 %). The publisher's own
   thread competes for the CPU; that shows up in the step time of the "on" run.
   The landing controller's step is the same code in both runs and is not timed.

3. the same comparison interleaved, immune to a machine load that drifts
   between the two flights: the "off" flight's recording (colour included) is
   replayed through two pipelines frame by frame, one without and one with the
   live view (and its viewer), alternating which goes first; plus the CPU time
   the publisher's thread spent per second of flight (on a 2-core companion it
   shares the second core with the link and the camera driver).

``--set`` overrides config keys (e.g. live.depth_hz=2) for both runs.
"""

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class Timed:
    """An observer that times the wrapped observer's hooks and keeps each frame's step latency."""

    def __init__(self, inner=None):
        self.inner = inner
        self.step_ms: list[float] = []
        self.hook_ms: list[float] = []  # per frame: on_frame + the following on_landing

    def on_skip(self, i, e):
        if self.inner is not None:
            self.inner.on_skip(i, e)

    def on_frame(self, pipeline, frame, result, committed_now=False):
        self.step_ms.append(float(result.latency_ms["total"]))
        t0 = time.perf_counter()
        if self.inner is not None:
            self.inner.on_frame(pipeline, frame, result, committed_now)
        self.hook_ms.append(1000.0 * (time.perf_counter() - t0))

    def on_landing(self, now_s, state, controller, info, color):
        t0 = time.perf_counter()
        if self.inner is not None:
            self.inner.on_landing(now_s, state, controller, info, color)
        if self.hook_ms:
            self.hook_ms[-1] += 1000.0 * (time.perf_counter() - t0)


def _viewer(port: int):
    """The viewer in its own process (its work must not compete with the loop for the GIL)."""
    import json
    import subprocess

    p = subprocess.Popen(
        [sys.executable, "-m", "evland3d.live.client", f"ws://127.0.0.1:{port}"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    first = json.loads(p.stdout.readline())
    time.sleep(0.5)
    print(f"   viewer process subscribed ({first})")
    return p


def _viewer_stats(p) -> dict:
    import json

    out, _ = p.communicate("stop\n", timeout=60)
    return json.loads(out.strip().splitlines()[-1])


def _interleaved(cfg, rec, LiveView) -> dict[str, list[float]]:
    """Per frame of the recording: step of a pipeline without / with the live view (+ its hook)."""
    from evland3d.io.base import Thinned
    from evland3d.io.registry import open_source
    from evland3d.pipeline import SitePipeline

    reader = open_source(str(rec), rate_hz=0, load_color=True)
    frames = [f for f in reader.frames(None, 0.0) if not isinstance(f, (Exception, Thinned))]
    reader.close()
    live = LiveView(cfg, ("127.0.0.1", 0))
    client = _viewer(live.port)
    pipes = {"off": SitePipeline(cfg), "on": SitePipeline(cfg)}
    out: dict[str, list[float]] = {"off": [], "on": []}
    for i, frame in enumerate(frames):
        for mode in ("off", "on") if i % 2 == 0 else ("on", "off"):
            t0 = time.perf_counter()
            result = pipes[mode].step(frame)
            if mode == "on":
                live.on_frame(pipes[mode], frame, result, False)
            out[mode].append(1000.0 * (time.perf_counter() - t0))
    live.close()
    _viewer_stats(client)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="open_clutter")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="flight time limit, simulated seconds")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", default="runs/bench_live")
    args = ap.parse_args()

    from evland3d.config import load_config
    from evland3d.live import CHANNELS, LiveView
    from evland3d.sim import scenes
    from evland3d.sim.runner import simulate_flight

    cfg = load_config(overrides=[f"sim.duration_limit_s={args.duration}"] + args.overrides)
    start = np.array([0.0, 0.0, cfg.sim.search.altitude_m])
    out = Path(args.out)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f} at start; python {platform.python_version()}"
    )
    print(
        f"flight: {args.scene} seed {args.seed}, {args.duration:g} s limit, camera "
        f"{cfg.sim.camera.width}x{cfg.sim.camera.height}, rate {cfg.rate_hz:g} Hz; live: {cfg.live}"
    )

    runs = {}
    for mode in ("off", "on"):
        live = client = None
        if mode == "on":
            live = LiveView(cfg, ("127.0.0.1", 0))
            client = _viewer(live.port)
        timed = Timed(live)
        t0 = time.perf_counter()
        r = simulate_flight(
            scenes.build_scene(args.scene, seed=args.seed),
            cfg,
            start,
            args.seed,
            out / mode,
            collector=timed,
            record_dir=out / "rec" if mode == "off" else None,
        )
        wall = time.perf_counter() - t0
        if live is not None:
            live.close()
            client = _viewer_stats(client)
        runs[mode] = (timed, r, wall, live, client)
        print(
            f"  {mode:3s}: {r.outcome} after {r.duration_s:.1f} s simulated ({r.frames} frames), "
            f"wall {wall:.1f} s, load average {os.getloadavg()[0]:.2f}"
        )

    timed, r, wall, live, client = runs["on"]
    flight_s = r.duration_s
    print(f"\n1. what the viewer received over {flight_s:.1f} s of flight")
    print(f"   {'channel':26s} {'msgs':>6s} {'kB':>9s} {'kbit/s':>8s}")
    total = 0
    for topic in CHANNELS:
        n_msgs, payload = client["topics"].get(topic, [0, 0])
        nbytes = payload + 13 * n_msgs
        total += nbytes
        print(f"   {topic:26s} {n_msgs:6d} {nbytes / 1e3:9.1f} {8 * nbytes / flight_s / 1e3:8.1f}")
    mbps = 8 * client["bytes_received"] / flight_s / 1e6
    print(
        f"   total: {client['bytes_received'] / 1e6:.2f} MB in binary frames = {mbps:.3f} Mbit/s "
        f"(budget 2 Mbit/s: {'within' if mbps < 2.0 else 'OVER'})"
    )
    print(f"   hand-over queue: sent {sum(live.sent.values())}, dropped {sum(live.dropped.values())} {live.dropped}")

    print("\n2. per-frame loop cost: SitePipeline.step + observer hooks, ms")
    meds = {}
    for mode in ("off", "on"):
        t = runs[mode][0]
        n = min(len(t.step_ms), len(t.hook_ms))
        step, hook = np.array(t.step_ms[:n]), np.array(t.hook_ms[:n])
        tot = step + hook
        meds[mode] = float(np.median(tot))
        print(
            f"   {mode:3s}: {n} frames; step median {np.median(step):.2f} (p95 {np.percentile(step, 95):.2f}), "
            f"hooks median {np.median(hook):.3f} (p95 {np.percentile(hook, 95):.3f}, max {hook.max():.2f}), "
            f"total median {np.median(tot):.2f} (p95 {np.percentile(tot, 95):.2f})"
        )
    ratio = meds["on"] / meds["off"]
    print(f"   on/off median ratio {ratio:.3f} (budget 1.10: {'within' if ratio <= 1.10 else 'OVER'})")
    cpu = sum(live.cpu_s.values())
    print(
        f"   publisher thread CPU: {1000 * cpu / flight_s:.1f} ms per second of flight "
        + ", ".join(f"{k} {1000 * v / flight_s:.1f}" for k, v in sorted(live.cpu_s.items(), key=lambda x: -x[1]))
    )
    t_on = runs["on"][0]
    per_frame = 1000 * cpu / max(len(t_on.step_ms), 1)
    work = float(np.median(t_on.hook_ms)) + per_frame
    print(
        f"   the live view's own work per frame: hooks (median) + publisher CPU = {work:.2f} ms, "
        f"{100 * work / float(np.median(runs['off'][0].step_ms)):.1f} % of the median step without it"
    )

    print("\n3. interleaved replay of the recorded flight: step (+ hooks), ms")
    ab = _interleaved(cfg, out / "rec", LiveView)
    for mode in ("off", "on"):
        v = np.array(ab[mode])
        print(f"   {mode:3s}: {len(v)} frames, median {np.median(v):.2f}, p95 {np.percentile(v, 95):.2f}")
    ratio = float(np.median(ab["on"]) / np.median(ab["off"]))
    print(f"   on/off median ratio {ratio:.3f} (budget 1.10: {'within' if ratio <= 1.10 else 'OVER'})")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
