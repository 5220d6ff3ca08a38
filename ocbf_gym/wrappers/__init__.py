"""Wrappers: the MPC safety filter (Gymnasium and PettingZoo) and safety episode metrics.

- :class:`SafetyFilter`: ``gymnasium.ActionWrapper``; each step applies the safe action closest
  to the proposed one (``info["safety"]`` says what it did).
- :class:`ParallelSafetyFilter`: its PettingZoo twin, decentralized (one filter per agent,
  the agents' solves batched).
- :class:`VectorSafetyFilter`: the filter of every sub-env of a ``gymnasium.vector.VectorEnv``,
  one batched solve per step, the actions of one :class:`SafetyFilter` per sub-env.
- :class:`SafetyMetrics`: per-episode violations, interventions, fallbacks, solve times in
  ``info["episode"]`` and flat :data:`METRIC_KEYS` for SB3's ``Monitor``.
"""

from __future__ import annotations

from .checks import PENALTY_TYPES
from .metrics import METRIC_KEYS, SafetyMetrics, episode_summary
from .parallel_safety_filter import ParallelSafetyFilter
from .safety_filter import SafetyFilter
from .vector_safety_filter import VectorSafetyFilter

__all__ = [
    "METRIC_KEYS",
    "PENALTY_TYPES",
    "ParallelSafetyFilter",
    "SafetyFilter",
    "SafetyMetrics",
    "VectorSafetyFilter",
    "episode_summary",
]
