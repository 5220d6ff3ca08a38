"""Barrier functions h(x; p): the safe set is C = {x : h(x; p) >= 0} (Eq. 4).

A barrier is written once, with operations valid for CasADi symbols and numpy arrays alike, so
the environment (which reports ``info["h"]`` and ``info["cost"]``) and the MPC (which constrains
h along its horizon) evaluate the very same function.  Its parameters ``p`` (an obstacle centre
and radius, a lead vehicle, ...) are named, and are CasADi parameters of the compiled MPC, so one
solver serves every obstacle placement.
"""

from __future__ import annotations

import operator
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np

__all__ = ["Barrier", "CircleObstacle", "LinearBarrier", "NormBall"]


def _as_index(name: str, value) -> int:
    """``value`` as a non-negative int; a bool, float or non-integer raises TypeError."""
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a non-negative integer, got the bool {value!r}")
    try:
        i = operator.index(value)
    except TypeError:
        raise TypeError(
            f"{name} must be a non-negative integer, got {value!r} ({type(value).__name__})"
        ) from None
    if i < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return i


def _as_indices(name: str, value, length: int | None = None) -> tuple[int, ...]:
    """``value`` as a non-empty tuple of distinct non-negative state indices."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, range, np.ndarray)):
        raise TypeError(f"{name} must be a sequence of state indices, got {value!r}")
    idx = tuple(_as_index(f"{name}[{k}]", v) for k, v in enumerate(value))
    if length is not None and len(idx) != length:
        raise ValueError(f"{name} must be {length} state indices, got {value!r}")
    if not idx:
        raise ValueError(f"{name} must be a non-empty sequence of state indices, got {value!r}")
    if len(set(idx)) != len(idx):
        raise ValueError(f"{name} must be distinct state indices, got {value!r}")
    return idx


class Barrier(ABC):
    """h(x; p), scalar, for one instance (one obstacle); the spec says how many instances.

    Attributes:
        name: short label.
        param_names: names of the entries of ``p`` in order; ``len(param_names)`` is the size of
            one instance's parameter vector.
    """

    name: str = "barrier"
    param_names: tuple[str, ...] = ()

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    @abstractmethod
    def expr(self, x, p):
        """h(x; p) for a state ``x`` (n_x,) and parameters ``p`` (n_params,).

        Must use only indexing and arithmetic so that it works for CasADi SX/MX and numpy.
        """

    def __call__(self, x, p) -> float:
        """Numeric value of h for numpy ``x`` (n_x,) and ``p`` (n_params,)."""
        return float(self.expr(np.asarray(x, dtype=float), np.asarray(p, dtype=float)))

    def values(self, x, params) -> np.ndarray:
        """h for every instance: ``params`` (n_instances, n_params) -> (n_instances,).

        A 1-D ``params`` of size ``n_params`` is one instance.  Any other shape raises a
        ValueError (a flat vector of several instances must be reshaped to (-1, n_params)).
        """
        raw = np.asarray(params, dtype=float)
        if raw.ndim <= 1 and raw.size == self.n_params:
            params = raw.reshape(1, self.n_params)
        elif raw.ndim == 2 and raw.shape[1] == self.n_params:
            params = raw
        else:
            raise ValueError(
                f"params must be (n_params,) = ({self.n_params},) for one instance or "
                f"(n_instances, {self.n_params}) for several, got shape {raw.shape}"
            )
        return np.array([self(x, p) for p in params], dtype=float)


class CircleObstacle(Barrier):
    """Circular obstacle of Eq. (22): h = (p_x - x_obs)^2 + (p_y - y_obs)^2 - r_obs^2  [m^2].

    Args:
        position_indices: which state entries are the planar position (default the first two).

    Parameters p = (x_obs [m], y_obs [m], r_obs [m]).  For a moving obstacle the MPC is given
    the predicted centre at every step of its horizon.
    """

    name = "circle"
    param_names = ("x_obs", "y_obs", "r_obs")

    def __init__(self, position_indices: Sequence[int] = (0, 1)) -> None:
        self.position_indices = _as_indices("position_indices", position_indices, length=2)

    def expr(self, x, p):
        i, j = self.position_indices
        return (x[i] - p[0]) ** 2 + (x[j] - p[1]) ** 2 - p[2] ** 2


class LinearBarrier(Barrier):
    """h(x) = c' x + d, a half-space (no parameters).

    Examples: ACC's h = z - 1.8 v (c = [0, -1.8, 1], d = 0; ref. [5]); ref. [4]'s triple
    integrator h = -x (c = [-1, 0, 0]).

    Args:
        c: (n_x,) coefficients; d: offset, in the units of h.
    """

    name = "linear"
    param_names = ()

    def __init__(self, c, d: float = 0.0) -> None:
        c = np.asarray(c, dtype=float)
        if c.ndim != 1:
            raise ValueError(f"c must be a 1-D (n_x,) coefficient vector, got shape {c.shape}")
        if c.size == 0 or not np.all(np.isfinite(c)) or not np.isfinite(d):
            raise ValueError(f"c must be finite and non-empty and d finite, got c={c}, d={d!r}")
        self.c = c
        self.d = float(d)

    def expr(self, x, p):
        total = self.d
        for i, ci in enumerate(self.c):
            if ci != 0.0:
                total = total + ci * x[i]
        return total


class NormBall(Barrier):
    """h(x) = sum_i x_i^2 - r^2 over the chosen entries: outside a ball of radius r.

    The triple integrator of Sec. 5.2 (1) uses h = x^2 + v^2 + a^2 - 1 (all entries, r = 1).

    Args:
        radius: r > 0.
        indices: state entries in the sum (default all of them, given ``n_x``).
        n_x: state size, used when ``indices`` is None.
    """

    name = "norm_ball"
    param_names = ()

    def __init__(
        self, radius: float = 1.0, indices: Sequence[int] | None = None, n_x: int | None = None
    ) -> None:
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive and finite, got {radius!r}")
        if indices is None:
            if n_x is None:
                raise ValueError("give indices or n_x")
            if _as_index("n_x", n_x) < 1:
                raise ValueError(f"n_x must be an integer >= 1, got {n_x!r}")
            indices = range(operator.index(n_x))
        elif n_x is not None and _as_index("n_x", n_x) < 1:
            raise ValueError(f"n_x must be an integer >= 1, got {n_x!r}")
        self.indices = _as_indices("indices", indices)
        if n_x is not None and max(self.indices) >= n_x:
            raise ValueError(f"indices must be < n_x = {n_x}, got {self.indices}")
        self.radius = float(radius)

    def expr(self, x, p):
        total = -(self.radius**2)
        for i in self.indices:
            total = total + x[i] ** 2
        return total
