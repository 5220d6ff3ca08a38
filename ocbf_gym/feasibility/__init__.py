"""Feasibility-region maps: solve the first MPC step at every state of a grid (Sec. 5.2 (1)).

The paper's Fig. 7 (and ref. [4]'s feasibility figures) ask, for each initial state x_0 of a
grid, whether the MPC with a given CBF form has a feasible solution at the first time step.
:func:`feasibility_map` answers that for any task (any :class:`~ocbf_gym.spec.ControlSpec`,
i.e. any environment's ``control_spec()``) and any form; :func:`feasibility_maps` maps several
forms over one grid in one worker pool.

Every point gets one of four statuses (:data:`STATUSES`):

``"feasible"``
    the solver converged and the returned point satisfies every constraint to ``check_tol``
    (``MPCSolution.success``).
``"infeasible"``
    the solver reported infeasibility (its status contains "infeasib", e.g. IPOPT's
    ``Infeasible_Problem_Detected``) *and*, with ``cross_check=True`` (default), an independent
    elastic (phase-1) problem confirms it: minimising the total violation of the CBF rows (and
    of finite state bounds) under the dynamics and input bounds gives a minimum > ``check_tol``.
``"failed"``
    any other outcome: iteration limit, restoration failure, numerical trouble, a "converged"
    point that violates a constraint, or a reported infeasibility the phase-1 problem does not
    confirm (it finds a point with violation <= ``check_tol``).
``"unsafe"``
    min_i h_i(x_0) <= 0: the state is outside the safe set, so it is not solved and not counted
    (the paper's grids count safe initial states only).

The phase-1 value is stored for every solved point that is not feasible (``phase1``; NaN where
it was not run), so a failure can be told apart from a likely infeasibility; an unbounded form
variable (ODCBF's omega, GOCBF's S) is capped at :data:`PHASE1_VARIABLE_CAP` there (see
:class:`~ocbf_gym.feasibility.phase1.Phase1` for why).  ``plan_h_min`` records the smallest h
along each returned plan, so a "feasible" plan that passes through the unsafe set between
constrained steps (GCBF) shows.

Both problems are nonlinear and nonconvex for a ball barrier (h = x^2 + v^2 + a^2 - 1 makes
h(x_{k+1}) >= (1-gamma) h(x_k) a difference of convex functions), and both solvers are local:
"infeasible" means *locally* infeasible from the cold start, confirmed by a second, differently
posed local problem, not a global certificate.

Each solve is a cold start (``MPC.initial_guess``: hold x_0, zero input, the form's default
variable), so the result at a point does not depend on the order of the sweep or on the worker
that solved it.  Each worker process compiles each problem once (a module-level cache keyed by
the problem's definition) and receives chunks of grid points.
"""

from __future__ import annotations

from .compute import feasibility_map, feasibility_maps
from .map import FAILED, FEASIBLE, INFEASIBLE, STATUSES, UNSAFE, FeasibilityMap, grid_points
from .phase1 import PHASE1_VARIABLE_CAP

__all__ = [
    "FAILED",
    "FEASIBLE",
    "INFEASIBLE",
    "PHASE1_VARIABLE_CAP",
    "STATUSES",
    "UNSAFE",
    "FeasibilityMap",
    "feasibility_map",
    "feasibility_maps",
    "grid_points",
]
