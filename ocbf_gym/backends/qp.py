"""The QP backends: a problem that *is* a convex QP, solved as one QP (no SQP around it).

A problem is a QP here when, with the parameters fixed,

- every row g(w, p) is affine in the decision variables w (its Jacobian does not depend on w),
- the cost is quadratic in w with a constant positive-semidefinite Hessian H,

e.g. the horizon-1 CLF-CBF-QPs of the adaptive cruise (the CBF row of a linear barrier under
forward Euler, the CLF row written at the measured state) or a linear-barrier MPC of a linear
system.  :func:`qp_form` decides it symbolically once, when the solver is built: the rule is a
property of the expressions, never of a task's name.  The QP is

    min_z 1/2 z' H z + (H w0 + c(p))' z
    s.t.  lbg - a(p) <= A(p) z <= ubg - a(p),   lbw - w0 <= z <= ubw - w0,    w = w0 + z,

the step from the guess w0 (the shifted plan or the cold guess), with c, A, g0 the gradient,
Jacobian and rows at w = 0 and a = A w0 + g0 the rows at the guess: exactly the first QP of an
SQP, whose step from a good guess is small and well scaled even where a variable itself is
large (the adaptive cruise's optimal-decay omega sits near 2e4 with weight 1e4; solved in w
itself qrqp loses that variable's digits).  The cost is scaled as the SQP's
(``Backend.objective_scaling``).  The solution, cost and multipliers are returned in the
problem's own units, through the outputs of ``nlpsol``, so the MPC's fallback chain and its
check treat the QP like any other solver.

A problem that is not a QP makes :func:`make` raise ``RuntimeError`` (the MPC then warns and
uses the reference backend); the ``"auto"`` backend (:mod:`ocbf_gym.backends.auto`) only
chooses a QP backend for a QP.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Backend, OCPStructure, merge_options
from .sqp import RESCUE

__all__ = ["QP_DEFAULTS", "QRQP", "QRQP_C", "RESTARTS", "QPForm", "qp_form"]

#: Options of the QP solver (qrqp).  A failed QP is not an error of the call: its point goes to
#: the MPC's check (violation and KKT error), which accepts it only if it is the QP's optimum
#: (for a convex QP a point that passes both is one), and otherwise falls back.
QP_DEFAULTS: dict = {
    "print_iter": False,
    "print_header": False,
    "print_info": False,
    "error_on_fail": False,
    "max_iter": 100,
}

#: A QP answer violating a bound or row by more than this is solved again from itself (its
#: point and multipliers), as an SQP's next iteration would, at most :data:`RESTARTS` times:
#: qrqp can stop at a nearly singular active set (two rows with nearly parallel gradients at
#: a degenerate vertex) and call it converged; from there its next start is a different one.
RESTART_VIOLATION = 1e-9
RESTARTS = 2
#: Smallest eigenvalue of the (normalised) Hessian still called positive semidefinite.
PSD_TOL = 1e-12


@dataclass(frozen=True)
class QPForm:
    """The QP data of an NLP: constant Hessian ``H`` and ``data(p) -> (A, c, g0, f0)``."""

    H: ca.DM
    data: ca.Function


def qp_form(nlp: dict) -> QPForm | None:
    """The QP form of ``nlp`` (``{"x", "p", "f", "g"}``, SX), or None if it is not a convex QP.

    None when a row's Jacobian depends on w, when the cost's Hessian depends on w or p, or when
    that Hessian has a negative eigenvalue (below -:data:`PSD_TOL` times its largest entry).
    """
    w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
    if not all(isinstance(e, ca.SX) for e in (w, p, ca.SX(f), g)):
        return None
    H, grad = ca.hessian(f, w)
    if ca.depends_on(H, ca.vertcat(w, p)):
        return None
    A = ca.jacobian(g, w)
    if A.numel() and ca.depends_on(A, w):
        return None
    H_val = ca.DM(ca.Function("qp_hessian", [], [H])()["o0"])
    dense = np.asarray(ca.densify(H_val), dtype=float)
    peak = float(np.max(np.abs(dense), initial=0.0))
    if dense.size and np.linalg.eigvalsh((dense + dense.T) / 2).min() < -PSD_TOL * max(1.0, peak):
        return None
    zero = ca.SX.zeros(w.shape)
    c, g0, f0 = (ca.substitute(e, w, zero) for e in (grad, g, f))
    A0 = ca.substitute(A, w, zero) if A.numel() else A
    data = ca.Function("mpc_qp_data", [p], [A0, c, g0, f0], ["p"], ["A", "c", "g0", "f0"])
    return QPForm(H_val, data)


def _make_qrqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    """The QP of ``nlp`` solved by qrqp, as a function with the inputs and outputs of
    ``nlpsol``."""
    return _make(nlp, "qrqp", merge_options(QP_DEFAULTS, options))


def _make(nlp: dict, plugin: str, qp_opts: dict) -> ca.Function:
    """The QP of ``nlp`` solved by the conic ``plugin``, with ``nlpsol``'s inputs and outputs."""
    form = qp_form(nlp)
    if form is None:
        raise RuntimeError(
            "the problem is not a convex QP (a row is not affine in the decision variables, "
            "or the cost's Hessian is not constant and positive semidefinite)"
        )
    n_w, n_p, n_g = nlp["x"].shape[0], nlp["p"].shape[0], nlp["g"].shape[0]
    H = form.H
    sp = {"h": H.sparsity(), "a": form.data.sparsity_out(0)}
    solver = ca.conic("mpc_qp_solver", plugin, sp, qp_opts)
    x0, p = ca.MX.sym("x0", n_w), ca.MX.sym("p", n_p)
    lbx, ubx = ca.MX.sym("lbx", n_w), ca.MX.sym("ubx", n_w)
    lbg, ubg = ca.MX.sym("lbg", n_g), ca.MX.sym("ubg", n_g)
    lam_x0, lam_g0 = ca.MX.sym("lam_x0", n_w), ca.MX.sym("lam_g0", n_g)
    A, c, g0, f0 = form.data(p)
    Hm = ca.MX(H)

    def step(w0, lx, lg):
        """qrqp in the step z = w - w0 from the guess w0, as an SQP's QP there."""
        a = ca.mtimes(A, w0) + g0
        sol = solver(
            h=Hm,
            g=ca.mtimes(Hm, w0) + c,
            a=A,
            lba=lbg - a,
            uba=ubg - a,
            lbx=lbx - w0,
            ubx=ubx - w0,
            x0=ca.MX.zeros(n_w),
            lam_x0=lx,
            lam_a0=lg,
        )
        return w0 + sol["x"], sol["lam_x"], sol["lam_a"]

    # the QP again from its own answer while that violates a row or bound (a short-circuit
    # branch: an answer that holds costs nothing more)
    w_s, lx_s, lg_s = ca.MX.sym("w1", n_w), ca.MX.sym("lx1", n_w), ca.MX.sym("lg1", n_g)
    ins = [p, lbx, ubx, lbg, ubg, w_s, lx_s, lg_s]
    again = ca.Function("mpc_qp_again", ins, list(step(w_s, lx_s, lg_s)))
    keep = ca.Function("mpc_qp_keep", ins, [w_s, lx_s, lg_s])
    branch = ca.Function.conditional("mpc_qp_restart", [keep, again], keep)
    w, lam_x, lam_a = step(x0, lam_x0, lam_g0)
    for _ in range(RESTARTS):
        g = ca.mtimes(A, w) + g0
        viol = ca.mmax(ca.vertcat(lbx - w, w - ubx, lbg - g, g - ubg, ca.MX(0)))
        w, lam_x, lam_a = branch(viol > RESTART_VIOLATION, p, lbx, ubx, lbg, ubg, w, lam_x, lam_a)
    sol = {"lam_x": lam_x, "lam_a": lam_a}
    return ca.Function(
        "mpc_qp",
        [x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0],
        [
            w,
            0.5 * ca.bilin(Hm, w, w) + ca.dot(c, w) + f0,
            ca.mtimes(A, w) + g0,
            sol["lam_x"],
            sol["lam_a"],
            ca.MX.zeros(n_p),
        ],
        ["x0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0"],
        ["x", "f", "g", "lam_x", "lam_g", "lam_p"],
    )


QRQP_C = Backend(
    name="qp-qrqp-c",
    description="a convex QP solved by qrqp once (no SQP), generated C code, cc -O2",
    make=_make_qrqp,
    objective_scaling=True,
    generated=True,
    stats=False,
    rescue=RESCUE,
)
QRQP = Backend(
    name="qp-qrqp",
    description="a convex QP solved by qrqp once (no SQP), interpreted",
    make=_make_qrqp,
    objective_scaling=True,
    stats=False,
    rescue=RESCUE,
)
