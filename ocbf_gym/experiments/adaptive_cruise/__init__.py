"""Sec. 5.2 (2) of the paper: adaptive cruise control with CLF-CBF-QPs, Fig. 8.

Runs the four controllers of :data:`ocbf_gym.controllers.clf_cbf_qp.CONTROLLERS` (CLF-CBF-QP
with the fixed rate 0.5; ref. [5]'s optimal-decay CLF-CBF-QP, p_omega = 1e8, omega0 = 1;
GOCBF-CLF-QP, W_S = 1e4, s0 = 25 and 40) on ``ocbf_gym/AdaptiveCruise-v0`` from v0 in
{26, 28, 30, 32} m/s, z0 = 100 m, for 30 s (3000 QPs of horizon N = 1 each), and writes

- ``fig8_<controller>.png``: speed, h, the form's variable (omega in ref. [5]'s continuous
  convention, or S) and the applied input in kN over time, one colour per v0 (Fig. 8 (a)-(f)
  shows speed, h and S of the two GOCBF controllers);
- ``data/<controller>_v0<v0>.npz``: every recorded series;
- ``summary.md``: the verdicts of the paper's claims (:data:`PAPER_FIG8`), then per run the
  first time a QP failed (and whether the independent feasibility check of
  :func:`ocbf_gym.controllers.clf_cbf_qp.qp_feasible` agreed that it was infeasible), the
  number of failed steps, min h, final h, final speed, and the time the speed first came
  half-way from v0 down to the lead's 16 m/s ("slows down sooner");
- ``verdicts.json``: the verdicts, for ``index.md``.

A failed QP is recorded and the episode goes on with the documented fallback, full braking
u = -c_d m g (``fallback="backup"``).

Modules: :mod:`.episodes` (one closed loop and its metrics), :mod:`.claims` (the paper's claims
and their verdicts), :mod:`.figures`, :mod:`.section` (``run``, what ``ocbf-gym reproduce acc``
calls).
"""

from .claims import PAPER_FIG8, check_claims
from .episodes import T_FINAL, V0S, run_episode
from .section import run

__all__ = ["PAPER_FIG8", "T_FINAL", "V0S", "check_claims", "run", "run_episode"]
