"""The fallback chain's rescue: the SQP with ProxQP between the rejected fast answers and IPOPT.

The rescue is tried only when a rejected fast answer was feasible, its answer passes the same
test as a fast answer's, a rescued step extends no backoff, and ``MPCSettings(rescue=False)``
restores the chain without it.  On the certified double-integrator filter driven against its
bounds (where the steps' feasible sets have almost no interior) it must take over the solves
IPOPT answered, with accepted, deterministic answers.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import backends, forms
from ocbf_gym.mpc import MPC, REFERENCE_BACKEND, MPCSettings
from ocbf_gym.wrappers import SafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"
RESCUE = backends.sqp.RESCUE

pytestmark = pytest.mark.skipif(
    not __import__("casadi").has_conic("proxqp"), reason="CasADi without ProxQP"
)


def _problem(settings: MPCSettings):
    env = gym.make(DI)
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=settings)
    inputs = spec.decoder.decode(env.reset(seed=0)[0], 8)
    return mpc, (inputs.x0, inputs.x_ref, inputs.barrier_params)


def _plant(mpc: MPC, point: np.ndarray) -> None:
    """Make the fast solver return ``point`` and report failure."""
    buf = mpc.fast_solver.buffer

    def run(w0):
        buf.x[:] = point
        return False, "planted failure", -1

    mpc.fast_solver.run = run


def test_the_rescue_answers_after_a_rejected_feasible_answer():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp"))
    good = mpc.solve(*args)
    assert good.success and good.fallback_backend is None
    _plant(mpc, good.w)  # feasible (and optimal), but the solver says it failed
    sol = mpc.solve(*args)
    assert sol.success and sol.backend == RESCUE and sol.fallback_backend == RESCUE
    assert sol.primary_status == "planted failure"
    assert mpc.n_rescues == 1 and mpc.n_backend_fallbacks == 1
    assert sol.kkt_error <= mpc.settings.kkt_tol and sol.max_violation <= mpc.settings.check_tol
    # the same local minimum as the fast backend's (and IPOPT's) answer
    np.testing.assert_allclose(sol.u, good.u, atol=1e-5)
    assert mpc.backoff.skip_left == 0  # a rescued step costs no backoff


def test_no_rescue_without_a_feasible_answer():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp"))
    good = mpc.solve(*args)
    _plant(mpc, good.w + 10.0)  # far outside the state bounds
    sol = mpc.solve(*args)
    assert sol.success and sol.backend == REFERENCE_BACKEND
    assert sol.fallback_backend == REFERENCE_BACKEND and mpc.n_rescues == 0
    assert mpc.backoff.skip_left == 1  # IPOPT answered: the backoff starts


def test_rescue_false_goes_straight_to_ipopt():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp", rescue=False))
    good = mpc.solve(*args)
    _plant(mpc, good.w)
    sol = mpc.solve(*args)
    assert sol.backend == REFERENCE_BACKEND and mpc.n_rescues == 0
    with pytest.raises(TypeError, match="rescue"):
        MPCSettings(rescue="yes")


def test_every_fast_backend_names_the_rescue():
    for name, b in backends.REGISTRY.items():
        if b.reference or b.dispatch is not None or name == RESCUE:
            assert b.rescue is None, name
        else:
            assert b.rescue == RESCUE, name


def _filtered_loop(rescue: bool, episodes=range(8)):
    """Certified DI filter, GOCBF N = 8, uniform random proposals: (applied actions, backend of
    every step's solution, the rescued solutions, the MPCs)."""
    env = SafetyFilter(
        gym.make(DI, start=(-3.5, -3.5, 0.0, 0.0), start_noise=0.5, max_episode_steps=50),
        form=forms.GOCBF(s0=1.0, weight=1e2),
        horizon=8,
        settings=MPCSettings(rescue=rescue),
    )
    applied, used, rescued = [], [], []
    for ep in episodes:
        rng = np.random.default_rng(ep)
        env.reset(seed=ep)
        while True:
            _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            sol = env.last_result.solution
            applied.append(info["safety"]["applied"])
            used.append(sol.backend)
            if sol.backend == RESCUE:
                rescued.append(sol)
            if term or trunc:
                break
    return np.array(applied), used, rescued, env.controller._certified.mpcs


def test_the_rescue_takes_over_the_degenerate_steps_of_the_certified_filter():
    applied, used, rescued, mpcs = _filtered_loop(rescue=True)
    _, used_off, _, _ = _filtered_loop(rescue=False)
    assert mpcs[0].backend == "fatrop-c"  # an interior point: the kind that stalls there
    assert rescued, "no step was rescued"
    for sol in rescued:  # each passed the fast backends' test
        assert sol.success and sol.kkt_error <= 1e-6 and sol.max_violation <= 1e-6
    n_ipopt = used.count(REFERENCE_BACKEND)
    n_ipopt_off = used_off.count(REFERENCE_BACKEND)
    assert n_ipopt < n_ipopt_off, (n_ipopt, n_ipopt_off)
    again, _, _, _ = _filtered_loop(rescue=True)
    np.testing.assert_array_equal(again, applied)  # deterministic, bit for bit
