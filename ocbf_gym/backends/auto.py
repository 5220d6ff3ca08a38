"""``"auto"``, the default backend: a rule that picks the solver from the problem's structure.

=========================================================  ===================================
the problem (decided symbolically, once, when it is built)  backend
=========================================================  ===================================
a convex QP (:func:`~ocbf_gym.backends.qp.qp_form`)         ``"qp-qrqp-c"``: one QP, no SQP
linear dynamics and polynomial rows                         ``"sqp-qrqp-c"``: SQP, active set
anything else (nonlinear dynamics; sqrt, cos, ... in a row)  ``"fatrop-c"``: interior point
=========================================================  ===================================

Why.  A QP needs no SQP around its QP solver (no line search, no Hessian of the Lagrangian).
With linear dynamics and polynomial rows (the barriers of the paper, the forms' products)
the curvature is the barrier's and changes slowly, the SQP's QPs change little from one
iteration (and one step) to the next, and the warm-started active-set solver needs a few cheap
changes per QP: nothing is faster.  Rows of other curvature (a certificate's separating line
through cos and sin, a square root) make the exact Lagrangian Hessian indefinite at some
iterations, and the active-set solver then cycles between nearly degenerate active sets.
With every QP convexified (``"sqp-qrqp-convex-c"``) it does not, and where the certified
double-integrator filter acts at most steps (adversarial proposals) its median step is about
half the interior point's, but its slow solves converge linearly (the clip's price) and it
leaves more steps to the rescues, so that alone its mean is the interior point's or worse
but on one of the filters measured (``benchmarks/filter_overhead.py``).  Both in turn
(``"sqp-convex-fatrop-c"``: the convexified SQP for at most four iterations, FATROP where it
is rejected) is faster where the filter acts at most steps and slower with random proposals,
whose steps are mostly free optima (:mod:`~ocbf_gym.mpc.free_optimum`) and leave the solver
the hard ones, so it is a choice, not the rule: FATROP, whose iteration count hardly depends
on the rows, stays the rule's choice, as for nonlinear dynamics (the unicycle's heading enters
through cos and sin), where the SQP's answers are rejected more often still
(``benchmarks/crowd.py`` measures both choices there).

The rule depends only on the expressions (never on a task's name), so a problem always gets the
same backend and the determinism contract of each backend carries over.  Where backends differ
on a nonconvex problem (different local minima from the same start), choose one explicitly.
"""

from __future__ import annotations

import casadi as ca

from .base import Backend, OCPStructure
from .qp import qp_form

__all__ = ["BACKEND", "POLYNOMIAL_OPS", "choose", "linear_dynamics", "polynomial_rows"]

#: The backend of each problem class (see the module docstring).
FOR_QP = "qp-qrqp-c"
FOR_LINEAR_DYNAMICS = "sqp-qrqp-c"
FOR_NONLINEAR_DYNAMICS = "fatrop-c"


def gap_rows(structure: OCPStructure) -> list[int]:
    """Indices of the dynamics rows x_{k+1} - f(x_k, u_k) in g (stage k: n_x gap rows, then
    its ng_k other rows)."""
    rows, offset = [], 0
    for k in range(structure.N):
        n_gap = structure.nx[k + 1]
        rows.extend(range(offset, offset + n_gap))
        offset += n_gap + structure.ng[k]
    return rows


def linear_dynamics(nlp: dict, structure: OCPStructure) -> bool:
    """Whether every dynamics row of ``nlp`` is affine in the decision variables."""
    rows = gap_rows(structure)
    if not rows:
        return True
    w, g = nlp["x"], nlp["g"]
    return not ca.depends_on(ca.jacobian(g[rows], w), w)


#: CasADi operations of a polynomial (division included: the rows divide by constants).
POLYNOMIAL_OPS = frozenset(
    getattr(ca, name)
    for name in (
        "OP_ADD", "OP_SUB", "OP_MUL", "OP_DIV", "OP_NEG", "OP_SQ", "OP_TWICE", "OP_CONST",
        "OP_INPUT", "OP_OUTPUT", "OP_ASSIGN", "OP_PARAMETER",
    )
    if hasattr(ca, name)
)  # fmt: skip


def polynomial_rows(nlp: dict) -> bool:
    """Whether every constraint row of ``nlp`` is built from sums, products, quotients and
    squares only (no square root, trigonometric function, min/max or absolute value)."""
    fn = ca.Function("rows", [nlp["x"], nlp["p"]], [nlp["g"]])
    return all(fn.instruction_id(k) in POLYNOMIAL_OPS for k in range(fn.n_instructions()))


def choose(nlp: dict, structure: OCPStructure) -> str:
    """The name of the backend that solves ``nlp`` (see the module docstring)."""
    if qp_form(nlp) is not None:
        return FOR_QP
    if linear_dynamics(nlp, structure) and polynomial_rows(nlp):
        return FOR_LINEAR_DYNAMICS
    return FOR_NONLINEAR_DYNAMICS


def _no_solver(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    raise RuntimeError("'auto' only names a backend (Backend.dispatch); it builds no solver")


BACKEND = Backend(
    name="auto",
    description=(
        "default: qp-qrqp-c for a convex QP, sqp-qrqp-c for linear dynamics with polynomial "
        "rows, else fatrop-c"
    ),
    make=_no_solver,
    dispatch=choose,
)
