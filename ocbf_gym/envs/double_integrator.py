"""2D double integrator with static circular obstacles (Sec. 5.1 of the paper)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .. import forms
from ..barriers import CircleObstacle
from ..certificates import BrakingSegment
from ..checks import as_real
from ..spec import Brake, ControlSpec, QuadraticCost, SliceDecoder
from ..systems import DoubleIntegrator2D
from ._common import (
    as_finite_vector,
    check_action,
    check_episode_limit,
    check_nonnegative,
    check_options,
    check_render_mode,
    input_space,
    limit_reached,
)
from .rendering import PlanarRenderer, PlanarRenderMixin

__all__ = ["DoubleIntegratorEnv"]

DEFAULT_START = (-5.0, -5.0, 0.0, 0.0)
DEFAULT_GOAL = (0.0, 0.0)
DEFAULT_OBSTACLES = ((-2.0, -2.25, 1.5),)


class DoubleIntegratorEnv(PlanarRenderMixin, gym.Env):
    """A point robot with double-integrator dynamics goes to a goal around circular obstacles.

    This is the set-up of Sec. 5.1 of the paper (and of the code of its ref. [30]) by default.

    **Dynamics** (Eq. 20): x_{k+1} = A x_k + B u_k with dt = 0.2 s, state
    x = [p_x, p_y, v_x, v_y] [m, m, m/s, m/s], input u = [a_x, a_y] [m/s^2].

    **Action space**: ``Box(-1, 1, (2,), float32)``, accelerations in m/s^2 (physical units, as
    in Gymnasium's classic control; rescale with ``RescaleAction`` for RL if the bound is not
    1).  Actions outside the box are clipped; a wrong-shaped, NaN or infinite action raises
    ``ValueError``.

    **Observation**: ``Box((6 + 3 n_obs,), float64)`` (float64 so that a controller reading it
    sees the exact state; the state entries are bounded by +-2 x_bound or, if wider, by how far
    one step can leave the state box (x_bound (1 + dt) + dt^2 u_bound / 2 for positions,
    x_bound + dt u_bound for velocities); the others by +-2 x_bound or the obstacle's values):
    ``[p_x, p_y, v_x, v_y, goal_x, goal_y, x_obs_1, y_obs_1, r_obs_1, ...]``, so a controller
    needs nothing but the observation (``control_spec().decoder`` reads it).

    **Reward**: ``10 * (d_{k} - d_{k+1}) - 0.01 * ||u||^2`` where d is the distance to the goal
    [m] (progress, control effort), plus ``+10`` on reaching the goal and ``-10`` on a collision.

    **Safety**: ``info["h"]`` holds h of Eq. (22) for every obstacle [m^2];
    ``info["cost"] = 1.0`` when any h < -``collision_tolerance`` (the safe-RL convention), else
    0.0.  The tolerance (default 1e-6 m^2) absorbs the solver tolerance: an MPC whose
    constraint h >= 0 is active returns h = -1e-9, which is touching, not entering, the obstacle.

    **Termination**: on a collision (``info["cost"] == 1``); on reaching the goal, i.e. position
    within ``goal_tolerance`` (default 0.1 m) of the goal and speed below ``goal_tolerance`` m/s
    (turned off by ``terminate_on_goal=False``, as the paper's figures run the full 20 s); on
    leaving the state bounds |x_i| <= 5 by more than 1e-6 (``info["out_of_bounds"]``; the
    tolerance absorbs the solver's, as for collisions).  **Truncation** after
    ``max_episode_steps`` steps (default 100: T = 20 s, 101 states, as in ref. [30]'s code).

    **Starting state**: ``start`` (default [-5, -5, 0, 0]).  With ``start_noise > 0`` the start
    position is perturbed uniformly by up to that many metres (from ``np_random``), which is
    useful for RL; the default 0 is the deterministic paper set-up.  The start must lie in the
    state box and outside every obstacle (h >= 0), else the constructor raises ``ValueError``.

    **Viable set** (where the certified safety filter is feasible): the states from which
    braking straight along the velocity stays in the box and clear of every obstacle
    (:meth:`viable`, :class:`~ocbf_gym.certificates.BrakingSegment`).  Every start of this env
    is at rest, in the box and outside the obstacles, hence viable.

    **Reset options**: none.  ``reset(options=...)`` takes None or an empty dict; any key raises
    ``ValueError`` (a misspelt option is not ignored), a non-mapping ``TypeError``.

    Args:
        start: initial state (4,).
        goal: goal position (2,) [m].
        obstacles: sequence of (x_obs, y_obs, r_obs) [m]; one by default.
        max_episode_steps: episode length in steps.
            None: no limit of its own (``gym.make`` passes None and truncates with
            its ``TimeLimit``, see ``ocbf_gym.envs.MAX_EPISODE_STEPS``).
        goal_tolerance: position [m] and speed [m/s] tolerance of the goal test.
        collision_tolerance: h below minus this [m^2] counts as a collision.
        terminate_on_goal: end the episode when the goal is reached.
        start_noise: half-width [m] of the uniform perturbation of the start position.
        dt, x_bound, u_bound: model parameters (defaults those of Sec. 5.1).
        render_mode: ``"rgb_array"`` or ``"human"`` (needs matplotlib and a display).

    **Version history**: v0, first release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 5}
    #: The keys ``reset(options=...)`` accepts (none).
    reset_options: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        start: Sequence[float] = DEFAULT_START,
        goal: Sequence[float] = DEFAULT_GOAL,
        obstacles: Sequence[Sequence[float]] = DEFAULT_OBSTACLES,
        max_episode_steps: int | None = 100,
        goal_tolerance: float = 0.1,
        collision_tolerance: float = 1e-6,
        terminate_on_goal: bool = True,
        start_noise: float = 0.0,
        dt: float = 0.2,
        x_bound: float = 5.0,
        u_bound: float = 1.0,
        render_mode: str | None = None,
    ) -> None:
        self.system = DoubleIntegrator2D(dt=dt, x_bound=x_bound, u_bound=u_bound)
        self.barrier = CircleObstacle((0, 1))
        self.start = as_finite_vector("start", start, 4)
        self.goal = as_finite_vector("goal", goal, 2)
        obs_arr = np.asarray(obstacles, dtype=float)
        if obs_arr.size == 0:
            obs_arr = obs_arr.reshape(0, 3)
        if obs_arr.ndim != 2 or obs_arr.shape[1] != 3 or not np.all(np.isfinite(obs_arr)):
            raise ValueError(
                f"obstacles must be a finite sequence of (x_obs, y_obs, r_obs), got {obstacles!r}"
            )
        if np.any(obs_arr[:, 2] <= 0):
            raise ValueError(f"obstacle radii must be > 0, got {obs_arr[:, 2]}")
        self.obstacles = obs_arr
        if np.any(np.abs(self.start) > x_bound) or np.any(np.abs(self.goal) > x_bound):
            raise ValueError(
                f"start {self.start} and goal {self.goal} must lie within |x_i| <= {x_bound}"
            )
        if np.any(self.barrier.values(self.start, obs_arr) < 0):
            raise ValueError(f"start {self.start[:2]} lies inside an obstacle")
        self.max_episode_steps = check_episode_limit(max_episode_steps)
        goal_tolerance = as_real("goal_tolerance", goal_tolerance)
        if not (np.isfinite(goal_tolerance) and goal_tolerance > 0):
            raise ValueError(f"goal_tolerance must be > 0, got {goal_tolerance!r}")
        self.goal_tolerance = float(goal_tolerance)
        self.collision_tolerance = check_nonnegative("collision_tolerance", collision_tolerance)
        self.bounds_tolerance = 1e-6  # [m, m/s]: an MPC at an active state bound returns 5+1e-9
        if not isinstance(terminate_on_goal, (bool, np.bool_)):
            raise ValueError(f"terminate_on_goal must be True or False, got {terminate_on_goal!r}")
        self.terminate_on_goal = bool(terminate_on_goal)
        self.start_noise = check_nonnegative("start_noise", start_noise)
        self.render_mode = check_render_mode(render_mode, self.metadata)

        self.action_space = input_space(self.system)
        # The state can leave |x_i| <= x_bound (+ the tolerance) by at most one step before the
        # episode ends, which reaches |v| <= lim + dt u_bound and
        # |p| <= lim (1 + dt) + dt^2 u_bound / 2 (lim: the bound plus tolerance, twice for
        # rounding).  The space is the wider of that and +-2 x_bound (the defaults: 6.02 m and
        # 5.2 m/s, inside +-10).
        dt = self.system.dt
        lim = x_bound + 2 * self.bounds_tolerance
        reach_p = lim * (1 + dt) + dt**2 * u_bound / 2
        reach_v = lim + dt * u_bound
        state_bound = np.maximum(2 * x_bound, [reach_p, reach_p, reach_v, reach_v])
        # The goal lies in the state box; obstacle parameters are bounded by theirs or 2 x_bound.
        consts = np.concatenate([self.goal, obs_arr.ravel()])
        wide = np.full(consts.shape, 2 * x_bound)
        self.observation_space = spaces.Box(
            np.concatenate([-state_bound, np.minimum(-wide, consts)]),
            np.concatenate([state_bound, np.maximum(wide, consts)]),
            dtype=np.float64,
        )
        self._state = self.start.copy()
        self._steps = 0
        self._renderer: PlanarRenderer | None = None
        self._trail: list[np.ndarray] = []

    # ----------------------------------------------------------------- model
    def control_spec(self) -> ControlSpec:
        """System, barriers, Eq. (23) cost (Q = 10 I, R = I, P = 100 I), observation layout,
        backup (braking) and certificate (:attr:`certificate`)."""
        return ControlSpec(
            system=self.system,
            barrier=self.barrier,
            n_barriers=len(self.obstacles),
            cost=QuadraticCost(Q=10.0 * np.eye(4), R=np.eye(2), P=100.0 * np.eye(4)),
            decoder=SliceDecoder(
                n_x=4, reference_indices=(0, 1), n_barriers=len(self.obstacles), n_params=3
            ),
            backup=Brake(self.system, (2, 3)),
            name="DoubleIntegrator",
            certificate=self.certificate,
        )

    @property
    def certificate(self) -> BrakingSegment:
        """The certificate of the safety filter: the straight braking path from the last
        predicted state stays in the box and clear of every obstacle
        (:class:`~ocbf_gym.certificates.BrakingSegment`)."""
        return BrakingSegment(dt=self.system.dt, position_bound=float(self.system.x_ub[0]))

    def viable(self, state, form=None) -> bool:
        """Whether ``state`` lies in the certificate's terminal set for ``form`` (default the
        safety filter's default, ``DCBF(0.1)``): braking straight from it keeps it in the box
        and off every obstacle, with the form's decay."""
        form = forms.DCBF() if form is None else form
        cert = self.certificate
        return cert.contains(self.system, self.barrier, state, self.obstacles, form) >= 0

    @property
    def state(self) -> np.ndarray:
        """Current state [p_x, p_y, v_x, v_y] (a copy)."""
        return self._state.copy()

    def barrier_values(self, x: np.ndarray | None = None) -> np.ndarray:
        """h of Eq. (22) for every obstacle at state ``x`` (default the current one) [m^2]."""
        return self.barrier.values(self._state if x is None else x, self.obstacles)

    # ----------------------------------------------------------------- API
    def _obs(self) -> np.ndarray:
        return np.concatenate([self._state, self.goal, self.obstacles.ravel()])

    def _info(self, h: np.ndarray) -> dict[str, Any]:
        h_min = float(h.min()) if h.size else np.inf
        hit = h_min < -self.collision_tolerance
        distance = float(np.linalg.norm(self._state[:2] - self.goal))  # [m]
        tol = self.goal_tolerance
        return {
            "h": h,
            "h_min": h_min,
            "cost": float(hit),
            "collision": bool(hit),
            "goal_reached": distance <= tol and float(np.linalg.norm(self._state[2:])) <= tol,
            "out_of_bounds": bool(
                np.any(self._state > self.system.x_ub + self.bounds_tolerance)
                or np.any(self._state < self.system.x_lb - self.bounds_tolerance)
            ),
            "distance_to_goal": distance,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        check_options(options, self.reset_options)
        state = self.start.copy()
        if self.start_noise > 0:
            for _ in range(100):
                cand = state.copy()
                cand[:2] += self.np_random.uniform(-self.start_noise, self.start_noise, 2)
                cand[:2] = np.clip(cand[:2], self.system.x_lb[:2], self.system.x_ub[:2])
                if np.all(self.barrier.values(cand, self.obstacles) > 0):
                    state = cand
                    break
        self._state = state
        self._steps = 0
        self._trail = [state[:2].copy()]
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info(self.barrier_values())

    def step(self, action):
        u = self.system.clip_input(check_action(action, self.action_space))
        d_prev = np.linalg.norm(self._state[:2] - self.goal)
        self._state = self.system.step(self._state, u)
        self._steps += 1
        self._trail.append(self._state[:2].copy())
        info = self._info(self.barrier_values())
        d_new = info["distance_to_goal"]
        reward = 10.0 * (d_prev - d_new) - 0.01 * float(u @ u)
        terminated = False
        if info["collision"]:
            reward -= 10.0
            terminated = True
        elif info["goal_reached"] and self.terminate_on_goal:
            reward += 10.0
            terminated = True
        if info["out_of_bounds"]:
            terminated = True
        truncated = limit_reached(self._steps, self.max_episode_steps) and not terminated
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self._renderer is None:
            self._renderer = PlanarRenderer(
                bounds=(
                    self.system.x_lb[0],
                    self.system.x_ub[0],
                    self.system.x_lb[1],
                    self.system.x_ub[1],
                ),
                human=self.render_mode == "human",
            )
        frame = self._renderer.draw(
            robot=self._state[:2],
            goal=self.goal,
            circles=self.obstacles,
            trail=self._trail,
            start=self.start[:2],
            title=f"t = {self._steps * self.system.dt:.1f} s",
        )
        return frame if self.render_mode == "rgb_array" else None
