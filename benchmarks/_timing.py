"""Timed closed-loop episodes shared by the benchmarks (not a benchmark itself)."""

from __future__ import annotations

import argparse
import datetime
import os
import time
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import MPCController, forms

#: The closed loops of the A/B benchmarks: the double integrator of Sec. 5.1 with these forms
#: at N = 2, 8, 16, 32 (100 steps from the paper's start, no goal termination), and the crowd
#: (``UnicycleCrowd-v0``, N = 8, 80 steps, seeds 0-2).
AB_DI_FORMS = [
    ("DCBF gamma=0.1", forms.DCBF(0.1)),
    ("OCBF conservative W=1e3", forms.OCBF("conservative", 1e3)),
    ("GOCBF s0=1 W=1e2", forms.GOCBF(1.0, 1e2)),
]
AB_HORIZONS = (2, 8, 16, 32)
AB_CROWD = [
    (20, "DCBF gamma=0.1", forms.DCBF(0.1)),
    (20, "GOCBF s0=0.05 W=1e4", forms.GOCBF(0.05, 1e4)),
    (50, "DCBF gamma=0.1", forms.DCBF(0.1)),
]


def timed_episode(env, ctrl, seed: int, steps: int) -> list[float]:
    """Wall time [s] of each ``ctrl.predict`` call over one episode of at most ``steps``.

    Resets the env with ``seed`` and the controller, then steps until the episode ends.
    """
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        action, _ = ctrl.predict(obs)
        times.append(time.perf_counter() - t0)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return times


def warm_up(env, ctrl, seed: int, steps: int = 10) -> None:
    """Run the first solves untimed until the generated solver's twin check is over, then
    zero the MPC's counters (the checked solves cost about twice as much: timing them would
    charge a set-up for being verified)."""
    mpc = ctrl.mpc
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    for _ in range(steps):
        if not mpc.verifying:
            break
        action, _ = ctrl.predict(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=seed)
    mpc.n_backend_fallbacks = mpc.n_backend_skips = 0


def ab_rows(label: str, setups: dict, seeds, steps: int) -> list[str]:
    """Markdown rows comparing set-ups on the same closed loops, alternated loop by loop.

    Args:
        label: the closed loop's name (first column).
        setups: name -> (env, controller), each controller an ``MPCController``.
        seeds: env seeds, one closed loop per seed and set-up.
        steps: most steps per loop.

    Returns:
        One row per set-up: label, name, median and p95 per ``predict`` [ms], total [ms],
        rejected fast answers (fallbacks) and solves the backoff sent straight to IPOPT.
    """
    times = {name: [] for name in setups}
    for env, ctrl in setups.values():
        warm_up(env, ctrl, seeds[0])
    for seed in seeds:
        for name, (env, ctrl) in setups.items():
            times[name] += timed_episode(env, ctrl, seed, steps)
    rows = []
    for name, (_, ctrl) in setups.items():
        t = np.asarray(times[name]) * 1e3
        m = ctrl.mpc
        impl = "" if m.backend_impl == "generated" else f" ({m.backend_impl})"
        rows.append(
            f"| {label} | {name}{impl} | {np.median(t):.3f} | {np.percentile(t, 95):.3f} | "
            f"{t.sum():.0f} | {m.n_backend_fallbacks} | {m.n_backend_skips} |"
        )
    return rows


def default_controller(env_id: str, env_kwargs: dict, horizon: int, form):
    """(env, controller) with the default backend, compiled before timing."""
    env = gym.make(env_id, **env_kwargs)
    ctrl = MPCController.from_env(env, horizon=horizon, form=form)
    ctrl.mpc.wait_for_codegen()
    return env, ctrl


def ab_main(doc: str, script: str, column: str, setups: Callable, argv=None) -> int:
    """Command line of an A/B benchmark: every closed loop of ``AB_*``, one row per set-up.

    Args:
        doc: the benchmark's docstring (its first line is the ``--help`` description).
        script: the benchmark's file name, for the printed command.
        column: header of the set-up column.
        setups: ``(env_id, env_kwargs, horizon, form) -> {name: (env, controller)}``.
    """
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per DI case")
    ap.add_argument("--no-crowd", action="store_true", help="skip the crowd loops")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"- date: {stamp}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    print(f"- command: `python benchmarks/{script}`\n")
    print(f"| closed loop | {column} | median [ms] | p95 [ms] | total [ms] | rejected | skipped |")
    print("|---|---|---|---|---|---|---|")
    cases = []
    di = ("ocbf_gym/DoubleIntegrator-v0", {"terminate_on_goal": False})
    for horizon in AB_HORIZONS:
        for name, form in AB_DI_FORMS:
            cases.append((f"DI {name}, N={horizon}", *di, horizon, form, [0] * args.repeats, 100))
    if not args.no_crowd:
        for n, name, form in AB_CROWD:
            crowd = ("ocbf_gym/UnicycleCrowd-v0", {"n_agents": n})
            cases.append((f"crowd {n}, {name}, N=8", *crowd, 8, form, (0, 1, 2), 80))
    for label, env_id, env_kwargs, horizon, form, seeds, steps in cases:
        for row in ab_rows(label, setups(env_id, env_kwargs, horizon, form), seeds, steps):
            print(row, flush=True)
    print(f"\n- load average at the end: {os.getloadavg()[0]:.1f}")
    return 0
