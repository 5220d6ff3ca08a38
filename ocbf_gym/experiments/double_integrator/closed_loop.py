"""The closed loops of Sec. 5.1: the comparisons of Figs. 1-6 and one closed loop's data.

Every run is a closed loop of ``DoubleIntegrator-v0`` at its paper set-up (start [-5,-5,0,0],
goal the origin, obstacle (-2,-2.25) with radius 1.5, |x_i| <= 5, |u_i| <= 1, dt = 0.2 s, cost
Q = 10 I, R = I, P = 100 I) for the 100 steps (20 s) of ref. [30]'s code, with
``MPCController`` and the form of the run.  What is recorded over time is the first stage of
each solve (gamma_0, omega_0, S_0), which is what acts on the applied input.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from ... import forms
from ...controllers import MPCController

__all__ = [
    "COMPARISONS",
    "ENV_ID",
    "WEIGHTS",
    "ClosedLoop",
    "Run",
    "replay_solve_times",
    "run_closed_loop",
]

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
WEIGHTS = (1e2, 1e3, 1e4, 1e5)


@dataclass(frozen=True)
class Run:
    """One closed loop of a comparison: a label, a form (name + parameters) and a horizon."""

    label: str
    form: str
    params: dict = field(default_factory=dict)
    horizon: int = 8

    def make_form(self) -> forms.CBFForm:
        return forms.make(self.form, **self.params)


def _w(w: float) -> str:
    return f"1e{int(np.log10(w))}"


#: comparison name -> (paper figure, runs)
COMPARISONS: dict[str, tuple[str, tuple[Run, ...]]] = {
    "conservative": (
        "Fig. 1",
        (
            Run("MPC-CBF g=0.01", "dcbf", {"gamma": 0.01}),
            Run("MPC-CBF g=0.1", "dcbf", {"gamma": 0.1}),
            *(Run(f"MPC-OCBF W={_w(w)}", "ocbf-conservative", {"weight": w}) for w in WEIGHTS),
        ),
    ),
    "horizon2": (
        "Fig. 2",
        (
            Run("MPC-CBF g=0.01 N=8", "dcbf", {"gamma": 0.01}),
            Run("MPC-CBF g=0.1 N=8", "dcbf", {"gamma": 0.1}),
            Run("MPC-CBF g=0.01 N=2", "dcbf", {"gamma": 0.01}, horizon=2),
            Run("MPC-CBF g=0.1 N=2", "dcbf", {"gamma": 0.1}, horizon=2),
            *(
                Run(f"MPC-OCBF W={_w(w)} N=2", "ocbf-conservative", {"weight": w}, horizon=2)
                for w in WEIGHTS
            ),
        ),
    ),
    "aggressive": (
        "Fig. 3",
        (
            Run("MPC-CBF g=0.9", "dcbf", {"gamma": 0.9}),
            Run("MPC-CBF g=1.0", "dcbf", {"gamma": 1.0}),
            *(Run(f"MPC-OCBF W={_w(w)}", "ocbf-aggressive", {"weight": w}) for w in WEIGHTS),
        ),
    ),
    "user-defined": (
        "Fig. 4",
        (
            Run("MPC-CBF g=0.5", "dcbf", {"gamma": 0.5}),
            Run("MPC-OCBF g0=0.5 W=1e2", "ocbf-target", {"gamma0": 0.5, "weight": 1e2}),
        ),
    ),
    "odcbf": (
        "Fig. 5",
        (
            Run("MPC-ODCBF g=0.3", "odcbf", {"gamma": 0.3, "weight": 1e2, "omega0": 1.0}),
            Run("MPC-OCBF g0=0.3", "ocbf-target", {"gamma0": 0.3, "weight": 1e2}),
            Run("MPC-ODCBF g=0.8", "odcbf", {"gamma": 0.8, "weight": 1e2, "omega0": 1.0}),
            Run("MPC-OCBF g0=0.8", "ocbf-target", {"gamma0": 0.8, "weight": 1e2}),
        ),
    ),
    "gocbf": (
        "Fig. 6",
        (
            Run("MPC-DC", "dc"),
            *(Run(f"MPC-GOCBF S0={s0:g}", "gocbf", {"s0": s0, "weight": 1e2}) for s0 in (0, 1, 2)),
        ),
    ),
}


@dataclass
class ClosedLoop:
    """Data of one closed loop.

    Attributes:
        states: (T+1, 4) states [m, m, m/s, m/s].
        inputs: (T, 2) applied inputs [m/s^2].
        h: (T+1,) barrier value of Eq. (22) [m^2].
        variable: the form's variable name or None.
        v0: (T,) first-stage value of the form's variable (gamma_0, omega_0 or S_0), NaN if none.
        decay: (T,) actual first-stage decay coefficient (1-gamma_0 or omega_0 (1-gamma)), NaN
            where the form has none.
        success: (T,) solver success per step.
        fallback: (T,) fallback used per step ("" if none).
        solve_time: (T,) solver wall time [s].
        iterations: (T,) solver iterations.
        dt: time step [s].
        observations: (T, n_obs) the observation each step's solve was given.
    """

    states: np.ndarray
    inputs: np.ndarray
    h: np.ndarray
    variable: str | None
    v0: np.ndarray
    decay: np.ndarray
    success: np.ndarray
    fallback: list[str]
    solve_time: np.ndarray
    iterations: np.ndarray
    dt: float
    observations: np.ndarray

    @property
    def infeasible_steps(self) -> int:
        return int(np.sum(~self.success))

    @property
    def path_length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.states[:, :2], axis=0), axis=1)))

    def time_to_goal(self, tol: float = 0.1) -> float:
        """First time [s] the position is within ``tol`` m of the origin and speed below ``tol``.

        NaN if never.
        """
        pos = np.linalg.norm(self.states[:, :2], axis=1)
        vel = np.linalg.norm(self.states[:, 2:], axis=1)
        hit = np.flatnonzero((pos <= tol) & (vel <= tol))
        return float(hit[0] * self.dt) if hit.size else float("nan")


def run_closed_loop(
    form: forms.CBFForm | str,
    horizon: int = 8,
    steps: int = 100,
    *,
    backend: str | None = None,
    env_kwargs: dict | None = None,
) -> ClosedLoop:
    """Run ``MPCController`` with ``form`` on ``DoubleIntegrator-v0`` for ``steps`` steps.

    The episode runs the full ``steps`` (``terminate_on_goal=False``) unless it collides.
    """
    kwargs = {"terminate_on_goal": False, "max_episode_steps": steps, **(env_kwargs or {})}
    env = gym.make(ENV_ID, **kwargs)
    ctrl = MPCController.from_env(env, horizon=horizon, form=form, backend=backend)
    obs, info = env.reset(seed=0)
    states, inputs, hs = [env.unwrapped.state], [], [info["h_min"]]
    v0, decay, ok, fb, st, it, seen = [], [], [], [], [], [], []
    for _ in range(steps):
        seen.append(np.array(obs, dtype=float))
        ctrl.predict(obs)
        sol = ctrl.last_solution
        obs, _, terminated, truncated, info = env.step(sol.applied)
        states.append(env.unwrapped.state)
        inputs.append(sol.applied)
        hs.append(info["h_min"])
        has_v = sol.v.size > 0
        v0.append(float(sol.v[0, 0]) if has_v else np.nan)
        d = ctrl.form.decay_coefficient(sol.v[0, 0] if has_v else None)
        decay.append(np.nan if d is None else d)
        ok.append(sol.success)
        fb.append(sol.fallback or "")
        st.append(sol.solve_time)
        it.append(sol.iterations)
        if terminated or truncated:
            break
    env.close()
    return ClosedLoop(
        states=np.array(states),
        inputs=np.array(inputs),
        h=np.array(hs),
        variable=ctrl.form.variable,
        v0=np.array(v0),
        decay=np.array(decay),
        success=np.array(ok, dtype=bool),
        fallback=fb,
        solve_time=np.array(st),
        iterations=np.array(it),
        dt=env.unwrapped.system.dt,
        observations=np.array(seen),
    )


def replay_solve_times(
    runs: Sequence[Run], trajectories: Sequence[np.ndarray], *, repeats: int = 2
) -> np.ndarray:
    """Per-solve wall times [s] of the runs' controllers on the same observations:
    (len(runs), repeats * total steps of ``trajectories``).

    For each trajectory (T, n_obs) of observations (a closed loop's
    :attr:`ClosedLoop.observations`) and each repeat, every controller steps through it from
    a reset, so that it warm-starts from its own last solve as in a closed loop, and at each
    step the controllers solve one after the other, their order rotating from step to step.
    Why: a closed loop's own solve times depend on the states it visits, and loops run at
    different times see different machine load, while here each step's solves share the
    state and the moment.  One untimed solve per controller first builds what its first solve
    would (the step kernel).
    """
    env = gym.make(ENV_ID)
    ctrls = [MPCController.from_env(env, horizon=r.horizon, form=r.make_form()) for r in runs]
    env.close()
    for c in ctrls:
        c.predict(trajectories[0][0])
    n = len(ctrls)
    times: list[list[float]] = [[] for _ in ctrls]
    for rep in range(repeats):
        for observations in trajectories:
            for c in ctrls:
                c.reset()
            for t, obs in enumerate(observations):
                for k in range(n):
                    j = (t + rep + k) % n
                    t0 = time.perf_counter()
                    ctrls[j].predict(obs)
                    times[j].append(time.perf_counter() - t0)
    return np.array(times)
