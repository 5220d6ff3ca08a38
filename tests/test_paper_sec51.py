"""The claims of Sec. 5.1 (Figs. 1-6) on the faithful set-up; each can fail.

Closed loops come from ``ocbf_gym.experiments.double_integrator.run_closed_loop`` (the paper's
start, goal, obstacle, bounds, cost and 100 steps of dt = 0.2 s).
"""

import functools
import itertools

import numpy as np
import pytest

from ocbf_gym import forms
from ocbf_gym.experiments.double_integrator import run_closed_loop

OBSTACLE_RADIUS = 1.5


@functools.cache
def loop(form: forms.CBFForm, horizon: int = 8):
    return run_closed_loop(form, horizon)


def surface_distance(h):
    """Distance [m] from the obstacle's surface, from h = d_centre^2 - r^2."""
    return np.sqrt(np.asarray(h) + OBSTACLE_RADIUS**2) - OBSTACLE_RADIUS


def test_mpc_cbf_reaches_goal_safely():
    cl = loop(forms.DCBF(0.1))
    assert cl.infeasible_steps == 0
    assert np.all(cl.h >= -1e-6)
    assert np.linalg.norm(cl.states[-1, :2]) < 0.05
    assert cl.time_to_goal() < 20


def test_fig6a_gocbf_s0_zero_equals_mpc_dc():
    a, b = loop(forms.GOCBF(0.0, 1e2)), loop(forms.DC())
    np.testing.assert_allclose(a.states, b.states, atol=1e-4)


def test_fig6_larger_s0_keeps_more_clearance():
    mins = [loop(forms.GOCBF(s0, 1e2)).h.min() for s0 in (0.0, 1.0, 2.0)]
    assert mins[0] < mins[1] < mins[2]


def test_fig1a_clearance_grows_with_w_gamma():
    mins = [loop(forms.OCBF("conservative", w)).h.min() for w in (1e2, 1e3, 1e4, 1e5)]
    assert all(a < b for a, b in itertools.pairwise(mins)), mins
    assert all(
        loop(forms.OCBF("conservative", w)).infeasible_steps == 0 for w in (1e2, 1e3, 1e4, 1e5)
    )


def test_fig1b_gamma_rises_near_the_obstacle_and_falls_back():
    cl = loop(forms.OCBF("conservative", 1e3))
    assert cl.v0.max() > 0.1  # relaxed while the obstacle is in the way
    assert np.all(cl.v0[-40:] < 1e-3)  # as small as possible once the conflict is gone


def test_fig3b_aggressive_gamma_stays_at_its_upper_bound():
    for w in (1e2, 1e3, 1e4, 1e5):
        cl = loop(forms.OCBF("aggressive", w))
        assert np.all(cl.v0 > 1 - 1e-4), (w, cl.v0.min())


def test_fig3a_aggressive_trajectories_are_almost_the_same():
    ref = loop(forms.OCBF("aggressive", 1e2)).states
    for w in (1e3, 1e4, 1e5):
        np.testing.assert_allclose(loop(forms.OCBF("aggressive", w)).states, ref, atol=1e-3)


def test_fig4b_user_defined_gamma_stays_at_gamma0_away_from_the_obstacle():
    cl = loop(forms.OCBF("target", 1e2, gamma0=0.5))
    away = surface_distance(cl.h[:-1]) > 1.0  # more than 1 m from the obstacle's surface
    assert away.mean() > 0.8
    np.testing.assert_allclose(cl.v0[away], 0.5, atol=1e-3)
    assert cl.v0.max() > 0.6  # raised near the obstacle (Fig. 4b)


def test_fig5b_ocbf_decay_varies_more_than_odcbf():
    """Fig. 5b: the OCBF decay coefficient 1-gamma_k moves more than ODCBF's omega_k(1-gamma)."""
    for g in (0.3, 0.8):
        od = loop(forms.ODCBF(g, 1e2, omega0=1.0)).decay
        oc = loop(forms.OCBF("target", 1e2, gamma0=g)).decay
        assert np.ptp(oc) > np.ptp(od), (g, np.ptp(oc), np.ptp(od))


def test_fig2_horizon_two_what_this_setup_shows():
    """Fig. 2 claims MPC-CBF has no feasible solution at N = 2 while MPC-OCBF does.

    On this faithful set-up (IPOPT, the paper's numbers) that does NOT reproduce: MPC-CBF
    gamma in {0.01, 0.1} at N = 2 is feasible at every one of the 100 steps, and MPC-OCBF (15a)
    is feasible for W >= 1e3 but not for W = 1e2, which approaches the obstacle so fast that at
    t = 2 s no input within |u| <= 1 avoids it within two steps (MPC-DC is infeasible there
    too) and the robot touches the obstacle under the fallback.  The README reports this.
    """
    for g in (0.01, 0.1):
        assert loop(forms.DCBF(g), 2).infeasible_steps == 0
    for w in (1e3, 1e4, 1e5):
        assert loop(forms.OCBF("conservative", w), 2).infeasible_steps == 0
    assert loop(forms.OCBF("conservative", 1e2), 2).infeasible_steps > 0


@pytest.mark.parametrize(
    "form",
    [forms.DCBF(0.01), forms.DCBF(0.9), forms.GOCBF(2.0, 1e2), forms.ODCBF(0.3, 1e2)],
    ids=repr,
)
def test_the_other_comparisons_stay_safe_and_feasible(form):
    cl = loop(form)
    assert cl.infeasible_steps == 0
    assert np.all(cl.h >= -1e-6)
