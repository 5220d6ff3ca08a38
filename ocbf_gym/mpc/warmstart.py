"""Warm starts of the receding-horizon loop: the cold guess, and a plan shifted by whole stages.

Shifting the last plan by one stage (the tail repeats, the last state is extrapolated with the
last input, clipped into the state bounds) is the standard warm start of MPC and, for the
multipliers, gives an SQP the previous active set.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from ..backends.buffer import BufferedFunction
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
        self._step_call: BufferedFunction | None = None  # step_function, at first use
        self._opened_call: BufferedFunction | None = None  # opened_function, at first use

    def initial(self, x0: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
        """Cold-start guess: hold x_0, zero input (clipped into bounds), the form's default
        (and, given the parameter vector ``p``, the terminal ingredient's guess at x_0)."""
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
        if tr.nt:
            self._terminal_guess(w, w[tr.idx_x[-1]], p)
        return w

    def _terminal_guess(self, w: np.ndarray, x_N: np.ndarray, p: np.ndarray | None) -> None:
        if self.tr.nt:
            w[self.tr.idx_t] = self.terminal_guess(x_N, p)

    def terminal_guess(self, x_N: np.ndarray, p: np.ndarray | None) -> np.ndarray:
        """The terminal ingredient's variables guessed at the last state ``x_N``, with the
        barrier parameters of step N in ``p`` (None: zeros)."""
        tr = self.tr
        params = (
            tr.barrier_params_at(p, tr.horizon) if p is not None else np.zeros((tr.nb, tr.npar))
        )
        return tr.terminal.variable_guess(x_N, params, tr.form, tr.horizon)

    def rollout(self, x0: np.ndarray, policy, p: np.ndarray | None = None) -> np.ndarray:
        """Guess following ``policy`` (``x -> u``) from x0 over the horizon, with the form's
        relaxing value (gamma = 1, omega = 0, S = 0) where it has one: feasible whenever the
        policy is a certificate's backup and x0 lies in its terminal set."""
        tr = self.tr
        w = self.initial(x0, p)
        system = tr.spec.system
        x = np.asarray(x0, dtype=float)
        for k in range(tr.horizon):
            u = system.clip_input(policy(x))
            x = system.step(x, u)
            w[tr.idx_u[k]] = u
            w[tr.idx_x[k]] = np.clip(x, *self._x_bounds)
        if tr.nv and self.relaxed is not None:
            w[tr.idx_v] = self.relaxed
        self._terminal_guess(w, w[tr.idx_x[-1]], p)
        return w

    def guess(self, p: np.ndarray, warm_start, extend=None):
        """(w0, multipliers or None) of a solve with parameters ``p`` from ``warm_start``: a
        previous solution (shifted by one stage, ``extend`` filling the opened stage, with its
        shifted multipliers), a raw decision vector, or None (the cold guess).

        Raises:
            ValueError: for a raw guess of the wrong shape or with NaN/inf.
        """
        tr = self.tr
        if isinstance(warm_start, MPCSolution):
            w0 = self.shifted(warm_start, 1, extend, p if extend is not None else None)
            return w0, self.shifted_duals(warm_start)
        if warm_start is None:
            return self.initial(p[: tr.nx], p), None
        w0 = np.asarray(warm_start, dtype=float)
        if w0.shape != (tr.n_w,) or not np.all(np.isfinite(w0)):
            raise ValueError(
                f"warm_start must be a finite array of shape ({tr.n_w},), got shape "
                f"{w0.shape}" + ("" if w0.shape != (tr.n_w,) else " with NaN/inf")
            )
        return w0, None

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
        src[tr.idx_t] = tr.idx_t  # the terminal variables stay where they are
        ext = []
        for k in range(N):
            j = k + steps
            src[tr.idx_x[k]] = tr.idx_x[min(j, N - 1)]
            if j > N - 1:
                ext.append(k)
        cached = (src, np.asarray(ext, dtype=np.intp))
        self._shift_cache[steps] = cached
        return cached

    def shifted(
        self, solution: MPCSolution, steps: int = 1, extend=None, p: np.ndarray | None = None
    ) -> np.ndarray:
        """``solution``'s w shifted by ``steps`` stages.

        The stages beyond the plan repeat its last input, or, with ``extend`` (a policy
        ``x -> u``, e.g. a certificate's backup), follow that policy from the plan's last
        state, with the form's relaxing value: then the shifted plan of a certified solution
        is feasible for the next problem (the recursive-feasibility candidate).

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
        if len(ext) == 1 and extend is not None and p is not None:
            k, (nu, nx) = ext[0], (tr.nu, tr.nx)
            opened = self.extension(w, extend, p)  # compiled where the ingredient allows
            out[tr.idx_u[k]] = opened[:nu]
            out[tr.idx_x[k]] = opened[nu : nu + nx]
            if tr.nv and self.relaxed is not None:
                out[tr.idx_v[ext]] = self.relaxed
            if tr.nt:
                out[tr.idx_t] = opened[nu + nx :]
        elif len(ext):
            tail, u_last = w[tr.idx_x[-1]], w[tr.idx_u[-1]]
            for k in ext:
                u = u_last if extend is None else self.extend_input(extend, tail)
                tail = self.step(tail, u)
                out[tr.idx_x[k]] = tail
                out[tr.idx_u[k]] = u
            if extend is not None:
                if tr.nv and self.relaxed is not None:
                    out[tr.idx_v[ext]] = self.relaxed
                self._terminal_guess(out, out[tr.idx_x[-1]], p)
        return out

    def extension(self, w: np.ndarray, extend, p: np.ndarray) -> np.ndarray:
        """The stage a shift of ``w`` by one stage with ``extend`` opens, as one vector
        [u (n_u), x (n_x), terminal variables (n_t)]: what :meth:`shifted` writes there and
        the step kernel of a certified filter (:mod:`~ocbf_gym.mpc.kernel`) is given (or,
        for the ingredient's own backup in CasADi, :attr:`opened_function`, computes)."""
        tr = self.tr
        if self.opens_compiled(extend):
            return self._opened(w[tr.idx_x[-1]], p)
        u = self.extend_input(extend, w[tr.idx_x[-1]])
        x = self.step(w[tr.idx_x[-1]], u)
        parts = [u, x]
        if tr.nt:
            parts.append(self.terminal_guess(x, p))
        return np.concatenate(parts)

    def extend_input(self, extend, x: np.ndarray) -> np.ndarray:
        """The input ``extend`` (a policy ``x -> u``) applies at ``x``, clipped into the
        input bounds."""
        return self.tr.spec.system.clip_input(extend(x))

    @functools.cached_property
    def relaxed(self) -> float | None:
        """The form's relaxing value (gamma = 1, omega = 0, S = 0), which a shift with
        ``extend`` gives the opened stage's variable; None for a form without one."""
        from ..certificates import relaxing_value

        return relaxing_value(self.tr.form)

    def opens_compiled(self, extend) -> bool:
        """Whether a one-stage shift with ``extend`` opens its stage with
        :attr:`opened_function`: ``extend`` is the terminal ingredient's own backup and the
        ingredient gives it (and its variables' guess) in CasADi."""
        term = self.tr.terminal
        return (
            extend is not None
            and term is not None
            and extend == term.backup
            and self.opened_function is not None
        )

    @functools.cached_property
    def opened_function(self) -> ca.Function | None:
        """``opened_stage(x_N, p) -> [u, x, t]``: the stage a shift by one stage with the
        terminal ingredient's backup opens after the plan's last state x_N (n_x,), for the
        parameters p (n_p,): the backup's input clipped into the input bounds, the next state
        (:attr:`step_function`) and the ingredient's variables guessed there with step N's
        barrier parameters; None where the ingredient has no CasADi backup
        (:meth:`~ocbf_gym.certificates.TerminalIngredient.backup_expr`).  Compiled code, as
        :attr:`step_function`: the certified step kernel evaluates this very function inside
        its graph, and :meth:`shifted` outside it, so the two agree bit for bit."""
        tr = self.tr
        term = tr.terminal
        if term is None:
            return None
        x, p = ca.SX.sym("x", tr.nx), ca.SX.sym("p", tr.n_p)
        raw = term.backup_expr(x)
        if raw is None:
            return None
        system = tr.spec.system
        u = ca.fmin(ca.fmax(raw, ca.DM(system.u_lb)), ca.DM(system.u_ub))  # as clip_input
        nxt = self.step_function(x, u)
        parts = [u, nxt]
        if tr.nt:
            base = tr.nx + tr.n_ref + tr.horizon * tr.npar  # step N of each instance's block
            block = (tr.horizon + 1) * tr.npar
            params = [[p[base + b * block + j] for j in range(tr.npar)] for b in range(tr.nb)]
            t = term.variable_guess_expr(nxt, params, tr.form, tr.horizon)
            if t is None:
                return None
            parts.append(t)
        return ca.Function("opened_stage", [x, p], [ca.vertcat(*parts)], ["x_N", "p"], ["w"])

    def _opened(self, x_N: np.ndarray, p: np.ndarray) -> np.ndarray:
        """:attr:`opened_function` at (x_N, p): (n_x,), (n_p,) -> (n_u + n_x + n_t,)."""
        if self._opened_call is None:
            self._opened_call = BufferedFunction(self.opened_function)
        return self._opened_call(x_N, p)

    @functools.cached_property
    def step_function(self) -> ca.Function:
        """``shift_step(x, u) -> x_next``: how a shift extrapolates a plan beyond its last
        state, the dynamics' CasADi expression (``System.step_expr``, what the MPC predicts
        with) clipped into the state bounds.  Compiled code, not numpy: the step kernel
        (:mod:`~ocbf_gym.mpc.kernel`) evaluates this very function inside its graph, so its
        shift and :meth:`shifted`'s agree bit for bit."""
        tr = self.tr
        x, u = ca.SX.sym("x", tr.nx), ca.SX.sym("u", tr.nu)
        lo, hi = (ca.DM(b) for b in self._x_bounds)
        nxt = ca.fmin(ca.fmax(tr.spec.system.step_expr(x, u), lo), hi)
        return ca.Function("shift_step", [x, u], [nxt], ["x", "u"], ["x_next"])

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:attr:`step_function` at (x, u): (n_x,), (n_u,) -> (n_x,)."""
        if self._step_call is None:
            self._step_call = BufferedFunction(self.step_function)
        return self._step_call(x, u)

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
