"""Range checks shared by the parameter dataclasses (``execution/params.py``, ``assessment/baseline_params.py``).

Each dataclass lists its out-of-range fields with ``problems()`` as ``[(field, what is wrong), ...]``,
built from the checks here; ``raise_problems`` turns them into one ``ValueError`` when the dataclass is
built directly; the config's range check names them as dotted keys instead. ``fields_from`` reads a
config section (object or mapping) into a dataclass's fields. Light on purpose (no numpy): the config
module imports the dataclasses.
"""

from __future__ import annotations

import dataclasses
import math


def fields_from(cls, section) -> dict:
    """The fields of dataclass ``cls`` that ``section`` (an object or a mapping) has, lists made tuples."""
    values = {}
    for f in dataclasses.fields(cls):
        if isinstance(section, dict):
            if f.name not in section:
                continue
            value = section[f.name]
        elif hasattr(section, f.name):
            value = getattr(section, f.name)
        else:
            continue
        values[f.name] = tuple(value) if isinstance(value, list) else value
    return values


def raise_problems(obj) -> None:
    """Raise one ValueError listing ``obj.problems()``, if any."""
    found = obj.problems()
    if found:
        raise ValueError("; ".join(f"{name}: {what}" for name, what in found))


#: the smallest magnitude a parameter other than 0 may have. Every quantity set here (metres, seconds,
#: m/s, degrees, m^2, scales) is meaningless below it, and a subnormal (1e-310) is worse: its
#: reciprocal overflows to inf. So "positive" means a usable number: finite and at least this.
MIN_POSITIVE = 1e-9


def is_positive(value) -> bool:
    """Whether ``value`` is a usable positive number: finite and >= :data:`MIN_POSITIVE` (not subnormal)."""
    return math.isfinite(value) and value >= MIN_POSITIVE


def positive(obj, names) -> list[tuple[str, str]]:
    """Fields of ``obj`` among ``names`` that are not a usable positive number (:func:`is_positive`)."""
    return [(n, f"must be finite and >= {MIN_POSITIVE:g}") for n in names if not is_positive(getattr(obj, n))]


def in_unit(obj, names, low_open: bool = False, high_open: bool = False) -> list[tuple[str, str]]:
    """Fields of ``obj`` that are not in [0, 1] (an open end where asked)."""
    found = []
    for n in names:
        v = getattr(obj, n)
        ok = (v > 0 if low_open else v >= 0) and (v < 1 if high_open else v <= 1)
        if not ok:
            found.append((n, f"must be in {'(' if low_open else '['}0, 1{')' if high_open else ']'}"))
    return found


def non_negative(obj, names) -> list[tuple[str, str]]:
    """Fields of ``obj`` among ``names`` that are not >= 0."""
    return [(n, "must be >= 0") for n in names if not getattr(obj, n) >= 0]


def _shown(value) -> str:
    """``value`` for a message: an integer as written, a float in the shortest form that is still that value
    (``:g`` alone showed 9.999999 as "10", inside the range it was refused for, h17)."""
    if isinstance(value, int):
        return str(value)
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def interval(low, high, low_open: bool = False, high_open: bool = False) -> str:
    """``[low, high]`` with the open ends as ``(`` / ``)``."""

    def bound(v) -> str:  # a computed bound in its short form (1 - 0.7 is 0.3 to a reader)
        return str(v) if isinstance(v, int) else f"{v:g}"

    return f"{'(' if low_open else '['}{bound(low)}, {bound(high)}{')' if high_open else ']'}"


def _inside(value, low, high, low_open: bool, high_open: bool) -> bool:
    return (
        math.isfinite(value)
        and (value > low if low_open else value >= low)
        and (value < high if high_open else value <= high)
    )


def in_range(
    obj, name: str, low, high, why: str, unit: str = "", low_open: bool = False, high_open: bool = False
) -> list[tuple[str, str]]:
    """``[(name, "must be in [low, high] UNIT (why), got V")]`` when field ``name`` of ``obj`` is outside it."""
    value = getattr(obj, name)
    if _inside(value, low, high, low_open, high_open):
        return []
    return [(name, f"must be in {interval(low, high, low_open, high_open)}{unit} ({why}), got {_shown(value)}")]


def each_in_range(
    obj,
    name: str,
    low,
    high,
    why: str,
    unit: str = "",
    low_open: bool = False,
    high_open: bool = False,
    order: str | None = None,
    min_items: int = 0,
) -> list[tuple[str, str]]:
    """Like :func:`in_range` for a list field: each value in range, at least ``min_items`` of them and, with
    ``order`` ``"decreasing"`` / ``"increasing"``, each strictly lower / higher than the one before."""
    values = tuple(getattr(obj, name))
    ranged = f"in {interval(low, high, low_open, high_open)}{unit}"
    shown = "[" + ", ".join(_shown(v) for v in values) + "]"
    if len(values) < min_items:
        return [(name, f"must list at least {min_items} value{'s' if min_items > 1 else ''} {ranged} ({why}), got []")]
    if not all(_inside(v, low, high, low_open, high_open) for v in values):
        return [(name, f"must list values {ranged} ({why}), got {shown}")]
    steps = list(zip(values, values[1:]))
    if order == "decreasing" and not all(b < a for a, b in steps):
        return [(name, f"must list values each lower than the one before ({why}), got {shown}")]
    if order == "increasing" and not all(b > a for a, b in steps):
        return [(name, f"must list values each higher than the one before ({why}), got {shown}")]
    return []
