"""Timed closed-loop episodes shared by the benchmarks (not a benchmark itself)."""

from __future__ import annotations

import time


def timed_episode(env, ctrl, seed: int, steps: int) -> list[float]:
    """Wall time [s] of each ``ctrl.predict`` call over one episode of at most ``steps``.

    Resets the env with ``seed`` and the controller, then steps until the episode ends.
    """
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        action, _ = ctrl.predict(obs)
        times.append(time.perf_counter() - t0)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return times
