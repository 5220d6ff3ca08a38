"""Sec. 5.3: collision avoidance among multiple agents, Table 1, Tables 2-3 and Figs. 9-10.

MPC-ODCBF (gamma = 0.1, 0.9) and MPC-GOCBF (S_0 = 0.01, 0.05) drive the ego agent of
``ocbf_gym/UnicycleCrowd-v0`` through crowds of 20, 30, 40 and 50 agents, 100 episodes each
with the *same* seeds for every method (a paired comparison).  Writes under ``out_dir``:

- ``results.jsonl``: one record per episode, appended as episodes finish (re-running resumes);
- ``table1.md`` / ``table1.csv``: success rate, average time [steps] and average distance [m]
  (mean/std over the successful episodes), as Table 1;
- ``anova_time.*`` / ``anova_distance.*``: one-way ANOVA across the four methods per crowd
  size, as Tables 2-3;
- ``fig9.png``: a snapshot of an episode and the ego's trajectory, as Fig. 9;
- ``fig10.png`` / ``fig10.csv``: the change rate of each method's success rate from the
  smallest crowd to the larger ones, (SR_n - SR_20) / SR_20, as Fig. 10, with the paper's
  (computed from its Table 1) beside ours;
- ``summary.md``: all of the above with the paper's numbers beside ours and the wall time.

Controller choices (the paper gives none for this section): horizon N = 8 (0.8 s), the env's
Eq. (23) cost (x_ref = goal centre and bearing to it, Q = diag(10, 10, 1), R = diag(1, 0.1),
P = diag(100, 100, 1)), K = 6 barriers
(the 6 nearest agents, their positions predicted exactly over the horizon), and the same weight
10^4 on the form's variable for both forms (p_omega (omega_k - 1)^2 for ODCBF, W_S (S_k - S_0)^2
for GOCBF; 10^4 is the W_S of the paper's Fig. 8).
"""

from __future__ import annotations

import csv
import dataclasses
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..evaluation import Method, one_way_anova, summarize_by, sweep

__all__ = [
    "ENV_ID",
    "HORIZON",
    "METHODS",
    "N_AGENTS",
    "PAPER_TABLE1",
    "change_rates",
    "figure10",
    "paper_change_rates",
    "run",
]

ENV_ID = "ocbf_gym/UnicycleCrowd-v0"
HORIZON = 8
WEIGHT = 1e4
N_AGENTS = (20, 30, 40, 50)

#: The four methods of Table 1, by label.
METHODS: dict[str, Method] = {
    m.label: m
    for m in (
        Method("MPC-ODCBF gamma=0.1", "odcbf", {"gamma": 0.1, "weight": WEIGHT}, HORIZON),
        Method("MPC-ODCBF gamma=0.9", "odcbf", {"gamma": 0.9, "weight": WEIGHT}, HORIZON),
        Method("MPC-GOCBF s0=0.01", "gocbf", {"s0": 0.01, "weight": WEIGHT}, HORIZON),
        Method("MPC-GOCBF s0=0.05", "gocbf", {"s0": 0.05, "weight": WEIGHT}, HORIZON),
    )
}

#: The paper's Table 1: method -> metric -> values at 20, 30, 40, 50 agents (None: illegible
#: in the paper's text; the 50-agent success rates of ODCBF gamma=0.1/0.9 are missing and a
#: "97%" sits in the gamma=0.9 row, probably GOCBF s0=0.01's; Table 2's DF (302 successful
#: runs at N=50) then leaves 121 % for the two ODCBF rates together).
PAPER_TABLE1: dict[str, dict[str, list[Any]]] = {
    "MPC-ODCBF gamma=0.1": {
        "success": [0.60, 0.58, 0.54, None],
        "time": [(87.85, 33.36), (96.43, 37.62), (109.93, 28.44), (114.51, 31.54)],
        "distance": [(3.62, 1.19), (3.76, 1.26), (4.16, 1.00), (4.09, 0.90)],
    },
    "MPC-ODCBF gamma=0.9": {
        "success": [0.96, 0.89, 0.78, None],
        "time": [(104.24, 43.38), (115.06, 37.61), (138.38, 52.39), (138.61, 40.42)],
        "distance": [(4.13, 1.64), (4.45, 1.40), (5.12, 1.97), (4.83, 1.35)],
    },
    "MPC-GOCBF s0=0.01": {
        "success": [0.98, 0.97, 0.94, 0.97],
        "time": [(102.31, 41.34), (116.55, 40.63), (120.87, 36.10), (139.36, 37.74)],
        "distance": [(3.99, 1.48), (4.34, 1.32), (4.46, 1.22), (4.83, 1.25)],
    },
    "MPC-GOCBF s0=0.05": {
        "success": [0.96, 0.92, 0.91, 0.85],
        "time": [(93.88, 41.31), (113.97, 39.38), (123.69, 36.66), (133.39, 1.04)],
        "distance": [(3.75, 1.39), (4.25, 1.35), (4.45, 1.34), (4.55, 1.04)],
    },
}


def _ms(mean: float, std: float, digits: int = 2) -> str:
    if mean is None or not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f}/{std:.{digits}f}"


def _signed_pct(v: float | None) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:+.1f}%"


def _pct(v: float | None) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:.0f}%"


def table1_rows(records: Sequence[dict], methods: Sequence[str], n_agents: Sequence[int]):
    """Rows [metric, method, cell per n_agents] of Table 1 (strings) and the raw summaries."""
    summ = summarize_by(records, ("method", "n_agents"))
    rows = []
    for metric in ("Success Rate", "Average Time", "Average Distance"):
        for m in methods:
            cells = []
            for n in n_agents:
                s = summ.get((m, n))
                if s is None:
                    cells.append("-")
                elif metric == "Success Rate":
                    cells.append(_pct(s["success_rate"]))
                elif metric == "Average Time":
                    cells.append(_ms(s["time_mean"], s["time_std"]))
                else:
                    cells.append(_ms(s["distance_mean"], s["distance_std"]))
            rows.append([metric, m, *cells])
    return rows, summ


def _paper_rows(methods: Sequence[str], n_agents: Sequence[int]):
    idx = [N_AGENTS.index(n) if n in N_AGENTS else None for n in n_agents]
    rows = []
    for metric, key in (
        ("Success Rate", "success"),
        ("Average Time", "time"),
        ("Average Distance", "distance"),
    ):
        for m in methods:
            paper = PAPER_TABLE1.get(m, {}).get(key)
            cells = []
            for i in idx:
                v = None if (paper is None or i is None) else paper[i]
                if v is None:
                    cells.append("-")
                elif key == "success":
                    cells.append(_pct(v))
                else:
                    cells.append(_ms(*v))
            rows.append([metric, m, *cells])
    return rows


def side_by_side_rows(records: Sequence[dict], n_agents: Sequence[int]):
    """Table 1 rows with each cell "ours (paper)"."""
    methods = list(METHODS)
    ours, _ = table1_rows(records, methods, n_agents)
    paper = _paper_rows(methods, n_agents)
    return [
        [o[0], o[1], *[f"{a} ({b})" for a, b in zip(o[2:], p[2:], strict=True)]]
        for o, p in zip(ours, paper, strict=True)
    ]


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(out)


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def anova_tables(
    records: Sequence[dict], methods: Sequence[str], n_agents: Sequence[int], field: str
):
    """n_agents -> :class:`~ocbf_gym.evaluation.AnovaTable` of ``field`` over successful
    episodes across ``methods`` (None where it cannot be computed)."""
    out = {}
    for n in n_agents:
        groups = {
            m: [
                r[field]
                for r in records
                if r["method"] == m and r.get("n_agents") == n and r.get("success")
            ]
            for m in methods
        }
        try:
            out[n] = one_way_anova(groups)
        except ValueError:
            out[n] = None
    return out


def figure9(
    path: Path, n_agents: int = 20, seed: int = 0, method: str = "MPC-GOCBF s0=0.05"
) -> dict[str, Any]:
    """Fig. 9: (a) a snapshot of an episode, (b) the ego's trajectory; returns its outcome."""
    import gymnasium as gym
    from matplotlib.patches import Circle, Rectangle

    from ..envs.rendering import require_matplotlib

    plt = require_matplotlib()
    env = gym.make(ENV_ID, n_agents=n_agents).unwrapped
    _, ctrl = METHODS[method].build(env)
    obs, info = env.reset(seed=seed)
    ctrl.reset()
    traj, snaps = [env.ego_state], [env.other_poses]
    done = False
    while not done:
        a, _ = ctrl.predict(obs)
        obs, _, term, trunc, info = env.step(a)
        traj.append(env.ego_state)
        snaps.append(env.other_poses)
        done = term or trunc
    traj = np.array(traj)
    k = len(traj) // 2
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    a = env.world.arena_half_width
    r = env.world.agent_radius
    g = env.goal
    for ax, title in zip(axes, (f"(a) snapshot at step {k}", "(b) ego trajectory"), strict=True):
        ax.set_xlim(-a, a)
        ax.set_ylim(-a, a)
        ax.set_aspect("equal")
        ax.add_patch(
            Rectangle((g[0], g[1]), g[2] - g[0], g[3] - g[1], color="tab:green", alpha=0.3)
        )
        ax.set_title(title)
    for p in snaps[k]:
        axes[0].add_patch(Circle(p[:2], r, color="tab:blue", alpha=0.7))
    axes[0].add_patch(Circle(traj[k, :2], r, color="gold", ec="k"))
    axes[0].plot(traj[: k + 1, 0], traj[: k + 1, 1], "-", color="goldenrod", lw=1)
    axes[1].plot(traj[:, 0], traj[:, 1], "-", color="goldenrod", lw=2, label="ego")
    for p in np.array(snaps).transpose(1, 0, 2):
        axes[1].plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=0.5, alpha=0.4)
    axes[1].plot(*traj[0, :2], "D", color="gold", mec="k")
    fig.suptitle(
        f"{method}, {n_agents} agents, seed {seed}: "
        f"{'goal reached' if info['goal_reached'] else 'failed'} in {len(traj) - 1} "
        "steps"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"steps": len(traj) - 1, "goal_reached": bool(info["goal_reached"])}


def change_rates(
    summ: dict, methods: Sequence[str], n_agents: Sequence[int]
) -> dict[str, list[float | None]]:
    """Fig. 10: per method, (SR_n - SR_base) / SR_base for every n of ``n_agents``.

    ``summ`` is :func:`~ocbf_gym.evaluation.summarize_by` over ("method", "n_agents"); the
    base is the first crowd size (20 in the paper).  None where a rate is missing or the base
    rate is 0.
    """
    out: dict[str, list[float | None]] = {}
    for m in methods:
        rates = [summ.get((m, n), {}).get("success_rate") for n in n_agents]
        base = rates[0] if rates else None
        out[m] = [
            None if (r is None or base is None or base == 0) else (r - base) / base for r in rates
        ]
    return out


def paper_change_rates(
    methods: Sequence[str], n_agents: Sequence[int]
) -> dict[str, list[float | None]]:
    """The change rates of Fig. 10 computed from the paper's Table 1 (None where illegible)."""
    summ = {}
    for m in methods:
        paper = PAPER_TABLE1.get(m, {}).get("success")
        for n in n_agents:
            if paper is not None and n in N_AGENTS and paper[N_AGENTS.index(n)] is not None:
                summ[(m, n)] = {"success_rate": paper[N_AGENTS.index(n)]}
    return change_rates(summ, methods, n_agents)


def figure10(
    path: Path,
    ours: dict[str, list[float | None]],
    paper: dict[str, list[float | None]],
    n_agents: Sequence[int],
) -> None:
    """Fig. 10: grouped bars of the change rates [%], ours (solid) and the paper's (hatched)."""
    from ..envs.rendering import require_matplotlib

    for name, rates in (("ours", ours), ("paper", paper)):
        bad = {m: len(v) for m, v in rates.items() if len(v) != len(n_agents)}
        if bad:
            raise ValueError(
                f"{name}: one change rate per crowd size {tuple(n_agents)} expected, got "
                f"lengths {bad}"
            )
    plt = require_matplotlib()
    base, *sizes = list(n_agents)
    methods = list(ours)
    width = 0.8 / max(1, len(methods))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, rates, title in ((axes[0], ours, "ours"), (axes[1], paper, "paper (its Table 1)")):
        for i, m in enumerate(methods):
            row = rates.get(m, [None] * len(n_agents))[1:]
            vals = [np.nan if v is None else 100 * v for v in row]
            x = np.arange(len(sizes)) + (i - (len(methods) - 1) / 2) * width
            ax.bar(x, vals, width, label=m, hatch=None if title == "ours" else "//")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(np.arange(len(sizes)), [f"N = {n}" for n in sizes])
        ax.set_title(f"{title}: change of success rate vs N = {base}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("change rate [%]")
    axes[1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(
    out_dir: Path,
    *,
    quick: bool = False,
    jobs: int | None = None,
    episodes: int | None = None,
    n_agents: Sequence[int] | None = None,
    executor: str = "process",
    progress: bool = True,
    backend: str | None = "ipopt",
    retry_errors: bool = True,
) -> Path:
    """Run the Table 1 sweep and write the tables, figures and ``summary.md``.

    Args:
        out_dir: output directory (created).
        quick: 5 episodes at 20 and 50 agents instead of 100 at 20/30/40/50.
        jobs: worker processes (default every core).
        episodes: episodes per method and crowd size (overrides ``quick``'s 5 / the 100).
        n_agents: crowd sizes (overrides the default).
        executor: ``"process"`` (default), ``"serial"`` or ``"ray"``.
        progress: show a progress bar.
        backend: MPC backend of the four controllers (None: the package default).  IPOPT by
            default: on this nonlinear, 6-barrier problem it measured 2x faster per episode
            than the generated SQP (whose warm-started SQP needs many iterations and falls
            back often here), and it is what the README's Table 1 was run with.  Episodes
            already in ``results.jsonl`` are not re-run whatever their backend; each record
            says which one it used.
        retry_errors: run again the episodes ``results.jsonl`` records with an error (an
            interrupted or broken earlier run must not poison the tables).

    Returns:
        The path of ``summary.md``.

    Raises:
        RuntimeError: when every episode errored (after writing ``summary.md``, which lists
            the first error); some errored episodes only warn.
    """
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
    header = ["Metric", "Method", *[str(n) for n in sizes]]
    rows, summ = table1_rows(records, methods, sizes)
    (out_dir / "table1.md").write_text(_md_table(header, rows) + "\n")
    _write_csv(out_dir / "table1.csv", header, rows)
    anova_md = []
    for fld, name, title in (
        ("time", "anova_time", "Table 2: ANOVA of Average Time"),
        ("path_length", "anova_distance", "Table 3: ANOVA of Average Distance"),
    ):
        tabs = anova_tables(records, methods, sizes, fld)
        parts = [f"### {title}"]
        csv_rows = []
        for n, tab in tabs.items():
            parts.append(f"\n**N = {n}**\n")
            if tab is None:
                parts.append("(too few successful episodes)")
                continue
            parts.append(tab.to_markdown())
            csv_rows += [[n, *row] for row in tab.rows()]
        text = "\n".join(parts)
        (out_dir / f"{name}.md").write_text(text + "\n")
        _write_csv(
            out_dir / f"{name}.csv",
            ["n_agents", "source", "SS", "DF", "MS", "F", "p_value", "F_crit"],
            csv_rows,
        )
        anova_md.append(text)
    fig_info: dict[str, Any] = {}
    try:
        fig_info = figure9(out_dir / "fig9.png", n_agents=sizes[0])
    except ImportError as exc:  # matplotlib missing
        fig_info = {"error": str(exc)}
    ours_cr = change_rates(summ, methods, sizes)
    paper_cr = paper_change_rates(methods, sizes)
    cr_header = ["method", *[f"N = {n}" for n in sizes[1:]]]
    cr_rows = []
    for m, o in ours_cr.items():
        pairs = zip(o, paper_cr[m], strict=True)
        cells = [f"{_signed_pct(a)} ({_signed_pct(b)})" for a, b in pairs]
        cr_rows.append([m, *cells[1:]])
    _write_csv(
        out_dir / "fig10.csv",
        ["method", "n_agents", "change_rate", "paper_change_rate"],
        [
            [m, n, ours_cr[m][i], paper_cr[m][i]]
            for m in methods
            for i, n in enumerate(sizes)
            if i > 0
        ],
    )
    if len(sizes) > 1:
        try:
            figure10(out_dir / "fig10.png", ours_cr, paper_cr, sizes)
        except ImportError:  # matplotlib missing: the table and csv still say it
            pass
    errors = sum(1 for r in records if r.get("error"))
    backends: dict[str, int] = {}
    for r in records:
        b = str(r.get("backend"))
        backends[b] = backends.get(b, 0) + 1
    st = [r["solve_time_median"] for r in records if r.get("solve_time_median") is not None]
    p95 = [r["solve_time_p95"] for r in records if r.get("solve_time_p95") is not None]
    lines = [
        "# Sec. 5.3: collision avoidance among multi-agents (Tables 1-3, Figs. 9-10)",
        "",
        f"{len(records)} episodes ({n_ep} per method and crowd size, seeds 0..{n_ep - 1}, the "
        f"same for every method); {res.n_run} run now, {res.n_skipped} read back from "
        f"`results.jsonl`; {errors} errored.  Wall time of this call: {wall:.1f} s "
        f"(executor {executor!r}, jobs {jobs}).  MPC backend of the episodes: {backends}.",
        "",
        "## Table 1 (ours)",
        "",
        _md_table(header, rows),
        "",
        "## Table 1 (paper)",
        "",
        _md_table(header, _paper_rows(methods, sizes)),
        "",
        "## Side by side: ours (paper)",
        "",
        _md_table(header, side_by_side_rows(records, sizes)),
        "",
        "Average time in steps of dt = 0.1 s, average distance in m, both over the successful "
        "episodes (mean/std).",
        "",
        "## Other metrics (ours)",
        "",
        _md_table(
            [
                "method",
                "n_agents",
                "collision rate",
                "other failures (timeout, left arena)",
                "infeasible steps / episode",
                "median solve [ms]",
            ],
            [
                [
                    m,
                    n,
                    _pct(s["collision_rate"]),
                    _pct(max(0.0, round(1 - s["success_rate"] - s["collision_rate"], 6))),
                    f"{s['infeasible_steps_mean']:.2f}",
                    f"{1e3 * s['solve_time_median']:.1f}",
                ]
                for (m, n), s in summ.items()
            ],
        ),
        "",
        f"Per-episode median solve time, median over episodes: "
        f"{1e3 * float(np.median(st)) if st else float('nan'):.1f} ms; per-episode p95, median "
        f"over episodes: {1e3 * float(np.median(p95)) if p95 else float('nan'):.1f} ms.",
        "",
        *anova_md,
        "",
        f"![Fig. 9](fig9.png) {fig_info}",
        "",
        f"## Fig. 10: change rate of the success rate vs N = {sizes[0]}, ours (paper)",
        "",
        _md_table(cr_header, cr_rows) if len(sizes) > 1 else "(one crowd size only)",
        "",
        "![Fig. 10](fig10.png)" if len(sizes) > 1 else "",
        "",
    ]
    failed = [r for r in records if r.get("error")]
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
