"""Property tests (hypothesis) on the core: belief filter, cue likelihoods, IBVS command, inscribed radius.

Deterministic: the "evland3d" profile in conftest.py derandomizes every run. Each property that once
failed keeps its example as a plain regression test below the property.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from evland3d.assessment.cues import CueMaps
from evland3d.assessment.likelihood import cue_safe_probability, likelihoods
from evland3d.assessment.regions import inscribed_radius_map
from evland3d.execution.ibvs import VisualServo, saturate
from evland3d.execution.supervisor import LandingSupervisor, Observation
from evland3d.mapping.belief_grid import BeliefGrid
from evland3d.types import CameraIntrinsics

# any float at all, including NaN, +-inf, subnormals and huge values
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
CUE_ARRAYS = hnp.arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(1, 4)), elements=ANY_FLOAT)


@st.composite
def likelihood_params(draw):
    """A likelihood section that load_config accepts (weights >= 0, not all 0; 0 < p_min < 0.5 < p_max < 1)."""
    # the extremes are drawn on purpose: that is where the arithmetic breaks
    w = [draw(st.one_of(st.just(50.0), st.floats(0.0, 50.0))) for _ in range(3)]
    if sum(w) == 0:
        w[0] = 1.0
    scales = [draw(st.floats(1e-6, 1e6)) for _ in range(3)]
    sharp = draw(st.floats(1e-3, 50.0))
    p_min = draw(st.one_of(st.just(1e-9), st.floats(1e-9, 0.5, exclude_max=True)))
    p_max = draw(st.one_of(st.just(1.0 - 1e-9), st.floats(0.5, 1.0 - 1e-9, exclude_min=True)))
    return (*w, *scales, sharp, p_min, p_max)


def _cues(f, s, o):
    shape = np.broadcast_shapes(np.shape(f), np.shape(s), np.shape(o))
    b = [np.broadcast_to(np.asarray(x, float), shape) for x in (f, s, o)]
    return CueMaps(b[0], b[1], b[2], np.ones(shape, bool))


def _one_cell_grid(alpha, b0):
    return BeliefGrid(1.0, 10.0, 2.0, alpha, b0)


# --------------------------------------------------------------------------- #
# belief filter and likelihoods
# --------------------------------------------------------------------------- #


@pytest.mark.slow
@settings(max_examples=300)
@given(params=likelihood_params(), value=ANY_FLOAT)
def test_cue_probability_is_bounded_for_any_input(params, value):
    _, _, _, scale, _, _, sharp, p_min, p_max = params
    p = cue_safe_probability(np.array([value]), scale, sharp, p_min, p_max)
    assert np.all(np.isfinite(p)) and np.all((p >= p_min) & (p <= p_max))


@pytest.mark.slow
@settings(max_examples=300)
@given(
    params=likelihood_params(),
    f=CUE_ARRAYS,
    s=ANY_FLOAT,
    o=ANY_FLOAT,
    alpha=st.floats(0.5, 1.0, exclude_min=True),
    b0=st.floats(1e-6, 1 - 1e-6),
    n_frames=st.integers(1, 40),
)
def test_belief_stays_in_unit_interval_and_never_nan(params, f, s, o, alpha, b0, n_frames):
    """Any cue values (finite or not), any valid config, many frames: b in [0, 1], finite."""
    L1, L0 = likelihoods(_cues(f, s, o), *params)
    assert np.all(np.isfinite(L1)) and np.all(np.isfinite(L0))
    assert np.all((L1 >= 0) & (L1 <= 1)) and np.all((L0 >= 0) & (L0 <= 1))
    grid = _one_cell_grid(alpha, b0)
    win = (slice(0, L1.shape[0]), slice(0, L1.shape[1]))
    observed = np.ones(L1.shape, bool)
    for _ in range(n_frames):
        grid.predict()
        grid.update(win, observed, L1, L0)
        b = grid.layers["belief"]
        assert not np.any(np.isnan(b))
        assert np.all((b >= 0.0) & (b <= 1.0))


@pytest.mark.slow
@settings(max_examples=300)
@given(
    params=likelihood_params(),
    which=st.integers(0, 2),
    c=st.lists(st.floats(0.0, 1e6), min_size=2, max_size=2),
    other=st.floats(0.0, 100.0),
    alpha=st.floats(0.5, 1.0, exclude_min=True),
    b0=st.floats(0.01, 0.99),
    n_frames=st.integers(1, 30),
)
def test_belief_is_monotone_in_the_evidence(params, which, c, other, alpha, b0, n_frames):
    """Two cells, the same history, identical evidence each frame except that one cue is worse in one:
    that cell's belief is never higher. And under constant evidence the belief moves monotonically."""
    lo, hi = sorted(c)
    vals = [[other, other, other], [other, other, other]]
    vals[0][which], vals[1][which] = lo, hi
    cues = CueMaps(*(np.array([[vals[0][k], vals[1][k]]]) for k in range(3)), np.ones((1, 2), bool))
    L1, L0 = likelihoods(cues, *params)
    grid = _one_cell_grid(alpha, b0)
    win = (slice(0, 1), slice(0, 2))
    trace = []
    for _ in range(n_frames):
        grid.predict()
        grid.update(win, np.ones((1, 2), bool), L1, L0)
        b = grid.layers["belief"][0, :2].copy()
        assert b[0] >= b[1] - 1e-12  # the better evidence never gives a lower belief
        trace.append(b)
    trace = np.array(trace)
    for k in range(2):  # constant evidence: a monotone sequence
        d = np.diff(np.concatenate([[b0], trace[:, k]]))
        assert np.all(d >= -1e-12) or np.all(d <= 1e-12)


def test_regression_cue_probability_rounded_above_p_max():
    """Found by the property above: p_min + (p_max - p_min) / 1 rounded to exactly 1.0 > p_max
    (p_min 0.06, p_max 1 - 1e-9), and log1p(-1) = -inf; with a cue weight 0 that was 0 * -inf = NaN."""
    p = cue_safe_probability(np.array([0.0]), 1.0, 1.0, 0.06, 0.999999999)
    assert p[0] <= 0.999999999
    L1, L0 = likelihoods(_cues(np.array([[0.0]]), 0.0, 0.0), 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.06, 0.999999999)
    assert np.isfinite(L1).all() and np.isfinite(L0).all()


def test_regression_large_weights_underflowed_both_likelihoods():
    """Found by the property above: with large weights, one ideal cue (p = p_max near 1) and one violated
    cue (p = p_min near 0), L1 and L0 both underflowed to 0 and the Bayes update was 0 / 0 = NaN.
    Now L1, L0 are scaled so that the larger is 1 (they are defined up to proportionality)."""
    cues = _cues(np.array([[0.0]]), np.inf, 0.0)
    L1, L0 = likelihoods(cues, 50.0, 50.0, 0.0, 0.02, 8.0, 0.06, 4.0, 1e-9, 1 - 1e-9)
    assert np.maximum(L1, L0)[0, 0] == 1.0
    grid = _one_cell_grid(0.95, 0.5)
    grid.predict()
    grid.update((slice(0, 1), slice(0, 1)), np.ones((1, 1), bool), L1, L0)
    b = grid.layers["belief"][0, 0]
    assert np.isfinite(b) and 0.0 <= b <= 1.0


def test_regression_certain_belief_meeting_contrary_certain_evidence_stays_a_number():
    """b = 1 (alpha = 1 lets it get there) and L1 = 0: 0 / 0 in the plain formula."""
    grid = _one_cell_grid(1.0, 0.5)
    grid.layers["belief"][0, 0] = 1.0
    grid.update((slice(0, 1), slice(0, 1)), np.ones((1, 1), bool), np.zeros((1, 1)), np.ones((1, 1)))
    assert grid.layers["belief"][0, 0] == 1.0


# --------------------------------------------------------------------------- #
# IBVS command: finite and within the limits, or a documented refusal
# --------------------------------------------------------------------------- #

FEATURES = st.one_of(
    st.none(),
    st.tuples(ANY_FLOAT, ANY_FLOAT),
    hnp.arrays(np.float64, st.integers(0, 5), elements=ANY_FLOAT),  # empty / wrong length
    st.just([]),
    st.just("centroid"),
    st.just({"u": 1.0}),
    st.just([[1.0, 2.0], [3.0, 4.0]]),
)
DEPTHS = st.one_of(ANY_FLOAT, st.just(0.0), st.just(-1.0), st.none(), st.just("1.0m"))
POSITIVE = st.floats(1e-9, 1e9)


@st.composite
def servos(draw):
    """A VisualServo from any camera and any gain / limits that its constructor accepts."""
    K = CameraIntrinsics(
        draw(st.integers(1, 5000)),
        draw(st.integers(1, 5000)),
        draw(POSITIVE),
        draw(POSITIVE),
        draw(st.floats(-1e6, 1e6)),
        draw(st.floats(-1e6, 1e6)),
    )
    return VisualServo(
        K,
        gain=draw(POSITIVE),
        v_xy_max_mps=draw(st.floats(1e-6, 100.0)),
        v_z_max_mps=draw(st.floats(1e-6, 100.0)),
        align_tol=draw(st.floats(1e-6, 10.0)),
        slow_height_m=draw(st.floats(0.0, 100.0)),
        slow_fraction=draw(st.floats(1e-3, 1.0)),
        descent_feedforward=draw(st.booleans()),
    )


@pytest.mark.slow
@settings(max_examples=800)
@given(servo=servos(), centroid=FEATURES, Z=DEPTHS, height=DEPTHS)
def test_servo_command_is_finite_and_within_limits_for_any_input(servo, centroid, Z, height):
    cmd = servo.step(centroid, Z, height)
    v = cmd.v_body_frd
    assert v.shape == (3,) and np.all(np.isfinite(v))
    assert math.hypot(v[0], v[1]) <= servo.v_xy_max_mps * (1 + 1e-12)
    assert abs(v[2]) <= servo.v_z_max_mps * (1 + 1e-12)
    if not cmd.valid:  # the documented refusal: hold (zeros), never descend
        assert np.all(v == 0) and not cmd.descend
    try:
        z_ok = Z is not None and float(Z) > 0 and math.isfinite(float(Z))
    except (TypeError, ValueError):
        z_ok = False
    if not z_ok:
        assert not cmd.valid  # no depth: no command


@pytest.mark.parametrize(
    "name, value",
    [("gain", 0.0), ("gain", math.nan), ("v_xy_max_mps", -1.0), ("v_z_max_mps", math.inf), ("align_tol", 0.0)],
)
def test_servo_refuses_a_config_without_finite_positive_limits(name, value):
    with pytest.raises(ValueError, match=name):
        VisualServo(CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0), **{name: value})


@pytest.mark.slow
@settings(max_examples=500)
@given(
    v=st.one_of(st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT), hnp.arrays(np.float64, 3, elements=ANY_FLOAT)),
    vxy=ANY_FLOAT,
    vz=ANY_FLOAT,
)
def test_saturate_is_finite_and_within_any_limits(v, vxy, vz):
    out, ok = saturate(v, vxy, vz)
    assert out.shape == (3,) and np.all(np.isfinite(out))
    if ok:
        assert math.hypot(out[0], out[1]) <= max(vxy, 0.0) * (1 + 1e-12)
        assert abs(out[2]) <= max(vz, 0.0)
    else:
        assert np.all(out == 0)


OBS_VELOCITY = st.one_of(st.none(), hnp.arrays(np.float64, 3, elements=ANY_FLOAT))


@st.composite
def observation_sequences(draw):
    n = draw(st.integers(1, 25))
    t, out = 0.0, []
    for _ in range(n):
        t += draw(st.floats(0.0, 1.0))
        out.append(
            Observation(
                now_s=t,
                frame_age_s=draw(st.one_of(st.floats(0.0, 2.0), st.just(math.nan), st.just(math.inf))),
                link_ok=draw(st.booleans()),
                in_guided=draw(st.booleans()),
                committed=draw(st.booleans()),
                locked=draw(st.booleans()),
                track_lost=draw(st.booleans()),
                aligned=draw(st.booleans()),
                servo_velocity=draw(OBS_VELOCITY),
                site_belief=draw(st.one_of(st.none(), st.floats(0, 1))),
                height_m=draw(st.one_of(st.none(), ANY_FLOAT)),
                search_velocity=draw(OBS_VELOCITY),
            )
        )
    return out


@pytest.mark.slow
@settings(max_examples=150)
@given(obs=observation_sequences(), vz_max=st.floats(1e-3, 10.0))
def test_supervisor_never_passes_on_a_non_finite_command_nor_commands_without_link_or_guided(obs, vz_max):
    """Whatever it is told, the supervisor's velocity is None or finite; nothing without link or GUIDED."""
    sup = LandingSupervisor(v_z_max_mps=vz_max)
    for ob in obs:
        d = sup.step(ob)
        if d.velocity is not None:
            assert np.all(np.isfinite(d.velocity))
            assert ob.link_ok and ob.in_guided
            assert abs(d.velocity[2]) <= vz_max or d.velocity is ob.servo_velocity or d.velocity is ob.search_velocity
            if not ob.frame_age_s <= sup.limits.stale_frame_s:  # stale or unknown age: hold
                assert np.all(d.velocity == 0)


def test_regression_nan_frame_age_is_stale():
    """Found while writing the property above (reading the code; the property now checks it): a NaN
    frame age compared False with stale_frame_s, so the supervisor went on servoing on a frame of
    unknown age. Unknown age now counts as stale (in SEARCH: the search velocity stopped)."""
    sup = LandingSupervisor()

    def step(t, age):
        return sup.step(
            Observation(
                now_s=t,
                frame_age_s=age,
                link_ok=True,
                in_guided=True,
                committed=True,
                locked=True,
                servo_velocity=np.array([0.1, 0.0, 0.0]),
            )
        )

    d = step(0.0, math.nan)
    assert d.state == "SEARCH" and np.all(d.velocity == 0)
    assert step(0.1, 0.05).state == "ALIGN"  # servoing on a fresh frame
    d = step(0.2, math.nan)
    assert d.state == "HOLD" and np.all(d.velocity == 0)


# --------------------------------------------------------------------------- #
# inscribed radius
# --------------------------------------------------------------------------- #


def _true_clearance_cells(mask, iy, ix):
    """Exact distance (cells) from a cell centre to the nearest point outside the union of the mask's
    squares (outside the grid counts as outside), brute force over every outside cell."""
    padded = np.pad(mask, 1, constant_values=False)
    oy, ox = np.nonzero(~padded)
    dy = np.maximum(np.abs(oy - (iy + 1)) - 0.5, 0)
    dx = np.maximum(np.abs(ox - (ix + 1)) - 0.5, 0)
    return np.sqrt(dx * dx + dy * dy).min()


@pytest.mark.slow
@settings(max_examples=300)
@given(mask=hnp.arrays(np.bool_, st.tuples(st.integers(1, 14), st.integers(1, 14))), resolution_m=st.floats(1e-3, 10.0))
def test_inscribed_radius_never_exceeds_the_true_radius(mask, resolution_m):
    rho = inscribed_radius_map(mask, resolution_m)
    assert rho.shape == mask.shape and np.all(np.isfinite(rho)) and np.all(rho >= 0)
    assert np.all(rho[~mask] == 0)
    for iy, ix in zip(*np.nonzero(mask)):
        true_m = _true_clearance_cells(mask, iy, ix) * resolution_m
        assert rho[iy, ix] <= true_m * (1 + 1e-9) + 1e-12
        assert rho[iy, ix] >= true_m - 0.21 * resolution_m - 1e-9  # the documented under-read bound


# -- configuration: any key, any value (class "extreme numbers, wrong types, resource bombs") -----------


def _leaf_keys(obj=None, prefix=""):
    import dataclasses as dc

    from evland3d.config import Config

    obj = Config() if obj is None else obj
    for f in dc.fields(obj):
        v = getattr(obj, f.name)
        if dc.is_dataclass(v):
            yield from _leaf_keys(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


CONFIG_KEYS = sorted(_leaf_keys())
#: what a user can type after KEY= : numbers at and beyond every limit, YAML 1.1 / 1.2 spellings,
#: aliases, deep nesting, huge integers, strings, empties
HOSTILE_VALUE_TEXT = st.one_of(
    st.sampled_from(
        [
            "4e-2",
            "1e6",
            "1e9",
            "-1",
            "0",
            "1e400",
            "-1e400",
            ".nan",
            ".inf",
            "9" * 400,
            "9" * 5000,
            "2147483648",
            "-2147483649",
            "true",
            "~",
            "",
            "[]",
            "{}",
            "[&a [1, 1], *a, *a]",
            "*x",
            "[" * 3000,
            "{a: " * 2000,
            "'0.5'",
            "0x10",
            "1_000",
            "0.5",
            "0.8",
            "3",
            "10",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
)


@settings(max_examples=250)
@given(key=st.sampled_from(CONFIG_KEYS), value=HOSTILE_VALUE_TEXT)
def test_any_set_value_ends_in_config_error_or_a_config_within_the_range_checks(key, value):
    import time

    from evland3d.config import MAX_FLOAT, MAX_INT, Config, load_config
    from evland3d.errors import ConfigError

    t0 = time.monotonic()
    try:
        cfg = load_config(None, [f"{key}={value}"])
    except ConfigError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 400
    else:
        assert isinstance(cfg, Config)
        leaf = cfg
        for k in key.split("."):
            leaf = getattr(leaf, k)
        if isinstance(leaf, int) and not isinstance(leaf, bool):
            assert abs(leaf) <= MAX_INT
        if isinstance(leaf, float):
            assert math.isfinite(leaf) and abs(leaf) <= MAX_FLOAT
    assert time.monotonic() - t0 < 30.0  # a hang guard: milliseconds on an idle machine; a bomb took minutes
