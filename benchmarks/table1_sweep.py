"""Time the Table 1 sweep (Sec. 5.3) and the per-solve time of the crowd MPC.

    python benchmarks/table1_sweep.py sweep --data /tmp/table1 --jobs 2 [--episodes 100]
    python benchmarks/table1_sweep.py solves --n-agents 50 --episodes 5 [--backend ipopt]
    python benchmarks/table1_sweep.py filter --data /tmp/filter --episodes 100 --jobs 2

Each writes ``docs/benchmarks/table1_<what>.md`` (``--out``).
``sweep`` runs ``ocbf_gym.experiments.multi_agent.run`` (resumable: the same ``--data`` skips
recorded episodes; pass a fresh directory to time the whole sweep) and reports its wall time;
``--backend auto`` runs it on the default backend (the experiment's own default is IPOPT).
``solves`` runs a few episodes of every Table 1 method at one crowd size in this process and
prints the median and 95th percentile of the per-solve wall time.
``filter`` counts collisions of random (and, for the swarm, goal-greedy) proposals with and
without the safety filters: ``SafetyFilter`` on UnicycleCrowd-v0 (30 agents) and
``ParallelSafetyFilter`` on unicycle_swarm_v0 (6 agents), GOCBF s0 = 0.01, W = 1e4, N = 8.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from _report import Report, add_out_argument


def _sweep(args: argparse.Namespace, rep: Report) -> None:
    from ocbf_gym.experiments import multi_agent

    t0 = time.perf_counter()
    summary = multi_agent.run(
        Path(args.data),
        jobs=args.jobs,
        episodes=args.episodes,
        n_agents=args.n_agents,
        executor=args.executor,
        **({"backend": args.backend} if args.backend else {}),
    )
    wall = time.perf_counter() - t0
    rep.add(f"wall time {wall:.1f} s ({wall / 60:.1f} min) -> {summary}")


def _solves(args: argparse.Namespace, rep: Report) -> None:
    import gymnasium as gym

    from ocbf_gym.experiments.multi_agent import ENV_ID, METHODS

    sizes = args.n_agents or [50]
    total_cpu = total_wall = 0.0
    n_episodes = 0
    for n in sizes:
        for label, method in METHODS.items():
            method = dataclasses.replace(method, backend=args.backend)
            env = gym.make(ENV_ID, n_agents=n)
            env, ctrl = method.build(env)
            times, fails = [], 0
            c0, w0 = time.process_time(), time.perf_counter()
            for seed in range(args.episodes):
                obs, _ = env.reset(seed=seed)
                ctrl.reset()
                done = False
                while not done:
                    a, _ = ctrl.predict(obs)
                    times.append(ctrl.last_solution.solve_time)
                    fails += not ctrl.last_solution.success
                    obs, _, term, trunc, _ = env.step(a)
                    done = term or trunc
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            total_cpu += cpu
            total_wall += wall
            n_episodes += args.episodes
            t = 1e3 * np.asarray(times)
            rep.add(
                f"{label:22s} n_agents={n}: {len(t)} solves, median {np.median(t):.2f} ms, "
                f"p95 {np.percentile(t, 95):.2f} ms, max {t.max():.1f} ms, failed {fails}; "
                f"CPU {1e3 * cpu / len(t):.2f} ms/step, wall {1e3 * wall / len(t):.2f} ms/step"
            )
    rep.add(
        f"{n_episodes} episodes: CPU {total_cpu:.1f} s, wall {total_wall:.1f} s "
        f"(CPU share {total_cpu / total_wall:.2f}); CPU per episode "
        f"{total_cpu / n_episodes:.2f} s -> 1,600 episodes on 2 idle cores ~ "
        f"{1600 * total_cpu / n_episodes / 2 / 60:.1f} min"
    )


FILTER_FORM = {"s0": 0.01, "weight": 1e4}


def _greedy(obs: np.ndarray) -> np.ndarray:
    x, y, th = obs[:3]
    g = obs[3:7]
    e = (np.arctan2((g[1] + g[3]) / 2 - y, (g[0] + g[2]) / 2 - x) - th + np.pi) % (2 * np.pi)
    e -= np.pi
    return np.array([0.4 * max(np.cos(e), 0.0), np.clip(4 * e, -2, 2)], dtype=np.float32)


def swarm_episode(item: tuple[int, str, bool, int]) -> dict:
    """One swarm episode: (seed, proposals "random"|"greedy", filtered, n_agents) -> counts."""
    from ocbf_gym import forms
    from ocbf_gym.envs import unicycle_swarm_v0
    from ocbf_gym.wrappers import ParallelSafetyFilter

    seed, proposals, filtered, n = item
    penv = unicycle_swarm_v0.parallel_env(n_agents=n)
    if filtered:
        penv = ParallelSafetyFilter(penv, form=forms.GOCBF(**FILTER_FORM), horizon=8)
    obs, _ = penv.reset(seed=seed)
    for i, a in enumerate(penv.possible_agents):
        penv.action_space(a).seed(seed * 1000 + i)
    hit, reached, interventions = set(), set(), 0
    while penv.agents:
        if proposals == "random":
            acts = {a: penv.action_space(a).sample() for a in penv.agents}
        else:
            acts = {a: _greedy(obs[a]) for a in penv.agents}
        obs, _, _, _, infos = penv.step(acts)
        for a, inf in infos.items():
            if inf["collision"]:
                hit.add(a)
            if inf["goal_reached"]:
                reached.add(a)
            interventions += int(bool(inf.get("safety", {}).get("intervened", False)))
    return {
        "seed": seed,
        "proposals": proposals,
        "filtered": filtered,
        "collided_agents": len(hit),
        "episode_collision": bool(hit),
        "reached": len(reached),
        "interventions": interventions,
    }


def _filter(args: argparse.Namespace, rep: Report) -> None:
    from ocbf_gym.evaluation import Method, summarize_by, sweep
    from ocbf_gym.executors import run_tasks

    out = Path(args.data)
    out.mkdir(parents=True, exist_ok=True)
    n_ep = args.episodes or 100
    methods = [
        Method("random", policy="random"),
        Method(
            "random + SafetyFilter(GOCBF, N=8)",
            policy="random",
            filter_form="gocbf",
            filter_kwargs=FILTER_FORM,
            filter_horizon=8,
        ),
    ]
    t0 = time.perf_counter()
    res = sweep(
        "ocbf_gym/UnicycleCrowd-v0",
        methods,
        grid={"n_agents": [30]},
        seeds=range(n_ep),
        out=out / "crowd.jsonl",
        jobs=args.jobs,
    )
    rep.add(f"crowd ({n_ep} episodes per method, 30 agents): {time.perf_counter() - t0:.0f} s")
    for (m,), s in summarize_by(res.records, ("method",)).items():
        n_coll = sum(r["collision"] for r in res.records if r["method"] == m)
        rep.add(
            f"  {m:36s} collisions {n_coll}/{s['n']}, goal {s['success_rate']:.0%}, "
            f"interventions/episode {s['interventions_mean']:.1f}, "
            f"infeasible steps/episode {s['infeasible_steps_mean']:.2f}"
        )
    n_sw = args.swarm_episodes
    items = [(s, p, f, 6) for p in ("random", "greedy") for f in (False, True) for s in range(n_sw)]
    t0 = time.perf_counter()
    rows = [r for _, r in run_tasks(swarm_episode, items, jobs=args.jobs, desc="swarm")]
    rep.add(f"swarm ({n_sw} episodes per case, 6 agents): {time.perf_counter() - t0:.0f} s")
    for p in ("random", "greedy"):
        for f in (False, True):
            rs = [
                r
                for r in rows
                if isinstance(r, dict) and r["proposals"] == p and r["filtered"] == f
            ]
            rep.add(
                f"  {p:6s} {'+ ParallelSafetyFilter' if f else '(no filter)':24s} "
                f"episodes with a collision {sum(r['episode_collision'] for r in rs)}/"
                f"{len(rs)}, collided agents {sum(r['collided_agents'] for r in rs)}/"
                f"{6 * len(rs)}, agents at goal {sum(r['reached'] for r in rs)}"
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("sweep", "solves", "filter"))
    p.add_argument("--data", default="results/multi-agent", help="the sweeps' results folder")
    add_out_argument(p, "table1_sweep")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--n-agents", type=int, nargs="*", default=None)
    p.add_argument("--executor", default="process")
    p.add_argument("--swarm-episodes", type=int, default=20)
    p.add_argument("--backend", default=None, help="MPC backend (default: the package's)")
    args = p.parse_args()
    if args.out == "docs/benchmarks/table1_sweep.md":  # the default: one file per mode
        args.out = f"docs/benchmarks/table1_{args.what}.md"
    rep = Report(f"Table 1 ({args.what})", args.out)
    if args.what == "sweep":
        _sweep(args, rep)
    elif args.what == "filter":
        _filter(args, rep)
    else:
        args.episodes = args.episodes or 5
        rep.add("```")
        _solves(args, rep)
        rep.add("```")
    rep.write()


if __name__ == "__main__":
    main()
