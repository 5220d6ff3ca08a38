"""The qrqp backends' objective scaling (``MPC.objective_scale``) against the unscaled problem.

Both set-ups use the generated SQP (``"sqp-qrqp-c"``, compiled when built) on the same
closed loops, alternated loop by loop in one process: the double integrator of Sec. 5.1 (the
paper's start, 100 steps, no goal termination) with DCBF gamma = 0.1, OCBF conservative
W = 1e3 and GOCBF s0 = 1, W = 1e2 at N = 2, 8, 16, 32, and the crowd (``UnicycleCrowd-v0``,
80 steps, seeds 0-2) with 20 and 50 agents.  "Unscaled" builds the MPC with the scale forced
to 1.  Written to ``docs/benchmarks/objective_scaling.md`` (``--out``): median and p95 per
``predict`` call, the total time of the loops,
rejected fast answers (fallbacks) and solves the backoff sent straight to IPOPT.

Usage::

    python benchmarks/objective_scaling.py            # 3 repeats of every DI loop
    python benchmarks/objective_scaling.py --repeats 1 --no-crowd --out -
"""

from __future__ import annotations

import sys

from _timing import ab_main, sqp_controller

from ocbf_gym.mpc.transcription import Transcription


def setups(env_id: str, env_kwargs: dict, horizon: int, form) -> dict:
    """The unscaled problem (scale forced to 1) and the scaled one, on the same loop."""
    rule = Transcription.objective_scale
    Transcription.objective_scale = lambda self: 1.0
    try:
        unscaled = sqp_controller(env_id, env_kwargs, horizon, form)
    finally:
        Transcription.objective_scale = rule
    scaled = sqp_controller(env_id, env_kwargs, horizon, form)
    return {"unscaled": unscaled, f"s = {scaled[1].mpc.objective_scale:g}": scaled}


if __name__ == "__main__":
    sys.exit(ab_main(__doc__, "objective_scaling", "objective", setups))
