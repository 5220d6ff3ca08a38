"""Time the full Fig. 7 feasibility maps (Sec. 5.2 (1)): every method, every gamma, 1,331 states.

    python benchmarks/feasibility_map.py                 # process pool, 2 workers, then 1 process
    python benchmarks/feasibility_map.py --jobs 2 --no-serial
    python benchmarks/feasibility_map.py --n 5           # the quick grid
    python benchmarks/feasibility_map.py --out -         # print only
    python benchmarks/feasibility_map.py --also-backend ipopt   # + IPOPT, single process

Reports, per run: the wall time, the number of MPC solves, the mean solver time per solve (the
solver's own wall time, summed over the solves and divided by their number) and the wall time
per solve, and the CPU time of this process and its workers (less sensitive to other users'
load than the wall time).  On a shared machine compare runs made side by side in one
invocation, not with numbers from another time.
"""

from __future__ import annotations

import argparse
import resource

import numpy as np
from _report import Report, add_out_argument

from ocbf_gym.experiments import feasibility as fig7
from ocbf_gym.mpc import DEFAULT_BACKEND


def _cpu() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # pool workers, once reaped
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run(n: int, jobs: int, backend: str | None = None) -> dict:
    cpu0 = _cpu()
    maps, wall = fig7.compute(n, jobs=jobs, backend=backend, progress=False)
    cpu = _cpu() - cpu0
    n_solves = sum(int(m.counted.sum()) for m in maps.values())
    solver = sum(float(np.nansum(m.solve_time)) for m in maps.values())
    n_phase1 = sum(int(np.isfinite(m.phase1).sum()) for m in maps.values())
    return {
        "backend": backend or DEFAULT_BACKEND,
        "jobs": jobs,
        "maps": len(maps),
        "solves": n_solves,
        "phase1": n_phase1,
        "wall": wall,
        "cpu": cpu,
        "solver_ms": 1e3 * solver / n_solves,
        "wall_ms_per_solve": 1e3 * wall / n_solves,
        "feasible": {k: int(m.feasible.sum()) for k, m in maps.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=11, help="grid points per axis (default 11)")
    ap.add_argument("--jobs", type=int, default=2, help="pool workers (default 2)")
    ap.add_argument("--no-serial", action="store_true", help="skip the single-process run")
    ap.add_argument(
        "--also-backend",
        default=None,
        help="also time this MPC backend in a single process (e.g. ipopt), side by side",
    )
    add_out_argument(ap, "feasibility_map")
    args = ap.parse_args()
    rep = Report("Fig. 7 feasibility maps: wall and CPU time", args.out)
    runs = [_run(args.n, args.jobs)]
    if not args.no_serial and args.jobs != 1:
        runs.append(_run(args.n, 1))
    if args.also_backend:
        runs.append(_run(args.n, 1, args.also_backend))
    rows = [
        [r["backend"], r["jobs"], r["maps"], r["solves"], r["phase1"], f"{r['wall']:.1f}",
         f"{r['solver_ms']:.2f}", f"{r['wall_ms_per_solve']:.2f}", f"{r['cpu']:.1f}"]
        for r in runs
    ]  # fmt: skip
    rep.table(["backend", "workers", "maps", "MPC solves", "phase-1 solves", "wall [s]",
               "solver ms/solve", "wall ms/solve", "CPU [s]"], rows)  # fmt: skip
    if len(runs) >= 2 and runs[1]["jobs"] == 1 and runs[1]["backend"] == runs[0]["backend"]:
        same = runs[0]["feasible"] == runs[1]["feasible"]
        rep.add(f"pool speed-up {runs[1]['wall'] / runs[0]['wall']:.2f}x; identical maps: {same}")
    if args.also_backend:
        ref, own = runs[-1], runs[-2]
        diff = {
            k: (v, ref["feasible"][k])
            for k, v in own["feasible"].items()
            if v != ref["feasible"][k]
        }
        rep.add(
            f"{ref['backend']} / default CPU ratio {ref['cpu'] / own['cpu']:.2f}x; feasible "
            f"counts that differ (default, {ref['backend']}): {diff or 'none'}"
        )
    rep.write()


if __name__ == "__main__":
    main()
