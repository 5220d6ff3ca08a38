"""Ray: chunks as remote tasks, at most ``jobs`` in flight, on a local or a joined cluster."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from .tasks import INFRASTRUCTURE, TASK, call_chunk, chunk_error, chunks, default_jobs

__all__ = ["run_ray"]


def run_ray(fn, indexed, jobs, chunksize, address) -> Iterator[tuple[int, Any]]:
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
    remote = ray.remote(call_chunk)
    waiting = chunks(indexed, chunksize)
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
                    results = chunk_error(chunk, exc, _ray_error_kind(ray, exc))
                yield from results
    finally:
        for ref in pending:  # an early exit cancels what is still running
            ray.cancel(ref)


def _ray_error_kind(ray, exc: BaseException) -> str:
    """:data:`TASK` for an error raised inside the task (``fn``'s own exceptions are caught
    there, so this is its result failing to serialise), else :data:`INFRASTRUCTURE` (a dead
    worker or node, a lost object, a cancelled task)."""
    return TASK if isinstance(exc, ray.exceptions.RayTaskError) else INFRASTRUCTURE
