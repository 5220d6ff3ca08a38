"""``MPCSolution``: the result of one MPC solve, a frozen record with shapes and units."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MPCSolution", "assemble", "stage_blocks"]


@dataclass(frozen=True)
class MPCSolution:
    """Result of one MPC solve.

    Attributes:
        u0: first input (n_u,), the one to apply when ``success``.
        x: predicted states x_0..x_N, (N+1, n_x).
        u: predicted inputs u_0..u_{N-1}, (N, n_u).
        variable: name of the form's variable ("gamma", "omega", "S") or None.
        v: the form's variable, (n_barriers, N); an empty (0, N) array for forms without one.
        h: barrier values h(x_k) along the prediction, (n_barriers, N+1).
        success: the solver converged *and* the point satisfies every constraint.
        status: the solver's status string (e.g. IPOPT's ``"Solve_Succeeded"``).
        iterations: solver iterations (-1 when unknown: generated code keeps no statistics).
        solve_time: wall time of the solver call [s].
        cost: objective value at the returned point.
        max_violation: largest constraint or bound violation at the returned point, each
            bound's relative to max(1, |bound|) (:mod:`ocbf_gym.mpc.check`).
        backend: the backend that produced the point (``"free-optimum"`` where no solver
            ran: the point is the cost's minimiser over the variable bounds, feasible,
            :mod:`~ocbf_gym.mpc.free_optimum`).
        fallback: set by a controller when it did not apply ``u0`` (which fallback it used).
        applied: the input a controller actually applied (equal to ``u0`` without a fallback).
        extra: variables of the MPC's extra stage terms by term name, each (N, n_var).
        fallback_backend: the backend that answered instead of the requested fast one (a
            rescue, ``"sqp-daqp"`` or ``"sqp-proxqp"``, or the reference ``"ipopt"``; or
            ``"vertex-bound"`` or ``"affine-lp"`` where no solver ran because a row over its
            box or the affine rows proved the step infeasible,
            :mod:`~ocbf_gym.mpc.vertex_bound`, :mod:`~ocbf_gym.mpc.infeasibility`) when its
            answer was rejected (solver failure or failed check) or skipped (backoff); None
            otherwise.
        primary_status: status of the rejected fast solve when ``fallback_backend`` is set.
        kkt_error: relative first-order optimality error of the fast backend's point
            (stationarity of the Lagrangian and complementarity), NaN when not computed.
        lam_x: the solver's multipliers of the bounds, (n_w,) (CasADi's sign convention).
        lam_g: the solver's multipliers of the constraints, (n_g,) (CasADi's sign
            convention), shifted with ``w`` to warm-start the next solve's duals.
    """

    u0: np.ndarray
    x: np.ndarray
    u: np.ndarray
    variable: str | None
    v: np.ndarray
    h: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    cost: float
    max_violation: float
    backend: str
    fallback: str | None = None
    applied: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    w: np.ndarray = field(default=None, repr=False)  # raw decision vector, for warm starts
    fallback_backend: str | None = None
    primary_status: str | None = None
    kkt_error: float = float("nan")
    lam_x: np.ndarray | None = field(default=None, repr=False)  # bound multipliers (n_w,)
    lam_g: np.ndarray | None = field(default=None, repr=False)  # constraint multipliers

    @classmethod
    def _of(cls, **fields) -> MPCSolution:
        """The solution with ``fields`` (every field without a default given; the others at
        their defaults), built without the generated ``__init__``: a frozen dataclass's sets
        each of its 23 fields through ``object.__setattr__``, which costs a good part of a fast
        solve's Python, and the MPC builds one solution per solve.  ``__init__`` neither checks
        nor converts a field, so the object is the same.  For the MPC's own use: the names are
        not checked (``MPCSolution(...)`` is the public constructor)."""
        state = cls.defaults()
        state.update(fields)
        return cls._of_state(state)

    @classmethod
    def defaults(cls) -> dict:
        """The fields with defaults at their defaults (a new dict, fresh mutable defaults)."""
        state = dict(_DEFAULTS)
        for name, factory in _FACTORIES:
            state[name] = factory()
        return state

    @classmethod
    def _of_state(cls, state: dict) -> MPCSolution:
        """The solution whose fields are ``state`` (every field), without the generated
        ``__init__`` (see :meth:`_of`)."""
        sol = object.__new__(cls)
        sol.__dict__.update(state)
        return sol

    def annotated(self, fallback: str | None, applied: np.ndarray) -> MPCSolution:
        """This solution with ``fallback`` and ``applied`` set by the controller that used it.

        Controllers call it on the solution :meth:`MPC.solve` just returned (a fresh object
        nobody else holds), so it fills the two fields in place instead of copying the other
        twenty: a copy costs as much as a tenth of a fast solve.
        """
        state = self.__dict__  # as object.__setattr__ would set them, in one lookup
        state["fallback"] = fallback
        state["applied"] = applied
        return self

    @property
    def gamma(self) -> np.ndarray | None:
        """gamma_k of OCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "gamma" else None

    @property
    def S(self) -> np.ndarray | None:
        """S_k of GOCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "S" else None

    @property
    def omega(self) -> np.ndarray | None:
        """omega_k of ODCBF, (n_barriers, N), else None."""
        return self.v if self.variable == "omega" else None


_ALL = dataclasses.fields(MPCSolution)
_DEFAULTS = {f.name: f.default for f in _ALL if f.default is not dataclasses.MISSING}
_FACTORIES = tuple(
    (f.name, f.default_factory) for f in _ALL if f.default_factory is not dataclasses.MISSING
)


def stage_blocks(tr) -> tuple[int, slice, slice, slice] | None:
    """(width, u slice, v slice, x slice) when w is N equal stage blocks [u_k, v_k, e_k, x_k+1]
    (so ``w.reshape(N, width)[:, slice]`` reads them without a gather), else None."""
    N = tr.horizon
    width, rem = divmod(tr.n_w, N)
    if rem:
        return None
    cols = np.arange(N)[:, None] * width
    out = [width]
    for idx in (tr.idx_u, tr.idx_v, tr.idx_x):
        start = int(idx[0, 0]) if idx.size else 0
        sl = slice(start, start + idx.shape[1])
        if not np.array_equal(idx, cols + np.arange(sl.start, sl.stop)):
            return None
        out.append(sl)
    return tuple(out)  # type: ignore[return-value]


def assemble(
    tr,
    blocks,
    check,
    w: np.ndarray,
    p: np.ndarray,
    *,
    status: str,
    solver_ok: bool,
    iterations: int,
    elapsed: float,
    backend: str,
    kkt: float,
    lam,
    check_tol: float,
) -> MPCSolution:
    """The :class:`MPCSolution` of the point ``w`` of the problem ``tr`` (a
    :class:`~ocbf_gym.mpc.transcription.Transcription`), from the last evaluation of the check
    buffer ``check`` at it; ``blocks`` from :func:`stage_blocks`.  Success needs the solver's
    flag, finite values and a violation within ``check_tol``."""
    N = tr.horizon
    viol, J = float(check.viol[0]), float(check.f[0])
    finite = math.isfinite(viol) and math.isfinite(J)  # NaN in w makes both NaN
    if finite:
        h = check.h.reshape(tr.nb, N + 1).copy()
    else:
        J, viol = float("nan"), float("inf")
        h = np.full((tr.nb, N + 1), np.nan)
    success = bool(solver_ok) and finite and viol <= check_tol
    xs = np.empty((N + 1, tr.nx))
    xs[0] = p[: tr.nx]
    if blocks is not None:  # stage blocks of one width: strided views, no gathers
        W = w.reshape(N, blocks[0])
        xs[1:] = W[:, blocks[3]]
        us, v = W[:, blocks[1]].copy(), W[:, blocks[2]].T.copy()
    else:
        xs[1:] = w[tr.idx_x]
        us, v = w[tr.idx_u], w[tr.idx_v].T.copy()
    return MPCSolution._of(
        u0=us[0].copy(),
        x=xs,
        u=us,
        variable=tr.form.variable,
        v=v,
        h=h,
        extra=tr.split_extra(w) if tr.ne or tr.nt else {},
        success=success,
        status=status,
        iterations=iterations,
        solve_time=elapsed,
        cost=J,
        max_violation=viol,
        backend=backend,
        w=w,
        kkt_error=kkt,
        lam_x=lam[0],
        lam_g=lam[1],
    )
