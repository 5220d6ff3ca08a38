"""The MPC's backoff (``backoff_max``) against always trying the fast backend, and IPOPT alone.

Closed loops where the fast backend's answers get rejected in runs: the double integrator of
Sec. 5.1 with DCBF gamma = 0.1 at N = 16 and with the aggressive OCBF (W = 1e3) at N = 8,
100 steps each, and the 20-agent crowd with GOCBF s0 = 0.05 (Table 1's), 4 episodes.  The same
seeds for every set-up, the set-ups interleaved case by case in one process.  The default
backend is ``"auto"`` (the generated SQP on the DI, FATROP on the crowd).  Written to
``docs/benchmarks/backoff.md`` (``--out``): total ``predict`` time, median and p95 per call,
rejected fast answers and skipped solves.

Usage::

    python benchmarks/backoff.py [--out -]
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument
from _timing import timed_episode, warm_up

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.mpc import MPCSettings

CASES = [
    (
        "DI, DCBF gamma=0.1, N=16",
        "ocbf_gym/DoubleIntegrator-v0",
        {"terminate_on_goal": False},
        16,
        forms.DCBF(0.1),
        100,
        (0,),
    ),
    (
        "DI, OCBF aggressive W=1e3, N=8",
        "ocbf_gym/DoubleIntegrator-v0",
        {"terminate_on_goal": False},
        8,
        forms.OCBF("aggressive", 1e3),
        100,
        (0,),
    ),
    (
        "crowd 20 agents, GOCBF s0=0.05, N=8",
        "ocbf_gym/UnicycleCrowd-v0",
        {"n_agents": 20},
        8,
        forms.GOCBF(0.05, 1e4),
        300,
        (0, 1, 2, 3),
    ),
]
SETUPS = [
    ("IPOPT alone", "ipopt", 0),
    ("default, backoff_max=0", None, 0),
    ("default, backoff_max=8", None, 8),
]


def run(env_id, kwargs, horizon, form, steps, seeds, backend, backoff):
    env = gym.make(env_id, **kwargs)
    settings = MPCSettings(backend=backend, backoff_max=backoff)
    ctrl = MPCController.from_env(env, horizon=horizon, form=form, settings=settings)
    warm_up(env, ctrl, seeds[0])
    times = [dt for seed in seeds for dt in timed_episode(env, ctrl, seed, steps)]
    t = np.asarray(times) * 1e3
    return t, ctrl.mpc.n_backend_fallbacks, ctrl.mpc.n_backend_skips


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_out_argument(ap, "backoff")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    rep = Report(__doc__.splitlines()[0].rstrip("."), args.out)
    rep.add(__doc__.split("\n\n", 1)[1].split("\nUsage")[0].strip())
    rows = []
    for label, env_id, kwargs, horizon, form, steps, seeds in CASES:
        for name, backend, backoff in SETUPS:
            t, rejected, skipped = run(
                env_id, kwargs, horizon, form, steps, seeds, backend, backoff
            )
            rows.append([label, name, f"{t.sum():.0f}", f"{np.median(t):.3f}",
                         f"{np.percentile(t, 95):.2f}", rejected, skipped])  # fmt: skip
    rep.table(
        ["closed loop", "set-up", "total [ms]", "median [ms]", "p95 [ms]", "rejected", "skipped"],
        rows,
    )
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
