"""The unicycle world of Sec. 5.3 shared by ``UnicycleCrowd-v0`` and ``unicycle_swarm_v0``.

Agents are unicycles of Eq. (25) (forward Euler, :class:`~ocbf_gym.systems.Unicycle`) in a
square arena.  Agent j is a disc of radius ``agent_radius``; two agents collide when their
centres are closer than ``d_safe = 2 * agent_radius``, so the barrier of the ego against agent j
is ``h_j = ||p - p_j||^2 - d_safe^2`` [m^2] (a :class:`~ocbf_gym.barriers.CircleObstacle` with
r = d_safe).

**Prediction of the other agents.**  In the crowd task the other agents move with the fixed,
known input (v, omega) = (0.15 m/s, 0.1 rad/s) of Sec. 5.3 and are simulated with the very same
forward-Euler model, so rolling their observed pose forward with that input
(:func:`predict_poses`) gives their *exact* future positions: the MPC's barrier parameters at
step k of its horizon are where agent j will really be at step k (``tests/test_unicycle.py``
checks predicted == simulated).  In the swarm every agent is controlled and its future input is
unknown; there the prediction holds each neighbour's last applied input constant (an
approximation, exact only while the neighbour keeps its input).

**Observation block of the neighbours.**  A controller sees the K = ``n_nearest`` agents
nearest to it (Euclidean distance now), one row ``(x, y, theta, v, omega, present)`` each,
nearest first; when fewer than K exist the block is padded with *dummies*
(``present = 0``): stationary agents :data:`DUMMY_OFFSET` m away in x and y from the observer,
whose barrier is ~2 DUMMY_OFFSET^2 m^2 and never active.  One barrier per row keeps the MPC
small (K barriers whatever the crowd size), which keeps solves fast; with the default K = 6,
dt = 0.1 s, horizon N = 8 and top speeds 0.4 + 0.15 m/s, an agent that is not among the 6
nearest now would have to close more than the gap to the 6th nearest within 0.8 s to matter,
which in the default crowd densities rarely happens (the env still checks every agent for
collisions).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..barriers import CircleObstacle
from ..checks import as_real
from ..spec import BackupPolicy, ControlSpec, MPCInputs, ObservationDecoder, QuadraticCost
from ..systems import Unicycle
from ._common import check_positive_int

__all__ = [
    "BOUNDS_TOLERANCE",
    "DUMMY_OFFSET",
    "NEIGHBOUR_FIELDS",
    "OTHER_INPUT",
    "CrowdDecoder",
    "Stop",
    "UnicycleWorld",
    "in_rect",
    "neighbour_block",
    "predict_poses",
    "step_poses",
]

#: Fixed input (v [m/s], omega [rad/s]) of the other agents in Sec. 5.3.
OTHER_INPUT = (0.15, 0.1)
#: Distance [m] (in x and in y) of a padding dummy from the observer.
DUMMY_OFFSET = 10.0
#: An agent is out of the arena when |x| or |y| exceeds the half-width by more than this [m]
#: (absorbs the solver tolerance of an MPC whose state bound is active).
BOUNDS_TOLERANCE = 1e-6
#: Fields of one row of the neighbour block of an observation.
NEIGHBOUR_FIELDS = ("x", "y", "theta", "v", "omega", "present")


def step_poses(poses: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """One forward-Euler step of Eq. (25) for many agents: (n, 3), (n, 2) -> (n, 3)."""
    poses = np.asarray(poses, dtype=float)
    inputs = np.asarray(inputs, dtype=float)
    out = poses.copy()
    out[:, 0] += dt * np.cos(poses[:, 2]) * inputs[:, 0]
    out[:, 1] += dt * np.sin(poses[:, 2]) * inputs[:, 0]
    out[:, 2] += dt * inputs[:, 1]
    return out


def predict_poses(poses: np.ndarray, inputs: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Poses under a constant input over ``steps`` steps: (n, 3), (n, 2) -> (n, steps+1, 3).

    Entry [:, 0] is the current pose.  This is the same arithmetic as the simulation
    (:func:`step_poses`, Eq. 25), so for agents that keep their input it is exact.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    inputs = np.broadcast_to(np.asarray(inputs, dtype=float), (len(poses), 2))
    out = np.empty((len(poses), steps + 1, 3))
    out[:, 0] = poses
    cur = poses
    for k in range(steps):
        cur = step_poses(cur, inputs, dt)
        out[:, k + 1] = cur
    return out


def in_rect(p: np.ndarray, rect: Sequence[float]) -> bool:
    """Whether point ``p`` (2,) lies in the closed rectangle (x_min, y_min, x_max, y_max)."""
    return bool(rect[0] <= p[0] <= rect[2] and rect[1] <= p[1] <= rect[3])


def _rect_distance(p: np.ndarray, rect: Sequence[float]) -> float:
    dx = max(rect[0] - p[0], 0.0, p[0] - rect[2])
    dy = max(rect[1] - p[1], 0.0, p[1] - rect[3])
    return float(np.hypot(dx, dy))


def neighbour_block(
    observer: np.ndarray, poses: np.ndarray, inputs: np.ndarray, k: int
) -> np.ndarray:
    """The K-nearest block of an observation, (k, 6) rows (x, y, theta, v, omega, present).

    Args:
        observer: (2,) position of the observing agent [m].
        poses: (n, 3) poses of the other agents (the observer excluded).
        inputs: (n, 2) their current inputs (v, omega).
        k: number of rows K; rows beyond n are dummies (see the module docstring).
    """
    observer = np.asarray(observer, dtype=float)
    block = np.zeros((k, 6))
    block[:, 0] = observer[0] + DUMMY_OFFSET
    block[:, 1] = observer[1] + DUMMY_OFFSET
    n = len(poses)
    if n and k:
        d2 = np.sum((poses[:, :2] - observer) ** 2, axis=1)
        order = np.argsort(d2, kind="stable")[:k]
        m = len(order)
        block[:m, :3] = poses[order]
        block[:m, 3:5] = inputs[order]
        block[:m, 5] = 1.0
    return block


@dataclass(frozen=True)
class Stop(BackupPolicy):
    """Backup input of a unicycle: stand still, (v, omega) = (0, 0) clipped into the bounds."""

    system: Unicycle

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.system.clip_input(np.zeros(2))


@dataclass(frozen=True)
class CrowdDecoder(ObservationDecoder):
    """Reads the crowd MPC's inputs off an observation ``[x, y, theta, goal(4), K x 6]``.

    The goal block is the rectangle (x_min, y_min, x_max, y_max) [m]; the tracking reference is
    its centre, with the bearing from the agent to the centre as heading reference (unwrapped
    to within pi of the current heading).  Without a heading term, a unicycle whose goal lies
    straight behind it sits at a stationary point of the MPC (at v = omega = 0 the position
    cost has zero gradient in omega) and never turns; the small heading weight of the envs'
    cost removes that.  Each neighbour row becomes
    one barrier instance whose parameters (x_j, y_j, d_safe) at step k of the horizon are the
    neighbour's predicted position (:func:`predict_poses`), so ``barrier_params`` has shape
    (K, N+1, 3).

    Args:
        n_nearest: K, rows of the neighbour block.
        dt: time step [s] used for the prediction (the world's).
        d_safe: collision distance [m] (2 agent radii).
    """

    n_nearest: int
    dt: float
    d_safe: float

    @property
    def obs_size(self) -> int:
        return 7 + 6 * self.n_nearest

    def decode(self, obs: np.ndarray, horizon: int) -> MPCInputs:
        obs = np.asarray(obs, dtype=float).ravel()
        if obs.shape != (self.obs_size,):
            raise ValueError(f"observation of shape {obs.shape}, expected ({self.obs_size},)")
        x0 = obs[:3].copy()
        g = obs[3:7]
        cx, cy = (g[0] + g[2]) / 2, (g[1] + g[3]) / 2
        bearing = np.arctan2(cy - x0[1], cx - x0[0])
        # heading reference: the bearing to the goal, unwrapped next to the current heading
        theta_ref = x0[2] + (bearing - x0[2] + np.pi) % (2 * np.pi) - np.pi
        x_ref = np.array([cx, cy, theta_ref])
        rows = obs[7:].reshape(self.n_nearest, 6)
        pred = predict_poses(rows[:, :3], rows[:, 3:5], self.dt, horizon)
        params = np.empty((self.n_nearest, horizon + 1, 3))
        params[:, :, :2] = pred[:, :, :2]
        params[:, :, 2] = self.d_safe
        return MPCInputs(x0, x_ref, params)


class UnicycleWorld:
    """Geometry and model of the Sec. 5.3 world, shared by the crowd and the swarm envs.

    Args:
        arena_half_width: the arena is [-a, a]^2 [m]; also the controlled agents' state bound.
        agent_radius: radius of every agent [m]; d_safe = 2 * agent_radius.
        dt: time step [s] of Eq. (25).
        v_max: top linear speed [m/s] of a controlled agent; v in [0, v_max] (forward only).
        omega_max: top turn rate [rad/s]; omega in [-omega_max, omega_max].
        n_nearest: K, neighbours in an observation (= barriers of the MPC).
    """

    def __init__(
        self,
        arena_half_width: float = 1.6,
        agent_radius: float = 0.075,
        dt: float = 0.1,
        v_max: float = 0.4,
        omega_max: float = 2.0,
        n_nearest: int = 6,
    ) -> None:
        for name, val in dict(
            arena_half_width=arena_half_width,
            agent_radius=agent_radius,
            dt=dt,
            v_max=v_max,
            omega_max=omega_max,
        ).items():
            val = as_real(name, val)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be a positive finite number, got {val!r}")
        n_nearest = check_positive_int("n_nearest", n_nearest)
        self.arena_half_width = float(arena_half_width)
        self.agent_radius = float(agent_radius)
        self.d_safe = 2.0 * self.agent_radius
        self.dt = float(dt)
        self.n_nearest = int(n_nearest)
        self.system = Unicycle(
            dt=self.dt,
            v_bounds=(0.0, float(v_max)),
            omega_bounds=(-float(omega_max), float(omega_max)),
            xy_bound=self.arena_half_width,
        )
        self.barrier = CircleObstacle((0, 1))
        self.decoder = CrowdDecoder(self.n_nearest, self.dt, self.d_safe)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        a = self.arena_half_width
        return (-a, a, -a, a)

    def check_rect(self, name: str, rect: Sequence[float]) -> np.ndarray:
        """``rect`` as (x_min, y_min, x_max, y_max) inside the arena, else ``ValueError``."""
        r = np.asarray(rect, dtype=float).ravel()
        if r.shape != (4,) or not np.all(np.isfinite(r)) or r[0] >= r[2] or r[1] >= r[3]:
            raise ValueError(
                f"{name} must be a rectangle (x_min, y_min, x_max, y_max) with x_min < x_max "
                f"and y_min < y_max, got {rect!r}"
            )
        a = self.arena_half_width
        if np.any(np.abs(r) > a):
            raise ValueError(
                f"{name} {tuple(r.tolist())} lies (partly) outside the arena [-{a}, {a}]^2"
            )
        return r

    def check_pose(self, name: str, pose: Sequence[float]) -> np.ndarray:
        """``pose`` as a finite (x, y, theta) with (x, y) inside the arena, else ``ValueError``."""
        p = np.asarray(pose, dtype=float).ravel()
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"{name} must be 3 finite numbers (x, y, theta), got {pose!r}")
        a = self.arena_half_width
        if np.any(np.abs(p[:2]) > a):
            raise ValueError(f"{name} position {p[:2]} lies outside the arena [-{a}, {a}]^2")
        return p

    def control_spec(
        self, cost: QuadraticCost, name: str = "UnicycleCrowd", shield=None
    ) -> ControlSpec:
        """ControlSpec with K circle barriers of radius d_safe and the :class:`CrowdDecoder`
        (and ``shield``, an evasive look-ahead check, where the others do not react)."""
        return ControlSpec(
            system=self.system,
            barrier=self.barrier,
            n_barriers=self.n_nearest,
            cost=cost,
            decoder=self.decoder,
            backup=Stop(self.system),
            name=name,
            shield=shield,
        )

    def sample_poses(
        self,
        rng: np.random.Generator,
        n: int,
        *,
        avoid_points: Sequence[tuple[np.ndarray, float]] = (),
        avoid_rects: Sequence[tuple[Sequence[float], float]] = (),
        min_separation: float = 0.0,
        max_tries: int = 10_000,
    ) -> np.ndarray:
        """``n`` uniform poses in the arena, by rejection, (n, 3) with theta in [-pi, pi).

        Args:
            rng: the env's ``np_random``.
            avoid_points: (point (2,), clearance [m]) pairs a pose must keep away from.
            avoid_rects: (rectangle, clearance [m]) pairs a pose must keep away from.
            min_separation: minimum distance [m] between the sampled poses.

        Raises:
            RuntimeError: if the constraints cannot be met in ``max_tries`` draws (crowd too
                dense for the arena).
        """
        a = self.arena_half_width
        out = np.empty((n, 3))
        count = tries = 0
        while count < n:
            tries += 1
            if tries > max_tries:
                raise RuntimeError(
                    f"could not place {n} agents in the arena [-{a}, {a}]^2 with the required "
                    f"clearances after {max_tries} draws; use fewer agents or a larger arena"
                )
            p = rng.uniform(-a, a, 2)
            if any(np.linalg.norm(p - np.asarray(q)) < c for q, c in avoid_points):
                continue
            if any(_rect_distance(p, r) < c for r, c in avoid_rects):
                continue
            if (
                min_separation > 0
                and count
                and np.min(np.linalg.norm(out[:count, :2] - p, axis=1)) < min_separation
            ):
                continue
            out[count, :2] = p
            out[count, 2] = rng.uniform(-np.pi, np.pi)
            count += 1
        return out

    def barrier_values(self, p: np.ndarray, others: np.ndarray) -> np.ndarray:
        """h_j = ||p - p_j||^2 - d_safe^2 [m^2] for every other agent: (2,), (n, 2+) -> (n,)."""
        others = np.asarray(others, dtype=float)
        if others.size == 0:
            return np.zeros(0)
        others = others.reshape(-1, others.shape[-1])
        return np.sum((others[:, :2] - np.asarray(p)[:2]) ** 2, axis=1) - self.d_safe**2
