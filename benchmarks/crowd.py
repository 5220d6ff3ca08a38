"""Table 1's crowd MPC: the default backend against IPOPT, episode by episode (Sec. 5.3).

    python benchmarks/crowd.py [--seeds 20] [--n-agents 50] [--methods-seeds 10] [--out -]

``UnicycleCrowd-v0`` with 50 agents, ``GOCBF(s0=0.05, weight=1e4)``, N = 8: each seed's episode
runs once per method, the methods one after the other (interleaved episode by episode, so a
load change hits them alike).  Methods: the default (``"auto"``, which picks ``"fatrop-c"`` for
the unicycle's nonlinear dynamics, :mod:`ocbf_gym.backends.auto`), IPOPT, and the SQP with
qrqp as generated code (``"sqp-qrqp-c"``, the default before, on the same problem).

Reported per method: the episodes' total time (``predict`` calls), its ratio to IPOPT's, the
per-solve median and p95 of the wall time and of the thread's CPU time (on a shared machine
the wall-time tail is mostly the process being descheduled), rejected fast answers and the
solves the backoff sent straight to IPOPT, and the episodes whose outcome (goal reached,
collision) equals IPOPT's.  Then the other three Table 1 methods (ODCBF gamma = 0.1, 0.9, GOCBF
s0 = 0.01) on ``--methods-seeds`` seeds, default against IPOPT (what Table 1 needs to switch),
and the auto rule's two choices on the double integrator (linear dynamics), the other class.
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.experiments import multi_agent
from ocbf_gym.mpc import SKIPPED, MPCSettings

ENV_ID = "ocbf_gym/UnicycleCrowd-v0"


def episode(env, ctrl, seed: int) -> dict:
    """One episode: per-solve wall and CPU times [s], fallbacks, skips and the outcome."""
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    wall, cpu, fb, skip = [], [], 0, 0
    while True:
        t0, c0 = time.perf_counter(), time.thread_time()
        action, _ = ctrl.predict(obs)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
        sol = ctrl.last_solution
        if sol.fallback_backend is not None:
            skip += sol.primary_status == SKIPPED
            fb += sol.primary_status != SKIPPED
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    outcome = (bool(info["goal_reached"]), bool(info["collision"]))
    return {"wall": wall, "cpu": cpu, "fb": fb, "skip": skip, "outcome": outcome}


def compare(env_kwargs: dict, form, horizon: int, methods: dict, seeds) -> dict:
    """``methods``: name -> backend; every seed's episode for every method, interleaved."""
    env = gym.make(ENV_ID, **env_kwargs)
    ctrls = {
        name: MPCController.from_env(
            env, horizon=horizon, form=form, settings=MPCSettings(backend=b)
        )
        for name, b in methods.items()
    }
    res = {name: [] for name in methods}
    for seed in seeds:
        for name, ctrl in ctrls.items():
            res[name].append(episode(env, ctrl, seed))
    impl = {name: f"{c.mpc.backend} ({c.mpc.backend_impl})" for name, c in ctrls.items()}
    return {"res": res, "impl": impl}


def rows(data: dict, ref: str) -> tuple[list[list], dict]:
    res, impl = data["res"], data["impl"]
    total_ref = sum(sum(e["wall"]) for e in res[ref])
    out, summary = [], {}
    for name, eps in res.items():
        wall = 1e3 * np.concatenate([e["wall"] for e in eps])
        cpu = 1e3 * np.concatenate([e["cpu"] for e in eps])
        total = wall.sum() / 1e3
        same = np.mean([e["outcome"] == r["outcome"] for e, r in zip(eps, res[ref], strict=True)])
        success = sum(o[0] and not o[1] for o in (e["outcome"] for e in eps))
        summary[name] = {
            "ratio": total_ref / total,
            "same": same,
            "p95": percentile(wall, 95),
            "cpu_p95": percentile(cpu, 95),
        }
        out.append([
            name, impl[name], f"{total:.2f}", f"{total_ref / total:.2f}", f"{np.median(wall):.2f}",
            f"{percentile(wall, 95):.2f}", f"{np.median(cpu):.2f}", f"{percentile(cpu, 95):.2f}",
            sum(e["fb"] for e in eps), sum(e["skip"] for e in eps), len(wall),
            f"{same:.0%}", f"{success}/{len(eps)}",
        ])  # fmt: skip
    return out, summary


HEADER = ["method", "backend", "total [s]", "IPOPT / method", "median [ms]", "p95 [ms]",
          "CPU median [ms]", "CPU p95 [ms]", "rejected", "skipped", "solves",
          "outcome = IPOPT's", "successes"]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--n-agents", type=int, default=50)
    ap.add_argument("--methods-seeds", type=int, default=10, help="0 skips the other methods")
    add_out_argument(ap, "crowd")
    args = ap.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    rep = Report("Crowd MPC (Table 1): the default backend against IPOPT", args.out)
    rep.add(__doc__.split("\n\n", 2)[2].strip())
    methods = {"default": "auto", "ipopt": "ipopt", "sqp-qrqp-c": "sqp-qrqp-c"}
    form = forms.GOCBF(0.05, 1e4)
    data = compare({"n_agents": args.n_agents}, form, 8, methods, range(args.seeds))
    table, s = rows(data, "ipopt")
    rep.add(f"## GOCBF s0 = 0.05, W = 1e4, {args.n_agents} agents, seeds 0-{args.seeds - 1}")
    rep.table(HEADER, table)
    d = s["default"]
    rep.target("crowd: default backend per episode in total, IPOPT / default", d["ratio"], 3)
    rep.target("crowd: episodes with IPOPT's outcome", 100 * d["same"], 95, unit="%")
    rep.target("crowd: per-solve p95 wall time", d["p95"], 3, unit=" ms", lower=True)
    rep.target("crowd: per-solve p95 CPU time", d["cpu_p95"], 3, unit=" ms", lower=True)
    if args.methods_seeds:
        rep.add(
            f"## The other Table 1 methods, {args.n_agents} agents, seeds 0-"
            f"{args.methods_seeds - 1}"
        )
        all_rows = []
        for label, m in multi_agent.METHODS.items():
            if label == "MPC-GOCBF s0=0.05":
                continue
            dd = compare(
                {"n_agents": args.n_agents},
                forms.make(m.form, **dict(m.form_kwargs)),
                m.horizon,
                {"default": "auto", "ipopt": "ipopt"},
                range(args.methods_seeds),
            )
            t, _ = rows(dd, "ipopt")
            all_rows += [[label, *r] for r in t]
        rep.table(["Table 1 method", *HEADER], all_rows)
    rep.add("## The rule's other class: the double integrator (linear dynamics), DCBF N = 8")
    di = compare_di()
    rep.table(["backend", "median [ms]", "p95 [ms]", "rejected"], di)
    rep.write()


def compare_di(repeats: int = 5) -> list[list]:
    """The DI closed loop of Sec. 5.1 (100 steps) with both of auto's NLP choices."""
    out = {}
    envs = {b: gym.make("ocbf_gym/DoubleIntegrator-v0", terminate_on_goal=False)
            for b in ("sqp-qrqp-c", "fatrop-c")}  # fmt: skip
    ctrls = {b: MPCController.from_env(e, horizon=8, form=forms.DCBF(0.1), backend=b)
             for b, e in envs.items()}  # fmt: skip
    for _ in range(repeats):
        for b, ctrl in ctrls.items():
            obs, _ = envs[b].reset(seed=0)
            ctrl.reset()
            for _ in range(100):
                t0 = time.perf_counter()
                a, _ = ctrl.predict(obs)
                out.setdefault(b, []).append(time.perf_counter() - t0)
                obs, *_ = envs[b].step(a)
    return [
        [b, f"{1e3 * np.median(t):.3f}", f"{1e3 * percentile(t, 95):.3f}",
         ctrls[b].mpc.n_backend_fallbacks]
        for b, t in out.items()
    ]  # fmt: skip


if __name__ == "__main__":
    main()
