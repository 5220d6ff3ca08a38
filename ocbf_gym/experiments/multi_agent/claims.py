"""The claims of Sec. 5.3 (the text around Tables 1-3 and Fig. 10) and their verdicts.

Every verdict is computed from this run's summaries and ANOVA tables; the same rule applied
to the paper's own numbers (:mod:`.paper`) is shown beside it where they allow it, so that a
reader sees whether the rule is a fair reading of the claim.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..report import Claim
from .methods import N_AGENTS
from .paper import ALPHA, PAPER_TABLE1, PAPER_TABLE2, PAPER_TABLE3
from .tables import change_rates, paper_change_rates

__all__ = ["check_claims"]

#: The pairs (stricter, more relaxed safety restriction) of each form: larger gamma in
#: MPC-ODCBF and smaller S_0 in MPC-GOCBF relax it (the text under Table 3).
RELAXATIONS = (
    ("MPC-ODCBF gamma=0.1", "MPC-ODCBF gamma=0.9"),
    ("MPC-GOCBF s0=0.05", "MPC-GOCBF s0=0.01"),
)
ODCBF = ("MPC-ODCBF gamma=0.1", "MPC-ODCBF gamma=0.9")
GOCBF = ("MPC-GOCBF s0=0.01", "MPC-GOCBF s0=0.05")

_Rates = Mapping[str, Sequence[float | None]]


def _pc(v: float | None) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:.0f}%"


def _paper_sr(method: str, n: int) -> float | None:
    return PAPER_TABLE1[method]["success"][N_AGENTS.index(n)] if n in N_AGENTS else None


def _decreases(sr: Mapping[str, Sequence[float | None]], sizes: Sequence[int]):
    """(holds, text): per method, the success rate at the largest size below the smallest's."""
    parts, ok, tested = [], True, False
    for m, rates in sr.items():
        known = [(n, r) for n, r in zip(sizes, rates, strict=True) if r is not None]
        if len(known) < 2:
            parts.append(f"{m}: -")
            continue
        (n0, r0), (n1, r1) = known[0], known[-1]
        ok &= r1 < r0
        tested = True
        parts.append(f"{m}: {_pc(r0)} (N={n0}) -> {_pc(r1)} (N={n1})")
    return (ok if tested else None), "; ".join(parts)


def _relaxed_wins(sr: Mapping[str, Sequence[float | None]], sizes: Sequence[int]):
    """(holds, text): at every size, the relaxed method's success rate above the strict one's."""
    parts, ok, tested = [], True, False
    for strict, relaxed in RELAXATIONS:
        pairs = [
            (n, a, b)
            for n, a, b in zip(sizes, sr[strict], sr[relaxed], strict=True)
            if a is not None and b is not None
        ]
        ok &= all(b > a for _, a, b in pairs)
        tested |= bool(pairs)
        parts.append(
            f"{relaxed.split()[1]} vs {strict.split()[1]}: "
            + ", ".join(f"{_pc(b)} vs {_pc(a)} (N={n})" for n, a, b in pairs)
        )
    return (ok if tested else None), "; ".join(parts)


def _stable(rates: _Rates, sizes: Sequence[int]):
    """(holds, text): at every size past the first, the mean |change rate| of the GOCBF methods
    below that of the ODCBF methods (None where a rate is missing)."""
    parts, ok, tested = [], True, False
    for i, n in enumerate(sizes[1:], start=1):
        g = [abs(rates[m][i]) for m in GOCBF if rates[m][i] is not None]
        o = [abs(rates[m][i]) for m in ODCBF if rates[m][i] is not None]
        if not g or not o:
            parts.append(f"N={n}: -")
            continue
        tested = True
        ok &= np.mean(g) < np.mean(o)
        parts.append(f"N={n}: GOCBF {100 * np.mean(g):.1f}% vs ODCBF {100 * np.mean(o):.1f}%")
    return (ok if tested else None), "; ".join(parts)


def _significance(anova: Mapping[int, Any], paper: Mapping[int, dict], not_at: Sequence[int]):
    """(holds, ours, paper's): p < ALPHA at every size of the paper's, except p >= ALPHA at
    ``not_at``; sizes the paper did not run are not tested (its reasoning, more obstacles
    give more different behaviours, would expect no difference in smaller crowds)."""
    sizes = [n for n, t in anova.items() if n in paper and t is not None and np.isfinite(t.p_value)]
    ok = all((anova[n].p_value >= ALPHA) == (n in not_at) for n in sizes)
    ours = ", ".join(f"p = {anova[n].p_value:.3g} (N={n})" for n in sizes)
    theirs = ", ".join(f"p = {paper[n]['p']:g} (N={n})" for n in paper)
    return (ok if sizes else None), ours or "no ANOVA at the paper's crowd sizes", theirs


def check_claims(
    summ: Mapping[tuple, dict],
    anova_time: Mapping[int, Any],
    anova_distance: Mapping[int, Any],
    methods: Sequence[str],
    sizes: Sequence[int],
) -> list[Claim]:
    """The verdicts of Sec. 5.3.

    Args:
        summ: :func:`~ocbf_gym.evaluation.summarize_by` of the records over
            ("method", "n_agents").
        anova_time, anova_distance: n_agents -> ANOVA table of Tables 2 / 3 (None where it
            could not be computed), from :func:`.tables.anova_tables`.
        methods, sizes: the methods and crowd sizes of the run.  The claims are about the
            paper's crowd sizes and are judged on those only (Table 1's other sizes are shown
            in the tables, not judged); a run without them tests none.
    """
    sizes = [n for n in sizes if n in N_AGENTS]
    rates = change_rates(summ, methods, sizes)
    counts = [summ[(m, n)]["n"] for m in methods for n in sizes if (m, n) in summ]
    per_cell = f"{min(counts)} episodes per cell: " if counts else ""
    sr = {m: [summ.get((m, n), {}).get("success_rate") for n in sizes] for m in methods}
    paper_sr = {m: [_paper_sr(m, n) for n in N_AGENTS] for m in PAPER_TABLE1}
    several = len(sizes) > 1
    dec, dec_text = _decreases(sr, sizes)
    relaxed, relaxed_text = _relaxed_wins(sr, sizes)
    stable, stable_text = (
        _stable(rates, sizes) if several else (None, "fewer than two of the paper's sizes")
    )
    t_ok, t_ours, t_paper = _significance(anova_time, PAPER_TABLE2, ())
    d_ok, d_ours, d_paper = _significance(anova_distance, PAPER_TABLE3, (20,))
    return [
        Claim(
            "Table 1 (text)",
            "the success rate decreases as the number of agents increases",
            "every method: success rate at the largest crowd below that at the smallest",
            _decreases(paper_sr, N_AGENTS)[1],
            per_cell + dec_text,
            dec,
        ),
        Claim(
            "Table 1 (text)",
            "relaxing the safety restriction (larger gamma, smaller S_0) raises the success "
            "rate of both methods",
            "at every crowd size: ODCBF gamma=0.9 above gamma=0.1, GOCBF s0=0.01 above s0=0.05",
            _relaxed_wins(paper_sr, N_AGENTS)[1],
            per_cell + relaxed_text,
            relaxed,
        ),
        Claim(
            "Table 2",
            "the four methods' average times differ significantly at every crowd size",
            f"one-way ANOVA over the successful episodes: p < {ALPHA:g} at every size",
            t_paper,
            t_ours,
            t_ok,
        ),
        Claim(
            "Table 3",
            "the average distances do not differ significantly at N = 20, and do at N = 30, 40, 50",
            f"one-way ANOVA: p >= {ALPHA:g} at N = 20, p < {ALPHA:g} at the other sizes",
            d_paper,
            d_ours,
            d_ok,
        ),
        Claim(
            "Fig. 10",
            "GOCBF's success rate stays more stable than ODCBF's as the crowd grows",
            f"at every N past {sizes[0] if sizes else N_AGENTS[0]}: mean |change rate of the "
            "success rate| of the two GOCBF methods below that of the two ODCBF methods",
            _stable(paper_change_rates(list(PAPER_TABLE1), N_AGENTS), N_AGENTS)[1],
            per_cell + stable_text,
            stable,
        ),
    ]
