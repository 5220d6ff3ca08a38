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

__all__ = [
    "FALLBACKS",
    "MPCController",
    "MPCFailure",
    "PlanMemory",
    "check_same_task",
    "spec_of",
    "spec_signature",
]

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


def _plain_fields(obj: Any) -> tuple:
    """(name, value) of an object's plain numeric/string attributes (arrays as tuples)."""
    out = []
    for k, v in sorted(vars(obj).items()):
        if isinstance(v, (bool, int, float, str, np.integer, np.floating)):
            out.append((k, v if isinstance(v, str) else float(v)))
        elif isinstance(v, (tuple, list, np.ndarray)):
            try:
                arr = np.asarray(v)
            except ValueError:  # ragged nesting: not a plain numeric parameter
                continue
            if arr.dtype.kind in "biuf":
                out.append((k, tuple(arr.ravel().tolist())))
    return tuple(out)


def spec_signature(spec: ControlSpec) -> tuple:
    """What a controller's spec and an env's must share for the controller to be valid there:
    the system (type and plain parameters: dt, bounds, ...), the barrier (type and plain
    parameters), the number of barriers and the decoder (type and, for a dataclass decoder,
    its fields, e.g. the crowd's d_safe).  The cost is left out (a controller may track with
    its own)."""
    dec = spec.decoder
    dec_fields = dataclasses.astuple(dec) if dataclasses.is_dataclass(dec) else ()
    return (
        (type(spec.system).__name__, _plain_fields(spec.system)),
        (type(spec.barrier).__name__, _plain_fields(spec.barrier)),
        spec.n_barriers,
        (type(dec).__name__, repr(dec_fields)),
    )


def check_same_task(policy: Any, env: Any) -> None:
    """``ValueError`` if ``policy`` (anything with a ``spec``) was built for another task than
    ``env``'s ``control_spec()``: its model, barrier or observation layout would not be the
    env's, and nothing else would notice (two crowds of different agent radii share the
    observation size)."""
    spec = getattr(policy, "spec", None)
    if not isinstance(spec, ControlSpec):
        return
    try:
        env_spec = spec_of(env)
    except TypeError:
        return  # an env without control_spec(): nothing to compare
    mine, theirs = spec_signature(spec), spec_signature(env_spec)
    if mine != theirs:
        parts = ("system", "barrier", "number of barriers", "decoder")
        diff = [n for n, a, b in zip(parts, mine, theirs, strict=True) if a != b]
        raise ValueError(
            f"the policy's control spec does not match the env's ({', '.join(diff)} differ): "
            "build the controller from this env (MPCController.from_env(env, ...))"
        )


@dataclasses.dataclass
class PlanMemory:
    """Warm start and fallback state of one receding-horizon loop (one env of a batch).

    Shared by :class:`MPCController` and the safety filter, so both warm-start and fall back
    the same way.

    Attributes:
        plan: the last successful solution.
        age: steps since ``plan`` was computed.
        last: the last solution of any kind.
    """

    plan: MPCSolution | None = None
    age: int = 0
    last: MPCSolution | None = None

    def warm_start(self, mpc: MPC) -> MPCSolution | np.ndarray | None:
        """Guess for the next solve: the last solution shifted one stage, or, after a failure,
        the last good plan shifted by its age (a failed iterate is a poor warm start)."""
        if self.last is None or self.last.success or self.plan is None:
            return self.last
        return mpc.shifted_guess(self.plan, steps=self.age + 1)

    def record(self, sol: MPCSolution) -> None:
        """Remember ``sol``; a success becomes the plan, a failure ages the plan."""
        self.last = sol
        if sol.success:
            self.plan, self.age = sol, 0
        else:
            self.age += 1

    def fallback(
        self, sol: MPCSolution, spec: ControlSpec, x0: np.ndarray, *, use_plan: bool = True
    ) -> tuple[np.ndarray, str]:
        """(input, label) to apply after the failed ``sol``: the plan's next input while the
        plan lasts (if ``use_plan``), else ``spec.backup``, else the clipped solver iterate."""
        horizon = len(sol.u)
        if use_plan and self.plan is not None and self.age < horizon:
            return self.plan.u[self.age].copy(), f"previous_plan[{self.age}]"
        if spec.backup is not None:
            return spec.system.clip_input(spec.backup(x0)), "backup"
        warnings.warn(
            f"MPC solve failed ({sol.status}) and the spec has no backup action; applying the "
            "solver's last iterate clipped to the input bounds",
            RuntimeWarning,
            stacklevel=4,
        )
        u = sol.u0 if np.all(np.isfinite(sol.u0)) else np.zeros(spec.system.n_u)
        return spec.system.clip_input(u), "solver_iterate"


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
        inputs = self.spec.decoder.decode(obs, self.horizon)
        mem = self._memory.setdefault(index, PlanMemory())
        w0 = mem.warm_start(self.mpc) if self.warm_start else None
        sol = self.mpc.solve(inputs.x0, inputs.x_ref, inputs.barrier_params, warm_start=w0)
        self.n_solves += 1
        mem.record(sol)
        if sol.success:
            applied, how = sol.u0, None
        else:
            self.n_failures += 1
            if self.fallback == "raise":
                self.last_solution = sol
                raise MPCFailure(sol)
            applied, how = mem.fallback(
                sol, self.spec, inputs.x0, use_plan=self.fallback == "previous_plan"
            )
            self.n_fallbacks += 1
        sol = sol.annotated(how, np.asarray(applied, dtype=float))
        self.last_solution = sol
        return sol.applied

    def __repr__(self) -> str:
        return f"MPCController({self.mpc!r}, fallback={self.fallback!r})"
