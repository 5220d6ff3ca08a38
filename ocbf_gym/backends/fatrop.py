"""The FATROP backends: a structure-exploiting interior-point NLP solver (Riccati recursion).

``"fatrop-c"`` runs FATROP with the problem's functions as generated C code, linked against the
FATROP and BLASFEO libraries that CasADi ships (compiled once per machine, cached, like
``"sqp-qrqp-c"``); ``"fatrop"`` is the same solver with CasADi's interpreted functions.

Why an interior point for some problems: an active-set QP inside an SQP pays a refactorisation
for every constraint that changes status, and with several nonconvex CBF rows per stage (the
crowd's six neighbours, each with its S_k >= 0) and nonlinear dynamics it cycles between
active sets; FATROP's iteration count hardly depends on the number of rows.
(:mod:`ocbf_gym.backends.auto` says which problems get which backend.)

Options: the objective scaled to unit largest curvature (as the qrqp backends,
:meth:`ocbf_gym.mpc.transcription.Transcription.objective_scale`), FATROP's tolerance 1e-8 on
that scaled problem, barrier parameter starting at 1e-2 (the solves are warm-started from the
shifted plan), at most 30 iterations (a converged solve from the shifted plan needs fewer; a
stall is cut short and left to the crossover).  Why scaled: unscaled, the crowd's cost (P = 100) and
its form weight (W = 1e4) put FATROP's absolute dual tolerance out of reach where the Riccati
recursion needs its inertia correction for the barriers' negative curvature, and it stalls to
its iteration cap.  FATROP starts its multipliers itself (it ignores the initial ones).

**Crossover.**  Where FATROP stalls a little short of the MPC's KKT test (the inertia
correction again), the generated SQP continues from its answer and the multipliers of its
active bounds and rows (``Backend.crossover``): at a point that close, with the active set
known, the SQP's Newton steps converge in one or two QPs, where IPOPT would start over.  So
the crossover gets two SQP iterations (:data:`CROSSOVER_OPTIONS`): on the crowd (Table 1) it
answers as often with two as with ten, while on a safety filter's edge-of-viability steps,
where FATROP's answer is not that close, ten iterations of qrqp cycling among active sets cost
more (6-9 ms) than the rescue that follows (the SQP with DAQP, ~1.4 ms, :mod:`.sqp`).  And
it starts only from an answer that is that close (:data:`CROSSOVER_KKT`: feasible, relative KKT
error at most 1e-4, a hundred times the MPC's test): from the others it answered 1 of 254 on
the swarm and 1 of 38 on the certified filter, at 1-9 ms each, while from the close ones it
answered all 8 of the crowd's.  With linear dynamics the crossover is the SQP with every QP
convexified (``"sqp-qrqp-convex-c"``, ``Backend.crossover_linear``): those problems come to
FATROP for their rows of changing curvature (:mod:`ocbf_gym.backends.auto`), where the exact
Hessian's QPs from an interior point's multipliers make qrqp cycle.  On the certified
double-integrator filters' rejected answers (``benchmarks/crossover.py``) the convexified
crossover answers most of those it starts from at about a fifth of the exact one's time,
which answers few; on the crowd's nonlinear dynamics it is the other way round, so the exact
SQP stays the crossover there.
"""

from __future__ import annotations

import dataclasses
import os

import casadi as ca

from . import sqp
from .base import Backend, OCPStructure, merge_options
from .sqp import RESCUE

__all__ = [
    "BACKEND",
    "BACKEND_C",
    "CONVEX_FIRST_C",
    "CROSSOVER_KKT",
    "CROSSOVER_OPTIONS",
    "FATROP_DEFAULTS",
]

#: The crossover's options (over the generated SQP's defaults): two SQP iterations.
CROSSOVER_OPTIONS = (("max_iter", 2),)
#: The largest relative KKT error of a (feasible) rejected answer the crossover starts from.
CROSSOVER_KKT = 1e-4
#: FATROP's own options (the ``"fatrop"`` dict of CasADi's interface).
FATROP_DEFAULTS = {"print_level": 0, "max_iter": 30, "tol": 1e-8, "mu_init": 1e-2}

_CASADI = os.path.dirname(ca.__file__)
#: Headers and libraries of the generated code: FATROP and BLASFEO as shipped with CasADi.
COMPILE_FLAGS = (
    f"-I{os.path.join(_CASADI, 'include')}",
    f"-L{_CASADI}",
    "-lfatrop",
    "-lblasfeo",
    f"-Wl,-rpath,{_CASADI}",
)


def _make(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    opts = {
        "print_time": False,
        "expand": True,
        "structure_detection": "manual",
        **structure.options(),
        "fatrop": dict(FATROP_DEFAULTS),
    }
    return ca.nlpsol("mpc_fatrop", "fatrop", nlp, merge_options(opts, options))


BACKEND = Backend(
    name="fatrop",
    description="FATROP structure-exploiting interior-point NLP solver, interpreted",
    make=_make,
    objective_scaling=True,
    dual_warm_start=False,
    free_start=True,
    crossover="sqp-qrqp",
    crossover_options=CROSSOVER_OPTIONS,
    crossover_kkt=CROSSOVER_KKT,
    rescue=RESCUE,
)
BACKEND_C = Backend(
    name="fatrop-c",
    description="FATROP interior point, the problem's functions as generated C code, cc -O2",
    make=_make,
    objective_scaling=True,
    generated=True,
    compile_flags=COMPILE_FLAGS,
    dual_warm_start=False,
    free_start=True,
    crossover="sqp-qrqp-c",
    crossover_options=CROSSOVER_OPTIONS,
    crossover_kkt=CROSSOVER_KKT,
    crossover_linear="sqp-qrqp-convex-c",
    rescue=RESCUE,
)

#: The convexified SQP for at most four iterations, its rejected answers solved again by
#: FATROP from the guess (``Backend.second``, in place of the retry from zero multipliers, and
#: for a doubling run of solves after a rejection, :mod:`~ocbf_gym.mpc.backoff`), whose
#: rejected answers close to a KKT point the convexified SQP continues (the crossover, the
#: same compiled solver).  For linear dynamics with rows of changing curvature (the certified
#: filters' terminal rows) where the filter acts at most steps; the default rule keeps FATROP
#: alone (:mod:`~ocbf_gym.backends.auto`).
CONVEX_FIRST_C = dataclasses.replace(
    sqp.QRQP_C,
    name="sqp-convex-fatrop-c",
    description=(
        "sqp-qrqp-convex-c for at most 4 iterations, then fatrop-c from the guess, then the "
        "convexified SQP from FATROP's answer"
    ),
    make=sqp.make_pilot,
    second="fatrop-c",
    crossover="sqp-convex-fatrop-c",
    crossover_kkt=CROSSOVER_KKT,
)
