"""The spiral search's waypoint follower: climbs back to the search altitude before it moves sideways."""

import numpy as np

from evland3d.execution.search import WaypointFollower, square_spiral


def _follower():
    return WaypointFollower(square_spiral(np.zeros(2), 2.0), altitude_m=4.0, speed_mps=0.5)


def test_below_the_search_altitude_it_climbs_straight_up_before_moving_sideways():
    """After an abort low in a descent (the abort climbs only supervisor.abort_climb_m) the search must not
    sweep sideways at that height, where the camera never looked along the way."""
    f = _follower()
    for z in (0.5, 2.0, 3.6):
        v = f.command(np.array([0.0, 0.0, z]))
        assert v[0] == 0.0 and v[1] == 0.0 and v[2] > 0, z
    v = f.command(np.array([0.0, 0.0, 3.8]))  # within climb_first_m: the spiral goes on, still climbing
    assert np.hypot(v[0], v[1]) > 0.1 and v[2] > 0


def test_flown_in_closed_loop_from_low_the_path_is_vertical_until_the_search_altitude():
    f = _follower()
    p, dt, path = np.array([0.0, 0.0, 1.0]), 0.1, []
    for _ in range(400):
        p = p + dt * f.command(p)
        path.append(p.copy())
    path = np.array(path)
    low = path[:, 2] < 4.0 - f.climb_first_m
    assert low.any() and np.abs(path[low, :2]).max() == 0.0  # no sideways motion while low
    assert np.abs(path[-1, :2]).max() > 1.0 and abs(path[-1, 2] - 4.0) < 0.05  # then the spiral, at altitude
