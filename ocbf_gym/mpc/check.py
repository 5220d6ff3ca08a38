"""The independent check of a solver's answer: cost, violation, first-order optimality, h.

One compiled CasADi function evaluates, at a point w with multipliers (lam_x, lam_g), ::

    J(w)                       the cost
    viol                       max_i (lo_i - z_i, z_i - hi_i) / max(1, |bound|), over every
                               variable bound and constraint row (z = w or g(w)), >= 0
    kkt                        max( |grad_w L|_inf / (1 + |grad J|_inf),
                                    max_i complementarity_i / (1 + |lam|_inf) )
    h                          h(x_k) along the prediction, (n_barriers (N+1),)

with L = J + lam_g' g + lam_x' w (CasADi's sign convention).  The violation of each bound is
relative to max(1, |bound|): IPOPT relaxes bounds by 1e-8 max(1, |bound|), so an absolute test
would count its converged points on a bound of 4000 N as failures.  A fast backend's answer is
accepted only if the solver says it converged, viol <= ``check_tol`` and kkt <= ``kkt_tol``
(:func:`accepts`); the reference's only on its own flag and viol.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..backends.buffer import bound_buffer
from .transcription import Transcription

__all__ = ["CheckBuffer", "accepts", "check_function", "is_feasible"]


def check_function(tr: Transcription) -> ca.Function:
    """``mpc_check(w, p, lam_x, lam_g) -> (J, viol, kkt, h)`` for the problem ``tr``."""
    wv, pv, J, gv = tr.nlp["x"], tr.nlp["p"], tr.nlp["f"], tr.nlp["g"]
    lam_x = ca.SX.sym("lam_x", tr.n_w)
    lam_g = ca.SX.sym("lam_g", tr.n_g)
    viol = [ca.SX(0.0)]
    comp = [ca.SX(0.0)]
    for val, lam, lb, ub in ((wv, lam_x, tr.lbw, tr.ubw), (gv, lam_g, tr.lbg, tr.ubg)):
        for i in range(val.shape[0]):
            lo, hi = float(lb[i]), float(ub[i])
            if np.isfinite(lo):
                viol.append((lo - val[i]) / max(1.0, abs(lo)))
                if lo != hi:
                    comp.append(ca.fmax(-lam[i], 0) * ca.fabs(val[i] - lo))
            else:
                comp.append(ca.fmax(-lam[i], 0))  # no lower bound: no negative multiplier
            if np.isfinite(hi):
                viol.append((val[i] - hi) / max(1.0, abs(hi)))
                if lo != hi:
                    comp.append(ca.fmax(lam[i], 0) * ca.fabs(hi - val[i]))
            else:
                comp.append(ca.fmax(lam[i], 0))
    grad_f = ca.gradient(J, wv)
    grad_l = grad_f + ca.mtimes(ca.jacobian(gv, wv).T, lam_g) + lam_x
    lam_all = ca.vertcat(lam_x, lam_g)
    scale_d = 1 + ca.mmax(ca.fabs(grad_f))
    scale_c = 1 + (ca.mmax(ca.fabs(lam_all)) if lam_all.shape[0] else 0)
    kkt = ca.fmax(ca.mmax(ca.fabs(grad_l)) / scale_d, ca.mmax(ca.vertcat(*comp)) / scale_c)
    return ca.Function(
        "mpc_check",
        [wv, pv, lam_x, lam_g],
        [J, ca.fmax(ca.mmax(ca.vertcat(*viol)), 0), kkt, ca.vec(tr.hmat.T)],
        ["w", "p", "lam_x", "lam_g"],
        ["J", "viol", "kkt", "h"],
    )


class CheckBuffer:
    """Buffered call of a check function (interpreted or compiled): write inputs, ``eval``,
    read ``f``, ``viol``, ``kkt`` and ``h`` (arrays reused across calls).

    ``inputs`` binds the four input arrays (w, p, lam_x, lam_g) to arrays of the caller's (the
    fast solver's outputs and parameters): :meth:`eval` given those very arrays copies nothing.
    """

    def __init__(self, fn: ca.Function, tr: Transcription, inputs=None) -> None:
        self.fn = fn
        if inputs is None:
            inputs = (np.zeros(tr.n_w), np.zeros(tr.n_p), np.zeros(tr.n_w), np.zeros(tr.n_g))
        self.w, self.p, self.lam_x, self.lam_g = inputs
        self.f = np.zeros(1)
        self.viol = np.zeros(1)
        self.kkt = np.zeros(1)
        self.h = np.zeros(tr.nb * (tr.horizon + 1))
        self._buf, self._eval = bound_buffer(
            fn, (self.w, self.p, self.lam_x, self.lam_g), (self.f, self.viol, self.kkt, self.h)
        )

    def eval(self, w, p, lam_x, lam_g) -> None:
        """Evaluate at ``w`` with parameters ``p`` and multipliers (None: zeros)."""
        if w is not self.w:
            self.w[:] = w
        if p is not self.p:
            self.p[:] = p
        if lam_x is None:
            self.lam_x[:] = 0.0
            self.lam_g[:] = 0.0
        elif lam_x is not self.lam_x or lam_g is not self.lam_g:
            self.lam_x[:] = lam_x
            self.lam_g[:] = lam_g
        self._eval()


def accepts(solver_ok: bool, check: CheckBuffer, check_tol: float, kkt_tol: float) -> bool:
    """A fast backend's acceptance test of the point ``check`` was last evaluated at: the
    solver's flag, violation <= ``check_tol`` and KKT error <= ``kkt_tol`` (False for NaN)."""
    return bool(solver_ok) and float(check.viol[0]) <= check_tol and float(check.kkt[0]) <= kkt_tol


def is_feasible(check: CheckBuffer, check_tol: float) -> bool:
    """Whether the point ``check`` was last evaluated at satisfies every bound and row within
    ``check_tol`` (False for NaN)."""
    return float(check.viol[0]) <= check_tol
