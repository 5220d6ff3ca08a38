"""Run many independent tasks serially, in a local process pool, or on Ray.

One small interface serves the feasibility maps (thousands of one-step solves) and the episode
sweeps (thousands of closed-loop episodes)::

    for index, outcome in run_tasks(fn, items, executor="process", jobs=2, desc="episodes"):
        ...   # outcome is fn(items[index]) or a TaskError if fn raised

Results arrive as they complete (not in order), so a caller can append each to a results file
at once.  ``fn`` must be a picklable, module-level function for the process pool and for Ray.
An exception inside ``fn`` never stops the run: it comes back as a :class:`TaskError` carrying
its message and traceback.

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

import multiprocessing
import os
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from .checks import check_int

__all__ = ["EXECUTORS", "TaskError", "default_jobs", "run_tasks"]

#: Accepted values of ``run_tasks(executor=...)``.
EXECUTORS = ("serial", "process", "ray")


@dataclass(frozen=True)
class TaskError:
    """What a task that raised returns instead of its result."""

    error: str
    traceback: str


def default_jobs() -> int:
    """Worker count when none is given: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _call(fn: Callable[[Any], Any], item: Any) -> Any:
    try:
        return fn(item)
    except Exception as exc:  # a failing task is data, not a crash of the sweep
        return TaskError(f"{type(exc).__name__}: {exc}", traceback.format_exc())


def _call_chunk(fn: Callable[[Any], Any], chunk: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
    return [(i, _call(fn, item)) for i, item in chunk]


_STARTED = None  # in a pool worker: shared flags, one per chunk, set when it starts


def _init_worker(started) -> None:
    global _STARTED
    _STARTED = started


def _call_chunk_reported(fn, cid: int, chunk: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
    if _STARTED is not None:
        _STARTED[cid] = 1  # before running it (lock-free: a dying worker cannot block others)
    return _call_chunk(fn, chunk)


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
    back as a :class:`TaskError`; the other tasks go on (with ``"process"``, a dead worker
    breaks the pool: of the chunks unfinished at that moment, those that had started run
    again each in a process of its own, the others on a new pool, so only the chunk that
    kills its worker fails).  Leaving the iteration early cancels
    the tasks not started yet.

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
            gen = ((i, _call(fn, item)) for i, item in indexed)
        elif executor == "process":
            gen = _run_pool(fn, indexed, jobs, chunksize)
        else:
            gen = _run_ray(fn, indexed, jobs, chunksize, ray_address)
        for pair in gen:
            if bar is not None:
                bar.update(1)
            yield pair
    finally:
        if bar is not None:
            bar.close()


def _chunks(indexed: Sequence[tuple[int, Any]], size: int) -> list[list[tuple[int, Any]]]:
    return [list(indexed[i : i + size]) for i in range(0, len(indexed), size)]


def _chunk_error(chunk, exc: BaseException) -> list[tuple[int, TaskError]]:
    msg = f"{type(exc).__name__}: {exc}"
    return [(i, TaskError(msg, traceback.format_exc())) for i, _ in chunk]


def _run_pool(fn, indexed, jobs, chunksize) -> Iterator[tuple[int, Any]]:
    """Chunks on a process pool; after a worker died, the chunks it left unfinished run again:
    those that had started (the killer among them) each in a process of its own, the others
    on a new pool of ``jobs`` workers (which can break again, and is handled the same way)."""
    todo = _chunks(indexed, chunksize)
    while todo:
        broken = yield from _pool_round(fn, todo, jobs)
        if not broken:
            return
        todo, suspects = broken
        for chunk in suspects:
            with ProcessPoolExecutor(max_workers=1) as solo:
                try:
                    results = solo.submit(_call_chunk, fn, chunk).result()
                except Exception as exc:
                    results = _chunk_error(chunk, exc)
            yield from results


def _pool_round(fn, chunks, jobs):
    """One pool over ``chunks``; returns None, or (not started, started but unfinished)
    chunks when a worker died and broke the pool."""
    ctx = multiprocessing.get_context()
    started = ctx.Array("b", len(chunks), lock=False)
    pool = ProcessPoolExecutor(
        max_workers=min(jobs, len(chunks)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(started,),
    )
    unfinished = []  # chunks the pool failed because a worker died (not necessarily theirs)
    try:
        futures = {}
        for cid, c in enumerate(chunks):
            try:
                futures[pool.submit(_call_chunk_reported, fn, cid, c)] = c
            except BrokenProcessPool:  # a worker died while the chunks were being queued
                unfinished.append(c)
        for fut in as_completed(futures):
            try:
                results = fut.result()
            except BrokenProcessPool:
                unfinished.append(futures[fut])
                continue
            except Exception as exc:  # an unpicklable result: data, not a crash
                results = _chunk_error(futures[fut], exc)
            yield from results
    finally:
        # an early exit (the caller stopped iterating) must not wait for the queued tasks
        pool.shutdown(wait=True, cancel_futures=True)
    if not unfinished:
        return None
    began = {chunks[cid][0][0] for cid in range(len(chunks)) if started[cid]}
    unfinished.sort(key=lambda c: c[0][0])
    suspects = [c for c in unfinished if c[0][0] in began]
    rest = [c for c in unfinished if c[0][0] not in began]
    return rest, suspects


def _run_ray(fn, indexed, jobs, chunksize, address) -> Iterator[tuple[int, Any]]:
    if not indexed:
        return
    try:
        import ray
    except ImportError as exc:
        raise ImportError("executor='ray' needs Ray: pip install 'ocbf_gym[ray]'") from exc
    if not ray.is_initialized():
        ray.init(
            address=address, ignore_reinit_error=True, log_to_driver=False, include_dashboard=False
        )
    if jobs is None:  # every CPU of the cluster (``ray_address``), not just this machine's
        jobs = max(1, int(ray.cluster_resources().get("CPU", default_jobs())))
    remote = ray.remote(_call_chunk)
    waiting = _chunks(indexed, chunksize)
    pending: list = []
    chunk_of: dict = {}
    try:
        while waiting or pending:
            while waiting and len(pending) < jobs:  # at most ``jobs`` chunks in flight
                chunk = waiting.pop(0)
                ref = remote.remote(fn, chunk)
                chunk_of[ref] = chunk
                pending.append(ref)
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                chunk = chunk_of.pop(ref)
                try:
                    results = ray.get(ref)
                except Exception as exc:  # unpicklable result, dead worker: data, not a crash
                    results = _chunk_error(chunk, exc)
                yield from results
    finally:
        for ref in pending:  # an early exit cancels what is still running
            ray.cancel(ref)
