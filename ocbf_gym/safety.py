"""The MPC safety filter as a controller: the closest safe action to a proposed one.

Each call solves (Eq. 6 when N = 1, its multi-step version otherwise)

    min_{u_0..u_{N-1}}  ||u_0 - u_ref||^2 + rho sum_{k>=1} ||u_k||^2   (FilterObjective)
    s.t.  x_{k+1} = f(x_k, u_k),  state and input bounds              (Eq. 7b, 7c)
          the CBF form's rows on h(x_0..x_N)                          (Eq. 11/13/14e/17/19e)

with u_ref the proposed action, and x_0 and the barrier parameters read off the observation by
the task's :class:`~ocbf_gym.spec.ControlSpec` decoder.  With ``DCBF`` and N = 1 this is the
classic CBF-QP; with ``OCBF``/``GOCBF`` the filter optimises its own restriction level
(gamma_k / S_k), which is the paper's point.

**Fallback** when a solve fails (solver failure or a returned point that violates a constraint,
see :class:`~ocbf_gym.mpc.MPCSolution`): the next input of the last *successful* plan, shifted by
the number of steps since it was computed, while that plan lasts (``age < N``; the standard
recursive-feasibility argument of MPC); then the spec's backup action (``spec.backup``, e.g.
braking); if the spec has none, the solver's last iterate clipped into the input bounds, with a
warning.  The filter never raises on a failed solve.

The proposed action is first clipped into the input bounds (the environments clip it anyway),
so clipping by the action box is not an intervention.  The *correction* is
``||u_applied - clip(u_ref)||_2`` in action units; the filter *intervened* when some input moved
by more than ``intervention_tol`` (default 1e-3) times its range ``u_ub - u_lb``, i.e. by more
than 0.1 % of the actuator range.  The threshold is relative so that it means the same for
m/s^2 and for newtons, and well above solver noise: an interior-point solver (IPOPT) returns
u_0 up to ~1e-4 inside a bound that the proposed action sits on (a degenerate active bound,
whose multiplier is zero, converges only like sqrt(mu)), which is no intervention; the SQP
backends return such a u_0 exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .checks import as_real
from .controllers import PlanMemory
from .forms import CBFForm
from .mpc import MPC, MPCSolution
from .objectives import FilterObjective
from .spec import ControlSpec

__all__ = ["FilterResult", "SafetyFilterController"]


@dataclasses.dataclass(frozen=True)
class FilterResult:
    """What one filter call did.

    Attributes:
        proposed: the proposed action as given (n_u,).
        applied: the action to apply (n_u,), within the input bounds.
        intervened: some input moved by more than ``intervention_tol`` times its range.
        correction: ``||applied - clip(proposed)||_2`` in action units.
        fallback: None when the solve succeeded, else ``"previous_plan[i]"``, ``"backup"`` or
            ``"solver_iterate"``.
        solution: the :class:`~ocbf_gym.mpc.MPCSolution` of the solve (``applied`` and
            ``fallback`` filled in).
    """

    proposed: np.ndarray
    applied: np.ndarray
    intervened: bool
    correction: float
    fallback: str | None
    solution: MPCSolution

    def as_info(self) -> dict[str, Any]:
        """The ``info["safety"]`` dictionary of the wrappers.

        Keys: ``proposed``, ``applied`` (n_u,); ``intervened`` (bool); ``correction`` (float);
        ``status`` (solver status), ``success`` (bool), ``infeasible`` (not success),
        ``solve_time`` [s], ``iterations``; ``variable`` (the form's variable name or None)
        and ``gamma`` / ``S`` / ``omega`` (n_barriers, N) for the form that has it, else None;
        ``h`` (n_barriers, N+1) barrier values along the filter's plan; ``h0`` (n_barriers,)
        at the current state; ``fallback`` (None or which fallback); ``fallback_used`` (bool).
        """
        sol = self.solution
        return {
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
        }


class SafetyFilterController:
    """Minimal-intervention MPC filter built from a task's :class:`ControlSpec`.

    Args:
        spec: the task (system, barrier, decoder, backup).
        form: a CBF form or its registry name (``"dcbf"``, ``"gocbf"``, ...).
        horizon: N >= 1 (1 with ``DCBF`` is the CBF-QP of Eq. 6).
        backend: MPC backend (None: :data:`ocbf_gym.mpc.DEFAULT_BACKEND`).
        tail_weight: rho of :class:`~ocbf_gym.objectives.FilterObjective`.
        intervention_tol: relative change max_i |u_applied,i - u_ref,i| / (u_ub,i - u_lb,i)
            above which the filter counts as intervening (default 1e-3).
        warm_start: warm-start each solve from the previous one shifted by one stage.
        solver_options: passed to the solver.
        mpc_kwargs: further keyword arguments of :class:`~ocbf_gym.mpc.MPC` (``check_tol``,
            ``stage_terms``).
        mpc: an already built MPC (with a :class:`FilterObjective`) to share, e.g. between the
            agents of :class:`~ocbf_gym.wrappers.ParallelSafetyFilter`; the form, horizon,
            backend, tail weight and solver options are then that MPC's, and giving any of
            them raises ``ValueError``.
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        backend: str | None = None,
        tail_weight: float = 1e-3,
        intervention_tol: float = 1e-3,
        warm_start: bool = True,
        solver_options: dict[str, Any] | None = None,
        mpc: MPC | None = None,
        **mpc_kwargs: Any,
    ) -> None:
        intervention_tol = as_real("intervention_tol", intervention_tol)
        if not (np.isfinite(intervention_tol) and intervention_tol >= 0):
            raise ValueError(f"intervention_tol must be finite and >= 0, got {intervention_tol!r}")
        self.spec = spec
        if mpc is None:
            mpc = MPC(
                spec,
                form,
                horizon,
                objective=FilterObjective(tail_weight=tail_weight),
                backend=backend,
                solver_options=solver_options,
                **mpc_kwargs,
            )
        else:
            if not isinstance(mpc, MPC) or not isinstance(mpc.objective, FilterObjective):
                raise TypeError("a shared mpc must be an MPC with a FilterObjective")
            given = {
                "form": form != "dcbf",
                "horizon": horizon != 1,
                "backend": backend is not None,
                "tail_weight": tail_weight != 1e-3,
                "solver_options": bool(solver_options),
                **{k: True for k in mpc_kwargs},
            }
            clash = [k for k, v in given.items() if v]
            if clash:
                raise ValueError(
                    f"with a shared mpc, {', '.join(clash)} must not be given: they are that "
                    f"MPC's own ({mpc!r})"
                )
        self.mpc = mpc
        self.intervention_tol = float(intervention_tol)
        self.warm_start = bool(warm_start)
        self._memory = PlanMemory()
        self.last_result: FilterResult | None = None

    @property
    def horizon(self) -> int:
        return self.mpc.horizon

    @property
    def form(self) -> CBFForm:
        return self.mpc.form

    def reset(self) -> None:
        """Forget plans, warm starts and the MPC's solve history (call at every episode
        start)."""
        self._memory = PlanMemory()
        self.mpc.reset()
        self.last_result = None

    def filter(self, obs: np.ndarray, proposed: np.ndarray) -> FilterResult:
        """The safe action closest to ``proposed`` at the state ``obs`` describes.

        Args:
            obs: the environment's observation (what ``spec.decoder`` reads).
            proposed: proposed action (n_u,), physical units; finite.

        Returns:
            A :class:`FilterResult`; its ``applied`` is what to send to the environment.

        Raises:
            ValueError: for a proposed action of the wrong size or not finite (a caller bug,
                not a solver failure).
        """
        sys = self.spec.system
        u_ref = np.asarray(proposed, dtype=float).ravel()
        if u_ref.shape != (sys.n_u,) or not np.all(np.isfinite(u_ref)):
            raise ValueError(f"proposed action must be {sys.n_u} finite numbers, got {proposed!r}")
        u_clip = sys.clip_input(u_ref)
        inputs = self.spec.decoder.decode(obs, self.horizon)
        mem = self._memory
        w0 = mem.warm_start(self.mpc) if self.warm_start else None
        sol = self.mpc.solve(inputs.x0, u_clip, inputs.barrier_params, warm_start=w0)
        mem.record(sol)
        if sol.success:
            applied, how = sys.clip_input(sol.u0), None
        else:
            applied, how = mem.fallback(sol, self.spec, inputs.x0)
        applied = np.asarray(applied, dtype=float)
        sol = sol.annotated(how, applied)
        correction = float(np.linalg.norm(applied - u_clip))
        relative = float(np.max(np.abs(applied - u_clip) / (sys.u_ub - sys.u_lb), initial=0.0))
        result = FilterResult(
            proposed=u_ref,
            applied=applied,
            intervened=relative > self.intervention_tol,
            correction=correction,
            fallback=how,
            solution=sol,
        )
        self.last_result = result
        return result

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_memory"] = PlanMemory()
        state["last_result"] = None
        return state

    def __repr__(self) -> str:
        return f"SafetyFilterController({self.mpc!r})"
