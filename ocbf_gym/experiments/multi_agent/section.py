"""``ocbf-gym reproduce multi-agent``: the Table 1 sweep and everything written from it."""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...evaluation import sweep
from ..report import claims_markdown, command_line, header, md_table, write_verdicts
from .claims import check_claims
from .figures import figure9, figure10
from .methods import ENV_ID, METHODS, N_AGENTS
from .tables import (
    anova_tables,
    change_rates,
    paper_change_rates,
    pct,
    side_by_side_rows,
    signed_pct,
    table1_rows,
    write_csv,
)

__all__ = ["run"]


def run(
    out_dir: Path,
    *,
    quick: bool = False,
    jobs: int | None = None,
    episodes: int | None = None,
    n_agents: Sequence[int] | None = None,
    executor: str = "process",
    progress: bool = True,
    backend: str | None = None,
    retry_errors: bool = True,
) -> Path:
    """Run the Table 1 sweep; write the tables, figures, ``summary.md`` and ``verdicts.json``.

    Args:
        out_dir: output directory (created).
        quick: 5 episodes at 20 and 50 agents instead of 100 at 20/30/40/50.
        jobs: worker processes (default every core).
        episodes: episodes per method and crowd size (overrides ``quick``'s 5 / the 100).
        n_agents: crowd sizes (overrides the default).
        executor: ``"process"`` (default), ``"serial"`` or ``"ray"``.
        progress: show a progress bar.
        backend: MPC backend of the four controllers (None: the package default, which picks
            the generated FATROP for this nonlinear problem; ``benchmarks/crowd.py`` compares
            it with IPOPT).  The problems are nonconvex, so another backend may reach other
            local minima and other episode outcomes.  Episodes already in ``results.jsonl`` are
            not re-run whatever their backend; each record says which one it used.
        retry_errors: run again the episodes ``results.jsonl`` records with an error (an
            interrupted or broken earlier run must not poison the tables).

    Returns:
        The path of ``summary.md``.

    Raises:
        RuntimeError: when every episode errored (after writing ``summary.md``, which lists
            the first error); some errored episodes only warn.
    """
    library = {"n_agents": n_agents, "executor": None if executor == "process" else executor}
    library |= {"backend": backend} if backend is not None else {}
    library |= {"retry_errors": False} if not retry_errors else {}
    command = command_line(
        "multi-agent", __package__, quick=quick, jobs=jobs, flags={"episodes": episodes},
        library=library,
    )  # fmt: skip
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_ep = episodes if episodes is not None else (5 if quick else 100)
    sizes = tuple(n_agents) if n_agents is not None else ((20, 50) if quick else N_AGENTS)
    methods = list(METHODS)
    t0 = time.perf_counter()
    chosen = [dataclasses.replace(m, backend=backend) for m in METHODS.values()]
    res = sweep(
        ENV_ID,
        chosen,
        grid={"n_agents": sizes},
        seeds=range(n_ep),
        out=out_dir / "results.jsonl",
        executor=executor,
        jobs=jobs,
        progress=progress,
        retry_errors=retry_errors,
    )
    wall = time.perf_counter() - t0
    records = res.records
    head = ["Metric", "Method", *[str(n) for n in sizes]]
    rows, summ = table1_rows(records, methods, sizes)
    (out_dir / "table1.md").write_text(md_table(head, rows) + "\n")
    write_csv(out_dir / "table1.csv", head, rows)
    anova_md, anovas = [], {}
    for fld, name, title in (
        ("time", "anova_time", "Table 2: ANOVA of Average Time"),
        ("path_length", "anova_distance", "Table 3: ANOVA of Average Distance"),
    ):
        anovas[name] = tabs = anova_tables(records, methods, sizes, fld)
        anova_md += [_write_anova(out_dir / name, title, tabs), ""]
    fig_info: dict[str, Any] = {}
    try:
        fig_info = figure9(out_dir / "fig9.png", n_agents=sizes[0])
    except ImportError as exc:  # matplotlib missing
        fig_info = {"error": str(exc)}
    ours_cr = change_rates(summ, methods, sizes)
    paper_cr = paper_change_rates(methods, sizes)
    cr_rows = [
        [
            m,
            *[f"{signed_pct(a)} ({signed_pct(b)})" for a, b in zip(o, paper_cr[m], strict=True)][
                1:
            ],
        ]
        for m, o in ours_cr.items()
    ]
    write_csv(
        out_dir / "fig10.csv",
        ["method", "n_agents", "change_rate", "paper_change_rate"],
        [[m, n, ours_cr[m][i], paper_cr[m][i]] for m in methods for i, n in enumerate(sizes) if i],
    )
    if len(sizes) > 1:
        try:
            figure10(out_dir / "fig10.png", ours_cr, paper_cr, sizes)
        except ImportError:  # matplotlib missing: the table and csv still say it
            pass
    verdicts = check_claims(summ, anovas["anova_time"], anovas["anova_distance"], methods, sizes)
    write_verdicts(out_dir, verdicts)
    failed = [r for r in records if r.get("error")]
    backends: dict[str, int] = {}
    for r in records:
        backends[str(r.get("backend"))] = backends.get(str(r.get("backend")), 0) + 1
    lines = [
        *header(
            "Sec. 5.3: collision avoidance among multi-agents (Tables 1-3, Figs. 9-10)",
            command,
            jobs=jobs,
            wall=wall,
        ),
        f"{len(records)} episodes ({n_ep} per method and crowd size, seeds 0..{n_ep - 1}, the "
        f"same for every method); {res.n_run} run now, {res.n_skipped} read back from "
        f"`results.jsonl`; {len(failed)} errored.  Executor {executor!r}; MPC backend of the "
        f"episodes: {backends}.",
        "",
        claims_markdown(verdicts),
        "## Table 1, ours (paper)",
        "",
        md_table(head, side_by_side_rows(records, sizes)),
        "",
        "Average time in steps of dt = 0.1 s, average distance in m, both over the successful "
        "episodes (mean/std).",
        "",
        "## Other metrics (ours)",
        "",
        _other_metrics(summ, records),
        "",
        *anova_md,
        f"![Fig. 9](fig9.png) {fig_info}",
        "",
        f"## Fig. 10: change rate of the success rate vs N = {sizes[0]}, ours (paper)",
        "",
        md_table(["method", *[f"N = {n}" for n in sizes[1:]]], cr_rows)
        if len(sizes) > 1
        else "(one crowd size only)",
        "",
        "![Fig. 10](fig10.png)" if len(sizes) > 1 else "",
        "",
    ]
    if failed:
        lines += ["", f"**{len(failed)} episodes errored**; the first: `{failed[0]['error']}`"]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines))
    if failed and len(failed) == len(records):
        raise RuntimeError(
            f"all {len(records)} episodes errored (first: {failed[0]['error']}); see {summary}"
        )
    if failed:
        warnings.warn(
            f"{len(failed)} of {len(records)} episodes errored (first: {failed[0]['error']})",
            RuntimeWarning,
            stacklevel=2,
        )
    return summary


def _write_anova(stem: Path, title: str, tabs: dict) -> str:
    """Write ``<stem>.md`` and ``<stem>.csv`` of one of Tables 2-3; returns the Markdown."""
    parts, csv_rows = [f"### {title}"], []
    for n, tab in tabs.items():
        parts.append(f"\n**N = {n}**\n")
        if tab is None:
            parts.append("(too few successful episodes)")
            continue
        parts.append(tab.to_markdown())
        csv_rows += [[n, *row] for row in tab.rows()]
    text = "\n".join(parts)
    stem.with_suffix(".md").write_text(text + "\n")
    write_csv(
        stem.with_suffix(".csv"),
        ["n_agents", "source", "SS", "DF", "MS", "F", "p_value", "F_crit"],
        csv_rows,
    )
    return text


def _other_metrics(summ: dict, records: list[dict]) -> str:
    """Collision and other failure rates, infeasible steps and solve times (ours only)."""
    rows = [
        [
            m,
            n,
            pct(s["collision_rate"]),
            pct(max(0.0, round(1 - s["success_rate"] - s["collision_rate"], 6))),
            f"{s['infeasible_steps_mean']:.2f}",
            f"{1e3 * s['solve_time_median']:.1f}",
        ]
        for (m, n), s in summ.items()
    ]
    st = [r["solve_time_median"] for r in records if r.get("solve_time_median") is not None]
    p95 = [r["solve_time_p95"] for r in records if r.get("solve_time_p95") is not None]
    head = ["method", "n_agents", "collision rate", "other failures (timeout, left arena)",
            "infeasible steps / episode", "median solve [ms]"]  # fmt: skip
    return (
        md_table(head, rows)
        + "\n\nPer-episode median solve time, median over episodes: "
        + f"{1e3 * float(np.median(st)) if st else float('nan'):.1f} ms; per-episode p95, "
        + f"median over episodes: {1e3 * float(np.median(p95)) if p95 else float('nan'):.1f} ms."
    )
