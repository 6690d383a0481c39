"""The per-cell Bayes filter, the likelihood bounds and the rolling window."""

import numpy as np
import pytest

from evland3d.assessment.cues import CueMaps
from evland3d.assessment.likelihood import cue_safe_probability, likelihoods
from evland3d.config import load_config
from evland3d.mapping.belief_grid import BeliefGrid


def _ideal_cues(shape=(4, 4)):
    z = np.zeros(shape)
    return CueMaps(z, z, z, np.ones(shape, bool))


def _grid(cfg):
    return BeliefGrid(cfg.grid.resolution_m, cfg.grid.size_m, cfg.grid.recenter_m, cfg.belief.alpha, cfg.belief.b0)


def _L(cfg, cues):
    lk = cfg.likelihood
    return likelihoods(
        cues,
        lk.w_f,
        lk.w_s,
        lk.w_o,
        lk.flatness_scale_m,
        lk.slope_scale_deg,
        lk.obstacle_scale_m,
        lk.sharpness,
        lk.p_min,
        lk.p_max,
    )


def test_cue_likelihood_is_bounded_and_decreasing():
    c = np.linspace(0, 5, 200)
    p = cue_safe_probability(c, 1.0, 4.0, 0.02, 0.8)
    assert np.all(np.diff(p) <= 0)
    assert p[0] == 0.8 and 0.02 < p[-1] < 0.03
    # unknown / corrupt cue values are the worst case, never evidence of safety
    assert np.all(cue_safe_probability(np.array([np.nan, np.inf, -1.0]), 1.0, 4.0, 0.02, 0.8) == 0.02)


def test_belief_after_frames_of_perfect_evidence():
    """Paper defaults: belief after k frames of the best possible evidence."""
    cfg = load_config()
    grid = _grid(cfg)
    L1, L0 = _L(cfg, _ideal_cues())
    win = (slice(0, 4), slice(0, 4))
    beliefs = []
    for _ in range(3):
        grid.predict()
        grid.update(win, np.ones((4, 4), bool), L1, L0)
        beliefs.append(float(grid.layers["belief"][0, 0]))
    # the filter alone reaches 0.8 >= tau after one frame: the min_frames gate is what stops a
    # one-frame commit (tests/test_process.py shows it end to end)
    assert beliefs[0] == pytest.approx(0.8)
    assert beliefs[0] < beliefs[1] < beliefs[2]
    assert beliefs[2] >= cfg.belief.tau
    assert int(grid.layers["n_obs"][0, 0]) == 3


def test_unobserved_cells_decay_towards_half():
    cfg = load_config()
    grid = _grid(cfg)
    L1, L0 = _L(cfg, _ideal_cues())
    win = (slice(0, 4), slice(0, 4))
    for _ in range(5):
        grid.predict()
        grid.update(win, np.ones((4, 4), bool), L1, L0)
    high = float(grid.layers["belief"][0, 0])
    for _ in range(60):
        grid.predict()
    low = float(grid.layers["belief"][0, 0])
    assert high > 0.95 and 0.5 < low < 0.51
    assert float(grid.layers["belief"][10, 10]) == 0.5  # never seen: stays at the prior


def test_window_shift_keeps_world_cells_and_constant_memory():
    cfg = load_config()
    grid = _grid(cfg)
    grid.follow(np.array([0.0, 0.0]))
    n0 = grid.layers["belief"].nbytes
    # mark the cell containing world point (1.05, 2.05)
    ix = int((1.05 - grid.origin_xy[0]) / grid.resolution_m)
    iy = int((2.05 - grid.origin_xy[1]) / grid.resolution_m)
    grid.layers["belief"][iy, ix] = 0.9
    grid.follow(np.array([5.0, 3.0]))  # beyond recenter_m: the window moves
    ix2 = int((1.05 - grid.origin_xy[0]) / grid.resolution_m)
    iy2 = int((2.05 - grid.origin_xy[1]) / grid.resolution_m)
    assert (ix2, iy2) != (ix, iy)
    assert grid.layers["belief"][iy2, ix2] == 0.9
    assert np.count_nonzero(grid.layers["belief"] != 0.5) == 1
    for k in range(50):  # a long flight: memory never grows
        grid.follow(np.array([5.0 + 3 * k, 3.0]))
    assert grid.layers["belief"].nbytes == n0
    assert np.all(grid.layers["belief"] == 0.5)  # the marked cell left the window and was forgotten
