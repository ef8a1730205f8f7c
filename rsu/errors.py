"""Errors raised by the ramp-level control code.

`ParameterError` is the project's `UserError`: the CLI prints it as one line naming the
parameter and its valid range, never as a traceback.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from numbers import Integral, Real

from messages.errors import UserError

# No numpy at import: the vehicle agent (one OS process per CAV) uses these checks through the IDM,
# and numpy would add ~10 MB and ~40 ms to every agent. numpy's scalars register as Integral/Real.

__all__ = ["ParameterError", "check_finite", "check_positive", "check_nonneg", "check_range"]


class ParameterError(UserError):
    """A control parameter or input outside its valid range."""


def check_finite(name: str, value: object) -> None:
    """Raise unless every entry of `value` is a finite number."""
    import numpy as np

    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        got = value if arr.size == 1 else f"{int(np.sum(~np.isfinite(arr)))} non-finite entries"
        raise ParameterError(name, "finite numbers", got)


def check_positive(name: str, value: float) -> float:
    v = _number(name, value)
    if not v > 0.0:
        raise ParameterError(name, "a number > 0", value)
    return v


def check_nonneg(name: str, value: float) -> float:
    v = _number(name, value)
    if not v >= 0.0:
        raise ParameterError(name, "a number >= 0", value)
    return v


def check_range(name: str, value: float, lo: float, hi: float) -> float:
    v = _number(name, value)
    if not lo <= v <= hi:
        raise ParameterError(name, f"a number in [{lo:g}, {hi:g}]", value)
    return v


def check_int_range(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ParameterError(name, f"an integer in [{lo}, {hi}]", value)
    if not lo <= int(value) <= hi:
        raise ParameterError(name, f"an integer in [{lo}, {hi}]", value)
    return int(value)


def check_choice(name: str, value: object, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ParameterError(name, "one of " + "|".join(choices), value)
    return str(value)


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ParameterError(name, "a number", value)
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(name, "a finite number", value)
    return v
