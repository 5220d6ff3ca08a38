"""AdaptiveCruise-v0: API checkers, model, reward, safety signal, validation, rendering."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ocbf_gym  # noqa: F401
from ocbf_gym.envs.adaptive_cruise import AdaptiveCruiseEnv, FullBrake

ENV_ID = "ocbf_gym/AdaptiveCruise-v0"


def test_gymnasium_check_env():
    check_env(gym.make(ENV_ID).unwrapped)
    check_env(gym.make(ENV_ID, v0_noise=2.0).unwrapped)


def test_sb3_check_env():
    from stable_baselines3.common import env_checker as sb3_env_checker

    sb3_env_checker.check_env(AdaptiveCruiseEnv(v0_noise=1.0), warn=True)


def test_defaults_are_the_paper_set_up():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.0, 30.0, 100.0, 30.0])
    base = env.unwrapped
    assert base.system.dt == 0.01 and base.system.m == 1650.0 and base.system.v_lead == 16.0
    np.testing.assert_allclose(base.action_space.low, [-0.25 * 1650 * 9.81], rtol=1e-6)
    np.testing.assert_allclose(base.action_space.high, [0.25 * 1650 * 9.81], rtol=1e-6)
    assert info["h"].shape == (1,) and info["h"][0] == pytest.approx(100 - 1.8 * 30)
    assert env.spec.max_episode_steps == 3000  # 30 s (gym.make's TimeLimit)
    assert AdaptiveCruiseEnv().max_episode_steps == 3000  # the class's own default


def test_step_is_forward_euler_of_eq24():
    env = AdaptiveCruiseEnv(v0=28.0, z0=80.0)
    env.reset()
    u = 1234.5
    obs, *_ = env.step(np.array([u], dtype=np.float32))
    u32 = float(np.float32(u))
    fr = 0.1 + 5.0 * 28.0 + 0.25 * 28.0**2
    expected = [0.01 * 28.0, 28.0 + 0.01 * (u32 - fr) / 1650.0, 80.0 + 0.01 * (16.0 - 28.0)]
    np.testing.assert_allclose(obs[:3], expected, rtol=0, atol=1e-12)


def test_seeding_and_determinism():
    def rollout(seed):
        env = AdaptiveCruiseEnv(v0_noise=2.0)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(20):
            obs, r, *_ = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_pickling_continues_identically():
    env = AdaptiveCruiseEnv(render_mode="rgb_array")
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.array([100.0]))
    env.render()
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([-500.0])
    o1, r1, *_ = env.step(a)
    o2, r2, *_ = clone.step(a)
    np.testing.assert_array_equal(o1, o2)
    assert r1 == r2
    env.close()


def _throttle_until(env, condition, max_steps=3000):
    """Step ``env`` at full throttle until ``condition(info)``; the last step's results."""
    full = env.action_space.high
    for _ in range(max_steps):
        out = env.step(full)
        if condition(out[-1]) or out[2]:
            return out
    raise AssertionError("condition not reached")


def test_cost_when_headway_violated_and_crash():
    env = AdaptiveCruiseEnv(v0=30.0, z0=54.5)  # h = 0.5 m, closing at 14 m/s
    _, info = env.reset()
    assert info["cost"] == 0.0
    obs, _, terminated, _, info = _throttle_until(env, lambda i: i["h_min"] < -1e-6)
    assert not terminated and info["cost"] == 1.0
    assert info["h"][0] == pytest.approx(obs[2] - 1.8 * obs[1])
    _, r, terminated, truncated, info = _throttle_until(env, lambda i: i["crash"])
    assert terminated and info["crash"] and info["cost"] == 1.0 and not truncated
    assert r < -100.0  # crash penalty


def test_reward_tracks_speed_and_penalises_gap():
    env = AdaptiveCruiseEnv(v0=30.0, z0=200.0)
    env.reset()
    fr = 0.1 + 5.0 * 30.0 + 0.25 * 30.0**2
    _, r, *_ = env.step(np.array([fr]))  # hold 30 m/s (up to float32 rounding of u)
    assert r == pytest.approx(0.0, abs=1e-10)
    env = AdaptiveCruiseEnv(v0=20.0, z0=36.0)  # h = 0 m
    env.reset()
    obs, r, *_ = _throttle_until(env, lambda i: i["h_min"] < -1.0)
    h = obs[2] - 1.8 * obs[1]
    assert h < -1.0 and r == pytest.approx(-(((obs[1] - 30.0) / 30.0) ** 2) + h)


def test_start_outside_the_safe_set_is_refused():
    # h0 = z0 - 1.8 v0 = 10 - 54 = -44 m: the start already violates the 1.8 s headway
    match = r"v0=30.0 m/s, z0=10.0 m {}lies outside the safe set: h0 = z0 - 1.8 v0 = -44 m"
    with pytest.raises(ValueError, match=match.format("")):
        AdaptiveCruiseEnv(v0=30.0, z0=10.0)
    env = AdaptiveCruiseEnv()
    with pytest.raises(ValueError, match=match.format(r"\(from the reset options\) ")):
        env.reset(options={"v0": 30, "z0": 10})
    with pytest.raises(ValueError, match=r"v0=80.0 m/s, z0=100.0 m.*h0 = .* = -44 m"):
        env.reset(options={"v0": 80.0})  # z0 = 100 m from the constructor
    # the boundary h0 = 0 is in the safe set
    _, info = env.reset(options={"v0": 30.0, "z0": 54.0})
    assert info["h"][0] == 0.0 and info["cost"] == 0.0
    assert AdaptiveCruiseEnv(v0=30.0, z0=54.0).reset()[1]["h"][0] == 0.0


def test_a_noisy_start_speed_must_stay_in_the_safe_set():
    # v0 = 30 +- 2 m/s from z0 = 55 m: the fastest start, 32 m/s, has h0 = 55 - 57.6 < 0
    match = r"v0_noise=2.0 m/s .*h0 = z0 - 1.8 \(v0 \+ v0_noise\) = -2.6 m"
    with pytest.raises(ValueError, match=match):
        AdaptiveCruiseEnv(v0=30.0, z0=55.0, v0_noise=2.0)
    env = AdaptiveCruiseEnv(v0_noise=2.0)
    with pytest.raises(ValueError, match=r"v0_noise=2.0 m/s \(from the reset options\)"):
        env.reset(options={"z0": 55.0})
    with pytest.raises(ValueError, match=r"v0_noise must be below v0.*v0=1.5"):
        env.reset(options={"v0": 1.5})  # the start speed could reach -0.5 m/s
    # h0 >= 0 at 32 m/s, but from 57.6 m no braking keeps the headway at any speed of the
    # range: no viable start to draw
    with pytest.raises(ValueError, match="no viable start speed"):
        env.reset(seed=0, options={"z0": 57.6})
    for seed in range(20):
        _, info = env.reset(seed=seed, options={"z0": 80.0})
        assert info["h"][0] >= 0.0 and env.viable(env.state)


@pytest.mark.parametrize(
    "options, match",
    [
        ({"v0": "30"}, r"options\['v0'\] must be a number"),
        ({"z0": None}, r"options\['z0'\] must be a number"),
        ({"v0": float("nan")}, r"options\['v0'\] must be a finite number"),
        ({"v0": 0.0}, "v0 .*must be > 0"),
        ({"z0": -1.0}, "gap"),
    ],
)
def test_bad_reset_option_values(options, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveCruiseEnv().reset(options=options)


def test_truncation_after_max_steps():
    env = AdaptiveCruiseEnv(max_episode_steps=3)
    env.reset()
    flags = [env.step(np.array([0.0]))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_control_spec_shares_the_model():
    env = AdaptiveCruiseEnv(v_d=25.0)
    obs, _ = env.reset()
    spec = env.control_spec()
    assert spec.system is env.system and spec.barrier is env.barrier and spec.n_barriers == 1
    inputs = spec.decoder.decode(obs, horizon=3)
    np.testing.assert_array_equal(inputs.x0, env.state)
    np.testing.assert_array_equal(inputs.x_ref, [0.0, 25.0, 0.0])
    assert inputs.barrier_params.shape == (1, 4, 0)
    assert isinstance(spec.backup, FullBrake)
    np.testing.assert_array_equal(spec.backup(env.state), env.system.u_lb)
    assert env.barrier(env.state, ()) == pytest.approx(100 - 1.8 * 30)


def test_reset_options_override_start():
    env = AdaptiveCruiseEnv()
    obs, _ = env.reset(options={"v0": 26.0, "z0": 90.0})
    np.testing.assert_array_equal(obs[:3], [0.0, 26.0, 90.0])
    obs, _ = env.reset()
    assert obs[1] == 30.0
    with pytest.raises(ValueError, match="v0"):
        env.reset(options={"v0": -1.0})


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"v0": 0.0}, "v0"),
        ({"v0": -3.0}, "v0"),
        ({"z0": -1.0}, "gap"),
        ({"v0": float("nan")}, "v0"),
        ({"z0": float("inf")}, "z0"),
        ({"v_d": float("nan")}, "v_d"),
        ({"m": float("inf")}, "m"),
        ({"v_d": 0.0}, "v_d"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"v0_noise": -1.0}, "v0_noise"),
        ({"v0_noise": 40.0}, "v0_noise"),
        ({"render_mode": "ascii"}, "render_mode"),
        ({"v0": "fast"}, "v0"),
        ({"v0": "30"}, "v0 must be a number"),
        ({"v_lead": True}, "v_lead must be a number"),
    ],
)
def test_bad_constructor_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveCruiseEnv(**kwargs)


@pytest.mark.parametrize("action", [[np.nan], [np.inf], [1.0, 2.0], "a"])
def test_bad_actions(action):
    env = AdaptiveCruiseEnv()
    env.reset()
    with pytest.raises(ValueError):
        env.step(action)


def test_actions_are_clipped_to_the_bounds():
    a, b = AdaptiveCruiseEnv(), AdaptiveCruiseEnv()
    a.reset()
    b.reset()
    o1, *_ = a.step(np.array([1e6]))
    o2, *_ = b.step(b.action_space.high)
    np.testing.assert_allclose(o1, o2, rtol=0, atol=1e-9)


def test_rgb_array_render():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([0.0], dtype=np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn
    env.close()
    assert AdaptiveCruiseEnv().render() is None  # no render_mode: warns, returns None
