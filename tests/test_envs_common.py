"""Behaviour shared by every Gymnasium env of the package."""

from __future__ import annotations

import importlib
import inspect

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.envs import ENV_IDS, MAX_EPISODE_STEPS
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.envs.triple_integrator import TripleIntegratorEnv
from ocbf_gym.wrappers import SafetyFilter


def _length(env) -> int:
    env.reset(seed=0)
    n = 0
    while True:
        n += 1
        *_, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        if terminated or truncated:
            return n


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_registered_limit_is_the_class_default(env_id):
    module, name = ENV_IDS[env_id].split(":")
    cls = getattr(importlib.import_module(module), name)
    default = inspect.signature(cls).parameters["max_episode_steps"].default
    assert MAX_EPISODE_STEPS[env_id] == default
    assert gym.make(env_id).spec.max_episode_steps == default


@pytest.mark.parametrize("env_id", ["ocbf_gym/DoubleIntegrator-v0", "ocbf_gym/TripleIntegrator-v0"])
def test_make_max_episode_steps_is_honoured(env_id):
    """A longer limit than the default must not be cut at the default (it was: 200 asked,
    100 run, because the env kept its own limit under gym.make's TimeLimit)."""
    kw = {"terminate_on_goal": False} if "Double" in env_id else {}
    default = MAX_EPISODE_STEPS[env_id]
    assert _length(gym.make(env_id, **kw)) == default
    assert _length(gym.make(env_id, max_episode_steps=default + 7, **kw)) == default + 7
    assert _length(gym.make(env_id, max_episode_steps=5, **kw)) == 5
    # a directly constructed env truncates by itself, at its own default
    module, name = ENV_IDS[env_id].split(":")
    assert _length(getattr(importlib.import_module(module), name)(**kw)) == default


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), 2.5, 0, True])
def test_bad_max_episode_steps_is_named(bad):
    from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv

    with pytest.raises(ValueError, match="max_episode_steps must be an integer >= 1"):
        DoubleIntegratorEnv(max_episode_steps=bad)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: DoubleIntegratorEnv(goal_tolerance="0.1"), "goal_tolerance must be a number"),
        (lambda: DoubleIntegratorEnv(dt=None), "dt must be a number"),
        (lambda: DoubleIntegratorEnv(terminate_on_goal="no"), "terminate_on_goal must be True"),
        (lambda: TripleIntegratorEnv(random_start="no"), "random_start must be True or False"),
        (lambda: forms.DCBF(gamma=None), "gamma must be a number"),
        (lambda: forms.GOCBF(s0="1"), "must be a number"),
        (
            lambda: SafetyFilter(gym.make("ocbf_gym/DoubleIntegrator-v0"), intervention_tol=None),
            "intervention_tol must be a number",
        ),
    ],
)
def test_non_numbers_are_named(build, match):
    """Found in review: strings and None raised numpy TypeErrors that named nothing."""
    with pytest.raises(ValueError, match=match):
        build()


def test_zero_dimensional_arrays_still_count_as_numbers():
    assert forms.DCBF(np.array(0.25)).gamma == 0.25
