"""Stable-baselines3 integration: log the safety filter's metrics during training.

Needs the ``rl`` extra (``pip install ocbf_gym[rl]``)::

    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from ocbf_gym.sb3 import SafetyMetricsCallback, make_safe_env

    env = make_safe_env("ocbf_gym/DoubleIntegrator-v0", form="gocbf", horizon=8)
    model = PPO("MlpPolicy", env).learn(10_000, callback=SafetyMetricsCallback())

Everything the callback logs goes under ``safety/`` in SB3's logger (so to stdout, CSV and
TensorBoard, whatever the logger is configured for).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from .forms import CBFForm
from .wrappers import METRIC_KEYS, SafetyFilter, SafetyMetrics

try:
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("ocbf_gym.sb3 needs stable-baselines3: pip install 'ocbf_gym[rl]'") from exc

__all__ = ["SafetyMetricsCallback", "make_safe_env", "safe_env_fn"]


def make_safe_env(
    env_id: str | gym.Env,
    *,
    form: CBFForm | str | None = "dcbf",
    horizon: int = 1,
    filter_kwargs: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    monitor_file: str | None = None,
    rescale: bool = False,
) -> gym.Env:
    """``gym.make`` + :class:`SafetyFilter` (unless ``form`` is None) + :class:`SafetyMetrics`
    + SB3 ``Monitor(info_keywords=METRIC_KEYS)``.

    Args:
        env_id: a registered id or an environment instance.
        form: CBF form (or name) of the filter; None for no filter (metrics still recorded).
        horizon: filter horizon N.
        filter_kwargs: further :class:`SafetyFilter` arguments.
        env_kwargs: ``gym.make`` keyword arguments (only with an id).
        monitor: wrap in SB3's ``Monitor`` (what ``model.ep_info_buffer`` reads).
        monitor_file: Monitor CSV path (None: none written).
        rescale: put ``RescaleAction`` to [-1, 1] outside the filter.

    Raises:
        ValueError: if ``env_kwargs`` is given with an environment instance.
    """
    if isinstance(env_id, str):
        env = gym.make(env_id, **(env_kwargs or {}))
    elif env_kwargs:
        raise ValueError("env_kwargs are only used with an env id, not an env instance")
    else:
        env = env_id
    if form is not None:
        # per-step solve times for SafetyCallback's log (off by default in the filter's info)
        kwargs = {"report_timing": True, **(filter_kwargs or {})}
        env = SafetyFilter(env, form=form, horizon=horizon, **kwargs)
    env = SafetyMetrics(env)
    if rescale:
        env = gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0))
    if monitor:
        env = Monitor(env, filename=monitor_file, info_keywords=METRIC_KEYS)
    return env


def safe_env_fn(env_id: str, **kwargs: Any) -> Callable[[], gym.Env]:
    """A picklable ``() -> env`` of :func:`make_safe_env`, for ``DummyVecEnv``/``SubprocVecEnv``."""
    return _EnvFn(env_id, kwargs)


class _EnvFn:
    def __init__(self, env_id: str, kwargs: dict[str, Any]) -> None:
        self.env_id, self.kwargs = env_id, kwargs

    def __call__(self) -> gym.Env:
        return make_safe_env(self.env_id, **self.kwargs)


class SafetyMetricsCallback(BaseCallback):
    """Count and log violations, interventions, fallbacks and solve times while training.

    Per environment step (over every sub-env of the VecEnv) it counts steps with
    ``info["cost"] > 0`` (violations), corrected steps, fallbacks, failed solves and solve
    times from ``info["safety"]``; per finished episode (the final step's ``info["episode"]``
    or flat :data:`~ocbf_gym.wrappers.METRIC_KEYS` from :class:`SafetyMetrics`) it stores the
    episode's record in :attr:`episodes`.  At the end of every rollout it logs

    ``safety/violations_total`` (since the start of training), ``safety/violations_rollout``,
    ``safety/intervention_rate`` (corrected / steps in the rollout), ``safety/fallbacks``,
    ``safety/infeasible``, ``safety/solve_time_ms_mean`` / ``_p95``, and the means over the
    episodes finished in the rollout ``safety/ep_violations``, ``safety/ep_interventions``,
    ``safety/ep_mean_correction``, ``safety/success_rate``.

    Attributes:
        total_violations, total_interventions, total_fallbacks, total_infeasible, total_steps:
            counters since training started.
        episodes: one dict per finished episode: ``timestep`` (the model's
            ``num_timesteps`` at its end), ``r``, ``l`` and the :data:`METRIC_KEYS` values.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.total_steps = 0
        self.total_violations = 0
        self.total_interventions = 0
        self.total_fallbacks = 0
        self.total_infeasible = 0
        self.episodes: list[dict[str, float]] = []
        self._reset_window()

    def _reset_window(self) -> None:
        self._w_steps = 0
        self._w_viol = 0
        self._w_int = 0
        self._w_fb = 0
        self._w_inf = 0
        self._w_times: list[float] = []
        self._w_eps: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        infos: Sequence[dict[str, Any]] = self.locals.get("infos", ())
        for info in infos:
            self._w_steps += 1
            self._w_viol += int(float(info.get("cost", 0.0)) > 0)
            s = info.get("safety")
            if s is not None:
                self._w_int += int(bool(s["intervened"]))
                self._w_fb += int(s["fallback"] is not None)
                self._w_inf += int(not s["success"])
                if "solve_time" in s:
                    self._w_times.append(float(s["solve_time"]))
            ep = info.get("episode")
            if ep is not None or "violations" in info:
                record = {"timestep": int(self.num_timesteps)}
                src = {**info, **(ep or {})}
                for k in ("r", "l", *METRIC_KEYS):
                    if k in src:
                        record[k] = float(src[k])
                self._w_eps.append(record)
                self.episodes.append(record)
        return True

    def _on_rollout_end(self) -> None:
        self.total_steps += self._w_steps
        self.total_violations += self._w_viol
        self.total_interventions += self._w_int
        self.total_fallbacks += self._w_fb
        self.total_infeasible += self._w_inf
        log = self.logger.record
        log("safety/violations_total", self.total_violations)
        log("safety/violations_rollout", self._w_viol)
        log("safety/intervention_rate", self._w_int / max(self._w_steps, 1))
        log("safety/fallbacks", self._w_fb)
        log("safety/infeasible", self._w_inf)
        if self._w_times:
            t = np.asarray(self._w_times) * 1e3
            log("safety/solve_time_ms_mean", float(t.mean()))
            log("safety/solve_time_ms_p95", float(np.percentile(t, 95)))
        if self._w_eps:
            for key, name in (
                ("violations", "ep_violations"),
                ("interventions", "ep_interventions"),
                ("mean_correction", "ep_mean_correction"),
                ("is_success", "success_rate"),
            ):
                vals = [e[key] for e in self._w_eps if key in e]
                if vals:
                    log(f"safety/{name}", float(np.mean(vals)))
        self._reset_window()

    def _on_training_end(self) -> None:
        if self._w_steps:  # steps after the last rollout end (off-policy algorithms)
            self._on_rollout_end()
