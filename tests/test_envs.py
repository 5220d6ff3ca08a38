"""Every registered environment, plain and behind the safety filter, through the ecosystem's
own checkers: Gymnasium's and SB3's ``check_env``, same-seed determinism, pickling.

Determinism is checked bit for bit (``data_equivalence``), infos included: the filter's info
holds no wall time by default, and its solves run one fixed implementation.
"""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence

import ocbf_gym  # noqa: F401
from ocbf_gym.envs import ENV_IDS
from ocbf_gym.wrappers import SafetyFilter

IDS = list(ENV_IDS)
STEPS = 15


def _make(env_id: str, filtered: bool) -> gym.Env:
    env = gym.make(env_id)
    return SafetyFilter(env) if filtered else env


def _rollout(env: gym.Env, seed: int, steps: int = STEPS) -> list:
    """(obs, reward, terminated, truncated, info) of every step under seeded random actions."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [(obs, info)]
    for _ in range(steps):
        step = env.step(env.action_space.sample())
        out.append(step)
        if step[2] or step[3]:
            break
    return out


@pytest.mark.parametrize("filtered", [False, True], ids=["plain", "filtered"])
@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id, filtered):
    env = _make(env_id, filtered)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice on unbounded or non-normalised boxes
        check_env(env if filtered else env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("filtered", [False, True], ids=["plain", "filtered"])
@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id, filtered):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(_make(env_id, filtered), warn=False)


@pytest.mark.parametrize("filtered", [False, True], ids=["plain", "filtered"])
@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_episode(env_id, filtered):
    a = _rollout(_make(env_id, filtered), seed=7)
    b = _rollout(_make(env_id, filtered), seed=7)
    assert data_equivalence(a, b, exact=True)
    c = _rollout(_make(env_id, filtered), seed=8)
    assert not data_equivalence(a, c)  # the seed reaches the randomness (the actions at least)


@pytest.mark.parametrize("filtered", [False, True], ids=["plain", "filtered"])
@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_the_same(env_id, filtered):
    env = _make(env_id, filtered)
    env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(3):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    actions = [env.action_space.sample() for _ in range(5)]
    for a in actions:
        mine, theirs = env.step(a), clone.step(a)
        # a fresh filter starts from a cold guess where the original warm-starts: the same
        # constrained minimiser, to solver precision
        np.testing.assert_allclose(mine[0], theirs[0], rtol=0, atol=1e-6)
        assert mine[2:4] == theirs[2:4]
