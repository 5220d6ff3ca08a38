"""The crowd's evasive shield (ocbf_gym.controllers.shield): where no filter can be certified
(the other agents do not react), the filter keeps an escape open.

Claims on a fixed seed set (30 agents, random proposals): the filter's collision rate is below
the unfiltered one and at most 10 % of the episodes; the shield's look-ahead check is exact
on what it predicts (a plan it calls safe keeps its clearance, step by step, in the env).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym.controllers.shield import PredictiveShield
from ocbf_gym.wrappers import SafetyFilter

CROWD = "ocbf_gym/UnicycleCrowd-v0"
SEEDS = range(10)


def _collisions(filtered: bool) -> tuple[int, list]:
    episodes, infos = 0, []
    for seed in SEEDS:
        env = gym.make(CROWD, n_agents=30)
        if filtered:
            env = SafetyFilter(env)
        env.reset(seed=seed)
        rng = np.random.default_rng(20_000 + seed)
        hit = False
        while True:
            action = rng.uniform(env.action_space.low, env.action_space.high)
            _, _, terminated, truncated, info = env.step(action)
            hit |= bool(info["collision"])
            if filtered:
                infos.append(info["safety"])
            if terminated or truncated:
                break
        episodes += hit
    return episodes, infos


def test_the_filter_keeps_random_proposals_out_of_the_crowd():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        plain, _ = _collisions(False)
        filtered, infos = _collisions(True)
    assert filtered < plain
    assert filtered <= 0.1 * len(SEEDS)
    assert not any(s["certified"] for s in infos)  # finite look-ahead: never certified
    assert all(s["lookahead_safe"] in (True, False) for s in infos)


def test_a_plan_the_shield_calls_safe_keeps_its_clearance_in_the_env():
    """Follow one look-ahead safe plan open loop in the env: the agents move as predicted, so
    the clearance holds at every step of the look-ahead."""
    env = gym.make(CROWD, n_agents=30).unwrapped
    spec = env.control_spec()
    shield = spec.shield
    obs, _ = env.reset(seed=3)
    prims = shield.primitives(spec)
    bp = spec.decoder.decode(obs, shield.steps + 1).barrier_params
    first = np.repeat(np.array([[0.2, 0.0]]), len(prims), axis=0)
    ok = shield.safe(spec, obs[:3], first, prims, bp)
    assert ok.any()
    plan = [first[0], *[prims[int(np.argmax(ok))]] * shield.steps]
    for u in plan:
        _, _, terminated, _, info = env.step(u)
        assert not info["collision"]
        if terminated:
            break


def test_the_shield_checks_its_task():
    with pytest.raises(TypeError, match="CircleObstacle"):
        PredictiveShield().check_spec(
            gym.make("ocbf_gym/AdaptiveCruise-v0").unwrapped.control_spec()
        )
    with pytest.raises(ValueError, match="margin"):
        PredictiveShield(margin=-1.0)
