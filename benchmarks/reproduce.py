"""The whole ``ocbf-gym reproduce`` at its default size: wall time per section, cold and warm.

    python benchmarks/reproduce.py [--runs cold warm [warm ...]] [--jobs N] [--out -]

Each run is the README's main command, ``ocbf-gym reproduce`` (every section, default size,
one worker per core), in a subprocess, into a new empty output folder, so nothing is read back
from an earlier run's ``results.jsonl``.  The runs differ in the cache of compiled solvers
(``OCBF_GYM_CACHE``):

- ``cold``: a new empty cache, as on a fresh install: every generated solver is compiled in the
  run (``cc``, once per machine);
- ``warm``: the cache the cold run filled (without a cold run: the one this process is given),
  as on every later run.

The sections' wall times are the command's own (``index.json``); the CPU time is the
subprocess's and its workers' (user + system).  The targets (the whole command in at most
3 min, its multi-agent section in at most 2 min, on an idle 2-core machine) are on the warm
run (the median, with several): a fresh install compiles once, and the cold row says what
that first run costs.  They are absolute times, so the page also gives two probes of the
machine taken at its start, the time of a fixed bare-Python loop (``spin_time``) and the
cores a run gets (``parallel_capacity``): on a machine that is slower per core, or shared,
the same work takes longer.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _report import Report, add_out_argument, md_table, parallel_capacity, spin_time

from ocbf_gym.experiments import SECTIONS

#: The targets [s]: the whole command; its multi-agent section.
WHOLE_TARGET = 180.0
MULTI_AGENT_TARGET = 120.0


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_reproduce(cache: Path | None, out: Path, jobs: int | None) -> dict:
    """One ``ocbf-gym reproduce`` into ``out`` with the solver cache ``cache`` (None: this
    process's, ``OCBF_GYM_CACHE`` or the default).

    Returns:
        ``wall`` and ``cpu`` [s] of the whole command, ``sections`` (name -> wall [s], from
        its ``index.json``), ``compiles`` (generated solvers it compiled) and ``returncode``.
    """
    cmd = [sys.executable, "-m", "ocbf_gym", "reproduce", "--out", str(out)]
    if jobs is not None:
        cmd += ["--jobs", str(jobs)]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    if cache is not None:
        env["OCBF_GYM_CACHE"] = str(cache)
    cpu0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        print(log[-4000:], file=sys.stderr)
    index = out / "index.json"
    sections = json.loads(index.read_text()) if index.exists() else {}
    return {
        "wall": wall,
        "cpu": cpu,
        "sections": {name: e["wall"] for name, e in sections.items()},
        "errors": {name: e["error"] for name, e in sections.items() if e.get("error")},
        "compiles": log.count("compiling "),
        "returncode": proc.returncode,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs",
        nargs="+",
        choices=("cold", "warm"),
        default=["cold", "warm"],
        help="which runs, in order (default: cold then warm)",
    )
    parser.add_argument("--jobs", type=int, default=None, help="workers (default: cores)")
    add_out_argument(parser, "reproduce")
    args = parser.parse_args()

    rep = Report("ocbf-gym reproduce: the whole command, cold and warm cache", args.out)
    rep.add(__doc__.split("\n\n", 2)[2].strip())
    spin, cores = spin_time(), parallel_capacity()
    rep.add(
        f"Machine probes at the start: the bare loop took {spin:.3f} s; a run gets "
        f"{cores:.2f} of {os.cpu_count()} cores."
    )
    results = {}
    with tempfile.TemporaryDirectory(prefix="ocbf_reproduce_") as tmp:
        cache = None  # a warm run before any cold one: this process's cache
        for i, kind in enumerate(args.runs):
            if kind == "cold":
                cache = Path(tmp) / f"cache_{i}"
            print(f"== {kind} run (cache: {cache or 'inherited'})", flush=True)
            label = f"{kind} {i + 1}" if args.runs.count(kind) > 1 else kind
            results[label] = run_reproduce(cache, Path(tmp) / f"out_{i}", args.jobs)

    names = [n for n in SECTIONS if any(n in r["sections"] for r in results.values())]
    rows = []
    for kind, r in results.items():
        cells = [f"{r['sections'].get(n, float('nan')):.0f}" for n in names]
        rows.append([kind, *cells, f"{r['wall']:.0f}", f"{r['cpu']:.0f}", r["compiles"]])
    rep.add(
        md_table(["run", *[f"{n} [s]" for n in names], "whole [s]", "CPU [s]", "compiles"], rows)
        + "\n\nThe sections' times are the command's own; the whole command's adds Python's "
        "start and the imports."
    )
    for kind, r in results.items():
        if r["returncode"] != 0 or r["errors"]:
            rep.add(f"The {kind} run failed (exit code {r['returncode']}): {r['errors']}")
    warm = [r for k, r in results.items() if k.startswith("warm") and r["returncode"] == 0]
    if warm:  # the median of the warm runs
        whole = float(np.median([r["wall"] for r in warm]))
        rep.target("whole `ocbf-gym reproduce`, warm cache", whole, WHOLE_TARGET, unit=" s",
                   lower=True)  # fmt: skip
        ma = [r["sections"]["multi-agent"] for r in warm if "multi-agent" in r["sections"]]
        if ma:
            rep.target("`ocbf-gym reproduce multi-agent`, warm cache", float(np.median(ma)),
                       MULTI_AGENT_TARGET, unit=" s", lower=True)  # fmt: skip
    rep.write()


if __name__ == "__main__":
    main()
