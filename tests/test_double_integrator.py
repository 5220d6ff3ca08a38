"""DoubleIntegrator-v0: the ecosystem's checkers, seeding, pickling, bad input, safety info."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"


def test_gymnasium_check_env():
    check_env(gym.make(ENV_ID).unwrapped)
    check_env(gym.make(ENV_ID, start_noise=0.5).unwrapped)


def test_sb3_check_env():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_env_checker.check_env(DoubleIntegratorEnv(start_noise=0.3), warn=True)


def test_default_is_the_paper_setup():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [-5, -5, 0, 0, 0, 0, -2, -2.25, 1.5])
    assert info["h"][0] == pytest.approx(3**2 + 2.75**2 - 1.5**2)
    assert env.unwrapped.system.dt == 0.2


def rollout(env, seed, steps=30):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return out


def test_same_seed_same_episode():
    a = rollout(gym.make(ENV_ID, start_noise=0.5), 7)
    b = rollout(gym.make(ENV_ID, start_noise=0.5), 7)
    c = rollout(gym.make(ENV_ID, start_noise=0.5), 8)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_env_pickles_and_continues_identically():
    env = DoubleIntegratorEnv(start_noise=0.5)
    env.reset(seed=3)
    env.step(np.array([0.5, 0.2]))
    clone = pickle.loads(pickle.dumps(env))
    u = np.array([-0.3, 0.9])
    np.testing.assert_array_equal(env.step(u)[0], clone.step(u)[0])


@pytest.mark.parametrize(
    "action, match",
    [
        (np.zeros(3), "shape"),
        (np.array([np.nan, 0.0]), "finite"),
        (np.array([0.0, np.inf]), "finite"),
        ("left", "numeric"),
    ],
)
def test_bad_actions_raise(action, match):
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_out_of_box_action_is_clipped():
    env = DoubleIntegratorEnv()
    env.reset(seed=0)
    env.step(np.array([10.0, -10.0]))
    np.testing.assert_allclose(env.state, [-5 + 0.02, -5 - 0.02, 0.2, -0.2])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"start": [-2, -2.25, 0, 0]}, "inside an obstacle"),
        ({"obstacles": [(0, 0, -1)]}, "radii"),
        ({"obstacles": [(0, 0)]}, "obstacles"),
        ({"goal": [0, np.nan]}, "goal"),
        ({"start": [9, 0, 0, 0]}, "within"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_bad_construction_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DoubleIntegratorEnv(**kwargs)


def test_default_observation_bounds_unchanged():
    space = DoubleIntegratorEnv().observation_space
    np.testing.assert_array_equal(space.high[:4], 10.0)
    np.testing.assert_array_equal(space.low[:4], -10.0)


@pytest.mark.parametrize(
    "kwargs", [{"u_bound": 100.0}, {"dt": 2.0}, {"dt": 1.0, "u_bound": 20.0}, {}]
)
def test_observation_stays_in_space_with_other_parameters(kwargs):
    env = DoubleIntegratorEnv(obstacles=[], **kwargs)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    big = env.system.u_ub
    for u in ([big[0], big[1]], [-big[0], big[1]]):
        obs, _ = env.reset(seed=0)
        for _ in range(50):
            obs, _, terminated, truncated, _ = env.step(np.array(u))
            assert env.observation_space.contains(obs), obs
            if terminated or truncated:
                break


def test_collision_sets_cost_and_terminates():
    env = DoubleIntegratorEnv(start=[-4.0, -2.25, 0.0, 0.0])
    env.reset(seed=0)
    for _ in range(20):
        _, _, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert info["collision"] and info["cost"] == 1.0 and info["h_min"] < 0
    assert terminated


def test_goal_terminates_and_truncation_after_max_steps():
    env = DoubleIntegratorEnv(start=[0.05, 0.0, 0.0, 0.0])
    env.reset(seed=0)
    *_, terminated, truncated, info = env.step(np.zeros(2))
    assert terminated and info["goal_reached"] and not truncated
    env = DoubleIntegratorEnv(start=[-4.5, 4.5, 0, 0], max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_several_obstacles_in_observation_and_spec():
    env = DoubleIntegratorEnv(obstacles=[(-2, -2.25, 1.5), (2, 2, 0.5)])
    obs, info = env.reset(seed=0)
    assert obs.shape == (12,) and info["h"].shape == (2,)
    spec = env.control_spec()
    assert spec.n_barriers == 2
    inputs = spec.decoder.decode(obs, horizon=4)
    assert inputs.barrier_params.shape == (2, 5, 3)
    np.testing.assert_array_equal(inputs.x0, env.state)


def test_spec_shares_the_envs_model():
    env = DoubleIntegratorEnv()
    spec = env.control_spec()
    assert spec.system is env.system and spec.barrier is env.barrier


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.close()
