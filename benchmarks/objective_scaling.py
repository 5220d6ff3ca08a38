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

import argparse
import datetime
import os
import warnings

import gymnasium as gym
import numpy as np
from _timing import timed_episode

import ocbf_gym  # noqa: F401
import ocbf_gym.mpc as mpc_module
from ocbf_gym import MPCController, forms

DI_FORMS = [
    ("DCBF gamma=0.1", forms.DCBF(0.1)),
    ("OCBF conservative W=1e3", forms.OCBF("conservative", 1e3)),
    ("GOCBF s0=1 W=1e2", forms.GOCBF(1.0, 1e2)),
]
CROWD = [
    (20, "DCBF gamma=0.1", forms.DCBF(0.1)),
    (20, "GOCBF s0=0.05 W=1e4", forms.GOCBF(0.05, 1e4)),
    (50, "DCBF gamma=0.1", forms.DCBF(0.1)),
]


def build(env_id: str, env_kwargs: dict, horizon: int, form, scaled: bool):
    """(env, controller) with the objective scaling on or forced off."""
    rule = mpc_module._objective_scale
    if not scaled:
        mpc_module._objective_scale = lambda *args: 1.0
    try:
        env = gym.make(env_id, **env_kwargs)
        ctrl = MPCController.from_env(env, horizon=horizon, form=form)
    finally:
        mpc_module._objective_scale = rule
    ctrl.mpc.wait_for_codegen()
    return env, ctrl


def compare(label: str, env_id: str, env_kwargs: dict, horizon: int, form, seeds, steps):
    """One table row per set-up."""
    setups = {s: build(env_id, env_kwargs, horizon, form, s) for s in (False, True)}
    times = {False: [], True: []}
    for seed in seeds:
        for scaled, (env, ctrl) in setups.items():
            times[scaled] += timed_episode(env, ctrl, seed, steps)
    rows = []
    for scaled, (_, ctrl) in setups.items():
        t = np.asarray(times[scaled]) * 1e3
        m = ctrl.mpc
        name = f"s = {m.objective_scale:g}" if scaled else "unscaled"
        rows.append(
            f"| {label} | {name} | {np.median(t):.3f} | {np.percentile(t, 95):.3f} | "
            f"{t.sum():.0f} | {m.n_backend_fallbacks} | {m.n_backend_skips} |"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per DI case")
    ap.add_argument("--no-crowd", action="store_true", help="skip the crowd loops")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"- date: {stamp}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print("- command: `python benchmarks/objective_scaling.py`\n")
    print("| closed loop | objective | median [ms] | p95 [ms] | total [ms] | rejected | skipped |")
    print("|---|---|---|---|---|---|---|")
    di = ("ocbf_gym/DoubleIntegrator-v0", {"terminate_on_goal": False})
    for horizon in (2, 8, 16, 32):
        for name, form in DI_FORMS:
            label = f"DI {name}, N={horizon}"
            seeds = [0] * args.repeats
            for row in compare(label, *di, horizon, form, seeds, 100):
                print(row, flush=True)
    if not args.no_crowd:
        for n, name, form in CROWD:
            label = f"crowd {n}, {name}, N=8"
            env = ("ocbf_gym/UnicycleCrowd-v0", {"n_agents": n})
            for row in compare(label, *env, 8, form, (0, 1, 2), 80):
                print(row, flush=True)
    print(f"\n- load average at the end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
