"""Terminal ingredients: what makes a safety filter's problem recursively feasible.

The paper's CBF forms constrain h along the horizon only; nothing in a horizon-N problem
remembers that the system must still be able to stay safe after step N under its input bounds
(a double integrator moving fast towards a wall, a car closing on a slower one).  A *terminal
ingredient* adds rows on the last predicted state x_N that confine it to a set T with

1. T inside the safe set (every barrier >= 0 and every state bound the env checks), and
2. T invariant under a known *backup* policy pi: x in T implies f(x, pi(x)) in T.

Then the filter problem is recursively feasible for *any* proposal: if the plan
(u_0, ..., u_{N-1}) is feasible at time t, its tail (u_1, ..., u_{N-1}, pi(x_N)) keeps every
safety row and the terminal row at t + 1.  A certified filter therefore always has a safe
action: the first input of a freshly solved certified plan, or else the next input of the last
certified plan, and after its end the backup, which keeps the state in T forever (exact model
assumed).

A task declares its ingredient in ``ControlSpec.certificate`` (so a user's own env can too):

* :class:`BackupTrajectory`: T is the set of states from which ``steps`` steps of the backup
  stay safe and end at a fixed point of the backup (the barrier and the state bounds are
  evaluated along the maneuver: a backup CBF in the sense of Gurriet et al.).
* :class:`InvariantSet`: T = {x : c(x; p) >= 0} given in closed form, with the backup that
  keeps it invariant (e.g. a braking-distance barrier).

Which stage rows stay feasible along the tail is the form's matter: the forms with a variable
of their own (ODCBF omega = 0, OCBF gamma = 1, GOCBF S = 0) and DC need only h >= 0, which T
gives; DCBF and GCBF fix their decay, so their shifted plan may violate a stage row, and the
filter then applies the tail of its last certified plan, which stays safe.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .barriers import Barrier
from .checks import check_int
from .systems import System

__all__ = ["BackupTrajectory", "InvariantSet", "SymbolicBackup", "TerminalIngredient"]

#: A row ``(expression, lower bound, upper bound)``.
Row = tuple[Any, float, float]


class SymbolicBackup(ABC):
    """A backup policy written once for numpy and CasADi (``__call__`` and :meth:`expr`)."""

    @abstractmethod
    def expr(self, x):
        """The backup input for a CasADi state ``x`` (n_x,), within the input bounds."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = self.expr(ca.DM(np.asarray(x, dtype=float)))
        return np.asarray(out, dtype=float).ravel()


class TerminalIngredient(ABC):
    """Rows on x_N confining it to a set T that is safe and invariant under :attr:`backup`.

    An ingredient may add decision variables of its own (a slack that lifts a positive part,
    the normal of a separating line), appended after x_N in the MPC's decision vector and
    returned in ``MPCSolution.extra["terminal"]``.

    Attributes:
        backup: the policy that keeps T invariant (numpy callable ``x -> u``).
    """

    backup: Callable[[np.ndarray], np.ndarray]

    def n_var(self, n_barriers: int) -> int:
        """Number of decision variables the ingredient adds (default none)."""
        return 0

    def variable_bounds(self) -> tuple[float, float]:
        """(lower, upper) bound of each of its variables."""
        return -np.inf, np.inf

    def variable_guess(self) -> float:
        """Cold-start value of each of its variables."""
        return 0.0

    @abstractmethod
    def rows(
        self,
        system: System,
        barrier: Barrier,
        x_N,
        params: Sequence[Any],
        variables=None,
        form=None,
    ) -> list[Row]:
        """The rows ``(expr, lo, hi)`` on the last predicted state.

        Args:
            system: the task's system.
            barrier: the barrier of one instance.
            x_N: CasADi state (n_x).
            params: the barrier parameters of each instance at step N (CasADi, n_params each).
            variables: the ingredient's own variables (CasADi, :meth:`n_var`), or None.
            form: the CBF form of the stage rows (an ingredient may keep the shifted plan
                feasible for a form with a fixed decay rate), or None.
        """

    def margin(self, system: System, barrier: Barrier, x, params) -> float:
        """min over the rows of the distance inside their bounds (>= 0: x in T), numerically.

        Args:
            x: state (n_x,).
            params: (n_barriers, n_params) barrier parameters.
        """
        params = np.asarray(params, dtype=float).reshape(len(params), barrier.n_params)
        if self.n_var(len(params)):
            raise NotImplementedError("margin() of an ingredient with variables of its own")
        xs = ca.SX.sym("x", system.n_x)
        ps = [ca.SX.sym(f"p{i}", barrier.n_params) for i in range(len(params))]
        margins = []
        for expr, lo, hi in self.rows(system, barrier, xs, ps):
            if np.isfinite(lo):
                margins.append(expr - lo)
            if np.isfinite(hi):
                margins.append(hi - expr)
        if not margins:
            return float("inf")
        fn = ca.Function("margin", [xs, *ps], [ca.mmin(ca.vertcat(*margins))])
        return float(fn(np.asarray(x, dtype=float), *params))


@dataclass(frozen=True)
class BackupTrajectory(TerminalIngredient):
    """T: the states from which ``steps`` steps of ``backup`` keep every barrier and the
    checked state bounds, and end at a fixed point of the backup.

    The rows are h_i(phi_j(x_N)) >= 0 for j = 1..steps and every barrier instance (the
    barrier's parameters held at their step-N value: static obstacles), and
    ``lb <= phi_j(x_N) <= ub`` on ``bounded`` state entries at the steps ``bound_steps``
    (default: only the last, which suffices when the backup moves those entries
    monotonically towards the fixed point, as braking does).

    Invariance is the task's claim, which its tests check: for every state within the state
    bounds, phi_steps(x) is a fixed point of the backup.  Then phi_1(x) of an x in T is in T
    (its maneuver is the tail of x's, followed by the fixed point).

    Args:
        backup: the backup policy (:class:`SymbolicBackup`).
        steps: M >= 1, the length of the maneuver.
        bounded: state entries whose finite bounds are checked along the maneuver.
        bound_steps: the steps j (1..M) at which they are checked; None: only j = M.
    """

    backup: SymbolicBackup
    steps: int
    bounded: tuple[int, ...] = ()
    bound_steps: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", check_int("steps", self.steps, 1))
        if not isinstance(self.backup, SymbolicBackup):
            raise TypeError(f"backup must be a SymbolicBackup, got {type(self.backup).__name__}")
        object.__setattr__(self, "bounded", tuple(int(i) for i in self.bounded))
        if self.bound_steps is not None:
            js = tuple(check_int("bound_steps entry", j, 1) for j in self.bound_steps)
            if any(j > self.steps for j in js):
                raise ValueError(f"bound_steps must lie in 1..{self.steps}, got {js}")
            object.__setattr__(self, "bound_steps", js)

    def rows(self, system, barrier, x_N, params, variables=None, form=None) -> list[Row]:
        out: list[Row] = []
        checked = set(self.bound_steps or (self.steps,))
        x = x_N
        for j in range(1, self.steps + 1):
            x = system.step_expr(x, self.backup.expr(x))
            for p in params:
                out.append((barrier.expr(x, p), 0.0, np.inf))
            if j in checked:
                for i in self.bounded:
                    lo, hi = float(system.x_lb[i]), float(system.x_ub[i])
                    if np.isfinite(lo) or np.isfinite(hi):
                        out.append((x[i], lo, hi))
        return out


@dataclass(frozen=True)
class InvariantSet(TerminalIngredient):
    """T = {x : c_i(x; p) >= 0 for every barrier instance i}, closed form, invariant under
    ``backup`` (the task's claim, tested) and inside the safe set.

    Args:
        condition: ``(x, p) -> expr`` for CasADi x (n_x) and one instance's parameters.
        backup: the policy keeping T invariant.
        state_rows: extra rows ``x -> [(expr, lo, hi), ...]`` that do not depend on the
            barrier (e.g. a state box after a braking maneuver).
    """

    condition: Callable[[Any, Any], Any]
    backup: Callable[[np.ndarray], np.ndarray]
    state_rows: Callable[[Any], list[Row]] | None = None

    def rows(self, system, barrier, x_N, params, variables=None, form=None) -> list[Row]:
        out: list[Row] = [(self.condition(x_N, p), 0.0, np.inf) for p in params]
        if self.state_rows is not None:
            out += list(self.state_rows(x_N))
        return out
