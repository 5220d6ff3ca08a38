"""The ``info["safety"]`` dictionary: a plain ``dict`` whose deep copy is cheap.

Stable-baselines3's ``DummyVecEnv`` deep-copies every step's infos (``copy.deepcopy`` of the
list of info dicts), and a filtered step's ``info["safety"]`` holds about twenty entries, a
handful of them small arrays: ``copy.deepcopy``'s generic walk (a dispatch, a memo entry and
a keep-alive reference per object) is a sizeable part of a one-step filter's cost per step.
The values the filter puts there are Python scalars (bool, int, float, str, None), which a
deep copy returns as they are, and numeric arrays, whose deep copy is ``ndarray.copy()``;
:meth:`SafetyInfo.__deepcopy__` copies exactly those itself and hands anything else (a key
or value a user stored) to ``copy.deepcopy``: the result of the generic walk, a new
``SafetyInfo`` that shares no array with the original.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

__all__ = ["SafetyInfo"]

_ATOMIC = frozenset({bool, int, float, str, type(None)})  # copy.deepcopy returns these as is


class SafetyInfo(dict):
    """``info["safety"]``: a ``dict`` (every dict operation as usual) with a fast deep copy."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> SafetyInfo:
        out = SafetyInfo()
        memo[id(self)] = out
        for key, value in self.items():
            kind = type(value)
            if type(key) is not str:
                out[copy.deepcopy(key, memo)] = copy.deepcopy(value, memo)
            elif kind in _ATOMIC:
                out[key] = value
            elif kind is np.ndarray and value.dtype.kind in "biuf":
                copied = memo.get(id(value))
                if copied is None:  # an array twice in the dict stays one array, as deepcopy's
                    copied = memo[id(value)] = value.copy()
                out[key] = copied
            else:
                out[key] = copy.deepcopy(value, memo)
        return out
