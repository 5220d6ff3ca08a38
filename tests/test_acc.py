"""CLF-CBF-QP for adaptive cruise (ocbf_gym.controllers.clf_cbf_qp) and the claims of Sec. 5.2 (2).

The mapping of ref. [5]'s continuous-time QPs onto the package's discrete forms is checked
against an independent solve of ref. [5]'s QP written straight from its equations (exact
active-set enumeration in rational arithmetic, below).  The closed-loop claims of Fig. 8 run
the faithful set-up (dt = 0.01 s, one IPOPT solve per step) for the paper's 30 s, on the cases
each claim is about: the fixed rate at all four v0 (until shortly after its first failure for
30 and 32), the optimal decay at v0 = 32 (where the fixed rate fails), both GOCBF controllers at
v0 = 32; every case of Fig. 8 is ``ocbf-gym reproduce acc``, whose verdicts use the same rules
(``ocbf_gym.experiments.adaptive_cruise.claims``).
"""

from __future__ import annotations

import functools
import itertools
from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.controllers import clf_cbf_qp as acc
from ocbf_gym.experiments.adaptive_cruise import run_episode
from ocbf_gym.mpc import MPCSettings

M, G, F0, F1, F2, VL, CA, CD, DT = 1650.0, 9.81, 0.1, 5.0, 0.25, 16.0, 0.25, 0.25, 0.01
V_D = 30.0
#: The model constants of the reference QP (the env's defaults, Eq. 24 and ref. [5]).
MODEL = {"m": M, "g": G, "f0": F0, "f1": F1, "f2": F2, "v_lead": VL, "c_a": CA, "c_d": CD}
MODEL |= {"dt": DT, "v_d": V_D}


def _ref5_qp_data(x, kind, gamma, p_omega, s0, w_s, p, omega_max, model):
    """Ref. [5]'s QP at state x as exact rationals: diag(H), f, A, b of
    min 1/2 y'Hy + f'y s.t. A y <= b (the constant of the cost dropped)."""
    q = {k: Fraction(val) for k, val in model.items()}
    v, z = Fraction(float(x[1])), Fraction(float(x[2]))
    gamma, p_omega, s0, w_s, p = map(Fraction, (gamma, p_omega, s0, w_s, p))
    m = q["m"]
    fr = q["f0"] + q["f1"] * v + q["f2"] * v * v
    h = z - Fraction(9, 5) * v
    lfh, lgh = q["v_lead"] - v + Fraction(9, 5) * fr / m, -Fraction(9, 5) / m
    e = v - q["v_d"]
    phi0, phi1 = -2 * e * fr / m + e * e, 2 * e / m
    H = [2 / m**2, 2 * p]
    f = [-2 * fr / m**2, Fraction(0)]
    A = [[phi1, -1], [1, 0], [-1, 0]]
    b = [-phi0, q["c_a"] * m * q["g"], q["c_d"] * m * q["g"]]
    if kind == "fixed":  # L_f h + L_g h u + gamma h >= 0
        A.append([-lgh, 0])
        b.append(lfh + gamma * h)
    elif kind == "omega":  # L_f h + L_g h u + omega gamma h >= 0
        H.append(2 * p_omega)
        f.append(-2 * p_omega)
        A = [[*r, 0] for r in A] + [[-lgh, 0, -gamma * h]]
        b.append(lfh)
        if omega_max is not None:
            A.append([0, 0, 1])
            b.append(Fraction(omega_max))
    elif kind == "gocbf":  # h + dt (L_f h + L_g h u) >= S >= 0
        dt = q["dt"]
        H.append(2 * w_s)
        f.append(-2 * w_s * s0)
        A = [[*r, 0] for r in A] + [[-dt * lgh, 0, 1], [0, 0, -1]]
        b += [h + dt * lfh, Fraction(0)]
    else:
        raise ValueError(f"kind must be 'fixed', 'omega' or 'gocbf', got {kind!r}")
    return H, f, [[Fraction(a) for a in r] for r in A], b


def _solve_exactly(M, r):
    """The solution of the square system M lam = r in rationals, or None if M is singular."""
    k = len(r)
    aug = [[*row, ri] for row, ri in zip(M, r, strict=True)]
    for c in range(k):
        piv = next((i for i in range(c, k) if aug[i][c] != 0), None)
        if piv is None:
            return None
        aug[c], aug[piv] = aug[piv], aug[c]
        for i in range(k):
            if i != c and aug[i][c] != 0:
                t = aug[i][c] / aug[c][c]
                aug[i] = [a - t * bc for a, bc in zip(aug[i], aug[c], strict=True)]
    return [aug[i][k] / aug[i][i] for i in range(k)]


def reference_qp(
    x, kind, gamma=0.5, p_omega=1e8, s0=25.0, w_s=1e4, p=1.0, omega_max=None, model=None
):
    """Ref. [5]'s continuous-time CLF-CBF-QP at state x, written from its equations.

    Variables y = [u, delta] (+ omega for "omega", + S for "gocbf"); cost
    ((u - F_r)/m)^2 + p delta^2 (+ p_omega (omega - 1)^2 or W_S (S - s0)^2); rows A y <= b.
    omega is free, as in ref. [5], unless ``omega_max`` bounds it.  ``model`` overrides the
    constants of :data:`MODEL`.

    Solved exactly: the data are the rationals the floats x and the constants stand for, and
    the active sets are enumerated in rational arithmetic (y = -H^-1 (f + A_act' lam) with
    (A_act H^-1 A_act') lam = -(b_act + A_act H^-1 f)).  The QP is strictly convex with linear
    rows, so it is feasible iff some active set with independent rows gives lam >= 0 and
    A y <= b, and that point is the minimiser; exact arithmetic makes this decision a property
    of the inputs alone, with no tolerance and no dependence on the linear algebra library
    (the KKT systems are ill-conditioned: p_omega = 1e8 against 1/m^2 = 3.7e-7).
    Returns (y, feasible), y as floats (None when infeasible).
    """
    H, f, A, b = _ref5_qp_data(
        x, kind, gamma, p_omega, s0, w_s, p, omega_max, {**MODEL, **(model or {})}
    )
    n, rows = len(f), range(len(b))

    def dot(a, y):
        return sum(ai * yi for ai, yi in zip(a, y, strict=True))

    hinv_f = [fj / hj for fj, hj in zip(f, H, strict=True)]
    hinv_a = [[aj / hj for aj, hj in zip(a, H, strict=True)] for a in A]
    for k in range(n + 1):
        for act in itertools.combinations(rows, k):
            gram = [[dot(hinv_a[i], A[j]) for j in act] for i in act]
            lam = _solve_exactly(gram, [-(b[i] + dot(A[i], hinv_f)) for i in act])
            if lam is None or any(li < 0 for li in lam):
                continue
            y = [-hinv_f[j] - dot(lam, [hinv_a[i][j] for i in act]) for j in range(n)]
            if all(dot(A[i], y) <= b[i] for i in rows):
                return np.array([float(yj) for yj in y]), True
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


#: ODCBF keeps omega_d >= 0, i.e. omega_c <= 1/(gamma dt) (the clf_cbf_qp module docstring): the
#: package's optimal-decay QP is ref. [5]'s with that bound, which the comparison adds.
OMEGA_MAX = 1.0 / (0.5 * DT)


@pytest.mark.parametrize("name, kind", [("cbf", "fixed"), ("odcbf", "omega"), ("gocbf25", "gocbf")])
def test_mpc_equals_an_independent_solve_of_ref5_qp(env, name, kind):
    ctrl = acc.make_controller(env, name)
    # The MPC accepts a point that violates a row by up to check_tol (the CBF row is in metres),
    # so a state whose feasibility margin is within check_tol of 0 is on the boundary to solver
    # precision and either answer is right there: such states are not compared.
    band = ctrl.mpc.settings.check_tol
    states = _states(40, seed=3)
    n_feasible = n_compared = 0
    for x in states:
        ok, margin = acc.qp_feasible(env.system, x, ctrl.form)
        if abs(margin) <= band:
            continue
        n_compared += 1
        y, feasible = reference_qp(x, kind, omega_max=OMEGA_MAX if kind == "omega" else None)
        assert ok == feasible, (x, margin)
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
    assert n_compared >= 0.9 * len(states)  # the band is thin: it excludes hardly any state
    assert n_feasible >= 10
    if kind == "fixed":
        assert n_feasible < n_compared  # the sample holds infeasible states of the fixed rate too


#: A state of _states(40, seed=3) where ref. [5]'s optimal-decay QP has its minimiser at a
#: vertex of ill-conditioned rows (full braking, CLF and CBF rows active; the CBF row is
#: nearly parallel to the braking bound in the Hessian's metric): a floating-point active-set
#: solve with absolute tolerances called it infeasible with another linear algebra library.
ILL_CONDITIONED_STATE = np.array([0.0, 28.91898617, 60.53138841])


def test_reference_qp_at_an_ill_conditioned_vertex(env):
    x = ILL_CONDITIONED_STATE
    y, feasible = reference_qp(x, "omega")
    assert feasible  # with omega free the QP is feasible whenever h > 0 (here h = 8.48 m)
    v, h = x[1], x[2] - 1.8 * x[1]
    fr = F0 + F1 * v + F2 * v**2
    u = -CD * M * G
    assert y[0] == pytest.approx(u, rel=1e-12)  # full braking
    e = v - V_D
    assert y[1] == pytest.approx(-2 * e * fr / M + e**2 + 2 * e / M * u, rel=1e-9)  # CLF active
    omega = -((VL - v + 1.8 * fr / M) - 1.8 / M * u) / (0.5 * h)  # CBF row active
    assert y[2] == pytest.approx(omega, rel=1e-9)
    assert reference_qp(x, "omega", omega_max=OMEGA_MAX) == (pytest.approx(y), True)
    ok, margin = acc.qp_feasible(env.system, x, acc.make_form("odcbf", DT))
    assert ok and margin == pytest.approx(8.40, abs=0.01)  # h(x_1) under full braking [m]


def _ulp_neighbours(value, ulps):
    """The floats 1..ulps units in the last place below and above ``value``."""
    out = []
    for direction in (-np.inf, np.inf):
        w = float(value)
        for _ in range(ulps):
            w = float(np.nextafter(w, direction))
            out.append(w)
    return out


#: The same model in tonnes, kilonewtons and kilonewton-seconds: the constants round
#: differently, the QP is the same (u in kN; every other variable unchanged).
MODEL_IN_KN = {"m": M / 1e3, "f0": F0 / 1e3, "f1": F1 / 1e3, "f2": F2 / 1e3}


@pytest.mark.parametrize("kind", ["fixed", "omega", "gocbf"])
def test_reference_qp_decision_and_solution_survive_rounding_of_its_inputs(kind):
    # Inputs moved by a few ulps, and the same QP in other units, stand for the rounding any
    # other implementation of the data would make; the reference's decision must not change
    # and its solution must not move by more than the MPC comparison above resolves.
    tol = np.array([1e-3, 1e-6, 1e-7 if kind == "omega" else 1e-6])
    for x in [ILL_CONDITIONED_STATE, *_states(40, seed=3)]:
        y, feasible = reference_qp(x, kind)
        variants = [(reference_qp(x, kind, model=MODEL_IN_KN), 1e3)]
        for i in (1, 2):
            for w in _ulp_neighbours(x[i], 4):
                variants.append((reference_qp(np.where(np.arange(3) == i, w, x), kind), 1.0))
        for name in ("m", "f2", "v_lead", "c_d"):
            for w in _ulp_neighbours(MODEL[name], 1):
                variants.append((reference_qp(x, kind, model={name: w}), 1.0))
        for param in ("gamma", "p_omega", "w_s"):
            default = {"gamma": 0.5, "p_omega": 1e8, "w_s": 1e4}[param]
            for w in _ulp_neighbours(default, 1):
                variants.append((reference_qp(x, kind, **{param: w}), 1.0))
        for (y2, feasible2), u_unit in variants:
            assert feasible2 == feasible, x
            if feasible:
                y2 = y2.copy()
                y2[0] *= u_unit
                assert np.all(np.abs(y2 - y) <= tol[: len(y)]), (x, y2 - y)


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
#: h >= -SAFE_TOL is safe: the largest violation a successful solve may have.
SAFE_TOL = MPCSettings().check_tol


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
    # while closing in: with v <= v_l and h >= 0 every term of the CBF row at full braking,
    # v_l - v + 1.8 (F_r(v)/m + c_d g) + gamma h, is >= 0, so the QP has a solution
    assert ep["v"][k] > VL
    # reported, not raised: the episode went on with full braking
    assert len(ep["t"]) > k + 50
    assert ep["fallback"][k] == "backup"
    assert ep["u"][k] == pytest.approx(-CD * M * G)
    assert not ep["crashed"]


@pytest.mark.parametrize("v0", [26.0, 28.0])
def test_fixed_rate_stays_feasible_for_26_and_28(v0):
    ep = _episode("cbf", v0)
    assert len(ep["t"]) == 3000
    assert ep["success"].all() and ep["feasible"].all()
    assert min(ep["h"].min(), ep["h_final"]) >= -SAFE_TOL


def test_optimal_decay_stays_feasible_where_the_fixed_rate_fails(env):
    ep = _episode("odcbf", 32.0)
    assert len(ep["t"]) == 3000
    assert ep["feasible"].all(), "the optimal-decay QP became infeasible"
    assert ep["success"].all(), set(ep["status"][~ep["success"]])
    assert min(ep["h"].min(), ep["h_final"]) >= -SAFE_TOL
    omega = ep["var"]
    # the mechanism: where the fixed rate (omega = 1) has no solution, omega was relaxed
    fixed = acc.fixed_rate_form(0.5, DT)
    x = np.column_stack([np.zeros_like(ep["v"]), ep["v"], ep["z"]])
    stuck = np.array([not acc.qp_feasible(env.system, xi, fixed, tol=1e-7)[0] for xi in x])
    assert stuck.any(), "the fixed rate never failed on this run: the test means nothing"
    assert np.all(omega[stuck] > 1.0)
    assert omega.max() < 1.0 / (0.5 * DT)  # our bound omega <= 200 is never active


def test_gocbf_feasible_and_s0_40_keeps_a_larger_gap_and_slows_sooner():
    from ocbf_gym.experiments.adaptive_cruise import PAPER_FIG8
    from ocbf_gym.experiments.adaptive_cruise.episodes import metrics

    e25, e40 = _episode("gocbf25", 32.0), _episode("gocbf40", 32.0)
    for ep in (e25, e40):
        assert len(ep["t"]) == 3000
        assert ep["feasible"].all() and ep["success"].all()
        assert min(ep["h"].min(), ep["h_final"]) >= -SAFE_TOL
    # paper: final h above 0 for s0 = 25 and above 9.7 m for s0 = 40 (to the solver tolerance)
    bound = PAPER_FIG8["final_h_above"]
    assert e25["h_final"] >= bound["gocbf25"] - SAFE_TOL
    assert e40["h_final"] >= bound["gocbf40"] - SAFE_TOL
    # slows down sooner: half-way from v0 to the lead's speed earlier
    assert metrics(e40)["t_half"] < metrics(e25)["t_half"]


def test_experiment_writes_figures_table_data_and_verdicts(tmp_path):
    import ocbf_gym.experiments.adaptive_cruise as exp
    from ocbf_gym.experiments.report import read_verdicts

    summary = exp.run(tmp_path, jobs=1, duration=0.3, controllers=("cbf", "gocbf40"), v0s=(32.0,))
    text = summary.read_text()
    assert "| cbf | 32 |" in text and "| gocbf40 | 32 |" in text
    assert (
        "Command: `ocbf_gym.experiments.adaptive_cruise.run(out_dir, jobs=1, duration=0.3" in text
    )
    assert (tmp_path / "fig8_cbf.png").exists()
    assert (tmp_path / "data" / "cbf_v032.npz").exists()
    # two controllers at one speed test none of Fig. 8's claims: every verdict says so
    assert {c.verdict for c in read_verdicts(tmp_path / "verdicts.json")} == {"not tested"}


def _fake_episode(controller, v0, *, fail_at=None, h_final=20.0, t_half=3.0):
    """A run_episode-like record of 10 steps (0.1 s) with a QP failure from ``fail_at``."""
    t = np.arange(10) * 0.1
    ok = np.ones(10, bool) if fail_at is None else t < fail_at
    v = np.full(10, v0) if t_half is None else np.where(t < t_half, v0, 16.0)
    return {
        "controller": controller, "v0": v0, "t": t, "success": ok, "feasible": ok.copy(),
        "v": v, "h": np.full(10, 30.0), "h_final": h_final, "v_final": 16.0,
        "var": np.full(10, np.nan), "solve_time": np.full(10, 1e-3),
    }  # fmt: skip


def _fig8_runs(change=None):
    eps = []
    for name in ("cbf", "odcbf", "gocbf25", "gocbf40"):
        for v0 in (26.0, 28.0, 30.0, 32.0):
            kw = {"fail_at": 0.5 if name == "cbf" and v0 >= 30 else None}
            kw["h_final"] = {"gocbf25": 1.0, "gocbf40": 10.0}.get(name, 20.0)
            kw["t_half"] = {"gocbf25": 0.6, "gocbf40": 0.3}.get(name, 0.5)
            kw.update((change or {}).get((name, v0), {}))
            eps.append(_fake_episode(name, v0, **kw))
    return eps


def test_fig8_verdicts_follow_the_runs():
    from ocbf_gym.experiments.adaptive_cruise import check_claims

    verdicts = [c.holds for c in check_claims(_fig8_runs(), 30.0)]
    assert verdicts == [True] * 5
    # each claim can fail: the fixed rate also failing at 26, the GOCBF failing once, a final
    # h below the paper's 9.7 m, s0 = 40 not slowing sooner
    cases = [
        ({("cbf", 26.0): {"fail_at": 0.5}}, 0),
        ({("odcbf", 32.0): {"fail_at": 0.5}}, 1),
        ({("gocbf40", 30.0): {"fail_at": 0.5}}, 2),
        ({("gocbf40", 28.0): {"h_final": 9.0}}, 3),
        ({("gocbf40", 26.0): {"t_half": None}}, 4),
    ]
    for change, index in cases:
        holds = [c.holds for c in check_claims(_fig8_runs(change), 30.0)]
        assert holds[index] is False and holds.count(False) == 1, (change, holds)
    short = [c.holds for c in check_claims(_fig8_runs(), 5.0)]
    assert short[3] is None  # the final h needs the paper's 30 s


# ----------------------------------------------------------------------------- safety filter
FILTER_STEPS = 500  # 5 s: the closing phase (h falls from 42-53 m to a few m)


def _filtered(name, policy, v0, steps=FILTER_STEPS, stop_after_failure=None):
    from ocbf_gym.mpc import MPCSettings
    from ocbf_gym.wrappers import SafetyFilter

    env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=v0)
    form = acc.filter_form(name, env.unwrapped.system)
    settings = MPCSettings(solver_options=acc.SOLVER_OPTIONS)
    # the paper's filter (certified=False): these tests are about its forms, not the certificate
    senv = SafetyFilter(env, form=form, horizon=1, settings=settings, certified=False)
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
