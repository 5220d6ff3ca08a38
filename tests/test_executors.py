"""ocbf_gym.executors.run_tasks: eager argument checks, failures as data, early exit."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from ocbf_gym.executors import TaskError, run_tasks


def _square(x):
    return x * x


def _unpicklable(x):
    return lambda: x  # cannot be sent back from a worker process


def _die_on_3(x):
    if x == 3:
        os._exit(3)  # the worker process dies (e.g. a crash in compiled code)
    return x * x


def _touch_and_sleep(item):
    folder, i = item
    Path(folder, f"{i}.started").touch()
    time.sleep(0.3)
    return i


@pytest.mark.parametrize(
    "kwargs",
    [
        {"jobs": 0},
        {"jobs": float("inf")},
        {"jobs": float("nan")},
        {"jobs": True},
        {"chunksize": None},
        {"chunksize": float("inf")},
        {"executor": "threads"},
    ],
)
def test_bad_arguments_raise_at_the_call(kwargs):
    with pytest.raises(ValueError):
        run_tasks(_square, [1, 2], **{"executor": "serial", **kwargs})  # no next() needed


def test_unpicklable_result_is_a_task_error_in_process_mode():
    out = dict(run_tasks(_unpicklable, [1, 2, 3], executor="process", jobs=2, progress=False))
    assert sorted(out) == [0, 1, 2]
    assert all(isinstance(r, TaskError) for r in out.values())
    serial = dict(run_tasks(_square, [1, 2, 3], executor="process", jobs=2, progress=False))
    assert serial == {0: 1, 1: 4, 2: 9}


def test_leaving_early_cancels_the_queued_tasks(tmp_path):
    items = [(str(tmp_path), i) for i in range(12)]
    gen = run_tasks(_touch_and_sleep, items, executor="process", jobs=2, progress=False)
    next(gen)
    gen.close()  # the caller stops iterating: queued tasks must not start
    assert len(list(tmp_path.glob("*.started"))) < len(items)


def test_a_dead_worker_fails_only_its_own_task():
    """Found in review: one dead worker broke the pool and every remaining task came back as a
    TaskError; now the unfinished tasks run again, each in a process of its own."""
    out = dict(run_tasks(_die_on_3, range(8), executor="process", jobs=2, progress=False))
    assert sorted(out) == list(range(8))
    assert isinstance(out[3], TaskError) and "terminated abruptly" in out[3].error
    assert {i: v for i, v in out.items() if i != 3} == {i: i * i for i in range(8) if i != 3}


def _lock_on_2(x):
    import threading

    return threading.Lock() if x == 2 else x  # a lock cannot be sent back, not even by Ray


def test_ray_unpicklable_result_is_a_task_error():
    """Found in review: ray.get raised and aborted the whole run."""
    ray = pytest.importorskip("ray")
    ray.shutdown()  # workers must import this test module: put its folder on their path
    here = str(Path(__file__).resolve().parent)
    ray.init(
        num_cpus=2,
        runtime_env={"env_vars": {"PYTHONPATH": here}},
        log_to_driver=False,
        include_dashboard=False,
    )
    try:
        out = dict(run_tasks(_lock_on_2, [0, 1, 2, 3], executor="ray", progress=False))
    finally:
        ray.shutdown()
    assert sorted(out) == [0, 1, 2, 3] and isinstance(out[2], TaskError)
    assert {k: v for k, v in out.items() if k != 2} == {0: 0, 1: 1, 3: 3}
