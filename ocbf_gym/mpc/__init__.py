"""The MPC with CBF constraints (Eqs. 7, 14, 19), as a package of single concepts.

=====================================  ==========================================================
module                                 what it holds
=====================================  ==========================================================
:mod:`~ocbf_gym.mpc.settings`          :class:`MPCSettings`, how an MPC is solved
:mod:`~ocbf_gym.mpc.transcription`     the NLP: decision layout, rows, bounds, parameters
:mod:`~ocbf_gym.mpc.check`             the independent check of an answer (violation, KKT)
:mod:`~ocbf_gym.mpc.warmstart`         cold guess, shifted plans and multipliers
:mod:`~ocbf_gym.mpc.solvers`           the fast solver and the reference as they run
:mod:`~ocbf_gym.mpc.solution`          :class:`MPCSolution`, the result of one solve
:mod:`~ocbf_gym.mpc.backoff`           the backoff of a closed loop after rejected answers
:mod:`~ocbf_gym.mpc.batch`             one call of the compiled solver for many problems
:mod:`~ocbf_gym.mpc.kernel`            a closed loop's steady-state step in one compiled call
:mod:`~ocbf_gym.mpc.infeasibility`     a proof from the affine rows that a step is infeasible
:mod:`~ocbf_gym.mpc.vertex_bound`      a proof from a row over its variables' box
:mod:`~ocbf_gym.mpc.free_optimum`      the cost's minimiser over the bounds, where it is feasible
:mod:`~ocbf_gym.mpc.chain`             the fallback chain: the solvers after the fast one, in turn
:mod:`~ocbf_gym.mpc.core`              :class:`MPC`: built once, solved many times
=====================================  ==========================================================

The solver backends themselves are :mod:`ocbf_gym.backends`.
"""

from __future__ import annotations

from ..backends import DEFAULT_BACKEND, REFERENCE_BACKEND, REGISTRY
from .backoff import DUAL_RUNS
from .core import CERTIFICATE, FREE_OPTIMUM, MAX_HORIZON, MPC, SKIPPED, VERTEX_CERTIFICATE
from .settings import MPCSettings
from .solution import MPCSolution

#: Solver backends :class:`MPC` accepts (see :mod:`ocbf_gym.backends`).
BACKENDS = tuple(REGISTRY)
#: Default longest run of solves sent straight to IPOPT after fast-backend rejections.
BACKOFF_MAX = MPCSettings().backoff_max

__all__ = [
    "BACKENDS",
    "BACKOFF_MAX",
    "CERTIFICATE",
    "DEFAULT_BACKEND",
    "DUAL_RUNS",
    "FREE_OPTIMUM",
    "MAX_HORIZON",
    "MPC",
    "REFERENCE_BACKEND",
    "SKIPPED",
    "VERTEX_CERTIFICATE",
    "MPCSettings",
    "MPCSolution",
]
