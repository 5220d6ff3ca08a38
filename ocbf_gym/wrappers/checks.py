"""What every safety-filter wrapper checks at construction, and the penalty they all charge.

The four wrappers (:class:`~ocbf_gym.wrappers.SafetyFilter`,
:class:`~ocbf_gym.wrappers.VectorSafetyFilter`, :class:`~ocbf_gym.sb3.VecSafetyFilter`,
:class:`~ocbf_gym.wrappers.ParallelSafetyFilter`) take the same options and sit on the same
kind of action space, so one function checks each, with one message.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..checks import as_real
from ..spec import ControlSpec

__all__ = [
    "PENALTY_TYPES",
    "UNVIABLE_START",
    "check_action_bounds",
    "check_action_space",
    "check_filter_options",
    "check_unwrapped_io",
    "intervention_cost",
]

#: Accepted values of ``penalty_type``: the penalty is ``c * correction`` or ``c`` per
#: intervention.
PENALTY_TYPES = ("correction", "indicator")
#: Accepted values of ``unviable_start``: report a start the certified filter cannot keep safe
#: in the reset info, or raise.
UNVIABLE_START = ("report", "raise")


def _who(agent: Any) -> str:
    return "" if agent is None else f"agent {agent!r}: "


def check_action_bounds(space: spaces.Box, spec: ControlSpec, agent: Any = None) -> None:
    """``ValueError`` unless the bounds of ``space`` are the spec's input bounds.

    The filter solves in the spec's units and hands its output to the env as is, so an action
    space in other units (e.g. behind ``RescaleAction``) would void the safety guarantee.  The
    comparison allows the rounding of float32 bounds (``rtol = atol = 1e-6``).
    """
    low = np.asarray(space.low, dtype=np.float64).ravel()
    high = np.asarray(space.high, dtype=np.float64).ravel()
    u_lb, u_ub = spec.system.u_lb, spec.system.u_ub
    if not (
        np.allclose(low, u_lb, rtol=1e-6, atol=1e-6)
        and np.allclose(high, u_ub, rtol=1e-6, atol=1e-6)
    ):
        raise ValueError(
            f"{_who(agent)}action space bounds [{low}, {high}] differ from the spec's input "
            f"bounds [{u_lb}, {u_ub}]; the filter needs actions in the spec's physical units "
            "(put RescaleAction outside the filter)"
        )


def check_action_space(space: spaces.Box, spec: ControlSpec, agent: Any = None) -> None:
    """``ValueError`` unless the Box ``space`` holds the spec's n_u inputs within its input
    bounds (:func:`check_action_bounds`); ``agent`` names the agent in the message."""
    n_u = spec.system.n_u
    if int(np.prod(space.shape)) != n_u:
        raise ValueError(
            f"{_who(agent)}action space of shape {space.shape} does not match the spec's "
            f"{n_u} inputs"
        )
    check_action_bounds(space, spec, agent)


def check_unwrapped_io(env: gym.Env) -> None:
    """``ValueError`` if a wrapper between the filter and the base env changes its I/O.

    The filter decodes x_0 from the observation it is handed and applies its action as is, so
    both must be the base env's own: an observation wrapper underneath (even one that keeps the
    shape, e.g. ``NormalizeObservation``) makes it solve for a state that does not exist, an
    action wrapper (e.g. ``TransformAction``) changes the safe action afterwards.  Plain
    wrappers (``TimeLimit``, ``OrderEnforcing``, ``RecordEpisodeStatistics``, ...) are fine.
    """
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, (gym.ObservationWrapper, gym.ActionWrapper)):
            raise ValueError(
                f"{type(e).__name__} sits between the safety filter and the environment: the "
                "filter needs the base env's own observations and actions; wrap the filter "
                "instead (e.g. NormalizeObservation(SafetyFilter(env)))"
            )
        e = e.env
    base = env.unwrapped
    for what in ("observation_space", "action_space"):
        if getattr(env, what) != getattr(base, what):
            raise ValueError(
                f"the wrapped env's {what} {getattr(env, what)} differs from the base env's "
                f"{getattr(base, what)}; put wrappers that change it outside the safety filter"
            )


def check_filter_options(
    intervention_penalty: Any,
    penalty_type: str | None = None,
    unviable_start: str | None = None,
    **flags: Any,
) -> float:
    """The wrappers' shared options checked; returns ``intervention_penalty`` as a float.

    Args:
        intervention_penalty: c >= 0, finite.
        penalty_type: one of :data:`PENALTY_TYPES` (None: the wrapper has no such option).
        unviable_start: one of :data:`UNVIABLE_START` (None: no such option).
        flags: options that must be True or False, by name (e.g. ``report_timing``).

    Raises:
        ValueError: for a penalty that is negative or not finite, an unknown penalty type or
            unviable-start policy; TypeError for a flag that is not a bool.
    """
    penalty = as_real("intervention_penalty", intervention_penalty)
    if not (np.isfinite(penalty) and penalty >= 0):
        raise ValueError(f"intervention_penalty must be finite and >= 0, got {penalty!r}")
    if penalty_type is not None and penalty_type not in PENALTY_TYPES:
        raise ValueError(f"penalty_type {penalty_type!r} not in {PENALTY_TYPES}")
    if unviable_start is not None and unviable_start not in UNVIABLE_START:
        raise ValueError(f"unviable_start must be one of {UNVIABLE_START}, got {unviable_start!r}")
    for name, value in flags.items():
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{name} must be True or False, got {value!r}")
    return float(penalty)


def intervention_cost(result: Any, coefficient: float, penalty_type: str = "correction") -> float:
    """What a filter step costs in reward: ``coefficient`` times the correction (or times 1
    for ``"indicator"``) when the filter intervened, else 0.

    Args:
        result: the step's :class:`~ocbf_gym.controllers.FilterResult`.
        coefficient: the wrapper's ``intervention_penalty`` c >= 0.
        penalty_type: one of :data:`PENALTY_TYPES`.
    """
    if coefficient <= 0 or not result.intervened:
        return 0.0
    return coefficient * (result.correction if penalty_type == "correction" else 1.0)
