"""Batched fast solves: the first fast attempt of many problems of one MPC at once.

Loops that share one compiled MPC (the sub-envs of a vector env, the agents of a swarm) each
prepare their solve (:meth:`~ocbf_gym.mpc.MPC.prepare`, a :class:`SolveRequest`); a
:class:`BatchSolver` runs the first fast attempt of all of them, on one thread in one call of
the generated solver mapped over the batch (CasADi ``Function.map``) and of the mapped check,
or on several threads (below); each loop finishes its own solve from its :class:`FastAttempt`
(:meth:`~ocbf_gym.mpc.MPC.finish`: the retry, the crossover, IPOPT and the backoff only where
its fast answer was rejected).

**Same answers as solving alone.**  Each mapped call is the compiled solver on one problem's
inputs, with the memory of its own, and the multipliers are scaled and unscaled with the same
floating-point operations as :class:`~ocbf_gym.backends.NLPBuffer` does: a problem gets the
answer bit for bit that its own solve gets, whatever the batch size, the other problems and
the number of threads.  The mapped function reports one return code for the whole batch;
when it is not 0 (some solve failed inside the generated code; the map also stops at its
first failure) the batch gives no attempts and every loop solves alone, so the per-solve
return code still decides as it does for a single solve.

**Threads.**  A batch runs on up to ``n_threads`` threads; handing work to a thread costs tens
of microseconds, as much as a whole solve of a small SQP, so by default (``n_threads=None``) a
batch runs on one thread (the mapped call) until its solves are seen to cost more than
:data:`THREAD_MIN_SOLVE` each (an estimate from the batches' wall times), then on one thread
per CPU.  Threaded, each thread has its own buffered solver and check (a *lane*) and takes the
next unsolved problem until none is left (:class:`_Lanes`): solve times are heavy-tailed (a
hard step costs ten times a converging one), and a fixed split, as CasADi's thread map makes
(contiguous chunks), leaves one thread waiting on another's hard problem.  A lane is the
compiled solver called as a single solve calls it, so its answers are those bits too, and a
problem whose return code is not 0 gets no attempt (its loop solves alone).  The answers do
not depend on the threads.

**Which MPCs.**  Only a generated (compiled) fast backend is batched (an interpreted ``nlpsol``
keeps per-call statistics a map does not return); :meth:`BatchSolver.attempts` returns None
otherwise, and the loops solve alone.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..backends import bound_buffer

__all__ = ["THREAD_MIN_SOLVE", "BatchSolver", "FastAttempt", "SolveRequest"]

#: Mean wall time of one fast solve [s] above which a default batch runs threaded.
THREAD_MIN_SOLVE = 2e-4


@dataclass(slots=True)  # not frozen: one per solve, a frozen init is slower
class SolveRequest:
    """The numeric inputs of one solve (:meth:`~ocbf_gym.mpc.MPC.prepare`).

    Attributes:
        p: the parameter vector (n_p,).
        w0: the initial guess of the decision vector (n_w,).
        lam: the initial multipliers (lam_x (n_w,), lam_g (n_g,)), or None (zeros).
        warm: the guess came from a warm start (a failed solve may then be retried cold).
        free: the solve's answer when it is its free optimum (no solver needs to run,
            :mod:`~ocbf_gym.mpc.free_optimum`), else None.
    """

    p: np.ndarray
    w0: np.ndarray
    lam: tuple[np.ndarray, np.ndarray] | None
    warm: bool
    free: Any = None


@dataclass(frozen=True)
class FastAttempt:
    """The fast solver's answer to one request and the check at it, computed in a batch
    (rows of the batch's output arrays; valid until the batch's next call).

    Attributes:
        x, f, g, lam_x, lam_g, lam_p: the solver's outputs (multipliers and cost unscaled).
        J, viol, kkt, h: the check's outputs at that point.
        status: the solver's status label.
        elapsed: this problem's share of the batch's wall time [s].
    """

    x: np.ndarray
    f: np.ndarray
    g: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    lam_p: np.ndarray
    J: np.ndarray
    viol: np.ndarray
    kkt: np.ndarray
    h: np.ndarray
    status: str
    elapsed: float

    def load(self, buffer: Any, check: Any) -> tuple[bool, str, int]:
        """Write the answer into the solver's ``buffer`` and ``check`` outputs, as if they had
        just run; returns (solver_ok, status, iterations) as the buffer's ``run`` would."""
        buffer.x[:] = self.x
        buffer.f[:] = self.f
        buffer.g[:] = self.g
        buffer.lam_x[:] = self.lam_x
        buffer.lam_g[:] = self.lam_g
        buffer.lam_p[:] = self.lam_p
        check.f[:] = self.J
        check.viol[:] = self.viol
        check.kkt[:] = self.kkt
        check.h[:] = self.h
        return True, self.status, -1


class _Mapped:
    """The solver and the check mapped over ``k`` problems, called through buffers on
    (k, n) arrays (row i: problem i; CasADi's column-major (n, k) is the same memory)."""

    def __init__(self, fast: Any, k: int) -> None:
        solver, check = fast.buffer.fn, fast.check.fn
        msolver = solver.map(k)
        mcheck = check.map(k)
        self.scale = fast.buffer.objective_scale
        bounds = fast.bounds
        self.x0 = np.zeros((k, solver.nnz_in(0)))
        self.p = np.zeros((k, solver.nnz_in(1)))
        self.lam_x0 = np.zeros((k, solver.nnz_in(6)))
        self.lam_g0 = np.zeros((k, solver.nnz_in(7)))
        if self.scale == 1.0:
            self._lam_in = None
            lam_in = [self.lam_x0, self.lam_g0]
        else:
            self._lam_in = (np.zeros_like(self.lam_x0), np.zeros_like(self.lam_g0))
            lam_in = list(self._lam_in)
        tiled = [np.ascontiguousarray(np.tile(np.asarray(b, dtype=float), (k, 1))) for b in bounds]
        ins = [self.x0, self.p, *tiled, *lam_in]
        outs = [np.zeros((k, solver.nnz_out(i))) for i in range(6)]
        self.x, self.f, self.g, self.lam_x, self.lam_g, self.lam_p = outs
        self._buf, self._eval = bound_buffer(msolver, ins, outs)
        cins = [self.x, self.p, self.lam_x, self.lam_g]
        couts = [np.zeros((k, check.nnz_out(i))) for i in range(4)]
        self.J, self.viol, self.kkt, self.h = couts
        self._cbuf, self._ceval = bound_buffer(mcheck, cins, couts)
        self._keep = (msolver, mcheck, ins, outs, cins, couts)

    def run(self) -> bool:
        """Solve and check every row; False if the solver's return code was not 0."""
        scale = self.scale
        if self._lam_in is not None:  # as NLPBuffer.run, row by row the same operations
            np.multiply(self.lam_x0, scale, out=self._lam_in[0])
            np.multiply(self.lam_g0, scale, out=self._lam_in[1])
        self._eval()
        if self._buf.ret() != 0:
            return False
        if self._lam_in is not None:
            self.lam_x /= scale
            self.lam_g /= scale
            self.lam_p /= scale
            self.f /= scale
        self._ceval()
        return True


_POOL: ThreadPoolExecutor | None = None  # the lanes' worker threads, shared, made at first use
_CPUS = max(1, os.cpu_count() or 1)  # read once: a call costs tens of microseconds a step


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max(1, _CPUS - 1), "ocbf-batch")
    return _POOL


class _Lanes:
    """``threads`` lanes (a buffered copy of the fast solver and its check each) that solve a
    batch together, each taking the next unsolved problem (see the module docstring)."""

    def __init__(self, fast: Any, tr: Any, threads: int) -> None:
        self.lanes = [fast.copy(tr) for _ in range(threads)]
        self.threads = threads

    def _work(self, lane: int, requests, rows, ok, order) -> None:
        solver = self.lanes[lane]
        buf, check = solver.buffer, solver.check
        for i in iter(lambda: next(order, None), None):
            req = requests[i]
            if not solver.solve(req.w0, req.p, req.lam)[0]:
                continue  # no attempt: the loop's own solve reports the failure
            out = (buf.x, buf.f, buf.g, buf.lam_x, buf.lam_g, buf.lam_p,
                   check.f, check.viol, check.kkt, check.h)  # fmt: skip
            for dst, src in zip(rows, out, strict=True):
                dst[i] = src
            ok[i] = True

    def run(self, requests) -> tuple[list[np.ndarray], np.ndarray]:
        """Solve and check every request: the output arrays (one row per request, as
        :class:`FastAttempt`'s fields) and which rows hold an answer (return code 0)."""
        k = len(requests)
        b, c = self.lanes[0].buffer, self.lanes[0].check
        rows = [np.zeros((k, a.size)) for a in (b.x, b.f, b.g, b.lam_x, b.lam_g, b.lam_p)]
        rows += [np.zeros((k, a.size)) for a in (c.f, c.viol, c.kkt, c.h)]
        ok = np.zeros(k, dtype=bool)
        order = iter(range(k))  # next() on it is atomic under the GIL: each row taken once
        helpers = [
            _pool().submit(self._work, lane, requests, rows, ok, order)
            for lane in range(1, min(self.threads, k))
        ]
        self._work(0, requests, rows, ok, order)
        for h in helpers:
            h.result()
        return rows, ok


class BatchSolver:
    """The first fast attempt of many solves of one MPC at once.

    Args:
        mpc: the :class:`~ocbf_gym.mpc.MPC` whose requests are solved.
        n_threads: most threads of a batch (None: one, or one per CPU once the solves
            cost more than :data:`THREAD_MIN_SOLVE`); the answers do not depend on it.
    """

    def __init__(self, mpc: Any, n_threads: int | None = None) -> None:
        if n_threads is not None and (
            isinstance(n_threads, bool) or not isinstance(n_threads, (int, np.integer))
        ):
            raise TypeError(f"n_threads must be an integer >= 1 or None, got {n_threads!r}")
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be an integer >= 1 or None, got {n_threads!r}")
        self.mpc = mpc
        self.n_threads = None if n_threads is None else int(n_threads)
        self._solve_cost = 0.0  # running estimate of one solve's wall time [s]
        fast = mpc.fast_solver
        self._fast = fast if fast is not None and fast.impl == "generated" else None
        self._mapped: dict[int, _Mapped] = {}
        self._lanes: dict[int, _Lanes] = {}
        self.n_batches = 0
        self.n_failed_batches = 0

    def _threaded(self, requests: list[SolveRequest], threads: int) -> list[FastAttempt | None]:
        """:meth:`attempts` on ``threads`` lanes (None for a problem whose return code was not
        0: its loop solves alone)."""
        k = len(requests)
        lanes = self._lanes.get(threads)
        if lanes is None:
            lanes = self._lanes[threads] = _Lanes(self._fast, self.mpc.transcription, threads)
        t0 = time.perf_counter()
        rows, ok = lanes.run(requests)
        share = (time.perf_counter() - t0) / k
        self._record(share * min(threads, k), ok.all())
        status = self._fast.buffer._labels[0]
        return [
            FastAttempt(*(r[i] for r in rows), status, share) if ok[i] else None for i in range(k)
        ]

    def _record(self, cost: float, ok: bool) -> None:
        """Count a batch whose solves cost ``cost`` each (had they run alone) [s]."""
        self._solve_cost = cost if not self.n_batches else 0.9 * self._solve_cost + 0.1 * cost
        self.n_batches += 1
        self.n_failed_batches += not ok

    def _threads(self, k: int) -> int:
        if self.n_threads is not None:
            return max(1, min(k, self.n_threads))
        if self.n_batches and self._solve_cost > THREAD_MIN_SOLVE:
            return max(1, min(k, _CPUS))
        return 1

    @property
    def enabled(self) -> bool:
        """Whether the MPC's fast solver is compiled code (else nothing is batched)."""
        return self._fast is not None

    def attempts(self, requests: list[SolveRequest]) -> list[FastAttempt | None] | None:
        """The fast attempt of each request (in order), or None: solve each alone (an MPC
        without a compiled fast solver, or a one-thread batch whose return code was not 0);
        threaded, None for each problem whose own return code was not 0.  A request with a
        free optimum (``SolveRequest.free``) is not solved: its attempt is None, and
        :meth:`~ocbf_gym.mpc.MPC.finish` returns that optimum."""
        fast = self._fast
        if fast is None:
            return None
        todo = [i for i, req in enumerate(requests) if req.free is None]
        if len(todo) < len(requests):  # a free optimum needs no solver (its attempt: None)
            if not todo:
                return [None] * len(requests)
            got = self.attempts([requests[i] for i in todo])
            if got is None:
                return None
            out: list[FastAttempt | None] = [None] * len(requests)
            for i, attempt in zip(todo, got, strict=True):
                out[i] = attempt
            return out
        k = len(requests)
        if k == 0:
            return None
        threads = self._threads(k)
        if threads > 1:
            return self._threaded(requests, threads)
        mapped = self._mapped.get(k)
        if mapped is None:
            mapped = self._mapped[k] = _Mapped(fast, k)
        for i, req in enumerate(requests):
            mapped.x0[i] = req.w0
            mapped.p[i] = req.p
            if req.lam is None:
                mapped.lam_x0[i] = 0.0
                mapped.lam_g0[i] = 0.0
            else:
                mapped.lam_x0[i] = req.lam[0]
                mapped.lam_g0[i] = req.lam[1]
        t0 = time.perf_counter()
        ok = mapped.run()
        share = (time.perf_counter() - t0) / k
        self._record(share, ok)  # one thread: a solve's wall time is its share
        if not ok:
            return None
        status = fast.buffer._labels[0]  # what NLPBuffer.run reports for return code 0
        m = mapped
        rows = zip(m.x, m.f, m.g, m.lam_x, m.lam_g, m.lam_p, m.J, m.viol, m.kkt, m.h, strict=True)
        return [FastAttempt(*row, status, share) for row in rows]
