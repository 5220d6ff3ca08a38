"""``FilterResult``: what one call of the safety filter did, and its ``info["safety"]``.

The record a :class:`~ocbf_gym.controllers.SafetyFilterController` returns for each proposed
action (the applied action, whether and how much it intervened, which fallback answered, the
solver's :class:`~ocbf_gym.mpc.MPCSolution`, the certificate's guarantee), and the dictionary
the wrappers put into ``info["safety"]`` from it (:meth:`FilterResult.as_info`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..mpc import MPCSolution
from .safety_info import SafetyInfo

__all__ = ["FilterResult"]


@dataclasses.dataclass(frozen=True)
class FilterResult:
    """What one filter call did.

    Attributes:
        proposed: the proposed action as given (n_u,).
        applied: the action to apply (n_u,), within the input bounds.
        intervened: some input moved by more than ``intervention_tol`` times its range.
        correction: ``||applied - clip(proposed)||_2`` in action units.
        fallback: None when the solve succeeded, else ``"previous_plan[i]"``, ``"backup"``,
            ``"solver_iterate"``, certified ``"feasible_point"`` (a point that satisfies
            every row although the solver did not call it optimal), or with a shield
            ``"evasive"``, ``"evasive_plan"``, ``"stop"`` (see
            :meth:`~ocbf_gym.controllers.shield.PredictiveShield.correct`).
        solution: the :class:`~ocbf_gym.mpc.MPCSolution` of the solve (``applied`` and
            ``fallback`` filled in).
        certified: the applied action keeps the state safe forever under the task's
            certificate: it is the first input of a solved certified problem, the next input
            of the last certified plan, or (after that plan's end) the certificate's backup.
        lookahead_safe: on a task with a shield (:mod:`ocbf_gym.controllers.shield`), whether
            the applied action keeps an escape open over the shield's look-ahead; else None.
    """

    proposed: np.ndarray
    applied: np.ndarray
    intervened: bool
    correction: float
    fallback: str | None
    solution: MPCSolution
    certified: bool = False
    lookahead_safe: bool | None = None

    @classmethod
    def _of(cls, **fields) -> FilterResult:
        """The result with every field given, built without the frozen ``__init__`` (which
        sets each field through ``object.__setattr__``: a tenth of a one-step filter's
        Python); ``__init__`` neither checks nor converts, so the object is the same."""
        result = object.__new__(cls)
        result.__dict__.update(fields)
        return result

    def as_info(self, timing: bool = False) -> SafetyInfo:
        """The ``info["safety"]`` dictionary of the wrappers (a :class:`dict`, of the
        subclass :class:`~ocbf_gym.controllers.safety_info.SafetyInfo` whose deep copy is cheap).

        Keys: ``proposed``, ``applied`` (n_u,); ``intervened`` (bool); ``correction`` (float);
        ``status`` (solver status), ``success`` (bool), ``infeasible`` (not success),
        ``iterations``; ``solve_time`` [s] only with ``timing`` (wall time differs from run to
        run, and an info that does is not reproducible: Gymnasium's ``check_env`` compares
        two runs with the same seed); ``variable`` (the form's variable name or None)
        and ``gamma`` / ``S`` / ``omega`` (n_barriers, N) for the form that has it, else None;
        ``h`` (n_barriers, N+1) barrier values along the filter's plan; ``h0`` (n_barriers,)
        at the current state; ``fallback`` (None or which fallback); ``fallback_used`` (bool);
        ``certified`` (bool, see :attr:`certified`); ``lookahead_safe`` (bool, or None on a
        task without a shield).
        """
        sol = self.solution
        info = SafetyInfo(
            {
                "proposed": self.proposed,
                "applied": self.applied,
                "intervened": self.intervened,
                "correction": self.correction,
                "status": sol.status,
                "success": sol.success,
                "infeasible": not sol.success,
                "solve_time": sol.solve_time,
                "iterations": sol.iterations,
                "variable": sol.variable,
                "gamma": sol.gamma,
                "S": sol.S,
                "omega": sol.omega,
                "h": sol.h,
                "h0": sol.h[:, 0].copy() if sol.h.size else np.zeros(0),
                "fallback": self.fallback,
                "fallback_used": self.fallback is not None,
                "certified": self.certified,
                "lookahead_safe": self.lookahead_safe,
            }
        )
        if not timing:
            del info["solve_time"]
        return info
