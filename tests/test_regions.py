import numpy as np
import pytest

from evland3d.assessment.regions import find_candidates, inscribed_radius_map
from evland3d.assessment.selection import select_site


def _true_clearance_cells(mask, iy, ix):
    """Exact distance (cells) from a cell centre to the nearest outside square, brute force."""
    padded = np.pad(mask, 1, constant_values=False)
    oy, ox = np.nonzero(~padded)
    dy = np.maximum(np.abs(oy - (iy + 1)) - 0.5, 0)
    dx = np.maximum(np.abs(ox - (ix + 1)) - 0.5, 0)
    return np.sqrt(dx * dx + dy * dy).min()


def test_inscribed_radius_never_exceeds_exact_clearance_on_random_masks():
    rng = np.random.default_rng(0)
    for _ in range(20):
        mask = rng.random((15, 15)) > 0.15
        rho = inscribed_radius_map(mask, 1.0)
        for iy, ix in zip(*np.nonzero(mask)):
            true = _true_clearance_cells(mask, iy, ix)
            assert rho[iy, ix] <= true + 1e-9
            assert rho[iy, ix] >= true - 0.21


def test_diagonal_notch_is_not_overestimated():
    mask = np.ones((9, 9), bool)
    mask[3, 3] = False  # diagonal neighbour of (4, 4)
    assert inscribed_radius_map(mask, 1.0)[4, 4] <= np.sqrt(2) - 0.5 - 0.2  # exact: 0.707 cells


@pytest.mark.parametrize("radius_m", [0.3, 0.55, 1.0, 2.0])
def test_inscribed_radius_of_a_disk_never_exceeds_truth(radius_m):
    res = 0.1
    n = 80
    c = (np.arange(n) + 0.5) * res - n * res / 2
    xx, yy = np.meshgrid(c, c)
    mask = xx**2 + yy**2 <= radius_m**2
    rho = inscribed_radius_map(mask, res).max()
    assert rho <= radius_m + 1e-9
    assert rho >= radius_m - 1.75 * res


def test_square_region_radius_and_centre():
    res = 0.1
    mask = np.zeros((60, 60), bool)
    mask[10:27, 20:37] = True  # 1.7 m square
    rho = inscribed_radius_map(mask, res)
    assert rho.max() == pytest.approx((9 - np.sqrt(0.5)) * res)  # exact clearance: 0.85 m
    cands, labels = find_candidates(
        mask,
        np.where(mask, 0.9, 0.5),
        np.zeros(mask.shape),
        *(np.zeros(mask.shape),) * 3,
        origin_xy=np.array([-3.0, -3.0]),
        resolution_m=res,
        rho_min_m=0.55,
    )
    assert len(cands) == 1 and cands[0].feasible
    assert cands[0].center_world[:2] == pytest.approx([-3 + 2.85, -3 + 1.85], abs=1e-9)
    assert cands[0].area_m2 == pytest.approx(17 * 17 * res * res)
    assert labels.max() == 1 and labels[15, 25] == 1


def test_region_at_the_window_border_is_bounded_by_the_border():
    mask = np.ones((20, 20), bool)
    # 2 m square; the best cell centre is 0.95 m from the nearest side (bound: 0.929)
    assert inscribed_radius_map(mask, 0.1).max() == pytest.approx((10 - np.sqrt(0.5)) * 0.1)


def test_constrained_map_prefers_feasible_over_higher_belief():
    res = 0.1
    mask = np.zeros((60, 60), bool)
    mask[5:13, 5:13] = True  # 0.8 m square: too small
    mask[30:50, 30:50] = True  # 2 m square: feasible
    belief = np.full(mask.shape, 0.5)
    belief[5:13, 5:13] = 0.99
    belief[30:50, 30:50] = 0.8
    z = np.zeros(mask.shape)
    cands, _ = find_candidates(mask, belief, z, z, z, z, np.zeros(2), res, 0.55)
    best, commit = select_site(cands, tau=0.75, enforce_feasibility=True)
    assert best.radius_m == pytest.approx((10 - np.sqrt(0.5)) * res) and commit
    best, commit = select_site(cands, tau=0.75, enforce_feasibility=False)
    assert best.radius_m == pytest.approx((4 - np.sqrt(0.5)) * res) and best.belief == pytest.approx(0.99)
    best, commit = select_site(cands, tau=0.95, enforce_feasibility=True)
    assert not commit
