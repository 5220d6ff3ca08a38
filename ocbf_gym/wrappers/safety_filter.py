"""``SafetyFilter``: the MPC safety filter as a Gymnasium action wrapper."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..controllers import FilterResult, SafetyFilterController
from ..forms import CBFForm
from ..mpc import MPCSettings
from ..spec import spec_of
from .checks import check_action_space, check_filter_options, check_unwrapped_io, intervention_cost

__all__ = ["SafetyFilter", "filter_below"]


class SafetyFilter(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Replace each proposed action by the closest safe one (MPC with a CBF form).

    Works on any environment whose ``unwrapped`` exposes ``control_spec()``
    (:class:`~ocbf_gym.spec.ControlSpec`); the filter is built from it, and each step its decoder
    reads x_0 and the barrier parameters off the latest observation.  Each step solves ::

        min ||u_0 - u_ref||^2 + rho sum_{k>=1} ||u_k||^2   s.t. dynamics, bounds, CBF form rows

    (:class:`~ocbf_gym.controllers.SafetyFilterController`; horizon 1 with ``DCBF`` is the
    CBF-QP of Eq. 6) and applies u_0.

    ``info["safety"]`` of every step holds the proposed and applied action, ``intervened``,
    ``correction``, the solver ``status``/``success``, the form's variables
    (``gamma``/``S``/``omega``, (n_barriers, N) or None), ``h`` along the plan, and ``fallback``
    (see :meth:`~ocbf_gym.controllers.FilterResult.as_info`).

    **Certified** (the default wherever the task declares a certificate,
    :mod:`ocbf_gym.certificates`): the problem also confines the last predicted state to a set
    that the task's backup keeps safe forever, so a feasible filter stays feasible for any
    proposal.  ``info["safety"]["certified"]`` says, every step, whether the applied action
    comes with that guarantee (a solved certified problem, the tail of the last certified
    plan, or the backup after it).  At ``reset`` the filter checks that the start is *viable*
    (the certified problem is feasible there); ``unviable_start`` says what happens if it is
    not: ``"report"`` (default: ``info["safety"] = {"certified": False, "viable": False}`` at
    reset, uncertified steps until the filter finds a certified plan) or ``"raise"``
    (``ValueError``).  ``certified=False`` gives the paper's filter.

    **Fallback**: on a failed solve, the next input of the last successful plan while it lasts,
    then the backup action (the certificate's, else the spec's: braking for the double
    integrator); reported in ``info["safety"]["fallback"]``.  ``step`` never raises on a solver
    failure (a malformed proposed action still raises ``ValueError``, as the base environments
    do).

    Args:
        env: the environment; its action space must be a ``Box`` in the physical units of its
            spec, with the spec's input bounds (put ``RescaleAction`` *outside* the filter).
        form: CBF form or its name (default ``"dcbf"``, gamma = 0.1).
        horizon: filter horizon N >= 1.
        backend: MPC backend (None: the default), shorthand for ``settings.backend``.
        settings: how the MPC is solved (:class:`~ocbf_gym.mpc.MPCSettings`: backend, solver
            options, tolerances, the filter cost's ``tail_weight``).
        intervention_penalty: coefficient c >= 0 of a penalty subtracted from the reward,
            ``c * correction`` (``penalty_type="correction"``) or ``c`` per corrected step
            (``"indicator"``).  0 (off) by default.
        penalty_type: one of :data:`~ocbf_gym.wrappers.checks.PENALTY_TYPES`.
        observe_intervention: append ``[intervened (0/1), applied - proposed (n_u)]`` of the
            previous step to the observation (zeros after reset).  The observation is then no
            longer what ``control_spec().decoder`` reads; the filter keeps the base one.
        intervention_tol: a step counts as an intervention when some input moved by more than
            this fraction of its range (default 1e-3; see
            :mod:`ocbf_gym.controllers.safety_filter`).
        report_timing: also put the solver's wall time ``solve_time`` [s] into
            ``info["safety"]`` (off by default: wall time differs between two runs with the
            same seed, and everything else in the info is deterministic, as Gymnasium's
            ``check_env`` requires; ``last_result.solution.solve_time`` always has it).
        certified: True: add the task's certificate (``ValueError`` if it has none); False:
            the paper's filter; None (default): certified when the task declares one.
        unviable_start: one of :data:`~ocbf_gym.wrappers.checks.UNVIABLE_START` (see **Certified**).

    Attributes:
        controller: the :class:`~ocbf_gym.controllers.SafetyFilterController` (its ``spec`` is
            the env's ControlSpec, its ``mpc`` the compiled problem).
        last_result: the :class:`~ocbf_gym.controllers.FilterResult` of the latest step.

    Raises:
        TypeError: if the action space is not a ``Box`` or the env has no ``control_spec()``.
        ValueError: if the action space does not match the spec's input size or its input
            bounds (up to float32 rounding), if an observation or action wrapper sits between
            the filter and the base env
            (:func:`~ocbf_gym.wrappers.checks.check_unwrapped_io`), or for bad options.
    """

    def __init__(
        self,
        env: gym.Env,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        backend: str | None = None,
        settings: MPCSettings | None = None,
        intervention_penalty: float = 0.0,
        penalty_type: str = "correction",
        observe_intervention: bool = False,
        intervention_tol: float = 1e-3,
        report_timing: bool = False,
        certified: bool | None = None,
        unviable_start: str = "report",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            certified=certified,
            unviable_start=unviable_start,
            form=form,
            horizon=horizon,
            backend=backend,
            settings=settings,
            intervention_penalty=intervention_penalty,
            penalty_type=penalty_type,
            observe_intervention=observe_intervention,
            intervention_tol=intervention_tol,
            report_timing=report_timing,
        )
        gym.ActionWrapper.__init__(self, env)
        if not isinstance(env.action_space, spaces.Box):
            raise TypeError(
                f"SafetyFilter needs a Box action space, got {type(env.action_space).__name__}"
            )
        spec = spec_of(env)
        n_u = spec.system.n_u
        check_action_space(env.action_space, spec)
        check_unwrapped_io(env)
        intervention_penalty = check_filter_options(
            intervention_penalty,
            penalty_type,
            unviable_start,
            observe_intervention=observe_intervention,
            report_timing=report_timing,
        )
        self.unviable_start = unviable_start
        self.controller = SafetyFilterController(
            spec,
            form,
            horizon,
            backend=backend,
            settings=settings,
            intervention_tol=intervention_tol,
            certified=certified,
        )
        self.intervention_penalty = float(intervention_penalty)
        self.penalty_type = penalty_type
        self.observe_intervention = bool(observe_intervention)
        self.report_timing = bool(report_timing)
        if self.observe_intervention:
            base = env.observation_space
            if not isinstance(base, spaces.Box) or len(base.shape) != 1:
                raise TypeError(
                    f"observe_intervention needs a flat Box observation space, got {base!r}"
                )
            self.observation_space = spaces.Box(
                np.concatenate([base.low, [0.0], np.full(n_u, -np.inf)]).astype(base.dtype),
                np.concatenate([base.high, [1.0], np.full(n_u, np.inf)]).astype(base.dtype),
                dtype=base.dtype,
            )
        self._obs: np.ndarray | None = None
        self._action_shape = env.action_space.shape  # checked above; read once, not per step
        self._flat_action = self._action_shape == (n_u,)
        self.last_result: FilterResult | None = None

    # ------------------------------------------------------------------ API
    def _augment(self, obs: np.ndarray, result: FilterResult | None) -> np.ndarray:
        if not self.observe_intervention:
            return obs
        n_u = self.controller.spec.system.n_u
        if result is None:
            extra = np.zeros(1 + n_u)
        else:
            extra = np.concatenate([[float(result.intervened)], result.applied - result.proposed])
        return np.concatenate([obs, extra]).astype(self.observation_space.dtype)

    @property
    def certified(self) -> bool:
        """Whether the filter solves the certified problem."""
        return self.controller.certified

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset()
        self._obs = obs
        self.last_result = None
        if self.controller.certified:
            viable = self.controller.check_start(obs)
            if not viable and self.unviable_start == "raise":
                raise ValueError(
                    f"the start state {self.controller.spec.decoder.decode(obs, 1).x0} is not "
                    "viable: the certified filter has no feasible plan there (no action keeps "
                    "it safe under the input bounds, as far as the certificate can tell); give "
                    "another start, or unviable_start='report' to run it uncertified"
                )
            info = {**info, "safety": {"certified": viable, "viable": viable}}
        return self._augment(obs, None), info

    def action(self, action: Any) -> np.ndarray:
        """The filtered action for the latest observation (also stored in ``last_result``)."""
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        result = self.controller.filter(self._obs, action)
        self.last_result = result
        # float64, not the space's float32: the environment sees the exact solver output
        if self._flat_action:
            return result.applied  # already of the space's shape (n_u,)
        return result.applied.reshape(self._action_shape)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        applied = self.action(action)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        result = self.last_result
        self._obs = obs
        info = dict(info)
        info["safety"] = result.as_info(timing=self.report_timing)
        if self.intervention_penalty:
            cost = intervention_cost(result, self.intervention_penalty, self.penalty_type)
            if cost:
                reward = float(reward) - cost
        if self.observe_intervention:
            obs = self._augment(obs, result)
        return obs, reward, terminated, truncated, info


def filter_below(env: Any) -> SafetyFilter | None:
    """The outermost :class:`SafetyFilter` in ``env``'s wrapper chain, or None.

    Wrappers outside a filter read its :attr:`SafetyFilter.last_result` through this (e.g. the
    solver's wall time, which ``info`` leaves out by default).
    """
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, SafetyFilter):
            return e
        e = e.env
    return None
