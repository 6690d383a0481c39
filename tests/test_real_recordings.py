"""``evland3d process`` end to end on every real sensor recording in tests/data/real/.

Sources (see tests/data/real/README.md):
- the RealSense D435 bag (2 depth frames) and the repacked 3-frame PCL bag;
- the TUM / SUN RGB-D / NYU v2 single frames (Open3D test data, uint16 mm PNGs),
  written at test time into TUM folders with a camera.json;
- the PCL grabber sequence (3 frames, oblique view of a table) as a TUM folder;
- three organised PCL clouds, each as a single-file cloud source.

Then, on the grabber sequence: the dominant-plane gravity estimate agrees
across its 3 frames, levels the table, and ``process`` reports where its
gravity came from (plane, or an added accelerometer.txt).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from evland3d.cli import main
from evland3d.config import load_config
from evland3d.geometry import gravity
from evland3d.geometry.camera import backproject, transform_points
from evland3d.types import CameraIntrinsics

DATA = Path(__file__).parent / "data" / "real"
D435_BAG = DATA / "librealsense" / "single_depth_color_640x480.bag"
REPACKED_BAG = DATA / "pcl_grabber_sequence" / "grabber_sequence_repacked_rs.bag"
GRABBER_PNGS = [DATA / "pcl_grabber_sequence" / f"{i:04d}_depth_mm.png" for i in range(3)]
GRABBER_INTRINSICS = DATA / "pcl_grabber_sequence" / "intrinsics.json"
GRABBER_STAMPS = [0.0, 0.25, 0.5]
OPEN3D_DIR = DATA / "open3d_testdata"
PRIMESENSE_JSON = OPEN3D_DIR / "camera_primesense.json"
PCDS = {
    name: DATA / "pcl_test_clouds" / f"{name}.pcd"
    for name in ("milk_cartoon_all_small_clorox", "office1", "table_scene_mug_stereo_textured")
}

#: the grabber sequence's camera (PCL intrinsics XML; fx=fy=525, c=320,240)
GRABBER_K = CameraIntrinsics(640, 480, 525.0, 525.0, 320.0, 240.0)
G = 9.81
INLIER_M = 0.03  # a point is on the table plane within this distance


# --------------------------------------------------------------------------- #
# Building TUM folders from the real frames
# --------------------------------------------------------------------------- #


def _camera_json(
    path: Path, width: int, height: int, fx: float, fy: float, cx: float, cy: float, depth_scale: float
) -> None:
    """Open3D PinholeCameraIntrinsic JSON (column-major intrinsic_matrix) + depth_scale."""
    path.write_text(
        json.dumps(
            {
                "width": width,
                "height": height,
                "intrinsic_matrix": [fx, 0.0, 0.0, 0.0, fy, 0.0, cx, cy, 1.0],
                "depth_scale": depth_scale,
            },
            indent=1,
        )
    )


def _tum_folder(root: Path, pngs: list[Path], stamps: list[float]) -> Path:
    """depth/ + depth.txt for ``pngs`` at ``stamps`` (camera.json is written by the caller)."""
    (root / "depth").mkdir(parents=True)
    lines = ["# depth maps (uint16, value / depth_scale = metres)", "# timestamp filename"]
    for png, t in zip(pngs, stamps):
        shutil.copyfile(png, root / "depth" / png.name)
        lines.append(f"{t:.6f} depth/{png.name}")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    return root


def _open3d_frame_folder(root: Path, name: str) -> Path:
    """One Open3D test frame (TUM / SUN / NYU, as uint16 mm) as a TUM folder, primesense intrinsics."""
    _tum_folder(root, [OPEN3D_DIR / f"{name}_depth_mm.png"], [0.0])
    cam = json.loads(PRIMESENSE_JSON.read_text())
    K = cam["intrinsic_matrix"]  # column-major
    _camera_json(root / "camera.json", cam["width"], cam["height"], K[0], K[4], K[6], K[7], 1000.0)
    return root


def _grabber_folder(root: Path) -> Path:
    """The 3 PCL grabber frames as a TUM folder at 0.0, 0.25, 0.5 s (4 Hz: rate_hz 10 thins nothing)."""
    _tum_folder(root, GRABBER_PNGS, GRABBER_STAMPS)
    k = json.loads(GRABBER_INTRINSICS.read_text())
    _camera_json(root / "camera.json", k["width"], k["height"], k["fx"], k["fy"], k["cx"], k["cy"], k["depth_scale"])
    return root


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sources")
    src = {"d435_bag": D435_BAG, "repacked_bag": REPACKED_BAG, "grabber_tum": _grabber_folder(base / "grabber_tum")}
    for name in ("TUM", "SUN", "NYU"):
        src[f"open3d_{name}"] = _open3d_frame_folder(base / f"open3d_{name}", name)
    for name, pcd in PCDS.items():
        src[f"pcd_{name}"] = pcd
    return src


#: source -> (depth frames in it, does it hold depth images (gravity from the plane)?)
EXPECTED = {
    "d435_bag": (2, True),
    "repacked_bag": (3, True),
    "grabber_tum": (3, True),
    "open3d_TUM": (1, True),
    "open3d_SUN": (1, True),
    "open3d_NYU": (1, True),
    "pcd_milk_cartoon_all_small_clorox": (1, False),
    "pcd_office1": (1, False),
    "pcd_table_scene_mug_stereo_textured": (1, False),
}


def _process(source: Path, out: Path, *extra: str) -> int:
    return main(["process", str(source), "--out", str(out), "--no-progress", *extra])


def _frames(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def runs(sources, tmp_path_factory) -> dict[str, tuple[int, Path]]:
    """Every source processed once: name -> (exit code, output folder)."""
    base = tmp_path_factory.mktemp("runs")
    done = {}
    for name, src in sources.items():
        out = base / name
        done[name] = (_process(src, out), out)
    return done


# --------------------------------------------------------------------------- #
# 1. process runs to the end on every real recording
# --------------------------------------------------------------------------- #


def test_every_real_recording_is_covered(sources):
    assert set(sources) == set(EXPECTED)
    for name, src in sources.items():
        assert src.exists(), name


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_process_real_recording(runs, name):
    rc, out = runs[name]
    n_frames, has_depth = EXPECTED[name]
    assert rc == 0
    for f in ("decision.json", "frames.jsonl", "config.yaml", "belief.npz"):
        assert (out / f).is_file(), f

    decision = json.loads((out / "decision.json").read_text())
    assert decision["status"] in ("selected", "no_site")
    assert decision["frames_processed"] == n_frames
    assert decision.get("frames_skipped", 0) == 0
    assert decision.get("frames_thinned", 0) == 0
    if decision["status"] == "no_site":
        assert decision["site"] is None and decision["frame_index"] is None and decision["timestamp"] is None
    else:
        assert 0 <= decision["frame_index"] < n_frames
        site = decision["site"]
        assert len(site["center_world"]) == 3 and np.all(np.isfinite(site["center_world"]))
        assert site["radius_m"] > 0 and 0.0 <= site["belief"] <= 1.0

    lines = _frames(out)
    assert [ln["frame_index"] for ln in lines] == list(range(n_frames))
    for ln in lines:
        assert ln["skipped"] is False, ln.get("error")
        assert ln["n_points"] > 1000
        assert ln["latency_ms"]["total"] >= 0
        if has_depth:  # no pose, no IMU in any of these: gravity from the dominant plane
            assert ln["gravity_source"] == "ransac_plane"

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["rate_hz"] == 10.0
    with np.load(out / "belief.npz") as grid:
        assert {"belief", "height", "origin_xy", "resolution_m"} <= set(grid.files)
        b = grid["belief"]
        assert b.ndim == 2 and np.all((b >= 0) & (b <= 1))
        assert np.any(np.isfinite(grid["height"])), "nothing landed in the grid"


def test_repacked_bag_and_grabber_folder_see_the_same_points(runs):
    """The repacked bag holds the grabber PNGs' pixels with the same camera: same clouds."""
    bag = [ln["n_points"] for ln in _frames(runs["repacked_bag"][1])]
    tum = [ln["n_points"] for ln in _frames(runs["grabber_tum"][1])]
    assert bag == tum


# --------------------------------------------------------------------------- #
# 2. gravity from the table plane of the oblique PCL grabber sequence
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def grabber_planes():
    """Per frame: (camera-frame points, unit normal, offset, inlier share) of the dominant plane.

    Back-projected as SitePipeline does (the config's pixel_stride and range
    limits), RANSAC with the default config's gravity settings and seed 0.
    """
    cfg = load_config(None, [])
    g, c = cfg.gravity, cfg.cloud
    planes = []
    for png in GRABBER_PNGS:
        raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (480, 640)
        pts = backproject(raw.astype(np.float32) / 1000.0, GRABBER_K, c.pixel_stride, c.min_range_m, c.max_range_m)
        n, d, share = gravity.dominant_plane(pts, g.voxel_m, g.ransac_distance_m, g.ransac_iterations, 0)
        planes.append((pts, n, d, share))
    return planes


def test_grabber_table_plane_is_the_oblique_table(grabber_planes):
    for _, n, d, share in grabber_planes:
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-9)
        assert d > 0  # camera on the normal's side
        assert 0.5 < d < 1.0  # camera about 0.7 m above the table
        assert share > 0.6  # the table fills most of the view
        assert n[1] < -0.5 and n[2] < -0.5  # up is image-up and back towards the camera
        tilt_from_axis = np.degrees(np.arccos(abs(n[2])))
        assert 35.0 < tilt_from_axis < 55.0  # "tilts about 45 deg from the optical axis"


def test_grabber_gravity_agrees_across_frames(grabber_planes):
    normals = [n for _, n, _, _ in grabber_planes]
    tilts = [gravity.tilt_deg(normals[a], normals[b]) for a in range(3) for b in range(a + 1, 3)]
    assert max(tilts) < 1.0, f"pairwise tilts {tilts} deg"


@pytest.mark.parametrize("k", range(3))
def test_grabber_table_is_level_after_alignment(grabber_planes, k):
    pts, n, d, _ = grabber_planes[k]
    pts = pts.astype(np.float64)
    on_plane = np.abs(pts @ n + d) < INLIER_M
    assert on_plane.sum() > 10000
    T = gravity.gravity_pose(n, height_m=d)
    z = transform_points(T, pts[on_plane])[:, 2]
    p5, p50, p95 = np.percentile(z, [5, 50, 95])
    assert p95 - p5 < 0.02, f"table spread {100 * (p95 - p5):.2f} cm"
    assert abs(p50) < 0.01  # the table is at world z = 0
    # the camera sits d above it, and world +z points from the table towards it
    assert T[2, 3] == pytest.approx(d)


# --------------------------------------------------------------------------- #
# 3. where process took gravity from: plane, or accelerometer.txt
# --------------------------------------------------------------------------- #


def test_grabber_run_takes_gravity_from_the_plane(runs):
    lines = _frames(runs["grabber_tum"][1])
    assert len(lines) == 3
    assert [ln["gravity_source"] for ln in lines] == ["ransac_plane"] * 3


def test_grabber_run_with_accelerometer_takes_gravity_from_it(tmp_path, runs, grabber_planes):
    _, n0, d0, _ = grabber_planes[0]
    folder = _grabber_folder(tmp_path / "grabber_acc")
    f = G * n0  # specific force of a still camera: +g along up, camera frame
    (folder / "accelerometer.txt").write_text(
        "# timestamp ax ay az\n" + "".join(f"{t:.6f} {f[0]:.9f} {f[1]:.9f} {f[2]:.9f}\n" for t in GRABBER_STAMPS)
    )
    out = tmp_path / "out"
    assert _process(folder, out) == 0
    lines = _frames(out)
    assert [ln["frame_index"] for ln in lines] == [0, 1, 2]
    assert [ln["gravity_source"] for ln in lines] == ["accelerometer"] * 3

    # Same up vector as the plane run's (static pose from frame 0), but the
    # accelerometer gives no height: the whole height map sits d0 lower.
    with np.load(runs["grabber_tum"][1] / "belief.npz") as a, np.load(out / "belief.npz") as b:
        np.testing.assert_allclose(a["origin_xy"], b["origin_xy"], atol=1e-9)
        ha, hb = a["height"], b["height"]
        seen = np.isfinite(ha)
        assert seen.sum() > 50
        assert np.array_equal(seen, np.isfinite(hb))
        np.testing.assert_allclose(hb[seen], ha[seen] - d0, atol=2e-3)
