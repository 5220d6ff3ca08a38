"""Argument checks shared by the package (one message format everywhere)."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

__all__ = ["check_int"]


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
