"""The affine rows' proof of infeasibility (ocbf_gym.mpc.infeasibility) in the fallback chain.

The LP's value is checked against the one derived by hand for the double integrator at its
wall, a proved step against IPOPT's own verdict, and the filter's actions with the proof
against those without it.  Each can fail: a wrong LP row shows in its value, a proof of a
feasible step as IPOPT succeeding, a proof that changes what the filter does in the actions.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym.controllers import SafetyFilterController
from ocbf_gym.mpc import CERTIFICATE, MPC, VERTEX_CERTIFICATE, MPCSettings
from ocbf_gym.mpc.infeasibility import MARGIN, STATUS, AffineCertificate
from ocbf_gym.mpc.vertex_bound import STATUS as VERTEX_STATUS

DI = "ocbf_gym/DoubleIntegrator-v0"


@pytest.fixture(scope="module")
def spec():
    return gym.make(DI).unwrapped.control_spec()


def _params(spec, mpc, x0):
    obs, _ = gym.make(DI).reset(seed=0)
    bp = spec.decoder.decode(obs, mpc.horizon).barrier_params
    return mpc.prepare(np.asarray(x0, float), np.zeros(2), bp)


def test_the_lp_value_is_the_smallest_relative_violation(spec):
    """At p = 4.9 m, v = 2 m/s (moving out of the box |x_i| <= b = 5), N = 1: the position
    p_1 = p + v dt + u dt^2 / 2 is smallest at u = -1.  Relaxing every row by t in the check's
    measure (the input bound by t, the gap row p_1 - f = 0 by t, the box by b t) the least
    t that fits is (p + v dt - dt^2 / 2 - b) / (b + 1 + dt^2 / 2)."""
    mpc = MPC.filter(spec, "dcbf", 1)
    cert = AffineCertificate(mpc.transcription)
    dt, b = spec.system.dt, 5.0
    request = _params(spec, mpc, [4.9, 0.0, 2.0, 0.0])
    expected = (4.9 + 2.0 * dt - dt**2 / 2 - b) / (b + 1 + dt**2 / 2)
    assert cert.violation(request.p) == pytest.approx(expected, abs=1e-9)
    assert cert.proves_infeasible(request.p, 1e-6)
    # braking saves it: 4.0 + 1.0 dt - dt^2 / 2 < b
    request = _params(spec, mpc, [4.0, 0.0, 1.0, 0.0])
    assert cert.violation(request.p) == pytest.approx(0.0, abs=1e-12)
    assert not cert.proves_infeasible(request.p, 1e-6)
    assert MARGIN > 0


def test_an_lp_that_stops_short_of_optimal_proves_nothing(spec, monkeypatch):
    """HiGHS stopped at its iteration limit (before any simplex iteration) returns a point
    that is not the minimum: the certificate reads that as no value (NaN) and proves nothing,
    at the wall where the solved LP does prove the step infeasible."""
    import casadi as ca

    from ocbf_gym.mpc import infeasibility

    mpc = MPC.filter(spec, "dcbf", 1)
    request = _params(spec, mpc, [4.9, 0.0, 2.0, 0.0])
    assert AffineCertificate(mpc.transcription).proves_infeasible(request.p, 1e-6)
    real = ca.conic

    def capped(name, solver, qp, opts):
        opts = {**opts, "highs": {**opts["highs"], "simplex_iteration_limit": 0}}
        return real(name, solver, qp, opts)

    monkeypatch.setattr(infeasibility.ca, "conic", capped)
    cert = AffineCertificate(mpc.transcription)
    assert np.isnan(cert.violation(request.p))
    assert not cert.proves_infeasible(request.p, 1e-6)


def test_a_proved_step_fails_at_once_and_ipopt_agrees(spec, monkeypatch):
    """The plain N = 8 filter 1 m from the wall at 4.5 m/s: braking at the input bound
    (1 m/s^2, dt = 0.1 s) keeps x_1 and x_2 inside the box but not x_3, so no single row
    over its box shows the step infeasible (each stage's gap row lets x_k be anywhere in the
    box) and the LP, which chains them, does.  The solve fails with the LP's status, without
    the rescues or IPOPT (both made to raise here), the filter applies the backup; IPOPT on
    the same problem fails too."""
    x0 = np.array([4.0, 0.0, 4.5, 0.0])
    ctrl = SafetyFilterController(spec, "dcbf", 8, certified=False)
    obs, _ = gym.make(DI).reset(seed=0)
    obs = obs.copy()
    obs[:4] = x0
    mpc = ctrl.mpc

    def forbidden(*args, **kwargs):
        raise AssertionError("the rescues and IPOPT must not run on a proved step")

    monkeypatch.setattr(mpc.fallbacks.reference, "solve", forbidden)
    monkeypatch.setattr(type(mpc.fallbacks), "rescue_solver", forbidden)
    result = ctrl.filter(obs, np.array([1.0, 0.0]))
    sol = result.solution
    assert not sol.success and sol.status == STATUS
    assert sol.backend == CERTIFICATE and sol.fallback_backend == CERTIFICATE
    assert result.fallback == "backup"
    np.testing.assert_array_equal(result.applied, spec.system.clip_input(spec.backup(x0)))
    assert mpc.n_infeasible_proved == 1 and mpc.backoff.skip_left == 0
    monkeypatch.undo()
    ref = MPC.filter(spec, "dcbf", 8, settings=MPCSettings(backend="ipopt"))
    inp = spec.decoder.decode(obs, 8)
    assert not ref.solve(inp.x0, np.array([1.0, 0.0]), inp.barrier_params).success


def test_built_fallbacks_are_not_built_at_a_step(spec, monkeypatch):
    """After ``MPC.build_fallbacks`` a step that takes the proof, one that takes a rescue and
    one that takes IPOPT build nothing (every builder made to raise), with the same answers
    as an MPC that builds them as it goes."""
    import dataclasses

    from ocbf_gym import backends
    from ocbf_gym.mpc import chain

    obs, _ = gym.make(DI).reset(seed=0)
    wall = obs.copy()
    wall[:4] = [4.9, 0.0, 2.0, 0.0]
    proposal = np.array([1.0, 0.0])

    def steps(ctrl, monkeypatch=None):
        """The wall step (proved), then from the start: the fast answer made to fail (a
        rescue answers), then the rescues made to fail too (IPOPT answers)."""
        mpc = ctrl.mpc
        out = [ctrl.filter(wall, proposal).solution]
        ctrl.reset()
        fail = lambda w0: (False, "planted", -1)  # noqa: E731
        mp = monkeypatch or pytest.MonkeyPatch()
        mp.setattr(mpc._fast, "run", fail)
        out.append(ctrl.filter(obs, proposal).solution)
        ctrl.reset()
        for name in mpc.fallbacks.rescue_names:
            mp.setattr(mpc.fallbacks.rescue_solver(name), "run", fail)
        out.append(ctrl.filter(obs, proposal).solution)
        if monkeypatch is None:
            mp.undo()
        return out

    solver = MPCSettings(free_optimum=False)  # the start's proposal is free: make it solve
    expected = steps(SafetyFilterController(spec, "dcbf", 1, certified=False, settings=solver))
    ctrl = SafetyFilterController(spec, "dcbf", 1, certified=False, settings=solver)
    assert ctrl.mpc.build_fallbacks() is ctrl.mpc

    def built_at_a_step(*args, **kwargs):
        raise AssertionError("a fallback solver was built at a step")

    monkeypatch.setattr(chain, "build_fast", built_at_a_step)
    monkeypatch.setattr(chain, "AffineCertificate", built_at_a_step)
    monkeypatch.setattr(chain, "VertexCertificate", built_at_a_step)
    ipopt = backends.get(backends.REFERENCE_BACKEND)
    monkeypatch.setitem(
        backends.REGISTRY,
        backends.REFERENCE_BACKEND,
        dataclasses.replace(ipopt, make=built_at_a_step),
    )
    got = steps(ctrl, monkeypatch)
    # the wall step is proved by its first gap row alone
    assert [s.backend for s in got] == [VERTEX_CERTIFICATE, "sqp-daqp", backends.REFERENCE_BACKEND]
    for a, b in zip(got, expected, strict=True):
        assert (a.backend, a.status) == (b.backend, b.status)
        np.testing.assert_array_equal(a.u0, b.u0)


def _drifting_loop(episodes, proof: bool) -> tuple[list, int]:
    """The plain one-step filter driven by proposals that drift into the walls (Gaussian,
    mean 0.3, std 1 per input, as benchmarks/filter_overhead.py classifies its failures):
    (applied actions, steps proved infeasible); ``proof`` False: both proofs off."""
    env = gym.make(DI, start_noise=0.5)
    settings = MPCSettings(prove_infeasible=proof)
    spec = env.unwrapped.control_spec()
    ctrl = SafetyFilterController(spec, "dcbf", 1, certified=False, settings=settings)
    applied = []
    for ep in episodes:
        rng = np.random.default_rng(ep)
        obs, _ = env.reset(seed=ep)
        ctrl.reset()
        while True:
            u = np.clip(rng.normal(0.3, 1.0, 2), -1.5, 1.5)
            result = ctrl.filter(obs, u)
            applied.append(result.applied)
            obs, _, terminated, truncated, _ = env.step(result.applied)
            if terminated or truncated:
                break
    return applied, ctrl.mpc.n_infeasible_proved


def test_the_proof_changes_no_action_of_the_filter():
    """Where the proof ends a solve, IPOPT would have failed too (the filter then applies the
    same backup), so the actions are those without it, bit for bit."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with_proof, proved = _drifting_loop(range(6), True)
        without, none = _drifting_loop(range(6), False)
    assert proved > 0 and none == 0  # the drift reaches the walls: the test compares
    assert len(with_proof) == len(without)
    for a, b in zip(with_proof, without, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_point_bounds_the_lp_value_and_spares_the_lp(spec, monkeypatch):
    """t* is the least violation any point reaches: at random points the violation is at
    least t*, at the LP's own minimiser it is t*; a point within the bound makes the proof
    return without the LP (the unicycle at rest holds its dynamics and its box)."""
    mpc = MPC.filter(spec, "dcbf", 8)
    cert = AffineCertificate(mpc.transcription)
    request = _params(spec, mpc, [4.9, 0.0, 2.0, 0.0])
    t_star = cert.violation(request.p)
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = rng.uniform(-6.0, 6.0, mpc.transcription.n_w)
        assert cert.violation_at(w, request.p) >= t_star - 1e-12
    assert cert.violation_at(request.w0, request.p) >= t_star
    from ocbf_gym.envs import unicycle_swarm_v0

    penv = unicycle_swarm_v0.parallel_env(n_agents=2)
    obs, _ = penv.reset(seed=0)
    agent = penv.agents[0]
    uspec = penv.control_spec(agent)
    umpc = MPC.filter(uspec, "dcbf", 8)
    ucert = AffineCertificate(umpc.transcription)
    inputs = uspec.decoder.decode(obs[agent], 8)
    ureq = umpc.prepare(inputs.x0, np.zeros(uspec.system.n_u), inputs.barrier_params)
    cold = umpc._warm.initial(inputs.x0, ureq.p)

    def no_lp(p):
        raise AssertionError("a point within the bound must spare the LP")

    monkeypatch.setattr(ucert, "violation", no_lp)
    assert not ucert.proves_infeasible(ureq.p, 1e-6, (cold,))


def test_a_proved_step_skips_the_retry_from_zero_multipliers(monkeypatch):
    """A warm-started step whose answer is infeasible and that a proof shows infeasible
    fails without the fast solve's retry from zero multipliers (which could not pass
    either); unproved steps still get it."""
    env = gym.make(DI, start_noise=0.5)
    ctrl = SafetyFilterController(
        env.unwrapped.control_spec(), "dcbf", 1, certified=False,
        settings=MPCSettings(free_optimum=False),  # every step a solve: retries to count
    )  # fmt: skip
    fast = ctrl.mpc._fast
    calls = []
    solve = fast.solve
    monkeypatch.setattr(fast, "solve", lambda *a, **k: calls.append(a) or solve(*a, **k))
    retried = {"proved": 0, "other": 0}
    proved_steps = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for ep in range(6):
            rng = np.random.default_rng(ep)
            obs, _ = env.reset(seed=ep)
            ctrl.reset()
            while True:
                calls.clear()
                result = ctrl.filter(obs, np.clip(rng.normal(0.3, 1.0, 2), -1.5, 1.5))
                retry = any(len(a) == 2 for a in calls)  # fast.solve(w0, p): zero multipliers
                if result.solution.status in (STATUS, VERTEX_STATUS):
                    proved_steps += 1
                    retried["proved"] += retry
                else:
                    retried["other"] += retry
                obs, _, terminated, truncated, _ = env.step(result.applied)
                if terminated or truncated:
                    break
    assert proved_steps > 0 and retried["proved"] == 0
    assert retried["other"] > 0  # the retry itself still runs where nothing is proved
