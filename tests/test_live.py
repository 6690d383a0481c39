"""The live view: every channel reaches a WebSocket viewer with its schema, the MCAP holds the same,
and a viewer that stops reading never holds up the loop."""

import dataclasses
import json
import os
import threading
import time
from collections import Counter

import numpy as np
import pytest

if os.environ.get("CI"):  # CI installs the [test] extra, which has [live]'s packages: never skip there
    import foxglove  # noqa: F401
    import mcap.reader as mcap_reader
    import websockets  # noqa: F401
else:
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    mcap_reader = pytest.importorskip("mcap.reader")

from evland3d.cli import main  # noqa: E402
from evland3d.config import load_config  # noqa: E402
from evland3d.evaluation.suite import SMALL_CAMERA  # noqa: E402
from evland3d.live import CHANNELS, LiveView, parse_listen  # noqa: E402
from evland3d.live.client import LiveClient  # noqa: E402
from evland3d.observers import combine  # noqa: E402
from evland3d.pipeline import SitePipeline  # noqa: E402
from evland3d.sim import scenes  # noqa: E402
from evland3d.sim.depth_camera import D435_640  # noqa: E402
from evland3d.sim.runner import simulate_flight  # noqa: E402
from evland3d.types import Frame  # noqa: E402

TUM = "sample_clouds/floor_boxes_tum"


def _read_mcap(path):
    """topic -> (schema name, message encoding, [(log_time, data)])."""
    out = {}
    with open(path, "rb") as f:
        for schema, channel, message in mcap_reader.make_reader(f).iter_messages():
            name = schema.name if schema is not None else ""
            out.setdefault(channel.topic, (name, channel.message_encoding, []))[2].append(
                (message.log_time, bytes(message.data))
            )
    return out


def _schema_ok(topic, schema_name, encoding):
    want = CHANNELS[topic]
    if want == "json":
        return encoding == "json" and schema_name.startswith("evland3d.")
    return schema_name == want and encoding == "protobuf"


@pytest.mark.slow
def test_flight_reaches_a_viewer_on_every_channel_and_the_mcap_holds_the_same(tmp_path):
    cfg = load_config(overrides=SMALL_CAMERA + ["sim.duration_limit_s=3.0"])
    live = LiveView(cfg, ("127.0.0.1", 0), tmp_path / "live.mcap")
    assert live.port > 0
    client = LiveClient(f"ws://127.0.0.1:{live.port}")
    try:
        assert client.wait_subscribed(len(CHANNELS)), "the viewer never saw every channel advertised"
        r = simulate_flight(
            scenes.build_scene("open_clutter", seed=3),
            cfg,
            np.array([0.0, 0.0, 4.0]),
            3,
            tmp_path / "out",
            collector=live,
        )
        live.close()
        time.sleep(0.3)
    finally:
        live.close()
        client.close()
    assert r.selected_site is not None
    assert set(client.channels) == set(CHANNELS)
    for topic, c in client.channels.items():
        assert _schema_ok(topic, c["schemaName"], c["encoding"]), (topic, c["schemaName"], c["encoding"])
        assert c["schema"], topic
    missing = [t for t in CHANNELS if not client.messages.get(t)]
    assert not missing, f"no message on {missing}"
    assert not live.dropped

    rec = _read_mcap(tmp_path / "live.mcap")
    assert set(rec) == set(CHANNELS)
    for topic, (schema_name, encoding, msgs) in rec.items():
        assert _schema_ok(topic, schema_name, encoding), topic
        got = Counter(client.messages[topic])
        assert got == Counter(msgs), f"{topic}: the viewer and the MCAP differ"

    # what the viewer sees means what the run did: the committed site carries its persistent id
    site_info = [json.loads(d) for _, d in client.messages["/site/info"]]
    committed = [s["site"] for s in site_info if s["site"] is not None]
    assert committed and committed[0]["region_id"] == r.selected_site.region_id
    cands = json.loads(client.messages["/candidates"][-1][1])
    assert all(isinstance(c["region_id"], int) for c in cands["candidates"])
    commands = [json.loads(d) for _, d in client.messages["/command"]]
    v = [c["velocity_body_frd_mps"] for c in commands if c["velocity_body_frd_mps"] is not None]
    v_xy_limit = max(cfg.ibvs.v_xy_max_mps, cfg.search.speed_mps)  # the search may fly faster
    assert v and all(np.all(np.isfinite(x)) and np.hypot(x[0], x[1]) <= v_xy_limit + 1e-9 for x in v)
    states = {json.loads(d)["state"] for _, d in client.messages["/supervisor"]}
    assert states & {"ALIGN", "DESCEND"}


def test_cli_process_serves_and_records_the_live_view(tmp_path, capsys):
    f = tmp_path / "run.mcap"
    assert (
        main(["process", TUM, "--out", str(tmp_path / "o"), "--no-progress", "--live", "0", "--live-record", str(f)])
        == 0
    )
    assert "live view: ws://127.0.0.1:" in capsys.readouterr().out
    rec = _read_mcap(f)
    for topic in (
        "/camera/color",
        "/camera/depth",
        "/cloud",
        "/grid/belief",
        "/grid/cues",
        "/regions",
        "/candidates",
        "/site/info",
        "/tf",
        "/pose",
    ):
        assert rec.get(topic) and rec[topic][2], topic
    decision = json.loads((tmp_path / "o" / "decision.json").read_text())
    last_site = json.loads(rec["/site/info"][2][-1][1])["site"]
    assert last_site["region_id"] == decision["site"]["region_id"]


@pytest.mark.parametrize("text, problem", [("abc", "[HOST:]PORT"), ("1:2:70000", "[HOST:]PORT")])
def test_bad_live_address_is_one_line_exit_2(tmp_path, capsys, text, problem):
    assert main(["process", TUM, "--out", str(tmp_path / "o"), "--no-progress", "--live", text]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and problem in err[0]


def test_listen_address_is_loopback_unless_a_host_is_given():
    assert parse_listen("8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:0") == ("::1", 0)


def _big_frames(n):
    """A real pipeline result, then ``n`` frames with a full-size depth and colour image."""
    cfg = load_config(
        overrides=[
            "live.depth_hz=100",
            "live.color_hz=100",
            "live.cloud_hz=100",
            "live.grid_hz=100",
            "live.depth_decimation=1",
            "live.image_decimation=1",
            "live.backlog_messages=8",
        ]
    )
    pipe = SitePipeline(cfg)
    xx, yy = np.meshgrid(np.arange(-2, 2, 0.03), np.arange(-2, 2, 0.03))
    pts = np.column_stack((xx.ravel(), yy.ravel(), np.zeros(xx.size)))
    result = pipe.step(Frame(0, 0.0, "synthetic", points=pts, points_frame="world"))
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 4.0, (D435_640.height, D435_640.width)).astype(np.float32)
    color = rng.integers(0, 255, (D435_640.height, D435_640.width, 3), dtype=np.uint8)
    frames = [
        (
            Frame(i, 0.01 * i, "synthetic", depth_m=depth, intrinsics=D435_640, color=color),
            dataclasses.replace(result, timestamp=0.01 * i),
        )
        for i in range(n)
    ]
    return cfg, pipe, frames


@pytest.mark.slow
def test_a_viewer_that_stops_reading_never_holds_up_the_loop_and_another_keeps_receiving():
    """The stalled viewer is sent ~600 kB of depth per frame (far past any socket buffer). The loop
    is paced at 50 Hz so the publisher's thread keeps up: the messages reach the SDK, which must
    drop them for the stalled viewer without holding up the other one (or the publisher)."""
    n = 100
    cfg, pipe, frames = _big_frames(n)
    live = LiveView(cfg, ("127.0.0.1", 0))
    stalled = LiveClient(f"ws://127.0.0.1:{live.port}", read=False)
    reader = LiveClient(f"ws://127.0.0.1:{live.port}")
    try:
        assert stalled.wait_subscribed(len(CHANNELS)) and reader.wait_subscribed(len(CHANNELS))

        def loop():
            for frame, result in frames:
                live.on_frame(pipe, frame, result, False)
                time.sleep(0.02)

        t = threading.Thread(target=loop, daemon=True)
        t.start()
        t.join(120)
        assert not t.is_alive(), "the loop blocked on the live view"
        closer = threading.Thread(target=live.close, daemon=True)
        closer.start()
        closer.join(60)
        assert not closer.is_alive(), "closing blocked on a stalled viewer"
        time.sleep(0.5)
        # had the SDK waited on the stalled viewer, the publisher would have stalled after a few
        # messages and the hand-over queue would have dropped the rest
        assert len(reader.messages.get("/camera/depth", [])) >= n // 5
    finally:
        live.close()
        stalled.close()
        reader.close()
    assert live.sent.get("depth", 0) + live.dropped.get("depth", 0) == n


def test_observers_fan_out_in_order():
    calls = []

    class Obs:
        def __init__(self, name):
            self.name = name

        def on_skip(self, i, e):
            calls.append((self.name, "skip", i))

        def on_frame(self, p, f, r, c):
            calls.append((self.name, "frame", c))

        def on_landing(self, now, state, ctl, info, color):
            calls.append((self.name, "landing", state))

    a, b = Obs("a"), Obs("b")
    assert combine(None, None) is None and combine(a, None) is a
    both = combine(a, b)
    both.on_skip(3, "x")
    both.on_frame(None, None, None, True)
    both.on_landing(1.0, "ALIGN", None, None, None)
    assert calls == [
        ("a", "skip", 3),
        ("b", "skip", 3),
        ("a", "frame", True),
        ("b", "frame", True),
        ("a", "landing", "ALIGN"),
        ("b", "landing", "ALIGN"),
    ]


def test_onboard_clocks_colour_once_per_period_and_one_timeline(tmp_path):
    """Onboard, frames carry colour and camera timestamps while the loop's clock is another
    (monotonic): each colour image goes out once at color_hz, and every message is stamped on
    the frames' timeline."""
    from types import SimpleNamespace

    from evland3d.execution.controller import StepInfo
    from evland3d.execution.supervisor import LandingSupervisor
    from evland3d.execution.tracker import RegionTracker

    cfg = load_config()
    pipe = SitePipeline(cfg)
    xx, yy = np.meshgrid(np.arange(-2, 2, 0.03), np.arange(-2, 2, 0.03))
    pts = np.column_stack((xx.ravel(), yy.ravel(), np.zeros(xx.size)))
    color = np.zeros((48, 64, 3), np.uint8)
    controller = SimpleNamespace(
        site=None, supervisor=LandingSupervisor(), tracker=RegionTracker(), intrinsics=D435_640, T_body_cam=np.eye(4)
    )
    live = LiveView(cfg, None, tmp_path / "onboard.mcap")
    try:
        for i in range(20):  # 2 s at 10 Hz
            frame = Frame(i, 5000.0 + 0.1 * i, "cam", points=pts, points_frame="world", color=color)
            result = pipe.step(frame)
            live.on_frame(pipe, frame, result, False)
            live.on_landing(12.0 + 0.1 * i, "SEARCH", controller, StepInfo(), color)
    finally:
        live.close()
    rec = _read_mcap(tmp_path / "onboard.mcap")
    assert len(rec["/camera/color"][2]) == round(2.0 * cfg.live.color_hz)
    times = [t for _, _, msgs in rec.values() for t, _ in msgs]
    assert min(times) >= 5000e9 and max(times) <= 5002e9
