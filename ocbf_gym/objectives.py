"""MPC objectives: the nominal tracking cost of Eq. (23) and the safety-filter cost of Eq. (6).

An objective declares the size of the numeric reference it takes per solve (the goal state x_ref
for tracking, the proposed action u_ref for a filter) and builds its CasADi cost from the
predicted states and inputs.  The CBF form's own cost (Phi(gamma), Phi(S), ...) is added by the
MPC builder.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .spec import QuadraticCost
from .systems import System

__all__ = ["FilterObjective", "Objective", "StageTerm", "TrackingObjective"]


class Objective(ABC):
    """Cost of the MPC as a function of predicted states, inputs and a numeric reference."""

    @abstractmethod
    def reference_size(self, system: System) -> int:
        """Length of the reference vector passed to ``MPC.solve``."""

    @abstractmethod
    def expr(self, xs: Sequence, us: Sequence, ref):
        """Cost of states ``xs`` (x_0..x_N) and inputs ``us`` (u_0..u_{N-1}), reference ``ref``."""


@dataclass(frozen=True)
class TrackingObjective(Objective):
    """Eq. (23): sum (x_k - x_ref)'Q(x_k - x_ref) + u_k'R u_k + (x_N - x_ref)'P(x_N - x_ref).

    The reference is the goal state x_ref (n_x,); the paper's goal is the origin.  The stage
    term at k = 0 is a constant of the problem and is included as written in Eq. (23).
    """

    cost: QuadraticCost

    def reference_size(self, system: System) -> int:
        return system.n_x

    def expr(self, xs, us, ref):
        Q, R, P = (ca.DM(m) for m in (self.cost.Q, self.cost.R, self.cost.P))
        total = 0
        for x, u in zip(xs[:-1], us, strict=True):
            e = x - ref
            total += ca.bilin(Q, e, e) + ca.bilin(R, u, u)
        e = xs[-1] - ref
        return total + ca.bilin(P, e, e)


@dataclass(frozen=True)
class FilterObjective(Objective):
    """Minimal intervention, Eq. (6) over a horizon: ||u_0 - u_ref||^2 + rho sum_{k>=1} ||u_k||^2.

    The reference is the proposed action u_ref (n_u,).  With horizon 1 and ``DCBF`` this is the
    classic CBF-QP.  The small ``tail_weight`` rho on the later inputs (which the proposed action
    says nothing about) makes the multi-step problem strictly convex in them; the first input,
    the one applied, is what the cost is about.
    """

    tail_weight: float = 1e-3

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tail_weight) and self.tail_weight >= 0):
            raise ValueError(f"tail_weight must be finite and >= 0, got {self.tail_weight!r}")

    def reference_size(self, system: System) -> int:
        return system.n_u

    def expr(self, xs, us, ref):
        d = us[0] - ref
        total = ca.dot(d, d)
        for u in us[1:]:
            total += self.tail_weight * ca.dot(u, u)
        return total


class StageTerm(ABC):
    """Extra constraints (and slack variables with their cost) added to every MPC stage.

    Used for what is neither the nominal cost nor a CBF form, e.g. the CLF constraint with slack
    of CLF-CBF-QP (ref. [5]).  Each stage k gets ``n_var`` decision variables of its own
    (bounded by ``var_bounds``), rows ``lb <= expr <= ub`` and a cost on the variables.
    """

    #: number of decision variables per stage
    n_var: int = 0
    #: (lower, upper) bound of each variable
    var_bounds: tuple[float, float] = (-np.inf, np.inf)

    def var_guess(self) -> float:
        """Cold-start value of each variable."""
        return 0.0

    @abstractmethod
    def rows(self, k: int, x, u, x_next, v, ref) -> list[tuple[Any, float, float]]:
        """Constraint rows ``(expr, lb, ub)`` of stage k.

        Args:
            k: stage index 0..N-1.
            x, u: CasADi state x_k (n_x) and input u_k (n_u).
            x_next: f(x_k, u_k).
            v: this term's variables of stage k (CasADi, ``n_var``).
            ref: the objective's reference parameter.
        """

    def cost(self, k: int, v):
        """Cost of stage k's variables."""
        return 0.0
