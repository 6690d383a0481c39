"""The paper's figure panels: pure functions of data, arrays in, PNG out (matplotlib, Agg).

Each ``draw_*`` function draws one panel onto a matplotlib axes; ``write_panels``
saves each as its own PNG (``PANEL_SIZE_PX``) and all of them on one composite
sheet. Top-down world maps are drawn in NWU with north (+x) up and west (+y)
left, as the axis labels say. Grid layers are drawn both as top-down maps
(``*_map.png``) and projected into the depth image (``*_image.png``).

Panels that need something the run does not have (a colour image, a landing)
are still written, with a note saying why they are empty.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from evland3d.diagnostics.collect import LandingView, Snapshot  # noqa: E402
from evland3d.errors import OutputGone  # noqa: E402
from evland3d.execution.supervisor import SupervisorState  # noqa: E402
from evland3d.outputs import make_folder, save_figure  # noqa: E402

log = logging.getLogger(__name__)

PANEL_SIZE_PX = (640, 480)
DPI = 100
SHEET_COLS = 4
NORTH_LABEL = "x (m), north \u2191"
WEST_LABEL = "\u2190 west    y (m)    east \u2192"
#: a grid cell whose last height step exceeds this counts as an obstacle in the obstacle map
NO_LANDING = "no landing in this run"

#: (layer key, title, colour bar label, colormap, value range or None)
GRID_LAYERS = {
    "flatness": ("frame-wise flatness f (plane-fit RMS)", "RMS residual (m)", "magma_r", (0.0, 0.06)),
    "slope": ("frame-wise slope s", "slope (deg)", "magma_r", (0.0, 30.0)),
    "obstacle": ("frame-wise obstacle score o", "height step (m)", "magma_r", (0.0, 0.3)),
    "likelihood": ("frame-wise likelihood L1/(L1+L0)", "p(safe | this frame)", "RdYlGn", (0.0, 1.0)),
    "belief": ("accumulated belief b", "p(safe)", "RdYlGn", (0.0, 1.0)),
    "obstacle_grid": ("obstacle map (grid, last step seen per cell)", "height step (m)", "magma_r", (0.0, 0.3)),
}


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #


def _note(ax, text: str, title: str) -> None:
    ax.set_title(title, fontsize=9)
    ax.text(
        0.5,
        0.5,
        text,
        ha="center",
        va="center",
        fontsize=11,
        wrap=True,
        transform=ax.transAxes,
        bbox=dict(boxstyle="round", fc="#fff6d5", ec="#b58900"),
    )
    ax.set_xticks([])
    ax.set_yticks([])


def crop_box(observed: np.ndarray, margin: int = 5) -> tuple[slice, slice]:
    """(row slice, column slice) around the observed cells (+ margin), the whole grid if none."""
    rows, cols = np.flatnonzero(observed.any(axis=1)), np.flatnonzero(observed.any(axis=0))
    if len(rows) == 0:
        return slice(0, observed.shape[0]), slice(0, observed.shape[1])
    r0, r1 = max(rows[0] - margin, 0), min(rows[-1] + 1 + margin, observed.shape[0])
    c0, c1 = max(cols[0] - margin, 0), min(cols[-1] + 1 + margin, observed.shape[1])
    return slice(r0, r1), slice(c0, c1)


def top_down(ax, layer: np.ndarray, origin_xy: np.ndarray, resolution_m: float, box, cmap, vrange):
    """Draw a (ny, nx) grid layer north up, west left; returns the image artist.

    Data coordinates of the axes afterwards: horizontal = world y (m, inverted so
    west is left), vertical = world x (m).
    """
    rs, cs = box
    sub = layer[rs, cs]
    y0 = origin_xy[1] + rs.start * resolution_m
    y1 = origin_xy[1] + rs.stop * resolution_m
    x0 = origin_xy[0] + cs.start * resolution_m
    x1 = origin_xy[0] + cs.stop * resolution_m
    cm = plt.get_cmap(cmap).with_extremes(bad="#d9d9d9")
    im = ax.imshow(
        np.ma.masked_invalid(sub.T.astype(float)),
        origin="lower",
        extent=(y0, y1, x0, x1),
        cmap=cm,
        vmin=None if vrange is None else vrange[0],
        vmax=None if vrange is None else vrange[1],
        interpolation="nearest",
    )
    ax.set_xlim(y1, y0)  # west (+y) on the left
    ax.set_ylim(x0, x1)  # north (+x) up
    ax.set_aspect("equal")
    ax.set_xlabel(WEST_LABEL, fontsize=8)
    ax.set_ylabel(NORTH_LABEL, fontsize=8)
    ax.tick_params(labelsize=7)
    return im


def project_layer(
    layer: np.ndarray,
    origin_xy: np.ndarray,
    resolution_m: float,
    depth_m: np.ndarray,
    intrinsics,
    T_world_cam: np.ndarray,
    stride: int = 2,
) -> np.ndarray:
    """(H/stride, W/stride) float: the grid layer's value at each pixel's back-projected world point.

    NaN where the pixel has no depth or its point falls outside the grid.
    """
    H, W = depth_m.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth_m[::stride, ::stride].astype(float)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    pc = np.stack((x, y, z), axis=-1).reshape(-1, 3)
    pw = pc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    ix = np.floor((pw[:, 0] - origin_xy[0]) / resolution_m).astype(int)
    iy = np.floor((pw[:, 1] - origin_xy[1]) / resolution_m).astype(int)
    ok = (z.ravel() > 0) & (ix >= 0) & (ix < layer.shape[1]) & (iy >= 0) & (iy < layer.shape[0])
    out = np.full(len(pw), np.nan)
    out[ok] = layer[iy[ok], ix[ok]]
    return out.reshape(z.shape)


def _image_background(ax, snap: Snapshot) -> None:
    """The frame's colour image (or its depth, as light grey) faded, under a projected layer."""
    if snap.color is not None:
        ax.imshow((snap.color.astype(float) * 0.6 + 255 * 0.4).astype(np.uint8))
    elif snap.depth_m is not None:
        d = snap.depth_m
        top = float(d.max()) if np.any(d > 0) else 1.0
        ax.imshow(0.55 + 0.4 * np.clip(d / top, 0, 1), cmap="gray", vmin=0, vmax=1)


def _image_axes(ax, W: int, H: int) -> None:
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_xlabel("u (px)", fontsize=8)
    ax.set_ylabel("v (px)", fontsize=8)
    ax.tick_params(labelsize=7)


def _layer_data(snap: Snapshot, key: str) -> np.ndarray:
    if key == "belief":
        return np.where(snap.layers["n_obs"] > 0, snap.layers["belief"], np.nan)
    if key == "obstacle_grid":
        return np.where(snap.layers["n_obs"] > 0, snap.layers["obstacle"], np.nan)
    return snap.framewise[key]


def _colorbar(fig, im, ax, label: str) -> None:
    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    cb.set_label(label, fontsize=8)
    cb.ax.tick_params(labelsize=7)


# --------------------------------------------------------------------------- #
# panels (each draws onto ``ax`` of ``fig``)
# --------------------------------------------------------------------------- #


def draw_rgb(fig, ax, snap: Snapshot, landing: LandingView | None = None) -> None:
    title = f"RGB, frame {snap.frame_index}"
    img = snap.color
    if img is None and landing is not None:
        img, title = landing.color, f"RGB at t={landing.time_s:.1f} s (first tracked frame; none at the commit)"
    if img is None:
        return _note(ax, "no usable colour image for this frame in the source", title)
    im = ax.imshow(img)
    ax.set_title(title, fontsize=9)
    _image_axes(ax, img.shape[1], img.shape[0])
    _colorbar(fig, plt.cm.ScalarMappable(norm=plt.Normalize(0, 255), cmap="gray"), ax, "intensity (0-255)")
    del im


def draw_tracking(fig, ax, landing: LandingView | None) -> None:
    title = "tracked ORB features, region outline, IBVS target and centroid"
    if landing is None:
        return _note(ax, f"{NO_LANDING}:\nno tracked features, outline or IBVS target", title)
    ax.imshow(landing.color)
    for poly in landing.outline_px:
        closed = np.vstack((poly, poly[:1]))
        ax.plot(closed[:, 0], closed[:, 1], "-", color="cyan", lw=1.5)
    ax.plot([], [], "-", color="cyan", label="region outline")
    if len(landing.features_px):
        sc = ax.scatter(
            landing.features_px[:, 0],
            landing.features_px[:, 1],
            s=10,
            c=np.hypot(*(landing.features_px - landing.target_px).T),
            cmap="viridis",
            label=f"ORB features ({len(landing.features_px)})",
        )
        _colorbar(fig, sc, ax, "feature distance to target (px)")
    t = landing.target_px
    ax.plot(t[0], t[1], "+", color="red", ms=16, mew=2, label="IBVS target s*")
    if landing.centroid_px is not None:
        c = landing.centroid_px
        ax.plot(c[0], c[1], "x", color="yellow", ms=12, mew=2, label="centroid s")
        ax.annotate("", xy=t, xytext=c, arrowprops=dict(arrowstyle="->", color="white"))
    err = "" if landing.image_error is None else f", |e| = {landing.image_error:.3f}"
    ax.set_title(f"{title}\nt={landing.time_s:.1f} s, {landing.state}{err}", fontsize=8)
    ax.legend(fontsize=6, loc="lower right")
    _image_axes(ax, landing.color.shape[1], landing.color.shape[0])


def draw_depth(fig, ax, snap: Snapshot) -> None:
    title = f"depth, frame {snap.frame_index}"
    if snap.depth_m is None:
        return _note(ax, "no depth image: this source holds point clouds", title)
    d = np.where(snap.depth_m > 0, snap.depth_m, np.nan)
    cm = plt.get_cmap("turbo").with_extremes(bad="black")
    im = ax.imshow(np.ma.masked_invalid(d), cmap=cm)
    ax.set_title(title + " (black: no return)", fontsize=9)
    _image_axes(ax, d.shape[1], d.shape[0])
    _colorbar(fig, im, ax, "depth Z (m)")


def draw_disparity(fig, ax, snap: Snapshot) -> None:
    title = f"disparity, frame {snap.frame_index}"
    if snap.depth_m is None:
        return _note(ax, "no depth image: this source holds point clouds", title)
    d = np.where(snap.depth_m > 0, 1.0 / np.maximum(snap.depth_m, 1e-6), np.nan)
    cm = plt.get_cmap("viridis").with_extremes(bad="black")
    im = ax.imshow(np.ma.masked_invalid(d), cmap=cm)
    ax.set_title(title + " (1/Z; stereo disparity = f B / Z)", fontsize=9)
    _image_axes(ax, d.shape[1], d.shape[0])
    _colorbar(fig, im, ax, "inverse depth 1/Z (1/m)")


def _overlay_candidates(ax, snap: Snapshot, rho_min_m: float, selected_id: int | None, max_n: int = 10) -> None:
    box = crop_box(snap.layers["n_obs"] > 0)
    rs, cs = box
    res, o = snap.resolution_m, snap.origin_xy
    yc = o[1] + (np.arange(rs.start, rs.stop) + 0.5) * res
    xc = o[0] + (np.arange(cs.start, cs.stop) + 0.5) * res
    for c in snap.candidates[:max_n]:
        mask = (snap.labels[rs, cs] == c.region_id).T.astype(float)
        col = "#1a9641" if c.feasible else "#fdae61"
        if mask.any() and mask.shape[0] > 1 and mask.shape[1] > 1:
            ax.contour(yc, xc, mask, levels=[0.5], colors=[col], linewidths=0.8)
        cx, cy = c.center_world[:2]
        ax.add_patch(Circle((cy, cx), c.radius_m, fill=False, ec=col, lw=1.2, ls="--"))
        ax.text(cy, cx, f"#{c.region_id}", fontsize=6, ha="center", va="center", color="black")
    sel = next((c for c in snap.candidates if c.region_id == selected_id), None)
    if sel is not None:
        cx, cy = sel.center_world[:2]
        ax.add_patch(Circle((cy, cx), sel.radius_m, fill=False, ec="blue", lw=2.2))
        ax.add_patch(Circle((cy, cx), rho_min_m, fill=False, ec="blue", lw=1.0, ls=":"))
        ax.plot(cy, cx, "*", color="blue", ms=12, mec="white")
    ax.plot([], [], "-", color="#1a9641", label="feasible region / inscribed disk")
    ax.plot([], [], "-", color="#fdae61", label="infeasible region")
    if sel is not None:
        what = "selected" if snap.commit else "MAP, belief < tau,"
        ax.plot([], [], "*-", color="blue", label=f"{what} #{sel.region_id} (dotted: rho_min)")
    ax.legend(fontsize=6, loc="lower left")


def draw_layer_map(fig, ax, snap: Snapshot, key: str, rho_min_m: float, selected_id: int | None = None) -> None:
    title, label, cmap, vr = GRID_LAYERS[key]
    box = crop_box(snap.layers["n_obs"] > 0)
    im = top_down(ax, _layer_data(snap, key), snap.origin_xy, snap.resolution_m, box, cmap, vr)
    if key == "belief":
        _overlay_candidates(ax, snap, rho_min_m, selected_id)
        title += ", candidates, inscribed disks, site"
    ax.set_title(f"{title}\nframe {snap.frame_index}, top-down (grey: not observed)", fontsize=8)
    _colorbar(fig, im, ax, label)


def draw_layer_image(fig, ax, snap: Snapshot, key: str, selected=None) -> None:
    title, label, cmap, vr = GRID_LAYERS[key]
    title = f"{title}, in the image"
    if snap.depth_m is None or snap.intrinsics is None:
        return _note(ax, "no depth image and camera model:\nthis layer is shown top-down only", title)
    proj = project_layer(
        _layer_data(snap, key), snap.origin_xy, snap.resolution_m, snap.depth_m, snap.intrinsics, snap.T_world_cam
    )
    H, W = snap.depth_m.shape
    _image_background(ax, snap)
    cm = plt.get_cmap(cmap)
    im = ax.imshow(
        np.ma.masked_invalid(proj),
        cmap=cm,
        vmin=vr[0],
        vmax=vr[1],
        extent=(0, W, H, 0),
        alpha=0.85,
        interpolation="nearest",
    )
    if selected is not None:
        from evland3d.geometry.camera import project

        ang = np.linspace(0, 2 * np.pi, 73)
        ring = selected.center_world + np.stack(
            (selected.radius_m * np.cos(ang), selected.radius_m * np.sin(ang), np.zeros_like(ang)), axis=1
        )
        uv = [project(p, snap.T_world_cam, snap.intrinsics) for p in ring]
        uv = np.array([p for p in uv if p is not None])
        if len(uv):
            ax.plot(uv[:, 0], uv[:, 1], "-", color="blue", lw=2, label="selected site disk")
            ax.legend(fontsize=6, loc="lower right")
    ax.set_title(f"{title}\nframe {snap.frame_index}", fontsize=8)
    _image_axes(ax, W, H)
    _colorbar(fig, im, ax, label)


def read_velocity_log(path: str | Path) -> dict[str, np.ndarray] | None:
    """Commands over time from a simulated flight's trajectory.csv or the onboard JSON-lines log.

    Returns time_s, longitudinal (forward), lateral (right), vertical (down) in m/s
    (body FRD, as sent; 0 where nothing was sent) and the supervisor state per
    row; None when the file is absent or holds no state.
    """
    p = Path(path)
    if not p.is_file():
        return None
    if p.suffix == ".jsonl":
        import json

        t, v, st = [], [], []
        for line in p.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line cut by a crash: the log is crash-safe line by line
            if not isinstance(rec, dict) or "state" not in rec or "t" not in rec:
                continue
            t.append(float(rec["t"]))
            v.append([float(x) for x in (rec.get("command_body_frd") or (0.0, 0.0, 0.0))])
            st.append(str(rec["state"]))
        if not t:
            return None
        v = np.array(v)
        return {
            "time_s": np.array(t),
            "longitudinal": v[:, 0],
            "lateral": v[:, 1],
            "vertical": v[:, 2],
            "state": np.array(st),
        }
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    col = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
    return {
        "time_s": col("time_s"),
        "longitudinal": col("cmd_fwd_mps"),
        "lateral": col("cmd_right_mps"),
        "vertical": col("cmd_down_mps"),
        "state": np.array([r["state"] for r in rows]),
    }


STATE_COLOURS = {
    SupervisorState.SEARCH: "#eeeeee",
    SupervisorState.LOCKED: "#fff2cc",
    SupervisorState.ALIGN: "#dde8f7",
    SupervisorState.DESCEND: "#d9f2d9",
    SupervisorState.TOUCHDOWN: "#e8d9f2",
    SupervisorState.HOLD: "#fde0dd",
    SupervisorState.ABORT: "#f4a6a6",
}


def draw_velocity(fig, ax, vel: dict | None, v_xy_max: float, v_z_max: float, t_commit: float | None = None) -> None:
    title = "velocity commands during the descent (body FRD)"
    if vel is None or not np.any(vel["state"] != "SEARCH"):
        return _note(ax, f"{NO_LANDING}:\nno velocity commands", title)
    t = vel["time_s"]
    keep = t >= (t_commit - 1.0 if t_commit is not None else t[0])
    t = t[keep]
    states = vel["state"][keep]
    start = 0
    for i in range(1, len(states) + 1):
        if i == len(states) or states[i] != states[start]:
            ax.axvspan(t[start], t[min(i, len(t) - 1)], color=STATE_COLOURS.get(states[start], "#ffffff"), lw=0)
            start = i
    for s in dict.fromkeys(states):
        ax.plot([], [], "s", color=STATE_COLOURS.get(s, "#ffffff"), label=s, ms=6)
    ax.plot(t, vel["longitudinal"][keep], label="longitudinal (fwd)", color="C0")
    ax.plot(t, vel["lateral"][keep], label="lateral (right)", color="C1")
    ax.plot(t, vel["vertical"][keep], label="vertical (down +)", color="C2")
    for v, c in ((v_xy_max, "C0"), (-v_xy_max, "C0"), (v_z_max, "C2")):
        ax.axhline(v, color=c, ls=":", lw=0.8)
    if t_commit is not None:
        ax.axvline(t_commit, color="k", ls="--", lw=1)
    ax.set_xlabel("time (s)", fontsize=8)
    ax.set_ylabel("commanded velocity (m/s)", fontsize=8)
    ax.set_title(title + "\ndotted: limits; dashed: commit", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, ncol=2, loc="upper right")


# --------------------------------------------------------------------------- #
# writing
# --------------------------------------------------------------------------- #


def panel_specs(
    snap: Snapshot,
    landing: LandingView | None,
    vel: dict | None,
    rho_min_m: float,
    selected_id: int | None,
    v_xy_max: float,
    v_z_max: float,
    t_commit: float | None,
):
    """[(file stem, draw(fig, ax))] in the order of the sheet."""
    sel = next((c for c in snap.candidates if c.region_id == selected_id), None)
    specs = [
        ("rgb", lambda f, a: draw_rgb(f, a, snap, landing)),
        ("tracking", lambda f, a: draw_tracking(f, a, landing)),
        ("depth", lambda f, a: draw_depth(f, a, snap)),
        ("disparity", lambda f, a: draw_disparity(f, a, snap)),
    ]
    for key in GRID_LAYERS:
        specs.append((f"{key}_map", lambda f, a, k=key: draw_layer_map(f, a, snap, k, rho_min_m, selected_id)))
    for key in GRID_LAYERS:
        specs.append(
            (f"{key}_image", lambda f, a, k=key: draw_layer_image(f, a, snap, k, sel if k == "belief" else None))
        )
    specs.append(("velocity", lambda f, a: draw_velocity(f, a, vel, v_xy_max, v_z_max, t_commit)))
    return specs


def write_panels(
    out_dir: str | Path,
    snap: Snapshot,
    landing: LandingView | None,
    vel: dict | None,
    *,
    rho_min_m: float,
    selected_id: int | None,
    v_xy_max: float,
    v_z_max: float,
    t_commit: float | None,
    title: str = "",
) -> dict[str, Path]:
    """Write every panel as ``<name>.png`` (PANEL_SIZE_PX) and ``sheet.png``; returns name -> path."""
    out = make_folder(out_dir, "cannot write the panels")
    specs = panel_specs(snap, landing, vel, rho_min_m, selected_id, v_xy_max, v_z_max, t_commit)
    paths = {}
    for name, draw in specs:
        fig = plt.figure(figsize=(PANEL_SIZE_PX[0] / DPI, PANEL_SIZE_PX[1] / DPI), dpi=DPI)
        ax = fig.add_axes((0.12, 0.12, 0.74, 0.76))
        draw(fig, ax)
        path = out / f"{name}.png"
        save_figure(fig, path, dpi=DPI, pil_kwargs={"compress_level": 3})
        plt.close(fig)
        paths[name] = path
    paths["sheet"] = write_sheet(
        out / "sheet.png",
        [paths[name] for name, _ in specs],
        title or f"frame {snap.frame_index} (t = {snap.timestamp:.2f} s)",
    )
    return paths


def write_sheet(path: Path, panel_paths: list[Path], title: str, cols: int = SHEET_COLS) -> Path:
    """Tile the panel PNGs (all PANEL_SIZE_PX) into one composite sheet with a title strip. Read back from where
    they were written: a panel gone meanwhile (the folder replaced beside the run) is ``OutputGone``, one line; a
    folder replaced by one holding panels of the same names is refused where the sheet is written (``save_figure``)."""
    imgs = []
    for p in panel_paths:
        try:
            imgs.append(plt.imread(str(p))[..., :3])
        except OSError as exc:
            raise OutputGone(
                f"{p}: removed while this run wrote the panels ({exc.strerror or exc}); {path.name} not written"
            ) from None
    h, w = imgs[0].shape[:2]
    rows = -(-len(imgs) // cols)
    head = 50
    tiled = np.ones((rows * h, cols * w, 3), np.float32)
    for k, im in enumerate(imgs):
        r, c = divmod(k, cols)
        tiled[r * h : (r + 1) * h, c * w : (c + 1) * w] = im[:h, :w]
    fig = plt.figure(figsize=(cols * w / DPI, (rows * h + head) / DPI), dpi=DPI)
    fig.figimage(tiled, xo=0, yo=0, origin="upper")
    fig.text(0.5, 1.0 - 0.5 * head / (rows * h + head), title, ha="center", va="center", fontsize=16)
    save_figure(fig, path, dpi=DPI)
    plt.close(fig)
    return path
