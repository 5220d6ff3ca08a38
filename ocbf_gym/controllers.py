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

import dataclasses
import warnings
from typing import Any

import numpy as np

from .forms import CBFForm
from .mpc import MPC, MPCSolution
from .spec import ControlSpec

__all__ = ["FALLBACKS", "MPCController", "MPCFailure", "spec_of"]

#: Accepted values of ``MPCController(fallback=...)``.
FALLBACKS = ("previous_plan", "backup", "raise")


class MPCFailure(RuntimeError):
    """Raised by a controller built with ``fallback="raise"`` when a solve fails."""

    def __init__(self, solution: MPCSolution) -> None:
        super().__init__(f"MPC solve failed with status {solution.status!r}")
        self.solution = solution


def spec_of(env: Any) -> ControlSpec:
    """The ``ControlSpec`` of an environment (looked up through wrappers).

    Raises:
        TypeError: if the environment does not provide ``control_spec()``.
    """
    base = getattr(env, "unwrapped", env)
    fn = getattr(base, "control_spec", None)
    if not callable(fn):
        raise TypeError(
            f"{type(base).__name__} has no control_spec() method; an MPC controller or "
            "safety filter needs one (see ocbf_gym.spec.ControlSpec and the README's "
            "'Your own environment' section)"
        )
    spec = fn()
    if not isinstance(spec, ControlSpec):
        raise TypeError(f"control_spec() returned {type(spec).__name__}, expected ControlSpec")
    return spec


@dataclasses.dataclass
class _Memory:
    plan: MPCSolution | None = None  # last successful solution
    age: int = 0  # steps since ``plan`` was computed
    last: MPCSolution | None = None  # last solution of any kind (for warm starts)


class MPCController:
    """The MPC as a policy: ``action, _ = ctrl.predict(obs)``.

    Args:
        spec: the task's :class:`~ocbf_gym.spec.ControlSpec`.
        horizon: MPC horizon N >= 1.
        form: a CBF form or its registry name.
        backend: MPC solver backend (see :data:`ocbf_gym.mpc.BACKENDS`; None: the default).
        fallback: what to do when a solve fails, one of :data:`FALLBACKS`.
        warm_start: warm-start each solve from the previous solution shifted by one stage.
        solver_options: passed to the solver.
        mpc_kwargs: further keyword arguments of :class:`~ocbf_gym.mpc.MPC`.
    """

    def __init__(
        self,
        spec: ControlSpec,
        horizon: int = 8,
        form: CBFForm | str = "dcbf",
        *,
        backend: str | None = None,
        fallback: str = "previous_plan",
        warm_start: bool = True,
        solver_options: dict[str, Any] | None = None,
        **mpc_kwargs: Any,
    ) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {fallback!r}; expected one of {FALLBACKS}")
        self.spec = spec
        self.mpc = MPC(
            spec, form, horizon, backend=backend, solver_options=solver_options, **mpc_kwargs
        )
        self.fallback = fallback
        self.warm_start = bool(warm_start)
        self._memory: dict[int, _Memory] = {}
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
        """Forget warm starts and plans (call between episodes)."""
        self._memory.clear()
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
            episode_start: (n_envs,) booleans; True drops that env's warm start.
            deterministic: ignored (the MPC is deterministic).

        Returns:
            (action, state): action (n_u,) or (n_envs, n_u), float32 like the action space.
        """
        obs = np.asarray(observation, dtype=float)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        starts = (
            np.zeros(len(batch), dtype=bool)
            if episode_start is None
            else np.asarray(episode_start, dtype=bool).reshape(-1)
        )
        actions = np.empty((len(batch), self.spec.system.n_u), dtype=np.float32)
        for i, row in enumerate(batch):
            if i < len(starts) and starts[i]:
                self._memory.pop(i, None)
            actions[i] = self.act(row, index=i)
        return (actions[0] if single else actions), state

    def act(self, obs: np.ndarray, index: int = 0) -> np.ndarray:
        """Solve for one observation and return the applied input (n_u,), float64."""
        inputs = self.spec.decoder.decode(obs, self.horizon)
        mem = self._memory.setdefault(index, _Memory())
        guess = mem.last if (self.warm_start and mem.last is not None) else None
        if guess is not None and not guess.success and mem.plan is not None:
            guess = None  # a failed iterate is a poor warm start; shift the last good plan
            w0 = self.mpc.shifted_guess(mem.plan, steps=mem.age + 1)
        else:
            w0 = guess
        sol = self.mpc.solve(inputs.x0, inputs.x_ref, inputs.barrier_params, warm_start=w0)
        self.n_solves += 1
        if sol.success:
            mem.plan, mem.age, mem.last = sol, 0, sol
            applied, how = sol.u0, None
        else:
            self.n_failures += 1
            mem.last = sol
            mem.age += 1
            if self.fallback == "raise":
                self.last_solution = sol
                raise MPCFailure(sol)
            applied, how = self._fallback_action(sol, mem, inputs.x0)
            self.n_fallbacks += 1
        sol = dataclasses.replace(sol, fallback=how, applied=np.asarray(applied, dtype=float))
        self.last_solution = sol
        return sol.applied

    def _fallback_action(self, sol: MPCSolution, mem: _Memory, x0: np.ndarray):
        if self.fallback == "previous_plan" and mem.plan is not None and mem.age < self.horizon:
            return mem.plan.u[mem.age].copy(), f"previous_plan[{mem.age}]"
        if self.spec.backup is not None:
            return self.spec.backup(x0), "backup"
        warnings.warn(
            f"MPC failed ({sol.status}) and the spec has no backup action; applying the "
            "solver's last iterate clipped to the input bounds",
            RuntimeWarning,
            stacklevel=3,
        )
        u = sol.u0 if np.all(np.isfinite(sol.u0)) else np.zeros(self.spec.system.n_u)
        return self.spec.system.clip_input(u), "solver_iterate"

    def __repr__(self) -> str:
        return f"MPCController({self.mpc!r}, fallback={self.fallback!r})"
