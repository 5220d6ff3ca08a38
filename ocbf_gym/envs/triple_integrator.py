"""Triple integrator with a ball (or half-space) barrier (Sec. 5.2 (1) of the paper, ref. [4])."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .. import forms
from ..barriers import Barrier, LinearBarrier, NormBall
from ..certificates import ConstantJerk
from ..spec import Brake, ControlSpec, QuadraticCost, SliceDecoder
from ..systems import TripleIntegrator
from ._common import (
    FigureMixin,
    as_finite_vector,
    check_action,
    check_episode_limit,
    check_nonnegative,
    check_options,
    check_render_mode,
    input_space,
    limit_reached,
)

__all__ = ["BARRIERS", "START_BOX", "TripleIntegratorEnv"]

#: Accepted values of ``TripleIntegratorEnv(barrier=...)``.
BARRIERS = ("ball", "half-space")
#: The box of initial states of Fig. 7 and ref. [4], (low, high) of [x, v, a].
START_BOX = ((-2.0, 0.0, 0.0), (0.0, 2.0, 2.0))
DEFAULT_START = (-2.0, 0.0, 0.0)
DEFAULT_GOAL = (0.0, 0.0, 0.0)

#: Eq. (23) weights of ref. [4]'s code: Q = 10 I3, R = 1, P = 10 I3.
Q_WEIGHT, R_WEIGHT, P_WEIGHT = 10.0, 1.0, 10.0


def make_barrier(name: str) -> Barrier:
    """The barrier called ``name`` (one of :data:`BARRIERS`)."""
    if name == "ball":
        return NormBall(1.0, n_x=3)
    if name == "half-space":
        return LinearBarrier([-1.0, 0.0, 0.0])
    raise ValueError(f"barrier must be one of {BARRIERS}, got {name!r}")


class TripleIntegratorEnv(FigureMixin, gym.Env):
    """A 1-D triple integrator driven by jerk, regulated towards a goal state next to a barrier.

    The set-up of the feasibility test of Sec. 5.2 (1) of the paper (the system of its ref. [4]).

    **Dynamics**: x_{k+1} = A x_k + B u_k, A = [[1, dt, 0], [0, 1, dt], [0, 0, 1]],
    B = [0, 0, dt]^T, dt = 0.1 s; state [x, v, a] [m, m/s, m/s^2], input jerk u [m/s^3].
    No state bounds (:class:`~ocbf_gym.systems.TripleIntegrator`).

    **Barrier** (``barrier=``):

    * ``"ball"`` (default, the paper's): h = x^2 + v^2 + a^2 - 1, the state must stay outside
      the unit ball (:class:`~ocbf_gym.barriers.NormBall`);
    * ``"half-space"`` (ref. [4]'s): h = -x, the position must stay <= 0
      (:class:`~ocbf_gym.barriers.LinearBarrier`).

    **Goal**: the origin by default, as in Eq. (23) and ref. [4] (which regulates the triple
    integrator to the origin).  With the half-space barrier the origin lies on the boundary
    h = 0, so it is reachable and safe.  With the paper's ball barrier the origin is the *centre
    of the unsafe ball* (h = -1): it is kept on purpose, because the task of Sec. 5.2 (1) is the
    conflict between a tracking cost that pulls the state into the unsafe set and a CBF that
    holds it out (the controller ends on the ball's surface, as close to the goal as safety
    allows); the feasibility test solves only the first step, so the goal does not change which
    initial states are feasible, only which feasible plan is chosen.  Any other goal state can be
    given with ``goal=`` (it is part of the observation).

    **Action space**: ``Box(-1, 1, (1,), float32)``, the jerk in m/s^3 (physical units).
    Actions outside the box are clipped; a wrong-shaped, NaN or infinite action raises
    ``ValueError``.

    **Observation**: ``Box(-inf, inf, (6,), float64)``: ``[x, v, a, goal_x, goal_v, goal_a]``;
    ``control_spec().decoder`` reads it (the barriers have no parameters).

    **Reward**: minus the Eq. (23) stage cost of the new state, scaled by dt,
    ``-dt * ((x_{k+1} - g)' Q (x_{k+1} - g) + R u^2)`` with Q = 10 I3 and R = 1 (the MPC's
    weights, so an episode's return approximates the integral of the MPC's cost), and ``-10`` on
    a violation.  The reward is dense and always <= 0; with the ball barrier it cannot reach 0
    (the goal is unsafe), which is the point of the task.

    **Safety**: ``info["h"]`` holds h at the new state, shape (1,) (m^2-like units for the ball,
    m for the half-space); ``info["cost"] = 1.0`` when h < -``violation_tolerance`` (default
    1e-6, which absorbs the solver tolerance of an active constraint), else 0.0.

    **Termination**: on a violation (``info["violation"]``).  **Truncation** after
    ``max_episode_steps`` steps (default 100, i.e. 10 s).  There is no goal termination (the
    default goal is unreachable with the ball barrier).

    **Starting state**: ``start`` (default [-2, 0, 0], a corner of the grid of Fig. 7), or, with
    ``random_start=True``, uniform in the box of Fig. 7 (-2 <= x <= 0, 0 <= v <= 2,
    0 <= a <= 2) from ``np_random``, redrawn until h > ``start_margin`` and the start is
    *viable* (:meth:`viable`).

    **Viable set** (where the certified safety filter is feasible): the states from which a
    constant jerk of +-u_bound keeps the form's rows along 3 s (h >= 0, or DCBF's decay) and
    ends where h can only grow (ball; half-space: jerk -u_bound for 6 s ending with v, a <= 0),
    in closed form (:meth:`viable`, :class:`~ocbf_gym.certificates.ConstantJerk`; a
    sufficient test).  For the filter's default DCBF(0.1) it holds for about 97 % of the
    ball's box (99.9 % for the forms with a variable of its own) and for the default start;
    states at the ball's boundary heading in are outside it (no jerk within the bound turns
    them in time), and with the half-space barrier most of the box runs at the wall too fast to
    stop.  Random starts are drawn from the DCBF(0.1) set.  A start given through ``start`` or
    ``reset(options=...)`` may lie outside it; the certified filter reports (or refuses) it at
    reset.

    **Reset options**: ``reset(options=...)`` takes None or a dict with the key

    * ``"state"``: initial state [x, v, a] (3,) of this episode; it must satisfy h > 0
      (``ValueError`` otherwise); None: the constructor's start.

    Any other key raises ``ValueError`` (a misspelt option is not ignored), a non-mapping
    ``TypeError``.

    Args:
        barrier: ``"ball"`` or ``"half-space"``.
        start: initial state (3,); must satisfy h > 0.
        goal: goal state (3,) of the tracking cost.
        random_start: draw the initial state from the box of Fig. 7.
        start_margin: smallest h of a random start (>= 0 and below the largest h in the box
            of Fig. 7: 11 for the ball, 2 for the half-space).
        max_episode_steps: episode length in steps.
            None: no limit of its own (``gym.make`` passes None and truncates with
            its ``TimeLimit``, see ``ocbf_gym.envs.MAX_EPISODE_STEPS``).
        violation_tolerance: h below minus this counts as a violation.
        dt: time step [s]; u_bound: jerk bound [m/s^3].
        render_mode: ``"rgb_array"`` or ``"human"`` (needs matplotlib).

    **Version history**: v0, first release; random starts are drawn from the viable set.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 10}
    #: The keys ``reset(options=...)`` accepts.
    reset_options: ClassVar[tuple[str, ...]] = ("state",)

    def __init__(
        self,
        barrier: str = "ball",
        start: Sequence[float] = DEFAULT_START,
        goal: Sequence[float] = DEFAULT_GOAL,
        random_start: bool = False,
        start_margin: float = 0.0,
        max_episode_steps: int | None = 100,
        violation_tolerance: float = 1e-6,
        dt: float = 0.1,
        u_bound: float = 1.0,
        render_mode: str | None = None,
    ) -> None:
        self.system = TripleIntegrator(dt=dt, u_bound=u_bound)
        self.barrier_name = str(barrier)
        self.barrier = make_barrier(self.barrier_name)
        self.start = as_finite_vector("start", start, 3)
        self.goal = as_finite_vector("goal", goal, 3)
        if not self.barrier(self.start, ()) > 0:
            raise ValueError(
                f"start {self.start} is not in the safe set of the {self.barrier_name!r} "
                f"barrier: h = {self.barrier(self.start, ())}, expected h > 0"
            )
        if not isinstance(random_start, (bool, np.bool_)):
            raise ValueError(f"random_start must be True or False, got {random_start!r}")
        self.random_start = bool(random_start)
        self.start_margin = check_nonnegative("start_margin", start_margin)
        # both barriers are convex, so their largest value over the start box is at a corner
        corners = itertools.product(*zip(*START_BOX, strict=True))
        h_max = max(float(self.barrier(np.array(c), ())) for c in corners)
        if not self.start_margin < h_max:
            raise ValueError(
                f"start_margin must be < {h_max:g}, the largest h of the {self.barrier_name!r} "
                f"barrier in the start box {START_BOX}, got {start_margin!r}"
            )
        self.max_episode_steps = check_episode_limit(max_episode_steps)
        self.violation_tolerance = check_nonnegative("violation_tolerance", violation_tolerance)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.action_space = input_space(self.system)
        self.observation_space = spaces.Box(-np.inf, np.inf, (6,), dtype=np.float64)
        self._Q = Q_WEIGHT * np.eye(3)
        self._R = R_WEIGHT * np.eye(1)
        self._state = self.start.copy()
        self._steps = 0
        self._trail: list[np.ndarray] = []

    # ----------------------------------------------------------------- model
    def control_spec(self) -> ControlSpec:
        """System, barrier, Eq. (23) cost (Q = 10 I3, R = 1, P = 10 I3, ref. [4]), layout,
        backup and certificate.

        The backup action (:class:`~ocbf_gym.spec.Brake` on the acceleration) drives the
        acceleration to zero as fast as the jerk bound allows.  The certificate
        (:func:`certificate`) is the saturated jerk away from the barrier, in two modes for
        the ball.
        """
        return ControlSpec(
            system=self.system,
            barrier=self.barrier,
            n_barriers=1,
            cost=QuadraticCost(
                Q=Q_WEIGHT * np.eye(3), R=R_WEIGHT * np.eye(1), P=P_WEIGHT * np.eye(3)
            ),
            decoder=SliceDecoder(n_x=3, reference_indices=(0, 1, 2), n_barriers=1, n_params=0),
            backup=Brake(self.system, (2,)),
            name=f"TripleIntegrator[{self.barrier_name}]",
            certificate=self.certificate,
        )

    @property
    def certificate(self) -> tuple[ConstantJerk, ...]:
        """The certificate of the safety filter: constant jerk +-u_bound for 3 s (ball, both
        signs) or -u_bound for 6 s (half-space), long enough for the end conditions of
        :class:`~ocbf_gym.certificates.ConstantJerk` from every start of the box of Fig. 7."""
        dt, ub = self.system.dt, float(self.system.u_ub[0])
        if self.barrier_name == "ball":
            return tuple(
                ConstantJerk(dt, ub, sigma, steps=30, shape="ball", radius=1.0)
                for sigma in (1.0, -1.0)
            )
        return (ConstantJerk(dt, ub, -1.0, steps=60, shape="half-space"),)

    def viable(self, state, form=None) -> bool:
        """Whether ``state`` lies in the certificate's terminal set for ``form`` (default the
        safety filter's default, ``DCBF(0.1)``, whose set lies within that of every form with a
        variable of its own): from there the backup keeps the form's rows, so the certified
        filter is feasible (a sufficient test)."""
        state = np.asarray(state, dtype=float)
        form = forms.DCBF() if form is None else form
        return any(
            m.contains(self.system, self.barrier, state, np.zeros((1, 0)), form) >= 0
            for m in self.certificate
        )

    @property
    def state(self) -> np.ndarray:
        """Current state [x, v, a] (a copy)."""
        return self._state.copy()

    def barrier_values(self, x: np.ndarray | None = None) -> np.ndarray:
        """h at state ``x`` (default the current one), shape (1,)."""
        return np.array([self.barrier(self._state if x is None else x, ())])

    # ----------------------------------------------------------------- API
    def _obs(self) -> np.ndarray:
        return np.concatenate([self._state, self.goal])

    def _info(self, h: np.ndarray) -> dict[str, Any]:
        h_min = float(h.min())
        bad = h_min < -self.violation_tolerance
        return {
            "h": h,
            "h_min": h_min,
            "cost": float(bad),
            "violation": bool(bad),
            "distance_to_goal": float(np.linalg.norm(self._state - self.goal)),
        }

    def _random_state(self) -> np.ndarray:
        lo, hi = (np.asarray(b, dtype=float) for b in START_BOX)
        for _ in range(10_000):
            cand = self.np_random.uniform(lo, hi)
            if self.barrier(cand, ()) > self.start_margin and self.viable(cand):
                return cand
        raise RuntimeError(  # pragma: no cover - a sixth of the box is viable at least
            f"no viable start state with h > {self.start_margin} found in 10,000 draws"
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, self.reset_options)
        if options.get("state") is not None:
            state = as_finite_vector('options["state"]', options["state"], 3)
            if not self.barrier(state, ()) > 0:
                raise ValueError(
                    f'options["state"] = {state} is not in the safe set: '
                    f"h = {self.barrier(state, ())}, expected h > 0"
                )
        elif self.random_start:
            state = self._random_state()
        else:
            state = self.start.copy()
        self._state = state
        self._steps = 0
        self._trail = [state.copy()]
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info(self.barrier_values())

    def step(self, action):
        u = self.system.clip_input(check_action(action, self.action_space))
        self._state = self.system.step(self._state, u)
        self._steps += 1
        self._trail.append(self._state.copy())
        info = self._info(self.barrier_values())
        e = self._state - self.goal
        reward = -self.system.dt * float(e @ self._Q @ e + u @ self._R @ u)
        terminated = False
        if info["violation"]:
            reward -= 10.0
            terminated = True
        truncated = limit_reached(self._steps, self.max_episode_steps) and not terminated
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), terminated, truncated, info

    def render(self):
        """The (x, v) phase plane: the ball's slice at the current a (or the half-space x > 0)
        in red, the trajectory, the state and the goal; an (H, W, 3) uint8 array."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        from matplotlib.patches import Circle, Rectangle

        _, ax = self._figure(figsize=(4, 4), dpi=80)
        ax.clear()
        lim = 3.0
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        x, v, a = self._state
        if self.barrier_name == "ball":
            if abs(a) < 1.0:
                ax.add_patch(Circle((0, 0), float(np.sqrt(1 - a * a)), color="tab:red", alpha=0.5))
        else:
            ax.add_patch(Rectangle((0, -lim), lim, 2 * lim, color="tab:red", alpha=0.3))
        trail = np.asarray(self._trail)
        ax.plot(trail[:, 0], trail[:, 1], "-", color="tab:blue", lw=1)
        ax.plot(self.goal[0], self.goal[1], "D", color="tab:green")
        ax.plot(x, v, "o", color="gold", markeredgecolor="k")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("v [m/s]")
        ax.set_title(f"t = {self._steps * self.system.dt:.1f} s, a = {a:.2f} m/s^2")
        return self._frame()
