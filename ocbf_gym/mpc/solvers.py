"""The MPC's two solvers as they run: the fast backend's (buffered, maybe compiled) and the
reference (IPOPT) that answers when the fast one is rejected."""

from __future__ import annotations

import dataclasses
import functools
import re
import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import backends as _backends
from ..backends import codegen as _codegen
from .check import CheckBuffer, check_function
from .settings import MPCSettings
from .transcription import Transcription

__all__ = ["EXPECT_INFEASIBLE", "FastSolver", "ReferenceSolver", "build_fast"]


def _option_error(exc: RuntimeError) -> str | None:
    """The unknown option's name in a CasADi construction error, or None for other errors."""
    m = re.search(r"(?:Unknown option|No such IPOPT option): (\S+)", str(exc))
    return m.group(1) if m else None


@dataclass
class FastSolver:
    """The fast backend's solver and the check of its answers, each called through buffers.

    Attributes:
        buffer: the solver (:class:`~ocbf_gym.backends.NLPBuffer`).
        check: the check function (:class:`~ocbf_gym.mpc.check.CheckBuffer`).
        impl: ``"interpreted"`` or ``"generated"`` (compiled C), with the reason in brackets
            when a generated backend runs interpreted.
        objective_scale: the factor the solver's objective carries.
        dual_warm_start: the solver uses the initial multipliers it is given
            (``Backend.dual_warm_start``).
        free: the free optimum's function (:mod:`~ocbf_gym.mpc.free_optimum`) compiled into
            the solver's library, or None (not given, or the solver runs interpreted).
    """

    buffer: _backends.NLPBuffer
    check: CheckBuffer
    impl: str
    objective_scale: float
    dual_warm_start: bool = True
    name: str = ""
    bounds: tuple = ()
    free: ca.Function | None = None

    def solve(self, w0: np.ndarray, p: np.ndarray, lam=None) -> tuple[bool, str, int]:
        """Solve from the guess ``w0`` with parameters ``p`` and initial multipliers ``lam``
        = (lam_x, lam_g) (None: zero), and check the answer: (solver_ok, status,
        iterations), the point in ``buffer``, its check in ``check``."""
        b = self.buffer
        b.x0[:] = w0
        b.p[:] = p
        if lam is None:
            b.lam_x0[:] = 0.0
            b.lam_g0[:] = 0.0
        else:
            b.lam_x0[:] = lam[0]
            b.lam_g0[:] = lam[1]
        result = self.run(w0)
        self.check.eval(b.x, b.p, b.lam_x, b.lam_g)
        return result

    def copy(self, tr: Transcription) -> FastSolver:
        """The same compiled solver and check (of the problem ``tr``) through buffers of
        their own: the same answers, memory of its own (another thread's lane,
        :mod:`~ocbf_gym.mpc.batch`)."""
        b = self.buffer
        buf = _backends.NLPBuffer(
            b.fn, *self.bounds, has_stats=b.has_stats, objective_scale=b.objective_scale,
            label=b._labels[0], converged=b.converged,
        )  # fmt: skip
        check = CheckBuffer(self.check.fn, tr, inputs=(buf.x, buf.p, buf.lam_x, buf.lam_g))
        return dataclasses.replace(self, buffer=buf, check=check)

    def start_from(self, src: FastSolver, tol: float) -> tuple[bool, str, int]:
        """Solve from ``src``'s last answer and check it (the crossover): its point, and its
        multipliers of the bounds and rows active at ``tol`` (:func:`active_multipliers`; an
        interior point's others are tiny but nonzero, which an active-set solver would take
        for active)."""
        b, a = self.buffer, src.buffer
        lbw, ubw, lbg, ubg = self.bounds
        b.x0[:] = a.x
        b.p[:] = a.p
        b.lam_x0[:] = active_multipliers(a.lam_x, a.x, lbw, ubw, tol)
        b.lam_g0[:] = active_multipliers(a.lam_g, a.g, lbg, ubg, tol)
        result = self.run(b.x0.copy())
        self.check.eval(b.x, b.p, b.lam_x, b.lam_g)
        return result

    def run(self, w0: np.ndarray) -> tuple[bool, str, int]:
        """Solve with the buffer's current inputs: (solver_ok, status, iterations).  An
        evaluation error, or generated code that stopped early (a nonzero return code: it
        returns before writing its outputs, which then still hold the previous call's), is a
        failed solve whose point is the guess ``w0`` with zero multipliers, so that what the
        chain infers from the point (is the problem feasible?) is about this problem."""
        b = self.buffer
        try:
            result = b.run()
            written = result[0] or b.has_stats  # interpreted solvers write on failure too
        except RuntimeError as exc:
            result, written = (False, f"exception: {exc}", -1), False
        if not written:
            b.x[:] = w0
            b.lam_x[:] = 0.0
            b.lam_g[:] = 0.0
        return result


def active_multipliers(lam: np.ndarray, z: np.ndarray, lb, ub, tol: float) -> np.ndarray:
    """``lam`` with the multipliers of inactive bounds set to zero.

    A bound is active when ``z`` lies within ``tol`` max(1, |bound|) of it on the side the
    multiplier's sign says (CasADi's convention: negative at a lower bound).  An interior-point
    solver leaves every multiplier tiny but nonzero; an active-set QP solver warm-started from
    them (the next step's fast solve, from this answer's shifted multipliers) would take every
    bound as active and spend its iterations dropping them one by one.
    """
    lo = (lam < 0) & (z - lb <= tol * np.maximum(1.0, np.abs(lb)))
    hi = (lam > 0) & (ub - z <= tol * np.maximum(1.0, np.abs(ub)))
    return np.where(lo | hi, lam, 0.0)


#: IPOPT's options where every answer so far was infeasible: its heuristic for a problem that
#: may well be infeasible (the restoration phase starts sooner and must reduce the violation
#: more before it ends).  On such steps (the uncertified double-integrator filter and the swarm
#: under random proposals) it took 22% and 43% less time, with the same solutions where there
#: were any (7 of 77 on the swarm, at the same points).
EXPECT_INFEASIBLE = {"ipopt.expect_infeasible_problem": "yes"}


class ReferenceSolver:
    """IPOPT on the same NLP, built on first use (most fast solves never need it).

    Its multipliers are returned with those of inactive bounds and rows set to zero
    (:func:`active_multipliers`, at ``settings.check_tol``).  A second IPOPT, with
    :data:`EXPECT_INFEASIBLE` (unless the options set it), answers the solves where every
    answer so far was infeasible.
    """

    def __init__(self, tr: Transcription, settings: MPCSettings, *, now: bool = False) -> None:
        self.tr, self.settings = tr, settings
        self._fns: dict[bool, ca.Function] = {}
        if now:
            self.function()

    def function(self, expect_infeasible: bool = False) -> ca.Function:
        fn = self._fns.get(expect_infeasible)
        if fn is None:
            ref = _backends.get(_backends.REFERENCE_BACKEND)
            options = self.settings.reference_options()
            if expect_infeasible:
                options = {**EXPECT_INFEASIBLE, **options}
            try:
                fn = self._fns[expect_infeasible] = ref.build(
                    self.tr.nlp, self.tr.structure, options
                )
            except RuntimeError as exc:
                name = _option_error(exc)
                if name is None:
                    raise
                raise ValueError(f"unknown IPOPT option {name!r} in solver_options") from exc
        return fn

    def solve(self, p: np.ndarray, w0: np.ndarray, *, expect_infeasible: bool = False):
        """(w, (lam_x, lam_g), status, solver_ok, iterations, elapsed [s]); never raises on a
        failed solve (an evaluation error returns the guess with status ``"exception: ..."``).
        ``expect_infeasible``: every answer so far was infeasible (:data:`EXPECT_INFEASIBLE`)."""
        fn, tr = self.function(expect_infeasible), self.tr
        t0 = time.perf_counter()
        try:
            res = fn(x0=w0, p=p, lbx=tr.lbw, ubx=tr.ubw, lbg=tr.lbg, ubg=tr.ubg)
            elapsed = time.perf_counter() - t0
            stats = fn.stats()
            w = np.asarray(res["x"], dtype=float).ravel()
            g = np.asarray(res["g"], dtype=float).ravel()
            tol = self.settings.check_tol
            lam = (
                active_multipliers(
                    np.asarray(res["lam_x"], dtype=float).ravel(), w, tr.lbw, tr.ubw, tol
                ),
                active_multipliers(
                    np.asarray(res["lam_g"], dtype=float).ravel(), g, tr.lbg, tr.ubg, tol
                ),
            )
            status = str(stats.get("return_status", "unknown"))
            ok = bool(stats.get("success", False)) or status in _backends.IPOPT_OK
            iterations = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # evaluation errors (NaN/inf in the model) and the like
            elapsed = time.perf_counter() - t0
            w, status, ok, iterations = w0.copy(), f"exception: {exc}", False, -1
            lam = (None, None)
        return w, lam, status, ok, iterations, elapsed


def build_fast(
    tr: Transcription,
    backend: _backends.Backend,
    settings: MPCSettings,
    free: ca.Function | None = None,
) -> FastSolver | None:
    """The fast solver of ``backend`` for ``tr``; None (warned) if the backend cannot take it.

    A generated backend is compiled here, before the MPC's first solve (from the cache when
    an intact library is there), so that every solve runs the same implementation; ``free``,
    the problem's free optimum function, is compiled into the same library
    (``FastSolver.free``).

    Raises:
        ValueError: for an unknown option in ``settings.solver_options``.
    """
    options = settings.fast_options()
    if backend.sqp and tr.concave_cost():
        # a concave cost term (aggressive OCBF, -W gamma^2) makes the exact Hessian
        # indefinite: the QP solvers then stall; clipping its eigenvalues keeps every QP convex
        options.setdefault("convexify_strategy", "eigen-clip")
    nlp, scale = tr.nlp, 1.0
    if backend.objective_scaling:
        scale = tr.objective_scale()
        if scale != 1.0:
            nlp = {**nlp, "f": scale * nlp["f"]}
            if backend.scale_options is not None:
                options = backend.scale_options(options, scale)
    bounds = (tr.lbw, tr.ubw, tr.lbg, tr.ubg)
    try:
        with backend.quiet():
            interp = backend.make(nlp, tr.structure, options)
            buffer = _backends.NLPBuffer(
                interp,
                *bounds,
                has_stats=backend.stats,
                objective_scale=scale,
                label="solved",
                converged=backend.converged,
            )
    except RuntimeError as exc:
        name = _option_error(exc)
        if name is not None:  # a typo in solver_options, not a problem the backend rejects
            raise ValueError(
                f"unknown option {name!r} in solver_options for backend {backend.name!r}"
            ) from exc
        warnings.warn(
            f"backend {backend.name!r} cannot solve this problem ({str(exc)[-300:]}); "
            f"every solve uses {_backends.REFERENCE_BACKEND!r}",
            RuntimeWarning,
            stacklevel=4,
        )
        return None
    check_fn = check_function(tr)
    check = CheckBuffer(check_fn, tr, inputs=(buffer.x, buffer.p, buffer.lam_x, buffer.lam_g))
    fast = FastSolver(
        buffer, check, "interpreted", scale, backend.dual_warm_start, backend.name, bounds
    )
    if not backend.generated:
        return fast
    transform = None
    if backend.source_transform is not None:
        transform = functools.partial(
            backend.source_transform,
            n_w=tr.n_w,
            n_g=tr.n_g,
            options=options,
            changes=settings.codegen_changes,
        )
    companions = [check_fn] if free is None else [check_fn, free]
    loaded = _codegen.load_generated(
        interp, companions, owner=fast, transform=transform, flags=backend.compile_flags
    )
    if loaded is None:
        fast.impl = "interpreted (generated code unavailable)"
        return fast
    ext_solver, ext_check = loaded[:2]
    fast.free = loaded[2] if free is not None else None
    fast.buffer = buf = _backends.NLPBuffer(
        ext_solver, *bounds, has_stats=False, objective_scale=scale
    )
    fast.check = CheckBuffer(ext_check, tr, inputs=(buf.x, buf.p, buf.lam_x, buf.lam_g))
    fast.impl = "generated"
    return fast
