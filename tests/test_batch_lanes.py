"""The threaded batch (lanes that each take the next unsolved problem) gives each problem the
answer of its own solve, bit for bit, and no attempt where that problem's solve failed."""

from __future__ import annotations

import numpy as np

from ocbf_gym.backends import NLPBuffer
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.mpc import MPC
from ocbf_gym.mpc.batch import BatchSolver


def _requests(mpc, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    env = DoubleIntegratorEnv(start_noise=1.0)
    out = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        inputs = mpc.spec.decoder.decode(obs, mpc.horizon)
        u = rng.uniform(-1.0, 1.0, 2)
        out.append(mpc.prepare(inputs.x0, u, inputs.barrier_params))
    return out


def test_lanes_answer_each_problem_as_its_own_solve():
    mpc = MPC.filter(DoubleIntegratorEnv().control_spec(), "gocbf", 8)
    assert mpc.backend_impl == "generated"
    requests = _requests(mpc, 7)
    got = BatchSolver(mpc, n_threads=2)._threaded(requests, 2)
    fast = mpc.fast_solver
    for req, attempt in zip(requests, got, strict=True):
        fast.solve(req.w0, req.p, req.lam)
        b, c = fast.buffer, fast.check
        assert attempt is not None
        for mine, alone in ((attempt.x, b.x), (attempt.lam_x, b.lam_x), (attempt.lam_g, b.lam_g),
                            (attempt.f, b.f), (attempt.viol, c.viol), (attempt.kkt, c.kkt),
                            (attempt.h, c.h), (attempt.J, c.f)):  # fmt: skip
            assert np.array_equal(mine, alone)


def test_a_problem_whose_solve_fails_gets_no_attempt(monkeypatch):
    mpc = MPC.filter(DoubleIntegratorEnv().control_spec(), "gocbf", 8)
    requests = _requests(mpc, 5, seed=3)
    marked = float(requests[2].p[0])
    run = NLPBuffer.run

    def failing(self):
        ok, status, it = run(self)
        return (False, status, it) if self.p[0] == marked else (ok, status, it)

    monkeypatch.setattr(NLPBuffer, "run", failing)
    solver = BatchSolver(mpc, n_threads=2)
    got = solver._threaded(requests, 2)
    assert [a is None for a in got] == [False, False, True, False, False]
    assert solver.n_batches == 1 and solver.n_failed_batches == 1


def test_a_request_with_a_free_optimum_is_left_out_of_the_batch():
    """Its attempt is None (``MPC.finish`` returns the free optimum) and the batch solves the
    others only: all free, no batch runs."""
    mpc = MPC.filter(DoubleIntegratorEnv().control_spec(), "gocbf", 8)
    bp = np.array([[-2.0, -2.25, 1.5]])
    free = mpc.prepare(np.array([3.0, 3.0, 0.0, 0.0]), np.zeros(2), bp)  # at rest, far away
    hard = mpc.prepare(np.array([-2.0, -4.2, 0.0, 1.0]), np.zeros(2), bp)  # into the obstacle
    assert free.free is not None and hard.free is None
    batch = BatchSolver(mpc, n_threads=1)
    assert batch.attempts([free, free]) == [None, None] and batch.n_batches == 0
    got = batch.attempts([free, hard, free])
    assert got[0] is None and got[2] is None and got[1] is not None and batch.n_batches == 1
    assert mpc.finish(free, attempt=None) is free.free
    assert mpc.finish(hard, attempt=got[1]).success
