"""A swarm of controlled unicycles, each with its own goal rectangle (PettingZoo ParallelEnv).

The multi-agent twin of ``UnicycleCrowd-v0`` (same world, :mod:`.unicycle_world`): *every*
agent is controlled.  ::

    from ocbf_gym.envs import unicycle_swarm_v0
    env = unicycle_swarm_v0.parallel_env(n_agents=4)
    obs, infos = env.reset(seed=0)
    obs, rewards, terms, truncs, infos = env.step({a: env.action_space(a).sample()
                                                  for a in env.agents})
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from ..checks import as_real
from ..spec import ControlSpec, QuadraticCost
from ._common import (
    check_action,
    check_nonnegative,
    check_options,
    check_positive_int,
    check_render_mode,
    input_space,
)
from .rendering import PlanarRenderer, PlanarRenderMixin
from .unicycle_world import BOUNDS_TOLERANCE, UnicycleWorld, in_rect, neighbour_block, step_poses

__all__ = ["UnicycleSwarmEnv", "env", "parallel_env"]


class UnicycleSwarmEnv(PlanarRenderMixin, ParallelEnv):
    """``n_agents`` unicycles (Eq. 25) each drive to their own goal rectangle without collisions.

    **Agents**: ``possible_agents = ["agent_0", ..., "agent_{n-1}"]`` (set in ``__init__``);
    ``agents`` (set by ``reset``) holds those still running.  An agent *leaves the world* when
    it reaches its goal, collides, or leaves the arena: it is removed from ``agents``, and no
    longer appears in the others' observations nor counts for their collisions.

    **Action space** of each agent: ``Box([0, -omega_max], [v_max, omega_max], float32)``,
    (v [m/s], omega [rad/s]); clipped into the box; wrong-shaped / NaN / inf raises
    ``ValueError``.  An agent missing from the action dict stands still.

    **Observation** of each agent, ``Box((7 + 6 K,), float64)``, the layout of
    ``UnicycleCrowd-v0``: its own pose, its goal rectangle, and its K = ``n_nearest`` nearest
    running neighbours ``(x, y, theta, v, omega, present)`` with (v, omega) their *last applied
    input* (zeros after reset), padded with far-away dummies.  ``control_spec(agent)`` returns
    the :class:`~ocbf_gym.spec.ControlSpec` whose decoder reads that agent's observation: the
    neighbours become K circle barriers h_j = ||p - p_j||^2 - d_safe^2 with positions predicted
    by holding their last input (exact only while they keep it; unlike the crowd env, the
    neighbours here are controlled, so their future inputs are unknown).

    **Reward** of each agent: ``10 (d_k - d_{k+1})`` (progress to its goal centre [m]), ``+10``
    on reaching it, ``-10`` on a collision.

    **Safety**: ``infos[agent]["h"]`` holds h to every other running agent [m^2],
    ``"h_min"``, ``"cost"`` (1.0 when h_min < -collision_tolerance), ``"collision"``.  Both
    agents of a colliding pair terminate.

    **Termination** per agent on goal (position inside its rectangle), collision or leaving
    the arena; **truncation** of every running agent after ``max_episode_steps``.

    **Starts and goals** (from ``np_random`` after ``reset(seed=...)``): starts uniform in the
    arena at least ``start_separation`` apart (default 0.4 m, > d_safe so no one starts in
    collision); each goal a square of side ``goal_size`` (0.5 m) whose centre is uniform in the
    arena, inside it, at least ``min_goal_distance`` (1.5 m) from the agent's start, not
    containing any start.  ``min_goal_distance`` must be below sqrt(2) (a - goal_size / 2)
    (1.91 m by default), the largest distance a start at the arena's centre can have from a
    goal centre.

    **Reset options**: none.  ``reset(options=...)`` takes None or a mapping (a non-mapping
    raises ``TypeError``); a key in it is ignored with a ``UserWarning`` naming it rather than
    refused, because PettingZoo's own API test (``parallel_api_test``) resets with a made-up
    key to check the signature.

    Args:
        n_agents: number of agents (>= 1).
        arena_half_width, agent_radius, dt, v_max, omega_max, n_nearest: the world (see
            ``UnicycleCrowd-v0``; same defaults and reasons).
        goal_size, min_goal_distance, start_separation: see above [m].
        max_episode_steps: episode length limit (default 300 = 30 s).
        collision_tolerance: h below minus this [m^2] is a collision.
        render_mode: ``"rgb_array"`` or None.

    **Version history**: v0, first release.
    """

    metadata = {
        "name": "unicycle_swarm_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }
    #: The keys ``reset(options=...)`` accepts (none).
    reset_options: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        n_agents: int = 4,
        arena_half_width: float = 1.6,
        agent_radius: float = 0.075,
        dt: float = 0.1,
        v_max: float = 0.4,
        omega_max: float = 2.0,
        n_nearest: int = 6,
        goal_size: float = 0.5,
        min_goal_distance: float = 1.5,
        start_separation: float = 0.4,
        max_episode_steps: int = 300,
        collision_tolerance: float = 1e-6,
        render_mode: str | None = None,
    ) -> None:
        self.n_agents = check_positive_int("n_agents", n_agents)
        self.world = UnicycleWorld(arena_half_width, agent_radius, dt, v_max, omega_max, n_nearest)
        self.system = self.world.system
        a = self.world.arena_half_width
        goal_size = as_real("goal_size", goal_size)
        if not (np.isfinite(goal_size) and 0 < goal_size <= 2 * a):
            raise ValueError(f"goal_size must lie in (0, {2 * a}] m, got {goal_size!r}")
        min_goal_distance = as_real("min_goal_distance", min_goal_distance)
        if not (np.isfinite(min_goal_distance) and min_goal_distance >= 0):
            raise ValueError(f"min_goal_distance must be >= 0, got {min_goal_distance!r}")
        # a start at the arena's centre has its farthest goal centre at a corner of the box of
        # goal centres [-(a - goal_size / 2), a - goal_size / 2]^2
        reach = float(np.sqrt(2.0) * (a - goal_size / 2))
        if not min_goal_distance < reach:
            raise ValueError(
                f"min_goal_distance must be < sqrt(2) (arena_half_width - goal_size / 2) = "
                f"{reach:.4g} m so that every start has room for its goal, got "
                f"{min_goal_distance!r}"
            )
        start_separation = as_real("start_separation", start_separation)
        if not (np.isfinite(start_separation) and start_separation > self.world.d_safe):
            raise ValueError(
                f"start_separation must exceed d_safe = {self.world.d_safe} m, got "
                f"{start_separation!r}"
            )
        self.goal_size = float(goal_size)
        self.min_goal_distance = float(min_goal_distance)
        self.start_separation = float(start_separation)
        self.max_episode_steps = check_positive_int("max_episode_steps", max_episode_steps)
        self.collision_tolerance = check_nonnegative("collision_tolerance", collision_tolerance)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._action_spaces = {name: input_space(self.system) for name in self.possible_agents}
        self._observation_spaces = {
            name: spaces.Box(-np.inf, np.inf, (self.world.decoder.obs_size,), dtype=np.float64)
            for name in self.possible_agents
        }
        self._spec: ControlSpec | None = None
        self.np_random, _ = seeding.np_random(None)
        self._poses = np.zeros((self.n_agents, 3))
        self._inputs = np.zeros((self.n_agents, 2))
        self._goals = np.zeros((self.n_agents, 4))
        self._active = np.zeros(self.n_agents, dtype=bool)
        self._steps = 0
        self._renderer: PlanarRenderer | None = None

    # ----------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_spaces[agent]

    def control_spec(self, agent: str | None = None) -> ControlSpec:
        """The ControlSpec of ``agent`` (the same for every agent: the decoder reads the
        observation of whichever agent it is given).  Cost as ``UnicycleCrowd-v0``."""
        if agent is not None and agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        if self._spec is None:
            cost = QuadraticCost(
                Q=np.diag([10.0, 10.0, 1.0]),
                R=np.diag([1.0, 0.1]),
                P=np.diag([100.0, 100.0, 1.0]),
            )
            self._spec = self.world.control_spec(cost, name="UnicycleSwarm")
        return self._spec

    # ----------------------------------------------------------------- helpers
    def _sample_goals(self, starts: np.ndarray) -> np.ndarray:
        a = self.world.arena_half_width
        half = self.goal_size / 2
        lo, hi = -a + half, a - half
        goals = np.empty((self.n_agents, 4))
        for i in range(self.n_agents):
            for _ in range(10_000):
                c = self.np_random.uniform(lo, hi, 2)
                rect = (c[0] - half, c[1] - half, c[0] + half, c[1] + half)
                if np.linalg.norm(c - starts[i, :2]) < self.min_goal_distance:
                    continue
                if any(in_rect(s[:2], rect) for s in starts):
                    continue
                goals[i] = rect
                break
            else:
                raise RuntimeError("could not place a goal; lower min_goal_distance or goal_size")
        return goals

    def _obs(self, i: int) -> np.ndarray:
        others = np.flatnonzero(self._active & (np.arange(self.n_agents) != i))
        block = neighbour_block(
            self._poses[i, :2], self._poses[others], self._inputs[others], self.world.n_nearest
        )
        return np.concatenate([self._poses[i], self._goals[i], block.ravel()])

    def _h(self, i: int) -> np.ndarray:
        others = np.flatnonzero(self._active & (np.arange(self.n_agents) != i))
        return self.world.barrier_values(self._poses[i], self._poses[others])

    def _info(self, i: int) -> dict[str, Any]:
        h = self._h(i)
        h_min = float(h.min()) if h.size else np.inf
        hit = h_min < -self.collision_tolerance
        g = self._goals[i]
        centre = np.array([(g[0] + g[2]) / 2, (g[1] + g[3]) / 2])
        return {
            "h": h,
            "h_min": h_min,
            "cost": float(hit),
            "collision": bool(hit),
            "goal_reached": in_rect(self._poses[i, :2], g),
            "out_of_bounds": bool(
                np.any(np.abs(self._poses[i, :2]) > self.world.arena_half_width + BOUNDS_TOLERANCE)
            ),
            "position": self._poses[i, :2].copy(),
            "distance_to_goal": float(np.linalg.norm(self._poses[i, :2] - centre)),
        }

    def _goal_distance(self, i: int) -> float:
        g = self._goals[i]
        return float(
            np.hypot(self._poses[i, 0] - (g[0] + g[2]) / 2, self._poses[i, 1] - (g[1] + g[3]) / 2)
        )

    # ----------------------------------------------------------------- API
    def reset(self, seed: int | None = None, options: dict | None = None):
        check_options(options, self.reset_options, unknown="warn")
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
        self._poses = self.world.sample_poses(
            self.np_random, self.n_agents, min_separation=self.start_separation
        )
        self._goals = self._sample_goals(self._poses)
        self._inputs = np.zeros((self.n_agents, 2))
        self._active = np.ones(self.n_agents, dtype=bool)
        self._steps = 0
        self.agents = list(self.possible_agents)
        obs = {a: self._obs(self._index[a]) for a in self.agents}
        infos = {a: self._info(self._index[a]) for a in self.agents}
        return obs, infos

    def step(self, actions: dict[str, Any]):
        running = [self._index[a] for a in self.agents]
        for name in actions:
            if name not in self._index:
                raise ValueError(f"unknown agent {name!r} in actions")
        inputs = np.zeros((self.n_agents, 2))
        for i in running:
            name = self.possible_agents[i]
            if name in actions and actions[name] is not None:
                inputs[i] = self.system.clip_input(
                    check_action(actions[name], self._action_spaces[name])
                )
        d_prev = {i: self._goal_distance(i) for i in running}
        new = self._poses.copy()
        new[running] = step_poses(self._poses[running], inputs[running], self.world.dt)
        self._poses = new
        self._inputs = inputs
        self._steps += 1
        infos = {self.possible_agents[i]: self._info(i) for i in running}
        rewards, terms, truncs = {}, {}, {}
        for i in running:
            name = self.possible_agents[i]
            inf = infos[name]
            r = 10.0 * (d_prev[i] - inf["distance_to_goal"])
            done = False
            if inf["collision"]:
                r -= 10.0
                done = True
            elif inf["goal_reached"]:
                r += 10.0
                done = True
            if inf["out_of_bounds"]:
                done = True
            rewards[name] = float(r)
            terms[name] = done
            truncs[name] = (self._steps >= self.max_episode_steps) and not done
        obs = {self.possible_agents[i]: self._obs(i) for i in running}
        for i in running:
            name = self.possible_agents[i]
            if terms[name] or truncs[name]:
                self._active[i] = False
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """Global state: every agent's pose, goal and running flag, (n_agents * 8,)."""
        return np.concatenate(
            [self._poses, self._goals, self._active[:, None].astype(float)], axis=1
        ).ravel()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self._renderer is None:
            self._renderer = PlanarRenderer(self.world.bounds)
        act = np.flatnonzero(self._active)
        first = act[0] if len(act) else 0
        return self._renderer.draw(
            robot=self._poses[first, :2],
            others=self._poses[act[1:], :2] if len(act) > 1 else np.zeros((0, 2)),
            radius=self.world.agent_radius,
            goal_box=tuple(self._goals[first]),
            title=f"step {self._steps}",
        )


def parallel_env(**kwargs: Any) -> UnicycleSwarmEnv:
    """The swarm as a PettingZoo ``ParallelEnv`` (keyword arguments of UnicycleSwarmEnv)."""
    return UnicycleSwarmEnv(**kwargs)


def env(**kwargs: Any):
    """The swarm as a PettingZoo AEC env (``parallel_to_aec`` of :func:`parallel_env`)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))
