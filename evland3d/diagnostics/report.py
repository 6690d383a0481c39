"""One self-contained HTML report of a run: images base64-embedded, no external references.

``write_report`` draws the panels at the commit frame (else the last), the
belief evolution, and writes ``report.html`` beside the run's other outputs
with the decision, the candidates at that frame, the resolved config and the
per-stage timing figures. The file opens offline in any browser.
"""

from __future__ import annotations

import base64
import html
import json
import logging
from pathlib import Path

import yaml

from evland3d.config import Config, to_dict
from evland3d.diagnostics.collect import RunCollector
from evland3d.inputs import printable
from evland3d.outputs import output_error, write_atomic

log = logging.getLogger(__name__)

_CSS = """
body{font-family:sans-serif;margin:24px;max-width:1600px;color:#222}
h1{font-size:22px} h2{font-size:18px;border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:28px}
pre{background:#f5f5f5;padding:8px;overflow-x:auto;font-size:12px}
table{border-collapse:collapse;font-size:13px} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee} td.l{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:8px} figure{margin:0} .grid figure{width:calc(33% - 8px)}
figcaption{font-size:12px;color:#555}
img{max-width:100%} .sheet{width:100%} .status{font-size:16px;font-weight:bold}
"""


def _img(path: Path, cls: str = "", alt: str = "") -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _table(header: list[str], rows: list[list]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join(
        "<tr>"
        + "".join(f'<td class="{"l" if j == 0 else ""}">{html.escape(str(c))}</td>' for j, c in enumerate(r))
        + "</tr>"
        for r in rows
    )
    return f"<table><tr>{h}</tr>{body}</table>"


def render_report(
    title: str,
    summary: str,
    outcome: dict,
    collector: RunCollector,
    cfg: Config,
    panel_paths: dict[str, Path],
    candidate_text: list[str],
    wall_time_s: float | None,
    extra_timing: list[list] | None = None,
) -> str:
    """The report's HTML text (images read from ``panel_paths`` and embedded)."""
    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p class='status'>{html.escape(summary)}</p>",
    ]
    decision = "\n".join(f"{k}: {json.dumps(v)}" for k, v in outcome.items())
    parts.append("<h2>Decision</h2><pre>" + html.escape(decision) + "</pre>")
    parts.append("<h2>Candidates at the panels' frame</h2><pre>" + html.escape("\n".join(candidate_text)) + "</pre>")
    snap = collector.focus_snapshot()
    where = "the commit" if collector.commit_snapshot is not None else "the last frame (no commit)"
    if snap is not None:
        parts.append(f"<h2>Panels at {where}: frame {snap.frame_index}</h2>")
    if "sheet" in panel_paths:
        parts.append(_img(panel_paths["sheet"], "sheet", "composite sheet"))
    parts.append("<div class='grid'>")
    for name, p in panel_paths.items():
        if name in ("sheet", "belief_evolution", "belief_over_time"):
            continue
        parts.append(f"<figure>{_img(p, alt=name)}<figcaption>{html.escape(name)}.png</figcaption></figure>")
    parts.append("</div><h2>Belief evolution</h2>")
    for name in ("belief_evolution", "belief_over_time"):
        if name in panel_paths:
            parts.append(
                f"<figure>{_img(panel_paths[name], 'sheet' if name == 'belief_evolution' else '', name)}"
                f"<figcaption>{name}.png</figcaption></figure>"
            )
    lat = collector.latency_table()
    rows = [[k, f"{m:.2f}", f"{p:.2f}"] for k, (m, p) in lat.items()]
    parts.append(
        "<h2>Timing</h2><p>Per-frame latency of the search phase over "
        f"{len(collector.summaries)} processed frames (reading excluded), milliseconds:</p>"
    )
    parts.append(_table(["stage", "median (ms)", "p95 (ms)"], rows))
    more = [["frames processed", len(collector.summaries)], ["frames skipped", len(collector.skipped)]]
    if wall_time_s is not None:
        more.append(["wall time of the run (s)", f"{wall_time_s:.2f}"])
    parts.append("<p></p>" + _table(["", "value"], more + (extra_timing or [])))
    parts.append(
        "<h2>Resolved configuration</h2><pre>" + html.escape(yaml.safe_dump(to_dict(cfg), sort_keys=False)) + "</pre>"
    )
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(
    out_dir: str | Path,
    title: str,
    summary: str,
    outcome: dict,
    collector: RunCollector,
    cfg: Config,
    candidate_text: list[str],
    velocity: dict | None = None,
    wall_time_s: float | None = None,
    extra_timing: list[list] | None = None,
) -> Path:
    """Draw the panels into ``out_dir/panels`` and write ``out_dir/report.html`` with them embedded.

    Returns the report's path.
    """
    from evland3d.diagnostics.evolution import write_evolution
    from evland3d.diagnostics.panels import write_panels

    out = Path(out_dir)
    title, summary = printable(title), printable(summary)  # a path not in UTF-8 (inputs.printable)
    candidate_text = [printable(line) for line in candidate_text]
    snap = collector.focus_snapshot()
    pdir = out / "panels"
    paths: dict[str, Path] = {}
    try:
        if snap is not None:
            sel = snap.best.region_id if snap.best is not None else None
            t_commit = None if collector.commit_snapshot is None else collector.commit_snapshot.timestamp
            paths.update(
                write_panels(
                    pdir,
                    snap,
                    collector.landing_view,
                    velocity,
                    rho_min_m=cfg.feasibility.rho_min_m,
                    selected_id=sel,
                    v_xy_max=cfg.ibvs.v_xy_max_mps,
                    v_z_max=cfg.ibvs.v_z_max_mps,
                    t_commit=t_commit,
                    title=title,
                )
            )
            paths.update(write_evolution(pdir, collector))
    except OSError as exc:
        raise output_error(pdir, exc, "cannot write the panels") from None
    text = render_report(title, summary, outcome, collector, cfg, paths, candidate_text, wall_time_s, extra_timing)
    path = out / "report.html"
    write_atomic(path, text)
    log.info("report written to %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path
