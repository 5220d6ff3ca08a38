"""Barriers: one expression serves numpy and CasADi."""

import casadi as ca
import numpy as np
import pytest

from ocbf_gym.barriers import CircleObstacle, LinearBarrier, NormBall


def test_circle_is_eq22():
    b = CircleObstacle()
    p = [-2.0, -2.25, 1.5]
    assert b([-5, -5, 0, 0], p) == pytest.approx(3**2 + 2.75**2 - 1.5**2)
    assert b([-2, -0.75, 0, 0], p) == pytest.approx(0.0)
    assert b([-2, -2.25, 0, 0], p) < 0


@pytest.mark.parametrize(
    "barrier, n_x, p",
    [
        (CircleObstacle(), 4, [1.0, 2.0, 0.5]),
        (LinearBarrier([0, -1.8, 1]), 3, []),
        (NormBall(1.0, n_x=3), 3, []),
    ],
)
def test_casadi_and_numpy_agree(barrier, n_x, p):
    xs = ca.SX.sym("x", n_x)
    ps = ca.SX.sym("p", len(p))
    f = ca.Function("h", [xs, ps], [barrier.expr(xs, ps)])
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = rng.normal(size=n_x) * 3
        assert float(f(x, p)) == pytest.approx(barrier(x, p), rel=1e-12, abs=1e-12)


def test_acc_barrier_value():
    assert LinearBarrier([0, -1.8, 1])([0, 30, 100], []) == pytest.approx(100 - 54)


def test_values_over_instances():
    b = CircleObstacle()
    vals = b.values([0, 0, 0, 0], [[1, 0, 0.5], [0, 2, 1]])
    np.testing.assert_allclose(vals, [0.75, 3.0])


def test_bad_barrier_arguments():
    with pytest.raises(ValueError, match="position_indices"):
        CircleObstacle((0,))
    with pytest.raises(ValueError, match="radius"):
        NormBall(-1, n_x=3)
