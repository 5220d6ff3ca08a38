"""One controlled unicycle crosses a crowd of moving agents to a goal rectangle (Sec. 5.3)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..checks import as_real
from ..spec import ControlSpec, QuadraticCost
from ._common import (
    check_action,
    check_episode_limit,
    check_nonnegative,
    check_nonnegative_int,
    check_options,
    check_render_mode,
    input_space,
    limit_reached,
)
from .rendering import PlanarRenderer, PlanarRenderMixin
from .unicycle_world import (
    BOUNDS_TOLERANCE,
    OTHER_INPUT,
    UnicycleWorld,
    in_rect,
    neighbour_block,
    step_poses,
)

__all__ = ["DEFAULT_GOAL", "DEFAULT_START", "UnicycleCrowdEnv"]

DEFAULT_START = (-1.2, -1.2, 0.0)
DEFAULT_GOAL = (0.9, 0.9, 1.5, 1.5)


class UnicycleCrowdEnv(PlanarRenderMixin, gym.Env):
    """An ego unicycle reaches a goal rectangle among ``n_agents`` agents moving on circles.

    The set-up of Sec. 5.3 / Fig. 9 of the paper: the ego agent (yellow in Fig. 9) starts at
    (-1.2, -1.2, 0) and must reach a rectangular goal region without touching any of the other
    agents, which start at random poses and move with the fixed input (v, omega) = (0.15 m/s,
    0.1 rad/s) (circles of radius 1.5 m, one lap in 62.8 s).

    **Dynamics** (Eq. 25), forward Euler with step ``dt``, for every agent:
    x+ = x + dt cos(theta) v, y+ = y + dt sin(theta) v, theta+ = theta + dt omega.  The other
    agents are simulated with the same model and their fixed input, so a controller that rolls
    their observed pose forward with that input predicts their positions *exactly*
    (:func:`~ocbf_gym.envs.unicycle_world.predict_poses`).

    **Action space**: ``Box([0, -omega_max], [v_max, omega_max], float32)``, (v [m/s],
    omega [rad/s]).  Out-of-box actions are clipped; wrong-shaped / NaN / inf ones raise
    ``ValueError``.

    **Observation**: ``Box((7 + 6 K,), float64)``, K = ``n_nearest``:
    ``[x, y, theta, goal_x_min, goal_y_min, goal_x_max, goal_y_max]`` followed by the K other
    agents nearest to the ego, nearest first, one row ``(x, y, theta, v, omega, present)`` each;
    missing rows (fewer than K agents) are far-away stationary dummies with ``present = 0``.
    ``control_spec().decoder`` turns it into the MPC's inputs: K circle barriers
    h_j = ||p - p_j||^2 - d_safe^2 [m^2] with the neighbours' predicted positions at every step.

    **Reward**: ``10 (d_k - d_{k+1})`` (progress towards the goal centre [m]), ``+10`` on
    reaching the goal, ``-10`` on a collision.

    **Safety**: ``info["h"]`` holds h_j for *every* other agent (n_agents,) [m^2],
    ``info["h_min"]`` their minimum; ``info["cost"] = 1.0`` and ``info["collision"]`` when
    ``h_min < -collision_tolerance`` (default 1e-6 m^2, which absorbs solver tolerance).

    **Termination** on a collision, on reaching the goal (ego position inside the rectangle,
    ``info["goal_reached"]``) or on leaving the arena by more than 1e-6 m
    (``info["out_of_bounds"]``; the tolerance absorbs an MPC's active state bound);
    **truncation** after ``max_episode_steps``.  Success in Table 1 = goal reached without a
    collision.  ``info["position"]`` is the ego position (for path lengths).

    **Starting state**: the ego at ``start`` (inside the arena, outside the goal rectangle,
    else ``ValueError``); the others uniform in the arena from ``np_random``, at least
    ``spawn_clearance`` (>= d_safe, so h > 0 at t = 0) from the ego's start.

    **Reset options**: none.  ``reset(options=...)`` takes None or an empty dict; any key raises
    ``ValueError`` (a misspelt option is not ignored), a non-mapping ``TypeError``.

    **Choices** (the paper does not give these; each is a constructor option):

    ============================  ==========  ==============================================
    option                        default     reason
    ============================  ==========  ==============================================
    ``arena_half_width``          1.6 m       the arena [-1.6, 1.6]^2 holds the start
                                              (-1.2, -1.2) with 0.4 m to spare; the other
                                              agents' 1.5 m circles keep them near it
    ``goal``                      [0.9, 1.5]^2  opposite corner: 3.0 m from the start to the
                                              rectangle, 3.4 m to its centre, so detour-free
                                              runs travel ~3.1 m and Table 1's 3.6-5.1 m
                                              means are detours of 0.5-2 m
    ``dt``                        0.1 s       Table 1's "time units" read as steps: 88-139
                                              steps = 8.8-13.9 s
    ``v_max``                     0.4 m/s     Table 1's distance / time ratio is ~0.04 m per
                                              time unit for every method, i.e. the ego runs
                                              near a top speed of 0.04 m per step; 2.7x the
                                              other agents' 0.15 m/s
    ``omega_max``                 2.0 rad/s   the 45 deg initial turn takes ~4 steps
    ``agent_radius``              0.075 m     d_safe = 0.15 m: small robots (Robotarium-like,
                                              ~0.1 m) with margin; 50 agents cover ~10 % of
                                              the arena with their d_safe discs
    ``max_episode_steps``         300         30 s: twice Table 1's slowest mean + 3 std
    ``spawn_clearance``           0.3 m       others start >= 2 d_safe from the ego start and
                                              >= d_safe from the goal rectangle (so h > 0 at
                                              t = 0 and the goal is not blocked)
    ``n_nearest``                 6           K barriers in the MPC whatever n_agents
    ============================  ==========  ==============================================

    Args:
        n_agents: number of other agents (>= 0; Table 1 uses 20, 30, 40, 50).
        start: ego initial pose (x, y, theta), default (-1.2, -1.2, 0) (Sec. 5.3).
        goal: goal rectangle (x_min, y_min, x_max, y_max) [m], inside the arena.
        other_input: fixed (v, omega) of the other agents, default (0.15, 0.1) (Sec. 5.3).
        arena_half_width, agent_radius, dt, v_max, omega_max, n_nearest: see the table.
        max_episode_steps: episode length limit in steps.
            None: no limit of its own (``gym.make`` passes None and truncates with
            its ``TimeLimit``, see ``ocbf_gym.envs.MAX_EPISODE_STEPS``).
        spawn_clearance: see the table [m].
        collision_tolerance: h below minus this [m^2] is a collision.
        render_mode: ``"rgb_array"`` (``render()`` returns the frame) or ``"human"`` (it
            draws into a window and returns None).

    **Version history**: v0, first release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 10}
    #: The keys ``reset(options=...)`` accepts (none).
    reset_options: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        n_agents: int = 20,
        start: Sequence[float] = DEFAULT_START,
        goal: Sequence[float] = DEFAULT_GOAL,
        other_input: Sequence[float] = OTHER_INPUT,
        arena_half_width: float = 1.6,
        agent_radius: float = 0.075,
        dt: float = 0.1,
        v_max: float = 0.4,
        omega_max: float = 2.0,
        n_nearest: int = 6,
        max_episode_steps: int | None = 300,
        spawn_clearance: float = 0.3,
        collision_tolerance: float = 1e-6,
        render_mode: str | None = None,
    ) -> None:
        self.n_agents = check_nonnegative_int("n_agents", n_agents)
        self.world = UnicycleWorld(arena_half_width, agent_radius, dt, v_max, omega_max, n_nearest)
        self.system = self.world.system
        self.start = self.world.check_pose("start", start)
        self.goal = self.world.check_rect("goal", goal)
        if in_rect(self.start[:2], self.goal):
            raise ValueError(f"start {self.start[:2]} lies inside the goal rectangle {self.goal}")
        oi = np.asarray(other_input, dtype=float).ravel()
        if oi.shape != (2,) or not np.all(np.isfinite(oi)):
            raise ValueError(
                f"other_input must be 2 finite numbers (v, omega), got {other_input!r}"
            )
        self.other_input = oi
        self.max_episode_steps = check_episode_limit(max_episode_steps)
        spawn_clearance = as_real("spawn_clearance", spawn_clearance)
        if not (np.isfinite(spawn_clearance) and spawn_clearance >= self.world.d_safe):
            raise ValueError(
                f"spawn_clearance must be >= d_safe = {self.world.d_safe} m, "
                f"got {spawn_clearance!r}"
            )
        self.spawn_clearance = float(spawn_clearance)
        self.collision_tolerance = check_nonnegative("collision_tolerance", collision_tolerance)
        self.render_mode = check_render_mode(render_mode, self.metadata)

        self.action_space = input_space(self.system)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, (self.world.decoder.obs_size,), dtype=np.float64
        )
        self._ego = self.start.copy()
        self._others = np.zeros((self.n_agents, 3))
        self._steps = 0
        self._trail: list[np.ndarray] = []
        self._renderer: PlanarRenderer | None = None

    # ----------------------------------------------------------------- model
    def control_spec(self) -> ControlSpec:
        """Eq. (23) cost tracking x_ref = (goal centre, bearing to it): Q = diag(10, 10, 1),
        R = diag(1, 0.1), P = diag(100, 100, 1); K circle barriers; backup: stop; an evasive
        shield for the safety filter (:class:`~ocbf_gym.controllers.shield.PredictiveShield`:
        no certificate exists when the others do not react).

        The small heading weight keeps the MPC off the stationary point it has when the goal
        lies behind the agent (see :class:`~ocbf_gym.envs.unicycle_world.CrowdDecoder`)."""
        cost = QuadraticCost(
            Q=np.diag([10.0, 10.0, 1.0]), R=np.diag([1.0, 0.1]), P=np.diag([100.0, 100.0, 1.0])
        )
        from ..controllers.shield import PredictiveShield

        # the others keep their input: their predicted motion is exact, and a 3 s look-ahead
        # with evasive primitives keeps an escape open where no invariant set exists
        return self.world.control_spec(cost, name="UnicycleCrowd", shield=PredictiveShield())

    @property
    def ego_state(self) -> np.ndarray:
        """Ego pose (x, y, theta) (a copy)."""
        return self._ego.copy()

    @property
    def other_poses(self) -> np.ndarray:
        """Poses of the other agents, (n_agents, 3) (a copy)."""
        return self._others.copy()

    @property
    def goal_center(self) -> np.ndarray:
        return np.array([(self.goal[0] + self.goal[2]) / 2, (self.goal[1] + self.goal[3]) / 2])

    def _inputs(self) -> np.ndarray:
        return np.broadcast_to(self.other_input, (self.n_agents, 2))

    # ----------------------------------------------------------------- API
    def _obs(self) -> np.ndarray:
        block = neighbour_block(self._ego[:2], self._others, self._inputs(), self.world.n_nearest)
        return np.concatenate([self._ego, self.goal, block.ravel()])

    def _info(self) -> dict[str, Any]:
        h = self.world.barrier_values(self._ego, self._others)
        h_min = float(h.min()) if h.size else np.inf
        hit = h_min < -self.collision_tolerance
        a = self.world.arena_half_width
        return {
            "h": h,
            "h_min": h_min,
            "cost": float(hit),
            "collision": bool(hit),
            "goal_reached": in_rect(self._ego[:2], self.goal),
            "out_of_bounds": bool(np.any(np.abs(self._ego[:2]) > a + BOUNDS_TOLERANCE)),
            "position": self._ego[:2].copy(),
            "distance_to_goal": float(np.linalg.norm(self._ego[:2] - self.goal_center)),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        check_options(options, self.reset_options)
        self._ego = self.start.copy()
        self._others = self.world.sample_poses(
            self.np_random,
            self.n_agents,
            avoid_points=[(self.start[:2], self.spawn_clearance)],
            avoid_rects=[(self.goal, self.world.d_safe)],
        )
        self._steps = 0
        self._trail = [self._ego[:2].copy()]
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info()

    def step(self, action):
        u = self.system.clip_input(check_action(action, self.action_space))
        d_prev = float(np.linalg.norm(self._ego[:2] - self.goal_center))
        self._ego = self.system.step(self._ego, u)
        if self.n_agents:
            self._others = step_poses(self._others, self._inputs(), self.world.dt)
        self._steps += 1
        self._trail.append(self._ego[:2].copy())
        info = self._info()
        reward = 10.0 * (d_prev - info["distance_to_goal"])
        terminated = False
        if info["collision"]:
            reward -= 10.0
            terminated = True
        elif info["goal_reached"]:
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
            self._renderer = PlanarRenderer(self.world.bounds, human=self.render_mode == "human")
        frame = self._renderer.draw(
            robot=self._ego[:2],
            others=self._others[:, :2],
            radius=self.world.agent_radius,
            goal_box=tuple(self.goal),
            trail=self._trail,
            start=self.start[:2],
            title=f"step {self._steps}",
        )
        return frame if self.render_mode == "rgb_array" else None
