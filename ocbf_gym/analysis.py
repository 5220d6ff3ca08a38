"""Feasibility-region maps: solve the first MPC step at every state of a grid (Sec. 5.2 (1)).

The paper's Fig. 7 (and ref. [4]'s feasibility figures) ask, for each initial state x_0 of a
grid, whether the MPC with a given CBF form has a feasible solution at the first time step.
:func:`feasibility_map` answers that for any task (any :class:`~ocbf_gym.spec.ControlSpec`,
i.e. any environment's ``control_spec()``) and any form; :func:`feasibility_maps` maps several
forms over one grid in one worker pool.

Every point gets one of four statuses (:data:`STATUSES`):

``"feasible"``
    the solver converged and the returned point satisfies every constraint to ``check_tol``
    (``MPCSolution.success``).
``"infeasible"``
    the solver reported infeasibility (its status contains "infeasib", e.g. IPOPT's
    ``Infeasible_Problem_Detected``) *and*, with ``cross_check=True`` (default), an independent
    elastic (phase-1) problem confirms it: minimising the total violation of the CBF rows (and
    of finite state bounds) under the dynamics and input bounds gives a minimum > ``check_tol``.
``"failed"``
    any other outcome: iteration limit, restoration failure, numerical trouble, a "converged"
    point that violates a constraint, or a reported infeasibility the phase-1 problem does not
    confirm (it finds a point with violation <= ``check_tol``).
``"unsafe"``
    min_i h_i(x_0) <= 0: the state is outside the safe set, so it is not solved and not counted
    (the paper's grids count safe initial states only).

The phase-1 value is stored for every solved point that is not feasible (``phase1``; NaN where
it was not run), so a failure can be told apart from a likely infeasibility; an unbounded form
variable (ODCBF's omega, GOCBF's S) is capped at :data:`PHASE1_VARIABLE_CAP` there (see
:class:`_Phase1` for why).  ``plan_h_min`` records the smallest h along each returned plan, so
a "feasible" plan that passes through the unsafe set between constrained steps (GCBF) shows.

Both problems are nonlinear and nonconvex for a ball barrier (h = x^2 + v^2 + a^2 - 1 makes
h(x_{k+1}) >= (1-gamma) h(x_k) a difference of convex functions), and both solvers are local:
"infeasible" means *locally* infeasible from the cold start, confirmed by a second, differently
posed local problem, not a global certificate.

Each solve is a cold start (``MPC.initial_guess``: hold x_0, zero input, the form's default
variable), so the result at a point does not depend on the order of the sweep or on the worker
that solved it.  Each worker process compiles each problem once (a module-level cache keyed by
the problem's definition) and receives chunks of grid points.
"""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from . import forms as _forms
from .checks import check_int
from .executors import TaskError, run_tasks
from .forms import CBFForm
from .mpc import MPC, MPCSolution
from .objectives import Objective
from .spec import ControlSpec

__all__ = [
    "FAILED",
    "FEASIBLE",
    "INFEASIBLE",
    "PHASE1_VARIABLE_CAP",
    "STATUSES",
    "UNSAFE",
    "FeasibilityMap",
    "feasibility_map",
    "feasibility_maps",
    "grid_points",
]

FEASIBLE = "feasible"
INFEASIBLE = "infeasible"
FAILED = "failed"
UNSAFE = "unsafe"
#: The statuses a grid point can have, in reporting order.
STATUSES = (FEASIBLE, INFEASIBLE, FAILED, UNSAFE)

#: Upper bound of an unbounded form variable (omega, S) in the phase-1 problem.
PHASE1_VARIABLE_CAP = 1e2

_PHASE1_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-10,
    "ipopt.max_iter": 1000,
}


def grid_points(*axes: Sequence[float]) -> np.ndarray:
    """Cartesian product of 1-D axes as an (n_points, n_axes) array (last axis fastest).

    ``grid_points(np.linspace(-2, 0, 11), np.linspace(0, 2, 11), np.linspace(0, 2, 11))`` is
    the 1,331-state grid of Fig. 7.
    """
    if not axes:
        raise ValueError("grid_points needs at least one axis")
    arrs = [np.asarray(a, dtype=float) for a in axes]
    for i, a in enumerate(arrs):
        if a.ndim != 1:
            raise ValueError(f"axis {i} of the grid must be 1-D, got shape {a.shape}")
        if a.size == 0:
            raise ValueError(f"axis {i} of the grid is empty")
    mesh = np.meshgrid(*arrs, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


@dataclass(frozen=True)
class FeasibilityMap:
    """Result of :func:`feasibility_map` over n grid points.

    Attributes:
        label: name of the method (e.g. ``"gcbf"``).
        form: the CBF form.
        horizon: MPC horizon N.
        points: grid states, (n, n_x).
        status: one of :data:`STATUSES` per point, (n,) str.
        solver_status: the solver's own status string ("" for unsafe points), (n,) str.
        iterations: solver iterations (-1 where not solved), (n,) int.
        solve_time: solver wall time [s] (NaN where not solved), (n,).
        h0: min_i h_i(x_0) at each point, (n,).
        max_violation: largest constraint violation of the returned point (NaN where not
            solved), (n,).
        phase1: minimum total violation of the elastic problem (NaN where not run), (n,).
        plan_h_min: min over barriers and k = 1..N of h(x_k) along the returned plan (NaN
            where not solved; meaningful at feasible points), (n,).  Negative at a feasible
            point means the plan passes through the unsafe set, which GCBF (one row, at
            k = m) allows.
        check_tol: the constraint tolerance the map was made with.
        wall_time: wall time of the whole map [s] (shared when several maps ran in one pool).
    """

    label: str
    form: CBFForm
    horizon: int
    points: np.ndarray
    status: np.ndarray
    solver_status: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray
    h0: np.ndarray
    max_violation: np.ndarray
    phase1: np.ndarray
    plan_h_min: np.ndarray
    check_tol: float = 1e-6
    wall_time: float = float("nan")

    def __len__(self) -> int:
        return len(self.points)

    def mask(self, status: str) -> np.ndarray:
        """Boolean (n,) mask of the points with ``status``."""
        if status not in STATUSES:
            raise ValueError(f"unknown status {status!r}; expected one of {STATUSES}")
        return self.status == status

    @property
    def feasible(self) -> np.ndarray:
        """Boolean (n,) mask of the feasible points."""
        return self.mask(FEASIBLE)

    @property
    def counted(self) -> np.ndarray:
        """Boolean (n,) mask of the points inside the safe set (the ones that count)."""
        return self.status != UNSAFE

    def counts(self) -> dict[str, int]:
        """Number of points per status (every status present, possibly 0)."""
        return {s: int(np.sum(self.status == s)) for s in STATUSES}

    def failed_with_feasible_point(self) -> int:
        """Failed points where the phase-1 problem found a point within ``check_tol``."""
        return int(np.sum(self.mask(FAILED) & (self.phase1 <= self.check_tol)))

    def unsafe_plans(self) -> int:
        """Feasible points whose plan has some h(x_k) < -check_tol (k >= 1)."""
        return int(np.sum(self.feasible & (self.plan_h_min < -self.check_tol)))

    def solver_status_counts(self) -> dict[str, int]:
        """Number of solved points per solver status string."""
        vals, cnt = np.unique(self.solver_status[self.counted], return_counts=True)
        return {str(v): int(c) for v, c in zip(vals, cnt, strict=True)}

    def to_rows(self) -> list[dict[str, Any]]:
        """One dictionary per point (for CSV files)."""
        rows = []
        for i in range(len(self)):
            row = {f"x{j}": float(v) for j, v in enumerate(self.points[i])}
            row.update(
                status=str(self.status[i]),
                solver_status=str(self.solver_status[i]),
                iterations=int(self.iterations[i]),
                solve_time=float(self.solve_time[i]),
                h0=float(self.h0[i]),
                max_violation=float(self.max_violation[i]),
                phase1=float(self.phase1[i]),
                plan_h_min=float(self.plan_h_min[i]),
            )
            rows.append(row)
        return rows


@dataclass(frozen=True)
class _Config:
    """Everything a worker needs to build (once) and solve one method's problem."""

    spec: ControlSpec
    form: CBFForm
    horizon: int
    objective: Objective | None
    backend: str | None
    solver_options: tuple[tuple[str, Any], ...]
    check_tol: float
    reference: np.ndarray
    barrier_params: np.ndarray  # (n_barriers, N+1, n_params)
    cross_check: bool
    key: bytes = field(default=b"", compare=False)


@dataclass(frozen=True)
class _Task:
    method: str
    config: _Config
    indices: np.ndarray
    points: np.ndarray


# per-process caches: problem definition -> compiled MPC / phase-1 problem
_MPC_CACHE: dict[bytes, MPC] = {}
_PHASE1_CACHE: dict[bytes, _Phase1] = {}


def _config_key(cfg: _Config) -> bytes:
    return pickle.dumps(
        (
            cfg.spec,
            cfg.form,
            cfg.horizon,
            cfg.objective,
            cfg.backend,
            cfg.solver_options,
            cfg.check_tol,
        )
    )


def _get_mpc(cfg: _Config) -> MPC:
    mpc = _MPC_CACHE.get(cfg.key)
    if mpc is None:
        mpc = MPC(
            cfg.spec,
            cfg.form,
            cfg.horizon,
            objective=cfg.objective,
            backend=cfg.backend,
            solver_options=dict(cfg.solver_options),
            check_tol=cfg.check_tol,
            backoff_max=0,  # independent states: no run of hard steps to skip
        )
        _MPC_CACHE[cfg.key] = mpc
    return mpc


def _get_phase1(cfg: _Config) -> _Phase1:
    key = pickle.dumps((cfg.spec, cfg.form, cfg.horizon))
    prob = _PHASE1_CACHE.get(key)
    if prob is None:
        prob = _Phase1(cfg.spec, cfg.form, cfg.horizon)
        _PHASE1_CACHE[key] = prob
    return prob


class _Phase1:
    """Elastic problem: min sum of slacks s.t. dynamics, input bounds, CBF rows + slack >= 0.

    The variables are the MPC's (inputs within bounds, the form's variable within its bounds,
    states) plus one slack t >= 0 per CBF row and per finite state bound of x_1..x_N.
    Its minimum is 0 exactly when the MPC's constraint set is non-empty (locally).

    An unbounded form variable is capped at :data:`PHASE1_VARIABLE_CAP`.  Without the cap the
    infimum can be 0 without being attained: with ODCBF, a slack of 1e-8 lets h(x_k) = -1e-8,
    and omega_k ~ 1e7 then makes the row h(x_{k+1}) >= omega_k (1-gamma) h(x_k) vacuous, so an
    infeasible problem looks feasible to tolerance (observed with ref. [4]'s h = -x).  The cap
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
            _PHASE1_OPTIONS,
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
        if not (stats.get("success", False) or stats.get("return_status") in _ACCEPT):
            return float("nan")
        return max(0.0, float(res["f"]))


_ACCEPT = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


def _solve_task(task: _Task) -> tuple[str, np.ndarray, list[tuple]]:
    """Worker: solve every point of one chunk for one method."""
    cfg = task.config
    mpc = _get_mpc(cfg)
    bar, nb = cfg.spec.barrier, cfg.spec.n_barriers
    out = []
    nan = float("nan")
    for x0 in task.points:
        h0 = float(np.min(bar.values(x0, cfg.barrier_params[:, 0, :]))) if nb else float("inf")
        if not h0 > 0.0:
            out.append((UNSAFE, "", -1, nan, h0, nan, nan, nan))
            continue
        sol = mpc.solve(x0, cfg.reference, cfg.barrier_params)
        phase1 = float("nan")
        if not sol.success and cfg.cross_check:
            phase1 = _get_phase1(cfg).solve(x0, cfg.barrier_params)
        status = _classify(sol, phase1, cfg)
        hs = sol.h[:, 1:]
        plan_h = float(np.min(hs)) if hs.size and np.all(np.isfinite(hs)) else nan
        out.append(
            (
                status,
                sol.status,
                sol.iterations,
                sol.solve_time,
                h0,
                sol.max_violation,
                phase1,
                plan_h,
            )
        )
    return task.method, task.indices, out


def _classify(sol: MPCSolution, phase1: float, cfg: _Config) -> str:
    if sol.success:
        return FEASIBLE
    if "infeasib" in sol.status.lower():
        if not cfg.cross_check:
            return INFEASIBLE
        if math.isfinite(phase1) and phase1 > cfg.check_tol:
            return INFEASIBLE
    return FAILED


def _validate_grid(grid, n_x: int) -> np.ndarray:
    try:
        pts = np.asarray(grid, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"grid must be a numeric (n_points, {n_x}) array: {exc}") from exc
    if pts.size == 0:
        raise ValueError(f"grid is empty (shape {pts.shape}); expected (n_points, {n_x})")
    if pts.ndim != 2 or pts.shape[1] != n_x:
        raise ValueError(
            f"grid has shape {pts.shape}, expected (n_points, {n_x}) for a state of size {n_x}"
        )
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(
            f"grid has non-finite values in {rows.size} row(s), first at row {rows[0]}: "
            f"{pts[rows[0]]}"
        )
    return pts


def _make_config(
    spec: ControlSpec,
    form: CBFForm | str,
    horizon: int,
    objective: Objective | None,
    reference,
    barrier_params,
    backend: str | None,
    solver_options: Mapping[str, Any] | None,
    check_tol: float,
    cross_check: bool,
) -> tuple[_Config, MPC]:
    form = _forms.resolve(form)
    mpc = MPC(
        spec,
        form,
        horizon,
        objective=objective,
        backend=backend,
        solver_options=dict(solver_options or {}),
        check_tol=check_tol,
        backoff_max=0,
    )  # validates the form, horizon, backend; also warms this process's cache
    N, nb, npar = mpc.horizon, spec.n_barriers, spec.barrier.n_params
    n_ref = mpc.objective.reference_size(spec.system)
    ref = np.zeros(n_ref) if reference is None else np.asarray(reference, dtype=float).ravel()
    if ref.shape != (n_ref,) or not np.all(np.isfinite(ref)):
        raise ValueError(f"reference must be {n_ref} finite numbers, got {reference!r}")
    if barrier_params is None and nb and npar:
        raise ValueError(
            f"barrier_params is required: the spec's barrier has {npar} parameter(s) per "
            f"barrier (e.g. an obstacle's centre and radius), give a ({nb}, {npar}) array such "
            "as env.unwrapped.obstacles; zeros would map a different problem"
        )
    bp = np.zeros((nb, npar)) if barrier_params is None else barrier_params
    bp = np.asarray(bp, dtype=float)
    if bp.ndim == 2:
        bp = np.repeat(bp[:, None, :], N + 1, axis=1)
    if bp.shape != (nb, N + 1, npar) or not np.all(np.isfinite(bp)):
        raise ValueError(
            f"barrier_params must be finite with shape ({nb}, {npar}) or ({nb}, {N + 1}, "
            f"{npar}), got shape {bp.shape}"
        )
    opts = tuple(sorted((str(k), v) for k, v in (solver_options or {}).items()))
    cfg = _Config(
        spec, form, int(horizon), objective, backend, opts, float(check_tol), ref, bp, cross_check
    )
    key = _config_key(cfg)
    object.__setattr__(cfg, "key", key)
    _MPC_CACHE.setdefault(key, mpc)
    return cfg, mpc


def _check_count(name: str, value: Any, allow_none: bool = False) -> int | None:
    """``value`` as an int >= 1 (an integral float is accepted); None only if ``allow_none``."""
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise TypeError(f"{name} must be an integer >= 1, got {value!r} ({type(value).__name__})")
    return check_int(name, value, 1)


def feasibility_maps(
    spec: ControlSpec,
    methods: Mapping[str, CBFForm | str],
    grid,
    horizon: int,
    *,
    objective: Objective | None = None,
    reference=None,
    barrier_params=None,
    backend: str | None = None,
    solver_options: Mapping[str, Any] | None = None,
    check_tol: float = 1e-6,
    cross_check: bool = True,
    executor: str = "process",
    jobs: int | None = None,
    chunk_points: int = 64,
    progress: bool = True,
    desc: str = "feasibility",
) -> dict[str, FeasibilityMap]:
    """Map several forms over one grid in one pool; see :func:`feasibility_map`.

    Args:
        methods: label -> form (or form name), e.g. ``{"gcbf": GCBF(0.1, m=3), ...}``.
        chunk_points: grid points per task sent to a worker.

    Returns:
        label -> :class:`FeasibilityMap`, in the order of ``methods``.
    """
    if not isinstance(methods, Mapping):
        raise TypeError(
            "methods must be a mapping label -> form (or form name), e.g. "
            f"{{'dcbf': 'dcbf'}}, got {type(methods).__name__} {methods!r}"
        )
    if not methods:
        raise ValueError("methods is empty; give at least one label -> form")
    chunk_points = _check_count("chunk_points", chunk_points)
    _check_count("jobs", jobs, allow_none=True)
    if not isinstance(cross_check, (bool, np.bool_)):
        raise TypeError(f"cross_check must be a bool, got {cross_check!r}")
    cross_check = bool(cross_check)
    pts = _validate_grid(grid, spec.system.n_x)
    configs = {
        label: _make_config(
            spec,
            form,
            horizon,
            objective,
            reference,
            barrier_params,
            backend,
            solver_options,
            check_tol,
            cross_check,
        )[0]
        for label, form in methods.items()
    }
    tasks: list[_Task] = []
    for label, cfg in configs.items():
        for start in range(0, len(pts), chunk_points):
            idx = np.arange(start, min(start + chunk_points, len(pts)))
            tasks.append(_Task(label, cfg, idx, pts[idx]))
    n = len(pts)
    store = {
        label: {
            "status": np.full(n, "", dtype=object),
            "solver_status": np.full(n, "", dtype=object),
            "iterations": np.full(n, -1, dtype=int),
            "solve_time": np.full(n, np.nan),
            "h0": np.full(n, np.nan),
            "max_violation": np.full(n, np.nan),
            "phase1": np.full(n, np.nan),
            "plan_h_min": np.full(n, np.nan),
        }
        for label in configs
    }
    t0 = time.perf_counter()
    for i, result in run_tasks(
        _solve_task, tasks, executor=executor, jobs=jobs, progress=progress, desc=desc
    ):
        if isinstance(result, TaskError):
            raise RuntimeError(
                f"feasibility task {i} ({tasks[i].method}) raised {result.error}\n"
                f"{result.traceback}"
            )
        label, idx, rows = result
        s = store[label]
        for j, row in zip(idx, rows, strict=True):
            (
                s["status"][j],
                s["solver_status"][j],
                s["iterations"][j],
                s["solve_time"][j],
                s["h0"][j],
                s["max_violation"][j],
                s["phase1"][j],
                s["plan_h_min"][j],
            ) = row
    wall = time.perf_counter() - t0
    return {
        label: FeasibilityMap(
            label=label,
            form=cfg.form,
            horizon=cfg.horizon,
            points=pts.copy(),
            status=store[label]["status"].astype(str),
            solver_status=store[label]["solver_status"].astype(str),
            iterations=store[label]["iterations"],
            solve_time=store[label]["solve_time"],
            h0=store[label]["h0"],
            max_violation=store[label]["max_violation"],
            phase1=store[label]["phase1"],
            plan_h_min=store[label]["plan_h_min"],
            check_tol=cfg.check_tol,
            wall_time=wall,
        )
        for label, cfg in configs.items()
    }


def feasibility_map(
    spec: ControlSpec,
    form: CBFForm | str,
    grid,
    horizon: int,
    *,
    objective: Objective | None = None,
    reference=None,
    barrier_params=None,
    backend: str | None = None,
    solver_options: Mapping[str, Any] | None = None,
    check_tol: float = 1e-6,
    cross_check: bool = True,
    executor: str = "process",
    jobs: int | None = None,
    chunk_points: int = 64,
    progress: bool = True,
    label: str | None = None,
) -> FeasibilityMap:
    """Solve the first MPC step from every grid state and classify it (Sec. 5.2 (1), Fig. 7).

    Args:
        spec: the task, e.g. ``env.unwrapped.control_spec()``.
        form: CBF form or its registry name.
        grid: initial states, (n_points, n_x) (see :func:`grid_points`).
        horizon: MPC horizon N.
        objective: MPC cost (default the spec's tracking cost, Eq. 23).
        reference: the objective's reference (goal state for tracking; default zeros, i.e.
            the origin as in Eq. 23).
        barrier_params: (n_barriers, n_params) or (n_barriers, N+1, n_params), the same for
            every grid point; required when the barrier has parameters (None is allowed only
            for barriers without any).
        backend, solver_options, check_tol: passed to :class:`~ocbf_gym.mpc.MPC`
            (``solver_options`` does not affect the phase-1 cross-check).
        cross_check: confirm a reported infeasibility with the phase-1 problem.
        executor, jobs: see :func:`ocbf_gym.executors.run_tasks` (``"process"`` by default).
        chunk_points: grid points per task.
        progress: show a progress bar (tqdm).
        label: name of the method in the result (default the form's key).

    Returns:
        A :class:`FeasibilityMap`.

    Raises:
        ValueError: for an empty grid, a grid whose rows are not of the state's size, a
            non-finite grid value, or a bad form/horizon/reference/parameters.
    """
    resolved = _forms.resolve(form)
    name = label or resolved.key
    return feasibility_maps(
        spec,
        {name: resolved},
        grid,
        horizon,
        objective=objective,
        reference=reference,
        barrier_params=barrier_params,
        backend=backend,
        solver_options=solver_options,
        check_tol=check_tol,
        cross_check=cross_check,
        executor=executor,
        jobs=jobs,
        chunk_points=chunk_points,
        progress=progress,
        desc=f"feasibility {name}",
    )[name]
