"""CBF forms: validation, registry, and the inequalities they encode."""

import math

import pytest

from ocbf_gym import forms
from ocbf_gym.forms import DC, DCBF, GCBF, GOCBF, OCBF, ODCBF


@pytest.mark.parametrize(
    "factory, match",
    [
        (lambda: DCBF(-0.1), r"gamma must lie in \[0, 1\], got -0.1"),
        (lambda: DCBF(1.5), r"gamma must lie in \[0, 1\], got 1.5"),
        (lambda: DCBF(math.nan), "gamma"),
        (lambda: GCBF(0.1, m=0), "m must be an integer >= 1, got 0"),
        (lambda: GCBF(0.1, m=1.5), "m must be an integer"),
        (lambda: ODCBF(0.1, weight=-1), "weight must be a finite number >= 0, got -1"),
        (lambda: ODCBF(0.1, omega0=-0.5), "omega0"),
        (lambda: OCBF("bold"), "unknown OCBF preference 'bold'"),
        (lambda: OCBF("conservative", weight=-3), "weight"),
        (lambda: OCBF("target", gamma0=2.0), "gamma0"),
        (lambda: GOCBF(s0=-1), "s0 must be a finite number >= 0"),
        (lambda: GOCBF(s0=1, weight=math.inf), "weight"),
    ],
)
def test_bad_values_raise_naming_the_value(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()


def test_registry_builds_every_form():
    assert isinstance(forms.make("dc"), DC)
    assert forms.make("dcbf", gamma=0.3) == DCBF(0.3)
    assert forms.make("gcbf", gamma=0.1, m=3) == GCBF(0.1, 3)
    assert forms.make("odcbf", gamma=0.3, weight=10) == ODCBF(0.3, 10)
    assert forms.make("ocbf-conservative", weight=1e3) == OCBF("conservative", 1e3)
    assert forms.make("ocbf-aggressive", weight=1e2).preference == "aggressive"
    assert forms.make("OCBF_target", gamma0=0.3).gamma0 == 0.3
    assert forms.make("gocbf", s0=2.0) == GOCBF(2.0)


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match=r"valid names: .*ocbf-conservative.*gocbf"):
        forms.make("ocbf-bold")


def test_registry_rejects_fixed_or_unknown_keywords():
    with pytest.raises(ValueError, match="fixes"):
        forms.make("ocbf-conservative", preference="aggressive")
    with pytest.raises(ValueError, match="bad parameters"):
        forms.make("dcbf", gama=0.1)


def test_resolve():
    f = DCBF(0.2)
    assert forms.resolve(f) is f
    assert forms.resolve("gocbf", s0=1.0) == GOCBF(1.0)
    with pytest.raises(TypeError):
        forms.resolve(3)


def test_constraint_rows_are_the_papers_inequalities():
    h0, hk, hk1 = 10.0, 8.0, 7.0
    assert DC().constraint(0, h0, hk, hk1, None) == 7.0
    assert DCBF(0.1).constraint(0, h0, hk, hk1, None) == pytest.approx(7 - 0.9 * 8)  # Eq. (11)
    g = GCBF(0.1, m=3)
    assert g.constraint(0, h0, hk, hk1, None) is None
    assert g.constraint(2, h0, hk, hk1, None) == pytest.approx(7 - 0.9**3 * 10)  # Eq. (17)
    assert ODCBF(0.2).constraint(0, h0, hk, hk1, 1.5) == pytest.approx(7 - 1.5 * 0.8 * 8)
    assert OCBF().constraint(0, h0, hk, hk1, 0.25) == pytest.approx(7 - 0.75 * 8)  # (14e)
    assert GOCBF(1.0).constraint(0, h0, hk, hk1, 2.0) == 5.0  # Eq. (19e)


def test_costs_are_eqs_15_and_19():
    assert OCBF("conservative", 10).cost(0.3) == pytest.approx(0.9)  # (15a)
    assert OCBF("aggressive", 10).cost(0.3) == pytest.approx(-0.9)  # (15b)
    assert OCBF("target", 10, gamma0=0.5).cost(0.3) == pytest.approx(0.4)  # (15c)
    assert GOCBF(1.0, 100).cost(3.0) == pytest.approx(400)  # W_S (S - s0)^2
    assert ODCBF(0.1, 100, omega0=1.0).cost(1.5) == pytest.approx(25)
    assert DC().cost(None) == 0.0


def test_gcbf_checks_horizon():
    GCBF(0.1, 3).check_horizon(3)
    with pytest.raises(ValueError, match="horizon >= m"):
        GCBF(0.1, 3).check_horizon(2)


def test_variable_bounds():
    assert OCBF.variable_bounds == (0.0, 1.0)
    assert GOCBF.variable_bounds[0] == 0.0
    assert ODCBF.variable_bounds[0] == 0.0
    assert DCBF.variable is None
