"""Tables and plots of the evaluation rows: results.csv, summary.csv / .md, summary.png, sensitivity.png."""

from __future__ import annotations

import csv
import io
import math
import statistics
from pathlib import Path

from evland3d.evaluation.suite import BASELINE_DEFAULT_VALUE, BASELINE_SENSITIVITY, DEFAULT_VALUE, SENSITIVITY
from evland3d.inputs import counted
from evland3d.outputs import EVALUATION_SUMMARY_NAMES, make_folder, save_figure, write_atomic

MAIN_METHODS = [
    "full",
    "no_crosscheck",
    "framewise",
    "no_footprint",
    "px4_rule_description",
    "px4_slp",
    "elevmap",
    "full_closed_loop",
]
#: the search-frame methods (every main method but the closed-loop flights)
FRAME_METHODS = MAIN_METHODS[:-1]
METHOD_LABEL = {
    "full": "full method",
    "no_crosscheck": "no commit cross-check (crosscheck.enable=false)",
    "framewise": "frame-wise (belief.temporal=false)",
    "no_footprint": "no footprint (feasibility.enforce=false)",
    "px4_rule_description": "PX4 rule from its description",
    "px4_slp": "PX4 safe_landing_planner (code port)",
    "elevmap": "elevation map + traversability",
    "full_closed_loop": "full method, closed-loop flight",
}
SUMMARY_FIELDS = [
    "method",
    "case",
    "runs",
    "commit_rate_where_site",
    "correct_no_site_rate",
    "unsafe_commits",
    "median_decision_time_s",
    "landed",
    "crashed",
    "median_touchdown_error_m",
    "crosscheck_refusals",
    "median_crosscheck_ms",
    "min_true_clearance_m",
    "source",
]


def _median(values):
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return statistics.median(v) if v else None


def summarise(rows: list[dict]) -> list[dict]:
    """Per method x case (and per method over all cases, case "all"): the summary columns."""
    out = []
    cases = list(dict.fromkeys(r["case"] for r in rows))
    for m in MAIN_METHODS:
        mrows = [r for r in rows if r["method"] == m]
        if not mrows:
            continue
        for case in cases + ["all"]:
            rs = mrows if case == "all" else [r for r in mrows if r["case"] == case]
            if not rs:
                continue
            site = [r for r in rs if r["has_site"]]
            nosite = [r for r in rs if r["has_site"] is False]
            closed = m == "full_closed_loop"
            out.append(
                {
                    "method": m,
                    "case": case,
                    "runs": len(rs),
                    "commit_rate_where_site": round(sum(r["committed"] for r in site) / len(site), 3) if site else None,
                    "correct_no_site_rate": round(sum(not r["committed"] for r in nosite) / len(nosite), 3)
                    if nosite
                    else None,
                    "unsafe_commits": sum(bool(r["unsafe"]) for r in rs),
                    "median_decision_time_s": _median([r["decision_time_s"] for r in rs if r["committed"]]),
                    "landed": sum(bool(r["landed"]) for r in rs) if closed else None,
                    "crashed": sum(bool(r["crashed"]) for r in rs) if closed else None,
                    "median_touchdown_error_m": _median([r["touchdown_error_m"] for r in rs]) if closed else None,
                    "crosscheck_refusals": sum(r.get("crosscheck_refusals") or 0 for r in rs),
                    "median_crosscheck_ms": _median([r.get("crosscheck_ms") for r in rs if r["committed"]]),
                    "min_true_clearance_m": min(
                        (r["true_clearance_m"] for r in rs if r["committed"] and r["true_clearance_m"] is not None),
                        default=None,
                    ),
                    "source": rs[0]["source"],
                }
            )
    return out


def fmt_number(v, digits=2):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def write_csv(path: Path, rows: list[dict], fields: list[str] | None = None) -> None:
    fields = fields or list(dict.fromkeys(k for r in rows for k in r))
    f = io.StringIO(newline="")
    w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    write_atomic(path, f.getvalue())


def markdown(summary: list[dict], header: str = "") -> str:
    lines = [header] if header else []
    lines += [
        "| method | case | runs | commit rate (site exists) | correct no-site | unsafe commits | "
        "median time to decision | landed | crashed | median touchdown error |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {METHOD_LABEL.get(s['method'], s['method'])} | {s['case']} | {s['runs']} | "
            f"{fmt_number(s['commit_rate_where_site'])} | {fmt_number(s['correct_no_site_rate'])} | "
            f"{s['unsafe_commits']} | "
            f"{fmt_number(s['median_decision_time_s'], 1)}{'' if s['median_decision_time_s'] is None else ' s'} | "
            f"{fmt_number(s['landed'])} | {fmt_number(s['crashed'])} | "
            f"{fmt_number(s['median_touchdown_error_m'], 3)}{'' if s['median_touchdown_error_m'] is None else ' m'} |"
        )
    lines += [
        "",
        "Search-frame methods are scored on the same rendered search frames per scene and seed "
        "(commit = first frame whose site passes the method's rule; unsafe = true clearance of the "
        "committed site below the vehicle radius). `landed`, `crashed` and touchdown error come only "
        "from the closed-loop flights of the full method (`full method, closed-loop flight`).",
    ]
    return "\n".join(lines) + "\n"


def _swept() -> list[tuple[str, str, str, list[str]]]:
    """(method, parameter, default value label, other value labels) of every swept parameter, in sweep order."""
    out = [
        ("full", p, DEFAULT_VALUE[p], [v for q, v, _ in SENSITIVITY if q == p])
        for p in dict.fromkeys(p for p, _, _ in SENSITIVITY)
    ]
    for m, p in dict.fromkeys((m, p) for m, p, _, _, _ in BASELINE_SENSITIVITY):
        out.append(
            (m, p, BASELINE_DEFAULT_VALUE[(m, p)], [v for mm, q, v, _, _ in BASELINE_SENSITIVITY if (mm, q) == (m, p)])
        )
    return out


def sensitivity(rows: list[dict]) -> list[dict]:
    """Per method, swept parameter and value: unsafe commits and median time to decision over the sensitivity seeds.

    The default value's row is the method's own main row on the same (case, seed) runs.
    """
    sens_keys = {(r["case"], r["seed"]) for r in rows if r["param"] is not None}
    out = []
    for method, param, default, others in _swept():
        for v in [default] + others:
            if v == default:
                rs = [r for r in rows if r["method"] == method and (r["case"], r["seed"]) in sens_keys]
            else:
                rs = [
                    r for r in rows if r.get("sweep_of", "full") == method and r["param"] == param and r["value"] == v
                ]
            if not rs or (
                v == default and not any(r.get("sweep_of", "full") == method and r["param"] == param for r in rows)
            ):
                continue
            site = [r for r in rs if r["has_site"]]
            nosite = [r for r in rs if r["has_site"] is False]
            out.append(
                {
                    "method": method,
                    "param": param,
                    "value": v,
                    "default": v == default,
                    "runs": len(rs),
                    "unsafe_commits": sum(bool(r["unsafe"]) for r in rs),
                    "commit_rate_where_site": round(sum(r["committed"] for r in site) / len(site), 3) if site else None,
                    "correct_no_site_rate": round(sum(not r["committed"] for r in nosite) / len(nosite), 3)
                    if nosite
                    else None,
                    "median_decision_time_s": _median([r["decision_time_s"] for r in site if r["committed"]]),
                }
            )
    # keep the swept values in numeric order where they are numbers, parameters in sweep order
    order = {(m, p): i for i, (m, p, _, _) in enumerate(_swept())}

    def key(s):
        try:
            return (order[(s["method"], s["param"])], float(s["value"]), "")
        except ValueError:
            return (order[(s["method"], s["param"])], 0.0, s["value"])

    return sorted(out, key=key)


def cost(rows: list[dict]) -> list[dict]:
    """Per search-frame method: median per-frame step time (ms) and its median ratio to the full method's.

    A run's figure is the median over its frames of the time ``step(frame)`` took (rendering
    excluded); the ratio is taken per (case, seed) against the full method of the same run, so
    every ratio compares the same frames on the same machine at the same moment.
    """
    full = {
        (r["case"], r["seed"]): r["step_ms_median"] for r in rows if r["method"] == "full" and r.get("step_ms_median")
    }
    out = []
    for m in FRAME_METHODS:
        rs = [r for r in rows if r["method"] == m and r.get("step_ms_median")]
        if not rs:
            continue
        ratios = [r["step_ms_median"] / full[(r["case"], r["seed"])] for r in rs if (r["case"], r["seed"]) in full]
        out.append(
            {
                "method": m,
                "runs": len(rs),
                "median_step_ms": round(_median([r["step_ms_median"] for r in rs]), 3),
                "median_ratio_to_full": None if not ratios else round(_median(ratios), 3),
            }
        )
    return out


def cost_markdown(costs: list[dict]) -> str:
    lines = [
        "| method | runs | median per-frame cost | ratio to the full method (median over runs) |",
        "|---|---|---|---|",
    ]
    for c in costs:
        lines.append(
            f"| {METHOD_LABEL.get(c['method'], c['method'])} | {c['runs']} | {c['median_step_ms']:.2f} ms | "
            f"{fmt_number(c['median_ratio_to_full'])} |"
        )
    return "\n".join(lines) + "\n"


def plot_summary(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = [m for m in FRAME_METHODS if any(s["method"] == m for s in summary)]
    cases = list(dict.fromkeys(s["case"] for s in summary if s["case"] != "all"))
    get = {(s["method"], s["case"]): s for s in summary}
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    x = np.arange(len(cases))
    w = 0.8 / max(len(methods), 1)
    for i, m in enumerate(methods):
        unsafe, correct, tdec = [], [], []
        for c in cases:
            s = get.get((m, c))
            unsafe.append(s["unsafe_commits"] if s else 0)
            rate = (
                None
                if s is None
                else (
                    s["commit_rate_where_site"]
                    if s["commit_rate_where_site"] is not None
                    else s["correct_no_site_rate"]
                )
            )
            correct.append(np.nan if rate is None else rate)
            tdec.append(np.nan if s is None or s["median_decision_time_s"] is None else s["median_decision_time_s"])
        pos = x - 0.4 + w * (i + 0.5)
        axes[0].bar(pos, unsafe, w, label=METHOD_LABEL[m])
        axes[1].bar(pos, correct, w)
        axes[2].bar(pos, tdec, w)
    runs = {c: get[(methods[0], c)]["runs"] for c in cases if (methods[0], c) in get}
    axes[0].set_ylabel("unsafe commits")
    axes[0].set_title("same search frames per scene x seed; unsafe = true site clearance < vehicle radius")
    # the legend goes under the figure: inside the top panel it hides the tallest bars
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    axes[1].set_ylabel("commit rate (site exists)\nor correct no-site rate")
    axes[1].set_ylim(0, 1.05)
    axes[2].set_ylabel("median time to\ndecision (s)")
    axes[2].set_xticks(x)
    axes[2].set_xticklabels([f"{c}\n({counted(runs.get(c, 0), 'seed')})" for c in cases], fontsize=9)
    for ax in axes:
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout(rect=(0, 0.03 * (-(-len(methods) // 2)), 1, 1))
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_sensitivity(sens: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = list(dict.fromkeys((s["method"], s["param"]) for s in sens))
    ncol = min(len(params), 4) or 1
    nrow = -(-len(params) // ncol) or 1
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.8 * nrow), squeeze=False)
    for ax in axes.flat[len(params) :]:
        ax.set_visible(False)
    for ax, (m, p) in zip(axes.flat, params):
        ss = [s for s in sens if (s["method"], s["param"]) == (m, p)]
        labels = [s["value"].replace(" ", "\n") + (" *" if s["default"] else "") for s in ss]
        ax.bar(range(len(ss)), [s["unsafe_commits"] for s in ss], color="tab:red", alpha=0.7, label="unsafe commits")
        ax.set_xticks(range(len(ss)))
        ax.set_xticklabels(labels, fontsize=8)
        ax.set_ylabel("unsafe commits", color="tab:red")
        ax.set_title(f"{METHOD_LABEL.get(m, m)}:\n{p}\n(* = default, {counted(ss[0]['runs'], 'run')} each)", fontsize=9)
        ax2 = ax.twinx()
        t = [float("nan") if s["median_decision_time_s"] is None else s["median_decision_time_s"] for s in ss]
        ax2.plot(range(len(ss)), t, "o-", color="tab:blue")
        ax2.set_ylabel("median time to decision (s),\nscenes with a site", color="tab:blue")
        ax2.set_ylim(bottom=0)
        top = max([s["unsafe_commits"] for s in ss] + [1])
        ax.set_ylim(0, top * 1.2)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


#: what ``write_report`` writes besides results.csv: the summary of the whole suite
SUMMARY_NAMES = EVALUATION_SUMMARY_NAMES


def write_interrupted(rows: list[dict], out: Path) -> None:
    """An interrupted suite: results.csv (atomic) of the runs that finished, none if none did; no summary.

    ``out`` is the run's ``RunFolder``, cleared of an earlier run's files when the run started, so
    the folder never holds a summary beside results it does not describe.
    """
    if rows:
        write_csv(out / "results.csv", rows)


def write_report(rows: list[dict], out: Path, header: str = "") -> list[dict]:
    """Write every output file into ``out``; returns the summary rows."""
    make_folder(out)
    write_csv(out / "results.csv", rows)
    summary = summarise(rows)
    write_csv(out / "summary.csv", summary, SUMMARY_FIELDS)
    costs = cost(rows)
    write_csv(out / "cost.csv", costs)
    write_atomic(
        out / "summary.md",
        markdown(summary, header) + "\nPer-frame cost of each method, same runs "
        "(`step(frame)` only, rendering excluded):\n\n" + cost_markdown(costs),
    )
    plot_summary(summary, out / "summary.png")
    sens = sensitivity(rows)
    if sens:
        write_csv(out / "sensitivity.csv", sens)
        plot_sensitivity(sens, out / "sensitivity.png")
    return summary
