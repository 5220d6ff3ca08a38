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

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from .checks import check_int

__all__ = [
    "ERROR_KINDS",
    "EXECUTORS",
    "INFRASTRUCTURE",
    "TASK",
    "TaskError",
    "default_jobs",
    "run_tasks",
]

#: Accepted values of ``run_tasks(executor=...)``.
EXECUTORS = ("serial", "process", "ray")

#: :attr:`TaskError.kind` of a task that raised or whose result cannot be sent back.
TASK = "task"
#: :attr:`TaskError.kind` of a task whose worker process died or that Ray lost.
INFRASTRUCTURE = "infrastructure"
#: Every :attr:`TaskError.kind`.
ERROR_KINDS = (TASK, INFRASTRUCTURE)


@dataclass(frozen=True)
class TaskError:
    """What a failed task returns instead of its result.

    Attributes:
        error: ``"ExceptionType: message"``.
        traceback: the formatted traceback.
        kind: :data:`TASK` if the task failed by itself (it raised, or its result cannot be
            pickled): running it again gives the same error; :data:`INFRASTRUCTURE` if the
            process running it died (a crash in compiled code, the OOM killer) or Ray lost it:
            running it again may succeed.
    """

    error: str
    traceback: str
    kind: str = TASK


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
        return TaskError(f"{type(exc).__name__}: {exc}", traceback.format_exc(), TASK)


def _call_chunk(fn: Callable[[Any], Any], chunk: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
    return [(i, _call(fn, item)) for i, item in chunk]


_STARTED = None  # in a pool worker: shared flags, one per chunk, set when it starts

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
_WATCHDOG_PERIOD = 1.0  # [s] between two checks of the parent where prctl is unavailable


def _init_worker(started, owner: int) -> None:
    """Pool worker start-up: the chunks' start flags, and an exit when ``owner`` (the pid of
    the process running :func:`run_tasks`) dies."""
    global _STARTED
    _STARTED = started
    _exit_with_parent(owner)


def _exit_with_parent(owner: int) -> None:
    """Make this worker exit as soon as its parent dies, so that a killed sweep leaves no
    workers running its tasks for nobody.

    Linux: the kernel sends SIGKILL when the parent dies (``PR_SET_PDEATHSIG``; a worker holds
    no state worth a clean-up: records are written by the parent).  Other POSIX systems: a
    daemon thread checks every :data:`_WATCHDOG_PERIOD` seconds whether this process was
    re-parented.  Windows: nothing (no re-parenting to watch; ``os.kill(pid, 0)`` would send
    CTRL_C_EVENT there).  If ``owner`` died before this ran, exit at once.  On Linux the
    parent is the *thread* that started the worker: :func:`run_tasks` starts its workers in
    the thread that iterates it, which must live as long as the iteration.
    """
    if sys.platform == "win32":
        return
    parent = os.getppid()
    if not (sys.platform.startswith("linux") and _set_parent_death_signal()):
        threading.Thread(target=_watch_parent, args=(parent, owner), daemon=True).start()
    if not _alive(owner):
        os._exit(1)


def _set_parent_death_signal() -> bool:
    """``prctl(PR_SET_PDEATHSIG, SIGKILL)`` through ctypes; False where it is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        args = (_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        return libc.prctl(*(ctypes.c_ulong(a) for a in args)) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int, owner: int) -> None:
    while True:
        time.sleep(_WATCHDOG_PERIOD)
        if os.getppid() != parent or not _alive(owner):
            os._exit(1)


def _alive(pid: int) -> bool:
    """``pid`` exists (POSIX ``kill(pid, 0)``; a process of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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


def _chunk_error(chunk, exc: BaseException, kind: str) -> list[tuple[int, TaskError]]:
    """A :class:`TaskError` of ``kind`` for every item of ``chunk``, from ``exc``."""
    msg = f"{type(exc).__name__}: {exc}"
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return [(i, TaskError(msg, tb, kind)) for i, _ in chunk]


def _flat(chunks: list[list[tuple[int, Any]]]) -> list[tuple[int, Any]]:
    return sorted((pair for c in chunks for pair in c), key=lambda pair: pair[0])


@dataclass(frozen=True)
class _Broken:
    """What a pool round left to run again.

    Attributes:
        waiting: chunks that had not started when a worker died (innocent).
        suspects: chunks that had started but not finished then (the killer is among them;
            the others died with the pool).
        refused: chunks of several items whose results could not be sent back (one item's
            result cannot be pickled).
    """

    waiting: list[list[tuple[int, Any]]]
    suspects: list[list[tuple[int, Any]]]
    refused: list[list[tuple[int, Any]]]


def _run_pool(fn, indexed, jobs, chunksize) -> Iterator[tuple[int, Any]]:
    """Chunks on a process pool; what a round leaves (:class:`_Broken`) runs again so that only
    the task that kills a worker, or whose own result cannot be sent back, fails.

    Started chunks run again one item at a time on one worker (a death there has exactly one
    suspect, which runs once more in a process of its own); chunks not started go to a new
    pool of ``jobs`` workers; refused chunks run again with one item per chunk.
    """
    todo = _chunks(indexed, chunksize)
    while todo:
        left = yield from _pool_round(fn, todo, jobs)
        if left is None:
            return
        if left.refused:
            yield from _run_pool(fn, _flat(left.refused), jobs, 1)
        suspects = _flat(left.suspects)
        if len(suspects) == 1:
            yield _run_alone(fn, suspects[0])
        elif suspects:
            yield from _run_pool(fn, suspects, 1, 1)
        todo = left.waiting


def _run_alone(fn, pair: tuple[int, Any]) -> tuple[int, Any]:
    """``(index, fn(item))`` in a process of its own: a death there is the task's."""
    ctx = multiprocessing.get_context()
    solo = ProcessPoolExecutor(1, ctx, initializer=_init_worker, initargs=(None, os.getpid()))
    with solo:
        try:
            return solo.submit(_call_chunk, fn, [pair]).result()[0]
        except BrokenProcessPool as exc:
            return _chunk_error([pair], exc, INFRASTRUCTURE)[0]
        except Exception as exc:  # an unpicklable result: the task's own failure
            return _chunk_error([pair], exc, TASK)[0]


def _pool_round(fn, chunks, jobs):
    """One pool over ``chunks``; returns None, or :class:`_Broken` when something is left to
    run again.  If a worker died before any chunk started (nothing to suspect, so a new pool
    could fail the same way forever), the unfinished chunks fail as infrastructure errors."""
    ctx = multiprocessing.get_context()
    started = ctx.Array("b", len(chunks), lock=False)
    pool = ProcessPoolExecutor(
        max_workers=min(jobs, len(chunks)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(started, os.getpid()),
    )
    unfinished = []  # chunks the pool failed because a worker died (not necessarily theirs)
    refused = []
    try:
        futures = {}
        for cid, c in enumerate(chunks):
            try:
                futures[pool.submit(_call_chunk_reported, fn, cid, c)] = c
            except BrokenProcessPool:  # a worker died while the chunks were being queued
                unfinished.append(c)
        for fut in as_completed(futures):
            chunk = futures[fut]
            try:
                results = fut.result()
            except BrokenProcessPool:
                unfinished.append(chunk)
                continue
            except Exception as exc:  # an unpicklable result: data, not a crash
                if len(chunk) > 1:
                    refused.append(chunk)
                    continue
                results = _chunk_error(chunk, exc, TASK)
            yield from results
    finally:
        # an early exit (the caller stopped iterating) must not wait for the queued tasks
        pool.shutdown(wait=True, cancel_futures=True)
    if not unfinished and not refused:
        return None
    began = {chunks[cid][0][0] for cid in range(len(chunks)) if started[cid]}
    if unfinished and not began:
        exc = BrokenProcessPool("a worker process died before any task started")
        for chunk in unfinished:
            yield from _chunk_error(chunk, exc, INFRASTRUCTURE)
        unfinished = []
    unfinished.sort(key=lambda c: c[0][0])
    suspects = [c for c in unfinished if c[0][0] in began]
    waiting = [c for c in unfinished if c[0][0] not in began]
    return _Broken(waiting, suspects, refused)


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
                    if len(chunk) > 1:  # item by item, next: only the culprit fails
                        waiting[:0] = [[pair] for pair in chunk]
                        continue
                    results = _chunk_error(chunk, exc, _ray_error_kind(ray, exc))
                yield from results
    finally:
        for ref in pending:  # an early exit cancels what is still running
            ray.cancel(ref)


def _ray_error_kind(ray, exc: BaseException) -> str:
    """:data:`TASK` for an error raised inside the task (``fn``'s own exceptions are caught
    there, so this is its result failing to serialise), else :data:`INFRASTRUCTURE` (a dead
    worker or node, a lost object, a cancelled task)."""
    return TASK if isinstance(exc, ray.exceptions.RayTaskError) else INFRASTRUCTURE
