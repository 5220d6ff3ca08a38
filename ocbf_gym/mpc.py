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

Backends (:mod:`ocbf_gym.backends`): ``"ipopt"`` is the reference; the fast ones (SQP with
qrqp / HPIPM / qpOASES, its generated C code, FATROP) are called through preallocated
``Function.buffer()`` arrays and warm-started in both the primal (shifted plan) and the dual
(shifted multipliers).  A fast answer is accepted only if the solver reports success and the
point passes the independent checks -- constraint violation <= ``check_tol`` and a relative
first-order optimality (KKT) error <= :data:`KKT_TOL`, evaluated by one compiled function;
otherwise the step is retried once from zero multipliers and then solved by IPOPT from the
same guess, which ``MPCSolution.fallback_backend`` and :attr:`MPC.n_backend_fallbacks` record.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from . import backends as _backends
from . import forms as _forms
from . import sqp_source as _sqp_source
from .checks import check_int
from .forms import CBFForm
from .objectives import Objective, StageTerm, TrackingObjective
from .spec import ControlSpec

__all__ = ["BACKENDS", "BACKOFF_MAX", "DEFAULT_BACKEND", "MPC", "SKIPPED", "MPCSolution"]

#: Solver backends :class:`MPC` accepts (see :mod:`ocbf_gym.backends`).
BACKENDS = tuple(_backends.BACKEND_INFO)
#: Backend used when none is given.
DEFAULT_BACKEND = "sqp-qrqp-c"
#: The reference backend every fast backend falls back to.
REFERENCE_BACKEND = "ipopt"

_IPOPT_DEFAULTS = _backends.IPOPT_DEFAULTS  # kept for code that imported it
_IPOPT_OK = _backends.IPOPT_OK

#: Relative first-order optimality tolerance of the independent check of fast backends.
KKT_TOL = 1e-6
#: Number of first solves on which a generated solver is compared with the interpreted one.
VERIFY_SOLVES = 3
#: Solves after which a ``"-c"`` backend queues the compilation of its generated solver.
COMPILE_AFTER = 20
#: Default longest run of solves sent straight to IPOPT after fast-backend rejections.
BACKOFF_MAX = 8
#: ``MPCSolution.primary_status`` of a solve that skipped the fast backend (``backoff_max``).
SKIPPED = "skipped (fast backend rejected on a recent solve)"


def _option_error(exc: RuntimeError) -> str | None:
    """The unknown option's name in a CasADi construction error, or None for other errors."""
    m = re.search(r"(?:Unknown option|No such IPOPT option): (\S+)", str(exc))
    return m.group(1) if m else None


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
        iterations: solver iterations (-1 when unknown: generated code keeps no statistics).
        solve_time: wall time of the solver call [s].
        cost: objective value at the returned point.
        max_violation: largest constraint or bound violation at the returned point.
        backend: the backend that produced the point.
        fallback: set by a controller when it did not apply ``u0`` (which fallback it used).
        applied: the input a controller actually applied (equal to ``u0`` without a fallback).
        extra: variables of the MPC's extra stage terms by term name, each (N, n_var).
        fallback_backend: the reference backend ("ipopt") when the requested fast backend's
            answer was rejected (solver failure or failed check) and this point is the
            reference's; None otherwise.
        primary_status: status of the rejected fast solve when ``fallback_backend`` is set.
        kkt_error: relative first-order optimality error of the fast backend's point
            (stationarity of the Lagrangian and complementarity), NaN when not computed.
        lam_x, lam_g: the solver's multipliers of the bounds and constraints (CasADi's sign
            convention), shifted with ``w`` to warm-start the next solve's duals.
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
    fallback_backend: str | None = None
    primary_status: str | None = None
    kkt_error: float = float("nan")
    lam_x: np.ndarray | None = field(default=None, repr=False)  # bound multipliers (n_w,)
    lam_g: np.ndarray | None = field(default=None, repr=False)  # constraint multipliers

    def annotated(self, fallback: str | None, applied: np.ndarray) -> MPCSolution:
        """This solution with ``fallback`` and ``applied`` set by the controller that used it.

        Controllers call it on the solution :meth:`MPC.solve` just returned (a fresh object
        nobody else holds), so it fills the two fields in place instead of copying the other
        twenty (``dataclasses.replace`` costs ~5 us, a tenth of a fast solve).
        """
        object.__setattr__(self, "fallback", fallback)
        object.__setattr__(self, "applied", applied)
        return self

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
        backend: solver backend, one of :data:`BACKENDS` (None: :data:`DEFAULT_BACKEND`); see
            :mod:`ocbf_gym.backends`.  A fast backend whose answer is rejected falls back to
            ``"ipopt"`` for that step (``MPCSolution.fallback_backend``,
            :attr:`n_backend_fallbacks`).
        solver_options: options of the chosen backend's solver, merged over its defaults
            (``nlpsol`` options; for the SQP backends e.g. ``{"max_iter": 5}`` or
            ``{"qpsol_options": {...}}``).  Keys ``"ipopt.*"`` go to IPOPT: with a fast backend
            they configure its fallback, and with ``backend=None`` they select ``"ipopt"``
            (code written for the IPOPT-only MPC keeps its meaning).
        check_tol: largest constraint violation a successful solve may have.
        stage_terms: extra per-stage constraints with their own variables (e.g. a CLF with
            slack, :class:`~ocbf_gym.objectives.StageTerm`); their variables follow v_k in the
            stage's block and are returned in ``MPCSolution.extra`` as (N, n_var) arrays.
        backoff_max: after a fast answer is rejected, the next 1, 2, 4, ... (at most
            ``backoff_max``) solves go straight to ``"ipopt"`` (``primary_status`` says
            :data:`SKIPPED`, :attr:`n_backend_skips` counts them); a rejection right after a
            skip doubles the run, an accepted fast answer resets it.  0: always try the fast
            backend first.
        cold_retry: when a warm-started solve fails, solve once more from the cold-start guess
            (:meth:`initial_guess`) and return the better of the two (the retry if it
            succeeds); its ``solve_time`` counts both.  The adaptive-cruise QPs use it
            (:mod:`ocbf_gym.acc`): a warm start from a plan that became infeasible can leave
            IPOPT in its restoration phase where a cold start solves.

    Raises:
        ValueError: for a horizon < 1, an unknown backend, or a form that does not fit N.

    Attributes:
        n_solves: solves so far.
        n_backend_fallbacks: solves whose fast answer was rejected and IPOPT's used instead.
        n_backend_skips: solves sent straight to IPOPT after a recent rejection (``backoff_max``).
        backend_impl: how the backend runs: ``"interpreted"``, ``"generated"`` (compiled C),
            ``"interpreted (compile pending)"`` (a ``"-c"`` backend before its compile),
            ``"unsupported"`` (the backend cannot take this problem; IPOPT solves every step).
        objective_scale: the factor s the qrqp backends' SQP multiplies the objective by
            (1 / max(1, largest curvature of the task's own cost), see ``_objective_scale``);
            costs and multipliers of every solution are in the unscaled objective's units.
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
        backoff_max: int = BACKOFF_MAX,
        cold_retry: bool = False,
    ) -> None:
        horizon = check_int("horizon", horizon, 1)
        if not isinstance(cold_retry, (bool, np.bool_)):
            raise TypeError(f"cold_retry must be a bool, got {cold_retry!r}")
        backoff_max = check_int("backoff_max", backoff_max, 0)
        if not isinstance(spec, ControlSpec):
            raise TypeError(f"spec must be a ControlSpec, got {type(spec).__name__}")
        ipopt_only = any(str(k).startswith("ipopt.") for k in (solver_options or {}))
        if backend is None:
            # IPOPT's own options ("ipopt.*") without a backend ask for IPOPT, as before
            backend = REFERENCE_BACKEND if ipopt_only else DEFAULT_BACKEND
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
        if (
            isinstance(check_tol, bool)
            or not isinstance(check_tol, (int, float, np.floating))
            or not (0 < check_tol < np.inf)
        ):
            raise ValueError(f"check_tol must be a finite number > 0, got {check_tol!r}")
        self.backoff_max = backoff_max
        self.cold_retry = bool(cold_retry)
        # the changes of the generated SQP (read once: a pickled MPC rebuilds with the same)
        self._sqp_changes = tuple(dict.fromkeys(_sqp_source.SQP_CHANGES))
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
        ng_stage = []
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
            g.append(xk1 - x_next)  # the gap, x_{k+1} - f(x_k, u_k), first in the stage
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
            n_rows = 0
            for i in range(nb):
                v_ik = vk[i] if nv else None
                row = form.constraint(
                    k, h0[i], bar.expr(xk, bparam(i, k)), bar.expr(x_next, bparam(i, k + 1)), v_ik
                )
                if row is not None:
                    g.append(row)
                    lbg.append(np.zeros(1))
                    ubg.append(np.full(1, np.inf))
                    n_rows += 1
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
                    n_rows += 1
                form_cost += t.cost(k, et)
            ng_stage.append(n_rows)
            xs.append(xk1)
            us.append(uk)
            vs.append(vk)

        J_objective = self.objective.expr(xs, us, ref)
        J = J_objective + form_cost
        wv = ca.vertcat(*w)
        pv = ca.vertcat(x0, ref, bp)
        gv = ca.vertcat(*g)
        self._lbw = np.concatenate(lbw)
        self._ubw = np.concatenate(ubw)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        self._n_w = wv.shape[0]
        self._n_p = pv.shape[0]
        self._n_g = gv.shape[0]
        self._nlp = {"x": wv, "p": pv, "f": J, "g": gv}
        self.objective_scale = _objective_scale(J_objective, wv, pv)
        self._structure = _backends.OCPStructure(
            N=N,
            nx=(0,) + (nx,) * N,
            nu=(nu + nv + ne,) * N + (0,),
            ng=(*ng_stage, 0),
        )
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
        self._post = self._make_post(wv, pv, J, gv, hmat)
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
        self._shift_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._x_bounds = (self._lbw[self._idx_x[0]], self._ubw[self._idx_x[0]])
        # rows of stage k+1 feed stage k's dual guess; only when every stage has the same rows
        rows = [nx + n for n in ng_stage]
        if len(set(rows)) == 1:
            r = rows[0]
            self._g_shift = np.concatenate(
                [np.arange(min(k + 1, N - 1) * r, min(k + 1, N - 1) * r + r) for k in range(N)]
            ).astype(np.intp)
        else:
            self._g_shift = None
        self.n_solves = 0
        self.n_backend_fallbacks = 0
        self.n_backend_skips = 0
        self._backoff = 0  # solves to skip after the next rejection (doubles, <= backoff_max)
        self._skip_left = 0
        self._reference = None  # the fallback IPOPT solver, built on first use
        self._fast = None  # NLPBuffer of the fast backend
        self._verify = None  # interpreted twin of a generated solver, during verification
        self._verify_post = None  # interpreted twin of the generated check function
        self._verify_left = 0
        self._codegen_src = None  # generated source awaiting compilation ("-c" backends)
        self._compile_job = None
        self._solves_interpreted = 0
        self.backend_impl = "interpreted"
        if self.backend == REFERENCE_BACKEND:
            self._solver = self._make_reference(self.solver_options)
            self._reference = self._solver
        else:
            self._make_fast()
            if any(str(k).startswith("ipopt.") for k in self.solver_options):
                self._get_reference()  # build the fallback now: a bad option fails here

    def _make_post(self, wv, pv, J, gv, hmat) -> _backends.NLPBuffer | None:
        """One compiled function for every check of a point: cost, violation, KKT, h."""
        lam_x = ca.SX.sym("lam_x", self._n_w)
        lam_g = ca.SX.sym("lam_g", self._n_g)
        viol = [ca.SX(0.0)]
        comp = [ca.SX(0.0)]
        for val, lam, lb, ub in (
            (wv, lam_x, self._lbw, self._ubw),
            (gv, lam_g, self._lbg, self._ubg),
        ):
            for i in range(val.shape[0]):
                lo, hi = float(lb[i]), float(ub[i])
                if np.isfinite(lo):
                    viol.append(lo - val[i])
                    if lo != hi:
                        comp.append(ca.fmax(-lam[i], 0) * ca.fabs(val[i] - lo))
                else:
                    comp.append(ca.fmax(-lam[i], 0))  # no lower bound: no negative multiplier
                if np.isfinite(hi):
                    viol.append(val[i] - hi)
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
        max_viol = ca.mmax(ca.vertcat(*viol))
        fn = ca.Function(
            "mpc_post",
            [wv, pv, lam_x, lam_g],
            [J, ca.fmax(max_viol, 0), kkt, ca.vec(hmat.T)],
        )
        self._post_fn = fn
        return self._post_buffer(fn)

    def _post_buffer(self, fn: ca.Function) -> _PostBuffer:
        return _PostBuffer(fn, self._n_w, self._n_p, self._n_g, self._nb * (self.horizon + 1))

    def _make_reference(self, options: dict[str, Any] | None) -> ca.Function:
        try:
            return _backends.make_solver(REFERENCE_BACKEND, self._nlp, self._structure, options)
        except RuntimeError as exc:
            name = _option_error(exc)
            if name is None:
                raise
            raise ValueError(f"unknown IPOPT option {name!r} in solver_options") from exc

    def _concave_cost(self) -> bool:
        """Whether a per-stage variable enters the cost with negative curvature (e.g. Eq. 15b)."""
        if self._nv:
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

    def _make_fast(self) -> None:
        bounds = (self._lbw, self._ubw, self._lbg, self._ubg)
        # "ipopt.*" options configure the fallback reference, the rest the fast solver
        options = {k: v for k, v in self.solver_options.items() if not str(k).startswith("ipopt.")}
        if self.backend.startswith("sqp") and self._concave_cost():
            # A concave cost term (aggressive OCBF, -W gamma^2) makes the exact Hessian
            # indefinite: the QP solvers then stall or the SQP settles on another local
            # minimum than IPOPT's.  Clipping its eigenvalues keeps every QP convex.
            options.setdefault("convexify_strategy", "eigen-clip")
        nlp, scale = self._nlp, 1.0
        if self.backend in _QRQP_BACKENDS and self.objective_scale != 1.0:
            # min s J instead of min J: the same solution, a better balanced KKT matrix for
            # qrqp (see _objective_scale); the dual tolerance scales with it, so the answer is
            # as accurate in J's units as before, down to TOL_DU_FLOOR in scaled units (a huge
            # cost, s ~ 1e-10, would ask for 1e-18, which double precision cannot reach: the
            # interpreted SQP then fell back on most steps).  (With qpOASES the scaled SQP found
            # another local minimum on DCBF gamma = 0.9, so the other QP solvers get J as it is.)
            scale = self.objective_scale
            nlp = {**nlp, "f": scale * nlp["f"]}
            tol_du = options.get("tol_du", _backends.SQP_DEFAULTS["tol_du"])
            if isinstance(tol_du, (int, float)) and not isinstance(tol_du, bool):
                options["tol_du"] = max(tol_du * scale, min(tol_du, TOL_DU_FLOOR))
        quiet = (
            _backends.quiet_stdout()  # its licence banner, three times per MPC otherwise
            if self.backend == "sqp-qpoases"
            else contextlib.nullcontext()
        )
        try:
            with quiet:
                interp = _backends.make_solver(self.backend, nlp, self._structure, options)
                buffer = _backends.NLPBuffer(interp, *bounds, objective_scale=scale)
        except RuntimeError as exc:
            name = _option_error(exc)
            if name is not None:  # a typo in solver_options, not a problem the backend rejects
                raise ValueError(
                    f"unknown option {name!r} in solver_options for backend {self.backend!r}"
                ) from exc
            warnings.warn(
                f"backend {self.backend!r} cannot solve this problem ({str(exc)[-300:]}); "
                f"every solve uses {REFERENCE_BACKEND!r}",
                RuntimeWarning,
                stacklevel=4,
            )
            self.backend_impl = "unsupported"
            self._solver = None
            return
        self._solver = interp
        self._fast = buffer
        if self.backend.endswith("-c"):
            # the check function goes into the same library: compiled, it takes ~1 us
            # instead of ~8 us in CasADi's virtual machine
            # CasADi's generated SQP with this project's changes (ocbf_gym.sqp_source)
            wanted = self._sqp_changes
            if options.get("hessian_approximation", "exact") != "exact":
                wanted = tuple(c for c in wanted if c != "first_hessian")  # no exact Hessian
            changes = functools.partial(
                _sqp_source.patch_sqp_source, n_x=self._n_w, n_g=self._n_g, changes=wanted
            )
            src = _backends.generate_source(interp, self._post_fn, transform=changes)
            if src is None:
                self.backend_impl = "interpreted (no C compiler)"
                return
            self._codegen_src = src
            if src.lib.exists():  # compiled before (this machine's cache)
                self._load_generated()
            else:
                self.backend_impl = "interpreted (compile pending)"

    def _load_generated(self) -> None:
        src, self._codegen_src, self._compile_job = self._codegen_src, None, None
        ext = _backends.load_external(src, owner=self)
        if ext is None:
            self.backend_impl = "interpreted"
            return
        bounds = (self._lbw, self._ubw, self._lbg, self._ubg)
        try:
            post = ca.external(self._post_fn.name(), str(src.lib))
            fast = _backends.NLPBuffer(
                ext, *bounds, has_stats=False, objective_scale=self._fast.objective_scale
            )
        except RuntimeError as exc:  # the library vanished (cache cleared meanwhile), ...
            warnings.warn(
                f"loading the generated solver failed ({str(exc)[-200:]}); running interpreted",
                RuntimeWarning,
                stacklevel=4,
            )
            self.backend_impl = "interpreted (load failed)"
            return
        self._verify = self._fast  # the interpreted twins check the first solves
        self._fast = fast
        self._verify_post = self._post
        self._post = self._post_buffer(post)
        self._verify_left = VERIFY_SOLVES
        self.backend_impl = "generated"

    def _codegen_tick(self) -> None:
        """Queue the background compile after :data:`COMPILE_AFTER` solves; load it when done."""
        job = self._compile_job
        if job is None:
            self._solves_interpreted += 1
            if self._solves_interpreted >= COMPILE_AFTER:
                self._compile_job = _backends.COMPILER.submit(self._codegen_src)
        elif job.done.is_set():
            if job.error is None:
                self._load_generated()
            else:
                warnings.warn(
                    f"compiling the generated solver failed ({job.error}); running interpreted",
                    RuntimeWarning,
                    stacklevel=4,
                )
                self._codegen_src, self._compile_job = None, None
                self.backend_impl = "interpreted (compile failed)"

    def wait_for_codegen(self, timeout: float | None = None) -> bool:
        """Compile the generated solver now (if pending) and wait for it; True if it is in use.

        ``"sqp-qrqp-c"`` starts interpreted and compiles in the background after
        :data:`COMPILE_AFTER` solves (or at once from this machine's cache), so short uses never
        pay for the compiler; call this to get the compiled solver from the first solve on
        (benchmarks, long runs).
        """
        if self._codegen_src is not None:
            if self._compile_job is None:
                self._compile_job = _backends.COMPILER.submit(self._codegen_src)
            if not self._compile_job.done.wait(timeout):
                return False
            self._codegen_tick()
        return self.backend_impl == "generated"

    # ------------------------------------------------------------------ solving
    @property
    def n_barriers(self) -> int:
        return self._nb

    @property
    def verifying(self) -> bool:
        """Whether the generated solver is still compared with its interpreted twin (its
        first :data:`VERIFY_SOLVES` solves take about twice as long; benchmarks warm up)."""
        return self._verify_left > 0

    def reset(self) -> None:
        """Forget the recent solve history (the ``backoff_max`` run); call between episodes,
        so that an episode's solves do not depend on the previous episode's."""
        self._backoff = 0
        self._skip_left = 0

    def _param_vector(self, x0, reference, barrier_params) -> np.ndarray:
        sys, N = self.spec.system, self.horizon
        x0 = np.asarray(x0, dtype=float).ravel()
        if reference is None:
            reference = np.zeros(self._n_ref)
        reference = np.asarray(reference, dtype=float).ravel()
        npar = self.spec.barrier.n_params
        bp = np.asarray(barrier_params if barrier_params is not None else [], dtype=float)
        if bp.size == 0 and (self._nb == 0 or npar == 0):
            bp = np.zeros((self._nb, N + 1, npar))
        if bp.ndim == 2:  # static: (n_barriers, n_params)
            bp = np.repeat(bp[:, None, :], N + 1, axis=1)
        p = np.concatenate([x0, reference, bp.ravel()])
        if (
            x0.shape == (sys.n_x,)
            and reference.shape == (self._n_ref,)
            and bp.shape == (self._nb, N + 1, npar)
            and np.isfinite(p).all()
        ):
            return p
        if x0.shape != (sys.n_x,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite array of shape ({sys.n_x},), got {x0}")
        if reference.shape != (self._n_ref,) or not np.all(np.isfinite(reference)):
            raise ValueError(
                f"reference must be a finite array of shape ({self._n_ref},), got {reference}"
            )
        raise ValueError(
            f"barrier_params must be finite with shape ({self._nb}, {npar}) or "
            f"({self._nb}, {N + 1}, {npar}), got shape {bp.shape}"
        )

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

    def _shift_index(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Gather index of a shift by ``steps`` stages, and the x blocks to extrapolate."""
        cached = self._shift_cache.get(steps)
        if cached is not None:
            return cached
        N = self.horizon
        src = np.empty(self._n_w, dtype=np.intp)
        take = np.minimum(np.arange(N) + steps, N - 1)
        for idx in (self._idx_u, self._idx_v, self._idx_e):
            src[idx] = idx[take]
        ext = []
        for k in range(N):
            j = k + steps
            if j <= N - 1:
                src[self._idx_x[k]] = self._idx_x[j]
            else:
                src[self._idx_x[k]] = self._idx_x[N - 1]
                ext.append(k)
        cached = (src, np.asarray(ext, dtype=np.intp))
        self._shift_cache[steps] = cached
        return cached

    def shifted_guess(self, solution: MPCSolution, steps: int = 1) -> np.ndarray:
        """Warm start from ``solution`` shifted by ``steps`` stages (the tail repeats)."""
        if solution.w is None or solution.w.shape != (self._n_w,):
            raise ValueError("solution does not come from an MPC of this shape")
        steps = check_int("steps", steps, 0)
        w = solution.w
        src, ext = self._shift_index(steps)
        out = w[src]
        if len(ext):
            idx_x = self._idx_x
            lo, hi = self._x_bounds
            tail, u_last = w[idx_x[-1]], w[self._idx_u[-1]]
            step = self.spec.system.step
            for k in ext:
                tail = np.minimum(np.maximum(step(tail, u_last), lo), hi)
                out[idx_x[k]] = tail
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
            fails or the point violates a constraint.  With a fast backend, a point is
            accepted only if the solver reports success, it violates no constraint or bound
            by more than ``check_tol``, and its first-order optimality error (Lagrangian
            stationarity and complementarity, relative) is below :data:`KKT_TOL`; otherwise
            the step is solved again by ``"ipopt"`` from the same guess.

        Raises:
            ValueError: if an input has the wrong shape or is not finite.
        """
        p = self._param_vector(x0, reference, barrier_params)
        lam = None
        if isinstance(warm_start, MPCSolution):
            w0 = self.shifted_guess(warm_start)
            lam = self._shifted_duals(warm_start)
        elif warm_start is None:
            w0 = self.initial_guess(p[: self._nx])
        else:
            w0 = np.asarray(warm_start, dtype=float)
            if w0.shape != (self._n_w,) or not np.all(np.isfinite(w0)):
                raise ValueError(
                    f"warm_start must be a finite array of shape ({self._n_w},), got shape "
                    f"{w0.shape}" + ("" if w0.shape != (self._n_w,) else " with NaN/inf")
                )
        sol = self._solve_numeric(p, w0, lam)
        if sol.success or not self.cold_retry or warm_start is None:
            return sol
        retry = self._solve_numeric(p, self.initial_guess(p[: self._nx]))
        best = retry if retry.success else sol
        return dataclasses.replace(best, solve_time=sol.solve_time + retry.solve_time)

    def _shifted_duals(self, solution: MPCSolution) -> tuple[np.ndarray, np.ndarray] | None:
        """The multipliers of ``solution`` shifted by one stage (the tail repeats)."""
        lx, lg = solution.lam_x, solution.lam_g
        if lx is None or lg is None or lx.shape != (self._n_w,) or lg.shape != (self._n_g,):
            return None
        src_x, _ = self._shift_index(1)
        if self._g_shift is None:
            return lx[src_x], np.zeros(self._n_g)
        return lx[src_x], lg[self._g_shift]

    def _solve_numeric(
        self, p: np.ndarray, w0: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None = None
    ) -> MPCSolution:
        self.n_solves += 1
        if self.backend == REFERENCE_BACKEND:
            return self._solve_reference(p, w0, self._solver)
        if self._fast is None:  # the backend cannot take this problem
            sol = self._solve_reference(p, w0, self._get_reference())
            return dataclasses.replace(sol, fallback_backend=REFERENCE_BACKEND)
        if self._codegen_src is not None:
            self._codegen_tick()
        if self._skip_left > 0:
            # the fast backend was rejected on a recent solve: failures come in runs (a hard
            # stretch of the closed loop), and a failing fast attempt costs several IPOPT
            # solves, so go straight to the reference for a few steps (see ``backoff_max``)
            self._skip_left -= 1
            self.n_backend_skips += 1
            sol = self._solve_reference(p, w0, self._get_reference())
            return dataclasses.replace(
                sol, fallback_backend=REFERENCE_BACKEND, primary_status=SKIPPED
            )
        t0 = time.perf_counter()
        buf = self._fast
        buf.x0[:] = w0
        buf.p[:] = p
        if lam is None:
            buf.lam_x0[:] = 0.0
            buf.lam_g0[:] = 0.0
        else:
            buf.lam_x0[:] = lam[0]
            buf.lam_g0[:] = lam[1]
        solver_ok, status, iterations = self._run_fast(buf, w0)
        if self._verify_left:
            redo = self._check_generated(w0, p)
            if redo is not None:  # the generated solver was rejected: use the twin's answer
                buf = self._fast
                solver_ok, status, iterations = redo
        post = self._post
        post.eval(buf.x, p, buf.lam_x, buf.lam_g)
        ok = self._accepts(solver_ok, post)
        if not ok and lam is not None:
            # The shifted multipliers can mislead the SQP (in CasADi's own SQP they also make
            # the first QP's Hessian indefinite: the curvature of h >= 0 enters with a
            # negative sign; "sqp-qrqp-c" leaves them out of its first Hessian, see
            # ocbf_gym.sqp_source, but still starts its QPs from their active set): retry once
            # from zero multipliers, i.e. from the cost's own Hessian and no active set.
            buf.x0[:] = w0
            buf.lam_x0[:] = 0.0
            buf.lam_g0[:] = 0.0
            solver_ok, status, iterations = self._run_fast(buf, w0)
            post.eval(buf.x, p, buf.lam_x, buf.lam_g)
            ok = self._accepts(solver_ok, post)
        if not ok:
            primary = status
            ref = self._get_reference()
            sol = self._solve_reference(p, w0, ref)
            self.n_backend_fallbacks += 1
            self._backoff = min(max(1, 2 * self._backoff), self.backoff_max)
            self._skip_left = self._backoff
            return dataclasses.replace(
                sol,
                solve_time=time.perf_counter() - t0,
                fallback_backend=REFERENCE_BACKEND,
                primary_status=primary,
            )
        self._backoff = 0
        w = buf.x.copy()
        elapsed = time.perf_counter() - t0
        kkt = float(post.kkt[0])
        sol = self._solution(w, p, status, True, iterations, elapsed, post, self.backend, kkt)
        object.__setattr__(sol, "lam_x", buf.lam_x.copy())
        object.__setattr__(sol, "lam_g", buf.lam_g.copy())
        return sol

    @staticmethod
    def _run_fast(buf: _backends.NLPBuffer, w0: np.ndarray) -> tuple[bool, str, int]:
        try:
            return buf.run()
        except RuntimeError as exc:  # evaluation errors and the like
            buf.x[:] = w0
            return False, f"exception: {exc}", -1

    def _check_generated(self, w0: np.ndarray, p: np.ndarray) -> tuple[bool, str, int] | None:
        """Compare the generated solver with its interpreted twin on the same inputs.

        Both solve this step's problem from its primal guess with zero multipliers: from a
        cold start the generated SQP's changes (:mod:`ocbf_gym.sqp_source`, ``first_hessian``)
        do nothing, so the two run the same algorithm and must agree; from the warm start they
        may take different paths.  The comparison counts only when the twin's own answer passes
        the checks (a failed solve's last iterate says nothing).  The generated solver's
        warm-started answer of this step stays in its buffer.

        Returns the twin's (ok, status, iterations) if the generated solver was rejected (the
        twin is then the fast solver and holds this solve's answer), else None.
        """
        self._verify_left -= 1
        gen, twin = self._fast, self._verify
        outputs = (gen.x, gen.f, gen.g, gen.lam_x, gen.lam_g, gen.lam_p)
        answer = [a.copy() for a in outputs]
        for buf in (gen, twin):
            buf.x0[:] = w0
            buf.p[:] = p
            buf.lam_x0[:] = 0.0
            buf.lam_g0[:] = 0.0
        self._run_fast(gen, w0)
        twin_result = self._run_fast(twin, w0)
        err = float(np.max(np.abs(gen.x - twin.x), initial=0.0))
        scale = 1.0 + float(np.max(np.abs(twin.x), initial=0.0))
        post_err = self._post_disagreement(twin.x, p, twin.lam_x, twin.lam_g)
        twin_ok = self._accepts(twin_result[0], self._verify_post)  # at the twin's answer
        for arr, val in zip(outputs, answer, strict=True):
            arr[:] = val
        if post_err > 1e-9 or (twin_ok and not err <= 1e-6 * scale):
            what = "check function" if post_err > 1e-9 else "solver"
            warnings.warn(
                f"generated {what} of backend {self.backend!r} disagrees with the interpreted "
                f"one (max difference {max(err, post_err):.3g}); using the interpreted code",
                RuntimeWarning,
                stacklevel=4,
            )
            self._fast, self._post = twin, self._verify_post
            self._verify = self._verify_post = None
            self._verify_left = 0
            self.backend_impl = "interpreted (generated rejected)"
            return twin_result
        if self._verify_left == 0:
            self._verify = self._verify_post = None
        return None

    def _accepts(self, solver_ok: bool, post: _PostBuffer) -> bool:
        """The fast backends' acceptance test of the point ``post`` was last evaluated at:
        the solver's flag, violation <= ``check_tol`` and relative KKT error <= KKT_TOL
        (False for NaN)."""
        viol, kkt = float(post.viol[0]), float(post.kkt[0])
        return bool(solver_ok) and viol <= self.check_tol and kkt <= KKT_TOL

    def _post_disagreement(self, w, p, lam_x, lam_g) -> float:
        """Largest relative difference of the generated and interpreted check functions."""
        gen, twin = self._post, self._verify_post
        for post in (gen, twin):
            post.eval(w, p, lam_x, lam_g)
        diff = 0.0
        for a, b in ((gen.f, twin.f), (gen.viol, twin.viol), (gen.kkt, twin.kkt), (gen.h, twin.h)):
            scale = 1.0 + float(np.max(np.abs(b), initial=0.0))
            diff = max(diff, float(np.max(np.abs(a - b), initial=0.0)) / scale)
        return diff if np.isfinite(diff) else float("inf")

    def _get_reference(self) -> ca.Function:
        if self._reference is None:
            ref_opts = {k: v for k, v in self.solver_options.items() if str(k).startswith("ipopt.")}
            self._reference = self._make_reference(ref_opts)
        return self._reference

    def _solve_reference(self, p: np.ndarray, w0: np.ndarray, solver: ca.Function) -> MPCSolution:
        t0 = time.perf_counter()
        try:
            res = solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
            elapsed = time.perf_counter() - t0
            stats = solver.stats()
            w = np.asarray(res["x"], dtype=float).ravel()
            lam = (
                np.asarray(res["lam_x"], dtype=float).ravel(),
                np.asarray(res["lam_g"], dtype=float).ravel(),
            )
            status = str(stats.get("return_status", "unknown"))
            solver_ok = bool(stats.get("success", False)) or status in _IPOPT_OK
            iterations = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # evaluation errors (NaN/inf in the model) and the like
            elapsed = time.perf_counter() - t0
            w, status, solver_ok, iterations = w0.copy(), f"exception: {exc}", False, -1
            lam = (None, None)
        post = self._post
        post.eval(w, p, None, None)
        sol = self._solution(
            w, p, status, solver_ok, iterations, elapsed, post, REFERENCE_BACKEND, float("nan")
        )
        object.__setattr__(sol, "lam_x", lam[0])
        object.__setattr__(sol, "lam_g", lam[1])
        return sol

    def _solution(self, w, p, status, solver_ok, iterations, elapsed, post, backend, kkt):
        viol = float(post.viol[0])
        J = float(post.f[0])
        finite = math.isfinite(viol) and math.isfinite(J)  # NaN in w makes both NaN
        if finite:
            h = post.h.reshape(self._nb, self.horizon + 1).copy()
        else:
            J, viol = float("nan"), float("inf")
            h = np.full((self._nb, self.horizon + 1), np.nan)
        success = solver_ok and finite and viol <= self.check_tol
        nx = self._nx
        xs = np.empty((self.horizon + 1, nx))
        xs[0] = p[:nx]
        xs[1:] = w[self._idx_x]
        us = w[self._idx_u]
        return MPCSolution(
            u0=us[0].copy(),
            x=xs,
            u=us,
            variable=self.form.variable,
            v=w[self._idx_v].T.copy(),
            h=h,
            extra=self._split_extra(w) if self._ne else {},
            success=success,
            status=status,
            iterations=iterations,
            solve_time=elapsed,
            cost=J,
            max_violation=viol,
            backend=backend,
            w=w,
            kkt_error=kkt,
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
            "backoff_max": self.backoff_max,
            "cold_retry": self.cold_retry,
            "_sqp_changes": self._sqp_changes,
        }

    def __setstate__(self, state: dict) -> None:
        state.setdefault("backoff_max", BACKOFF_MAX)  # pickles from before the options
        state.setdefault("cold_retry", False)
        state.setdefault("_sqp_changes", tuple(_sqp_source.SQP_CHANGES))
        self.__dict__.update(state)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._build()


#: Smallest dual tolerance the scaled SQP is asked for (in the scaled objective's units).
TOL_DU_FLOOR = 1e-12

#: Backends whose SQP minimises objective_scale * J (qrqp decides with absolute thresholds).
_QRQP_BACKENDS = ("sqp-qrqp", "sqp-qrqp-c")


def _objective_scale(J: ca.SX, w: ca.SX, p: ca.SX) -> float:
    """The factor s the qrqp backends multiply the objective by: 1 / max(1, max |d2J/dw2|).

    ``J`` is the task's own objective (tracking or filter cost), without the form's cost of
    its per-stage variable and without stage-term costs.  The tracking costs of the paper are
    large (Sec. 5.1: P = 100 I, J ~ 5e3 at the start), so the multipliers of the CBF rows are
    too (~800), and the KKT matrices of the SQP's QPs mix entries of ~1 (constraint Jacobians)
    with ~200 (cost Hessian) and ~1600 (multiplier times the CBF row's curvature).  qrqp decides
    with absolute thresholds, and on these matrices it cycled (README, "Solver speed").
    Scaling the objective so that the task cost's largest curvature is 1 -- the same idea as
    IPOPT's gradient-based objective scaling -- leaves the solution unchanged and balances the
    matrix.  The form's weight is left out because it regularises one variable per CBF row:
    counting it (W = 1e3 gives curvature 2e3) shrank a safety filter's input curvature to 1e-3
    and made the OCBF filter 2.7x slower per step.  The Hessian is evaluated at w = 0, p = 0
    (exact for the quadratic costs used here); a non-finite value gives 1 (no scaling).  Costs
    whose curvature is already <= 1 are not scaled up.
    """
    hess = ca.Function("objective_hessian", [w, p], [ca.hessian(J, w)[0]])
    val = np.asarray(hess(np.zeros(w.shape[0]), np.zeros(p.shape[0])), dtype=float)
    peak = float(np.max(np.abs(val), initial=0.0))
    if not np.isfinite(peak):
        return 1.0
    return 1.0 / max(1.0, peak)


class _PostBuffer:
    """Buffered call of the check function ``post(w, p, lam_x, lam_g) -> (J, viol, kkt, h)``."""

    def __init__(self, fn: ca.Function, n_w: int, n_p: int, n_g: int, n_h: int) -> None:
        self.fn = fn
        self.w = np.zeros(n_w)
        self.p = np.zeros(n_p)
        self.lam_x = np.zeros(n_w)
        self.lam_g = np.zeros(n_g)
        self.f = np.zeros(1)
        self.viol = np.zeros(1)
        self.kkt = np.zeros(1)
        self.h = np.zeros(n_h)
        self._buf, self._eval = fn.buffer()
        for i, arr in enumerate((self.w, self.p, self.lam_x, self.lam_g)):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate((self.f, self.viol, self.kkt, self.h)):
            self._buf.set_res(i, memoryview(arr))

    def eval(self, w, p, lam_x, lam_g) -> None:
        self.w[:] = w
        self.p[:] = p
        if lam_x is None:
            self.lam_x[:] = 0.0
            self.lam_g[:] = 0.0
        else:
            self.lam_x[:] = lam_x
            self.lam_g[:] = lam_g
        self._eval()
