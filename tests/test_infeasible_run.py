"""The run of infeasible steps: after IPOPT fails on a step where no answer of the chain was
feasible, the loop's next 1, 2, 4, ... such steps fail without asking IPOPT (reported in the
status), the reference is asked again between the runs, and any accepted answer ends the run.
"""

from __future__ import annotations

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import backends, forms
from ocbf_gym.mpc import INFEASIBLE_RUN, MPC, REFERENCE_BACKEND, MPCSettings
from ocbf_gym.wrappers import SafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"
RESCUE = backends.sqp.RESCUE

pytestmark = pytest.mark.skipif(not ca.has_conic("daqp"), reason="CasADi without DAQP")


def _infeasible_mpc(backoff_max: int = 8):
    """An MPC whose fast backend and rescues answer an infeasible point and whose IPOPT fails;
    the log of IPOPT's calls; the solve's arguments; a good solution."""
    env = gym.make(DI)
    spec = env.unwrapped.control_spec()
    settings = MPCSettings(backend="sqp-qrqp", backoff_max=backoff_max)
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=settings)
    inputs = spec.decoder.decode(env.reset(seed=0)[0], 8)
    args = (inputs.x0, inputs.x_ref, inputs.barrier_params)
    good = mpc.solve(*args)
    bad = good.w + 10.0  # far outside the state bounds
    for solver in (mpc.fast_solver, mpc._rescue_solver(RESCUE[0])):
        buf = solver.buffer

        def run(w0, buf=buf):
            buf.x[:] = bad
            return False, "planted failure", -1

        solver.run = run
    calls = []
    ipopt = mpc._reference.solve

    def failing(p, w0):
        calls.append(1)
        w, lam, _, _, it, t = ipopt(p, w0)
        return w, lam, "Infeasible_Problem_Detected", False, it, t

    mpc._reference.solve = failing
    return mpc, calls, args, good


def test_infeasible_steps_skip_ipopt_in_runs_of_doubling_length():
    mpc, calls, args, _ = _infeasible_mpc()
    asked = []
    for _ in range(12):
        n = len(calls)
        sol = mpc.solve(*args)
        assert not sol.success
        asked.append(len(calls) > n)
        if not asked[-1]:
            assert INFEASIBLE_RUN in sol.status and sol.backend == RESCUE[0]
            assert sol.fallback_backend == RESCUE[0]
        else:
            assert sol.backend == REFERENCE_BACKEND
    # asked, skip 1, asked, skip 2, asked, skip 4, asked, skip ...
    assert asked == [True, False, True, False, False, True] + [False] * 4 + [True, False]
    mpc.reset()  # an episode start forgets the run
    assert (mpc.backoff.infeasible_run, mpc.backoff.infeasible_left) == (0, 0)


def test_an_accepted_answer_ends_the_run():
    mpc, _, args, good = _infeasible_mpc()
    mpc.solve(*args)
    assert mpc.backoff.infeasible_left == 1
    del mpc.fast_solver.run  # the fast backend answers again (its own method)
    mpc.backoff.skip_left = 0
    sol = mpc.solve(*args, warm_start=good)
    assert sol.success and (mpc.backoff.infeasible_run, mpc.backoff.infeasible_left) == (0, 0)


def test_backoff_max_zero_always_asks_ipopt():
    mpc, calls, args, _ = _infeasible_mpc(backoff_max=0)
    for _ in range(4):
        assert not mpc.solve(*args).success
    assert len(calls) == 4


def test_the_uncertified_filter_asks_ipopt_less_against_its_box():
    """Plain GOCBF N = 8 filter under random proposals (it drives the double integrator into
    states its box cannot hold): the runs happen, IPOPT is asked on fewer steps than the
    steps that fail, and the loop is deterministic."""

    def loop():
        env = SafetyFilter(
            gym.make(DI, start_noise=1.0),
            form=forms.GOCBF(s0=1.0, weight=1e2),
            horizon=8,
            certified=False,
        )
        applied, failed, skipped = [], 0, 0
        for ep in range(4):
            env.reset(seed=100 * ep)
            for a in np.random.default_rng(ep).uniform(-1.0, 1.0, (100, 2)):
                info = env.step(a)[4]["safety"]
                applied.append(info["applied"])
                failed += not info["success"]
                skipped += INFEASIBLE_RUN in info["status"]
        return np.array(applied), failed, skipped

    applied, failed, skipped = loop()
    assert skipped > 0 and failed > skipped
    again, _, _ = loop()
    np.testing.assert_array_equal(again, applied)
