"""Per-step overhead of the safety filter on DoubleIntegrator-v0 (median and p95).

Times ``env.step`` with and without ``SafetyFilter`` in one process, interleaving the set-ups
episode by episode so that machine load affects them alike.  It records the wall time and the
thread's CPU time of every step: on a loaded machine the wall-time tail (p95) is mostly the
process being descheduled, which the CPU time leaves out.  The proposed actions come from
one of two seeded policies: ``random`` (uniform in the action box) and ``adversarial`` (full
acceleration at the obstacle, so the filter is active most of the time).

Run:  python benchmarks/filter_overhead.py [--episodes 10] [--out -]
      python benchmarks/filter_overhead.py --classify-failures --episodes 20
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument

import ocbf_gym  # noqa: F401
from ocbf_gym import forms
from ocbf_gym.mpc import DEFAULT_BACKEND, MPCSettings
from ocbf_gym.wrappers import SafetyFilter

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
ENV_KW = {"start_noise": 1.0, "max_episode_steps": 50}
#: (form, horizon, certified[, backend[, free optimum]]): the default filter is certified on
#: this task (it also keeps a braking path inside the box: an NLP with a separating line's cos
#: and sin, on
#: which the default backend's rule picks FATROP); the ``sqp-convex-fatrop-c`` rows are the
#: convexified SQP first and FATROP where it is rejected, the ``sqp-qrqp-convex-c`` rows the
#: convexified SQP alone, on the same problems; "every step solved" runs the solver where the
#: proposal is the free optimum too (``MPCSettings(free_optimum=False)``).  The target is on
#: the paper's CBF-QP, the plain filter at N = 1, as in ``peers.py``.
GOCBF = forms.GOCBF(s0=1.0, weight=1e2)
OCBF = forms.OCBF("conservative", weight=1e3)
CONVEX, BOTH = "sqp-qrqp-convex-c", "sqp-convex-fatrop-c"
SETUPS = {
    "none": None,
    "dcbf N=1 (CBF-QP), plain": ("dcbf", 1, False),
    "dcbf N=1 (CBF-QP), plain, every step solved": ("dcbf", 1, False, None, False),
    "dcbf N=1, certified": ("dcbf", 1, True),
    "dcbf N=1, certified, sqp-convex-fatrop-c": ("dcbf", 1, True, BOTH),
    "dcbf N=1, certified, sqp-qrqp-convex-c": ("dcbf", 1, True, CONVEX),
    "dcbf N=8, certified": ("dcbf", 8, True),
    "dcbf N=8, certified, sqp-convex-fatrop-c": ("dcbf", 8, True, BOTH),
    "dcbf N=8, certified, sqp-qrqp-convex-c": ("dcbf", 8, True, CONVEX),
    "ocbf-conservative N=8, certified": (OCBF, 8, True),
    "ocbf-conservative N=8, certified, sqp-convex-fatrop-c": (OCBF, 8, True, BOTH),
    "gocbf N=8, certified": (GOCBF, 8, True),
    "gocbf N=8, certified, sqp-convex-fatrop-c": (GOCBF, 8, True, BOTH),
    "gocbf N=8, certified, sqp-qrqp-convex-c": (GOCBF, 8, True, CONVEX),
    "gocbf N=8, plain": (GOCBF, 8, False),
}
OBSTACLE = np.array([-2.0, -2.25])


def _policy(name: str, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
    if name == "adversarial":
        d = OBSTACLE - obs[:2]
        return (d / np.linalg.norm(d)).astype(np.float32)
    return rng.uniform(-1.0, 1.0, 2).astype(np.float32)


def measure(episodes: int, backend: str | None = None) -> dict[str, dict[str, dict[str, float]]]:
    envs = {}
    for name, setup in SETUPS.items():
        env = gym.make(ENV_ID, **ENV_KW)
        envs[name] = (
            env
            if setup is None
            else SafetyFilter(
                env,
                form=setup[0],
                horizon=setup[1],
                backend=(setup[3] if len(setup) > 3 else None) or backend,
                certified=setup[2],
                settings=MPCSettings(free_optimum=setup[4] if len(setup) > 4 else True),
            )
        )
    out: dict[str, dict[str, dict[str, float]]] = {}
    for policy in ("random", "adversarial"):
        times: dict[str, list[float]] = {name: [] for name in envs}
        cpu: dict[str, list[float]] = {name: [] for name in envs}
        interventions = {name: 0 for name in envs}
        for ep in range(episodes):
            for name, env in envs.items():  # interleaved
                rng = np.random.default_rng(ep)
                obs, _ = env.reset(seed=ep)
                while True:
                    a = _policy(policy, rng, obs)
                    t0, c0 = time.perf_counter(), time.thread_time()
                    obs, _, terminated, truncated, info = env.step(a)
                    cpu[name].append(time.thread_time() - c0)
                    times[name].append(time.perf_counter() - t0)
                    interventions[name] += int(info.get("safety", {}).get("intervened", False))
                    if terminated or truncated:
                        break
        base = float(np.median(times["none"]))
        out[policy] = {
            name: {
                "steps": len(t),
                "median_ms": 1e3 * float(np.median(t)),
                "p95_ms": 1e3 * float(np.percentile(t, 95)),
                "mean_ms": 1e3 * float(np.mean(t)),
                "overhead_median_ms": 1e3 * (float(np.median(t)) - base),
                "cpu_median_ms": 1e3 * float(np.median(cpu[name])),
                "cpu_p95_ms": 1e3 * float(np.percentile(cpu[name], 95)),
                "intervention_rate": interventions[name] / max(len(t), 1),
            }
            for name, t in times.items()
        }
    return out


def classify_failures(episodes: int, backend: str | None) -> dict[str, dict[str, int]]:
    """Why do filter solves fail?  Re-solve each failed step with the obstacle moved far away.

    A step that is still infeasible without the obstacle failed because of the state box
    |x_i| <= 5 (Eq. 7c), not because of the CBF constraint.  Proposed actions: Gaussian with
    mean 0.3 and std 1 per input (a drifting random policy that reaches the walls).
    """
    from ocbf_gym.controllers.safety_filter import SafetyFilterController
    from ocbf_gym.spec import spec_of

    env = gym.make(ENV_ID, start_noise=0.5)
    spec = spec_of(env)
    out = {}
    for name, (form, horizon) in {"dcbf N=1": ("dcbf", 1), "gocbf N=8": ("gocbf", 8)}.items():
        ctrl = SafetyFilterController(spec, form, horizon, backend=backend)
        probe = SafetyFilterController(spec, form, horizon, backend=backend)
        rng = np.random.default_rng(0)
        counts = {"steps": 0, "failed": 0, "failed_without_obstacle_too": 0}
        for ep in range(episodes):
            obs, _ = env.reset(seed=ep)
            ctrl.reset()
            while True:
                u = np.clip(rng.normal(0.3, 1.0, 2), -1.5, 1.5)
                res = ctrl.filter(obs, u)
                counts["steps"] += 1
                if not res.solution.success:
                    counts["failed"] += 1
                    far = obs.copy()
                    far[6:8] = 100.0  # the obstacle's centre, far away
                    probe.reset()
                    counts["failed_without_obstacle_too"] += int(
                        not probe.filter(far, u).solution.success
                    )
                obs, _, terminated, truncated, _ = env.step(res.applied)
                if terminated or truncated:
                    break
        out[name] = counts
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    add_out_argument(parser, "filter_overhead")
    parser.add_argument("--backend", default=None, help="MPC backend (default: the MPC's)")
    parser.add_argument(
        "--classify-failures", action="store_true", help="only classify failed solves (box/CBF)"
    )
    args = parser.parse_args(argv)
    backend = args.backend or DEFAULT_BACKEND
    if args.classify_failures:
        for name, counts in classify_failures(args.episodes, backend).items():
            print(f"{name}: {counts}")
        return 0
    rep = Report("Safety-filter overhead per env step", args.out)
    rep.add(
        f"{ENV_ID} {ENV_KW}, backend `{backend}`, {args.episodes} episodes per policy, the "
        "set-ups interleaved episode by episode.  Overhead: the median step time minus the "
        "unfiltered env's.  *certified* is the default filter on this task (it also keeps a "
        "braking path inside the box, an NLP, which the default backend solves with FATROP); "
        "*sqp-convex-fatrop-c*: the convexified SQP first, FATROP where it is rejected; "
        "*sqp-qrqp-convex-c*: the convexified SQP alone; *plain* is the paper's "
        "filter (`certified=False`), on which the target is (as in peers.md).  The mean "
        "includes the tail (the rescues and IPOPT)."
    )
    res = measure(args.episodes, backend)
    rows = [
        [policy, name, r["steps"], f"{r['median_ms']:.3f}", f"{r['p95_ms']:.3f}",
         f"{r['mean_ms']:.3f}", f"{r['overhead_median_ms']:.3f}", f"{r['cpu_median_ms']:.3f}",
         f"{r['cpu_p95_ms']:.3f}", f"{r['intervention_rate']:.2f}"]
        for policy, table in res.items()
        for name, r in table.items()
    ]  # fmt: skip
    rep.table(
        ["policy", "filter", "steps", "step median [ms]", "step p95 [ms]", "step mean [ms]",
         "overhead (median) [ms]", "CPU median [ms]", "CPU p95 [ms]", "intervention rate"],
        rows,
    )  # fmt: skip
    over = res["random"]["dcbf N=1 (CBF-QP), plain"]["overhead_median_ms"]
    what = "one-step CBF-QP filter overhead per env.step (median, random proposals)"
    rep.target(what, over, 0.05, unit=" ms", lower=True)
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
