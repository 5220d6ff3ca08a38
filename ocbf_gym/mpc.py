"""The MPC with CBF constraints (Eqs. 7, 14, 19), built once in CasADi, solved many times.

Decision variables are laid out stage by stage,

    w = [u_0, v_0, x_1,  u_1, v_1, x_2,  ...,  u_{N-1}, v_{N-1}, x_N]

where v_k holds the CBF form's variable of stage k for every barrier instance (gamma_k, omega_k
or S_k; absent for DC/DCBF/GCBF).  The measured state x_0, the reference (goal state or proposed
action) and the barrier parameters at every step of the horizon are CasADi *parameters*, so the
problem is compiled once and each step only sets numbers.  The constraints of stage k are

    x_{k+1} - f(x_k, u_k) = 0                                    (Eq. 7b)
    form.constraint(k, h(x_0), h(x_k), h(f(x_k, u_k))) >= 0       (Eq. 11/13/14e/17/19e)

with the CBF row written on (x_k, u_k) through the dynamics, which keeps every row local to one
stage.  State bounds (on x_1..x_N) and input bounds are variable bounds (Eq. 7c).

``MPC.solve`` never raises on a solver failure: it returns an :class:`MPCSolution` with
``success=False``, the solver's status, and the last iterate.  Success is the solver's own flag
*and* an independent check that the returned point satisfies every constraint to ``check_tol``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from . import forms as _forms
from .forms import CBFForm
from .objectives import Objective, StageTerm, TrackingObjective
from .spec import ControlSpec

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "MPC", "MPCSolution"]

#: Solver backends :class:`MPC` accepts.
BACKENDS = ("ipopt",)
#: Backend used when none is given.
DEFAULT_BACKEND = "ipopt"

_IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
}

_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


@dataclass(frozen=True)
class MPCSolution:
    """Result of one MPC solve.

    Attributes:
        u0: first input (n_u,), the one to apply when ``success``.
        x: predicted states x_0..x_N, (N+1, n_x).
        u: predicted inputs u_0..u_{N-1}, (N, n_u).
        variable: name of the form's variable ("gamma", "omega", "S") or None.
        v: the form's variable, (n_barriers, N); an empty (0, N) array for forms without one.
        h: barrier values h(x_k) along the prediction, (n_barriers, N+1).
        success: the solver converged *and* the point satisfies every constraint.
        status: the solver's status string (e.g. IPOPT's ``"Solve_Succeeded"``).
        iterations: solver iterations.
        solve_time: wall time of the solver call [s].
        cost: objective value at the returned point.
        max_violation: largest constraint or bound violation at the returned point.
        backend: the backend that produced the point.
        fallback: set by a controller when it did not apply ``u0`` (which fallback it used).
        applied: the input a controller actually applied (equal to ``u0`` without a fallback).
        extra: variables of the MPC's extra stage terms by term name, each (N, n_var).
    """

    u0: np.ndarray
    x: np.ndarray
    u: np.ndarray
    variable: str | None
    v: np.ndarray
    h: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    cost: float
    max_violation: float
    backend: str
    fallback: str | None = None
    applied: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    w: np.ndarray = field(default=None, repr=False)  # raw decision vector, for warm starts

    @property
    def gamma(self) -> np.ndarray | None:
        """gamma_k of OCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "gamma" else None

    @property
    def S(self) -> np.ndarray | None:
        """S_k of GOCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "S" else None

    @property
    def omega(self) -> np.ndarray | None:
        """omega_k of ODCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "omega" else None


class MPC:
    """Finite-horizon optimal control with a CBF form, compiled once.

    Args:
        spec: the task (system, barrier, number of barriers, nominal cost).
        form: a :class:`~ocbf_gym.forms.CBFForm` or a registry name.
        horizon: N >= 1.
        objective: the cost; default the spec's tracking cost of Eq. (23).
        backend: solver backend, one of :data:`BACKENDS` (None: :data:`DEFAULT_BACKEND`).
        solver_options: options passed to ``casadi.nlpsol`` (merged over the defaults).
        check_tol: largest constraint violation a successful solve may have.
        stage_terms: extra per-stage constraints with their own variables (e.g. a CLF with
            slack, :class:`~ocbf_gym.objectives.StageTerm`); their variables follow v_k in the
            stage's block and are returned in ``MPCSolution.extra`` as (N, n_var) arrays.

    Raises:
        ValueError: for a horizon < 1, an unknown backend, or a form that does not fit N.
    """

    def __init__(
        self,
        spec: ControlSpec,
        form: CBFForm | str = "dcbf",
        horizon: int = 8,
        *,
        objective: Objective | None = None,
        backend: str | None = None,
        solver_options: dict[str, Any] | None = None,
        check_tol: float = 1e-6,
        stage_terms: tuple[StageTerm, ...] | list[StageTerm] = (),
    ) -> None:
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        backend = DEFAULT_BACKEND if backend is None else backend
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
        if not (check_tol > 0):
            raise ValueError(f"check_tol must be > 0, got {check_tol!r}")
        self.spec = spec
        self.form = _forms.resolve(form)
        self.horizon = int(horizon)
        self.form.check_horizon(self.horizon)
        self.objective = objective if objective is not None else TrackingObjective(spec.cost)
        self.backend = backend
        self.solver_options = dict(solver_options or {})
        self.check_tol = float(check_tol)
        self.stage_terms = tuple(stage_terms)
        for term in self.stage_terms:
            if not isinstance(term, StageTerm):
                raise TypeError(f"stage_terms must hold StageTerm objects, got {term!r}")
        self._build()

    # ------------------------------------------------------------------ building
    def _build(self) -> None:
        sys, bar, form, N = self.spec.system, self.spec.barrier, self.form, self.horizon
        nx, nu, nb, npar = sys.n_x, sys.n_u, self.spec.n_barriers, bar.n_params
        nv = nb if form.variable is not None else 0
        self._nx, self._nu, self._nb, self._nv = nx, nu, nb, nv
        n_ref = self.objective.reference_size(sys)
        self._n_ref = n_ref

        x0 = ca.SX.sym("x0", nx)
        ref = ca.SX.sym("ref", n_ref)
        bp = ca.SX.sym("bp", nb * (N + 1) * npar)  # [instance][step][param], row-major

        def bparam(i: int, k: int):
            start = (i * (N + 1) + k) * npar
            return bp[start : start + npar]

        w, lbw, ubw = [], [], []
        g, lbg, ubg = [], [], []
        xs, us, vs = [x0], [], []
        form_cost = 0
        vlb, vub = form.variable_bounds
        h0 = [bar.expr(x0, bparam(i, 0)) for i in range(nb)]
        ne = sum(t.n_var for t in self.stage_terms)
        self._ne = ne
        self._stage_slices = []
        offset = 0
        for k in range(N):
            uk = ca.SX.sym(f"u{k}", nu)
            vk = ca.SX.sym(f"v{k}", nv)
            ek = ca.SX.sym(f"e{k}", ne)
            xk1 = ca.SX.sym(f"x{k + 1}", nx)
            w += [uk, vk, ek, xk1]
            lbw += [sys.u_lb, np.full(nv, vlb)]
            ubw += [sys.u_ub, np.full(nv, vub)]
            for t in self.stage_terms:
                lbw.append(np.full(t.n_var, t.var_bounds[0]))
                ubw.append(np.full(t.n_var, t.var_bounds[1]))
            lbw.append(sys.x_lb)
            ubw.append(sys.x_ub)
            self._stage_slices.append(offset)
            offset += nu + nv + ne + nx
            xk = xs[-1]
            x_next = sys.step_expr(xk, uk)
            g.append(xk1 - x_next)
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
            for i in range(nb):
                v_ik = vk[i] if nv else None
                row = form.constraint(
                    k, h0[i], bar.expr(xk, bparam(i, k)), bar.expr(x_next, bparam(i, k + 1)), v_ik
                )
                if row is not None:
                    g.append(row)
                    lbg.append(np.zeros(1))
                    ubg.append(np.full(1, np.inf))
                if nv:
                    form_cost += form.cost(v_ik)
            start = 0
            for t in self.stage_terms:
                et = ek[start : start + t.n_var]
                start += t.n_var
                for expr, lo, hi in t.rows(k, xk, uk, x_next, et, ref):
                    g.append(expr)
                    lbg.append(np.full(1, lo, dtype=float))
                    ubg.append(np.full(1, hi, dtype=float))
                form_cost += t.cost(k, et)
            xs.append(xk1)
            us.append(uk)
            vs.append(vk)

        J = self.objective.expr(xs, us, ref) + form_cost
        wv = ca.vertcat(*w)
        pv = ca.vertcat(x0, ref, bp)
        gv = ca.vertcat(*g)
        self._lbw = np.concatenate(lbw)
        self._ubw = np.concatenate(ubw)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        self._n_w = wv.shape[0]
        self._n_p = pv.shape[0]
        self._nlp = {"x": wv, "p": pv, "f": J, "g": gv}
        self._solver = self._make_solver()
        hmat = (
            ca.vertcat(
                *[
                    ca.horzcat(*[bar.expr(xs[k], bparam(i, k)) for k in range(N + 1)])
                    for i in range(nb)
                ]
            )
            if nb
            else ca.SX(0, N + 1)
        )
        self._h_fn = ca.Function("h", [wv, pv], [hmat])
        self._aux = ca.Function("aux", [wv, pv], [J, gv])
        self._idx_u = np.concatenate([np.arange(s, s + nu) for s in self._stage_slices]).reshape(
            N, nu
        )
        self._idx_v = np.concatenate(
            [np.arange(s + nu, s + nu + nv) for s in self._stage_slices]
        ).reshape(N, nv)
        self._idx_e = np.concatenate(
            [np.arange(s + nu + nv, s + nu + nv + ne) for s in self._stage_slices]
        ).reshape(N, ne)
        self._idx_x = np.concatenate(
            [np.arange(s + nu + nv + ne, s + nu + nv + ne + nx) for s in self._stage_slices]
        ).reshape(N, nx)

    def _make_solver(self) -> ca.Function:
        if self.backend == "ipopt":
            opts = {**_IPOPT_DEFAULTS, **self.solver_options}
            return ca.nlpsol("mpc", "ipopt", self._nlp, opts)
        raise AssertionError(self.backend)  # validated in __init__

    # ------------------------------------------------------------------ solving
    @property
    def n_barriers(self) -> int:
        return self._nb

    def _param_vector(self, x0, reference, barrier_params) -> np.ndarray:
        sys, N = self.spec.system, self.horizon
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (sys.n_x,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite array of shape ({sys.n_x},), got {x0}")
        if reference is None:
            reference = np.zeros(self._n_ref)
        reference = np.asarray(reference, dtype=float).ravel()
        if reference.shape != (self._n_ref,) or not np.all(np.isfinite(reference)):
            raise ValueError(
                f"reference must be a finite array of shape ({self._n_ref},), got {reference}"
            )
        npar = self.spec.barrier.n_params
        bp = np.asarray(barrier_params if barrier_params is not None else [], dtype=float)
        if bp.size == 0 and (self._nb == 0 or npar == 0):
            bp = np.zeros((0, N + 1, npar))
        if bp.ndim == 2:  # static: (n_barriers, n_params)
            bp = np.repeat(bp[:, None, :], N + 1, axis=1)
        if bp.shape != (self._nb, N + 1, npar) or not np.all(np.isfinite(bp)):
            raise ValueError(
                f"barrier_params must be finite with shape ({self._nb}, {npar}) or "
                f"({self._nb}, {N + 1}, {npar}), got shape {bp.shape}"
            )
        return np.concatenate([x0, reference, bp.ravel()])

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Cold-start guess: hold x_0, zero input (clipped into bounds), the form's default."""
        w = np.zeros(self._n_w)
        u = self.spec.system.clip_input(np.zeros(self._nu))
        w[self._idx_u] = u
        w[self._idx_x] = np.clip(
            np.asarray(x0, dtype=float), self._lbw[self._idx_x[0]], self._ubw[self._idx_x[0]]
        )
        if self._nv:
            w[self._idx_v] = self.form.variable_guess()
        start = 0
        for t in self.stage_terms:
            w[self._idx_e[:, start : start + t.n_var]] = t.var_guess()
            start += t.n_var
        return w

    def shifted_guess(self, solution: MPCSolution, steps: int = 1) -> np.ndarray:
        """Warm start from ``solution`` shifted by ``steps`` stages (the tail repeats)."""
        if solution.w is None or solution.w.shape != (self._n_w,):
            raise ValueError("solution does not come from an MPC of this shape")
        w = solution.w
        N = self.horizon
        take = np.minimum(np.arange(N) + steps, N - 1)
        out = np.empty_like(w)
        out[self._idx_u] = w[self._idx_u][take]
        out[self._idx_v] = w[self._idx_v][take]
        out[self._idx_e] = w[self._idx_e][take]
        xs = w[self._idx_x]
        lo, hi = self._lbw[self._idx_x[0]], self._ubw[self._idx_x[0]]
        ext, tail = [], xs[-1]
        for _ in range(steps):
            tail = np.clip(self.spec.system.step(tail, w[self._idx_u][-1]), lo, hi)
            ext.append(tail)
        xs_ext = np.vstack([xs, *ext]) if ext else xs
        out[self._idx_x] = xs_ext[np.arange(N) + steps]
        return out

    def solve(
        self,
        x0,
        reference=None,
        barrier_params=None,
        *,
        warm_start: MPCSolution | np.ndarray | None = None,
    ) -> MPCSolution:
        """Solve the MPC from state ``x0``.

        Args:
            x0: measured state (n_x,).
            reference: goal state (tracking objective) or proposed action (filter objective);
                zeros if None.
            barrier_params: (n_barriers, n_params) static, or (n_barriers, N+1, n_params).
            warm_start: a previous solution (shifted by one stage), a raw guess of the
                decision vector, or None for a cold start.

        Returns:
            An :class:`MPCSolution`; ``success=False`` (never an exception) when the solver
            fails or the point violates a constraint.

        Raises:
            ValueError: if an input has the wrong shape or is not finite.
        """
        p = self._param_vector(x0, reference, barrier_params)
        if isinstance(warm_start, MPCSolution):
            w0 = self.shifted_guess(warm_start)
        elif warm_start is None:
            w0 = self.initial_guess(p[: self._nx])
        else:
            w0 = np.asarray(warm_start, dtype=float)
            if w0.shape != (self._n_w,):
                raise ValueError(f"warm_start of shape {w0.shape}, expected ({self._n_w},)")
        return self._solve_numeric(p, w0)

    def _solve_numeric(self, p: np.ndarray, w0: np.ndarray) -> MPCSolution:
        t0 = time.perf_counter()
        try:
            res = self._solver(
                x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg
            )
            elapsed = time.perf_counter() - t0
            stats = self._solver.stats()
            w = np.asarray(res["x"], dtype=float).ravel()
            status = str(stats.get("return_status", "unknown"))
            solver_ok = bool(stats.get("success", False)) or status in _IPOPT_OK
            iterations = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # evaluation errors (NaN/inf in the model) and the like
            elapsed = time.perf_counter() - t0
            w, status, solver_ok, iterations = w0.copy(), f"exception: {exc}", False, -1
        return self._make_solution(w, p, status, solver_ok, iterations, elapsed)

    def _make_solution(self, w, p, status, solver_ok, iterations, elapsed) -> MPCSolution:
        finite = bool(np.all(np.isfinite(w)))
        if finite:
            J, gval = self._aux(w, p)
            J = float(J)
            gval = np.asarray(gval, dtype=float).ravel()
            viol = max(
                float(np.max(self._lbw - w, initial=0.0)),
                float(np.max(w - self._ubw, initial=0.0)),
                float(np.max(self._lbg - gval, initial=0.0)),
                float(np.max(gval - self._ubg, initial=0.0)),
            )
            h = np.asarray(self._h_fn(w, p), dtype=float).reshape(self._nb, self.horizon + 1)
        else:
            J, viol = float("nan"), float("inf")
            h = np.full((self._nb, self.horizon + 1), np.nan)
        success = solver_ok and finite and viol <= self.check_tol
        x0 = p[: self._nx]
        xs = np.vstack([x0, w[self._idx_x]])
        us = w[self._idx_u]
        return MPCSolution(
            u0=us[0].copy(),
            x=xs,
            u=us.copy(),
            variable=self.form.variable,
            v=w[self._idx_v].T.copy(),
            h=h,
            extra=self._split_extra(w),
            success=success,
            status=status,
            iterations=iterations,
            solve_time=elapsed,
            cost=J,
            max_violation=viol,
            backend=self.backend,
            w=w,
        )

    def _split_extra(self, w: np.ndarray) -> dict[str, np.ndarray]:
        out, start = {}, 0
        e = w[self._idx_e]
        for i, t in enumerate(self.stage_terms):
            out[getattr(t, "name", f"term{i}")] = e[:, start : start + t.n_var].copy()
            start += t.n_var
        return out

    def __repr__(self) -> str:
        return (
            f"MPC(form={self.form!r}, horizon={self.horizon}, backend={self.backend!r}, "
            f"n_barriers={self._nb})"
        )

    def __getstate__(self) -> dict:
        return {
            "spec": self.spec,
            "form": self.form,
            "horizon": self.horizon,
            "objective": self.objective,
            "backend": self.backend,
            "solver_options": self.solver_options,
            "check_tol": self.check_tol,
            "stage_terms": self.stage_terms,
        }

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._build()
