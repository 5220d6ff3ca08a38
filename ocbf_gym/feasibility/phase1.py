"""The elastic (phase-1) problem that confirms a reported infeasibility independently."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ..backends import IPOPT_OK
from ..forms import CBFForm
from ..spec import ControlSpec

__all__ = ["PHASE1_VARIABLE_CAP", "Phase1"]

#: Upper bound of an unbounded form variable (omega, S) in the phase-1 problem.
PHASE1_VARIABLE_CAP = 1e2

PHASE1_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-10,
    "ipopt.max_iter": 1000,
}


class Phase1:
    """Elastic problem: min sum of slacks s.t. dynamics, input bounds, CBF rows + slack >= 0.

    The variables are the MPC's (inputs within bounds, the form's variable within its bounds,
    states) plus one slack t >= 0 per CBF row and per finite state bound of x_1..x_N.
    Its minimum is 0 exactly when the MPC's constraint set is non-empty (locally).

    An unbounded form variable is capped at :data:`PHASE1_VARIABLE_CAP`.  Without the cap the
    infimum can be 0 without being attained: with ODCBF, a slack of 1e-8 lets h(x_k) = -1e-8,
    and omega_k ~ 1e7 then makes the row h(x_{k+1}) >= omega_k (1-gamma) h(x_k) vacuous, so an
    infeasible problem looks feasible to tolerance (e.g. with ref. [4]'s h = -x).  The cap
    does not shrink the true feasible set of the built-in forms: their rows only get harder as
    omega_k or S_k grows while h(x_k) >= 0, which their rows imply.
    """

    def __init__(self, spec: ControlSpec, form: CBFForm, horizon: int) -> None:
        sys, bar, N = spec.system, spec.barrier, int(horizon)
        nx, nu, nb, npar = sys.n_x, sys.n_u, spec.n_barriers, bar.n_params
        nv = nb if form.variable is not None else 0
        vlb, vub = form.variable_bounds
        vub = min(vub, PHASE1_VARIABLE_CAP)
        x0 = ca.SX.sym("x0", nx)
        bp = ca.SX.sym("bp", nb * (N + 1) * npar)

        def bparam(i: int, k: int):
            s = (i * (N + 1) + k) * npar
            return bp[s : s + npar]

        finite_lb = np.isfinite(sys.x_lb)
        finite_ub = np.isfinite(sys.x_ub)
        has_xb = bool(finite_lb.any() or finite_ub.any())
        w, lbw, ubw, w0 = [], [], [], []
        g, lbg, ubg = [], [], []
        cost = 0
        xk = x0
        h0 = [bar.expr(x0, bparam(i, 0)) for i in range(nb)]
        guess_u = sys.clip_input(np.zeros(nu))
        for k in range(N):
            uk = ca.SX.sym(f"u{k}", nu)
            vk = ca.SX.sym(f"v{k}", nv)
            xk1 = ca.SX.sym(f"x{k + 1}", nx)
            w += [uk, vk, xk1]
            lbw += [sys.u_lb, np.full(nv, vlb), np.full(nx, -np.inf)]
            ubw += [sys.u_ub, np.full(nv, vub), np.full(nx, np.inf)]
            w0 += [guess_u, np.full(nv, form.variable_guess()), None]
            x_next = sys.step_expr(xk, uk)
            g.append(xk1 - x_next)
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
            rows = []
            for i in range(nb):
                row = form.constraint(
                    k,
                    h0[i],
                    bar.expr(xk, bparam(i, k)),
                    bar.expr(x_next, bparam(i, k + 1)),
                    vk[i] if nv else None,
                )
                if row is not None:
                    rows.append(row)
            if has_xb:
                for j in range(nx):
                    if finite_lb[j]:
                        rows.append(xk1[j] - sys.x_lb[j])
                    if finite_ub[j]:
                        rows.append(sys.x_ub[j] - xk1[j])
            if rows:
                tk = ca.SX.sym(f"t{k}", len(rows))
                w.append(tk)
                lbw.append(np.zeros(len(rows)))
                ubw.append(np.full(len(rows), np.inf))
                w0.append(np.zeros(len(rows)))
                for r, row in enumerate(rows):
                    g.append(row + tk[r])
                    lbg.append(np.zeros(1))
                    ubg.append(np.full(1, np.inf))
                cost += ca.sum1(tk)
            xk = xk1
        self._nx = nx
        self._guess_parts = w0
        self._lbw = np.concatenate(lbw)
        self._ubw = np.concatenate(ubw)
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        self._solver = ca.nlpsol(
            "phase1",
            "ipopt",
            {"x": ca.vertcat(*w), "p": ca.vertcat(x0, bp), "f": cost, "g": ca.vertcat(*g)},
            PHASE1_OPTIONS,
        )

    def solve(self, x0: np.ndarray, bp: np.ndarray) -> float:
        """Minimum total violation from ``x0`` (NaN if the phase-1 solve itself failed)."""
        x0 = np.asarray(x0, dtype=float)
        parts = [x0 if p is None else p for p in self._guess_parts]
        w0 = np.concatenate(parts)
        try:
            res = self._solver(
                x0=w0,
                p=np.concatenate([x0, bp.ravel()]),
                lbx=self._lbw,
                ubx=self._ubw,
                lbg=self._lbg,
                ubg=self._ubg,
            )
        except RuntimeError:
            return float("nan")
        stats = self._solver.stats()
        if not (stats.get("success", False) or stats.get("return_status") in IPOPT_OK):
            return float("nan")
        return max(0.0, float(res["f"]))
