"""SupervisorLimits / TrackerParams: built from a config section, range problems named by field."""

from types import SimpleNamespace

import pytest

from evland3d.execution.params import SupervisorLimits, TrackerParams
from evland3d.execution.supervisor import LandingSupervisor


def test_from_config_takes_a_section_object_or_mapping_and_keeps_defaults_for_missing_keys():
    lim = SupervisorLimits.from_config(SimpleNamespace(stale_frame_s=0.25, land_handover_m=0.4, other_key=1))
    assert (lim.stale_frame_s, lim.land_handover_m) == (0.25, 0.4)
    assert lim.lost_abort_s == SupervisorLimits().lost_abort_s
    tp = TrackerParams.from_config({"fast_thresholds": [20, 10], "grid_cells": [3, 5], "fb_max_px": 0.5})
    assert tp.fast_thresholds == (20, 10) and tp.grid_cells == (3, 5) and tp.fb_max_px == 0.5  # YAML lists -> tuples
    assert LandingSupervisor(limits=lim).limits.stale_frame_s == 0.25


@pytest.mark.parametrize(
    "key, value",
    [("stale_frame_s", 0.0), ("lost_hold_s", float("nan")), ("release_belief", 1.5), ("lost_abort_s", 0.1)],
)
def test_out_of_range_limits_are_refused_naming_the_field(key, value):
    with pytest.raises(ValueError, match=key):
        SupervisorLimits.from_config({key: value})
    bad = SupervisorLimits()
    setattr(bad, key, value)  # as a config merge sets fields after construction
    assert key in [name for name, _ in bad.problems()]
    assert SupervisorLimits().problems() == [] and TrackerParams().problems() == []


def test_tracker_params_problems_name_the_field():
    with pytest.raises(ValueError, match="fast_thresholds"):
        TrackerParams(fast_thresholds=())
    tp = TrackerParams()
    tp.max_features = tp.lock_min_features - 1
    assert [n for n, _ in tp.problems()] == ["max_features"]
