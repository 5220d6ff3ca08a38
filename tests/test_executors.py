"""ocbf_gym.executors.run_tasks: eager argument checks, failures as data, early exit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ocbf_gym.executors import INFRASTRUCTURE, TASK, TaskError, run_tasks

_TEST_PROCESS = os.getpid()  # the killer tasks below must never run in it
_REPO = str(Path(__file__).resolve().parents[1])  # subprocesses import this checkout's package


def _square(x):
    return x * x


def _unpicklable(x):
    return lambda: x  # cannot be sent back from a worker process


def _die_on_3(x):
    if x == 3:
        os._exit(3)  # the worker process dies (e.g. a crash in compiled code)
    return x * x


def _die_on_1_4_7(x):
    if x in (1, 4, 7):
        if os.getpid() == _TEST_PROCESS:
            raise RuntimeError("a killer task ran in the test process")
        os._exit(3)
    return x * x


def _raise_on_2(x):
    if x == 2:
        raise ValueError("bad item 2")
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
    """One dead worker fails only its own task: the tasks unfinished when it died run again
    (the suspects one at a time), the others on a new pool."""
    out = dict(run_tasks(_die_on_3, range(8), executor="process", jobs=2, progress=False))
    assert sorted(out) == list(range(8))
    assert isinstance(out[3], TaskError) and "terminated abruptly" in out[3].error
    assert out[3].kind == INFRASTRUCTURE
    assert {i: v for i, v in out.items() if i != 3} == {i: i * i for i in range(8) if i != 3}


@pytest.mark.parametrize("chunksize", [1, 3])
def test_dead_workers_fail_only_their_own_tasks_whatever_the_chunksize(chunksize):
    """Each chunk of three holds one killer: its two innocent tasks must still succeed."""
    out = dict(
        run_tasks(
            _die_on_1_4_7, range(9), executor="process", jobs=2, chunksize=chunksize, progress=False
        )
    )
    assert sorted(out) == list(range(9))
    failed = sorted(i for i, r in out.items() if isinstance(r, TaskError))
    assert failed == [1, 4, 7]
    assert all(out[i].kind == INFRASTRUCTURE for i in failed)
    assert {i: v for i, v in out.items() if i not in failed} == {
        i: i * i for i in range(9) if i not in failed
    }


@pytest.mark.parametrize(("executor", "chunksize"), [("serial", 1), ("process", 2)])
def test_a_task_that_raises_is_an_error_of_kind_task(executor, chunksize):
    out = dict(
        run_tasks(
            _raise_on_2, range(4), executor=executor, jobs=2, chunksize=chunksize, progress=False
        )
    )
    assert isinstance(out[2], TaskError) and out[2].kind == TASK
    assert out[2].error == "ValueError: bad item 2"
    assert {i: v for i, v in out.items() if i != 2} == {0: 0, 1: 1, 3: 9}


def test_an_unpicklable_result_fails_only_its_own_task_in_a_chunk():
    out = dict(run_tasks(_lock_on_2, range(4), executor="process", jobs=2, chunksize=2,
                         progress=False))  # fmt: skip
    assert isinstance(out[2], TaskError) and out[2].kind == TASK
    assert {k: v for k, v in out.items() if k != 2} == {0: 0, 1: 1, 3: 3}


_ORPHAN_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from ocbf_gym.executors import run_tasks

    def nap(folder):
        Path(folder, f"{os.getpid()}.pid").touch()
        time.sleep(60)

    if __name__ == "__main__":
        for _ in run_tasks(nap, [sys.argv[1]] * 2, executor="process", jobs=2, progress=False):
            pass
    """
)


def _running(pid: int) -> bool:
    """``pid`` exists and is not a zombie (a killed process nobody reaped yet)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_pool_workers_exit_when_their_parent_is_killed(tmp_path):
    script = tmp_path / "orphans.py"
    script.write_text(_ORPHAN_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([_REPO, os.environ.get("PYTHONPATH", "")])}
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    pids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(pids) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.05)
            pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert len(pids) == 2, "the two workers did not start"
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10
        while any(_running(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in pids if _running(p)], "workers outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for p in pids:  # the workers this test started, if they survived
            if _running(p):
                os.kill(p, signal.SIGKILL)


def _lock_on_2(x):
    import threading

    return threading.Lock() if x == 2 else x  # a lock cannot be sent back, not even by Ray


def _die_on_5(item):
    caller, x = item  # a Ray worker imports this module afresh: the caller's pid comes along
    if x == 5 and os.getpid() != caller:
        os._exit(3)  # the Ray worker dies
    return x


def test_ray_unpicklable_result_is_a_task_error():
    """On Ray an unpicklable result is the task's own error and does not abort the run; a
    failed chunk does not take its innocent items with it; a dead worker is an
    infrastructure error."""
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
        chunked = dict(run_tasks(_lock_on_2, range(6), executor="ray", chunksize=2,
                                 progress=False))  # fmt: skip
        died = dict(run_tasks(_die_on_5, [(os.getpid(), 5)], executor="ray", progress=False))
    finally:
        ray.shutdown()
    assert sorted(out) == [0, 1, 2, 3] and isinstance(out[2], TaskError)
    assert out[2].kind == TASK
    assert {k: v for k, v in out.items() if k != 2} == {0: 0, 1: 1, 3: 3}
    # a chunk that fails as a whole runs again item by item: only the culprit fails
    assert isinstance(chunked[2], TaskError) and chunked[2].kind == TASK
    assert {k: v for k, v in chunked.items() if k != 2} == {0: 0, 1: 1, 3: 3, 4: 4, 5: 5}
    assert isinstance(died[0], TaskError) and died[0].kind == INFRASTRUCTURE
