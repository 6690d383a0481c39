"""The peer baselines on hand-known cases: the PX4 safe_landing_planner port and the elevation-map baseline."""

from __future__ import annotations

import numpy as np

from evland3d.assessment.elevation_map import ElevationMapBaseline, ElevationMapParams, fuse_points, traversability
from evland3d.assessment.px4_slp import Px4SafeLandingPlanner, Px4SlpParams, land_mask
from evland3d.config import CloudConfig, load_config


def _lattice(size_m: float, height_fn, spacing_m: float = 0.02) -> np.ndarray:
    """(N, 3) points on a square lattice centred on the origin, z = height_fn(x, y), exact (no noise)."""
    c = np.arange(-size_m / 2 + spacing_m / 2, size_m / 2, spacing_m)
    x, y = np.meshgrid(c, c)
    return np.stack((x.ravel(), y.ravel(), height_fn(x, y).ravel()), axis=1)


def test_px4_port_mean_difference_test_fires_at_a_step_between_two_flat_cells():
    """Two flat halves 0.3 m apart (a step along x = 0), exact points, no history (alpha 0).

    Every cell is land by its own statistics: >= 100 points, std 0. With a 3x3 neighbourhood
    (smoothing_size 1) a cell beside the step has 3 neighbours whose mean differs by 0.3 m >
    mean_diff_thr 0.1; max_n_mean_diff_cells 2 rejects it, 3 keeps it. Two cells from the step: 0.
    """
    pts = _lattice(5.0, lambda x, y: np.where(x >= 0.0, 0.3, 0.0))
    common = dict(grid_size_m=5.0, alpha=0.0, smoothing_size=1, min_n_land_cells=0, mean_diff_thr_m=0.1)
    strict = Px4SafeLandingPlanner(Px4SlpParams(max_n_mean_diff_cells=2, **common), cloud=CloudConfig())
    loose = Px4SafeLandingPlanner(Px4SlpParams(max_n_mean_diff_cells=3, **common), cloud=CloudConfig())
    for slp in (strict, loose):
        slp.update_points(pts, np.zeros(2))
    n = strict.n  # 20 cells of 0.25 m; x = 0 is the border of columns 9 | 10
    assert (strict.count[1:-1, 1:-1] >= 100).all() and np.allclose(strict.var, 0.0, atol=1e-12)
    row = n // 2
    assert strict.land[row, 9] == False and strict.land[row, 10] == False  # beside the step: rejected
    assert strict.land[row, 8] and strict.land[row, 11]  # one cell further: land
    assert loose.land[row, 9] and loose.land[row, 10]  # 3 <= 3: the test lets it through


def test_px4_port_defaults_reject_a_small_plateau_but_not_a_straight_step():
    """Published defaults (11x11 window, max 70 differing cells), no history (alpha 0).

    On a 1 m square plateau (4x4 cells, 0.3 m high) each plateau cell sees 121 - 16 = 105 > 70
    neighbours lower by more than 0.1 m: rejected. Beside a straight step a cell sees 55 or 66 (<= 70):
    kept, so with the defaults the test only fires where the different cells are the majority.
    """
    plateau = _lattice(10.0, lambda x, y: np.where((np.abs(x) < 0.5) & (np.abs(y) < 0.5), 0.3, 0.0))
    step = _lattice(10.0, lambda x, y: np.where(x >= 0.0, 0.3, 0.0))
    a = Px4SafeLandingPlanner(Px4SlpParams(alpha=0.0), cloud=CloudConfig())
    b = Px4SafeLandingPlanner(Px4SlpParams(alpha=0.0), cloud=CloudConfig())
    a.update_points(plateau, np.zeros(2))
    b.update_points(step, np.zeros(2))
    c = a.n // 2  # 40 cells; the plateau is rows/cols 18..21
    assert not a.land[18:22, 18:22].any()
    assert a.land[c, 12] and a.land[c, 27]  # flat ground 1.5 m away
    assert b.land[c, 19] and b.land[c, 20]  # the two cells beside the straight step


def test_px4_port_needs_the_loiter_window_and_a_full_circular_patch():
    """Flat ground everywhere: nothing before 21 grids, then the patch under the vehicle (mask radius 6.5 cells)."""
    slp = Px4SafeLandingPlanner(Px4SlpParams(), cloud=CloudConfig())
    pts = _lattice(10.0, lambda x, y: np.zeros_like(x))
    n_can_land = []
    for _k in range(21):
        slp.update_points(pts, np.zeros(2))
        n_can_land.append(int((slp.hysteresis > 0.4).sum()))
    assert n_can_land[3] == 0 and n_can_land[4] > 0  # 1 - 0.9^5 = 0.41 > can_land_thr 0.4 after 5 grids
    assert slp.evaluate_grid() == (slp.n // 2, slp.n // 2)
    m = land_mask(6)
    assert m.shape == (13, 13) and m[6, 0] and not m[0, 0] and m.sum() == 137


def test_elevation_map_kalman_fusion_gate_and_clean():
    """ElevationMap::add on one cell: fusion inside the Mahalanobis gate, multi-height noise outside, clamp."""
    p = ElevationMapParams()
    h, var = np.full(1, np.nan), np.full(1, np.nan)
    # two points of variance 1e-4: the second fuses to the mean, variance halves
    fuse_points(h, var, np.array([0, 0]), np.array([0.0, 0.01]), np.array([1e-4, 1e-4]), p)
    assert np.isclose(h[0], 0.005) and np.isclose(var[0], 5e-5)
    # a point 0.5 m higher: Mahalanobis 70 > 2.5, the height stays, the variance grows by 0.003^2
    fuse_points(h, var, np.array([0]), np.array([0.5]), np.array([1e-4]), p)
    assert np.isclose(h[0], 0.005) and np.isclose(var[0], 5e-5 + 9e-6)
    # many consistent points: the variance is clamped at min_variance (0.003^2), not below
    fuse_points(h, var, np.zeros(50, int), np.full(50, 0.005), np.full(50, 1e-4), p)
    assert np.isclose(var[0], 0.003**2)
    # a cell whose variance ends above max_variance (0.03^2) is cleared
    h2, v2 = np.full(1, np.nan), np.full(1, np.nan)
    fuse_points(h2, v2, np.array([0]), np.array([0.0]), np.array([0.05**2]), p)
    assert np.isnan(h2[0]) and np.isnan(v2[0])


def test_elevation_map_traversability_sees_slope_and_step_and_the_footprint_keeps_off_them():
    p = ElevationMapParams()
    n = 60
    yy, xx = np.mgrid[0:n, 0:n] * p.resolution_m
    ramp = np.tan(np.radians(20.0)) * xx  # a 20 deg ramp: slope filter fails everywhere
    t = traversability(ramp, p)
    assert np.nanmedian(t["slope_deg"]) > 19.0 and not t["passes"][2:-2, 2:-2].any()
    flat_step = np.where(xx >= 3.0, 0.1, 0.0)  # flat, with a 0.1 m step at x = 3 m
    t = traversability(flat_step, p)
    col = int(round(3.0 / p.resolution_m))
    assert not t["passes"][5:-5, col - 1 : col + 1].any()  # the cells on both sides of the step fail
    assert t["passes"][5:-5, 5 : col - 2].all()  # flat floor passes
    em = ElevationMapBaseline.from_config(load_config(None, ["baselines.elevation_map.length_m=6.0"]))
    em.origin_xy = np.zeros(2)
    em.h = flat_step
    site, n_ok = em.select(np.array([3.0, 3.0]))
    assert site is not None and n_ok > 0
    r = em.vehicle_radius_m + p.footprint_offset_m
    assert abs(site.center_world[0] - 3.0) >= r - p.resolution_m  # the footprint does not reach the step


def test_baseline_keys_set_in_the_config_change_the_baselines_decisions():
    """``--set baselines.*`` reaches each baseline through ``from_config`` (as the evaluation builds them)."""
    step = _lattice(5.0, lambda x, y: np.where(x >= 0.0, 0.3, 0.0))
    common = [
        "baselines.px4_slp.grid_size_m=5.0",
        "baselines.px4_slp.alpha=0.0",
        "baselines.px4_slp.smoothing_size=1",
        "baselines.px4_slp.min_n_land_cells=0",
    ]
    land = {}
    for n_diff in (2, 3):
        slp = Px4SafeLandingPlanner.from_config(
            load_config(None, [*common, f"baselines.px4_slp.max_n_mean_diff_cells={n_diff}"])
        )
        slp.update_points(step, np.zeros(2))
        land[n_diff] = slp.land[slp.n // 2, 9]  # beside the 0.3 m step: 3 neighbours differ
    assert land == {2: False, 3: True}
    # a 12 deg ramp (no roughness, 4.3 cm step over the 0.2 m window) fails the default 10 deg slope limit only
    ramp = np.tan(np.radians(12.0)) * np.mgrid[0:60, 0:60][1] * 0.1
    passes = {}
    for crit in ("10", "15"):
        em = ElevationMapBaseline.from_config(load_config(None, [f"baselines.elevation_map.slope_critical_deg={crit}"]))
        passes[crit] = bool(traversability(ramp, em.p)["passes"][5:-5, 5:-5].all())
    assert passes == {"10": False, "15": True}
