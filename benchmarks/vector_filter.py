"""Batched safety filtering: vector envs, the swarm, and PPO training through the filter.

Three comparisons, each measured side by side in one process, the set-ups interleaved:

1. **Vector env** (``DoubleIntegrator-v0``, start noise 1 m, 8 sub-envs, GOCBF s0 = 1 W = 1e2,
   N = 8, uniform random proposals): ``VectorSafetyFilter`` (one batched solve a step) against
   ``SyncVectorEnv`` of one ``SafetyFilter`` per sub-env, certified (the default) and plain;
   the time per vector step, the filters' time beyond the bare vector env's, and how much of
   it IPOPT (the reference the fallback chain ends in) takes.  The actions are checked equal.
   Every filter MPC's fallback chain is built before the timing (``MPC.build_fallbacks``, the
   table gives its one-time cost): else the per-sub-env filters would build theirs eight times
   in the timed steps, the vector filter's shared MPC once.  The page also gives the lowest
   ratio the machine's cores allow: the bare env's time, plus the per-sub-env filters' own
   work spread evenly over every core, over the per-sub-env time (the batched filter does the
   same solves, so on two cores it cannot go below about half; the cores a run actually gets
   on a shared machine, measured at its start, can be fewer).
2. **Swarm** (``unicycle_swarm_v0``, 6 agents, 300 steps, DCBF N = 8, uniform random
   proposals): the batched ``ParallelSafetyFilter`` against the per-agent loop as it was
   before batching (the agents solved in turn, sharing one MPC's backoff), the same without
   the fallback chain's rescues and its proofs of infeasibility
   (``MPCSettings(rescue=False, prove_infeasible=False)``: the filter as it was before all
   three; the target compares with it), and the per-agent loop with per-agent backoff
   (``batched=False``, the batched filter's reference for equal actions).  Three episodes
   (seeds 0-2) by default: an episode's IPOPT fallbacks, most of its time, vary from seed to
   seed and with the last bits of a warm start, so one episode is a noisy sample.
3. **Training**: PPO (``MlpPolicy``, ``device="cpu"``, one torch thread, 4096 steps, seed 0)
   with 8 envs through ``VecSafetyFilter`` (GOCBF N = 8) against 8 unfiltered envs, and with
   one env through ``SafetyFilter`` (DCBF N = 1 certified and plain, the paper's CBF-QP; GOCBF
   N = 8 certified, also with the ``"sqp-convex-fatrop-c"`` backend, and plain) against one
   unfiltered env; three runs per set-up by default, the set-ups interleaved, each set-up's
   median compared (one run's wall time, the unfiltered one's too, varied by up to a third
   from run to run; the table gives the fastest and the slowest).

Usage:  python benchmarks/vector_filter.py [--rounds 3] [--swarm-seeds 3] [--ppo-repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, parallel_capacity
from _timing import REFERENCE_CLOCK, clock_reference, reference_key

import ocbf_gym  # noqa: F401  (registers the envs)
from ocbf_gym import forms
from ocbf_gym.mpc import MPCSettings
from ocbf_gym.wrappers import ParallelSafetyFilter, SafetyFilter, VectorSafetyFilter

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
N_ENVS = 8
GOCBF = forms.GOCBF(s0=1.0, weight=1e2)

clock_reference()  # the benchmark's own accounting of IPOPT's time


def _unique_mpcs(ctrls) -> list:
    """The distinct MPCs of the filter controllers ``ctrls`` (a certified one has one per
    mode)."""
    out: dict[int, object] = {}
    for c in ctrls:
        out.update((id(m), m) for m in c.mpcs)
    return list(out.values())


def _mpcs(ctrls) -> set[int]:
    return {reference_key(m) for m in _unique_mpcs(ctrls)}


def _build_fallbacks(ctrls) -> float:
    """Build the fallback chains of the controllers' MPCs now (``MPC.build_fallbacks``), as a
    loop with a deadline does; the wall time [s].  Otherwise the first step that needs a rescue
    or IPOPT pays for its build: once per MPC, so eight times for one SafetyFilter per sub-env
    and once for the vector filter's shared MPC, which a run of a few hundred steps would
    count as the batching's gain."""
    t0 = time.perf_counter()
    for m in _unique_mpcs(ctrls):
        m.build_fallbacks()
    return time.perf_counter() - t0


def _ipopt_time(ids) -> float:
    return sum(REFERENCE_CLOCK.get(i, (0, 0.0))[1] for i in ids)


# ---------------------------------------------------------------------- 1. vector env
def vector_env(rounds: int, steps: int, certified: bool) -> dict[str, dict[str, float]]:
    def make():
        return gym.make(ENV_ID, start_noise=1.0)

    kw = {"form": GOCBF, "horizon": 8, "certified": certified}
    setups = {
        "bare SyncVectorEnv": gym.vector.SyncVectorEnv([make] * N_ENVS),
        "SafetyFilter per sub-env": gym.vector.SyncVectorEnv(
            [lambda: SafetyFilter(make(), **kw)] * N_ENVS
        ),
        "VectorSafetyFilter": VectorSafetyFilter(gym.vector.SyncVectorEnv([make] * N_ENVS), **kw),
    }
    ctrls = {
        "SafetyFilter per sub-env": [e.controller for e in setups["SafetyFilter per sub-env"].envs],
        "VectorSafetyFilter": setups["VectorSafetyFilter"].controllers,
    }
    ids = {name: _mpcs(c) for name, c in ctrls.items()}
    built = {name: _build_fallbacks(c) for name, c in ctrls.items()}
    wall = dict.fromkeys(setups, 0.0)
    ipopt0 = {name: _ipopt_time(i) for name, i in ids.items()}
    equal = True
    for r in range(rounds):
        proposals = np.random.default_rng(r).uniform(-1.0, 1.0, (steps, N_ENVS, 2))
        applied = {}
        for name, env in setups.items():
            env.reset(seed=100 * r)
            log = []
            t0 = time.perf_counter()
            for a in proposals:
                out = env.step(a)
                log.append(out[4].get("safety", {}).get("applied"))
            wall[name] += time.perf_counter() - t0
            applied[name] = log
        a, b = applied["SafetyFilter per sub-env"], applied["VectorSafetyFilter"]
        equal &= all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    n = rounds * steps
    out = {name: {"ms": 1e3 * t / n} for name, t in wall.items()}
    for name, i in ids.items():
        out[name]["ipopt_ms"] = 1e3 * (_ipopt_time(i) - ipopt0[name]) / n
    for name, t in built.items():
        out[name]["build_s"] = t
    out["equal"] = {"ms": float(equal)}
    return out


# ---------------------------------------------------------------------- 2. swarm
def swarm(seeds: int) -> dict[str, dict[str, float]]:
    from ocbf_gym.envs import unicycle_swarm_v0

    def make(batched, before=False):
        return ParallelSafetyFilter(
            unicycle_swarm_v0.parallel_env(n_agents=6, max_episode_steps=300),
            form="dcbf",
            horizon=8,
            batched=batched,
            settings=MPCSettings(rescue=not before, prove_infeasible=not before),
        )

    setups = {
        "before batching, rescues and proofs": make(False, before=True),
        "before batching": make(False),
        "per agent, in turn": make(False),
        "batched": make(True),
    }
    for name in ("before batching, rescues and proofs", "before batching"):
        for c in setups[name]._controllers.values():
            c._backoff = c.mpc.backoff  # as before: the agents shared their MPC's backoff
    wall = dict.fromkeys(setups, 0.0)
    steps = dict.fromkeys(setups, 0)
    logs: dict[str, list] = {}
    ids = {name: _mpcs(p._controllers.values()) for name, p in setups.items()}
    ipopt0 = {name: _ipopt_time(i) for name, i in ids.items()}
    for seed in range(seeds):
        for name, penv in setups.items():
            rng = np.random.default_rng(seed)
            penv.reset(seed=seed)
            log = []
            t0 = time.perf_counter()
            while penv.agents:
                acts = {
                    a: rng.uniform(penv.action_space(a).low, penv.action_space(a).high)
                    for a in penv.agents
                }
                infos = penv.step(acts)[4]
                log.append({a: i["safety"]["applied"] for a, i in infos.items() if "safety" in i})
                steps[name] += 1
            wall[name] += time.perf_counter() - t0
            logs[name] = logs.get(name, []) + log

    def same(x, y):
        return len(x) == len(y) and all(
            a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
            for a, b in zip(x, y, strict=True)
        )

    out = {
        name: {"s": wall[name] / seeds, "ipopt_s": (_ipopt_time(ids[name]) - ipopt0[name]) / seeds}
        for name in setups
    }
    out["equal"] = {
        "batched == per agent": same(logs["batched"], logs["per agent, in turn"]),
        "batched == before": same(logs["batched"], logs["before batching"]),
    }
    return out


# ---------------------------------------------------------------------- 3. training
def training(repeats: int, total: int) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from ocbf_gym.sb3 import VecSafetyFilter

    torch.set_num_threads(1)

    def make():
        return gym.make(ENV_ID)

    def venv(name):
        if name == "1 env, unfiltered":
            return VecMonitor(DummyVecEnv([make]))
        if name == "1 env, DCBF N=1":
            return VecMonitor(DummyVecEnv([lambda: SafetyFilter(make(), horizon=1)]))
        if name == "1 env, DCBF N=1 (CBF-QP), plain":
            return VecMonitor(
                DummyVecEnv([lambda: SafetyFilter(make(), horizon=1, certified=False)])
            )
        if name == "1 env, GOCBF N=8":
            return VecMonitor(DummyVecEnv([lambda: SafetyFilter(make(), GOCBF, 8)]))
        if name == "1 env, GOCBF N=8, sqp-convex-fatrop-c":
            two = MPCSettings(backend="sqp-convex-fatrop-c")
            return VecMonitor(DummyVecEnv([lambda: SafetyFilter(make(), GOCBF, 8, settings=two)]))
        if name == "1 env, GOCBF N=8, plain":
            return VecMonitor(
                DummyVecEnv([lambda: SafetyFilter(make(), GOCBF, 8, certified=False)])
            )
        if name == "8 envs, unfiltered":
            return VecMonitor(DummyVecEnv([make] * N_ENVS))
        plain = name.endswith("plain")
        vec = VecSafetyFilter(DummyVecEnv([make] * N_ENVS), GOCBF, 8, certified=not plain)
        return VecMonitor(vec)

    names = [
        "1 env, unfiltered",
        "1 env, DCBF N=1",
        "1 env, DCBF N=1 (CBF-QP), plain",
        "1 env, GOCBF N=8",
        "1 env, GOCBF N=8, sqp-convex-fatrop-c",
        "1 env, GOCBF N=8, plain",
        "8 envs, unfiltered",
        "8 envs, VecSafetyFilter GOCBF N=8",
        "8 envs, VecSafetyFilter GOCBF N=8, plain",
    ]
    wall: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(repeats):
        for name in names:
            env = venv(name)  # built (and compiled) outside the timing
            n_steps = 2048 if env.num_envs == 1 else total // env.num_envs
            model = PPO("MlpPolicy", env, n_steps=n_steps, seed=0, device="cpu")
            t0, c0 = time.perf_counter(), time.process_time()
            model.learn(total)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            env.close()
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="vector-env rounds (100 steps each)")
    ap.add_argument("--swarm-seeds", type=int, default=3, help="swarm episodes per set-up")
    ap.add_argument("--ppo-repeats", type=int, default=3, help="PPO runs per set-up")
    ap.add_argument("--ppo-steps", type=int, default=4096)
    ap.add_argument("--skip", nargs="*", default=(), choices=("vector", "swarm", "training"))
    add_out_argument(ap, "vector_filter")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    rep = Report("Batched safety filtering", args.out)
    rep.add(__doc__.split("\n\n", 1)[1].split("\nUsage")[0].strip())
    cores = parallel_capacity()
    rep.add(
        f"Cores available to this run (two busy processes against one): "
        f"{cores:.2f} of {os.cpu_count()}."
    )
    if "vector" not in args.skip:
        for certified in (True, False):
            res = vector_env(args.rounds, 100, certified)
            equal = bool(res.pop("equal")["ms"])
            bare = res["bare SyncVectorEnv"]["ms"]
            rows = [
                [name, f"{r['ms']:.3f}", f"{r['ms'] - bare:.3f}",
                 f"{r['ipopt_ms']:.3f}" if "ipopt_ms" in r else "",
                 f"{r['ms'] - bare - r.get('ipopt_ms', 0.0):.3f}" if "ipopt_ms" in r else "",
                 f"{r['build_s']:.2f}" if "build_s" in r else ""]
                for name, r in res.items()
            ]  # fmt: skip
            label = "certified" if certified else "plain"
            rep.add(f"## Vector env, {label} filter ({args.rounds} x 100 steps)")
            rep.table(
                ["set-up", "per vector step [ms]", "beyond the bare env [ms]",
                 "of it IPOPT [ms]", "beyond the bare env, without IPOPT [ms]",
                 "fallbacks built before the timing [s]"],
                rows,
                note=f"Same actions as one SafetyFilter per sub-env: {'yes' if equal else 'NO'}.",
            )  # fmt: skip
            per, vec = res["SafetyFilter per sub-env"], res["VectorSafetyFilter"]
            rep.target(
                f"VectorSafetyFilter time per step / one SafetyFilter per sub-env, 8 envs, "
                f"N=8, {label}",
                vec["ms"] / per["ms"],
                0.4,
                lower=True,
            )
            n_cpu = os.cpu_count() or 1
            floor = (bare + (per["ms"] - bare) / n_cpu) / per["ms"]
            rep.add(
                f"Lowest ratio {n_cpu} cores allow ({label}): {floor:.3g}x (the bare env, "
                f"plus the per-sub-env filters' work spread evenly over every core)."
            )
            rest = (vec["ms"] - bare - vec["ipopt_ms"]) / (per["ms"] - bare - per["ipopt_ms"])
            rep.add(
                f"Without IPOPT's time in both, the ratio of the filters' time beyond the bare "
                f"env is {rest:.3g}x ({label})."
            )
    if "swarm" not in args.skip:
        res = swarm(args.swarm_seeds)
        eq = res.pop("equal")
        rep.add(f"## Swarm (6 agents, 300 steps, {args.swarm_seeds} episode(s) per set-up)")
        rep.table(
            ["set-up", "per episode [s]", "of it IPOPT [s]"],
            [[name, f"{r['s']:.2f}", f"{r['ipopt_s']:.2f}"] for name, r in res.items()],
            note=(
                f"Batched == per agent in turn (per-agent backoff): "
                f"{'yes' if eq['batched == per agent'] else 'NO'}; batched == before batching "
                f"(shared backoff): {'yes' if eq['batched == before'] else 'no'}."
            ),
        )
        rep.target(
            "swarm episode, before batching, the rescues and the proofs / batched",
            res["before batching, rescues and proofs"]["s"] / res["batched"]["s"],
            5.0,
        )
    if "training" not in args.skip:
        runs, cpu = training(args.ppo_repeats, args.ppo_steps)
        rep.add(f"## PPO, {args.ppo_steps} steps ({args.ppo_repeats} run(s) per set-up)")
        rows = [
            [k, f"{np.median(v):.2f}", f"{min(v):.2f}", f"{max(v):.2f}", f"{np.median(cpu[k]):.2f}"]
            for k, v in runs.items()
        ]
        rep.table(
            [
                "set-up",
                "wall time, median [s]",
                "fastest run [s]",
                "slowest run [s]",
                "CPU time, median [s]",
            ],
            rows,
            note="The filters are certified (the default on this task) unless marked plain; "
            "the targets are on the default filter, but the CBF-QP's on the paper's CBF-QP "
            "(plain: the certified DCBF N=1 filter also keeps a braking path inside the box, "
            "an NLP), as in peers.md and filter_overhead.md.  The targets compare medians; "
            "where the runs of a set-up spread wider than the target's margin (a shared "
            "machine), its verdict is within the noise.  The CPU time is the process's (all "
            "threads: the vector filter's batches run on up to one per CPU); a run's "
            "descheduling on a shared machine lengthens its wall time, not its CPU time.  A "
            "repeat runs every set-up in turn, so each repeat's own ratio compares runs "
            "seconds apart, which a machine whose speed drifts over minutes affects alike.",
        )
        res = {k: float(np.median(v)) for k, v in runs.items()}
        med_cpu = {k: float(np.median(v)) for k, v in cpu.items()}
        for what, num, den, goal in (
            ("PPO 8 envs, VecSafetyFilter GOCBF N=8 / unfiltered",
             "8 envs, VecSafetyFilter GOCBF N=8", "8 envs, unfiltered", 1.3),
            ("PPO 1 env, CBF-QP (DCBF N=1, plain) / unfiltered",
             "1 env, DCBF N=1 (CBF-QP), plain", "1 env, unfiltered", 1.15),
            ("PPO 1 env, GOCBF N=8 / unfiltered", "1 env, GOCBF N=8", "1 env, unfiltered", 1.5),
        ):  # fmt: skip
            rep.target(what, res[num] / res[den], goal, lower=True)
            paired = np.median(np.divide(runs[num], runs[den]))  # each repeat's own pair
            rep.add(
                f"{what}: on the CPU-time medians {med_cpu[num] / med_cpu[den]:.3g}x; the "
                f"median of each repeat's own ratio (its runs seconds apart) {paired:.3g}x."
            )
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
