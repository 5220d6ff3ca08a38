"""A method of a sweep: a policy (an MPC with a CBF form, or random), optionally behind a
safety filter, described by plain values so that it pickles to workers and compares in files."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from .. import forms as _forms
from ..mpc import MPCSettings
from .episodes import RandomPolicy

__all__ = ["POLICIES", "Method", "canonical", "freeze", "plain", "resolve_method"]


#: Policy kinds a :class:`Method` may use.
POLICIES = ("mpc", "random")


def plain(value: Any) -> Any:
    """``value`` with NumPy scalars and arrays (also nested in lists, tuples and dicts) turned
    into plain Python values, so that they serialise to JSON and give stable task keys."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {plain(k): plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    return value


def canonical(value: Any) -> Any:
    """``value`` for comparisons of settings: plain Python, numbers (not bools) as floats,
    tuples as lists."""
    value = plain(value)
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    return value


def freeze(mapping: Mapping[str, Any] | None) -> tuple[tuple[str, Any], ...]:
    """A mapping as a sorted tuple of (key, plain value) pairs (picklable, comparable)."""
    return tuple(sorted((str(k), plain(v)) for k, v in dict(mapping or {}).items()))


@dataclass(frozen=True)
class Method:
    """One method of a sweep: a policy, optionally behind a safety filter.

    Args:
        label: name in the results and tables (unique within a sweep).
        form: CBF form registry name of the MPC controller (``policy="mpc"``), e.g.
            ``"odcbf"``, ``"gocbf"``; ignored for ``policy="random"``.
        form_kwargs: keyword arguments of :func:`ocbf_gym.forms.make`.
        horizon: MPC horizon N.
        policy: one of :data:`POLICIES`.
        filter_form: if set, wrap the env in :class:`~ocbf_gym.wrappers.SafetyFilter` with
            this form (and ``filter_kwargs``, ``filter_horizon``).
        settings: how the MPCs of the controller and the filter are solved
            (:class:`~ocbf_gym.mpc.MPCSettings` or a mapping of its fields; stored as plain
            values so that tasks pickle and records compare).
        fallback: the MPC controller's fallback on a failed solve.
        backend: MPC backend of the controller and the filter, shorthand for
            ``settings.backend`` (None: the package default at the time the worker builds
            it); each record stores the backend actually used.

    Raises:
        ValueError: for an unknown policy kind or CBF form name, or bad form parameters.
    """

    label: str
    form: str | None = None
    form_kwargs: Mapping[str, Any] | tuple = ()
    horizon: int = 8
    policy: str = "mpc"
    filter_form: str | None = None
    filter_kwargs: Mapping[str, Any] | tuple = ()
    filter_horizon: int = 1
    settings: MPCSettings | Mapping[str, Any] | tuple | None = None
    fallback: str = "previous_plan"
    backend: str | None = None

    def __post_init__(self) -> None:
        for name in ("form_kwargs", "filter_kwargs"):
            object.__setattr__(self, name, freeze(dict(getattr(self, name))))
        raw = dict(self.settings) if isinstance(self.settings, tuple) else self.settings
        try:
            settings = MPCSettings.coerce(raw).with_backend(self.backend)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"method {self.label!r}: {exc}") from exc
        object.__setattr__(self, "settings", freeze(settings.to_dict()))
        object.__setattr__(self, "backend", settings.backend)
        if self.policy not in POLICIES:
            raise ValueError(
                f"method {self.label!r}: unknown policy {self.policy!r}; expected one of {POLICIES}"
            )
        if self.policy == "mpc":
            if self.form is None:
                raise ValueError(f"method {self.label!r}: an 'mpc' method needs a CBF form name")
            try:
                _forms.make(self.form, **dict(self.form_kwargs))
            except ValueError as exc:
                raise ValueError(f"method {self.label!r}: {exc}") from exc
        if self.filter_form is not None:
            try:
                _forms.make(self.filter_form, **dict(self.filter_kwargs))
            except ValueError as exc:
                raise ValueError(f"method {self.label!r} (filter): {exc}") from exc

    @property
    def mpc_settings(self) -> MPCSettings:
        """The stored settings as an :class:`~ocbf_gym.mpc.MPCSettings`."""
        return MPCSettings.from_dict(dict(self.settings))

    def build(self, env: gym.Env) -> tuple[gym.Env, Any]:
        """(possibly filtered env, policy) for ``env``."""
        settings = self.mpc_settings
        if self.filter_form is not None:
            from ..wrappers import SafetyFilter

            env = SafetyFilter(
                env,
                form=_forms.make(self.filter_form, **dict(self.filter_kwargs)),
                horizon=self.filter_horizon,
                settings=settings,
            )
        if self.policy == "random":
            return env, RandomPolicy(env.action_space)
        from ..controllers import MPCController

        ctrl = MPCController.from_env(
            env,
            horizon=self.horizon,
            form=_forms.make(self.form, **dict(self.form_kwargs)),
            fallback=self.fallback,
            settings=settings,
        )
        return env, ctrl


def resolve_method(method: Method | Mapping[str, Any], known: Mapping[str, Method] | None = None):
    """A :class:`Method` from a Method, a mapping of its fields, or a name in ``known``.

    Raises:
        ValueError: for a name that is not in ``known`` (the message lists the known ones).
    """
    if isinstance(method, Method):
        return method
    if isinstance(method, str):
        if known and method in known:
            return known[method]
        names = ", ".join(known) if known else "(none: pass Method objects)"
        raise ValueError(f"unknown method name {method!r}; known methods: {names}")
    if isinstance(method, Mapping):
        return Method(**method)
    raise TypeError(f"a method must be a Method, a mapping or a name, got {type(method).__name__}")
