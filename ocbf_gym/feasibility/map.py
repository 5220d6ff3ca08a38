"""The result of a feasibility map: one status per grid state (Sec. 5.2 (1), Fig. 7)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..forms import CBFForm

__all__ = [
    "FAILED",
    "FEASIBLE",
    "INFEASIBLE",
    "STATUSES",
    "UNSAFE",
    "FeasibilityMap",
    "grid_points",
]

FEASIBLE = "feasible"
INFEASIBLE = "infeasible"
FAILED = "failed"
UNSAFE = "unsafe"
#: The statuses a grid point can have, in reporting order.
STATUSES = (FEASIBLE, INFEASIBLE, FAILED, UNSAFE)


def grid_points(*axes: Sequence[float]) -> np.ndarray:
    """Cartesian product of 1-D axes as an (n_points, n_axes) array (last axis fastest).

    ``grid_points(np.linspace(-2, 0, 11), np.linspace(0, 2, 11), np.linspace(0, 2, 11))`` is
    the 1,331-state grid of Fig. 7.
    """
    if not axes:
        raise ValueError("grid_points needs at least one axis")
    arrs = [np.asarray(a, dtype=float) for a in axes]
    for i, a in enumerate(arrs):
        if a.ndim != 1:
            raise ValueError(f"axis {i} of the grid must be 1-D, got shape {a.shape}")
        if a.size == 0:
            raise ValueError(f"axis {i} of the grid is empty")
    mesh = np.meshgrid(*arrs, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


@dataclass(frozen=True)
class FeasibilityMap:
    """Result of :func:`feasibility_map` over n grid points.

    Attributes:
        label: name of the method (e.g. ``"gcbf"``).
        form: the CBF form.
        horizon: MPC horizon N.
        points: grid states, (n, n_x).
        status: one of :data:`STATUSES` per point, (n,) str.
        solver_status: the solver's own status string ("" for unsafe points), (n,) str.
        iterations: solver iterations (-1 where not solved), (n,) int.
        solve_time: solver wall time [s] (NaN where not solved), (n,).
        h0: min_i h_i(x_0) at each point, (n,).
        max_violation: largest constraint violation of the returned point (NaN where not
            solved), (n,).
        phase1: minimum total violation of the elastic problem (NaN where not run), (n,).
        plan_h_min: min over barriers and k = 1..N of h(x_k) along the returned plan (NaN
            where not solved; meaningful at feasible points), (n,).  Negative at a feasible
            point means the plan passes through the unsafe set, which GCBF (one row, at
            k = m) allows.
        check_tol: the constraint tolerance the map was made with.
        wall_time: wall time of the whole map [s] (shared when several maps ran in one pool).
    """

    label: str
    form: CBFForm
    horizon: int
    points: np.ndarray
    status: np.ndarray
    solver_status: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    h0: np.ndarray
    max_violation: np.ndarray
    phase1: np.ndarray
    plan_h_min: np.ndarray
    check_tol: float = 1e-6
    wall_time: float = float("nan")

    def __len__(self) -> int:
        return len(self.points)

    def mask(self, status: str) -> np.ndarray:
        """Boolean (n,) mask of the points with ``status``."""
        if status not in STATUSES:
            raise ValueError(f"unknown status {status!r}; expected one of {STATUSES}")
        return self.status == status

    @property
    def feasible(self) -> np.ndarray:
        """Boolean (n,) mask of the feasible points."""
        return self.mask(FEASIBLE)

    @property
    def counted(self) -> np.ndarray:
        """Boolean (n,) mask of the points inside the safe set (the ones that count)."""
        return self.status != UNSAFE

    def counts(self) -> dict[str, int]:
        """Number of points per status (every status present, possibly 0)."""
        return {s: int(np.sum(self.status == s)) for s in STATUSES}

    def failed_with_feasible_point(self) -> int:
        """Failed points where the phase-1 problem found a point within ``check_tol``."""
        return int(np.sum(self.mask(FAILED) & (self.phase1 <= self.check_tol)))

    def unsafe_plans(self) -> int:
        """Feasible points whose plan has some h(x_k) < -check_tol (k >= 1)."""
        return int(np.sum(self.feasible & (self.plan_h_min < -self.check_tol)))

    def solver_status_counts(self) -> dict[str, int]:
        """Number of solved points per solver status string."""
        vals, cnt = np.unique(self.solver_status[self.counted], return_counts=True)
        return {str(v): int(c) for v, c in zip(vals, cnt, strict=True)}

    def to_rows(self) -> list[dict[str, Any]]:
        """One dictionary per point (for CSV files)."""
        rows = []
        for i in range(len(self)):
            row = {f"x{j}": float(v) for j, v in enumerate(self.points[i])}
            row.update(
                status=str(self.status[i]),
                solver_status=str(self.solver_status[i]),
                iterations=int(self.iterations[i]),
                solve_time=float(self.solve_time[i]),
                h0=float(self.h0[i]),
                max_violation=float(self.max_violation[i]),
                phase1=float(self.phase1[i]),
                plan_h_min=float(self.plan_h_min[i]),
            )
            rows.append(row)
        return rows
