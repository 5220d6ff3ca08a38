"""Run many independent tasks serially, in a local process pool, or on Ray.

One small interface serves the feasibility maps (thousands of one-step solves) and the episode
sweeps (thousands of closed-loop episodes)::

    for index, outcome in run_tasks(fn, items, executor="process", jobs=2, desc="episodes"):
        ...   # outcome is fn(items[index]) or a TaskError if fn raised

Results arrive as they complete (not in order), so a caller can append each to a results file
at once.  ``fn`` must be a picklable, module-level function for the process pool and for Ray.
An exception inside ``fn`` never stops the run: it comes back as a :class:`TaskError` carrying
its message and traceback.  A :class:`TaskError` says whose fault it is (:attr:`TaskError.kind`):
the task's own (:data:`TASK`: it would fail again) or the machinery's (:data:`INFRASTRUCTURE`:
its worker died or Ray lost it, so running it again may succeed).  Only a task's own failure
or its own worker's death fails it: a chunk that fails as a whole runs again item by item.

Pool workers exit when the process that started them dies, so a killed sweep leaves no
orphans (Linux: ``prctl(PR_SET_PDEATHSIG)``; other POSIX systems: a watchdog thread).

Executors:

``"serial"``
    in this process, in order (for debugging and for tiny runs);
``"process"`` (default)
    a ``concurrent.futures.ProcessPoolExecutor`` with ``jobs`` workers (default: every core),
    items sent in chunks of ``chunksize`` to amortise the inter-process overhead;
``"ray"``
    Ray remote tasks (extra ``ray``).  ``ray_address`` is passed to ``ray.init`` (None starts a
    local Ray; ``"auto"`` or ``"ray://host:10001"`` joins a cluster), so the same sweep runs on
    one machine or many.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from ..checks import check_int
from .tasks import (
    ERROR_KINDS,
    EXECUTORS,
    INFRASTRUCTURE,
    TASK,
    TaskError,
    call,
    default_jobs,
)

__all__ = [
    "ERROR_KINDS",
    "EXECUTORS",
    "INFRASTRUCTURE",
    "TASK",
    "TaskError",
    "default_jobs",
    "run_tasks",
]


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # progress bars are optional (extra "progress")
        return None
    return tqdm(total=total, desc=desc, unit="task", dynamic_ncols=True)


def run_tasks(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    executor: str = "process",
    jobs: int | None = None,
    chunksize: int = 1,
    progress: bool = True,
    desc: str = "",
    ray_address: str | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(index, fn(items[index]))`` as tasks complete.

    Args:
        fn: the task; module-level (picklable) for ``"process"`` and ``"ray"``.
        items: task inputs.
        executor: one of :data:`EXECUTORS`.
        jobs: worker processes (default :func:`default_jobs`); ``jobs=1`` with ``"process"``
            runs serially in this process (no pool start-up cost).  With ``"ray"`` it bounds
            the chunks in flight (default: the CPUs of the Ray cluster joined).
        chunksize: items per inter-process message.
        progress: show a tqdm bar (tasks done, rate, time left) when tqdm is installed.
        desc: label of the bar.
        ray_address: address for ``ray.init`` (executor ``"ray"`` only).

    A task that raises, returns what cannot be sent back, or whose worker process dies comes
    back as a :class:`TaskError` (with its :attr:`~TaskError.kind`); the other tasks go on,
    whatever the chunk they share.  With ``"process"`` a dead worker breaks the pool: of the
    tasks unfinished at that moment, those whose chunk had started run again one at a time
    on a single worker (so the next death names its task, which then runs once more alone),
    the others on a new pool; a chunk whose results cannot be sent back, or (Ray) that fails
    as a whole, runs again item by item.  Leaving the iteration early cancels the tasks not
    started yet.

    Raises:
        ValueError: for an unknown executor or a bad ``jobs``/``chunksize`` (at the call, not
            at the first ``next``).
        ImportError: for ``"ray"`` without Ray installed (names the extra).
    """
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; expected one of {EXECUTORS}")
    if jobs is not None:
        jobs = check_int("jobs", jobs, 1)
    elif executor != "ray":  # Ray: the cluster's CPUs, known once it is joined
        jobs = default_jobs()
    chunksize = check_int("chunksize", chunksize, 1)
    indexed: Sequence[tuple[int, Any]] = list(enumerate(items))
    return _iterate(fn, indexed, executor, jobs, chunksize, progress, desc, ray_address)


def _iterate(fn, indexed, executor, jobs, chunksize, progress, desc, ray_address):
    bar = _progress(len(indexed), desc, progress)
    try:
        if executor == "serial" or (executor == "process" and jobs == 1):
            gen = ((i, call(fn, item)) for i, item in indexed)
        elif executor == "process":
            from .pool import run_pool

            gen = run_pool(fn, indexed, jobs, chunksize)
        else:
            from .ray_cluster import run_ray

            gen = run_ray(fn, indexed, jobs, chunksize, ray_address)
        for pair in gen:
            if bar is not None:
                bar.update(1)
            yield pair
    finally:
        if bar is not None:
            bar.close()
