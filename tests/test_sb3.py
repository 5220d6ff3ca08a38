"""Stable-baselines3 integration (issue 4): training with the filter, vector envs, evaluation."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.sb3 import SafetyMetricsCallback, make_safe_env, safe_env_fn
from ocbf_gym.wrappers import METRIC_KEYS, SafetyFilter, SafetyMetrics

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
ENV_KW = {"start_noise": 0.5}

torch.set_num_threads(1)


def _ppo(form, tmp_path, steps=2048):
    venv = DummyVecEnv([safe_env_fn(ENV_ID, form=form, horizon=1, env_kwargs=ENV_KW, rescale=True)])
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", n_steps=1024, batch_size=128)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    cb = SafetyMetricsCallback()
    model.learn(steps, callback=cb)
    return model, cb


def test_ppo_with_filter_has_no_violations(tmp_path):
    model, cb = _ppo("dcbf", tmp_path / "filtered")
    assert cb.total_steps == 2048
    assert cb.total_violations == 0
    assert cb.total_interventions > 0
    assert len(cb.episodes) > 0 and all(e["violations"] == 0 for e in cb.episodes)
    # the same counts arrive through Monitor's episode records
    assert all(ep["violations"] == 0 for ep in model.ep_info_buffer)
    with open(tmp_path / "filtered" / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert "safety/violations_total" in rows[0] and "safety/intervention_rate" in rows[0]
    assert float(rows[-1]["safety/violations_total"]) == 0


def test_ppo_without_filter_violates(tmp_path):
    # the control for the test above: the same training without the filter does collide
    _, cb = _ppo(None, tmp_path / "raw")
    assert cb.total_violations > 0
    assert cb.total_interventions == 0


def _check_vec(venv, n_steps=5):
    venv.reset()
    for _ in range(n_steps):
        actions = np.stack([venv.action_space.sample() for _ in range(venv.num_envs)])
        _, _, _, infos = venv.step(actions)
        assert all("safety" in info for info in infos)
    venv.close()


def test_dummy_and_subproc_vec_env():
    fn = safe_env_fn(ENV_ID, form="gocbf", horizon=4, env_kwargs=ENV_KW)
    _check_vec(DummyVecEnv([fn, fn]))
    _check_vec(SubprocVecEnv([fn, fn], start_method="fork"))
    # an already-built filtered env, shipped to a spawned worker by (cloud)pickling
    built = SafetyFilter(gym.make(ENV_ID), form="dcbf")
    _check_vec(SubprocVecEnv([lambda: built], start_method="spawn"))


def test_gym_make_vec():
    venv = gym.make_vec(
        ENV_ID,
        num_envs=2,
        vectorization_mode="sync",
        wrappers=[lambda e: SafetyMetrics(SafetyFilter(e, form="dcbf"))],
        max_episode_steps=20,
    )
    venv.reset(seed=0)
    with_safety = 0
    for _ in range(25):
        _, _, _, _, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
        with_safety += "safety" in infos and bool(np.all(infos["_safety"]))
    # every step: the autoreset step after the (simultaneous) truncation at step 20 carries the
    # certified filter's report of the new start (info["safety"] of its reset)
    assert with_safety == 25
    venv.close()


def test_mpc_controller_in_evaluate_policy():
    metrics = SafetyMetrics(gym.make(ENV_ID))
    env = Monitor(metrics, info_keywords=METRIC_KEYS)
    ctrl = MPCController.from_env(env, horizon=8, form=forms.GOCBF(s0=1.0, weight=1e2))
    rewards, lengths = evaluate_policy(
        ctrl, env, n_eval_episodes=2, deterministic=True, return_episode_rewards=True
    )
    assert len(rewards) == 2 and all(np.isfinite(rewards))
    assert [ep["l"] for ep in metrics.episodes] == list(lengths)
    assert all(ep["violations"] == 0 for ep in metrics.episodes)
    assert min(rewards) > 0  # it makes progress towards the goal


def test_make_safe_env_without_filter_records_metrics():
    env = make_safe_env(ENV_ID, form=None, env_kwargs={"max_episode_steps": 5})
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["episode"]["l"] == 5 and "violations" in info["episode"]


def test_make_safe_env_rejects_env_kwargs_with_an_instance():
    with pytest.raises(ValueError, match="env_kwargs"):
        make_safe_env(gym.make(ENV_ID), env_kwargs={"start_noise": 0.5})


def test_make_safe_env_rescale_is_outside_the_filter():
    # the agent acts in [-1, 1]; the filter sees (and the env gets) physical newtons
    env = make_safe_env("ocbf_gym/AdaptiveCruise-v0", rescale=True, monitor=False)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    env.reset(seed=0)
    *_, info = env.step(np.array([-1.0], dtype=np.float32))
    u_lb = env.unwrapped.system.u_lb
    np.testing.assert_allclose(info["safety"]["proposed"], u_lb, rtol=1e-6)


def test_cli_train(tmp_path, capsys):
    from ocbf_gym.cli import main

    rc = main(
        [
            "train",
            ENV_ID,
            "--algo",
            "a2c",
            "--filter",
            "dcbf",
            "--horizon",
            "1",
            "--steps",
            "200",
            "--eval-episodes",
            "1",
            "--env-kwargs",
            '{"max_episode_steps": 30}',
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    assert (tmp_path / "result.json").exists() and (tmp_path / "model.zip").exists()
    assert "train_violations: 0" in capsys.readouterr().out


def test_train_with_form_kwargs_uses_that_form(tmp_path, monkeypatch):
    """``--form-kwargs`` reaches the filter: GOCBF with s0 = 0.05 (not the default 1)."""
    import json

    import ocbf_gym.sb3 as sb3_mod
    from ocbf_gym.cli import main
    from ocbf_gym.training import train

    seen = []
    real = sb3_mod.safe_env_fn

    def spy(env_id, **kwargs):
        seen.append(kwargs["form"])
        return real(env_id, **kwargs)

    monkeypatch.setattr(sb3_mod, "safe_env_fn", spy)

    with pytest.raises(ValueError, match="without a filter form"):
        train(ENV_ID, form=None, form_kwargs={"s0": 0.05}, steps=10)
    with pytest.raises((ValueError, TypeError)):
        train(ENV_ID, form="gocbf", form_kwargs={"s0": -1.0}, steps=10)  # before training
    args = ["train", ENV_ID, "--algo", "a2c", "--filter", "gocbf", "--horizon", "2"]
    args += ["--form-kwargs", '{"s0": 0.05, "weight": 100}', "--steps", "60"]
    args += ["--eval-episodes", "1", "--env-kwargs", '{"max_episode_steps": 20}']
    assert main([*args, "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["form"] == "gocbf" and res["form_kwargs"] == {"s0": 0.05, "weight": 100}
    assert seen == [forms.GOCBF(s0=0.05, weight=100)]  # the training filter's form


def test_train_validates_its_counts_and_filter_only_options():
    from ocbf_gym.training import evaluate_agent, train

    for kw, match in (
        ({"steps": 0}, "steps"),
        ({"steps": 10.7}, "steps"),
        ({"n_envs": 0}, "n_envs"),
        ({"eval_episodes": -1}, "eval_episodes"),
        ({"form": None, "backend": "ipopt"}, "backend given without a filter form"),
        ({"form": None, "filter_kwargs": {"horizon": 2}}, "filter_kwargs"),
    ):
        with pytest.raises(ValueError, match=match):
            train(ENV_ID, **{"form": "dcbf", "steps": 64, **kw})
    with pytest.raises(ValueError, match="episodes"):
        evaluate_agent(None, ENV_ID, form=None, horizon=1, episodes=0)


def test_cli_train_names_bad_json_and_writes_standard_json(tmp_path):
    import json

    from ocbf_gym.cli import main

    base = ["train", ENV_ID, "--algo", "a2c", "--filter", "none", "--steps", "20"]
    with pytest.raises(SystemExit, match="--env-kwargs is not valid JSON"):
        main([*base, "--env-kwargs", "{bad", "--out", str(tmp_path / "a")])
    with pytest.raises(SystemExit, match="--form-kwargs must be a JSON object"):
        main([*base, "--form-kwargs", "[1, 2]", "--out", str(tmp_path / "a")])
    assert not (tmp_path / "a").exists()  # nothing written before the arguments are checked
    args = [*base, "--eval-episodes", "1", "--env-kwargs", '{"max_episode_steps": 10}']
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    text = (tmp_path / "b" / "result.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON token {c}"))


def test_train_with_an_observing_filter_skips_the_unfiltered_evaluation():
    """With observe_intervention the policy's observation is longer than the env's: training
    must skip the unfiltered evaluation (which would feed it the shorter one) and keep its
    result."""
    from ocbf_gym.training import train

    res = train(
        algo="ppo",
        form="dcbf",
        horizon=1,
        steps=64,
        eval_episodes=1,
        algo_kwargs={"n_steps": 64, "batch_size": 64},
        filter_kwargs={"observe_intervention": True},
    )
    assert res.eval and res.eval_unfiltered is None
    assert '"curve"' in res.to_json() and "NaN" not in res.to_json()
