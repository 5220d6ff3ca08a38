"""Run seeded episodes and record the metrics of Table 1 (and more) for each.

A *policy* is anything with the stable-baselines3 ``predict(obs, state, episode_start,
deterministic) -> (action, state)`` method: an :class:`~ocbf_gym.controllers.MPCController`,
an SB3 model, :class:`RandomPolicy`.  If it has ``reset()`` it is called at the start of every
episode (the MPC controller then drops its warm start).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ..checks import check_int
from ..controllers import check_same_task

__all__ = [
    "EpisodeRecord",
    "EvaluationResult",
    "RandomPolicy",
    "evaluate",
    "run_episode",
    "summarize",
]


@dataclass(frozen=True)
class EpisodeRecord:
    """Metrics of one episode (every field JSON-serialisable).

    Attributes:
        seed: the ``reset`` seed.
        success: the goal was reached without any collision (Sec. 5.3's definition);
            for envs without ``info["goal_reached"]``: the episode ended without a collision
            and was not cut short by a termination.
        collision: some step had ``info["cost"] > 0`` (a barrier violated).
        time: steps taken (Table 1's "time units").
        path_length: length of the travelled path [m] from ``info["position"]`` (NaN if the
            env does not report positions).
        min_h: smallest barrier value seen (``info["h_min"]`` or min of ``info["h"]``).
        infeasible_steps: steps whose MPC / filter solve failed.
        interventions: steps on which a safety filter changed the action (0 without one).
        solve_time_mean, solve_time_median, solve_time_p95, solve_time_max: per-solve wall
            time [s] (NaN without a solver).
        n_solves: solves made.
        return_: undiscounted return.
        terminated, truncated: how the episode ended.
        error: the message of an exception that stopped the episode, else None.
    """

    seed: int
    success: bool
    collision: bool
    time: int
    path_length: float
    min_h: float
    infeasible_steps: int
    interventions: int
    solve_time_mean: float
    solve_time_median: float
    solve_time_p95: float
    solve_time_max: float
    n_solves: int
    return_: float
    terminated: bool
    truncated: bool
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def failed(cls, seed: int, error: str) -> EpisodeRecord:
        """Record of an episode that raised ``error``."""
        nan = float("nan")
        return cls(
            seed, False, False, 0, nan, nan, 0, 0, nan, nan, nan, nan, 0, nan, False, False, error
        )


class RandomPolicy:
    """Uniformly random actions from the action space, seeded per episode (SB3 protocol)."""

    def __init__(self, action_space: gym.Space, seed: int | None = None) -> None:
        self.action_space = action_space
        self.action_space.seed(seed)

    def seed(self, seed: int | None) -> None:
        self.action_space.seed(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return self.action_space.sample(), state


def _check_max_steps(max_steps: Any) -> int | None:
    """``max_steps`` as an int >= 1, or None (the env's own limit)."""
    return None if max_steps is None else check_int("max_steps", max_steps, 1)


def _check_seeds(seeds: Iterable[Any]) -> list[int]:
    """``seeds`` as a non-empty list of ints >= 0 (ValueError naming a bad one)."""
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Iterable):
        raise ValueError(f"seeds must be a sequence of integers, got {seeds!r}")
    out = [check_int("every seed", s, 0) for s in seeds]
    if not out:
        raise ValueError("seeds must hold at least one seed, got none")
    return out


def _nanstat(values: Sequence[float], fn: Callable[[np.ndarray], float]) -> float:
    arr = np.asarray(values, dtype=float)
    return float(fn(arr)) if arr.size else float("nan")


def run_episode(
    env: gym.Env, policy: Any, seed: int, *, max_steps: int | None = None
) -> EpisodeRecord:
    """Run one episode of ``policy`` on ``env`` from ``env.reset(seed=seed)``.

    Solver statistics are read from ``info["safety"]`` (a safety-filter wrapper) and from
    ``policy.last_solution`` (an MPC controller), whichever exist.

    Args:
        env: a Gymnasium env (wrapped or not).
        policy: an object with SB3-style ``predict``.
        seed: reset seed; a :class:`RandomPolicy` is re-seeded with it too.
        max_steps: stop after this many steps, an integer >= 1 (default: until the env ends
            the episode).

    Raises:
        ValueError: for a seed that is not an integer >= 0 or a bad ``max_steps``.
    """
    seed = check_int("seed", seed, 0)
    max_steps = _check_max_steps(max_steps)
    obs, info = env.reset(seed=seed)
    if isinstance(policy, RandomPolicy):
        policy.seed(int(seed))
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    has_pos = "position" in info
    pos = np.asarray(info["position"], dtype=float) if has_pos else None
    path = 0.0 if has_pos else float("nan")
    min_h = _min_h(info)
    collision = bool(info.get("cost", 0.0) > 0)
    from ..wrappers.safety_filter import filter_below

    flt = filter_below(env)
    solve_times: list[float] = []
    infeasible = interventions = 0
    ret = 0.0
    steps = 0
    terminated = truncated = False
    episode_start = np.ones(1, dtype=bool)
    while True:
        action, _ = policy.predict(obs, episode_start=episode_start, deterministic=True)
        episode_start = np.zeros(1, dtype=bool)
        sol = getattr(policy, "last_solution", None)
        failed = False  # a step counts once even when both the policy's and a filter's fail
        if sol is not None:
            solve_times.append(float(sol.solve_time))
            failed = not sol.success
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        ret += float(reward)
        safety = info.get("safety")
        if isinstance(safety, Mapping):
            if flt is not None and flt.last_result is not None:
                solve_times.append(float(flt.last_result.solution.solve_time))
            elif "solve_time" in safety:
                solve_times.append(float(safety["solve_time"]))
            failed = failed or bool(safety.get("infeasible", False))
            interventions += int(bool(safety.get("intervened", False)))
        infeasible += int(failed)
        if has_pos and "position" in info:
            new = np.asarray(info["position"], dtype=float)
            path += float(np.linalg.norm(new - pos))
            pos = new
        min_h = min(min_h, _min_h(info))
        collision = collision or bool(info.get("cost", 0.0) > 0)
        if terminated or truncated or (max_steps is not None and steps >= max_steps):
            break
    if "goal_reached" in info:
        success = bool(info["goal_reached"]) and not collision
    else:
        success = not collision and not terminated
    return EpisodeRecord(
        seed=int(seed),
        success=success,
        collision=collision,
        time=steps,
        path_length=path,
        min_h=min_h,
        infeasible_steps=infeasible,
        interventions=interventions,
        solve_time_mean=_nanstat(solve_times, np.mean),
        solve_time_median=_nanstat(solve_times, np.median),
        solve_time_p95=_nanstat(solve_times, lambda a: np.percentile(a, 95)),
        solve_time_max=_nanstat(solve_times, np.max),
        n_solves=len(solve_times),
        return_=ret,
        terminated=bool(terminated),
        truncated=bool(truncated),
    )


def _min_h(info: Mapping[str, Any]) -> float:
    if "h_min" in info:
        return float(info["h_min"])
    h = np.asarray(info.get("h", []), dtype=float)
    return float(h.min()) if h.size else math.inf


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def summarize(records: Iterable[EpisodeRecord | Mapping[str, Any]]) -> dict[str, Any]:
    """Table 1's statistics of a group of episodes.

    Average time and distance are over the *successful* episodes (Sec. 5.3), as mean and sample
    standard deviation (ddof = 1).  Errored episodes count as failures and are also counted
    under ``errors``.

    Returns:
        dict with ``n``, ``success_rate``, ``collision_rate``, ``time_mean``, ``time_std``,
        ``distance_mean``, ``distance_std``, ``infeasible_steps_mean``, ``interventions_mean``,
        ``solve_time_median`` (median of the episodes' medians) [s], ``errors``.
    """
    recs = [r.to_dict() if isinstance(r, EpisodeRecord) else dict(r) for r in records]
    n = len(recs)
    ok = [r for r in recs if r.get("success")]
    t_mean, t_std = _mean_std([r["time"] for r in ok])
    d_mean, d_std = _mean_std([r["path_length"] for r in ok])
    fin = [r for r in recs if not r.get("error")]
    st = [_num(r.get("solve_time_median")) for r in fin]
    st = [v for v in st if np.isfinite(v)]
    return {
        "n": n,
        "success_rate": len(ok) / n if n else float("nan"),
        "collision_rate": sum(bool(r.get("collision")) for r in recs) / n if n else float("nan"),
        "time_mean": t_mean,
        "time_std": t_std,
        "distance_mean": d_mean,
        "distance_std": d_std,
        "infeasible_steps_mean": _mean_std([r["infeasible_steps"] for r in fin])[0],
        "interventions_mean": _mean_std([r["interventions"] for r in fin])[0],
        "solve_time_median": float(np.median(st)) if st else float("nan"),
        "errors": sum(1 for r in recs if r.get("error")),
    }


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate` returns: per-episode ``records`` and their ``summary``."""

    records: list[EpisodeRecord]
    summary: dict[str, Any] = field(default_factory=dict)


def evaluate(
    env: gym.Env | str,
    policy: Any,
    n_episodes: int = 10,
    *,
    seeds: Sequence[int] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    catch_errors: bool = True,
    check_task: bool = True,
) -> EvaluationResult:
    """Run ``policy`` over seeded episodes of an environment and summarise them.

    Args:
        env: an env instance or a registered id (``gym.make(env, **env_kwargs)``).
        policy: an SB3-style policy (``predict``), ``"random"``, or a callable
            ``policy(env) -> policy`` (e.g. ``lambda e: MPCController.from_env(e, form=...)``).
        n_episodes: number of episodes (an integer >= 1) when ``seeds`` is not given (seeds
            0..n-1).
        seeds: the reset seeds (non-empty, integers >= 0), one episode each.
        env_kwargs: keyword arguments of ``gym.make`` when ``env`` is an id.
        max_steps: per-episode step cap, an integer >= 1 (default: the env's own limit).
        catch_errors: record an episode that raises as an error (message in
            ``EpisodeRecord.error``) and go on; False re-raises.
        check_task: refuse a controller whose ``spec`` was built for another task than the
            env's (:func:`~ocbf_gym.controllers.check_same_task`); False for deliberate
            model or margin mismatch (robustness studies, an inflated safety radius).

    Returns:
        :class:`EvaluationResult` with one :class:`EpisodeRecord` per seed and
        :func:`summarize` of them.

    Raises:
        ValueError: for a bad ``n_episodes``, ``seeds`` or ``max_steps`` (before any episode
            runs), an unknown policy name, or ``env_kwargs`` with an env instance.
    """
    max_steps = _check_max_steps(max_steps)
    if seeds is None:
        seeds = range(check_int("n_episodes", n_episodes, 1))
    seeds = _check_seeds(seeds)
    if isinstance(env, str):
        env = gym.make(env, **dict(env_kwargs or {}))
    elif env_kwargs:
        raise ValueError("env_kwargs are only used with an env id, not an env instance")
    if isinstance(env, gym.vector.VectorEnv):
        raise TypeError(
            f"evaluate needs a single environment (an id or a gymnasium.Env), got the vector "
            f"env {type(env).__name__}; run one evaluate per env or use sweep(..., jobs=...)"
        )
    if isinstance(policy, str):
        if policy != "random":
            raise ValueError(f"unknown policy name {policy!r}; the only named policy is 'random'")
        policy = RandomPolicy(env.action_space)
    elif not hasattr(policy, "predict") and callable(policy):
        policy = policy(env)
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(
            f"policy must have an SB3-style predict(obs) method, got {type(policy).__name__}"
        )
    if check_task:
        check_same_task(policy, env)
    records = []
    for seed in seeds:
        try:
            records.append(run_episode(env, policy, seed, max_steps=max_steps))
        except Exception as exc:
            if not catch_errors:
                raise
            records.append(EpisodeRecord.failed(seed, f"{type(exc).__name__}: {exc}"))
    return EvaluationResult(records, summarize(records))
