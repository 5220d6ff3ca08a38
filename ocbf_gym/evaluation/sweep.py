"""Sweeps of methods x environment parameters x seeds, resumable through a JSON-lines file.

::

    from ocbf_gym.evaluation import Method, sweep
    methods = [Method("MPC-GOCBF s0=0.01", "gocbf", {"s0": 0.01, "weight": 1e4})]
    res = sweep("ocbf_gym/UnicycleCrowd-v0", methods, grid={"n_agents": [20, 30]},
                seeds=range(100), out="results.jsonl", executor="process", jobs=2)

Each finished episode is appended to ``out`` (one JSON object per line, locked and flushed
per record) as it completes, whatever the executor; one sweep at a time writes a file (a second
one is refused with :class:`ResultsFileBusy`).  Running the same sweep again with the same
``out`` reads the file first and runs only the episodes not recorded yet, so an interrupted
sweep loses at most the episodes that were in flight.  An episode is identified by its *key*:
method label, environment id and keyword arguments, seed.  The file's rules (locks, lines that
are not records, compaction) are in :mod:`ocbf_gym.evaluation.results_file`.

Workers build each (environment, controller) pair once and keep it in a module-level cache
(:data:`_CACHE`), so the CasADi problem is compiled once per worker and method, not once per
episode.  An episode that fails comes back as a record with ``error`` set (its message) and
``error_kind`` saying whose failure it was (:data:`~ocbf_gym.executors.TASK`: its controller,
env or policy raised; :data:`~ocbf_gym.executors.INFRASTRUCTURE`: its worker process died or
Ray lost it), and the sweep goes on.  A resume runs again the infrastructure failures (they
say nothing about the method) and keeps the others unless ``retry_errors=True``.
"""

from __future__ import annotations

import itertools
import json
import os
import pickle
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ..executors import INFRASTRUCTURE, TaskError, run_tasks
from .episodes import EpisodeRecord, _check_max_steps, _check_seeds, run_episode, summarize
from .methods import POLICIES, Method, canonical, freeze, plain, resolve_method
from .results_file import ResultsFileBusy, ResultsWriter, load_results

__all__ = [
    "POLICIES",
    "Method",
    "ResultsFileBusy",
    "SweepResult",
    "Task",
    "load_results",
    "resolve_method",
    "run_task",
    "summarize_by",
    "sweep",
]


@dataclass(frozen=True)
class Task:
    """One episode of a sweep (picklable: sent to the workers)."""

    env_id: str
    env_kwargs: tuple[tuple[str, Any], ...]
    method: Method
    seed: int
    max_steps: int | None = None

    @property
    def key(self) -> str:
        return json.dumps(
            [self.method.label, self.env_id, dict(self.env_kwargs), int(self.seed)],
            sort_keys=True,
            default=str,
        )

    @property
    def config(self) -> str:
        """The method's settings and the step cap: a stored record of the same :attr:`key`
        is reused only if they match (a resumed sweep with other settings is an error).

        Left out: the label (it is in the key), the backend (records are reused whatever
        their backend; each stores the one it used) and, for a policy that is not an MPC,
        the MPC's own settings (form, its parameters, horizon, fallback, solver options).
        Numbers are compared as floats, NumPy values as Python values.
        """
        m = self.method
        skip = {"label", "backend"}
        if m.policy != "mpc":
            skip |= {"form", "form_kwargs", "horizon", "fallback"}
            if m.filter_form is None:
                skip.add("settings")
        if m.filter_form is None:
            skip |= {"filter_kwargs", "filter_horizon"}
        settings = {f.name: canonical(getattr(m, f.name)) for f in fields(m) if f.name not in skip}
        if "settings" in settings:  # records are reused whatever their backend
            settings["settings"] = canonical({k: v for k, v in m.settings if k != "backend"})
        return json.dumps([settings, canonical(self.max_steps)], sort_keys=True, default=str)


#: Worker-side cache: canonical key of (env id, env kwargs, method) -> (env, policy).
_CACHE: dict[str | bytes, tuple[gym.Env, Any]] = {}


def _cache_key(task: Task) -> str | bytes:
    """Hashable key of the (env, policy) pair of ``task``, also when env kwargs or the method's
    options hold lists or dicts: sorted JSON, or pickle bytes for values JSON cannot encode."""
    m = task.method
    parts = [task.env_id, task.env_kwargs, [getattr(m, f.name) for f in fields(m)]]
    try:
        return json.dumps(parts, sort_keys=True)
    except (TypeError, ValueError):
        return pickle.dumps(parts)


def _env_and_policy(task: Task) -> tuple[gym.Env, Any]:
    ck = _cache_key(task)
    if ck not in _CACHE:
        env = gym.make(task.env_id, **dict(task.env_kwargs))
        _CACHE[ck] = task.method.build(env)
    return _CACHE[ck]


def run_task(task: Task) -> dict[str, Any]:
    """Run one episode of a sweep and return its JSON-ready record (module-level for pools)."""
    env, policy = _env_and_policy(task)
    t0 = time.perf_counter()
    rec = run_episode(env, policy, task.seed, max_steps=task.max_steps)
    fields = {**rec.to_dict(), "error_kind": None}
    mpc = getattr(policy, "mpc", None) or getattr(getattr(env, "controller", None), "mpc", None)
    fields["backend"] = getattr(mpc, "backend", None) if mpc is not None else task.method.backend
    return _record(task, fields, time.perf_counter() - t0)


def _record(task: Task, fields: dict[str, Any], wall: float) -> dict[str, Any]:
    out = {
        "key": task.key,
        "config": task.config,
        "method": task.method.label,
        "env_id": task.env_id,
        **{k: v for k, v in task.env_kwargs},
        **fields,
        "wall_time": wall,
    }
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in out.items()}


@dataclass(frozen=True)
class SweepResult:
    """What :func:`sweep` returns.

    Attributes:
        records: one record per task, in task order (seed, grid point, method).
        path: the results file (or None).
        n_run: episodes run by this call.
        n_skipped: episodes found in the results file and not run again.
        wall_time: wall time of this call [s].
    """

    records: list[dict[str, Any]]
    path: Path | None
    n_run: int
    n_skipped: int
    wall_time: float
    tasks: list[Task] = field(default_factory=list, repr=False)


def sweep(
    env_id: str,
    methods: Sequence[Method | Mapping[str, Any] | str],
    *,
    grid: Mapping[str, Sequence[Any]] | None = None,
    seeds: Iterable[int] = range(10),
    env_kwargs: Mapping[str, Any] | None = None,
    out: str | os.PathLike | None = None,
    executor: str = "process",
    jobs: int | None = None,
    chunksize: int = 1,
    progress: bool = True,
    ray_address: str | None = None,
    max_steps: int | None = None,
    known_methods: Mapping[str, Method] | None = None,
    retry_errors: bool = False,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> SweepResult:
    """Run every method on every grid point for every seed (paired: same seeds for all).

    Args:
        env_id: a registered Gymnasium id.
        methods: :class:`Method` objects, mappings of their fields, or names in
            ``known_methods``.
        grid: env keyword -> values (a non-empty, non-string sequence without repeats, e.g.
            ``{"n_agents": [20, 30]}``); the sweep runs their Cartesian product (merged over
            ``env_kwargs``).  NumPy scalars and arrays, here and in ``env_kwargs``, are turned
            into plain Python values first, so task keys are the same from run to run.
        seeds: reset seeds (non-empty, distinct integers >= 0), the same for every method and
            grid point.
        out: JSON-lines results file; existing records of the same tasks (method label, env
            id and kwargs, seed) are not run again -- if they were made with the same method
            settings and ``max_steps``, else ValueError (also for a record that stores no
            settings: it cannot be checked).  Env kwargs and grid values must then be
            JSON-serialisable.  One sweep at a time may write it.
        executor, jobs, chunksize, progress, ray_address: see
            :func:`ocbf_gym.executors.run_tasks` (``"process"`` by default).
        max_steps: per-episode step cap, an integer >= 1 (default: the env's own).
        retry_errors: run again every episode recorded with an error; by default only
            those with an infrastructure error (``error_kind="infrastructure"``: a dead
            worker, a lost Ray task), keeping those that failed by themselves.
        on_record: called with each new record right after it is written.

    Raises:
        ValueError: for an unknown method name, duplicate labels, an unknown env id, a bad
            grid, bad or repeated seeds, a bad ``max_steps``, or (with ``out``) env kwargs
            that JSON cannot encode or stored records made with other settings; all before
            any episode runs.
        ResultsFileBusy: another sweep is writing ``out``.
    """
    t0 = time.perf_counter()
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id {env_id!r}")
    resolved = [resolve_method(m, known_methods) for m in methods]
    labels = [m.label for m in resolved]
    if len(set(labels)) != len(labels):
        raise ValueError(f"method labels must be unique, got {labels}")
    if not resolved:
        raise ValueError("a sweep needs at least one method")
    grid = _check_grid(grid)
    names = sorted(grid)
    combos = itertools.product(*(grid[n] for n in names))
    points = [dict(zip(names, combo, strict=True)) for combo in combos]
    seeds = _check_seeds(seeds)
    repeated = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if repeated:
        raise ValueError(f"seeds must be distinct, got {repeated} more than once")
    max_steps = _check_max_steps(max_steps)
    path = Path(out) if out is not None else None
    base = {str(k): plain(v) for k, v in dict(env_kwargs or {}).items()}
    if path is not None:
        for k, v in base.items():
            _check_json(f"env_kwargs[{k!r}]", v)
        for k, vals in grid.items():
            for v in vals:
                _check_json(f"grid[{k!r}] value", v)
    # seed-major order: a partial (interrupted) sweep covers every method and grid point
    tasks = [
        Task(env_id, freeze({**base, **pt}), m, s, max_steps)
        for s in seeds
        for pt in points
        for m in resolved
    ]
    writer = ResultsWriter(path) if path is not None else None
    new: dict[str, dict[str, Any]] = {}
    outcomes = None
    try:
        done = _reusable(writer.records() if writer else [], retry_errors)
        _check_settings(path, tasks, done)
        todo = [t for t in tasks if t.key not in done]
        n_skipped = len(tasks) - len(todo)
        outcomes = run_tasks(
            run_task,
            todo,
            executor=executor,
            jobs=jobs,
            chunksize=chunksize,
            progress=progress,
            desc="episodes",
            ray_address=ray_address,
        )
        for i, outcome in outcomes:
            task = todo[i]
            rec = _failure(task, outcome) if isinstance(outcome, TaskError) else outcome
            new[task.key] = rec
            if writer is not None:
                writer.append(rec)
            if on_record is not None:
                on_record(rec)
    finally:
        if outcomes is not None:
            outcomes.close()  # stop the workers (an interrupted sweep) before the file is free
        if writer is not None:
            writer.close()
    merged = {**done, **new}
    records = [merged[t.key] for t in tasks if t.key in merged]
    return SweepResult(records, path, len(new), n_skipped, time.perf_counter() - t0, tasks)


def _check_grid(grid: Mapping[str, Sequence[Any]] | None) -> dict[str, list[Any]]:
    """``grid`` with plain Python values; ValueError for a string, non-sequence, empty or
    repeating list of values."""
    out: dict[str, list[Any]] = {}
    for name, values in dict(grid or {}).items():
        if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
            raise ValueError(
                f"grid[{name!r}] must be a non-string sequence of values, got {values!r}"
                f" (for a single value write [{values!r}] or put it in env_kwargs)"
            )
        vals = [plain(v) for v in values]
        if not vals:
            raise ValueError(f"grid[{name!r}] must hold at least one value, got none")
        keys = [json.dumps(v, sort_keys=True, default=repr) for v in vals]
        counts = Counter(keys)
        first = {k: v for k, v in reversed(list(zip(keys, vals, strict=True)))}
        repeated = [first[k] for k in counts if counts[k] > 1]
        if repeated:
            raise ValueError(
                f"grid[{name!r}] must hold distinct values, got {repeated} more than once"
            )
        out[str(name)] = vals
    return out


def _check_json(name: str, value: Any) -> None:
    """ValueError naming ``name`` if JSON cannot encode ``value`` (a record of the file)."""
    try:
        json.dumps(value, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{name} must be JSON-serialisable to be written to a results file, got {value!r}"
            f" ({exc})"
        ) from exc


def _failure(task: Task, error: TaskError) -> dict[str, Any]:
    """The record of a task that failed with ``error`` (its message and kind)."""
    fields = {**EpisodeRecord.failed(task.seed, error.error).to_dict(), "error_kind": error.kind}
    return _record(task, fields, 0.0)


def _reusable(stored: Iterable[dict[str, Any]], retry_errors: bool) -> dict[str, dict[str, Any]]:
    """Key -> last stored record of that key, for the records a resume keeps: those without
    an error and, unless ``retry_errors``, those whose error is not an infrastructure error.
    An infrastructure error is run again because it says nothing about the method: keeping
    it would lose the episode.  An error record that does not say its kind (written before
    kinds were recorded) is kept, as it was then."""
    latest = {rec["key"]: rec for rec in stored}
    return {
        key: rec
        for key, rec in latest.items()
        if not rec.get("error") or (not retry_errors and rec.get("error_kind") != INFRASTRUCTURE)
    }


def _check_settings(path: Path | None, tasks: Sequence[Task], done: Mapping[str, Any]) -> None:
    """ValueError if a stored record to be reused was made with other settings than its task
    asks for, or stores none (then it cannot be checked)."""
    stale = [t for t in tasks if t.key in done and done[t.key].get("config") != t.config]
    if not stale:
        return
    t = stale[0]
    stored = done[t.key].get("config")
    what = "stored no settings" if stored is None else f"stored {stored}"
    raise ValueError(
        f"{path} holds {len(stale)} record(s) of these tasks made with other settings, e.g. "
        f"method {t.method.label!r}, seed {t.seed}: {what}, asked {t.config}; use another "
        "results file (out=) or a new method label"
    )


def summarize_by(
    records: Iterable[Mapping[str, Any]], keys: Sequence[str] = ("method",)
) -> dict[tuple, dict[str, Any]]:
    """:func:`~ocbf_gym.evaluation.episodes.summarize` of each group of records sharing
    ``keys`` (e.g. ("method", "n_agents")), groups in first-seen order."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    return {g: summarize(rs) for g, rs in groups.items()}
