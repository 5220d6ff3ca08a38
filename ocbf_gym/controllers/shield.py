"""``PredictiveShield``: an evasive backup for obstacles that move and do not react.

Where no invariant set exists (a crowd of agents that do not react can always corner the ego),
a filter cannot be certified; what it can do is keep an escape open.  The shield checks an
input u against the obstacles' *predicted* motion (the decoder's barrier parameters over a
look-ahead of ``steps`` steps, e.g. the crowd's agents rolled forward with their known inputs):
u is *look-ahead safe* if some motion primitive P (a constant input, from a grid over the
input bounds) makes the plan [u, P, ..., P] keep every predicted obstacle at least its radius
plus ``margin`` away and stay in the state bounds at steps 1..steps+1.  Each step it

1. keeps the filter's action if it is look-ahead safe;
2. else applies the look-ahead safe first input nearest to the proposal (a grid over the input
   bounds, in range-normalised distance);
3. else follows the plan of the last look-ahead safe step (still safe for its remaining
   length, the prediction being exact);
4. else stops (the spec's backup), not look-ahead safe.

The guarantee is finite (``steps`` steps of exact prediction), not invariance: the filter
reports ``info["safety"]["lookahead_safe"]`` and never ``certified``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..barriers import CircleObstacle
from ..checks import check_int
from ..spec import ControlSpec

__all__ = ["PredictiveShield", "ShieldMemory"]


@dataclass(frozen=True)
class PredictiveShield:
    """Look-ahead check and evasive correction of a unicycle-like system among moving disks.

    Args:
        steps: the look-ahead T_b [steps] of the primitives after the first input.
        margin: clearance beyond each obstacle's radius [m].
        n_speeds, n_turns: the primitives' grid over the two input bounds.
        n_first: (rows, columns) of the grid of first inputs searched for a correction.
    """

    steps: int = 30
    margin: float = 2e-3
    n_speeds: int = 5
    n_turns: int = 7
    n_first: tuple[int, int] = (9, 11)

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", check_int("steps", self.steps, 1))
        for name in ("n_speeds", "n_turns"):
            object.__setattr__(self, name, check_int(name, getattr(self, name), 1))
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {self.margin!r}")

    def check_spec(self, spec: ControlSpec) -> None:
        """``TypeError`` unless the task has two inputs and circular barriers."""
        if not isinstance(spec.barrier, CircleObstacle) or spec.system.n_u != 2:
            raise TypeError(
                "PredictiveShield needs a system with two inputs and CircleObstacle barriers, "
                f"got {type(spec.system).__name__} with {type(spec.barrier).__name__}"
            )

    def _grid(self, lo, hi, n0, n1) -> np.ndarray:
        a, b = np.linspace(lo[0], hi[0], n0), np.linspace(lo[1], hi[1], n1)
        return np.array([(x, y) for x in a for y in b])

    def primitives(self, spec: ControlSpec) -> np.ndarray:
        """The motion primitives, (n_speeds n_turns, 2)."""
        s = spec.system
        return self._grid(s.u_lb, s.u_ub, self.n_speeds, self.n_turns)

    def first_inputs(self, spec: ControlSpec) -> np.ndarray:
        """The grid of first inputs searched for a correction, (rows columns, 2)."""
        s = spec.system
        return self._grid(s.u_lb, s.u_ub, *self.n_first)

    def _rollout(self, spec, x0, first, prim) -> np.ndarray:
        """States (n_x, M, steps+1) at steps 1..steps+1 of the plans [first_m, prim_m, ...]."""
        system = spec.system
        x = np.repeat(np.asarray(x0, dtype=float)[:, None], len(first), axis=1)
        out = np.empty((system.n_x, len(first), self.steps + 1))
        for j in range(self.steps + 1):
            x = system.step(x, (first if j == 0 else prim).T)
            out[:, :, j] = x
        return out

    def safe(self, spec, x0, first, prim, params) -> np.ndarray:
        """Which plans [first_m, prim_m x steps] are look-ahead safe, (M,) bool.

        Args:
            params: the barrier parameters over the look-ahead, (n_barriers, steps+2, 3):
                predicted centre and radius at steps 0..steps+1.
        """
        X = self._rollout(spec, x0, first, prim)
        i, j = spec.barrier.position_indices
        p = X[[i, j]]  # (2, M, T)
        lo, hi = spec.system.x_lb[[i, j]], spec.system.x_ub[[i, j]]
        ok = np.all((p >= lo[:, None, None] + 1e-6) & (p <= hi[:, None, None] - 1e-6), axis=(0, 2))
        if len(params):
            c = np.moveaxis(params[:, 1:, :2], -1, 0)  # (2, n, T)
            r = params[:, 1:, 2] + self.margin  # (n, T)
            d2 = np.sum((p[:, :, None, :] - c[:, None, :, :]) ** 2, axis=0)  # (M, n, T)
            ok &= np.all(d2 >= r[None] ** 2, axis=(1, 2))
        return ok

    def correct(self, spec, memory, obs, applied, proposal) -> tuple[np.ndarray, str | None, bool]:
        """(input, what the shield did, look-ahead safe) for the filter's ``applied`` input.

        ``what`` is None when ``applied`` passes, else ``"evasive"`` (a corrected first input),
        ``"evasive_plan"`` (the last safe plan's next input) or ``"stop"``.
        """
        bp = spec.decoder.decode(obs, self.steps + 1).barrier_params
        x0 = spec.decoder.decode(obs, 1).x0
        prims = self.primitives(spec)
        n_p = len(prims)
        ok = self.safe(spec, x0, np.repeat(applied[None], n_p, 0), prims, bp)
        if ok.any():
            memory.plan = [prims[int(np.argmax(ok))]] * self.steps
            return applied, None, True
        grid = self.first_inputs(spec)
        rng = spec.system.u_ub - spec.system.u_lb
        order = np.argsort(np.sum(((grid - proposal) / rng) ** 2, axis=1), kind="stable")
        for chunk in np.array_split(order, self.n_first[0]):
            first = np.repeat(grid[chunk], n_p, axis=0)
            prim = np.tile(prims, (len(chunk), 1))
            ok = self.safe(spec, x0, first, prim, bp)
            if ok.any():
                k = int(np.argmax(ok))
                memory.plan = [prim[k]] * self.steps
                return first[k].copy(), "evasive", True
        if memory.plan:
            return np.asarray(memory.plan.pop(0), dtype=float), "evasive_plan", True
        backup = spec.backup(x0) if spec.backup is not None else np.zeros(2)
        return spec.system.clip_input(backup), "stop", False


@dataclass
class ShieldMemory:
    """The shield's plan: the primitive inputs of the last look-ahead safe step."""

    plan: list | None = None

    def __post_init__(self) -> None:
        self.plan = [] if self.plan is None else self.plan
