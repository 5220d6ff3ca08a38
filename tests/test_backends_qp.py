"""The QP backends (:mod:`ocbf_gym.backends.qp`) and the default's rule (:mod:`~.auto`).

A problem that is a convex QP is solved as one QP; its answer must be the NLP path's (the SQP)
and IPOPT's: on Fig. 8's adaptive-cruise QPs and on a linear-barrier MPC of the double
integrator.  The rule of ``"auto"`` is checked on every problem class the package builds, and
the QP path's answers are bit-for-bit deterministic (a second run, a pickled copy).
"""

from __future__ import annotations

import pickle
import warnings

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import MPCController, backends, forms
from ocbf_gym.backends import auto, qp
from ocbf_gym.backends.sqp import RESCUE
from ocbf_gym.barriers import LinearBarrier
from ocbf_gym.controllers import clf_cbf_qp as acc
from ocbf_gym.mpc import MPC, REFERENCE_BACKEND, MPCSettings
from ocbf_gym.spec import ControlSpec, SliceDecoder

QP_BACKENDS = ("qp-qrqp", "qp-qrqp-c")


def _acc_states(n: int = 120) -> np.ndarray:
    """States of Fig. 8's odcbf loop from v0 = 30 m/s (IPOPT), every 10th step."""
    env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=30)
    ctrl = acc.make_controller(env, "odcbf")
    obs, _ = env.reset(seed=0)
    out = []
    for k in range(10 * n):
        if k % 10 == 0:
            out.append(obs.copy())
        obs, *_ = env.step(ctrl.predict(obs)[0])
    return np.array(out)


def _acc_mpc(name: str, backend: str) -> MPC:
    env = gym.make("ocbf_gym/AdaptiveCruise-v0")
    settings = MPCSettings(backend=backend, solver_options=acc.SOLVER_OPTIONS)
    return acc.make_controller(env, name, settings=settings).mpc


@pytest.mark.parametrize("name", ["cbf", "odcbf", "gocbf25"])
def test_acc_qp_path_equals_the_nlp_path_and_ipopt(name):
    """Each QP's answer from the QP solver equals the generated SQP's (the NLP path, where it
    answers itself) and IPOPT's.

    The QP and the SQP (which takes one QP step on a QP) both stop at an exact active-set
    solution: forces agree to 1e-9 of the input range, every variable to 1e-7, costs to 1e-10
    relative.  IPOPT stops at a relative optimality error of 1e-8 with its bounds relaxed by
    1e-8: on a cost J of O(1), a variable of unit curvature (the CLF slack) is free by
    sqrt(1e-8 J) ~ 1e-4, and the relaxation lowers IPOPT's cost by up to its multipliers times
    the relaxed amounts (:func:`_relaxation_cost`); the force agrees to 1e-6 of its range.
    Every answer must be the solver's own (no fallback) where IPOPT finds the QP feasible."""
    states = _acc_states()
    mpcs = {b: _acc_mpc(name, b) for b in (*QP_BACKENDS, "sqp-qrqp-c", REFERENCE_BACKEND)}
    assert mpcs["qp-qrqp-c"].backend_impl == "generated"
    system = mpcs["qp-qrqp"].spec.system
    u_range = float(system.u_ub[0] - system.u_lb[0])
    for obs in states:
        inp = mpcs["qp-qrqp"].spec.decoder.decode(obs, 1)
        for m in mpcs.values():
            m.reset()  # independent QPs: no backoff carried from an infeasible one
        sols = {b: m.solve(inp.x0, inp.x_ref, inp.barrier_params) for b, m in mpcs.items()}
        nlp, ref = sols["sqp-qrqp-c"], sols[REFERENCE_BACKEND]
        if not ref.success:
            continue
        for b in QP_BACKENDS:
            s = sols[b]
            assert s.success and s.fallback_backend is None, (b, obs, s.status)
            if nlp.fallback_backend is not None:
                continue  # the SQP's answer was rejected: the point is IPOPT's
            assert abs(s.u0[0] - nlp.u0[0]) <= 1e-9 * u_range, (b, obs, s.u0, nlp.u0)
            np.testing.assert_allclose(s.w, nlp.w, atol=1e-7, rtol=1e-9)
            assert abs(s.cost - nlp.cost) <= 1e-10 * (1 + abs(nlp.cost)), (b, s.cost, nlp.cost)
        for b in (*QP_BACKENDS, "sqp-qrqp-c"):
            s = sols[b]
            assert abs(s.u0[0] - ref.u0[0]) <= 1e-6 * u_range, (b, obs, s.u0, ref.u0)
            np.testing.assert_allclose(s.v, ref.v, atol=1e-6, rtol=1e-6)
            np.testing.assert_allclose(s.extra["delta"], ref.extra["delta"], atol=1e-4)
            slack = 1e-6 * (1 + abs(ref.cost)) + _relaxation_cost(ref, mpcs[b].transcription)
            assert abs(s.cost - ref.cost) <= slack, (b, s.cost, ref.cost)


def _relaxation_cost(sol, tr) -> float:
    """How much IPOPT's bound relaxation (1e-8 max(1, |bound|) per bound) can lower its cost,
    to first order: sum over bounds and rows of |multiplier| times the relaxation."""
    total = 0.0
    for lam, lo, hi in ((sol.lam_x, tr.lbw, tr.ubw), (sol.lam_g, tr.lbg, tr.ubg)):
        bound = np.where(lam < 0, lo, hi)
        scale = np.where(np.isfinite(bound), np.maximum(1.0, np.abs(bound)), 0.0)
        total += float(np.sum(np.abs(lam) * scale))
    return 1e-8 * total


def _linear_spec() -> ControlSpec:
    """Sec. 5.1's double integrator with a wall p_x + p_y <= 1 (h = 1 - p_x - p_y)."""
    env = gym.make("ocbf_gym/DoubleIntegrator-v0")
    spec = env.unwrapped.control_spec()
    return ControlSpec(
        system=spec.system,
        barrier=LinearBarrier([-1.0, -1.0, 0.0, 0.0], 1.0),
        n_barriers=1,
        cost=spec.cost,
        decoder=SliceDecoder(n_x=4, reference_indices=(0, 1), n_barriers=1, n_params=0),
        backup=spec.backup,
    )


def _linear_loop(backend: str, form, steps: int = 40):
    spec = _linear_spec()
    ctrl = MPCController(spec, 8, form, backend=backend)
    x, goal = np.array([-2.0, -1.5, 0.0, 0.0]), np.array([2.0, 2.0])
    xs, sols = [x], []
    for _ in range(steps):
        u, _ = ctrl.predict(np.concatenate([x, goal]))
        sols.append(ctrl.last_solution)
        x = spec.system.step(x, u)
        xs.append(x)
    return np.array(xs), sols, ctrl


@pytest.mark.parametrize("form", [forms.DCBF(0.1), forms.GOCBF(0.5, 1e2)], ids=["dcbf", "gocbf"])
def test_linear_barrier_mpc_is_solved_as_a_qp_with_the_nlp_answer(form):
    """A linear system with a linear barrier is a QP: the default solves it with the QP
    backend, and its closed loop equals the SQP's and IPOPT's (the tests' 1e-4 of Sec. 5.1).
    Every step succeeds, most with the QP solver's own answer (qrqp can stop at a degenerate
    vertex near the wall, where the reference answers: at most a third of the steps)."""
    xs_ref, _, _ = _linear_loop(REFERENCE_BACKEND, form)
    for backend in ("auto", *QP_BACKENDS, "sqp-qrqp"):
        xs, sols, ctrl = _linear_loop(backend, form)
        if backend == "auto":
            assert ctrl.mpc.backend == "qp-qrqp-c"
        assert all(s.success for s in sols), backend
        assert sum(s.fallback_backend is not None for s in sols) <= len(sols) / 3, backend
        assert np.max(np.abs(xs - xs_ref)) <= 1e-4, backend
    assert np.max(xs_ref[:, 0] + xs_ref[:, 1]) <= 1.0 + 1e-6  # the wall holds


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_qp_path_is_deterministic_and_pickles(backend):
    """The same inputs give the same bits: a second MPC, and a pickled copy, of the QP."""
    a = _linear_loop(backend, forms.DCBF(0.1), steps=15)
    b = _linear_loop(backend, forms.DCBF(0.1), steps=15)
    np.testing.assert_array_equal(a[0], b[0])
    mpc = a[2].mpc
    clone = pickle.loads(pickle.dumps(mpc))
    assert clone.backend == mpc.backend and clone.backend_impl == mpc.backend_impl
    x0, ref = np.array([-1.0, -0.5, 0.3, 0.0]), np.array([2.0, 2.0, 0.0, 0.0])
    s1, s2 = mpc.solve(x0, ref, None), clone.solve(x0, ref, None)
    np.testing.assert_array_equal(s1.w, s2.w)
    np.testing.assert_array_equal(s1.lam_g, s2.lam_g)


def test_qp_form_rule():
    """Affine rows and a constant PSD Hessian make a QP; anything else does not."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)

    def nlp(f, g):
        return {"x": x, "p": p, "f": f, "g": g}

    assert qp.qp_form(nlp((x[0] - p[0]) ** 2 + x[1] ** 2, p[1] * x[0] + x[1])) is not None
    assert qp.qp_form(nlp(x[0] ** 2, x[0] * x[1])) is None  # bilinear row
    assert qp.qp_form(nlp(x[0] ** 4, x[0])) is None  # Hessian depends on x
    assert qp.qp_form(nlp(p[0] * x[0] ** 2, x[0])) is None  # ... or on p
    assert qp.qp_form(nlp(x[0] ** 2 - x[1] ** 2, x[0])) is None  # indefinite
    assert qp.qp_form(nlp(x[0], x[0] + x[1])) is not None  # an LP is a QP with H = 0


def test_a_qp_backend_on_an_nlp_uses_the_reference_every_step():
    spec = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    with pytest.warns(RuntimeWarning, match="cannot solve this problem"):
        mpc = MPC(spec, forms.DCBF(0.1), 4, backend="qp-qrqp")
    assert mpc.backend_impl == "unsupported"
    obs, _ = gym.make("ocbf_gym/DoubleIntegrator-v0").reset(seed=0)
    inp = spec.decoder.decode(obs, 4)
    sol = mpc.solve(inp.x0, inp.x_ref, inp.barrier_params)
    assert sol.success and sol.backend == REFERENCE_BACKEND


def test_auto_rule_on_the_package_problems():
    """QP -> qp-qrqp-c, linear dynamics and polynomial rows -> sqp-qrqp-c, else fatrop-c."""

    def chosen(spec, form, horizon=8):
        tr = MPC(spec, form, horizon, backend=REFERENCE_BACKEND).transcription
        return auto.choose(tr.nlp, tr.structure)

    di = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    crowd = gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=5).unwrapped.control_spec()
    cruise = _acc_mpc("odcbf", REFERENCE_BACKEND).transcription
    assert chosen(di, forms.DCBF(0.1)) == "sqp-qrqp-c"  # circle barrier: not a QP
    assert chosen(_linear_spec(), forms.DCBF(0.1)) == "qp-qrqp-c"
    # the aggressive OCBF's -W gamma^2 makes the cost concave: not a (convex) QP
    assert chosen(_linear_spec(), forms.OCBF("aggressive", 1e2)) == "sqp-qrqp-c"
    # the OCBF row (1 - gamma_k) h(x_k) is bilinear in gamma_k and x_k beyond the first stage
    assert chosen(_linear_spec(), forms.OCBF("conservative", 1e2)) == "sqp-qrqp-c"
    assert chosen(crowd, forms.GOCBF(0.05, 1e4)) == "fatrop-c"
    # the certified filter's terminal rows on the DI (a separating line: cos, sin, sqrt)
    ipopt = MPCSettings(backend="ipopt")
    certified = MPC.filter(di, forms.DCBF(0.1), 1, terminal=di.certificate, settings=ipopt)
    tr = certified.transcription
    assert auto.linear_dynamics(tr.nlp, tr.structure) and not auto.polynomial_rows(tr.nlp)
    assert auto.choose(tr.nlp, tr.structure) == "fatrop-c"
    assert auto.polynomial_rows(MPC(di, forms.OCBF("conservative", 1e2), 8).transcription.nlp)
    assert auto.choose(cruise.nlp, cruise.structure) == "qp-qrqp-c"
    assert backends.resolve("auto", cruise.nlp, cruise.structure).name == "qp-qrqp-c"
    assert backends.resolve("ipopt", cruise.nlp, cruise.structure).name == "ipopt"


def test_fatrop_skips_the_zero_multiplier_retry_and_pickles():
    """FATROP ignores initial multipliers, so a rejected warm solve is not repeated from zero
    multipliers (it would give the same point); a pickled copy gives the same bits."""
    env = gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=10)
    spec = env.unwrapped.control_spec()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mpc = MPC(spec, forms.GOCBF(0.05, 1e4), 8)
    assert mpc.backend == "fatrop-c" and not mpc._fast.dual_warm_start
    obs, _ = env.reset(seed=0)
    inp = spec.decoder.decode(obs, 8)
    first = mpc.solve(inp.x0, inp.x_ref, inp.barrier_params)
    runs = []
    real = mpc._fast.run
    mpc._fast.run = lambda w0: runs.append(1) or (False, "planted", -1)
    mpc.solve(inp.x0, inp.x_ref, inp.barrier_params, warm_start=first)
    assert len(runs) == 1  # no retry from zero multipliers
    mpc._fast.run = real
    mpc.reset()  # forget the planted rejection's backoff
    clone = pickle.loads(pickle.dumps(mpc))
    a = mpc.solve(inp.x0, inp.x_ref, inp.barrier_params)
    b = clone.solve(inp.x0, inp.x_ref, inp.barrier_params)
    assert a.success and a.fallback_backend is None
    np.testing.assert_array_equal(a.w, b.w)
    np.testing.assert_array_equal(a.w, first.w)


def test_fatrop_crossover_finishes_what_fatrop_left_short():
    """FATROP capped at 3 iterations stops short of the check on the warm-started steps; the
    crossover (the generated SQP, two iterations from its answer and active multipliers) then
    answers, IPOPT's point to the tests' 1e-4, and no solve goes to the reference.  The cold
    first step is not that close to converged: the crossover's two iterations do not finish
    it, and a rescue does."""
    env = gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=10)
    spec = env.unwrapped.control_spec()
    form = forms.GOCBF(0.05, 1e4)
    settings = MPCSettings(backend="fatrop-c", solver_options={"fatrop": {"max_iter": 3}})
    mpc = MPC(spec, form, 8, settings=settings)
    ref = MPC(spec, form, 8, backend=REFERENCE_BACKEND)
    obs, _ = env.reset(seed=0)
    sol = sol_ref = None
    by = []
    for _ in range(5):
        inp = spec.decoder.decode(obs, 8)
        sol = mpc.solve(inp.x0, inp.x_ref, inp.barrier_params, warm_start=sol)
        sol_ref = ref.solve(inp.x0, inp.x_ref, inp.barrier_params, warm_start=sol_ref)
        assert sol.success and sol.fallback_backend != REFERENCE_BACKEND
        assert np.max(np.abs(sol.x - sol_ref.x)) <= 1e-4
        by.append(sol.backend)
        obs, *_ = env.step(sol.u0)
    assert by[0] in RESCUE
    assert mpc.fallbacks.crossover.name == "sqp-qrqp-c"  # nonlinear dynamics: the exact-Hessian SQP
    assert by[1] == "sqp-qrqp-c" and set(by[1:]) <= {"sqp-qrqp-c", "fatrop-c"}
    assert mpc.n_backend_fallbacks == mpc.n_rescues == 1


def test_fatrop_crossover_starts_only_from_an_answer_close_to_a_kkt_point():
    """The crossover's Newton steps need a point close to a KKT point: from a rejected FATROP
    answer that is feasible but far from optimal (the plan of zero inputs) it is not run; from
    one a hair away from the solution it is, and it answers."""
    env = gym.make("ocbf_gym/DoubleIntegrator-v0")
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, settings=MPCSettings(backend="fatrop-c"))
    inp = spec.decoder.decode(env.reset(seed=0)[0], 8)
    args = (inp.x0, inp.x_ref, inp.barrier_params)
    good = mpc.solve(*args)
    assert good.success and good.backend == "fatrop-c"
    far = mpc.rollout_guess(inp.x0, lambda x: np.zeros(2), inp.barrier_params)
    cross = mpc.fallbacks.crossover
    assert cross.name == "sqp-qrqp-convex-c"  # linear dynamics (Backend.crossover_linear)
    starts = []
    start_from = cross.start_from
    cross.start_from = lambda src, tol: starts.append(1) or start_from(src, tol)
    buf = mpc._fast.buffer
    for point in (far, good.w):

        def run(w0, point=point):
            buf.x[:] = point
            return False, "planted", -1

        mpc._fast.run = run
        mpc.reset()
        sol = mpc.solve(*args)
        assert sol.success
        if point is far:
            mpc._fast.check.eval(far, buf.p, buf.lam_x, buf.lam_g)
            assert mpc._fast.check.viol[0] <= 1e-6  # feasible, but far from optimal
            assert mpc._fast.check.kkt[0] > backends.fatrop.CROSSOVER_KKT
            assert not starts and sol.backend != cross.name
        else:
            assert starts and sol.backend == cross.name


def _certified_gocbf():
    """The certified DI filter, GOCBF N = 8 (linear dynamics, a separating line's rows), and
    the request of its first step from the default start."""
    env = gym.make("ocbf_gym/DoubleIntegrator-v0")
    spec = env.unwrapped.control_spec()
    inp = spec.decoder.decode(env.reset(seed=0)[0], 8)

    def make(**settings):
        return MPC.filter(
            spec, forms.GOCBF(1.0, 1e2), 8, terminal=spec.certificate,
            settings=MPCSettings(**settings),
        )  # fmt: skip

    return make, (inp.x0, np.array([1.0, 0.0]), inp.barrier_params)


def test_the_second_backend_answers_a_rejected_first_from_the_guess():
    """sqp-convex-fatrop-c: where the convexified SQP's answer is rejected, FATROP solves from
    the same guess (not the SQP again from zero multipliers) and its answer is FATROP's own, bit
    for bit (the same compiled solver as backend="fatrop-c"), with its inactive multipliers
    zeroed for the next step's active-set warm start."""
    make, args = _certified_gocbf()
    # fatrop-c alone starts from the free point (Backend.free_start); without the free
    # optimum it starts from the guess the second solver gets
    mpc = make(backend="sqp-convex-fatrop-c")
    ref = make(backend="fatrop-c", free_optimum=False)
    assert mpc.backend == "sqp-convex-fatrop-c" and mpc.fallbacks.second.name == "fatrop-c"
    calls = []
    real = mpc._fast.run
    mpc._fast.run = lambda w0: calls.append(1) or (real(w0)[0] and False, "planted", -1)
    sol, expected = mpc.solve(*args), ref.solve(*args)
    assert calls == [1]  # no retry of the first solver
    assert sol.success and sol.backend == "fatrop-c" and sol.fallback_backend is None
    np.testing.assert_array_equal(sol.w, expected.w)
    inactive = np.abs(sol.lam_g) == 0
    assert inactive.any() and np.count_nonzero(expected.lam_g[inactive]) > 0


def test_the_crossover_starts_from_the_second_backends_answer():
    """A rejected FATROP answer close to a KKT point is continued by the convexified SQP (the
    crossover) from FATROP's point, which answers."""
    make, args = _certified_gocbf()
    mpc = make(backend="sqp-convex-fatrop-c")
    mpc._fast.run = lambda w0: (False, "planted", -1)
    second, cross = mpc.fallbacks.second, mpc.fallbacks.crossover
    real = second.run
    second.run = lambda w0: (real(w0)[0] and False, "planted", -1)  # the point stays FATROP's
    sources = []
    start_from = cross.start_from
    cross.start_from = lambda src, tol: sources.append(src) or start_from(src, tol)
    sol = mpc.solve(*args)
    assert sources == [second]
    assert sol.success and sol.backend == cross.name == "sqp-convex-fatrop-c"


def test_a_rejected_first_solver_is_skipped_for_a_doubling_run_of_solves():
    """After the first solver's answer is rejected, the next 1, 2, 4, ... solves start with the
    second (the first is not run: the batch and the step kernel see ``wants_fast`` False),
    until the first, tried again, is accepted; ``reset`` forgets the run."""
    make, args = _certified_gocbf()
    mpc = make(backend="sqp-convex-fatrop-c")
    tried = []
    real = mpc._fast.run

    def failing(w0):
        tried.append(n)
        return real(w0)[0] and False, "planted", -1

    mpc._fast.run = failing
    sol = None
    for n in range(11):
        sol = mpc.solve(*args, warm_start=sol)
        assert sol.success and sol.backend in ("fatrop-c", "sqp-convex-fatrop-c")
        assert mpc.wants_fast() == (n + 1 in (2, 5, 10))
    assert tried == [0, 2, 5, 10]
    mpc.reset()
    assert mpc.wants_fast() and mpc.backoff.pilot_run == 0
    mpc._fast.run = real
    mpc.solve(*args)
    mpc._fast.run = failing
    n = 11
    mpc.solve(*args)
    assert mpc.backoff.pilot_left == 1  # an accepted first answer ended the run: it starts at 1
