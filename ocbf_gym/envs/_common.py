"""Input checks shared by the environments."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

__all__ = ["as_finite_vector", "check_action"]


def as_finite_vector(name: str, value, size: int) -> np.ndarray:
    """``value`` as a float array of shape (size,), or ``ValueError`` naming it."""
    arr = np.asarray(value, dtype=float).ravel()
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr


def check_action(action, space: spaces.Box) -> np.ndarray:
    """The action as float64 of the space's shape; ``ValueError`` if malformed or non-finite."""
    try:
        arr = np.asarray(action, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"action must be numeric with shape {space.shape}, got {action!r}"
        ) from exc
    if arr.shape != space.shape:
        if arr.size == int(np.prod(space.shape)) and arr.ndim <= 1 + len(space.shape):
            arr = arr.reshape(space.shape)
        else:
            raise ValueError(f"action has shape {arr.shape}, expected {space.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite, got {arr}")
    return arr
