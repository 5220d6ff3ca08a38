"""The proof from rows over their variables' box (ocbf_gym.mpc.vertex_bound) and its place in
the fallback chain.

The bound is checked against the one derived by hand for the double integrator's obstacle
row, against a dense grid for rows of every curvature, and in the chain against IPOPT's own
verdict on the same steps.  Each can fail: a corner missed or the curvature term dropped
shows on the grid, a proof of a feasible step as IPOPT succeeding.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym.controllers import SafetyFilterController
from ocbf_gym.mpc import MPC, VERTEX_CERTIFICATE, MPCSettings
from ocbf_gym.mpc.infeasibility import MARGIN
from ocbf_gym.mpc.vertex_bound import ROUNDING, STATUS, VertexCertificate

DI = "ocbf_gym/DoubleIntegrator-v0"
#: Moving at 2 m/s straight at the obstacle (centre (-2, -2.25), radius 1.5), 0.1 m outside.
TOWARDS = np.array([-0.4, -2.25, -2.0, 0.0])


@pytest.fixture(scope="module")
def spec():
    return gym.make(DI).unwrapped.control_spec()


def _request(spec, mpc, x0):
    obs, _ = gym.make(DI).reset(seed=0)
    bp = spec.decoder.decode(obs, mpc.horizon).barrier_params
    return mpc.prepare(np.asarray(x0, float), np.zeros(2), bp)


def test_the_bound_of_the_obstacle_row_is_its_maximum_at_a_corner(spec):
    """N = 1 DCBF: the row h(p_1) - (1 - gamma) h(x_0), p_1 = p + v dt + u dt^2 / 2, is a
    convex quadratic in u, so its supremum over the input box widened by tol is its largest
    value at the box's four corners, and the deficit is minus that value (lower bound 0), less
    the rounding allowance."""
    mpc = MPC.filter(spec, "dcbf", 1)
    cert = VertexCertificate(mpc.transcription)
    # every row: the four dynamics gaps (affine) and the obstacle row
    assert cert.rows == list(range(mpc.transcription.n_g)) and len(cert.rows) == 5
    dt, gamma, tol = spec.system.dt, mpc.form.gamma, 1e-6
    c, r = np.array([-2.0, -2.25]), 1.5

    def h(pos):
        return float(np.sum((pos - c) ** 2) - r**2)

    def row(u):
        p1 = TOWARDS[:2] + TOWARDS[2:] * dt + np.asarray(u) * dt**2 / 2
        return h(p1) - (1 - gamma) * h(TOWARDS[:2])

    values = [row(u) for u in itertools.product(*[(-1 - tol, 1 + tol)] * 2)]
    expected = -max(values) - ROUNDING * max(abs(v) for v in values)
    request = _request(spec, mpc, TOWARDS)
    assert cert.deficit(request.p, tol) == pytest.approx(expected, rel=1e-12)
    assert expected > 0.1 and cert.proves_infeasible(request.p, 1e-6)
    # at rest the row holds (braking is not needed): nothing to prove
    request = _request(spec, mpc, [*TOWARDS[:2], 0.0, 0.0])
    assert cert.deficit(request.p, tol) < 0
    assert not cert.proves_infeasible(request.p, 1e-6)
    assert MARGIN > 0


def _assert_ipopt_fails(mpc, p, w0):
    """``mpc``'s IPOPT, from ``w0`` and from rest, returns no point that passes its check."""
    for guess in (w0, mpc._cold_guess(p)):
        w, _, status, ok, _, _ = mpc.fallbacks.reference.solve(p, guess)
        mpc.fallbacks.check.eval(w, p, None, None)
        assert not (ok and float(mpc.fallbacks.check.viol[0]) <= mpc.settings.check_tol), status


def _problem(expr, w, p, lbw, ubw, lbg, ubg):
    """A transcription-shaped stand-in: the certificate reads only these fields."""
    return SimpleNamespace(
        nlp={"x": w, "p": p, "g": expr},
        n_w=w.shape[0],
        n_g=expr.shape[0],
        lbw=np.asarray(lbw, float),
        ubw=np.asarray(ubw, float),
        lbg=np.asarray(lbg, float),
        ubg=np.asarray(ubg, float),
    )


@pytest.mark.parametrize(
    ("quadratic", "convex"),
    [
        (lambda a, b, q: (a - q) ** 2 + 0.5 * b**2 + q * a * b, True),  # Gershgorin: |q| <= 1
        (lambda a, b, q: -((a - q) ** 2) - b**2, False),  # concave: the maximum is inside
        (lambda a, b, q: a * b - q * a**2 + b, False),  # indefinite
    ],
    ids=["convex", "concave", "indefinite"],
)
def test_the_bound_holds_over_a_dense_grid_of_the_box(quadratic, convex):
    """For rows of every curvature, over a grid of the box [-1, 2] x [-0.5, 1]: no grid point
    exceeds the supremum bound or goes below the infimum bound (the deficit of a lower bound
    L is at most (L - max over the grid), of an upper bound U at most (min - U)); for a
    convex row (one Gershgorin's discs show convex) the lower-bound deficit is exact at the
    corners."""
    w, p = ca.SX.sym("w", 2), ca.SX.sym("p")
    g = quadratic(w[0], w[1], p)
    lo, hi = np.array([-1.0, -0.5]), np.array([2.0, 1.0])
    grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 121), np.linspace(lo[1], hi[1], 61)))
    fn = ca.Function("g", [w, p], [g])
    for q in (-0.7, 0.0, 0.3, 1.1):
        values = np.asarray(fn(grid.reshape(2, -1), q)).ravel()
        for L in (-3.0, 0.0, 5.0):
            cert = VertexCertificate(_problem(g, w, p, lo, hi, [L], [np.inf]))
            assert cert.rows == [0]
            assert cert.deficit(np.array([q]), 0.0) <= (L - values.max()) / max(1, abs(L)) + 1e-12
        for U in (-2.0, 0.5, 4.0):
            cert = VertexCertificate(_problem(g, w, p, lo, hi, [-np.inf], [U]))
            assert cert.deficit(np.array([q]), 0.0) <= (values.min() - U) / max(1, abs(U)) + 1e-12
        if convex and abs(q) <= 1:
            corner = max(float(fn(c, q)) for c in itertools.product(*zip(lo, hi, strict=True)))
            cert = VertexCertificate(_problem(g, w, p, lo, hi, [5.0], [np.inf]))
            assert cert.deficit(np.array([q]), 0.0) == pytest.approx((5.0 - corner) / 5.0)


@pytest.mark.parametrize("q", [-2.0, 0.0, 0.7])
def test_an_affine_rows_bound_is_its_exact_range(q):
    """A row affine in six variables (more than MAX_VARIABLES), its coefficients and offset
    functions of p: the deficit of a lower bound L is exactly (L - max)/max(1, |L|) and of an
    upper bound U exactly (min - U)/max(1, |U|), max and min over the box's 64 corners (where
    an affine function's extremes are), less the rounding allowance; over the box widened by
    tol, the corners move out by as much."""
    w, p = ca.SX.sym("w", 6), ca.SX.sym("p")
    g = 3 * w[0] - p * w[1] + 0.5 * w[2] - w[3] + p**2 * w[4] - 2 * w[5] + ca.sin(p)
    lo, hi = np.array([-1.0, 0.0, -2.0, 1.0, -0.5, 3.0]), np.array([2.0, 1.0, 0.0, 4.0, 0.5, 5.0])
    fn = ca.Function("g", [w, p], [g])
    for tol in (0.0, 1e-3):
        wide_lo = lo - tol * np.maximum(1.0, np.abs(lo))
        wide_hi = hi + tol * np.maximum(1.0, np.abs(hi))
        corners = itertools.product(*zip(wide_lo, wide_hi, strict=True))
        values = [float(fn(np.array(c), q)) for c in corners]
        slack = ROUNDING * max(map(abs, values))
        for L in (-30.0, 0.0, 40.0):
            cert = VertexCertificate(_problem(g, w, p, lo, hi, [L], [np.inf]))
            assert cert.rows == [0]
            want = (L - max(values) - slack) / max(1, abs(L))
            assert cert.deficit(np.array([q]), tol) == pytest.approx(want, rel=1e-12, abs=1e-12)
        for U in (-25.0, 0.5):
            cert = VertexCertificate(_problem(g, w, p, lo, hi, [-np.inf], [U]))
            want = (min(values) - slack - U) / max(1, abs(U))
            assert cert.deficit(np.array([q]), tol) == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_rows_it_cannot_bound_are_left_out():
    """Rows of an unbounded variable, non-quadratic or piecewise rows and rows of more than
    MAX_VARIABLES variables that are not affine are not covered (affine rows of any size
    are); a NaN term (an undefined row) proves nothing, while another row still does."""
    w, p = ca.SX.sym("w", 6), ca.SX.sym("p", 2)
    rows = ca.vertcat(
        w[0] + 2 * w[1],  # affine: covered
        w[2] ** 2,  # w[2] unbounded
        ca.cos(w[0]),  # not a quadratic
        ca.sumsqr(w[:5]),  # 5 variables (w[2] unbounded as well)
        ca.sumsqr(w[3:6]),  # covered
        w[0] + w[2],  # affine, w[2] unbounded
        p[0] * (w[0] + w[1] + w[3] + w[4]) - w[5],  # affine in 5 variables: covered
    )
    inf = np.inf
    lbw, ubw = [-1, -1, -inf, -1, -1, -1], [1, 1, inf, 1, 1, 1]
    cert = VertexCertificate(_problem(rows, w, p, lbw, ubw, [0] * 7, [inf] * 7))
    assert cert.rows == [0, 4, 6]
    # piecewise in w, its Hessian zero almost everywhere: 1 - |w| >= 0.5 holds at w = 0, though
    # not at a corner, so the corners alone would "prove" it infeasible; a parameter may enter
    # through anything (cos p)
    rows = ca.vertcat(1 - ca.fabs(w[0]), ca.fmax(w[1], 0) ** 2, ca.cos(p[0]) * w[3] ** 2)
    cert = VertexCertificate(_problem(rows, w, p, lbw, ubw, [0.5, 0, 0], [inf] * 3))
    assert cert.rows == [2]
    assert not cert.proves_infeasible(np.zeros(2), 1e-6)
    # p[0] (1 - w)^2 at w = 1 is inf * 0 = NaN with p[0] = inf: the row bounds nothing (with
    # CasADi's fmax, which drops a NaN, its supremum would be the other corner's -inf)
    nan_row = ca.vertcat(p[1] - p[0] * (1 - w[0]) ** 2, 9 - w[1] ** 2)
    cert = VertexCertificate(_problem(nan_row, w, p, lbw, ubw, [0, 0], [inf, inf]))
    assert cert.rows == [0, 1]
    assert not cert.proves_infeasible(np.array([np.inf, 1.0]), 1e-6)
    cert = VertexCertificate(_problem(nan_row, w, p, lbw, ubw, [0, 10], [inf, inf]))
    assert cert.proves_infeasible(np.array([np.inf, 1.0]), 1e-6)  # 9 - w^2 <= 9 < 10


def test_a_proved_step_fails_at_once_and_ipopt_agrees(spec, monkeypatch):
    """The plain one-step filter heading into the obstacle: the solve fails with the vertex
    proof's status, without the rescues or IPOPT (made to raise), and the filter applies its
    backup; with the proofs off, the rescues and IPOPT run and fail too."""
    obs, _ = gym.make(DI).reset(seed=0)
    obs = obs.copy()
    obs[:4] = TOWARDS
    ctrl = SafetyFilterController(spec, "dcbf", 1, certified=False)
    mpc = ctrl.mpc

    def forbidden(*args, **kwargs):
        raise AssertionError("the rescues and IPOPT must not run on a proved step")

    monkeypatch.setattr(mpc.fallbacks.reference, "solve", forbidden)
    monkeypatch.setattr(type(mpc.fallbacks), "rescue_solver", forbidden)
    result = ctrl.filter(obs, np.array([1.0, 0.0]))
    sol = result.solution
    assert not sol.success and sol.status == STATUS
    assert sol.backend == VERTEX_CERTIFICATE == sol.fallback_backend
    assert result.fallback == "backup" and mpc.n_infeasible_proved == 1
    monkeypatch.undo()
    off = SafetyFilterController(
        spec, "dcbf", 1, certified=False, settings=MPCSettings(prove_infeasible=False)
    )
    other = off.filter(obs, np.array([1.0, 0.0]))
    assert not other.solution.success and other.solution.fallback_backend == "ipopt"
    assert off.mpc.n_infeasible_proved == 0
    np.testing.assert_array_equal(other.applied, result.applied)  # the same backup


def test_every_proved_swarm_step_is_one_ipopt_fails():
    """A swarm episode under random proposals (agents pushed into each other): the proof
    ends some steps (the first stage's rows between agents are quadratics in u_0 under the
    unicycle's Euler step), and IPOPT, from the step's guess and from rest, fails on each of
    them."""
    from ocbf_gym.envs import unicycle_swarm_v0
    from ocbf_gym.wrappers import ParallelSafetyFilter

    penv = ParallelSafetyFilter(
        unicycle_swarm_v0.parallel_env(n_agents=6, max_episode_steps=120), form="dcbf", horizon=8
    )
    mpc = next(iter(penv._controllers.values())).mpc
    ipopt = MPC.filter(mpc.spec, "dcbf", 8, settings=MPCSettings(backend="ipopt"))
    proved = []
    prove = mpc.fallbacks.proved_infeasible

    def spy(p, w0, counts):
        sol = prove(p, w0, counts)
        if sol is not None and sol.status == STATUS:
            proved.append((p.copy(), w0.copy()))
        return sol

    mpc.fallbacks.proved_infeasible = spy
    rng = np.random.default_rng(0)
    penv.reset(seed=0)
    while penv.agents:
        space = penv.action_space
        penv.step({a: rng.uniform(space(a).low, space(a).high) for a in penv.agents})
    assert proved  # the episode reaches such steps: the test compares
    for p, w0 in proved[:10]:
        _assert_ipopt_fails(ipopt, p, w0)


def test_a_step_out_of_the_box_is_proved_by_its_gap_row_without_the_lp(spec, monkeypatch):
    """At the box's wall (x = 4.9 m of 5) moving out at 4 m/s, no input in the box keeps x_1
    inside it: the first stage's gap row x_1 - A x_0 - B u_0 (affine) alone proves it, so the
    affine LP (made to raise) does not run; IPOPT, from the guess and from rest, fails too."""
    from ocbf_gym.mpc.infeasibility import AffineCertificate

    obs, _ = gym.make(DI).reset(seed=0)
    obs = obs.copy()
    obs[:4] = [4.9, 0.0, 4.0, 0.0]
    ctrl = SafetyFilterController(spec, "dcbf", 1, certified=False)

    def forbidden(*args, **kwargs):
        raise AssertionError("the LP must not run where one row proves the step")

    monkeypatch.setattr(AffineCertificate, "violation", forbidden)
    result = ctrl.filter(obs, np.array([0.0, 0.0]))
    sol = result.solution
    assert not sol.success and sol.status == STATUS and sol.backend == VERTEX_CERTIFICATE
    mpc = ctrl.mpc
    request = _request(spec, mpc, obs[:4])
    _assert_ipopt_fails(mpc, request.p, request.w0)
