"""``ocbf-gym reproduce double-integrator``: run the comparisons, write data, figures, summary."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...executors import TaskError, run_tasks
from ..report import claims_markdown, command_line, header, md_table, write_verdicts
from .claims import check_claims
from .closed_loop import COMPARISONS, ClosedLoop, Run, replay_solve_times, run_closed_loop
from .figures import plot_comparison

__all__ = ["run"]

#: Steps of a full closed loop (20 s, ref. [30]'s code) and of a ``quick`` one.
STEPS, QUICK_STEPS = 100, 30


def _task(item: tuple[str, Run, int]) -> ClosedLoop:
    _, r, steps = item
    return run_closed_loop(r.make_form(), r.horizon, steps)


def _row(r: Run, cl: ClosedLoop) -> list:
    def f(x: float) -> str:
        return "—" if np.isnan(x) else f"{x:.3f}"

    return [
        r.label,
        r.horizon,
        f(float(np.min(cl.h))),
        f(cl.time_to_goal()),
        f(cl.path_length),
        cl.infeasible_steps,
        len(cl.inputs),
        f(1e3 * float(np.mean(cl.solve_time))),
        f(1e3 * float(np.median(cl.solve_time))),
    ]


_HEAD = [
    "run",
    "N",
    "min h [m^2]",
    "time to goal [s]",
    "path length [m]",
    "infeasible steps",
    "steps",
    "mean solve [ms]",
    "median solve [ms]",
]


def _data(r: Run, cl: ClosedLoop) -> dict:
    return {
        **asdict(r),
        "states": cl.states.tolist(),
        "h": cl.h.tolist(),
        "v0": cl.v0.tolist(),
        "decay": cl.decay.tolist(),
        "success": cl.success.tolist(),
        "fallback": cl.fallback,
        "solve_time": cl.solve_time.tolist(),
    }


def run(out_dir: Path, *, quick: bool = False, jobs: int | None = None) -> Path:
    """Run the five comparisons; write ``<name>.png``, ``<name>.json``, ``summary.md`` and
    ``verdicts.json``.

    Args:
        out_dir: output directory (created).
        quick: 30 steps instead of 100 (smoke test; claims about the end of the run are then
            reported as not tested when the robot has not got past the obstacle).
        jobs: worker processes (default: every core).

    Returns:
        Path of ``summary.md``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = QUICK_STEPS if quick else STEPS
    t0 = time.perf_counter()
    items = [(name, r, steps) for name, (_, runs) in COMPARISONS.items() for r in runs]
    results: dict[int, ClosedLoop] = {}
    for i, res in run_tasks(_task, items, jobs=jobs, desc="Sec. 5.1 closed loops"):
        if isinstance(res, TaskError):
            raise RuntimeError(f"closed loop {items[i][1].label} failed: {res.error}")
        results[i] = res
    loops: dict[str, list[tuple[Run, ClosedLoop]]] = {name: [] for name in COMPARISONS}
    for i, (name, r, _) in enumerate(items):
        loops[name].append((r, results[i]))
    # the solve-time claim's side-by-side replay, here in one process after the loops ran
    fig1 = loops["conservative"]
    trajectories = [cl.observations for _, cl in fig1]
    times = replay_solve_times([r for r, _ in fig1], trajectories)
    replay = {r.label: t for (r, _), t in zip(fig1, times, strict=True)}
    verdicts = check_claims(loops, steps, replay)
    sections = []
    for name, (fig_name, _) in COMPARISONS.items():
        pairs = loops[name]
        plot_comparison(
            name, fig_name, [r for r, _ in pairs], [cl for _, cl in pairs], out_dir / f"{name}.png"
        )
        data = {r.label: _data(r, cl) for r, cl in pairs}
        (out_dir / f"{name}.json").write_text(json.dumps(data, default=float))
        sections += [
            f"## {name} ({fig_name})",
            "",
            f"![{name}]({name}.png)",
            "",
            md_table(_HEAD, [_row(r, cl) for r, cl in pairs]),
            "",
        ]
    command = command_line("double-integrator", __package__, quick=quick, jobs=jobs)
    lines = [
        *header(
            "Sec. 5.1: double integrator (Figs. 1-6)",
            command,
            jobs=jobs,
            wall=time.perf_counter() - t0,
        ),
        f"Closed loops of {steps} steps (dt = 0.2 s) from [-5, -5, 0, 0]; obstacle (-2, -2.25),"
        " r = 1.5. 'time to goal': first time within 0.1 m and 0.1 m/s of the origin. "
        "'infeasible steps': solves that failed (the controller then applied its fallback).",
        "",
        claims_markdown(verdicts),
        *sections,
    ]
    write_verdicts(out_dir, verdicts)
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines))
    return summary
