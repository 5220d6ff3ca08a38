"""TripleIntegrator-v0: checkers, seeding, pickling, bad input, safety info, MPC and filter."""

import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import forms
from ocbf_gym.envs.triple_integrator import TripleIntegratorEnv

ENV_ID = "ocbf_gym/TripleIntegrator-v0"


def test_gymnasium_check_env():
    check_env(gym.make(ENV_ID).unwrapped)
    check_env(gym.make(ENV_ID, random_start=True).unwrapped)
    check_env(gym.make(ENV_ID, barrier="half-space", render_mode="rgb_array").unwrapped)


def test_sb3_check_env():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_env_checker.check_env(TripleIntegratorEnv(random_start=True), warn=True)


def test_default_is_the_paper_setup():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [-2, 0, 0, 0, 0, 0])
    assert info["h"][0] == pytest.approx(3.0)  # x^2 + v^2 + a^2 - 1
    base = env.unwrapped
    assert base.system.dt == 0.1
    spec = base.control_spec()
    np.testing.assert_array_equal(spec.cost.Q, 10 * np.eye(3))
    np.testing.assert_array_equal(spec.cost.R, np.eye(1))
    np.testing.assert_array_equal(spec.cost.P, 10 * np.eye(3))
    assert spec.system is base.system and spec.barrier is base.barrier
    inputs = spec.decoder.decode(obs, 8)
    np.testing.assert_array_equal(inputs.x0, [-2, 0, 0])
    np.testing.assert_array_equal(inputs.x_ref, [0, 0, 0])


def test_dynamics_match_the_closed_form():
    env = TripleIntegratorEnv()
    env.reset(options={"state": [-1.5, 0.4, 0.2]})
    obs, reward, *_ = env.step(np.array([0.5], dtype=np.float32))
    u, dt = 0.5, 0.1
    expected = [-1.5 + dt * 0.4, 0.4 + dt * 0.2, 0.2 + dt * u]
    np.testing.assert_allclose(obs[:3], expected, rtol=0, atol=1e-12)
    e = np.asarray(expected)
    assert reward == pytest.approx(-dt * (10 * e @ e + u**2))


def rollout(env, seed, steps=40):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return out


def test_seeding_is_deterministic():
    a = rollout(gym.make(ENV_ID, random_start=True), 3)
    b = rollout(gym.make(ENV_ID, random_start=True), 3)
    c = rollout(gym.make(ENV_ID, random_start=True), 4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_random_start_lies_in_the_fig7_box_and_is_safe():
    env = TripleIntegratorEnv(random_start=True, start_margin=0.1)
    for seed in range(30):
        obs, info = env.reset(seed=seed)
        assert -2 <= obs[0] <= 0 and 0 <= obs[1] <= 2 and 0 <= obs[2] <= 2
        assert info["h"][0] > 0.1


def test_large_start_margin_below_the_bound_is_accepted():
    env = TripleIntegratorEnv(random_start=True, start_margin=5.0)
    for seed in range(5):
        assert env.reset(seed=seed)[1]["h"][0] > 5.0


def test_pickling_mid_episode_continues_identically():
    env = TripleIntegratorEnv(random_start=True, render_mode="rgb_array")
    env.reset(seed=1)
    env.render()
    env.step([0.3])
    clone = pickle.loads(pickle.dumps(env))
    for u in (0.1, -0.5, 1.0):
        o1 = env.step([u])
        o2 = clone.step([u])
        np.testing.assert_array_equal(o1[0], o2[0])
        assert o1[1] == o2[1]


def test_violation_sets_cost_and_terminates():
    env = TripleIntegratorEnv()
    env.reset(options={"state": [-1.2, 0.9, 0.0]})  # coasting into the unit ball
    for _ in range(20):
        obs, reward, term, trunc, info = env.step([0.0])
        assert info["h"].shape == (1,)
        assert info["h"][0] == pytest.approx(float(obs[:3] @ obs[:3]) - 1)
        if term:
            break
    assert term and not trunc
    assert info["cost"] == 1.0 and info["violation"]
    assert reward < -10


def test_half_space_barrier():
    env = TripleIntegratorEnv(barrier="half-space")
    _, info = env.reset(options={"state": [-0.5, 1.0, 0.0]})
    assert info["h"][0] == pytest.approx(0.5)  # h = -x
    _, _, term, _, info = env.step([0.0])
    assert info["h"][0] == pytest.approx(0.4) and info["cost"] == 0.0 and not term
    env.reset(options={"state": [-0.05, 1.0, 0.0]})
    _, _, term, _, info = env.step([0.0])  # x = 0.05 > 0
    assert info["h"][0] == pytest.approx(-0.05) and info["cost"] == 1.0 and term


def test_truncation():
    env = TripleIntegratorEnv(max_episode_steps=5)
    env.reset(seed=0)
    for k in range(5):
        _, _, term, trunc, _ = env.step([0.0])
        assert not term
        assert trunc == (k == 4)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"barrier": "circle"}, "barrier must be one of"),
        ({"start": [0.1, 0.1, 0.1]}, "not in the safe set"),
        ({"start": [0.0, 0.0]}, "start must be 3 finite numbers"),
        ({"start": [np.nan, 0.0, 0.0]}, "start must be 3 finite numbers"),
        ({"goal": [0.0, np.inf, 0.0]}, "goal must be 3 finite numbers"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"max_episode_steps": 2.5}, "max_episode_steps"),
        ({"violation_tolerance": -1.0}, "violation_tolerance"),
        ({"start_margin": -0.1}, "start_margin"),
        ({"render_mode": "ascii"}, "render_mode"),
        ({"dt": 0.0}, "dt"),
        ({"random_start": True, "start_margin": 50.0}, "start_margin"),
        ({"random_start": True, "start_margin": 11.0}, "start_margin"),  # the box's largest h
        ({"barrier": "half-space", "random_start": True, "start_margin": 2.0}, "start_margin"),
    ],
)
def test_constructor_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TripleIntegratorEnv(**kwargs)


def test_bad_actions_and_reset_state_raise():
    env = TripleIntegratorEnv()
    env.reset(seed=0)
    for bad in ([np.nan], [np.inf], [0.0, 1.0], "x"):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises(ValueError, match="not in the safe set"):
        env.reset(options={"state": [0.0, 0.5, 0.0]})
    with pytest.raises(ValueError, match="3 finite numbers"):
        env.reset(options={"state": [0.0, 0.5]})


def test_actions_are_clipped_to_the_jerk_bound():
    env = TripleIntegratorEnv()
    env.reset(seed=0)
    obs, *_ = env.step([5.0])
    assert obs[2] == pytest.approx(0.1)  # a = dt * 1


@pytest.mark.parametrize("barrier", ["ball", "half-space"])
def test_rgb_array_rendering(barrier):
    env = TripleIntegratorEnv(barrier=barrier, render_mode="rgb_array")
    env.reset(seed=0)
    env.step([1.0])
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0
    env.close()


def test_mpc_controller_keeps_the_state_safe():
    from ocbf_gym import MPCController

    env = TripleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=8, form=forms.OCBF("conservative", weight=10))
    obs, _ = env.reset(options={"state": [-1.6, 1.0, 0.5]})
    d0 = np.linalg.norm(obs[:3])
    for _ in range(100):
        action, _ = ctrl.predict(obs)
        obs, _, term, _, info = env.step(action)
        assert info["cost"] == 0.0 and not term and info["h"][0] >= -1e-6
        assert ctrl.last_solution.success
    # pulled towards the origin (the goal, inside the ball) it ends near the ball's surface
    assert info["distance_to_goal"] < 0.75 * d0
    assert info["h"][0] < 0.5


def test_safety_filter_keeps_a_random_policy_safe():
    """50 seeded episodes of a uniformly random jerk through ``SafetyFilter`` (MPC-OCBF,
    N = 8): no step with h < 0, from random starts in the Fig. 7 box where the filter's first
    solve is feasible (starts whose first solve fails are skipped and counted)."""
    ready = Path("/tmp/safety_filter_ready.txt")
    wrappers = pytest.importorskip("ocbf_gym.wrappers")
    if not hasattr(wrappers, "SafetyFilter"):
        pytest.skip(f"SafetyFilter not available ({ready} says: {ready.exists()})")
    env = wrappers.SafetyFilter(
        TripleIntegratorEnv(random_start=True, max_episode_steps=40),
        form=forms.OCBF("conservative", weight=10),
        horizon=8,
    )
    episodes, skipped, seed, n_neg, n_interventions = 0, 0, 0, 0, 0
    while episodes < 50:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        seed += 1
        first = True
        while True:
            _, _, term, trunc, info = env.step(env.action_space.sample())
            if first and not info["safety"]["success"]:
                skipped += 1
                break
            first = False
            n_neg += int(info["h"][0] < 0)
            n_interventions += int(info["safety"]["intervened"])
            if term or trunc:
                episodes += 1
                break
        assert skipped < 25, f"{skipped} starts with an infeasible first solve"
    assert n_neg == 0
    assert n_interventions > 0  # the filter had something to do ...
    raw = TripleIntegratorEnv(random_start=True, max_episode_steps=40)
    unsafe_episodes = 0
    for s in range(seed):  # ... the same random policy unfiltered does enter the ball
        raw.reset(seed=s)
        raw.action_space.seed(s)
        while True:
            _, _, term, trunc, info = raw.step(raw.action_space.sample())
            if term or trunc:
                unsafe_episodes += int(info["violation"])
                break
    assert unsafe_episodes > 0
