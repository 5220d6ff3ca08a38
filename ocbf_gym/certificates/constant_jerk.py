"""The triple integrator's certificate: a constant saturated jerk carries the state away from
the barrier for good.

**Backup**: pi(x) = sigma, sigma in {+1, -1} times the jerk bound.  It does not depend on the
state, so the maneuver from f(x, sigma) is the tail of the one from x, and it is affine in x::

    a_j = a + sigma j dt,   v_j = v + j dt a + sigma dt^2 j (j - 1) / 2,
    x_j = x + j dt v + dt^2 a j (j - 1) / 2 + sigma dt^3 j (j - 1) (j - 2) / 6

**Terminal set** (J maneuver steps, the form's decay g,
:func:`~ocbf_gym.certificates.base.terminal_decay`):

* ball h = x^2 + v^2 + a^2 - r^2: for g = 1, h(x_j) >= 0 for j = 1..J and sigma a_J >= r
  (after J, |a| keeps growing, so h >= a^2 - r^2 >= 0 forever); for g < 1, the decay rows
  h(x_{j+1}) >= (1 - g) h(x_j), j = 0..J-1, and sigma x_J, sigma v_J, sigma a_J >= 0 (after J
  all three grow in magnitude with their sign, so h never decreases again);
* half-space h = -x (sigma = -1): the same rows along the maneuver, with v_J <= 0 and
  a_J <= 0 at the end (after J, x never increases again).

The two signs are two *modes* (two sets whose union is invariant but not smooth): the task
declares both, and the filter solves the mode of its last certified plan first.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..checks import check_int
from .base import Row, TerminalIngredient, terminal_decay

__all__ = ["ConstantJerk"]

#: Barrier shapes the certificate knows (the triple integrator's two barriers).
SHAPES = ("ball", "half-space")


@dataclass(frozen=True)
class ConstantJerk(TerminalIngredient):
    """Terminal set of the triple integrator [x, v, a] under the jerk sigma * u_bound.

    Args:
        dt: time step [s].
        u_bound: the jerk bound [m/s^3].
        sigma: +1 or -1, the sign of the backup's jerk.
        steps: J, the maneuver steps checked.
        shape: ``"ball"`` (h = x^2 + v^2 + a^2 - radius^2) or ``"half-space"`` (h = -x).
        radius: the ball's radius.
    """

    dt: float
    u_bound: float
    sigma: float
    steps: int
    shape: str = "ball"
    radius: float = 1.0

    def __post_init__(self) -> None:
        if self.sigma not in (1.0, -1.0):
            raise ValueError(f"sigma must be +1 or -1, got {self.sigma!r}")
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}, got {self.shape!r}")
        if self.shape == "half-space" and self.sigma > 0:
            raise ValueError("the half-space barrier h = -x needs sigma = -1")
        object.__setattr__(self, "steps", check_int("steps", self.steps, 1))

    def backup(self, x: np.ndarray) -> np.ndarray:
        return np.array([self.sigma * self.u_bound])

    def backup_expr(self, x):
        return ca.DM([self.sigma * self.u_bound])

    def _rollout(self, s):
        x, v, a = s[0], s[1], s[2]
        out = [(x, v, a)]
        jerk = self.sigma * self.u_bound
        for _ in range(self.steps):
            x, v, a = x + self.dt * v, v + self.dt * a, a + self.dt * jerk
            out.append((x, v, a))
        return out

    def _h(self, s):
        if self.shape == "ball":
            return s[0] ** 2 + s[1] ** 2 + s[2] ** 2 - self.radius**2
        return -s[0]

    def _conditions(self, s, g) -> list[tuple[object, float]]:
        """(expr, lower bound) pairs of the set, for numbers or CasADi."""
        traj = self._rollout(s)
        if g >= 1.0:
            out = [(self._h(traj[j]), 0.0) for j in range(1, self.steps + 1)]
        else:
            out = [
                (self._h(traj[j + 1]) - (1 - g) * self._h(traj[j]), 0.0) for j in range(self.steps)
            ]
        x_J, v_J, a_J = traj[-1]
        sg = self.sigma
        if self.shape == "ball":
            out += (
                [(sg * a_J, self.radius)]
                if g >= 1.0
                else [(sg * x_J, 0.0), (sg * v_J, 0.0), (sg * a_J, 0.0)]
            )
        else:
            out += [(-v_J, 0.0), (-a_J, 0.0)]
        return out

    def rows(self, system, barrier, x_N, params, variables=None, form=None, horizon=1):
        g = terminal_decay(form, horizon)
        out: list[Row] = [(e, lo, np.inf) for e, lo in self._conditions(x_N, g)]
        return out

    def contains(self, system, barrier, x, params, form=None, horizon=1) -> float:
        g = terminal_decay(form, horizon)
        s = tuple(float(t) for t in np.asarray(x, dtype=float))
        margins = [self._h(s)] + [float(e) - lo for e, lo in self._conditions(s, g)]
        return float(min(margins))
