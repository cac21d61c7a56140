"""Checks for values at the library's boundary: numbers in ranges and names from lists.

Each check raises one ``ValueError`` naming the option, the value and what is allowed (the CLI turns it
into ``error: ...`` and exit code 2), and returns the value in its canonical type. The module imports
nothing from the project, so every layer (envs, data, CLI, viewer) can use it.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Iterable, Sequence

import numpy as np


def range_text(lo: float | None, hi: float | None, lo_open: bool = False, hi_open: bool = False) -> str:
    """A range in interval notation, e.g. ``[8, 1024]`` or ``(0, 1]``; None ends are unbounded."""
    def show(v: float) -> str:
        return str(v) if isinstance(v, int) else f"{v:g}"
    if lo is None and hi is None:
        return "any finite value"
    if hi is None:
        return f"{'>' if lo_open else '>='} {show(lo)}"
    if lo is None:
        return f"{'<' if hi_open else '<='} {show(hi)}"
    return f"{'(' if lo_open else '['}{show(lo)}, {show(hi)}{')' if hi_open else ']'}"


def check_number(option: str, value: object, lo: float | None = None, hi: float | None = None, *,
                 integer: bool = False, lo_open: bool = False, hi_open: bool = False) -> int | float:
    """``value`` as an int (``integer``) or float if it is a finite number inside the range, else ValueError.

    Booleans and strings are refused (``True`` is not a count); NumPy scalars are accepted.
    """
    what = "an integer" if integer else "a finite number"
    where = range_text(lo, hi, lo_open, hi_open)
    bad = ValueError(f"{option} must be {what}" + ("" if lo is None and hi is None else f" in {where}")
                     + f", got {value!r}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise bad
    if integer:
        if not isinstance(value, numbers.Integral):
            raise bad
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise bad
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise bad
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise bad
    return value


SEED_RANGE = (0, 2**63 - 1)
"""the seeds an option accepts (NumPy's SeedSequence and torch take any non-negative 64-bit value)"""


def check_choice(option: str, value: object, valid: Iterable[str], *, kind: str = "value") -> str:
    """``value`` if it is one of the strings ``valid``, else a ValueError naming the option and listing them."""
    valid = tuple(valid)
    if not isinstance(value, str) or value not in valid:
        raise ValueError(f"{option}: unknown {kind} {value!r}; valid {kind}s: {', '.join(valid)}")
    return value


def check_unused(cfg: object, names: Iterable[str], why: str, prefix: str = "") -> None:
    """Refuse a knob that would be ignored: the first field of dataclass ``cfg`` among ``names`` whose value
    differs from its default raises a ValueError naming it (``why``: why it has no effect, e.g. "with planner
    'gd'"). A nested dataclass field is checked field by field."""
    names = set(names)
    for f in dataclasses.fields(cfg):
        if f.name not in names:
            continue
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            check_unused(value, [g.name for g in dataclasses.fields(value)], why, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else value)
        if value != default:
            raise ValueError(f"{prefix}{f.name}={value!r} has no effect {why}; leave it at its default "
                             f"({default!r}) or change what it depends on")


def check_names(option: str, values: object, valid: Iterable[str], *, kind: str = "name",
                allow_empty: bool = False, allow_duplicates: bool = False) -> tuple[str, ...]:
    """A list of names as a tuple, refusing a bare string, an empty list, non-strings, unknown names
    (listing the valid ones) and duplicates."""
    valid = tuple(valid)
    choices = f"valid {kind}s: {', '.join(valid)}"
    if isinstance(values, str) or not isinstance(values, Sequence):
        raise ValueError(f"{option} must be a list of {kind}s ({choices}), got {values!r}")
    values = tuple(values)
    if not values and not allow_empty:
        raise ValueError(f"{option} must name at least one {kind} ({choices}), got an empty list")
    for v in values:
        if not isinstance(v, str) or v not in valid:
            raise ValueError(f"{option}: unknown {kind} {v!r}; {choices}")
    dup = sorted({v for v in values if values.count(v) > 1})
    if dup and not allow_duplicates:
        raise ValueError(f"{option} lists {', '.join(map(repr, dup))} more than once: {list(values)}")
    return values


def check_action(action: object, fields: str = "dx, dy") -> tuple[float, float]:
    """``action`` as two floats clipped to [-1, 1]; a ValueError for a size other than 2, NaN or +-inf
    (``fields`` names the two components in the message)."""
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be 2 finite numbers ({fields} in [-1, 1]), got {action!r}") from None
    if arr.size != 2:
        raise ValueError(f"action must be 2 numbers ({fields} in [-1, 1]), got shape {arr.shape}")
    x, y = arr.ravel().tolist()
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"action must be finite ({fields} in [-1, 1]; larger values are clipped), got {[x, y]}")
    return min(max(x, -1.0), 1.0), min(max(y, -1.0), 1.0)


def check_reset_options(options: object, valid: Sequence[str]) -> dict:
    """An env's ``reset(options=...)`` as a dict (None = empty), refusing a non-dict and unknown keys."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise ValueError(f"reset options must be a dict (keys {', '.join(valid)}), got {options!r}")
    unknown = sorted(set(options) - set(valid), key=str)
    if unknown:
        raise ValueError(f"unknown reset option(s) {', '.join(map(repr, unknown))}; valid: {', '.join(valid)}")
    return options


def check_vector(option: str, value: object, fields: Sequence[str],
                 bounds: Sequence[tuple[float, float]]) -> np.ndarray:
    """A float64 copy of ``value`` if it is one finite number per name in ``fields``, each inside its
    closed range in ``bounds``, else a ValueError naming ``option``, the field, its value and its range."""
    n, names = len(fields), ", ".join(fields)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{option} must be {n} numbers ({names}), got {value!r}") from None
    if arr.shape != (n,):
        raise ValueError(f"{option} must have shape ({n},) ({names}), got shape {arr.shape}")
    for name, v, (lo, hi) in zip(fields, arr.tolist(), bounds):
        if not lo <= v <= hi:  # NaN fails too
            raise ValueError(f"{option}: {name} must be a finite number in [{lo:g}, {hi:g}], got {v!r}")
    return arr
