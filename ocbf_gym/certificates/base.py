"""The interface of a terminal ingredient, the generic ones, and the form's terminal decay."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .. import forms as _forms
from ..barriers import Barrier
from ..checks import check_int
from ..systems import System

__all__ = [
    "BackupTrajectory",
    "InvariantSet",
    "SymbolicBackup",
    "TerminalIngredient",
    "relaxing_value",
    "terminal_decay",
]

#: A row ``(expression, lower bound, upper bound)``.
Row = tuple[Any, float, float]


def terminal_decay(form: Any, horizon: int) -> float:
    """The decay g in (0, 1] a terminal set must keep along the backup for ``form``.

    The row of the appended backup step must hold for the shifted plan.  The forms with a
    variable of their own relax that row to h(x_{N+1}) >= 0 (:func:`relaxing_value`), and so
    does DC: g = 1 ("h >= 0 along the backup").  DCBF(gamma) fixes its decay: g = gamma.
    GCBF(gamma, m) at N = m = 1 is DCBF(gamma); for N > 1 its single row is relative to h(x_0),
    which no terminal set can keep (the filter is then safe through its certified tail, not
    recursively feasible), and g = 1.
    """
    if isinstance(form, _forms.DCBF):
        return float(form.gamma)
    if isinstance(form, _forms.GCBF):
        return float(form.gamma) if int(horizon) == 1 else 1.0
    return 1.0


def relaxing_value(form: Any) -> float | None:
    """The value of the form's variable that turns its row into h(x_{k+1}) >= 0 (gamma_k = 1,
    omega_k = 0, S_k = 0), or None for a form without a variable."""
    if isinstance(form, _forms.OCBF):
        return 1.0
    if isinstance(form, (_forms.ODCBF, _forms.GOCBF)):
        return 0.0
    return None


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

    def variable_guess(self, x_N, params, form=None, horizon: int = 1) -> np.ndarray:
        """Warm-start values of its variables for a predicted last state ``x_N`` (n_x,) and
        the barrier parameters (n_barriers, n_params) (default zeros)."""
        return np.zeros(self.n_var(len(params)))

    def backup_expr(self, x):
        """:attr:`backup` as a CasADi expression of the state ``x`` (n_x,), before the clip
        into the input bounds; None (the default) where only the numpy one exists.  With it
        (and :meth:`variable_guess_expr` for an ingredient with variables) a certified
        filter's warm start opens its new stage in compiled code
        (:attr:`~ocbf_gym.mpc.warmstart.WarmStart.opened_function`)."""
        return None

    def variable_guess_expr(self, x_N, params, form=None, horizon: int = 1):
        """:meth:`variable_guess` as CasADi expressions of ``x_N`` (n_x,) and the barrier
        parameters (a list of one row of n_params expressions per instance); None (the
        default) where only the numpy one exists."""
        return None

    def tightened(self, system: System, margin: np.ndarray) -> TerminalIngredient | None:
        """The ingredient whose set is invariant under :attr:`backup` with the state bounds
        tightened by ``margin`` (n_x,) on both sides (and safe as this one is), the same
        backup; None (the default) where it cannot say, and a certified MPC then keeps the
        untightened bounds (``MPCSettings.viability_margin``)."""
        return None

    def contains(self, system: System, barrier: Barrier, x, params, form=None, horizon=1) -> float:
        """The margin of ``x`` in the terminal set, numerically (>= 0: inside).

        A closed-form test for the env's random starts and a filter's reset; the default
        evaluates the rows (ingredients with variables of their own override it).
        """
        return self.margin(system, barrier, x, params, form, horizon)

    @abstractmethod
    def rows(
        self,
        system: System,
        barrier: Barrier,
        x_N,
        params: Sequence[Any],
        variables=None,
        form=None,
        horizon: int = 1,
    ) -> list[Row]:
        """The rows ``(expr, lo, hi)`` on the last predicted state.

        Args:
            system: the task's system.
            barrier: the barrier of one instance.
            x_N: CasADi state (n_x).
            params: the barrier parameters of each instance at step N (CasADi, n_params each).
            variables: the ingredient's own variables (CasADi, :meth:`n_var`), or None.
            form: the CBF form of the stage rows (an ingredient keeps the shifted plan
                feasible for a form with a fixed decay rate, :func:`terminal_decay`), or None.
            horizon: N.
        """

    def margin(self, system: System, barrier: Barrier, x, params, form=None, horizon=1) -> float:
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
        for expr, lo, hi in self.rows(system, barrier, xs, ps, None, form, horizon):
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

    def rows(self, system, barrier, x_N, params, variables=None, form=None, horizon=1):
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

    def rows(self, system, barrier, x_N, params, variables=None, form=None, horizon=1):
        out: list[Row] = [(self.condition(x_N, p), 0.0, np.inf) for p in params]
        if self.state_rows is not None:
            out += list(self.state_rows(x_N))
        return out
