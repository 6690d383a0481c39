"""The belief over the run: the evolution maps and the best candidates' belief over time (matplotlib, Agg).

``write_evolution`` writes ``belief_evolution.png`` (frame-wise likelihood and accumulated
belief maps of a few snapshots spread over the run, the commit's among them) and
``belief_over_time.png`` (``track_sites``: the belief under the footprint at the best
candidates' world places, frame by frame). Maps are drawn as in :mod:`evland3d.diagnostics.panels`.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evland3d.diagnostics.collect import RunCollector, Snapshot  # noqa: E402
from evland3d.diagnostics.panels import DPI, crop_box, top_down  # noqa: E402
from evland3d.outputs import make_folder, save_figure  # noqa: E402


def track_sites(collector: RunCollector, n_sites: int = 3) -> list[dict]:
    """Belief over time of the best candidates, at fixed world places.

    Reference sites: the top ``n_sites`` candidates of the commit frame (else the
    last frame). For every evolution snapshot, the mean accumulated belief and the
    mean frame-wise likelihood of the grid cells under the vehicle footprint
    (radius rho_min) at each site's centre, also before the site was a candidate.
    Also, from the per-frame summaries, the site's own candidate belief at every frame
    where its persistent region id existed. Returns one dict per site: label, time_s
    (since the first frame), belief, likelihood, region_id, region_time_s, region_belief.
    """
    from evland3d.assessment.regions import footprint_cells

    snap = collector.focus_snapshot()
    if snap is None or not collector.evolution:
        return []
    t0 = collector.summaries[0].timestamp if collector.summaries else 0.0
    res = snap.resolution_m
    out = []
    for ref in snap.candidates[:n_sites]:
        t, b, lk = [], [], []
        for s in collector.evolution:
            cx, cy = np.floor((ref.center_world[:2] - s.origin_xy) / res).astype(int)
            yy, xx = footprint_cells(int(cy), int(cx), collector.rho_min_m, res, s.belief.shape)
            t.append(s.timestamp - t0)
            seen = s.observed[yy, xx] if len(yy) else np.zeros(0, bool)
            b.append(float(s.belief[yy, xx][seen].mean()) if seen.any() else np.nan)
            v = s.likelihood[yy, xx] if len(yy) else np.array([np.nan])
            lk.append(float(np.nanmean(v)) if np.any(np.isfinite(v)) else np.nan)
        own = [(s.timestamp - t0, c[2]) for s in collector.summaries for c in s.candidates if c[6] == ref.region_id]
        out.append(
            {
                "region_id": ref.region_id,
                "region_time_s": np.array([a for a, _ in own]),
                "region_belief": np.array([b for _, b in own]),
                "label": f"#{ref.region_id} at ({ref.center_world[0]:.2f}, {ref.center_world[1]:.2f}) m"
                + ("" if ref.feasible else " (infeasible)"),
                "time_s": np.array(t),
                "belief": np.array(b),
                "likelihood": np.array(lk),
            }
        )
    return out


def write_evolution(out_dir: str | Path, collector: RunCollector, n_columns: int = 5) -> dict[str, Path]:
    """``belief_evolution.png`` (likelihood top row, belief bottom row) and ``belief_over_time.png``."""
    out = make_folder(out_dir, "cannot write the panels")
    paths = {}
    if collector.evolution:
        paths["belief_evolution"] = _write_belief_evolution(out / "belief_evolution.png", collector, n_columns)
    paths["belief_over_time"] = _write_belief_over_time(out / "belief_over_time.png", collector)
    return paths


def _evolution_columns(collector: RunCollector, n_columns: int) -> list[Snapshot]:
    """Up to ``n_columns`` evolution snapshots spread over the run, plus the commit's when it is not among them."""
    ev = collector.evolution
    idx = np.unique(np.linspace(0, len(ev) - 1, min(n_columns, len(ev))).round().astype(int))
    cf = collector.commit_frame
    chosen = [ev[i] for i in idx]
    if cf is not None and all(s.frame_index != cf for s in chosen):
        near = min(range(len(ev)), key=lambda i: abs(ev[i].frame_index - cf))
        chosen = sorted(chosen + [ev[near]], key=lambda s: s.frame_index)  # the commit as an extra column
    return chosen


def _write_belief_evolution(path: Path, collector: RunCollector, n_columns: int) -> Path:
    """The likelihood (top row) and belief (bottom row) maps of the chosen snapshots on one world window."""
    chosen = _evolution_columns(collector, n_columns)
    cf = collector.commit_frame
    res = collector.last_snapshot.resolution_m
    t0 = collector.summaries[0].timestamp if collector.summaries else 0.0
    # a common world window: the cells observed by the last chosen snapshot
    last = chosen[-1]
    rs, cs = crop_box(last.observed)
    lim_y = (last.origin_xy[1] + rs.start * res, last.origin_xy[1] + rs.stop * res)
    lim_x = (last.origin_xy[0] + cs.start * res, last.origin_xy[0] + cs.stop * res)
    n = len(chosen)
    fig, axes = plt.subplots(2, n, figsize=(3.0 * n + 1.4, 6.6), dpi=DPI, squeeze=False)
    fig.subplots_adjust(
        left=0.5 / (3.0 * n + 1.4),
        right=1.0 - 1.1 / (3.0 * n + 1.4),
        top=0.86,
        bottom=0.09,
        wspace=0.3,
        hspace=0.45,
    )
    for j, s in enumerate(chosen):
        full = (slice(0, s.belief.shape[0]), slice(0, s.belief.shape[1]))
        belief = np.where(s.observed, s.belief, np.nan)
        for row, (arr, cmap) in enumerate(((s.likelihood, "RdYlGn"), (belief, "RdYlGn"))):
            ax = axes[row, j]
            im = top_down(ax, arr, s.origin_xy, res, full, cmap, (0.0, 1.0))
            ax.set_xlim(lim_y[1], lim_y[0])
            ax.set_ylim(*lim_x)
            mark = " (commit)" if s.frame_index == cf else ""
            ax.set_title(
                f"{'likelihood' if row == 0 else 'belief'}, frame {s.frame_index}\nt = {s.timestamp - t0:.2f} s{mark}",
                fontsize=8,
            )
            if j:
                ax.set_ylabel("")
            if row == 0:
                ax.set_xlabel("")
    x_cb = 1.0 - 0.75 / (3.0 * n + 1.4)
    fig.colorbar(im, cax=fig.add_axes((x_cb, 0.52, 0.15 / (3.0 * n + 1.4), 0.33)), label="frame-wise L1/(L1+L0)")
    fig.colorbar(im, cax=fig.add_axes((x_cb, 0.09, 0.15 / (3.0 * n + 1.4), 0.33)), label="accumulated belief p(safe)")
    fig.suptitle(
        "belief evolution: frame-wise likelihood (top), accumulated belief (bottom); "
        "north up, west left, grey: not observed; t since the first frame",
        fontsize=10,
    )
    save_figure(fig, path, dpi=DPI)
    plt.close(fig)
    return path


def _write_belief_over_time(path: Path, collector: RunCollector) -> Path:
    """The best candidates' belief, likelihood and candidate belief over time, with tau and the commit."""
    fig = plt.figure(figsize=(8.0, 4.5), dpi=DPI)
    ax = fig.add_axes((0.09, 0.12, 0.62, 0.78))
    sites = track_sites(collector)
    for k, s in enumerate(sites):
        ax.plot(s["time_s"], s["belief"], "-o", ms=3, color=f"C{k}", label=f"belief {s['label']}")
        ax.plot(s["time_s"], s["likelihood"], ":", color=f"C{k}", label="  frame-wise likelihood")
        ax.plot(
            s["region_time_s"],
            s["region_belief"],
            "--",
            lw=1.0,
            color=f"C{k}",
            label=f"  region #{s['region_id']}'s candidate belief",
        )
    ax.axhline(collector.tau, color="k", ls="--", lw=1, label=f"tau = {collector.tau:g}")
    snap = collector.commit_snapshot
    t0 = collector.summaries[0].timestamp if collector.summaries else 0.0
    if snap is not None:
        ax.axvline(snap.timestamp - t0, color="red", lw=1.2, label=f"commit (frame {snap.frame_index})")
    if not sites:
        ax.text(0.5, 0.5, "no candidate regions in this run", ha="center", transform=ax.transAxes)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("time since the first frame (s)")
    ax.set_ylabel("p(safe): mean of all cells under\nthe footprint (radius rho_min)")
    ax.set_title("belief of the best candidates over time", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save_figure(fig, path, dpi=DPI)
    plt.close(fig)
    return path
