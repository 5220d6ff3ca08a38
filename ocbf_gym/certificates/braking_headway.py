"""The adaptive cruise control's certificate: full braking keeps the headway h = z - T v >= 0.

**Backup**: full braking u = -c_d m g.  Along it (forward Euler, Eq. 24) v+ = v - dt beta(v)
with beta(v) = c_d g + F_r(v) / m, and h+ - h = dt phi(v) with phi(v) = v_l - v + T beta(v),
which decreases in v; so h falls while v > v~ and rises after, where::

    v~  = v_l + T beta(v~)          (the fixed point; h stops decreasing below it)   [m/s]
    b   = beta(v~)                   (a lower bound of the deceleration while v >= v~) [m/s^2]
    v_c = v_l + T b - b dt / 2                                                        [m/s]

Bounding the deceleration by b while v >= v~ (t = j dt) gives h_j >= h + t (v_l - v + T b -
b dt / 2) + b t^2 / 2, and minimising over t gives the **terminal set** (kappa = 0 for the
forms whose appended row is h >= 0, kappa = dt / gamma for DCBF(gamma), whose decay row
gamma h_j + dt phi(v_j) >= 0 is bounded the same way)::

    m(x) = z - T v - kappa (v - v~) - [v - v_c - kappa b]_+^2 / (2 b) >= 0     [m]
    (and h >= 0 when kappa > 0)

an Ames-type braking barrier for this discrete model, with the rolling resistance in b, the
headway kept along the braking and the exact dt / 2 correction.  The positive part is lifted
by one slack s >= 0, s >= v - v_c - kappa b, h - kappa (v - v~) - s^2 / (2 b) >= 0 (exact and
smooth).  Invariance: for v >= v~ the bound from x+ is the bound from x one step later (the
dt / 2 term makes it an identity), so m(x+) >= m(x); for v < v~ the bracket is 0 and h only
grows.  The lead car's speed v_l must be the model's (known and constant).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .base import Row, TerminalIngredient, terminal_decay

__all__ = ["BrakingHeadway"]


@dataclass(frozen=True)
class BrakingHeadway(TerminalIngredient):
    """Terminal set of :class:`~ocbf_gym.systems.AdaptiveCruise` for h = z - T v.

    Args:
        system: the ACC model (dt, m, g, F_r, c_d, v_l are read off it).
        headway: T [s] of the barrier.
    """

    system: object
    headway: float = 1.8
    v_tilde: float = field(init=False)
    b: float = field(init=False)
    v_c: float = field(init=False)

    def __post_init__(self) -> None:
        s, T = self.system, float(self.headway)
        v = s.v_lead
        for _ in range(200):  # a contraction: |T beta'(v)| ~ 0.006
            v = s.v_lead + T * self._beta(v)
        b = self._beta(v)
        object.__setattr__(self, "v_tilde", float(v))
        object.__setattr__(self, "b", float(b))
        object.__setattr__(self, "v_c", float(s.v_lead + T * b - b * s.dt / 2))

    def _beta(self, v):
        s = self.system
        return s.c_d * s.g + s.rolling_resistance(v) / s.m

    def backup(self, x: np.ndarray) -> np.ndarray:
        return self.system.u_lb.copy()

    def backup_expr(self, x):
        return ca.DM(self.system.u_lb)

    def _kappa(self, form, horizon) -> float:
        g = terminal_decay(form, horizon)
        return 0.0 if g >= 1.0 else self.system.dt / g

    def n_var(self, n_barriers: int) -> int:
        return 1

    def variable_bounds(self) -> tuple[float, float]:
        return 0.0, np.inf

    def rows(self, system, barrier, x_N, params, variables=None, form=None, horizon=1):
        k = self._kappa(form, horizon)
        v, z = x_N[1], x_N[2]
        h = z - self.headway * v
        s = variables[0]
        out: list[Row] = [
            (s - (v - self.v_c - k * self.b), 0.0, np.inf),
            (h - k * (v - self.v_tilde) - s**2 / (2 * self.b), 0.0, np.inf),
        ]
        if k > 0:
            out.append((h, 0.0, np.inf))
        return out

    def variable_guess(self, x_N, params, form=None, horizon=1) -> np.ndarray:
        k = self._kappa(form, horizon)
        return np.array([max(0.0, float(x_N[1]) - self.v_c - k * self.b)])

    def variable_guess_expr(self, x_N, params, form=None, horizon=1):
        k = self._kappa(form, horizon)
        return ca.fmax(0.0, x_N[1] - self.v_c - k * self.b)

    def contains(self, system, barrier, x, params, form=None, horizon=1) -> float:
        """m(x) [m] (>= 0: inside)."""
        k = self._kappa(form, horizon)
        x = np.asarray(x, dtype=float)
        v, z = x[1], x[2]
        h = z - self.headway * v
        e = max(v - self.v_c - k * self.b, 0.0)
        m = h - k * (v - self.v_tilde) - e**2 / (2 * self.b)
        return float(min(m, h))
