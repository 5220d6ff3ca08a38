"""The local process pool: chunks on workers that exit with their parent, and re-runs that
fail only the task that kills a worker."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from .tasks import INFRASTRUCTURE, TASK, call_chunk, chunk_error, chunks, flat

__all__ = ["run_pool"]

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
    return call_chunk(fn, chunk)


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


def run_pool(fn, indexed, jobs, chunksize) -> Iterator[tuple[int, Any]]:
    """Chunks on a process pool; what a round leaves (:class:`_Broken`) runs again so that only
    the task that kills a worker, or whose own result cannot be sent back, fails.

    Started chunks run again one item at a time on one worker (a death there has exactly one
    suspect, which runs once more in a process of its own); chunks not started go to a new
    pool of ``jobs`` workers; refused chunks run again with one item per chunk.
    """
    todo = chunks(indexed, chunksize)
    while todo:
        left = yield from _pool_round(fn, todo, jobs)
        if left is None:
            return
        if left.refused:
            yield from run_pool(fn, flat(left.refused), jobs, 1)
        suspects = flat(left.suspects)
        if len(suspects) == 1:
            yield _run_alone(fn, suspects[0])
        elif suspects:
            yield from run_pool(fn, suspects, 1, 1)
        todo = left.waiting


def _run_alone(fn, pair: tuple[int, Any]) -> tuple[int, Any]:
    """``(index, fn(item))`` in a process of its own: a death there is the task's."""
    ctx = multiprocessing.get_context()
    solo = ProcessPoolExecutor(1, ctx, initializer=_init_worker, initargs=(None, os.getpid()))
    with solo:
        try:
            return solo.submit(call_chunk, fn, [pair]).result()[0]
        except BrokenProcessPool as exc:
            return chunk_error([pair], exc, INFRASTRUCTURE)[0]
        except Exception as exc:  # an unpicklable result: the task's own failure
            return chunk_error([pair], exc, TASK)[0]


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
                results = chunk_error(chunk, exc, TASK)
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
            yield from chunk_error(chunk, exc, INFRASTRUCTURE)
        unfinished = []
    unfinished.sort(key=lambda c: c[0][0])
    suspects = [c for c in unfinished if c[0][0] in began]
    waiting = [c for c in unfinished if c[0][0] not in began]
    return _Broken(waiting, suspects, refused)
