"""Per-step solve time of the MPC backends against the naive Opti + IPOPT baseline.

Every method drives its own copy of the same closed loop (``DoubleIntegrator-v0`` of Sec. 5.1,
no goal termination, the paper's start, 100 steps, warm-started); the methods are
**interleaved step by step in one process**, so a load change on the (shared) machine hits all
of them alike.  The time is that of ``predict(obs)`` as a user calls it (Python overhead
included).  The baseline is :class:`baseline.OptiBaseline` (``casadi.Opti`` + IPOPT at default
options, primal warm start); do-mpc's MPC of the same problem (:class:`peers.DoMPC`) runs beside
it when do-mpc is installed.

Written to ``docs/benchmarks/solve_time.md`` (``--out``): per form and method the median / p95 /
max time [ms], the ratio of the baseline's median to the method's, mean / max solver
iterations, failed solves, fallbacks to IPOPT (rejected fast answers; "+k skipped": solves the
MPC's backoff sent straight to IPOPT after them), and the largest deviation of the closed-loop
states from the baseline's; then a horizon sweep N in {2, 4, 8, 16, 32}.  The crowd MPC is
``benchmarks/crowd.py``'s.

Usage::

    python benchmarks/solve_time.py                 # everything (a few minutes)
    python benchmarks/solve_time.py --quick         # 1 repeat, short sweeps
    python benchmarks/solve_time.py --backends sqp-qrqp-c,ipopt --repeats 5 --out -
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument
from _timing import warm_up
from baseline import OptiBaseline
from peers import DoMPC, available

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.mpc import BACKENDS, DEFAULT_BACKEND, SKIPPED

FORMS = {
    "DCBF gamma=0.1": forms.DCBF(0.1),
    "OCBF conservative W=1e3": forms.OCBF("conservative", 1e3),
    "GOCBF s0=1 W=1e2": forms.GOCBF(1.0, 1e2),
}
ENV_ID = "ocbf_gym/DoubleIntegrator-v0"


class _Run:
    """One method's closed loop: its env, controller, and what it measured."""

    def __init__(self, name: str, make_ctrl, env_id: str, env_kwargs: dict, seed: int) -> None:
        self.name = name
        self.env = gym.make(env_id, **env_kwargs)
        self.ctrl = make_ctrl(self.env)
        mpc = getattr(self.ctrl, "mpc", None)
        if mpc is not None:
            warm_up(self.env, self.ctrl, seed)  # a few untimed first solves
            self.name = f"{name} ({mpc.backend}, {mpc.backend_impl})"
        self.seed = seed
        self.times: list[float] = []
        self.iters: list[int] = []
        self.failures = 0
        self.fallbacks = 0
        self.skips = 0  # solves sent straight to IPOPT by the MPC's backoff
        self.states: list[np.ndarray] = []
        self.done = False

    def reset(self) -> None:
        self.obs, _ = self.env.reset(seed=self.seed)
        self.ctrl.reset()
        self.done = False
        self.states = [_state_of(self.env, self.obs)]

    def step(self) -> None:
        if self.done:
            return
        t0 = time.perf_counter()
        action, _ = self.ctrl.predict(self.obs)
        self.times.append(time.perf_counter() - t0)
        if isinstance(self.ctrl, OptiBaseline):
            self.iters.append(self.ctrl.last_iterations)
            self.failures += not self.ctrl.last_success
        elif not hasattr(self.ctrl, "last_solution"):  # a peer (do-mpc)
            self.iters.append(-1)
        else:
            sol = self.ctrl.last_solution
            self.iters.append(sol.iterations)
            self.failures += not sol.success
            skipped = sol.primary_status == SKIPPED
            self.skips += skipped
            self.fallbacks += sol.fallback_backend is not None and not skipped
        self.obs, _, term, trunc, _ = self.env.step(action)
        self.states.append(_state_of(self.env, self.obs))
        self.done = bool(term or trunc)


class _Probe:
    """A fixed ~0.1 ms computation timed in the same interleaved loop: the machine's noise.

    Its p95 / median ratio shows how much of a method's tail comes from the (shared) machine
    rather than from the method.
    """

    name = "noise probe (fixed work)"

    def __init__(self) -> None:
        self.a = np.random.default_rng(0).random((60, 60))
        self.times: list[float] = []
        self.iters: list[int] = [0]
        self.failures = self.fallbacks = self.skips = 0
        self.states: list[np.ndarray] = []

    def reset(self) -> None:
        pass

    def step(self) -> None:
        t0 = time.perf_counter()
        for _ in range(10):
            self.a @ self.a
        self.times.append(time.perf_counter() - t0)


def _state_of(env, obs) -> np.ndarray:
    state = getattr(env.unwrapped, "state", None)
    return np.array(state if isinstance(state, np.ndarray) else obs, dtype=float)


def _controller(backend: str, horizon: int, form):
    if backend == "baseline":
        return lambda env: OptiBaseline.from_env(env, horizon=horizon, form=form)
    if backend == "do-mpc":
        return lambda env: DoMPC(env, horizon=horizon, gamma=form.gamma)
    return lambda env: MPCController.from_env(env, horizon=horizon, form=form, backend=backend)


def run_interleaved(
    methods: list[str],
    form,
    horizon: int,
    steps: int,
    repeats: int,
    env_id: str = ENV_ID,
    env_kwargs: dict | None = None,
    seed: int = 0,
    probe: bool = False,
    interleave: str = "loop",
) -> list[_Run]:
    """The closed loops of ``methods``, ``repeats`` times, interleaved.

    ``interleave="loop"`` (default) runs each method's whole closed loop in turn, method after
    method, every repeat: each ``predict`` call then follows the user's own env step, as in a
    real loop.  ``"step"`` alternates the methods step by step, which spreads a load change
    even more evenly but makes every fast solve follow another method's solve (an IPOPT call
    that evicts the CPU caches): measured on the quiet machine, it inflates the fast path's
    median from ~0.09 ms to ~0.2 ms.
    """
    if interleave not in ("loop", "step"):
        raise ValueError(f"interleave must be 'loop' or 'step', got {interleave!r}")
    env_kwargs = {"terminate_on_goal": False} if env_kwargs is None else env_kwargs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        runs = [_Run(m, _controller(m, horizon, form), env_id, env_kwargs, seed) for m in methods]
        if probe:
            runs.append(_Probe())
        for _ in range(repeats):
            for r in runs:
                r.reset()
            if interleave == "step":
                for _ in range(steps):
                    for r in runs:
                        r.step()
            else:
                for r in runs:
                    for _ in range(steps):
                        r.step()
    return runs


def _fallbacks(run) -> str:
    """Rejected fast answers, and the solves the backoff sent straight to IPOPT after them."""
    return f"{run.fallbacks}" + (f" (+{run.skips} skipped)" if run.skips else "")


def _table(runs: list[_Run]) -> tuple[list[list], dict]:
    base = next((r for r in runs if r.name == "baseline"), None)
    base_med = float(np.median(base.times)) if base else float("nan")
    rows, summary = [], {}
    for r in runs:
        t = np.asarray(r.times) * 1e3
        med = float(np.median(t))
        it = np.asarray(r.iters)
        it_txt = f"{it.mean():.2f} / {it.max()}" if (it >= 0).all() else "n/a"
        dev = float("nan")
        if base is not None and r.states:
            n = min(len(base.states), len(r.states))
            dev = float(np.max(np.abs(np.asarray(r.states[:n]) - np.asarray(base.states[:n]))))
        summary[r.name] = {"median": med, "p95": float(np.percentile(t, 95)), "dev": dev}
        rows.append([
            r.name, f"{med:.3f}", f"{np.percentile(t, 95):.3f}", f"{t.max():.2f}",
            f"{base_med * 1e3 / med:.1f}x", it_txt, r.failures, _fallbacks(r),
            "-" if np.isnan(dev) else f"{dev:.1e}",
        ])  # fmt: skip
    return rows, summary


HEADER = ["method", "median [ms]", "p95 [ms]", "max [ms]", "baseline / method",
          "iterations mean / max", "failed", "fallbacks", "max dev. from baseline"]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--backends",
        default="auto,ipopt,sqp-qrqp,fatrop-c",
        help=f"comma-separated MPC backends to time next to the baseline, of {BACKENDS}",
    )
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per method and form")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="1 repeat, short sweeps")
    ap.add_argument("--no-sweep", action="store_true", help="skip the horizon sweep")
    ap.add_argument(
        "--interleave",
        choices=("loop", "step"),
        default="loop",
        help="alternate the methods loop by loop (default) or step by step",
    )
    add_out_argument(ap, "solve_time")
    args = ap.parse_args(argv)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    for b in backends:
        if b not in BACKENDS:
            ap.error(f"unknown backend {b!r}; expected one of {BACKENDS}")
    repeats = 1 if args.quick else args.repeats
    peers = ["do-mpc"] if available("do_mpc") else []
    methods = ["baseline", *peers, *backends]
    rep = Report("Solve time per `predict` call (DI, Sec. 5.1)", args.out)
    rep.add(
        f"Closed loops: {ENV_ID}, N = 8, {args.steps} steps, {repeats} repeat(s), methods "
        f"interleaved {args.interleave} by {args.interleave}; default backend "
        f"`{DEFAULT_BACKEND}`." + ("" if peers else "  (do-mpc not installed: skipped.)")
    )
    for label, form in FORMS.items():
        # do-mpc is given the DCBF row (peers.DoMPC); the other forms run without it
        here = methods if isinstance(form, forms.DCBF) else [m for m in methods if m not in peers]
        runs = run_interleaved(
            here, form, 8, args.steps, repeats, probe=True, interleave=args.interleave
        )
        rows, summary = _table(runs)
        rep.add(f"## {label}")
        rep.table(HEADER, rows)
        if label == "DCBF gamma=0.1":
            default = next(v for k, v in summary.items() if k.startswith(f"{DEFAULT_BACKEND} "))
            base = summary["baseline"]
            rep.target("DI predict median", default["median"], 0.10, unit=" ms", lower=True)
            rep.target("DI predict p95", default["p95"], 0.35, unit=" ms", lower=True)
            rep.target("DI: Opti + IPOPT / default (median)", base["median"] / default["median"],
                       40)  # fmt: skip
            if "do-mpc" in summary:
                rep.target("DI: do-mpc / default (median)",
                           summary["do-mpc"]["median"] / default["median"], 50)  # fmt: skip
            rep.target("DI: deviation from the baseline", default["dev"], 1e-4, unit="",
                       lower=True)  # fmt: skip

    if not args.no_sweep:
        keep = ("ipopt", DEFAULT_BACKEND, "sqp-qrqp")
        sweep = list(dict.fromkeys(["baseline", *[b for b in keep if b in backends]]))
        rep.add("## Horizon sweep (DCBF gamma = 0.1, OCBF conservative W = 1e3)")
        for label in ("DCBF gamma=0.1", "OCBF conservative W=1e3"):
            rows = []
            for N in (2, 4, 8, 16, 32):
                steps = 40 if args.quick else 100
                runs = run_interleaved(sweep, FORMS[label], N, steps, 1, interleave=args.interleave)
                base_med = float(np.median(runs[0].times))
                for r in runs:
                    t = np.asarray(r.times) * 1e3
                    rows.append([N, r.name, f"{np.median(t):.3f}", f"{np.percentile(t, 95):.3f}",
                                 f"{base_med * 1e3 / np.median(t):.1f}x", r.failures,
                                 _fallbacks(r)])  # fmt: skip
            rep.table([f"{label}: N", "method", "median [ms]", "p95 [ms]", "baseline / method",
                       "failed", "fallbacks"], rows)  # fmt: skip
    rep.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
