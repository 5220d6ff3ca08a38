"""``SafetyMetrics``: per-episode safety statistics in ``info["episode"]``-style keys."""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["METRIC_KEYS", "SafetyMetrics", "episode_summary"]

#: Keys :class:`SafetyMetrics` adds to the final step's ``info`` (flat) and to ``info["episode"]``.
#: Pass them to SB3's ``Monitor(env, info_keywords=METRIC_KEYS)`` to have them in its episode
#: records (and so in ``model.ep_info_buffer`` and the monitor CSV).
METRIC_KEYS: tuple[str, ...] = (
    "violations",
    "interventions",
    "intervention_rate",
    "mean_correction",
    "fallbacks",
    "infeasible",
    "solve_time_mean",
    "solve_time_p95",
    "solve_time_max",
    "min_h",
    "is_success",
)


def episode_summary(
    costs: list[float],
    safety: list[dict[str, Any]],
    h_min: list[float],
    success: bool,
    solve_times: list[float] | None = None,
) -> dict[str, float]:
    """Aggregate one episode's per-step records into the :data:`METRIC_KEYS` values.

    Args:
        costs: ``info["cost"]`` of every step.
        safety: ``info["safety"]`` of every step (empty without a filter).
        h_min: smallest barrier value of every step (``info["h_min"]`` or ``min(info["h"])``).
        success: whether the episode ended at the goal.
        solve_times: the filter's solve time [s] of every step (None: read ``solve_time``
            from ``safety``, where a filter with ``report_timing=True`` puts it).

    Returns:
        ``violations`` (steps with cost > 0), ``interventions`` (corrected steps),
        ``intervention_rate`` (their fraction of the steps), ``mean_correction`` (mean
        ``||u_applied - u_proposed||`` over all steps), ``fallbacks`` (steps with a fallback
        action), ``infeasible`` (failed solves), ``solve_time_mean``/``_p95``/``_max`` [s]
        (NaN without a filter), ``min_h`` (smallest barrier
        value, +inf if none),
        ``is_success`` (SB3's name for success, read by its ``EvalCallback``).
    """
    n = max(len(costs), 1)
    if solve_times is None:
        solve_times = [s["solve_time"] for s in safety if "solve_time" in s]
    times = np.asarray(solve_times, dtype=float)
    return {
        "violations": int(sum(c > 0 for c in costs)),
        "interventions": int(sum(bool(s["intervened"]) for s in safety)),
        "intervention_rate": float(sum(bool(s["intervened"]) for s in safety) / n),
        "mean_correction": float(np.mean([s["correction"] for s in safety])) if safety else 0.0,
        "fallbacks": int(sum(s["fallback"] is not None for s in safety)),
        "infeasible": int(sum(not s["success"] for s in safety)),
        "solve_time_mean": float(times.mean()) if times.size else float("nan"),
        "solve_time_p95": float(np.percentile(times, 95)) if times.size else float("nan"),
        "solve_time_max": float(times.max()) if times.size else float("nan"),
        "min_h": float(min(h_min)) if h_min else float("inf"),
        "is_success": bool(success),
    }


class SafetyMetrics(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Record violations, interventions, fallbacks and solve times per episode.

    Put it *outside* a :class:`~ocbf_gym.wrappers.SafetyFilter` (it reads ``info["safety"]``)
    and inside SB3's ``Monitor``.  It also works without a filter (then interventions are 0 and
    solve times NaN).  On the step that ends an episode it adds

    - ``info["episode"]``: ``{"r": return, "l": length, "t": wall time [s]}`` (as Gymnasium's
      ``RecordEpisodeStatistics``) plus every :data:`METRIC_KEYS` entry;
    - the :data:`METRIC_KEYS` entries as flat ``info`` keys, so that
      ``Monitor(env, info_keywords=METRIC_KEYS)`` records them (Monitor replaces
      ``info["episode"]`` with its own dictionary).

    ``is_success`` is ``info["goal_reached"]`` (or an existing ``info["is_success"]``) of the
    last step.  ``episodes`` keeps every finished episode's dictionary.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        from .safety_filter import filter_below

        self._filter = filter_below(env)
        self.episodes: list[dict[str, float]] = []
        self._clear()

    def _clear(self) -> None:
        self._costs: list[float] = []
        self._safety: list[dict[str, Any]] = []
        self._hmin: list[float] = []
        self._times: list[float] = []
        self._return = 0.0
        self._t0 = time.perf_counter()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._clear()
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._return += float(reward)
        self._costs.append(float(info.get("cost", 0.0)))
        if "safety" in info:
            self._safety.append(info["safety"])
            result = getattr(self._filter, "last_result", None)
            if result is not None:
                self._times.append(float(result.solution.solve_time))
        if "h_min" in info:
            self._hmin.append(float(info["h_min"]))
        elif "h" in info and np.size(info["h"]):
            self._hmin.append(float(np.min(info["h"])))
        if terminated or truncated:
            success = bool(info.get("is_success", info.get("goal_reached", False)))
            times = self._times if self._filter is not None else None
            summary = episode_summary(self._costs, self._safety, self._hmin, success, times)
            episode = {
                "r": self._return,
                "l": len(self._costs),
                "t": time.perf_counter() - self._t0,
                **summary,
            }
            self.episodes.append(episode)
            info = {**info, **summary, "episode": episode}
            self._clear()
        return obs, reward, terminated, truncated, info
