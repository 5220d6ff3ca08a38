"""The planar double integrator's certificate: its braking path stays in the box and clear of
every disk.

**Backup** (straight-line braking along the velocity; |u_i| = |v_i| / ||v|| <= 1 per axis)::

    pi(x) = -v / max(||v||, dt)        [m/s^2]

From x = (p, v) the position moves along the segment from p towards

    q(x) = p + v (||v|| + dt) / 2      [m]

and stops at or before q (a full step gives q(x+) = q(x) - d dt^2 / 2 with d = v / ||v||, the
last, partial step stops on the segment), so the remaining segment only shrinks under the
backup.  In the rows ||v|| becomes nu(v) = sqrt(||v||^2 + eps^2) (smooth; the segment gets
longer and stays nested, because s (sqrt(s^2 + eps^2) - s) increases with s).

**Terminal set** for the form's decay g (:func:`~ocbf_gym.certificates.base.terminal_decay`)::

    -b <= q(x_N)_i <= b                                   (the braking path in the box)
    dist(c_j, [p_N, q(x_N)]) >= R_j(p_N),   R_j^2 = g r_j^2 + (1 - g) ||p_N - c_j||^2

i.e. min over the segment of h_j >= (1 - g) h_j(p_N): the whole remaining path loses at most
the fraction g of h, which makes the appended DCBF row hold (g = 1: the path clears the disk).
A segment clears a disk exactly when a line separates them, so each disk gets one angle
theta_j (a decision variable) and two rows in metres, n = (cos theta_j, sin theta_j)::

    n . (p_N - c_j) >= R_j,      n . (q(x_N) - c_j) >= R_j

The box on the velocities is the MPC's state bound; velocities only shrink under the backup.
Invariance and the appended row hold by the nesting of the segments (a point of a nested
segment of a convex quadratic along a line; ``tests/test_certificates.py`` samples it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Row, TerminalIngredient, terminal_decay

__all__ = ["BrakingSegment"]


@dataclass(frozen=True)
class BrakingSegment(TerminalIngredient):
    """Terminal set of a planar double integrator with circular barriers (Eq. 22) in a box.

    Args:
        dt: the system's time step [s].
        position_bound: b, the box |p_i| <= b [m].
        position_indices, velocity_indices: where p and v sit in the state.
        eps: the smoothing of ||v|| in the rows [m/s].
    """

    dt: float
    position_bound: float
    position_indices: tuple[int, int] = (0, 1)
    velocity_indices: tuple[int, int] = (2, 3)
    eps: float = 1e-3

    # ---------------------------------------------------------------- the backup
    def backup(self, x: np.ndarray) -> np.ndarray:
        v = np.asarray(x, dtype=float)[list(self.velocity_indices)]
        return -v / max(math.sqrt(float(v.dot(v))), self.dt)  # ||v||, as np.linalg.norm

    def backup_expr(self, x):
        k, m = self.velocity_indices
        v = ca.vertcat(x[k], x[m])
        return -v / ca.fmax(ca.sqrt(x[k] * x[k] + x[m] * x[m]), self.dt)

    # ---------------------------------------------------------------- rows
    def _q(self, p, v, sqrt):
        nu = sqrt(v[0] ** 2 + v[1] ** 2 + self.eps**2)
        return p + v * (nu + self.dt) / 2

    @staticmethod
    def _radius(p, c, r, g, sqrt):
        if g >= 1.0:
            return r
        d = p - c
        return sqrt(g * r**2 + (1 - g) * (d[0] ** 2 + d[1] ** 2))

    def n_var(self, n_barriers: int) -> int:
        return n_barriers

    def tightened(self, system, margin) -> BrakingSegment:
        """The same set in the box shrunk by the larger of the positions' margins: the
        invariance argument holds for any box, and the velocities only shrink under the
        backup, so their tightened bounds hold along it too."""
        m = max(float(margin[i]) for i in self.position_indices)
        return dataclasses.replace(self, position_bound=float(self.position_bound) - m)

    def rows(self, system, barrier, x_N, params, variables=None, form=None, horizon=1):
        g = terminal_decay(form, horizon)
        i, j = self.position_indices
        k, m = self.velocity_indices
        p, v = ca.vertcat(x_N[i], x_N[j]), ca.vertcat(x_N[k], x_N[m])
        q = self._q(p, v, ca.sqrt)
        b = float(self.position_bound)
        out: list[Row] = [(q[0], -b, b), (q[1], -b, b)]
        for n_i, prm in enumerate(params):
            c, r = ca.vertcat(prm[0], prm[1]), prm[2]
            n = ca.vertcat(ca.cos(variables[n_i]), ca.sin(variables[n_i]))
            radius = self._radius(p, c, r, g, ca.sqrt)
            out.append((ca.dot(n, p - c) - radius, 0.0, np.inf))
            out.append((ca.dot(n, q - c) - radius, 0.0, np.inf))
        return out

    # ---------------------------------------------------------------- numeric side
    def _segment(self, x):
        x = np.asarray(x, dtype=float)
        p = x[list(self.position_indices)]
        v = x[list(self.velocity_indices)]
        return p, self._q(p, v, np.sqrt)

    def variable_guess(self, x_N, params, form=None, horizon=1) -> np.ndarray:
        """theta_j pointing from each centre to the closest point of the braking segment.

        In Python floats (a guess per step on two-vectors: numpy's per-call cost would be
        most of it)."""
        x = np.asarray(x_N, dtype=float)
        (i, j), (k, m) = self.position_indices, self.velocity_indices
        px, py, vx, vy = float(x[i]), float(x[j]), float(x[k]), float(x[m])
        half = (math.sqrt(vx**2 + vy**2 + self.eps**2) + self.dt) / 2
        wx, wy = vx * half, vy * half  # q - p
        a = wx * wx + wy * wy
        out = []
        for prm in np.atleast_2d(np.asarray(params, dtype=float)).tolist():
            dx, dy = px - prm[0], py - prm[1]
            t = 0.0 if a <= 0 else min(1.0, max(0.0, -(dx * wx + dy * wy) / a))
            out.append(math.atan2(dy + t * wy, dx + t * wx))
        return np.asarray(out, dtype=float)

    def variable_guess_expr(self, x_N, params, form=None, horizon=1):
        """:meth:`variable_guess` in CasADi (the same operations)."""
        (i, j), (k, m) = self.position_indices, self.velocity_indices
        px, py, vx, vy = x_N[i], x_N[j], x_N[k], x_N[m]
        half = (ca.sqrt(vx**2 + vy**2 + self.eps**2) + self.dt) / 2
        wx, wy = vx * half, vy * half
        a = wx * wx + wy * wy
        out = []
        for prm in params:
            dx, dy = px - prm[0], py - prm[1]
            t = ca.if_else(a <= 0, 0.0, ca.fmin(1.0, ca.fmax(0.0, -(dx * wx + dy * wy) / a)))
            out.append(ca.atan2(dy + t * wy, dx + t * wx))
        return ca.vertcat(*out)

    def contains(self, system, barrier, x, params, form=None, horizon=1) -> float:
        """min of the box margins [m] and, per disk, of min over the segment of h_j minus
        (1 - g) h_j(p_N) [m^2] (>= 0: inside)."""
        g = terminal_decay(form, horizon)
        x = np.asarray(x, dtype=float)
        p, q = self._segment(x)
        b = float(self.position_bound)
        margins = [b - np.max(np.abs(p)), b - np.max(np.abs(q))]
        for prm in np.atleast_2d(np.asarray(params, dtype=float)):
            d, w = p - prm[:2], q - p
            a, bb, e = float(w @ w), float(d @ w), g * float(d @ d - prm[2] ** 2)
            t = 0.0 if a <= 0 else min(1.0, max(0.0, -bb / a))
            margins.append(min(e, a * t * t + 2 * bb * t + e))
        return float(min(margins))
