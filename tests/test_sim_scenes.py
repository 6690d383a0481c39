"""Built-in scenes, mesh-derived ground truth (height / clearance maps) and user mesh files."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from evland3d.errors import SourceError
from evland3d.sim import scenes
from evland3d.sim.depth_camera import D435_848, DepthCamera, NoiseModel, look_down_pose
from evland3d.sim.ground_truth import ClearanceMap, HeightMap, clearance_map, height_map, scene_ground_truth
from evland3d.sim.scenes.mesh import axis_box, grid_mesh
from evland3d.types import CameraIntrinsics

SMALL = CameraIntrinsics(212, 120, 106.0, 106.0, 106.0, 60.0)  # D435_848 / 4: same field of view
RHO_MIN = 0.55
TOL = 0.02


def _floor(half: float = 5.0) -> o3d.geometry.TriangleMesh:
    return grid_mesh(np.array([-half, half]), np.array([-half, half]), np.zeros((2, 2)))


def _gt(mesh, extent) -> tuple[HeightMap, ClearanceMap]:
    hm = height_map(mesh, extent, 0.02)
    return hm, clearance_map(hm)


# ---------------------------------------------------------------------------
# ground truth on known shapes


@pytest.fixture(scope="module")
def box_on_floor():
    mesh = _floor(5.0) + axis_box(-1.0, -1.0, 1.0, 1.0, 0.0, 0.3)
    return _gt(mesh, (-5.0, -5.0, 5.0, 5.0))


def test_box_top_and_open_floor_clearance(box_on_floor):
    hm, cm = box_on_floor
    assert hm.z.shape == (500, 500) and cm.clearance_m.shape == (500, 500)
    assert hm.at(0.0, 0.0) == pytest.approx(0.3, abs=1e-5) and hm.at(3.0, 0.0) == pytest.approx(0.0, abs=1e-5)
    assert cm.at(0.0, 0.0) == pytest.approx(1.0, abs=TOL)  # 2 m box top: 1 m to its edge
    assert cm.at(0.5, 0.2) == pytest.approx(0.5, abs=TOL)
    for x, y in ((2.5, 0.0), (0.0, -2.5), (-2.5, 0.3)):  # open floor, 1.5 m from the box edge
        assert cm.at(x, y) == pytest.approx(1.5, abs=TOL)
    assert cm.at(1.6, 1.6) == pytest.approx(np.hypot(0.6, 0.6), abs=TOL)  # nearest point: the box corner
    assert cm.at(1.03, 0.0) < 0.05 and cm.at(0.97, 0.0) < 0.05  # both sides of the step
    assert cm.plateau[250, 250] != cm.plateau[250, 400]  # box top and floor: separate plateaus
    assert cm.at(9.0, 9.0) != cm.at(9.0, 9.0)  # NaN outside the grid


def test_ramp_is_never_flat_and_gentle_slope_is():
    steep = scenes.ramp(20.0, extent_m=4.0)
    hm, cm = _gt(steep.mesh, steep.regions["extent"])
    assert np.all(cm.clearance_m == 0.0) and not cm.flat.any()
    assert np.nanmedian(cm.slope_deg) == pytest.approx(20.0, abs=0.1)
    gentle = scenes.ramp(5.0, extent_m=4.0)
    _, cm = _gt(gentle.mesh, gentle.regions["extent"])
    assert cm.flat.all()
    assert cm.at(0.0, 0.0) == pytest.approx(2.0, abs=TOL)  # limited by the map border only


def test_pit_is_not_flat_and_bounds_the_floor():
    scene = scenes.floor_with_pit(extent_m=6.0, pit=(-1.0, -1.0, 1.0, 1.0))
    hm, cm = _gt(scene.mesh, scene.regions["extent"])
    assert np.isnan(hm.at(0.0, 0.0)) and cm.at(0.0, 0.0) == 0.0
    assert cm.at(1.75, 0.0) == pytest.approx(0.75, abs=TOL)  # 0.75 m to the rim, 1.25 m to the border
    assert scene.ground_height(0.0, 0.0) != scene.ground_height(0.0, 0.0)  # NaN: no surface


def test_small_step_within_tolerance_does_not_split_the_floor():
    mesh = _floor(5.0) + axis_box(-1.0, -1.0, 1.0, 1.0, 0.0, 0.03)
    _, cm = _gt(mesh, (-5.0, -5.0, 5.0, 5.0))
    assert cm.at(0.0, 0.0) == pytest.approx(5.0, abs=TOL)  # one plateau up to the border


@pytest.mark.slow
def test_maps_round_trip_and_ground_height(tmp_path, box_on_floor):
    hm, cm = box_on_floor
    cm.save_npz(tmp_path / "c.npz")
    hm.save_npz(tmp_path / "h.npz")
    cm2 = ClearanceMap.load_npz(tmp_path / "c.npz")
    hm2 = HeightMap.load_npz(tmp_path / "h.npz")
    assert cm2.origin_xy == cm.origin_xy and cm2.resolution_m == cm.resolution_m
    np.testing.assert_array_equal(cm2.clearance_m, cm.clearance_m)
    np.testing.assert_array_equal(cm2.plateau, cm.plateau)
    np.testing.assert_array_equal(hm2.z, hm.z)
    assert cm2.at(0.0, 0.0) == cm.at(0.0, 0.0)

    scene = scenes.Scene(
        "box", _floor(5.0) + axis_box(-1.0, -1.0, 1.0, 1.0, 0.0, 0.3), [], [], {"extent": (-5.0, -5.0, 5.0, 5.0)}
    )
    assert scene.ground_height(0.0, 0.0) == pytest.approx(0.3, abs=1e-5)
    assert scene.ground_height(3.0, 0.0) == pytest.approx(0.0, abs=1e-5)
    assert scene.ground_height(1.2, 0.0, radius_m=0.3) == pytest.approx(0.3, abs=1e-5)  # footprint over the edge
    np.testing.assert_allclose(scene.ground_height(np.array([0.0, 3.0]), np.array([0.0, 0.0])), [0.3, 0.0], atol=1e-5)
    a = scene_ground_truth(scene)
    assert (
        scene_ground_truth(scene)[1] is a[1] and scene_ground_truth(scene, 0.05)[1] is not a[1]
    )  # cached per resolution


# ---------------------------------------------------------------------------
# built-in scenes


NAMES = [
    "flat_floor_with_boxes",
    "rough_field",
    "ramp",
    "floor_with_pit",
    "warehouse",
    "rubble",
    "crates",
    "open_clutter",
]
FEASIBLE = ["warehouse", "rubble", "crates", "open_clutter"]
_built: dict = {}


def _scene(name: str, seed: int = 0):
    key = (name, seed)
    if key not in _built:
        _built[key] = scenes.build_scene(name, seed)
    return _built[key]


def test_registry_holds_every_scene():
    assert set(NAMES) <= set(scenes.SCENE_BUILDERS)
    with pytest.raises(KeyError):
        scenes.build_scene("no_such_scene")


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_scene_builds_deterministically_renders_and_has_ground_truth(name):
    scene = _scene(name, 0)
    again = scenes.build_scene(name, 0)
    np.testing.assert_array_equal(np.asarray(scene.mesh.vertices), np.asarray(again.mesh.vertices))
    np.testing.assert_array_equal(np.asarray(scene.mesh.triangles), np.asarray(again.mesh.triangles))
    assert 0 < len(scene.mesh.triangles) < 300_000
    assert scene.regions["extent"] == (-7.0, -7.0, 7.0, 7.0)
    if name in FEASIBLE:
        assert scene.obstacles and scene.flat_tops
        other = scenes.build_scene(name, 1)
        assert not np.array_equal(np.asarray(other.mesh.vertices)[-50:], np.asarray(scene.mesh.vertices)[-50:])
    frame = DepthCamera(SMALL, NoiseModel.none()).render(scene, look_down_pose(0.0, 0.0, 4.5))
    assert (frame.depth_m > 0).mean() > 0.5
    hm, cm = scene.ground_truth()
    assert hm.z.shape == (700, 700) and np.isfinite(hm.z).mean() > 0.9
    assert np.isfinite(cm.clearance_m).all() and (cm.clearance_m >= 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", FEASIBLE)
def test_scene_has_a_feasible_site(name, seed):
    scene = _scene(name, seed)
    _, cm = scene.ground_truth()
    x0, y0, x1, y1 = scene.regions["extent"]
    xs, ys = cm.cell_centers()
    inside = ((xs >= x0) & (xs <= x1))[None, :] & ((ys >= y0) & (ys <= y1))[:, None]
    assert (cm.feasible(RHO_MIN) & inside).any()


@pytest.mark.parametrize("seed", [0, 1])
def test_warehouse_camera_in_the_bay_sees_a_feasible_site_and_decoys(seed):
    scene = _scene("warehouse", seed)
    _, cm = scene.ground_truth()
    fx0, fy0, fx1, fy1 = scene.regions["feasible"]
    cx, cy = 0.5 * (fx0 + fx1), 0.5 * (fy0 + fy1)
    assert np.hypot(cx, cy) < 3.0 and cm.at(cx, cy) >= 0.8
    # footprint of a D435 (848x480) 4.5 m above the floor at the origin
    hx, hy = 4.5 * D435_848.cx / D435_848.fx, 4.5 * D435_848.cy / D435_848.fy
    assert abs(cx) + 0.55 < hx and abs(cy) + 0.55 < hy
    in_view = [o for o in scene.obstacles if o.xmax > -hx and o.xmin < hx and o.ymax > -hy and o.ymin < hy]
    flat_in_view = [o for o in scene.flat_tops if o in in_view]
    assert len(in_view) >= 5 and flat_in_view
    decoy = flat_in_view[0]
    assert 0.0 < cm.at(*decoy.center) < RHO_MIN  # flat, but too small


@pytest.mark.parametrize("seed", [0, 1])
def test_rubble_only_the_cleared_patch_is_feasible(seed):
    scene = _scene("rubble", seed)
    _, cm = scene.ground_truth()
    labels, n = cm.feasible_regions(RHO_MIN)
    assert n == 1
    x0, y0, x1, y1 = scene.regions["cleared"]
    assert np.hypot(0.5 * (x0 + x1), 0.5 * (y0 + y1)) >= 2.5
    xs, ys = cm.cell_centers()
    iy, ix = np.nonzero(labels == 1)
    assert np.all((xs[ix] > x0) & (xs[ix] < x1) & (ys[iy] > y0) & (ys[iy] < y1))
    assert cm.clearance_m.max() > 0.85


@pytest.mark.parametrize("seed", [0, 1])
def test_crates_only_the_pallet_is_feasible(seed):
    scene = _scene("crates", seed)
    hm, cm = scene.ground_truth()
    labels, n = cm.feasible_regions(RHO_MIN)
    assert n == 1
    x0, y0, x1, y1 = scene.regions["pallet"]
    assert np.hypot(0.5 * (x0 + x1), 0.5 * (y0 + y1)) >= 1.5  # not at the origin
    xs, ys = cm.cell_centers()
    iy, ix = np.nonzero(labels == 1)
    assert np.all((xs[ix] > x0) & (xs[ix] < x1) & (ys[iy] > y0) & (ys[iy] < y1))
    assert cm.at(0.5 * (x0 + x1), 0.5 * (y0 + y1)) == pytest.approx(0.85, abs=TOL)
    assert hm.at(0.5 * (x0 + x1), 0.5 * (y0 + y1)) == pytest.approx(0.3, abs=1e-4)
    crates = scene.flat_tops[:-1]
    assert len(crates) >= 15 and all(0.6 <= c.xmax - c.xmin <= 0.9 for c in crates)
    assert all(cm.at(*c.center) < RHO_MIN for c in crates)


# ---------------------------------------------------------------------------
# user mesh files


def _bad_files(tmp_path):
    (tmp_path / "text.ply").write_text("this is not a mesh\njust text\n")
    (tmp_path / "cloud.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    (tmp_path / "empty.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "empty.obj").write_text("# no vertices, no faces\n")
    (tmp_path / "zero.stl").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("hello\n")
    return {
        "missing.ply": "no such",
        "text.ply": "not a PLY",
        "cloud.ply": "point cloud",
        "empty.ply": "empty mesh",
        "empty.obj": "no triangles",
        "zero.stl": "empty file",
        "notes.txt": "unsupported",
    }


def test_bad_mesh_files_raise_source_error_naming_the_file(tmp_path, capfd):
    for name, problem in _bad_files(tmp_path).items():
        path = tmp_path / name
        with pytest.raises(SourceError) as err:
            scenes.mesh_file_scene(path)
        msg = str(err.value)
        assert str(path) in msg and problem in msg and "\n" not in msg, msg
    with pytest.raises(SourceError, match="not a file"):
        scenes.mesh_file_scene(tmp_path)
    out, _ = capfd.readouterr()
    assert "Open3D WARNING" not in out


def test_mesh_file_scene_reads_a_good_mesh_and_gets_its_ground_truth(tmp_path):
    mesh = _floor(3.0) + axis_box(-1.0, -1.0, 1.0, 1.0, 0.0, 0.3)
    path = tmp_path / "world.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    scene = scenes.mesh_file_scene(path)
    assert scene.name == "world" and scene.regions["extent"] == pytest.approx((-3.0, -3.0, 3.0, 3.0))
    _, cm = scene.ground_truth()
    assert cm.at(0.0, 0.0) == pytest.approx(1.0, abs=TOL)


@pytest.mark.slow
def test_ground_truth_does_not_import_scenes():
    """The dependency goes one way: scenes -> ground_truth (no import circle)."""
    import subprocess
    import sys

    code = (
        "import sys, evland3d.sim.ground_truth; sys.exit(any(m.startswith('evland3d.sim.scenes') for m in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
