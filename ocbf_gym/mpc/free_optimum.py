"""The free optimum: the minimiser of the cost over the variable bounds alone, the answer of
every solve where it satisfies the rows.

A safety filter's cost is a sum of one-variable quadratics: ``||u_0 - u_ref||^2 + rho
sum_k ||u_k||^2`` (:class:`~ocbf_gym.objectives.FilterObjective`) plus the form's cost of each
of its variables (W (S_k - s0)^2, ...) and a stage term's of its slack.  Its minimiser over the
box ``lbw <= w <= ubw`` is each variable's own: u_0 = clip(u_ref), u_k = clip(0), S_k = s0
(a concave cost, the aggressive OCBF's -W gamma^2, the lower of its two bounds); the states
follow from x_0 by the dynamics, and the terminal ingredient's variables, which cost nothing,
by its guess (:meth:`~ocbf_gym.certificates.TerminalIngredient.variable_guess_expr`).

Where that point satisfies every row and bound *exactly* (the check's violation is 0, not
merely below ``check_tol``), it minimises the cost over a set that contains the feasible set
and lies in the feasible set: it is a global minimum of the MPC problem, and every minimum
applies the same u_0 (the cost is strictly convex in u_0).  Its multipliers are exact too:
lam_g = 0, and lam_x = -dJ/dw on the variables that sit on a bound (0 elsewhere), so the
point is a KKT point with zero error.  So no solver needs to run: a filter step whose proposal
is safe with the plan coasting after it costs one evaluation of one function.  Any other step
(the proposal, or the coasting after it, would break a row) goes to the solver as before; an
interior-point backend starts it from this point (``Backend.free_start``).

The rule needs a cost that is quadratic with a constant diagonal Hessian (no cross terms),
states and terminal variables that do not enter it, and a bounded range for every variable
whose term is concave or linear (an uncosted variable, e.g. the tail's inputs with rho = 0,
takes the value closest to 0); a tracking MPC's cost of the states does not qualify
(:func:`free_optimum_function` says None), and it solves as before.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..backends.buffer import bound_buffer
from .transcription import Transcription

__all__ = ["FREE_OPTIMUM", "STATUS", "FreeOptimum", "free_optimum_function"]

#: ``MPCSolution.backend`` of a solve answered by its free optimum (no solver ran).
FREE_OPTIMUM = "free-optimum"
#: ``MPCSolution.status`` of such a solve.
STATUS = "Free_Optimum"

#: the outputs of :func:`free_optimum_function`, in order
OUTPUTS = ("w", "g", "lam_x", "J", "viol", "kkt", "h", "size")


def _box_minimiser(hii: float, bi: ca.SX, lo: float, hi: float) -> ca.SX | None:
    """argmin of 0.5 hii v^2 + bi v over [lo, hi] (bi a function of p; structurally zero:
    an uncosted variable, whose every value is a minimiser, takes the one closest to 0), or
    None where it needs a bound that is infinite (a concave or linear term)."""
    if hii > 0 or (hii == 0 and bi.is_zero()):
        v = -bi / hii if hii > 0 else ca.SX(0.0)
        if np.isfinite(lo):
            v = ca.fmax(v, lo)
        if np.isfinite(hi):
            v = ca.fmin(v, hi)
        return v
    if np.isfinite(lo) and np.isfinite(hi):  # concave or linear: the lower end value
        q_lo, q_hi = 0.5 * hii * lo * lo + bi * lo, 0.5 * hii * hi * hi + bi * hi
        return ca.if_else(q_lo <= q_hi, lo, hi)
    return None


def free_optimum_function(tr: Transcription, check: ca.Function) -> ca.Function | None:
    """``free_optimum(p) -> (w, g, lam_x, J, viol, kkt, h, size)``: the free optimum of the
    problem ``tr`` at parameters p (n_p,), its rows g(w), multipliers of the bounds,
    ``check``'s outputs there (an SX :func:`~ocbf_gym.mpc.check.check_function`, with
    lam_g = 0) and ``size`` = w'w + g'g, finite exactly when w and g are (the check's max
    passes over a NaN); None where the cost does not have the form the module docstring
    names."""
    wv, pv, J = tr.nlp["x"], tr.nlp["p"], tr.nlp["f"]
    grad = ca.gradient(J, wv)
    hess = ca.jacobian(grad, wv)
    if ca.depends_on(hess, ca.vertcat(wv, pv)):
        return None  # not quadratic, or its curvature depends on the parameters
    H = np.asarray(ca.evalf(hess), dtype=float)
    if np.count_nonzero(H - np.diag(np.diag(H))):
        return None  # cross terms: the minimiser is not each variable's own
    b = ca.substitute(grad, wv, ca.DM.zeros(tr.n_w))  # dJ/dw at w = 0, a function of p
    states = set(tr.idx_x.ravel().tolist())
    terminal = set(tr.idx_t.tolist())
    parts: list[ca.SX | None] = [None] * tr.n_w
    for i in range(tr.n_w):
        costed = H[i, i] != 0 or not grad[i].is_zero()
        if i in states or i in terminal:
            if costed:
                return None  # a cost on a state (tracking) or a terminal variable
            continue
        v = _box_minimiser(H[i, i], b[i], float(tr.lbw[i]), float(tr.ubw[i]))
        if v is None:
            return None  # an unbounded concave or linear term: no minimiser
        parts[i] = v
    x = pv[: tr.nx]
    step = tr.spec.system.step_expr
    for k in range(tr.horizon):
        x = step(x, ca.vertcat(*(parts[j] for j in tr.idx_u[k])))
        for m, j in enumerate(tr.idx_x[k]):
            parts[j] = x[m]
    if tr.nt:
        base = tr.nx + tr.n_ref + tr.horizon * tr.npar  # step N of each instance's block
        block = (tr.horizon + 1) * tr.npar
        params = [[pv[base + i * block + j] for j in range(tr.npar)] for i in range(tr.nb)]
        guess = tr.terminal.variable_guess_expr(x, params, tr.form, tr.horizon)
        if guess is None:
            return None
        for m, j in enumerate(tr.idx_t):
            parts[j] = guess[m]
    w = ca.vertcat(*parts)
    grad_at = ca.substitute(grad, wv, w)
    lbw, ubw = tr.lbw, tr.ubw
    lam = [
        ca.if_else(ca.logic_or(w[i] == lbw[i], w[i] == ubw[i]), -grad_at[i], 0.0)
        if (np.isfinite(lbw[i]) or np.isfinite(ubw[i])) and not grad[i].is_zero()
        else ca.SX(0.0)
        for i in range(tr.n_w)
    ]
    lam_x = ca.vertcat(*lam)
    g = ca.substitute(tr.nlp["g"], wv, w)
    out = check(w, pv, lam_x, ca.DM.zeros(tr.n_g))
    size = ca.dot(w, w) + ca.dot(g, g)
    return ca.Function("free_optimum", [pv], [w, g, lam_x, *out, size], ["p"], list(OUTPUTS))


class FreeOptimum:
    """:func:`free_optimum_function` called through a buffer: :meth:`eval` at p, then read
    ``w``, ``g``, ``lam_x``, ``lam_g`` (zeros) and the check's ``f``, ``viol``, ``kkt``,
    ``h`` (arrays reused across calls; ``check`` is the namespace
    :func:`~ocbf_gym.mpc.solution.assemble` reads).

    Args:
        fn: the function (from :func:`free_optimum_function`).
        tr: its problem.
    """

    def __init__(self, fn: ca.Function, tr: Transcription) -> None:
        self.fn = fn
        self.p = np.zeros(tr.n_p)
        self.w, self.g, self.lam_x = np.zeros(tr.n_w), np.zeros(tr.n_g), np.zeros(tr.n_w)
        self.lam_g = np.zeros(tr.n_g)
        self.f, self.viol, self.kkt = np.zeros(1), np.zeros(1), np.zeros(1)
        self.h = np.zeros(tr.nb * (tr.horizon + 1))
        self.size = np.zeros(1)
        outs = (self.w, self.g, self.lam_x, self.f, self.viol, self.kkt, self.h, self.size)
        self._buf, self._eval = bound_buffer(fn, (self.p,), outs)

    def holds(self, p: np.ndarray) -> bool:
        """Evaluate at ``p``; whether the point satisfies every row and bound exactly (then
        it is the solution)."""
        self.p[:] = p
        self._eval()
        return self._buf.ret() == 0 and self.viol[0] == 0.0 and math.isfinite(self.size[0])
