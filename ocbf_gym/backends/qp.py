"""The QP backends: a problem that *is* a convex QP, solved as one QP (no SQP around it).

A problem is a QP here when, with the parameters fixed,

- every row g(w, p) is affine in the decision variables w (its Jacobian does not depend on w),
- the cost is quadratic in w with a constant positive-semidefinite Hessian H,

e.g. the horizon-1 CLF-CBF-QPs of the adaptive cruise (the CBF row of a linear barrier under
forward Euler, the CLF row written at the measured state) or a linear-barrier MPC of a linear
system.  :func:`qp_form` decides it symbolically once, when the solver is built: the rule is a
property of the expressions, never of a task's name.  The QP is

    min_z 1/2 z' (s D H D) z + s (D c(p))' z
    s.t.  lbg - g0(p) <= A(p) D z <= ubg - g0(p),   lbw / d <= z <= ubw / d,    w = D z,

with c, A, g0 the gradient, Jacobian and rows at w = 0.  ``D = diag(d)`` scales each variable
by the magnitude of its bounds (d_i = max(1, |finite bounds of w_i|)): the adaptive cruise's
force is O(4000 N) beside O(1) rates and slacks, and an active-set solver that decides with
absolute thresholds (qrqp) then stalls; in units of its range every variable is O(1).
``s = 1 / max(1, max |D H D|)`` makes the largest curvature 1 for the same reason (as
:meth:`ocbf_gym.mpc.transcription.Transcription.objective_scale` does for the SQP).  The
solution, cost and multipliers are returned in the problem's own units, through the outputs of
``nlpsol``, so the MPC's fallback chain and its check treat the QP like any other solver.

A problem that is not a QP makes :func:`make` raise ``RuntimeError`` (the MPC then warns and
uses the reference backend); the ``"auto"`` backend (:mod:`ocbf_gym.backends.auto`) only
chooses a QP backend for a QP.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Backend, OCPStructure, merge_options

__all__ = ["QP_DEFAULTS", "QRQP", "QRQP_C", "QPForm", "qp_form"]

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


def _bound_scale(lb: ca.MX, ub: ca.MX) -> ca.MX:
    """d_i = max(1, |lb_i| if finite, |ub_i| if finite), elementwise."""
    lo = ca.if_else(lb > -ca.inf, ca.fabs(lb), 0)
    hi = ca.if_else(ub < ca.inf, ca.fabs(ub), 0)
    return ca.fmax(1, ca.fmax(lo, hi))


def _make_qrqp(nlp: dict, structure: OCPStructure, options: dict) -> ca.Function:
    """The QP of ``nlp`` as a function with the inputs and outputs of ``nlpsol``."""
    form = qp_form(nlp)
    if form is None:
        raise RuntimeError(
            "the problem is not a convex QP (a row is not affine in the decision variables, "
            "or the cost's Hessian is not constant and positive semidefinite)"
        )
    n_w, n_p, n_g = nlp["x"].shape[0], nlp["p"].shape[0], nlp["g"].shape[0]
    H = form.H
    A_sp = form.data.sparsity_out(0)
    qp_opts = merge_options(QP_DEFAULTS, options)
    solver = ca.conic("mpc_qp_solver", "qrqp", {"h": H.sparsity(), "a": A_sp}, qp_opts)
    x0, p = ca.MX.sym("x0", n_w), ca.MX.sym("p", n_p)
    lbx, ubx = ca.MX.sym("lbx", n_w), ca.MX.sym("ubx", n_w)
    lbg, ubg = ca.MX.sym("lbg", n_g), ca.MX.sym("ubg", n_g)
    lam_x0, lam_g0 = ca.MX.sym("lam_x0", n_w), ca.MX.sym("lam_g0", n_g)
    A, c, g0, f0 = form.data(p)
    d = _bound_scale(lbx, ubx)
    D = ca.diag(d)
    Hd = ca.mtimes(ca.mtimes(D, ca.MX(H)), D)
    peak = float(np.max(np.abs(np.asarray(ca.densify(H), dtype=float)), initial=0.0))
    s = 1.0 / ca.fmax(1, ca.mmax(ca.fabs(Hd))) if peak > 0 else ca.MX(1.0)
    sol = solver(
        h=s * Hd,
        g=s * d * c,
        a=ca.mtimes(A, D),
        lba=lbg - g0,
        uba=ubg - g0,
        lbx=lbx / d,
        ubx=ubx / d,
        x0=x0 / d,
        lam_x0=s * d * lam_x0,
        lam_a0=s * lam_g0,
    )
    w = d * sol["x"]
    return ca.Function(
        "mpc_qp",
        [x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0],
        [
            w,
            sol["cost"] / s + f0,
            ca.mtimes(A, w) + g0,
            sol["lam_x"] / (s * d),
            sol["lam_a"] / s,
            ca.MX.zeros(n_p),
        ],
        ["x0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0"],
        ["x", "f", "g", "lam_x", "lam_g", "lam_p"],
    )


QRQP_C = Backend(
    name="qp-qrqp-c",
    description="a convex QP solved by qrqp once (no SQP), generated C code, cc -O2",
    make=_make_qrqp,
    generated=True,
    stats=False,
)
QRQP = Backend(
    name="qp-qrqp",
    description="a convex QP solved by qrqp once (no SQP), interpreted",
    make=_make_qrqp,
    stats=False,
)
