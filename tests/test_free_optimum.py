"""The free optimum (the separable cost's minimiser over the variable bounds) answers a solve
only where it is the solution: feasible exactly, a KKT point, never beaten by a solver, and
the same applied action the solver reaches."""

from __future__ import annotations

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

from ocbf_gym import forms
from ocbf_gym.controllers import SafetyFilterController
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.mpc import FREE_OPTIMUM, MPC, MPCSettings
from ocbf_gym.mpc.check import check_function
from ocbf_gym.mpc.free_optimum import STATUS, FreeOptimum, free_optimum_function
from ocbf_gym.wrappers import SafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"
GOCBF = forms.GOCBF(s0=1.0, weight=1e2)


def _spec():
    return DoubleIntegratorEnv().control_spec()


def _random_problems(tr, rng, n):
    """Parameter vectors at random states of the box (positions and velocities uniform),
    proposals uniform in the input box, the task's obstacle."""
    spec = DoubleIntegratorEnv().control_spec()
    env = DoubleIntegratorEnv()
    obs, _ = env.reset(seed=0)
    bp = spec.decoder.decode(obs, tr.horizon).barrier_params
    for _ in range(n):
        x0 = rng.uniform(spec.system.x_lb, spec.system.x_ub) * np.array([1.0, 1.0, 0.3, 0.3])
        u = rng.uniform(spec.system.u_lb, spec.system.u_ub)
        yield tr.param_vector(x0, u, bp)


@pytest.mark.parametrize(
    ("form", "horizon", "certified"),
    [(GOCBF, 8, True), (forms.DCBF(0.1), 1, False), ("ocbf-aggressive", 4, True)],
)
def test_a_free_optimum_is_feasible_exactly_a_kkt_point_and_no_solver_beats_it(
    form, horizon, certified
):
    spec = _spec()
    ctrl = SafetyFilterController(spec, form, horizon, certified=certified)
    mpc = ctrl.mpc
    tr = mpc.transcription
    ipopt = MPC.filter(
        spec, form, horizon, terminal=tr.terminal if certified else None,
        settings=MPCSettings(backend="ipopt", free_optimum=False, viability_margin=0.0),
    )  # fmt: skip
    assert ipopt.transcription.n_w == tr.n_w
    g = ca.Function("g", [tr.nlp["x"], tr.nlp["p"]], [tr.nlp["g"]])
    rng = np.random.default_rng(1)
    held = 0
    for p in _random_problems(tr, rng, 150):
        sol = mpc._free_solution(p)
        if sol is None:
            continue
        held += 1
        assert sol.success and sol.status == STATUS and sol.backend == FREE_OPTIMUM
        w = sol.w
        rows = np.asarray(g(w, p)).ravel()
        assert np.all(rows >= tr.lbg) and np.all(rows <= tr.ubg)  # exactly, no tolerance
        assert np.all(w >= tr.lbw) and np.all(w <= tr.ubw)
        assert sol.kkt_error <= 1e-12
        np.testing.assert_array_equal(sol.u0, np.clip(p[tr.nx : tr.nx + tr.nu], -1, 1))
        # IPOPT from a cold start on the same problem: never below, and the same u_0
        x0, ref = p[: tr.nx], p[tr.nx : tr.nx + tr.n_ref]
        bp = p[tr.nx + tr.n_ref :].reshape(tr.nb, tr.horizon + 1, tr.npar)
        other = ipopt.solve(x0, ref, bp)
        if other.success:
            # IPOPT relaxes each bound by 1e-8 max(1, |bound|): to first order that lowers the
            # cost by |multiplier| times the relaxation (a concave cost's gamma past 1)
            slack = 1e-8 * float(np.sum(np.abs(sol.lam_x) * np.maximum(1.0, np.abs(w))))
            assert other.cost >= sol.cost - slack - 1e-9
            np.testing.assert_allclose(other.u0, sol.u0, atol=1e-3)
    assert 10 <= held <= 140, held  # both kinds of problem were drawn


def test_a_point_that_misses_a_row_by_any_amount_goes_to_the_solver():
    """At rest with a zero proposal the plan stays put, and the DCBF row h(x_1) - (1 - 0.1)
    h(x_0) is 0.1 h(x_0): >= 0 a hair outside the obstacle, < 0 a hair inside it."""
    spec = _spec()
    mpc = MPC.filter(spec, "dcbf", 1)
    tr = mpc.transcription
    obs, _ = DoubleIntegratorEnv().reset(seed=0)
    bp = spec.decoder.decode(obs, 1).barrier_params
    c, r = bp[0, 0, :2], bp[0, 0, 2]
    for dist, holds in ((r + 1e-9, True), (r - 1e-9, False)):
        x0 = np.array([c[0] + dist, c[1], 0.0, 0.0])
        p = tr.param_vector(x0, np.zeros(2), bp)
        assert (mpc._free_solution(p) is not None) is holds
        sol = mpc.solve(x0, np.zeros(2), bp)
        assert (sol.backend == FREE_OPTIMUM) is holds


def test_a_cost_on_the_states_has_no_free_optimum():
    spec = _spec()
    tracking = MPC(spec, "dcbf", 4)
    tr = tracking.transcription
    assert free_optimum_function(tr, check_function(tr)) is None
    assert tracking._free is None
    sol = tracking.solve(np.array([-4.0, -4.0, 0.0, 0.0]), None, np.array([[-2.0, -2.25, 1.5]]))
    assert sol.backend != FREE_OPTIMUM


def test_a_concave_cost_takes_the_lower_end_and_its_multiplier_the_bound_side():
    """The aggressive OCBF's -W gamma^2 on [0, 1]: gamma = 1, the upper bound, whose
    multiplier is positive (CasADi's convention) with stationarity exact."""
    spec = _spec()
    mpc = MPC.filter(spec, "ocbf-aggressive", 3)
    tr = mpc.transcription
    fo = FreeOptimum(free_optimum_function(tr, check_function(tr)), tr)
    p = tr.param_vector(np.array([4.0, 4.0, 0.0, 0.0]), np.zeros(2), np.array([[0, 0, 1.0]]))
    assert fo.holds(p)
    gammas = fo.w[tr.idx_v.ravel()]
    np.testing.assert_array_equal(gammas, 1.0)
    np.testing.assert_allclose(fo.lam_x[tr.idx_v.ravel()], 2 * forms.OCBF("aggressive").weight)
    assert fo.kkt[0] == 0.0


def test_free_optimum_off_runs_the_solver_at_every_step_and_the_actions_agree():
    """Same closed loop with and without the free optimum: the free steps are the ones where
    the solver returns (up to its tolerance) the same proposal."""
    logs = {}
    for free in (True, False):
        env = SafetyFilter(
            gym.make(DI, max_episode_steps=60), GOCBF, 8,
            settings=MPCSettings(free_optimum=free),
        )  # fmt: skip
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        log = []
        for _ in range(60):
            a = np.clip(rng.normal(0.0, 0.5, 2), -1, 1)
            _, _, term, trunc, info = env.step(a)
            log.append((env.controller.last_result.solution.backend, info["safety"]["applied"]))
            if term or trunc:
                break
        logs[free] = log
        if not free:
            assert env.controller.mpc.n_free == 0
    assert any(b == FREE_OPTIMUM for b, _ in logs[True])
    assert not any(b == FREE_OPTIMUM for b, _ in logs[False])
    assert len(logs[True]) == len(logs[False])
    for (_, a), (_, b) in zip(logs[True], logs[False], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-3)


def test_the_setting_is_a_bool():
    with pytest.raises(TypeError, match="free_optimum must be True or False"):
        MPCSettings(free_optimum="yes")


@pytest.mark.parametrize(("backend", "from_free"), [("fatrop-c", True), ("sqp-qrqp-c", False)])
def test_an_interior_point_starts_from_the_free_point_an_active_set_sqp_from_the_shift(
    backend, from_free
):
    """``Backend.free_start``: where the free point is not the answer (coasting into the
    obstacle), FATROP's solve starts from it; the active-set SQP keeps the shifted plan, whose
    multipliers it uses."""
    spec = _spec()
    mpc = MPC.filter(spec, GOCBF, 8, settings=MPCSettings(backend=backend))
    bp = np.array([[-2.0, -2.25, 1.5]])
    x0 = np.array([-2.0, -4.2, 0.0, 1.0])  # 1.95 m from the centre, heading for it
    first = mpc.solve(x0, np.zeros(2), bp)
    assert first.success and first.backend != FREE_OPTIMUM
    req = mpc.prepare(first.x[1], np.zeros(2), bp, warm_start=first)
    assert req.free is None
    assert np.array_equal(req.w0, mpc._free.w) is from_free
    assert np.array_equal(req.w0, mpc.shifted_guess(first)) is not from_free
    assert mpc.finish(req).success


def test_the_free_start_needs_linear_dynamics():
    """The unicycle's heading enters through cos and sin: FATROP keeps the shifted plan there
    (from the free point it left more of the swarm's steps to IPOPT)."""
    from ocbf_gym.envs.unicycle_swarm_v0 import UnicycleSwarmEnv

    swarm = UnicycleSwarmEnv(n_agents=2)
    fatrop = MPCSettings(backend="fatrop-c")
    unicycle = MPC.filter(swarm.control_spec(swarm.possible_agents[0]), "dcbf", 4, settings=fatrop)
    assert unicycle._free is not None and not unicycle._free_start
    assert MPC.filter(_spec(), GOCBF, 4, settings=fatrop)._free_start
