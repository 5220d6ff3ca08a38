"""FATROP's crossover: the exact-Hessian SQP against the convexified one, per problem class.

Where FATROP stops a little short of the MPC's KKT test, the fallback chain continues from its
answer with two iterations of a generated SQP (``Backend.crossover``, only from an answer that
is feasible with a relative KKT error of at most ``ocbf_gym.backends.fatrop.CROSSOVER_KKT``).
Which SQP: ``"sqp-qrqp-c"`` (exact Hessian) or ``"sqp-qrqp-convex-c"`` (every QP convexified);
``Backend.crossover_linear`` takes the convexified one on linear dynamics.  Two closed loops
with FATROP as the fast backend (``backend="fatrop-c"``, the default backend's choice for
both):

- the certified double-integrator filter (``DoubleIntegrator-v0``, ``start_noise = 1``,
  GOCBF s0 = 1 W = 1e2 and OCBF conservative W = 1e3, N = 8, uniform random proposals):
  linear dynamics, the certificate's rows of changing curvature;
- the crowd of Table 1 (``UnicycleCrowd-v0``, 50 agents, GOCBF s0 = 0.05 W = 1e4, N = 8):
  nonlinear dynamics.

Every fast solve of the loop is recorded (its inputs), FATROP solves it again, and from each
rejected answer the crossover would start from, both SQPs start (the same point and active
multipliers): how many of their answers the MPC's check accepts, and their mean time.  A step
the crossover does not answer goes on to the rescues (the SQP with DAQP, about 1.5-4 ms here).

Usage::

    python benchmarks/crossover.py                    # 20 DI episodes, 10 crowd episodes
    python benchmarks/crossover.py --episodes 5 --crowd-episodes 3 --out -
"""

from __future__ import annotations

import argparse
import collections
import time
import warnings

import gymnasium as gym
from _replay import random_episode, record_fast_solves, stop_recording
from _report import Report, add_out_argument, md_table

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, backends, forms
from ocbf_gym.mpc import MPCSettings
from ocbf_gym.mpc.check import accepts, is_feasible
from ocbf_gym.mpc.solvers import build_fast
from ocbf_gym.wrappers import SafetyFilter

CROSSOVERS = ("sqp-qrqp-c", "sqp-qrqp-convex-c")


def di_inputs(form, episodes: int):
    env = gym.make("ocbf_gym/DoubleIntegrator-v0", start_noise=1.0)
    f = SafetyFilter(env, form, 8, settings=MPCSettings(backend="fatrop-c"))
    inputs = record_fast_solves(f.controller.mpc)
    for seed in range(episodes):
        random_episode(f, seed)
    return f.controller.mpc, inputs


def crowd_inputs(episodes: int):
    env = gym.make("ocbf_gym/UnicycleCrowd-v0", n_agents=50)
    ctrl = MPCController.from_env(env, horizon=8, form=forms.GOCBF(s0=0.05, weight=1e4))
    inputs = record_fast_solves(ctrl.mpc)
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        ctrl.reset()
        while True:
            action, _ = ctrl.predict(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    return ctrl.mpc, inputs


def compare(mpc, inputs) -> list[list[object]]:
    settings, tr, fast = mpc.settings, mpc._tr, mpc._fast
    stop_recording(mpc)
    own = mpc.fallbacks.own_settings(dict(backends.get("fatrop-c").crossover_options))
    solvers = {name: build_fast(tr, backends.get(name), own) for name in CROSSOVERS}
    counts = collections.Counter()
    tally = {name: [0, 0.0] for name in CROSSOVERS}
    for w0, p, _ in inputs:
        ok, _, _ = fast.solve(w0, p)
        check = fast.check
        if accepts(ok, check, settings.check_tol, settings.kkt_tol):
            continue
        counts["rejected"] += 1
        if (
            not is_feasible(check, settings.check_tol)
            or check.kkt[0] > backends.fatrop.CROSSOVER_KKT
        ):
            continue
        counts["close"] += 1
        for name, cross in solvers.items():
            t0 = time.perf_counter()
            done, _, _ = cross.start_from(fast, settings.check_tol)
            tally[name][1] += time.perf_counter() - t0
            tally[name][0] += accepts(done, cross.check, settings.check_tol, settings.kkt_tol)
    rows = []
    for name, (answered, wall) in tally.items():
        mean = f"{1e3 * wall / counts['close']:.2f}" if counts["close"] else "-"
        rows.append([name, len(inputs), counts["rejected"], counts["close"], answered, mean])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="DI episodes per filter")
    ap.add_argument("--crowd-episodes", type=int, default=10)
    add_out_argument(ap, "crossover")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    rep = Report("FATROP's crossover: exact-Hessian and convexified SQP", args.out)
    rep.add(__doc__.split("\n\n", 1)[1].split("Usage::")[0].strip())
    header = ["crossover", "fast solves", "FATROP rejected", "close (crossover starts)",
              "crossover answered", "crossover mean [ms]"]  # fmt: skip
    loops = {
        "DI certified filter, GOCBF s0=1 W=1e2, N=8": lambda: di_inputs(
            forms.GOCBF(1.0, 1e2), args.episodes
        ),
        "DI certified filter, OCBF conservative W=1e3, N=8": lambda: di_inputs(
            forms.OCBF("conservative", 1e3), args.episodes
        ),
        "crowd, 50 agents, GOCBF s0=0.05 W=1e4, N=8": lambda: crowd_inputs(args.crowd_episodes),
    }
    for label, record in loops.items():
        mpc, inputs = record()
        crossover = mpc.fallbacks.crossover.name if mpc.fallbacks.crossover is not None else "none"
        rep.add(f"## {label} (the default's crossover: `{crossover}`)")
        rep.add(md_table(header, compare(mpc, inputs)))
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
