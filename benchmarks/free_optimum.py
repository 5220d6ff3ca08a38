"""The free optimum (``MPCSettings.free_optimum``) and the interior point's start from it
(``Backend.free_start``), each on and off, on the double-integrator safety filters.

The proposals are a fresh PPO policy's: N(0, 1) per input, clipped into the input box (seeded,
the same for every set-up), from ``DoubleIntegrator-v0``'s default start; the set-ups are
interleaved episode by episode (``max_episode_steps`` 200) in one process.  Set-ups:

- *default*: the free optimum answers the steps where it holds; FATROP starts the others from
  the free point;
- *shifted start*: the free optimum on, FATROP from the shifted plan (the default before
  ``free_start``; the backend's flag turned off on the built MPC);
- *every step solved*: ``MPCSettings(free_optimum=False)``.

Per filter and set-up: the filter's total time (``SafetyFilterController.filter``), its mean,
median and p95 per step, the steps the free optimum answered, those the fast backend (or its
crossover) answered, and those left to the rescues, the proofs and IPOPT.  The closed loops
are not identical (a solver returns the free optimum only up to its tolerance, and the next
steps start from there), so the proposals are the same but the states drift apart.  So the
answers are compared problem by problem instead, untimed: at every step the free optimum
answered (default set-up), the same problem solved from a cold start with the free optimum
off; the table gives the largest difference of u_0 (an interior point returns a u_0 on an
active bound up to ~1e-4 inside it) and how many such solves reached a lower cost than the
free optimum (by more than IPOPT's bound relaxation allows; none can: it is the global
minimum).

Usage::

    python benchmarks/free_optimum.py [--episodes 10] [--out -]
"""

from __future__ import annotations

import argparse
import collections
import time

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import forms
from ocbf_gym.controllers import SafetyFilterController
from ocbf_gym.mpc import FREE_OPTIMUM, MPC, MPCSettings

DI = "ocbf_gym/DoubleIntegrator-v0"
FILTERS = {
    "GOCBF N=8, certified": (forms.GOCBF(s0=1.0, weight=1e2), 8, True),
    "DCBF N=8, certified": (forms.DCBF(0.1), 8, True),
    "OCBF conservative N=8, certified": (forms.OCBF("conservative", weight=1e3), 8, True),
    "DCBF N=1, certified": (forms.DCBF(0.1), 1, True),
    "DCBF N=1 (CBF-QP), plain": (forms.DCBF(0.1), 1, False),
    "GOCBF N=8, plain": (forms.GOCBF(s0=1.0, weight=1e2), 8, False),
}
SETUPS = ("default", "shifted start", "every step solved")


def _controller(spec, form, horizon, certified, setup):
    settings = MPCSettings(free_optimum=setup != "every step solved")
    ctrl = SafetyFilterController(spec, form, horizon, certified=certified, settings=settings)
    if setup == "shifted start":
        for mpc in ctrl.mpcs:
            mpc._free_start = False  # before the first step builds the step kernel
    return ctrl


def run(episodes: int):
    env = gym.make(DI, max_episode_steps=200)
    spec = env.unwrapped.control_spec()
    out = {}
    for fname, (form, horizon, certified) in FILTERS.items():
        ctrls = {s: _controller(spec, form, horizon, certified, s) for s in SETUPS}
        times = {s: [] for s in SETUPS}
        kinds = {s: collections.Counter() for s in SETUPS}
        for ep in range(episodes):
            for s, ctrl in ctrls.items():
                rng = np.random.default_rng(ep)
                obs, _ = env.reset(seed=ep)
                ctrl.reset()
                while True:
                    u = np.clip(rng.normal(0.0, 1.0, 2), -1.0, 1.0)
                    t0 = time.perf_counter()
                    res = ctrl.filter(obs, u)
                    times[s].append(time.perf_counter() - t0)
                    sol = res.solution
                    free, fast = sol.backend == FREE_OPTIMUM, sol.fallback_backend is None
                    kinds[s]["free" if free else "fast" if fast else "other"] += 1
                    obs, _, term, trunc, _ = env.step(res.applied)
                    if term or trunc:
                        break
        out[fname] = (times, kinds, _agreement(spec, form, horizon, certified, episodes, env))
    return out


def _agreement(spec, form, horizon, certified, episodes, env) -> tuple[float, int, int]:
    """(largest |u_0 - the solver's u_0|, solves below the free optimum's cost, free steps)
    over the default set-up's free steps, each problem solved again with the free optimum
    off, from a cold start."""
    ctrl = _controller(spec, form, horizon, certified, "default")
    off = MPCSettings(free_optimum=False)
    ref = MPC.filter(spec, form, horizon, terminal=ctrl.mpc.terminal, settings=off)
    dev, below, n = 0.0, 0, 0
    for ep in range(episodes):
        rng = np.random.default_rng(ep)
        obs, _ = env.reset(seed=ep)
        ctrl.reset()
        while True:
            u = np.clip(rng.normal(0.0, 1.0, 2), -1.0, 1.0)
            res = ctrl.filter(obs, u)
            sol = res.solution
            if sol.backend == FREE_OPTIMUM:
                inputs = spec.decoder.decode(obs, horizon)
                other = ref.solve(inputs.x0, np.clip(u, -1.0, 1.0), inputs.barrier_params)
                if other.success:
                    n += 1
                    dev = max(dev, float(np.max(np.abs(other.u0 - sol.u0))))
                    slack = 1e-8 * float(np.sum(np.abs(sol.lam_x) * np.maximum(1, np.abs(sol.w))))
                    below += other.cost < sol.cost - slack - 1e-9
            obs, _, term, trunc, _ = env.step(res.applied)
            if term or trunc:
                break
    return dev, below, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    add_out_argument(ap, "free_optimum")
    args = ap.parse_args()
    rep = Report("The free optimum and the interior point's start from it", args.out)
    rep.add(__doc__.split("\n\n", 1)[1].rsplit("\n\nUsage", 1)[0].strip())
    rows = []
    totals = {}
    agree = []
    for fname, (times, kinds, (dev, below, n)) in run(args.episodes).items():
        for s in SETUPS:
            t = np.asarray(times[s]) * 1e3
            k = kinds[s]
            totals[fname, s] = t.sum() / 1e3
            rows.append([fname, s, len(t), f"{t.sum() / 1e3:.2f}", f"{t.mean():.3f}",
                         f"{np.median(t):.3f}", f"{percentile(t, 95):.3f}", k["free"], k["fast"],
                         k["other"]])  # fmt: skip
        agree.append([fname, n, f"{dev:.1e}", below])
    rep.table(
        ["filter", "set-up", "steps", "total [s]", "mean [ms]", "median [ms]", "p95 [ms]",
         "free", "fast backend", "rescues, proofs, IPOPT"],
        rows,
        note="free: steps the free optimum answered; fast backend: FATROP or the SQP (or the "
        "crossover).",
    )  # fmt: skip
    rep.add("## The free steps solved again (same problem, free optimum off, cold start)")
    rep.table(["filter", "free steps solved", "max |u_0 difference|", "solves below its cost"],
              agree)  # fmt: skip
    for fname in FILTERS:
        base = totals[fname, "every step solved"]
        rep.add(
            f"- {fname}: every step solved / default {base / totals[fname, 'default']:.2f}x, "
            f"shifted start / default "
            f"{totals[fname, 'shifted start'] / totals[fname, 'default']:.2f}x"
        )
    rep.write()


if __name__ == "__main__":
    main()
