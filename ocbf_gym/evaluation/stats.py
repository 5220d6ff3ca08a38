"""One-way analysis of variance, laid out like the paper's Tables 2-3 (needs scipy)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["AnovaTable", "one_way_anova"]


@dataclass(frozen=True)
class AnovaTable:
    """One-way ANOVA of k groups with N observations in total.

    Attributes:
        ss_between, ss_within, ss_total: sums of squares (between + within = total).
        df_between (k - 1), df_within (N - k), df_total (N - 1): degrees of freedom.
        ms_between, ms_within: mean squares SS / DF.
        F: ms_between / ms_within; ``p_value``: P(F_{df_b, df_w} > F).
        F_crit: the (1 - alpha) quantile of F_{df_b, df_w}.
        alpha: the significance level of ``F_crit``.
        groups: label -> group size.
    """

    ss_between: float
    ss_within: float
    ss_total: float
    df_between: int
    df_within: int
    df_total: int
    ms_between: float
    ms_within: float
    F: float
    p_value: float
    F_crit: float
    alpha: float
    groups: dict[str, int]

    def rows(self) -> list[list[object]]:
        """Rows [source, SS, DF, MS, F, p, F crit] as in Tables 2-3."""
        return [
            [
                "Between Group",
                self.ss_between,
                self.df_between,
                self.ms_between,
                self.F,
                self.p_value,
                self.F_crit,
            ],
            ["Within Group", self.ss_within, self.df_within, self.ms_within, "", "", ""],
            ["Total", self.ss_total, self.df_total, "", "", "", ""],
        ]

    def to_markdown(self) -> str:
        def fmt(v: object) -> str:
            if isinstance(v, float):
                if not np.isfinite(v):
                    return "nan"
                return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:,.3f}"
            return str(v)

        lines = [
            "| Source of Variance | SS | DF | MS | F | p-value | F crit |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in self.rows()]
        return "\n".join(lines)


def one_way_anova(
    groups: Mapping[str, Sequence[float]] | Sequence[Sequence[float]], alpha: float = 0.05
) -> AnovaTable:
    """One-way ANOVA of the groups' means (non-finite values are dropped).

    Args:
        groups: label -> values, or a sequence of value lists (labelled "0", "1", ...).
        alpha: significance level for ``F_crit``.

    Raises:
        ValueError: with fewer than two non-empty groups or no within-group freedom (N <= k).
        ImportError: without scipy (extra ``stats``).
    """
    try:
        from scipy import stats
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("ANOVA needs scipy: pip install 'ocbf_gym[stats]'") from exc
    if not (0 < alpha < 1):
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    items = groups.items() if isinstance(groups, Mapping) else enumerate(groups)
    data = {}
    for label, vals in items:
        arr = np.asarray(list(vals), dtype=float)
        arr = arr[np.isfinite(arr)]
        if arr.size:
            data[str(label)] = arr
    k = len(data)
    n = sum(a.size for a in data.values())
    if k < 2:
        raise ValueError(f"ANOVA needs at least two non-empty groups, got {k}")
    if n <= k:
        raise ValueError(f"ANOVA needs more observations ({n}) than groups ({k})")
    grand = np.concatenate(list(data.values())).mean()
    ss_b = float(sum(a.size * (a.mean() - grand) ** 2 for a in data.values()))
    ss_w = float(sum(((a - a.mean()) ** 2).sum() for a in data.values()))
    df_b, df_w = k - 1, n - k
    ms_b, ms_w = ss_b / df_b, ss_w / df_w
    F = ms_b / ms_w if ms_w > 0 else float("inf") if ms_b > 0 else float("nan")
    p = float(stats.f.sf(F, df_b, df_w)) if np.isfinite(F) else (0.0 if F == np.inf else np.nan)
    return AnovaTable(
        ss_between=ss_b,
        ss_within=ss_w,
        ss_total=ss_b + ss_w,
        df_between=df_b,
        df_within=df_w,
        df_total=n - 1,
        ms_between=ms_b,
        ms_within=ms_w,
        F=float(F),
        p_value=p,
        F_crit=float(stats.f.ppf(1 - alpha, df_b, df_w)),
        alpha=float(alpha),
        groups={lbl: int(a.size) for lbl, a in data.items()},
    )
