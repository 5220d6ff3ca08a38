"""The generated SQP's ``"qp_failure_stop"``: the answers a run of failed QPs costs, the time saved.

``ocbf_gym.backends.sqp_source``'s ``"qp_failure_stop"`` ends a generated SQP once its QP
has failed in ``QP_FAILURES_TO_STOP`` SQP iterations in a row (CasADi's SQP takes a failed
QP's step and goes on to its iteration cap).  Two measurements on safety filters of the double
integrator (``start_noise = 1``, uniform random proposals, seeds as episodes), each with the
generated SQP backend its problem gets (plain filters: ``"sqp-qrqp-c"``, chosen by
``"auto"``; the certified GOCBF filter: ``"sqp-qrqp-convex-c"``, named, since ``"auto"`` gives
it FATROP):

1. **Replay.**  Every fast solve of the closed loop without the change (its parameters,
   guess and multipliers) is solved again by the same compiled SQP without the change and
   with runs of 2, 3 and 4: how many answers the MPC's check accepts, and the time of the
   accepted and of the rejected solves.  The same inputs for every solver, so a difference
   in verdicts is the stop's (an answer accepted without it and rejected with it is an
   answer the stop lost: that step then goes to the retry and the rescues).
2. **Closed loop.**  The filter with the default changes against the same without
   ``"qp_failure_stop"``, episode by episode in turn: the mean step time (env included) and
   the steps that took the rescues or IPOPT.

Usage::

    python benchmarks/qp_failure_stop.py                  # 25 replay, 10 closed-loop episodes
    python benchmarks/qp_failure_stop.py --episodes 5 --loops 3 --out -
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
from ocbf_gym import forms
from ocbf_gym.backends import sqp_source
from ocbf_gym.mpc import CERTIFICATE, VERTEX_CERTIFICATE, MPCSettings
from ocbf_gym.mpc.check import accepts
from ocbf_gym.wrappers import SafetyFilter

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
SETUPS = {
    "GOCBF s0=1 W=1e2 N=8, plain": dict(form=forms.GOCBF(1.0, 1e2), certified=False),
    "DCBF gamma=0.1 N=8, plain": dict(form=forms.DCBF(0.1), certified=False),
    "OCBF conservative W=1e3 N=8, plain": dict(
        form=forms.OCBF("conservative", 1e3), certified=False
    ),
    "GOCBF s0=1 W=1e2 N=8, certified, sqp-qrqp-convex-c": dict(
        form=forms.GOCBF(1.0, 1e2), backend="sqp-qrqp-convex-c"
    ),
}
WITHOUT = tuple(c for c in sqp_source.DEFAULT_CHANGES if c != "qp_failure_stop")
RUNS = (2, 3, 4)


def make(setup: dict, changes: tuple[str, ...], run: int | None = None) -> SafetyFilter:
    """The filter of ``setup`` whose generated SQP carries ``changes`` (``run``: the
    failures in a row the stop waits for, compiled into its code)."""
    default = sqp_source.QP_FAILURES_TO_STOP
    if run is not None:
        sqp_source.QP_FAILURES_TO_STOP = run  # read when the source is patched (built here)
    try:
        kw = dict(setup)
        return SafetyFilter(
            gym.make(ENV_ID, start_noise=1.0),
            kw.pop("form"),
            8,
            settings=MPCSettings(codegen_changes=changes),
            **kw,
        )
    finally:
        sqp_source.QP_FAILURES_TO_STOP = default


def record(setup: dict, seeds) -> tuple[list, object]:
    """The inputs of every fast solve of the closed loops without the change."""
    f = make(setup, WITHOUT)
    inputs = record_fast_solves(f.controller.mpc)
    for seed in seeds:
        random_episode(f, seed)
    stop_recording(f.controller.mpc)
    return inputs, f.controller.mpc


def replay(setup: dict, seeds) -> list[list[object]]:
    inputs, mpc = record(setup, seeds)
    settings = mpc.settings
    solvers = {"without": mpc._fast}
    for run in RUNS:
        stopping = make(setup, sqp_source.DEFAULT_CHANGES, run)
        solvers[f"stop after {run}"] = stopping.controller.mpc._fast
    base, rows = None, []
    for name, fast in solvers.items():
        verdicts, t_ok, t_bad = [], 0.0, 0.0
        for w0, p, lam in inputs:
            t0 = time.perf_counter()
            solver_ok, _, _ = fast.solve(w0, p, lam)
            dt = time.perf_counter() - t0
            ok = accepts(solver_ok, fast.check, settings.check_tol, settings.kkt_tol)
            verdicts.append(ok)
            t_ok, t_bad = (t_ok + dt, t_bad) if ok else (t_ok, t_bad + dt)
        base = verdicts if base is None else base
        lost = sum(a and not b for a, b in zip(base, verdicts, strict=True))
        won = sum(b and not a for a, b in zip(base, verdicts, strict=True))
        rows.append(
            [name, len(inputs), sum(verdicts), lost, won, f"{t_ok:.3f}", f"{t_bad:.3f}",
             f"{t_ok + t_bad:.3f}"]
        )  # fmt: skip
    return rows


def closed_loop(setup: dict, seeds) -> list[list[object]]:
    filters = {"without": make(setup, WITHOUT), "default": make(setup, sqp_source.DEFAULT_CHANGES)}
    walls = dict.fromkeys(filters, 0.0)
    counts = {name: collections.Counter() for name in filters}
    for seed in seeds:
        for name, f in filters.items():
            walls[name] += random_episode(f, seed, counts[name])
    rows = []
    for name, c in counts.items():
        proofs = (CERTIFICATE, VERTEX_CERTIFICATE)
        rescued = sum(v for k, v in c.items() if k not in ("steps", "fast", "ipopt", *proofs))
        rows.append(
            [name, c["steps"], f"{1e3 * walls[name] / c['steps']:.3f}", rescued, c["ipopt"]]
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=25, help="replayed episodes per filter")
    ap.add_argument("--loops", type=int, default=10, help="closed-loop episodes per filter")
    add_out_argument(ap, "qp_failure_stop")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    rep = Report("The generated SQP's stop after failed QPs (qp_failure_stop)", args.out)
    rep.add(__doc__.split("\n\n", 1)[1].split("Usage::")[0].strip())
    totals = collections.Counter()
    for label, setup in SETUPS.items():
        rows = replay(setup, range(10, 10 + args.episodes))
        rep.add(f"## {label}: replay of {args.episodes} episodes")
        rep.add(
            md_table(
                ["SQP", "solves", "accepted", "lost", "won", "accepted [s]", "rejected [s]",
                 "all [s]"],
                rows,
            )
        )  # fmt: skip
        for row in rows:
            totals[(row[0], "solves")] += row[1]
            totals[(row[0], "lost")] += row[3]
        loop = closed_loop(setup, range(args.loops))
        rep.add(f"Closed loop, {args.loops} episodes:")
        rep.add(md_table(["generated SQP", "steps", "step mean [ms]", "rescued", "IPOPT"], loop))
    lines = [
        f"- stop after {run}: {totals[(f'stop after {run}', 'lost')]} of "
        f"{totals[(f'stop after {run}', 'solves')]} accepted answers lost"
        for run in RUNS
    ]
    rep.add(
        "## Answers lost over all replays\n\n"
        + "\n".join(lines)
        + f"\n\nThe default waits for {sqp_source.QP_FAILURES_TO_STOP} failures in a row."
    )
    rep.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
