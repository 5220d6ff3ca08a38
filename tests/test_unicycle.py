"""The unicycle world, UnicycleCrowd-v0 and unicycle_swarm_v0 (Sec. 5.3)."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import MPCController, forms
from ocbf_gym.envs import unicycle_swarm_v0
from ocbf_gym.envs.unicycle_crowd import UnicycleCrowdEnv
from ocbf_gym.envs.unicycle_world import (
    DUMMY_OFFSET,
    OTHER_INPUT,
    neighbour_block,
    predict_poses,
    step_poses,
)

ENV_ID = "ocbf_gym/UnicycleCrowd-v0"


def _rollout(env, seed, steps=40):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        out.append(np.concatenate([obs, [r, term, trunc, info["h_min"]]]))
        if term or trunc:
            break
    return out


# ------------------------------------------------------------------ world
def test_predict_poses_matches_euler_closed_form():
    # constant (v, omega) from theta0: theta_k = theta0 + k dt omega; x, y sums of Euler steps
    pose = np.array([[0.3, -0.2, 0.7]])
    v, w, dt, n = 0.15, 0.1, 0.1, 12
    pred = predict_poses(pose, np.array([v, w]), dt, n)[0]
    th = 0.7 + dt * w * np.arange(n + 1)
    x = 0.3 + np.concatenate([[0], np.cumsum(dt * v * np.cos(th[:-1]))])
    y = -0.2 + np.concatenate([[0], np.cumsum(dt * v * np.sin(th[:-1]))])
    np.testing.assert_allclose(pred, np.stack([x, y, th], axis=1), atol=1e-14)


def test_neighbour_block_nearest_first_and_dummies():
    poses = np.array([[1.0, 0.0, 0.0], [0.2, 0.0, 1.0], [0.0, 3.0, 2.0]])
    inputs = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    block = neighbour_block(np.zeros(2), poses, inputs, 5)
    np.testing.assert_array_equal(block[:3, :3], poses[[1, 0, 2]])
    np.testing.assert_array_equal(block[:3, 5], 1.0)
    np.testing.assert_array_equal(block[3:, :2], DUMMY_OFFSET)
    np.testing.assert_array_equal(block[3:, 3:], 0.0)


# ------------------------------------------------------------------ crowd env
def test_check_env_gymnasium_and_sb3():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, n_agents=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3.check_env(UnicycleCrowdEnv(n_agents=8), warn=False)


def test_predicted_positions_equal_simulated():
    """The decoder's barrier parameters at step k are where the neighbours really are."""
    env = UnicycleCrowdEnv(n_agents=20)
    obs, _ = env.reset(seed=3)
    spec = env.control_spec()
    N = 10
    inputs = spec.decoder.decode(obs, N)
    assert inputs.barrier_params.shape == (env.world.n_nearest, N + 1, 3)
    d2 = np.sum((env.other_poses[:, :2] - env.ego_state[:2]) ** 2, axis=1)
    order = np.argsort(d2, kind="stable")[: env.world.n_nearest]
    rng = np.random.default_rng(0)
    for k in range(N + 1):
        np.testing.assert_allclose(
            inputs.barrier_params[:, k, :2], env.other_poses[order, :2], rtol=0, atol=1e-12
        )
        np.testing.assert_array_equal(inputs.barrier_params[:, k, 2], env.world.d_safe)
        env.step(rng.uniform(env.action_space.low, env.action_space.high))


def test_other_agents_use_fixed_input():
    env = UnicycleCrowdEnv(n_agents=5)
    env.reset(seed=0)
    before = env.other_poses
    env.step(np.zeros(2))
    np.testing.assert_allclose(
        env.other_poses, step_poses(before, np.tile(OTHER_INPUT, (5, 1)), 0.1), atol=0
    )


def test_same_seed_same_episode_and_pickle():
    a, b = UnicycleCrowdEnv(n_agents=10), UnicycleCrowdEnv(n_agents=10)
    ra, rb = _rollout(a, 7), _rollout(b, 7)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(_rollout(a, 8)[0], ra[0])
    a.reset(seed=1)
    c = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(c.other_poses, a.other_poses)
    o1 = a.step(np.array([0.2, 0.5]))[0]
    o2 = c.step(np.array([0.2, 0.5]))[0]
    np.testing.assert_array_equal(o1, o2)


def test_reset_respects_clearances():
    env = UnicycleCrowdEnv(n_agents=50)
    for seed in range(5):
        _, info = env.reset(seed=seed)
        d = np.linalg.norm(env.other_poses[:, :2] - env.start[:2], axis=1)
        assert d.min() >= env.spawn_clearance
        assert info["h"].shape == (50,) and info["h_min"] > 0
        assert not info["collision"]


def test_collision_detected_and_terminates():
    env = UnicycleCrowdEnv(n_agents=3)
    env.reset(seed=0)
    env._others[0, :2] = env.ego_state[:2] + np.array([0.05, 0.0])  # inside d_safe = 0.15
    env._others[0, 2] = 0.0
    _, r, term, _, info = env.step(np.zeros(2))
    assert info["collision"] and info["cost"] == 1.0 and term and r < -5


def test_zero_agents_pads_with_dummies():
    env = UnicycleCrowdEnv(n_agents=0)
    obs, info = env.reset(seed=0)
    rows = obs[7:].reshape(-1, 6)
    assert np.all(rows[:, 5] == 0) and info["h"].shape == (0,)
    h = env.world.barrier.values(
        env.ego_state, env.control_spec().decoder.decode(obs, 4).barrier_params[:, 0]
    )
    assert np.all(h > DUMMY_OFFSET**2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_agents": -1}, "n_agents"),
        ({"n_agents": 2.5}, "n_agents"),
        ({"goal": (1.0, 1.0, 2.0, 1.5)}, "outside the arena"),
        ({"goal": (1.0, 1.0, 0.5, 1.5)}, "x_min < x_max"),
        ({"start": (-3.0, 0.0, 0.0)}, "outside the arena"),
        ({"agent_radius": 0.0}, "agent_radius"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"max_episode_steps": 2.5}, "max_episode_steps"),  # was silently truncated to 2
        ({"n_nearest": 0}, "n_nearest"),
        ({"collision_tolerance": -1.0}, "collision_tolerance"),
        ({"render_mode": "video"}, "render_mode"),
    ],
)
def test_constructor_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UnicycleCrowdEnv(**kwargs)


def test_bad_actions_raise():
    env = UnicycleCrowdEnv(n_agents=2)
    env.reset(seed=0)
    for bad in (np.zeros(3), np.array([np.nan, 0.0]), np.array([np.inf, 0.0])):
        with pytest.raises(ValueError):
            env.step(bad)


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = UnicycleCrowdEnv(n_agents=5, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3
    env.close()


def test_render_human_returns_none():
    pytest.importorskip("matplotlib")
    env = UnicycleCrowdEnv(n_agents=2, render_mode="human")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no display: matplotlib notes it cannot show
        env.reset(seed=0)
        assert env.render() is None
        env.step(np.zeros(2))
        assert env.render() is None
    env.close()


@pytest.mark.parametrize(
    "form", [forms.GOCBF(s0=0.05, weight=1e4), forms.ODCBF(gamma=0.9, weight=1e4)]
)
def test_crowd_mpc_reaches_goal_without_collision(form):
    env = gym.make(ENV_ID, n_agents=20)
    ctrl = MPCController.from_env(env, horizon=8, form=form)
    obs, _ = env.reset(seed=0)
    ctrl.reset()
    h_min = np.inf
    for _ in range(300):
        a, _ = ctrl.predict(obs)
        obs, _, term, trunc, info = env.step(a)
        h_min = min(h_min, info["h_min"])
        if term or trunc:
            break
    assert info["goal_reached"] and not info["collision"]
    assert h_min > -1e-6
    # a straight run is >= 3 m (start to the rectangle's corner) at <= 0.04 m per step
    assert 70 <= env.unwrapped._steps <= 200


# ------------------------------------------------------------------ swarm env
def test_swarm_pettingzoo_api_and_seed_tests():
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(unicycle_swarm_v0.parallel_env(n_agents=4), num_cycles=300)
        parallel_seed_test(lambda: unicycle_swarm_v0.parallel_env(n_agents=4), num_cycles=100)


def test_swarm_reset_options_are_checked():
    # The swarm takes no reset options.  A non-mapping is refused; an unknown key is warned
    # about rather than refused, because PettingZoo's own parallel_api_test resets with
    # options={"options": 1} to check the signature.
    env = unicycle_swarm_v0.parallel_env(n_agents=2)
    with pytest.raises(TypeError, match=r"options must be None or a mapping .*got list"):
        env.reset(options=[("seed", 0)])
    first, _ = env.reset(seed=0)
    with pytest.warns(UserWarning, match=r"'typo'.*accepted keys: none"):
        obs, _ = env.reset(seed=0, options={"typo": 1})
    for agent in first:
        np.testing.assert_array_equal(obs[agent], first[agent])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=0, options={})
        unicycle_swarm_v0.env(n_agents=2).reset(seed=0, options=None)
    with pytest.raises(TypeError, match="options must be None or a mapping"):
        unicycle_swarm_v0.env(n_agents=2).reset(seed=0, options="typo")
    assert "**Reset options**" in unicycle_swarm_v0.UnicycleSwarmEnv.__doc__


def test_swarm_spaces_spec_and_pickle():
    env = unicycle_swarm_v0.parallel_env(n_agents=3)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"] and env.agents == []
    obs, _ = env.reset(seed=5)
    assert env.agents == env.possible_agents
    a = env.agents[1]
    assert env.observation_space(a) is env.observation_space(a)
    assert env.action_space(a) is env.action_space(a)
    assert obs[a].shape == env.observation_space(a).shape
    spec = env.control_spec(a)
    inputs = spec.decoder.decode(obs[a], 8)
    np.testing.assert_array_equal(inputs.x0, obs[a][:3])
    assert inputs.barrier_params.shape == (env.world.n_nearest, 9, 3)
    # the two other agents are its two nearest barriers (the rest are dummies)
    assert np.sum(obs[a][7:].reshape(-1, 6)[:, 5]) == 2
    with pytest.raises(ValueError, match="unknown agent"):
        env.control_spec("nobody")
    env2 = pickle.loads(pickle.dumps(env))
    acts = {ag: np.array([0.3, 0.1]) for ag in env.agents}
    o1, o2 = env.step(acts)[0], env2.step(acts)[0]
    for ag in o1:
        np.testing.assert_array_equal(o1[ag], o2[ag])


def test_swarm_goals_and_validation():
    env = unicycle_swarm_v0.parallel_env(n_agents=6)
    env.reset(seed=0)
    for i in range(6):
        g = env._goals[i]
        c = np.array([(g[0] + g[2]) / 2, (g[1] + g[3]) / 2])
        assert np.linalg.norm(c - env._poses[i, :2]) >= env.min_goal_distance
        assert np.all(np.abs(g) <= env.world.arena_half_width)
    with pytest.raises(ValueError, match="n_agents"):
        unicycle_swarm_v0.parallel_env(n_agents=0)
    with pytest.raises(ValueError, match="start_separation"):
        unicycle_swarm_v0.parallel_env(start_separation=0.1)
    with pytest.raises(ValueError, match="max_episode_steps"):
        unicycle_swarm_v0.parallel_env(max_episode_steps=2.5)
    # a goal centre lies at most sqrt(2) (a - goal_size / 2) from the arena's centre
    with pytest.raises(ValueError, match="min_goal_distance"):
        unicycle_swarm_v0.parallel_env(min_goal_distance=10.0)
    with pytest.raises(ValueError, match="min_goal_distance"):
        unicycle_swarm_v0.parallel_env(arena_half_width=1.0, min_goal_distance=1.5)


def test_swarm_mpc_agents_reach_goals():
    env = unicycle_swarm_v0.parallel_env(n_agents=3)
    obs, _ = env.reset(seed=1)
    ctrls = {
        a: MPCController(env.control_spec(a), horizon=8, form=forms.GOCBF(s0=0.05, weight=1e4))
        for a in env.possible_agents
    }
    reached, collided = set(), set()
    while env.agents:
        acts = {a: ctrls[a].predict(obs[a])[0] for a in env.agents}
        obs, _, _, _, infos = env.step(acts)
        for a, inf in infos.items():
            if inf["goal_reached"]:
                reached.add(a)
            if inf["collision"]:
                collided.add(a)
    assert not collided
    assert reached == set(env.possible_agents)
