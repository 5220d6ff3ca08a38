"""Feasibility maps (ocbf_gym.feasibility) and the Fig. 7 claims on a coarse grid.

The claims of Sec. 5.2 (1) / Fig. 7 tested here on the 5 x 5 x 5 version of the Fig. 7 grid
(the full 11 x 11 x 11 one is in ``ocbf-gym reproduce feasibility`` and
``benchmarks/feasibility_map.py``):

* "the feasibility region of MPC-GCBF is always a subset of MPC-OCBF", for each gamma;
* "the feasibility region of MPC-OCBF is independent of gamma" (OCBF with the target cost
  (15c), gamma0 = gamma: four different problems with the same constraint set).

Both can fail: GCBF constrains only h(x_3) while OCBF constrains h(x_1..x_8), so a GCBF-feasible
state from which every plan crosses the ball at another step would break the first; a local
solver that loses the feasible set for some gamma0 would break the second.  On this set-up both
hold (also on the full grid: docs/readme/feasibility.md).
"""

import numpy as np
import pytest

from ocbf_gym import forms
from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv
from ocbf_gym.envs.triple_integrator import TripleIntegratorEnv
from ocbf_gym.experiments import feasibility as fig7
from ocbf_gym.feasibility import (
    FAILED,
    FEASIBLE,
    INFEASIBLE,
    STATUSES,
    UNSAFE,
    feasibility_map,
    feasibility_maps,
    grid_points,
)
from ocbf_gym.mpc import MPCSettings

GAMMAS = fig7.GAMMAS


@pytest.fixture(scope="module")
def spec():
    return TripleIntegratorEnv().control_spec()


@pytest.fixture(scope="module")
def grid():
    return fig7.fig7_grid(5)


@pytest.fixture(scope="module")
def maps(spec, grid):
    methods = {
        label: form
        for label, form in fig7.methods().items()
        if label.startswith(("gcbf@", "ocbf@"))
    }
    return feasibility_maps(
        spec, methods, grid, fig7.HORIZON, executor="process", jobs=2, progress=False
    )


@pytest.mark.parametrize("gamma", GAMMAS)
def test_ocbf_feasible_set_contains_gcbf(maps, gamma):
    gcbf = maps[f"gcbf@{gamma:.2f}"].feasible
    ocbf = maps[f"ocbf@{gamma:.2f}"].feasible
    assert not np.any(gcbf & ~ocbf), maps[f"gcbf@{gamma:.2f}"].points[gcbf & ~ocbf]


def test_ocbf_feasible_set_does_not_change_with_gamma(maps):
    ref = maps[f"ocbf@{GAMMAS[0]:.2f}"].feasible
    for g in GAMMAS[1:]:
        np.testing.assert_array_equal(maps[f"ocbf@{g:.2f}"].feasible, ref)


def test_gcbf_is_strictly_smaller_at_small_gamma(maps):
    """Fig. 7 (a): at gamma = 0.05 GCBF misses states OCBF solves (and the infeasible ones are
    confirmed by the phase-1 problem)."""
    m = maps["gcbf@0.05"]
    assert m.counts()[INFEASIBLE] > 0
    assert np.sum(maps["ocbf@0.05"].feasible & ~m.feasible) > 0
    inf = m.mask(INFEASIBLE)
    assert np.all(m.phase1[inf] > m.check_tol)
    assert all("infeasib" in s.lower() for s in m.solver_status[inf])


def test_unsafe_states_are_reported_and_not_solved(maps, grid):
    inside = np.sum(grid**2, axis=1) - 1 <= 0
    for m in maps.values():
        np.testing.assert_array_equal(m.mask(UNSAFE), inside)
        assert np.all(m.iterations[inside] == -1) and np.all(np.isnan(m.solve_time[inside]))
        c = m.counts()
        assert sum(c.values()) == len(grid) and set(c) == set(STATUSES)
        assert m.counted.sum() == len(grid) - inside.sum()


def test_iteration_limit_is_a_failure_not_infeasibility(spec):
    m = feasibility_map(
        spec,
        forms.DCBF(0.05),
        fig7.fig7_grid(3),
        8,
        # the iteration limit of the reference solver, whatever the default
        settings=MPCSettings(backend="ipopt", solver_options={"ipopt.max_iter": 1}),
        executor="serial",
        progress=False,
    )
    c = m.counts()
    assert c[FAILED] == m.counted.sum() and c[INFEASIBLE] == 0 and c[FEASIBLE] == 0
    assert set(m.solver_status[m.counted]) == {"Maximum_Iterations_Exceeded"}


def test_process_pool_matches_serial(spec):
    pts = fig7.fig7_grid(3)
    kw = {"progress": False, "chunk_points": 5}
    a = feasibility_map(spec, forms.GCBF(0.05, m=3), pts, 8, executor="serial", **kw)
    b = feasibility_map(spec, forms.GCBF(0.05, m=3), pts, 8, executor="process", jobs=2, **kw)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_allclose(a.h0, b.h0)


@pytest.mark.parametrize(
    ("grid", "match"),
    [
        (np.zeros((0, 3)), "grid is empty"),
        ([], "grid is empty"),
        (np.zeros((4, 2)), r"shape \(4, 2\), expected \(n_points, 3\)"),
        (np.zeros(3), r"expected \(n_points, 3\)"),
        (np.zeros((2, 2, 3)), r"expected \(n_points, 3\)"),
        ([[-1.5, 0.0, 0.0], [np.nan, 0.0, 0.0]], "non-finite values in 1 row.*row 1"),
        ([[np.inf, 0.0, 0.0]], "non-finite"),
        ([["a", "b", "c"]], "numeric"),
    ],
)
def test_bad_grid_raises(spec, grid, match):
    with pytest.raises(ValueError, match=match):
        feasibility_map(spec, "dcbf", grid, 8, executor="serial", progress=False)


def test_bad_methods_raise(spec, grid):
    with pytest.raises(ValueError, match="methods is empty"):
        feasibility_maps(spec, {}, grid, 8)
    with pytest.raises(ValueError, match="horizon"):
        feasibility_map(spec, "dcbf", grid, 0)
    with pytest.raises(ValueError, match="unknown CBF form"):
        feasibility_map(spec, "nope", grid, 8)


def test_grid_points_order():
    pts = grid_points([0, 1], [10, 20, 30])
    np.testing.assert_array_equal(pts[:3], [[0, 10], [0, 20], [0, 30]])
    assert pts.shape == (6, 2)
    with pytest.raises(ValueError, match="axis 1"):
        grid_points([0, 1], [])


def test_generic_over_an_env_with_barrier_parameters():
    """The tool takes any control_spec(): the double integrator with its obstacle."""
    env = DoubleIntegratorEnv()
    pts = np.array([[-5.0, -5.0, 0.0, 0.0], [-2.0, -2.25, 0.0, 0.0], [-2.0, -0.5, 1.0, 0.0]])
    m = feasibility_map(
        env.control_spec(),
        forms.DCBF(0.2),
        pts,
        8,
        reference=[0, 0, 0, 0],
        barrier_params=env.obstacles,
        executor="serial",
        progress=False,
    )
    assert list(m.status) == [FEASIBLE, UNSAFE, FEASIBLE]
    with pytest.raises(ValueError, match="barrier_params"):
        feasibility_map(env.control_spec(), "dcbf", pts, 8, barrier_params=np.zeros((1, 2)))


def test_experiment_pipeline(tmp_path, monkeypatch):
    """``run`` end to end (maps, CSV, figures, summary, verdicts) on a 3 x 3 x 3 grid to stay
    fast; the verdicts are those of the maps, and each can fail."""
    from types import SimpleNamespace

    from ocbf_gym.experiments.report import read_verdicts

    small = fig7.fig7_grid(3)
    monkeypatch.setattr(fig7, "fig7_grid", lambda n=11: small)
    summary = fig7.run(tmp_path, quick=True, jobs=2)
    text = summary.read_text()
    assert "GCBF feasible, OCBF not" in text and "| MPC-OCBF |" in text
    assert "Command: `ocbf-gym reproduce feasibility --quick --jobs 2`" in text
    assert "## Verdicts" in text and "UTC" not in text
    for g in GAMMAS:
        assert (tmp_path / f"fig7_gamma_{g:.2f}.png").stat().st_size > 0
    lines = (tmp_path / "points.csv").read_text().splitlines()
    assert len(lines) == 1 + 27 * len(fig7.methods())
    verdicts = read_verdicts(tmp_path / "verdicts.json")
    assert [c.statement for c in verdicts] == list(fig7.PAPER_FIG7.values())

    # the rules on made-up maps: both hold, then each fails
    def maps(gcbf_extra=(), ocbf_moved=()):
        out = {}
        for g in GAMMAS:
            oc = np.array([True, True, False, False])
            gc = np.array([True, False, False, False])
            gc[list(gcbf_extra)] = True
            if g != GAMMAS[0]:
                oc[list(ocbf_moved)] = ~oc[list(ocbf_moved)]
            out[f"gcbf@{g:.2f}"] = SimpleNamespace(feasible=gc)
            out[f"ocbf@{g:.2f}"] = SimpleNamespace(feasible=oc)
        return out

    assert [c.holds for c in fig7.check_claims(maps())] == [True, True]
    assert [c.holds for c in fig7.check_claims(maps(gcbf_extra=[3]))] == [False, True]
    assert [c.holds for c in fig7.check_claims(maps(ocbf_moved=[1]))] == [True, False]


def test_half_space_barrier_gcbf_is_not_a_subset_of_ocbf():
    """Finding (docs/readme/feasibility.md): with ref. [4]'s h = -x instead of the paper's
    ball, Fig. 7's "GCBF is always a subset of OCBF" does NOT hold at larger gamma.  GCBF
    constrains only h(x_3) >= (1-gamma)^3 h(x_0), so it accepts states moving fast towards
    x = 0 that must cross it within the horizon, which OCBF (= DC: h(x_k) >= 0, k = 1..8)
    rejects.  This asserts what the faithful set-up shows; it is not the paper's claim."""
    spec = TripleIntegratorEnv(barrier="half-space").control_spec()
    pts = fig7.fig7_grid(5)
    m = feasibility_maps(
        spec,
        {
            "gcbf": forms.GCBF(0.2, m=3),
            "ocbf": forms.OCBF("target", weight=fig7.OCBF_WEIGHT, gamma0=0.2),
        },
        pts,
        fig7.HORIZON,
        executor="serial",
        progress=False,
    )
    gc, oc = m["gcbf"].feasible, m["ocbf"].feasible
    assert np.sum(gc & ~oc) > 0
    # ... and those GCBF plans do cross the barrier along the horizon
    assert np.all(m["gcbf"].plan_h_min[gc & ~oc] < 0)


def test_phase1_is_not_fooled_by_an_unbounded_variable():
    """ODCBF with h = -x at a DC-infeasible state: without the cap on omega the phase-1
    problem reached violation ~1e-8 (h(x_7) = -1e-8, omega_7 ~ 5e7 making the last row
    vacuous); with it the infeasibility is confirmed."""
    spec = TripleIntegratorEnv(barrier="half-space").control_spec()
    m = feasibility_map(
        spec,
        forms.ODCBF(0.15, weight=10.0, omega0=1.0),
        [[-1.4, 1.8, 0.8]],
        8,
        executor="serial",
        progress=False,
    )
    assert m.status[0] == INFEASIBLE and m.phase1[0] > 1e-4


@pytest.mark.parametrize(
    "axes, match",
    [(([[0, 1], [0, 1], [0, 1]],), "axis 0"), (([0, 1], [[0, 1]]), "axis 1"), ((0.5,), "axis 0")],
)
def test_grid_points_axes_must_be_1d(axes, match):
    with pytest.raises(ValueError, match=match):
        grid_points(*axes)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        ({"chunk_points": float("inf")}, ValueError, "chunk_points"),
        ({"chunk_points": float("nan")}, ValueError, "chunk_points"),
        ({"chunk_points": None}, TypeError, "chunk_points"),
        ({"chunk_points": True}, TypeError, "chunk_points"),
        ({"chunk_points": 0}, ValueError, "chunk_points"),
        ({"chunk_points": 2.5}, ValueError, "chunk_points"),
        ({"jobs": float("inf")}, ValueError, "jobs"),
        ({"jobs": float("nan")}, ValueError, "jobs"),
        ({"jobs": True}, TypeError, "jobs"),
        ({"jobs": "2"}, TypeError, "jobs"),
        ({"jobs": 0}, ValueError, "jobs"),
        ({"cross_check": "no"}, TypeError, "cross_check"),
        ({"cross_check": 0}, TypeError, "cross_check"),
    ],
)
def test_bad_counts_and_flags_raise(spec, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        feasibility_maps(
            spec,
            {"dcbf": "dcbf"},
            [[0.0, 0.0, 2.0]],
            8,
            executor="serial",
            progress=False,
            **kwargs,
        )


@pytest.mark.parametrize("methods", [["dcbf"], "dcbf", forms.DCBF(0.1)])
def test_methods_must_be_a_mapping(spec, methods):
    with pytest.raises(TypeError, match="mapping label -> form"):
        feasibility_maps(spec, methods, [[0.0, 0.0, 2.0]], 8, executor="serial", progress=False)


def test_a_barrier_with_parameters_needs_them():
    """A barrier with parameters needs them: zeros would map a zero-radius obstacle at the
    origin (and call the real obstacle's centre feasible)."""
    from ocbf_gym.envs.double_integrator import DoubleIntegratorEnv

    env = DoubleIntegratorEnv()
    grid = np.array([[-2.0, -2.25, 0.0, 0.0]])  # the obstacle's centre
    with pytest.raises(ValueError, match="barrier_params is required"):
        feasibility_map(env.control_spec(), "dcbf", grid, 4, executor="serial", progress=False)
    m = feasibility_map(
        env.control_spec(), "dcbf", grid, 4, barrier_params=env.obstacles,
        executor="serial", progress=False,
    )  # fmt: skip
    assert list(m.status) == ["unsafe"]
