"""The SQP backends: CasADi's ``sqpmethod`` (exact Hessian, l1-merit line search) around a QP
solver.

======================== ==========================================================================
backend                  QP solver
======================== ==========================================================================
``"sqp-qrqp-c"``         qrqp (active set), the SQP as generated C code with the changes of
                         :mod:`ocbf_gym.backends.sqp_source`, compiled once per machine (the
                         default ``"auto"``'s choice for linear dynamics)
``"sqp-qrqp-convex-c"``  the same generated SQP with every QP made convex (its Hessian's
                         negative eigenvalues clipped, :data:`CONVEX_DEFAULTS`), for linear
                         dynamics with rows of other curvature (a certificate's separating
                         line, a square root): a lower median than FATROP there, more
                         rescued steps (:mod:`~ocbf_gym.backends.auto`)
``"sqp-qrqp"``           qrqp, interpreted
``"sqp-hpipm"``          HPIPM (structure-exploiting interior point)
``"sqp-qpoases"``        qpOASES (dense active set)
``"sqp-daqp"``           DAQP (dual active set, strictly convex QPs), interpreted: the first
                         *rescue* of the fast backends (see below)
``"sqp-proxqp"``         ProxQP (proximal augmented Lagrangian), interpreted: the second rescue
======================== ==========================================================================

Defaults: residual tolerances 1e-8 (IPOPT's ``tol``; the closed loops must match IPOPT's to
1e-4) and caps on the SQP (10) and qrqp (25) iterations, so that a solve that is going to fail
fails fast and falls back.  All handle nonlinear dynamics (the SQP linearises them at every
iteration).

**The rescues.**  Where the feasible set of a step has (almost) no interior (a state on the
edge of what the input bounds can still save: the double integrator braking at the box's
wall, a unicycle against the arena's), the multipliers at the solution are not unique and
grow without bound along the central path: interior-point methods (FATROP, IPOPT) stall there,
IPOPT often until its iteration cap, and qrqp's active-set changes cycle.  (A certified MPC's
viability margin keeps its own problems off that edge, ``MPCSettings.viability_margin``; the
paper's uncertified filters still reach it.)  Two SQPs whose QP
solvers cope are the rescues every fast backend runs, in turn, from the same guess and before
IPOPT, when its answers are rejected (:mod:`ocbf_gym.mpc.chain`): DAQP, a dual active-set
method (cheap, and quick to give up on an infeasible QP), then ProxQP, a proximal
augmented-Lagrangian method that regularises the multipliers (slower, and run only on a
problem known to be feasible, ``Backend.feasible_only``: on an infeasible QP its inner
iterations, which CasADi's interface does not cap, cost about 0.1 s).  Both get convex QPs
(the Lagrangian of a curved barrier's row is indefinite; its Hessian is clipped, for DAQP
to a margin of :data:`DAQP_MARGIN` since it needs strict convexity).  Each stops either
converged or because its step vanished (a stationary point of its QP model, where the
absolute dual tolerance can be out of reach: with multipliers of 1e3 the cancellation in the
Lagrangian's gradient alone is 1e-5); either way its point is accepted only by the MPC's own
relative feasibility and KKT test (:mod:`ocbf_gym.mpc.check`), as every fast answer is.
Both run interpreted; options: 30 SQP iterations, ProxQP ``eps_abs`` 1e-8 with 200 iterations
per QP.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import casadi as ca

from . import sqp_source
from .base import Backend, OCPStructure, merge_options

__all__ = [
    "DAQP",
    "PROXQP",
    "QRQP",
    "QRQP_C",
    "QRQP_CONVEX_C",
    "RESCUE",
    "SQP_DEFAULTS",
    "SQP_STATIONARY",
    "TOL_DU_FLOOR",
]

_QUIET_SQP: dict[str, Any] = {
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
}

#: Defaults of every SQP backend.
SQP_DEFAULTS: dict[str, Any] = {
    "hessian_approximation": "exact",
    "tol_pr": 1e-8,
    "tol_du": 1e-8,
    "max_iter": 10,
    "min_step_size": 1e-12,
}

#: Smallest dual tolerance the scaled SQP is asked for (in the scaled objective's units).
TOL_DU_FLOOR = 1e-12

#: Statuses of the rescue SQP whose point goes to the MPC's check: converged, or stopped
#: because its step vanished (see the module docstring).
SQP_STATIONARY = frozenset({"Solve_Succeeded", "Search_Direction_Becomes_Too_Small"})

#: The rescue backends in the order they run (:data:`DAQP`, :data:`PROXQP`): the ``rescue`` of
#: every fast backend.
RESCUE = ("sqp-daqp", "sqp-proxqp")

#: The smallest eigenvalue the SQP with DAQP leaves in its clipped Hessian.  DAQP solves the
#: dual of each QP, whose conditioning is the Hessian's: too small a margin and DAQP stalls
#: (at 1e-6 on half of the certified DI filter's hard steps), too large and the clipped
#: directions slow the SQP to its iteration cap (at 1e-3); 1e-4 answered all of them and the
#: most of the swarm's (``benchmarks/rescue.py``).  The point it converges to is still checked
#: against the exact Hessian's KKT conditions, so the margin shapes the steps only.
DAQP_MARGIN = 1e-4

#: The rescue SQP's own options (over :data:`SQP_DEFAULTS`): more SQP iterations than the fast
#: backends (it runs only where they failed), CasADi's default smallest step, and every QP
#: made convex (DAQP and ProxQP solve convex QPs; the Lagrangian of a curved barrier's row is
#: indefinite, and without the clip the SQP takes other local minima than IPOPT).
RESCUE_DEFAULTS: dict[str, Any] = {
    "max_iter": 30,
    "min_step_size": 1e-10,
    "convexify_strategy": "eigen-clip",
}


def _sqp(qpsol: str, qp_options: dict, options: dict, name: str = "mpc_sqp") -> dict:
    base = {**_QUIET_SQP, **SQP_DEFAULTS, "qpsol": qpsol, "qpsol_options": qp_options}
    return merge_options(base, options)


def _make_qrqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    qp = {"print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 25}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("qrqp", qp, options))


#: The options of ``"sqp-qrqp-convex-c"`` over :data:`SQP_DEFAULTS`.  Every QP convex: on
#: a row whose curvature changes sign along the iterations (a separating line's cos and sin,
#: a square root) the exact Lagrangian Hessian is indefinite and qrqp, a primal active-set
#: method, then cycles between degenerate active sets; with the negative eigenvalues clipped
#: (CasADi's margin, 1e-7) every QP has one solution.  The clip shapes the steps only: a
#: KKT point of the clipped QPs is one of the problem's, and the MPC checks it against the
#: exact conditions as every answer.
CONVEX_DEFAULTS: dict[str, Any] = {"convexify_strategy": "eigen-clip"}


def _make_qrqp_convex(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    return _make_qrqp(nlp, structure, merge_options(CONVEX_DEFAULTS, options))


#: The options of ``"sqp-convex-fatrop-c"``'s first solver over :data:`SQP_DEFAULTS`: every
#: QP convex, at most four SQP iterations.  From the shifted plan its converging solves need
#: two or three; beyond four it converges slowly (linearly, the clip's price) where FATROP,
#: its second, takes the step at about the cost of those further iterations.
PILOT_DEFAULTS: dict[str, Any] = {**CONVEX_DEFAULTS, "max_iter": 4}


def make_pilot(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    return _make_qrqp(nlp, structure, merge_options(PILOT_DEFAULTS, options))


def _make_hpipm(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    # "balance" with 30 iterations and 1e-9 residuals: the middle of HPIPM's modes ("speed"
    # stops short of the 1e-8 the MPC checks, "robust" spends iterations it does not need)
    hp = {"mode": "balance", "iter_max": 30}
    hp.update({k: 1e-9 for k in ("res_g_max", "res_b_max", "res_d_max", "res_m_max")})
    qp = {**structure.options(), "hpipm": hp, "error_on_fail": False}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("hpipm", qp, options))


def _make_qpoases(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    qp = {"printLevel": "none", "sparse": False, "error_on_fail": False}
    return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, _sqp("qpoases", qp, options))


def _make_daqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    opts = merge_options({**RESCUE_DEFAULTS, "convexify_margin": DAQP_MARGIN}, options)
    return ca.nlpsol("mpc_sqp_daqp", "sqpmethod", nlp, _sqp("daqp", {"error_on_fail": False}, opts))


def _make_proxqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    qp = {"error_on_fail": False, "proxqp": {"eps_abs": 1e-8, "max_iter": 200}}
    opts = merge_options(RESCUE_DEFAULTS, options)
    return ca.nlpsol("mpc_sqp_rescue", "sqpmethod", nlp, _sqp("proxqp", qp, opts))


def scale_tolerances(options: dict, scale: float) -> dict:
    """The options of an SQP minimising ``scale * J``: the dual tolerance scales with J, so the
    answer is as accurate in J's units as unscaled, down to :data:`TOL_DU_FLOOR` in scaled
    units (double precision cannot reach 1e-18 on a huge cost)."""
    out = dict(options)
    tol_du = out.get("tol_du", SQP_DEFAULTS["tol_du"])
    if isinstance(tol_du, (int, float)) and not isinstance(tol_du, bool):
        out["tol_du"] = max(tol_du * scale, min(tol_du, TOL_DU_FLOOR))
    return out


def _patch(text: str, n_w: int, n_g: int, options: Mapping[str, Any], changes) -> str:
    wanted = tuple(changes)
    if options.get("hessian_approximation", "exact") != "exact":
        wanted = tuple(c for c in wanted if c != "first_hessian")  # no exact Hessian to change
    return sqp_source.patch_sqp_source(text, n_w, n_g, wanted)


# qrqp decides with absolute thresholds, so these two minimise the objective scaled to unit
# curvature; with qpOASES the scaled SQP took other local minima, HPIPM does not need it.
QRQP_C = Backend(
    name="sqp-qrqp-c",
    description="sqpmethod + qrqp, generated C code with the changes of sqp_source, cc -O2",
    make=_make_qrqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
    generated=True,
    source_transform=_patch,
    rescue=RESCUE,
)
QRQP_CONVEX_C = dataclasses.replace(
    QRQP_C,
    name="sqp-qrqp-convex-c",
    description="sqpmethod + qrqp, every QP convexified (eigen-clip), generated C, cc -O2",
    make=_make_qrqp_convex,
)
QRQP = Backend(
    name="sqp-qrqp",
    description="sqpmethod + qrqp active-set QP, interpreted",
    make=_make_qrqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
    rescue=RESCUE,
)
HPIPM = Backend(
    name="sqp-hpipm",
    description="sqpmethod + HPIPM structure-exploiting interior-point QP",
    make=_make_hpipm,
    sqp=True,
    rescue=RESCUE,
)
QPOASES = Backend(
    name="sqp-qpoases",
    description="sqpmethod + qpOASES active-set QP",
    make=_make_qpoases,
    sqp=True,
    quiet_build=True,
    rescue=RESCUE,
)
DAQP = Backend(
    name="sqp-daqp",
    description="sqpmethod + DAQP dual active-set QP, interpreted (the first rescue)",
    make=_make_daqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
    dual_warm_start=False,
    converged=SQP_STATIONARY,
)
PROXQP = Backend(
    name="sqp-proxqp",
    description="sqpmethod + ProxQP augmented-Lagrangian QP, interpreted (the second rescue)",
    make=_make_proxqp,
    sqp=True,
    objective_scaling=True,
    scale_options=scale_tolerances,
    dual_warm_start=False,
    converged=SQP_STATIONARY,
    feasible_only=True,
)
