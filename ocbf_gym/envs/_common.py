"""Input checks shared by the environments."""

from __future__ import annotations

import warnings
from collections.abc import Collection, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from ..checks import as_real, check_int

__all__ = ["as_finite_vector", "check_action", "check_options"]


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


def check_options(options: Any, accepted: Collection[str], *, unknown: str = "raise") -> dict:
    """``reset``'s ``options`` as a new dict: None (no options, ``{}``) or a mapping whose keys
    are among ``accepted``, the env's documented reset options.

    A non-mapping is a ``TypeError``.  A key outside ``accepted`` is a ``ValueError`` listing
    the accepted keys, so that a misspelt option is never silently ignored; with
    ``unknown="warn"`` it is a ``UserWarning`` instead (for PettingZoo envs: PettingZoo's API
    test resets with a made-up key to check the signature).
    """
    if unknown not in ("raise", "warn"):
        raise ValueError(f"unknown must be 'raise' or 'warn', got {unknown!r}")
    if options is None:
        return {}
    keys = ", ".join(repr(k) for k in accepted) or "none"
    if not isinstance(options, Mapping):
        raise TypeError(
            f"reset options must be None or a mapping (a dict) with keys among {keys}, got "
            f"{type(options).__name__} {options!r}"
        )
    bad = [k for k in options if k not in accepted]
    if bad:
        msg = f"unknown reset option key(s) {', '.join(map(repr, bad))}; accepted keys: {keys}"
        if unknown == "raise":
            raise ValueError(msg)
        warnings.warn(msg + " (ignored)", UserWarning, stacklevel=3)
    return dict(options)


def check_positive_int(name: str, value) -> int:
    """``value`` as an int >= 1, or ``ValueError`` naming it."""
    return check_int(name, value, 1)


def check_nonnegative_int(name: str, value) -> int:
    """``value`` as an int >= 0, or ``ValueError`` naming it."""
    return check_int(name, value, 0)


def check_episode_limit(value) -> int | None:
    """An env's ``max_episode_steps``: an int >= 1, or None (no limit of its own; under
    ``gym.make`` Gymnasium's ``TimeLimit`` truncates, see ``ocbf_gym.envs.MAX_EPISODE_STEPS``)."""
    return None if value is None else check_int("max_episode_steps", value, 1)


def limit_reached(steps: int, limit: int | None) -> bool:
    """Whether an episode of ``steps`` steps has reached the env's own ``limit`` (None: never)."""
    return limit is not None and steps >= limit


def check_nonnegative(name: str, value) -> float:
    """``value`` as a finite float >= 0, or ``ValueError`` naming it."""
    value = as_real(name, value)
    if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def check_render_mode(mode: str | None, metadata: dict) -> str | None:
    """``mode`` if it is None or one of ``metadata["render_modes"]``, else ``ValueError``."""
    if mode is not None and mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode {mode!r} not in {metadata['render_modes']}")
    return mode


def input_space(system) -> spaces.Box:
    """The action space of a system: its input bounds, float32, physical units."""
    return spaces.Box(
        system.u_lb.astype(np.float32), system.u_ub.astype(np.float32), dtype=np.float32
    )


class FigureMixin:
    """Matplotlib figure handling of an env's ``render``: one figure, made on first use.

    ``self._figure(...)`` returns (fig, axes), creating them once; ``self._frame()`` draws and
    returns the RGB array (``"rgb_array"``) or None (``"human"``); ``close`` and pickling drop
    the figure.
    """

    _fig = None
    _axes = None
    render_mode: str | None = None

    def _figure(self, *subplots_args, **subplots_kwargs):
        if self._fig is None:
            from .rendering import require_matplotlib

            plt = require_matplotlib()
            self._fig, self._axes = plt.subplots(*subplots_args, **subplots_kwargs)
            if self.render_mode == "human":
                plt.ion()
                self._fig.show()
        return self._fig, self._axes

    def _frame(self) -> np.ndarray | None:
        self._fig.canvas.draw()
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.pause(1e-3)
            return None
        return np.asarray(self._fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = self._axes = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_fig"] = state["_axes"] = None
        return state
