"""The MPC's nonlinear program (Eqs. 7, 14, 19), transcribed once in CasADi.

Decision variables are laid out stage by stage, ::

    w = [u_0, v_0, e_0, x_1,  u_1, v_1, e_1, x_2,  ...,  u_{N-1}, v_{N-1}, e_{N-1}, x_N]

where v_k holds the CBF form's variable of stage k for every barrier instance (gamma_k, omega_k
or S_k; absent for DC/DCBF/GCBF) and e_k the variables of the stage terms (e.g. a CLF slack).
The measured state x_0, the reference (goal state or proposed action) and the barrier
parameters at every step of the horizon are CasADi *parameters*, ::

    p = [x_0 (n_x), reference (n_ref), barrier parameters (n_barriers, N+1, n_params)],

so the problem is compiled once and each step only sets numbers.  The rows of stage k are ::

    x_{k+1} - f(x_k, u_k) = 0                                    (Eq. 7b, the gap)
    form.constraint(k, h(x_0), h(x_k), h(f(x_k, u_k))) >= 0       (Eq. 11/13/14e/17/19e)
    stage-term rows of stage k

with the CBF row written on (x_k, u_k) through the dynamics, which keeps every row local to one
stage (the optimal-control structure of HPIPM and FATROP, :class:`OCPStructure`).  State bounds
(on x_1..x_N) and input bounds are variable bounds (Eq. 7c).  A terminal ingredient
(:mod:`ocbf_gym.certificates`) adds rows on x_N alone, after the last stage's.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..backends import OCPStructure
from ..certificates import TerminalIngredient
from ..checks import check_int
from ..forms import CBFForm
from ..objectives import Objective, StageTerm
from ..spec import ControlSpec

__all__ = ["Transcription", "check_problem"]


def check_problem(spec, horizon, objective, stage_terms, terminal, max_horizon: int) -> int:
    """The horizon as an int, after checking the parts of a problem.

    Raises:
        TypeError: for a spec, objective, stage term or terminal ingredient of the wrong type.
        ValueError: for a horizon that is not an integer in [1, ``max_horizon``].
    """
    if not isinstance(spec, ControlSpec):
        raise TypeError(f"spec must be a ControlSpec, got {type(spec).__name__}")
    horizon = check_int("horizon", horizon, 1)
    if horizon > max_horizon:
        raise ValueError(f"horizon must be an integer <= {max_horizon}, got {horizon!r}")
    if objective is not None and not isinstance(objective, Objective):
        raise TypeError(f"objective must be an Objective, got {type(objective).__name__}")
    for term in stage_terms:
        if not isinstance(term, StageTerm):
            raise TypeError(f"stage_terms must hold StageTerm objects, got {term!r}")
    if terminal is not None and not isinstance(terminal, TerminalIngredient):
        raise TypeError(
            f"terminal must be a TerminalIngredient or None, got {type(terminal).__name__}"
        )
    return horizon


class Transcription:
    """The NLP of one MPC problem: expressions, bounds, index arrays and parameter layout.

    Args:
        spec: the task.
        form: the CBF form.
        horizon: N >= 1.
        objective: the cost of the predicted states and inputs.
        stage_terms: extra per-stage rows with their own variables.
        terminal: rows on x_N (:class:`~ocbf_gym.certificates.TerminalIngredient`), or None;
            with one, h(x_{k+1}) >= 0 is added at every stage where the form has no row
            (GCBF) or a row that does not keep the sign of h (``CBFForm.keeps_sign``).
        state_margin: (n_x,) the tightening of the state bounds at stage N (both sides),
            k / N of it at stage k (``MPCSettings.viability_margin``); None: none.

    Attributes:
        nlp: ``{"x": w, "p": p, "f": J, "g": g}`` (CasADi SX).
        J_objective: the objective's own part of J (without the form's and stage terms' costs).
        lbw, ubw, lbg, ubg: constant bounds, (n_w,) and (n_g,).
        n_w, n_p, n_g: sizes of w, p and g.
        structure: the stage structure (:class:`~ocbf_gym.backends.OCPStructure`).
        hmat: h(x_k) of every barrier instance along the horizon, (n_barriers, N+1) SX.
        idx_u, idx_v, idx_e, idx_x: positions in w of u_k (N, n_u), v_k (N, n_v),
            e_k (N, n_e) and x_{k+1} (N, n_x).
        idx_t: positions in w of the terminal ingredient's variables (after x_N), (n_t,).
        g_shift: for each row, the row of the next stage (the last stage repeats; terminal
            rows map to themselves), used to shift multipliers; None when stages have
            different numbers of rows.
        n_terminal: number of terminal rows (the last rows of g).
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: CBFForm,
        horizon: int,
        objective: Objective,
        stage_terms: tuple[StageTerm, ...] = (),
        terminal: TerminalIngredient | None = None,
        state_margin: np.ndarray | None = None,
    ) -> None:
        self.spec, self.form, self.horizon = spec, form, int(horizon)
        self.state_margin = None if state_margin is None else np.asarray(state_margin, float)
        self.objective, self.stage_terms = objective, tuple(stage_terms)
        self.terminal = terminal
        sys, bar = spec.system, spec.barrier
        self.nx, self.nu, self.nb = sys.n_x, sys.n_u, spec.n_barriers
        self.npar = bar.n_params
        self.nv = self.nb if form.variable is not None else 0
        self.ne = sum(t.n_var for t in self.stage_terms)
        self.n_ref = objective.reference_size(sys)
        self._build()

    def _bparam(self, bp: ca.SX, i: int, k: int) -> ca.SX:
        start = (i * (self.horizon + 1) + k) * self.npar
        return bp[start : start + self.npar]

    def _build(self) -> None:
        sys, bar, form, N = self.spec.system, self.spec.barrier, self.form, self.horizon
        nx, nu, nb, nv, ne = self.nx, self.nu, self.nb, self.nv, self.ne
        x0 = ca.SX.sym("x0", nx)
        ref = ca.SX.sym("ref", self.n_ref)
        bp = ca.SX.sym("bp", nb * (N + 1) * self.npar)  # [instance][step][param], row-major
        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        xs, us = [x0], []
        extra_cost = 0
        vlb, vub = form.variable_bounds
        h0 = [bar.expr(x0, self._bparam(bp, i, 0)) for i in range(nb)]
        starts, ng_stage, offset = [], [], 0
        for k in range(N):
            uk, vk = ca.SX.sym(f"u{k}", nu), ca.SX.sym(f"v{k}", nv)
            ek, xk1 = ca.SX.sym(f"e{k}", ne), ca.SX.sym(f"x{k + 1}", nx)
            w += [uk, vk, ek, xk1]
            lbw += [sys.u_lb, np.full(nv, vlb)]
            ubw += [sys.u_ub, np.full(nv, vub)]
            for t in self.stage_terms:
                lbw.append(np.full(t.n_var, t.var_bounds[0]))
                ubw.append(np.full(t.n_var, t.var_bounds[1]))
            if self.state_margin is None:
                lbw.append(sys.x_lb)
                ubw.append(sys.x_ub)
            else:
                lbw.append(sys.x_lb + self.state_margin * (k + 1) / N)
                ubw.append(sys.x_ub - self.state_margin * (k + 1) / N)
            starts.append(offset)
            offset += nu + nv + ne + nx
            xk = xs[-1]
            x_next = sys.step_expr(xk, uk)
            g.append(xk1 - x_next)
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
            n_rows = 0
            for i in range(nb):
                v_ik = vk[i] if nv else None
                hk = bar.expr(xk, self._bparam(bp, i, k))
                hk1 = bar.expr(x_next, self._bparam(bp, i, k + 1))
                row = form.constraint(k, h0[i], hk, hk1, v_ik)
                rows_ik = [] if row is None else [row]
                if self.terminal is not None and (row is None or not form.keeps_sign):
                    # certified: h >= 0 at every stage (GCBF has a row at one stage only,
                    # ODCBF's unbounded omega does not keep the sign of h)
                    rows_ik.append(hk1)
                for r in rows_ik:
                    g.append(r)
                    lbg.append(np.zeros(1))
                    ubg.append(np.full(1, np.inf))
                    n_rows += 1
                if nv:
                    extra_cost += form.cost(v_ik)
            start = 0
            for t in self.stage_terms:
                et = ek[start : start + t.n_var]
                start += t.n_var
                for expr, lo, hi in t.rows(k, xk, uk, x_next, et, ref):
                    g.append(expr)
                    lbg.append(np.full(1, lo, dtype=float))
                    ubg.append(np.full(1, hi, dtype=float))
                    n_rows += 1
                extra_cost += t.cost(k, et)
            ng_stage.append(n_rows)
            xs.append(xk1)
            us.append(uk)
        n_term, self.nt = 0, 0
        if self.terminal is not None:
            self.nt = int(self.terminal.n_var(nb))
            tv = ca.SX.sym("t", self.nt)
            if self.nt:
                w.append(tv)
                tlb, tub = self.terminal.variable_bounds()
                lbw.append(np.full(self.nt, tlb, dtype=float))
                ubw.append(np.full(self.nt, tub, dtype=float))
            params_N = [self._bparam(bp, i, N) for i in range(nb)]
            tvars = tv if self.nt else None
            rows = self.terminal.rows(sys, bar, xs[-1], params_N, tvars, form, N)
            for expr, lo, hi in rows:
                g.append(expr)
                lbg.append(np.full(1, lo, dtype=float))
                ubg.append(np.full(1, hi, dtype=float))
                n_term += 1
        self.n_terminal = n_term
        self.idx_t = offset + np.arange(self.nt)

        self.J_objective = self.objective.expr(xs, us, ref)
        wv, pv, gv = ca.vertcat(*w), ca.vertcat(x0, ref, bp), ca.vertcat(*g)
        self.nlp = {"x": wv, "p": pv, "f": self.J_objective + extra_cost, "g": gv}
        self.lbw, self.ubw = np.concatenate(lbw), np.concatenate(ubw)
        self.lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self.ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        self.n_w, self.n_p, self.n_g = wv.shape[0], pv.shape[0], gv.shape[0]
        self.structure = OCPStructure(
            N=N, nx=(0,) + (nx,) * N, nu=(nu + nv + ne,) * N + (self.nt,), ng=(*ng_stage, n_term)
        )
        rows_h = [
            ca.horzcat(*[bar.expr(xs[k], self._bparam(bp, i, k)) for k in range(N + 1)])
            for i in range(nb)
        ]
        self.hmat = ca.vertcat(*rows_h) if nb else ca.SX(0, N + 1)
        s = np.asarray(starts, dtype=np.intp)[:, None]
        self.idx_u = s + np.arange(nu)
        self.idx_v = s + nu + np.arange(nv)
        self.idx_e = s + nu + nv + np.arange(ne)
        self.idx_x = s + nu + nv + ne + np.arange(nx)
        rows = {nx + n for n in ng_stage}
        if len(rows) == 1:
            r = rows.pop()
            nxt = np.minimum(np.arange(N) + 1, N - 1)
            stage = (nxt[:, None] * r + np.arange(r)).ravel()
            term = N * r + np.arange(n_term)
            self.g_shift = np.concatenate([stage, term]).astype(np.intp)
        else:
            self.g_shift = None

    # ------------------------------------------------------------------ queries
    def objective_scale(self) -> float:
        """The factor s a backend with ``objective_scaling`` multiplies J by:
        1 / max(1, max |d2 J_objective / dw2|).

        The paper's tracking costs are large (Sec. 5.1: P = 100 I), so the multipliers of the
        CBF rows are too, and the KKT matrices of an SQP's QPs mix entries of ~1 (constraint
        Jacobians) with ~1e2-1e3 (cost Hessian, multiplier times curvature); an active-set QP
        solver deciding with absolute thresholds (qrqp) cycles on them.  Scaling J so that the
        task cost's largest curvature is 1 (as IPOPT's gradient-based objective scaling does)
        leaves the solution unchanged and balances the matrix.  The form's and stage terms'
        costs are left out: they regularise one variable each, and counting a large weight
        would shrink the task cost's curvature far below 1.  The Hessian is evaluated (sparse)
        at w = 0, p = 0, exact for the quadratic costs used here; a non-finite value gives 1.
        """
        wv, pv = self.nlp["x"], self.nlp["p"]
        hess = ca.Function("objective_hessian", [wv, pv], [ca.hessian(self.J_objective, wv)[0]])
        val = hess(np.zeros(self.n_w), np.zeros(self.n_p))
        nz = np.abs(np.asarray(val.nonzeros(), dtype=float))
        peak = float(nz.max(initial=0.0))
        if not np.isfinite(peak):
            return 1.0
        return 1.0 / max(1.0, peak)

    def concave_cost(self) -> bool:
        """Whether a per-stage variable enters the cost with negative curvature (Eq. 15b)."""
        if self.nv:
            v = ca.SX.sym("v")
            curv = ca.Function("c", [v], [ca.hessian(self.form.cost(v) + 0 * v, v)[0]])
            if float(curv(0.5)) < 0:
                return True
        for t in self.stage_terms:
            if t.n_var:
                e = ca.SX.sym("e", t.n_var)
                hess = ca.Function("c", [e], [ca.hessian(t.cost(0, e) + 0 * e[0], e)[0]])
                vals = np.linalg.eigvalsh(np.asarray(hess(np.zeros(t.n_var)), dtype=float))
                if vals.min(initial=0.0) < 0:
                    return True
        return False

    def param_vector(self, x0, reference, barrier_params) -> np.ndarray:
        """p for one solve.

        Args:
            x0: measured state (n_x,).
            reference: (n_ref,) or None (zeros).
            barrier_params: (n_barriers, n_params) static, (n_barriers, N+1, n_params), or
                None when the barrier has no parameters.

        Raises:
            ValueError: for a wrong shape or a non-finite value, naming the input.
        """
        N = self.horizon
        x0 = np.asarray(x0, dtype=float).ravel()
        ref = np.zeros(self.n_ref) if reference is None else reference
        ref = np.asarray(ref, dtype=float).ravel()
        bp = np.asarray(barrier_params if barrier_params is not None else [], dtype=float)
        if bp.size == 0 and (self.nb == 0 or self.npar == 0):
            bp = np.zeros((self.nb, N + 1, self.npar))
        if bp.ndim == 2:  # static: (n_barriers, n_params)
            bp = np.repeat(bp[:, None, :], N + 1, axis=1)
        p = np.concatenate([x0, ref, bp.ravel()])
        if (
            x0.shape == (self.nx,)
            and ref.shape == (self.n_ref,)
            and bp.shape == (self.nb, N + 1, self.npar)
            and np.isfinite(p).all()
        ):
            return p
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite array of shape ({self.nx},), got {x0}")
        if ref.shape != (self.n_ref,) or not np.all(np.isfinite(ref)):
            raise ValueError(
                f"reference must be a finite array of shape ({self.n_ref},), got {ref}"
            )
        raise ValueError(
            f"barrier_params must be finite with shape ({self.nb}, {self.npar}) or "
            f"({self.nb}, {N + 1}, {self.npar}), got shape {bp.shape}"
        )

    def barrier_params_at(self, p: np.ndarray, k: int) -> np.ndarray:
        """The barrier parameters of every instance at step k, (n_barriers, n_params), read
        off the parameter vector ``p``."""
        bp = p[self.nx + self.n_ref :].reshape(self.nb, self.horizon + 1, self.npar)
        return bp[:, k, :]

    def split_extra(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """The stage terms' variables of ``w`` by term name, each (N, n_var), and the terminal
        ingredient's as ``"terminal"`` (n_t,)."""
        out, start = {}, 0
        e = w[self.idx_e]
        for i, t in enumerate(self.stage_terms):
            out[getattr(t, "name", f"term{i}")] = e[:, start : start + t.n_var].copy()
            start += t.n_var
        if self.nt:
            out["terminal"] = w[self.idx_t].copy()
        return out
