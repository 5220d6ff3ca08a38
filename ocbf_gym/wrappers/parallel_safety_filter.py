"""``ParallelSafetyFilter``: the MPC safety filter for PettingZoo parallel environments."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from ..controllers import FilterResult, SafetyFilterController
from ..forms import CBFForm
from ..mpc import MPC, MPCSettings
from ..spec import ControlSpec
from .checks import check_action_space, check_filter_options, intervention_cost
from .vector_safety_filter import FilterBatch

__all__ = ["ParallelSafetyFilter"]


class ParallelSafetyFilter(BaseParallelWrapper):
    """Filter every agent's proposed action with its own MPC, decentralized.

    **Convention**: the parallel environment (its ``unwrapped``) exposes
    ``control_spec(agent) -> ControlSpec`` whose decoder reads *that agent's* observation; the
    other agents appear in it as barrier instances (e.g. ``CircleObstacle`` of the combined
    radius) whose parameters at every step of the horizon are their *predicted* positions.

    **Decentralized**: each agent solves its own filter problem
    (:class:`~ocbf_gym.controllers.SafetyFilterController`) from its own observation only, treating
    the others as moving obstacles that follow the prediction its decoder returns; it does not
    know the others' proposed or filtered actions.  The prediction is the environment's choice
    (the decoder's): ``unicycle_swarm_v0`` holds each neighbour's last applied input
    (v, omega) constant and rolls its pose forward through the unicycle model (Eq. 25,
    :func:`~ocbf_gym.envs.unicycle_world.predict_poses`), so the predicted path is an arc,
    exact only while the neighbour keeps that input; the double-integrator stub of the tests
    uses a constant-velocity prediction p_j(k) = p_j + k dt v_j.  Because every agent keeps
    its own CBF condition against the others' predicted motion, pairwise safety rests on that
    prediction; the filter reports ``info[agent]["cost"]`` from the environment, and the tests
    check it is 0.

    One compiled MPC is shared by every agent whose ``control_spec(agent)`` returns the *same*
    object (return one spec object for identical agents to compile once); each agent keeps its
    own warm start, fallback plan and backoff (an agent's rejected fast answers never send
    another agent's solves to IPOPT), so its actions do not depend on which agents share its
    MPC.  **Batched**: each step the first fast attempt of every agent of one MPC runs
    together (:mod:`ocbf_gym.mpc.batch`: one mapped call, or one thread per CPU); the retry,
    crossover and IPOPT run per agent where its answer was rejected.  The actions are those
    of the agents solved one after another (``batched=False``), bit for bit.

    ``infos[agent]["safety"]`` holds what :class:`~ocbf_gym.wrappers.SafetyFilter` reports
    (:meth:`~ocbf_gym.controllers.FilterResult.as_info`).  Fallbacks are those of the single-agent
    filter; ``step`` never raises on a solver failure.  An action for an agent not in
    ``possible_agents`` raises ``ValueError``, as ``unicycle_swarm_v0`` does.

    **Unfiltered actions**: an agent absent from the action dict, or whose action is ``None``,
    is not filtered: ``None`` is passed on to the environment as is, and the agent gets no
    ``"safety"`` info.  ``unicycle_swarm_v0`` documents both as "the agent stands still"
    (v = omega = 0, its backup input); the wrapper leaves their meaning to the environment.
    Actions for known agents that are no longer running are passed on unfiltered too.

    Args:
        env: a PettingZoo ``ParallelEnv`` with ``control_spec(agent)`` and ``Box`` action
            spaces in physical units, with the spec's input bounds.
        form: CBF form or its name (default ``"dcbf"``).
        horizon: N >= 1.
        backend: MPC backend (None: the default), shorthand for ``settings.backend``.
        settings: how the MPC is solved (:class:`~ocbf_gym.mpc.MPCSettings`).
        intervention_penalty: c >= 0; ``c * correction`` is subtracted from the agent's reward
            on a corrected step (off by default).
        intervention_tol, report_timing: as in :class:`~ocbf_gym.wrappers.SafetyFilter`.
        n_threads: most threads of the batched solve (None: one, or one per CPU for costly
            solves, :class:`~ocbf_gym.mpc.batch.BatchSolver`).
        batched: False: solve the agents one after another (the same actions).

    Raises:
        TypeError: if the env is not a ``ParallelEnv``, has no ``control_spec(agent)``, or an
            agent's action space is not a ``Box``.
        ValueError: if an agent's action space does not match its spec's input size or input
            bounds (up to float32 rounding), if a wrapper underneath changes an agent's
            observation or action space, or for bad options.
    """

    def __init__(
        self,
        env: ParallelEnv,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        backend: str | None = None,
        settings: MPCSettings | None = None,
        intervention_penalty: float = 0.0,
        intervention_tol: float = 1e-3,
        report_timing: bool = False,
        n_threads: int | None = None,
        batched: bool = True,
    ) -> None:
        if not isinstance(env, ParallelEnv):
            raise TypeError(f"ParallelSafetyFilter needs a PettingZoo ParallelEnv, got {env!r}")
        super().__init__(env)
        fn = getattr(env.unwrapped, "control_spec", None)
        if not callable(fn):
            raise TypeError(
                f"{type(env.unwrapped).__name__} has no control_spec(agent) method; a parallel "
                "safety filter needs one returning each agent's ControlSpec"
            )
        self.intervention_penalty = check_filter_options(
            intervention_penalty, report_timing=report_timing
        )
        self.report_timing = bool(report_timing)
        settings = MPCSettings.coerce(settings).with_backend(backend)
        self._mpcs: dict[int, tuple[ControlSpec, MPC]] = {}
        self._controllers: dict[Any, SafetyFilterController] = {}
        for agent in env.possible_agents:
            space = env.action_space(agent)
            if not isinstance(space, spaces.Box):
                raise TypeError(
                    f"agent {agent!r} has a {type(space).__name__} action space; the filter "
                    "needs a Box"
                )
            spec = fn(agent)
            if not isinstance(spec, ControlSpec):
                raise TypeError(
                    f"control_spec({agent!r}) returned {type(spec).__name__}, expected ControlSpec"
                )
            check_action_space(space, spec, agent)
            for what in ("observation_space", "action_space"):
                mine, base = getattr(env, what)(agent), getattr(env.unwrapped, what)(agent)
                if mine != base:
                    raise ValueError(
                        f"agent {agent!r}: the wrapped env's {what} {mine} differs from the "
                        f"base env's {base}; the filter needs the base env's own observations "
                        "and actions (put such wrappers outside the filter)"
                    )
            key = id(spec)
            if key not in self._mpcs:  # keep the spec alive so its id stays unique
                self._mpcs[key] = (spec, MPC.filter(spec, form, horizon, settings=settings))
            self._controllers[agent] = SafetyFilterController.from_mpc(
                spec, self._mpcs[key][1], intervention_tol=intervention_tol
            )
        self._index = {agent: i for i, agent in enumerate(self._controllers)}
        self._batch = FilterBatch(list(self._controllers.values()), n_threads, batched)
        self._obs: dict[Any, np.ndarray] = {}
        self.last_results: dict[Any, FilterResult] = {}

    @property
    def n_compiled(self) -> int:
        """Number of distinct compiled MPCs."""
        return len(self._mpcs)

    def controller(self, agent: Any) -> SafetyFilterController:
        """The filter controller of ``agent``."""
        return self._controllers[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        for ctrl in self._controllers.values():
            ctrl.reset()
        self._obs = dict(obs)
        self.last_results = {}
        return obs, infos

    def filter_actions(self, actions: dict[Any, Any]) -> dict[Any, np.ndarray | None]:
        """Filtered actions for the latest observations (results in ``last_results``).

        A ``None`` action, or one for an agent without a current observation (no longer
        running), is passed on unfiltered and gets no result.

        Raises:
            ValueError: for an agent not in ``possible_agents``.
        """
        if not self._obs:
            raise RuntimeError("call reset() before step()")
        for agent in actions:
            if agent not in self._controllers:
                raise ValueError(f"unknown agent {agent!r} in actions")
        out: dict[Any, np.ndarray | None] = {}
        todo = []
        for agent, action in actions.items():
            out[agent] = action  # stand-still request, or an agent no longer running
            if action is not None and agent in self._obs:
                todo.append(agent)
        results = self._batch.filter(
            [self._index[a] for a in todo], [self._obs[a] for a in todo], [actions[a] for a in todo]
        )
        self.last_results = dict(zip(todo, results, strict=True))
        for agent, result in self.last_results.items():
            out[agent] = result.applied.reshape(self.env.action_space(agent).shape)
        return out

    def step(self, actions: dict[Any, Any]):
        applied = self.filter_actions(actions)
        obs, rewards, terms, truncs, infos = self.env.step(applied)
        self._obs = dict(obs)
        rewards = dict(rewards)
        infos = {agent: dict(info) for agent, info in infos.items()}
        for agent, result in self.last_results.items():
            if agent in infos:
                infos[agent]["safety"] = result.as_info(timing=self.report_timing)
            cost = intervention_cost(result, self.intervention_penalty)
            if cost and agent in rewards:
                rewards[agent] = float(rewards[agent]) - cost
        return obs, rewards, terms, truncs, infos
