"""Messages of the fourth hostile pass (issue 14): a reflection is not called "not orthonormal"; a rule between
two config keys names the key the user set and both values, with where it came from."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from evland3d.config import Config, ConfigError, load_config
from evland3d.geometry.checks import first_pose_problem, pose_problem

REFLECTIONS = [np.diag([1.0, 1.0, -1.0]), np.diag([-1.0, 1.0, 1.0]), -np.eye(3)]
# a rotation (30 deg about z) times a mirror: orthonormal, determinant -1
_c, _s = np.cos(np.pi / 6), np.sin(np.pi / 6)
REFLECTIONS.append(np.array([[_c, -_s, 0], [_s, _c, 0], [0, 0, 1.0]]) @ np.diag([1.0, -1.0, 1.0]))


def _pose(R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (0.5, -0.2, 4.0)
    return T


@pytest.mark.parametrize("k", range(len(REFLECTIONS)))
def test_a_reflection_pose_is_named_a_reflection_everywhere_a_pose_is_checked(k):
    """``pose_problem`` (a frame's pose: the sitl camera, the pipeline) and ``first_pose_problem`` (the pose
    files' readers), the one definition: said so, not "not orthonormal" (it is orthonormal)."""
    T = _pose(REFLECTIONS[k])
    assert pose_problem(T) == "pose rotation is a reflection (determinant -1), not a rotation"
    trajectory = np.stack([_pose(np.eye(3)), _pose(np.eye(3)), T])
    assert first_pose_problem(trajectory) == (2, "pose rotation is a reflection (determinant -1), not a rotation")


def test_a_matrix_that_is_no_rotation_nor_reflection_is_still_not_orthonormal():
    for R in (np.diag([1.0, 1.0, 0.5]), np.array([[1.0, 0.2, 0], [0, 1, 0], [0, 0, 1]]), 2 * np.diag([1.0, 1, -1])):
        assert pose_problem(_pose(R)) == "pose rotation is not orthonormal (not a rotation matrix)"
        assert first_pose_problem(_pose(R)[None]) == (0, "pose rotation is not orthonormal (not a rotation matrix)")
    assert pose_problem(_pose(np.eye(3))) is None


def test_the_pose_check_is_the_one_definition():
    """The pipeline (a frame's pose: the sitl camera, a recording's) and the pose files' readers call
    ``pose_problem`` / ``first_pose_problem``: no other module words a pose's rotation."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "evland3d"
    wording = [p for p in root.rglob("*.py") if re.search(r"orthonormal|reflection \(determinant", p.read_text())]
    assert [p.relative_to(root).as_posix() for p in wording] == ["geometry/checks.py"]
    users = {p.relative_to(root).as_posix() for p in root.rglob("*.py") if "pose_problem(" in p.read_text()}
    assert {"pipeline.py", "io/common.py"} <= users


def _leaves(obj, prefix: str = ""):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, prefix + f.name + ".")
        else:
            yield prefix + f.name, value


def _probes(value) -> list[str]:
    """Values for ``--set`` around a default: far above, far below, zero, negative (a number or a list)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return []
    if isinstance(value, (tuple, list)):
        if not value or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return []
        return [str([type(v)(v * f) for v in value]).replace(" ", "") for f in (8, 64)]
    if isinstance(value, int):
        return [str(v) for v in (value * 16, value * 1000 + 1000, 1, 0)]
    return [repr(v) for v in (value * 5, value * 1000 + 1000, value / 64, value / 1000)]


CONFLICT = re.compile(r"^config key '([^']+)' (.+?) conflicts with '([^']+)' \((.+?)\): ")


def _two_key_rules(simulating: bool) -> tuple[set[tuple[str, str]], list]:
    """Every single ``--set`` of every key at each probe value: the two-key rules it breaks, and the messages
    that do not name the key set first with ``(from --set ...)``."""
    rules, bad = set(), []
    for key, default in _leaves(Config()):
        for probe in _probes(default):
            text = f"{key}={probe}"
            try:
                load_config(overrides=[text], simulating=simulating)
            except ConfigError as exc:
                msg = str(exc)
                first = re.match(r"^config key '([^']+)'", msg)
                named = first[1] if first else None
                if named is None or not (named == key or key.startswith(named + ".")):
                    bad.append((text, msg))
                elif not msg.endswith(f"(from --set {text})"):
                    bad.append((text, msg))
                conflict = CONFLICT.match(msg)
                if conflict:
                    rules.add((key, conflict[3]))
                    if conflict[3] not in msg[conflict.end() :]:
                        bad.append((text, msg))  # the other key's own rule follows, with its value
    return rules, bad


@pytest.mark.parametrize("simulating", [True, False])
def test_every_two_key_rule_names_the_key_the_user_set_and_both_values(simulating):
    """The config's two-key rules, listed by setting every key alone at values around its default: whichever
    rule it breaks, the message starts with the key set and ends with its ``--set``; a rule whose bound is
    the set key's value, on a key left at its default, names the set key, its value, the other key and its."""
    rules, bad = _two_key_rules(simulating)
    assert not bad, bad[:5]
    found = rules
    # members known to be rules between two keys (the tracker's pair of the report among them)
    for pair in [
        ("tracker.max_features", "tracker.orb_nfeatures"),
        ("cloud.max_range_m", "cloud.min_range_m"),
        ("grid.resolution_m", "cues.flatness_window_m"),
        ("tracker.min_features", "tracker.lock_min_features"),
    ]:
        assert pair in found, sorted(found)
    assert len(found) >= 8, sorted(found)


def test_the_reported_pair_names_the_key_set_in_either_order():
    want = (
        "config key 'tracker.max_features' 1024 conflicts with 'tracker.orb_nfeatures' (300, its default): "
        "config key 'tracker.orb_nfeatures' must be in [1024, 100000]"
    )
    for overrides in (
        ["tracker.grid_cells=[32,32]", "tracker.max_features=1024"],
        ["tracker.max_features=1024", "tracker.grid_cells=[32,32]"],
    ):
        with pytest.raises(ConfigError) as err:
            load_config(overrides=overrides, simulating=False)
        assert str(err.value).startswith(want), str(err.value)
        assert str(err.value).endswith("got 300 (from --set tracker.max_features=1024)"), str(err.value)


def test_a_rule_between_a_file_key_and_a_set_key_names_the_set_key_and_the_file(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("tracker:\n  orb_nfeatures: 300\n")
    with pytest.raises(ConfigError) as err:
        load_config(cfg, overrides=["tracker.max_features=1024"], simulating=False)
    msg = str(err.value)
    assert msg.startswith(
        f"config key 'tracker.max_features' 1024 conflicts with 'tracker.orb_nfeatures' (300, from {cfg})"
    )
    assert msg.endswith("(from --set tracker.max_features=1024)")
    # the file alone out of range: still the file's error
    cfg.write_text("tracker:\n  max_features: 1024\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(cfg))}: config key 'tracker.max_features' 1024 conflicts"):
        load_config(cfg, simulating=False)


def test_a_two_key_rule_with_its_own_words_is_said_in_them():
    with pytest.raises(ConfigError, match=r"^config key 'rate_hz' 60 must be <= sim.step_hz 50 when simulating"):
        load_config(overrides=["rate_hz=60"])
