"""The tasks' certificates (ocbf_gym.certificates) and the certified safety filter.

The properties a terminal set must have are checked on sampled states of the set: the backup
keeps it (invariance) and the appended row of the form holds along it (h(x+) >= (1 - g) h(x)).
The filter's promise is checked against hostile proposals from the envs' own starts: no unsafe
step, every step certified.  Each can fail: a wrong invariance claim shows as a sampled state
leaving its set, a filter that is not recursively feasible as an uncertified or unsafe step.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.certificates import terminal_decay
from ocbf_gym.wrappers import SafetyFilter

DI, TI, ACC = (
    "ocbf_gym/DoubleIntegrator-v0",
    "ocbf_gym/TripleIntegrator-v0",
    "ocbf_gym/AdaptiveCruise-v0",
)
ATTACKS = ("random", "max", "min", "switch")


def _attack(kind: str, space, k: int, rng) -> np.ndarray:
    if kind == "random":
        return rng.uniform(space.low, space.high)
    if kind == "max":
        return space.high
    if kind == "min":
        return space.low
    return space.high if (k // 10) % 2 == 0 else space.low


def _unsafe(info) -> bool:
    return bool(
        info["cost"] > 0
        or info.get("out_of_bounds", False)
        or info.get("crash", False)
        or info.get("collision", False)
    )


# ------------------------------------------------------------------ the sets themselves
def _check_set(env, sample, n: int, g_forms) -> None:
    """Members of the set stay members under the backup, with the form's decay."""
    spec = env.control_spec()
    modes = spec.certificate if isinstance(spec.certificate, tuple) else (spec.certificate,)
    params = getattr(env, "obstacles", np.zeros((1, 0)))
    rng = np.random.default_rng(0)
    for form in g_forms:
        g = terminal_decay(form, 1)
        for mode in modes:
            members = 0
            for _ in range(n):
                x = sample(rng)
                if mode.contains(spec.system, spec.barrier, x, params, form) < 0:
                    continue
                members += 1
                x1 = spec.system.step(x, mode.backup(x))
                assert mode.contains(spec.system, spec.barrier, x1, params, form) >= -1e-9, x
                h0 = spec.barrier.values(x, params).min()
                h1 = spec.barrier.values(x1, params).min()
                assert h1 >= (1 - g) * h0 - 1e-9, x
                assert np.all(spec.system.u_lb - 1e-12 <= mode.backup(x))
                assert np.all(mode.backup(x) <= spec.system.u_ub + 1e-12)
            assert members > n // 20, (form, mode)  # the sample reaches the set


@pytest.mark.parametrize("env_id", [DI, TI, ACC])
def test_the_backup_keeps_the_terminal_set_with_the_forms_decay(env_id):
    env = gym.make(env_id).unwrapped
    if env_id == DI:

        def sample(rng):
            return np.concatenate([rng.uniform(-5, 5, 2), rng.uniform(-3, 3, 2)])

    elif env_id == TI:

        def sample(rng):
            return rng.uniform(-3, 3, 3)

    else:

        def sample(rng):
            v = rng.uniform(0, 36)
            return np.array([0.0, v, 1.8 * v + rng.uniform(0, 80)])

    _check_set(env, sample, 3000, [forms.GOCBF(), forms.DCBF(0.1)])


def test_certified_rows_where_the_form_does_not_keep_the_sign_of_h():
    spec = gym.make(DI).unwrapped.control_spec()
    from ocbf_gym.mpc import MPC

    plain = MPC.filter(spec, forms.GCBF(0.1, m=3), 4)
    cert = MPC.filter(spec, forms.GCBF(0.1, m=3), 4, terminal=spec.certificate)
    assert plain.transcription.structure.ng[:4] == (0, 0, 1, 0)
    assert cert.transcription.structure.ng[:4] == (1, 1, 1, 1)
    # ODCBF's unbounded omega does not keep the sign of h: h >= 0 beside its row
    odcbf = MPC.filter(spec, forms.ODCBF(0.1), 4, terminal=spec.certificate)
    assert odcbf.transcription.structure.ng[:4] == (2, 2, 2, 2)


# ------------------------------------------------------------------ hostile proposals
def _hostile(env_id, env_kw, form, horizon, episodes, steps, **kw):
    unsafe = uncertified = 0
    for e in range(episodes):
        env = SafetyFilter(gym.make(env_id, **env_kw), form=form, horizon=horizon, **kw)
        _, info = env.reset(seed=e)
        assert info["safety"]["viable"], e
        rng = np.random.default_rng(e)
        for k in range(steps):
            action = _attack(ATTACKS[e % 4], env.action_space, k, rng)
            _, _, terminated, truncated, info = env.step(action)
            unsafe += _unsafe(info)
            uncertified += not info["safety"]["certified"]
            if terminated or truncated:
                break
    return unsafe, uncertified


@pytest.mark.parametrize(
    "form, horizon",
    [("dcbf", 1), ("gocbf", 1), ("ocbf-conservative", 1), ("gocbf", 8)],
)
def test_hostile_proposals_on_the_double_integrator(form, horizon):
    """The plain filter leaves the state box on almost every such episode."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert _hostile(DI, {"start_noise": 1.0}, form, horizon, 4, 100) == (0, 0)


@pytest.mark.parametrize("form, horizon", [("gocbf", 1), ("dcbf", 8)])
def test_hostile_proposals_on_the_triple_integrator(form, horizon):
    assert _hostile(TI, {"random_start": True}, form, horizon, 4, 100) == (0, 0)


def test_full_throttle_on_adaptive_cruise_from_a_fast_start():
    """v0 = 34 m/s, 100 m behind a 16 m/s car, the agent floors it for 30 s: the plain filter
    crashes into the lead car; the certified one keeps the headway."""
    from ocbf_gym.controllers import clf_cbf_qp as acc

    env = gym.make(ACC, v0=34.0)
    for form in (acc.filter_form("gocbf25", env.unwrapped.system), "dcbf"):
        for certified, expect_safe in ((True, True), (False, False)):
            senv = SafetyFilter(env, form=form, horizon=1, certified=certified)
            senv.reset(seed=0)
            unsafe = 0
            for _ in range(3000):
                _, _, terminated, truncated, info = senv.step(senv.action_space.high)
                unsafe += _unsafe(info)
                if certified:
                    assert info["safety"]["certified"]
                if terminated or truncated:
                    break
            assert (unsafe == 0) == expect_safe, (form, certified, unsafe)


def test_triple_integrator_seed_16_is_viable_and_kept_safe():
    """The issue's start (h0 = 0.53, unsafe at step 5 under the plain filter whatever the
    proposal): a saturated jerk keeps it safe, so the certified GOCBF filter does."""
    for kind in ATTACKS:
        env = SafetyFilter(gym.make(TI, random_start=True), form="gocbf", horizon=1)
        _, info = env.reset(seed=16)
        assert info["safety"]["viable"]
        rng = np.random.default_rng(16)
        for k in range(100):
            action = _attack(kind, env.action_space, k, rng)
            _, _, terminated, truncated, info = env.step(action)
            assert not _unsafe(info) and info["safety"]["certified"], (kind, k)
            if terminated or truncated:
                break


# ------------------------------------------------------------------ starts and modes
def test_an_unviable_start_is_reported_or_refused():
    """ACC v0 = 35 m/s at 100 m: h0 = 37 m, but no braking keeps the headway."""
    env = gym.make(ACC)
    report = SafetyFilter(env, form="gocbf")
    _, info = report.reset(seed=0, options={"v0": 35.0, "z0": 100.0})
    assert info["safety"] == {"certified": False, "viable": False}
    _, _, _, _, info = report.step(np.zeros(1))
    assert not info["safety"]["certified"]
    strict = SafetyFilter(env, form="gocbf", unviable_start="raise")
    with pytest.raises(ValueError, match="not viable"):
        strict.reset(seed=0, options={"v0": 35.0, "z0": 100.0})
    _, info = strict.reset(seed=0, options={"v0": 30.0, "z0": 100.0})
    assert info["safety"]["viable"]


def test_the_envs_random_starts_are_viable():
    for env_id, kw in ((TI, {"random_start": True}), (ACC, {"v0_noise": 5.0})):
        env = gym.make(env_id, **kw).unwrapped
        for seed in range(200):
            env.reset(seed=seed)
            assert env.viable(env.state), (env_id, seed)


def test_certified_false_is_the_papers_filter_and_needs_no_certificate():
    plain = SafetyFilter(gym.make(DI), certified=False)
    assert not plain.certified and plain.controller.mpc.terminal is None
    assert SafetyFilter(gym.make(DI)).certified  # the default where the task has one
    with pytest.raises(ValueError, match="declares no certificate"):
        SafetyFilter(gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=3), certified=True)
    crowd = SafetyFilter(gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=3))
    assert not crowd.certified
    _, info = crowd.reset(seed=0)
    assert "safety" not in info


# ------------------------------------------------------------------ the convexified SQP
@pytest.mark.parametrize(
    "form, horizon", [("dcbf", 1), (forms.GOCBF(s0=1.0, weight=1e2), 8)], ids=["dcbf1", "gocbf8"]
)
def test_the_convexified_sqp_filters_as_ipopt_on_the_certified_double_integrator(form, horizon):
    """The certified DI problem (a separating line: cos and sin in its rows, linear dynamics)
    on the convexified SQP: at the states of its own closed loop (random proposals) each step
    that both solved applies the input the same filter on IPOPT applies, within the 1e-4 every
    backend is held to (tests/test_backends.py)."""
    from ocbf_gym.controllers import SafetyFilterController

    convex = "sqp-qrqp-convex-c"
    env = SafetyFilter(gym.make(DI, start_noise=1.0), form=form, horizon=horizon, backend=convex)
    assert env.controller.mpc.backend == convex and env.controller.mpc.backend_impl == "generated"
    ref = SafetyFilterController(env.unwrapped.control_spec(), form, horizon, backend="ipopt")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    ref.reset()
    compared, steps = [], 0
    while True:
        steps += 1
        u = rng.uniform(-1.0, 1.0, 2)
        expected = ref.filter(obs, u)
        obs, _, terminated, truncated, _ = env.step(u)
        got = env.last_result
        if got.fallback is None and expected.fallback is None:
            compared.append(float(np.max(np.abs(got.applied - expected.applied))))
        if terminated or truncated:
            break
    assert len(compared) >= 0.9 * steps  # both solved nearly every step: the test compares
    assert max(compared) <= 1e-4


@pytest.mark.parametrize(
    ("env_id", "form", "horizon"), [(DI, "gocbf", 4), (TI, "dcbf", 3), (ACC, "dcbf", 3)]
)
def test_the_compiled_opened_stage_is_the_numpy_backup_step_and_guess(env_id, form, horizon):
    """WarmStart.opened_function (the certified shift's new stage in CasADi, from each
    ingredient's backup_expr / variable_guess_expr) against the numpy backup, dynamics step
    and variable guess it replaces, at random states and parameters."""
    from ocbf_gym.mpc import MPC

    env = gym.make(env_id).unwrapped
    spec = env.control_spec()
    modes = spec.certificate if isinstance(spec.certificate, tuple) else (spec.certificate,)
    rng = np.random.default_rng(0)
    for mode in modes:
        mpc = MPC.filter(spec, form, horizon, terminal=mode)
        warm, tr = mpc._warm, mpc.transcription
        assert warm.opens_compiled(tr.terminal.backup)  # the (tightened) set's own backup
        assert not warm.opens_compiled(np.zeros_like)  # another policy: the numpy path
        lo, hi = tr.lbw[tr.idx_x[0]], tr.ubw[tr.idx_x[0]]
        for i in range(100):
            x = rng.uniform(np.maximum(lo, -10.0), np.minimum(hi, 10.0))
            x *= 1.0 if i % 2 else 0.01  # and near rest, where a backup saturates or not
            p = rng.uniform(-3.0, 3.0, tr.n_p)
            got = warm._opened(x, p)
            u = spec.system.clip_input(mode.backup(x))
            x1 = warm.step(x, u)
            parts = [u, x1] + ([warm.terminal_guess(x1, p)] if tr.nt else [])
            np.testing.assert_allclose(got, np.concatenate(parts), rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ the viability margin
def test_the_tightened_set_is_invariant_in_the_tightened_box():
    """BrakingSegment.tightened(m): its members' braking paths stay in the box shrunk by m
    (a margin of 1 m, large enough that an untightened set fails the test)."""
    env = gym.make(DI).unwrapped
    spec = env.control_spec()
    sys = spec.system
    margin = np.full(sys.n_x, 1.0)
    tight = spec.certificate.tightened(sys, margin)
    assert tight.backup is not None and tight.position_bound == spec.certificate.position_bound - 1
    rng = np.random.default_rng(0)
    members = 0
    for _ in range(3000):
        x = np.concatenate([rng.uniform(-5, 5, 2), rng.uniform(-3, 3, 2)])
        if tight.contains(sys, spec.barrier, x, env.obstacles, forms.GOCBF()) < 0:
            continue
        members += 1
        for _ in range(60):  # along the whole braking path
            assert np.all(np.abs(x[:2]) <= sys.x_ub[:2] - margin[:2] + 1e-9), x
            x = sys.step(x, tight.backup(x))
    assert members > 150


def test_the_viability_margin_tightens_the_stage_bounds_linearly():
    """Stage k of a certified MPC: the state bounds move in by k / N of the margin (a fraction
    of each state's range), the terminal set by all of it; 0 leaves both as they were."""
    from ocbf_gym.mpc import MPC, MPCSettings

    spec = gym.make(DI).unwrapped.control_spec()
    sys, N, rho = spec.system, 8, 1e-5
    cert = MPC.filter(spec, "gocbf", N, terminal=spec.certificate)
    assert cert.settings.viability_margin == rho
    tr, span = cert.transcription, sys.x_ub - sys.x_lb
    for k in range(N):
        idx = tr.idx_x[k]
        np.testing.assert_allclose(tr.lbw[idx], sys.x_lb + rho * span * (k + 1) / N, rtol=0)
        np.testing.assert_allclose(tr.ubw[idx], sys.x_ub - rho * span * (k + 1) / N, rtol=0)
    b = spec.certificate.position_bound
    assert tr.terminal.position_bound == pytest.approx(b - rho * span[0], abs=1e-15)
    assert cert.terminal is spec.certificate  # the MPC keeps the task's own ingredient
    plain = MPC.filter(
        spec, "gocbf", N, terminal=spec.certificate, settings=MPCSettings(viability_margin=0)
    )
    ptr = plain.transcription
    assert np.array_equal(ptr.lbw[ptr.idx_x], np.tile(sys.x_lb, (N, 1)))
    assert ptr.terminal.position_bound == b
    uncertified = MPC.filter(spec, "gocbf", N)  # no terminal set: the paper's bounds
    assert np.array_equal(uncertified.transcription.ubw[uncertified.transcription.idx_x],
                          np.tile(sys.x_ub, (N, 1)))  # fmt: skip
    for bad in (-1e-3, 0.5, float("nan"), True, "1e-5"):
        with pytest.raises(ValueError, match="viability_margin"):
            MPCSettings(viability_margin=bad)


def test_braking_along_the_edge_of_the_viable_set_needs_no_rescue():
    """Proposals into the box's corner: the filter brakes along the edge of the viable set.
    Untightened, the problem after each such step has a single feasible braking sequence
    (non-unique multipliers), which FATROP cannot finish and the rescues must; with the
    margin every step is the fast backend's (or its crossover's), certified."""
    from ocbf_gym.mpc import MPCSettings

    rescued = {}
    for margin in (1e-5, 0.0):
        settings = MPCSettings(viability_margin=margin)
        env = SafetyFilter(gym.make(DI, max_episode_steps=200), "gocbf", 8, settings=settings)
        env.reset(seed=0)
        mpc = env.controller.mpc
        fast = {mpc.backend, mpc.fast_solver.name if mpc.fast_solver else None}
        fast |= {"sqp-qrqp-convex-c", "free-optimum"}  # the crossover; no solver ran
        rescued[margin] = 0
        for _ in range(120):
            _, _, terminated, truncated, info = env.step(np.array([1.0, 0.3]))
            assert info["safety"]["certified"] and not _unsafe(info)
            rescued[margin] += env.controller.last_result.solution.backend not in fast
            assert not (terminated or truncated)
    assert rescued[1e-5] == 0
    assert rescued[0.0] > 0, "the untightened problem no longer needs the rescues"
