"""CLF-CBF-QP for adaptive cruise control (ocbf_gym.acc) and the claims of Sec. 5.2 (2), Fig. 8.

The mapping of ref. [5]'s continuous-time QPs onto the package's discrete forms is checked
against an independent solve of ref. [5]'s QP written straight from its equations (exact
active-set enumeration in numpy, below).  The closed-loop claims run the faithful set-up
(dt = 0.01 s, one IPOPT solve per step).  To keep the file fast the closed-loop tests run the
cases each claim is about, no longer than the claim needs: the fixed rate at all four v0 (until
its first failure for 30 and 32; 12 s, ref. [5]'s episode length, for 26 and 28), the optimal
decay at v0 = 32 for 12 s, both GOCBF controllers at v0 = 32 for the full 30 s (their claims are
about the final h).  12 s suffices for feasibility: the fixed rate's feasibility margin is
smallest at 3.3-4 s in every run of the full 30 s sweep and grows tenfold by 12 s, and the
optimal decay's omega is back at 1 by then (both asserted below); the
other starts and the full 30 s of every run are ``ocbf-gym reproduce acc`` (docs/readme/acc.md,
0 failed QPs there too).
"""

from __future__ import annotations

import functools
import itertools

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import acc, forms
from ocbf_gym.experiments.acc import run_episode

M, G, F0, F1, F2, VL, CA, CD, DT = 1650.0, 9.81, 0.1, 5.0, 0.25, 16.0, 0.25, 0.25, 0.01
V_D = 30.0


def reference_qp(x, kind, gamma=0.5, p_omega=1e8, s0=25.0, w_s=1e4, p=1.0):
    """Ref. [5]'s continuous-time CLF-CBF-QP at state x, written from its equations.

    Variables y = [u, delta] (+ omega for "omega", + S for "gocbf"); cost
    ((u - F_r)/m)^2 + p delta^2 (+ p_omega (omega - 1)^2 or W_S (S - s0)^2); rows A y <= b.
    Solved exactly by enumerating active sets (in coordinates where the Hessian is I).
    Returns (y, feasible); omega is free, as in ref. [5].
    """
    v, z = x[1], x[2]
    fr = F0 + F1 * v + F2 * v**2
    h = z - 1.8 * v
    lfh, lgh = VL - v + 1.8 * fr / M, -1.8 / M
    e = v - V_D
    phi0, phi1 = -2 * e * fr / M + e**2, 2 * e / M
    H = [2 / M**2, 2 * p]
    f = [-2 * fr / M**2, 0.0]
    A = [[phi1, -1.0], [1.0, 0.0], [-1.0, 0.0]]
    b = [-phi0, CA * M * G, CD * M * G]
    if kind == "fixed":  # L_f h + L_g h u + gamma h >= 0
        A.append([-lgh, 0.0])
        b.append(lfh + gamma * h)
    elif kind == "omega":  # L_f h + L_g h u + omega gamma h >= 0
        H.append(2 * p_omega)
        f.append(-2 * p_omega)
        A = [[*r, 0.0] for r in A] + [[-lgh, 0.0, -gamma * h]]
        b.append(lfh)
    elif kind == "gocbf":  # h + dt (L_f h + L_g h u) >= S >= 0
        H.append(2 * w_s)
        f.append(-2 * w_s * s0)
        A = [[*r, 0.0] for r in A] + [[-DT * lgh, 0.0, 1.0], [0.0, 0.0, -1.0]]
        b += [h + DT * lfh, 0.0]
    H, f, A, b = np.diag(H), np.array(f), np.array(A), np.array(b)
    n = len(f)
    D = np.diag(1 / np.sqrt(np.diag(H)))
    Ht, ft, At = D @ H @ D, D @ f, A @ D
    scale = np.linalg.norm(At, axis=1)
    At, bt = At / scale[:, None], b / scale
    for k in range(n + 1):
        for act in map(list, itertools.combinations(range(len(bt)), k)):
            K = np.block([[Ht, At[act].T], [At[act], np.zeros((k, k))]])
            try:
                sol = np.linalg.solve(K, np.concatenate([-ft, bt[act]]))
            except np.linalg.LinAlgError:
                continue
            yt, lam = sol[:n], sol[n:]
            if np.all(At @ yt <= bt + 1e-9) and np.all(lam >= -1e-9):
                return D @ yt, True  # a KKT point of a strictly convex QP: the minimiser
    return None, False


@pytest.fixture(scope="module")
def env():
    return gym.make("ocbf_gym/AdaptiveCruise-v0").unwrapped


def _states(n=40, seed=0):
    """States around the braking phase of Fig. 8: v in [15, 33] m/s, h in [-2, 60] m."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(15.0, 33.0, n)
    h = rng.uniform(-2.0, 60.0, n)
    return [np.array([0.0, vi, hi + 1.8 * vi]) for vi, hi in zip(v, h, strict=True)]


# ----------------------------------------------------------------------------- the mapping
def test_fixed_rate_row_is_dt_times_the_continuous_row(env):
    sys_ = env.system
    form = acc.fixed_rate_form(0.5, sys_.dt)
    rng = np.random.default_rng(1)
    for x in _states(20):
        u = rng.uniform(sys_.u_lb[0], sys_.u_ub[0])
        h0 = env.barrier(x, ())
        h1 = env.barrier(sys_.step(x, [u]), ())
        fr = sys_.rolling_resistance(x[1])
        cont = (VL - x[1] + 1.8 * fr / M) - 1.8 / M * u + 0.5 * h0
        assert form.constraint(0, h0, h0, h1, None) == pytest.approx(DT * cont, abs=1e-9)


@pytest.mark.parametrize("sigma", [1.0, 1e-2, 1e-4])
def test_optimal_decay_row_and_cost_equal_ref5(env, sigma):
    sys_ = env.system
    form = acc.optimal_decay_form(0.5, 1e8, 1.0, sys_.dt, sigma=sigma)
    rng = np.random.default_rng(2)
    for x in _states(20):
        u = rng.uniform(sys_.u_lb[0], sys_.u_ub[0])
        omega_c = rng.uniform(0.0, 3.0)
        omega_d = (1.0 / (0.5 * DT) - omega_c) / sigma  # the inverse of omega_continuous
        assert acc.omega_continuous(omega_d, form, 0.5, DT) == pytest.approx(omega_c)
        h0 = env.barrier(x, ())
        h1 = env.barrier(sys_.step(x, [u]), ())
        fr = sys_.rolling_resistance(x[1])
        cont = (VL - x[1] + 1.8 * fr / M) - 1.8 / M * u + omega_c * 0.5 * h0
        assert form.constraint(0, h0, h0, h1, omega_d) == pytest.approx(DT * cont, abs=1e-8)
        assert form.cost(omega_d) == pytest.approx(1e8 * (omega_c - 1.0) ** 2, rel=1e-8)


@pytest.mark.parametrize("name, kind", [("cbf", "fixed"), ("odcbf", "omega"), ("gocbf25", "gocbf")])
def test_mpc_equals_an_independent_solve_of_ref5_qp(env, name, kind):
    ctrl = acc.make_controller(env, name)
    n_feasible = 0
    for x in _states(40, seed=3):
        y, feasible = reference_qp(x, kind)
        ok, _ = acc.qp_feasible(env.system, x, ctrl.form, tol=1e-9)
        assert ok == feasible, x
        sol = ctrl.mpc.solve(x, [0.0, V_D, 0.0])
        assert sol.success == feasible, (x, sol.status)
        if not feasible:
            continue
        n_feasible += 1
        assert sol.u0[0] == pytest.approx(y[0], abs=1e-3)  # newtons, out of ~4000
        assert sol.extra["delta"][0, 0] == pytest.approx(y[1], abs=1e-6, rel=1e-6)
        if kind == "omega":
            omega = acc.omega_continuous(sol.v[0, 0], ctrl.form, 0.5, DT)
            assert omega == pytest.approx(y[2], abs=1e-7)
        if kind == "gocbf":
            assert sol.v[0, 0] == pytest.approx(y[2], abs=1e-6)
    assert n_feasible >= 10
    if kind == "fixed":
        assert n_feasible < 40  # the sample holds infeasible states of the fixed rate too


def test_qp_feasible_is_the_bound_against_full_braking(env):
    x = np.array([0.0, 32.0, 60.0])  # h = 2.4 m, closing at 16 m/s
    form = acc.fixed_rate_form(0.5, DT)
    ok, margin = acc.qp_feasible(env.system, x, form)
    fr = env.system.rolling_resistance(32.0)
    cont = (VL - 32.0 + 1.8 * fr / M) + 1.8 / M * CD * M * G + 0.5 * 2.4
    assert margin == pytest.approx(DT * cont, abs=1e-9) and ok == (cont >= 0)
    for f in (acc.make_form("odcbf", DT), forms.GOCBF(s0=25.0, weight=1e4)):
        assert acc.qp_feasible(env.system, x, f)[0]  # h_1 >= 0 reachable by braking


def test_bad_controller_name(env):
    with pytest.raises(ValueError, match="gocbf25"):
        acc.make_controller(env, "nope")


def test_clf_constraint_validation():
    from ocbf_gym.systems import AdaptiveCruise

    with pytest.raises(ValueError, match="rate"):
        acc.CLFConstraint(AdaptiveCruise(), rate=float("nan"))


@pytest.mark.parametrize(
    "dt, exc",
    [
        (0.0, ValueError),
        (-0.01, ValueError),
        (float("nan"), ValueError),
        (float("inf"), ValueError),
        (None, TypeError),
        (True, TypeError),
        ("0.01", TypeError),
    ],
)
@pytest.mark.parametrize("name", list(acc.CONTROLLERS))
def test_make_form_bad_dt_raises(name, dt, exc):
    with pytest.raises(exc, match="dt"):
        acc.make_form(name, dt)


def test_make_form_valid_dt_unchanged():
    assert acc.make_form("cbf", DT) == acc.fixed_rate_form(0.5, DT)


def _non_acc_helpers():
    from ocbf_gym.systems import TripleIntegrator

    tri = TripleIntegrator()
    tri_env = gym.make("ocbf_gym/TripleIntegrator-v0")
    return [
        ("make_controller", lambda: acc.make_controller(tri_env, "cbf")),
        ("filter_form", lambda: acc.filter_form("cbf", tri)),
        ("ACCObjective", lambda: acc.ACCObjective(tri)),
        ("CLFConstraint", lambda: acc.CLFConstraint(tri)),
        ("qp_feasible", lambda: acc.qp_feasible(tri, [0.0, 1.0, 2.0], forms.DCBF(0.1))),
    ]


@pytest.mark.parametrize("case", range(5))
def test_acc_helpers_reject_other_systems(case):
    _label, call = _non_acc_helpers()[case]
    with pytest.raises(TypeError, match="AdaptiveCruise"):
        call()


@pytest.mark.parametrize(
    "x, tol, exc, match",
    [
        ([0.0, np.nan, 60.0], 0.0, ValueError, "x must"),
        ([0.0, 32.0], 0.0, ValueError, "x must"),
        ([0.0, 32.0, 60.0, 1.0], 0.0, ValueError, "x must"),
        ([0.0, 32.0, 60.0], float("nan"), ValueError, "tol"),
        ([0.0, 32.0, 60.0], -1.0, ValueError, "tol"),
        ([0.0, 32.0, 60.0], None, TypeError, "tol"),
    ],
)
def test_qp_feasible_bad_inputs_raise(env, x, tol, exc, match):
    with pytest.raises(exc, match=match):
        acc.qp_feasible(env.system, x, acc.fixed_rate_form(0.5, DT), tol=tol)


# ----------------------------------------------------------------------------- Fig. 8 claims
@functools.cache
def _episode(name, v0, duration=30.0, stop_after_failure=None):
    return run_episode(name, v0, duration, stop_after_failure=stop_after_failure)


@pytest.mark.parametrize("v0", [30.0, 32.0])
def test_fixed_rate_becomes_infeasible_for_30_and_32(env, v0):
    ep = _episode("cbf", v0, stop_after_failure=50)
    assert len(ep["t"]) < 3000
    fail = ~ep["success"]
    assert fail.any(), "the fixed-rate CLF-CBF-QP stayed feasible"
    k = int(np.argmax(fail))
    # the independent check agrees at every step: a real infeasibility, not a solver glitch
    np.testing.assert_array_equal(ep["success"], ep["feasible"])
    assert ep["t"][k] < 5.0  # measured: 2.78 s (v0 = 30) and 1.98 s (v0 = 32)
    # reported, not raised: the episode went on with full braking
    assert len(ep["t"]) > k + 50
    assert ep["fallback"][k] == "backup"
    assert ep["u"][k] == pytest.approx(-CD * M * G)
    assert not ep["crashed"]


@pytest.mark.parametrize("v0", [26.0, 28.0])
def test_fixed_rate_stays_feasible_for_26_and_28(v0):
    ep = _episode("cbf", v0, 12.0)
    assert len(ep["t"]) == 1200
    assert ep["success"].all() and ep["feasible"].all()
    assert ep["h"].min() >= -1e-6
    # the critical phase is over: the margin bottomed out (measured 0.004 / 0.002 m at 4.0 /
    # 3.7 s) and has grown at least tenfold by 12 s
    k = int(np.argmin(ep["margin"]))
    assert ep["t"][k] < 6.0 and ep["margin"][-1] > 10 * ep["margin"][k]


def test_optimal_decay_stays_feasible_where_the_fixed_rate_fails():
    ep = _episode("odcbf", 32.0, 12.0)
    assert len(ep["t"]) == 1200
    assert ep["feasible"].all(), "the optimal-decay QP became infeasible"
    assert ep["success"].all(), set(ep["status"][~ep["success"]])
    assert min(ep["h"].min(), ep["h_final"]) >= -1e-6
    omega = ep["var"]
    assert omega.max() > 1.01  # the decay was relaxed (measured max omega: 1.34)
    # ... and the critical phase is over (measured omega - 1 = 1.3e-6 at 12 s)
    assert omega[-1] == pytest.approx(1.0, abs=1e-4)
    assert omega.max() < 1.0 / (0.5 * DT)  # our bound omega <= 200 is never active


def test_gocbf_feasible_and_s0_40_keeps_a_larger_gap_and_slows_sooner():
    e25, e40 = _episode("gocbf25", 32.0), _episode("gocbf40", 32.0)
    for ep in (e25, e40):
        assert len(ep["t"]) == 3000
        assert ep["feasible"].all() and ep["success"].all()
        assert min(ep["h"].min(), ep["h_final"]) >= -1e-6
    # paper: final h above 0 for s0 = 25 and above 9.7 for s0 = 40
    assert e25["h_final"] >= -1e-6
    assert e40["h_final"] > 9.7
    assert e40["h_final"] > e25["h_final"] + 5.0
    # slows down sooner: the speed is lower at every time of the braking phase
    brake = (e25["t"] > 0.5) & (e25["t"] < 5.0)
    assert np.all(e40["v"][brake] < e25["v"][brake])


def test_experiment_writes_figures_table_and_data(tmp_path):
    import ocbf_gym.experiments.acc as exp

    summary = exp.run(tmp_path, jobs=1, duration=0.3, controllers=("cbf", "gocbf40"), v0s=(32.0,))
    text = summary.read_text()
    assert "| cbf | 32 |" in text and "| gocbf40 | 32 |" in text
    assert (tmp_path / "fig8_cbf.png").exists()
    assert (tmp_path / "data" / "cbf_v032.npz").exists()


# ----------------------------------------------------------------------------- safety filter
FILTER_STEPS = 500  # 5 s: the closing phase (h falls from 42-53 m to a few m)


def _filtered(name, policy, v0, steps=FILTER_STEPS, stop_after_failure=None):
    from ocbf_gym.mpc import MPCSettings
    from ocbf_gym.wrappers import SafetyFilter

    env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=v0)
    form = acc.filter_form(name, env.unwrapped.system)
    settings = MPCSettings(solver_options=acc.SOLVER_OPTIONS)
    senv = SafetyFilter(env, form=form, horizon=1, settings=settings)
    obs, _ = senv.reset(seed=int(v0))
    senv.action_space.seed(int(v0))
    rec = {"h": [], "success": [], "fallback": [], "applied": [], "status": [], "feasible": []}
    first = None
    for k in range(steps):
        a = senv.action_space.high if policy == "throttle" else senv.action_space.sample()
        rec["feasible"].append(acc.qp_feasible(env.unwrapped.system, obs[:3], form, 1e-7)[0])
        obs, _, terminated, _, info = senv.step(a)
        s = info["safety"]
        rec["h"].append(info["h_min"])
        rec["success"].append(s["success"])
        rec["fallback"].append(s["fallback"])
        rec["applied"].append(float(s["applied"][0]))
        rec["status"].append(s["status"])
        if not s["success"] and first is None:
            first = k
        if terminated or (first is not None and stop_after_failure is not None):
            if terminated or k - first >= stop_after_failure:
                break
    return {k: np.asarray(v) for k, v in rec.items()}


@pytest.mark.parametrize("v0", [26.0, 28.0, 30.0, 32.0])
def test_optimal_decay_filter_keeps_h_nonnegative_under_full_throttle(v0):
    ep = _filtered("odcbf", "throttle", v0)
    assert ep["success"].all()
    assert ep["h"].min() >= -1e-6, ep["h"].min()
    assert ep["h"].min() < 0.2 * ep["h"][0]  # the filter had work to do (h came down)


@pytest.mark.parametrize("v0", [26.0, 28.0, 30.0, 32.0])
def test_gocbf_filter_keeps_h_nonnegative_under_a_random_policy(v0):
    ep = _filtered("gocbf25", "random", v0)
    assert ep["h"].min() >= -1e-6, ep["h"].min()


def test_gocbf_filter_full_throttle_v0_32_finding():
    # FINDING (not the hoped-for claim): a horizon-1 GOCBF filter (s0 = 25, W_S = 1e4 m^2)
    # lets a full-throttle proposal run while h_1 >= S can still be met, S sliding down from
    # s0; h >= 0 is not controlled-invariant at 32 m/s under the braking bound, so the QP
    # becomes infeasible (IPOPT: Infeasible_Problem_Detected, confirmed by qp_feasible) and h
    # goes negative despite the full-braking fallback (measured: first failure at 3.5 s, min h
    # -4.7 m in the next second).  At v0 = 26 it stays safe (min h 8.8 m over 8 s).
    ep = _filtered("gocbf25", "throttle", 32.0, steps=800, stop_after_failure=100)
    k = int(np.argmax(~ep["success"]))
    assert not ep["success"].all()
    assert ep["status"][k] == "Infeasible_Problem_Detected" and not ep["feasible"][k]
    assert ep["fallback"][k] == "backup" and ep["applied"][k] == pytest.approx(-CD * M * G)
    assert ep["h"].min() < 0.0


@pytest.mark.parametrize("v0", [30.0, 32.0])
def test_fixed_rate_filter_reports_infeasibility_and_brakes(v0):
    ep = _filtered("cbf", "throttle", v0, steps=800, stop_after_failure=30)
    fail = ~ep["success"]
    assert fail.any()  # reported in info["safety"], not raised
    k = int(np.argmax(fail))
    assert len(ep["h"]) > k + 30  # the episode went on
    assert all(f == "backup" for f in ep["fallback"][fail])
    np.testing.assert_array_equal(ep["success"], ep["feasible"])  # real infeasibility
    np.testing.assert_allclose(ep["applied"][fail], -CD * M * G)
    assert ep["h"].min() >= -1e-6  # full braking from there keeps the headway here
