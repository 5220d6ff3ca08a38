"""The step kernel (one compiled call for a closed loop's steady-state solve) changes the cost of
a step, never its result: the same actions, plans and multipliers, bit for bit, as the ordinary
path (decode, prepare, fast solve, finish)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ocbf_gym.controllers import MPCController
from ocbf_gym.envs.adaptive_cruise import AdaptiveCruiseEnv
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.envs.triple_integrator import TripleIntegratorEnv
from ocbf_gym.forms import DCBF
from ocbf_gym.mpc import MPC
from ocbf_gym.mpc.kernel import StepKernel, param_index
from ocbf_gym.wrappers import SafetyFilter


def _ordinary(controller):
    """Make a SafetyFilterController take the ordinary path (begin, then complete)."""
    controller.filter = lambda obs, proposed: controller.complete(controller.begin(obs, proposed))


def _filter_run(form, horizon: int, ordinary: bool, episodes: int = 6):
    env = SafetyFilter(
        DoubleIntegratorEnv(start_noise=0.5, max_episode_steps=40),
        form=form,
        horizon=horizon,
        certified=False,
    )
    if ordinary:
        _ordinary(env.controller)
    log = []
    for ep in range(episodes):
        rng = np.random.default_rng(ep)
        env.reset(seed=ep)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(rng.uniform(-1.0, 1.0, 2).astype(np.float32))
            r = env.last_result
            log.append((r.applied, r.intervened, r.correction, *_fields(r.solution)))
            done = term or trunc
    return log, env.controller.mpc


def _fields(sol, skip=("solve_time",)) -> list:
    """Every field of an MPCSolution but those in ``skip`` (its wall time), the extra terms'
    arrays unpacked."""
    out = []
    for f in dataclasses.fields(sol):
        value = getattr(sol, f.name)
        if f.name in skip:
            continue
        if f.name == "extra":
            out += [value[k] for k in sorted(value)]
        else:
            out.append(value)
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


@pytest.mark.parametrize(("form", "horizon"), [(DCBF(0.1), 1), ("gocbf", 8)])
def test_the_filter_through_the_kernel_is_the_ordinary_filter_bit_for_bit(form, horizon):
    fast, mpc = _filter_run(form, horizon, ordinary=False)
    slow, ref_mpc = _filter_run(form, horizon, ordinary=True)
    kernel = mpc._kernel(False)
    assert kernel is not None and kernel.n_runs > len(fast) // 2  # the kernel did the work
    assert not ref_mpc._kernels  # ... and the ordinary path never built one
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow, strict=True):
        assert all(_same(x, y) for x, y in zip(a, b, strict=True))
    # random proposals drive the DI into steps its fast answer does not settle: the
    # kernel's rejected answers went down the same fallback chain
    assert mpc.n_backend_fallbacks == ref_mpc.n_backend_fallbacks > 0
    # ... and both kinds of step ran: the kernel's free optimum and its solver
    assert 0 < mpc.n_free == ref_mpc.n_free < len(fast)


def test_the_policy_through_the_kernel_is_the_ordinary_solve_bit_for_bit():
    env = DoubleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=8, form=DCBF(0.1))
    twin = MPC(ctrl.spec, DCBF(0.1), 8)
    obs, _ = env.reset(seed=0)
    prev = None
    for _ in range(60):
        action, _ = ctrl.predict(obs)
        inputs = ctrl.spec.decoder.decode(obs, 8)
        prev = twin.solve(inputs.x0, inputs.x_ref, inputs.barrier_params, warm_start=prev)
        sol = ctrl.last_solution
        skip = ("solve_time", "fallback", "applied")  # the last two are the controller's
        assert all(map(_same, _fields(sol, skip), _fields(prev, skip)))
        obs, *_ = env.step(action)
    assert ctrl.mpc._kernel(True).n_runs >= 55  # every warm-started step but a few


def test_bad_observations_get_the_decoders_errors_and_leave_the_backoff_alone():
    env = DoubleIntegratorEnv()
    ctrl = MPCController.from_env(env, horizon=4, form=DCBF(0.1))
    obs, _ = env.reset(seed=0)
    ctrl.predict(obs)
    ctrl.predict(obs)  # warm: the next call takes the kernel
    ctrl.mpc.backoff.dual_left = 3
    with pytest.raises(ValueError, match="observation of shape"):
        ctrl.predict(obs[:-1])
    bad = obs.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="x0 must be a finite array"):
        ctrl.predict(bad)
    assert ctrl.mpc.backoff.dual_left == 3  # the failed calls counted no solve


def test_the_kernel_is_built_only_where_it_applies():
    env = DoubleIntegratorEnv()
    spec = env.control_spec()
    mpc = MPC(spec, DCBF(0.1), 4)
    assert mpc._kernel(True) is not None
    ipopt = MPC(spec, DCBF(0.1), 4, backend="ipopt")  # no generated fast solver
    assert ipopt._kernel(True) is None
    sqp = MPC(spec, DCBF(0.1), 4, backend="sqp-qrqp")  # interpreted: keeps statistics
    assert sqp._kernel(True) is None
    filt = MPC.filter(spec, DCBF(0.1), 2)
    assert filt._kernel(True) is None  # a filter's reference (n_u) is not the decoded x_ref


def test_param_index_lays_p_out_as_param_vector_does():
    spec = DoubleIntegratorEnv().control_spec()
    for mpc, decoded in ((MPC(spec, DCBF(0.1), 3), True), (MPC.filter(spec, "gocbf", 3), False)):
        tr = mpc.transcription
        obs = np.arange(1.0, 10.0)  # [x (4), goal (2), obstacle (3)]
        ref = None if decoded else np.array([0.25, -0.5])
        inputs = spec.decoder.decode(obs, 3)
        p = tr.param_vector(inputs.x0, inputs.x_ref if decoded else ref, inputs.barrier_params)
        source = np.concatenate([obs, [] if decoded else ref, [0.0]])
        assert np.array_equal(source[param_index(tr, spec.decoder, decoded)], p)


def test_step_kernel_build_declines_other_decoders():
    from ocbf_gym.spec import SliceDecoder

    class Shifted(SliceDecoder):  # reads the observation its own way
        pass

    spec = DoubleIntegratorEnv().control_spec()
    mpc = MPC(spec, DCBF(0.1), 2)
    d = spec.decoder
    other = Shifted(d.n_x, d.reference_indices, d.n_barriers, d.n_params)
    assert StepKernel.build(mpc.transcription, mpc.fast_solver, other, mpc._warm, True) is None


def _certified_run(env, form, horizon: int, ordinary: bool, episodes: int = 4):
    """(applied, certified, fallback, every solution field) of each step of a certified filter
    under seeded random proposals."""
    f = SafetyFilter(env, form=form, horizon=horizon)
    assert f.certified
    if ordinary:
        _ordinary(f.controller)
    log, space = [], f.action_space
    for ep in range(episodes):
        rng = np.random.default_rng(ep)
        f.reset(seed=ep)
        for _ in range(50):
            _, _, term, trunc, _ = f.step(rng.uniform(space.low, space.high).astype(np.float32))
            r = f.last_result
            log.append((r.applied, r.certified, r.fallback, *_fields(r.solution)))
            if term or trunc:
                break
    runs = sum(k.n_runs for m in f.controller._certified.mpcs for k in m._kernels.values() if k)
    return log, runs


@pytest.mark.parametrize(
    ("make_env", "form", "horizon"),
    [
        (lambda: DoubleIntegratorEnv(start_noise=0.5), DCBF(0.1), 1),
        (lambda: DoubleIntegratorEnv(start_noise=0.5), "gocbf", 8),
        (lambda: TripleIntegratorEnv(), "dcbf", 4),  # two certificate modes
        (lambda: AdaptiveCruiseEnv(), "dcbf", 3),
    ],
)
def test_the_certified_filter_through_the_kernel_is_the_ordinary_filter_bit_for_bit(
    make_env, form, horizon
):
    fast, runs = _certified_run(make_env(), form, horizon, ordinary=False)
    slow, none = _certified_run(make_env(), form, horizon, ordinary=True)
    assert runs > len(fast) // 2 and none == 0  # the kernel did the steady-state work
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow, strict=True):
        assert all(_same(x, y) for x, y in zip(a, b, strict=True))


def test_a_warm_start_is_read_as_given_not_as_the_kernel_last_wrote_it():
    """The kernel copies its own last answer's [w, lam_x, lam_g] in one operation; a warm
    start that shares its w but carries other multipliers (``dataclasses.replace``) or whose
    arrays were changed in place is read as it is, as the ordinary path reads it."""
    env = DoubleIntegratorEnv()
    obs, _ = env.reset(seed=0)
    fast = MPCController.from_env(env, horizon=4, form=DCBF(0.1))
    twin = MPC(fast.spec, DCBF(0.1), 4)
    inputs = fast.spec.decoder.decode(obs, 4)
    kernel = None

    def other_lam(sol):
        return dataclasses.replace(sol, lam_x=np.zeros_like(sol.lam_x))

    def moved(sol):
        sol.w[:] = sol.w + 0.05  # the arrays the kernel's record copy holds, changed
        return sol

    for variant in (other_lam, moved):
        sol = fast.mpc.solve_observation(obs)
        sol = fast.mpc.solve_observation(obs, warm_start=sol)  # the kernel's last answer
        kernel = fast.mpc._kernel(True)
        assert kernel._last[0] is sol.w
        warm = variant(sol)
        runs = kernel.n_runs
        got = fast.mpc.solve_observation(obs, warm_start=warm)
        ref = twin.solve(inputs.x0, inputs.x_ref, inputs.barrier_params, warm_start=warm)
        assert kernel.n_runs == runs + 1  # the kernel solved it
        assert np.array_equal(kernel.w_prev, warm.w)
        skip = ("solve_time",)
        assert all(map(_same, _fields(got, skip), _fields(ref, skip)))
