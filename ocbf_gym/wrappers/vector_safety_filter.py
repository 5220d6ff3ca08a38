"""``VectorSafetyFilter``: the MPC safety filter for a Gymnasium vector env, one batched solve
per step for all sub-envs.

Every sub-env of a vector env runs the same task, so their filter problems are one compiled
MPC with different numbers.  Each step the filter prepares every sub-env's solve, runs the
first fast attempt of all of them together (:mod:`ocbf_gym.mpc.batch`: one call of the
compiled solver mapped over the batch, or one thread per CPU for costly solves), and finishes
each sub-env's solve from its answer: the retry, the crossover and IPOPT only for the sub-envs
whose fast answer was rejected.  Each sub-env keeps its own warm starts, plans, certified plan
and backoff (:meth:`~ocbf_gym.controllers.SafetyFilterController.twin`), so it applies bit for
bit the actions that one :class:`~ocbf_gym.wrappers.SafetyFilter` per sub-env would
(``tests/test_vector_filter.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from ..controllers import FilterResult, SafetyFilterController
from ..forms import CBFForm
from ..mpc import MPCSettings
from ..mpc.batch import BatchSolver
from ..spec import ControlSpec, spec_of, spec_signature
from .checks import check_action_space, check_filter_options, check_unwrapped_io, intervention_cost

__all__ = ["FilterBatch", "VectorSafetyFilter", "task_spec"]


class FilterBatch:
    """Filter controllers of one task whose solves are batched per shared MPC.

    Args:
        controllers: one :class:`~ocbf_gym.controllers.SafetyFilterController` per closed loop
            (built with :meth:`~ocbf_gym.controllers.SafetyFilterController.twin` or
            ``from_mpc``, so that loops of one MPC share its compiled solver).
        n_threads: most threads of each batched solve (None: as
            :class:`~ocbf_gym.mpc.batch.BatchSolver` decides); the actions do not depend on it.

    Attributes:
        batched: False: every controller solves alone, in turn (the same actions).
    """

    def __init__(
        self,
        controllers: Sequence[SafetyFilterController],
        n_threads: int | None = None,
        batched: bool = True,
    ) -> None:
        if not isinstance(batched, (bool, np.bool_)):
            raise TypeError(f"batched must be True or False, got {batched!r}")
        self.controllers = list(controllers)
        self.n_threads = n_threads
        self.batched = bool(batched)
        self._solvers: dict[int, BatchSolver] = {}
        BatchSolver(self.controllers[0].mpc, n_threads)  # validates n_threads now

    def solver(self, mpc) -> BatchSolver:
        """The :class:`~ocbf_gym.mpc.batch.BatchSolver` of ``mpc`` (made on first use)."""
        solver = self._solvers.get(id(mpc))
        if solver is None or solver.mpc is not mpc:
            solver = self._solvers[id(mpc)] = BatchSolver(mpc, self.n_threads)
        return solver

    def filter(self, indices: Sequence[int], obs: Sequence[Any], proposed: Sequence[Any]):
        """The :class:`~ocbf_gym.controllers.FilterResult` of controller ``indices[j]`` for
        ``obs[j]`` and ``proposed[j]``, each j (a list in that order).

        Raises:
            ValueError: for a malformed proposed action (before anything is solved).
        """
        ctrls = [self.controllers[i] for i in indices]
        pending = [c.begin(o, a) for c, o, a in zip(ctrls, obs, proposed, strict=True)]
        attempts: list[Any] = [None] * len(pending)
        if self.batched:
            groups: dict[int, list[int]] = {}
            for j, pend in enumerate(pending):
                if pend.mpc.wants_fast(pend.backoff):
                    groups.setdefault(id(pend.mpc), []).append(j)
            for js in groups.values():
                if len(js) < 2:
                    continue  # a batch of one is the solve alone
                got = self.solver(pending[js[0]].mpc).attempts([pending[j].request for j in js])
                if got is not None:
                    for j, attempt in zip(js, got, strict=True):
                        attempts[j] = attempt
        return [c.complete(p, a) for c, p, a in zip(ctrls, pending, attempts, strict=True)]


def task_spec(envs: Sequence[Any] | None, spec: ControlSpec | None) -> ControlSpec:
    """The :class:`~ocbf_gym.spec.ControlSpec` of the sub-envs ``envs`` (None: not reachable,
    e.g. in subprocesses), which must all be one task (:func:`~ocbf_gym.spec.spec_signature`),
    or ``spec`` if given (checked against them).

    Raises:
        TypeError: for a sub-env without ``control_spec()``, or no sub-envs and no ``spec``.
        ValueError: if the sub-envs (or ``spec``) are of different tasks.
    """
    if spec is not None and not isinstance(spec, ControlSpec):
        raise TypeError(f"spec must be a ControlSpec or None, got {type(spec).__name__}")
    if envs is None:
        if spec is None:
            raise TypeError(
                "the vector env's sub-envs are not reachable from this process (e.g. "
                "AsyncVectorEnv); give spec=env.unwrapped.control_spec() of one sub-env"
            )
        return spec
    specs = [spec_of(e) for e in envs]
    ref = spec if spec is not None else specs[0]
    sig = spec_signature(ref)
    for i, s in enumerate(specs):
        if spec_signature(s) != sig:
            raise ValueError(
                f"sub-env {i} is another task than {'spec' if spec is not None else 'sub-env 0'}"
                " (its control_spec() differs in system, barrier or observation layout): one "
                "filter needs sub-envs of one task"
            )
    return ref


def make_controllers(spec: ControlSpec, n: int, **kwargs: Any) -> list[SafetyFilterController]:
    """``n`` reset filter controllers of ``spec`` on one compiled problem (the first built
    with ``kwargs``, the others its :meth:`~SafetyFilterController.twin`)."""
    first = SafetyFilterController(spec, **kwargs)
    return [first] + [first.twin() for _ in range(n - 1)]


class VectorSafetyFilter(VectorWrapper):
    """Replace each sub-env's proposed action by the closest safe one, one batched solve a step.

    The filter of :class:`~ocbf_gym.wrappers.SafetyFilter` (same problem, fallbacks and
    certification) for every sub-env of a ``gymnasium.vector.VectorEnv``, with the same actions
    as one ``SafetyFilter`` per sub-env, solved together (see the module docstring).

    **Spec**: read from each sub-env (``env.unwrapped.envs[i].unwrapped.control_spec()``, as in
    ``SyncVectorEnv``), which must all be one task; a vector env whose sub-envs live elsewhere
    (``AsyncVectorEnv``) needs ``spec=``.

    **Autoreset** (``env.metadata["autoreset_mode"]``): ``NEXT_STEP`` (Gymnasium's default):
    a sub-env that ended is reset by the next ``step``, which ignores its action: it is not
    solved, its filter memory is reset and (certified) its new start is checked for
    viability, as ``SafetyFilter.reset`` would; ``SAME_STEP``: the same right after the
    step that ended it (that step's ``safety`` info is in ``info["final_info"]``);
    ``DISABLED``: only ``reset`` (with ``options["reset_mask"]``) resets.

    **Info**: ``info["safety"]`` is the vector-env form of each sub-env's
    :meth:`~ocbf_gym.controllers.FilterResult.as_info` (a dict of arrays, one row per sub-env,
    with ``info["_safety"]`` and ``info["safety"]["_<key>"]`` masks: Gymnasium's convention);
    a sub-env reset in the step gets ``SafetyFilter.reset``'s info instead (certified:
    ``certified`` and ``viable``; otherwise none).

    Args:
        env: the vector env; its single action space a ``Box`` in the spec's physical units
            with the spec's input bounds, observations the base env's own.
        form, horizon, backend, settings, certified: as for
            :class:`~ocbf_gym.wrappers.SafetyFilter`.
        intervention_tol, intervention_penalty, penalty_type, report_timing, unviable_start: as
            for ``SafetyFilter``.
        spec: the sub-envs' :class:`~ocbf_gym.spec.ControlSpec` (needed when they are not
            reachable; checked against them when they are).
        n_threads: most threads of the batched solve (None: one, or one per CPU for costly
            solves, :class:`~ocbf_gym.mpc.batch.BatchSolver`).
        batched: False: solve the sub-envs one after another (same actions; for comparison).

    Attributes:
        controllers: one :class:`~ocbf_gym.controllers.SafetyFilterController` per sub-env.
        last_results: the :class:`~ocbf_gym.controllers.FilterResult` of each sub-env in the
            latest step (None for a sub-env not filtered in it).

    Raises:
        TypeError: for an env that is not a ``VectorEnv``, a non-``Box`` action space, a
            sub-env without ``control_spec()``, or unreachable sub-envs without ``spec``.
        ValueError: for sub-envs of different tasks, action bounds other than the spec's, a
            wrapper that changes observations or actions below the filter, or bad options.
    """

    def __init__(
        self,
        env: VectorEnv,
        form: CBFForm | str = "dcbf",
        horizon: int = 1,
        *,
        backend: str | None = None,
        settings: MPCSettings | None = None,
        certified: bool | None = None,
        intervention_tol: float = 1e-3,
        intervention_penalty: float = 0.0,
        penalty_type: str = "correction",
        report_timing: bool = False,
        unviable_start: str = "report",
        spec: ControlSpec | None = None,
        n_threads: int | None = None,
        batched: bool = True,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        for what in ("single_observation_space", "single_action_space"):
            if getattr(env, what) != getattr(base, what):
                raise ValueError(
                    f"the wrapped vector env's {what} differs from the base env's; put vector "
                    "wrappers that change it outside the safety filter"
                )
        space = env.single_action_space
        if not isinstance(space, spaces.Box):
            raise TypeError(f"VectorSafetyFilter needs a Box action space, got {space!r}")
        envs = getattr(base, "envs", None)
        if envs is not None:
            for e in envs:
                check_unwrapped_io(e)
        spec = task_spec(envs, spec)
        check_action_space(space, spec)
        penalty = check_filter_options(
            intervention_penalty, penalty_type, unviable_start, report_timing=report_timing
        )
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        self.autoreset_mode = mode if isinstance(mode, AutoresetMode) else AutoresetMode(mode)
        self.task_spec = spec
        self.controllers = make_controllers(
            spec,
            self.num_envs,
            form=form,
            horizon=horizon,
            backend=backend,
            settings=settings,
            intervention_tol=intervention_tol,
            certified=certified,
        )
        self.batch = FilterBatch(self.controllers, n_threads, batched)
        self.intervention_penalty = float(penalty)
        self.penalty_type = penalty_type
        self.report_timing = bool(report_timing)
        self.unviable_start = unviable_start
        self._obs: list[Any] | None = None
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self.last_results: list[FilterResult | None] = [None] * self.num_envs

    @property
    def certified(self) -> bool:
        """Whether the filter solves the certified problem."""
        return self.controllers[0].certified

    def _rows(self, obs: Any) -> list[Any]:
        return [
            np.array(o, copy=True)
            for o in gym.vector.utils.iterate(self.single_observation_space, obs)
        ]

    def _restart(self, i: int, obs_i: Any) -> dict[str, Any]:
        """Reset sub-env ``i``'s filter at its new start ``obs_i``; its reset ``safety`` info."""
        ctrl = self.controllers[i]
        ctrl.reset()
        self.last_results[i] = None
        if not ctrl.certified:
            return {}
        viable = ctrl.check_start(obs_i)
        if not viable and self.unviable_start == "raise":
            raise ValueError(
                f"sub-env {i}: the start state {self.task_spec.decoder.decode(obs_i, 1).x0} is not "
                "viable: the certified filter has no feasible plan there; give another start, "
                "or unviable_start='report' to run it uncertified"
            )
        return {"safety": {"certified": viable, "viable": viable}}

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        mask = None
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
        obs, info = self.env.reset(seed=seed, options=options)
        rows = self._rows(obs)
        if self._obs is None or mask is None:
            self._obs = rows
            mask = np.ones(self.num_envs, dtype=bool)
        for i in np.flatnonzero(mask):
            self._obs[i] = rows[i]
            self._ended[i] = False
            info = self._add_info(info, self._restart(int(i), rows[i]), int(i))
        return obs, info

    def step(self, actions: Any):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        proposed = list(gym.vector.utils.iterate(self.single_action_space, actions))
        skip = self._ended if self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        todo = [i for i in range(self.num_envs) if skip is None or not skip[i]]
        results = self.batch.filter(todo, [self._obs[i] for i in todo], [proposed[i] for i in todo])
        applied = np.array([np.asarray(a, dtype=float).ravel() for a in proposed])
        for i in range(self.num_envs):
            self.last_results[i] = None
        for i, result in zip(todo, results, strict=True):
            applied[i] = result.applied
            self.last_results[i] = result
        shape = (self.num_envs, *self.single_action_space.shape)
        obs, rewards, terms, truncs, info = self.env.step(applied.reshape(shape))
        rows = self._rows(obs)
        ended = np.logical_or(terms, truncs)
        for i in range(self.num_envs):
            result = self.last_results[i]
            if skip is not None and skip[i]:  # reset by this step: a new start
                info = self._add_info(info, self._restart(i, rows[i]), i)
            elif result is not None:
                safety = {"safety": result.as_info(timing=self.report_timing)}
                if self.autoreset_mode == AutoresetMode.SAME_STEP and ended[i]:
                    info = self._add_info(info, {"final_info": safety}, i)
                    info = self._add_info(info, self._restart(i, rows[i]), i)
                else:
                    info = self._add_info(info, safety, i)
                rewards[i] -= intervention_cost(
                    result, self.intervention_penalty, self.penalty_type
                )
            self._obs[i] = rows[i]
        self._ended = ended.copy()
        return obs, rewards, terms, truncs, info
