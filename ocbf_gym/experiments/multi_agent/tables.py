"""The tables of Sec. 5.3 from episode records: Table 1, Tables 2-3 (ANOVA), Fig. 10's rates."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...evaluation import one_way_anova, summarize_by
from .methods import METHODS, N_AGENTS
from .paper import PAPER_TABLE1

__all__ = [
    "anova_tables",
    "change_rates",
    "paper_change_rates",
    "paper_rows",
    "pct",
    "side_by_side_rows",
    "signed_pct",
    "table1_rows",
    "write_csv",
]


def _ms(mean: float, std: float, digits: int = 2) -> str:
    if mean is None or not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f}/{std:.{digits}f}"


def signed_pct(v: float | None) -> str:
    """A change rate as a signed percentage, "-" where missing."""
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:+.1f}%"


def pct(v: float | None) -> str:
    """A rate as a whole percentage, "-" where missing."""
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
                    cells.append(pct(s["success_rate"]))
                elif metric == "Average Time":
                    cells.append(_ms(s["time_mean"], s["time_std"]))
                else:
                    cells.append(_ms(s["distance_mean"], s["distance_std"]))
            rows.append([metric, m, *cells])
    return rows, summ


def paper_rows(methods: Sequence[str], n_agents: Sequence[int]):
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
                    cells.append(pct(v))
                else:
                    cells.append(_ms(*v))
            rows.append([metric, m, *cells])
    return rows


def side_by_side_rows(records: Sequence[dict], n_agents: Sequence[int]):
    """Table 1 rows with each cell "ours (paper)"."""
    methods = list(METHODS)
    ours, _ = table1_rows(records, methods, n_agents)
    paper = paper_rows(methods, n_agents)
    return [
        [o[0], o[1], *[f"{a} ({b})" for a, b in zip(o[2:], p[2:], strict=True)]]
        for o, p in zip(ours, paper, strict=True)
    ]


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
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
