"""Solver backends of the MPC, each a :class:`Backend` that declares what it is.

======================== ==========================================================================
backend                  what it is
======================== ==========================================================================
``"auto"``               the default: a rule that names one of the fast backends below from
                         the problem's structure (:mod:`~ocbf_gym.backends.auto`):
                         ``"qp-qrqp-c"`` for a convex QP, ``"sqp-qrqp-c"`` for linear
                         dynamics and polynomial rows, ``"fatrop-c"`` otherwise
``"ipopt"``              reference: IPOPT (``nlpsol``), tol 1e-8; the fallback of every fast
                         backend
``"sqp-qrqp-c"``         CasADi's SQP (exact Hessian, line search) with the active-set QP solver
                         qrqp, as generated C code with the changes of
                         :mod:`~ocbf_gym.backends.sqp_source`, compiled once per machine before the
                         first solve and cached (:mod:`~ocbf_gym.backends.cache`)
``"sqp-qrqp-convex-c"``  the same, every QP made convex (the Hessian's negative eigenvalues
                         clipped), for rows of changing curvature
                         (:mod:`~ocbf_gym.backends.sqp`)
``"sqp-qrqp"``           the same SQP and QP solver, interpreted (without the source changes)
``"sqp-hpipm"``          the SQP with the structure-exploiting interior-point QP solver HPIPM
``"sqp-qpoases"``        the SQP with the dense active-set QP solver qpOASES
``"sqp-daqp"``           the SQP with the dual active-set QP solver DAQP, interpreted: the first
                         *rescue* every fast backend runs before IPOPT
                         (:mod:`~ocbf_gym.backends.sqp`)
``"sqp-proxqp"``         the SQP with the proximal augmented-Lagrangian QP solver ProxQP,
                         interpreted: the second rescue
``"fatrop-c"``           FATROP (structure-exploiting interior-point NLP solver), the problem's
                         functions as generated C code (:mod:`~ocbf_gym.backends.fatrop`)
``"fatrop"``             the same, interpreted
``"qp-qrqp-c"``          a convex QP (affine rows, constant PSD Hessian) solved once by qrqp,
                         generated C code (:mod:`~ocbf_gym.backends.qp`); other problems: IPOPT
``"qp-qrqp"``            the same, interpreted
======================== ==========================================================================

Every backend solves the same NLP (:mod:`ocbf_gym.mpc.transcription`).  A fast backend's
answer is accepted only if the solver reports success *and* the point passes the MPC's own
checks (:mod:`ocbf_gym.mpc.check`); otherwise the MPC solves the step again with the rescues
``"sqp-daqp"`` and ``"sqp-proxqp"`` and, if their answers are rejected too, with ``"ipopt"``.

**Which backend.**  The problems with a CBF row on a curved barrier (the obstacle, the crowd,
the ball) are nonconvex: different backends may legitimately reach different local minima from
the same start, so their closed loops can differ even though each is deterministic.  Each
backend is deterministic: the same inputs give the same outputs bit for bit, whatever the
cache holds (the generated solver is compiled before the first solve and is the only
implementation of its backend).  Without a C compiler a generated backend warns once and runs
interpreted; for ``"sqp-qrqp-c"`` that is a different algorithm (no source changes).

Adding a backend: one module that builds a :class:`Backend` and one line in :data:`REGISTRY`.
"""

from __future__ import annotations

from . import auto, fatrop, ipopt, qp, sqp
from .base import IPOPT_OK, Backend, OCPStructure, check_options, merge_options
from .buffer import NLPBuffer, bound_buffer
from .cache import CACHE_MB, cache_dir, cache_info, cache_limit_bytes, clear_cache, prune_cache
from .codegen import GeneratedSource, compile_source, generate_source, load_generated
from .quiet import quiet_stdout

__all__ = [
    "CACHE_MB",
    "DEFAULT_BACKEND",
    "IPOPT_OK",
    "REFERENCE_BACKEND",
    "REGISTRY",
    "Backend",
    "GeneratedSource",
    "NLPBuffer",
    "OCPStructure",
    "bound_buffer",
    "cache_dir",
    "cache_info",
    "cache_limit_bytes",
    "check_options",
    "clear_cache",
    "compile_source",
    "generate_source",
    "get",
    "load_generated",
    "merge_options",
    "prune_cache",
    "quiet_stdout",
    "resolve",
]

#: Every backend by name, in the order the docs list them.
REGISTRY: dict[str, Backend] = {
    b.name: b
    for b in (
        auto.BACKEND,
        ipopt.BACKEND,
        sqp.QRQP_C,
        sqp.QRQP_CONVEX_C,
        sqp.QRQP,
        sqp.HPIPM,
        sqp.QPOASES,
        sqp.DAQP,
        sqp.PROXQP,
        fatrop.BACKEND_C,
        fatrop.BACKEND,
        fatrop.CONVEX_FIRST_C,
        qp.QRQP_C,
        qp.QRQP,
    )
}
#: Backend used when none is given.
DEFAULT_BACKEND = "auto"
#: The backend every fast backend falls back to.
REFERENCE_BACKEND = next(name for name, b in REGISTRY.items() if b.reference)


def get(name: str) -> Backend:
    """The backend called ``name``; ``ValueError`` naming the valid ones otherwise."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown backend {name!r}; expected one of {tuple(REGISTRY)}") from None


def resolve(name: str, nlp: dict, structure: OCPStructure) -> Backend:
    """The backend that solves ``nlp``: ``name``'s, or the one its ``dispatch`` rule names."""
    backend = get(name)
    while backend.dispatch is not None:
        backend = get(backend.dispatch(nlp, structure))
    return backend
