"""``NLPBuffer``: a solver ``Function`` called through preallocated numpy arrays.

``Function.buffer()`` binds the inputs and outputs once, which removes the argument conversion
of an ordinary Python call (tens of microseconds, as much as a fast solve).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .base import IPOPT_OK

__all__ = ["BufferedFunction", "NLPBuffer", "bound_buffer"]


def bound_buffer(fn: ca.Function, inputs, outputs):
    """``fn.buffer()`` with ``inputs`` and ``outputs`` (contiguous float64 numpy arrays, in
    ``fn``'s order) bound to it: (buffer, eval), ``eval()`` reading the one and writing the
    other.  The caller keeps the arrays alive as long as it calls ``eval``."""
    buf, ev = fn.buffer()
    for i, arr in enumerate(inputs):
        buf.set_arg(i, memoryview(arr))
    for i, arr in enumerate(outputs):
        buf.set_res(i, memoryview(arr))
    return buf, ev


class BufferedFunction:
    """A CasADi ``Function`` called through a bound buffer: ``f(a, b, ...)`` writes the inputs
    (one array each, in ``fn``'s order) and returns a copy of the first output."""

    def __init__(self, fn: ca.Function) -> None:
        self._ins = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._out = np.zeros(fn.nnz_out(0))
        self._buf, self._eval = bound_buffer(fn, self._ins, [self._out])
        self._fn = fn  # the buffer does not keep its function alive

    def __call__(self, *args) -> np.ndarray:
        for arr, value in zip(self._ins, args, strict=True):
            arr[:] = value
        self._eval()
        return self._out.copy()


class NLPBuffer:
    """A CasADi ``nlpsol``-shaped Function called through ``Function.buffer()``.

    Inputs and outputs live in preallocated numpy arrays (``x0``, ``p``, ``lam_x0``,
    ``lam_g0`` are written before :meth:`run`; ``x``, ``f``, ``lam_x``, ``lam_g`` are read
    after), which removes the argument conversion of an ordinary Python call.

    Args:
        fn: the solver (interpreted ``nlpsol`` or its ``external`` twin).
        lbx, ubx, lbg, ubg: the constant bounds of the problem.
        has_stats: whether ``fn`` keeps solver statistics (``external`` functions do not).
        label: the status of a solve without statistics (``label`` or ``label + "_failed"``).
        converged: the statuses of a solve with statistics that count as success (besides
            CasADi's own ``success`` flag).
        objective_scale: the factor ``fn``'s objective carries (``fn`` solves
            min s J(w)); the multipliers written to ``lam_x0``/``lam_g0`` and read from
            ``lam_x``/``lam_g``, and ``f``, stay in the units of the unscaled problem.
    """

    def __init__(
        self,
        fn: ca.Function,
        lbx,
        ubx,
        lbg,
        ubg,
        *,
        has_stats: bool = True,
        objective_scale: float = 1.0,
        label: str = "generated",
        converged: frozenset[str] = IPOPT_OK,
    ) -> None:
        self.fn = fn
        self.converged = converged
        self.has_stats = has_stats
        self._labels = (label, f"{label}_failed")
        self.objective_scale = float(objective_scale)
        n_w, n_g = len(lbx), len(lbg)
        n_p = fn.nnz_in(1)
        self.x0 = np.zeros(n_w)
        self.p = np.zeros(n_p)
        # lam_x0, lam_g0 (and their scaled copies) are views of one array, and so are the
        # outputs the scale divides (f, lam_x, lam_g, lam_p): one numpy call scales each
        self._lam0 = np.zeros(n_w + n_g)
        self.lam_x0, self.lam_g0 = self._lam0[:n_w], self._lam0[n_w:]
        self._bounds = [np.array(b, dtype=float) for b in (lbx, ubx, lbg, ubg)]
        if self.objective_scale == 1.0:
            self._lam0_scaled = None  # the solver reads lam_x0 / lam_g0 directly
            lam_in = [self.lam_x0, self.lam_g0]
        else:
            self._lam0_scaled = np.zeros(n_w + n_g)
            lam_in = [self._lam0_scaled[:n_w], self._lam0_scaled[n_w:]]
        ins = [self.x0, self.p, *self._bounds, *lam_in]
        self.x = np.zeros(n_w)
        self.g = np.zeros(n_g)
        self._scaled_out = np.zeros(1 + n_w + n_g + n_p)
        cuts = np.cumsum([1, n_w, n_g])
        self.f, self.lam_x, self.lam_g, self.lam_p = np.split(self._scaled_out, cuts)
        outs = [self.x, self.f, self.g, self.lam_x, self.lam_g, self.lam_p]
        self._buf, self._eval = bound_buffer(fn, ins, outs)
        self._keep = (ins, outs)

    def run(self) -> tuple[bool, str, int]:
        """Solve with the current inputs.

        Returns:
            (solver_ok, status, iterations); without statistics (generated code) the status
            is ``label`` (``"generated"``) or ``label + "_failed"`` by the return code, and
            iterations -1; the caller's own checks decide.
        """
        if self._lam0_scaled is None:
            self._eval()
        else:  # elementwise the same operations as one call per array
            np.multiply(self._lam0, self.objective_scale, out=self._lam0_scaled)
            self._eval()
            self._scaled_out /= self.objective_scale
        if not self.has_stats:
            ok = self._buf.ret() == 0
            return ok, self._labels[0] if ok else self._labels[1], -1
        st = self._buf.stats()
        status = str(st.get("return_status", "unknown"))
        ok = bool(st.get("success", False)) or status in self.converged
        return ok, status, int(st.get("iter_count", -1))
