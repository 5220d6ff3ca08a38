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

__all__ = ["DoubleIntegrator2D", "LinearSystem", "System"]


def _as_bounds(name: str, value, size: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (size,)).copy()
    if np.isnan(arr).any():
        raise ValueError(f"{name} contains NaN: got {arr}, expected numbers or +-inf")
    return arr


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
        return np.clip(np.asarray(u, dtype=float), self.u_lb, self.u_ub)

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
        A = np.atleast_2d(np.asarray(A, dtype=float))
        B = np.asarray(B, dtype=float)
        if B.ndim == 1:
            B = B.reshape(-1, 1)
        if A.shape[0] != A.shape[1] or B.shape[0] != A.shape[0]:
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
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        if not (x_bound > 0 and u_bound > 0):
            raise ValueError(
                f"bounds must be positive, got x_bound={x_bound!r}, u_bound={u_bound!r}"
            )
        A = np.eye(4)
        A[0, 2] = A[1, 3] = dt
        B = np.array([[dt**2 / 2, 0.0], [0.0, dt**2 / 2], [dt, 0.0], [0.0, dt]])
        super().__init__(A, B, dt, -x_bound, x_bound, -u_bound, u_bound)
