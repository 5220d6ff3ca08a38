"""``VertexCertificate``: a proof, from one row over its variables' box, that no answer can pass.

A row of g whose variables all have finite bounds, few of them, built from them by sums,
products, quotients and squares only (:func:`polynomial_in`), and whose Hessian in them does
not depend on w (a quadratic in those variables, its coefficients any function of the
parameters) has a range over their box that its values at the box's corners bound::

    sup_box g  <=  max_corners g + max(0, -lambda_min(H)) / 2 * R^2
    inf_box g  >=  min_corners g - max(0,  lambda_max(H)) / 2 * R^2

with R the box's half-diagonal (g + mu/2 |z - c|^2 is convex for mu = max(0, -lambda_min), so
its maximum is at a corner, where |z - c|^2 = R^2; a convex row's bound is its exact maximum)
and the eigenvalues bounded by Gershgorin's discs.  A row affine in its variables (its
Jacobian independent of w), of any number of them, has the exact range
``g(c) -+ sum_j |a_j| r_j`` (c the box's centre, r_j its half-widths, a_j the coefficients).
Each bound is then moved out by :data:`ROUNDING` times the row's largest value at a corner.
The box is widened by ``check_tol`` + :data:`~ocbf_gym.mpc.infeasibility.MARGIN` in the
check's measure (a point may violate a bound by ``check_tol`` relative to max(1, |bound|) and
pass, :mod:`~ocbf_gym.mpc.check`).  If a row's lower bound exceeds that supremum (or its upper
bound that infimum) by more than the same amount, in the same measure, every point of the
widened box violates the row by more than ``check_tol``, and every point outside it violates
a bound: no answer can pass, whichever solver found it.

Which rows: the first stage's CBF rows, written on (x_0, u_0) through the dynamics
(:mod:`~ocbf_gym.mpc.transcription`) with x_0 a parameter, depend on u_0 (and the form's
variable) alone; with dynamics affine in the input (the double integrator, the unicycle's
Euler step) and a quadratic barrier (a circle's squared distance) they are quadratics in
u_0.  The first stage's dynamics gap of linear dynamics, ``x_1 - A x_0 - B u_0``, is affine:
its range over the boxes of x_1 and u_0 misses zero where the state stands at the box's wall
moving outwards faster than the input can brake (a learning agent pushes it there).  Such a
step is proved in one evaluation of a compiled function of the parameters (the corners'
values are expressions in p), where IPOPT takes milliseconds to declare it infeasible and the
LP of :class:`~ocbf_gym.mpc.infeasibility.AffineCertificate`, which combines the affine rows
(tried after this bound), a millisecond.  Rows of more than :data:`MAX_VARIABLES` variables
that are not affine (2^n corners) or of unbounded variables are left out.
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

from ..backends.auto import POLYNOMIAL_OPS
from ..backends.buffer import BufferedFunction
from .infeasibility import MARGIN
from .transcription import Transcription

__all__ = ["MAX_VARIABLES", "ROUNDING", "STATUS", "VertexCertificate", "polynomial_in"]

#: The most variables a row that is not affine may have (its box has 2^n corners, each one
#: expression).
MAX_VARIABLES = 4

#: The rounding allowance of a row's bound, relative to its largest value at a corner (about
#: 10^7 machine epsilons: room for the cancellation of an expression of a few dozen terms).
ROUNDING = 1e-9

#: The status of a solution the certificate ended.
STATUS = "Infeasible_Row_Over_Box"


def polynomial_in(expr: ca.SX, z: ca.SX, p: ca.SX) -> bool:
    """Whether every operation of ``expr`` that depends on ``z`` is one of a polynomial's (sums,
    products, quotients, squares: :data:`~ocbf_gym.backends.auto.POLYNOMIAL_OPS`); the
    parameters ``p`` may enter through any operation.  Together with a Hessian that does not
    depend on ``z`` this makes ``expr`` a quadratic in ``z``: a piecewise function (``fmax``,
    ``fabs``, a comparison) has a Hessian of zero almost everywhere but a maximum anywhere."""
    fn = ca.Function("row", [z, p], [expr])
    depends: dict[int, bool] = {}
    for k in range(fn.n_instructions()):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_OUTPUT:
            continue
        if op == ca.OP_INPUT:
            dep = ins[0] == 0  # z is the function's first input
        else:
            dep = any(depends.get(i, False) for i in ins)
            if dep and op not in POLYNOMIAL_OPS:
                return False
        for o in outs:
            depends[o] = dep
    return True


def _row_terms(gi: ca.SX, z: ca.SX, lo: list, hi: list, width: int) -> list:
    """The bound's terms of the quadratic ``gi`` in ``z`` over the box [lo, hi] (each side an
    expression): its values at the corners (repeated to ``width``), the lower and the upper
    ends of Gershgorin's discs of its Hessian (repeated to :data:`MAX_VARIABLES`) and R^2."""
    H = ca.hessian(gi, z)[0]
    n = z.shape[0]
    box = itertools.product(*zip(lo, hi, strict=True))
    corners = [ca.substitute(gi, z, ca.vertcat(*c)) for c in box]
    off = [sum((ca.fabs(H[a, b]) for b in range(n) if b != a), ca.SX(0)) for a in range(n)]
    low = [H[a, a] - off[a] for a in range(n)]
    high = [H[a, a] + off[a] for a in range(n)]
    radius2 = sum((((b - a) / 2) ** 2 for a, b in zip(lo, hi, strict=True)), ca.SX(0))

    def pad(terms, k):
        return [terms[j % len(terms)] for j in range(k)]

    return pad(corners, width) + pad(low, MAX_VARIABLES) + pad(high, MAX_VARIABLES) + [radius2]


def _affine_terms(gi: ca.SX, z: ca.SX, lo: list, hi: list, width: int) -> list:
    """:func:`_row_terms` of a row affine in ``z`` (any number of variables): its exact range
    over the box, the value at the centre plus and minus sum_j |a_j| r_j (a_j its coefficients,
    r_j the box's half-widths), as two "corners"; no curvature."""
    a = ca.jacobian(gi, z)
    centre = [(u + v) / 2 for u, v in zip(lo, hi, strict=True)]
    mid = ca.substitute(gi, z, ca.vertcat(*centre))
    spread = sum((ca.fabs(a[j]) * (hi[j] - lo[j]) / 2 for j in range(z.shape[0])), ca.SX(0))
    zero = [ca.SX(0)] * MAX_VARIABLES
    return [mid + spread, mid - spread] * (width // 2) + zero + zero + [ca.SX(0)]


class VertexCertificate:
    """The bound of the module docstring for every eligible row of the problem ``tr``.

    The compiled function returns each row's terms (:func:`_row_terms`); the maxima and
    minima are taken here, in numpy, where a NaN term (a parameter that makes a row
    undefined) makes that row's bound NaN (CasADi's ``fmax`` would drop it), which proves
    nothing.

    Attributes:
        rows: indices in g of the rows the bound covers.
    """

    def __init__(self, tr: Transcription) -> None:
        w, p, g = tr.nlp["x"], tr.nlp["p"], tr.nlp["g"]
        tol = ca.SX.sym("tol")
        jac = ca.jacobian(g, w)
        sparsity = jac.sparsity()
        lbw, ubw = np.asarray(tr.lbw, float), np.asarray(tr.ubw, float)
        eligible = []  # (row, its variables, affine)
        for i in range(tr.n_g):
            support = [j for j in range(tr.n_w) if sparsity.has_nz(i, j)]
            boxed = all(np.isfinite(lbw[j]) and np.isfinite(ubw[j]) for j in support)
            if not support or not boxed:
                continue
            if not ca.depends_on(jac[i, :], w):
                eligible.append((i, support, True))  # affine: its exact range, any size
                continue
            z = w[support]
            if len(support) > MAX_VARIABLES or ca.depends_on(ca.hessian(g[i], z)[0], w):
                continue
            if polynomial_in(g[i], z, p):  # else not a quadratic in its variables
                eligible.append((i, support, False))
        self.rows = [i for i, _, _ in eligible]
        quadratic = [len(s) for _, s, affine in eligible if not affine]
        self._width = max([2] + [2**n for n in quadratic]) if eligible else 0
        terms = []
        for i, support, affine in eligible:
            lo = [lbw[j] - tol * max(1.0, abs(lbw[j])) for j in support]
            hi = [ubw[j] + tol * max(1.0, abs(ubw[j])) for j in support]
            make = _affine_terms if affine else _row_terms
            terms.append(ca.horzcat(*make(g[i], w[support], lo, hi, self._width)))
        cols = self._width + 2 * MAX_VARIABLES + 1
        out = ca.vertcat(*terms) if terms else ca.SX(0, cols)
        # each row's expression holds only its own variables, each replaced by a corner
        out = ca.densify(ca.substitute(out, w, ca.SX.zeros(tr.n_w)))
        self._terms = BufferedFunction(ca.Function("vertex_terms", [p, tol], [out.T]))
        self._shape = (len(self.rows), cols)
        self._lbg = np.asarray(tr.lbg, float)[self.rows]
        self._ubg = np.asarray(tr.ubg, float)[self.rows]

    def deficit(self, p: np.ndarray, tol: float) -> float:
        """The largest relative violation of a covered row that every point of the box
        widened by ``tol`` has (at most 0: none; rows with a NaN bound left out), at the
        parameters ``p``."""
        if not self.rows:
            return -np.inf
        t = self._terms(p, tol).reshape(self._shape)  # the function's output is row-major
        c, k = self._width, MAX_VARIABLES
        corners, low, high, radius2 = t[:, :c], t[:, c : c + k], t[:, c + k : c + 2 * k], t[:, -1]
        with np.errstate(invalid="ignore"):  # NaN terms; inf - inf on a one-sided row
            slack = ROUNDING * np.abs(corners).max(axis=1)
            sup = corners.max(axis=1) + np.maximum(0.0, -low.min(axis=1)) / 2 * radius2 + slack
            inf = corners.min(axis=1) - np.maximum(0.0, high.max(axis=1)) / 2 * radius2 - slack
            below = (self._lbg - sup) / np.maximum(1.0, np.abs(self._lbg))
            above = (inf - self._ubg) / np.maximum(1.0, np.abs(self._ubg))
        below = np.where(np.isfinite(self._lbg), below, -np.inf)
        above = np.where(np.isfinite(self._ubg), above, -np.inf)
        d = np.maximum(below, above)  # NaN where a term was
        d = d[~np.isnan(d)]
        return float(d.max()) if d.size else -np.inf

    def proves_infeasible(self, p: np.ndarray, check_tol: float) -> bool:
        """Whether no point at ``p`` can pass a check with ``check_tol``: some covered row is
        violated by more than ``check_tol`` + :data:`MARGIN` all over the box widened by as
        much."""
        bound = check_tol + MARGIN
        return self.deficit(p, bound) > bound
