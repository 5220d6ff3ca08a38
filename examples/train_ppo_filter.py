"""Train PPO (and optionally SAC) on DoubleIntegrator-v0 with and without the safety filter.

For each (algorithm, filter) it trains one agent with the same seed and budget, counting
constraint violations (steps with ``info["cost"] > 0``) *during training*, then evaluates the
final policy on 20 seeded episodes (deployed as trained: with the filter if it was trained with
one; the filtered agents are also evaluated without it).  It prints and saves a comparison
table and a plot of the learning curves and cumulative violations.

The training env is ``DoubleIntegrator-v0`` with ``start_noise=0.5`` (start position perturbed
by up to 0.5 m, so that episodes differ); the agent acts in [-1, 1] through ``RescaleAction``
outside the filter (a no-op here: the bound is 1 m/s^2).

Run (about 10 minutes on one loaded core with the defaults):

    python examples/train_ppo_filter.py --steps 20000 --out results/safe_rl
    python examples/train_ppo_filter.py --algos ppo sac --steps 10000   # SAC too
    python examples/train_ppo_filter.py --env ocbf_gym/UnicycleCrowd-v0 \
        --env-kwargs '{"n_agents": 20}' --filters none gocbf:8 gocbf:8:s0=0.05,weight=1e4 \
        --backend ipopt --steps 8192 --eval-episodes 10 --out results/safe_rl_crowd   # crowd
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ocbf_gym.training import TrainResult, train

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
ENV_KW = {"start_noise": 0.5}


def parse_filter(text: str) -> tuple[str | None, int, dict[str, float]]:
    """``"none"`` -> (None, 1, {}); ``"gocbf:8"`` -> ("gocbf", 8, {});
    ``"gocbf:8:s0=0.05,weight=1e4"`` -> ("gocbf", 8, {"s0": 0.05, "weight": 1e4})."""
    if text.lower() == "none":
        return None, 1, {}
    name, _, rest = text.partition(":")
    n, _, params = rest.partition(":")
    kwargs = {}
    for item in filter(None, params.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"filter parameter {item!r} in {text!r} is not key=value")
        kwargs[key.strip()] = float(value)
    return name, int(n or 1), kwargs


def label(res: TrainResult) -> str:
    if not res.form:
        return f"{res.algo.upper()} + no filter"
    params = ", ".join(f"{k}={v:g}" for k, v in res.form_kwargs.items())
    return (
        f"{res.algo.upper()} + {res.form}"
        + (f"({params})" if params else "")
        + (f" N={res.horizon}")
    )


def table(results: list[TrainResult]) -> str:
    head = (
        "| agent | steps | violations during training | training episodes | "
        "interventions during training | fallbacks | wall / CPU time [s] | eval success | "
        "eval return | eval final distance [m] | eval collision rate | eval interventions / ep "
        "| eval without filter: success / return / collision rate |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in results:
        raw = r.eval_unfiltered
        raw_txt = (
            f"{raw['success_rate']:.2f} / {raw['return']:.1f} / {raw['collision_rate']:.2f}"
            if raw
            else "(same)"
        )
        ev = r.eval
        eval_txt = (
            f"{ev['success_rate']:.2f} | {ev['return']:.1f} | {ev['final_distance']:.2f} | "
            f"{ev['collision_rate']:.2f} | {ev['interventions']:.1f}"
            if ev
            else "- | - | - | - | -"  # --eval-episodes 0: no evaluation
        )
        lines.append(
            f"| {label(r)} | {r.steps} | {r.train_violations} | {r.train_episodes} | "
            f"{r.train_interventions} ({100 * r.intervention_rate:.0f}% of steps) | "
            f"{r.train_fallbacks} | {r.wall_time:.0f} / {r.cpu_time:.0f} | "
            f"{eval_txt} | {raw_txt if ev else '-'} |"
        )
    return "\n".join(lines)


def plot(results: list[TrainResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_v) = plt.subplots(1, 2, figsize=(11, 4))
    for r in results:
        if not r.curve:
            continue
        t = np.array([e["timestep"] for e in r.curve])
        ret = np.array([e["r"] for e in r.curve])
        k = max(1, min(20, len(ret) // 5))
        smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
        ax_r.plot(t[k - 1 :], smooth, label=label(r))
        viol = np.cumsum([e["violations"] for e in r.curve])
        ax_v.plot(t, viol, label=label(r))
    ax_r.set(xlabel="training steps", ylabel="episode return (moving mean)", title="Learning curve")
    ax_v.set(xlabel="training steps", ylabel="cumulative violating steps", title="Violations")
    ax_r.legend(fontsize=8)
    ax_v.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--algos", nargs="+", default=["ppo"])
    parser.add_argument(
        "--filters",
        nargs="+",
        default=["none", "dcbf:1", "gocbf:8"],
        help="form:horizon[:key=value,...], e.g. gocbf:8:s0=0.05,weight=1e4",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", default="results/safe_rl")
    parser.add_argument("--backend", default=None, help="filter MPC backend (default: MPC's)")
    parser.add_argument("--env", default=ENV_ID, help=f"Gymnasium id (default {ENV_ID})")
    parser.add_argument(
        "--env-kwargs",
        default=None,
        help="gym.make keyword arguments as JSON (default for the double integrator: "
        '{"start_noise": 0.5}), e.g. \'{"n_agents": 20}\' for UnicycleCrowd-v0',
    )
    args = parser.parse_args(argv)
    env_kwargs = (
        json.loads(args.env_kwargs) if args.env_kwargs else (ENV_KW if args.env == ENV_ID else {})
    )
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for algo in args.algos:
        for spec in args.filters:
            form, horizon, form_kwargs = parse_filter(spec)
            print(f"== {algo} with filter {spec}, {args.steps} steps", flush=True)
            res = train(
                args.env,
                algo=algo,
                form=form,
                form_kwargs=form_kwargs,
                horizon=horizon,
                backend=args.backend if form is not None else None,  # no filter: no MPC
                steps=args.steps,
                seed=args.seed,
                env_kwargs=env_kwargs,
                eval_episodes=args.eval_episodes,
            )
            print(f"   {res.summary()}", flush=True)
            results.append(res)
            params = "".join(f"_{k}{v:g}" for k, v in form_kwargs.items())
            name = f"{algo}_{(form or 'none')}{params}_N{horizon}"
            (out / f"{name}.json").write_text(res.to_json())
    text = table(results)
    print(text)
    (out / "comparison.md").write_text(text + "\n")
    plot(results, out / "learning_curves.png")
    print(f"wrote {out / 'comparison.md'} and {out / 'learning_curves.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
