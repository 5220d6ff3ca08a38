"""Computing feasibility maps: the first MPC step from every grid state, in a worker pool."""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import forms as _forms
from ..checks import check_int
from ..executors import TaskError, run_tasks
from ..forms import CBFForm
from ..mpc import MPC, MPCSettings, MPCSolution
from ..objectives import Objective
from ..spec import ControlSpec
from .map import FAILED, FEASIBLE, INFEASIBLE, UNSAFE, FeasibilityMap
from .phase1 import Phase1

__all__ = ["feasibility_map", "feasibility_maps"]


@dataclass(frozen=True)
class _Config:
    """Everything a worker needs to build (once) and solve one method's problem."""

    spec: ControlSpec
    form: CBFForm
    horizon: int
    objective: Objective | None
    settings: MPCSettings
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
_PHASE1_CACHE: dict[bytes, Phase1] = {}


def _config_key(cfg: _Config) -> bytes:
    return pickle.dumps(
        (
            cfg.spec,
            cfg.form,
            cfg.horizon,
            cfg.objective,
            cfg.settings,
        )
    )


def _get_mpc(cfg: _Config) -> MPC:
    mpc = _MPC_CACHE.get(cfg.key)
    if mpc is None:
        mpc = MPC(cfg.spec, cfg.form, cfg.horizon, objective=cfg.objective, settings=cfg.settings)
        _MPC_CACHE[cfg.key] = mpc
    return mpc


def _get_phase1(cfg: _Config) -> Phase1:
    key = pickle.dumps((cfg.spec, cfg.form, cfg.horizon))
    prob = _PHASE1_CACHE.get(key)
    if prob is None:
        prob = Phase1(cfg.spec, cfg.form, cfg.horizon)
        _PHASE1_CACHE[key] = prob
    return prob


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
        if math.isfinite(phase1) and phase1 > cfg.settings.check_tol:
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
    settings: MPCSettings,
    cross_check: bool,
) -> tuple[_Config, MPC]:
    form = _forms.resolve(form)
    # validates the form, horizon, settings; also warms this process's cache
    mpc = MPC(spec, form, horizon, objective=objective, settings=settings)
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
    cfg = _Config(spec, form, int(horizon), objective, settings, ref, bp, cross_check)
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
    settings: MPCSettings | None = None,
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
    # independent states: no run of hard steps for the backoff to skip
    settings = MPCSettings.coerce(settings).with_backend(backend).replace(backoff_max=0)
    configs = {
        label: _make_config(
            spec,
            form,
            horizon,
            objective,
            reference,
            barrier_params,
            settings,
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
            check_tol=cfg.settings.check_tol,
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
    settings: MPCSettings | None = None,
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
        backend: MPC backend, shorthand for ``settings.backend``.
        settings: how the MPC is solved (:class:`~ocbf_gym.mpc.MPCSettings`; its
            ``check_tol`` decides feasibility; it does not affect the phase-1 cross-check).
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
        settings=settings,
        cross_check=cross_check,
        executor=executor,
        jobs=jobs,
        chunk_points=chunk_points,
        progress=progress,
        desc=f"feasibility {name}",
    )[name]
