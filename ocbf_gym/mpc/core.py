"""``MPC``: finite-horizon optimal control with a CBF form, built once, solved many times.

The problem is transcribed once (:mod:`~ocbf_gym.mpc.transcription`); each solve only sets the
measured state, the reference and the barrier parameters.  ``MPC.solve`` never raises on a
solver failure: it returns an :class:`~ocbf_gym.mpc.solution.MPCSolution` with
``success=False``, the solver's status and the last iterate.

**Before any solver**, where the problem's free optimum (the minimiser of a separable
quadratic cost over the variable bounds alone, :mod:`~ocbf_gym.mpc.free_optimum`) satisfies
every row and bound exactly, it is the solution (backend :data:`FREE_OPTIMUM`), whatever the
backend (``MPCSettings.free_optimum``).

**The fallback chain** of a fast backend answers each solve the free optimum does not: the
fast solver from the warm start, a retry or a second solver, a crossover, the rescues, proofs
of infeasibility and the reference backend, IPOPT, in turn until one answer passes the check
(:class:`~ocbf_gym.mpc.chain.FallbackChain`, whose module docstring gives the rule).  With
``MPCSettings.cold_retry``, a failed warm-started solve is repeated from the cold guess.

The backoff is the memory of one closed loop (:class:`~ocbf_gym.mpc.backoff.Backoff`); loops
that share one MPC pass their own to :meth:`MPC.finish`.  :meth:`MPC.solve` is
:meth:`MPC.prepare` then :meth:`MPC.finish`, which a batched solve (:mod:`ocbf_gym.mpc.batch`)
can give the first fast attempt's answer, computed elsewhere.

**Determinism.**  The same inputs give the same outputs bit for bit: the backend's
implementation is fixed when the MPC is built (a generated solver is compiled, or loaded from
an intact cached copy, before the first solve), and the only state carried between solves is
the backoff, which :meth:`MPC.reset` clears (controllers call it at every episode start).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from .. import backends as _backends
from .. import forms as _forms
from ..certificates import TerminalIngredient
from ..forms import CBFForm
from ..objectives import FilterObjective, Objective, StageTerm, TrackingObjective
from ..spec import ControlSpec
from .backoff import SKIPPED, Backoff
from .batch import FastAttempt, SolveRequest
from .chain import CERTIFICATE, PROVED, VERTEX_CERTIFICATE, FallbackChain
from .check import check_function
from .free_optimum import FREE_OPTIMUM, FreeOptimum, free_optimum_function
from .free_optimum import STATUS as FREE_STATUS
from .kernel import StepKernel
from .settings import MPCSettings
from .solution import MPCSolution
from .solvers import FastSolver, build_fast
from .transcription import Transcription, check_problem
from .warmstart import WarmStart

__all__ = [
    "CERTIFICATE", "FREE_OPTIMUM", "MAX_HORIZON", "MPC", "SKIPPED", "VERTEX_CERTIFICATE",
    "Backoff",
]  # fmt: skip

#: The longest horizon accepted (the problem is built symbolically stage by stage and compiled
#: as C code, both growing linearly with N, so a horizon beyond this is a mistake).
MAX_HORIZON = 1000


class MPC:
    """Finite-horizon optimal control with a CBF form, compiled once.

    Args:
        spec: the task (system, barrier, number of barriers, nominal cost).
        form: a :class:`~ocbf_gym.forms.CBFForm` or a registry name.
        horizon: N, 1 <= N <= :data:`MAX_HORIZON`.
        objective: the cost; default the spec's tracking cost of Eq. (23).
        stage_terms: extra per-stage constraints with their own variables (e.g. a CLF with
            slack, :class:`~ocbf_gym.objectives.StageTerm`); their variables follow v_k in the
            stage's block and are returned in ``MPCSolution.extra`` as (N, n_var) arrays.
        terminal: rows on the last predicted state that make the problem recursively
            feasible (:class:`~ocbf_gym.certificates.TerminalIngredient`, e.g. the task's
            ``ControlSpec.certificate``), or None (the paper's problem); with one, the state
            bounds and the ingredient are tightened by ``settings.viability_margin``
            (:meth:`~ocbf_gym.certificates.TerminalIngredient.tightened`; the tightened
            ingredient is ``transcription.terminal``, this attribute the one given).
        settings: how it is solved (:class:`~ocbf_gym.mpc.MPCSettings`; None: the defaults).
        backend: shorthand for ``settings.backend`` (giving both, different, is an error).

    Raises:
        ValueError: for a horizon out of range, an unknown backend or option, or a form that
            does not fit N.
        TypeError: for a spec, objective or stage term of the wrong type.

    Attributes:
        n_solves: solves so far.
        n_backend_fallbacks: solves whose fast answer was rejected (the rescue's or IPOPT's
            answer used instead).
        n_backend_skips: solves that skipped the fast backend after a recent rejection
            (backoff).
        n_rescues: solves the rescue answered.
        n_free: solves answered by their free optimum (no solver ran,
            :mod:`~ocbf_gym.mpc.free_optimum`).
        n_infeasible_proved: solves proved infeasible (:mod:`~ocbf_gym.mpc.vertex_bound`,
            :mod:`~ocbf_gym.mpc.infeasibility`; also counted in ``n_backend_fallbacks``).
        backend_impl: how the backend runs: ``"interpreted"``, ``"generated"`` (compiled C),
            ``"interpreted (...)"`` (a generated backend without its compiled code, and why),
            ``"unsupported"`` (the backend cannot take this problem; IPOPT solves every step).
        fallbacks: the fallback chain (:class:`~ocbf_gym.mpc.chain.FallbackChain`): the
            solvers that answer where the fast solver's answer is rejected, and their rule.
        objective_scale: the factor the fast solver multiplies the objective by (1 unless
            the backend has ``objective_scaling``); costs and multipliers of every solution
            are in the unscaled objective's units.
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: CBFForm | str = "dcbf",
        horizon: int = 8,
        *,
        objective: Objective | None = None,
        stage_terms: tuple[StageTerm, ...] | list[StageTerm] = (),
        terminal: TerminalIngredient | None = None,
        settings: MPCSettings | None = None,
        backend: str | None = None,
    ) -> None:
        horizon = check_problem(spec, horizon, objective, stage_terms, terminal, MAX_HORIZON)
        self.settings = MPCSettings.coerce(settings).with_backend(backend)
        self.spec = spec
        self.form = _forms.resolve(form)
        self.horizon = horizon
        self.form.check_horizon(self.horizon)
        self.objective = objective if objective is not None else TrackingObjective(spec.cost)
        self.stage_terms = tuple(stage_terms)
        self.terminal = terminal
        self._build()

    @classmethod
    def filter(
        cls,
        spec: ControlSpec,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        stage_terms: tuple[StageTerm, ...] = (),
        terminal: TerminalIngredient | None = None,
        settings: MPCSettings | None = None,
    ) -> MPC:
        """The safety-filter MPC (cost of :class:`~ocbf_gym.objectives.FilterObjective` with
        ``settings.tail_weight``; the reference of each solve is the proposed action)."""
        settings = MPCSettings.coerce(settings)
        objective = FilterObjective(tail_weight=settings.tail_weight)
        return cls(
            spec,
            form,
            horizon,
            objective=objective,
            stage_terms=stage_terms,
            terminal=terminal,
            settings=settings,
        )

    # ------------------------------------------------------------------ building
    @property
    def backend(self) -> str:
        """The backend that runs: ``settings.resolved_backend``, or the one its rule names for
        this problem (the default ``"auto"``, :mod:`ocbf_gym.backends.auto`)."""
        return self.fallbacks.backend_name

    def _tightened_terminal(self) -> tuple[TerminalIngredient | None, np.ndarray | None]:
        """The terminal ingredient the rows are built with and the state bounds' margin at
        stage N (``MPCSettings.viability_margin`` of each finite range), or the given
        ingredient and None: no ingredient, no margin, no finite state bound, or an
        ingredient that cannot be tightened."""
        rho, sys = self.settings.viability_margin, self.spec.system
        if self.terminal is None or rho == 0:
            return self.terminal, None
        finite = np.isfinite(sys.x_lb) & np.isfinite(sys.x_ub)
        margin = rho * np.where(finite, sys.x_ub - sys.x_lb, 0.0)
        tight = self.terminal.tightened(sys, margin) if np.any(margin > 0) else None
        return (self.terminal, None) if tight is None else (tight, margin)

    def _build(self) -> None:
        terminal, margin = self._tightened_terminal()
        self._tr = Transcription(
            self.spec, self.form, self.horizon, self.objective, self.stage_terms, terminal,
            state_margin=margin,
        )  # fmt: skip
        self._warm = WarmStart(self._tr)
        self.n_solves = 0
        self.n_backend_fallbacks = 0
        self.n_backend_skips = 0
        self.n_rescues = 0
        self.n_infeasible_proved = 0
        self.n_free = 0
        self.backoff = Backoff()  # of the loop that calls solve()
        tr = self._tr
        backend = _backends.resolve(self.settings.resolved_backend, tr.nlp, tr.structure)
        free_fn = None
        if self.settings.free_optimum:
            free_fn = free_optimum_function(tr, check_function(tr))
        fast = None
        if not backend.reference:
            fast = build_fast(self._tr, backend, self.settings, free_fn)
        self._fast: FastSolver | None = fast
        self.fallbacks = FallbackChain(tr, backend, self.settings, fast, self._warm)
        self._kernels: dict[tuple, StepKernel | None] = {}  # (decoded ref., extended), at 1st use
        if fast is not None and fast.free is not None:
            free_fn = fast.free  # compiled with the solver
        self._free = None if free_fn is None else FreeOptimum(free_fn, tr)
        # the free start only with linear dynamics: on the unicycle swarm (nonlinear) FATROP
        # from the free point left more steps to IPOPT (Backend.free_start)
        self._free_start = (
            self._free is not None
            and fast is not None
            and backend.free_start
            and _backends.auto.linear_dynamics(tr.nlp, tr.structure)
        )
        if fast is None:
            self.backend_impl = "unsupported" if self.fallbacks.unsupported else "interpreted"
            self.objective_scale = 1.0
        else:
            self.backend_impl = fast.impl
            self.objective_scale = fast.objective_scale

    # ------------------------------------------------------------------ queries
    @property
    def n_barriers(self) -> int:
        return self._tr.nb

    @property
    def transcription(self) -> Transcription:
        """The NLP (expressions, bounds, layout)."""
        return self._tr

    @property
    def fast_solver(self) -> FastSolver | None:
        """The fast backend's solver (None for IPOPT, or a backend that cannot take the
        problem); a batch maps its compiled function (:mod:`ocbf_gym.mpc.batch`)."""
        return self._fast

    def reset(self) -> None:
        """Forget the recent solve history (the backoff run); call between episodes, so that
        an episode's solves do not depend on the previous episode's."""
        self.backoff.reset()

    def build_fallbacks(self) -> MPC:
        """Build the fallback chain's solvers now instead of at their first use: the rescues,
        the proof's LP, both IPOPTs (:meth:`finish`) and the step kernel.  Otherwise each is
        built by the first step that needs it, and that step pays for the build, in the
        fallback path, where a deadline matters most (tens of milliseconds at N = 8: ~35 ms
        for the first rescue of the double-integrator filter).  A loop with a deadline calls
        this once before it starts; the answers do not change.  Returns the MPC."""
        self.fallbacks.build()
        self._kernel(True, self.terminal is not None)  # a filter's (a certified one extends)
        return self

    def wants_fast(self, backoff: Backoff | None = None) -> bool:
        """Whether the next solve of the loop with ``backoff`` (default the MPC's own) starts
        with the fast solver (it has one and the backoff skips none: neither to the rescues
        nor to a second solver)."""
        backoff = self.backoff if backoff is None else backoff
        return self._fast is not None and backoff.skip_left <= 0 and backoff.pilot_left <= 0

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Cold-start guess: hold x_0, zero input (clipped into bounds), the form's default."""
        return self._warm.initial(x0)

    def _cold_guess(self, p: np.ndarray) -> np.ndarray:
        """The cold-start guess of the solve with parameters ``p`` (x_0 is p's head)."""
        return self.fallbacks.cold_guess(p)

    def rollout_guess(self, x0: np.ndarray, policy, barrier_params=None) -> np.ndarray:
        """Guess that follows ``policy`` (``x -> u``) from ``x0`` over the horizon (see
        :meth:`~ocbf_gym.mpc.warmstart.WarmStart.rollout`)."""
        p = self._tr.param_vector(x0, None, barrier_params)
        return self._warm.rollout(x0, policy, p)

    def shifted_guess(
        self, solution: MPCSolution, steps: int = 1, extend=None, barrier_params=None
    ) -> np.ndarray:
        """Warm start from ``solution`` shifted by ``steps`` stages (the tail repeats its
        last input, or follows ``extend``; see :meth:`~ocbf_gym.mpc.warmstart.WarmStart.
        shifted`)."""
        p = None
        if extend is not None and barrier_params is not None:
            p = self._tr.param_vector(solution.x[0], None, barrier_params)
        return self._warm.shifted(solution, steps, extend, p)

    # ------------------------------------------------------------------ solving
    def solve(
        self,
        x0,
        reference=None,
        barrier_params=None,
        *,
        warm_start: MPCSolution | np.ndarray | None = None,
        extend=None,
    ) -> MPCSolution:
        """Solve the MPC from state ``x0``.

        Args:
            x0: measured state (n_x,).
            reference: goal state (tracking objective) or proposed action (filter objective);
                zeros if None.
            barrier_params: (n_barriers, n_params) static, or (n_barriers, N+1, n_params).
            warm_start: a previous solution (shifted by one stage), a raw guess of the
                decision vector, or None for a cold start.
            extend: with a previous solution, the policy (``x -> u``) that fills the stage
                the shift opens (default: its last input repeats), e.g. a certificate's
                backup, which makes the shifted certified plan feasible.

        Returns:
            An :class:`MPCSolution`; ``success=False`` (never an exception) when the solver
            fails or the point violates a constraint (see the module docstring for the
            fallback chain of a fast backend).

        Raises:
            ValueError: if an input has the wrong shape or is not finite.
        """
        request = self.prepare(x0, reference, barrier_params, warm_start=warm_start, extend=extend)
        return self.finish(request)

    def solve_observation(
        self,
        obs: np.ndarray,
        reference: np.ndarray | None = None,
        warm_start: MPCSolution | np.ndarray | None = None,
        *,
        extend=None,
        backoff: Backoff | None = None,
    ) -> MPCSolution:
        """:meth:`solve` from the inputs the spec's decoder reads off ``obs``.

        The answer is the one of ``decode`` then :meth:`prepare` and :meth:`finish`, bit for
        bit; the steady state of a closed loop (a warm start from the previous solution, a
        :class:`~ocbf_gym.spec.SliceDecoder`, a generated fast solver not skipped by the
        backoff) runs in one compiled call (:mod:`~ocbf_gym.mpc.kernel`).

        Args:
            obs: the observation (what ``spec.decoder`` reads).
            reference: the objective's reference (a filter's proposed action); None: the
                decoder's ``x_ref``.
            warm_start, extend, backoff: as :meth:`prepare` (``extend``, a certified
                filter's backup, only for a ``warm_start`` that is a solution).

        Raises:
            ValueError: for an observation the decoder rejects, or inputs :meth:`prepare`
                rejects.
        """
        backoff = self.backoff if backoff is None else backoff
        if isinstance(warm_start, MPCSolution) and self.wants_fast(backoff):
            kernel = self._kernel(reference is None, extend is not None)
            if kernel is not None:
                sol = kernel.solve(self, obs, reference, warm_start, backoff, extend)
                if sol is not None:
                    return sol
        inputs = self.spec.decoder.decode(obs, self.horizon)
        ref = inputs.x_ref if reference is None else reference
        request = self.prepare(
            inputs.x0,
            ref,
            inputs.barrier_params,
            warm_start=warm_start,
            extend=extend,
            backoff=backoff,
        )
        return self.finish(request, backoff=backoff)

    def _kernel(self, decoded_reference: bool, extended: bool = False) -> StepKernel | None:
        key = (decoded_reference, extended)
        kernel = self._kernels.get(key, False)
        if kernel is False:
            free = None if self._free is None else self._free.fn
            kernel = StepKernel.build(
                self._tr, self._fast, self.spec.decoder, self._warm, decoded_reference, extended,
                free, self._free_start,
            )  # fmt: skip
            self._kernels[key] = kernel
        return kernel

    def prepare(
        self,
        x0,
        reference=None,
        barrier_params=None,
        *,
        warm_start: MPCSolution | np.ndarray | None = None,
        extend=None,
        backoff: Backoff | None = None,
    ) -> SolveRequest:
        """The numeric inputs of a solve (arguments as :meth:`solve`), for :meth:`finish`;
        ``backoff``: the calling loop's (default the MPC's own, :attr:`backoff`), whose run
        of misleading warm starts may drop the shifted multipliers (:mod:`.backoff`).

        Raises:
            ValueError: if an input has the wrong shape or is not finite.
        """
        p = self._tr.param_vector(x0, reference, barrier_params)
        backoff = self.backoff if backoff is None else backoff
        free = self._free_solution(p)
        if free is not None and isinstance(warm_start, MPCSolution):
            # no solver runs: the shift is not needed, but its multipliers would have asked
            # the backoff (as the step kernel does), which counts the steps that keep them
            lx, lg, tr = warm_start.lam_x, warm_start.lam_g, self._tr
            if lx is not None and lg is not None and lx.shape == (tr.n_w,):
                if lg.shape == (tr.n_g,):  # as WarmStart.shifted_duals
                    backoff.keeps_duals()
            return SolveRequest(p, free.w, None, True, free)
        w0, lam = self._warm.guess(p, warm_start, extend)
        if lam is not None and not backoff.keeps_duals():
            lam = None
        if free is None and self._free_start and math.isfinite(self._free.size[0]):
            w0 = self._free.w.copy()  # Backend.free_start: the free point, not the shift
        return SolveRequest(p, w0, lam, warm_start is not None, free)

    def _free_solution(self, p: np.ndarray) -> MPCSolution | None:
        """The solution at ``p`` when the free optimum satisfies every row and bound
        (:mod:`~ocbf_gym.mpc.free_optimum`), else None (the point stays in the buffer)."""
        free = self._free
        if free is None:
            return None
        t0 = time.perf_counter()
        if not free.holds(p):
            return None
        lam = (free.lam_x.copy(), free.lam_g.copy())
        return self._solution(
            free.w.copy(), p, FREE_STATUS, True, 0, time.perf_counter() - t0, FREE_OPTIMUM,
            float(free.kkt[0]), lam, free,
        )  # fmt: skip

    def finish(
        self,
        request: SolveRequest,
        *,
        backoff: Backoff | None = None,
        attempt: FastAttempt | None = None,
    ) -> MPCSolution:
        """Solve ``request`` (from :meth:`prepare`) through the fallback chain.

        Args:
            request: the solve's inputs.
            backoff: the calling loop's backoff (default the MPC's own, :attr:`backoff`).
            attempt: the first fast solve's answer, computed elsewhere (a batch) from exactly
                ``request``'s inputs; None: the fast solver runs here.  Given only when
                :meth:`wants_fast` said so.
        """
        if request.free is not None:  # the free optimum: no solver runs
            self.n_solves += 1
            self.n_free += 1
            return request.free
        p, w0, lam = request.p, request.w0, request.lam
        backoff = self.backoff if backoff is None else backoff
        sol = self.fallbacks.run(p, w0, lam, backoff, attempt, self)
        proved = sol.status in PROVED  # no guess can help
        if sol.success or not self.settings.cold_retry or not request.warm or proved:
            return sol
        retry = self.fallbacks.run(p, self._cold_guess(p), None, backoff, None, self)
        best = retry if retry.success else sol
        return dataclasses.replace(best, solve_time=sol.solve_time + retry.solve_time)

    def _solution(
        self, w, p, status, solver_ok, iterations, elapsed, backend, kkt, lam, check=None
    ):
        """The :class:`MPCSolution` of ``w`` (:meth:`FallbackChain.solution
        <ocbf_gym.mpc.chain.FallbackChain.solution>`)."""
        return self.fallbacks.solution(
            w, p, status, solver_ok, iterations, elapsed, backend, kkt, lam, check
        )

    # ------------------------------------------------------------------ pickling
    def __repr__(self) -> str:
        return (
            f"MPC(form={self.form!r}, horizon={self.horizon}, backend={self.backend!r}, "
            f"n_barriers={self.n_barriers})"
        )

    def __getstate__(self) -> dict[str, Any]:
        return {
            "spec": self.spec,
            "form": self.form,
            "horizon": self.horizon,
            "objective": self.objective,
            "stage_terms": self.stage_terms,
            "terminal": self.terminal,
            "settings": self.settings,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("terminal", None)
        self.__dict__.update(state)
        self._build()
