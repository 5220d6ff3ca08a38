"""The backoff of the multipliers: after a warm start's shifted multipliers mislead the fast
solver (rejected, while the retry from zero multipliers is accepted), the loop's next 8, 16,
32, 64 solves start from zero multipliers, until one of them is rejected too; an episode start
forgets it; batched and per-env filters still apply the same actions.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import forms
from ocbf_gym.mpc import DUAL_RUNS, MPC, MPCSettings
from ocbf_gym.wrappers import SafetyFilter, VectorSafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"


def _problem():
    env = gym.make(DI)
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=MPCSettings(backend="sqp-qrqp"))
    inputs = spec.decoder.decode(env.reset(seed=0)[0], 8)
    return mpc, (inputs.x0, inputs.x_ref, inputs.barrier_params)


def _mislead(solver) -> list[bool]:
    """Make ``solver`` (a FastSolver) fail whenever it gets multipliers; returns the log of
    whether each call had them."""
    calls: list[bool] = []
    solve = solver.solve

    def misled(w0, p, lam=None):
        calls.append(lam is not None)
        out = solve(w0, p, lam)
        return (False, "planted failure", -1) if lam is not None else out

    solver.solve = misled
    return calls


def test_misleading_multipliers_start_a_run_without_them():
    mpc, args = _problem()
    sol = mpc.solve(*args)  # cold: no multipliers
    assert sol.success and mpc.backoff.dual_left == 0
    calls = _mislead(mpc.fast_solver)
    sol = mpc.solve(*args, warm_start=sol)
    # rejected with the shifted multipliers, accepted from zero: the fast backend answers
    assert calls == [True, False] and sol.success and sol.fallback_backend is None
    assert (mpc.backoff.dual_run, mpc.backoff.dual_left) == (DUAL_RUNS[0], DUAL_RUNS[0])
    assert mpc.backoff.skip_left == 0  # the fast backend is not skipped
    calls.clear()
    for _ in range(DUAL_RUNS[0]):
        sol = mpc.solve(*args, warm_start=sol)
        assert sol.success
    assert calls == [False] * DUAL_RUNS[0]  # one attempt each, from zero multipliers
    sol = mpc.solve(*args, warm_start=sol)  # the run is over: misled again, the run doubles
    assert calls[DUAL_RUNS[0] :] == [True, False]
    assert mpc.backoff.dual_run == 2 * DUAL_RUNS[0]
    mpc.reset()  # an episode start forgets it
    assert (mpc.backoff.dual_run, mpc.backoff.dual_left) == (0, 0)


def test_a_rejected_start_from_zero_multipliers_ends_the_run():
    mpc, args = _problem()
    sol = mpc.solve(*args)
    calls = _mislead(mpc.fast_solver)
    sol = mpc.solve(*args, warm_start=sol)
    assert mpc.backoff.dual_left == DUAL_RUNS[0]
    solve = mpc.fast_solver.solve
    mpc.fast_solver.solve = lambda w0, p, lam=None: (solve(w0, p, lam)[0] and False, "x", -1)
    calls.clear()
    mpc.solve(*args, warm_start=sol)  # from zero multipliers (the run), rejected: it ends
    assert (mpc.backoff.dual_run, mpc.backoff.dual_left) == (0, 0)


def test_the_run_is_capped_and_an_accepted_warm_start_keeps_it():
    mpc, args = _problem()
    sol = mpc.solve(*args)
    for _ in range(10):
        mpc.backoff.misled()
    assert mpc.backoff.dual_run == DUAL_RUNS[1]
    mpc.backoff.dual_left = 0
    sol = mpc.solve(*args, warm_start=sol)  # with multipliers, accepted
    assert sol.success and mpc.backoff.dual_run == DUAL_RUNS[1]


def test_no_misleading_warm_start_on_a_tracking_loop():
    """The Sec. 5.1 closed loop (a policy, whose problem changes little from step to step):
    every warm start keeps its multipliers."""
    from ocbf_gym import MPCController

    env = gym.make(DI)
    ctrl = MPCController.from_env(env, horizon=8, form=forms.DCBF(0.1))
    obs, _ = env.reset(seed=0)
    for _ in range(60):
        action, _ = ctrl.predict(obs)
        obs, *_ = env.step(action)
        assert ctrl.mpc.backoff.dual_run == 0


def test_batched_filters_apply_the_per_env_actions_with_the_dual_backoff():
    """Plain GOCBF N = 8 filters under random proposals (where warm starts mislead): the
    batched filter's actions equal those of one filter per sub-env, and the runs happened."""
    kw = {"form": forms.GOCBF(s0=1.0, weight=1e2), "horizon": 8, "certified": False}

    def make():
        return gym.make(DI, start_noise=1.0)

    n = 4
    single = [SafetyFilter(make(), **kw) for _ in range(n)]
    batched = VectorSafetyFilter(gym.vector.SyncVectorEnv([make] * n), **kw)
    batched.reset(seed=[10 + i for i in range(n)])
    for i, env in enumerate(single):
        env.reset(seed=10 + i)
    proposals = np.random.default_rng(0).uniform(-1.0, 1.0, (60, n, 2))
    runs = 0
    for a in proposals:
        info = batched.step(a)[4]
        for i, env in enumerate(single):
            got = env.step(a[i])[4]["safety"]["applied"]
            np.testing.assert_array_equal(got, info["safety"]["applied"][i])
        runs += sum(c._backoff.dual_left > 0 for c in batched.controllers)
    assert runs > 0
