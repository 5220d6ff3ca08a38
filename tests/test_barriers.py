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


@pytest.mark.parametrize(
    "make, exc, match",
    [
        (lambda: NormBall(n_x=-1), ValueError, "n_x"),
        (lambda: NormBall(n_x=0), ValueError, "n_x"),
        (lambda: NormBall(n_x=True), TypeError, "n_x"),
        (lambda: NormBall(indices=()), ValueError, "indices"),
        (lambda: NormBall(indices=(0, 0)), ValueError, "distinct"),
        (lambda: NormBall(indices=(0.5,)), TypeError, "indices"),
        (lambda: NormBall(indices=(True,)), TypeError, "indices"),
        (lambda: NormBall(indices=(-1,)), ValueError, "indices"),
        (lambda: NormBall(indices=(0, 3), n_x=3), ValueError, "n_x"),
        (lambda: CircleObstacle((0.7, 1.9)), TypeError, "position_indices"),
        (lambda: CircleObstacle((0, 0)), ValueError, "distinct"),
        (lambda: CircleObstacle((0, 1, 2)), ValueError, "position_indices"),
        (lambda: CircleObstacle(0), TypeError, "position_indices"),
        (lambda: LinearBarrier([[1, 2], [3, 4]]), ValueError, "1-D"),
    ],
)
def test_bad_indices_and_coefficients_raise(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


def test_valid_indices_are_kept():
    assert NormBall(n_x=3).indices == (0, 1, 2)
    assert NormBall(indices=np.arange(2)).indices == (0, 1)
    assert CircleObstacle((np.int64(2), 3)).position_indices == (2, 3)


@pytest.mark.parametrize(
    "params", [[1, 0, 0.5, 3, 0, 0.5], [1, 0, 0.5, 9, 9], [[1, 2], [3, 4]], np.zeros((1, 1, 3))]
)
def test_values_rejects_params_of_the_wrong_shape(params):
    with pytest.raises(ValueError, match="params"):
        CircleObstacle().values([0, 0], params)


def test_values_accepts_one_instance_and_none():
    np.testing.assert_allclose(CircleObstacle().values([0, 0], [1, 0, 0.5]), [0.75])
    assert CircleObstacle().values([0, 0], np.zeros((0, 3))).shape == (0,)
    np.testing.assert_allclose(LinearBarrier([1.0, 2.0]).values([1, 1], []), [3.0])
