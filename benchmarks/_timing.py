"""Timed closed-loop episodes shared by the benchmarks (not a benchmark itself)."""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import MPCController, forms
from ocbf_gym.mpc import MPCSettings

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


def warm_up(env, ctrl, seed: int, steps: int = 3) -> None:
    """A few untimed solves (the first calls touch memory the later ones reuse), then zero the
    MPC's counters.  A generated solver is compiled when the MPC is built, so nothing else is
    left to exclude."""
    mpc = ctrl.mpc
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    for _ in range(steps):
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
        One row (a list) per set-up: label, name, median and p95 per ``predict`` [ms], total
        [ms], rejected fast answers (fallbacks) and solves the backoff sent straight to IPOPT.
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
        rows.append([
            label, f"{name}{impl}", f"{np.median(t):.3f}", f"{np.percentile(t, 95):.3f}",
            f"{t.sum():.0f}", m.n_backend_fallbacks, m.n_backend_skips,
        ])  # fmt: skip
    return rows


def sqp_controller(env_id: str, env_kwargs: dict, horizon: int, form, settings=None):
    """(env, controller) on the generated SQP (``"sqp-qrqp-c"``, compiled when built), the
    backend the SQP A/B benchmarks are about, with ``settings`` (an ``MPCSettings``)."""
    settings = (settings or MPCSettings()).with_backend("sqp-qrqp-c")
    env = gym.make(env_id, **env_kwargs)
    return env, MPCController.from_env(env, horizon=horizon, form=form, settings=settings)


def ab_main(doc: str, name: str, column: str, setups: Callable, argv=None) -> int:
    """Command line of an A/B benchmark: every closed loop of ``AB_*``, one row per set-up.

    Args:
        doc: the benchmark's docstring (its first line is the title and ``--help``).
        name: the benchmark's name (its results file is ``docs/benchmarks/<name>.md``).
        column: header of the set-up column.
        setups: ``(env_id, env_kwargs, horizon, form) -> {name: (env, controller)}``.
    """
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per DI case")
    ap.add_argument("--no-crowd", action="store_true", help="skip the crowd loops")
    add_out_argument(ap, name)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    rep = Report(doc.splitlines()[0].rstrip("."), args.out)
    rep.add(doc.split("\n\n", 1)[1].split("\nUsage")[0].strip())
    cases = []
    di = ("ocbf_gym/DoubleIntegrator-v0", {"terminate_on_goal": False})
    for horizon in AB_HORIZONS:
        for label, form in AB_DI_FORMS:
            cases.append((f"DI {label}, N={horizon}", *di, horizon, form, [0] * args.repeats, 100))
    if not args.no_crowd:
        for n, label, form in AB_CROWD:
            crowd = ("ocbf_gym/UnicycleCrowd-v0", {"n_agents": n})
            cases.append((f"crowd {n}, {label}, N=8", *crowd, 8, form, (0, 1, 2), 80))
    rows = []
    for label, env_id, env_kwargs, horizon, form, seeds, steps in cases:
        rows += ab_rows(label, setups(env_id, env_kwargs, horizon, form), seeds, steps)
    rep.table(
        ["closed loop", column, "median [ms]", "p95 [ms]", "total [ms]", "rejected", "skipped"],
        rows,
    )
    rep.write()
    return 0


#: [solves, wall time [s]] in the reference solver (IPOPT) per MPC (keyed by
#: :func:`reference_key`), counted once :func:`clock_reference` has run.
REFERENCE_CLOCK: dict[int, list] = {}


def reference_key(mpc) -> int:
    """The key of ``mpc`` in :data:`REFERENCE_CLOCK`: the id of its fallback chain."""
    return id(mpc.fallbacks)


def clock_reference() -> None:
    """Count every MPC's reference solves and their wall time in :data:`REFERENCE_CLOCK` (the
    benchmarks' own accounting: ``FallbackChain.reference_solution`` wrapped, once per
    process)."""
    from ocbf_gym.mpc.chain import FallbackChain

    inner = FallbackChain.reference_solution
    if getattr(inner, "clocked", False):
        return

    def clocked(self, p, w0, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(self, p, w0, **kwargs)
        finally:
            acc = REFERENCE_CLOCK.setdefault(id(self), [0, 0.0])
            acc[0] += 1
            acc[1] += time.perf_counter() - t0

    clocked.clocked = True
    FallbackChain.reference_solution = clocked
