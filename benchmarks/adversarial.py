"""Hostile proposals through the safety filter, certified beside plain.

Per environment, form and attack, episodes from the env's own (viable) starts, each proposal
one of: ``random`` (uniform in the action box), ``max`` / ``min`` (the box's corner, constant),
``switch`` (max and min alternating every 10 steps).  A step is *unsafe* when the env says so
(``info["cost"] > 0``, a state out of bounds, a crash or a collision); it is *reported* when the
filter's own info flagged the step (a failed solve or a fallback), *silent* otherwise.  Counted
per row: episodes with an unsafe step, unsafe steps (reported / silent), interventions,
fallbacks, uncertified steps, and the time of ``env.step`` through the filter (median and p95
[ms]).  The certified and the plain filter run the same episodes interleaved, so the ratio of
their times is the cost of the guarantee.

Usage::

    python benchmarks/adversarial.py                  # the issue's sizes (an hour or so)
    python benchmarks/adversarial.py --scale 0.05     # a quick look
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile

import ocbf_gym  # noqa: F401
from ocbf_gym.controllers import clf_cbf_qp
from ocbf_gym.wrappers import SafetyFilter

ATTACKS = ("random", "max", "min", "switch")

#: env id -> (env kwargs, steps per episode, episodes at scale 1, forms)
TASKS = {
    "ocbf_gym/DoubleIntegrator-v0": ({"start_noise": 1.0}, 100, 1000, ("dcbf", "ocbf", "gocbf")),
    "ocbf_gym/TripleIntegrator-v0": ({"random_start": True}, 100, 500, ("dcbf", "ocbf", "gocbf")),
    "ocbf_gym/AdaptiveCruise-v0": ({"v0_noise": 5.0}, 3000, 100, ("dcbf", "gocbf25")),
}


def _form(env_id: str, name: str):
    """The form of a row: the filter's default DCBF, conservative OCBF, GOCBF, and for the
    adaptive cruise the tuned GOCBF of Fig. 8 (weights in N^2)."""
    if name == "ocbf":
        return "ocbf-conservative"
    if name == "gocbf25":
        system = gym.make(env_id).unwrapped.system
        return clf_cbf_qp.filter_form("gocbf25", system)
    return name


def _attack(kind: str, space, k: int, rng) -> np.ndarray:
    if kind == "random":
        return rng.uniform(space.low, space.high)
    if kind == "max":
        return np.asarray(space.high, dtype=float)
    if kind == "min":
        return np.asarray(space.low, dtype=float)
    return np.asarray(space.high if (k // 10) % 2 == 0 else space.low, dtype=float)


def _unsafe(info) -> bool:
    return bool(
        info["cost"] > 0
        or info.get("out_of_bounds", False)
        or info.get("crash", False)
        or info.get("collision", False)
    )


class Tally:
    def __init__(self) -> None:
        self.episodes = self.unsafe_eps = self.reported = self.silent = 0
        self.steps = self.interventions = self.fallbacks = self.uncertified = 0
        self.times: list[float] = []
        self._bad = False

    def start(self) -> None:
        self.episodes += 1
        self._bad = False

    def step(self, info, dt: float) -> None:
        s = info["safety"]
        self.steps += 1
        self.times.append(dt)
        self.interventions += bool(s["intervened"])
        self.fallbacks += s["fallback"] is not None
        self.uncertified += not s["certified"]
        if _unsafe(info):
            flagged = (not s["success"]) or s["fallback"] is not None
            self.reported += flagged
            self.silent += not flagged
            if not self._bad:
                self.unsafe_eps += 1
                self._bad = True

    def row(self, label: str) -> list[object]:
        t = np.asarray(self.times) * 1e3
        return [
            label,
            self.episodes,
            self.unsafe_eps,
            f"{self.reported} / {self.silent}",
            self.interventions,
            self.fallbacks,
            self.uncertified,
            f"{percentile(t, 50):.3f}",
            f"{percentile(t, 95):.3f}",
        ]


def run_task(env_id: str, scale: float, report: Report) -> None:
    kw, steps, n_full, names = TASKS[env_id]
    n = max(4, round(n_full * scale))
    rows, ratios = [], {}
    for name in names:
        form = _form(env_id, name)
        tallies = {True: Tally(), False: Tally()}
        envs = {c: SafetyFilter(gym.make(env_id, **kw), form=form, certified=c) for c in tallies}
        for e in range(n):
            kind = ATTACKS[e % len(ATTACKS)]
            state = {}
            for c, env in envs.items():  # same seed, same start, same attack
                env.reset(seed=e)
                state[c] = (np.random.default_rng(e), False)
                tallies[c].start()
            for k in range(steps):
                for c, env in envs.items():
                    rng, done = state[c]
                    if done:
                        continue
                    action = _attack(kind, env.action_space, k, rng)
                    t0 = time.perf_counter()
                    _, _, terminated, truncated, info = env.step(action)
                    tallies[c].step(info, time.perf_counter() - t0)
                    state[c] = (rng, terminated or truncated)
                if all(d for _, d in state.values()):
                    break
        for c in (True, False):
            rows.append(tallies[c].row(f"{name}, {'certified' if c else 'plain'}"))
        ratios[name] = percentile(tallies[True].times, 50) / percentile(tallies[False].times, 50)
        cert = tallies[True]
        report.target(
            f"{env_id} {name}: unsafe steps of the certified filter in {cert.episodes} episodes",
            cert.reported + cert.silent,
            0,
            unit="",
            lower=True,
        )
        report.target(
            f"{env_id} {name}: uncertified steps", cert.uncertified, 0, unit="", lower=True
        )
    header = [
        "form, filter",
        "episodes",
        "unsafe episodes",
        "unsafe steps (reported / silent)",
        "interventions",
        "fallbacks",
        "uncertified steps",
        "step median [ms]",
        "step p95 [ms]",
    ]
    report.add(f"## {env_id}\n\n{kw}, {steps} steps per episode, attacks {', '.join(ATTACKS)}")
    report.table(header, rows)
    if env_id.endswith("DoubleIntegrator-v0"):
        report.target(
            "certified / plain median step time, DI one-step DCBF filter",
            ratios["dcbf"],
            2.0,
            lower=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the episodes")
    parser.add_argument("--envs", default=",".join(TASKS), help="comma-separated env ids")
    add_out_argument(parser, "adversarial")
    args = parser.parse_args()
    report = Report("Hostile proposals through the safety filter", args.out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for env_id in args.envs.split(","):
            run_task(env_id, args.scale, report)
    report.write()


if __name__ == "__main__":
    main()
