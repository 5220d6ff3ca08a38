"""Sec. 5.1 of the paper: the 2D double integrator around a static obstacle, Figs. 1-6.

The five comparisons (:data:`COMPARISONS`), each a set of closed loops of
``DoubleIntegrator-v0`` at the paper's set-up with :class:`~ocbf_gym.MPCController`:

1. ``conservative`` (Fig. 1): MPC-CBF gamma in {0.01, 0.1}, MPC-OCBF (15a) with W in
   {1e2, 1e3, 1e4, 1e5}, N = 8; and ``horizon2`` (Fig. 2): MPC-OCBF (15a) at N = 2 against
   MPC-CBF at N = 8 and at N = 2 (the paper: MPC-CBF "has no feasible solution when N = 2");
2. ``aggressive`` (Fig. 3): MPC-CBF gamma in {0.9, 1.0}, MPC-OCBF (15b), the same weights;
3. ``user-defined`` (Fig. 4): MPC-CBF gamma = 0.5 and MPC-OCBF (15c) gamma0 = 0.5, W = 1e2;
4. ``odcbf`` (Fig. 5): MPC-ODCBF gamma in {0.3, 0.8} (p_w = 1e2, omega0 = 1) against MPC-OCBF
   (15c) gamma0 in {0.3, 0.8}, W = 1e2; the decay coefficient plotted is omega_k (1 - gamma) and
   1 - gamma_k;
5. ``gocbf`` (Fig. 6): MPC-GOCBF s0 in {0, 1, 2}, W_S = 1e2, against MPC-DC.

Modules: :mod:`.closed_loop` (the runs and one closed loop), :mod:`.claims` (the paper's claims
and their verdicts), :mod:`.figures`, :mod:`.section` (``run``, what ``ocbf-gym reproduce
double-integrator`` calls).
"""

from .claims import PAPER_SOLVE_TIME_MS, check_claims
from .closed_loop import (
    COMPARISONS,
    ENV_ID,
    WEIGHTS,
    ClosedLoop,
    Run,
    replay_solve_times,
    run_closed_loop,
)
from .section import run

__all__ = [
    "COMPARISONS",
    "ENV_ID",
    "PAPER_SOLVE_TIME_MS",
    "WEIGHTS",
    "ClosedLoop",
    "Run",
    "check_claims",
    "replay_solve_times",
    "run",
    "run_closed_loop",
]
