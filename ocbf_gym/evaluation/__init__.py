"""Episode evaluation: seeded episodes, metrics, resumable sweeps, statistics.

- :func:`evaluate` runs a controller or any SB3-style policy over seeded episodes of an env and
  returns per-episode :class:`EpisodeRecord` s and a Table-1 style summary;
- :func:`sweep` runs methods x env parameters x seeds serially, in a process pool or on Ray,
  appending each finished episode to a JSON-lines file and skipping recorded ones on re-runs;
- :func:`one_way_anova` gives Tables 2-3 (SS, DF, MS, F, p, F crit).
"""

from __future__ import annotations

from .episodes import (
    EpisodeRecord,
    EvaluationResult,
    RandomPolicy,
    evaluate,
    run_episode,
    summarize,
)
from .stats import AnovaTable, one_way_anova
from .sweep import (
    POLICIES,
    Method,
    SweepResult,
    Task,
    load_results,
    resolve_method,
    run_task,
    summarize_by,
    sweep,
)

__all__ = [
    "POLICIES",
    "AnovaTable",
    "EpisodeRecord",
    "EvaluationResult",
    "Method",
    "RandomPolicy",
    "SweepResult",
    "Task",
    "evaluate",
    "load_results",
    "one_way_anova",
    "resolve_method",
    "run_episode",
    "run_task",
    "summarize",
    "summarize_by",
    "sweep",
]
