"""Argument checks shared by the package (one message format everywhere)."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

__all__ = ["as_real", "check_int"]


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int >= ``minimum``, or ``ValueError`` naming ``name``.

    Integral floats (``3.0``) are accepted; bools, fractional, non-finite (NaN, inf) and
    non-numeric values (None, strings) are not.
    """
    ok = (
        isinstance(value, numbers.Real)
        and not isinstance(value, (bool, np.bool_))
        and math.isfinite(value)
        and int(value) == value
        and value >= minimum
    )
    if not ok:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def as_real(name: str, value: Any) -> float:
    """``value`` as a float, or ``ValueError`` naming ``name`` for a non-number (None, a
    string, a bool, an array); NaN and inf pass through for the caller's range check."""
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "fiu":
        return float(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)
