"""Filter your own environment: a planar single integrator among two circular obstacles.

The package does not ship this environment.  To make ``SafetyFilter`` work on it, the env only
has to describe itself with a :class:`~ocbf_gym.spec.ControlSpec`:

1. the dynamics, as a :class:`~ocbf_gym.systems.System` whose ``step_expr`` is written with
   operations valid for CasADi symbols *and* numpy arrays (the env simulates with the very same
   function the MPC predicts with);
2. the barrier h(x; p) >= 0, here :class:`~ocbf_gym.barriers.CircleObstacle` (or your own
   :class:`~ocbf_gym.barriers.Barrier` subclass: an ``expr(x, p)`` of indexing and arithmetic);
3. a decoder that reads the MPC's inputs (x0, reference, barrier parameters over the horizon)
   off an observation;
4. optionally a backup action for failed solves;
5. optionally a certificate (:mod:`ocbf_gym.certificates`): a set that a backup keeps safe
   forever, which makes the filter recursively feasible.  Here it is the simplest one: a
   single integrator stops at once (u = 0 keeps x), so every safe state is in the invariant
   set (an :class:`~ocbf_gym.certificates.InvariantSet` of h >= 0 itself).

Run:  python examples/custom_env.py
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ocbf_gym import forms
from ocbf_gym.barriers import CircleObstacle
from ocbf_gym.certificates import InvariantSet
from ocbf_gym.spec import (
    BackupPolicy,
    ControlSpec,
    MPCInputs,
    ObservationDecoder,
    QuadraticCost,
)
from ocbf_gym.systems import System
from ocbf_gym.wrappers import SafetyFilter, SafetyMetrics

OBSTACLES = np.array([[0.0, 0.15, 0.6], [1.6, -0.35, 0.5]])  # (x, y, r) [m]


class SingleIntegrator2D(System):
    """p_{k+1} = p_k + dt u_k; state (x, y) [m], input (v_x, v_y) [m/s], |v_i| <= 1."""

    state_names = ("x", "y")
    input_names = ("v_x", "v_y")

    def __init__(self, dt: float = 0.1, speed: float = 1.0) -> None:
        super().__init__(2, 2, dt, x_lb=-3.0, x_ub=3.0, u_lb=-speed, u_ub=speed)

    def step_expr(self, x, u):  # CasADi (the MPC) ...
        return x + self.dt * u

    def step(self, x, u):  # ... and numpy (the env): the same model
        return np.asarray(x, dtype=float) + self.dt * np.asarray(u, dtype=float)


class StaticObstacleDecoder(ObservationDecoder):
    """Observation [x, y, goal_x, goal_y]; the obstacles are fixed, so they are not observed."""

    def __init__(self, obstacles: np.ndarray) -> None:
        self.obstacles = np.asarray(obstacles, dtype=float)

    def decode(self, obs, horizon):
        obs = np.asarray(obs, dtype=float)
        params = np.repeat(self.obstacles[:, None, :], horizon + 1, axis=1)  # (2, N+1, 3)
        return MPCInputs(x0=obs[:2].copy(), x_ref=obs[2:4].copy(), barrier_params=params)


class Stop(BackupPolicy):
    """u = 0: a single integrator that stops keeps h constant, so stopping is always safe."""

    def __call__(self, x):
        return np.zeros(2)


class TwoObstacleEnv(gym.Env):
    """Go from (-2.5, 0) to (2.5, 0) past two discs; reward = progress; cost = 1 inside a disc."""

    metadata = {"render_modes": []}

    def __init__(self, max_episode_steps: int = 120) -> None:
        self.system = SingleIntegrator2D()
        self.barrier = CircleObstacle((0, 1))
        self.goal = np.array([2.5, 0.0])
        self.max_episode_steps = max_episode_steps
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = spaces.Box(-3.0, 3.0, (4,), np.float64)

    def control_spec(self) -> ControlSpec:
        return ControlSpec(
            system=self.system,
            barrier=self.barrier,
            n_barriers=len(OBSTACLES),
            cost=QuadraticCost(Q=np.eye(2), R=0.1 * np.eye(2), P=10 * np.eye(2)),
            decoder=StaticObstacleDecoder(OBSTACLES),
            backup=Stop(),
            name="TwoObstacles",
            # stopping keeps h and the box: the safe set is invariant under the backup
            certificate=InvariantSet(condition=self.barrier.expr, backup=Stop()),
        )

    def _obs(self):
        return np.concatenate([self.p, self.goal])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = np.array([-2.5, 0.0]) + self.np_random.uniform(-0.2, 0.2, 2)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        u = self.system.clip_input(np.asarray(action, dtype=float))
        d0 = np.linalg.norm(self.p - self.goal)
        self.p = self.system.step(self.p, u)
        self.t += 1
        h = self.barrier.values(self.p, OBSTACLES)
        d1 = np.linalg.norm(self.p - self.goal)
        reached = d1 < 0.05
        info = {"h": h, "h_min": float(h.min()), "cost": float(h.min() < -1e-6),
                "goal_reached": bool(reached)}  # fmt: skip
        truncated = self.t >= self.max_episode_steps
        return self._obs(), float(d0 - d1), bool(reached), truncated, info


def straight_to_goal(obs: np.ndarray) -> np.ndarray:
    """A nominal policy that ignores the obstacles: full speed along the line to the goal."""
    d = obs[2:4] - obs[:2]
    return np.clip(3.0 * d, -1.0, 1.0)


def run(env: gym.Env, episodes: int = 5) -> dict[str, float]:
    records = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        while True:
            obs, _, terminated, truncated, info = env.step(straight_to_goal(obs))
            if terminated or truncated:
                records.append(info["episode"])
                break
    return {
        "success": np.mean([r["is_success"] for r in records]),
        "violations/episode": np.mean([r["violations"] for r in records]),
        "interventions/episode": np.mean([r["interventions"] for r in records]),
        "min h [m^2]": min(r["min_h"] for r in records),
        "steps": np.mean([r["l"] for r in records]),
    }


def main() -> None:
    setups = {
        "no filter": SafetyMetrics(TwoObstacleEnv()),
        "CBF-QP (DCBF, N=1)": SafetyMetrics(SafetyFilter(TwoObstacleEnv(), "dcbf", 1)),
        "GOCBF (N=8)": SafetyMetrics(
            SafetyFilter(TwoObstacleEnv(), forms.GOCBF(s0=0.1, weight=10.0), horizon=8)
        ),
    }
    rows = {name: run(env) for name, env in setups.items()}
    keys = list(next(iter(rows.values())))
    print("| filter | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, res in rows.items():
        print(f"| {name} | " + " | ".join(f"{v:.3g}" for v in res.values()) + " |")


if __name__ == "__main__":
    main()
