"""``StepKernel``: the steady-state solve of a closed loop in one call of compiled code.

Each step of a closed loop (a policy's ``predict``, a filter's ``step``) reads the parameter
vector p off the observation, shifts the last plan and its multipliers by one stage, runs the
fast solver and checks its answer.  Done with numpy, that is a few dozen small array operations,
which cost more than a compiled solve of a small problem (a one-step filter's SQP runs in a
few microseconds).  The kernel does all of it in one call of a CasADi function: ::

    p    = [obs, reference, 0][p_index]                  (the decoder's layout, a gather)
    w0   = [w_prev, step(x_N, u_last)][w_index]          (the shift by one stage)
    lam0 = lam_prev[shift]                               (the shifted multipliers, or zeros)
    x, lam = solver(w0, p, lam0)                         (the MPC's generated fast solver)
    J, viol, kkt, h = check(x, p, lam)                   (the MPC's check)

where the MPC has a free optimum (:mod:`~ocbf_gym.mpc.free_optimum`), the graph evaluates it
at p first and runs the solver and its check only where it fails (``Function.conditional``:
one branch runs), from the free point instead of the shift where ``Backend.free_start``
says so, as :meth:`~ocbf_gym.mpc.MPC.prepare` does.

The extrapolated last state is :attr:`~ocbf_gym.mpc.warmstart.WarmStart.step_function`, the
function :meth:`~ocbf_gym.mpc.warmstart.WarmStart.shifted` evaluates.  A certified filter's
shift appends its backup instead (``extend``): that opened stage (its input, state and the
terminal ingredient's variables) is computed inside the graph by
:attr:`~ocbf_gym.mpc.warmstart.WarmStart.opened_function`, the function ``shifted``
evaluates, where the ingredient gives its backup in CasADi; otherwise in numpy by
:meth:`~ocbf_gym.mpc.warmstart.WarmStart.extension`, with the functions ``shifted`` uses, and
given to the kernel (*extended*); either way the kernel sets the stage's form variable to its
relaxing value as ``shifted`` does.  The multipliers are
scaled and unscaled with the same floating-point operations as
:class:`~ocbf_gym.backends.NLPBuffer`.  So p, w0, the multipliers and the answer are those of
:meth:`~ocbf_gym.mpc.MPC.prepare` then the fast solve, bit for bit: the kernel changes the
cost of a step, not its result (tested).

Only the common case runs here: a :class:`~ocbf_gym.spec.SliceDecoder`, a generated fast
solver, a warm start from the previous solution.  Everything else, and every answer the check
rejects, goes through :meth:`~ocbf_gym.mpc.MPC.prepare` and the fallback chain of
:meth:`~ocbf_gym.mpc.MPC.finish` (which takes the kernel's answer as its first attempt).
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import casadi as ca
import numpy as np

from ..backends.buffer import bound_buffer
from ..spec import SliceDecoder
from .batch import FastAttempt, SolveRequest
from .free_optimum import FREE_OPTIMUM, STATUS
from .solution import MPCSolution
from .solvers import FastSolver
from .transcription import Transcription
from .warmstart import WarmStart

__all__ = ["StepKernel", "param_index"]


def param_index(tr: Transcription, decoder: SliceDecoder, decoded_reference: bool) -> np.ndarray:
    """Where each entry of p comes from in ``[obs, reference, 0]``.

    Args:
        tr: the problem (p = [x_0, reference, barrier parameters (n_barriers, N+1, n_params)]).
        decoder: the observation's layout [state, reference entries, barrier parameters].
        decoded_reference: True: the reference is the decoder's ``x_ref`` (zeros but at its
            ``reference_indices``); False: the caller's reference vector (n_ref,).
    """
    n_obs = decoder.size
    zero = n_obs + (0 if decoded_reference else tr.n_ref)
    idx = list(range(tr.nx))
    if decoded_reference:
        ref = [zero] * tr.nx
        for j, i in enumerate(decoder.reference_indices):
            ref[i] = tr.nx + j
        idx += ref
    else:
        idx += [n_obs + j for j in range(tr.n_ref)]
    start = decoder.n_x + len(decoder.reference_indices)
    for b in range(tr.nb):
        for _ in range(tr.horizon + 1):
            idx += [start + b * tr.npar + j for j in range(tr.npar)]
    return np.asarray(idx, dtype=np.intp)


class StepKernel:
    """The fused prepare, fast solve and check of one MPC (see the module docstring).

    Built by :meth:`build`, which says None where it does not apply.  Call :meth:`run`, then
    read the answer (``x``, ``lam_x``, ``lam_g``, the check's ``J``, ``viol``, ``kkt``, ``h``;
    an accepted one as :meth:`solution`) and its inputs (``p``, ``w0``, ``lam_x0``,
    ``lam_g0``) off the attributes, valid until the next call.

    Attributes:
        n_obs: the observation's length.
        n_runs: calls of :meth:`run` so far.
        decoded_reference: whether p's reference is the decoder's ``x_ref`` (else the
            caller's).
        extended: whether the shift opens its stage with a certified filter's backup
            (:meth:`~ocbf_gym.mpc.warmstart.WarmStart.extension`): computed in the kernel
            where ``opens_inside``, else given as ``opened``; not extended, the stage is
            the last state under the last input, computed in the kernel.
        opens_inside: whether the kernel computes that stage itself
            (:attr:`~ocbf_gym.mpc.warmstart.WarmStart.opened_function`).
    """

    _OUT = ("p", "w0", "lam_x0", "lam_g0", "x", "f", "g", "lam_x", "lam_g", "lam_p", "J",
            "viol", "kkt", "h", "p_norm", "free", "record")  # fmt: skip

    def __init__(
        self,
        tr: Transcription,
        fast: FastSolver,
        decoder: SliceDecoder,
        warm: WarmStart,
        decoded_reference: bool,
        extended: bool = False,
        free: ca.Function | None = None,
        free_start: bool = False,
    ) -> None:
        self.decoded_reference = decoded_reference
        self.extended = extended
        self._tr = tr
        self.p_index = param_index(tr, decoder, decoded_reference)
        self.n_obs = n_obs = decoder.size
        self._shapes = ((n_obs,), (tr.n_w,), (tr.n_ref,))
        n_ext = 0 if decoded_reference else tr.n_ref
        obs, ext = ca.MX.sym("obs", n_obs), ca.MX.sym("reference", n_ext)
        w_prev = ca.MX.sym("w_prev", tr.n_w)
        lx_prev, lg_prev = ca.MX.sym("lam_x_prev", tr.n_w), ca.MX.sym("lam_g_prev", tr.n_g)
        inputs = [obs, ext, w_prev, lx_prev, lg_prev]
        p = ca.vertcat(obs, ext, ca.MX(1, 1))[self.p_index.tolist()]
        shift, _ = warm._shift_index(1)
        w_index = shift.copy()
        n_w, nu, nx, nt = tr.n_w, tr.nu, tr.nx, tr.nt
        self.opens_inside = extended and warm.opened_function is not None
        if extended:  # the opened stage as WarmStart.extension computes it
            if self.opens_inside:
                opened = warm.opened_function(w_prev[tr.idx_x[-1].tolist()], p)
            else:
                opened = ca.MX.sym("opened", nu + nx + nt)
                inputs.append(opened)
            sources = [w_prev, opened]
            w_index[tr.idx_u[-1]] = n_w + np.arange(nu)
            w_index[tr.idx_x[-1]] = n_w + nu + np.arange(nx)
            w_index[tr.idx_t] = n_w + nu + nx + np.arange(nt)
            if tr.nv and warm.relaxed is not None:
                sources.append(ca.MX(ca.DM(warm.relaxed)))
                w_index[tr.idx_v[-1]] = n_w + nu + nx + nt
        else:  # the last state extrapolated under the last input, as WarmStart.shifted does
            tail = warm.step_function(w_prev[tr.idx_x[-1].tolist()], w_prev[tr.idx_u[-1].tolist()])
            sources = [w_prev, tail]
            w_index[tr.idx_x[-1]] = n_w + np.arange(nx)
        w0 = ca.vertcat(*sources)[w_index.tolist()]
        lam_x0 = lx_prev[shift.tolist()]
        lam_g0 = lg_prev[tr.g_shift.tolist()] if tr.g_shift is not None else ca.MX(tr.n_g, 1)
        answer = self._solve_function(tr, fast)  # (x, f, g, lam_x, lam_g, lam_p, J, viol, kkt, h)
        if free is None:
            res = answer(w0, p, lam_x0, lam_g0)
            is_free = ca.MX(0.0)
        else:  # the free optimum where it holds, else the solver (only one of them runs)
            fw, fg, flx, fJ, fviol, fkkt, fh, fsize = free(p)
            finite = fsize - fsize == 0
            is_free = ca.logic_and(fviol == 0, finite)  # 0 and finite
            if free_start:  # the solver starts from the free point, as MPC.prepare does
                w0 = ca.if_else(finite, fw, w0)
            args = [fw, fg, flx, fJ, fviol, fkkt, fh]
            ins = [
                ca.MX.sym(f"a{i}", a.sparsity())
                for i, a in enumerate([w0, p, lam_x0, lam_g0, *args])
            ]
            zeros = [ca.MX.zeros(tr.n_g), ca.MX.zeros(tr.n_p)]
            take = ca.Function(
                "free_answer", ins, [ins[4], ins[7], ins[5], ins[6], *zeros, *ins[7:]]
            )
            skip = ca.Function("solver_answer", ins, answer(*ins[:4]))
            branch = ca.Function.conditional("answer", [take], skip)
            res = branch(ca.logic_not(is_free), w0, p, lam_x0, lam_g0, *args)
        outs = [p, w0, lam_x0, lam_g0, *res]
        outs.append(ca.dot(p, p))  # finite exactly when p is (an overflow: the slow path)
        outs.append(is_free)
        outs.append(self._record(tr, p, res[0], res[3], res[4], res[9]))
        outs = [ca.densify(o) for o in outs]  # structural zeros (p's zero slot) stay entries
        fn = ca.Function("step_kernel", inputs, outs)
        self._ins = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        # w_prev, lam_x_prev and lam_g_prev are views of one array, laid out as the record's
        # tail [w, lam_x, lam_g]: the kernel's own last answer is copied in one operation
        n_w, n_g = tr.n_w, tr.n_g
        self._wl = np.zeros(2 * n_w + n_g)
        self._lam_prev = self._wl[n_w:]
        self._ins[2:5] = [self._wl[:n_w], self._wl[n_w : 2 * n_w], self._wl[2 * n_w :]]
        self.obs, self.reference, self.w_prev, self.lam_x_prev, self.lam_g_prev = self._ins[:5]
        self._last: tuple | None = None  # (w, lam_x, lam_g, record tail) of the last answer
        self.opened = self._ins[5] if extended and not self.opens_inside else None
        self._backup = tr.terminal.backup if self.opens_inside else None
        arrays = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        # J, viol, kkt, p_norm and free are views of one array: one ``tolist`` reads them
        self._jvk = np.zeros(5)
        for i, name in enumerate(("J", "viol", "kkt", "p_norm", "free")):
            arrays[self._OUT.index(name)] = self._jvk[i : i + 1]
        for name, arr in zip(self._OUT, arrays, strict=True):
            setattr(self, name, arr)
        self._outs = arrays
        self._buf, self._eval = bound_buffer(fn, self._ins, arrays)
        self._fn = fn
        #: the check's outputs under :class:`~ocbf_gym.mpc.check.CheckBuffer`'s names
        self.check = SimpleNamespace(f=self.J, viol=self.viol, kkt=self.kkt, h=self.h)
        self.status = fast.buffer._labels[0]  # what NLPBuffer.run reports for return code 0
        self.n_runs = 0
        #: an accepted answer's fields that do not change from answer to answer
        self._state = MPCSolution.defaults() | {
            "variable": tr.form.variable,
            "success": True,
            "status": self.status,
            "iterations": -1,
        }

    @staticmethod
    def _solve_function(tr: Transcription, fast: FastSolver) -> ca.Function:
        """``(w0, p, lam_x0, lam_g0) -> (x, f, g, lam_x, lam_g, lam_p, J, viol, kkt, h)``:
        the fast solver (its objective scaling undone, as NLPBuffer.run does) and the check
        at its answer."""
        w0, p = ca.MX.sym("w0", tr.n_w), ca.MX.sym("p", tr.n_p)
        lam_x0, lam_g0 = ca.MX.sym("lam_x0", tr.n_w), ca.MX.sym("lam_g0", tr.n_g)
        scale = fast.buffer.objective_scale
        lbw, ubw, lbg, ubg = (ca.DM(np.asarray(b, dtype=float)) for b in fast.bounds)
        out = fast.buffer.fn(
            x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg,
            lam_x0=lam_x0 if scale == 1.0 else lam_x0 * scale,
            lam_g0=lam_g0 if scale == 1.0 else lam_g0 * scale,
        )  # fmt: skip
        res = [out["x"], out["f"], out["g"], out["lam_x"], out["lam_g"], out["lam_p"]]
        if scale != 1.0:
            for i in (1, 3, 4, 5):  # f and the multipliers, as NLPBuffer.run unscales them
                res[i] = res[i] / scale
        chk = fast.check.fn(w=res[0], p=p, lam_x=res[3], lam_g=res[4])
        res += [chk["J"], chk["viol"], chk["kkt"], chk["h"]]
        return ca.Function("solve_and_check", [w0, p, lam_x0, lam_g0], res)

    def _record(self, tr: Transcription, p, x, lam_x, lam_g, h) -> ca.MX:
        """[u_0, x_0..x_N, u_0..u_{N-1}, v (n_barriers, N), h (n_barriers, N+1), w, lam_x,
        lam_g], matrices row-major: an accepted answer's :class:`MPCSolution` arrays are views
        of one copy of it (:meth:`solution`)."""
        N, nx, nu, nb = tr.horizon, tr.nx, tr.nu, tr.nb
        parts = [
            ("u0", (nu,), x[tr.idx_u[0].tolist()]),
            ("x", (N + 1, nx), ca.vertcat(p[:nx], x[tr.idx_x.ravel().tolist()])),
            ("u", (N, nu), x[tr.idx_u.ravel().tolist()]),
            ("v", (tr.idx_v.shape[1], N), x[tr.idx_v.T.ravel().tolist()]),
            ("h", (nb, N + 1), h),
            ("w", (tr.n_w,), x),
            ("lam_x", (tr.n_w,), lam_x),
            ("lam_g", (tr.n_g,), lam_g),
        ]
        self._layout, start = [], 0
        for name, shape, _ in parts:
            size = int(np.prod(shape))
            flat = None if len(shape) == 1 else shape  # a slice is already its array
            self._layout.append((name, start, start + size, flat))
            start += size
        self._tail = self._layout[-3][1]  # where [w, lam_x, lam_g] starts
        return ca.vertcat(*(ca.densify(e) for _, _, e in parts))

    def solution(self, elapsed: float, backend: str) -> MPCSolution:
        """The :class:`MPCSolution` of the accepted answer, as
        :func:`~ocbf_gym.mpc.solution.assemble` builds it (the same values; its arrays are
        views of one copy of the record).  Only for an answer whose cost and violation are
        finite and that the check accepted."""
        rec = self.record.copy()
        state = self._state.copy()  # the fields that are the same for every accepted answer
        for name, a, b, shape in self._layout:
            state[name] = rec[a:b] if shape is None else rec[a:b].reshape(shape)
        tr = self._tr
        state["extra"] = tr.split_extra(state["w"]) if tr.ne or tr.nt else {}
        state["solve_time"] = elapsed
        state["cost"], state["max_violation"], state["kkt_error"], _, free = self._jvk.tolist()
        state["backend"] = backend
        if free:
            state["backend"], state["status"], state["iterations"] = FREE_OPTIMUM, STATUS, 0
        self._last = (state["w"], state["lam_x"], state["lam_g"], rec[self._tail :])
        return MPCSolution._of_state(state)

    @classmethod
    def build(
        cls,
        tr: Transcription,
        fast: FastSolver | None,
        decoder,
        warm: WarmStart,
        decoded: bool,
        extended: bool = False,
        free: ca.Function | None = None,
        free_start: bool = False,
    ) -> StepKernel | None:
        """The kernel of an MPC, or None where it does not apply: no generated fast solver,
        a decoder other than :class:`~ocbf_gym.spec.SliceDecoder` (its subclasses may read
        the observation differently), or a decoded reference of another size than x."""
        if fast is None or fast.impl != "generated" or type(decoder) is not SliceDecoder:
            return None
        if decoded and tr.n_ref != tr.nx:
            return None
        return cls(tr, fast, decoder, warm, decoded, extended, free, free_start)

    def params(self, obs: np.ndarray, reference: np.ndarray | None) -> np.ndarray:
        """p for ``obs`` and ``reference`` in numpy, as the kernel computes it (the same
        gather): what a certified shift's terminal guess reads."""
        parts = (obs,) if reference is None else (obs, reference)
        return np.concatenate((*parts, (0.0,)))[self.p_index]

    def solve(self, mpc, obs, reference, warm, backoff, extend=None) -> MPCSolution | None:
        """``mpc``'s solve through this kernel (:meth:`MPC.solve_observation
        <ocbf_gym.mpc.MPC.solve_observation>` with a solution ``warm`` to start from), or None
        with nothing changed where the ordinary path must run: inputs of another shape or
        kind, a failed compiled call, or a non-finite parameter (whose error the ordinary path
        raises)."""
        tr = self._tr
        obs = np.asarray(obs)
        w = warm.w
        shapes = self._shapes  # (n_obs,), (n_w,), (n_ref,)
        if obs.shape != shapes[0] or obs.dtype.kind not in "fiu":  # else: decode's errors
            return None
        if w is None or w.shape != shapes[1]:
            return None
        if self.opens_inside and extend != self._backup:
            return None  # the graph opens the stage with the ingredient's backup, not this one
        if reference is not None:
            reference = np.asarray(reference)
            if reference.shape != shapes[2] or reference.dtype.kind not in "fiu":
                return None
            self.reference[:] = reference
        self.obs[:] = obs
        lx, lg = warm.lam_x, warm.lam_g
        last = self._last
        if last is not None and w is last[0] and lx is last[1] and lg is last[2]:
            has_lam = True  # this kernel's last answer: w and its multipliers are one slice
            use_lam = backoff.keeps_duals()
            if use_lam:
                self._wl[:] = last[3]
            else:
                self.w_prev[:] = w
                self._lam_prev[:] = 0.0
        else:
            self.w_prev[:] = w
            has_lam = lx is not None and lg is not None and lx.shape == (tr.n_w,)
            has_lam = has_lam and lg.shape == (tr.n_g,)  # as WarmStart.shifted_duals
            use_lam = has_lam and backoff.keeps_duals()
            if use_lam:
                self.lam_x_prev[:] = lx
                self.lam_g_prev[:] = lg
            else:
                self._lam_prev[:] = 0.0
        if extend is not None and not self.opens_inside:
            self.opened[:] = mpc._warm.extension(w, extend, self.params(self.obs, reference))
        t0 = time.perf_counter()
        ran = self.run()
        elapsed = time.perf_counter() - t0
        J, viol, kkt, p_norm, free = self._jvk.tolist()
        if not ran or not math.isfinite(p_norm):
            if has_lam and not use_lam:
                backoff.dual_left += 1  # undo keeps_duals: the ordinary path decides again
            return None
        s = mpc.settings
        if not (viol <= s.check_tol and kkt <= s.kkt_tol):  # as check.accepts (NaN: False)
            lam = (self.lam_x0.copy(), self.lam_g0.copy()) if use_lam else None
            request = SolveRequest(self.p.copy(), self.w0.copy(), lam, True)
            return mpc.finish(request, backoff=backoff, attempt=self.attempt(elapsed))
        mpc.n_solves += 1  # as MPC.finish's free optimum or FallbackChain.run's accepted answer
        if free:
            mpc.n_free += 1
        else:
            backoff.run = 0
        if math.isfinite(J):
            return self.solution(elapsed, mpc.backend)
        lam_out = (self.lam_x.copy(), self.lam_g.copy())
        return mpc._solution(
            self.x.copy(), self.p.copy(), self.status, True, -1, elapsed, mpc.backend,
            float(self.kkt[0]), lam_out, self.check,
        )  # fmt: skip

    def run(self) -> bool:
        """Evaluate with the current inputs; False when the solver's return code was not 0
        (the outputs are then not to be read)."""
        self.n_runs += 1
        self._eval()
        return self._buf.ret() == 0

    def attempt(self, elapsed: float) -> FastAttempt:
        """The answer as the first attempt of :meth:`~ocbf_gym.mpc.MPC.finish` (views of
        the output arrays)."""
        return FastAttempt(
            self.x, self.f, self.g, self.lam_x, self.lam_g, self.lam_p, self.J, self.viol,
            self.kkt, self.h, self.status, elapsed,
        )  # fmt: skip
