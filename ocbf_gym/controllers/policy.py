"""``MPCController``: the MPC as a policy with stable-baselines3's ``predict`` protocol.

``stable_baselines3.common.evaluation.evaluate_policy(ctrl, env)`` runs it as it would a
trained agent; batched observations from a vector env are solved one row at a time, each row
with its own warm start.

When a solve fails the controller does what its ``fallback`` says, and says so in
``last_solution.fallback`` (never a silent unsafe action):

``"previous_plan"`` (default)
    apply the next input of the last successful plan while that plan lasts (the shifted plan
    is the standard recursive-feasibility argument of MPC), then the spec's backup action;
``"backup"``
    apply the spec's backup action (e.g. braking for the double integrator) at once;
``"raise"``
    raise :class:`MPCFailure` (for experiments that must stop at the first infeasibility).

If the spec has no backup action, the last resort is the solver's own last iterate clipped
into the input bounds, reported as ``"solver_iterate"`` with a warning.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..forms import CBFForm
from ..mpc import MPC, MPCSettings, MPCSolution
from ..objectives import Objective, StageTerm
from ..spec import ControlSpec, spec_of
from .plan import PlanMemory

__all__ = ["FALLBACKS", "MPCController", "MPCFailure"]

#: Accepted values of ``MPCController(fallback=...)``.
FALLBACKS = ("previous_plan", "backup", "raise")


class MPCFailure(RuntimeError):
    """Raised by a controller built with ``fallback="raise"`` when a solve fails."""

    def __init__(self, solution: MPCSolution) -> None:
        super().__init__(f"MPC solve failed with status {solution.status!r}")
        self.solution = solution


class MPCController:
    """The MPC as a policy: ``action, _ = ctrl.predict(obs)``.

    Args:
        spec: the task's :class:`~ocbf_gym.spec.ControlSpec`.
        horizon: MPC horizon N >= 1.
        form: a CBF form or its registry name.
        backend: MPC solver backend (see :data:`ocbf_gym.mpc.BACKENDS`; None: the default),
            shorthand for ``settings.backend``.
        settings: how the MPC is solved (:class:`~ocbf_gym.mpc.MPCSettings`).
        fallback: what to do when a solve fails, one of :data:`FALLBACKS`.
        warm_start: warm-start each solve from the previous solution shifted by one stage.
        objective: the MPC's cost (default the spec's tracking cost of Eq. 23).
        stage_terms: extra per-stage rows with their own variables (e.g. a CLF).
    """

    def __init__(
        self,
        spec: ControlSpec,
        horizon: int = 8,
        form: CBFForm | str = "dcbf",
        *,
        backend: str | None = None,
        settings: MPCSettings | None = None,
        fallback: str = "previous_plan",
        warm_start: bool = True,
        objective: Objective | None = None,
        stage_terms: tuple[StageTerm, ...] = (),
    ) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {fallback!r}; expected one of {FALLBACKS}")
        if not isinstance(warm_start, (bool, np.bool_)):
            raise TypeError(f"warm_start must be True or False, got {warm_start!r}")
        self.spec = spec
        self.mpc = MPC(
            spec,
            form,
            horizon,
            objective=objective,
            stage_terms=stage_terms,
            settings=settings,
            backend=backend,
        )
        self.fallback = fallback
        self.warm_start = bool(warm_start)
        self._memory: dict[int, PlanMemory] = {}
        self.last_solution: MPCSolution | None = None
        self.n_solves = 0
        self.n_failures = 0
        self.n_fallbacks = 0

    @classmethod
    def from_env(
        cls, env: Any, horizon: int = 8, form: CBFForm | str = "dcbf", **kwargs: Any
    ) -> MPCController:
        """Build from ``env.unwrapped.control_spec()``."""
        return cls(spec_of(env), horizon=horizon, form=form, **kwargs)

    @property
    def form(self) -> CBFForm:
        return self.mpc.form

    @property
    def horizon(self) -> int:
        return self.mpc.horizon

    def reset(self) -> None:
        """Forget warm starts, plans and the MPC's solve history (call between episodes)."""
        self._memory.clear()
        self.mpc.reset()
        self.last_solution = None

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Action for ``observation``, stable-baselines3 style.

        Args:
            observation: (obs_dim,) or a batch (n_envs, obs_dim).
            state: ignored (the controller is not recurrent); returned as given.
            episode_start: (n_envs,) booleans (one per observation); True drops that env's warm
                start and resets the MPC's backoff (which the rows of a batch share).
            deterministic: ignored (the MPC is deterministic).

        Returns:
            (action, state): action (n_u,) or (n_envs, n_u), float32 like the action space.
        """
        obs = np.asarray(observation, dtype=float)
        if obs.ndim == 1 and episode_start is None:  # the common call, kept short
            return self.act(obs).astype(np.float32), state
        if obs.ndim not in (1, 2):
            raise ValueError(
                f"observation must be (obs_dim,) or a batch (n_envs, obs_dim), got shape "
                f"{obs.shape}"
            )
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        starts = (
            np.zeros(len(batch), dtype=bool)
            if episode_start is None
            else np.asarray(episode_start, dtype=bool).reshape(-1)
        )
        if starts.shape != (len(batch),):
            raise ValueError(
                f"episode_start must have one flag per observation ({len(batch)}), got "
                f"{np.shape(episode_start)}"
            )
        if starts.any():
            # a new episode must not inherit the MPC's backoff (shared by the batch's rows)
            self.mpc.reset()
        actions = np.empty((len(batch), self.spec.system.n_u), dtype=np.float32)
        for i, row in enumerate(batch):
            if starts[i]:
                self._memory.pop(i, None)
            actions[i] = self.act(row, index=i)
        return (actions[0] if single else actions), state

    def act(self, obs: np.ndarray, index: int = 0) -> np.ndarray:
        """Solve for one observation and return the applied input (n_u,), float64."""
        mem = self._memory.setdefault(index, PlanMemory())
        w0 = mem.warm_start(self.mpc) if self.warm_start else None
        sol = self.mpc.solve_observation(obs, None, w0)
        self.n_solves += 1
        mem.record(sol)
        if sol.success:
            applied, how = sol.u0, None
        else:
            self.n_failures += 1
            if self.fallback == "raise":
                self.last_solution = sol
                raise MPCFailure(sol)
            x0 = self.spec.decoder.decode(obs, self.horizon).x0
            applied, how = mem.fallback(
                sol, self.spec, x0, use_plan=self.fallback == "previous_plan"
            )
            self.n_fallbacks += 1
        sol = sol.annotated(how, np.asarray(applied, dtype=float))
        self.last_solution = sol
        return sol.applied

    def __repr__(self) -> str:
        return f"MPCController({self.mpc!r}, fallback={self.fallback!r})"
