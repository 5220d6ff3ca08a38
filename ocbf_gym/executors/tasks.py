"""Tasks and their failures: :class:`TaskError` and how a task or a chunk of them is called."""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["ERROR_KINDS", "EXECUTORS", "INFRASTRUCTURE", "TASK", "TaskError", "default_jobs"]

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


def call(fn: Callable[[Any], Any], item: Any) -> Any:
    try:
        return fn(item)
    except Exception as exc:  # a failing task is data, not a crash of the sweep
        return TaskError(f"{type(exc).__name__}: {exc}", traceback.format_exc(), TASK)


def call_chunk(fn: Callable[[Any], Any], chunk: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
    return [(i, call(fn, item)) for i, item in chunk]


def chunks(indexed: Sequence[tuple[int, Any]], size: int) -> list[list[tuple[int, Any]]]:
    return [list(indexed[i : i + size]) for i in range(0, len(indexed), size)]


def chunk_error(chunk, exc: BaseException, kind: str) -> list[tuple[int, TaskError]]:
    """A :class:`TaskError` of ``kind`` for every item of ``chunk``, from ``exc``."""
    msg = f"{type(exc).__name__}: {exc}"
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return [(i, TaskError(msg, tb, kind)) for i, _ in chunk]


def flat(chunks: list[list[tuple[int, Any]]]) -> list[tuple[int, Any]]:
    return sorted((pair for c in chunks for pair in c), key=lambda pair: pair[0])
