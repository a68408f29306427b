"""Checks of user-given scalars: each names the option, what it must be and what was given.

Bools are not numbers here (``dt=True`` is an error, not 1 s), strings are not numbers
(``dt="0.05"`` is an error), and flags must be real bools (``obs_theta="False"`` is an error).
A failed check raises ``TypeError`` for a value of the wrong kind and ``ValueError`` for a value
out of range.
"""

from __future__ import annotations

import math
import numbers

import numpy as np


def _given(value) -> str:
    return f"{value!r} ({type(value).__name__})"


def real(name: str, value, lo: float, hi: float, *, lo_open: bool = False,
         hi_open: bool = False) -> float:
    """``value`` as a float in the interval from ``lo`` to ``hi`` (closed unless ``*_open``)."""
    lb, rb = "(" if lo_open else "[", ")" if hi_open else "]"
    expected = f"a finite number in {lb}{lo:g}, {hi:g}{rb}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be {expected}, got {_given(value)}")
    try:
        x = float(value)
    except OverflowError:  # an int or Fraction beyond the float range
        raise ValueError(f"{name} must be {expected}, got {value!r}") from None
    ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)
    if not ok:
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return x


def integer(name: str, value, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]``; an integral float (``5.0``) is not an integer."""
    expected = f"an integer in [{lo}, {hi}]"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be {expected}, got {_given(value)}")
    k = int(value)
    if not lo <= k <= hi:
        raise ValueError(f"{name} must be {expected}, got {k}")
    return k


def flag(name: str, value) -> bool:
    """``value`` as a bool; only ``True``/``False`` (or numpy bools) are flags."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {_given(value)}")
    return bool(value)


def choice(name: str, value, options, *, allow_none: bool = False):
    """``value`` if it is one of ``options`` (or ``None`` when ``allow_none``)."""
    if value is None and allow_none:
        return None
    if not isinstance(value, str) or value not in options:
        none = "None or " if allow_none else ""
        raise ValueError(f"{name} must be {none}one of {tuple(options)}, got {value!r}")
    return value


def real_range(name: str, value, lo: float, hi: float) -> tuple[float, float] | None:
    """``None`` or a pair ``(a, b)`` with ``lo <= a <= b <= hi``."""
    if value is None:
        return None
    expected = f"None or a pair (lo, hi) with {lo:g} <= lo <= hi <= {hi:g}"
    if (not isinstance(value, (tuple, list, np.ndarray)) or np.ndim(value) != 1
            or len(value) != 2):  # (a 0-d array has no len; a (2, k) one is no pair)
        raise TypeError(f"{name} must be {expected}, got {_given(value)}")
    a = real(f"{name}[0]", value[0], lo, hi)
    b = real(f"{name}[1]", value[1], lo, hi)
    if a > b:
        raise ValueError(f"{name} must be {expected}, got {tuple(value)!r} (lo > hi)")
    return (a, b)


MAX_SEED = 2**64 - 1
"""The largest seed: numpy's ``SeedSequence`` takes any int >= 0; kept to 64 bits here."""


def seed(name: str, value, count: int = 1) -> int:
    """``value`` as a seed: an int (Python or numpy) in ``[0, 2**64 - 1]``; with ``count``,
    the first of ``count`` consecutive seeds (``value + k``), all within that range."""
    return integer(name, value, 0, MAX_SEED - count + 1)


def options_dict(name: str, value) -> dict:
    """``value`` as the ``options`` of a ``reset``: ``None`` (no options) or a dict."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TypeError(f"{name} must be None or a dict, got {_given(value)}")
    return value


def indices(value, n: int) -> list[int]:
    """A VecEnv's ``indices`` argument as a list of env indices: None (all ``n``), an int or a
    sequence of ints, each in ``[-n, n)`` (negative ones count from the end)."""
    if value is None:
        return list(range(n))
    items = [value] if isinstance(value, (int, np.integer)) else value
    try:
        items = list(items)
    except TypeError:
        raise TypeError(f"indices must be None, an int or a sequence of ints, got "
                        f"{_given(value)}") from None
    for i in items:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"indices must be ints, got {_given(i)}")
        if not -n <= i < n:
            raise IndexError(f"env index {i} out of range for {n} envs")
    return [int(i) % n for i in items]


MAX_OPTION_DEPTH = 8
"""Deepest nesting of lists/tuples/dicts an env option value may have (the deepest options,
the ranges, have 1): deeper values are refused before anything recurses into them."""


def nesting_depth(value, limit: int = MAX_OPTION_DEPTH) -> int:
    """How deeply ``value`` nests lists, tuples and dicts (0 for a scalar), without recursion:
    a value nested a million levels deep is measured, not a ``RecursionError``. Measuring
    stops beyond ``limit`` (the result is then ``limit + 1``)."""
    depth, level = 0, [(value, 0)]
    while level:
        x, d = level.pop()
        if isinstance(x, (list, tuple, dict)):
            depth = max(depth, d + 1)
            if depth > limit:  # deep enough to refuse: stop measuring
                return depth
            level.extend((v, d + 1) for v in (x.values() if isinstance(x, dict) else x))
    return depth


def short_repr(value, width: int = 80) -> str:
    """``repr(value)`` cut to ``width`` characters, for an error message about a value that may
    be huge (a repr that fails, e.g. of an int of more than 4300 digits, gives its type)."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):
        text = f"<{type(value).__name__}>"
    return text if len(text) <= width else text[:width - 3] + "..."
