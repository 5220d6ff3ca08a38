"""ocbf_gym.executors.run_tasks: eager argument checks, failures as data, early exit."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from ocbf_gym.executors import TaskError, run_tasks


def _square(x):
    return x * x


def _unpicklable(x):
    return lambda: x  # cannot be sent back from a worker process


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
