"""The MPC safety filter as a controller: the closest safe action to a proposed one.

Each call solves (Eq. 6 when N = 1, its multi-step version otherwise) ::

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
import math
from operator import truediv
from typing import Any

import numpy as np

from ..checks import as_real
from ..forms import CBFForm
from ..mpc import MPC, MPCSettings, MPCSolution
from ..mpc.batch import FastAttempt, SolveRequest
from ..mpc.core import Backoff
from ..objectives import FilterObjective, StageTerm
from ..spec import ControlSpec
from .certified import CertifiedSolver
from .filter_result import FilterResult
from .plan import PlanMemory
from .shield import ShieldMemory

__all__ = ["PendingFilter", "SafetyFilterController", "as_proposed_action"]


def as_proposed_action(proposed: Any, n_u: int) -> np.ndarray:
    """A proposed action as a float64 vector of n_u finite real numbers.

    Raises:
        ValueError: for anything else (a dict, an object or complex array, a wrong size, NaN),
            naming the value: a malformed proposal is a caller's bug, not a solver failure.
    """
    if type(proposed) is np.ndarray and proposed.shape == (n_u,) and proposed.dtype.kind == "f":
        u = proposed.astype(float)  # the common case (a policy's action), checked as below
        if all(map(math.isfinite, u.tolist())):
            return u
    arr = np.asarray(proposed) if not isinstance(proposed, (dict, str, bytes)) else None
    if arr is None or arr.dtype.kind not in "biuf":
        raise ValueError(
            f"proposed action must be {n_u} real numbers (an array of shape ({n_u},)), "
            f"got {proposed!r}"
        )
    u = arr.astype(float).ravel()
    # math.isfinite over a list: n_u is a handful, and np.isfinite(u).all() costs 5x more
    if u.shape != (n_u,) or not all(map(math.isfinite, u.tolist())):
        raise ValueError(f"proposed action must be {n_u} finite numbers, got {proposed!r}")
    return u


@dataclasses.dataclass(slots=True)  # not frozen: one per filter call, a frozen init is slower
class PendingFilter:
    """A filter call between :meth:`SafetyFilterController.begin` and ``complete``.

    Attributes:
        u_ref: the proposed action (n_u,); u_clip: clipped into the input bounds.
        obs: the observation; inputs: what the decoder read off it.
        mpc: the MPC of the first solve; request: its inputs (for a batch of that MPC).
        backoff: the backoff of this controller's loop for that MPC.
    """

    obs: Any
    u_ref: np.ndarray
    u_clip: np.ndarray
    inputs: Any
    mpc: MPC
    request: SolveRequest
    backoff: Backoff


class SafetyFilterController:
    """Minimal-intervention MPC filter built from a task's :class:`ControlSpec`.

    Args:
        spec: the task (system, barrier, decoder, backup).
        form: a CBF form or its registry name (``"dcbf"``, ``"gocbf"``, ...).
        horizon: N >= 1 (1 with ``DCBF`` is the CBF-QP of Eq. 6).
        backend: MPC backend (None: :data:`ocbf_gym.mpc.DEFAULT_BACKEND`), shorthand for
            ``settings.backend``.
        settings: how the MPC is solved (:class:`~ocbf_gym.mpc.MPCSettings`; its
            ``tail_weight`` is rho of :class:`~ocbf_gym.objectives.FilterObjective`).
        intervention_tol: relative change max_i |u_applied,i - u_ref,i| / (u_ub,i - u_lb,i)
            above which the filter counts as intervening (default 1e-3).
        warm_start: warm-start each solve from the previous one shifted by one stage.
        stage_terms: extra per-stage rows (:class:`~ocbf_gym.objectives.StageTerm`).
        certified: add the task's terminal ingredient (``spec.certificate``,
            :mod:`ocbf_gym.certificates`) so that the filter stays feasible for any proposal
            (see :attr:`FilterResult.certified`); False: the paper's filter; None (default):
            certified when the task declares a certificate.

    Raises:
        ValueError: ``certified=True`` on a task without a certificate.

    Use :meth:`from_mpc` to build a filter around an MPC that already exists (one compiled
    problem shared by the agents of :class:`~ocbf_gym.wrappers.ParallelSafetyFilter`), and
    :meth:`twin` for another closed loop on the same compiled problem(s).  Each controller
    keeps its own plans, warm starts and backoff (:class:`~ocbf_gym.mpc.core.Backoff`), so
    its actions do not depend on the other loops that share its MPC.

    :meth:`filter` is :meth:`begin` (decode, warm start: the first solve's inputs) then
    :meth:`complete` (the solve, fallbacks, result); between them a batch may compute the
    first fast attempt of many controllers at once (:mod:`ocbf_gym.mpc.batch`).  :meth:`filter`
    itself gets the same result through :meth:`~ocbf_gym.mpc.MPC.solve_observation` (one
    compiled call in the steady state).
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        backend: str | None = None,
        settings: MPCSettings | None = None,
        intervention_tol: float = 1e-3,
        warm_start: bool = True,
        stage_terms: tuple[StageTerm, ...] = (),
        certified: bool | None = None,
    ) -> None:
        if certified is not None and not isinstance(certified, (bool, np.bool_)):
            raise TypeError(f"certified must be True, False or None, got {certified!r}")
        if certified and spec.certificate is None:
            raise ValueError(
                f"certified=True but the task {spec.name or type(spec.system).__name__!r} "
                "declares no certificate (ControlSpec.certificate); give certified=False for "
                "the paper's filter"
            )
        settings = MPCSettings.coerce(settings).with_backend(backend)
        self._certified = None
        if spec.certificate is not None and certified is not False:
            self._certified = CertifiedSolver(
                spec, form, horizon, stage_terms=stage_terms, settings=settings
            )
            mpc = self._certified.mpcs[0]
        else:
            mpc = MPC.filter(spec, form, horizon, stage_terms=stage_terms, settings=settings)
        self._setup(spec, mpc, intervention_tol, warm_start)

    @classmethod
    def from_mpc(
        cls,
        spec: ControlSpec,
        mpc: MPC,
        *,
        intervention_tol: float = 1e-3,
        warm_start: bool = True,
    ) -> SafetyFilterController:
        """A filter around ``mpc`` (built with :meth:`MPC.filter`), e.g. to share one compiled
        problem between agents; its form, horizon and settings are that MPC's.

        Raises:
            TypeError: if ``mpc`` is not an MPC with a filter objective.
        """
        if not isinstance(mpc, MPC) or not isinstance(mpc.objective, FilterObjective):
            raise TypeError("mpc must be an MPC with a FilterObjective (MPC.filter(...))")
        if mpc.terminal is not None:
            raise TypeError("a filter around a certified MPC is built with certified=True")
        self = cls.__new__(cls)
        self._certified = None
        self._setup(spec, mpc, intervention_tol, warm_start)
        self._backoff = Backoff()  # the MPC is shared: its own backoff is not this loop's
        return self

    def twin(self) -> SafetyFilterController:
        """A controller of the same task on the same compiled MPC(s), with its own plans,
        warm starts and backoff, reset (another sub-env of a vector env, another agent)."""
        other = self.__class__.__new__(self.__class__)
        other.__dict__.update(self.__dict__)
        other._memory = PlanMemory()
        other._shield = ShieldMemory()
        other._backoff = Backoff()
        other.last_result = None
        if self._certified is not None:
            other._certified = self._certified.twin()
            other.mpc = other._certified.mpc
        return other

    def _setup(self, spec, mpc, intervention_tol, warm_start) -> None:
        intervention_tol = as_real("intervention_tol", intervention_tol)
        if not (np.isfinite(intervention_tol) and intervention_tol >= 0):
            raise ValueError(f"intervention_tol must be finite and >= 0, got {intervention_tol!r}")
        if not isinstance(warm_start, (bool, np.bool_)):
            raise TypeError(f"warm_start must be True or False, got {warm_start!r}")
        self.spec = spec
        self.mpc = mpc
        self._u_ranges = (spec.system.u_ub - spec.system.u_lb).tolist()
        self.certified = self._certified is not None
        self.intervention_tol = float(intervention_tol)
        self.warm_start = bool(warm_start)
        self._backoff = mpc.backoff  # this loop's; the MPC's own while it owns the MPC
        self._memory = PlanMemory()
        self._shield = ShieldMemory()
        self.last_result: FilterResult | None = None

    @property
    def horizon(self) -> int:
        return self.mpc.horizon

    @property
    def mpcs(self) -> tuple[MPC, ...]:
        """Every MPC this filter solves with: a certified filter's one per mode (each with its
        own fallback chain, :meth:`MPC.build_fallbacks <ocbf_gym.mpc.MPC.build_fallbacks>`),
        else its one MPC."""
        cert = self._certified
        return tuple(cert.mpcs) if cert is not None else (self.mpc,)

    @property
    def form(self) -> CBFForm:
        return self.mpc.form

    @property
    def settings(self) -> MPCSettings:
        return self.mpc.settings

    def reset(self) -> None:
        """Forget plans, warm starts and the MPC's solve history (call at every episode
        start)."""
        self._memory = PlanMemory()
        self._shield = ShieldMemory()
        self._backoff.reset()
        if self._certified is not None:
            self._certified.reset()
            self.mpc = self._certified.mpc
        self.last_result = None

    def check_start(self, obs: np.ndarray) -> bool:
        """Whether the certified problem is feasible at the state ``obs`` describes (the start
        is *viable*); the plan found becomes the first certified plan.  Always False for a
        filter that is not certified.

        Solves once, from the certificate's backup maneuver, with the proposal zero (clipped
        into the input bounds): feasibility does not depend on the proposal.
        """
        if not self.certified:
            return False
        sys = self.spec.system
        inputs = self.spec.decoder.decode(obs, self.horizon)
        ref = sys.clip_input(np.zeros(sys.n_u))
        _, applied, _ = self._certified.solve(inputs.x0, ref, inputs.barrier_params)
        return applied is not None

    def filter(self, obs: np.ndarray, proposed: np.ndarray) -> FilterResult:
        """The safe action closest to ``proposed`` at the state ``obs`` describes.

        Args:
            obs: the environment's observation (what ``spec.decoder`` reads).
            proposed: proposed action (n_u,), physical units; finite.

        Returns:
            A :class:`FilterResult`; its ``applied`` is what to send to the environment.

        Raises:
            ValueError: for a proposed action that is not n_u finite real numbers (a caller
                bug, not a solver failure).
        """
        # begin + complete in one, through MPC.solve_observation (the kernel's steady state)
        sys = self.spec.system
        u_ref = as_proposed_action(proposed, sys.n_u)
        u_clip = sys.clip_input(u_ref)
        if self._certified is None:
            w0 = self._memory.warm_start(self.mpc) if self.warm_start else None
            sol = self.mpc.solve_observation(obs, u_clip, w0, backoff=self._backoff)
            return self._plain(obs, u_ref, u_clip, sol, None)
        cert = self._certified
        first = cert.solve_steady(obs, u_clip)
        got = None if first is None else cert.certify(first)
        if got is not None:  # the steady state: no other mode, no tail, no decoding
            self.mpc = cert.mpc
            return self._result(obs, u_ref, u_clip, first, *got, True)
        inputs = self.spec.decoder.decode(obs, self.horizon)
        return self._certified_result(obs, u_ref, u_clip, inputs, first)

    def begin(self, obs: np.ndarray, proposed: np.ndarray) -> PendingFilter:
        """The first half of :meth:`filter`: validate, decode, warm-start; the returned
        :class:`PendingFilter` holds the first solve's inputs.

        Raises:
            ValueError: as :meth:`filter`.
        """
        sys = self.spec.system
        u_ref = as_proposed_action(proposed, sys.n_u)
        u_clip = sys.clip_input(u_ref)
        inputs = self.spec.decoder.decode(obs, self.horizon)
        cert = self._certified
        if cert is not None:
            request = cert.request(inputs.x0, u_clip, inputs.barrier_params)
            mpc, backoff = cert.mpc, cert.backoffs[cert.mode]
        else:
            w0 = self._memory.warm_start(self.mpc) if self.warm_start else None
            request = self.mpc.prepare(
                inputs.x0, u_clip, inputs.barrier_params, warm_start=w0, backoff=self._backoff
            )
            mpc, backoff = self.mpc, self._backoff
        return PendingFilter(obs, u_ref, u_clip, inputs, mpc, request, backoff)

    def complete(self, pending: PendingFilter, attempt: FastAttempt | None = None) -> FilterResult:
        """The second half of :meth:`filter` for ``pending`` (from :meth:`begin` of this
        controller, this step): solve, with the first fast attempt's answer ``attempt``
        from a batch (None: solved here), fall back, correct, report."""
        obs, u_ref, u_clip, inputs = pending.obs, pending.u_ref, pending.u_clip, pending.inputs
        if self._certified is None:
            sol = self.mpc.finish(pending.request, backoff=self._backoff, attempt=attempt)
            return self._plain(obs, u_ref, u_clip, sol, inputs)
        return self._certified_result(obs, u_ref, u_clip, inputs, (pending.request, attempt))

    def _certified_result(self, obs, u_ref, u_clip, inputs, first) -> FilterResult:
        """The certified filter's result, its current mode's first solve given by ``first``
        (:meth:`CertifiedSolver.solve <ocbf_gym.controllers.certified.CertifiedSolver.solve>`)."""
        cert = self._certified
        sol, applied, how = cert.solve(inputs.x0, u_clip, inputs.barrier_params, first=first)
        certified = applied is not None
        if applied is None:
            # every mode failed: the certified tail (or, before any plan, the backup)
            applied, how, certified = cert.tail(inputs.x0)
        self.mpc = cert.mpc
        return self._result(obs, u_ref, u_clip, sol, applied, how, certified)

    def _plain(self, obs, u_ref, u_clip, sol: MPCSolution, inputs) -> FilterResult:
        """The result of the uncertified filter's solve ``sol``: its input, or the fallback
        (``inputs``: the decoder's, or None to decode ``obs`` if a fallback needs x_0)."""
        mem = self._memory
        mem.record(sol)
        if sol.success:
            applied, how = self.spec.system.clip_input(sol.u0), None
        else:
            if inputs is None:
                inputs = self.spec.decoder.decode(obs, self.horizon)
            applied, how = mem.fallback(sol, self.spec, inputs.x0)
        return self._result(obs, u_ref, u_clip, sol, applied, how, False)

    def _result(self, obs, u_ref, u_clip, sol, applied, how, certified) -> FilterResult:
        """The :class:`FilterResult` of applying ``applied`` (after the shield, if any)."""
        lookahead = None
        if self.spec.shield is not None and not certified:
            applied, evasion, lookahead = self.spec.shield.correct(
                self.spec, self._shield, obs, np.asarray(applied, dtype=float), u_clip
            )
            how = evasion or how
        applied = np.asarray(applied, dtype=float)
        sol = sol.annotated(how, applied)
        # in Python floats: n_u is a handful, and numpy's per-call cost would be most of it
        d = (applied - u_clip).tolist()
        relative = max(map(abs, map(truediv, d, self._u_ranges)))
        result = FilterResult._of(
            proposed=u_ref,
            applied=applied,
            intervened=relative > self.intervention_tol,
            correction=math.hypot(*d),  # the 2-norm
            fallback=how,
            solution=sol,
            certified=certified,
            lookahead_safe=lookahead,
        )
        self.last_result = result
        return result

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_memory"] = PlanMemory()
        state["_shield"] = ShieldMemory()
        state["last_result"] = None
        return state

    def __repr__(self) -> str:
        return f"SafetyFilterController({self.mpc!r})"
