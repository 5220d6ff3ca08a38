"""The certified filter's step: solve over the certificate's modes, else follow the certified tail.

One filter MPC per mode of the task's certificate (:mod:`ocbf_gym.certificates`; most tasks
have one mode, the triple integrator two).  Each step:

1. solve the mode of the last certified plan first, warm-started from that plan shifted by its
   age with the mode's backup appended (the recursive-feasibility candidate, feasible for any
   proposal), then the other modes from their backup maneuver;
2. a solved problem gives a new certified plan; so does a point the solver did not call
   optimal but that satisfies every row to ``check_tol`` (a *feasible point*: certification
   needs feasibility, not optimality);
3. if every mode fails, apply the next input of the last certified plan, and after its end
   the plan's backup, which keeps the state in the terminal set (exact model assumed): the
   step is still certified;
4. before any certified plan exists (a start outside the viable set) apply the backup of the
   current mode and report the step uncertified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..mpc import MPC, MPCSettings, MPCSolution
from ..mpc.batch import FastAttempt, SolveRequest
from ..mpc.core import Backoff
from ..objectives import StageTerm
from ..spec import ControlSpec

__all__ = ["CertifiedPlan", "CertifiedSolver", "certificate_modes"]


def certificate_modes(spec: ControlSpec) -> tuple:
    """The modes of ``spec.certificate`` as a tuple (empty without a certificate)."""
    cert = spec.certificate
    if cert is None:
        return ()
    return tuple(cert) if isinstance(cert, (tuple, list)) else (cert,)


@dataclass
class CertifiedPlan:
    """The last certified plan: its solution, its mode, and the steps since it was made."""

    solution: MPCSolution
    mode: int
    age: int = 0


def _feasible(sol: MPCSolution, check_tol: float) -> bool:
    return math.isfinite(sol.cost) and sol.max_violation <= check_tol


class CertifiedSolver:
    """The certified filter problem of a task over its certificate's modes.

    Args:
        spec: the task; ``spec.certificate`` must be set.
        form, horizon: the CBF form and N of the stage rows.
        stage_terms: extra per-stage rows.
        settings: how each mode's MPC is solved.
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: Any,
        horizon: int,
        *,
        stage_terms: tuple[StageTerm, ...] = (),
        settings: MPCSettings | None = None,
    ) -> None:
        modes = certificate_modes(spec)
        if not modes:
            raise ValueError("the task declares no certificate (ControlSpec.certificate)")
        self.spec = spec
        self.mpcs = [
            MPC.filter(spec, form, horizon, stage_terms=stage_terms, terminal=m, settings=settings)
            for m in modes
        ]
        self.backoffs: list[Backoff] = [m.backoff for m in self.mpcs]
        self.plan: CertifiedPlan | None = None
        self.mode = 0

    def twin(self) -> CertifiedSolver:
        """A solver on the same compiled MPCs with its own plan, mode and backoffs (another
        closed loop of the same task, e.g. the next sub-env of a vector env)."""
        other = object.__new__(CertifiedSolver)
        other.spec, other.mpcs = self.spec, self.mpcs
        other.backoffs = [Backoff() for _ in self.mpcs]
        other.plan, other.mode = None, 0
        return other

    @property
    def mpc(self) -> MPC:
        """The MPC of the current mode."""
        return self.mpcs[self.mode]

    def reset(self) -> None:
        for backoff in self.backoffs:
            backoff.reset()
        self.plan = None
        self.mode = 0

    def _backup(self, mode: int):
        # the backup of the set the mode's rows are built with (MPCSettings.viability_margin
        # tightens the task's): the one whose shifted stage the warm start opens compiled
        return self.mpcs[mode].transcription.terminal.backup

    def _guess(self, mode: int, x0, bp):
        mpc, plan = self.mpcs[mode], self.plan
        if plan is not None and plan.mode == mode:
            if plan.age == 0:
                return plan.solution  # shifted with its multipliers, the backup appended
            return mpc.shifted_guess(plan.solution, plan.age + 1, self._backup(mode), bp)
        return mpc.rollout_guess(x0, self._backup(mode), bp)

    def request(self, x0, u_ref, bp, mode: int | None = None) -> SolveRequest:
        """The inputs of the solve of ``mode`` (default the current one) at state ``x0``, from
        its warm start (see :meth:`solve`)."""
        m = self.mode if mode is None else mode
        guess = self._guess(m, x0, bp)
        extend = self._backup(m) if isinstance(guess, MPCSolution) else None
        return self.mpcs[m].prepare(
            x0, u_ref, bp, warm_start=guess, extend=extend, backoff=self.backoffs[m]
        )

    def solve(
        self,
        x0,
        u_ref,
        bp,
        *,
        first: tuple[SolveRequest, FastAttempt | None] | MPCSolution | None = None,
    ) -> tuple[MPCSolution, np.ndarray | None, str | None]:
        """Solve at state ``x0`` for the proposal ``u_ref`` (clipped) and barrier parameters
        ``bp``.

        Args:
            first: the current mode's request (:meth:`request`) and its fast attempt from a
                batch (or None), instead of preparing it here; or that mode's solution,
                solved elsewhere from exactly that request (:meth:`solve_steady`).

        Returns:
            (the last solution tried, the certified input to apply or None if no mode gave a
            certified plan, None or ``"feasible_point"``).
        """
        order = [self.mode] + [m for m in range(len(self.mpcs)) if m != self.mode]
        sol = None
        for m in order:
            mpc = self.mpcs[m]
            if m != order[0] or first is None:
                sol = mpc.finish(self.request(x0, u_ref, bp, m), backoff=self.backoffs[m])
            elif isinstance(first, MPCSolution):
                sol = first
            else:
                sol = mpc.finish(first[0], backoff=self.backoffs[m], attempt=first[1])
            got = self.certify(sol, m)
            if got is not None:
                return sol, *got
        return sol, None, None

    def certify(self, sol: MPCSolution, mode: int | None = None) -> tuple | None:
        """(the input to apply, None or ``"feasible_point"``) if ``sol``, a solve of ``mode``
        (default the current one), gives a certified plan (solved, or a feasible point),
        which it then becomes; else None."""
        m = self.mode if mode is None else mode
        if sol.success or _feasible(sol, self.mpcs[m].settings.check_tol):
            self.plan = CertifiedPlan(sol, m)
            self.mode = m
            return self.spec.system.clip_input(sol.u0), None if sol.success else "feasible_point"
        return None

    def solve_steady(self, obs, u_ref) -> MPCSolution | None:
        """The current mode's solve at ``obs`` when its warm start is the last certified plan
        just made (the steady state), through :meth:`MPC.solve_observation
        <ocbf_gym.mpc.MPC.solve_observation>` (one compiled call where it can): the solution
        :meth:`request` then ``finish`` would give, for ``solve(first=...)``; else None."""
        plan, m = self.plan, self.mode
        if plan is None or plan.mode != m or plan.age != 0:
            return None
        return self.mpcs[m].solve_observation(
            obs, u_ref, plan.solution, extend=self._backup(m), backoff=self.backoffs[m]
        )

    def tail(self, x0) -> tuple[np.ndarray, str, bool]:
        """(input, label, certified) after every mode failed: the last certified plan's next
        input, then its backup; without a certified plan, the current mode's backup,
        uncertified.  Ages the plan."""
        system = self.spec.system
        plan = self.plan
        if plan is None:
            return system.clip_input(self._backup(self.mode)(x0)), "backup", False
        horizon = len(plan.solution.u)
        plan.age += 1  # the plan's input for this step is its age-th
        age = plan.age
        if age < horizon:
            return system.clip_input(plan.solution.u[age]), f"previous_plan[{age}]", True
        return system.clip_input(self._backup(plan.mode)(x0)), "backup", True
