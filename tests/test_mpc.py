"""The MPC builder: LQR equivalence, form constraints along the horizon, failures as data."""

import pickle

import numpy as np
import pytest

from ocbf_gym import MPC, forms
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.mpc import DEFAULT_BACKEND, MPCSettings

OBSTACLE = np.array([[-2.0, -2.25, 1.5]])


@pytest.fixture(scope="module")
def spec():
    return DoubleIntegratorEnv().control_spec()


def finite_horizon_lqr_gain(A, B, Q, R, P, N):
    """K_0 of the backward Riccati recursion with terminal weight P (u_0 = -K_0 x_0)."""
    Pk = P
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ Pk @ B, B.T @ Pk @ A)
        Pk = Q + A.T @ Pk @ (A - B @ K)
    return K


@pytest.mark.parametrize("N", [1, 3, 8])
def test_unconstrained_mpc_is_lqr(N):
    spec = DoubleIntegratorEnv(obstacles=[]).control_spec()
    mpc = MPC(spec, "dc", N)
    x0 = np.array([0.03, -0.02, 0.01, 0.005])  # small enough that no bound is active
    sol = mpc.solve(x0, np.zeros(4), np.zeros((0, 3)))
    assert sol.success, sol.status
    sys, c = spec.system, spec.cost
    K = finite_horizon_lqr_gain(sys.A, sys.B, c.Q, c.R, c.P, N)
    np.testing.assert_allclose(sol.u0, -K @ x0, atol=1e-6)
    assert np.all(np.abs(sol.u) < 1)  # bounds inactive, as the comparison assumes


def test_far_obstacle_mpc_is_lqr(spec):
    """A CBF that is inactive changes nothing: the MPC equals LQR far from the obstacle."""
    mpc = MPC(spec, forms.DCBF(0.5), 8)
    x0 = np.array([0.03, -0.02, 0.01, 0.005])
    sol = mpc.solve(x0, np.zeros(4), [[-4.5, 4.5, 0.2]])
    K = finite_horizon_lqr_gain(
        spec.system.A, spec.system.B, spec.cost.Q, spec.cost.R, spec.cost.P, 8
    )
    np.testing.assert_allclose(sol.u0, -K @ x0, atol=1e-6)


ALL_FORMS = [
    forms.DC(),
    forms.DCBF(0.1),
    forms.DCBF(1.0),
    forms.GCBF(0.1, m=3),
    forms.ODCBF(0.3, weight=1e2),
    forms.OCBF("conservative", 1e3),
    forms.OCBF("aggressive", 1e2),
    forms.OCBF("target", 1e2, gamma0=0.5),
    forms.GOCBF(1.0, 1e2),
    forms.GOCBF(0.0, 1e2),
]

# the paper's start, and states near the obstacle moving toward it (feasible for every form)
STATES = [
    np.array([-5.0, -5.0, 0.0, 0.0]),
    np.array([-4.2, -3.4, 0.3, 0.5]),
    np.array([-3.2, -0.6, 0.3, -0.1]),
]


@pytest.mark.parametrize("form", ALL_FORMS, ids=repr)
def test_returned_solution_satisfies_the_forms_inequality(spec, form):
    mpc = MPC(spec, form, 8)
    lo, hi = form.variable_bounds
    for x0 in STATES:
        sol = mpc.solve(x0, np.zeros(4), OBSTACLE)
        assert sol.success, sol.status
        assert sol.x.shape == (9, 4) and sol.u.shape == (8, 2) and sol.h.shape == (1, 9)
        # the h values are those of the returned states
        np.testing.assert_allclose(
            sol.h[0], [spec.barrier(x, OBSTACLE[0]) for x in sol.x], rtol=1e-9, atol=1e-9
        )
        # the dynamics hold along the prediction
        for k in range(8):
            np.testing.assert_allclose(
                sol.x[k + 1], spec.system.step(sol.x[k], sol.u[k]), atol=1e-7
            )
        h = sol.h[0]
        for k in range(8):
            v = sol.v[0, k] if form.variable else None
            row = form.constraint(k, h[0], h[k], h[k + 1], v)
            if row is not None:
                assert row >= -1e-6, (k, row)
            if v is not None:
                assert lo - 1e-8 <= v <= hi + 1e-8
        assert np.all(np.abs(sol.u) <= 1 + 1e-8)
        assert np.all(np.abs(sol.x) <= 5 + 1e-8)
        assert sol.variable == form.variable
        if form.variable == "gamma":
            assert sol.gamma is sol.v and sol.S is None


def test_infeasible_problem_is_data_not_an_exception(spec):
    """Moving at 3 m/s at an obstacle 0.1 m away with |u| <= 1: no input avoids it."""
    mpc = MPC(spec, "dc", 1)
    sol = mpc.solve([-3.6, -2.25, 3.0, 0.0], np.zeros(4), OBSTACLE)
    assert not sol.success
    assert isinstance(sol.status, str) and sol.status
    assert sol.max_violation > 1e-6


def test_iteration_limit_is_reported(spec):
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=MPCSettings(solver_options={"ipopt.max_iter": 1}))
    sol = mpc.solve([-5.0, -5.0, 0.0, 0.0], np.zeros(4), OBSTACLE)
    assert not sol.success
    assert sol.status == "Maximum_Iterations_Exceeded"


def test_warm_start_gives_the_same_answer(spec):
    mpc = MPC(spec, forms.OCBF("conservative", 1e3), 8)
    x0 = np.array([-5.0, -5.0, 0.0, 0.0])
    first = mpc.solve(x0, np.zeros(4), OBSTACLE)
    x1 = spec.system.step(x0, first.u0)
    cold = mpc.solve(x1, np.zeros(4), OBSTACLE)
    warm = mpc.solve(x1, np.zeros(4), OBSTACLE, warm_start=first)
    assert warm.success and cold.success
    np.testing.assert_allclose(warm.u0, cold.u0, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"horizon": -3}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"horizon": 2, "form": forms.GCBF(0.1, m=3)}, "horizon >= m"),
        ({"backend": "matlab"}, "unknown backend"),
        ({"horizon": float("inf")}, "horizon"),
        ({"horizon": float("nan")}, "horizon"),
        ({"horizon": None}, "horizon"),
        ({"horizon": True}, "horizon"),
        ({"horizon": 10_000}, "horizon must be an integer <= 1000"),  # not a dense Hessian
        ({"backoff_max": -1}, "backoff_max"),
        ({"backoff_max": float("inf")}, "backoff_max"),
        ({"check_tol": float("inf")}, "check_tol"),  # would switch the check off
        ({"check_tol": "1e-6"}, "check_tol"),
        ({"kkt_tol": 0.0}, "kkt_tol"),
        ({"tail_weight": -1.0}, "tail_weight"),
        ({"codegen_changes": ("fast",)}, "codegen_changes"),
        # option typos are named at construction, not discovered inside a step
        ({"backend": "sqp-qrqp", "solver_options": {"max_itr": 5}}, "unknown option 'max_itr'"),
        (
            {"backend": "sqp-qrqp", "solver_options": {"ipopt.max_itr": 5}},
            "unknown IPOPT option 'max_itr'",
        ),
        ({"backend": "ipopt", "solver_options": {"ipopt.max_itr": 5}}, "unknown IPOPT option"),
        # an iteration cap CasADi accepts but that makes every fast solve fall back
        ({"backend": "sqp-qrqp", "solver_options": {"max_iter": -5}}, r"max_iter'\] must be"),
        ({"solver_options": {"qpsol_options": {"max_iter": 0}}}, "max_iter"),
        ({"solver_options": {"ipopt.tol": -1e-8}}, "ipopt.tol"),
        ({"solver_options": {"max_iter": 2.5}}, "max_iter"),
    ],
)
def test_bad_construction_raises(spec, kwargs, match):
    kwargs = {"form": "dcbf", "horizon": 8, **kwargs}
    form, horizon = kwargs.pop("form"), kwargs.pop("horizon")
    backend = kwargs.pop("backend", None)
    with pytest.raises(ValueError, match=match):
        MPC(spec, form, horizon, backend=backend, settings=MPCSettings(**kwargs))


def test_settings_pass_whole_and_backend_shorthand_does_not_contradict(spec):
    s = MPCSettings(backend="sqp-qrqp", check_tol=1e-7, solver_options={"max_iter": 7})
    mpc = MPC(spec, "dcbf", 2, settings=s)
    assert mpc.settings == s and mpc.backend == "sqp-qrqp"
    assert MPC(spec, "dcbf", 2, backend="ipopt").settings.backend == "ipopt"
    with pytest.raises(ValueError, match="contradicts settings"):
        MPC(spec, "dcbf", 2, settings=s, backend="ipopt")
    assert MPCSettings.from_dict(s.to_dict()) == s
    with pytest.raises(TypeError, match="settings must be an MPCSettings"):
        MPC(spec, "dcbf", 2, settings="fast")
    # IPOPT's own options without a backend ask for IPOPT
    assert MPCSettings(solver_options={"ipopt.tol": 1e-9}).resolved_backend == "ipopt"
    assert MPCSettings().resolved_backend == DEFAULT_BACKEND


def test_bad_solve_inputs_raise(spec):
    mpc = MPC(spec, "dcbf", 2)
    with pytest.raises(ValueError, match="x0"):
        mpc.solve([0.0, np.nan, 0, 0], None, OBSTACLE)
    with pytest.raises(ValueError, match="x0"):
        mpc.solve([0.0, 0.0], None, OBSTACLE)
    with pytest.raises(ValueError, match="barrier_params"):
        mpc.solve([0.0, 0, 0, 0], None, [[1.0, 2.0]])
    with pytest.raises(ValueError, match="warm_start must be a finite array"):
        mpc.solve([0.0, 0, 0, 0], None, OBSTACLE, warm_start=np.full(mpc.transcription.n_w, np.nan))
    sol = mpc.solve([-1.0, 0, 0, 0], None, OBSTACLE)
    for steps in (-1, 1.5, True):  # a negative shift would wrap around to the plan's end
        with pytest.raises(ValueError, match="steps must be an integer >= 0"):
            mpc.shifted_guess(sol, steps=steps)


def test_spec_and_brake_validate(spec):
    import dataclasses

    from ocbf_gym.spec import Brake

    with pytest.raises(ValueError, match="n_barriers"):
        dataclasses.replace(spec, n_barriers=True)
    assert type(dataclasses.replace(spec, n_barriers=1.0).n_barriers) is int
    for bad in ((), (2,), (2, 9), (2, 2)):  # the default () crashed inside a failed step
        with pytest.raises(ValueError, match="velocity_indices"):
            Brake(spec.system, bad)
    np.testing.assert_allclose(Brake(spec.system, (2, 3))(np.array([0, 0, 0.1, -0.1])), [-0.5, 0.5])
    for m in (float("inf"), float("nan"), 0, 1.5):
        with pytest.raises(ValueError, match="m must be an integer"):
            forms.GCBF(0.1, m)


def test_mpc_pickles(spec):
    mpc = MPC(spec, forms.GOCBF(1.0), 4)
    clone = pickle.loads(pickle.dumps(mpc))
    x0 = np.array([-4.0, -3.8, 0.6, 0.9])
    a = mpc.solve(x0, np.zeros(4), OBSTACLE)
    b = clone.solve(x0, np.zeros(4), OBSTACLE)
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-9)


def test_cold_retry_solves_a_failed_warm_start_again_from_the_cold_guess(spec):
    """cold_retry: a failed warm-started solve is solved again from initial_guess."""
    import dataclasses

    x0 = np.array([-5.0, -5.0, 0.0, 0.0])
    for cold_retry in (True, False):
        settings = MPCSettings(backend="ipopt", cold_retry=cold_retry)
        mpc = MPC(spec, forms.DCBF(0.1), 4, settings=settings)
        first = mpc.solve(x0, np.zeros(4), OBSTACLE)
        assert first.success
        calls, real = [], mpc.fallbacks.run

        def spy(p, w0, lam, backoff, attempt, counts, real=real, calls=calls):
            sol = real(p, w0, lam, backoff, attempt, counts)
            calls.append(w0.copy())
            if len(calls) == 1:  # the warm-started attempt "fails"
                return dataclasses.replace(sol, success=False, status="planted failure")
            return sol

        mpc.fallbacks.run = spy
        sol = mpc.solve(x0, np.zeros(4), OBSTACLE, warm_start=first)
        if cold_retry:
            assert len(calls) == 2 and sol.success
            np.testing.assert_allclose(calls[1], mpc.initial_guess(x0))
            np.testing.assert_allclose(sol.u0, first.u0, atol=1e-6)
        else:
            assert len(calls) == 1 and not sol.success and sol.status == "planted failure"
        calls.clear()
        cold = mpc.solve(x0, np.zeros(4), OBSTACLE)  # no warm start: nothing to retry
        assert len(calls) == 1 and not cold.success
    retry = MPC(spec, "dcbf", 2, settings=MPCSettings(cold_retry=True))
    assert pickle.loads(pickle.dumps(retry)).settings.cold_retry
    with pytest.raises(TypeError, match="cold_retry must be True or False"):
        MPCSettings(cold_retry="yes")


def test_a_generated_solve_that_stops_early_reports_the_guess(spec, monkeypatch):
    """Generated code that returns early (a nonzero return code) leaves its outputs as the
    previous call wrote them: the failed solve reports the guess with zero multipliers, so
    that the fallback chain's "was an answer feasible?" is about this problem."""
    mpc = MPC(spec, forms.DCBF(0.1), 8, backend="sqp-qrqp-c")
    if mpc.backend_impl != "generated":
        pytest.skip("no C compiler: the backend runs interpreted")
    first = mpc.solve(np.array([-5.0, -5.0, 0.0, 0.0]), np.zeros(4), OBSTACLE)
    assert first.success and first.fallback_backend is None
    fast = mpc._fast
    np.testing.assert_array_equal(fast.buffer.x, first.w)  # the outputs of that call
    monkeypatch.setattr(fast.buffer, "run", lambda: (False, "generated_failed", -1))
    guess = mpc.initial_guess(np.array([-3.0, -3.5, 0.2, 0.1]))
    assert not np.array_equal(guess, first.w)
    ok, status, _ = fast.run(guess)
    assert not ok and status == "generated_failed"
    np.testing.assert_array_equal(fast.buffer.x, guess)
    assert not fast.buffer.lam_x.any() and not fast.buffer.lam_g.any()
