"""Behaviour shared by every Gymnasium env of the package."""

from __future__ import annotations

import importlib
import inspect
import re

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
    """Strings and None are named in a ValueError, not left to a numpy TypeError."""
    with pytest.raises(ValueError, match=match):
        build()


def test_zero_dimensional_arrays_still_count_as_numbers():
    assert forms.DCBF(np.array(0.25)).gamma == 0.25


# ----------------------------------------------------------------------------- reset options
#: The documented reset options of each registered env.
RESET_OPTIONS = {
    "ocbf_gym/DoubleIntegrator-v0": (),
    "ocbf_gym/TripleIntegrator-v0": ("state",),
    "ocbf_gym/AdaptiveCruise-v0": ("v0", "z0"),
    "ocbf_gym/UnicycleCrowd-v0": (),
}


def _env_class(env_id):
    module, name = ENV_IDS[env_id].split(":")
    return getattr(importlib.import_module(module), name)


def test_every_registered_env_has_its_reset_options_listed_here():
    assert set(RESET_OPTIONS) == set(ENV_IDS)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_reset_options_are_documented_and_declared(env_id):
    cls = _env_class(env_id)
    assert tuple(cls.reset_options) == RESET_OPTIONS[env_id]
    doc = cls.__doc__
    assert "**Reset options**" in doc
    section = re.split(r"\n\s*\n\s*(?:\*\*|Args:)", doc[doc.index("**Reset options**") :])[0]
    for key in RESET_OPTIONS[env_id]:
        assert f'"{key}"' in section, key


@pytest.mark.parametrize("bad", [[("v0", 1.0)], "v0", 1, ("state",)])
@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_reset_options_of_another_type_raise_a_type_error(env_id, bad):
    env = gym.make(env_id)
    with pytest.raises(TypeError, match=r"options must be None or a mapping .*got"):
        env.reset(options=bad)


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_unknown_reset_option_keys_are_refused_with_the_accepted_ones(env_id):
    env = gym.make(env_id)
    accepted = RESET_OPTIONS[env_id]
    listing = ", ".join(repr(k) for k in accepted) if accepted else "none"
    with pytest.raises(ValueError, match=r"'V0'.*accepted keys: " + listing):
        env.reset(options={"V0": 30.0})  # a misspelt key is not ignored


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_reset_without_options_or_with_an_empty_mapping(env_id):
    from types import MappingProxyType

    env = gym.make(env_id)
    first, _ = env.reset(seed=0)
    for options in (None, {}, MappingProxyType({})):
        obs, _ = env.reset(seed=0, options=options)
        np.testing.assert_array_equal(obs, first)


def test_check_options_returns_a_copy_and_can_warn_instead():
    from ocbf_gym.envs._common import check_options

    given = {"state": [1.0, 2.0, 3.0]}
    out = check_options(given, ("state",))
    assert out == given and out is not given
    assert check_options(None, ()) == {}
    with pytest.warns(UserWarning, match=r"'typo'.*accepted keys: none"):
        assert check_options({"typo": 1}, (), unknown="warn") == {"typo": 1}
    with pytest.raises(ValueError, match="unknown"):
        check_options({}, (), unknown="ignore")
