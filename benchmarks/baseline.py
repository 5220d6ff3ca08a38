"""The naive baseline of the speed benchmark: ``casadi.Opti()`` + IPOPT, as a typical user writes.

The same MPC as :class:`ocbf_gym.mpc.MPC` (Eq. 7 with a CBF form of Eqs. 11/13/14/17/19, the
tracking cost of Eq. 23, state and input bounds), written the textbook way:

* decision variables ``X`` (n_x, N+1), ``U`` (n_u, N) and the form's ``V`` (n_barriers, N) of
  ``Opti``, the initial state, goal and barrier parameters as ``opti.parameter``; the CBF row of
  stage k written on ``X[:, k+1]`` (the usual layout; :mod:`ocbf_gym.mpc` writes it through the
  dynamics instead);
* IPOPT with its **default options** -- only its printing is switched off (``print_level 0``,
  ``sb yes``, ``print_time False``), which does not change the algorithm (IPOPT's default
  tolerance is 1e-8);
* a **primal warm start**: ``opti.set_initial`` with the previous solution (not shifted), cold
  start (x held at x_0, u = 0, the form's default variable) at the first step;
* ``opti.solve()`` each step; a failure (``RuntimeError``) is caught, counted and the spec's
  backup action applied.

It exists to be measured against (``benchmarks/solve_time.py``) and to cross-check the fast
backends' closed loops (``tests/test_backends.py``); use :class:`~ocbf_gym.mpc.MPC` for work.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from ocbf_gym import forms as _forms
from ocbf_gym.checks import check_int
from ocbf_gym.forms import CBFForm
from ocbf_gym.spec import ControlSpec

__all__ = ["OptiBaseline"]

_QUIET = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}


class OptiBaseline:
    """Opti + IPOPT MPC with the policy interface of :class:`~ocbf_gym.MPCController`.

    Args:
        spec: the task (its system, barrier, cost Q/R/P, decoder and backup are used).
        horizon: N >= 1.
        form: a CBF form or its registry name.

    Attributes:
        last_solve_time: wall time of the last ``opti.solve()`` [s].
        last_iterations: IPOPT iterations of the last solve.
        last_success: whether the last solve succeeded.
        last_x, last_u: the last predicted states (N+1, n_x) and inputs (N, n_u).
        n_failures: failed solves so far.
    """

    def __init__(self, spec: ControlSpec, horizon: int = 8, form: CBFForm | str = "dcbf") -> None:
        if not isinstance(spec, ControlSpec):
            raise TypeError(
                f"spec must be an ocbf_gym.spec.ControlSpec (e.g. env.unwrapped.control_spec()), "
                f"got {type(spec).__name__}"
            )
        horizon = check_int("horizon", horizon, 1)
        self.spec = spec
        self.form = _forms.resolve(form)
        self.horizon = N = int(horizon)
        self.form.check_horizon(N)
        sys, bar, nb = spec.system, spec.barrier, spec.n_barriers
        npar = bar.n_params
        opti = ca.Opti()
        X = opti.variable(sys.n_x, N + 1)
        U = opti.variable(sys.n_u, N)
        has_v = self.form.variable is not None and nb > 0
        V = opti.variable(nb, N) if has_v else None
        x0 = opti.parameter(sys.n_x)
        x_ref = opti.parameter(sys.n_x)
        bp = [opti.parameter(npar, N + 1) for _ in range(nb)] if npar else [None] * nb
        Q, R, P = (ca.DM(m) for m in (spec.cost.Q, spec.cost.R, spec.cost.P))
        J = 0
        opti.subject_to(X[:, 0] == x0)
        for k in range(N):
            e = X[:, k] - x_ref
            J += ca.bilin(Q, e, e) + ca.bilin(R, U[:, k], U[:, k])
            opti.subject_to(X[:, k + 1] == sys.step_expr(X[:, k], U[:, k]))
            opti.subject_to(opti.bounded(sys.u_lb, U[:, k], sys.u_ub))
            for j in range(sys.n_x):
                lo, hi = sys.x_lb[j], sys.x_ub[j]
                if np.isfinite(lo):
                    opti.subject_to(X[j, k + 1] >= lo)
                if np.isfinite(hi):
                    opti.subject_to(X[j, k + 1] <= hi)
            for i in range(nb):

                def h(col: int, i: int = i):
                    p = bp[i][:, col] if npar else ca.DM.zeros(0, 1)
                    return bar.expr(X[:, col], p)

                v = V[i, k] if has_v else None
                row = self.form.constraint(k, h(0), h(k), h(k + 1), v)
                if row is not None:
                    opti.subject_to(row >= 0)
                if has_v:
                    lo, hi = self.form.variable_bounds
                    if np.isfinite(lo):
                        opti.subject_to(V[i, k] >= lo)
                    if np.isfinite(hi):
                        opti.subject_to(V[i, k] <= hi)
                    J += self.form.cost(v)
        e = X[:, N] - x_ref
        J += ca.bilin(P, e, e)
        opti.minimize(J)
        opti.solver("ipopt", dict(_QUIET))
        self._opti, self._X, self._U, self._V = opti, X, U, V
        self._x0, self._x_ref, self._bp = x0, x_ref, bp
        self._prev: dict[str, np.ndarray] | None = None
        self.last_solve_time = float("nan")
        self.last_iterations = -1
        self.last_success = False
        self.last_x: np.ndarray | None = None
        self.last_u: np.ndarray | None = None
        self.n_failures = 0

    @classmethod
    def from_env(cls, env: Any, horizon: int = 8, form: CBFForm | str = "dcbf") -> OptiBaseline:
        """Build from ``env.unwrapped.control_spec()``."""
        return cls(env.unwrapped.control_spec(), horizon=horizon, form=form)

    def reset(self) -> None:
        """Forget the warm start."""
        self._prev = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Solve for one observation and return the applied input (n_u,)."""
        opti, N = self._opti, self.horizon
        inputs = self.spec.decoder.decode(obs, N)
        for name, arr in (
            ("x0", inputs.x0),
            ("x_ref", inputs.x_ref),
            ("barrier_params", inputs.barrier_params),
        ):
            if arr is not None and not np.all(np.isfinite(np.asarray(arr, dtype=float))):
                raise ValueError(
                    f"the observation must be finite: its decoded {name} is {np.asarray(arr)}"
                )
        opti.set_value(self._x0, inputs.x0)
        opti.set_value(self._x_ref, inputs.x_ref)
        for i, par in enumerate(self._bp):
            if par is not None:
                opti.set_value(par, inputs.barrier_params[i].T)
        if self._prev is None:
            opti.set_initial(self._X, np.repeat(inputs.x0[:, None], N + 1, axis=1))
            opti.set_initial(self._U, 0.0)
            if self._V is not None:
                opti.set_initial(self._V, self.form.variable_guess())
        else:
            opti.set_initial(self._X, self._prev["X"])
            opti.set_initial(self._U, self._prev["U"])
            if self._V is not None:
                opti.set_initial(self._V, self._prev["V"])
        t0 = time.perf_counter()
        try:
            sol = opti.solve()
            self.last_solve_time = time.perf_counter() - t0
            self.last_success = True
            val = sol.value
        except RuntimeError:
            self.last_solve_time = time.perf_counter() - t0
            self.last_success = False
            self.n_failures += 1
            val = opti.debug.value
        stats = opti.stats()
        self.last_iterations = int(stats.get("iter_count", -1))
        X = np.asarray(val(self._X), dtype=float).reshape(-1, N + 1)
        U = np.asarray(val(self._U), dtype=float).reshape(-1, N)
        self._prev = {"X": X, "U": U}
        if self._V is not None:
            self._prev["V"] = np.asarray(val(self._V), dtype=float).reshape(-1, N)
        self.last_x, self.last_u = X.T.copy(), U.T.copy()
        if self.last_success:
            return U[:, 0].copy()
        if self.spec.backup is not None:
            return self.spec.backup(inputs.x0)
        return self.spec.system.clip_input(U[:, 0])

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3-style ``predict`` for one observation (obs_dim,)."""
        if episode_start is not None and bool(np.asarray(episode_start).any()):
            self.reset()
        return self.act(np.asarray(observation, dtype=float)).astype(np.float32), state
