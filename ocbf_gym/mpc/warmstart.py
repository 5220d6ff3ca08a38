"""Warm starts of the receding-horizon loop: the cold guess, and a plan shifted by whole stages.

Shifting the last plan by one stage (the tail repeats, the last state is extrapolated with the
last input, clipped into the state bounds) is the standard warm start of MPC and, for the
multipliers, gives an SQP the previous active set.
"""

from __future__ import annotations

import numpy as np

from ..checks import check_int
from .solution import MPCSolution
from .transcription import Transcription

__all__ = ["WarmStart"]


class WarmStart:
    """Guesses of the decision vector w (and its multipliers) for the problem ``tr``."""

    def __init__(self, tr: Transcription) -> None:
        self.tr = tr
        self._shift_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._x_bounds = (tr.lbw[tr.idx_x[0]], tr.ubw[tr.idx_x[0]])

    def initial(self, x0: np.ndarray) -> np.ndarray:
        """Cold-start guess: hold x_0, zero input (clipped into bounds), the form's default."""
        tr = self.tr
        w = np.zeros(tr.n_w)
        w[tr.idx_u] = tr.spec.system.clip_input(np.zeros(tr.nu))
        w[tr.idx_x] = np.clip(np.asarray(x0, dtype=float), *self._x_bounds)
        if tr.nv:
            w[tr.idx_v] = tr.form.variable_guess()
        start = 0
        for t in tr.stage_terms:
            w[tr.idx_e[:, start : start + t.n_var]] = t.var_guess()
            start += t.n_var
        return w

    def _shift_index(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Gather index of a shift by ``steps`` stages, and the x blocks to extrapolate."""
        cached = self._shift_cache.get(steps)
        if cached is not None:
            return cached
        tr, N = self.tr, self.tr.horizon
        src = np.empty(tr.n_w, dtype=np.intp)
        take = np.minimum(np.arange(N) + steps, N - 1)
        for idx in (tr.idx_u, tr.idx_v, tr.idx_e):
            src[idx] = idx[take]
        ext = []
        for k in range(N):
            j = k + steps
            src[tr.idx_x[k]] = tr.idx_x[min(j, N - 1)]
            if j > N - 1:
                ext.append(k)
        cached = (src, np.asarray(ext, dtype=np.intp))
        self._shift_cache[steps] = cached
        return cached

    def shifted(self, solution: MPCSolution, steps: int = 1) -> np.ndarray:
        """``solution``'s w shifted by ``steps`` stages (the tail repeats).

        Raises:
            ValueError: if ``solution`` does not come from an MPC of this shape.
        """
        tr = self.tr
        if solution.w is None or solution.w.shape != (tr.n_w,):
            raise ValueError("solution does not come from an MPC of this shape")
        if type(steps) is not int or steps != 1:  # the receding-horizon call skips the check
            steps = check_int("steps", steps, 0)
        w = solution.w
        src, ext = self._shift_index(steps)
        out = w[src]
        if len(ext):
            lo, hi = self._x_bounds
            tail, u_last = w[tr.idx_x[-1]], w[tr.idx_u[-1]]
            step = tr.spec.system.step
            for k in ext:
                tail = np.minimum(np.maximum(step(tail, u_last), lo), hi)
                out[tr.idx_x[k]] = tail
        return out

    def shifted_duals(self, solution: MPCSolution) -> tuple[np.ndarray, np.ndarray] | None:
        """The multipliers of ``solution`` shifted by one stage, or None if it has none.

        The constraint multipliers shift only when every stage has the same rows; otherwise
        they start from zero.
        """
        tr = self.tr
        lx, lg = solution.lam_x, solution.lam_g
        if lx is None or lg is None or lx.shape != (tr.n_w,) or lg.shape != (tr.n_g,):
            return None
        src_x, _ = self._shift_index(1)
        if tr.g_shift is None:
            return lx[src_x], np.zeros(tr.n_g)
        return lx[src_x], lg[tr.g_shift]
