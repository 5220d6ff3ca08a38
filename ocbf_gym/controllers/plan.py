"""``PlanMemory``: the warm start and fallback state of one receding-horizon loop.

Shared by the MPC policy and the safety filter, so both warm-start and fall back the same way:
after a failed solve, the next input of the last successful plan while it lasts (the shifted
plan is the standard recursive-feasibility argument of MPC), then the spec's backup action,
then (with a warning) the solver's last iterate clipped into the input bounds.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ..mpc import MPC, MPCSolution
from ..spec import ControlSpec

__all__ = ["PlanMemory"]


@dataclasses.dataclass
class PlanMemory:
    """Warm start and fallback state of one receding-horizon loop (one env of a batch).

    Shared by :class:`MPCController` and the safety filter, so both warm-start and fall back
    the same way.

    Attributes:
        plan: the last successful solution.
        age: steps since ``plan`` was computed.
        last: the last solution of any kind.
    """

    plan: MPCSolution | None = None
    age: int = 0
    last: MPCSolution | None = None

    def warm_start(self, mpc: MPC) -> MPCSolution | np.ndarray | None:
        """Guess for the next solve: the last solution shifted one stage, or, after a failure,
        the last good plan shifted by its age (a failed iterate is a poor warm start)."""
        if self.last is None or self.last.success or self.plan is None:
            return self.last
        return mpc.shifted_guess(self.plan, steps=self.age + 1)

    def record(self, sol: MPCSolution) -> None:
        """Remember ``sol``; a success becomes the plan, a failure ages the plan."""
        self.last = sol
        if sol.success:
            self.plan, self.age = sol, 0
        else:
            self.age += 1

    def fallback(
        self,
        sol: MPCSolution,
        spec: ControlSpec,
        x0: np.ndarray,
        *,
        use_plan: bool = True,
        backup=None,
    ) -> tuple[np.ndarray, str]:
        """(input, label) to apply after the failed ``sol``: the plan's next input while the
        plan lasts (if ``use_plan``), else ``backup`` (default ``spec.backup``), else the
        clipped solver iterate."""
        horizon = len(sol.u)
        if use_plan and self.plan is not None and self.age < horizon:
            # clipped: a solver may return an input a rounding error outside its bound
            return spec.system.clip_input(self.plan.u[self.age]), f"previous_plan[{self.age}]"
        backup = spec.backup if backup is None else backup
        if backup is not None:
            return spec.system.clip_input(backup(x0)), "backup"
        warnings.warn(
            f"MPC solve failed ({sol.status}) and the spec has no backup action; applying the "
            "solver's last iterate clipped to the input bounds",
            RuntimeWarning,
            stacklevel=4,
        )
        u = sol.u0 if np.all(np.isfinite(sol.u0)) else np.zeros(spec.system.n_u)
        return spec.system.clip_input(u), "solver_iterate"
