"""ocbf_gym.evaluation.sweep and its results file: one writer at a time, bad lines skipped and
compacted, no record reused without its settings, infrastructure errors run again."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import pytest

from ocbf_gym.evaluation import Method, load_results, sweep
from ocbf_gym.evaluation.sweep import ResultsFileBusy

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

CARTPOLE = "CartPole-v1"  # short random episodes, and an MPC method fails on it by itself
RANDOM = Method("random", policy="random")
MPC_ON_CARTPOLE = Method("mpc-on-cartpole", "dcbf")  # no control_spec(): its build raises
SERIAL = dict(executor="serial", progress=False)

_sweep_mod = importlib.import_module("ocbf_gym.evaluation.sweep")
_RUN_TASK = _sweep_mod.run_task
_TEST_PROCESS = os.getpid()
_REPO = str(Path(__file__).resolve().parents[1])  # subprocesses import this checkout's package


def _run_or_die(task):
    """:func:`run_task`, except that the worker dies on the random method's seeds 1 and 3."""
    if task.method.label == "random" and task.seed in (1, 3):
        if os.getpid() == _TEST_PROCESS:
            raise RuntimeError("a killer task ran in the test process")
        os._exit(9)
    return _RUN_TASK(task)


def _keys(path) -> list[str]:
    return [r["key"] for r in load_results(path)]


# ------------------------------------------------------------------ one writer at a time
_HOLDER = textwrap.dedent(
    """
    import sys, time
    from ocbf_gym.evaluation import Method, sweep

    sweep("CartPole-v1", [Method("random", policy="random")], seeds=range(3), out=sys.argv[1],
          executor="serial", progress=False, on_record=lambda rec: time.sleep(60))
    """
)


def test_a_second_sweep_on_a_file_in_use_is_refused(tmp_path):
    out = tmp_path / "r.jsonl"
    script = tmp_path / "holder.py"
    script.write_text(_HOLDER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([_REPO, os.environ.get("PYTHONPATH", "")])}
    holder = subprocess.Popen([sys.executable, str(script), str(out)], env=env)
    try:
        deadline = time.monotonic() + 60
        while not (out.exists() and out.read_text().endswith("\n")) and holder.poll() is None:
            assert time.monotonic() < deadline, "the first sweep wrote no record"
            time.sleep(0.05)
        with pytest.raises(
            ResultsFileBusy, match=rf"in use by another sweep \(process {holder.pid}"
        ):
            sweep(CARTPOLE, [RANDOM], seeds=range(3), out=out, **SERIAL)
        assert len(_keys(out)) == 1  # the refused sweep wrote nothing
    finally:
        holder.kill()
        holder.wait()
    again = sweep(CARTPOLE, [RANDOM], seeds=range(3), out=out, **SERIAL)  # the lock died with it
    assert (again.n_skipped, again.n_run) == (1, 2)
    keys = _keys(out)
    assert len(keys) == len(set(keys)) == 3


def test_a_sweep_inside_a_sweep_on_the_same_file_is_refused(tmp_path):
    out = tmp_path / "r.jsonl"
    refused = []

    def nested(rec):
        with pytest.raises(ResultsFileBusy) as info:
            sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, **SERIAL)
        refused.append(str(info.value))

    sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, on_record=nested, **SERIAL)
    assert len(refused) == 2 and f"process {os.getpid()}" in refused[0]
    keys = _keys(out)
    assert len(keys) == len(set(keys)) == 2


@pytest.mark.skipif(fcntl is None, reason="needs fcntl.flock")
def test_each_record_is_appended_under_the_files_lock_and_flushed(tmp_path):
    out = tmp_path / "r.jsonl"
    out.touch()
    on_disk = []
    kwargs = dict(seeds=[0, 1], out=out, on_record=lambda r: on_disk.append(r["key"] in _keys(out)))
    writer = threading.Thread(target=sweep, args=(CARTPOLE, [RANDOM]), kwargs={**kwargs, **SERIAL})
    with out.open("rb") as reader:
        fcntl.flock(reader, fcntl.LOCK_SH)  # a reader in the middle of load_results
        writer.start()
        writer.join(timeout=1.0)
        assert writer.is_alive() and out.read_bytes() == b""  # the append waits for the reader
        fcntl.flock(reader, fcntl.LOCK_UN)
    writer.join(timeout=60)
    assert on_disk == [True, True]  # each record is in the file when the sweep reports it


# ------------------------------------------------------------------ lines that are not records
def test_lines_that_are_not_records_are_skipped_naming_their_line(tmp_path):
    out = tmp_path / "r.jsonl"
    first = sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, **SERIAL)
    good = out.read_text().splitlines()
    bad = ['{"foo": 1}', "[1, 2]", '"text"', "null", '{"key": 3}']
    out.write_text("\n".join([good[0], bad[0], bad[1], good[1], *bad[2:]]) + "\n")
    with pytest.warns(RuntimeWarning) as caught:
        records = load_results(out)
    assert [r["key"] for r in records] == [r["key"] for r in first.records]
    messages = [str(w.message) for w in caught]
    for n in (2, 3, 5, 6, 7):
        assert any(m.startswith(f"{out}:{n}: skipping a malformed line") for m in messages)
    with pytest.warns(RuntimeWarning, match="malformed"):
        again = sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, **SERIAL)
    assert (again.n_run, again.n_skipped) == (0, 2)


def test_a_resumed_sweep_compacts_a_torn_line_so_it_warns_once(tmp_path):
    out = tmp_path / "r.jsonl"
    first = sweep(CARTPOLE, [RANDOM], seeds=range(3), out=out, **SERIAL)
    lines = out.read_text().splitlines()
    torn = lines[1][:20]
    out.write_text(lines[0] + "\n" + torn)  # the sweep died writing its second record
    with pytest.warns(RuntimeWarning, match="malformed"):
        again = sweep(CARTPOLE, [RANDOM], seeds=range(3), out=out, **SERIAL)
    assert (again.n_run, again.n_skipped) == (2, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _keys(out) == [r["key"] for r in first.records]
        assert sweep(CARTPOLE, [RANDOM], seeds=range(3), out=out, **SERIAL).n_run == 0
    assert (tmp_path / "r.jsonl.malformed").read_text() == torn + "\n"  # kept, not destroyed


def test_a_last_record_without_its_newline_is_kept_and_terminated(tmp_path):
    out = tmp_path / "r.jsonl"
    sweep(CARTPOLE, [RANDOM], seeds=[0], out=out, **SERIAL)
    out.write_text(out.read_text().rstrip("\n"))
    again = sweep(CARTPOLE, [RANDOM], seeds=[0, 1], out=out, **SERIAL)
    assert (again.n_run, again.n_skipped) == (1, 1)
    assert len(out.read_text().splitlines()) == 2 and len(set(_keys(out))) == 2


# ------------------------------------------------------------------ settings
def test_a_record_without_settings_is_refused(tmp_path):
    out = tmp_path / "r.jsonl"
    sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, **SERIAL)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    out.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "config"}) + "\n"
                           for r in lines))  # fmt: skip
    with pytest.raises(ValueError, match="stored no settings"):
        sweep(CARTPOLE, [RANDOM], seeds=range(2), out=out, **SERIAL)
    assert len(_keys(out)) == 2  # raised before any episode ran


# ------------------------------------------------------------------ error kinds and resumes
def test_a_resume_reruns_infrastructure_errors_and_keeps_task_errors(tmp_path, monkeypatch):
    out = tmp_path / "r.jsonl"
    methods = [MPC_ON_CARTPOLE, RANDOM]
    kw = dict(seeds=range(4), out=out, progress=False)
    # tasks in order (seed, method): the killers (random, 1) and (random, 3) share their chunks
    # of three with innocent tasks
    monkeypatch.setattr(_sweep_mod, "run_task", _run_or_die)
    first = sweep(CARTPOLE, methods, executor="process", jobs=2, chunksize=3, **kw)
    monkeypatch.undo()
    kinds = {(r["method"], r["seed"]): r["error_kind"] for r in first.records}
    assert kinds == {
        **{("mpc-on-cartpole", s): "task" for s in range(4)},
        ("random", 0): None,
        ("random", 1): "infrastructure",
        ("random", 2): None,
        ("random", 3): "infrastructure",
    }
    assert all("control_spec" in r["error"] for r in first.records if r["error_kind"] == "task")
    resumed = sweep(CARTPOLE, methods, executor="serial", **kw)
    assert (resumed.n_run, resumed.n_skipped) == (2, 6)  # only the dead workers' episodes
    assert [r["error"] for r in resumed.records if r["method"] == "random"] == [None] * 4
    retried = sweep(CARTPOLE, methods, executor="serial", retry_errors=True, **kw)
    assert (retried.n_run, retried.n_skipped) == (4, 4)  # the controller's failures, again
    assert sweep(CARTPOLE, methods, executor="serial", **kw).n_run == 0


def test_an_error_record_of_unknown_kind_is_kept_unless_retry_errors(tmp_path):
    out = tmp_path / "r.jsonl"
    kw = dict(seeds=[0], out=out, **SERIAL)
    sweep(CARTPOLE, [MPC_ON_CARTPOLE], **kw)
    (rec,) = load_results(out)
    assert rec["error_kind"] == "task"
    del rec["error_kind"]  # an error record from before the kinds were recorded
    out.write_text(json.dumps(rec) + "\n")
    assert sweep(CARTPOLE, [MPC_ON_CARTPOLE], **kw).n_run == 0
    assert sweep(CARTPOLE, [MPC_ON_CARTPOLE], retry_errors=True, **kw).n_run == 1


# ------------------------------------------------------------------------- determinism
TIMING = {"wall_time", "wall", "solve_time_mean", "solve_time_median", "solve_time_p95"}
TIMING |= {"solve_time_max", "time_s"}


def _outcomes(res) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in res.records]


def test_the_same_sweep_gives_the_same_records_whatever_the_executor_and_the_cache(
    tmp_path, monkeypatch
):
    """The determinism contract: the issue's GOCBF set-up (DI with start noise, nonconvex, where
    a different solver implementation reaches a different plan) gives identical records with
    an empty cache and a filled one, serially, in a process pool and on Ray."""
    monkeypatch.setenv("OCBF_GYM_CACHE", str(tmp_path / "cache"))
    method = Method("gocbf", "gocbf", {"s0": 1.0, "weight": 1e2}, horizon=8)
    kw = dict(env_kwargs={"start_noise": 1.0}, seeds=[56, 57, 3], progress=False)
    env_id = "ocbf_gym/DoubleIntegrator-v0"
    cold = _outcomes(sweep(env_id, [method], executor="process", jobs=2, **kw))
    warm = _outcomes(sweep(env_id, [method], executor="serial", **kw))
    assert cold == warm
    if importlib.util.find_spec("ray") is not None:
        assert _outcomes(sweep(env_id, [method], executor="ray", jobs=1, **kw)) == warm
