"""The claims of Sec. 5.1 (Figs. 1-6) on the faithful set-up; each can fail.

Closed loops come from ``ocbf_gym.experiments.double_integrator.run_closed_loop`` (the paper's
start, goal, obstacle, bounds, cost and 100 steps of dt = 0.2 s).  The tolerances are the ones
the section's verdicts use (``double_integrator.claims``), derived there from the set-up; a
barrier value counts as safe down to the solver's constraint tolerance ``check_tol``.  A claim
that does not reproduce on this set-up is an ``xfail(strict=True)`` test of the paper's claim:
it fails the suite the day it starts to hold, so that the documented verdict is revisited.
"""

import functools
import itertools

import numpy as np
import pytest

from ocbf_gym import forms
from ocbf_gym.experiments import double_integrator as di
from ocbf_gym.experiments.double_integrator import claims as di_claims
from ocbf_gym.experiments.double_integrator import run_closed_loop
from ocbf_gym.mpc import MPCSettings

#: h >= -SAFE_TOL is safe: the largest violation a successful solve may have.
SAFE_TOL = MPCSettings().check_tol
GAMMA_TOL = di_claims.GAMMA_TOL


@functools.cache
def loop(form: forms.CBFForm, horizon: int = 8):
    return run_closed_loop(form, horizon)


def path_gap(a, b) -> float:
    assert a.states.shape == b.states.shape
    return float(np.max(np.linalg.norm(a.states[:, :2] - b.states[:, :2], axis=1)))


def test_mpc_cbf_reaches_goal_safely():
    cl = loop(forms.DCBF(0.1))
    assert cl.infeasible_steps == 0
    assert np.all(cl.h >= -SAFE_TOL)
    assert np.isfinite(cl.time_to_goal())  # within 0.1 m and 0.1 m/s of the goal in the 20 s


def test_fig6a_gocbf_s0_zero_equals_mpc_dc():
    a, b = loop(forms.GOCBF(0.0, 1e2)), loop(forms.DC())
    assert path_gap(a, b) <= di_claims.EXACT_PATH_TOL


def test_fig6_larger_s0_keeps_more_clearance():
    mins = [loop(forms.GOCBF(s0, 1e2)).h.min() for s0 in (0.0, 1.0, 2.0)]
    assert mins[0] < mins[1] < mins[2]


def test_fig6b_h_is_not_always_above_s0():
    for s0 in (1.0, 2.0):
        assert loop(forms.GOCBF(s0, 1e2)).h.min() < s0


def test_fig1a_clearance_grows_with_w_gamma():
    mins = [loop(forms.OCBF("conservative", w)).h.min() for w in di.WEIGHTS]
    assert all(a < b for a, b in itertools.pairwise(mins)), mins
    assert all(loop(forms.OCBF("conservative", w)).infeasible_steps == 0 for w in di.WEIGHTS)


@pytest.mark.parametrize("w", di.WEIGHTS)
def test_fig1b_gamma_rises_near_the_obstacle_and_falls_back(w):
    cl = loop(forms.OCBF("conservative", w))
    past = di_claims.past_obstacle(cl)
    assert past.any() and not past[0]  # the 100 steps take the robot past the obstacle
    assert cl.v0[~past].max() > cl.v0[0] + GAMMA_TOL  # relaxed while the obstacle is in the way
    assert np.all(cl.v0[past] <= GAMMA_TOL)  # as small as possible once the conflict is gone


@pytest.mark.parametrize("w", di.WEIGHTS)
def test_fig3b_aggressive_gamma_stays_at_its_upper_bound(w):
    cl = loop(forms.OCBF("aggressive", w))
    assert np.all(cl.v0 >= 1 - GAMMA_TOL), cl.v0.min()


def test_fig3a_aggressive_trajectories_are_almost_the_same():
    ref = loop(forms.OCBF("aggressive", di.WEIGHTS[0]))
    for w in di.WEIGHTS[1:]:
        assert path_gap(loop(forms.OCBF("aggressive", w)), ref) <= di_claims.SAME_PATH_TOL


def test_fig4b_user_defined_gamma_stays_at_gamma0_away_from_the_obstacle():
    cl = loop(forms.OCBF("target", 1e2, gamma0=0.5))
    past = di_claims.past_obstacle(cl)
    assert past.any()
    np.testing.assert_allclose(cl.v0[0], 0.5, atol=GAMMA_TOL)
    np.testing.assert_allclose(cl.v0[past], 0.5, atol=GAMMA_TOL)
    assert cl.v0.max() > 0.5 + GAMMA_TOL  # raised near the obstacle (Fig. 4b)


@pytest.mark.parametrize("gamma", [0.3, 0.8])
def test_fig5b_ocbf_decay_varies_more_than_odcbf(gamma):
    """Fig. 5b: the OCBF decay coefficient 1-gamma_k moves more than ODCBF's omega_k(1-gamma)."""
    od = loop(forms.ODCBF(gamma, 1e2, omega0=1.0)).decay
    oc = loop(forms.OCBF("target", 1e2, gamma0=gamma)).decay
    assert np.ptp(oc) > np.ptp(od), (np.ptp(oc), np.ptp(od))


@pytest.mark.parametrize(
    "gamma",
    [
        0.3,
        pytest.param(
            0.8,
            marks=pytest.mark.xfail(
                strict=True, reason="does not reproduce at gamma = 0.8: the paths part by > 0.1 m"
            ),
        ),
    ],
)
def test_fig5a_odcbf_and_ocbf_trajectories_are_almost_the_same(gamma):
    od = loop(forms.ODCBF(gamma, 1e2, omega0=1.0))
    oc = loop(forms.OCBF("target", 1e2, gamma0=gamma))
    assert path_gap(od, oc) <= di_claims.SAME_PATH_TOL


@pytest.mark.xfail(
    strict=True,
    reason="does not reproduce: MPC-CBF at N = 2 is feasible at every step on this set-up",
)
@pytest.mark.parametrize("gamma", [0.01, 0.1])
def test_fig2_mpc_cbf_has_no_feasible_solution_at_horizon_two(gamma):
    assert loop(forms.DCBF(gamma), 2).infeasible_steps > 0


@pytest.mark.parametrize(
    "w",
    [
        pytest.param(
            1e2,
            marks=pytest.mark.xfail(
                strict=True,
                reason="does not reproduce for W = 1e2: at N = 2 it comes so close that no "
                "input within the bounds avoids the obstacle within two steps",
            ),
        ),
        *di.WEIGHTS[1:],
    ],
)
def test_fig2_mpc_ocbf_is_feasible_at_horizon_two(w):
    cl = loop(forms.OCBF("conservative", w), 2)
    assert cl.infeasible_steps == 0 and len(cl.inputs) == 100


@pytest.mark.parametrize(
    "form",
    [forms.DCBF(0.01), forms.DCBF(0.9), forms.GOCBF(2.0, 1e2), forms.ODCBF(0.3, 1e2)],
    ids=repr,
)
def test_the_other_comparisons_stay_safe_and_feasible(form):
    cl = loop(form)
    assert cl.infeasible_steps == 0
    assert np.all(cl.h >= -SAFE_TOL)


def _all_loops():
    """Comparison name -> its (run, closed loop) pairs, as the section passes them."""
    return {
        name: [(r, loop(r.make_form(), r.horizon)) for r in runs]
        for name, (_, runs) in di.COMPARISONS.items()
    }


def test_the_sections_verdicts_are_these_tests():
    """``double_integrator.check_claims`` on the same closed loops says what the tests above
    say (the solve-time claim aside: it depends on the machine)."""
    loops = _all_loops()
    verdicts = [c for c in di.check_claims(loops, 100) if c.source != "Sec. 5.1 (1)"]
    failing = {c.source for c in verdicts if not c.holds}
    assert failing == {"Fig. 2", "Fig. 5a"}  # the xfail tests above
    assert all(c.holds is not None for c in verdicts)


def test_the_solve_time_claim_compares_the_replays_medians():
    """Sec. 5.1 (1) is decided by the side-by-side replay's medians (synthetic times here: the
    rule, not this machine's speed), and is untested without a replay."""
    loops = _all_loops()
    runs = [r for r, _ in loops["conservative"]]

    def verdict(replay):
        (claim,) = [c for c in di.check_claims(loops, 100, replay) if c.source == "Sec. 5.1 (1)"]
        return claim.holds

    def times(cbf_ms, ocbf_ms):
        return {
            r.label: np.full(10, 1e-3 * (cbf_ms if r.form == "dcbf" else ocbf_ms)) for r in runs
        }

    assert verdict(times(0.05, 0.08)) is True
    assert verdict(times(0.08, 0.05)) is False
    assert verdict(None) is None


def test_the_replay_times_every_controller_on_every_observation():
    runs = di.COMPARISONS["conservative"][1][:2]
    cl = loop(runs[0].make_form(), runs[0].horizon)
    assert cl.observations.shape == (len(cl.inputs), 9)  # state (4), goal (2), obstacle (3)
    trajectories = [cl.observations[:4], cl.observations[10:13]]
    times = di.replay_solve_times(runs, trajectories, repeats=2)
    assert times.shape == (2, 2 * 7)
    assert np.all(np.isfinite(times)) and np.all(times > 0)
