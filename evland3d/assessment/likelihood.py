"""Bounded cue likelihoods and the weighted L1 / L0 of docs/design.md step 3."""

from __future__ import annotations

import numpy as np

from evland3d.assessment.cues import CueMaps


def cue_safe_probability(value: np.ndarray, scale: float, sharpness: float, p_min: float, p_max: float) -> np.ndarray:
    """l(c) = p_min + (p_max - p_min) / (1 + (c / scale)^k).

    Bounded in [p_min, p_max], monotonically decreasing in c >= 0, equal to the
    midpoint at c = scale. Non-finite or negative inputs are treated as the
    worst case (p_min): unknown is never evidence of safety.
    """
    c = np.asarray(value, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        ratio = np.where(np.isfinite(c) & (c >= 0), c / scale, np.inf)
        p = p_min + (p_max - p_min) / (1.0 + ratio**sharpness)
    # rounding can land a hair outside [p_min, p_max] (p_max = 1 - 1e-9 gave exactly 1.0, whose
    # log1p(-p) is -inf: tests/test_properties.py); clip so the bound is exact
    return np.clip(p, p_min, p_max)


def likelihoods(
    cues: CueMaps,
    w_f: float,
    w_s: float,
    w_o: float,
    flatness_scale_m: float,
    slope_scale_deg: float,
    obstacle_scale_m: float,
    sharpness: float,
    p_min: float,
    p_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """L1 = p(y | safe) = prod l_i^w_i and L0 = p(y | unsafe) = prod (1 - l_i)^w_i.

    Returns (L1, L0), (ny, nx) float64 in [0, 1], scaled per cell by a common factor so
    that the larger of the two is 1 (docs/design.md: they are defined up to proportionality;
    the Bayes update and L1 / (L1 + L0) use only their ratio). Without that scaling both
    underflow to 0 for large weights (found by tests/test_properties.py) and the update
    was 0 / 0. Because every l_i lies in
    [p_min, p_max], one frame moves a cell's log-odds by at most
    sum(w) * logit(p_max) towards safe (from 0.5 to 0.8 with the defaults).
    That bound is what lets the frame-wise ablation commit on one frame; the
    temporal filter's ``belief.min_frames`` gate is what keeps a commit from
    ever resting on one frame.
    """
    terms: list[tuple[np.ndarray, float]] = [
        (cue_safe_probability(cues.flatness_m, flatness_scale_m, sharpness, p_min, p_max), w_f),
        (cue_safe_probability(cues.slope_deg, slope_scale_deg, sharpness, p_min, p_max), w_s),
        (cue_safe_probability(cues.obstacle_m, obstacle_scale_m, sharpness, p_min, p_max), w_o),
    ]
    terms = [(p, w) for p, w in terms if w > 0] or [(np.full(np.shape(cues.flatness_m), 0.5), 1.0)]
    log_l1 = sum(w * np.log(p) for p, w in terms)  # a weight of 0 drops its cue (0 * log 0 = NaN)
    log_l0 = sum(w * np.log1p(-p) for p, w in terms)
    log_max = np.maximum(log_l1, log_l0)
    return np.exp(log_l1 - log_max), np.exp(log_l0 - log_max)
