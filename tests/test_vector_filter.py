"""Batched safety filtering (issue 16, item 5): VectorSafetyFilter, VecSafetyFilter, the swarm.

The contract under test: the batched filters apply bit for bit the actions, and report the
``info["safety"]``, that one ``SafetyFilter`` per sub-env (one filter per agent, solved in
turn) would, whatever the batch, its threads, and the sub-envs' episode ends.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.mpc import batch as mpc_batch
from ocbf_gym.wrappers import SafetyFilter, VectorSafetyFilter
from ocbf_gym.wrappers.vector_safety_filter import task_spec

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
N_ENVS = 4
#: (form, horizon, certified): the CBF-QP, and GOCBF N = 8 plain (generated SQP) and certified
#: (generated FATROP with its SQP crossover).
CASES = [
    ("dcbf", 1, False),
    (forms.GOCBF(s0=1.0, weight=1e2), 8, False),
    (forms.GOCBF(s0=1.0, weight=1e2), 8, True),
]


def _make(i: int):
    """Sub-env i: episodes of 9 + 4 i steps, so that they end at different times."""
    return lambda: gym.make(ENV_ID, start_noise=1.0, max_episode_steps=9 + 4 * i)


def _filtered(i: int, **kw):
    """Sub-env i inside its own SafetyFilter."""
    return lambda: SafetyFilter(_make(i)(), **kw)


def _same(a, b, path="info") -> None:
    """a == b bit for bit (NaN equal to NaN), dicts by key, wall times left out."""
    if isinstance(a, dict):
        keys = set(a) - {"solve_time", "_solve_time"}
        assert keys == set(b) - {"solve_time", "_solve_time"}, (path, set(a) ^ set(b))
        for k in keys:
            _same(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for j, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{j}]")
    elif isinstance(a, np.ndarray) and a.dtype != object:
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, (path, a, b)
        assert np.array_equal(a, b, equal_nan=True), (path, a, b)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape, (path, a, b)
        for j, (x, y) in enumerate(zip(a.ravel(), b.ravel(), strict=True)):
            _same(x, y, f"{path}[{j}]")
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b), (path, a, b)
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def _pair(form, horizon, certified, mode=AutoresetMode.NEXT_STEP, **kw):
    kw_filter = {"form": form, "horizon": horizon, "certified": certified}
    per = SyncVectorEnv([_filtered(i, **kw_filter) for i in range(N_ENVS)], autoreset_mode=mode)
    base = SyncVectorEnv([_make(i) for i in range(N_ENVS)], autoreset_mode=mode)
    vec = VectorSafetyFilter(base, form=form, horizon=horizon, certified=certified, **kw)
    return per, vec


def _run_both(per, vec, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    _same(per.reset(seed=seed), vec.reset(seed=seed), "reset")
    ended = 0
    for t in range(steps):
        a = rng.uniform(-1.0, 1.0, (N_ENVS, 2)).astype(np.float32)
        out_per, out_vec = per.step(a), vec.step(a)
        _same(out_per, out_vec, f"step {t}")
        ended += int(np.sum(out_per[2] | out_per[3]))
    return ended


@pytest.mark.parametrize(("form", "horizon", "certified"), CASES)
def test_vector_filter_equals_one_safety_filter_per_sub_env(form, horizon, certified):
    per, vec = _pair(form, horizon, certified)
    assert vec.certified == certified
    ended = _run_both(per, vec, 45)
    assert ended >= N_ENVS  # every sub-env ended at least once, each at its own time
    solver = vec.batch.solver(vec.controllers[0].mpc)
    assert solver.enabled and solver.n_batches > 0 and solver.n_failed_batches == 0


def test_vector_filter_same_step_autoreset_equals_per_env_filters():
    per, vec = _pair(forms.GOCBF(s0=1.0, weight=1e2), 8, True, mode=AutoresetMode.SAME_STEP)
    assert _run_both(per, vec, 30) >= N_ENVS


@pytest.mark.parametrize(
    ("certified", "kw"),
    [(False, {"n_threads": 1}), (False, {"n_threads": 3}), (True, {"n_threads": 4}),
     (False, {"batched": False})],
)  # fmt: skip
def test_actions_do_not_depend_on_threads_or_batching(certified, kw):
    per, vec = _pair(forms.GOCBF(s0=1.0, weight=1e2), 8, certified, **kw)
    _run_both(per, vec, 20, seed=1)


def test_a_batch_with_a_failed_return_code_solves_each_alone(monkeypatch):
    """The mapped solver's one return code: not 0, and every sub-env solves alone (the same
    actions, the per-solve return code deciding as for a single solve)."""
    monkeypatch.setattr(mpc_batch._Mapped, "run", lambda self: False)
    per, vec = _pair(forms.GOCBF(s0=1.0, weight=1e2), 8, True)
    _run_both(per, vec, 12)
    solver = vec.batch.solver(vec.controllers[0].mpc)
    assert solver.n_batches > 0 and solver.n_failed_batches == solver.n_batches


def test_next_step_autoreset_skips_the_ended_sub_env_and_resets_its_filter():
    form = forms.GOCBF(s0=1.0, weight=1e2)
    vec = VectorSafetyFilter(SyncVectorEnv([_make(i) for i in range(2)]), form=form, horizon=8)
    obs, info = vec.reset(seed=0)
    assert info["_safety"].all() and info["safety"]["viable"].all()
    steps = 9  # sub-env 0's episode length
    for _ in range(steps):
        obs, _, term, trunc, info = vec.step(np.zeros((2, 2)))
    assert (term | trunc)[0] and not (term | trunc)[1]
    ctrl = vec.controllers[0]
    # the next step resets sub-env 0 and ignores its action (a NaN is not even read)
    obs, reward, term, trunc, info = vec.step(np.array([[np.nan, np.nan], [0.0, 0.0]]))
    assert vec.last_results[0] is None and vec.last_results[1] is not None
    assert reward[0] == 0.0 and not term[0] and not trunc[0]
    assert info["_safety"][0] and info["safety"]["viable"][0]  # the new start's check
    assert not info["safety"]["_applied"][0] and info["safety"]["_applied"][1]
    assert ctrl._certified.plan is not None and ctrl._certified.plan.age == 0  # check_start's
    np.testing.assert_array_equal(vec._obs[0], obs[0])
    vec.step(np.zeros((2, 2)))
    assert vec.last_results[0] is not None


def test_sub_envs_must_be_one_task():
    envs = [lambda: gym.make(ENV_ID), lambda: gym.make(ENV_ID, dt=0.1)]
    with pytest.raises(ValueError, match="sub-env 1 is another task"):
        VectorSafetyFilter(SyncVectorEnv(envs))
    with pytest.raises(TypeError, match=r"gymnasium\.vector\.VectorEnv"):
        VectorSafetyFilter(gym.make(ENV_ID))
    with pytest.raises(TypeError, match="give spec="):
        task_spec(None, None)
    spec = gym.make(ENV_ID, dt=0.1).unwrapped.control_spec()
    with pytest.raises(ValueError, match="another task than spec"):
        VectorSafetyFilter(SyncVectorEnv([_make(0)]), spec=spec)
    with pytest.raises(ValueError, match="n_threads"):
        VectorSafetyFilter(SyncVectorEnv([_make(0)]), n_threads=0)


def test_vector_filter_keeps_the_spaces_and_reports_a_filtered_step():
    vec = VectorSafetyFilter(SyncVectorEnv([_make(i) for i in range(2)]), horizon=1)
    obs, _ = vec.reset(seed=3)
    assert vec.observation_space.contains(obs)
    obs, _, _, _, info = vec.step(vec.action_space.sample())
    assert vec.observation_space.contains(obs)
    safety = info["safety"]
    assert info["_safety"].all() and safety["applied"].shape == (2, 2)
    assert np.all(np.abs(safety["applied"]) <= 1.0) and safety["certified"].all()
    assert "solve_time" not in safety  # report_timing=False: the info is reproducible


# ---------------------------------------------------------------------- SB3
def test_vec_safety_filter_equals_safety_filters_in_a_dummy_vec_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from ocbf_gym.sb3 import VecSafetyFilter

    form = forms.GOCBF(s0=1.0, weight=1e2)
    for certified in (False, True):
        kw = {"form": form, "horizon": 8, "certified": certified}
        per = DummyVecEnv([_filtered(i, **kw) for i in range(N_ENVS)])
        vec = VecSafetyFilter(
            DummyVecEnv([_make(i) for i in range(N_ENVS)]),
            form=form,
            horizon=8,
            certified=certified,
        )
        per.seed(5)
        vec.seed(5)
        _same(per.reset(), vec.reset(), "reset")
        _same(per.reset_infos, vec.reset_infos, "reset_infos")
        rng = np.random.default_rng(2)
        dones = 0
        for t in range(30):
            a = rng.uniform(-1.0, 1.0, (N_ENVS, 2)).astype(np.float32)
            out_per, out_vec = per.step(a), vec.step(a)
            _same(out_per, out_vec, f"step {t}")
            _same(per.reset_infos, vec.reset_infos, f"reset_infos {t}")
            dones += int(out_per[2].sum())
        assert dones >= N_ENVS


def test_vec_safety_filter_trains_ppo_and_refuses_bad_stacks():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

    from ocbf_gym.sb3 import SafetyMetricsCallback, VecSafetyFilter

    venv = VecMonitor(VecSafetyFilter(DummyVecEnv([_make(i) for i in range(2)]), horizon=1))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    cb = SafetyMetricsCallback()
    model.learn(64, callback=cb)
    assert cb.total_steps == 64 and cb.total_violations == 0
    with pytest.raises(ValueError, match="VecNormalize sits between"):
        VecSafetyFilter(VecNormalize(DummyVecEnv([_make(0)])))


# ---------------------------------------------------------------------- swarm
def test_swarm_batched_equals_agents_solved_in_turn():
    from ocbf_gym.envs import unicycle_swarm_v0
    from ocbf_gym.wrappers import ParallelSafetyFilter

    def make(batched):
        return ParallelSafetyFilter(
            unicycle_swarm_v0.parallel_env(n_agents=4, max_episode_steps=25),
            form="dcbf",
            horizon=8,
            batched=batched,
        )

    envs = [make(True), make(False)]
    runs = []
    for penv in envs:
        rng = np.random.default_rng(0)
        penv.reset(seed=0)
        log = []
        while penv.agents:
            acts = {
                a: rng.uniform(penv.action_space(a).low, penv.action_space(a).high)
                for a in penv.agents
            }
            infos = penv.step(acts)[4]
            log.append({a: inf.get("safety") for a, inf in infos.items()})
        runs.append(log)
    _same(runs[0], runs[1], "swarm")
    batched = envs[0]
    ctrls = [batched.controller(a) for a in batched.possible_agents]
    assert batched.n_compiled == 1 and len({id(c._backoff) for c in ctrls}) == len(ctrls)
    assert batched._batch.solver(ctrls[0].mpc).n_batches > 0


def _wrapper_makers():
    """Each filter wrapper's constructor, taking only its options."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from ocbf_gym.envs import unicycle_swarm_v0
    from ocbf_gym.sb3 import VecSafetyFilter
    from ocbf_gym.wrappers import ParallelSafetyFilter

    def di():
        return gym.make("ocbf_gym/DoubleIntegrator-v0")

    return {
        "SafetyFilter": lambda **kw: SafetyFilter(di(), **kw),
        "VectorSafetyFilter": lambda **kw: VectorSafetyFilter(SyncVectorEnv([di, di]), **kw),
        "sb3.VecSafetyFilter": lambda **kw: VecSafetyFilter(DummyVecEnv([di, di]), **kw),
        "ParallelSafetyFilter": lambda **kw: ParallelSafetyFilter(
            unicycle_swarm_v0.parallel_env(n_agents=2), **kw
        ),
    }


@pytest.mark.parametrize("name", list(_wrapper_makers()))
def test_every_filter_wrapper_refuses_the_same_bad_options(name):
    """One check per option (ocbf_gym.wrappers.checks), the same message in every wrapper."""
    make = _wrapper_makers()[name]
    for bad in (-1.0, float("nan"), float("inf"), "0.1", True):
        with pytest.raises((ValueError, TypeError), match="intervention_penalty"):
            make(intervention_penalty=bad)
    with pytest.raises(TypeError, match="report_timing must be True or False"):
        make(report_timing="yes")
    if name == "ParallelSafetyFilter":
        return  # no penalty type, no certified start (the swarm declares no certificate)
    with pytest.raises(ValueError, match="penalty_type 'quadratic' not in"):
        make(penalty_type="quadratic")
    with pytest.raises(ValueError, match="unviable_start must be one of"):
        make(unviable_start="ignore")
