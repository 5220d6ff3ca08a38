"""The fallback chain's rescues (``MPCSettings.rescue``: the SQPs with DAQP and ProxQP) on and off.

Safety filters driven by uniform random proposals (which push the state against its bounds,
where the steps' feasible sets have almost no interior and the fast backends' answers get
rejected): the certified double-integrator filter (``DoubleIntegrator-v0``, start
(-3.5, -3.5) m with noise 0.5, 50-step episodes, GOCBF s0 = 1 W = 1e2 at N = 8; FATROP), the
same filter uncertified (the generated SQP), and the six-agent swarm (``unicycle_swarm_v0``,
300 steps, DCBF N = 8; FATROP).  The same seeds and proposals for both set-ups, interleaved
episode by episode in one process.  Per env step: the mean and p95 wall time of ``step``, how
many solves IPOPT answered and its total time, how many the rescues answered, and how many steps
the filter could not apply an optimal answer (``info["safety"]["fallback"]`` set).  The
certified filter's viability margin (``MPCSettings.viability_margin``) keeps its problems off
the edge of the viable set, so it leaves the rescues little to do; the uncertified filter and
the swarm still ride their bounds.

Usage::

    python benchmarks/rescue.py [--episodes 40] [--swarm-episodes 1] [--out -]
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile
from _timing import REFERENCE_CLOCK, clock_reference, reference_key

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import forms
from ocbf_gym.mpc import MPCSettings
from ocbf_gym.wrappers import ParallelSafetyFilter, SafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"
DI_KW = {"start": (-3.5, -3.5, 0.0, 0.0), "start_noise": 0.5, "max_episode_steps": 50}
GOCBF = forms.GOCBF(s0=1.0, weight=1e2)

clock_reference()  # the benchmark's own accounting of IPOPT's solves


class Tally:
    """What one set-up did over its episodes."""

    def __init__(self, mpcs):
        self.mpcs = list(mpcs)
        self.times: list[float] = []
        self.fallbacks = 0
        self.ipopt0 = self._ipopt()
        self.rescues0 = sum(m.n_rescues for m in self.mpcs)

    def _ipopt(self):
        rows = [REFERENCE_CLOCK.get(reference_key(m), (0, 0.0)) for m in self.mpcs]
        return sum(r[0] for r in rows), sum(r[1] for r in rows)

    def row(self, label: str, name: str) -> list:
        t = np.asarray(self.times) * 1e3
        n_ipopt, t_ipopt = (a - b for a, b in zip(self._ipopt(), self.ipopt0, strict=True))
        rescued = sum(m.n_rescues for m in self.mpcs) - self.rescues0
        return [label, name, len(t), f"{t.mean():.3f}", f"{percentile(t, 95):.2f}",
                n_ipopt, f"{t_ipopt:.2f}", rescued, self.fallbacks]  # fmt: skip


def single(label: str, certified: bool, episodes: int) -> list[list]:
    envs, tallies = {}, {}
    for name, rescue in (("rescue", True), ("no rescue", False)):
        env = SafetyFilter(gym.make(DI, **DI_KW), form=GOCBF, horizon=8, certified=certified,
                           settings=MPCSettings(rescue=rescue))  # fmt: skip
        env.reset(seed=0)
        env.step(np.zeros(2, np.float32))  # builds (and loads) the solvers, untimed
        envs[name], tallies[name] = env, Tally(list(env.controller.mpcs))
    for ep in range(episodes):
        for name, env in envs.items():
            tally, rng = tallies[name], np.random.default_rng(ep)
            env.reset(seed=ep)
            while True:
                a = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
                t0 = time.perf_counter()
                _, _, term, trunc, info = env.step(a)
                tally.times.append(time.perf_counter() - t0)
                tally.fallbacks += info["safety"]["fallback"] is not None
                if term or trunc:
                    break
    return [t.row(label, name) for name, t in tallies.items()]


def swarm(episodes: int) -> list[list]:
    from ocbf_gym.envs import unicycle_swarm_v0

    envs, tallies = {}, {}
    for name, rescue in (("rescue", True), ("no rescue", False)):
        penv = ParallelSafetyFilter(
            unicycle_swarm_v0.parallel_env(n_agents=6, max_episode_steps=300),
            form="dcbf", horizon=8, settings=MPCSettings(rescue=rescue),
        )  # fmt: skip
        mpcs = {id(c.mpc): c.mpc for c in penv._controllers.values()}
        envs[name], tallies[name] = penv, Tally(mpcs.values())
    for ep in range(episodes):
        for name, penv in envs.items():
            tally, rng = tallies[name], np.random.default_rng(ep)
            penv.reset(seed=ep)
            while penv.agents:
                acts = {
                    a: rng.uniform(penv.action_space(a).low, penv.action_space(a).high)
                    for a in penv.agents
                }
                t0 = time.perf_counter()
                infos = penv.step(acts)[4]
                tally.times.append(time.perf_counter() - t0)
                tally.fallbacks += sum(
                    i["safety"]["fallback"] is not None for i in infos.values() if "safety" in i
                )
    return [t.row("swarm, 6 agents, DCBF N=8", name) for name, t in tallies.items()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40, help="DI episodes per set-up")
    ap.add_argument("--swarm-episodes", type=int, default=1)
    add_out_argument(ap, "rescue")
    args = ap.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    rep = Report(__doc__.splitlines()[0].rstrip("."), args.out)
    rep.add(__doc__.split("\n\n", 1)[1].split("\nUsage")[0].strip())
    rows = single("DI certified, GOCBF N=8", True, args.episodes)
    rows += single("DI plain, GOCBF N=8", False, args.episodes)
    rows += swarm(args.swarm_episodes)
    rep.table(
        ["closed loop", "set-up", "env steps", "mean [ms]", "p95 [ms]", "IPOPT solves",
         "IPOPT [s]", "rescued", "fallback steps"],
        rows,
    )  # fmt: skip
    rep.add(
        "fallback steps: env steps (agent steps on the swarm) whose applied action is not the "
        "first input of an accepted solve (a feasible certified plan, the previous plan, the "
        "backup)."
    )
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
