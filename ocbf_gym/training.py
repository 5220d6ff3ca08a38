"""Train a stable-baselines3 agent with or without the MPC safety filter.

Library use: :func:`train` returns a :class:`TrainResult`; the command line is
``ocbf-gym train ENV --algo ppo --filter gocbf --horizon 8 --steps N`` (``--filter none`` for
no filter; :mod:`ocbf_gym.train_command`).  Needs the ``rl`` extra.

The agent acts in [-1, 1] (``RescaleAction`` outside the filter); the filter works in the
environment's physical units.  A filtered agent is trained and, by default, evaluated *with*
the filter (how it is deployed); ``TrainResult.eval_unfiltered`` also reports the same policy
without it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import forms
from .checks import check_int
from .forms import CBFForm

__all__ = ["ALGOS", "TrainResult", "evaluate_agent", "train"]

#: Algorithms :func:`train` accepts (continuous actions).
ALGOS = ("ppo", "sac", "td3", "a2c")


@dataclass
class TrainResult:
    """Outcome of one training run.

    Attributes:
        env_id, algo, form, horizon, steps, seed: the set-up (``form`` None: no filter).
        wall_time: training wall time [s].
        train_violations: steps with ``info["cost"] > 0`` during training (all sub-envs).
        train_episodes: episodes finished during training.
        train_interventions, train_fallbacks, train_infeasible: filter counts during training.
        intervention_rate: ``train_interventions / steps``.
        eval: mean per-episode metrics of the final policy, deployed as trained
            (``success_rate``, ``return``, ``violations`` (per episode), ``collision_rate``,
            ``interventions``, ``length``, ``final_distance`` (to the goal at the episode's end
            [m], from ``info["distance_to_goal"]``; NaN if the env does not report it)).
        eval_unfiltered: the same for the policy without the filter (None without one, and
            when the filter adds to the observation, ``observe_intervention=True``: the policy
            cannot run without it).
        curve: per training episode: ``timestep``, ``r``, ``l``, ``violations``,
            ``interventions``, ``is_success``.
        backend: the filter's MPC backend (None: the default).
        form_kwargs: the filter form's parameters (empty: the form's defaults).
        cpu_time: training CPU time of this process [s] (less sensitive than the wall time
            to other load on the machine; SubprocVecEnv workers are not included).
    """

    env_id: str
    algo: str
    form: str | None
    horizon: int
    steps: int
    seed: int
    wall_time: float
    train_violations: int
    train_episodes: int
    train_interventions: int
    train_fallbacks: int
    train_infeasible: int
    intervention_rate: float
    eval: dict[str, float]
    eval_unfiltered: dict[str, float] | None = None
    curve: list[dict[str, float]] = field(default_factory=list)
    backend: str | None = None
    cpu_time: float = float("nan")
    form_kwargs: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Everything but the curve."""
        out = asdict(self)
        out.pop("curve")
        return out

    def to_json(self) -> str:
        """Summary and curve as standard JSON (NaN/inf written as null)."""
        return json.dumps(_json_safe({**self.summary(), "curve": self.curve}), indent=1)


def _json_safe(value: Any) -> Any:
    """``value`` with NaN/inf floats as None (standard JSON has no NaN), nested too."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        return None
    return value


def _algo_class(name: str):
    try:
        import stable_baselines3 as sb3
    except ImportError as exc:  # pragma: no cover
        raise ImportError("training needs stable-baselines3: pip install 'ocbf_gym[rl]'") from exc
    key = name.lower()
    if key not in ALGOS:
        raise ValueError(f"unknown algorithm {name!r}; expected one of {ALGOS}")
    return getattr(sb3, key.upper())


def evaluate_agent(
    model: Any,
    env_id: str,
    *,
    form: CBFForm | str | None,
    horizon: int,
    env_kwargs: dict[str, Any] | None = None,
    filter_kwargs: dict[str, Any] | None = None,
    episodes: int = 20,
    seed: int = 10_000,
) -> dict[str, float]:
    """Mean episode metrics of ``model`` (deterministic actions) on seeded episodes.

    Episodes use seeds ``seed, seed + 1, ...`` (disjoint from training's by default).
    """
    from .sb3 import make_safe_env

    episodes = check_int("episodes", episodes, 1)
    env = make_safe_env(
        env_id,
        form=form,
        horizon=horizon,
        env_kwargs=env_kwargs,
        filter_kwargs=filter_kwargs,
        monitor=False,
        rescale=True,
    )
    records = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                dist = float(info.get("distance_to_goal", np.nan))
                records.append({**info["episode"], "final_distance": dist})
                break
    env.close()

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in records]))

    return {
        "success_rate": mean("is_success"),
        "return": mean("r"),
        "violations": mean("violations"),
        "collision_rate": float(np.mean([r["violations"] > 0 for r in records])),
        "interventions": mean("interventions"),
        "length": mean("l"),
        "final_distance": mean("final_distance"),
    }


def train(
    env_id: str = "ocbf_gym/DoubleIntegrator-v0",
    *,
    algo: str = "ppo",
    form: str | None = "gocbf",
    horizon: int = 8,
    backend: str | None = None,
    form_kwargs: dict[str, Any] | None = None,
    steps: int = 20_000,
    seed: int = 0,
    n_envs: int = 1,
    vec_env: str = "dummy",
    env_kwargs: dict[str, Any] | None = None,
    filter_kwargs: dict[str, Any] | None = None,
    algo_kwargs: dict[str, Any] | None = None,
    eval_episodes: int = 20,
    tensorboard_log: str | None = None,
    save_path: str | Path | None = None,
) -> TrainResult:
    """Train ``algo`` on ``env_id`` (with the filter ``form`` unless None) and evaluate it.

    Args:
        env_id: Gymnasium id.
        algo: one of :data:`ALGOS`.
        form: filter's CBF form name (``"gocbf"``, ``"dcbf"``, ...) or None for no filter.
        horizon: filter horizon N.
        backend: the filter's MPC backend (None: :data:`ocbf_gym.mpc.DEFAULT_BACKEND`).
        form_kwargs: parameters of the filter form (e.g. ``{"s0": 0.05, "weight": 1e4}`` for
            ``"gocbf"``); None: the form's defaults.
        steps: training environment steps (summed over sub-envs).
        seed: seed of the algorithm and of the training episodes.
        n_envs: parallel sub-environments; ``vec_env`` ``"dummy"`` or ``"subproc"``.
        env_kwargs, filter_kwargs, algo_kwargs: passed to ``gym.make``, :class:`SafetyFilter`,
            the algorithm.
        eval_episodes: episodes of the final evaluation (0: skip).
        tensorboard_log: SB3 TensorBoard directory (the callback's ``safety/`` keys land there).
        save_path: where to save the model (None: not saved).
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from .sb3 import SafetyMetricsCallback, safe_env_fn

    cls = _algo_class(algo)
    steps = check_int("steps", steps, 1)
    n_envs = check_int("n_envs", n_envs, 1)
    eval_episodes = check_int("eval_episodes", eval_episodes, 0)
    form_kwargs = dict(form_kwargs or {})
    unused = [
        name
        for name, value in (
            ("form_kwargs", form_kwargs),
            ("backend", backend),
            ("filter_kwargs", filter_kwargs),
        )
        if value
    ]
    if form is None and unused:
        raise ValueError(f"{', '.join(unused)} given without a filter form (form=None)")
    # the form object itself goes to the filters (validated here, before any training)
    filter_form = forms.make(form, **form_kwargs) if form is not None else None
    filter_kwargs = dict(filter_kwargs or {})
    if backend is not None:
        filter_kwargs["backend"] = backend
    fns = [
        safe_env_fn(
            env_id,
            form=filter_form,
            horizon=horizon,
            env_kwargs=env_kwargs,
            filter_kwargs=filter_kwargs,
            rescale=True,
        )
        for _ in range(n_envs)
    ]
    if vec_env == "subproc":
        venv = SubprocVecEnv(fns)
    elif vec_env == "dummy":
        venv = DummyVecEnv(fns)
    else:
        raise ValueError(f"vec_env must be 'dummy' or 'subproc', got {vec_env!r}")
    venv.seed(seed)
    model = cls(
        "MlpPolicy",
        venv,
        seed=seed,
        device="cpu",
        verbose=0,
        tensorboard_log=tensorboard_log,
        **(algo_kwargs or {}),
    )
    callback = SafetyMetricsCallback()
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=int(steps), callback=callback)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    venv.close()
    if save_path is not None:
        model.save(str(save_path))
    ev_kw = {"env_kwargs": env_kwargs, "filter_kwargs": filter_kwargs, "episodes": eval_episodes}
    ev = (
        evaluate_agent(model, env_id, form=filter_form, horizon=horizon, **ev_kw)
        if eval_episodes
        else {}
    )
    # without the filter the policy would see another observation if the filter adds to it
    observes = bool(dict(filter_kwargs or {}).get("observe_intervention", False))
    ev_raw = (
        evaluate_agent(model, env_id, form=None, horizon=horizon, **ev_kw)
        if eval_episodes and form is not None and not observes
        else None
    )
    return TrainResult(
        env_id=env_id,
        algo=algo,
        form=form,
        horizon=horizon,
        steps=int(model.num_timesteps),
        seed=seed,
        wall_time=wall,
        cpu_time=cpu,
        train_violations=callback.total_violations,
        train_episodes=len(callback.episodes),
        train_interventions=callback.total_interventions,
        train_fallbacks=callback.total_fallbacks,
        train_infeasible=callback.total_infeasible,
        intervention_rate=callback.total_interventions / max(callback.total_steps, 1),
        eval=ev,
        eval_unfiltered=ev_raw,
        curve=callback.episodes,
        backend=backend,
        form_kwargs=form_kwargs,
    )
