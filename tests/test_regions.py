import numpy as np
import pytest

from evland3d.assessment.regions import find_candidates, inscribed_radius_map
from evland3d.assessment.selection import select_site


@pytest.mark.parametrize("radius_m", [0.3, 0.55, 1.0, 2.0])
def test_inscribed_radius_of_a_disk_never_exceeds_truth(radius_m):
    res = 0.1
    n = 80
    c = (np.arange(n) + 0.5) * res - n * res / 2
    xx, yy = np.meshgrid(c, c)
    mask = xx ** 2 + yy ** 2 <= radius_m ** 2
    rho = inscribed_radius_map(mask, res).max()
    assert rho <= radius_m + 1e-9
    assert rho >= radius_m - 1.5 * res


def test_square_region_radius_and_centre():
    res = 0.1
    mask = np.zeros((60, 60), bool)
    mask[10:27, 20:37] = True                 # 1.7 m square
    rho = inscribed_radius_map(mask, res)
    assert rho.max() == pytest.approx(0.85, abs=1e-9)
    cands, labels = find_candidates(mask, np.where(mask, 0.9, 0.5), np.zeros(mask.shape), *(np.zeros(mask.shape),) * 3,
                                    origin_xy=np.array([-3.0, -3.0]), resolution_m=res, rho_min_m=0.55)
    assert len(cands) == 1 and cands[0].feasible
    assert cands[0].center_world[:2] == pytest.approx([-3 + 2.85, -3 + 1.85], abs=1e-9)
    assert cands[0].area_m2 == pytest.approx(17 * 17 * res * res)
    assert labels.max() == 1 and labels[15, 25] == 1


def test_region_at_the_window_border_is_bounded_by_the_border():
    mask = np.ones((20, 20), bool)
    # 2 m square; disk centres sit on cell centres, the best is 0.95 m from the nearest side
    assert inscribed_radius_map(mask, 0.1).max() == pytest.approx(0.95)


def test_constrained_map_prefers_feasible_over_higher_belief():
    res = 0.1
    mask = np.zeros((60, 60), bool)
    mask[5:13, 5:13] = True        # 0.8 m square: too small
    mask[30:50, 30:50] = True      # 2 m square: feasible
    belief = np.full(mask.shape, 0.5)
    belief[5:13, 5:13] = 0.99
    belief[30:50, 30:50] = 0.8
    z = np.zeros(mask.shape)
    cands, _ = find_candidates(mask, belief, z, z, z, z, np.zeros(2), res, 0.55)
    best, commit = select_site(cands, tau=0.75, enforce_feasibility=True)
    assert best.radius_m == pytest.approx(0.95) and commit
    best, commit = select_site(cands, tau=0.75, enforce_feasibility=False)
    assert best.radius_m == pytest.approx(0.35) and best.belief == pytest.approx(0.99)
    best, commit = select_site(cands, tau=0.95, enforce_feasibility=True)
    assert not commit
