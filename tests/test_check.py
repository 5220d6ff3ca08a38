"""The independent check of an answer (ocbf_gym.mpc.check): each bound's violation relative to
max(1, |bound|), first-order optimality, and what it means for a converged ACC solve."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym.controllers import clf_cbf_qp as acc
from ocbf_gym.mpc import MPC, MPCSettings
from ocbf_gym.mpc.check import CheckBuffer, check_function
from ocbf_gym.wrappers import SafetyFilter


def test_violation_is_relative_to_each_bounds_magnitude():
    """A point a distance d outside a bound b counts d / max(1, |b|): the ACC force bound
    (4046.6 N) relaxed by IPOPT's 1e-8 relative factor is inside check_tol, a gap row
    (bound 0) violated by the same d is not."""
    env = gym.make("ocbf_gym/AdaptiveCruise-v0").unwrapped
    spec = env.control_spec()
    mpc = MPC.filter(spec, "dcbf", 1)
    tr = mpc.transcription
    check = CheckBuffer(check_function(tr), tr)
    x0 = np.array([0.0, 20.0, 100.0])
    p = tr.param_vector(x0, [0.0], None)
    u_lb = float(spec.system.u_lb[0])
    w = mpc.initial_guess(x0)
    w[tr.idx_u] = u_lb - 1e-8 * abs(u_lb)  # IPOPT's bound relaxation
    w[tr.idx_x] = spec.system.step(x0, w[tr.idx_u][0])  # no gap
    check.eval(w, p, None, None)
    assert check.viol[0] == pytest.approx(1e-8, rel=1e-6)
    w[tr.idx_x[0][1]] += 4.05e-5  # the same absolute size on the speed gap row
    check.eval(w, p, None, None)
    assert check.viol[0] == pytest.approx(4.05e-5, rel=1e-6)


def test_converged_acc_filter_solves_are_not_counted_as_failures():
    """The issue's case: gocbf25 filter, horizon 1, zero proposals, default solver options.
    Every step IPOPT (or the fast backend) reports converged must be a success, and the
    fallback (braking) must only follow a solve that did not converge."""
    env = gym.make("ocbf_gym/AdaptiveCruise-v0")
    form = acc.filter_form("gocbf25", env.unwrapped.system)
    for backend in ("ipopt", None):
        senv = SafetyFilter(env, form=form, horizon=1, settings=MPCSettings(backend=backend))
        senv.reset(seed=0)
        mismatched = 0
        for _ in range(600):
            *_, terminated, truncated, info = senv.step(np.zeros(1))
            s = info["safety"]
            converged = s["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
            mismatched += int(converged and not s["success"])
            assert s["success"] or s["fallback"] is not None
            if terminated or truncated:
                break
        assert mismatched == 0, backend
