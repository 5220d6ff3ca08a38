"""Every solver backend against the IPOPT reference, and the automatic fallback.

Closed loops are those of Sec. 5.1: ``DoubleIntegrator-v0`` (no goal termination), the paper's
start, ``MPCController.from_env`` with the backend under test, warm-started.  A fast backend
must give the reference's trajectory within 1e-4 with every solve successful (its own answer
or, counted, the reference's after a rejected one).  Nothing here is timed: speed is measured
by ``benchmarks/solve_time.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import MPCController, backends, forms
from ocbf_gym.barriers import CircleObstacle
from ocbf_gym.mpc import BACKENDS, DEFAULT_BACKEND, MPC, REFERENCE_BACKEND, MPCSettings
from ocbf_gym.objectives import StageTerm
from ocbf_gym.spec import ControlSpec, QuadraticCost, SliceDecoder
from ocbf_gym.systems import Unicycle

FAST = tuple(b for b in BACKENDS if b != REFERENCE_BACKEND)
TOL = 1e-4

W_SWEEP = (1e2, 1e3, 1e4, 1e5)
# (label, form, horizon, steps): the comparisons of Sec. 5.1 (Figs. 1-6).  The three forms of
# the speed table run the full 100 steps; the rest 30 steps (the obstacle is passed by
# step ~22 in every case; the rest is the approach to the goal).
CASES = [
    ("dcbf-0.1", forms.DCBF(0.1), 8, 100),
    ("ocbf-cons-1e3", forms.OCBF("conservative", 1e3), 8, 100),
    ("gocbf-s1", forms.GOCBF(1.0, 1e2), 8, 100),
    ("dcbf-0.01", forms.DCBF(0.01), 8, 30),
    ("dcbf-0.9", forms.DCBF(0.9), 8, 30),
    ("dcbf-1.0", forms.DCBF(1.0), 8, 30),
    *[(f"ocbf-cons-{w:.0e}", forms.OCBF("conservative", w), 8, 30) for w in (1e2, 1e4, 1e5)],
    *[(f"ocbf-aggr-{w:.0e}", forms.OCBF("aggressive", w), 8, 30) for w in W_SWEEP],
    ("ocbf-target-0.5", forms.OCBF("target", 1e2, gamma0=0.5), 8, 30),
    ("odcbf-0.3", forms.ODCBF(0.3, 1e2), 8, 30),
    ("odcbf-0.8", forms.ODCBF(0.8, 1e2), 8, 30),
    ("ocbf-target-0.3", forms.OCBF("target", 1e2, gamma0=0.3), 8, 30),
    ("ocbf-target-0.8", forms.OCBF("target", 1e2, gamma0=0.8), 8, 30),
    *[(f"gocbf-s{s:g}", forms.GOCBF(s, 1e2), 8, 30) for s in (0.0, 2.0)],
    ("dc", forms.DC(), 8, 30),
    ("dcbf-0.1-N2", forms.DCBF(0.1), 2, 30),
    ("dcbf-0.01-N2", forms.DCBF(0.01), 2, 30),
    *[
        (f"ocbf-cons-{w:.0e}-N2", forms.OCBF("conservative", w), 2, 30)
        for w in (1e2, 1e3, 1e4, 1e5)
    ],
]


def _env():
    return gym.make("ocbf_gym/DoubleIntegrator-v0", terminate_on_goal=False)


def closed_loop(backend: str, form, horizon: int, steps: int, **kw):
    """States (steps+1, 4), per-step success flags and fallbacks of one closed loop."""
    env = _env()
    settings = MPCSettings(backend=backend, **kw)
    ctrl = MPCController.from_env(env, horizon=horizon, form=form, settings=settings)
    obs, _ = env.reset(seed=0)
    xs, ok, fb = [obs[:4].copy()], [], []
    for _ in range(steps):
        action, _ = ctrl.predict(obs)
        sol = ctrl.last_solution
        ok.append(sol.success)
        fb.append(sol.fallback_backend is not None)
        obs, *_ = env.step(action)
        xs.append(obs[:4].copy())
    return np.array(xs), np.array(ok), np.array(fb), ctrl


_REF: dict[tuple, tuple] = {}


def reference(label, form, horizon, steps):
    """The IPOPT closed loop of a case (computed once per test session)."""
    key = (label, steps)
    if key not in _REF:
        _REF[key] = closed_loop(REFERENCE_BACKEND, form, horizon, steps)
    return _REF[key]


# The generated backend compiles one C solver per case (seconds each with gcc -O2), so it runs
# a representative subset: every form family, the concave aggressive cost, N = 2.  "sqp-qrqp",
# the same SQP interpreted (without the source changes), runs every case.
GENERATED_SUBSET = (
    "dcbf-0.1",
    "ocbf-cons-1e3",
    "gocbf-s1",
    "ocbf-aggr-1e+03",
    "odcbf-0.3",
    "ocbf-cons-1e+03-N2",
)


def _takes(backend: str, spec) -> bool:
    """Whether ``backend`` solves this problem class itself (a QP backend does not take an NLP:
    the MPC warns and uses the reference, which the QP tests cover)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return MPC(spec, forms.DCBF(0.1), 8, backend=backend).backend_impl != "unsupported"


def _compiles(backend: str) -> bool:
    """Whether ``backend`` (or the one the default's rule names for the DI) is generated code."""
    return backends.get(backend).generated or backends.get(backend).dispatch is not None


@pytest.mark.parametrize("backend", FAST)
def test_backend_matches_reference_on_section_5_1(backend):
    if not _takes(backend, _env().unwrapped.control_spec()):
        pytest.skip(f"{backend} does not take the DI's nonlinear (circle) barrier rows")
    bad = []
    cases = CASES
    if _compiles(backend):
        cases = [c for c in CASES if c[0] in GENERATED_SUBSET]
        assert len(cases) == len(GENERATED_SUBSET)
    for label, form, horizon, steps in cases:
        xs_ref, ok_ref, _, _ = reference(label, form, horizon, steps)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            xs, ok, fb, _ = closed_loop(backend, form, horizon, steps)
        dev = float(np.max(np.abs(xs - xs_ref)))
        # At N = 2 (Fig. 2) the problem sits at the edge of infeasibility, where IPOPT's own
        # success flips with 1e-8 changes of its warm start (a fallback starts IPOPT from the
        # fast backend's previous point, not from IPOPT's): there only the trajectory must
        # match.  At N = 8 the success flags must match too.
        flags_differ = horizon > 2 and not np.array_equal(ok, ok_ref)
        if dev > TOL or flags_differ:
            bad.append((label, dev, int((~ok).sum()), int((~ok_ref).sum()), int(fb.sum())))
    what = "(case, max deviation, failures, reference failures, fallbacks)"
    assert not bad, f"{backend}: {what} {bad}"


def test_default_backend_is_fast_and_answers_itself():
    """The default is a fast backend whose own answers are accepted on the issue's forms."""
    assert DEFAULT_BACKEND in FAST
    for label, form, horizon, steps in CASES[:3]:
        xs_ref, _, _, _ = reference(label, form, horizon, steps)
        xs, ok, fb, ctrl = closed_loop(DEFAULT_BACKEND, form, horizon, steps)
        assert ok.all(), label
        assert np.max(np.abs(xs - xs_ref)) <= TOL, label
        assert fb.sum() <= 0.05 * steps, f"{label}: {fb.sum()} fallbacks in {steps} steps"
        assert ctrl.mpc.n_backend_fallbacks == fb.sum()


@pytest.mark.parametrize("backend", ["sqp-qrqp", "sqp-qrqp-c"])
def test_forced_failure_falls_back_to_reference(backend):
    """max_iter = 1 cannot converge from a cold start: every such step must fall back (to IPOPT
    here, the rescues off: tests/test_rescue.py covers them)."""
    env = _env()
    spec = env.unwrapped.control_spec()
    form = forms.OCBF("conservative", 1e3)
    settings = MPCSettings(backend=backend, solver_options={"max_iter": 1}, rescue=False)
    fast = MPC(spec, form, 8, settings=settings)
    ref = MPC(spec, form, 8, backend=REFERENCE_BACKEND)
    obs, _ = env.reset(seed=0)
    inputs = spec.decoder.decode(obs, 8)
    a = fast.solve(inputs.x0, inputs.x_ref, inputs.barrier_params)
    b = ref.solve(inputs.x0, inputs.x_ref, inputs.barrier_params)
    assert a.success and b.success
    assert a.fallback_backend == REFERENCE_BACKEND and a.backend == REFERENCE_BACKEND
    assert a.primary_status is not None
    assert fast.n_backend_fallbacks == 1
    np.testing.assert_allclose(a.w, b.w, atol=1e-10)
    # and the closed loop stays the reference's
    xs_ref, _, _, _ = reference(*CASES[1][:3], 20)
    xs, ok, fb, _ = closed_loop(backend, form, 8, 20, solver_options={"max_iter": 1}, rescue=False)
    assert ok.all() and fb.any()
    assert np.max(np.abs(xs - xs_ref[:21])) <= TOL


class _SoftSpeedCap(StageTerm):
    """A stage term with a slack: |v_x(k+1)| <= 0.5 + e_k, e_k >= 0, cost 10 e_k^2."""

    n_var = 1
    var_bounds = (0.0, np.inf)
    name = "cap"

    def rows(self, k, x, u, x_next, v, ref):
        return [(0.5 + v[0] - x_next[2], 0.0, np.inf), (0.5 + v[0] + x_next[2], 0.0, np.inf)]

    def cost(self, k, v):
        return 10.0 * v[0] ** 2


def _unicycle_spec() -> ControlSpec:
    sysm = Unicycle(dt=0.1, v_bounds=(0.0, 0.5), omega_bounds=(-1.0, 1.0))
    return ControlSpec(
        system=sysm,
        barrier=CircleObstacle((0, 1)),
        n_barriers=1,
        cost=QuadraticCost(Q=np.diag([1.0, 1.0, 0.0]), R=0.1 * np.eye(2), P=np.diag([10, 10, 0])),
        decoder=SliceDecoder(n_x=3, reference_indices=(0, 1), n_barriers=1, n_params=3),
    )


@pytest.mark.parametrize("backend", FAST)
def test_stage_terms_gcbf_and_nonlinear_dynamics(backend):
    """Stage terms with slacks, a form with rows at one stage only (GCBF), unicycle dynamics."""
    env = _env()
    spec = env.unwrapped.control_spec()
    obs, _ = env.reset(seed=0)
    di = spec.decoder.decode(obs, 8)
    uspec = _unicycle_spec()
    x_u = np.array([-2.0, -0.1, 0.0])
    bp_u = np.array([[0.0, 0.0, 0.5]])
    problems = [
        (spec, forms.DCBF(0.1), (_SoftSpeedCap(),), di.x0, di.x_ref, di.barrier_params),
        (spec, forms.GCBF(0.1, m=3), (), di.x0, di.x_ref, di.barrier_params),
        (uspec, forms.OCBF("conservative", 1e2), (), x_u, np.array([2.0, 0, 0]), bp_u),
        (uspec, forms.DCBF(0.2), (), x_u, np.array([2.0, 0, 0]), bp_u),
    ]
    if not _takes(backend, spec):
        pytest.skip(f"{backend} does not take nonlinear barrier rows")
    for sp, form, terms, x0, ref, bp in problems:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fast = MPC(sp, form, 8, backend=backend, stage_terms=terms)
            assert fast.backend_impl in ("interpreted", "generated")
            a = fast.solve(x0, ref, bp)
            a2 = fast.solve(x0, ref, bp, warm_start=a)
        b = MPC(sp, form, 8, backend=REFERENCE_BACKEND, stage_terms=terms).solve(x0, ref, bp)
        assert a.success and a2.success and b.success, (form, a.status, a2.status)
        assert np.max(np.abs(a.x - b.x)) <= TOL, (form, backend)
        assert np.max(np.abs(a2.x - b.x)) <= TOL, (form, backend)
        for name in b.extra:
            assert np.max(np.abs(a.extra[name] - b.extra[name])) <= TOL


@pytest.mark.parametrize("backend", ["sqp-qrqp", "sqp-qrqp-c"])
def test_fast_mpc_pickles(backend):
    env = _env()
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.GOCBF(1.0, 1e2), 8, backend=backend)
    clone = pickle.loads(pickle.dumps(mpc))
    assert clone.backend_impl == mpc.backend_impl
    obs, _ = env.reset(seed=0)
    inputs = spec.decoder.decode(obs, 8)
    a = mpc.solve(inputs.x0, inputs.x_ref, inputs.barrier_params)
    b = clone.solve(inputs.x0, inputs.x_ref, inputs.barrier_params)
    assert clone.backend == backend and a.success and b.success
    np.testing.assert_array_equal(a.w, b.w)  # the same implementation: the same bits


def test_unknown_backend_rejected():
    spec = _env().unwrapped.control_spec()
    with pytest.raises(ValueError, match="unknown backend"):
        MPC(spec, "dcbf", 8, backend="nope")


def test_backoff_sends_runs_of_solves_straight_to_the_reference():
    """After a rejection the next 1, 2, 4, ... solves skip the fast backend (<= backoff_max)."""
    from ocbf_gym.mpc import SKIPPED

    env = _env()
    spec = env.unwrapped.control_spec()
    form = forms.DCBF(0.1)
    with pytest.raises(ValueError, match="backoff_max"):
        MPCSettings(backend="sqp-qrqp", backoff_max=-1)
    # a planted fast backend that always fails: every fast attempt is rejected (the rescues off:
    # a rescued step extends no backoff, tests/test_rescue.py)
    ctrl = MPCController(spec, 8, form, settings=MPCSettings(backend="sqp-qrqp", rescue=False))
    ctrl.mpc._fast.run = lambda w0: (False, "planted failure", -1)
    ref = MPCController(spec, 8, form, backend=REFERENCE_BACKEND)
    obs, _ = env.reset(seed=0)
    kinds, xs, xs_ref = [], [], []
    obs_ref = obs.copy()
    env_ref = _env()
    env_ref.reset(seed=0)
    for _ in range(20):
        a, _ = ctrl.predict(obs)
        sol = ctrl.last_solution
        assert sol.success and sol.fallback_backend == REFERENCE_BACKEND
        kinds.append("s" if sol.primary_status == SKIPPED else "r")
        obs, *_ = env.step(a)
        b, _ = ref.predict(obs_ref)
        obs_ref, *_ = env_ref.step(b)
        xs.append(obs[:4].copy())
        xs_ref.append(obs_ref[:4].copy())
    assert "".join(kinds) == "rs" + "rss" + "rssss" + "rssssssss" + "r"
    assert ctrl.mpc.n_backend_fallbacks == 5 and ctrl.mpc.n_backend_skips == 15
    assert np.max(np.abs(np.array(xs) - np.array(xs_ref))) <= TOL  # IPOPT's loop throughout
    # a new episode starts with the fast backend again
    ctrl.reset()
    ctrl.predict(env.reset(seed=0)[0])
    assert ctrl.last_solution.primary_status != SKIPPED
    # backoff_max = 0: every solve tries the fast backend first
    off = MPCController(
        spec, 8, form, settings=MPCSettings(backend="sqp-qrqp", backoff_max=0, rescue=False)
    )
    off.mpc._fast.run = lambda w0: (False, "planted failure", -1)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(off.predict(obs)[0])
    assert off.mpc.n_backend_fallbacks == 3 and off.mpc.n_backend_skips == 0


def test_backoff_resets_on_an_accepted_fast_answer():
    """One hard step does not cost the following easy ones more than one skip."""
    env = _env()
    spec = env.unwrapped.control_spec()
    mpc = MPC(spec, forms.DCBF(0.1), 8, backend="sqp-qrqp")
    obs, _ = env.reset(seed=0)
    inputs = spec.decoder.decode(obs, 8)
    args = (inputs.x0, inputs.x_ref, inputs.barrier_params)
    first = mpc.solve(*args)
    assert first.fallback_backend is None
    mpc.backoff.run, mpc.backoff.skip_left = 4, 1  # as if a run of rejections had just happened
    assert mpc.solve(*args, warm_start=first).primary_status is not None  # the one skip
    assert mpc.solve(*args, warm_start=first).fallback_backend is None  # fast again
    assert mpc.backoff.run == 0  # reset by the accepted answer


def test_objective_scale_rule():
    """qrqp's SQP minimises s J with s = 1 / max(1, largest curvature of J); others J itself."""
    spec = _env().unwrapped.control_spec()
    # Sec. 5.1's cost: P = 100 I (curvature 200) dominates Q = 10 I and R = I
    assert MPC(spec, forms.DCBF(0.1), 8, backend="sqp-qrqp").objective_scale == pytest.approx(
        1 / 200
    )
    # the form's own cost does not count (W (gamma - gamma0)^2, W = 1e3: curvature 2e3)
    ocbf = MPC(spec, forms.OCBF("conservative", 1e3), 8, backend="sqp-qrqp")
    assert ocbf.objective_scale == pytest.approx(1 / 200)
    assert ocbf._fast.buffer.objective_scale == ocbf.objective_scale
    # a safety filter's cost |u - u_ref|^2 has curvature 2
    filt = MPC.filter(
        spec, forms.OCBF("conservative", 1e3), 8, settings=MPCSettings(backend="sqp-qrqp")
    )
    assert filt.objective_scale == pytest.approx(1 / 2)
    # other QP solvers get J unscaled (with qpOASES the scaled SQP found another minimum)
    assert MPC(spec, forms.DCBF(0.1), 8, backend="sqp-qpoases").objective_scale == 1.0
    # a cost whose curvature is below 1 is not scaled up
    small = dataclasses.replace(
        spec, cost=QuadraticCost(Q=0.1 * np.eye(4), R=0.1 * np.eye(2), P=0.1 * np.eye(4))
    )
    assert MPC(small, forms.DCBF(0.1), 8, backend="sqp-qrqp").objective_scale == 1.0


@pytest.mark.parametrize("backend", ["sqp-qrqp", "sqp-qrqp-c"])
def test_scaled_backend_reports_cost_and_multipliers_in_the_units_of_j(backend):
    """The scaling is invisible: cost and multipliers match IPOPT's, the warm start round-trips."""
    env = _env()
    spec = env.unwrapped.control_spec()
    form = forms.DCBF(0.1)
    fast = MPC(spec, form, 8, backend=backend)
    assert fast.objective_scale < 1
    ref = MPC(spec, form, 8, backend=REFERENCE_BACKEND)
    obs, _ = env.reset(seed=0)
    inp = spec.decoder.decode(obs, 8)
    a0 = fast.solve(inp.x0, inp.x_ref, inp.barrier_params)
    b0 = ref.solve(inp.x0, inp.x_ref, inp.barrier_params)
    x1 = spec.system.step(inp.x0, a0.u[0])
    a = fast.solve(x1, inp.x_ref, inp.barrier_params, warm_start=a0)  # scaled duals in
    b = ref.solve(x1, inp.x_ref, inp.barrier_params, warm_start=b0)
    for s, r in ((a0, b0), (a, b)):
        assert s.success and r.success and s.fallback_backend is None
        assert s.cost == pytest.approx(r.cost, rel=1e-8)
        np.testing.assert_allclose(s.lam_g, r.lam_g, rtol=1e-4, atol=1e-4 * np.abs(r.lam_g).max())
        np.testing.assert_allclose(s.lam_x, r.lam_x, rtol=1e-4, atol=1e-4 * np.abs(r.lam_g).max())
    buf = fast._fast.buffer
    buf.lam_x0[:] = 1.0
    buf.run()
    assert np.all(buf.lam_x0 == 1.0)  # the inputs are not rescaled in place


def test_qpoases_banner_does_not_reach_stdout(capfd):
    """qpOASES prints its licence on fd 1 when built; the MPC keeps it off the user's output."""
    spec = _env().unwrapped.control_spec()
    print("before")
    mpc = MPC(spec, forms.DCBF(0.1), 8, backend="sqp-qpoases")
    pickle.loads(pickle.dumps(mpc))  # a rebuild too
    print("after")
    out = capfd.readouterr().out
    assert "qpOASES" not in out and "Lesser General Public License" not in out
    assert out.splitlines() == ["before", "after"]
    obs, _ = _env().reset(seed=0)
    inp = spec.decoder.decode(obs, 8)
    assert mpc.solve(inp.x0, inp.x_ref, inp.barrier_params).success


def test_scaled_sqp_takes_a_huge_cost(monkeypatch):
    """Sec. 5.1's cost times 1e8: scaled, the SQP solves the very problem it solves at the
    normal size (s J_big = s_normal J), so it must answer the same; unscaled, its absolute dual
    tolerance 1e-8 is out of reach of double precision against gradients ~1e10, so it can only
    fall back more."""
    from ocbf_gym.mpc.transcription import Transcription

    env = _env()
    spec = env.unwrapped.control_spec()
    c = spec.cost
    big = dataclasses.replace(spec, cost=QuadraticCost(Q=c.Q * 1e8, R=c.R * 1e8, P=c.P * 1e8))
    obs, _ = env.reset(seed=0)
    inp = big.decoder.decode(obs, 8)
    settings = MPCSettings(backend="sqp-qrqp", backoff_max=0)

    def loop(sp):
        fast = MPC(sp, forms.DCBF(0.1), 8, settings=settings)
        x, sol, us = inp.x0, None, []
        for _ in range(21):
            sol = fast.solve(x, inp.x_ref, inp.barrier_params, warm_start=sol)
            assert sol.success
            us.append(sol.u0)
            x = sp.system.step(x, sol.u0)
        return fast, np.array(us)

    scaled, u_big = loop(big)
    normal, u_normal = loop(spec)
    assert scaled.objective_scale == pytest.approx(5e-11)
    assert scaled.n_backend_fallbacks == normal.n_backend_fallbacks
    np.testing.assert_allclose(u_big, u_normal, atol=1e-6)
    monkeypatch.setattr(Transcription, "objective_scale", lambda self: 1.0)
    unscaled, u_unscaled = loop(big)
    np.testing.assert_allclose(u_unscaled, u_normal, atol=1e-5)  # IPOPT answered instead
    assert unscaled.n_backend_fallbacks > scaled.n_backend_fallbacks


def _tiny_sqp(**opts):
    """min (x0-1)^2 + (x1-2)^2  s.t.  x0^2 - x1 = 0 (curved equality), x0^2 + x1^2 >= 4."""
    import casadi as ca

    from ocbf_gym.backends import sqp

    x = ca.SX.sym("x", 2)
    f = (x[0] - 1) ** 2 + (x[1] - 2) ** 2
    g = ca.vertcat(x[0] ** 2 - x[1], x[0] ** 2 + x[1] ** 2)
    nlp = {"x": x, "p": ca.SX.sym("p", 0), "f": f, "g": g}
    base = {k: v for k, v in sqp.SQP_DEFAULTS.items() if k != "max_iter"}
    qp = {"print_iter": False, "print_header": False, "error_on_fail": False}
    options = {**sqp._QUIET_SQP, **base, "qpsol": "qrqp", "qpsol_options": qp, **opts}
    return nlp, ca.nlpsol("tiny_sqp", "sqpmethod", nlp, options)


_TINY_ARGS = {"x0": [1.2, 1.5], "lbg": [0, 4], "ubg": [0, np.inf], "lam_g0": [0.7, -3.0]}


def _compiled(solver, changes):
    import casadi as ca

    from ocbf_gym import backends
    from ocbf_gym.backends import sqp_source

    patch = functools.partial(sqp_source.patch_sqp_source, n_x=2, n_g=2, changes=changes)
    src = backends.generate_source(solver, transform=patch)
    if src is None:
        pytest.skip("no C compiler")
    assert backends.compile_source(src) is None
    return ca.external(solver.name(), str(src.lib)), src.text.decode()


def _x(result: dict) -> np.ndarray:
    """A solver call's ``x`` (a CasADi DM) as a flat array."""
    return np.asarray(result["x"], dtype=float).ravel()


def test_first_hessian_change_leaves_out_the_inequality_multipliers():
    """The changed first SQP step uses the equality rows' multipliers only (sqp_source)."""
    import casadi as ca

    nlp, one_step = _tiny_sqp(max_iter=1)
    patched, text = _compiled(one_step, ("first_hessian",))
    assert "ocbf_gym: first QP" in text
    # the same step from CasADi's interpreted SQP with that Hessian given explicitly
    x, lf, lg = nlp["x"], ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 2)
    lag = lf * nlp["f"] + lg[0] * nlp["g"][0]  # the inequality row left out
    hess = ca.Function(
        "nlp_hess_l", [x, nlp["p"], lf, lg], [ca.triu(ca.hessian(lag, x)[0])],
        ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
    )  # fmt: skip
    _, explicit = _tiny_sqp(max_iter=1, hess_lag=hess)
    _, exact = _tiny_sqp(max_iter=1)
    step = _x(patched(**_TINY_ARGS))
    np.testing.assert_allclose(step, _x(explicit(**_TINY_ARGS)), atol=1e-12)
    assert np.max(np.abs(step - _x(exact(**_TINY_ARGS)))) > 1e-3
    # and the full solve still reaches CasADi's answer
    _, full = _tiny_sqp(max_iter=20)
    patched_full, _ = _compiled(full, ("first_hessian", "qp_warm_start_last"))
    np.testing.assert_allclose(_x(patched_full(**_TINY_ARGS)), _x(full(**_TINY_ARGS)), atol=1e-8)


def test_zero_step_change_keeps_the_multipliers_of_a_step_that_does_not_move():
    """The DI at rest in its box's corner, the proposal into both walls: zero input is the cold
    guess and the answer, the SQP's step is zero, and without ``"zero_step"`` its damped
    multipliers fail the MPC's KKT test (IPOPT answers); with it the fast answer is IPOPT's
    input."""
    from ocbf_gym.controllers import SafetyFilterController

    env = _env()
    spec = env.unwrapped.control_spec()
    obs, _ = env.reset(seed=0)
    assert np.array_equal(obs[:4], [-5.0, -5.0, 0.0, 0.0])
    into_walls = np.array([-1.0, -1.0])

    def first_answer(changes):
        settings = MPCSettings(backend="sqp-qrqp-c", codegen_changes=changes)
        ctrl = SafetyFilterController(spec, "dcbf", 1, certified=False, settings=settings)
        if ctrl.mpc.backend_impl != "generated":
            pytest.skip("no C compiler: the generated SQP runs interpreted, without the changes")
        return ctrl.filter(obs, into_walls)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        without = first_answer(("first_hessian",))
        with_change = first_answer(("first_hessian", "zero_step"))
        ref = SafetyFilterController(spec, "dcbf", 1, certified=False, backend=REFERENCE_BACKEND)
        expected = ref.filter(obs, into_walls)
    assert without.solution.fallback_backend is not None
    assert with_change.solution.fallback_backend is None and with_change.solution.success
    assert with_change.solution.kkt_error <= 1e-6
    np.testing.assert_allclose(with_change.applied, expected.applied, atol=TOL)


def test_qp_failure_stop_ends_the_sqp_after_a_run_of_failed_qps():
    """qrqp allowed one iteration per QP, from x0 = (2, 0) with lam_g0 = (0, 3): the QPs
    fail in a run, and the changed SQP stops there (that QP's step not taken), at exactly
    CasADi's SQP's point after fewer iterations, where without the change the SQP runs to
    its cap of 20 without converging."""
    from ocbf_gym.backends import sqp_source

    one_iteration = {
        "print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 1
    }  # fmt: skip
    args = {**_TINY_ARGS, "x0": [2.0, 0.0], "lam_g0": [0.0, 3.0]}
    _, capped = _tiny_sqp(max_iter=20, qpsol_options=one_iteration)
    stopped, text = _compiled(capped, ("qp_failure_stop",))
    unchanged, _ = _compiled(capped, ())
    run = sqp_source.QP_FAILURES_TO_STOP
    assert f"stop after {run} QPs in a row failed" in text
    x_stopped = _x(stopped(**args))
    x_full = _x(unchanged(**args))
    np.testing.assert_allclose(x_full, _x(capped(**args)), atol=1e-12)
    assert capped.stats()["return_status"] == "Maximum_Iterations_Exceeded"
    assert np.max(np.abs(x_stopped - x_full)) > 1e-4
    earlier = []
    for k in range(run, 20):  # a run of `run` failures needs at least `run` QPs
        _, shorter = _tiny_sqp(max_iter=k, qpsol_options=one_iteration)
        if np.max(np.abs(_x(shorter(**args)) - x_stopped)) <= 1e-12:
            earlier.append(k)
    assert earlier, "the stopped point is none of CasADi's SQP's iterates"


def test_sqp_changes_apply_to_the_installed_casadi(monkeypatch):
    """Every change finds its anchor in this CasADi's generated SQP (else it would be skipped
    with a warning, silently losing the speed); unknown names are refused."""
    from ocbf_gym.backends import codegen, sqp_source

    _, solver = _tiny_sqp(max_iter=20)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, text = _compiled(solver, sqp_source.KNOWN_CHANGES)
    assert "if (iter_count == 0) casadi_copy(d_nlp.lam" in text
    assert sqp_source.DEFAULT_CHANGES == ("first_hessian", "zero_step", "qp_failure_stop")
    with pytest.raises(ValueError, match="unknown SQP change"):
        sqp_source.patch_sqp_source("", 2, 2, changes=("fast",))
    with pytest.warns(RuntimeWarning, match="skipped"):
        assert sqp_source.patch_sqp_source("int main;", 2, 2) == "int main;"
    # the default backend's generated solver carries the default change, and only that
    seen = []
    real = codegen.generate_source

    def spy(fn, *extra, **kw):
        src = real(fn, *extra, **kw)
        seen.append(src.text)
        return src

    monkeypatch.setattr(codegen, "generate_source", spy)
    MPC(_env().unwrapped.control_spec(), forms.DCBF(0.1), 8, backend="sqp-qrqp-c")
    assert len(seen) == 1 and b"ocbf_gym: first QP" in seen[0]
    assert b"ocbf_gym: zero step" in seen[0]
    assert b"QPs in a row failed" in seen[0]
    assert b"if (iter_count == 0) casadi_copy" not in seen[0]  # the option stays off
    # without an exact Hessian there is nothing for first_hessian to change: no warning
    seen.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MPC(
            _env().unwrapped.control_spec(),
            forms.DCBF(0.1),
            4,
            settings=MPCSettings(
                backend="sqp-qrqp-c", solver_options={"hessian_approximation": "limited-memory"}
            ),
        )
    assert seen and b"ocbf_gym: first QP" not in seen[0]
