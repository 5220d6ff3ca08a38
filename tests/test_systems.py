"""Dynamics: the CasADi model and its numpy twin agree, and match closed-form answers."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocbf_gym.systems import (
    AdaptiveCruise,
    DoubleIntegrator2D,
    LinearSystem,
    TripleIntegrator,
    Unicycle,
)

SYSTEMS = [DoubleIntegrator2D(), TripleIntegrator(), AdaptiveCruise(), Unicycle()]

finite = st.floats(-50, 50, allow_nan=False)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: type(s).__name__)
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_numpy_twin_matches_casadi(system, data):
    x = np.array(data.draw(st.lists(finite, min_size=system.n_x, max_size=system.n_x)))
    u = np.array(data.draw(st.lists(finite, min_size=system.n_u, max_size=system.n_u)))
    expected = np.asarray(system.f(x, u)).ravel()
    np.testing.assert_allclose(system.step(x, u), expected, rtol=1e-12, atol=1e-12)


def test_double_integrator_matrices_are_eq20():
    dt = 0.2
    sys = DoubleIntegrator2D()
    A = [[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]]
    B = [[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]]
    np.testing.assert_array_equal(sys.A, A)
    np.testing.assert_array_equal(sys.B, B)
    assert sys.dt == dt
    np.testing.assert_array_equal(sys.x_ub, [5, 5, 5, 5])
    np.testing.assert_array_equal(sys.u_lb, [-1, -1])


def test_double_integrator_constant_acceleration_is_exact():
    """Zero-order hold is exact: p(t) = p0 + v0 t + a t^2 / 2, v(t) = v0 + a t."""
    sys = DoubleIntegrator2D()
    x = np.array([1.0, -2.0, 0.3, 0.1])
    a = np.array([0.5, -0.25])
    for _ in range(37):
        x = sys.step(x, a)
    t = 37 * sys.dt
    np.testing.assert_allclose(x[:2], [1 + 0.3 * t + 0.25 * t**2, -2 + 0.1 * t - 0.125 * t**2])
    np.testing.assert_allclose(x[2:], [0.3 + 0.5 * t, 0.1 - 0.25 * t])


def test_triple_integrator_matrices():
    sys = TripleIntegrator()
    np.testing.assert_array_equal(sys.A, [[1, 0.1, 0], [0, 1, 0.1], [0, 0, 1]])
    np.testing.assert_array_equal(sys.B.ravel(), [0, 0, 0.1])


def test_acc_euler_step_by_hand():
    sys = AdaptiveCruise()
    x = np.array([0.0, 30.0, 100.0])
    u = np.array([1000.0])
    fr = 0.1 + 5 * 30 + 0.25 * 30**2
    np.testing.assert_allclose(
        sys.step(x, u), [0.3, 30 + 0.01 * (1000 - fr) / 1650, 100 + 0.01 * (16 - 30)]
    )
    assert sys.u_ub[0] == pytest.approx(0.25 * 1650 * 9.81)


def test_unicycle_straight_and_turn():
    sys = Unicycle(dt=0.1)
    x = sys.step(np.array([0.0, 0.0, np.pi / 2]), np.array([0.2, 1.0]))
    np.testing.assert_allclose(x, [0.0, 0.02, np.pi / 2 + 0.1], atol=1e-15)


def test_f_is_a_casadi_function_built_once():
    sys = DoubleIntegrator2D()
    assert isinstance(sys.f, ca.Function)
    assert sys.f is sys.f


@pytest.mark.parametrize(
    "kwargs, match",
    [({"dt": 0.0}, "dt"), ({"dt": float("nan")}, "dt"), ({"u_bound": -1.0}, "bounds")],
)
def test_bad_parameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DoubleIntegrator2D(**kwargs)


def test_linear_system_shape_mismatch_raises():
    with pytest.raises(ValueError, match="A must be"):
        LinearSystem(np.eye(3), np.ones((2, 1)), 0.1)


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((1.0, 1.0, 0.1), {}, "A must be"),
        ((np.ones(2), np.ones(2), 0.1), {}, "A must be"),
        ((np.ones((2, 3)), np.ones(2), 0.1), {}, "A must be"),
        ((np.eye(2), np.ones((2, 1, 1)), 0.1), {}, "B"),
        ((np.eye(2), 1.0, 0.1), {}, "B"),
        ((np.eye(2), np.ones(2), 0.1), {"x_lb": [0, 0, 0]}, "x_lb"),
        ((np.eye(2), np.ones(2), 0.1), {"x_ub": [[1, 1]] * 3}, "x_ub"),
        ((np.eye(2), np.ones(2), 0.1), {"u_lb": [-1, -1]}, "u_lb"),
        ((np.eye(2), np.ones((2, 2)), 0.1), {"u_ub": [1, 1, 1]}, "u_ub"),
        ((np.eye(2), np.ones(2), 0.1), {"x_lb": 1.0, "x_ub": 0.0}, "x_lb"),
        ((np.eye(2), np.ones(2), 0.1), {"x_lb": np.inf}, "x_lb"),
        ((np.eye(2), np.ones(2), 0.1), {"x_ub": -np.inf}, "x_ub"),
        ((np.eye(2), np.ones(2), 0.1), {"u_lb": 2.0, "u_ub": 1.0}, "u_lb"),
    ],
)
def test_linear_system_bad_matrices_and_bounds_raise(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        LinearSystem(*args, **kwargs)


def test_linear_system_valid_shapes_kept():
    sys = LinearSystem(np.eye(2), [0.0, 1.0], 0.1, x_lb=[-1, -2], x_ub=3.0)
    assert sys.B.shape == (2, 1) and sys.n_u == 1
    np.testing.assert_array_equal(sys.x_lb, [-1, -2])


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        ({"v_bounds": (0.0, 0.2, 9.0)}, ValueError, "v_bounds"),
        ({"v_bounds": (0.0,)}, ValueError, "v_bounds"),
        ({"v_bounds": 0.2}, TypeError, "v_bounds"),
        ({"v_bounds": (0.3, 0.2)}, ValueError, "v_bounds"),
        ({"v_bounds": (0.0, float("nan"))}, ValueError, "v_bounds"),
        ({"v_bounds": (False, 0.2)}, TypeError, "v_bounds"),
        ({"omega_bounds": (1.0, -1.0)}, ValueError, "omega_bounds"),
        ({"omega_bounds": "ab"}, TypeError, "omega_bounds"),
        ({"omega_bounds": (-1.0, 1.0, 2.0)}, ValueError, "omega_bounds"),
    ],
)
def test_unicycle_bad_bounds_raise(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        Unicycle(**kwargs)


def test_unicycle_bounds_kept():
    sys = Unicycle(v_bounds=[0.0, 0.5], omega_bounds=np.array([-2.0, 2.0]))
    np.testing.assert_array_equal(sys.u_lb, [0.0, -2.0])
    np.testing.assert_array_equal(sys.u_ub, [0.5, 2.0])


def test_control_spec_checks_its_parts():
    """A wrong barrier, decoder or index is named at construction, not discovered as an
    AttributeError or a CasADi assertion at the first predict."""
    import dataclasses

    import gymnasium as gym
    import pytest

    import ocbf_gym  # noqa: F401
    from ocbf_gym.barriers import CircleObstacle
    from ocbf_gym.spec import SliceDecoder

    spec = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    cases = [
        ({"barrier": "circle"}, TypeError, "barrier must be a Barrier"),
        ({"decoder": None}, TypeError, "decoder must have a decode"),
        ({"barrier": CircleObstacle((0, 7))}, ValueError, "cannot be evaluated"),
        ({"decoder": SliceDecoder(4, (0, 1), 2, 3)}, ValueError, "does not match the spec"),
        ({"backup": 3}, TypeError, "backup must be callable"),
    ]
    for kw, exc, match in cases:
        with pytest.raises(exc, match=match):
            dataclasses.replace(spec, **kw)
    for args in [(4, (0, 9), 1, 3), (4, (0, 0), 1, 3), (4, ("a",), 1, 3)]:
        with pytest.raises(ValueError, match="reference_indices"):
            SliceDecoder(*args)
    with pytest.raises(ValueError, match="n_x"):
        SliceDecoder(0, (), 1, 3)
