"""Persistent region ids: a region keeps its id while it lasts; splits and merges are told apart."""

import numpy as np
import pytest

from evland3d.assessment.region_tracking import RegionIdentities
from evland3d.assessment.regions import find_candidates
from evland3d.config import load_config
from evland3d.pipeline import SitePipeline
from evland3d.types import Frame


def _regions(tracker, mask, origin_xy=(0.0, 0.0), res=0.1):
    zeros = np.zeros(mask.shape)
    cands, labels = find_candidates(
        mask, np.where(mask, 0.9, 0.5), zeros, zeros, zeros, zeros, np.asarray(origin_xy, float), res, 0.3
    )
    return tracker.associate(cands, labels, np.asarray(origin_xy, float), res)


def test_growing_region_keeps_its_id_and_new_ones_are_born():
    tr = RegionIdentities()
    m = np.zeros((40, 40), bool)
    m[5:10, 5:10] = True
    c, ids, ev = _regions(tr, m)
    assert [x.region_id for x in c] == [1] and ev.born == [1]
    m[5:20, 5:25] = True  # grows
    m[30:35, 30:35] = True  # a second one appears
    c, ids, ev = _regions(tr, m)
    by_area = sorted(c, key=lambda x: -x.area_m2)
    assert by_area[0].region_id == 1 and by_area[1].region_id == 2
    assert ev.born == [2] and not ev.splits and not ev.merges and not ev.ended
    assert set(np.unique(ids)) == {0, 1, 2} and ids[10, 10] == 1 and ids[32, 32] == 2


def test_split_keeps_the_id_on_the_larger_piece_and_merge_keeps_the_larger_partner():
    tr = RegionIdentities()
    m = np.zeros((40, 40), bool)
    m[5:15, 2:38] = True
    _regions(tr, m)
    m[:, 25:27] = False  # an obstacle drops in: larger left, smaller right piece
    c, ids, ev = _regions(tr, m)
    assert ids[10, 10] == 1 and ids[10, 30] == 2
    assert ev.splits == [(2, 1)] and not ev.born and not ev.merges
    m[:, 25:27] = True
    m[5:15, 25:27] = True  # it goes: the pieces join again
    c, ids, ev = _regions(tr, m)
    assert len(c) == 1 and c[0].region_id == 1
    assert ev.merges == [(1, [2])] and not ev.ended
    c, ids, ev = _regions(tr, m)  # nothing happens: nothing logged
    assert c[0].region_id == 1 and ev.to_json() == {"born": [], "ended": [], "splits": [], "merges": []}


def test_ids_are_compared_in_world_coordinates_across_a_window_shift():
    tr = RegionIdentities()
    m = np.zeros((40, 40), bool)
    m[10:20, 10:20] = True
    m[25:30, 25:30] = True
    _, ids0, _ = _regions(tr, m, origin_xy=(0.0, 0.0))
    # the window moves +1.5 m in x and -0.7 m in y: the same world cells sit 15 columns left, 7 rows up
    m2 = np.zeros_like(m)
    m2[17:27, 0:5] = True  # the first region, half out of the window now
    m2[32:37, 10:15] = True  # the second, same place in the world
    c, ids, ev = _regions(tr, m2, origin_xy=(1.5, -0.7))
    assert ids[20, 2] == ids0[15, 15] and ids[34, 12] == ids0[27, 27]
    assert not ev.born and not ev.splits
    # a region that left the window ends; nothing is matched by mere grid-index coincidence
    m3 = np.zeros_like(m)
    m3[10:20, 10:20] = True
    _, _, ev = _regions(tr, m3, origin_xy=(10.0, 10.0))
    assert ev.born == [3] and ev.ended == [1, 2]


def _floor_frame(index, center_x, wall_x=None, seed=0, half_x=2.5, half_y=1.5, step_m=0.025):
    """A world-frame cloud of floor z = 0 seen around (center_x, 0), with an optional 0.4 m wall across y."""
    rng = np.random.default_rng(seed + index)
    xs = np.arange(center_x - half_x, center_x + half_x, step_m)
    ys = np.arange(-half_y, half_y, step_m)
    xx, yy = np.meshgrid(xs, ys)
    zz = rng.normal(0.0, 0.003, xx.shape)
    if wall_x is not None:
        zz[np.abs(xx - wall_x) < 0.2] = 0.5
    pts = np.column_stack((xx.ravel(), yy.ravel(), zz.ravel()))
    return Frame(index=index, timestamp=0.1 * index, source="synthetic", points=pts, points_frame="world")


@pytest.mark.parametrize("temporal", [True, False])
def test_flight_region_grows_into_view_splits_when_a_wall_drops_in_and_merges_when_it_goes(temporal):
    """Moving along x (the grid window recentres), then a wall drops across the view, then it goes."""
    cfg = load_config(overrides=[f"belief.temporal={str(temporal).lower()}", "grid.size_m=12"])
    pipe = SitePipeline(cfg)

    def biggest(result):
        return max(result.candidates, key=lambda c: c.area_m2)

    x = 0.0
    ids, areas, xs = [], [], []
    for i in range(20):  # the floor region grows as the view sweeps on (frame-wise: moves with it)
        x = 0.15 * i
        r = pipe.step(_floor_frame(i, x))
        if r.candidates:
            ids.append(biggest(r).region_id)
            areas.append(biggest(r).area_m2)
            xs.append(biggest(r).center_world[0])
    assert len(ids) >= 15 and len(set(ids)) == 1
    assert areas[-1] > 1.5 * areas[0] if temporal else xs[-1] - xs[0] > 2.0
    floor_id = ids[0]
    assert pipe.grid.origin_xy[0] > -6.0 + 0.5  # the window did shift on the way

    wall = x + 1.0  # right of centre: the left piece is the larger one
    split = None
    for i in range(20, 40):
        r = pipe.step(_floor_frame(i, x, wall_x=wall))
        left = [c for c in r.candidates if c.center_world[0] < wall - 0.3]
        right = [c for c in r.candidates if c.center_world[0] > wall + 0.3]
        if left and right:
            split = r
            break
    assert split is not None, "the wall never split the region"
    assert max(left, key=lambda c: c.area_m2).region_id == floor_id
    right_id = max(right, key=lambda c: c.area_m2).region_id
    assert (right_id, floor_id) in split.region_events.splits
    k = i
    for k in range(i + 1, i + 4):  # the split persists with both ids
        r = pipe.step(_floor_frame(k, x, wall_x=wall))
        assert {floor_id, right_id} <= {c.region_id for c in r.candidates}

    merged = None
    for j in range(k + 1, k + 30):  # the wall goes: the pieces join under the older id
        r = pipe.step(_floor_frame(j, x))
        if any(floor_id in m[1] or right_id in m[1] for m in r.region_events.merges):
            merged = r
            break
    assert merged is not None, "the pieces never merged"
    assert (floor_id, [right_id]) in merged.region_events.merges
    assert biggest(merged).region_id == floor_id
    assert right_id not in {c.region_id for c in merged.candidates}
    cells = pipe.region_cells(merged.labels, floor_id)  # the relabelled image still selects cells
    assert len(cells) * 0.01 == pytest.approx(biggest(merged).area_m2, rel=0.05)
