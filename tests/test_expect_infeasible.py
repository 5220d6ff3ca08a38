"""Where every answer of the fallback chain was infeasible, IPOPT runs with its heuristic for a
likely infeasible problem; elsewhere (and where nothing was tried) with its own defaults."""

from __future__ import annotations

import casadi as ca
import gymnasium as gym
import pytest
from test_rescue import _plant  # the rescues' tests plant failing answers the same way

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import backends, forms
from ocbf_gym.mpc import MPC, REFERENCE_BACKEND, MPCSettings
from ocbf_gym.mpc.solvers import EXPECT_INFEASIBLE

DI = "ocbf_gym/DoubleIntegrator-v0"
RESCUE = backends.sqp.RESCUE

pytestmark = pytest.mark.skipif(not ca.has_conic("daqp"), reason="CasADi without DAQP")


def _mpc(**settings):
    env = gym.make(DI)
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=MPCSettings(backend="sqp-qrqp", **settings))
    inputs = spec.decoder.decode(env.reset(seed=0)[0], 8)
    args = (inputs.x0, inputs.x_ref, inputs.barrier_params)
    good = mpc.solve(*args)
    seen = []
    solve = mpc.fallbacks.reference.solve

    def spy(p, w0, *, expect_infeasible=False):
        seen.append(expect_infeasible)
        return solve(p, w0, expect_infeasible=expect_infeasible)

    mpc.fallbacks.reference.solve = spy
    return mpc, args, good, seen


def test_ipopt_expects_an_infeasible_problem_only_after_infeasible_answers():
    mpc, args, good, seen = _mpc()
    _plant(mpc.fast_solver, good.w)  # feasible, rejected: IPOPT with its defaults
    _plant(mpc.fallbacks.rescue_solver(RESCUE[0]), good.w + 10.0)
    _plant(mpc.fallbacks.rescue_solver(RESCUE[1]), good.w + 10.0)
    assert mpc.solve(*args).backend == REFERENCE_BACKEND
    assert seen == [False]
    mpc.reset()
    _plant(mpc.fast_solver, good.w + 10.0)  # every answer far outside the bounds
    sol = mpc.solve(*args)
    assert sol.backend == REFERENCE_BACKEND and sol.success  # the problem is feasible
    assert seen == [False, True]
    assert set(mpc.fallbacks.reference._fns) == {False, True}  # two IPOPTs, both built


def test_a_skipped_fast_backend_without_rescues_is_not_evidence():
    mpc, args, good, seen = _mpc(rescue=False)
    mpc.backoff.skip_left = 1  # the backoff sends the solve straight to IPOPT
    assert mpc.solve(*args, warm_start=good).success
    assert seen == [False]


@pytest.mark.parametrize("user", [None, "no"])
def test_the_second_ipopt_gets_the_option_unless_the_user_set_it(monkeypatch, user):
    built = []
    build = backends.Backend.build

    def spy(self, nlp, structure, options):
        if self.reference:
            built.append(dict(options))
        return build(self, nlp, structure, options)

    monkeypatch.setattr(backends.Backend, "build", spy)
    opts = {} if user is None else {"ipopt.expect_infeasible_problem": user}
    mpc, args, good, seen = _mpc(solver_options=opts)
    _plant(mpc.fast_solver, good.w + 10.0)
    _plant(mpc.fallbacks.rescue_solver(RESCUE[0]), good.w + 10.0)
    assert mpc.solve(*args).success and seen == [True]
    key = "ipopt.expect_infeasible_problem"
    assert built[-1][key] == (EXPECT_INFEASIBLE[key] if user is None else user)
    assert all(key not in b for b in built[:-1]) or user is not None
