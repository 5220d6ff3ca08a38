"""The generated SQP's changes (``ocbf_gym.backends.sqp_source``) against CasADi's own SQP.

Five set-ups of the generated SQP (``"sqp-qrqp-c"``, compiled when built; the changes are
``MPCSettings.codegen_changes``) drive the same closed loops, alternated loop by loop in one
process: CasADi's generated ``sqpmethod`` as it is ("casadi"), with "first_hessian" (the
first QP of a solve without the inequality multipliers), with "zero_step" too (a step that
does not move taken whole), with the default changes (those and "qp_failure_stop", the SQP
ended after four failed QPs in a row; ``benchmarks/qp_failure_stop.py`` measures it on the
filters) and with every change ("+ qp_warm_start_last").  Closed loops: the
double integrator of Sec. 5.1 (the paper's start, 100 steps, no goal termination) with DCBF
gamma = 0.1, OCBF conservative W = 1e3 and GOCBF s0 = 1, W = 1e2 at N = 2, 8, 16, 32, and the
crowd (``UnicycleCrowd-v0``, 80 steps, seeds 0-2) with 20 and 50 agents.  Written to
``docs/benchmarks/sqp_changes.md`` (``--out``):
median and p95 per ``predict`` call, the total time of the loops, rejected fast answers
(fallbacks) and solves the backoff sent straight to IPOPT.

Usage::

    python benchmarks/sqp_changes.py                 # 3 repeats of every DI loop (~8 min)
    python benchmarks/sqp_changes.py --repeats 1 --no-crowd --out -
"""

from __future__ import annotations

import sys

from _timing import ab_main, sqp_controller

from ocbf_gym.backends.sqp_source import DEFAULT_CHANGES
from ocbf_gym.mpc import MPCSettings

SETUPS = {
    "casadi": (),
    "first_hessian": ("first_hessian",),
    "+ zero_step": ("first_hessian", "zero_step"),
    "default": DEFAULT_CHANGES,
    "+ qp_warm_start_last": (*DEFAULT_CHANGES, "qp_warm_start_last"),
}


def setups(env_id: str, env_kwargs: dict, horizon: int, form) -> dict:
    """One controller per entry of SETUPS, its generated SQP carrying those changes."""
    return {
        name: sqp_controller(
            env_id, env_kwargs, horizon, form, MPCSettings(codegen_changes=changes)
        )
        for name, changes in SETUPS.items()
    }


if __name__ == "__main__":
    sys.exit(ab_main(__doc__, "sqp_changes", "generated SQP", setups))
