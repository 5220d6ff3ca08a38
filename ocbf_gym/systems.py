"""Discrete-time dynamics x+ = f(x, u) shared by the environments and the controllers.

Every system is one small class.  Its :meth:`System.step_expr` is written once with operations
valid for both CasADi symbols and numpy arrays where possible; where it cannot be (matrix
products), the class gives a numpy twin with the same numbers, and ``tests/test_systems.py``
checks the two agree.  The environment simulates with :meth:`System.step` and the MPC predicts
with :attr:`System.f`, so the model lives in one place.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from functools import cached_property

import casadi as ca
import numpy as np

from .checks import as_real

try:  # the clip ufunc itself: ndarray.clip's Python wrapper costs as much as the clip
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip

__all__ = [
    "AdaptiveCruise",
    "DoubleIntegrator2D",
    "LinearSystem",
    "System",
    "TripleIntegrator",
    "Unicycle",
]


def _as_bounds(name: str, value, size: int) -> np.ndarray:
    raw = np.asarray(value, dtype=float)
    try:
        arr = np.broadcast_to(raw, (size,)).copy()
    except ValueError:
        raise ValueError(
            f"{name} must be a scalar or have shape ({size},), got shape {raw.shape}"
        ) from None
    if np.isnan(arr).any():
        raise ValueError(f"{name} contains NaN: got {arr}, expected numbers or +-inf")
    return arr


def _as_pair(name: str, value) -> tuple[float, float]:
    """``value`` as a (lo, hi) pair of real numbers with lo <= hi."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list, np.ndarray)):
        raise TypeError(f"{name} must be a (min, max) pair of numbers, got {value!r}")
    if len(value) != 2:
        raise ValueError(f"{name} must be exactly two numbers (min, max), got {value!r}")
    for v in value:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number)):
            raise TypeError(f"{name} must be a (min, max) pair of numbers, got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not lo <= hi:
        raise ValueError(f"{name} must satisfy min <= max, got {value!r}")
    return lo, hi


class System(ABC):
    """A discrete-time control system x_{k+1} = f(x_k, u_k).

    Attributes:
        n_x: state dimension.
        n_u: input dimension.
        dt: time step [s].
        x_lb, x_ub: state bounds, shape (n_x,); +-inf where unbounded.
        u_lb, u_ub: input bounds, shape (n_u,).
        state_names, input_names: labels used in plots and docs.
    """

    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    def __init__(self, n_x: int, n_u: int, dt: float, x_lb, x_ub, u_lb, u_ub) -> None:
        dt = as_real("dt", dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        self.n_x = int(n_x)
        self.n_u = int(n_u)
        self.dt = float(dt)
        self.x_lb = _as_bounds("x_lb", x_lb, self.n_x)
        self.x_ub = _as_bounds("x_ub", x_ub, self.n_x)
        self.u_lb = _as_bounds("u_lb", u_lb, self.n_u)
        self.u_ub = _as_bounds("u_ub", u_ub, self.n_u)
        if np.any(self.x_lb > self.x_ub):
            raise ValueError(f"state bounds cross: x_lb={self.x_lb} > x_ub={self.x_ub}")
        if np.any(self.x_lb == np.inf) or np.any(self.x_ub == -np.inf):
            raise ValueError(
                f"state bounds leave no feasible state: x_lb={self.x_lb} must be < +inf and "
                f"x_ub={self.x_ub} > -inf"
            )
        if np.any(self.u_lb > self.u_ub) or not np.all(np.isfinite(self.u_lb + self.u_ub)):
            raise ValueError(
                f"input bounds must be finite with u_lb <= u_ub, got u_lb={self.u_lb}, "
                f"u_ub={self.u_ub}"
            )

    @abstractmethod
    def step_expr(self, x, u):
        """x_{k+1} as a CasADi expression of the CasADi column vectors ``x`` (n_x) and ``u``."""

    @abstractmethod
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Numpy twin of :meth:`step_expr`: x (n_x,), u (n_u,) -> x_next (n_x,)."""

    @cached_property
    def f(self) -> ca.Function:
        """CasADi ``Function('f', [x, u], [x_next])``, built once per system object."""
        x = ca.SX.sym("x", self.n_x)
        u = ca.SX.sym("u", self.n_u)
        return ca.Function("f", [x, u], [self.step_expr(x, u)], ["x", "u"], ["x_next"])

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """``u`` clipped into [u_lb, u_ub]."""
        # the ufunc, not np.clip or the method: their dispatch costs more than the clip
        return _clip(np.asarray(u, dtype=float), self.u_lb, self.u_ub)

    def __getstate__(self) -> dict:
        # CasADi functions are rebuilt on demand rather than pickled.
        state = self.__dict__.copy()
        state.pop("f", None)
        return state


class LinearSystem(System):
    """x_{k+1} = A x_k + B u_k.

    Args:
        A: (n_x, n_x) state matrix.
        B: (n_x, n_u) input matrix.
        dt: time step [s] the matrices were discretised with.
        x_lb, x_ub, u_lb, u_ub: bounds (scalars broadcast).
    """

    def __init__(self, A, B, dt: float, x_lb=-np.inf, x_ub=np.inf, u_lb=-1.0, u_ub=1.0):
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
            raise ValueError(f"A must be a 2-D square (n, n) matrix, got shape {A.shape}")
        if B.ndim == 1:
            B = B.reshape(-1, 1)
        if B.ndim != 2 or B.shape[0] != A.shape[0] or B.shape[1] == 0:
            raise ValueError(f"A must be (n, n) and B (n, m); got A {A.shape} and B {B.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ValueError("A and B must be finite")
        self.A = A
        self.B = B
        super().__init__(A.shape[0], B.shape[1], dt, x_lb, x_ub, u_lb, u_ub)

    def step_expr(self, x, u):
        return ca.mtimes(ca.DM(self.A), x) + ca.mtimes(ca.DM(self.B), u)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.A @ np.asarray(x, dtype=float) + self.B @ np.asarray(u, dtype=float)


class DoubleIntegrator2D(LinearSystem):
    """Planar double integrator of Eq. (20), state [p_x, p_y, v_x, v_y] [m, m, m/s, m/s].

    A = [[1,0,dt,0],[0,1,0,dt],[0,0,1,0],[0,0,0,1]], B = [[dt^2/2,0],[0,dt^2/2],[dt,0],[0,dt]],
    input [a_x, a_y] [m/s^2].  Defaults are those of Sec. 5.1 (the code of ref. [30]):
    dt = 0.2 s, |x_i| <= 5, |u_i| <= 1.
    """

    state_names = ("p_x", "p_y", "v_x", "v_y")
    input_names = ("a_x", "a_y")

    def __init__(self, dt: float = 0.2, x_bound: float = 5.0, u_bound: float = 1.0):
        dt = as_real("dt", dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        x_bound, u_bound = as_real("x_bound", x_bound), as_real("u_bound", u_bound)
        if not (x_bound > 0 and u_bound > 0):
            raise ValueError(
                f"bounds must be positive, got x_bound={x_bound!r}, u_bound={u_bound!r}"
            )
        A = np.eye(4)
        A[0, 2] = A[1, 3] = dt
        B = np.array([[dt**2 / 2, 0.0], [0.0, dt**2 / 2], [dt, 0.0], [0.0, dt]])
        super().__init__(A, B, dt, -x_bound, x_bound, -u_bound, u_bound)


class TripleIntegrator(LinearSystem):
    """Triple integrator of Sec. 5.2 (1) / ref. [4]: state [x, v, a] [m, m/s, m/s^2], input jerk.

    A = [[1, dt, 0], [0, 1, dt], [0, 0, 1]], B = [0, 0, dt]^T, dt = 0.1 s, |u| <= 1 m/s^3, no
    state bounds (the numbers of ref. [4]'s code).
    """

    state_names = ("x", "v", "a")
    input_names = ("jerk",)

    def __init__(self, dt: float = 0.1, u_bound: float = 1.0):
        dt = as_real("dt", dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        u_bound = as_real("u_bound", u_bound)
        if not (np.isfinite(u_bound) and u_bound > 0):
            raise ValueError(f"u_bound must be positive and finite, got {u_bound!r}")
        A = np.array([[1.0, dt, 0.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        B = np.array([[0.0], [0.0], [dt]])
        super().__init__(A, B, dt, -np.inf, np.inf, -u_bound, u_bound)


class AdaptiveCruise(System):
    """Adaptive cruise control of Eq. (24) (ref. [5]), forward Euler with step dt.

    State [x1 position [m], x2 = v speed [m/s], x3 = z gap to the lead vehicle [m]], input u
    wheel force [N]::

        x1+ = x1 + dt v
        v+  = v  + dt (u - F_r(v)) / m,      F_r(v) = f0 + f1 v + f2 v^2  [N]
        z+  = z  + dt (v_l - v)

    Input bounds -c_d m g <= u <= c_a m g.  Defaults are ref. [5]'s: m = 1650 kg, g = 9.81
    m/s^2, f0 = 0.1 N, f1 = 5 N s/m, f2 = 0.25 N s^2/m^2, v_l = 16 m/s, c_a = c_d = 0.25,
    dt = 0.01 s.
    """

    state_names = ("x1", "v", "z")
    input_names = ("u",)

    def __init__(
        self,
        dt: float = 0.01,
        m: float = 1650.0,
        g: float = 9.81,
        f0: float = 0.1,
        f1: float = 5.0,
        f2: float = 0.25,
        v_lead: float = 16.0,
        c_a: float = 0.25,
        c_d: float = 0.25,
    ):
        for name, val in dict(m=m, g=g, c_a=c_a, c_d=c_d).items():
            val = as_real(name, val)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive and finite, got {val!r}")
        for name, val in dict(f0=f0, f1=f1, f2=f2, v_lead=v_lead).items():
            if not np.isfinite(val):
                raise ValueError(f"{name} must be finite, got {val!r}")
        self.m, self.g, self.f0, self.f1, self.f2 = (
            float(m),
            float(g),
            float(f0),
            float(f1),
            float(f2),
        )
        self.v_lead, self.c_a, self.c_d = float(v_lead), float(c_a), float(c_d)
        super().__init__(3, 1, dt, -np.inf, np.inf, -c_d * m * g, c_a * m * g)

    def rolling_resistance(self, v):
        """F_r(v) = f0 + f1 v + f2 v^2 [N] (numpy or CasADi)."""
        return self.f0 + self.f1 * v + self.f2 * v**2

    def _step(self, x, u, vertcat):
        v = x[1]
        return vertcat(
            x[0] + self.dt * v,
            v + self.dt * (u[0] - self.rolling_resistance(v)) / self.m,
            x[2] + self.dt * (self.v_lead - v),
        )

    def step_expr(self, x, u):
        return self._step(x, u, ca.vertcat)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.atleast_1d(np.asarray(u, dtype=float))
        return self._step(x, u, lambda *a: np.array(a, dtype=float))


class Unicycle(System):
    """Unicycle of Eq. (25), forward Euler: state (x [m], y [m], theta [rad]), input (v, omega).

    Dynamics::

        x+ = x + dt cos(theta) v,   y+ = y + dt sin(theta) v,   theta+ = theta + dt omega

    Args:
        dt: time step [s].
        v_bounds: (min, max) linear speed [m/s].
        omega_bounds: (min, max) turn rate [rad/s].
        xy_bound: |x|, |y| bound of the arena [m] (inf for none); theta is unbounded.
    """

    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")

    def __init__(
        self,
        dt: float = 0.1,
        v_bounds=(0.0, 0.2),
        omega_bounds=(-1.0, 1.0),
        xy_bound: float = np.inf,
    ):
        v_bounds = _as_pair("v_bounds", v_bounds)
        omega_bounds = _as_pair("omega_bounds", omega_bounds)
        lb = np.array([-xy_bound, -xy_bound, -np.inf])
        super().__init__(
            3, 2, dt, lb, -lb, (v_bounds[0], omega_bounds[0]), (v_bounds[1], omega_bounds[1])
        )

    def _step(self, x, u, cos, sin, vertcat):
        return vertcat(
            x[0] + self.dt * cos(x[2]) * u[0],
            x[1] + self.dt * sin(x[2]) * u[0],
            x[2] + self.dt * u[1],
        )

    def step_expr(self, x, u):
        return self._step(x, u, ca.cos, ca.sin, ca.vertcat)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return self._step(x, u, np.cos, np.sin, lambda *a: np.array(a, dtype=float))
