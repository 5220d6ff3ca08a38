"""MPCController: the SB3 predict protocol, batching, and explicit fallbacks."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from ocbf_gym import MPCController, MPCFailure, forms
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"


def test_evaluate_policy_runs_the_controller():
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation")
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make(ENV_ID, max_episode_steps=60))
    ctrl = MPCController.from_env(env, horizon=8, form=forms.DCBF(0.1))
    mean_reward, _ = evaluation.evaluate_policy(ctrl, env, n_eval_episodes=1)
    # SB3 ran our controller: the same episode by hand gives the same return (Monitor rounds
    # the return to 6 decimals)
    mine = gym.make(ENV_ID, max_episode_steps=60)
    obs, _ = mine.reset()
    ctrl.reset()
    ret, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = mine.step(ctrl.predict(obs)[0])
        ret += reward
        done = terminated or truncated
    assert mean_reward == pytest.approx(ret, abs=1e-6)


def test_batched_predict_and_episode_start():
    env = DoubleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=4, form="dcbf")
    obs, _ = env.reset(seed=0)
    single, _ = ctrl.predict(obs)
    batch, state = ctrl.predict(np.stack([obs, obs]), state="s", episode_start=[True, True])
    assert batch.shape == (2, 2) and state == "s"
    np.testing.assert_allclose(batch[0], single, atol=1e-6)
    np.testing.assert_allclose(batch[1], single, atol=1e-6)


def _always_fail(ctrl):
    solve = ctrl.mpc.solve_observation

    def failing(*args, **kwargs):
        return dataclasses.replace(solve(*args, **kwargs), success=False, status="forced")

    ctrl.mpc.solve_observation = failing


def test_previous_plan_fallback_then_backup():
    env = DoubleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=3, form="dcbf", fallback="previous_plan")
    obs, _ = env.reset(seed=0)
    ctrl.predict(obs)
    plan = ctrl.last_solution
    assert plan.fallback is None and plan.success
    _always_fail(ctrl)
    used = []
    for _ in range(4):
        obs, *_ = env.step(ctrl.last_solution.applied)
        action, _ = ctrl.predict(obs)
        used.append(ctrl.last_solution.fallback)
        np.testing.assert_array_equal(action, ctrl.last_solution.applied.astype(np.float32))
    assert used == ["previous_plan[1]", "previous_plan[2]", "backup", "backup"]
    assert ctrl.n_failures == 4 and ctrl.n_fallbacks == 4


def test_backup_fallback_brakes():
    env = DoubleIntegratorEnv(start=[-4.5, 4.0, 0.5, -0.1])
    ctrl = MPCController.from_env(env, horizon=3, form="dcbf", fallback="backup")
    _always_fail(ctrl)
    obs, _ = env.reset(seed=0)
    action, _ = ctrl.predict(obs)
    assert ctrl.last_solution.fallback == "backup"
    np.testing.assert_allclose(action, [-1.0, 0.5])  # clip(-v / dt) = clip([-2.5, 0.5])


def test_raise_fallback():
    env = DoubleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=3, form="dcbf", fallback="raise")
    _always_fail(ctrl)
    obs, _ = env.reset(seed=0)
    with pytest.raises(MPCFailure, match="forced"):
        ctrl.predict(obs)


def test_bad_fallback_and_env_without_spec():
    with pytest.raises(ValueError, match="unknown fallback"):
        MPCController.from_env(DoubleIntegratorEnv(), fallback="pray")
    with pytest.raises(TypeError, match="control_spec"):
        MPCController.from_env(gym.make("CartPole-v1"))


def test_predict_validates_episode_start_and_resets_the_backoff():
    from ocbf_gym.mpc import SKIPPED

    env = gym.make("ocbf_gym/DoubleIntegrator-v0")
    obs, _ = env.reset(seed=0)
    ctrl = MPCController.from_env(env, horizon=4, form=forms.DCBF(0.1), backend="sqp-qrqp")
    with pytest.raises(ValueError, match="episode_start must have one flag per observation"):
        ctrl.predict(np.stack([obs, obs]), episode_start=[True])
    with pytest.raises(ValueError, match="observation must be"):
        ctrl.predict(np.float64(1.0))
    ctrl.mpc._fast.run = lambda w0: (False, "planted failure", -1)  # always rejected
    ctrl.predict(obs[None], episode_start=[True])  # rejected: the next solve would be skipped
    ctrl.predict(obs[None], episode_start=[True])  # a new episode: tries the fast path again
    assert ctrl.last_solution.primary_status != SKIPPED


def test_a_filter_around_an_existing_mpc_takes_that_mpc_whole():
    from ocbf_gym.controllers import SafetyFilterController
    from ocbf_gym.mpc import MPC

    spec = DoubleIntegratorEnv().control_spec()
    mpc = MPC.filter(spec, "gocbf", 4)
    ctrl = SafetyFilterController.from_mpc(spec, mpc, intervention_tol=1e-2)
    assert ctrl.mpc is mpc and ctrl.form == mpc.form and ctrl.horizon == 4
    with pytest.raises(TypeError, match="FilterObjective"):
        SafetyFilterController.from_mpc(spec, MPC(spec, "dcbf", 1))
