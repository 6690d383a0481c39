#!/usr/bin/env python3
"""Interactive inspector: the gravity-aligned cloud coloured by belief, with the selected disk.

    python scripts/inspect_cloud.py SOURCE [--max-frames N] [--out DIR] [--set KEY=VALUE]...

Runs the search pipeline over the recording (TUM folder, .bag, PLY/PCD) and
shows, per frame, the frame's world-frame cloud coloured by the belief of the
grid cell each point falls in (red 0 -> yellow 0.5 -> green 1) and the
selected site (the committed one, else the frame's best candidate) as a blue
circle of its inscribed radius, in Open3D's viewer. Keys: n / p next /
previous frame, q or Esc quit.

Without a display (no DISPLAY / WAYLAND_DISPLAY, or the window cannot be
created, as with open3d-cpu's headless builds) it writes one PNG per frame
instead, ``DIR/cloud_NNNN.png`` (1200x600: top-down north up / west left, and
an oblique view), and says so.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("inspect_cloud")
MAX_POINTS = 30000
#: points drawn per frame in the PNG fallback (matplotlib's 3-D scatter is slow)
PNG_POINTS = 8000


@dataclass
class View:
    frame_index: int
    timestamp: float
    points: np.ndarray  # (N, 3) world NWU, metres
    belief: np.ndarray  # (N,) belief of each point's grid cell
    site: object | None  # Candidate
    committed: bool


def belief_colours(b: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1] from the RdYlGn colormap."""
    import matplotlib

    return matplotlib.colormaps["RdYlGn"](np.clip(b, 0, 1))[:, :3]


def collect_views(source: str, overrides: list[str], max_frames: int | None) -> list[View]:
    from evland3d.config import load_config
    from evland3d.errors import FrameError
    from evland3d.io.base import Thinned
    from evland3d.io.registry import open_source
    from evland3d.pipeline import SitePipeline

    cfg = load_config(None, overrides)
    reader = open_source(source, rate_hz=cfg.rate_hz, rs_cfg=cfg.realsense)
    pipe = SitePipeline(cfg)
    rng = np.random.default_rng(0)
    views, committed = [], None
    for frame in reader.frames(max_frames, 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else 0.0):
        if isinstance(frame, (FrameError, Thinned)):
            continue
        try:
            res = pipe.step(frame)
            pts, _, _ = pipe.world_points(frame)  # the same cloud the step used (the static pose is kept)
        except FrameError as exc:
            log.warning("frame skipped: %s", exc)
            continue
        if len(pts) > MAX_POINTS:
            pts = pts[rng.choice(len(pts), MAX_POINTS, replace=False)]
        g = pipe.grid
        ix = np.floor((pts[:, 0] - g.origin_xy[0]) / g.resolution_m).astype(int)
        iy = np.floor((pts[:, 1] - g.origin_xy[1]) / g.resolution_m).astype(int)
        ok = (ix >= 0) & (ix < g.shape[1]) & (iy >= 0) & (iy < g.shape[0])
        b = np.full(len(pts), g.b0)
        b[ok] = g.layers["belief"][iy[ok], ix[ok]]
        if committed is None and res.commit:
            committed = res.best
        views.append(View(res.frame_index, res.timestamp, pts, b, committed or res.best, committed is not None))
    reader.close()
    return views


def _disk(site, n: int = 73) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n)
    c = site.center_world
    z = c[2] if np.isfinite(c[2]) else 0.0
    return np.stack((c[0] + site.radius_m * np.cos(a), c[1] + site.radius_m * np.sin(a), np.full(n, z + 0.02)), 1)


def write_pngs(views: list[View], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    rng = np.random.default_rng(0)
    for v in views:
        if len(v.points) > PNG_POINTS:
            keep = rng.choice(len(v.points), PNG_POINTS, replace=False)
            v = View(v.frame_index, v.timestamp, v.points[keep], v.belief[keep], v.site, v.committed)
        fig = plt.figure(figsize=(12, 6), dpi=100)
        ax = fig.add_subplot(1, 2, 1)
        sc = ax.scatter(v.points[:, 1], v.points[:, 0], c=v.belief, cmap="RdYlGn", vmin=0, vmax=1, s=1)
        ax.invert_xaxis()  # west (+y) left, north (+x) up
        ax.set_aspect("equal")
        ax.set_xlabel("\u2190 west    y (m)    east \u2192")
        ax.set_ylabel("x (m), north \u2191")
        ax.set_title("top-down, points coloured by their cell's belief")
        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        ax3.scatter(v.points[:, 1], v.points[:, 0], v.points[:, 2], c=belief_colours(v.belief), s=0.5)
        ax3.invert_xaxis()
        ax3.set_xlabel("y (m, west +)")
        ax3.set_ylabel("x (m, north +)")
        ax3.set_zlabel("z (m, up)")
        ax3.view_init(elev=35, azim=-120)
        ax3.set_title("oblique view")
        if v.site is not None:
            d = _disk(v.site)
            lbl = ("committed" if v.committed else "best candidate") + f" site, r = {v.site.radius_m:.2f} m"
            ax.plot(d[:, 1], d[:, 0], "b-", lw=2, label=lbl)
            ax3.plot(d[:, 1], d[:, 0], d[:, 2], "b-", lw=2)
            ax.legend(loc="lower left", fontsize=8)
        fig.colorbar(sc, ax=ax, label="belief p(safe)", fraction=0.046)
        fig.suptitle(f"frame {v.frame_index}, t = {v.timestamp:.2f} s")
        p = out / f"cloud_{v.frame_index:04d}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def show(views: list[View]) -> bool:
    """Open3D viewer with n / p stepping; False when no window can be created."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    import open3d as o3d

    vis = o3d.visualization.VisualizerWithKeyCallback()
    try:
        if not vis.create_window("evland3d: cloud coloured by belief (n / p: frame, q: quit)", 1280, 800):
            return False
    except Exception:  # noqa: BLE001 - headless builds raise instead of returning False
        return False
    pcd, disk = o3d.geometry.PointCloud(), o3d.geometry.LineSet()
    state = {"i": 0}

    def load(i: int) -> None:
        v = views[i]
        pcd.points = o3d.utility.Vector3dVector(v.points)
        pcd.colors = o3d.utility.Vector3dVector(belief_colours(v.belief))
        if v.site is not None:
            d = _disk(v.site)
            disk.points = o3d.utility.Vector3dVector(d)
            disk.lines = o3d.utility.Vector2iVector([[k, k + 1] for k in range(len(d) - 1)])
            disk.colors = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (len(d) - 1, 1)))
        else:
            disk.points, disk.lines = o3d.utility.Vector3dVector(), o3d.utility.Vector2iVector()
        print(
            f"frame {v.frame_index} (t = {v.timestamp:.2f} s)"
            + ("" if v.site is None else f": site r = {v.site.radius_m:.2f} m, belief {v.site.belief:.3f}")
        )

    def step(delta: int):
        def cb(vis_):
            state["i"] = (state["i"] + delta) % len(views)
            load(state["i"])
            vis_.update_geometry(pcd)
            vis_.update_geometry(disk)
            return True

        return cb

    load(0)
    vis.add_geometry(pcd)
    vis.add_geometry(disk)
    vis.register_key_callback(ord("N"), step(1))
    vis.register_key_callback(ord("P"), step(-1))
    vis.register_key_callback(ord("Q"), lambda v_: v_.close() or False)
    vis.run()
    vis.destroy_window()
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--out", default="runs/inspect_cloud", help="PNG folder when there is no display")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from evland3d.errors import EvlandError

    try:
        views = collect_views(args.source, args.overrides, args.max_frames)
    except EvlandError as exc:
        sys.stderr.write(f"inspect_cloud: error: {exc}\n")
        return 2
    if not views:
        sys.stderr.write("inspect_cloud: error: no usable frame\n")
        return 2
    if show(views):
        return 0
    paths = write_pngs(views, Path(args.out))
    print(f"no display: wrote {len(paths)} PNG(s) to {args.out}/ instead of the Open3D viewer")
    return 0


if __name__ == "__main__":
    sys.exit(main())
