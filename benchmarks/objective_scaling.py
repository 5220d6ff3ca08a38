"""The qrqp backends' objective scaling (``MPC.objective_scale``) against the unscaled problem.

Both set-ups use the default backend (``"sqp-qrqp-c"``, compiled before timing) on the same
closed loops, alternated loop by loop in one process: the double integrator of Sec. 5.1 (the
paper's start, 100 steps, no goal termination) with DCBF gamma = 0.1, OCBF conservative
W = 1e3 and GOCBF s0 = 1, W = 1e2 at N = 2, 8, 16, 32, and the crowd (``UnicycleCrowd-v0``,
80 steps, seeds 0-2) with 20 and 50 agents.  "Unscaled" builds the MPC with the scale forced
to 1.  Printed (Markdown): median and p95 per ``predict`` call, the total time of the loops,
rejected fast answers (fallbacks) and solves the backoff sent straight to IPOPT.

Usage::

    python benchmarks/objective_scaling.py            # 3 repeats of every DI loop
    python benchmarks/objective_scaling.py --repeats 1 --no-crowd
"""

from __future__ import annotations

import sys

from _timing import ab_main, default_controller

import ocbf_gym.mpc as mpc_module


def setups(env_id: str, env_kwargs: dict, horizon: int, form) -> dict:
    """The unscaled problem (scale forced to 1) and the scaled one, on the same loop."""
    rule = mpc_module._objective_scale
    mpc_module._objective_scale = lambda *args: 1.0
    try:
        unscaled = default_controller(env_id, env_kwargs, horizon, form)
    finally:
        mpc_module._objective_scale = rule
    scaled = default_controller(env_id, env_kwargs, horizon, form)
    return {"unscaled": unscaled, f"s = {scaled[1].mpc.objective_scale:g}": scaled}


if __name__ == "__main__":
    sys.exit(ab_main(__doc__, "objective_scaling.py", "objective", setups))
