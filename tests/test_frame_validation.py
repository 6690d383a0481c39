"""Every frame is validated before it touches state: a rejected frame changes nothing (RELIABILITY.md).

Classes: extreme numbers in a pose or in points (NaN, inf, 1e25, 1e300, just past 1e4 m), poses that are
not rigid (scaled, sheared, reflected, wrong last row), degenerate geometry (a first frame whose points
lie on a line, or that sees nothing inside the grid). After any of them the grid's layers and origin are
bit-identical, no static pose is cached, and the next good frame gives the result it gives without it.
"""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenario_helpers import step_each as _run

from evland3d.config import Config
from evland3d.errors import FrameError
from evland3d.pipeline import SitePipeline
from evland3d.types import Frame

DOWN = np.diag([1.0, -1.0, -1.0, 1.0])  # camera looking straight down
DOWN[2, 3] = 3.0  # 3 m above z = 0


def _floor_cam(n=70, spacing=0.04, rng=None):
    """(N, 3) camera-frame points of a floor 3 m below a downward camera."""
    g = (np.arange(n) - n / 2) * spacing
    x, y = np.meshgrid(g, g)
    z = np.full_like(x, 3.0) + (0 if rng is None else rng.normal(0, 0.003, x.shape))
    return np.column_stack((x.ravel(), y.ravel(), z.ravel()))


def _good(i, pose=True):
    return Frame(
        index=i,
        timestamp=float(i),
        source="good",
        points=_floor_cam(rng=np.random.default_rng(i)),
        T_world_cam=DOWN.copy() if pose else None,
    )


def _state(p: SitePipeline):
    g = p.grid
    return (
        None if g.origin_xy is None else g.origin_xy.copy(),
        {k: v.copy() for k, v in g.layers.items()},
        p._static_pose,
    )


def _same(a, b):
    assert (a[0] is None) == (b[0] is None) and (a[0] is None or np.array_equal(a[0], b[0]))
    assert a[1].keys() == b[1].keys()
    for k in a[1]:
        assert a[1][k].tobytes() == b[1][k].tobytes(), k
    assert a[2] is b[2]


BIG = st.sampled_from([np.nan, np.inf, -np.inf, 1e25, -1e300, 1.0001e4, 5e18])


def _bad_poses():
    def with_value(v, r, c):
        T = DOWN.copy()
        T[r, c] = v
        return T

    extreme = st.builds(with_value, BIG, st.integers(0, 3), st.integers(0, 3))
    scaled = st.floats(1.01, 100).map(lambda s: np.diag([s, -s, -s, 1.0]))
    reflected = st.just(np.diag([1.0, 1.0, -1.0, 1.0]))
    sheared = st.floats(0.01, 5).map(lambda k: DOWN + np.pad([[0, k, 0]], ((0, 3), (0, 1))))
    last_row = st.floats(0.1, 5).map(lambda v: DOWN + np.pad([[v]], ((3, 0), (0, 3))))
    return st.one_of(extreme, scaled, reflected, sheared, last_row, st.just(np.zeros((4, 4))))


@pytest.mark.slow
@settings(max_examples=60)
@given(T=_bad_poses(), before=st.integers(0, 3))
def test_a_frame_with_a_bad_pose_is_rejected_and_changes_nothing(T, before):
    p = SitePipeline(Config())
    for i in range(before):
        p.step(_good(i))
    s0 = _state(p)
    with pytest.raises(FrameError, match="pose"):
        p.step(Frame(index=99, timestamp=99.0, source="bad", points=_floor_cam(), T_world_cam=T))
    _same(s0, _state(p))


@pytest.mark.slow
@settings(max_examples=60)
@given(v=BIG, k=st.integers(1, 50), world=st.booleans(), before=st.integers(0, 2), data=st.data())
def test_a_frame_with_points_at_extreme_coordinates_changes_nothing(v, k, world, before, data):
    p = SitePipeline(Config())
    for i in range(before):
        p.step(_good(i))
    s0 = _state(p)
    pts = _floor_cam() + (0 if not world else np.array([0.0, 0.0, -3.0]))
    rows = data.draw(st.lists(st.integers(0, len(pts) - 1), min_size=k, max_size=k))
    cols = data.draw(st.lists(st.integers(0, 2), min_size=k, max_size=k))
    pts[rows, cols] = v
    frame = Frame(
        index=99,
        timestamp=99.0,
        source="bad",
        points=pts,
        points_frame="world" if world else "camera",
        T_world_cam=None if world else DOWN.copy(),
    )
    if np.all(~np.isfinite(pts[rows, cols])):
        # NaN/inf points are dropped as "no return": the frame is then used like any other,
        # or rejected without a trace
        try:
            p.step(frame)
            return
        except FrameError:
            pass
    else:
        with pytest.raises(FrameError, match="1e4 m"):
            p.step(frame)
    _same(s0, _state(p))


def test_a_degenerate_first_frame_caches_no_static_pose_and_the_next_frame_is_used():
    p = SitePipeline(Config())
    t = np.linspace(0.0, 3.0, 500)
    line = np.column_stack((t, 0 * t, 3.0 + 0 * t))  # RANSAC on a line: no plane
    s0 = _state(p)
    with pytest.raises(FrameError, match="plane"):
        p.step(Frame(index=0, timestamp=0.0, source="line", points=line))
    _same(s0, _state(p))
    r = p.step(_good(1, pose=False))
    assert r.gravity_source == "ransac_plane" and np.all(np.isfinite(p._static_pose[0]))
    assert np.isclose(p._static_pose[0][2, 3], 3.0, atol=0.05)


def test_a_frame_seeing_nothing_in_the_window_does_not_move_the_grid():
    cfg = Config()
    p = SitePipeline(cfg)
    p.step(_good(0))
    s0 = _state(p)
    # two clusters 120 m apart, 500 m away: the window would shift to their mean, where nothing is
    cluster = _floor_cam(n=20)[:, :2]
    pts = np.vstack([np.column_stack((cluster + (500.0 + dx, 0.0), np.zeros(len(cluster)))) for dx in (-60, 60)])
    with pytest.raises(FrameError, match="sees nothing"):
        p.step(Frame(index=1, timestamp=1.0, source="split", points=pts, points_frame="world"))
    _same(s0, _state(p))


def test_the_good_frames_after_a_rejected_one_give_the_same_results():
    clean, dirty = SitePipeline(Config()), SitePipeline(Config())
    T_bad = DOWN.copy()
    T_bad[0, 3] = 1e25
    for i in range(5):
        a = clean.step(_good(i))
        if i == 2:
            with pytest.raises(FrameError):
                dirty.step(Frame(index=50, timestamp=2.5, source="bad", points=_floor_cam(), T_world_cam=T_bad))
        b = dirty.step(_good(i))
        assert a.commit == b.commit and len(a.candidates) == len(b.candidates)
    _same(_state(clean)[:2] + (None,), _state(dirty)[:2] + (None,))


def _at(i, dx=0.0, t=None):
    """Good frame ``i`` (t = 0.1 i s: 10 Hz) with its pose moved ``dx`` m along x."""
    f = _good(i)
    f.timestamp = 0.1 * i if t is None else t
    f.T_world_cam = f.T_world_cam.copy()
    f.T_world_cam[0, 3] += dx
    return f


@pytest.mark.parametrize("n_off", [1, 3, 9])
def test_a_live_pose_glitch_out_and_back_is_skipped_and_changes_nothing(n_off):
    """A pose that comes with the frames (a live camera's, the link's LOCAL_POSITION_NED, a ROS bag's tf)
    4 m off for 1, 3 or 9 frames at 10 Hz (a glitch: 40 m/s, twice io.max_pose_speed_mps), then back (was
    fused 4 m off, moving the evidence and the committed site, **fixed**): those frames are skipped
    naming the jump, nothing changes, the frames after are fused as without them."""
    frames = (
        [_at(i) for i in range(3)] + [_at(3 + k, 4.0) for k in range(n_off)] + [_at(3 + n_off + k) for k in range(3)]
    )
    p, clean = SitePipeline(Config()), SitePipeline(Config())
    said = _run(p, frames[:3])
    before = _state(p)
    said += _run(p, frames[3 : 3 + n_off])
    _same(before, _state(p))
    said += _run(p, frames[3 + n_off :])
    assert said[:3] == ["ok"] * 3 and said[3 + n_off :] == ["ok"] * 3
    assert "4.00 m from frame 2's" in said[3] and "faster than io.max_pose_speed_mps = 20 m/s" in said[3]
    assert all("still 4.00 m off frame 2's" in s for s in said[4 : 3 + n_off])
    _run(clean, frames[:3] + frames[3 + n_off :])
    _same(_state(clean), _state(p))


def test_a_live_pose_jump_that_stays_is_a_reset_and_a_source_error():
    """The pose jumps 4 m and stays (an EKF origin or lane change, a motion-capture re-zero): the frames
    are skipped, and once it has stayed POSE_RESET_S (1 s) a SourceError names the jump: the map made
    before it cannot be placed in the new frame (the companion's failsafe holds and stops)."""
    from evland3d.errors import SourceError

    p = SitePipeline(Config())
    assert _run(p, [_at(i) for i in range(3)]) == ["ok"] * 3
    said = _run(p, [_at(i, 4.0) for i in range(3, 12)])  # 0.8 s off: still skipped, never fused
    assert all("4.00 m" in s for s in said)
    with pytest.raises(SourceError, match=r"pose jumped 4\.00 m at frame 3 and stayed off for 1\.0 s"):
        p.step(_at(13, 4.0))


@pytest.mark.parametrize(
    "what, frames",
    [
        ("15 m/s flight", [_at(i, 1.5 * i) for i in range(6)]),
        ("2 m in 0.1 s (20 m/s + 0.1 m)", [_at(0), _at(1, 2.09)]),
        ("4 m after 0.3 s without frames", [_at(0), _at(3, 4.0)]),
        ("a repeated timestamp (the freshness rule's)", [_at(0), _at(1, 4.0, t=0.0)]),
    ],
)
def test_plausible_live_pose_steps_are_fused(what, frames):
    """Controls: fast but plausible motion, a step within the bound, a gap of frames, what another rule
    owns: every frame fused."""
    assert _run(SitePipeline(Config()), frames) == ["ok"] * len(frames), what


SAMPLE = Path(__file__).resolve().parent.parent / "sample_clouds" / "floor_boxes_tum"


def _sample_frames(n):
    from evland3d.io.registry import open_source

    reader = open_source(str(SAMPLE), load_color=True)
    try:
        return list(reader.frames(n))
    finally:
        reader.close()


@pytest.mark.parametrize(
    "color, says",
    [
        (lambda c: c[::10, ::10], "its colour image is 64x48x3, the depth 640x480"),  # another resolution
        (lambda c: c[:, :, 0], "its colour image is 640x480, the depth 640x480"),  # one channel
        (lambda c: np.dstack([c, c[:, :, :1]]), "its colour image is 640x480x4"),  # RGBA
    ],
    ids=["64x48", "gray", "rgba"],
)
def test_a_colour_image_not_registered_to_the_depth_is_refused_before_any_state(color, says):
    """Colour of another size than the depth (a colour stream not aligned to it) crashed `onboard` at the
    first lock-on after the commit ("depth (480, 640) and mask (48, 64) differ in shape", exit 1, hostile
    pass h7 4). The frame is now refused naming both sizes, before it touches the grid; the colour of the
    depth's size is fused."""
    frames = _sample_frames(3)
    p = SitePipeline(Config())
    p.step(frames[0])
    before = _state(p)
    bad = frames[1]
    bad.color = color(bad.color)
    with pytest.raises(FrameError, match="frame 1: " + says) as err:
        p.step(bad)
    assert "registered to the depth" in str(err.value)
    _same(before, _state(p))
    p.step(frames[2])  # the colour of the depth's size: fused


def test_onboard_on_colour_of_another_size_is_one_line_exit_2_and_commands_nothing(tmp_path, capsys):
    import shutil

    import cv2

    from evland3d.cli import main

    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    for f in (rec / "rgb").iterdir():
        cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (64, 48)))
    log = tmp_path / "onboard.jsonl"
    assert main(["onboard", "--source", str(rec), "--dry-run", "--log", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "its colour image is 64x48x3, the depth 640x480" in err[0], err
    assert not log.exists()  # refused at open (h19), before the log is started: nothing commanded
