"""The fallback chain's rescues: the SQPs with DAQP and ProxQP between the rejected fast
answers and IPOPT.

A rescue's answer passes the same test as a fast answer's, ProxQP runs only when an answer so
far was feasible, a rescued step extends no backoff, and ``MPCSettings(rescue=False)`` restores
the chain without them.  On the certified double-integrator filter and the swarm, driven
against their bounds (where the steps' feasible sets have almost no interior), they must take
over solves IPOPT answered, with accepted, deterministic answers.
"""

from __future__ import annotations

import casadi as ca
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
    not all(ca.has_conic(q) for q in ("daqp", "proxqp")),
    reason="CasADi without DAQP or ProxQP",
)


def _problem(settings: MPCSettings):
    env = gym.make(DI)
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=settings)
    inputs = spec.decoder.decode(env.reset(seed=0)[0], 8)
    return mpc, (inputs.x0, inputs.x_ref, inputs.barrier_params)


def _plant(solver, point: np.ndarray) -> None:
    """Make ``solver`` (a FastSolver) return ``point`` and report failure."""
    buf = solver.buffer

    def run(w0):
        buf.x[:] = point
        return False, "planted failure", -1

    solver.run = run


def test_the_rescue_answers_after_a_rejected_feasible_answer():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp"))
    good = mpc.solve(*args)
    assert good.success and good.fallback_backend is None
    _plant(mpc.fast_solver, good.w)  # feasible (and optimal), but the solver says it failed
    sol = mpc.solve(*args)
    assert sol.success and sol.backend in RESCUE and sol.fallback_backend == sol.backend
    assert sol.primary_status == "planted failure"
    assert mpc.n_rescues == 1 and mpc.n_backend_fallbacks == 1
    assert sol.kkt_error <= mpc.settings.kkt_tol and sol.max_violation <= mpc.settings.check_tol
    # the same local minimum as the fast backend's (and IPOPT's) answer
    np.testing.assert_allclose(sol.u, good.u, atol=1e-5)
    assert mpc.backoff.skip_left == 0  # a rescued step costs no backoff


def test_proxqp_only_after_a_feasible_answer():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp"))
    good = mpc.solve(*args)
    _plant(mpc.fast_solver, good.w + 10.0)  # far outside the state bounds
    _plant(mpc.fallbacks.rescue_solver(RESCUE[0]), good.w + 10.0)
    proxqp = mpc.fallbacks.rescue_solver(RESCUE[1])
    calls = []
    run = proxqp.run
    proxqp.run = lambda w0: calls.append(1) or run(w0)
    sol = mpc.solve(*args)  # nothing feasible: ProxQP is not tried, IPOPT answers
    assert sol.success and sol.backend == REFERENCE_BACKEND and not calls
    assert sol.fallback_backend == REFERENCE_BACKEND and mpc.n_rescues == 0
    assert mpc.backoff.skip_left == 1  # IPOPT answered: the backoff starts
    mpc.reset()
    _plant(mpc.fallbacks.rescue_solver(RESCUE[0]), good.w)  # DAQP's answer feasible: ProxQP runs
    sol = mpc.solve(*args)
    assert calls and sol.backend == RESCUE[1] and mpc.n_rescues == 1


def test_rescue_false_goes_straight_to_ipopt():
    mpc, args = _problem(MPCSettings(backend="sqp-qrqp", rescue=False))
    good = mpc.solve(*args)
    _plant(mpc.fast_solver, good.w)
    sol = mpc.solve(*args)
    assert sol.backend == REFERENCE_BACKEND and mpc.n_rescues == 0
    with pytest.raises(TypeError, match="rescue"):
        MPCSettings(rescue="yes")


def test_every_fast_backend_names_the_rescues():
    for name, b in backends.REGISTRY.items():
        if b.reference or b.dispatch is not None or name in RESCUE:
            assert b.rescue == (), name
        else:
            assert b.rescue == RESCUE, name
    assert backends.get(RESCUE[1]).feasible_only and not backends.get(RESCUE[0]).feasible_only


def _filtered_loop(rescue: bool, episodes=range(8)):
    """Certified DI filter, GOCBF N = 8, uniform random proposals, without the viability
    margin (whose interior keeps these steps from being degenerate; the rescues are for the
    problems that are): (applied actions, backend of every step's solution, the rescued
    solutions, the MPCs)."""
    env = SafetyFilter(
        gym.make(DI, start=(-3.5, -3.5, 0.0, 0.0), start_noise=0.5, max_episode_steps=50),
        form=forms.GOCBF(s0=1.0, weight=1e2),
        horizon=8,
        settings=MPCSettings(rescue=rescue, viability_margin=0.0),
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
            if sol.backend in RESCUE:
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


def _swarm_backends(rescue: bool) -> list[str]:
    """The backend of every agent's solution over 100 filtered swarm steps (6 agents, DCBF
    N = 8, uniform random proposals, which drive agents against the arena's bound)."""
    from ocbf_gym.envs import unicycle_swarm_v0
    from ocbf_gym.wrappers import ParallelSafetyFilter

    penv = ParallelSafetyFilter(
        unicycle_swarm_v0.parallel_env(n_agents=6, max_episode_steps=100),
        form="dcbf",
        horizon=8,
        settings=MPCSettings(rescue=rescue),
    )
    rng = np.random.default_rng(0)
    penv.reset(seed=0)
    used = []
    while penv.agents:
        acts = {
            a: rng.uniform(penv.action_space(a).low, penv.action_space(a).high) for a in penv.agents
        }
        infos = penv.step(acts)[4]
        for a, info in infos.items():
            if "safety" in info:
                sol = penv._controllers[a].last_result.solution
                used.append(sol.backend)
                if sol.backend in RESCUE:
                    assert sol.success and sol.kkt_error <= 1e-6, sol.status
    return used


def test_the_rescues_take_over_the_swarms_wall_steps():
    used, used_off = _swarm_backends(True), _swarm_backends(False)
    assert any(b in RESCUE for b in used), "no step was rescued"
    assert used.count(REFERENCE_BACKEND) < used_off.count(REFERENCE_BACKEND)
