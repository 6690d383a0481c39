"""Diagnostics: panels for a TUM recording, a bag and a simulated flight; inspect; HTML reports."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from evland3d.cli import main

ROOT = Path(__file__).resolve().parent.parent
TUM = ROOT / "sample_clouds" / "floor_boxes_tum"
BAG = ROOT / "tests" / "data" / "real" / "librealsense" / "single_depth_color_640x480.bag"
from test_simulate import SMALL_CAMERA  # noqa: E402

LAYERS = ["flatness", "slope", "obstacle", "likelihood", "belief", "obstacle_grid"]
PANELS = (
    ["rgb", "tracking", "depth", "disparity", "velocity"]
    + [f"{k}_map" for k in LAYERS]
    + [f"{k}_image" for k in LAYERS]
)


def _run(argv) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, buf.getvalue()


@pytest.fixture(scope="module")
def tum_inspect(tmp_path_factory):
    out = tmp_path_factory.mktemp("tum_inspect")
    code, text = _run(["inspect", str(TUM), "--out", str(out)])
    assert code == 0
    return out, out / "panels", text


@pytest.fixture(scope="module")
def bag_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bag_report")
    code, text = _run(["process", str(BAG), "--out", str(out), "--report", "--no-progress"])
    assert code == 0
    return out, out / "panels", text


@pytest.fixture(scope="module")
def sim_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim_report")
    argv = ["simulate", "flat_floor_with_boxes", "--seed", "2", "--out", str(out), "--report"]
    for s in SMALL_CAMERA + ["sim.duration_limit_s=5.0"]:  # commit, lock-on and part of the descent
        argv += ["--set", s]
    code, text = _run(argv)
    assert code == 0
    return out, out / "panels", text


#: panels that hold a note instead of data when the source lacks what they show
NOTE_PANELS = {
    "tum_inspect": {"tracking", "velocity"},
    "bag_report": {"tracking", "velocity", "rgb"},
    "sim_report": {"velocity"},
}  # velocity: a line plot, mostly white


def _assert_picture(path: Path, size: tuple[int, int] | None, data: bool = True):
    assert path.is_file(), path
    img = mpimg.imread(str(path))[..., :3]
    if size is not None:
        assert (img.shape[1], img.shape[0]) == size, path
    assert img.std() > 0.05, f"{path.name} looks blank"
    if data:
        assert (img.mean(axis=2) < 0.9).mean() > 0.05, f"{path.name} is almost all white"


@pytest.mark.slow
@pytest.mark.parametrize("source", ["tum_inspect", "bag_report", "sim_report"])
def test_every_panel_is_written_with_its_size_and_is_not_blank(source, request):
    _, panels, _ = request.getfixturevalue(source)
    for name in PANELS:
        _assert_picture(panels / f"{name}.png", (640, 480), data=name not in NOTE_PANELS[source])
    _assert_picture(panels / "sheet.png", (4 * 640, 5 * 480 + 50))
    _assert_picture(panels / "belief_evolution.png", None)
    _assert_picture(panels / "belief_over_time.png", (800, 450), data=False)  # a line plot: mostly white


@pytest.mark.slow
def test_simulated_flight_has_the_landing_panels_and_recordings_say_there_is_none(sim_report, bag_report):
    """The tracking and velocity panels of a flight hold data; those of a recording a note (mostly white)."""
    sim = {n: mpimg.imread(str(sim_report[1] / f"{n}.png"))[..., :3] for n in ("tracking", "velocity")}
    rec = {n: mpimg.imread(str(bag_report[1] / f"{n}.png"))[..., :3] for n in ("tracking", "velocity")}
    for n in ("tracking", "velocity"):
        white_sim = (sim[n].mean(axis=2) > 0.97).mean()
        white_rec = (rec[n].mean(axis=2) > 0.97).mean()
        assert white_rec > white_sim + 0.15, n


@pytest.mark.slow
def test_inspect_prints_the_source_and_the_selected_site_exactly_as_decision_json(tum_inspect):
    out, _, text = tum_inspect
    d = json.loads((out / "decision.json").read_text())
    assert d["status"] == "selected"
    assert "layout: tum" in text and "frames: 10" in text and "poses: True" in text and "accelerometer: True" in text
    assert f"frame: {d['frame_index']} (the commit frame)" in text
    s = d["site"]
    line = next(ln for ln in text.splitlines() if ln.startswith("selected site:"))
    m = re.match(
        r"selected site: center_world (\[.*?\]) m, radius_m (\S+), belief (\S+), center_pixel (\[.*?\])$", line
    )
    assert m, line
    assert json.loads(m.group(1)) == s["center_world"] and m.group(1) == json.dumps(s["center_world"])
    assert float(m.group(2)) == s["radius_m"] and float(m.group(3)) == s["belief"]
    assert json.loads(m.group(4)) == s["center_pixel"]
    # the candidate list names the same region with the same numbers, and why it won
    lines = text.splitlines()
    k = next(i for i, ln in enumerate(lines) if f"centre {json.dumps(s['center_world'])} m" in ln)
    assert f"belief {json.dumps(s['belief'])}," in lines[k]
    assert f"inscribed radius {json.dumps(s['radius_m'])} m" in lines[k]
    assert lines[k + 1].strip().startswith("selected:")


def test_inspect_frame_out_of_range_is_one_line_exit_2(tmp_path, capsys):
    assert main(["inspect", str(TUM), "--frame", "10", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evland3d: error: --frame 10") and "10 frames" in err[0]


def test_candidate_reasons():
    from evland3d.diagnostics.inspection import candidate_reason
    from evland3d.types import Candidate, Decision

    def cand(i, belief, radius):
        return Candidate(i, np.zeros(3), radius, belief, 1.0, radius >= 0.55, 0.0, 0.0, 0.0)

    a, b, c = cand(1, 0.62, 0.9), cand(2, 0.55, 0.8), cand(3, 0.97, 0.41)

    class Snap:
        frame_index, best, candidates = 4, a, [a, b, c]

    none = Decision(status="no_site")
    assert candidate_reason(a, Snap, none, 0.75, 0.55, True) == "the MAP, but belief 0.620 < tau 0.75: not committed"
    assert candidate_reason(b, Snap, none, 0.75, 0.55, True).startswith(
        "not the MAP among feasible: belief 0.550 < 0.620 of region #1"
    )
    assert candidate_reason(c, Snap, none, 0.75, 0.55, True) == "infeasible: inscribed radius 0.41 m < rho_min 0.55 m"
    a.belief = 0.8
    sel = Decision(status="selected", frame_index=4, site=a)
    assert candidate_reason(a, Snap, sel, 0.75, 0.55, True).startswith("selected")


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs = []

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href"):
                self.refs.append((tag, k, v or ""))


@pytest.mark.slow
@pytest.mark.parametrize("source", ["bag_report", "sim_report"])
def test_report_is_self_contained(source, request):
    out, _, text = request.getfixturevalue(source)
    assert f"report: {out / 'report.html'} (panels in" in text
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "http://" not in page and "https://" not in page
    p = _Refs()
    p.feed(page)
    imgs = [r for r in p.refs if r[0] == "img"]
    assert len(imgs) >= len(PANELS) + 3
    for tag, attr, value in p.refs:
        assert value.startswith("data:image/png;base64,"), (tag, attr, value[:60])
    for section in ("Decision", "Belief evolution", "Timing", "Resolved configuration"):
        assert f"<h2>{section}" in page
    assert "median (ms)" in page and "rho_min_m: 0.55" in page


@pytest.mark.slow
def test_report_renders_in_headless_chromium(sim_report, tmp_path):
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail(
                "chromium is not installed but CI is set: scripts/test.sh installs it (apt-get install chromium)"
            )
        pytest.skip("chromium not installed (Debian: apt-get install chromium); CI installs it")
    shot = tmp_path / "shot.png"
    url = (sim_report[0] / "report.html").resolve().as_uri()
    subprocess.run(
        [exe, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}", "--window-size=1280,2000", url],
        capture_output=True,
        timeout=120,
        check=False,
    )
    assert shot.is_file()
    img = mpimg.imread(str(shot))[..., :3]
    assert (img.shape[1], img.shape[0]) == (1280, 2000)
    assert img.std() > 0.1  # text and embedded images, not a blank page
    assert (img.mean(axis=2) < 0.8).mean() > 0.1  # the images were decoded and drawn


@pytest.mark.slow
def test_inspector_script_falls_back_to_pngs_without_a_display(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    out = tmp_path / "views"
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "inspect_cloud.py"), str(TUM), "--max-frames", "3", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "no display" in r.stdout
    pngs = sorted(out.glob("cloud_*.png"))
    assert [p.name for p in pngs] == ["cloud_0000.png", "cloud_0001.png", "cloud_0002.png"]
    for p in pngs:
        _assert_picture(p, (1200, 600))


def test_velocity_panel_reads_the_onboard_log(tmp_path):
    from evland3d.diagnostics.panels import read_velocity_log

    log = tmp_path / "onboard.jsonl"
    log.write_text(
        "\n".join(
            [
                json.dumps({"t": 0.0, "frame_index": 0, "best": None}),  # before a controller
                json.dumps({"t": 0.1, "state": "SEARCH"}),
                json.dumps({"t": 0.2, "state": "ALIGN", "command_body_frd": [0.1, -0.2, 0.0]}),
                json.dumps({"t": 0.3, "state": "DESCEND", "command_body_frd": [0.0, 0.05, 0.3]}),
                '{"t": 0.4, "state": "DESC',  # cut by a crash
            ]
        )
        + "\n"
    )
    v = read_velocity_log(log)
    assert v["time_s"].tolist() == [0.1, 0.2, 0.3]
    assert v["state"].tolist() == ["SEARCH", "ALIGN", "DESCEND"]
    assert v["longitudinal"].tolist() == [0.0, 0.1, 0.0] and v["lateral"].tolist() == [0.0, -0.2, 0.05]
    assert v["vertical"].tolist() == [0.0, 0.0, 0.3]
    assert read_velocity_log(tmp_path / "missing.csv") is None


@pytest.mark.slow
def test_collector_changes_nothing_the_run_computes(tmp_path, bag_report):
    """Same decision and frames (latency aside) with and without the collector; same flight too."""
    from evland3d.config import load_config
    from evland3d.diagnostics.collect import RunCollector
    from evland3d.sim.runner import simulate_flight
    from evland3d.sim.scenes import build_scene

    assert main(["process", str(BAG), "--out", str(tmp_path / "plain"), "--no-progress"]) == 0
    with_report, plain = bag_report[0], tmp_path / "plain"
    assert (with_report / "decision.json").read_text() == (plain / "decision.json").read_text()
    strip = lambda p: [
        {k: v for k, v in json.loads(ln).items() if k != "latency_ms"}  # noqa: E731
        for ln in p.read_text().splitlines()
    ]
    assert strip(with_report / "frames.jsonl") == strip(plain / "frames.jsonl")

    cfg = load_config(None, SMALL_CAMERA + ["sim.duration_limit_s=1.5"])
    runs = []
    for name, col in (("a", None), ("b", RunCollector.from_config(cfg))):
        simulate_flight(
            build_scene("flat_floor_with_boxes", seed=2),
            cfg,
            np.array([0.0, 0.0, 4.0]),
            2,
            tmp_path / name,
            collector=col,
        )
        landing = json.loads((tmp_path / name / "landing.json").read_text())
        for k in ("wall_time_s", "real_time_factor", "landing_real_time_factor"):
            landing.pop(k)
        runs.append((landing, (tmp_path / name / "trajectory.csv").read_text(), col))
    assert runs[0][:2] == runs[1][:2]
    col = runs[1][2]
    assert col.commit_frame == 2 and col.landing_view is not None and len(col.landing_view.features_px) > 0
