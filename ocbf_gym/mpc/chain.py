"""``FallbackChain``: what answers a solve the free optimum does not, in turn, until one passes.

Per solve of a fast backend (:meth:`FallbackChain.run`):

1. the fast solver from the warm start (the last plan shifted, with its shifted multipliers);
2. if rejected (:func:`~ocbf_gym.mpc.check.accepts`) and it had multipliers, once more from
   zero multipliers (the shifted ones can mislead an SQP; skipped for a backend that ignores
   initial multipliers, ``Backend.dual_warm_start``, and where the rejected answer was
   infeasible and the affine rows prove, as in 4, that no answer can pass), or, for a backend
   with a second solver (``Backend.second``), that solver from the same guess instead (its
   answer the one the crossover, 3, starts from); if the retry from zero multipliers is
   accepted, the next 8, 16, 32, 64 solves of the loop (doubling with each such event of
   the episode) start from zero multipliers, until one of them is rejected
   (:mod:`~ocbf_gym.mpc.backoff`);
3. if still rejected and the backend names a ``crossover`` (FATROP: the generated SQP, with
   every QP convexified on linear dynamics, ``Backend.crossover_linear``), that backend from
   the rejected answer and its active multipliers, when that answer is feasible and close to
   a KKT point (``Backend.crossover_kkt``);
4. if still rejected, the backend's *rescues* in turn (``Backend.rescue``: the SQP with DAQP,
   then, when one of the answers so far was feasible (the problem then is), the SQP with
   ProxQP; robust where the feasible set has almost no interior,
   :mod:`~ocbf_gym.backends.sqp`) from the same guess, each answer accepted by the same test;
   if rejected too, the reference backend (IPOPT) from that guess
   (``MPCSolution.fallback_backend`` names which answered, ``MPC.n_backend_fallbacks``,
   ``MPC.n_rescues``); after an answer of IPOPT's the next 1, 2, 4, ... (at most
   ``backoff_max``) solves skip the fast backend and go straight to the rescues and IPOPT
   (failures come in runs, and a failing fast attempt is wasted time); where every answer
   tried was infeasible, IPOPT runs with its heuristic for a likely infeasible problem
   (:data:`~ocbf_gym.mpc.solvers.EXPECT_INFEASIBLE`);
   before the rescues, where every answer so far was infeasible (or none was tried), a row
   over its variables' box (:mod:`~ocbf_gym.mpc.vertex_bound`: the first stage's CBF rows,
   quadratics in u_0, and affine rows such as its dynamics gap) or else one LP over the
   affine rows and the bounds (:mod:`~ocbf_gym.mpc.infeasibility`) may prove that no point
   can pass the check: the solve then fails at once (status
   :data:`~ocbf_gym.mpc.vertex_bound.STATUS`, backend :data:`VERTEX_CERTIFICATE`, or
   :data:`~ocbf_gym.mpc.infeasibility.STATUS`, backend :data:`CERTIFICATE`; the guess as its
   point), without the rescues, IPOPT or the backoff,
   whose answers could not succeed (``MPCSettings.prove_infeasible``).

Without a fast solver (IPOPT the backend, or a backend that cannot take the problem) IPOPT
answers every solve.  The chain keeps no state between solves but the solvers it builds at
their first use: the loop's memory is its :class:`~ocbf_gym.mpc.backoff.Backoff`, and the
counts it advances are its MPC's (``counts``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from .. import backends as _backends
from ..backends.base import Backend
from .backoff import SKIPPED, Backoff
from .batch import FastAttempt
from .check import CheckBuffer, accepts, check_function, is_feasible
from .infeasibility import STATUS as INFEASIBLE_STATUS
from .infeasibility import AffineCertificate
from .settings import MPCSettings
from .solution import MPCSolution, assemble, stage_blocks
from .solvers import FastSolver, ReferenceSolver, active_multipliers, build_fast
from .transcription import Transcription
from .vertex_bound import STATUS as VERTEX_STATUS
from .vertex_bound import VertexCertificate
from .warmstart import WarmStart

__all__ = ["CERTIFICATE", "PROVED", "VERTEX_CERTIFICATE", "FallbackChain"]

#: ``MPCSolution.backend`` of a solve the affine rows proved infeasible (no solver ran; the
#: point is the chain's guess), :mod:`~ocbf_gym.mpc.infeasibility`.
CERTIFICATE = "affine-lp"
#: ``MPCSolution.backend`` of a solve a row over its variables' box proved infeasible (no
#: solver ran; the point is the chain's guess), :mod:`~ocbf_gym.mpc.vertex_bound`.
VERTEX_CERTIFICATE = "vertex-bound"
#: The statuses of a proved solve (no guess can help it).
PROVED = frozenset({INFEASIBLE_STATUS, VERTEX_STATUS})


class FallbackChain:
    """The solvers of one MPC's fallback chain, and the rule that runs them in turn.

    Args:
        tr: the problem.
        backend: the backend that runs (resolved: ``"auto"`` has named it).
        settings: how the problem is solved.
        fast: the fast backend's solver, or None (IPOPT answers every solve).
        warm: the problem's guesses (the affine proof also tries the cold guess: at rest,
            it is often a point of the dynamics).

    Attributes:
        fast, second, crossover: the fast solver, the backend's second solver and its
            crossover (:class:`~ocbf_gym.mpc.solvers.FastSolver`, each None where absent).
        reference: IPOPT (:class:`~ocbf_gym.mpc.solvers.ReferenceSolver`).
        check: the check of the fast solver's answers (or, without one, of IPOPT's).
        rescue_names: the rescues, in turn (built at their first use, :meth:`rescue_solver`).
        backend_name: the backend that runs (``MPC.backend``).
        unsupported: the backend is a fast one that cannot take the problem (IPOPT answers
            every solve, each answer marked as a fallback).
    """

    def __init__(
        self,
        tr: Transcription,
        backend: Backend,
        settings: MPCSettings,
        fast: FastSolver | None,
        warm: WarmStart,
    ) -> None:
        self._tr, self._blocks, self.settings = tr, stage_blocks(tr), settings
        self.backend_name = backend.name
        self.unsupported = fast is None and not backend.reference
        self._warm = warm
        self.fast = fast
        self.second = None
        if fast is not None and backend.second is not None:
            self.second = build_fast(tr, _backends.get(backend.second), self.own_settings())
        self.crossover = None
        crossover = backend.crossover
        if backend.crossover_linear is not None and _backends.auto.linear_dynamics(
            tr.nlp, tr.structure
        ):
            crossover = backend.crossover_linear
        if fast is not None and crossover is not None:
            own = self.own_settings(dict(backend.crossover_options))
            self.crossover = build_fast(tr, _backends.get(crossover), own)
        self.crossover_kkt = backend.crossover_kkt
        self.rescue_names: tuple[str, ...] = ()
        if fast is not None and settings.rescue:
            self.rescue_names = tuple(n for n in backend.rescue if n != backend.name)
        self._rescues: dict[str, FastSolver | None] = {}  # built at first use (rarely needed)
        self._certificate: AffineCertificate | None = None  # built at first use, as they are
        self._vertex: VertexCertificate | None = None
        # build IPOPT now when it is the backend, or when its options are given (a bad option
        # fails here, not at the first fallback)
        now = backend.reference or bool(settings.reference_options())
        self.reference = ReferenceSolver(tr, settings, now=now)
        self.check = fast.check if fast is not None else CheckBuffer(check_function(tr), tr)

    # ------------------------------------------------------------------ building
    def cold_guess(self, p: np.ndarray) -> np.ndarray:
        """The cold-start guess of the solve with parameters ``p`` (x_0 is p's head)."""
        return self._warm.initial(p[: self._tr.nx], p)

    def own_settings(self, options: dict | None = None) -> MPCSettings:
        """The settings of a crossover or rescue solver: its backend's own defaults (the
        user's fast-backend options are for the fast backend), ``options`` over them, and the
        IPOPT options."""
        return self.settings.replace(
            solver_options={**self.settings.reference_options(), **(options or {})}
        )

    def build(self) -> None:
        """Build every solver now that is otherwise built at its first use: the rescues, the
        proofs (the corner bound, the LP) and both IPOPTs."""
        for name in self.rescue_names:
            self.rescue_solver(name)
        self.affine_certificate()
        self.vertex_certificate()
        for expect_infeasible in (False, True):
            self.reference.function(expect_infeasible)

    def rescue_solver(self, name: str) -> FastSolver | None:
        """The rescue ``name``'s solver, built at its first use (None: it cannot take the
        problem, warned once)."""
        if name not in self._rescues:
            self._rescues[name] = build_fast(self._tr, _backends.get(name), self.own_settings())
        return self._rescues[name]

    def affine_certificate(self) -> AffineCertificate:
        """The proof's LP (:mod:`~ocbf_gym.mpc.infeasibility`), built at its first use."""
        if self._certificate is None:
            self._certificate = AffineCertificate(self._tr)
        return self._certificate

    def vertex_certificate(self) -> VertexCertificate:
        """The rows' corner bound (:mod:`~ocbf_gym.mpc.vertex_bound`), built at first use."""
        if self._vertex is None:
            self._vertex = VertexCertificate(self._tr)
        return self._vertex

    # ------------------------------------------------------------------ solving
    def run(
        self,
        p: np.ndarray,
        w0: np.ndarray,
        lam,
        backoff: Backoff,
        attempt: FastAttempt | None,
        counts: Any,
    ) -> MPCSolution:
        """One solve at parameters ``p`` from ``w0`` (and multipliers ``lam``, or None)
        through the chain (the module docstring), with the loop's ``backoff``; ``attempt``:
        the first fast solve's answer computed elsewhere (a batch), or None.  Advances the
        counters ``n_solves``, ``n_backend_skips``, ``n_backend_fallbacks``, ``n_rescues``
        and ``n_infeasible_proved`` of ``counts`` (the MPC)."""
        counts.n_solves += 1
        fast = self.fast
        if fast is None:
            sol = self.reference_solution(p, w0)
            if self.unsupported:
                sol = dataclasses.replace(sol, fallback_backend=_backends.REFERENCE_BACKEND)
            return sol
        if backoff.skip_left > 0:
            backoff.skip_left -= 1
            counts.n_backend_skips += 1
            sol = self._fallback(p, w0, counts, feasible=False, tried=False)
            return dataclasses.replace(sol, fallback_backend=sol.backend, primary_status=SKIPPED)
        second = self.second
        if second is not None and backoff.pilot_left > 0:  # the first solver failed recently
            backoff.pilot_left -= 1
            fast, second = second, None
        t0 = time.perf_counter()
        buf, check, s = fast.buffer, fast.check, self.settings
        if attempt is None:
            solver_ok, status, iterations = fast.solve(w0, p, lam)
        else:  # the batch's answer, as if the fast solver had just run here
            t0 -= attempt.elapsed
            buf.p[:] = p  # the retry and the crossover solve with the buffer's parameters
            solver_ok, status, iterations = attempt.load(buf, check)
        ok = accepts(solver_ok, check, s.check_tol, s.kkt_tol)
        feasible = ok or is_feasible(check, s.check_tol)
        if not ok and lam is None and backoff.dual_run:
            backoff.end_dual_run()  # zero multipliers fared no better
        if second is not None:
            if ok:
                backoff.pilot_run = 0
            else:
                backoff.pilot_rejected()
        retry = not ok and (second is not None or (lam is not None and fast.dual_warm_start))
        proved, proof_ran = None, False
        if retry and not feasible:
            # before the retry: where the affine rows prove that no point passes, the retry
            # (the whole fast solve again) cannot pass either, and the step fails as below
            proved, proof_ran = self.proved_infeasible(p, w0, counts), True
        by, last = (self.backend_name if fast is self.fast else fast.name), fast
        if retry and proved is None and second is not None:  # the second backend, from w0
            solver_ok, status, iterations = second.solve(w0, p)
            ok = accepts(solver_ok, second.check, s.check_tol, s.kkt_tol)
            feasible = feasible or is_feasible(second.check, s.check_tol)
            last = second
            if ok:
                buf, check, by = second.buffer, second.check, second.name
        elif retry and proved is None:
            solver_ok, status, iterations = fast.solve(w0, p)
            ok = accepts(solver_ok, check, s.check_tol, s.kkt_tol)
            feasible = feasible or is_feasible(check, s.check_tol)
            if ok:  # the shifted multipliers misled the solver
                backoff.misled()
        cross = self.crossover
        if (
            not ok
            and cross is not None
            and is_feasible(last.check, s.check_tol)
            and float(last.check.kkt[0]) <= self.crossover_kkt  # close enough for Newton
        ):
            solver_ok, status, iterations = cross.start_from(last, s.check_tol)
            ok = accepts(solver_ok, cross.check, s.check_tol, s.kkt_tol)
            feasible = feasible or is_feasible(cross.check, s.check_tol)
            if ok:
                buf, check, by = cross.buffer, cross.check, cross.name
        if not ok:
            sol = proved or self._fallback(p, w0, counts, feasible=feasible, prove=not proof_ran)
            counts.n_backend_fallbacks += 1
            if sol.backend == _backends.REFERENCE_BACKEND:  # IPOPT's (rescued, proved: none)
                backoff.run = min(max(1, 2 * backoff.run), s.backoff_max)
                backoff.skip_left = backoff.run
            return dataclasses.replace(
                sol,
                solve_time=time.perf_counter() - t0,
                fallback_backend=sol.backend,
                primary_status=status,
            )
        backoff.run = 0
        elapsed = time.perf_counter() - t0
        lam_out = (buf.lam_x.copy(), buf.lam_g.copy())
        if self.second is not None and buf is self.second.buffer:
            # an interior point's: its inactive multipliers tiny but nonzero, which the next
            # step's warm-started active-set solve would take for active (as IPOPT's)
            lbw, ubw, lbg, ubg = self.second.bounds
            lam_out = (
                active_multipliers(buf.lam_x, buf.x, lbw, ubw, s.check_tol),
                active_multipliers(buf.lam_g, buf.g, lbg, ubg, s.check_tol),
            )
        kkt = float(check.kkt[0])
        return self.solution(
            buf.x.copy(), p, status, True, iterations, elapsed, by, kkt, lam_out, check
        )

    def _fallback(
        self,
        p: np.ndarray,
        w0: np.ndarray,
        counts: Any,
        *,
        feasible: bool,
        tried: bool = True,
        prove: bool = True,
    ) -> MPCSolution:
        """The answer once the fast backend's are rejected (``tried``) or skipped: the first
        rescue's from ``w0`` (zero multipliers) that passes the fast backends' test, else the
        reference's.  A ``feasible_only`` rescue runs only when ``feasible`` (a rejected
        answer was feasible, so the problem is) or an earlier rescue's answer was; where
        answers were tried and none was feasible, IPOPT expects an infeasible problem
        (:data:`~ocbf_gym.mpc.solvers.EXPECT_INFEASIBLE`).  Before all of them, where no
        answer so far was feasible, the affine rows may prove that none can be
        (:meth:`proved_infeasible`; ``prove=False``: that was already asked at this ``p``
        and ``w0``): the solve then fails at once."""
        s = self.settings
        if not feasible and prove:
            proved = self.proved_infeasible(p, w0, counts)
            if proved is not None:
                return proved
        for name in self.rescue_names:
            rescue = self.rescue_solver(name)
            if rescue is None or (_backends.get(name).feasible_only and not feasible):
                continue
            t0 = time.perf_counter()
            buf, check = rescue.buffer, rescue.check
            solver_ok, status, iterations = rescue.solve(w0, p)
            if accepts(solver_ok, check, s.check_tol, s.kkt_tol):
                counts.n_rescues += 1
                lam = (buf.lam_x.copy(), buf.lam_g.copy())
                elapsed = time.perf_counter() - t0
                return self.solution(
                    buf.x.copy(), p, status, True, iterations, elapsed, rescue.name,
                    float(check.kkt[0]), lam, check,
                )  # fmt: skip
            feasible = feasible or is_feasible(check, s.check_tol)
            tried = True
        return self.reference_solution(p, w0, expect_infeasible=tried and not feasible)

    def proved_infeasible(self, p: np.ndarray, w0: np.ndarray, counts: Any) -> MPCSolution | None:
        """The failed solution at ``w0`` if a row over its variables' box
        (:mod:`~ocbf_gym.mpc.vertex_bound`, one evaluation) or else the affine rows
        (:mod:`~ocbf_gym.mpc.infeasibility`, an LP) prove that no point at ``p`` passes the
        check, else None (``MPCSettings.prove_infeasible`` False: None); a proof advances
        ``counts.n_infeasible_proved``."""
        if not self.settings.prove_infeasible:
            return None
        t0 = time.perf_counter()
        tol = self.settings.check_tol
        if self.vertex_certificate().proves_infeasible(p, tol):
            status, by = VERTEX_STATUS, VERTEX_CERTIFICATE
        else:
            cold = self.cold_guess(p)  # at rest: often a point of the dynamics
            if not self.affine_certificate().proves_infeasible(p, tol, (w0, cold)):
                return None
            status, by = INFEASIBLE_STATUS, CERTIFICATE
        counts.n_infeasible_proved += 1
        self.check.eval(w0, p, None, None)
        elapsed = time.perf_counter() - t0
        nan = float("nan")
        return self.solution(w0.copy(), p, status, False, 0, elapsed, by, nan, (None, None))

    def reference_solution(
        self, p: np.ndarray, w0: np.ndarray, *, expect_infeasible: bool = False
    ) -> MPCSolution:
        """IPOPT's answer at ``p`` from ``w0``."""
        w, lam, status, ok, iterations, elapsed = self.reference.solve(
            p, w0, expect_infeasible=expect_infeasible
        )
        self.check.eval(w, p, None, None)
        ref = _backends.REFERENCE_BACKEND
        return self.solution(w, p, status, ok, iterations, elapsed, ref, float("nan"), lam)

    def solution(
        self, w, p, status, solver_ok, iterations, elapsed, backend, kkt, lam, check=None
    ) -> MPCSolution:
        """The :class:`MPCSolution` of ``w`` with multipliers ``lam`` = (lam_x, lam_g), from
        the last evaluation of ``check`` (default the chain's)."""
        return assemble(
            self._tr,
            self._blocks,
            self.check if check is None else check,
            w,
            p,
            status=status,
            solver_ok=solver_ok,
            iterations=iterations,
            elapsed=elapsed,
            backend=backend,
            kkt=kkt,
            lam=lam,
            check_tol=self.settings.check_tol,
        )
